"""Evaluating trained models on a split's test sequences: generation, bodies, the paper's metrics.

For every test sequence each model generates a motion from the same inputs (start pose, goal,
scene; the Transformer models from the paper's initialization, GOAL autoregressively from the
start pose with the ground-truth goal pose). The generated pose states (canonical frame) go back
to the world and through the body model (local rotations -> axis-angle, pelvis -> ``trans``), so
the mesh, joints and root the metrics see are one consistent body; the ground truth goes through
the same body model from its captured parameters. Rows: one per model plus "ground_truth",
computed by the same metric code (``circle_core.evaluation.metrics``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from circle_core.errors import ConfigError
from circle_core.evaluation.metrics import (BodyMotion, MetricsConfig, SceneCollider, average_metrics,
                                            sequence_metrics)
from circle_core.models.config import SCENE_FEATURES
from circle_core.models.goal_mnet import GoalMNet, rollout
from circle_core.motion.representation import PELVIS, fk_joints, split_state
from circle_core.progress import ProgressFn, report
from circle_core.rotations import axis_angle_to_matrix, matrix_to_axis_angle, sixd_to_matrix
from circle_core.training.dataset import TrainingSet, build_training_set

logger = logging.getLogger(__name__)


@torch.no_grad()
def generate(loaded, ts: TrainingSet, ids: list[int], device: torch.device,
             batch_size: int = 16) -> dict[int, np.ndarray]:
    """Generated motions of sequences ``ids``: {i: (T_i, 201) pose states, canonical frame}."""
    from circle_core.training.batches import FrameStore

    model = loaded.model.to(device).eval()
    out: dict[int, np.ndarray] = {}
    lengths = ts.arrays["lengths"]
    if isinstance(model, GoalMNet):
        subset = np.asarray(loaded.meta["goal_vertex_subset"].cpu().numpy())
        store = FrameStore(ts, None, device, preload=False, goal_subset=subset)
        for s in range(0, len(ids), batch_size):
            chunk = ids[s:s + batch_size]
            x0, v0, ctx = store.goal_start(chunk)
            gen = rollout(model, x0, v0, ctx, int(lengths[chunk].max()), loaded.config.goal.max_rounds)
            for k, i in enumerate(chunk):
                out[i] = gen[k, :int(lengths[i])].cpu().numpy()
        return out
    kind = SCENE_FEATURES[loaded.name]
    feats = None
    if kind in ("bps", "pointnet2"):
        train_scenes = loaded.meta.get("train_scenes") if kind == "pointnet2" else None
        feats = ts.features(kind, train_scenes=train_scenes)
    store = FrameStore(ts, feats, device, preload=False)
    for s in range(0, len(ids), batch_size):
        chunk = ids[s:s + batch_size]
        batch = store.motion(chunk)
        pred = model(batch["init"], batch["mask"], batch["scene"])
        for k, i in enumerate(chunk):
            out[i] = pred[k, :int(lengths[i])].cpu().numpy()
    return out


@torch.no_grad()
def body_motion(body, shape: np.ndarray, root_orient: torch.Tensor, pose_body: torch.Tensor,
                trans: torch.Tensor) -> BodyMotion:
    """The body model's motion (full mesh) from its parameters; (T, ...) tensors, world frame."""
    out = body(torch.as_tensor(shape[None], dtype=torch.float32), root_orient.float(),
               pose_body.float(), trans.float())
    return BodyMotion(joints=out.joints.numpy().astype(np.float64),
                      vertices=out.vertices.numpy().astype(np.float64),
                      root_rotmat=axis_angle_to_matrix(root_orient.double()).numpy(),
                      root_translation=out.joints[:, PELVIS].numpy().astype(np.float64))


def ground_truth_motion(ts: TrainingSet, i: int, body) -> BodyMotion:
    """Sequence i's captured motion through the body model (world frame)."""
    sl = ts.frame_slice(i)
    b = ts.frames["body"]
    return body_motion(body, ts.arrays["shapes"][i], torch.as_tensor(b["root_orient"][sl]),
                       torch.as_tensor(b["pose_body"][sl]), torch.as_tensor(b["trans"][sl]))


def generated_motion(ts: TrainingSet, i: int, states: np.ndarray, body) -> BodyMotion:
    """Generated canonical pose states (T, 201) of sequence i -> its body motion in the world."""
    world = ts.canonical_frame(i).states_to_world(torch.as_tensor(states, dtype=torch.float64))
    parts = split_state(world)
    rot = sixd_to_matrix(parts.rot6d)                                          # (T, 22, 3, 3)
    aa = matrix_to_axis_angle(rot)                                             # (T, 22, 3)
    rest_pelvis = torch.as_tensor(ts.arrays["rest_joints"][i][PELVIS], dtype=torch.float64)
    return body_motion(body, ts.arrays["shapes"][i], aa[:, 0], aa[:, 1:],
                       parts.root_translation - rest_pelvis)


