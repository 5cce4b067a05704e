"""The paper's motion model (Sec. 4, Fig. 6d) and its NO-SCENE baseline.

Input per frame t: the initialized pose X^_t (201 values, canonical frame) and, with a scene
encoding, F_t in R^256 (BPS: the (1723, 3) nearest-point deltas through an MLP; PointNet++: the
256 interpolated features). Their concatenation is projected to ``d_model``, a learned position
embedding is added, and four self-attention blocks (multi-head attention + position-wise
feed-forward, pre-norm) run over the whole sequence with padded frames masked out. A linear head
gives the refined poses; with ``predict_residual`` it adds to the initialization, so an untrained
model starts from the paper's naive motion.

NO-SCENE is the same network with no F_t (``scene=None``). Inputs and outputs are normalised
inside the model by dataset statistics held as buffers (saved with the weights), so callers pass
and receive physical values: metres and 6D.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from circle_core.errors import ConfigError
from circle_core.features.pointnet2 import FEATURE_DIM
from circle_core.models.config import TransformerConfig
from circle_core.motion.representation import MAX_FRAMES, POSE_DIM

BPS_POINTS = 699 + 1024  # K body vertices + cylinder points (paper)


def scene_input_dim(scene: str | None) -> int:
    """Per-frame scene feature size before the model: BPS (1723 x 3) or PointNet++ (256)."""
    if scene is None:
        return 0
    if scene == "bps":
        return BPS_POINTS * 3
    if scene == "pointnet2":
        return 2 * FEATURE_DIM
    raise ConfigError(None, f"unknown scene encoding {scene!r}; expected 'bps', 'pointnet2' or None",
                      where="scene")


class MotionTransformer(nn.Module):
    """Four self-attention blocks refining the initialized motion, with or without scene features.

    Args:
        config: sizes.
        scene: "bps", "pointnet2" or None (NO-SCENE).
        max_frames: longest sequence (position embedding size); paper 240.
        bps_points: K + P of the BPS features (699 + 1024 in the paper; tests use fewer).
    """

    def __init__(self, config: TransformerConfig = TransformerConfig(), scene: str | None = "bps",
                 max_frames: int = MAX_FRAMES, bps_points: int = BPS_POINTS):
        super().__init__()
        self.config, self.scene, self.max_frames = config, scene, max_frames
        self.scene_dim_in = 0 if scene is None else (bps_points * 3 if scene == "bps"
                                                     else scene_input_dim(scene))
        cfg = config
        self.register_buffer("state_mean", torch.zeros(POSE_DIM))
        self.register_buffer("state_std", torch.ones(POSE_DIM))
        self.register_buffer("scene_mean", torch.zeros(max(self.scene_dim_in, 1)))
        self.register_buffer("scene_std", torch.ones(max(self.scene_dim_in, 1)))
        if scene == "bps":
            self.scene_mlp = nn.Sequential(nn.Linear(self.scene_dim_in, cfg.bps_hidden), nn.GELU(),
                                           nn.Linear(cfg.bps_hidden, cfg.scene_dim))
        elif scene == "pointnet2":
            # paper: the 256 PointNet++ values are F_t themselves
            if cfg.scene_dim != self.scene_dim_in:
                raise ConfigError(None, f"PointNet++ gives {self.scene_dim_in} features a frame; "
                                        f"scene_dim must match, not {cfg.scene_dim}",
                                  where="TransformerConfig.scene_dim")
            self.scene_mlp = nn.Identity()
        else:
            self.scene_mlp = None
        in_dim = POSE_DIM + (cfg.scene_dim if scene is not None else 0)
        self.input = nn.Linear(in_dim, cfg.d_model)
        self.position = nn.Parameter(torch.randn(max_frames, cfg.d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.ff_dim, cfg.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.d_model)
        self.head = nn.Linear(cfg.d_model, POSE_DIM)
        if cfg.predict_residual:  # start exactly at the initialization
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

    def set_normalization(self, state_mean: Tensor, state_std: Tensor,
                          scene_mean: Tensor | None = None, scene_std: Tensor | None = None,
                          min_std: float = 1e-3) -> None:
        """Dataset statistics: (201,) of the pose states, (scene_dim_in,) of the scene features."""
        self.state_mean.copy_(state_mean)
        self.state_std.copy_(state_std.clamp_min(min_std))
        if self.scene is not None and scene_mean is not None:
            self.scene_mean.copy_(scene_mean.reshape(-1))
            self.scene_std.copy_(scene_std.reshape(-1).clamp_min(min_std))

    def forward(self, init_states: Tensor, mask: Tensor, scene: Tensor | None = None) -> Tensor:
        """Refine an initialized motion.

        Args:
            init_states: (B, T, 201) initialized pose states, canonical frame, T <= max_frames.
            mask: (B, T) bool, True on real frames.
            scene: (B, T, scene_dim_in) (BPS deltas flattened, or PointNet++ features); None for
                NO-SCENE.
        Returns:
            (B, T, 201) pose states (padded frames are garbage; mask them).
        """
        b, t, _ = init_states.shape
        if t > self.max_frames:
            raise ConfigError(None, f"sequence of {t} frames exceeds the model's {self.max_frames}",
                              where="MotionTransformer")
        x = (init_states - self.state_mean) / self.state_std                  # (B, T, 201)
        if self.scene is not None:
            if scene is None:
                raise ConfigError(None, f"the {self.scene} model needs scene features",
                                  where="MotionTransformer")
            s = (scene.reshape(b, t, -1) - self.scene_mean) / self.scene_std
            x = torch.cat([x, self.scene_mlp(s)], dim=-1)                     # (B, T, 201 + 256)
        h = self.input(x) + self.position[:t]                                 # (B, T, d)
        h = self.encoder(h, src_key_padding_mask=~mask)
        out = self.head(self.norm(h))                                         # (B, T, 201) normalised
        if self.config.predict_residual:
            out = out + (init_states - self.state_mean) / self.state_std
        return out * self.state_std + self.state_mean


__all__ = ["MotionTransformer", "scene_input_dim", "BPS_POINTS"]
