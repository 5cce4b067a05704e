"""FitConfig: every knob of the marker fitter (stage I and stage II), with commented defaults.

Units are in the names: ``_mm`` millimetres, ``_m`` metres, ``_rad`` radians. Weights multiply
residuals (not squared residuals): a data residual is a marker's 3D error in metres, a prior
residual is an angle in radians times its weight, so a weight of 0.01 "costs" one radian like a
1 cm marker error. The whole config is logged with every fit (``asdict``) and is part of the
stage's cache key.
"""

from __future__ import annotations

import dataclasses
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator

import torch

from circle_core.errors import ConfigError


@dataclass
class FitConfig:
    """Marker-fitting settings (defaults tuned on studio sessions; see docs/PERFORMANCE.md)."""

    # --- hardware ---
    device: str = "auto"                # "cpu" | "cuda" | "auto" (cuda when available)
    dtype: str = "float32"              # float32 is accurate to ~0.01 mm here and 2x faster
    cpu_threads: int | None = 1         # torch intra-op threads while fitting on CPU: the ops
                                        # are many and small; on 2 cores 2 threads gave 1.15x
                                        # one thread (6x slower under load), 2 processes 1.8x:
                                        # parallelise over clips. None: leave torch's setting

    # --- marker model ---
    marker_offset_m: float = 0.0095     # MoSh++ body-marker distance from the skin
    min_markers_frame: int = 8          # fewer visible: frame not fit but interpolated, flagged
    min_markers_clip: int = 8           # fewer matched layout labels: the clip cannot be fit

    # --- robust data term (Geman-McClure, IRLS) ---
    robust_scale_mm: float = 15.0       # final GM scale sigma; markers far beyond it stop counting
    robust_scale_start_mm: float = 150.0  # annealed down from here at the coarse level
    outlier_mm: float = 40.0            # after convergence, markers farther than this are rejected
    high_error_mm: float = 15.0         # frame flagged HIGH_ERROR when its mean error exceeds it

    # --- pose prior (circle_core.fitting.priors) ---
    prior_weight: float = 0.004         # L2 to the neutral pose, metres per radian
    limit_weight: float = 0.2           # joint-angle limit hinge, metres per radian beyond a limit
    prior_missing_boost: float = 1.0    # prior scaled by (1 + boost * missing fraction), as MoSh++

    # --- temporal smoothness (stage II) ---
    smooth_rot_weight: float = 0.02     # local rotation vs. midpoint of neighbours, m per radian
    smooth_trans_weight: float = 0.5    # root translation vs. midpoint of neighbours (unitless)

    # --- stage II solver: coarse-to-fine Levenberg-Marquardt ---
    keyframe_stride: int = 8            # coarse level solves every k-th frame (15 Hz at 120 FPS)
    coarse_iterations: int = 8          # LM iterations at the keyframes (annealed robust scale)
    chain_iterations: int = 0           # of which proximal-to-distal (torso first); 0: off: it
                                        # undid the per-segment initialisation on studio reaches
    fine_iterations: int = 2            # LM iterations on all frames after interpolation
    reject_iterations: int = 2          # LM iterations after hard outlier rejection
    recover_passes: int = 4             # re-initialise failed keyframes from good neighbours
    recover_mm: float = 20.0            # keyframe mean error above this counts as failed
    lm_damping: float = 1e-3            # initial LM damping (relative to the diagonal)
    chunk_frames: int = 4096            # frames per solver batch (bounds memory on long takes)

    # --- stage I: shape + latent markers ---
    stage1_frames: int = 16             # frames chosen across the subject's clips (MoSh++: 12)
    stage1_min_visible: float = 0.9     # candidate frames see at least this fraction of markers
    stage1_iterations: int = 30         # LM iterations of the joint shape/marker/pose solve
    stage1_rounds: int = 1              # (pose re-solve, joint LM) rounds
    shape_prior_weight: float = 0.002   # L2 of the phenotype to the default body (unitless)
    offset_normal_sigma_m: float = 0.002   # latent marker height above the skin: tight
    offset_tangent_sigma_m: float = 0.03   # latent marker slide along the skin: loose ...
    offset_tangent_sigma_start_m: float = 0.003  # ... released from tight over the iterations

    def torch_device(self) -> torch.device:
        """The device to run on ("auto" picks cuda when available)."""
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ConfigError(None, f"device must be 'cpu', 'cuda' or 'auto', not {self.device!r}",
                              where="fit.device")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(None, "device 'cuda' requested but torch sees no CUDA device",
                              where="fit.device")
        return torch.device(self.device)

    def torch_dtype(self) -> torch.dtype:
        if self.dtype not in ("float32", "float64"):
            raise ConfigError(None, f"dtype must be 'float32' or 'float64', not {self.dtype!r}",
                              where="fit.dtype")
        return getattr(torch, self.dtype)

    def validate(self) -> "FitConfig":
        """Raise ConfigError on out-of-range values; returns self."""
        positive = ("marker_offset_m", "robust_scale_mm", "robust_scale_start_mm", "outlier_mm",
                    "high_error_mm", "offset_normal_sigma_m", "offset_tangent_sigma_m",
                    "offset_tangent_sigma_start_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(None, f"must be > 0, got {getattr(self, name)}",
                                  where=f"fit.{name}")
        for name in ("keyframe_stride", "min_markers_frame", "min_markers_clip", "stage1_frames",
                     "chunk_frames"):
            if getattr(self, name) < 1:
                raise ConfigError(None, f"must be >= 1, got {getattr(self, name)}",
                                  where=f"fit.{name}")
        self.torch_dtype()
        return self

    @contextmanager
    def threads(self) -> Iterator[None]:
        """Apply ``cpu_threads`` to torch for the duration (restored after; CPU only)."""
        if self.cpu_threads is None or self.torch_device().type != "cpu":
            yield
            return
        before = torch.get_num_threads()
        torch.set_num_threads(self.cpu_threads)
        try:
            yield
        finally:
            torch.set_num_threads(before)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "FitConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(None, f"unknown fit settings {unknown}; known: {sorted(known)}",
                              where="fit")
        return cls(**values).validate()


__all__ = ["FitConfig"]
