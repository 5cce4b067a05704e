"""Training the four reaching-motion models (paper 5.1) on CPU or CUDA, with any tracker.

``train_model(dataset_dir, model, split, config, tracker, out_dir)``:

1. builds (or loads from cache) the training set and the scene features the model needs;
2. holds out ``val_fraction`` of the split's training sequences for a validation loss;
3. trains with AdamW (weight decay 0.01, lr 1e-4 x 0.3 every 1000 epochs: paper 5.1), the
   Transformer models on whole sequences with the paper's L1 loss, GOAL's MNet on teacher-forced
   10-frame windows;
4. logs the flattened config as params, per-epoch train/val losses, then the paper's metrics on the
   split's test sequences, the metrics table and preview pictures as artifacts;
5. writes self-describing checkpoints (model config + run config + step + data hash + weights),
   loadable with ``torch.load(weights_only=True)`` by :func:`load_checkpoint`.

Models: "bps" (Ours, BPS), "pointnet2" (Ours, PointNet++), "no-scene" (NO-SCENE), "goal" (GOAL).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from circle_core.atomic import atomic_path, write_json, write_text
from circle_core.errors import ConfigError, InputError
from circle_core.models.config import SCENE_FEATURES, RunConfig, check_model_name, flatten_config
from circle_core.models.goal_mnet import GoalContext, GoalMNet, build_input, decode, local_targets, mnet_loss
from circle_core.models.losses import motion_loss
from circle_core.models.transformer import MotionTransformer
from circle_core.progress import ProgressFn, report
from circle_core.training.batches import FrameStore
from circle_core.training.dataset import TrainingSet, build_training_set
from circle_core.training.tracker import NullTracker, Tracker

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "circle.motion-checkpoint/1"


@dataclass
class TrainResult:
    """Outcome of a run.

    Attributes:
        checkpoint: the final checkpoint; best_checkpoint: the lowest validation loss one (the
        final one when there is no validation set); metrics: final losses and, with
        ``evaluate_after``, the paper's metrics on the test split ("test_success_rate", ...);
        history: one dict of losses per epoch.
    """

    checkpoint: Path
    metrics: dict[str, float]
    best_checkpoint: Path | None = None
    history: list[dict] = field(default_factory=list)
    out_dir: Path | None = None


@dataclass
class LoadedModel:
    """A checkpoint brought back: the network (eval mode), its name, run config and metadata."""

    model: nn.Module
    name: str
    config: RunConfig
    meta: dict


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    d = torch.device(device)
    if d.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(None, "CUDA was asked for but torch sees no GPU", where="--device")
    return d


# --- batches ---------------------------------------------------------------------------------------

def goal_vertex_subset(n_total: int, n: int) -> np.ndarray:
    """Evenly spread positions among the K sampled vertices for GOAL's ``num_vertices``."""
    if not 1 <= n <= n_total:
        raise ConfigError(None, f"goal.num_vertices must be in [1, {n_total}], not {n}",
                          where="GoalMNetConfig.num_vertices")
    return np.unique(np.linspace(0, n_total - 1, n).round().astype(np.int64))


def motion_batch(ts: TrainingSet, ids, scene_features: np.ndarray | None,
                 device: torch.device) -> dict[str, torch.Tensor]:
    """Padded tensors of sequences ``ids``: init / target (B, T, 201), mask (B, T), offsets
    (B, 22, 3), scene (B, T, D) or None; T = the longest of the batch (``FrameStore.motion``)."""
    return FrameStore(ts, scene_features, device, preload=False).motion(ids)


def goal_sequences(ts: TrainingSet, ids, subset: np.ndarray, device: torch.device
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, GoalContext]:
    """Padded ground truth for GOAL: states (B, T, 201), vertices (B, T, Kg, 3), lengths (B,) and
    the context (goal pose = the ground-truth final pose, paper footnote 1)."""
    store = FrameStore(ts, None, device, preload=False, goal_subset=subset)
    ids = np.asarray(ids, dtype=np.int64)
    rows, valid = store._padded_rows(ids)
    keep = torch.as_tensor(valid, device=store.device).float()
    states = store._gather(store.states, rows) * keep[..., None]
    verts = store._gather(store.verts, rows) * keep[..., None, None]
    return states, verts, torch.as_tensor(store.lengths[ids], device=store.device), store.goal_context(ids)


