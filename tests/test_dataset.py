"""Dataset assembly: idempotent rebuilds, stable splits, Table 1 totals, release import."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from circle_core.atomic import write_json, write_npz
from circle_core.dataset import build_dataset, import_release, read_manifest, table1

SCENES = ["bathroom", "kitchen", "media_room", "clothes_closet", "bedroom"]


def make_session(root: Path, session: str, n: int, seed: int, discard_every: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for i in range(n):
        clip = f"c{i:03d}"
        d = root / session / clip
        d.mkdir(parents=True)
        kind = "reaching" if i % 3 else "transition"
        scene = SCENES[i % len(SCENES)]
        frames = int(rng.integers(300, 1200))
        write_npz(d / "body.npz", trans=rng.normal(size=(frames, 3)).astype(np.float32))
        write_json(d / "vr_data.json", {"bvh_trim_indices": [0, frames], "goal": [0, 1, 0], "data": []})
        (d / "clip.bvh").write_text(f"HIERARCHY fake {session} {clip}\n")
        verdict = "discard" if discard_every and i % discard_every == 0 else "pass"
        write_json(d / "meta.json", {
            "clip_id": clip, "session_id": session, "subject_id": "s1", "scene": scene,
            "task": f"{scene}.{i % 4}", "kind": kind, "hand": "right", "goal": [0.1, 1.0, -0.2],
            "frames": frames, "rate_hz": 120.0, "input_hash": f"h{i}",
            "outputs": {"body": "body.npz", "vr_data": "vr_data.json", "bvh": "clip.bvh"}})
        write_json(d / "qa.json", {"clip_id": clip, "verdict": verdict,
                                   "reasons": ["marker_swap"] if verdict == "discard" else [], "checks": {}})


def test_rebuild_is_idempotent_and_a_new_session_adds_exactly_its_rows(tmp_path):
    processed, ds = tmp_path / "processed", tmp_path / "dataset"
    make_session(processed, "s001", 30, seed=1, discard_every=7)
    r1 = build_dataset(processed, ds)
    assert len(r1.rows) == 30 and len(r1.added) == 30
    manifest1 = (ds / "manifest.parquet").read_bytes()
    splits1 = {s: json.loads((ds / "splits" / f"{s}.json").read_text()) for s in ("random", "task", "scene")}

    r2 = build_dataset(processed, ds)
    assert r2.added == [] and r2.updated == [] and len(r2.unchanged) == 30
    assert (ds / "manifest.parquet").read_bytes() == manifest1

    make_session(processed, "s002", 12, seed=2)
    r3 = build_dataset(processed, ds)
    assert len(r3.added) == 12 and all(".s002." in n for n in r3.added)
    rows = read_manifest(ds)
    assert len(rows) == 42
    assert len({(r["session_id"], r["clip_id"]) for r in rows}) == 42  # no duplicates
    for s in ("random", "task", "scene"):
        new = json.loads((ds / "splits" / f"{s}.json").read_text())
        for part in ("train", "test"):
            old = set(splits1[s][part])
            assert old <= set(new[part]), f"{s}/{part}: an old sequence moved"


def test_discarded_clips_stay_in_the_manifest_but_out_of_the_dataset(tmp_path):
    processed, ds = tmp_path / "processed", tmp_path / "dataset"
    make_session(processed, "s001", 15, seed=3, discard_every=5)
    build_dataset(processed, ds)
    rows = read_manifest(ds)
    discarded = [r for r in rows if r["verdict"] == "discard"]
    assert len(discarded) == 3
    for r in rows:
        folder = ds / r["sequence_name"]
        assert folder.exists() == r["in_dataset"]
        if r["in_dataset"]:
            name = r["sequence_name"]
            assert {p.name for p in folder.iterdir()} == {f"{name}.npz", f"{name}.bvh", "vr_data.json",
                                                           "qa.json"}
    # a later QA change that discards a clip removes its folder on the next build
    meta_dir = processed / "s001" / "c001"
    qa = json.loads((meta_dir / "qa.json").read_text())
    qa["verdict"] = "discard"
    write_json(meta_dir / "qa.json", qa)
    rep = build_dataset(processed, ds)
    assert len(rep.updated) == 1
    row = next(r for r in read_manifest(ds) if r["clip_id"] == "c001")
    assert not (ds / row["sequence_name"]).exists()


def test_stats_totals_equal_the_manifest_and_splits_partition_reaching(tmp_path):
    processed, ds = tmp_path / "processed", tmp_path / "dataset"
    make_session(processed, "s001", 40, seed=4, discard_every=9)
    build_dataset(processed, ds)
    rows = [r for r in read_manifest(ds) if r["in_dataset"]]
    t = table1(rows)["total"]
    assert t["T_frames"] + t["R_frames"] == sum(r["frames"] for r in rows)
    stats = (ds / "stats.md").read_text()
    assert f"{sum(r['frames'] for r in rows)} frames" in stats
    assert f"{sum(r['minutes'] for r in rows):.4f} minutes" in stats
    reaching = {r["sequence_name"] for r in rows if r["kind"] == "reaching"}
    for s in ("random", "task", "scene"):
        sp = json.loads((ds / "splits" / f"{s}.json").read_text())
        train, test = set(sp["train"]), set(sp["test"])
        assert not (train & test)
        assert train | test == reaching
    scene_split = json.loads((ds / "splits" / "scene.json").read_text())
    test_scenes = {n.split(".")[0] for n in scene_split["test"]}
    assert test_scenes <= {"media_room", "clothes_closet"}
    task_split = json.loads((ds / "splits" / "task.json").read_text())
    task_of = {r["sequence_name"]: r["task"] for r in rows}
    assert not ({task_of[n] for n in task_split["train"]} & {task_of[n] for n in task_split["test"]})


def test_random_split_is_about_85_15():
    from circle_core.dataset.splits import SplitConfig, make_splits

    rows = [{"sequence_name": f"kitchen.{i % 20}.s.reaching.c{i}", "task": f"kitchen.{i % 20}",
             "scene": "kitchen"} for i in range(4000)]
    sp = make_splits(rows, SplitConfig(seed=0))["random"]
    assert 0.13 < len(sp["test"]) / 4000 < 0.17


def make_release(root: Path, n: int) -> None:
    for i in range(n):
        name = f"kitchen.{i % 3}.{i}.reaching.{1000 + i}"
        d = root / name
        d.mkdir(parents=True)
        (d / f"{name}.bvh").write_text("HIERARCHY\n")
        np.savez(d / f"{name}.npz", trans=np.zeros((50 + i, 3)), poses=np.zeros((50 + i, 165)),
                 betas=np.zeros(16), gender=np.array("male"), mocap_framerate=np.array(120.0))
        (d / "vr_data.json").write_text(json.dumps({"bvh_trim_indices": [0, 50 + i], "target_bone": "RightHand",
                                                    "goal": [1.0, 0.5, -1.0], "data": []}))


def test_import_release_layout(tmp_path):
    src, ds = tmp_path / "release", tmp_path / "dataset"
    make_release(src, 6)
    rows = import_release(src, ds)
    assert len(rows) == 6
    assert {r["scene"] for r in rows} == {"kitchen"}
    assert {r["task"] for r in rows} == {"kitchen.0", "kitchen.1", "kitchen.2"}
    assert all((ds / r["sequence_name"] / "vr_data.json").exists() for r in rows)
    before = (ds / "manifest.parquet").read_bytes()
    import_release(src, ds)
    assert (ds / "manifest.parquet").read_bytes() == before
    with np.load(ds / rows[0]["sequence_name"] / f"{rows[0]['sequence_name']}.npz", allow_pickle=False) as z:
        assert float(z["mocap_frame_rate"]) == 120.0  # legacy key normalised


def test_import_rejects_a_folder_missing_its_npz(tmp_path):
    from circle_core.errors import SchemaError

    src = tmp_path / "release"
    make_release(src, 2)
    next(src.glob("*/*.npz")).unlink()
    with pytest.raises(SchemaError, match="exactly one"):
        import_release(src, tmp_path / "dataset")
