"""Typed configs of the motion models and their training, with the paper's defaults commented.

One ``RunConfig`` describes a training run completely: the training set (``DataConfig``), the
network (``TransformerConfig`` for Ours / NO-SCENE, ``GoalMNetConfig`` for GOAL), the losses and
the optimiser. It is logged whole (flattened) as tracking params and stored in every checkpoint,
and ``RunConfig.from_dict(run.to_dict())`` gives it back. Where the paper gives no number (network
widths, loss weights, batch size) the default says so.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import asdict, dataclass, field

from circle_core.errors import ConfigError
from circle_core.features.bps import BPSConfig
from circle_core.features.pointnet2 import PointNet2Config

MODELS = ("bps", "pointnet2", "no-scene", "goal")  # CLI names: Ours (BPS), Ours (PN2), NO-SCENE, GOAL
SCENE_FEATURES = {"bps": "bps", "pointnet2": "pointnet2", "no-scene": None, "goal": "goal_bps"}


@dataclass(frozen=True)
class DataConfig:
    """How the training set is built from the dataset (it is cached keyed on this + the data)."""

    target_rate_hz: float = 20.0          # paper 5.1: downsampled to 20 FPS
    max_frames: int = 240                 # paper 5.1: model input size; longer reaches keep their last 240
    min_frames: int = 4                   # shorter clips are not reaches worth learning from
    verdicts: tuple[str, ...] = ("pass",)  # QA verdicts used for training/testing ("inspect" left out)
    scene_points: int = 50_000            # paper: N unspecified; ~3 cm spacing in a furnished room
    scene_point_seed: int = 0
    bps: BPSConfig = field(default_factory=BPSConfig)
    pointnet2: PointNet2Config = field(default_factory=PointNet2Config)
    body_model: str = "anny"              # used when the sequences do not name theirs
    # X_c is the medoid final pose of the whole dataset (paper: "shared by the whole dataset").
    init_heading: str = "start"           # X_c turned to the start heading, or "goal": facing the goal


@dataclass(frozen=True)
class TransformerConfig:
    """The paper's model (Sec. 4, Fig. 6d): four self-attention blocks over the initialized poses."""

    d_model: int = 256                    # paper: unspecified
    n_heads: int = 8                      # paper: "multi-headed", count unspecified
    n_layers: int = 4                     # paper: four self-attention blocks
    ff_dim: int = 1024                    # paper: position-wise feed-forward, width unspecified
    dropout: float = 0.1                  # paper: unspecified
    scene_dim: int = 256                  # paper: F_t in R^256
    bps_hidden: int = 512                 # paper: "an MLP" from the BPS deltas to F_t, width unspecified
    predict_residual: bool = True         # refine the initialization: output = init + network


@dataclass(frozen=True)
class GoalMNetConfig:
    """GOAL's MNet (peers.md), adapted to CIRCLE's reaching with the ground-truth goal pose."""

    past_frames: int = 5                  # GOAL: the past 5 frames are input
    future_frames: int = 10               # GOAL: predicts the next 10 frames
    num_vertices: int = 256               # sampled body vertices (of the paper's K = 699)
    hidden: tuple[int, ...] = (2048, 1024, 1024, 2048)  # GOAL: RB(in->2048), RB(->1024) x2, RB(->2048)
    resblock_hidden: int = 256            # GOAL: ResBlock(Fin, Fout, 256)
    dropout: float = 0.3                  # GOAL: Dropout 0.3
    windows_per_sequence: int = 4         # teacher-forced training windows drawn per sequence an epoch
    max_rounds: int = 0                   # autoregressive rounds cap (0 = until the sequence length)


@dataclass(frozen=True)
class LossConfig:
    """Loss weights (paper Sec. 4 "Training Loss"; its weights are unspecified: all 1)."""

    w_trans: float = 1.0                  # L1 root translation
    w_joint: float = 1.0                  # L1 global joint positions
    w_rot: float = 1.0                    # L1 local rotations (6D)
    w_fk: float = 1.0                     # L1 joints from FK(R^, p^)
    # GOAL's MNet terms (peers.md: vertices, pose, velocity, hand-to-goal)
    w_vertices: float = 1.0
    w_pose: float = 1.0
    w_velocity: float = 1.0
    w_goal: float = 1.0


@dataclass(frozen=True)
class OptimConfig:
    """Optimiser and schedule (paper 5.1)."""

    epochs: int = 1800                    # paper: 1800 epochs
    lr: float = 1e-4                      # paper: initial 0.0001
    weight_decay: float = 0.01            # paper: AdamW, weight decay 0.01
    lr_decay: float = 0.3                 # paper: x 0.3 ...
    lr_decay_every_epochs: int = 1000     # paper: ... every 1000 epochs
    batch_size: int = 32                  # paper: unspecified
    grad_clip: float = 1.0                # not in the paper: keeps early epochs stable
    val_fraction: float = 0.05            # of the training split, held out for the val loss
    seed: int = 0
    log_every_epochs: int = 1             # tracking granularity of the per-epoch losses
    checkpoint_every_epochs: int = 100    # the latest weights hit the disk this often (crash safety)


@dataclass(frozen=True)
class RunConfig:
    data: DataConfig = field(default_factory=DataConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    goal: GoalMNetConfig = field(default_factory=GoalMNetConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    evaluate_after: bool = True           # paper metrics on the test split at the end of training
    preview_sequences: int = 2            # preview pictures (generated vs ground truth) per run

    def to_dict(self) -> dict:
        return _plain(asdict(self))

    @classmethod
    def from_dict(cls, d: dict | None) -> "RunConfig":
        return from_dict(cls, d or {})

    def with_epochs(self, epochs: int) -> "RunConfig":
        return dataclasses.replace(self, optim=dataclasses.replace(self.optim, epochs=int(epochs)))


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def from_dict(cls, d: dict):
    """Build dataclass ``cls`` from a (nested) dict; unknown keys raise ConfigError naming them."""
    if not isinstance(d, dict):
        raise ConfigError(None, f"expected a mapping for {cls.__name__}, got {type(d).__name__}",
                          where=cls.__name__)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(None, f"unknown {cls.__name__} field(s) {unknown}; expected some of "
                                f"{sorted(names)}", where=cls.__name__)
    kwargs = {}
    for k, v in d.items():
        kwargs[k] = _coerce(hints[k], v, f"{cls.__name__}.{k}")
    return cls(**kwargs)


def _coerce(tp, v, where: str):
    if dataclasses.is_dataclass(tp):
        return v if isinstance(v, tp) else from_dict(tp, v)
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], x, where) for x in v)
        return tuple(_coerce(a, x, where) for a, x in zip(args, v))
    if tp is float and isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    if tp is int and isinstance(v, float) and v.is_integer():
        return int(v)
    return v


def flatten_config(d: dict, prefix: str = "") -> dict[str, object]:
    """Nested config dict -> ``{"optim.lr": 1e-4, ...}`` (lists kept as their str), for params."""
    out: dict[str, object] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_config(v, key + "."))
        elif isinstance(v, (list, tuple)):
            out[key] = str(list(v))
        else:
            out[key] = v
    return out


def check_model_name(model: str) -> str:
    if model not in MODELS:
        raise ConfigError(None, f"unknown model {model!r}; expected one of {list(MODELS)}",
                          where="--model")
    return model


__all__ = ["MODELS", "SCENE_FEATURES", "DataConfig", "TransformerConfig", "GoalMNetConfig",
           "LossConfig", "OptimConfig", "RunConfig", "from_dict", "flatten_config",
           "check_model_name"]
