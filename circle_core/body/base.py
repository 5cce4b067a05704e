"""The body-model interface every backend implements, and the skinning math they share.

A body model maps (shape, pose, translation) to 22 SMPL-X joints and a skin mesh in the project's
world frame (metres, Y up, -Z forward, right-handed). Semantics are SMPL-like and identical for
every backend, so the studio, the marker fitter, the renderer and training never care which one
is loaded:

- the zero pose is the model's rest pose (anny: its A-pose), standing on y = 0 with zero ``trans``;
  the body faces -Z, its right hand side is +X;
- every joint's local rotation is expressed in world-aligned rest axes, so forward kinematics is
  ``R_g[j] = R_g[parent] @ R_local[j]``,
  ``p[j] = p[parent] + R_g[parent] @ (rest[j] - rest[parent])`` (``circle_core.skeleton``);
- ``root_orient`` rotates the whole body about the rest pelvis joint;
- ``trans`` is added to everything, so with the zero pose ``joints = rest_joints + trans``.

Skinning is linear blend skinning over the 22 joints: each joint's transform maps its rest frame
to its posed frame, ``x -> R_g[j] @ (x - rest[j]) + p[j]``, and a vertex moves by the
weight-blended transforms of the joints it is bound to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from circle_core.rotations import axis_angle_to_matrix
from circle_core.skeleton import (
    SMPLX_JOINT_NAMES,
    SMPLX_PARENTS,
    forward_kinematics,
    offsets_from_rest_joints,
)

NUM_JOINTS = len(SMPLX_PARENTS)  # 22
NUM_BPS_VERTICES = 699  # the paper's K sampled body vertices


@dataclass
class BodyOutput:
    """What a body model's forward returns.

    Attributes:
        joints: (B, 22, 3) metres, Y-up world, SMPL-X joint order.
        vertices: (B, V, 3) metres, Y-up world; (B, K, 3) when ``vertex_ids`` was given;
            None when ``return_vertices=False``.
        joint_rotmats: (B, 22, 3, 3) global joint rotations relative to the rest pose
            (world-aligned rest frames: identity at the zero pose with zero root_orient).
    """

    joints: Tensor
    vertices: Tensor | None
    joint_rotmats: Tensor


class BodyModel(torch.nn.Module):
    """Abstract body model; :class:`AnnyBody` and :class:`SmplxBody` implement it.

    Attributes:
        name: ``"anny"`` or ``"smplx"``; written into the body ``.npz`` as ``body_model``.
        num_vertices: V, vertices of the full mesh.
        faces: (F, 3) int64 triangle vertex indices, counter-clockwise seen from outside.
        shape_dim: S, length of a shape vector (anny: 6 phenotype values in [0, 1]).
        shape_labels: S names of the shape values.
        joint_names: the 22 SMPL-X joint names.
        parents: the 22 SMPL-X parents (``circle_core.skeleton.SMPLX_PARENTS``).
        bps_vertex_ids: (699,) int64 fixed farthest-point-sampled skin vertices (paper's K=699).
        head_vertex_ids: (H,) int64 vertices hidden for egocentric rendering (head + top of neck).
    """

    name: str
    num_vertices: int
    faces: np.ndarray
    shape_dim: int
    shape_labels: tuple[str, ...]
    joint_names: tuple[str, ...] = SMPLX_JOINT_NAMES
    parents: tuple[int, ...] = SMPLX_PARENTS
    bps_vertex_ids: np.ndarray
    head_vertex_ids: np.ndarray

    @property
    def dtype(self) -> torch.dtype:
        return self._reference_buffer().dtype

    @property
    def device(self) -> torch.device:
        return self._reference_buffer().device

    def _reference_buffer(self) -> Tensor:
        return next(self.buffers())

    def default_shape(self, batch: int = 1) -> Tensor:
        """(batch, S) the backend's average body, model dtype and device."""
        raise NotImplementedError

    def rest_joints(self, shape: Tensor) -> Tensor:
        """Rest-pose joints, zero pose and zero trans.

        Args:
            shape: (B, S) shape vectors.
        Returns:
            (B, 22, 3) metres, Y-up world, SMPL-X order.
        """
        raise NotImplementedError

    def forward(self, shape: Tensor, root_orient: Tensor, pose_body: Tensor, trans: Tensor,
                vertex_ids: Tensor | None = None, return_vertices: bool = True) -> BodyOutput:
        """Pose the body (semantics in the module docstring). Batched and differentiable.

        Args:
            shape: (B, S) or (1, S) shape vectors; (1, S) shares one body across the batch,
                which is cheaper for the full mesh.
            root_orient: (B, 3) axis-angle, radians, rotation of the body about the rest pelvis.
            pose_body: (B, 21, 3) or (B, 63) axis-angle, radians, joints 1..21 in SMPL-X order,
                each in world-aligned rest axes relative to its parent.
            trans: (B, 3) metres, added to every joint and vertex.
            vertex_ids: optional (K,) int64 vertex indices: skin only these (fast path, e.g. the
                ~50 marker vertices of the fitter); rows equal the full mesh's rows.
            return_vertices: False to skip skinning (joints only).
        Returns:
            BodyOutput with joints (B, 22, 3), vertices (B, V or K, 3) or None, joint_rotmats.
        """
        raise NotImplementedError


# --- shared math -------------------------------------------------------------------------------

def check_pose_inputs(shape: Tensor, root_orient: Tensor, pose_body: Tensor, trans: Tensor,
                      shape_dim: int, dtype: torch.dtype, device: torch.device
                      ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Validate and normalise forward() inputs to the model dtype / device.

    Returns:
        shape (Bs, S) with Bs in {1, B}, root_orient (B, 3), pose_body (B, 21, 3), trans (B, 3).
    Raises:
        ValueError: naming the argument, expected vs received shape.
    """
    def as_model(x: Tensor, name: str) -> Tensor:
        if not isinstance(x, Tensor):
            x = torch.as_tensor(np.asarray(x))
        return x.to(device=device, dtype=dtype)

    shape, root_orient = as_model(shape, "shape"), as_model(root_orient, "root_orient")
    pose_body, trans = as_model(pose_body, "pose_body"), as_model(trans, "trans")
    if root_orient.dim() != 2 or root_orient.shape[1] != 3:
        raise ValueError(f"root_orient must be (B, 3), not {tuple(root_orient.shape)}")
    batch = root_orient.shape[0]
    if pose_body.dim() == 2 and pose_body.shape[1] == 3 * (NUM_JOINTS - 1):
        pose_body = pose_body.reshape(pose_body.shape[0], NUM_JOINTS - 1, 3)
    if pose_body.shape != (batch, NUM_JOINTS - 1, 3):
        raise ValueError(f"pose_body must be ({batch}, 21, 3) or ({batch}, 63), "
                         f"not {tuple(pose_body.shape)}")
    if trans.shape != (batch, 3):
        raise ValueError(f"trans must be ({batch}, 3), not {tuple(trans.shape)}")
    if shape.dim() != 2 or shape.shape[1] != shape_dim or shape.shape[0] not in (1, batch):
        raise ValueError(f"shape must be ({batch}, {shape_dim}) or (1, {shape_dim}), "
                         f"not {tuple(shape.shape)}")
    return shape, root_orient, pose_body, trans


def check_vertex_ids(vertex_ids: Tensor, num_vertices: int, device: torch.device) -> Tensor:
    """(K,) int64 vertex indices on ``device``, each in [0, num_vertices)."""
    ids = torch.as_tensor(vertex_ids, device=device)
    if ids.dim() != 1 or ids.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"vertex_ids must be a (K,) integer tensor, not {tuple(ids.shape)} "
                         f"{ids.dtype}")
    ids = ids.long()
    if len(ids) and (int(ids.min()) < 0 or int(ids.max()) >= num_vertices):
        raise ValueError(f"vertex_ids must lie in [0, {num_vertices}), got "
                         f"[{int(ids.min())}, {int(ids.max())}]")
    return ids


def pose_rotmats(root_orient: Tensor, pose_body: Tensor) -> Tensor:
    """Local joint rotations from axis-angle.

    Args:
        root_orient: (B, 3) radians.
        pose_body: (B, 21, 3) radians.
    Returns:
        (B, 22, 3, 3) local rotation matrices, SMPL-X joint order.
    """
    return axis_angle_to_matrix(torch.cat([root_orient[:, None], pose_body], dim=1))


def posed_skeleton(local_rotmats: Tensor, rest_joints: Tensor) -> tuple[Tensor, Tensor]:
    """Forward kinematics of the 22-joint tree with world-aligned rest frames.

    Args:
        local_rotmats: (B, 22, 3, 3) local joint rotations.
        rest_joints: (B, 22, 3) or (1, 22, 3) metres, rest-pose joints.
    Returns:
        global_rotmats (B, 22, 3, 3) and posed joints (B, 22, 3), metres, before ``trans``.
    """
    fk = forward_kinematics(local_rotmats, offsets_from_rest_joints(rest_joints, SMPLX_PARENTS),
                            parents=SMPLX_PARENTS)
    return fk.global_rotmats, fk.positions


def linear_blend_skinning(rest_vertices: Tensor, skin_weights: Tensor, global_rotmats: Tensor,
                          rest_joints: Tensor, posed_joints: Tensor) -> Tensor:
    """Linear blend skinning over the 22 joints.

    Joint j's transform is ``x -> R_j @ (x - rest_j) + p_j = R_j @ x + t_j`` with
    ``t_j = p_j - R_j @ rest_j``; a vertex is ``sum_j w_vj (R_j @ x + t_j)``.

    Args:
        rest_vertices: (Bs, N, 3) metres, Bs in {1, B}: rest-pose vertices (a shared body or one
            per batch element).
        skin_weights: (N, 22) per-vertex joint weights, rows summing to 1.
        global_rotmats: (B, 22, 3, 3) global joint rotations.
        rest_joints: (Bs, 22, 3) metres, rest-pose joints.
        posed_joints: (B, 22, 3) metres, posed joints.
    Returns:
        (B, N, 3) metres, posed vertices (no ``trans``).
    """
    batch, n_joints = global_rotmats.shape[:2]
    t = posed_joints - (global_rotmats @ rest_joints[..., None])[..., 0]        # (B, J, 3)
    affine = torch.cat([global_rotmats, t[..., None]], dim=-1)                  # (B, J, 3, 4)
    if rest_vertices.shape[0] == 1 and batch > 1:
        # One body for the whole batch: fold the weights into the vertices once,
        # X[n, (j, k)] = w[n, j] * [x_n, 1][k], then a single (N, 4J) @ (4J, 3B) product:
        # no (B, N, 3, 4) per-vertex transforms in memory (158 MB at B=240, full mesh).
        homo = torch.cat([rest_vertices[0], rest_vertices.new_ones(rest_vertices.shape[1], 1)],
                         dim=-1)                                                # (N, 4)
        folded = (skin_weights[:, :, None] * homo[:, None, :]).reshape(len(homo), -1)  # (N, 4J)
        per_joint = affine.permute(1, 3, 0, 2).reshape(n_joints * 4, batch * 3)  # (4J, 3B)
        return (folded @ per_joint).reshape(-1, batch, 3).transpose(0, 1)       # (B, N, 3)
    # One body per batch element: blend the transforms per vertex (smplx.lbs style),
    # blended[b, n] = sum_j w[n, j] * affine[b, j], then one batched 3x3 product per vertex
    # (baddbmm: 3x faster than einsum + broadcast matmul, measured 229 vs 764 ms, B=240 full mesh).
    n_vertices = rest_vertices.shape[1]
    blended = torch.matmul(skin_weights, affine.reshape(batch, n_joints, 12))  # (B, N, 12)
    blended = blended.reshape(batch * n_vertices, 3, 4)
    points = rest_vertices.expand(batch, -1, -1).reshape(batch * n_vertices, 3, 1)
    return torch.baddbmm(blended[..., 3:], blended[..., :3], points).reshape(batch, n_vertices, 3)
