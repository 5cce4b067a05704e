"""The processing stages on a small studio session, against the studio's ground truth.

Calls the stage functions in the flow's order (no Prefect, no Dask: those are covered by
tests/test_integration.py), so the numbers checked here are the pipeline's own.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from circle_core import process as P

RATE_HZ = 120.0


def run_stages(raw: Path, out: Path, config: P.ProcessConfig) -> dict:
    """calibrate -> sync -> fit -> QA over every clip of ``raw``; {stage: [ClipStatus]} plus the QA summary."""
    from circle_core.io.session import read_session

    session = read_session(raw / "session.json")
    clips = list(session.clips)
    cal = P.calibrate_session(raw, out)
    res = {"sync": [P.sync_clip(raw, c, out, cal, config) for c in clips]}
    if config.fit:
        res["subject"] = P.fit_subject_stage(out, clips, config)
        res["fit"] = [P.fit_clip_stage(out, c, config) for c in clips]
    stats = {c: P.clip_qa_stats(out, c) for c in clips}
    res["qa"] = P.qa_session(out, clips, stats, session_id=session.session_id)
    return res


@pytest.fixture(scope="module")
def raw_session(tmp_path_factory) -> Path:
    from circle_core.studio import StudioConfig, run_studio

    root = tmp_path_factory.mktemp("studio")
    (path,) = run_studio(root / "raw", root / "scenes", StudioConfig(sessions=1, sequences=2, seed=3))
    return path


@pytest.fixture(scope="module")
def truth(raw_session) -> dict:
    return json.loads((raw_session / "truth" / "clips.json").read_text())


@pytest.fixture(scope="module")
def synced(raw_session, tmp_path_factory):
    out = tmp_path_factory.mktemp("ws") / "processed" / "s000"
    return out, run_stages(raw_session, out, P.ProcessConfig(fit=False, preview=False))


def test_sync_offsets_match_truth_within_one_frame(synced, truth):
    out, res = synced
    assert [s.status for s in res["sync"]] == ["done"] * len(truth)
    for clip_id, t in truth.items():
        vr = json.loads((out / clip_id / "vr_data.json").read_text())
        err_ms = abs(vr["sync"]["offset_ms"] - t["offset_ms"])
        assert err_ms <= 1000.0 / RATE_HZ, (clip_id, vr["sync"]["offset_ms"], t["offset_ms"])
        meta = json.loads((out / clip_id / "meta.json").read_text())
        start, end = meta["bvh_trim_indices"]
        assert 0 <= start < end <= meta["raw_frames"] and meta["frames"] == end - start


def test_sync_only_rerun_skips_every_clip(synced, raw_session):
    out, _ = synced
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and p.name != "qa_report.html"}
    cal = P.calibrate_session(raw_session, out)
    again = [P.sync_clip(raw_session, c, out, cal, P.ProcessConfig(fit=False)) for c in sorted(
        p.name for p in out.iterdir() if p.is_dir())]
    assert {s.status for s in again} == {"skipped"}
    after = {p: p.stat().st_mtime_ns for p in before}
    assert after == before  # nothing rewritten


def test_corrupted_clip_is_quarantined_and_the_rest_land(raw_session, truth, tmp_path):
    raw = tmp_path / "raw" / raw_session.name
    shutil.copytree(raw_session, raw)
    bad = sorted(c for c in truth if truth[c]["kind"] == "reaching")[-1]
    bvh = raw / "mocap" / f"{bad}.bvh"
    data = bvh.read_bytes()
    bvh.write_bytes(data[: len(data) // 2 - 7])  # cut mid-line, as a crashed export would
    out = tmp_path / "ws" / "processed" / raw.name
    res = run_stages(raw, out, P.ProcessConfig(fit=False, preview=False))
    status = {s.clip_id: s.status for s in res["sync"]}
    assert status[bad] == "quarantined"
    assert all(v == "done" for c, v in status.items() if c != bad)
    q = json.loads((out / bad / "quarantine.json").read_text())
    assert q["stage"] == "sync" and bvh.name in json.dumps(q)
    assert res["qa"]["verdicts"][bad] == "discard"
    qa = json.loads((out / bad / "qa.json").read_text())
    assert qa["verdict"] == "discard" and qa["reasons"]
    for c in truth:
        if c != bad:
            assert (out / c / "vr_data.json").exists() and (out / c / "qa.json").exists()
            assert not (out / c / "quarantine.json").exists()
    # the dataset keeps the others, and lists the bad clip as discarded
    from circle_core.dataset import build_dataset

    rep = build_dataset(out.parent, tmp_path / "ws" / "dataset")
    rows = {r["clip_id"]: r for r in rep.rows}
    assert set(rows) == set(truth)
    assert rows[bad]["verdict"] == "discard" and not rows[bad]["in_dataset"]
    # a fixed file is picked up on the rerun (its input hash changed)
    bvh.write_bytes(data)
    res2 = run_stages(raw, out, P.ProcessConfig(fit=False, preview=False))
    status2 = {s.clip_id: s.status for s in res2["sync"]}
    assert status2[bad] == "done" and not (out / bad / "quarantine.json").exists()
    assert all(v == "skipped" for c, v in status2.items() if c != bad)


@pytest.mark.slow
def test_fitted_joints_match_truth_and_rerun_skips(raw_session, truth, tmp_path):
    out = tmp_path / "processed" / raw_session.name
    config = P.ProcessConfig(fit=True, preview=False)
    res = run_stages(raw_session, out, config)
    assert res["subject"]["status"] == "done"
    assert {s.status for s in res["fit"]} == {"done"}
    for clip_id in truth:
        meta = json.loads((out / clip_id / "meta.json").read_text())
        start, end = meta["bvh_trim_indices"]
        fitted = np.load(out / clip_id / "body.npz", allow_pickle=False)["joints"]       # scene frame
        true = np.load(raw_session / "truth" / f"{clip_id}.npz", allow_pickle=False)["joints"][start:end]
        assert fitted.shape == true.shape == (end - start, 22, 3)
        err_mm = 1000.0 * np.linalg.norm(fitted - true, axis=-1)
        assert err_mm.mean() < 15.0, (clip_id, err_mm.mean())
        assert np.percentile(err_mm, 95) < 30.0, (clip_id, np.percentile(err_mm, 95))
    files = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and p.name != "qa_report.html"}
    again = run_stages(raw_session, out, config)
    assert {s.status for s in again["sync"] + again["fit"]} == {"skipped"}
    assert again["subject"]["status"] == "skipped"
    changed = [p for p, t in files.items() if p.stat().st_mtime_ns != t and p.name != "qa.json"]
    assert changed == []
