"""The workspace lock: a second run fails fast or waits; a killed holder releases it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from circle_core.locking import LockedError, workspace_lock

HOLD = """
import sys, time
from circle_core.locking import workspace_lock
with workspace_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(60)
"""


def _holder(tmp_path):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_second_run_fails_with_a_clear_message_then_gets_it_after_a_kill_9(tmp_path):
    p = _holder(tmp_path)
    try:
        with pytest.raises(LockedError, match=f"pid {p.pid}"):
            with workspace_lock(tmp_path):
                pass
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
        with workspace_lock(tmp_path, wait_s=5):
            pass
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_waiting_run_proceeds_when_the_holder_finishes(tmp_path):
    p = _holder(tmp_path)
    try:
        t0 = time.monotonic()
        subprocess.Popen(["sleep", "1"]).wait()
        p.terminate()
        with workspace_lock(tmp_path, wait_s=20):
            assert time.monotonic() - t0 < 20
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()
