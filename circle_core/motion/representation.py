"""The paper's pose state (Sec. 4) and the per-sequence canonical frame the models work in.

Pose state per frame, D = 201 values::

    [0:3]     p_t  root translation: the pelvis joint's position, metres
    [3:69]    J_t  global joint positions, 22 x 3, metres
    [69:201]  R_t  local joint rotations, 22 x 6D (first two matrix columns, ``circle_core.rotations``)

"Root translation" is the pelvis joint position rather than the body model's ``trans`` argument:
it moves as a point under the canonical-frame change below (``trans`` does not: it is the pelvis
minus the shape-dependent rest pelvis), and forward kinematics with a zero root offset gives the
joints from (R_t, p_t) alone: ``FK(R, p) = forward_kinematics(R, offsets with offsets[0] = 0, p)``.

Canonical frame: every sequence is expressed relative to its start pose X_0, with the origin on the
floor under the start pelvis and the start heading turned to face -Z (``CanonicalFrame``). The
models never see absolute scene coordinates, so a reach learnt in one room transfers to another.
Heights are kept (floor at y = 0), so the floor stays where it is.

Time: sequences are resampled to 20 FPS and hold at most 240 frames (paper 5.1); batches are padded
with a boolean mask of valid frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from circle_core.rotations import matrix_to_sixd, sixd_to_matrix
from circle_core.skeleton import SMPLX_PARENTS, forward_kinematics, offsets_from_rest_joints

NUM_JOINTS = 22
POSE_DIM = 3 + NUM_JOINTS * 3 + NUM_JOINTS * 6  # 201
TRANS = slice(0, 3)
JOINTS = slice(3, 3 + NUM_JOINTS * 3)
ROT6D = slice(3 + NUM_JOINTS * 3, POSE_DIM)
TARGET_RATE_HZ = 20.0  # paper 5.1: every sequence downsampled to 20 FPS
MAX_FRAMES = 240       # paper 5.1: the model input size
PELVIS, LEFT_HIP, RIGHT_HIP = 0, 1, 2
LEFT_WRIST, RIGHT_WRIST = 20, 21
LEFT_FOOT, RIGHT_FOOT = 10, 11


# --- the pose state --------------------------------------------------------------------------------

def pose_state(root_translation: Tensor, joints: Tensor, local_rotmats: Tensor) -> Tensor:
    """Pack a pose state.

    Args:
        root_translation: (..., 3) metres, pelvis position.
        joints: (..., 22, 3) metres, global joint positions (same frame).
        local_rotmats: (..., 22, 3, 3) local joint rotations (the root's is its global orientation).
    Returns:
        (..., 201) pose states.
    """
    batch = root_translation.shape[:-1]
    return torch.cat([root_translation, joints.reshape(batch + (NUM_JOINTS * 3,)),
                      matrix_to_sixd(local_rotmats).reshape(batch + (NUM_JOINTS * 6,))], dim=-1)


@dataclass
class PoseParts:
    """An unpacked pose state (views of the input).

    Attributes:
        root_translation: (..., 3) metres, pelvis position.
        joints: (..., 22, 3) metres.
        rot6d: (..., 22, 6) local rotations, 6D.
    """

    root_translation: Tensor
    joints: Tensor
    rot6d: Tensor

    def rotmats(self) -> Tensor:
        """(..., 22, 3, 3) local rotation matrices (Gram-Schmidt of the 6D values)."""
        return sixd_to_matrix(self.rot6d)


def split_state(states: Tensor) -> PoseParts:
    """Unpack (..., 201) pose states into root translation, joints and 6D rotations."""
    if states.shape[-1] != POSE_DIM:
        raise ValueError(f"pose states must be (..., {POSE_DIM}), not {tuple(states.shape)}")
    batch = states.shape[:-1]
    return PoseParts(states[..., TRANS], states[..., JOINTS].reshape(batch + (NUM_JOINTS, 3)),
                     states[..., ROT6D].reshape(batch + (NUM_JOINTS, 6)))


def skeleton_offsets(rest_joints: Tensor) -> Tensor:
    """Parent-relative bone offsets with a zero root offset, for FK from the pelvis position.

    Args:
        rest_joints: (..., 22, 3) metres, rest-pose joints of one body shape.
    Returns:
        (..., 22, 3) metres; [..., 0, :] = 0, [..., j, :] = rest[j] - rest[parent(j)].
    """
    offsets = offsets_from_rest_joints(rest_joints, SMPLX_PARENTS).clone()
    offsets[..., 0, :] = 0.0
    return offsets


def fk_joints(local_rotmats: Tensor, root_translation: Tensor, offsets: Tensor) -> Tensor:
    """The paper's FK(R, p): joint positions from local rotations and the pelvis position.

    Args:
        local_rotmats: (..., 22, 3, 3) local rotations.
        root_translation: (..., 3) metres, pelvis position.
        offsets: (..., 22, 3) metres from :func:`skeleton_offsets`, broadcastable.
    Returns:
        (..., 22, 3) metres, same frame as ``root_translation``.
    """
    return forward_kinematics(local_rotmats, offsets, root_translation,
                              parents=SMPLX_PARENTS).positions


def states_from_body(root_orient: Tensor, pose_body: Tensor, joints: Tensor) -> Tensor:
    """Pose states from body-model parameters and the model's joints.

    Args:
        root_orient: (T, 3) axis-angle, radians.
        pose_body: (T, 21, 3) or (T, 63) axis-angle, radians.
        joints: (T, 22, 3) metres, the body model's posed joints (pelvis first).
    Returns:
        (T, 201) pose states in the joints' frame.
    """
    from circle_core.rotations import axis_angle_to_matrix

    pose_body = pose_body.reshape(pose_body.shape[0], NUM_JOINTS - 1, 3)
    rotmats = axis_angle_to_matrix(torch.cat([root_orient[:, None], pose_body], dim=1))
    return pose_state(joints[:, PELVIS], joints, rotmats)


# --- time: 20 FPS, 240 frames, padding ----------------------------------------------------------------

def resample_indices(n_frames: int, src_rate_hz: float, dst_rate_hz: float = TARGET_RATE_HZ,
                     anchor: str = "end") -> np.ndarray:
    """Source frame indices of a downsampled sequence (nearest frame at each target time).

    Nearest-frame picking (not interpolation) keeps every output a real captured pose; at the
    CIRCLE rates (120 -> 20 FPS) it is exactly every 6th frame. ``anchor="end"`` (default) counts
    back from the last frame, so a reach keeps the frame where the wrist is on the goal (the
    success metric's frame) and starts at most one step after the clip does; ``"start"`` counts
    forward from frame 0.

    Args:
        n_frames: source frame count, >= 1.
        src_rate_hz: source rate.
        dst_rate_hz: target rate, <= source rate.
        anchor: "end" or "start".
    Returns:
        (M,) int64 increasing indices into the source covering its whole duration.
    """
    if n_frames < 1 or src_rate_hz <= 0 or dst_rate_hz <= 0:
        raise ValueError(f"need n_frames >= 1 and positive rates, got {n_frames}, {src_rate_hz}, "
                         f"{dst_rate_hz}")
    if anchor not in ("end", "start"):
        raise ValueError(f"anchor must be 'end' or 'start', not {anchor!r}")
    duration_s = (n_frames - 1) / src_rate_hz
    n_out = int(math.floor(duration_s * dst_rate_hz + 1e-9)) + 1
    steps = np.rint(np.arange(n_out) * (src_rate_hz / dst_rate_hz)).astype(np.int64)
    if anchor == "end":
        return np.clip((n_frames - 1) - steps[::-1], 0, n_frames - 1)
    return np.minimum(steps, n_frames - 1)


def pad_frames(x: np.ndarray | Tensor, n_frames: int):
    """Zero-pad (or cut) the first axis to ``n_frames``; returns (padded, mask (n_frames,) bool)."""
    length = min(len(x), n_frames)
    if isinstance(x, Tensor):
        out = x.new_zeros((n_frames,) + tuple(x.shape[1:]))
        out[:length] = x[:length]
        mask = torch.zeros(n_frames, dtype=torch.bool, device=x.device)
    else:
        out = np.zeros((n_frames,) + x.shape[1:], dtype=x.dtype)
        out[:length] = x[:length]
        mask = np.zeros(n_frames, dtype=bool)
    mask[:length] = True
    return out, mask


# --- the canonical frame --------------------------------------------------------------------------

def rot_y(yaw_rad: Tensor) -> Tensor:
    """(..., 3, 3) rotations about +Y by ``yaw_rad`` (...), counter-clockwise seen from above."""
    c, s = torch.cos(yaw_rad), torch.sin(yaw_rad)
    o, z = torch.ones_like(c), torch.zeros_like(c)
    return torch.stack([torch.stack([c, z, s], -1), torch.stack([z, o, z], -1),
                        torch.stack([-s, z, c], -1)], -2)


def heading_yaw(joints: Tensor) -> Tensor:
    """Facing direction of a body as a yaw angle, from its hips.

    The body faces ``up x (right_hip - left_hip)`` projected on the floor; yaw h means facing
    ``(-sin h, 0, -cos h)`` (0 faces -Z, the regions.json convention).

    Args:
        joints: (..., 22, 3) metres, Y up.
    Returns:
        (...) radians.
    """
    across = joints[..., RIGHT_HIP, :] - joints[..., LEFT_HIP, :]
    # up x across with up = +Y: (across_z, 0, -across_x)
    fx, fz = across[..., 2], -across[..., 0]
    return torch.atan2(-fx, -fz)


@dataclass
class CanonicalFrame:
    """Floor origin under the start pelvis, start heading turned to -Z: ``x_c = Ry(-yaw) (x - o)``.

    Attributes:
        yaw_rad: (...) start heading in the world.
        origin: (..., 3) metres, world point (pelvis x, 0, pelvis z) at the start.
    """

    yaw_rad: Tensor
    origin: Tensor

    @classmethod
    def of_start(cls, joints0: Tensor) -> "CanonicalFrame":
        """The frame of a start pose; joints0: (..., 22, 3) metres, Y-up world."""
        origin = joints0[..., PELVIS, :].clone()
        origin[..., 1] = 0.0
        return cls(heading_yaw(joints0), origin)

    def points_to_canonical(self, points: Tensor) -> Tensor:
        """(..., N, 3) world points -> canonical (batch of the frame broadcast over N)."""
        r = rot_y(-self.yaw_rad).to(points.dtype)
        return (points - self.origin[..., None, :].to(points.dtype)) @ r.transpose(-1, -2)

    def points_to_world(self, points: Tensor) -> Tensor:
        """(..., N, 3) canonical points -> world."""
        r = rot_y(self.yaw_rad).to(points.dtype)
        return points @ r.transpose(-1, -2) + self.origin[..., None, :].to(points.dtype)

    def vectors_to_canonical(self, vectors: Tensor) -> Tensor:
        """(..., N, 3) world direction vectors (e.g. BPS deltas) -> canonical."""
        return vectors @ rot_y(-self.yaw_rad).to(vectors.dtype).transpose(-1, -2)

    def states_to_canonical(self, states: Tensor) -> Tensor:
        """(..., T, 201) world pose states -> canonical."""
        return _transform_states(states, rot_y(-self.yaw_rad),
                                 -(rot_y(-self.yaw_rad) @ self.origin[..., None])[..., 0])

    def states_to_world(self, states: Tensor) -> Tensor:
        """(..., T, 201) canonical pose states -> world."""
        return _transform_states(states, rot_y(self.yaw_rad), self.origin)


def _transform_states(states: Tensor, rot: Tensor, shift: Tensor) -> Tensor:
    """Apply ``x -> rot @ x + shift`` to (..., T, 201) states: points move, the root turns."""
    rot = rot.to(states.dtype)[..., None, :, :]        # (..., 1, 3, 3)
    shift = shift.to(states.dtype)[..., None, :]        # (..., 1, 3)
    parts = split_state(states)
    trans = (rot @ parts.root_translation[..., None])[..., 0] + shift
    joints = (rot[..., None, :, :] @ parts.joints[..., None])[..., 0] + shift[..., None, :]
    rotmats = parts.rotmats()
    root = rot @ rotmats[..., 0, :, :]
    rotmats = torch.cat([root[..., None, :, :], rotmats[..., 1:, :, :]], dim=-3)
    return pose_state(trans, joints, rotmats)


__all__ = ["NUM_JOINTS", "POSE_DIM", "TRANS", "JOINTS", "ROT6D", "TARGET_RATE_HZ", "MAX_FRAMES",
           "LEFT_WRIST", "RIGHT_WRIST", "pose_state", "PoseParts", "split_state",
           "skeleton_offsets", "fk_joints", "states_from_body", "resample_indices", "pad_frames",
           "rot_y", "heading_yaw", "CanonicalFrame"]
