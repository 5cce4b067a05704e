"""PointNet++ scene encoding (paper Sec. 4): a semantic-segmentation net's per-point features.

The network is the PointNet++ semantic segmentation architecture (Qi et al. 2017) in plain torch,
laid out like the MIT-licensed yanx27/Pointnet_Pointnet2_pytorch (peers.md): four set-abstraction
layers (1024 / 256 / 64 / 16 centroids, radii 0.1 / 0.2 / 0.4 / 0.8 m, 32 neighbours, MLPs
[32,32,64] [64,64,128] [128,128,256] [256,256,512]), four feature-propagation layers back to a
128-d feature per input point, then a 1x1-conv classification head. Farthest-point sampling and
ball query are plain torch (no custom CUDA ops).

The paper pre-trains it on S3DIS. Those weights are not obtainable here, so we train it ourselves
on the studio scenes' labelled point clouds (``circle_core.scenes.sample_labelled_points``; labels
are ``SEMANTIC_LABELS``), S3DIS style: 1 m x 1 m floor blocks of 4096 points, each point given as
(x, y, z relative to the block centre on the floor) + (x, y, z normalised to the scene's bounds).
Features of a whole scene come from tiling it with blocks and running every point through.

Scene encoding of frame t (paper): f(e, F^s) is the 3-NN inverse-distance interpolation of the
per-point features at e; F^h_t interpolates at the K body vertices, F^c_t at the nearest scene
points N_t of the cylinder basis B_t; F_t = [mean F^h_t, mean F^c_t] in R^256.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor, nn

from circle_core.errors import ConfigError
from circle_core.features.nn import PointIndex
from circle_core.progress import ProgressFn, report

logger = logging.getLogger(__name__)

FEATURE_DIM = 128  # per-point feature size (paper: F^s in R^{N x 128})
CHECKPOINT_FORMAT = "circle.pointnet2/1"


@dataclass(frozen=True)
class PointNet2Config:
    """Architecture and training of the scene segmenter (defaults: the S3DIS model of peers.md)."""

    num_classes: int = 29                                       # len(SEMANTIC_LABELS)
    in_channels: int = 6                                        # block-local xyz + scene-normalised xyz
    sa_centroids: tuple[int, ...] = (1024, 256, 64, 16)         # peers.md
    sa_radii_m: tuple[float, ...] = (0.1, 0.2, 0.4, 0.8)        # peers.md
    sa_neighbours: int = 32                                     # peers.md
    sa_mlps: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128), (128, 128, 256),
                                            (256, 256, 512))   # peers.md
    fp_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 256), (256, 128),
                                            (128, 128, 128))   # deepest first, ends at 128
    dropout: float = 0.5                                        # head dropout (yanx27)
    block_size_m: float = 1.0                                   # S3DIS blocks: 1 m x 1 m
    points_per_block: int = 4096                                # S3DIS: 4096 points a block
    train_points_per_scene: int = 200_000                       # labelled cloud sampled per scene
    batch_size: int = 8
    iterations: int = 1000                                      # optimiser steps (~1 h on one CPU core, ~1 min on a GPU)
    lr: float = 1e-3                                            # Adam, as yanx27
    weight_decay: float = 1e-4
    lr_decay_every: int = 500                                   # steps
    lr_decay: float = 0.7
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PointNet2Config":
        d = dict(d)
        for k in ("sa_centroids", "sa_radii_m"):
            if k in d:
                d[k] = tuple(d[k])
        for k in ("sa_mlps", "fp_mlps"):
            if k in d:
                d[k] = tuple(tuple(m) for m in d[k])
        return cls(**d)


# --- sampling and grouping ---------------------------------------------------------------------------

def farthest_point_sample(xyz: Tensor, n: int) -> Tensor:
    """Greedy farthest-point sampling, starting from each cloud's first point (deterministic).

    Args:
        xyz: (B, N, 3).
        n: centroids per cloud, <= N.
    Returns:
        (B, n) int64 indices.
    """
    b, num, _ = xyz.shape
    idx = torch.zeros(b, n, dtype=torch.long, device=xyz.device)
    min_d2 = torch.full((b, num), float("inf"), dtype=xyz.dtype, device=xyz.device)
    last = torch.zeros(b, dtype=torch.long, device=xyz.device)
    rows = torch.arange(b, device=xyz.device)
    for i in range(n):
        idx[:, i] = last
        d2 = ((xyz - xyz[rows, last][:, None, :]) ** 2).sum(-1)            # (B, N)
        min_d2 = torch.minimum(min_d2, d2)
        last = torch.argmax(min_d2, dim=1)
    return idx


def gather(points: Tensor, idx: Tensor) -> Tensor:
    """points (B, N, C) at idx (B, ...) -> (B, ..., C)."""
    b = points.shape[0]
    flat = idx.reshape(b, -1)
    out = torch.gather(points, 1, flat[..., None].expand(-1, -1, points.shape[-1]))
    return out.reshape(idx.shape + (points.shape[-1],))


def ball_query(radius: float, n_sample: int, xyz: Tensor, centroids: Tensor) -> Tensor:
    """Up to ``n_sample`` points within ``radius`` of each centroid (lowest indices first),
    padded with the first one found, as PointNet++'s grouping does.

    Args:
        xyz: (B, N, 3); centroids: (B, S, 3) (each a point of xyz, so never empty).
    Returns:
        (B, S, n_sample) int64 indices into xyz.
    """
    num = xyz.shape[1]
    d2 = torch.cdist(centroids, xyz) ** 2                                  # (B, S, N)
    order = torch.arange(num, device=xyz.device).expand_as(d2)
    key = torch.where(d2 <= radius * radius, order, torch.full_like(order, num))
    k = min(n_sample, num)
    # topk of the k smallest keys == the first k in-radius indices, without sorting all N
    idx = torch.topk(key, k, dim=-1, largest=False, sorted=True).values    # (B, S, k)
    first = idx[..., :1].expand_as(idx)
    idx = torch.where(idx == num, first, idx)
    if k < n_sample:
        idx = torch.cat([idx, idx[..., :1].expand(-1, -1, n_sample - k)], dim=-1)
    return idx


def three_nn_interpolate(xyz_to: Tensor, xyz_from: Tensor, feats_from: Tensor,
                         eps: float = 1e-8) -> Tensor:
    """Inverse-distance interpolation over the 3 nearest points (paper's f(e, F^s), FP layers).

    Args:
        xyz_to: (B, N, 3) where to interpolate; xyz_from: (B, S, 3); feats_from: (B, S, C).
    Returns:
        (B, N, C).
    """
    if xyz_from.shape[1] == 1:
        return feats_from.expand(-1, xyz_to.shape[1], -1)
    k = min(3, xyz_from.shape[1])
    d = torch.cdist(xyz_to, xyz_from)                                       # (B, N, S)
    _, idx = torch.topk(d, k, dim=-1, largest=False)
    # cdist's matrix-product form is off by ~1e-4 m in float32: exact distances of the chosen 3
    dist = (gather(xyz_from, idx) - xyz_to[:, :, None, :]).norm(dim=-1)     # (B, N, k)
    w = 1.0 / (dist + eps)
    w = w / w.sum(-1, keepdim=True)
    return (gather(feats_from, idx) * w[..., None]).sum(-2)


# --- layers -----------------------------------------------------------------------------------------

class SetAbstraction(nn.Module):
    """Sample centroids (FPS), group neighbours (ball query), shared MLP, max-pool."""

    def __init__(self, n_centroids: int, radius: float, n_sample: int, in_channels: int,
                 mlp: tuple[int, ...]):
        super().__init__()
        self.n_centroids, self.radius, self.n_sample = n_centroids, radius, n_sample
        layers, c = [], in_channels + 3
        for out in mlp:
            layers += [nn.Conv2d(c, out, 1), nn.BatchNorm2d(out), nn.ReLU(inplace=True)]
            c = out
        self.mlp = nn.Sequential(*layers)
        self.out_channels = c

    def forward(self, xyz: Tensor, feats: Tensor | None) -> tuple[Tensor, Tensor]:
        """xyz (B, N, 3), feats (B, N, C) or None -> centroids (B, S, 3), features (B, S, C')."""
        n = min(self.n_centroids, xyz.shape[1])
        centroids = gather(xyz, farthest_point_sample(xyz, n))              # (B, S, 3)
        group = ball_query(self.radius, self.n_sample, xyz, centroids)      # (B, S, k)
        rel = gather(xyz, group) - centroids[:, :, None, :]                 # (B, S, k, 3)
        grouped = rel if feats is None else torch.cat([rel, gather(feats, group)], dim=-1)
        h = self.mlp(grouped.permute(0, 3, 2, 1))                           # (B, C', k, S)
        return centroids, h.max(dim=2).values.transpose(1, 2)               # (B, S, C')


class FeaturePropagation(nn.Module):
    """3-NN interpolation of coarse features to finer points, skip concat, shared MLP."""

    def __init__(self, in_channels: int, mlp: tuple[int, ...]):
        super().__init__()
        layers, c = [], in_channels
        for out in mlp:
            layers += [nn.Conv1d(c, out, 1), nn.BatchNorm1d(out), nn.ReLU(inplace=True)]
            c = out
        self.mlp = nn.Sequential(*layers)
        self.out_channels = c

    def forward(self, xyz_fine: Tensor, xyz_coarse: Tensor, feats_fine: Tensor | None,
                feats_coarse: Tensor) -> Tensor:
        h = three_nn_interpolate(xyz_fine, xyz_coarse, feats_coarse)        # (B, N, C2)
        if feats_fine is not None:
            h = torch.cat([feats_fine, h], dim=-1)
        return self.mlp(h.transpose(1, 2)).transpose(1, 2)                  # (B, N, C')


class PointNet2SemSeg(nn.Module):
    """PointNet++ for semantic segmentation; ``forward`` returns (logits, 128-d point features)."""

    def __init__(self, config: PointNet2Config = PointNet2Config()):
        super().__init__()
        cfg = config
        if not (len(cfg.sa_centroids) == len(cfg.sa_radii_m) == len(cfg.sa_mlps) == len(cfg.fp_mlps)):
            raise ConfigError(None, "sa_centroids, sa_radii_m, sa_mlps and fp_mlps need one entry "
                                    "per level", where="PointNet2Config")
        if cfg.fp_mlps[-1][-1] != FEATURE_DIM:
            raise ConfigError(None, f"the last FP layer must end at {FEATURE_DIM} channels, not "
                                    f"{cfg.fp_mlps[-1][-1]}", where="PointNet2Config.fp_mlps")
        self.config = cfg
        self.sa = nn.ModuleList()
        c, skip = cfg.in_channels, []
        for n, r, mlp in zip(cfg.sa_centroids, cfg.sa_radii_m, cfg.sa_mlps):
            skip.append(c)
            layer = SetAbstraction(n, r, cfg.sa_neighbours, c, mlp)
            self.sa.append(layer)
            c = layer.out_channels
        self.fp = nn.ModuleList()
        # deepest first: coarse features c + the skip of the level above (none at the input level,
        # as in yanx27's sem-seg model, whose fp1 takes no input features)
        for level, mlp in zip(reversed(range(len(cfg.sa_mlps))), cfg.fp_mlps):
            fine = skip[level] if level > 0 else 0
            layer = FeaturePropagation(c + fine, mlp)
            self.fp.append(layer)
            c = layer.out_channels
        self.head = nn.Sequential(nn.Conv1d(FEATURE_DIM, 128, 1), nn.BatchNorm1d(128),
                                  nn.ReLU(inplace=True), nn.Dropout(cfg.dropout),
                                  nn.Conv1d(128, cfg.num_classes, 1))

    def forward(self, xyz: Tensor, feats: Tensor) -> tuple[Tensor, Tensor]:
        """
        Args:
            xyz: (B, N, 3) block-local coordinates, metres.
            feats: (B, N, in_channels) per-point input features.
        Returns:
            logits (B, N, num_classes) and point features (B, N, 128).
        """
        xyzs, featss = [xyz], [feats]
        for layer in self.sa:
            x, f = layer(xyzs[-1], featss[-1])
            xyzs.append(x)
            featss.append(f)
        h = featss[-1]
        for i, layer in enumerate(self.fp):
            level = len(self.sa) - 1 - i                     # propagate level+1 -> level
            fine = featss[level] if level > 0 else None
            h = layer(xyzs[level], xyzs[level + 1], fine, h)
        logits = self.head(h.transpose(1, 2)).transpose(1, 2)
        return logits, h


# --- scene blocks ---------------------------------------------------------------------------------

def block_inputs(points: np.ndarray, centre_xz: np.ndarray, bounds: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Network inputs of points in a block: local xyz (P, 3) and features (P, 6), float32.

    Args:
        points: (P, 3) metres, Y-up world; centre_xz: (2,) the block centre on the floor;
        bounds: (2, 3) the scene's bounds (for the normalised coordinates).
    """
    local = points.astype(np.float32).copy()
    local[:, 0] -= centre_xz[0]
    local[:, 2] -= centre_xz[1]
    extent = np.maximum(bounds[1] - bounds[0], 1e-6)
    normed = ((points - bounds[0]) / extent).astype(np.float32)
    return local, np.concatenate([local, normed], axis=1)


def _random_block(points: np.ndarray, n: int, block_m: float, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Indices of ``n`` points (with replacement if fewer) of a random block, and its centre."""
    for _ in range(10):  # retry blocks that catch almost nothing (a wall's edge)
        centre = points[rng.integers(len(points))][[0, 2]]
        inside = np.flatnonzero((np.abs(points[:, 0] - centre[0]) <= block_m / 2)
                                & (np.abs(points[:, 2] - centre[1]) <= block_m / 2))
        if len(inside) >= min(n, 64):
            break
    pick = rng.choice(inside, n, replace=len(inside) < n)
    return pick, centre


def train_pointnet2(clouds: list[tuple[np.ndarray, np.ndarray]], config: PointNet2Config,
                    device: str | torch.device = "cpu",
                    progress: ProgressFn | None = None) -> tuple[PointNet2SemSeg, dict]:
    """Train the segmenter on labelled scene clouds (our stand-in for the S3DIS pre-training).

    Args:
        clouds: per scene, (points (N, 3) metres Y-up world, labels (N,) int64 class ids).
        config: architecture + schedule.
        device: torch device.
        progress: called as progress(step, iterations, "pointnet2").
    Returns:
        the trained model (eval mode) and a summary {"train_loss", "train_accuracy"} of the last
        10 % of steps.
    """
    if not clouds:
        raise ConfigError(None, "no labelled scene clouds to train PointNet++ on", where="scenes")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    model = PointNet2SemSeg(config).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, config.lr_decay_every),
                                            gamma=config.lr_decay)
    bounds = [np.stack([p.min(0), p.max(0)]) for p, _ in clouds]
    tail_loss, tail_acc, tail_n = 0.0, 0.0, 0
    model.train()
    for step in range(config.iterations):
        xyz_b, feat_b, lab_b = [], [], []
        for _ in range(config.batch_size):
            s = int(rng.integers(len(clouds)))
            pts, labels = clouds[s]
            pick, centre = _random_block(pts, config.points_per_block, config.block_size_m, rng)
            local, feats = block_inputs(pts[pick], centre, bounds[s])
            xyz_b.append(local)
            feat_b.append(feats)
            lab_b.append(labels[pick])
        xyz = torch.as_tensor(np.stack(xyz_b), device=device)
        feats = torch.as_tensor(np.stack(feat_b), device=device)
        labels = torch.as_tensor(np.stack(lab_b), device=device)
        logits, _ = model(xyz, feats)
        loss = nn.functional.cross_entropy(logits.reshape(-1, config.num_classes), labels.reshape(-1))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step >= config.iterations - max(1, config.iterations // 10):
            tail_loss += float(loss.detach())
            tail_acc += float((logits.argmax(-1) == labels).float().mean())
            tail_n += 1
        report(progress, step + 1, config.iterations, "pointnet2")
    model.eval()
    return model, {"train_loss": tail_loss / max(tail_n, 1),
                   "train_accuracy": tail_acc / max(tail_n, 1)}


@torch.no_grad()
def scene_point_features(model: PointNet2SemSeg, points: np.ndarray, seed: int = 0,
                         batch_size: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Per-point features F^s (and predicted labels) of a whole scene cloud.

    The floor is tiled with blocks; every point of a block goes through the network in chunks of
    ``points_per_block`` (the last chunk topped up with repeats of the block's points, whose
    outputs are dropped), so each point gets exactly one feature.

    Args:
        model: a trained :class:`PointNet2SemSeg` (eval mode).
        points: (N, 3) metres, Y-up world.
    Returns:
        features (N, 128) float32 and predicted class ids (N,) int64.
    """
    cfg = model.config
    device = next(model.parameters()).device
    points = np.asarray(points, dtype=np.float32)
    bounds = np.stack([points.min(0), points.max(0)])
    rng = np.random.default_rng(seed)
    block = cfg.block_size_m
    cell = np.floor((points[:, [0, 2]] - bounds[0, [0, 2]]) / block).astype(np.int64)
    feats_out = np.zeros((len(points), FEATURE_DIM), dtype=np.float32)
    labels_out = np.zeros(len(points), dtype=np.int64)
    chunks = []  # (global indices (P,), valid count, centre)
    for key in np.unique(cell, axis=0):
        members = np.flatnonzero(np.all(cell == key, axis=1))
        members = members[rng.permutation(len(members))]
        centre = bounds[0, [0, 2]] + (key + 0.5) * block
        n = cfg.points_per_block
        for s in range(0, len(members), n):
            part = members[s:s + n]
            valid = len(part)
            if valid < n:
                part = np.concatenate([part, rng.choice(members, n - valid, replace=True)])
            chunks.append((part, valid, centre))
    for s in range(0, len(chunks), batch_size):
        group = chunks[s:s + batch_size]
        xyz_b, feat_b = zip(*(block_inputs(points[p], c, bounds) for p, _, c in group))
        logits, feats = model(torch.as_tensor(np.stack(xyz_b), device=device),
                              torch.as_tensor(np.stack(feat_b), device=device))
        feats, pred = feats.cpu().numpy(), logits.argmax(-1).cpu().numpy()
        for (part, valid, _), f, lab in zip(group, feats, pred):
            feats_out[part[:valid]] = f[:valid]
            labels_out[part[:valid]] = lab[:valid]
    return feats_out, labels_out


def interpolate_features(queries: np.ndarray, index: PointIndex, point_features: np.ndarray,
                         k: int = 3, eps: float = 1e-8) -> np.ndarray:
    """f(e, F^s): inverse-distance weighted mean of the k nearest points' features (paper: k = 3).

    Args:
        queries: (M, 3) metres, the cloud's frame.
        index: the scene cloud; point_features: (N, C) its per-point features.
    Returns:
        (M, C) float32.
    """
    nb = index.query(queries, k=k)
    w = 1.0 / (nb.distances.astype(np.float64) + eps)                       # (M, k)
    w /= w.sum(1, keepdims=True)
    return np.einsum("mk,mkc->mc", w, point_features[nb.indices].astype(np.float64)).astype(np.float32)


def pointnet2_frame_features(body_vertices: np.ndarray, cylinder_nearest: np.ndarray,
                             index: PointIndex, point_features: np.ndarray) -> np.ndarray:
    """F_t = [mean_k f(M_t^k), mean_i f(N_t^i)] of every frame.

    Args:
        body_vertices: (T, K, 3) metres, the initialized bodies' sampled vertices (index frame).
        cylinder_nearest: (T, P) int64 indices of the cylinder points' nearest scene points N_t.
        index, point_features: the scene cloud and its (N, 128) features.
    Returns:
        (T, 256) float32.
    """
    from scipy.sparse import csr_matrix

    t, k = body_vertices.shape[:2]
    n, p = len(point_features), cylinder_nearest.shape[1]
    nb = index.query(body_vertices.reshape(-1, 3), k=3)
    w = 1.0 / (nb.distances.astype(np.float64) + 1e-8)                     # as interpolate_features
    w /= w.sum(1, keepdims=True)                                             # (T * K, 3)
    # mean_k sum_j w_kj F[idx_kj] = (W @ F)[t] with W (T, N) sparse, W[t, i] = the weights frame t
    # puts on point i / K: the same sum without gathering a (T * K, 3, 128) array (275 MB a sequence)
    rows = np.repeat(np.arange(t), k * 3)
    weights = csr_matrix((w.ravel() / k, (rows, nb.indices.ravel())), shape=(t, n))
    feats = point_features.astype(np.float64)
    f_h = np.asarray(weights @ feats)
    # N_t are scene points themselves: their 3-NN interpolation is their own feature (the
    # zero-distance neighbour takes all the weight), so their mean is a plain average of rows.
    hits = csr_matrix((np.full(t * p, 1.0 / p), (np.repeat(np.arange(t), p), cylinder_nearest.ravel())),
                      shape=(t, n))
    f_c = np.asarray(hits @ feats)
    return np.concatenate([f_h, f_c], axis=1).astype(np.float32)


def save_pointnet2(path, model: PointNet2SemSeg, meta: dict) -> None:
    """A self-describing checkpoint (config + weights + meta), ``torch.load(weights_only=True)``-safe."""
    from circle_core.atomic import atomic_path

    payload = {"format": CHECKPOINT_FORMAT, "config": _jsonable(model.config.to_dict()),
               "state_dict": model.state_dict(), "meta": meta}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_pointnet2(path, device: str | torch.device = "cpu") -> tuple[PointNet2SemSeg, dict]:
    """Load a checkpoint written by :func:`save_pointnet2`; returns (model in eval mode, meta)."""
    payload = torch.load(path, map_location=device, weights_only=True)
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(path, f"not a PointNet++ checkpoint (format {payload.get('format')!r}, "
                                f"expected {CHECKPOINT_FORMAT!r})")
    model = PointNet2SemSeg(PointNet2Config.from_dict(payload["config"])).to(device)
    model.load_state_dict(payload["state_dict"])
    return model.eval(), payload.get("meta", {})


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    return d


__all__ = ["FEATURE_DIM", "PointNet2Config", "PointNet2SemSeg", "farthest_point_sample",
           "ball_query", "three_nn_interpolate", "train_pointnet2", "scene_point_features",
           "interpolate_features", "pointnet2_frame_features", "save_pointnet2", "load_pointnet2"]
