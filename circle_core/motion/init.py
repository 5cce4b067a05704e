"""The paper's motion initialization (Sec. 4, Fig. 6b): a constant pose walked to the goal.

Given the start pose X_0, the goal wrist position g and the sequence length T:

1. X_c is one pose shared by the whole dataset: the medoid of the sequences' final poses (an actual
   captured pose, so its rotations are valid; a mean of rotations would not be), stored without its
   heading so it can be turned to face any direction.
2. X_c, turned to the start heading, is translated so the reaching wrist sits exactly on g: that
   is the last frame X^_T.
3. Frames 1..T-1 keep X_c's local rotations; the root translation is linearly interpolated from
   X_0's to X^_T's, and the joints follow by forward kinematics.

X_c has no heading of its own in our world (the dataset's reaches face every way), so it is
turned to the start pose's heading (default, the paper's "constant pose" read per sequence) or,
optionally (``DataConfig.init_heading = "goal"``), to face the goal from the start.

Everything here works in one frame (the sequence's canonical frame in practice); X_c is kept per
reaching hand, since a right-hand reach pose ending with the left wrist on g makes no sense.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from circle_core.errors import ConfigError
from circle_core.motion.representation import (
    NUM_JOINTS,
    PELVIS,
    POSE_DIM,
    RIGHT_WRIST,
    fk_joints,
    heading_yaw,
    pose_state,
    rot_y,
    split_state,
)


@dataclass
class ConstantPose:
    """X_c: local joint rotations of one pose, heading removed (the root faces -Z).

    Attributes:
        local_rotmats: (22, 3, 3) local rotations; the root's is its orientation relative to a
            body facing -Z.
        source: where it came from (e.g. the medoid sequence's name), for checkpoints and logs.
    """

    local_rotmats: Tensor
    source: str = ""

    def to_dict(self) -> dict:
        return {"local_rotmats": self.local_rotmats.detach().cpu().to(torch.float32).clone(),
                "source": self.source}

    @classmethod
    def from_dict(cls, d: dict) -> "ConstantPose":
        return cls(torch.as_tensor(d["local_rotmats"]), str(d.get("source", "")))


def remove_heading(state: Tensor) -> Tensor:
    """(22, 3, 3) local rotations of a (201,) pose state with its heading yaw taken out."""
    parts = split_state(state)
    rot = parts.rotmats()
    yaw = heading_yaw(parts.joints)
    root = rot_y(-yaw).to(rot.dtype) @ rot[0]
    return torch.cat([root[None], rot[1:]], dim=0)


def constant_pose_medoid(final_states: Tensor, names: list[str] | None = None,
                         chunk: int = 1024) -> ConstantPose:
    """X_c as the medoid of final poses, compared by heading-free, pelvis-centred joint positions.

    Args:
        final_states: (N, 201) the last pose state of each sequence, any frame per sequence.
        names: optional (N,) sequence names, to record which one was picked.
        chunk: rows per block of the (N, N) distance matrix (memory bound).
    Returns:
        the ConstantPose of the sequence minimising the summed mean-joint distance to all others.
    """
    if final_states.ndim != 2 or final_states.shape[1] != POSE_DIM or len(final_states) == 0:
        raise ConfigError(None, f"final_states must be (N >= 1, {POSE_DIM}), not "
                                f"{tuple(final_states.shape)}", where="constant_pose_medoid")
    parts = split_state(final_states.to(torch.float64))
    yaw = heading_yaw(parts.joints)                                          # (N,)
    rel = parts.joints - parts.joints[:, PELVIS:PELVIS + 1]                  # (N, 22, 3)
    rel = rel @ rot_y(-yaw).transpose(-1, -2)                                # heading removed
    flat = rel.reshape(len(rel), NUM_JOINTS, 3)
    cost = torch.zeros(len(flat), dtype=torch.float64)
    for s in range(0, len(flat), chunk):
        block = flat[s:s + chunk]                                            # (b, 22, 3)
        # mean over joints of |a_j - b_j|, for every pair (b, N)
        d = torch.linalg.norm(block[:, None] - flat[None], dim=-1).mean(-1)
        cost[s:s + chunk] = d.sum(1)
    best = int(torch.argmin(cost))
    source = names[best] if names is not None else f"index {best}"
    return ConstantPose(remove_heading(final_states[best].to(torch.float64)).to(torch.float32),
                        source=source)


def goal_heading(start_state: Tensor, goal: Tensor) -> Tensor:
    """Yaw (radians) facing from the start pelvis towards the goal on the floor plane."""
    d = goal - split_state(start_state).root_translation
    return torch.atan2(-d[0], -d[2])


def initialize_motion(start_state: Tensor, offsets: Tensor, goal: Tensor, n_frames: int,
                      constant: ConstantPose, hand_joint: int = RIGHT_WRIST,
                      heading_yaw_rad: Tensor | float | None = None) -> Tensor:
    """The naive initial motion X_0, X^_1 .. X^_{T-1} (paper Sec. 4, "Motion Initialization").

    Args:
        start_state: (201,) X_0, the captured start pose.
        offsets: (22, 3) metres, the subject's bone offsets (``skeleton_offsets``).
        goal: (3,) metres, the goal wrist position g, same frame as ``start_state``.
        n_frames: T >= 2, frames including X_0; the last one has the wrist on g.
        constant: X_c.
        hand_joint: the reaching wrist (21 right, 20 left).
        heading_yaw_rad: the heading X_c is turned to; default X_0's (``goal_heading`` faces g).
    Returns:
        (T, 201) pose states; row 0 equals ``start_state``.
    """
    if n_frames < 2:
        raise ConfigError(None, f"n_frames must be >= 2, got {n_frames}", where="initialize_motion")
    dtype = start_state.dtype
    x0 = split_state(start_state)
    # 1. X_c turned to the start heading.                                   # (22, 3, 3)
    rot = constant.local_rotmats.to(dtype=dtype, device=start_state.device).clone()
    yaw = heading_yaw(x0.joints) if heading_yaw_rad is None else torch.as_tensor(heading_yaw_rad, dtype=dtype)
    rot[0] = rot_y(yaw).to(dtype) @ rot[0]
    # 2. Translate so the wrist is on g: FK is linear in the root translation.
    joints_at_origin = fk_joints(rot, torch.zeros(3, dtype=dtype), offsets.to(dtype))  # (22, 3)
    p_last = goal.to(dtype) - joints_at_origin[hand_joint]
    # 3. Root translation lerp from X_0 to X^_T; joints = FK(X_c, p_t).     # (T, 3)
    alpha = torch.linspace(0.0, 1.0, n_frames, dtype=dtype)[:, None]
    p = (1.0 - alpha) * x0.root_translation[None] + alpha * p_last[None]
    joints = joints_at_origin[None] + p[:, None, :]
    states = pose_state(p, joints, rot[None].expand(n_frames, NUM_JOINTS, 3, 3))
    states[0] = start_state
    return states


def initialize_batch(start_states: Tensor, offsets: Tensor, goals: Tensor, lengths: np.ndarray,
                     constants: list[ConstantPose], hand_joints: np.ndarray, n_frames: int) -> Tensor:
    """:func:`initialize_motion` for a batch, zero-padded to ``n_frames``.

    Args:
        start_states: (B, 201); offsets: (B, 22, 3); goals: (B, 3); lengths: (B,) frames T_b;
        constants: (B,) X_c per sequence; hand_joints: (B,) wrist index; n_frames >= max T_b.
    Returns:
        (B, n_frames, 201) pose states, zeros after each sequence's end.
    """
    out = start_states.new_zeros((len(start_states), n_frames, POSE_DIM))
    for b in range(len(start_states)):
        t = int(lengths[b])
        out[b, :t] = initialize_motion(start_states[b], offsets[b], goals[b], t, constants[b],
                                       int(hand_joints[b]))
    return out


__all__ = ["ConstantPose", "remove_heading", "constant_pose_medoid", "goal_heading", "initialize_motion",
           "initialize_batch"]
