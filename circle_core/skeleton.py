"""The SMPL-X 22-joint body tree and batched forward kinematics for any joint tree.

A tree is a ``parents`` sequence in which every parent precedes its children: ``parents[0] == -1``
(the root) and ``0 <= parents[j] < j`` otherwise. Forward kinematics uses SMPL semantics:

- ``offsets[j]`` is joint j's rest position relative to its parent, in the parent's frame
  (``offsets[0]`` is the root's rest position); from rest joints,
  ``offsets = rest[j] - rest[parent[j]]`` (:func:`offsets_from_rest_joints`);
- ``local_rotmats[j]`` rotates joint j's frame relative to its parent's (``v_parent = R @ v_j``);
- ``global_rotmats[0] = local_rotmats[0]``, ``global_rotmats[j] = global_rotmats[p] @ local_rotmats[j]``;
- ``positions[0] = root_translation + offsets[0]``,
  ``positions[j] = positions[p] + global_rotmats[p] @ offsets[j]``.

So with identity rotations and zero translation the joints sit at their rest positions, and the
root rotates about its own joint (as SMPL's ``trans`` + ``root_orient`` do). A BVH maps onto this
with offsets = the OFFSET lines (per frame, when joints carry position channels).

:func:`forward_kinematics` is torch (differentiable, any batch shape); :func:`forward_kinematics_np`
is numpy for ingest, vectorised over frames and looping over the J joints only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from circle_core.errors import ConfigError

SMPLX_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist",
)
SMPLX_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19,
)
NUM_BODY_JOINTS = len(SMPLX_PARENTS)  # 22


@dataclass
class FKResult:
    """Forward kinematics output (torch tensors or numpy arrays, like the inputs).

    Attributes:
        global_rotmats: (..., J, 3, 3) joint orientations in the world (root's parent) frame.
        positions: (..., J, 3) joint positions, units and frame of offsets / root_translation.
    """

    global_rotmats: torch.Tensor | np.ndarray
    positions: torch.Tensor | np.ndarray


def topological_check(parents: Sequence[int]) -> tuple[int, ...]:
    """Check that ``parents`` is a single tree with every parent before its children.

    Args:
        parents: (J,) parent index per joint, -1 for the root.
    Returns:
        the parents as a tuple of ints.
    Raises:
        ConfigError: naming the first bad joint and what was expected.
    """
    values = np.asarray(parents)
    if values.ndim != 1 or len(values) == 0:
        raise ConfigError(None, f"parents must be a non-empty (J,) sequence, got shape "
                                f"{values.shape}", where="parents")
    if not np.issubdtype(values.dtype, np.integer):
        if not np.issubdtype(values.dtype, np.floating) or np.any(values != np.round(values)):
            raise ConfigError(None, f"parents must be integers, got dtype {values.dtype}",
                              where="parents")
    result = tuple(int(p) for p in values)
    if result[0] != -1:
        raise ConfigError(None, f"joint 0 must be the root (parent -1), got parent {result[0]}",
                          where="parents[0]")
    for j, p in enumerate(result[1:], start=1):
        if not 0 <= p < j:
            raise ConfigError(None, f"joint {j} has parent {p}: expected 0 <= parent < {j} "
                                    f"(parents must precede children, one root)",
                              where=f"parents[{j}]")
    return result


def children(parents: Sequence[int]) -> tuple[tuple[int, ...], ...]:
    """Children of each joint, in index order.

    Args:
        parents: (J,) parent index per joint, -1 for the root (checked).
    Returns:
        J tuples; entry j lists the joints whose parent is j.
    """
    parents = topological_check(parents)
    kids: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            kids[p].append(j)
    return tuple(tuple(k) for k in kids)


def offsets_from_rest_joints(rest_joints, parents: Sequence[int] = SMPLX_PARENTS):
    """Parent-relative offsets from rest-pose joint positions (SMPL: ``rest[j] - rest[parent]``).

    Args:
        rest_joints: (..., J, 3) rest-pose joint positions, any units / frame (numpy or torch).
        parents: (J,) parent index per joint, -1 for the root.
    Returns:
        (..., J, 3) offsets, same type and units; offsets[..., 0, :] = rest_joints[..., 0, :].
    """
    parents = topological_check(parents)
    _check_joints(rest_joints, len(parents), (3,), "rest_joints")
    parent_index = [max(p, 0) for p in parents]
    keep = np.array([0.0] + [1.0] * (len(parents) - 1))[:, None]  # the root keeps its position
    if isinstance(rest_joints, torch.Tensor):
        keep = torch.as_tensor(keep, dtype=rest_joints.dtype, device=rest_joints.device)
    return rest_joints - rest_joints[..., parent_index, :] * keep


def _check_joints(x, n_joints: int, tail: tuple[int, ...], name: str) -> None:
    """Raise ValueError unless x is (..., J, *tail)."""
    want = (n_joints,) + tail
    if x.ndim < len(want) or tuple(x.shape[x.ndim - len(want):]) != want:
        layout = "(..., " + ", ".join(str(d) for d in want) + ")"
        raise ValueError(f"{name} must be {layout}, not {tuple(x.shape)}")


def forward_kinematics(local_rotmats: torch.Tensor, offsets: torch.Tensor,
                       root_translation: torch.Tensor | None = None,
                       parents: Sequence[int] = SMPLX_PARENTS) -> FKResult:
    """Batched, differentiable forward kinematics (torch), semantics in the module docstring.

    Batch dimensions of the three inputs broadcast together (e.g. offsets (J, 3) shared by all
    frames, or (B, J, 3) per body).

    Args:
        local_rotmats: (..., J, 3, 3) parent-relative joint rotations.
        offsets: (..., J, 3) rest offsets in the parent's frame; offsets[0] = root rest position.
        root_translation: (..., 3) added to the root's position, same units; None for zero.
        parents: (J,) parent index per joint, -1 for the root; parents precede children.
    Returns:
        FKResult with global_rotmats (..., J, 3, 3) and positions (..., J, 3), units of offsets.
    """
    parents = topological_check(parents)
    n_joints = len(parents)
    _check_joints(local_rotmats, n_joints, (3, 3), "local_rotmats")
    _check_joints(offsets, n_joints, (3,), "offsets")
    offsets = offsets.to(local_rotmats.dtype)
    batch = torch.broadcast_shapes(local_rotmats.shape[:-3], offsets.shape[:-2])
    if root_translation is not None:
        if root_translation.shape[-1:] != (3,):
            raise ValueError(f"root_translation must be (..., 3), not {tuple(root_translation.shape)}")
        root_translation = root_translation.to(local_rotmats.dtype)
        batch = torch.broadcast_shapes(batch, root_translation.shape[:-1])
    # 1. Root: its rotation, and its rest position moved by the translation.  # (..., 3, 3), (..., 3)
    rot = [local_rotmats[..., 0, :, :]]
    pos = [offsets[..., 0, :] if root_translation is None else root_translation + offsets[..., 0, :]]
    # 2. Down the tree; lists + stack, not in-place writes, so autograd sees a clean graph.
    for j in range(1, n_joints):
        p = parents[j]
        rot.append(rot[p] @ local_rotmats[..., j, :, :])                      # (..., 3, 3)
        pos.append(pos[p] + (rot[p] @ offsets[..., j, :, None])[..., 0])     # (..., 3)
    global_rotmats = torch.stack([r.expand(batch + (3, 3)) for r in rot], dim=-3)
    positions = torch.stack([x.expand(batch + (3,)) for x in pos], dim=-2)
    return FKResult(global_rotmats=global_rotmats, positions=positions)


def forward_kinematics_np(local_rotmats: np.ndarray, offsets: np.ndarray,
                          root_translation: np.ndarray | None = None,
                          parents: Sequence[int] = SMPLX_PARENTS) -> FKResult:
    """numpy forward kinematics, same semantics and shapes as :func:`forward_kinematics`.

    Vectorised over the batch (frames), one matmul pair per joint. The joints axis is moved to the
    front so each per-joint matmul runs on contiguous (F, 3, 3) blocks: 3.5x faster than writing
    strided ``[:, j]`` slices (measured 355k vs 97k frames/s, 22 joints, 100k frames, float64).

    Args:
        local_rotmats: (..., J, 3, 3) parent-relative joint rotations.
        offsets: (..., J, 3) rest offsets in the parent's frame; offsets[0] = root rest position.
        root_translation: (..., 3) added to the root's position, same units; None for zero.
        parents: (J,) parent index per joint, -1 for the root; parents precede children.
    Returns:
        FKResult of numpy arrays: global_rotmats (..., J, 3, 3), positions (..., J, 3), C-contiguous.
    """
    parents = topological_check(parents)
    n_joints = len(parents)
    local_rotmats = np.asarray(local_rotmats)
    offsets = np.asarray(offsets)
    _check_joints(local_rotmats, n_joints, (3, 3), "local_rotmats")
    _check_joints(offsets, n_joints, (3,), "offsets")
    arrays = [local_rotmats, offsets]
    if root_translation is not None:
        root_translation = np.asarray(root_translation)
        if root_translation.shape[-1:] != (3,):
            raise ValueError(f"root_translation must be (..., 3), not {root_translation.shape}")
        arrays.append(root_translation)
    dtype = np.result_type(*arrays, np.float32)
    batch = np.broadcast_shapes(local_rotmats.shape[:-3], offsets.shape[:-2],
                                *([] if root_translation is None else [root_translation.shape[:-1]]))
    # 1. Joints first, contiguous, full batch.  # (J, ..., 3, 3) and (J, ..., 3, 1)
    local = np.ascontiguousarray(np.moveaxis(
        np.broadcast_to(local_rotmats, batch + (n_joints, 3, 3)), -3, 0), dtype=dtype)
    offs = np.moveaxis(offsets.astype(dtype, copy=False), -2, 0)[..., None]
    glob = np.empty((n_joints,) + batch + (3, 3), dtype=dtype)
    pos = np.empty((n_joints,) + batch + (3,), dtype=dtype)
    # 2. Root.
    glob[0] = local[0]
    pos[0] = offs[0][..., 0] if root_translation is None else root_translation + offs[0][..., 0]
    # 3. Down the tree: G_j = G_p @ R_j, x_j = x_p + G_p @ o_j.
    for j in range(1, n_joints):
        p = parents[j]
        np.matmul(glob[p], local[j], out=glob[j])
        pos[j] = pos[p] + (glob[p] @ offs[j])[..., 0]
    return FKResult(global_rotmats=np.ascontiguousarray(np.moveaxis(glob, 0, -3)),
                    positions=np.ascontiguousarray(np.moveaxis(pos, 0, -2)))


__all__ = [
    "SMPLX_JOINT_NAMES", "SMPLX_PARENTS", "NUM_BODY_JOINTS", "FKResult", "topological_check",
    "children", "offsets_from_rest_joints", "forward_kinematics", "forward_kinematics_np",
]
