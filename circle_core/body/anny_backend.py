"""The anny body model (default backend): built once from the ``anny`` package, then plain torch.

anny (NAVER, Apache-2.0 code, CC0 MakeHuman assets in its wheel) is a phenotype-driven human
model: six values in [0, 1] (gender, age, muscle, weight, height, proportions) choose the body.
Its ``game_engine`` rig has 53 bones, 22 of which form the SMPL-X body tree exactly.

Build (``build_anny_model``, ~1-3 min, ~1.5 GB peak, once per machine): anny assembles its model
data (cached by anny itself under ``<model cache>/anny``); we read out, in the project frame,

- the rest mesh and the rest joints (the 22 body bones' heads) as linear functions of anny's
  phenotype blend-shape coefficients, shifted so that anny's ``Root`` bone (on the ground between
  the feet) sits at the origin: exactly anny's own identity-pose output;
- the skinning weights, the 31 other bones (fingers, ``Root``) folded into their nearest body
  ancestor (``Root`` into the pelvis) - exact for the 22-joint pose space, since an unposed child
  bone moves rigidly with its parent;
- the phenotype -> blend-shape coefficient tables, the faces, the fixed 699-vertex BPS subset and
  the head vertices;

and save them as one safetensors file (~25 MB). Loading it takes well under a second and never
imports anny. Frame: anny is metres, Z up, -Y forward, A-pose; ``(x, y, z)_anny -> (-x, z, y)``
(a proper rotation) maps its up / forward / right onto the project's +Y / -Z / +X.

Pose is our own torch LBS over the 22 folded joints (``base.linear_blend_skinning``), so a vertex
subset (the marker fitter's ~50 vertices) skins without touching the rest of the mesh.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from circle_core.atomic import write_bytes
from circle_core.body.base import (
    NUM_BPS_VERTICES,
    NUM_JOINTS,
    BodyModel,
    BodyOutput,
    check_pose_inputs,
    check_vertex_ids,
    linear_blend_skinning,
    pose_rotmats,
    posed_skeleton,
)
from circle_core.body.sampling import farthest_point_sampling
from circle_core.errors import DependencyError, PipelineError
from circle_core.progress import ProgressFn, report
from circle_core.skeleton import SMPLX_JOINT_NAMES, SMPLX_PARENTS
from circle_core.workspace import model_cache_dir

logger = logging.getLogger(__name__)

CACHE_FORMAT = "circle.body.anny/1"  # bump when the cached arrays change meaning

# anny's (x, y, z) -> project (-x, z, y): up Z -> +Y, forward -Y -> -Z, right -X -> +X; det = +1.
ANNY_TO_WORLD = np.array([[-1.0, 0.0, 0.0],
                          [0.0, 0.0, 1.0],
                          [0.0, 1.0, 0.0]])

# The anny game_engine bone of each SMPL-X joint (bone head = joint). anny's "_l" is the
# subject's left (+X in anny, -X in the project frame).
SMPLX_TO_ANNY_BONE: tuple[str, ...] = (
    "pelvis", "thigh_l", "thigh_r", "spine_01", "calf_l", "calf_r", "spine_02", "foot_l",
    "foot_r", "spine_03", "ball_l", "ball_r", "neck_01", "clavicle_l", "clavicle_r", "head",
    "upperarm_l", "upperarm_r", "lowerarm_l", "lowerarm_r", "hand_l", "hand_r",
)

# Phenotype values anny exposes by default, in its order (the shape vector's layout).
SHAPE_LABELS: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")
# The default body: an average adult. anny's middle values are a teenager (age anchors: -1/3
# newborn, 0 baby, 1/3 child, 2/3 young adult, 1 old) and, at adult age, 1.84 m tall (height 0 ->
# 1.29 m, 1 -> 2.38 m, linear): so age = the young-adult anchor and height 0.375 -> 1.70 m.
DEFAULT_SHAPE: tuple[float, ...] = (0.5, 2.0 / 3.0, 0.5, 0.5, 0.375, 0.5)
# Hidden phenotypes keep anny's default (0.5); the three race values then weigh 1/3 each.
_HIDDEN_PHENOTYPE_VALUE = 0.5

# Segmentation labels (anny/data/segmentation) whose faces are outer skin; the rest are eyeballs,
# eye / mouth cavities and the tongue, which must not be sampled as "body surface".
_SKIN_SEGMENTS = ("body", "head", "hand.L", "hand.R", "foot.L", "foot.R")


@dataclass(frozen=True)
class AnnyBuildConfig:
    """How the cached anny model is built (every field is part of the cache key)."""

    rig: str = "game_engine"        # 53 bones; its 22 body bones are the SMPL-X tree
    topology: str = "anny"          # 13,718 vertices; never "smplx"/"smpl" (non-commercial data)
    bps_count: int = NUM_BPS_VERTICES  # paper's K = 699 sampled body vertices
    bps_seed: int = 0               # seed of the first farthest-point pick
    head_weight_min: float = 0.5    # head vertex: skinning weight to head (+ neck top) >= this
    neck_top_fraction: float = 0.5  # neck vertices above this fraction of neck->head count as head


# --- cache location ----------------------------------------------------------------------------

def _anny_version() -> str:
    try:
        return importlib.metadata.version("anny")
    except importlib.metadata.PackageNotFoundError:
        return "missing"


def cache_key(config: AnnyBuildConfig = AnnyBuildConfig()) -> str:
    """Short hash of the build config, the cache format, the anny version and the default body
    (the BPS subset is sampled on it)."""
    blob = json.dumps({"format": CACHE_FORMAT, "anny": _anny_version(),
                       "config": dataclasses.asdict(config), "default_shape": DEFAULT_SHAPE,
                       "skin_segments": _SKIN_SEGMENTS}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def cache_path(cache_dir: str | Path | None = None,
               config: AnnyBuildConfig = AnnyBuildConfig()) -> Path:
    """Where the built model lives: ``<model cache>/anny-<rig>-<topology>-<key>.safetensors``."""
    root = Path(cache_dir) if cache_dir is not None else model_cache_dir()
    return root / f"anny-{config.rig}-{config.topology}-{cache_key(config)}.safetensors"


# --- phenotype -> blend-shape coefficients -------------------------------------------------------

def _interpolation_weights(value: Tensor, anchors: Tensor) -> Tensor:
    """Piecewise-linear "hat" weights of ``value`` on ``anchors`` (anny's interpolation).

    Args:
        value: (B,) phenotype values; clamped to the anchor range (anny does not extrapolate).
        anchors: (n,) increasing anchor values.
    Returns:
        (B, n) weights, two non-zero per row, summing to 1.
    """
    n = len(anchors)
    # torch.where, not clamp, so a value on a boundary keeps its one-sided gradient (as anny).
    value = torch.where(value < anchors[0], anchors[0], value)
    value = torch.where(value > anchors[-1], anchors[-1], value)
    idx = torch.searchsorted(anchors, value.detach().contiguous(), side="left").clamp(1, n - 1)
    lower, upper = anchors[idx - 1], anchors[idx]
    alpha = ((value - lower) / (upper - lower))[:, None]                       # (B, 1)
    one_hot = torch.nn.functional.one_hot
    return ((1 - alpha) * one_hot(idx - 1, n).to(value.dtype)
            + alpha * one_hot(idx, n).to(value.dtype))


def mask_to_factor_index(mask: Tensor) -> Tensor:
    """(M, L) column indices of the ones in each row of a 0/1 ``mask`` (M, C), padded with C.

    Lets :func:`phenotype_coefficients` multiply each macro blend shape's <= L (6 for anny) factors
    instead of all C = 26 columns: 4x less work, and 8x less in the backward pass, for per-frame
    shapes (B=240: 25 -> 8 ms forward).
    """
    ones = mask > 0.5
    width = int(ones.sum(dim=1).max())
    index = torch.full((mask.shape[0], width), mask.shape[1], dtype=torch.int64)
    for r in range(mask.shape[0]):
        cols = torch.nonzero(ones[r]).flatten()
        index[r, :len(cols)] = cols
    return index


def phenotype_coefficients(shape: Tensor, variations: list[tuple[str, list[str]]],
                           anchors: dict[str, Tensor], mask: Tensor, projection: Tensor,
                           factor_index: Tensor | None = None) -> Tensor:
    """anny's phenotype -> blend-shape coefficients, re-implemented in plain torch.

    A copy of ``anny.models.phenotype.phenotype_blendshape_weights`` (+ its compact projection),
    so loading the body never imports anny (~1 s plus warp start-up per process); a test checks
    it against anny's own function.

    Args:
        shape: (B, 6) phenotype values in [0, 1], ``SHAPE_LABELS`` order.
        variations: (feature, variation names) in anny's ``PHENOTYPE_VARIATIONS`` order.
        anchors: feature -> (n,) interpolation anchors (all features but race).
        mask: (M, 26) which variations each macro blend shape multiplies.
        projection: (M, K) macro blend shapes -> anny's compact basis.
        factor_index: optional ``mask_to_factor_index(mask)`` (same result, faster).
    Returns:
        (B, K) blend-shape coefficients.
    """
    batch = shape.shape[0]
    columns = []
    for feature, names in variations:
        if feature == "race":
            # race values all 0.5 -> normalised to equal thirds, as anny does
            columns.append(shape.new_full((batch, len(names)), 1.0 / len(names)))
            continue
        if feature in SHAPE_LABELS:
            value = shape[:, SHAPE_LABELS.index(feature)]
        else:
            value = shape.new_full((batch,), _HIDDEN_PHENOTYPE_VALUE)
        columns.append(_interpolation_weights(value, anchors[feature]))
    weights = torch.cat(columns, dim=1)                                         # (B, 26)
    # each macro blend shape is the product of its variations' weights        # (B, M)
    if factor_index is None:
        macro = torch.prod(weights[:, None, :] * mask + (1 - mask), dim=-1)
    else:
        padded = torch.cat([weights, weights.new_ones(batch, 1)], dim=1)       # (B, 27)
        macro = torch.prod(padded[:, factor_index], dim=-1)    # (B, M, L) -> (B, M)
    return macro @ projection                                                   # (B, K)


# --- build ---------------------------------------------------------------------------------------

def _import_anny(anny_cache_dir: Path):
    """Import anny with its own cache under ours (it reads ANNY_CACHE_DIR at import)."""
    anny_cache_dir.mkdir(parents=True, exist_ok=True)
    os.environ["ANNY_CACHE_DIR"] = str(anny_cache_dir)
    try:
        import anny
        import anny.paths
    except ImportError as e:
        raise DependencyError(f"the anny body model needs the 'anny' package: "
                              f"pip install anny==0.6.2 ({e})") from e
    anny.paths.set_anny_cache_path(anny_cache_dir)  # in case anny was imported before
    return anny


def _fold_bones(labels: list[str], parents: list[int]) -> np.ndarray:
    """(n_bones,) index of the SMPL-X joint each anny bone's weights go to.

    A body bone maps to its joint; any other bone to its nearest body ancestor; a bone with no
    body ancestor (``Root``) to the pelvis.
    """
    joint_of_bone = {bone: j for j, bone in enumerate(SMPLX_TO_ANNY_BONE)}
    target = np.empty(len(labels), dtype=np.int64)
    for b, label in enumerate(labels):
        k = b
        while k >= 0 and labels[k] not in joint_of_bone:
            k = parents[k]
        target[b] = joint_of_bone[labels[k]] if k >= 0 else 0
    return target


def _check_tree(labels: list[str], parents: list[int]) -> list[int]:
    """Indices of the 22 body bones; check their tree is SMPL-X's."""
    missing = [b for b in SMPLX_TO_ANNY_BONE if b not in labels]
    if missing:
        raise PipelineError(f"anny rig lacks body bones {missing}; has {labels}")
    bone_ids = [labels.index(b) for b in SMPLX_TO_ANNY_BONE]
    joint_of = {b: j for j, b in enumerate(bone_ids)}
    for j, b in enumerate(bone_ids[1:], start=1):
        k = parents[b]
        while k >= 0 and k not in joint_of:
            k = parents[k]
        if joint_of.get(k, -1) != SMPLX_PARENTS[j]:
            raise PipelineError(f"anny bone {labels[b]} (SMPL-X {SMPLX_JOINT_NAMES[j]}) has body "
                                f"parent {labels[k] if k >= 0 else None}, expected "
                                f"{SMPLX_TO_ANNY_BONE[SMPLX_PARENTS[j]]}")
    return bone_ids


def _skin_vertices(anny_mod, model, faces: np.ndarray) -> np.ndarray:
    """(N,) int64 vertices of outer-skin faces (no eyeballs, cavities, tongue)."""
    from anny.face_segmentation import get_face_segmentation_mask

    face_mask = get_face_segmentation_mask(model, list(_SKIN_SEGMENTS)).cpu().numpy()
    return np.unique(faces[face_mask]).astype(np.int64)


def _head_vertices(weights: np.ndarray, rest_vertices: np.ndarray, rest_joints: np.ndarray,
                   config: AnnyBuildConfig) -> np.ndarray:
    """(H,) int64 vertices to hide in egocentric views: bound to the head or the neck's top.

    Args:
        weights: (V, 22) folded skinning weights.
        rest_vertices: (V, 3) metres, Y up, the default body.
        rest_joints: (22, 3) metres, Y up.
    """
    neck, head = SMPLX_JOINT_NAMES.index("neck"), SMPLX_JOINT_NAMES.index("head")
    y_cut = rest_joints[neck, 1] + config.neck_top_fraction * (rest_joints[head, 1]
                                                               - rest_joints[neck, 1])
    score = weights[:, head] + weights[:, neck] * (rest_vertices[:, 1] >= y_cut)
    return np.flatnonzero(score >= config.head_weight_min).astype(np.int64)


def build_anny_arrays(config: AnnyBuildConfig = AnnyBuildConfig(),
                      anny_cache_dir: str | Path | None = None,
                      progress: ProgressFn | None = None
                      ) -> tuple[dict[str, Tensor], dict[str, str]]:
    """Build the converted model arrays from anny (slow the first time: anny builds its data).

    Args:
        config: build settings.
        anny_cache_dir: anny's own cache (default ``<model cache>/anny``).
        progress: optional ``progress(done, total, label)``.
    Returns:
        (tensors, metadata) as saved in the cache file; tensors float64 / int64, project frame.
    """
    steps = 6
    t0 = time.perf_counter()
    anny_cache_dir = (Path(anny_cache_dir) if anny_cache_dir is not None
                      else model_cache_dir() / "anny")
    anny_mod = _import_anny(anny_cache_dir)
    from anny.models.model_data import PHENOTYPE_VARIATIONS

    report(progress, 0, steps, "anny: assembling model data (minutes the first time)")
    logger.info("anny body: building rig=%s topology=%s (anny cache %s)", config.rig,
                config.topology, anny_cache_dir)
    if config.topology in ("smplx", "smpl"):
        raise PipelineError(f"topology {config.topology!r} downloads non-commercial data; "
                            f"use 'anny'")
    model = anny_mod.Anny(rig=config.rig, topology=config.topology, phenotypes="default",
                          local_changes="none", facial_actions="none", skinning_method="lbs")
    logger.info("anny body: anny model ready after %.1f s", time.perf_counter() - t0)
    report(progress, 1, steps, "anny: reading rig and blend shapes")
    if tuple(model.phenotype_labels) != SHAPE_LABELS:
        raise PipelineError(f"anny phenotype labels {model.phenotype_labels}, expected "
                            f"{list(SHAPE_LABELS)}")
    if model.local_change_labels or model.facial_action_labels:
        raise PipelineError("anny model has local changes / facial actions; expected none")
    labels, parents = list(model.bone_labels), [int(p) for p in model.bone_parents]
    bone_ids = _check_tree(labels, parents)
    root = labels.index("Root") if "Root" in labels else 0

    to_world = torch.as_tensor(ANNY_TO_WORLD, dtype=torch.float64)
    with torch.no_grad():
        tv = model.template_vertices.double()                                # (V, 3) anny
        vbs = model.blendshapes.double()                                     # (K, V, 3)
        heads = model.template_bone_heads.double()                           # (53, 3)
        hbs = model.bone_heads_blendshapes.double()                          # (K, 53, 3)
        # Root at the origin (anny's identity pose), then into the project frame.
        template_vertices = (tv - heads[root]) @ to_world.T
        vertex_blendshapes = (vbs - hbs[:, root, None]) @ to_world.T
        template_joints = (heads[bone_ids] - heads[root]) @ to_world.T
        joint_blendshapes = (hbs[:, bone_ids] - hbs[:, root, None]) @ to_world.T
    report(progress, 2, steps, "anny: folding skinning weights onto the 22 joints")
    n_vertices = len(tv)
    dense = torch.zeros(n_vertices, len(labels), dtype=torch.float64)
    dense.scatter_add_(1, model.vertex_bone_indices.long(), model.vertex_bone_weights.double())
    fold = torch.as_tensor(_fold_bones(labels, parents))
    skin_weights = torch.zeros(n_vertices, NUM_JOINTS, dtype=torch.float64)
    skin_weights.index_add_(1, fold, dense)
    skin_weights /= skin_weights.sum(dim=1, keepdim=True)
    faces = model.faces.long().cpu()
    if faces.dim() != 2 or faces.shape[1] != 3:
        raise PipelineError(f"anny faces must be triangles (F, 3), got {tuple(faces.shape)}")

    anchors = {k: v.double().cpu() for k, v in model.anchors.named_buffers()}
    variations = [(f, list(names)) for f, names in PHENOTYPE_VARIATIONS.items()]
    mask = model.stacked_phenotype_blend_shapes_mask.double().cpu()
    projection = (model.phenotype_blendshape_projection.double().cpu()
                  if model.phenotype_blendshape_projection is not None
                  else torch.eye(mask.shape[0], dtype=torch.float64))

    report(progress, 3, steps, "anny: sampling skin vertices")
    default = torch.tensor([DEFAULT_SHAPE], dtype=torch.float64)
    coeffs = phenotype_coefficients(default, variations, anchors, mask, projection)  # (1, K)
    rest_v = (template_vertices + torch.einsum("bk,kvc->bvc", coeffs, vertex_blendshapes))[0]
    rest_j = (template_joints + torch.einsum("bk,kjc->bjc", coeffs, joint_blendshapes))[0]
    skin_ids = _skin_vertices(anny_mod, model, faces.numpy())
    bps_ids = farthest_point_sampling(rest_v.numpy(), config.bps_count, seed=config.bps_seed,
                                      candidates=skin_ids)
    report(progress, 4, steps, "anny: head vertices")
    head_ids = _head_vertices(skin_weights.numpy(), rest_v.numpy(), rest_j.numpy(), config)
    _check_frame(rest_v.numpy(), rest_j.numpy())

    tensors = {
        "template_vertices": template_vertices.contiguous(),     # (V, 3) m, Y up
        "vertex_blendshapes": vertex_blendshapes.contiguous(),   # (K, V, 3) m per coefficient
        "template_joints": template_joints.contiguous(),         # (22, 3)
        "joint_blendshapes": joint_blendshapes.contiguous(),     # (K, 22, 3)
        "skin_weights": skin_weights.contiguous(),               # (V, 22)
        "faces": faces.contiguous(),                             # (F, 3)
        "phenotype_mask": mask.contiguous(),                     # (M, 26)
        "phenotype_projection": projection.contiguous(),         # (M, K)
        "skin_vertex_ids": torch.as_tensor(skin_ids),
        "bps_vertex_ids": torch.as_tensor(bps_ids),
        "head_vertex_ids": torch.as_tensor(head_ids),
        **{f"anchors.{k}": v.contiguous() for k, v in anchors.items()},
    }
    metadata = {
        "format": CACHE_FORMAT,
        "anny_version": _anny_version(),
        "config": json.dumps(dataclasses.asdict(config)),
        "shape_labels": json.dumps(list(SHAPE_LABELS)),
        "default_shape": json.dumps(list(DEFAULT_SHAPE)),
        "variations": json.dumps(variations),
        "joint_bones": json.dumps(list(SMPLX_TO_ANNY_BONE)),
    }
    report(progress, 5, steps, "anny: arrays ready")
    logger.info("anny body: %d vertices, %d faces, %d blend shapes, %d skin / %d BPS / %d head "
                "vertices, %.1f s", n_vertices, len(faces), vertex_blendshapes.shape[0],
                len(skin_ids), len(bps_ids), len(head_ids), time.perf_counter() - t0)
    return tensors, metadata


def _check_frame(rest_vertices: np.ndarray, rest_joints: np.ndarray) -> None:
    """Fail the build if the converted body is not upright, facing -Z, right hand at +X."""
    j = {name: rest_joints[i] for i, name in enumerate(SMPLX_JOINT_NAMES)}
    problems = []
    if not j["head"][1] > j["pelvis"][1] > 0:
        problems.append("head above pelvis above the ground (+Y)")
    if not j["right_wrist"][0] > 0 > j["left_wrist"][0]:
        problems.append("right wrist at +X, left at -X")
    if not (j["right_foot"][2] < j["right_ankle"][2] and j["left_foot"][2] < j["left_ankle"][2]):
        problems.append("toes in front of the ankles (-Z)")
    if abs(rest_vertices[:, 1].min()) > 0.02:
        problems.append(f"soles on y=0 (lowest vertex at {rest_vertices[:, 1].min():.3f} m)")
    if problems:
        raise PipelineError("anny body frame conversion failed: expected " + "; ".join(problems))


def build_anny_model(cache_dir: str | Path | None = None,
                     config: AnnyBuildConfig = AnnyBuildConfig(), force: bool = False,
                     progress: ProgressFn | None = None) -> Path:
    """Build the anny body once and save it (atomically) under the model cache.

    Args:
        cache_dir: model cache folder (default ``model_cache_dir()``); anny's own intermediate
            cache goes to ``<cache_dir>/anny``.
        config: build settings.
        force: rebuild even if the file exists.
        progress: optional ``progress(done, total, label)``.
    Returns:
        the cache file's path.
    """
    import safetensors.torch

    root = Path(cache_dir) if cache_dir is not None else model_cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    path = cache_path(root, config)
    if path.exists() and not force:
        logger.info("anny body: cached at %s", path)
        return path
    tensors, metadata = build_anny_arrays(config, anny_cache_dir=root / "anny", progress=progress)
    # float32 on disk (half the size, ~0.1 um round-off); indices stay int64.
    stored = {k: (v.float() if v.is_floating_point() else v).contiguous()
              for k, v in tensors.items()}
    write_bytes(path, safetensors.torch.save(stored, metadata=metadata))
    report(progress, 6, 6, f"anny: saved {path.name}")
    logger.info("anny body: saved %s (%.1f MB)", path, path.stat().st_size / 1e6)
    return path


def load_anny_arrays(path: str | Path) -> tuple[dict[str, Tensor], dict[str, str]]:
    """Read a cache file written by :func:`build_anny_model` (no pickle involved)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        metadata = dict(f.metadata() or {})
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if metadata.get("format") != CACHE_FORMAT:
        raise PipelineError(f"{path}: body cache format {metadata.get('format')!r}, expected "
                            f"{CACHE_FORMAT!r}; rebuild it (circle model build)")
    return tensors, metadata


# --- the model -----------------------------------------------------------------------------------

class AnnyBody(BodyModel):
    """anny as a :class:`BodyModel` (semantics in ``circle_core.body.base``).

    Shape: (B, 6) phenotype values in [0, 1] - gender (0 male, 1 female), age (0 baby, 1/3
    child, 2/3 young adult, 1 old), muscle, weight, height, proportions - clamped to anny's
    range, [0, 1] (age [-1/3, 1], -1/3 newborn), with no gradient outside it.
    ``default_shape`` is an average young adult, 1.70 m tall.

    Rest pose: anny's A-pose, soles on y = 0, the ground point between the feet (anny's ``Root``
    bone) at the origin; the rest pelvis joint is then at about (0, 0.90, -0.04) m for the
    default shape, 1.70 m tall (it moves with the phenotype: ``rest_joints(shape)[:, 0]``).
    """

    name = "anny"

    def __init__(self, tensors: dict[str, Tensor], metadata: dict[str, str],
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32):
        super().__init__()
        self.metadata = dict(metadata)
        self.shape_labels = tuple(json.loads(metadata["shape_labels"]))
        self.shape_dim = len(self.shape_labels)
        self._default_shape = tuple(json.loads(metadata["default_shape"]))
        self._variations = [(f, list(n)) for f, n in json.loads(metadata["variations"])]

        def buf(name: str, value: Tensor) -> None:
            value = value.to(device=device, dtype=dtype if value.is_floating_point() else None)
            self.register_buffer(name, value.contiguous(), persistent=False)

        template_vertices = tensors["template_vertices"]
        buf("template_vertices", template_vertices)                        # (V, 3)
        buf("vertex_blendshapes", tensors["vertex_blendshapes"])           # (K, V, 3)
        buf("template_joints", tensors["template_joints"])                 # (22, 3)
        buf("joint_blendshapes", tensors["joint_blendshapes"])             # (K, 22, 3)
        buf("skin_weights", tensors["skin_weights"])                       # (V, 22)
        buf("phenotype_mask", tensors["phenotype_mask"])                   # (M, 26)
        buf("phenotype_projection", tensors["phenotype_projection"])       # (M, K)
        self.register_buffer("phenotype_factor_index",                      # (M, 6)
                             mask_to_factor_index(tensors["phenotype_mask"]).to(device),
                             persistent=False)
        self._anchor_names = sorted(k.split(".", 1)[1] for k in tensors if k.startswith("anchors."))
        for k in self._anchor_names:
            buf(f"anchor_{k}", tensors[f"anchors.{k}"])
        self.num_vertices = int(template_vertices.shape[0])
        self.faces = tensors["faces"].cpu().numpy().astype(np.int64)
        self.skin_vertex_ids = tensors["skin_vertex_ids"].cpu().numpy().astype(np.int64)
        self.bps_vertex_ids = tensors["bps_vertex_ids"].cpu().numpy().astype(np.int64)
        self.head_vertex_ids = tensors["head_vertex_ids"].cpu().numpy().astype(np.int64)

    def _reference_buffer(self) -> Tensor:
        return self.template_vertices

    @classmethod
    def load(cls, cache_dir: str | Path | None = None, device: str | torch.device = "cpu",
             dtype: torch.dtype = torch.float32,
             config: AnnyBuildConfig = AnnyBuildConfig()) -> "AnnyBody":
        """Load the cached model, building it first if this machine has none (minutes)."""
        path = cache_path(cache_dir, config)
        if not path.exists():
            logger.warning("anny body: no cached model at %s; building it now (1-3 min, once)",
                           path)
            build_anny_model(cache_dir, config)
        try:
            tensors, metadata = load_anny_arrays(path)
        except Exception as e:  # truncated / foreign file (safetensors raises its own type)
            logger.warning("anny body: unreadable cache %s (%s); rebuilding it", path, e)
            build_anny_model(cache_dir, config, force=True)
            tensors, metadata = load_anny_arrays(path)
        return cls(tensors, metadata, device=device, dtype=dtype)

    # -- shape --

    def default_shape(self, batch: int = 1) -> Tensor:
        return torch.tensor([self._default_shape], dtype=self.dtype,
                            device=self.device).expand(batch, -1).clone()

    def shape_coefficients(self, shape: Tensor) -> Tensor:
        """(B, 6) phenotype values -> (B, K) anny blend-shape coefficients."""
        anchors = {k: getattr(self, f"anchor_{k}") for k in self._anchor_names}
        return phenotype_coefficients(shape, self._variations, anchors, self.phenotype_mask,
                                      self.phenotype_projection, self.phenotype_factor_index)

    def _rest_joints_from(self, coeffs: Tensor) -> Tensor:
        # rest[b, j] = template[j] + sum_k coeffs[b, k] * blendshape[k, j]     # (B, 22, 3)
        return self.template_joints + torch.einsum("bk,kjc->bjc", coeffs, self.joint_blendshapes)

    def _rest_vertices_from(self, coeffs: Tensor, vertex_ids: Tensor | None) -> Tensor:
        if vertex_ids is None:
            template, blend = self.template_vertices, self.vertex_blendshapes
        else:
            template = self.template_vertices[vertex_ids]
            blend = self.vertex_blendshapes[:, vertex_ids]
        n_blend, n = blend.shape[:2]
        # one (B, K) @ (K, 3N) product                                         # (B, N, 3)
        return template + (coeffs @ blend.reshape(n_blend, n * 3)).reshape(-1, n, 3)

    def rest_joints(self, shape: Tensor) -> Tensor:
        shape = torch.as_tensor(shape).to(device=self.device, dtype=self.dtype)
        return self._rest_joints_from(self.shape_coefficients(shape))

    def rest_vertices(self, shape: Tensor, vertex_ids: Tensor | None = None) -> Tensor:
        """(B, V or K, 3) metres, rest-pose skin (zero pose, zero trans)."""
        shape = torch.as_tensor(shape).to(device=self.device, dtype=self.dtype)
        ids = None if vertex_ids is None else check_vertex_ids(vertex_ids, self.num_vertices,
                                                               self.device)
        return self._rest_vertices_from(self.shape_coefficients(shape), ids)

    def stature(self, shape: Tensor) -> Tensor:
        """(B,) metres, standing height of the rest mesh (top of the head to the soles)."""
        y = self.rest_vertices(shape)[..., 1]
        return y.amax(dim=1) - y.amin(dim=1)

    def shape_for_stature(self, stature_m: float | Tensor, shape: Tensor | None = None,
                          iterations: int = 30) -> Tensor:
        """Shape vectors whose rest stature is ``stature_m``, by setting the height value.

        For the studio and the fitter's start: the subject's measured height picks anny's
        ``height`` phenotype (the other values come from ``shape``). Stature grows monotonically
        (nearly linearly) with it, so bisection finds it to ~1e-9 of the range.

        Args:
            stature_m: (B,) or scalar metres.
            shape: (B, 6) or (1, 6) the other phenotype values; default ``default_shape``.
        Returns:
            (B, 6) shapes, model dtype, no gradient.
        Raises:
            ConfigError: a stature outside what the height value reaches for those phenotypes.
        """
        from circle_core.errors import ConfigError

        target = torch.as_tensor(stature_m, dtype=self.dtype, device=self.device).reshape(-1)
        base = self.default_shape() if shape is None else torch.as_tensor(shape).to(
            device=self.device, dtype=self.dtype)
        batch = max(len(target), base.shape[0])
        base, target = base.expand(batch, -1).clone(), target.expand(batch)
        h = self.shape_labels.index("height")
        lo = torch.zeros(batch, dtype=self.dtype, device=self.device)
        hi = torch.ones(batch, dtype=self.dtype, device=self.device)
        with torch.no_grad():
            for bound, value in ((lo, 0.0), (hi, 1.0)):
                base[:, h] = value
                reach = self.stature(base)
                bad = (target < reach) if value == 0.0 else (target > reach)
                if bool(bad.any()):
                    i = int(torch.nonzero(bad)[0])
                    raise ConfigError(None, f"stature {float(target[i]):.3f} m is out of reach "
                                            f"for phenotype {base[i].tolist()}: expected "
                                            f"{'>=' if value == 0.0 else '<='} "
                                            f"{float(reach[i]):.3f} m", where="height_m")
            for _ in range(iterations):
                mid = 0.5 * (lo + hi)
                base[:, h] = mid
                taller = self.stature(base) > target
                hi = torch.where(taller, mid, hi)
                lo = torch.where(taller, lo, mid)
            base[:, h] = 0.5 * (lo + hi)
        return base

    # -- pose --

    def forward(self, shape: Tensor, root_orient: Tensor, pose_body: Tensor, trans: Tensor,
                vertex_ids: Tensor | None = None, return_vertices: bool = True) -> BodyOutput:
        """See :meth:`BodyModel.forward`."""
        shape, root_orient, pose_body, trans = check_pose_inputs(
            shape, root_orient, pose_body, trans, self.shape_dim, self.dtype, self.device)
        if (shape.shape[0] > 1 and not (shape.requires_grad and torch.is_grad_enabled())
                and bool((shape == shape[:1]).all())):
            # one body repeated: skin it as a shared body (12x faster for the full mesh). Not with
            # a gradient: every row must then get its own.
            shape = shape[:1]
        # 1. Shape: phenotype -> blend-shape coefficients -> rest joints.   # (Bs, 22, 3)
        coeffs = self.shape_coefficients(shape)
        rest_joints = self._rest_joints_from(coeffs)
        # 2. Pose: local rotations, forward kinematics.                       # (B, 22, 3, 3)
        global_rotmats, posed_joints = posed_skeleton(pose_rotmats(root_orient, pose_body),
                                                      rest_joints)
        vertices = None
        if return_vertices:
            ids = (None if vertex_ids is None
                   else check_vertex_ids(vertex_ids, self.num_vertices, self.device))
            # 3. Rest skin of the requested vertices, then LBS over the 22 joints.  # (B, N, 3)
            rest_vertices = self._rest_vertices_from(coeffs, ids)
            weights = self.skin_weights if ids is None else self.skin_weights[ids]
            vertices = linear_blend_skinning(rest_vertices, weights, global_rotmats,
                                             rest_joints, posed_joints) + trans[:, None]
        return BodyOutput(joints=posed_joints + trans[:, None], vertices=vertices,
                          joint_rotmats=global_rotmats)
