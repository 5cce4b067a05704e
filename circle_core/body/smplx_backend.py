"""SMPL-X as an optional body backend, for users who have the model files.

SMPL-X (Pavlakos et al. 2019) and the ``smplx`` package are under non-commercial licences, so
neither ships here: the user installs the package (``pip install smplx``) and points
``$CIRCLE_SMPLX_DIR`` at the folder holding ``SMPLX_NEUTRAL.npz`` (or its ``smplx/`` subfolder).
Both are imported / read only when this backend is asked for.

The model file is read with ``np.load(allow_pickle=False)`` (never unpickled): only the plain
arrays it needs, so ``smplx.create`` (which unpickles) is not used; the maths is the package's
own ``smplx.lbs.lbs`` (pose blend shapes included).

Frame: native SMPL-X is Y up, facing +Z, left hand at +X. To give the same semantics as every
backend (``circle_core.body.base``: facing -Z, right hand at +X, soles on y = 0 at rest) the body
is turned 180 degrees about Y and lifted so its lowest rest vertex is at y = 0 (per shape):
``x_world = F @ x_smplx - ground(betas) + trans`` with ``F = diag(-1, 1, -1)``, and every
axis-angle ``w`` goes to SMPL-X as ``F @ w``. Parameters in a ``body_model = "smplx"`` file are
therefore in the project frame, not native SMPL-X (convert with ``to_native_pose``).

There is no vertex-subset fast path: ``vertex_ids`` selects rows of the full mesh.

UNTESTED here: neither the package nor model files are available on this machine; the tests that
exercise it skip without ``$CIRCLE_SMPLX_DIR``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from circle_core.body.base import (
    NUM_BPS_VERTICES,
    NUM_JOINTS,
    BodyModel,
    BodyOutput,
    check_pose_inputs,
    check_vertex_ids,
    pose_rotmats,
    posed_skeleton,
)
from circle_core.body.sampling import farthest_point_sampling
from circle_core.errors import DependencyError

SMPLX_DIR_ENV = "CIRCLE_SMPLX_DIR"
INSTALL_HINT = ("SMPL-X needs the smplx package (pip install smplx) and the model files from "
                "https://smpl-x.is.tue.mpg.de (non-commercial licence), with "
                f"${SMPLX_DIR_ENV} set to the folder holding SMPLX_NEUTRAL.npz")
NUM_SMPLX_JOINTS = 55  # body 22 + jaw + 2 eyes + 2 x 15 hand joints
# SMPL-X native -> project frame: 180 degrees about Y (a proper rotation, its own inverse).
SMPLX_TO_WORLD = np.diag([-1.0, 1.0, -1.0])
_HEAD_JOINTS = (15, 22, 23, 24)  # head, jaw, left eye, right eye
_NECK_JOINT = 12
_NPZ_KEYS = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "kintree_table", "weights")


@dataclass(frozen=True)
class SmplxConfig:
    """Which SMPL-X model to load and how its fixed vertex subsets are chosen."""

    gender: str = "neutral"         # neutral | male | female (SMPLX_<GENDER>.npz)
    num_betas: int = 10             # shape components used (the AMASS / CIRCLE release use 10)
    bps_count: int = NUM_BPS_VERTICES  # paper's K = 699 sampled body vertices
    bps_seed: int = 0               # seed of the first farthest-point pick
    head_weight_min: float = 0.5    # head vertex: weight to head/jaw/eyes (+ neck top) >= this
    neck_top_fraction: float = 0.5  # neck vertices above this fraction of neck->head count as head


def _import_smplx_lbs():
    try:
        from smplx.lbs import blend_shapes, lbs, vertices2joints
    except ImportError as e:
        raise DependencyError(f"{INSTALL_HINT} ({e})") from e
    return lbs, blend_shapes, vertices2joints


def find_model_file(model_dir: str | Path | None = None, gender: str = "neutral") -> Path:
    """The ``SMPLX_<GENDER>.npz`` under ``model_dir`` (default ``$CIRCLE_SMPLX_DIR``)."""
    if model_dir is None:
        model_dir = os.environ.get(SMPLX_DIR_ENV)
        if not model_dir:
            raise DependencyError(f"${SMPLX_DIR_ENV} is not set. {INSTALL_HINT}")
    root = Path(model_dir).expanduser()
    name = f"SMPLX_{gender.upper()}.npz"
    for candidate in (root / name, root / "smplx" / name, root):
        if candidate.is_file() and candidate.name.upper() == name.upper():
            return candidate
    raise DependencyError(f"{root}: no {name} there or in {root / 'smplx'}. {INSTALL_HINT}")


def load_smplx_arrays(path: Path) -> dict[str, np.ndarray]:
    """The plain arrays of an SMPL-X ``.npz``, read without unpickling anything."""
    arrays = {}
    try:
        with np.load(path, allow_pickle=False) as z:
            for key in _NPZ_KEYS:
                if key not in z.files:
                    raise DependencyError(f"{path}: missing array {key!r}; expected an SMPL-X "
                                          f"model file with {list(_NPZ_KEYS)}")
                arrays[key] = np.asarray(z[key])
    except ValueError as e:  # an object array needed pickle
        raise DependencyError(f"{path}: cannot read without unpickling ({e}); re-save the "
                              f"model arrays as plain numpy arrays") from e
    except OSError as e:
        raise DependencyError(f"{path}: unreadable SMPL-X model file ({e})") from e
    return arrays


def to_native_pose(axis_angle: Tensor) -> Tensor:
    """Project-frame axis-angle (..., 3) -> native SMPL-X axis-angle (and back: F = F^-1)."""
    flip = axis_angle.new_tensor([-1.0, 1.0, -1.0])
    return axis_angle * flip


class SmplxBody(BodyModel):
    """SMPL-X as a :class:`BodyModel` (semantics in ``circle_core.body.base``, frame above).

    Shape: (B, num_betas) betas. Rest pose: SMPL-X's T-pose, turned to face -Z and lifted to
    stand on y = 0; the rest pelvis is then at about (0, 0.9 to 1.0, 0) m.
    """

    name = "smplx"

    def __init__(self, arrays: dict[str, np.ndarray], config: SmplxConfig = SmplxConfig(),
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32):
        super().__init__()
        self._lbs, self._blend_shapes, self._vertices2joints = _import_smplx_lbs()
        self.config = config
        self.shape_dim = config.num_betas
        self.shape_labels = tuple(f"beta{i}" for i in range(config.num_betas))

        def buf(name: str, value: np.ndarray) -> None:
            self.register_buffer(name, torch.as_tensor(np.ascontiguousarray(value)).to(
                device=device, dtype=dtype), persistent=False)

        shapedirs = arrays["shapedirs"]
        if shapedirs.shape[-1] < config.num_betas:
            raise DependencyError(f"SMPL-X shapedirs has {shapedirs.shape[-1]} components, "
                                  f"fewer than num_betas={config.num_betas}")
        posedirs = arrays["posedirs"]
        buf("v_template", arrays["v_template"])                                  # (V, 3)
        buf("shapedirs", shapedirs[:, :, :config.num_betas])                     # (V, 3, S)
        buf("posedirs", posedirs.reshape(-1, posedirs.shape[-1]).T)              # (P, 3V)
        buf("J_regressor", arrays["J_regressor"])                                # (55, V)
        buf("lbs_weights", arrays["weights"])                                    # (V, 55)
        parents = arrays["kintree_table"][0].astype(np.int64)
        parents[0] = -1
        self.register_buffer("smplx_parents", torch.as_tensor(parents, device=device),
                             persistent=False)
        if tuple(parents[:NUM_JOINTS]) != tuple(self.parents):
            raise DependencyError(f"SMPL-X file's first 22 parents {parents[:NUM_JOINTS].tolist()} "
                                  f"differ from {list(self.parents)}")
        self.num_vertices = int(arrays["v_template"].shape[0])
        self.faces = arrays["f"].astype(np.int64)

        rest_world = arrays["v_template"] @ SMPLX_TO_WORLD.T
        rest_world = rest_world - np.array([0.0, rest_world[:, 1].min(), 0.0])
        self.bps_vertex_ids = farthest_point_sampling(rest_world, config.bps_count,
                                                      seed=config.bps_seed)
        weights = arrays["weights"]
        joints = arrays["J_regressor"] @ rest_world                              # (55, 3)
        y_cut = joints[_NECK_JOINT, 1] + config.neck_top_fraction * (joints[15, 1]
                                                                     - joints[_NECK_JOINT, 1])
        score = (weights[:, list(_HEAD_JOINTS)].sum(axis=1)
                 + weights[:, _NECK_JOINT] * (rest_world[:, 1] >= y_cut))
        self.head_vertex_ids = np.flatnonzero(score >= config.head_weight_min).astype(np.int64)

    def _reference_buffer(self) -> Tensor:
        return self.v_template

    @classmethod
    def load(cls, model_dir: str | Path | None = None, config: SmplxConfig = SmplxConfig(),
             device: str | torch.device = "cpu",
             dtype: torch.dtype = torch.float32) -> "SmplxBody":
        """Load from ``model_dir`` (default ``$CIRCLE_SMPLX_DIR``); DependencyError if absent."""
        _import_smplx_lbs()  # fail early with the install hint
        return cls(load_smplx_arrays(find_model_file(model_dir, config.gender)), config,
                   device=device, dtype=dtype)

    def default_shape(self, batch: int = 1) -> Tensor:
        return torch.zeros(batch, self.shape_dim, dtype=self.dtype, device=self.device)

    def _flip(self) -> Tensor:
        return self.v_template.new_tensor([-1.0, 1.0, -1.0])

    def _shaped(self, shape: Tensor) -> tuple[Tensor, Tensor]:
        """Native rest vertices (Bs, V, 3) and the ground height (Bs,) of their lowest vertex."""
        v_shaped = self.v_template + self._blend_shapes(shape, self.shapedirs)
        return v_shaped, v_shaped[..., 1].amin(dim=1)

    def rest_joints(self, shape: Tensor) -> Tensor:
        shape = torch.as_tensor(shape).to(device=self.device, dtype=self.dtype)
        v_shaped, ground = self._shaped(shape)
        joints = self._vertices2joints(self.J_regressor, v_shaped)[:, :NUM_JOINTS]
        return joints * self._flip() - ground[:, None, None] * self._up()

    def _up(self) -> Tensor:
        return self.v_template.new_tensor([0.0, 1.0, 0.0])

    def forward(self, shape: Tensor, root_orient: Tensor, pose_body: Tensor, trans: Tensor,
                vertex_ids: Tensor | None = None, return_vertices: bool = True) -> BodyOutput:
        """See :meth:`BodyModel.forward` (full-mesh skinning even with ``vertex_ids``)."""
        shape, root_orient, pose_body, trans = check_pose_inputs(
            shape, root_orient, pose_body, trans, self.shape_dim, self.dtype, self.device)
        batch = root_orient.shape[0]
        betas = shape.expand(batch, -1)
        # 1. Native SMPL-X pose: ours turned by F, zero jaw / eyes / hands.    # (B, 55 * 3)
        full_pose = torch.zeros(batch, NUM_SMPLX_JOINTS, 3, dtype=self.dtype, device=self.device)
        full_pose = torch.cat([to_native_pose(root_orient)[:, None], to_native_pose(pose_body),
                               full_pose[:, NUM_JOINTS:]], dim=1).reshape(batch, -1)
        # 2. smplx's own LBS (shape + pose blend shapes).            # (B, V, 3), (B, 55, 3)
        vertices, joints = self._lbs(betas, full_pose, self.v_template, self.shapedirs,
                                     self.posedirs, self.J_regressor, self.smplx_parents,
                                     self.lbs_weights)
        # 3. Into the project frame, standing on y = 0, plus trans.
        _, ground = self._shaped(shape)
        offset = trans[:, None] - ground.expand(batch)[:, None, None] * self._up()  # (B, 1, 3)
        joints = joints[:, :NUM_JOINTS] * self._flip() + offset
        # Global rotations in the project frame: FK of our local rotations (no offsets needed).
        global_rotmats, _ = posed_skeleton(pose_rotmats(root_orient, pose_body),
                                           torch.zeros_like(joints))
        out_vertices = None
        if return_vertices:
            out_vertices = vertices * self._flip() + offset
            if vertex_ids is not None:
                out_vertices = out_vertices[:, check_vertex_ids(vertex_ids, self.num_vertices,
                                                                self.device)]
        return BodyOutput(joints=joints, vertices=out_vertices, joint_rotmats=global_rotmats)
