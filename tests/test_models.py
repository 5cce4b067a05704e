"""circle_core.models + circle_core.training: configs, the Transformer and GOAL's MNet, the cached
training set, overfitting a handful of sequences, checkpoints, train_model and evaluate_models."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from circle_core.errors import ConfigError
from circle_core.features.pointnet2 import PointNet2Config
from circle_core.models.config import (DataConfig, GoalMNetConfig, LossConfig, OptimConfig, RunConfig,
                                       TransformerConfig, flatten_config)
from circle_core.models.goal_mnet import GoalMNet, LocalFrame, rollout, window_batch
from circle_core.models.losses import motion_loss
from circle_core.models.transformer import MotionTransformer
from circle_core.motion.representation import POSE_DIM, fk_joints, split_state
from circle_core.training.dataset import build_training_set, load_training_set
from circle_core.training.evaluate import evaluate_models, generate
from circle_core.training.synthetic import write_synthetic_studio
from circle_core.training.tracker import MemoryTracker, NullTracker, Tracker
from circle_core.training.train import (goal_sequences, goal_vertex_subset, load_checkpoint,
                                        motion_batch, train_model)

torch.set_num_threads(1)

TINY = RunConfig(
    data=DataConfig(scene_points=3000,
                    pointnet2=PointNet2Config(sa_centroids=(64, 32, 16, 8), sa_neighbours=8,
                                              points_per_block=128, batch_size=2, iterations=3,
                                              train_points_per_scene=4000)),
    transformer=TransformerConfig(d_model=64, n_heads=4, n_layers=4, ff_dim=128, dropout=0.0,
                                  bps_hidden=64),
    goal=GoalMNetConfig(num_vertices=24, hidden=(128, 64, 64, 128), resblock_hidden=32, dropout=0.0,
                        windows_per_sequence=4),
    optim=OptimConfig(epochs=3, batch_size=4, lr=1e-3, val_fraction=0.2),
    preview_sequences=1)


@pytest.fixture(scope="module")
def body():
    from circle_core.body import load_body_model

    return load_body_model("anny")


@pytest.fixture(scope="module")
def studio(tmp_path_factory, body):
    ws = tmp_path_factory.mktemp("models-ws")
    raw = write_synthetic_studio(ws, scene_ids=("kitchen", "bedroom"), clips_per_scene=5, body=body, seed=3)
    return ws, raw


@pytest.fixture(scope="module")
def trainset(studio, body):
    ws, raw = studio
    return build_training_set(raw, TINY.data, body=body, features=("bps",))


# --- configs ----------------------------------------------------------------------------------------

def test_run_config_defaults_are_the_papers_and_round_trip():
    cfg = RunConfig()
    assert cfg.optim.epochs == 1800 and cfg.optim.lr == 1e-4 and cfg.optim.weight_decay == 0.01
    assert cfg.optim.lr_decay == 0.3 and cfg.optim.lr_decay_every_epochs == 1000
    assert cfg.transformer.n_layers == 4 and cfg.transformer.scene_dim == 256
    assert cfg.data.target_rate_hz == 20.0 and cfg.data.max_frames == 240
    assert cfg.data.bps.num_cylinder_points == 1024 and cfg.data.bps.cylinder_radius_m == 0.6
    assert cfg.goal.past_frames == 5 and cfg.goal.future_frames == 10
    assert RunConfig.from_dict(cfg.to_dict()) == cfg
    assert RunConfig.from_dict(json.loads(json.dumps(TINY.to_dict()))) == TINY
    assert cfg.with_epochs(7).optim.epochs == 7
    flat = flatten_config(cfg.to_dict())
    assert flat["optim.lr"] == 1e-4 and flat["data.bps.cylinder_height_m"] == 2.0
    assert flat["data.pointnet2.sa_radii_m"] == "[0.1, 0.2, 0.4, 0.8]"
    with pytest.raises(ConfigError):
        RunConfig.from_dict({"optim": {"learning_rate": 1.0}})


# --- networks -------------------------------------------------------------------------------------

def test_untrained_residual_transformer_returns_the_initialization_and_ignores_padding():
    torch.manual_seed(0)
    net = MotionTransformer(TINY.transformer, scene="bps", max_frames=30, bps_points=10).eval()
    init = torch.randn(2, 12, POSE_DIM)
    scene = torch.randn(2, 12, 30)
    mask = torch.ones(2, 12, dtype=torch.bool)
    mask[1, 8:] = False
    out = net(init, mask, scene)
    assert torch.allclose(out, init, atol=1e-5)        # zero-initialised head: starts at the init
    torch.nn.init.normal_(net.head.weight, std=0.1)
    a = net(init, mask, scene)
    init2, scene2 = init.clone(), scene.clone()
    init2[1, 8:] = 99.0
    scene2[1, 8:] = -99.0
    b = net(init2, mask, scene2)
    assert torch.allclose(a[1, :8], b[1, :8], atol=1e-5)  # padded frames do not leak in
    assert torch.allclose(a[0], b[0], atol=1e-5)
    with pytest.raises(ConfigError):
        net(init, mask, None)
    with pytest.raises(ConfigError):
        net(torch.zeros(1, 31, POSE_DIM), torch.ones(1, 31, dtype=torch.bool), torch.zeros(1, 31, 30))


def test_motion_loss_is_zero_at_the_target_and_each_term_sees_its_part(trainset):
    batch = motion_batch(trainset, [0, 1], None, torch.device("cpu"))
    loss, parts = motion_loss(batch["target"], batch["target"], batch["mask"], batch["offsets"])
    assert float(loss) < 1e-5 and all(v < 1e-5 for v in parts.values())  # FK(R, p) == J
    moved = batch["target"].clone()
    moved[..., 0] += 0.1                                   # only the root translation channel
    _, parts = motion_loss(moved, batch["target"], batch["mask"], batch["offsets"])
    assert parts["trans"] == pytest.approx(0.1 / 3, rel=1e-4)
    assert parts["joint"] < 1e-6 and parts["rot"] < 1e-6
    assert parts["fk"] == pytest.approx(0.1 / 3, rel=1e-3)   # FK follows the predicted root
    w = LossConfig(w_trans=2.0, w_joint=0.0, w_rot=0.0, w_fk=0.0)
    loss, _ = motion_loss(moved, batch["target"], batch["mask"], batch["offsets"], w)
    assert float(loss) == pytest.approx(0.2 / 3, rel=1e-4)


def test_goal_local_frames_windows_and_rollout(trainset):
    subset = goal_vertex_subset(699, 24)
    states, verts, lengths, ctx = goal_sequences(trainset, [0, 1, 2], subset, torch.device("cpu"))
    frame = LocalFrame.of(split_state(states[:, 3]).joints)
    pts = torch.randn(3, 7, 3)
    assert torch.allclose(frame.points_out(frame.points_in(pts)), pts, atol=1e-5)
    r6 = split_state(states[:, 3]).rot6d
    assert torch.allclose(frame.rot6d(frame.rot6d(r6), inverse=True), r6, atol=1e-5)
    t = torch.tensor([0, 1, int(lengths[2]) - 2])
    past, past_v, fut, fut_v = window_batch(states, verts, lengths, t, 5, 10)
    assert past.shape == (3, 5, POSE_DIM) and fut.shape == (3, 10, POSE_DIM)
    assert torch.equal(past[0, 0], states[0, 0]) and torch.equal(past[0, 4], states[0, 0])  # clamped start
    assert torch.equal(fut[2, 1:], states[2, int(lengths[2]) - 1].expand(9, -1))             # held end
    net = GoalMNet(TINY.goal, goal_bps_points=ctx.goal_bps.shape[1])
    gen = rollout(net, states[:, 0], verts[:, 0], ctx, 23)
    assert gen.shape == (3, 23, POSE_DIM)
    assert torch.allclose(gen[:, 0], states[:, 0])
    capped = rollout(net, states[:, 0], verts[:, 0], ctx, 23, max_rounds=1)
    assert torch.equal(capped[:, 11:], capped[:, 10:11].expand(-1, 12, -1))  # held after one round
    assert len(goal_vertex_subset(699, 699)) == 699
    with pytest.raises(ConfigError):
        goal_vertex_subset(699, 700)


def test_frame_store_batches_the_same_with_and_without_preloading(trainset):
    from circle_core.training.batches import FrameStore

    feats = trainset.features("bps")
    subset = goal_vertex_subset(699, 24)
    lazy = FrameStore(trainset, feats, "cpu", preload=False, goal_subset=subset)
    held = FrameStore(trainset, feats, "cpu", preload=True, goal_subset=subset)  # the CUDA path's gathers
    ids = [3, 0, 7]
    a, b = lazy.motion(ids), held.motion(ids)
    for k in ("init", "target", "mask", "offsets", "scene"):
        assert torch.equal(a[k], b[k]), k
    n0 = int(trainset.arrays["lengths"][3])
    assert torch.equal(a["target"][0, :n0], torch.as_tensor(np.array(trainset.states[trainset.frame_slice(3)])))
    assert torch.all(a["target"][~a["mask"]] == 0) and a["scene"].shape[-1] == (699 + 1024) * 3
    t = np.array([0, 5, int(trainset.arrays["lengths"][7]) - 1])
    wa, wb = lazy.goal_windows(ids, t, 5, 10), held.goal_windows(ids, t, 5, 10)
    for x, y in zip(wa[:4], wb[:4]):
        assert torch.equal(x, y)
    assert torch.equal(wa[2][2], wa[0][2, -1].expand(10, -1))     # the end holds
    states, verts, lengths, ctx = goal_sequences(trainset, ids, subset, torch.device("cpu"))
    assert torch.equal(ctx.goal_verts, wa[4].goal_verts) and torch.equal(states[:, 0], held.goal_start(ids)[0])


# --- the training set ------------------------------------------------------------------------------

def test_training_set_contents_cache_and_consistency(studio, trainset, body):
    ws, raw = studio
    ts = trainset
    assert len(ts) == 10                                         # the transition clip is left out
    assert all(not n.endswith("transition_000") for n in ts.names)
    assert sorted(set(ts.scenes)) == ["bedroom", "kitchen"]
    for split in ("random", "task", "scene"):
        parts = ts.splits[split]
        assert sorted(parts["train"] + parts["test"]) == list(range(10))
    lengths = ts.arrays["lengths"]
    assert np.all(lengths <= 240) and np.all(lengths >= 20)      # 1.2-2.6 s at 20 FPS
    assert ts.states.shape == ts.init.shape == (int(lengths.sum()), POSE_DIM)
    hands = ts.arrays["hand_joint"]
    assert set(hands.tolist()) == {20, 21}                        # every 4th clip is left-handed
    bps = ts.features("bps")
    assert bps.shape == (int(lengths.sum()), 699 + 1024, 3) and bps.dtype == np.float16
    for i in range(3):
        sl = ts.frame_slice(i)
        gt, init = split_state(torch.as_tensor(np.array(ts.states[sl]))), split_state(torch.as_tensor(np.array(ts.init[sl])))
        off = torch.as_tensor(ts.arrays["offsets"][i])
        assert torch.allclose(fk_joints(gt.rotmats(), gt.root_translation, off), gt.joints, atol=1e-4)
        assert abs(float(gt.root_translation[0, 0])) < 1e-5 and abs(float(gt.root_translation[0, 2])) < 1e-5
        goal = torch.as_tensor(ts.arrays["goals"][i])
        assert torch.allclose(init.joints[-1, int(hands[i])], goal, atol=1e-4)   # init reaches g
        assert torch.allclose(gt.joints[-1, int(hands[i])], goal, atol=1e-4)     # synthetic: GT ends on g
        assert torch.equal(torch.as_tensor(np.array(ts.init[sl][0])), torch.as_tensor(np.array(ts.states[sl][0])))
    # cached: a second build reopens the same folder without rewriting it
    stamp = (ts.root / "states.npy").stat().st_mtime_ns
    again = build_training_set(raw, TINY.data, body=body)
    assert again.root == ts.root and (again.root / "states.npy").stat().st_mtime_ns == stamp
    # another config is another cache entry
    other = dataclasses.replace(TINY.data, target_rate_hz=10.0)
    ts10 = build_training_set(raw, other, body=body)
    assert ts10.root != ts.root and ts10.arrays["lengths"].sum() < lengths.sum()
    assert load_training_set(ts.root).names == ts.names


def test_a_dataset_folder_in_the_design_layout_is_read_like_the_studio(studio, trainset, tmp_path, body):
    """manifest.parquet + <seq>/<seq>.npz + vr_data.json + splits/*.json: only reaching rows with
    an accepted verdict, AMASS ``poses`` and the legacy ``mocap_framerate`` understood."""
    from circle_core.atomic import load_npz, write_json, write_npz
    from circle_core.dataset.assemble import MANIFEST_COLUMNS, write_manifest

    ws, raw = studio
    dataset = tmp_path / "dataset"
    rows, names = [], []
    clips = [p for p in sorted((raw / "synth00" / "truth").glob("*.npz")) if not p.stem.startswith("transition")]
    for k, path in enumerate(clips[:6]):
        z = load_npz(path)
        name = f"{path.stem}.seq"
        meta = json.loads((raw / "synth00" / "vr" / f"{path.stem}.json").read_text())
        arrays = {"trans": z["trans"], "betas": z["shape"], "body_model": np.array("anny")}
        if k % 2:   # AMASS layout, legacy rate key
            arrays["poses"] = np.concatenate([z["root_orient"], z["pose_body"],
                                              np.zeros((len(z["trans"]), 99), np.float32)], axis=1)
            arrays["mocap_framerate"] = np.array(120.0)
        else:
            arrays.update(root_orient=z["root_orient"], pose_body=z["pose_body"],
                          mocap_frame_rate=np.array(120.0))
        write_npz(dataset / name / f"{name}.npz", **arrays)
        write_json(dataset / name / "vr_data.json", {"bvh_trim_indices": [0, len(z["trans"])],
                                                    "target_bone": "LeftHand" if meta["hand"] == "left" else "RightHand",
                                                    "goal": meta["goal"], "data": []})
        verdict = "discard" if k == 1 else "pass"
        rows.append({c: None for c in MANIFEST_COLUMNS} | {
            "clip_id": path.stem, "session_id": "s0", "subject_id": "p0", "scene": meta["scene"],
            "task": meta["task"], "kind": "reaching", "hand": meta["hand"], "frames": len(z["trans"]),
            "minutes": 0.1, "verdict": verdict, "reasons": "[]", "sequence_name": name,
            "in_dataset": verdict != "discard", "content_hash": "h", "input_hash": "", "body_model": "anny",
            "source": ""})
        names.append(name)
    write_manifest(dataset, rows)
    for split in ("random", "task", "scene"):
        write_json(dataset / "splits" / f"{split}.json", {"train": names[:-1], "test": names[-1:]})
    (tmp_path / "scenes").symlink_to(ws / "scenes")
    ts = build_training_set(dataset, TINY.data, body=body, cache_dir=tmp_path / "cache")
    assert ts.source_kind == "dataset" and len(ts) == len(names) - 1 and names[1] not in ts.names
    assert ts.splits["random"]["test"] == [ts.names.index(names[-1])]
    # the same motion as through the studio reader
    for n in ts.names:
        j = ts.names.index(n)
        i = trainset.names.index("synth00." + n.removesuffix(".seq"))
        assert np.allclose(np.array(ts.states[ts.frame_slice(j)]), np.array(trainset.states[trainset.frame_slice(i)]),
                           atol=1e-5)
        assert ts.arrays["hand_joint"][j] == trainset.arrays["hand_joint"][i]


# --- overfitting, checkpoints ----------------------------------------------------------------------

def _overfit(raw, trainset, tmp_path, model: str, epochs: int, **optim):
    cfg = dataclasses.replace(TINY, optim=dataclasses.replace(TINY.optim, epochs=epochs, val_fraction=0.0,
                                                               **optim), evaluate_after=False)
    # a handful of sequences: restrict the random split's training part to four of them
    ts = dataclasses.replace(trainset, splits={"random": {"train": [0, 1, 2, 3], "test": [4]}})
    tracker = MemoryTracker()
    res = train_model(raw, model, "random", cfg, tracker, out_dir=tmp_path / model, device="cpu",
                      training_set=ts)
    return ts, res, tracker


def test_transformer_overfits_a_handful_of_sequences_and_its_checkpoint_reproduces_it(studio, trainset, tmp_path):
    ws, raw = studio
    ts, res, tracker = _overfit(raw, trainset, tmp_path, "bps", epochs=100, lr=3e-3, batch_size=4)
    losses = tracker.history("train_loss")
    assert len(losses) == 100 and [s for s, _ in tracker.metrics[:3]] == [1, 2, 3]
    assert losses[-1] < 0.35 * losses[0], (losses[0], losses[-1])
    # joints of the generated motions close in on the ground truth of the training sequences
    loaded = load_checkpoint(res.checkpoint)
    out = generate(loaded, ts, [0, 1, 2, 3], torch.device("cpu"))
    err_gen, err_init = [], []
    for i in range(4):
        sl = ts.frame_slice(i)
        gt = split_state(torch.as_tensor(np.array(ts.states[sl]))).joints
        err_gen.append(float((split_state(torch.as_tensor(out[i])).joints - gt).norm(dim=-1).mean()))
        err_init.append(float((split_state(torch.as_tensor(np.array(ts.init[sl]))).joints - gt).norm(dim=-1).mean()))
    assert np.mean(err_gen) < 0.5 * np.mean(err_init), (err_gen, err_init)
    # the reloaded checkpoint is the trained model: same outputs, self-described
    payload = torch.load(res.checkpoint, weights_only=True)
    assert payload["model"] == "bps" and payload["epoch"] == 100 and payload["step"] > 0
    assert payload["data_hash"] == ts.data_hash and RunConfig.from_dict(payload["run_config"]).optim.epochs == 100
    again = generate(load_checkpoint(res.checkpoint), ts, [0, 1, 2, 3], torch.device("cpu"))
    assert all(np.array_equal(out[i], again[i]) for i in range(4))


def test_goal_mnet_overfits_its_windows(studio, trainset, tmp_path):
    ws, raw = studio
    ts, res, tracker = _overfit(raw, trainset, tmp_path, "goal", epochs=60, lr=1e-3, batch_size=8)
    losses = tracker.history("train_loss")
    assert losses[-1] < 0.6 * losses[0], (losses[0], losses[-1])  # measured 0.40
    loaded = load_checkpoint(res.checkpoint)
    a = generate(loaded, ts, [0, 1], torch.device("cpu"))
    b = generate(load_checkpoint(res.checkpoint), ts, [0, 1], torch.device("cpu"))
    assert all(np.array_equal(a[i], b[i]) for i in (0, 1))
    assert a[0].shape == (int(ts.arrays["lengths"][0]), POSE_DIM)


# --- the public API ---------------------------------------------------------------------------------

def test_train_model_logs_everything_and_evaluate_models_fills_the_table(studio, trainset, tmp_path):
    ws, raw = studio
    assert isinstance(MemoryTracker(), Tracker) and isinstance(NullTracker(), Tracker)
    checkpoints = {}
    for model in ("bps", "no-scene", "goal", "pointnet2"):
        tracker = MemoryTracker()
        # the paper's metrics at the end of training: checked on one model (evaluation is the slow part)
        cfg = TINY if model == "bps" else dataclasses.replace(TINY, evaluate_after=False)
        res = train_model(raw, model, "random", cfg, tracker, out_dir=tmp_path / model, device="cpu")
        checkpoints[model] = res.checkpoint
        assert tracker.params["optim.epochs"] == 3 and tracker.params["model"] == model
        assert tracker.tags["model"] == model and tracker.tags["split"] == "random"
        assert [s for s, m in tracker.metrics if "train_loss" in m] == [1, 2, 3]
        assert any("val_loss" in m for _, m in tracker.metrics)
        logged = {p.name for p, _ in tracker.artifacts}
        assert {"checkpoint.pt", "history.json"} <= logged
        assert res.best_checkpoint.exists() and res.metrics["epochs"] == 3
        if model == "bps":
            finals = [m for s, m in tracker.metrics if s is None][0]
            assert set(finals) >= {"test_success_rate", "test_collision_depth_cm", "test_mvpe_cm"}
            assert {"metrics_table.md", "metrics.json"} <= logged
            assert any(n.startswith("preview_") and n.endswith(".png") for n in logged)
            assert "Ground truth" in (tmp_path / model / "metrics_table.md").read_text()
    rows = evaluate_models(raw, "random", checkpoints, device="cpu")
    assert [r["model"] for r in rows] == ["ground_truth", "bps", "no-scene", "goal", "pointnet2"]
    keys = {"model", "split", "success_rate", "dist_to_goal_cm", "collision_depth_cm", "foot_sliding_pct",
            "mvpe_cm", "mjpe_cm", "root_trans_err_cm", "joint_orn_err"}
    assert all(keys <= set(r) for r in rows)
    gt = rows[0]
    assert gt["success_rate"] == 100.0 and gt["mvpe_cm"] == 0.0 and gt["joint_orn_err"] == 0.0
    assert all(r["n_sequences"] == gt["n_sequences"] > 0 for r in rows)
    # the pointnet2 run trained its segmenter on the split's training scenes and says so
    pn2 = torch.load(checkpoints["pointnet2"], weights_only=True)
    assert pn2["train_scenes"] == sorted({trainset.scenes[i] for i in trainset.splits["random"]["train"]})
    with pytest.raises(ConfigError):
        train_model(raw, "gpt", "random", TINY, None, out_dir=tmp_path / "x")
