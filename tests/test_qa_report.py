"""The QA report opens in headless Chromium without errors (a screenshot is taken and looked at)."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from circle_core.qa_report import ClipReport, write_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _report(tmp_path):
    rng = np.random.default_rng(0)
    clips = []
    for i, verdict in enumerate(["pass", "inspect", "discard"]):
        acc = np.abs(rng.normal(10, 3, 600))
        if verdict == "inspect":
            acc[300] = 900
        lags = np.arange(-500, 501, 1000 / 120)
        clips.append(ClipReport(
            clip_id=f"c{i:03d}", kind="reaching", verdict=verdict,
            reasons=[] if verdict == "pass" else [f"{verdict} reason <script>alert(1)</script>"],
            checks={"max_acc_m_s2": float(acc.max()), "thresholds": {"max_acc_m_s2": 150.0}},
            acc_profile=acc, angvel_profile=np.abs(rng.normal(3, 1, 600)), sync_lags_ms=lags,
            sync_curve=np.exp(-((lags - 120) / 60) ** 2), sync_offset_ms=120.0,
            fit_error_mm=np.abs(rng.normal(3, 0.5, 600))))
    return write_report(tmp_path / "qa_report.html", "s001", clips, {"clips": 3})


def test_report_lists_every_clip_and_escapes_reasons(tmp_path):
    text = _report(tmp_path).read_text()
    for cid in ("c000", "c001", "c002"):
        assert f'id="{cid}"' in text
    assert "<script>" not in text and "&lt;script&gt;" in text
    assert text.count("data:image/png;base64,") == 3


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (make test installs it)")
def test_report_opens_in_headless_chromium(tmp_path):
    path = _report(tmp_path)
    shot = tmp_path / "shot.png"
    res = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,900",
         "--enable-logging=stderr", "--v=0", f"--screenshot={shot}", path.as_uri()],
        capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Uncaught" not in res.stderr and "ERR_FILE_NOT_FOUND" not in res.stderr
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[0] > 500 and img.shape[1] > 1000
    # not a blank page: text, table borders and plots make many distinct colours and dark pixels
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    assert (img.mean(axis=2) < 128).mean() > 0.005
