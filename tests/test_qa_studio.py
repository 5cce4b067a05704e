"""QA against studio ground truth: faulty clips are caught, clean clips pass (issue 7's criterion).

Studio sessions with marker swaps, joint jumps and static clips injected; processing without the
body fit (QA's swap, jump and sync checks don't need it), then the verdicts are compared with
``truth/clips.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from circle_core import process as P

FAULTS = {"marker_swap", "joint_jump", "static"}


@pytest.fixture(scope="module")
def studio_qa(tmp_path_factory):
    from circle_core.studio import StudioConfig, run_studio

    root = tmp_path_factory.mktemp("qa_studio")
    raw = root / "raw"
    sessions = run_studio(raw, root / "scenes", StudioConfig(sessions=3, sequences=6, subjects=2, seed=11,
                                                            swap_rate=0.25, jump_rate=0.25, static_rate=0.15))
    verdicts, truth = {}, {}
    for s in sessions:
        out = root / "processed" / s.name
        calib = P.calibrate_session(s, out)
        clips = json.loads((s / "session.json").read_text())["clips"]
        for c in clips:
            P.sync_clip(s, c, out, calib)
        stats = {c: P.clip_qa_stats(out, c) for c in clips}
        res = P.qa_session(out, clips, stats, session_id=s.name)
        t = json.loads((s / "truth" / "clips.json").read_text())
        for c in clips:
            verdicts[(s.name, c)] = res["verdicts"][c]
            truth[(s.name, c)] = set(t[c]["faults"]) & FAULTS
    return verdicts, truth


def test_faulty_clips_are_caught_and_clean_clips_pass(studio_qa):
    verdicts, truth = studio_qa
    faulty = [k for k, f in truth.items() if f]
    clean = [k for k, f in truth.items() if not f]
    assert len(faulty) >= 8 and len(clean) >= 8, (len(faulty), len(clean))
    caught = [k for k in faulty if verdicts[k] != "pass"]
    flagged_clean = [k for k in clean if verdicts[k] != "pass"]
    recall = len(caught) / len(faulty)
    false_rate = len(flagged_clean) / len(clean)
    print(f"QA vs truth: recall {recall:.3f} ({len(caught)}/{len(faulty)}), clean flagged "
          f"{false_rate:.3f} ({len(flagged_clean)}/{len(clean)})")
    assert recall >= 0.95, [(k, truth[k], verdicts[k]) for k in faulty if verdicts[k] == "pass"]
    assert false_rate <= 0.02, flagged_clean


def test_swaps_are_discarded(studio_qa):
    verdicts, truth = studio_qa
    swapped = [k for k, f in truth.items() if "marker_swap" in f]
    assert swapped and all(verdicts[k] == "discard" for k in swapped)