def evaluate_loaded(ts: TrainingSet, split: str, models: dict, device: torch.device,
                    progress: ProgressFn | None = None, config: MetricsConfig = MetricsConfig(),
                    ids: list[int] | None = None, body=None):
    """Metrics of loaded models on the split's test sequences.

    Args:
        ts: the training set; split: its split; models: {name: LoadedModel}.
        ids: sequences to evaluate (default: the split's test set).
    Returns:
        (rows, per_sequence, outputs): rows = [{"model", "split", metrics..., "n_sequences"}] with
        "ground_truth" first; per_sequence = {model: {sequence name: metrics}}; outputs =
        {model: {i: generated (T, 201) canonical states}}.
    """
    from circle_core.scenes import load_scene

    if body is None:
        from circle_core.body import load_body_model

        body = load_body_model(ts.body_model)
    ids = ts.split_indices(split, "test") if ids is None else list(ids)
    if not ids:
        raise ConfigError(None, f"split {split!r} has no test sequences", where="--split")
    outputs = {name: generate(m, ts, ids, device) for name, m in models.items()}
    colliders: dict[str, SceneCollider] = {}
    per_seq: dict[str, dict[str, dict]] = {"ground_truth": {}, **{n: {} for n in models}}
    rate = ts.config.target_rate_hz
    for k, i in enumerate(ids):
        report(progress, k, len(ids), "evaluate")
        scene = ts.scenes[i]
        if scene not in colliders:
            colliders[scene] = SceneCollider(load_scene(ts.scenes_dir / scene))
        wrist = int(ts.arrays["hand_joint"][i])
        gt = ground_truth_motion(ts, i, body)
        per_seq["ground_truth"][ts.names[i]] = sequence_metrics(gt, gt, colliders[scene], wrist, rate, config)
        for name in models:
            pred = generated_motion(ts, i, outputs[name][i], body)
            per_seq[name][ts.names[i]] = sequence_metrics(pred, gt, colliders[scene], wrist, rate, config)
    report(progress, len(ids), len(ids), "evaluate")
    rows = []
    for name, seqs in per_seq.items():
        rows.append({"model": name, "split": split, **average_metrics(list(seqs.values())),
                     "n_sequences": len(seqs), "data_hash": ts.data_hash[:16]})
    return rows, per_seq, outputs


def evaluate_models(dataset_dir: str | Path, split: str, checkpoints: dict[str, str | Path],
                    device: str | torch.device = "auto", progress: ProgressFn | None = None,
                    cache_dir: str | Path | None = None, scenes_dir: str | Path | None = None,
                    config: MetricsConfig = MetricsConfig()) -> list[dict]:
    """Tables 2/3 rows for trained checkpoints on a split's test sequences.

    Args:
        dataset_dir: the dataset (or studio) folder the models were trained on.
        split: "random" | "task" | "scene".
        checkpoints: {model name: checkpoint path}, e.g. {"bps": ".../checkpoint.pt", ...}.
    Returns:
        [{"model", "split", "success_rate", "dist_to_goal_cm", "collision_depth_cm",
        "foot_sliding_pct", "mvpe_cm", "mjpe_cm", "root_trans_err_cm", "joint_orn_err",
        "n_sequences", "data_hash"}], "ground_truth" first.
    """
    from circle_core.training.train import load_checkpoint, resolve_device

    dev = resolve_device(device)
    loaded = {name: load_checkpoint(path, dev) for name, path in checkpoints.items()}
    if not loaded:
        raise ConfigError(None, "no checkpoints to evaluate", where="checkpoints")
    data_cfgs = {name: m.config.data for name, m in loaded.items()}
    first = next(iter(data_cfgs.values()))
    if any(c != first for c in data_cfgs.values()):
        raise ConfigError(None, "the checkpoints were trained with different data configs "
                                f"({sorted(data_cfgs)}); evaluate them separately", where="checkpoints")
    ts = build_training_set(dataset_dir, first, cache_dir=cache_dir, scenes_dir=scenes_dir,
                            progress=progress)
    for name, m in loaded.items():
        if m.meta.get("data_hash") != ts.data_hash:
            logger.warning("%s was trained on other data (hash %s, now %s): its test set may differ",
                           name, str(m.meta.get("data_hash"))[:12], ts.data_hash[:12])
    rows, _, _ = evaluate_loaded(ts, split, loaded, dev, progress, config)
    return rows


def find_checkpoints(runs_dir: str | Path, split: str, which: str = "checkpoint.pt") -> dict[str, Path]:
    """{model: checkpoint} of the runs ``train_model`` left in ``<runs_dir>/<split>/<model>/``,
    in the table's order ("checkpoint.pt" = final weights, "best.pt" = lowest validation loss)."""
    from circle_core.models.config import MODELS

    order = ["no-scene", "goal", "bps", "pointnet2"]
    found = {m: Path(runs_dir) / split / m / which for m in order}
    return {m: p for m, p in found.items() if m in MODELS and p.exists()}


def write_previews(ts: TrainingSet, outputs: dict[int, np.ndarray], ids: list[int], out_dir: Path,
                   model: str) -> list[Path]:
    """Preview pictures (generated vs ground truth skeletons) of a few sequences; their paths."""
    from circle_core.training.preview import motion_preview

    paths = []
    for i in ids:
        if i not in outputs:
            continue
        sl = ts.frame_slice(i)
        gt = split_state(torch.as_tensor(np.array(ts.states[sl]))).joints.numpy()
        parts = split_state(torch.as_tensor(outputs[i], dtype=torch.float64))
        # the joints the metrics see: FK of the generated rotations and root (not the J channel)
        gen = fk_joints(sixd_to_matrix(parts.rot6d), parts.root_translation,
                        torch.as_tensor(ts.arrays["offsets"][i], dtype=torch.float64)).numpy()
        path = Path(out_dir) / f"preview_{model}_{i:05d}.png"
        motion_preview(gt, gen, ts.arrays["goals"][i], path,
                       title=f"{model}: {ts.names[i]} ({ts.scenes[i]})")
        paths.append(path)
    return paths


__all__ = ["generate", "body_motion", "ground_truth_motion", "generated_motion", "evaluate_loaded",
           "evaluate_models", "find_checkpoints", "write_previews"]