# --- models -------------------------------------------------------------------------------------------

def build_network(name: str, cfg: RunConfig, bps_points: int, goal_bps_points: int,
                  max_frames: int) -> nn.Module:
    check_model_name(name)
    if name == "goal":
        return GoalMNet(cfg.goal, goal_bps_points)
    scene = SCENE_FEATURES[name]
    return MotionTransformer(cfg.transformer, scene=scene, max_frames=max_frames, bps_points=bps_points)


def _feature_stats(features: np.ndarray, frame_ids: np.ndarray, max_frames: int = 20000,
                   seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(frame_ids, min(len(frame_ids), max_frames), replace=False))
    x = np.asarray(features[pick], dtype=np.float64).reshape(len(pick), -1)
    return torch.as_tensor(x.mean(0), dtype=torch.float32), torch.as_tensor(x.std(0), dtype=torch.float32)


def _frames_of(ts: TrainingSet, ids) -> np.ndarray:
    return np.concatenate([np.arange(ts.frame_slice(i).start, ts.frame_slice(i).stop) for i in ids])


# --- checkpoints -----------------------------------------------------------------------------------------

def save_checkpoint(path: Path, model: nn.Module, name: str, cfg: RunConfig, ts: TrainingSet,
                    split: str, epoch: int, step: int, extra: dict) -> Path:
    """A self-describing checkpoint (atomic write)."""
    payload = {
        "format": CHECKPOINT_FORMAT, "model": name, "split": split, "epoch": int(epoch),
        "step": int(step), "run_config": cfg.to_dict(), "data_hash": ts.data_hash,
        "training_set_key": ts.key, "source_kind": ts.source_kind, "body_model": ts.body_model,
        "constants": {h: c.local_rotmats.detach().cpu().float() for h, c in ts.constants.items()},
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra,
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> LoadedModel:
    """Rebuild a model from its checkpoint (no pickled code: ``weights_only=True``)."""
    path = Path(path)
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except (OSError, RuntimeError, EOFError) as e:
        raise InputError(path, f"unreadable checkpoint ({e})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, f"not a motion checkpoint (expected format {CHECKPOINT_FORMAT!r})")
    cfg = RunConfig.from_dict(payload["run_config"])
    model = build_network(payload["model"], cfg, int(payload["bps_points"]),
                          int(payload["goal_bps_points"]), int(payload["max_frames"]))
    model.load_state_dict(payload["state_dict"])
    model.to(device).eval()
    meta = {k: v for k, v in payload.items() if k not in ("state_dict", "run_config")}
    return LoadedModel(model, payload["model"], cfg, meta)


# --- training -------------------------------------------------------------------------------------------

def _transformer_epoch(model, store: FrameStore, ids, cfg: RunConfig, opt, rng, train: bool) -> dict:
    model.train(train)
    order = rng.permutation(ids) if train else np.asarray(ids)
    sums, n = {}, 0
    for s in range(0, len(order), cfg.optim.batch_size):
        chunk = order[s:s + cfg.optim.batch_size]
        batch = store.motion(chunk)
        with torch.set_grad_enabled(train):
            pred = model(batch["init"], batch["mask"], batch["scene"])
            loss, parts = motion_loss(pred, batch["target"], batch["mask"], batch["offsets"], cfg.loss)
        if train:
            _optimiser_step(model, opt, loss, cfg)
        _accumulate(sums, loss, parts, len(chunk))
        n += len(chunk)
    return {k: v / max(n, 1) for k, v in sums.items()}


def _optimiser_step(model, opt, loss, cfg: RunConfig) -> None:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.optim.grad_clip > 0:
        nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
    opt.step()


def _accumulate(sums: dict, loss, parts: dict, count: int) -> None:
    """Sample-weighted running sums of the loss and its parts."""
    for k, v in {"loss": float(loss.detach()), **parts}.items():
        sums[k] = sums.get(k, 0.0) + v * count


def _goal_epoch(model, store: FrameStore, ids, cfg: RunConfig, opt, rng, train: bool) -> dict:
    model.train(train)
    gcfg = cfg.goal
    ids = np.asarray(ids, dtype=np.int64)
    seq = np.repeat(ids, gcfg.windows_per_sequence)                      # windows of every sequence
    t = (rng.random(len(seq)) * np.maximum(store.lengths[seq] - 1, 1)).astype(np.int64)
    order = rng.permutation(len(seq)) if train else np.arange(len(seq))
    sums, n = {}, 0
    for s in range(0, len(order), cfg.optim.batch_size):
        chunk = order[s:s + cfg.optim.batch_size]
        if train and len(chunk) < 2:
            continue  # BatchNorm needs two samples
        past_s, past_v, fut_s, fut_v, ctx = store.goal_windows(seq[chunk], t[chunk], gcfg.past_frames,
                                                               gcfg.future_frames)
        with torch.set_grad_enabled(train):
            x, frame = build_input(past_s, past_v, ctx)
            pred = decode(model(x), past_s[:, -1], past_v[:, -1], ctx.hand, frame)
            target = local_targets(fut_s, fut_v, ctx.hand, frame)
            loss, parts = mnet_loss(pred, target, frame.points_in(past_v[:, -1]),
                                    frame.points_in(ctx.goal[:, None])[:, 0], cfg.loss)
        if train:
            _optimiser_step(model, opt, loss, cfg)
        _accumulate(sums, loss, parts, len(chunk))
        n += len(chunk)
    return {k: v / max(n, 1) for k, v in sums.items()}


def _split_val(ids: list[int], fraction: float, seed: int) -> tuple[list[int], list[int]]:
    ids = sorted(ids)
    n_val = int(round(len(ids) * fraction))
    if n_val == 0 or len(ids) - n_val < 1:
        return ids, []
    rng = np.random.default_rng(seed)
    val = set(rng.choice(ids, n_val, replace=False).tolist())
    return [i for i in ids if i not in val], sorted(val)


def train_scenes_of(ts: TrainingSet, split: str) -> list[str]:
    """Scenes PointNet++ may learn from: those of the split's training sequences."""
    return sorted({ts.scenes[i] for i in ts.split_indices(split, "train")})


def prepare_training_set(dataset_dir: str | Path, model: str, split: str,
                         config: RunConfig | dict | None = None, cache_dir=None, scenes_dir=None,
                         progress: ProgressFn | None = None) -> TrainingSet:
    """Build the cached training set and the features ``model`` needs (call once before training
    several models in parallel, so they do not wait on one another's build)."""
    cfg = config if isinstance(config, RunConfig) else RunConfig.from_dict(config)
    ts = build_training_set(dataset_dir, cfg.data, cache_dir=cache_dir, scenes_dir=scenes_dir,
                            progress=progress)
    kind = SCENE_FEATURES[check_model_name(model)]
    if kind in ("bps", "pointnet2"):
        ts.features(kind, progress, train_scenes=train_scenes_of(ts, split) if kind == "pointnet2" else None)
    return ts


def train_model(dataset_dir: str | Path, model: str, split: str, config: RunConfig | dict | None = None,
                tracker: Tracker | None = None, out_dir: str | Path | None = None,
                device: str | torch.device = "auto", progress: ProgressFn | None = None,
                cache_dir: str | Path | None = None, scenes_dir: str | Path | None = None,
                training_set: TrainingSet | None = None) -> TrainResult:
    """Train one model on one split (module docstring).

    Args:
        dataset_dir: a dataset folder, or studio raw sessions (``training.dataset.open_source``).
        model: "bps" | "pointnet2" | "no-scene" | "goal".
        split: "random" | "task" | "scene".
        config: a RunConfig (or its dict); default the paper's settings.
        tracker: where params / metrics / artifacts go (default: nowhere).
        out_dir: run folder for checkpoints and artifacts (default
            ``<workspace>/runs/<split>/<model>``).
        device: "auto" (CUDA if present), "cpu", "cuda", ...
        progress: progress(done, total, label).
        cache_dir, scenes_dir: see ``build_training_set``.
        training_set: an already built set (skips the build).
    Returns:
        TrainResult with the checkpoint path and final metrics.
    """
    from circle_core.training.evaluate import evaluate_loaded, write_previews

    check_model_name(model)
    cfg = config if isinstance(config, RunConfig) else RunConfig.from_dict(config)
    tracker = tracker or NullTracker()
    dev = resolve_device(device)
    ts = training_set or prepare_training_set(dataset_dir, model, split, cfg, cache_dir, scenes_dir,
                                              progress)
    out = Path(out_dir) if out_dir is not None else Path(dataset_dir).resolve().parent / "runs" / split / model
    out.mkdir(parents=True, exist_ok=True)
    train_ids, val_ids = _split_val(ts.split_indices(split, "train"), cfg.optim.val_fraction, cfg.optim.seed)
    test_ids = ts.split_indices(split, "test")
    if not train_ids:
        raise InputError(ts.source_root, f"split {split!r} has no training sequences")
    torch.manual_seed(cfg.optim.seed)
    rng = np.random.default_rng(cfg.optim.seed)
    kind = SCENE_FEATURES[model]
    feats = None
    if kind in ("bps", "pointnet2"):
        feats = ts.features(kind, progress,
                            train_scenes=train_scenes_of(ts, split) if kind == "pointnet2" else None)
    bps_points = int(feats.shape[1]) if kind == "bps" else 0
    goal_bps_points = int(ts.arrays["goal_bps"].shape[1])
    net = build_network(model, cfg, bps_points, goal_bps_points, cfg.data.max_frames).to(dev)
    subset = goal_vertex_subset(ts.gt_vertices.shape[1], cfg.goal.num_vertices)
    store = FrameStore(ts, feats, dev, goal_subset=subset if model == "goal" else None)
    if isinstance(net, MotionTransformer):
        frames = _frames_of(ts, train_ids)
        states = torch.as_tensor(np.asarray(ts.states)[frames], dtype=torch.float64)
        s_mean, s_std = states.mean(0).float(), states.std(0).float()
        f_mean = f_std = None
        if feats is not None:
            f_mean, f_std = _feature_stats(feats, frames, seed=cfg.optim.seed)
        net.set_normalization(s_mean.to(dev), s_std.to(dev),
                              None if f_mean is None else f_mean.to(dev),
                              None if f_std is None else f_std.to(dev))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, cfg.optim.lr_decay_every_epochs),
                                            gamma=cfg.optim.lr_decay)
    tracker.set_tags({"model": model, "split": split, "data_hash": ts.data_hash[:16],
                      "training_set": ts.key, "device": str(dev), "source": ts.source_kind})
    n_params = sum(p.numel() for p in net.parameters())
    tracker.log_params({**flatten_config(cfg.to_dict()), "model": model, "split": split,
                        "n_train": len(train_ids), "n_val": len(val_ids), "n_test": len(test_ids),
                        "n_parameters": n_params})
    extra = {"bps_points": bps_points, "goal_bps_points": goal_bps_points,
             "max_frames": cfg.data.max_frames, "goal_vertex_subset": torch.as_tensor(subset),
             "train_scenes": train_scenes_of(ts, split), "n_parameters": n_params}
    history, best_val, step = [], math.inf, 0
    best_state, best_epoch, best_step = None, 0, 0
    best_path, final_path = out / "best.pt", out / "checkpoint.pt"
    val_rng_seed = cfg.optim.seed + 1
    t_start = time.perf_counter()
    epoch = 0
    for epoch in range(1, cfg.optim.epochs + 1):
        t0 = time.perf_counter()
        if model == "goal":
            tr = _goal_epoch(net, store, train_ids, cfg, opt, rng, True)
        else:
            tr = _transformer_epoch(net, store, train_ids, cfg, opt, rng, True)
        step += math.ceil(len(train_ids) * (cfg.goal.windows_per_sequence if model == "goal" else 1)
                          / cfg.optim.batch_size)
        row = {f"train_{k}": v for k, v in tr.items()}
        row["lr"] = opt.param_groups[0]["lr"]
        sched.step()
        if val_ids:
            vrng = np.random.default_rng(val_rng_seed)  # the same windows every epoch
            with torch.no_grad():
                va = (_goal_epoch(net, store, val_ids, cfg, None, vrng, False)
                      if model == "goal" else
                      _transformer_epoch(net, store, val_ids, cfg, None, vrng, False))
            row.update({f"val_{k}": v for k, v in va.items()})
        row["epoch_s"] = time.perf_counter() - t0
        row["sequences_per_s"] = len(train_ids) / max(row["epoch_s"], 1e-9)
        history.append(row)
        monitor = row.get("val_loss", row["train_loss"])
        if monitor < best_val:  # kept in memory; written once at the end (GOAL's MNet is ~200 MB)
            best_val, best_epoch, best_step = monitor, epoch, step
            best_state = {k: v.detach().to("cpu", copy=True) for k, v in net.state_dict().items()}
        if epoch % max(1, cfg.optim.checkpoint_every_epochs) == 0 and epoch < cfg.optim.epochs:
            save_checkpoint(final_path, net, model, cfg, ts, split, epoch, step,
                            {**extra, "val_loss": float(row.get("val_loss", math.nan))})
        if epoch % max(1, cfg.optim.log_every_epochs) == 0 or epoch == cfg.optim.epochs:
            tracker.log_metrics(row, step=epoch)
        report(progress, epoch, cfg.optim.epochs, f"{model} epoch")
    save_checkpoint(final_path, net, model, cfg, ts, split, epoch, step,
                    {**extra, "val_loss": float(history[-1].get("val_loss", math.nan)) if history else math.nan})
    if best_state is not None:
        final_state = {k: v.detach().to("cpu", copy=True) for k, v in net.state_dict().items()}
        net.load_state_dict(best_state)
        save_checkpoint(best_path, net, model, cfg, ts, split, best_epoch, best_step,
                        {**extra, "val_loss": float(best_val)})
        net.load_state_dict(final_state)
    else:
        best_path = final_path
    metrics = {k: v for k, v in (history[-1] if history else {}).items()}
    metrics["train_time_s"] = time.perf_counter() - t_start
    metrics["epochs"] = epoch
    write_json(out / "history.json", history)
    tracker.log_artifact(out / "history.json")
    tracker.log_artifact(final_path, "checkpoint")
    if cfg.evaluate_after and test_ids:
        loaded = load_checkpoint(final_path, dev)
        rows, per_seq, outputs = evaluate_loaded(ts, split, {model: loaded}, dev, progress=progress)
        mine = next(r for r in rows if r["model"] == model)
        metrics.update({f"test_{k}": v for k, v in mine.items()
                        if isinstance(v, float) and k not in ("split",)})
        tracker.log_metrics({f"test_{k}": v for k, v in mine.items() if isinstance(v, float)})
        from circle_core.evaluation.metrics import format_table

        write_json(out / "metrics.json", rows)
        write_text(out / "metrics_table.md", format_table(rows))
        write_json(out / "per_sequence.json", per_seq)
        for f in ("metrics.json", "metrics_table.md", "per_sequence.json"):
            tracker.log_artifact(out / f, "evaluation")
        for p in write_previews(ts, outputs[model], test_ids[:cfg.preview_sequences], out, model):
            tracker.log_artifact(p, "previews")
    write_json(out / "result.json", {"model": model, "split": split, "checkpoint": str(final_path),
                                     "best_checkpoint": str(best_path), "metrics": metrics})
    return TrainResult(final_path, metrics, best_path, history, out)


__all__ = ["TrainResult", "LoadedModel", "resolve_device", "train_model", "prepare_training_set",
           "load_checkpoint", "save_checkpoint", "build_network", "motion_batch", "goal_sequences",
           "goal_vertex_subset", "train_scenes_of", "CHECKPOINT_FORMAT"]
