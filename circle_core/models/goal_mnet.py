"""The GOAL baseline: GOAL's MNet (Taheri et al. 2022), reimplemented from the facts in peers.md.

GOAL's code is under a non-commercial licence, so nothing here is copied from it; the layer layout
and the input/output lists follow peers.md:

- ResBlock(Fin, Fout, 256): Linear -> BN -> LeakyReLU(0.2) -> Linear -> BN, plus a shortcut
  (identity, or LeakyReLU(Linear) when the sizes differ), summed, LeakyReLU.
- MNet: BN(input) -> RB(in -> 2048) -> Dropout 0.3 -> RB([input, h] -> 1024) -> Dropout ->
  RB(1024 -> 1024) -> Dropout -> RB(1024 -> 2048) -> linear heads for the next 10 frames: per-joint
  6D pose, root translation, sampled body vertices (and, here, the reaching wrist), all as deltas
  from the current frame.
- Input, in the frame of the current pose (heading + floor position, "re-canonicalised"): the past
  5 frames' 6D pose and root translation, the body shape (our skeleton's bone offsets), the
  current sampled vertices and their velocities, their offsets to the goal pose's vertices and
  exp(-5 d) of those distances, the wrist's offset to the goal g and exp(-5 d), and a BPS encoding
  of the goal's surroundings (a ball basis around g; ``features.bps.ball_basis``).
- Autoregressive: predict 10 frames, append, re-canonicalise to the newest frame, repeat.

For CIRCLE (paper footnote 1) the goal pose is the ground-truth final pose rather than GNet's
output. Training is teacher-forced on ground-truth windows; generation runs until the sequence
length (the metrics compare frame by frame with the ground truth), optionally capped.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from circle_core.models.config import GoalMNetConfig, LossConfig
from circle_core.motion.representation import (
    NUM_JOINTS,
    PELVIS,
    fk_joints,
    heading_yaw,
    pose_state,
    rot_y,
    split_state,
)
from circle_core.rotations import sixd_to_matrix

ROT_DIM = NUM_JOINTS * 6


class ResBlock(nn.Module):
    """GOAL's residual block (peers.md)."""

    def __init__(self, fin: int, fout: int, n_neurons: int = 256):
        super().__init__()
        self.fc1, self.bn1 = nn.Linear(fin, n_neurons), nn.BatchNorm1d(n_neurons)
        self.fc2, self.bn2 = nn.Linear(n_neurons, fout), nn.BatchNorm1d(fout)
        self.shortcut = None if fin == fout else nn.Linear(fin, fout)
        self.act = nn.LeakyReLU(0.2)

    def forward(self, x: Tensor) -> Tensor:
        h = self.bn2(self.fc2(self.act(self.bn1(self.fc1(x)))))
        s = x if self.shortcut is None else self.act(self.shortcut(x))
        return self.act(h + s)


def input_dim(cfg: GoalMNetConfig, goal_bps_points: int) -> int:
    """Size of the MNet input vector."""
    k = cfg.num_vertices
    return (cfg.past_frames * (ROT_DIM + 3) + NUM_JOINTS * 3 + 3 * k * 3 + k + 4
            + goal_bps_points * 3)


def frame_dim(cfg: GoalMNetConfig) -> int:
    """Outputs per predicted frame: 6D pose, root translation, vertices, wrist."""
    return ROT_DIM + 3 + cfg.num_vertices * 3 + 3


class GoalMNet(nn.Module):
    """GOAL's MNet. ``forward(x (B, in)) -> (B, future_frames, frame_dim)`` deltas, local frame."""

    def __init__(self, config: GoalMNetConfig = GoalMNetConfig(), goal_bps_points: int = 1024):
        super().__init__()
        cfg = config
        self.config, self.goal_bps_points = cfg, goal_bps_points
        n_in = input_dim(cfg, goal_bps_points)
        h1, h2, h3, h4 = cfg.hidden
        self.bn_in = nn.BatchNorm1d(n_in)
        self.rb1 = ResBlock(n_in, h1, cfg.resblock_hidden)
        self.rb2 = ResBlock(n_in + h1, h2, cfg.resblock_hidden)
        self.rb3 = ResBlock(h2, h3, cfg.resblock_hidden)
        self.rb4 = ResBlock(h3, h4, cfg.resblock_hidden)
        self.drop = nn.Dropout(cfg.dropout)
        f, k = cfg.future_frames, cfg.num_vertices
        self.head_pose = nn.Linear(h4, f * ROT_DIM)
        self.head_trans = nn.Linear(h4, f * 3)
        self.head_verts = nn.Linear(h4, f * k * 3)
        self.head_wrist = nn.Linear(h4, f * 3)
        for head in (self.head_pose, self.head_trans, self.head_verts, self.head_wrist):
            nn.init.normal_(head.weight, std=1e-3)  # start near "stand still"
            nn.init.zeros_(head.bias)

    def forward(self, x: Tensor) -> Tensor:
        x0 = self.bn_in(x)
        h = self.drop(self.rb1(x0))
        h = self.drop(self.rb2(torch.cat([x0, h], dim=-1)))
        h = self.drop(self.rb3(h))
        h = self.rb4(h)
        b, f = x.shape[0], self.config.future_frames
        return torch.cat([self.head_pose(h).reshape(b, f, -1), self.head_trans(h).reshape(b, f, -1),
                          self.head_verts(h).reshape(b, f, -1), self.head_wrist(h).reshape(b, f, -1)],
                         dim=-1)


# --- local frames -----------------------------------------------------------------------------------

@dataclass
class LocalFrame:
    """The current pose's frame: ``x_local = Ry(-yaw) (x - origin)``; yaw (B,), origin (B, 3)."""

    yaw: Tensor
    origin: Tensor

    @classmethod
    def of(cls, joints: Tensor) -> "LocalFrame":
        """joints: (B, 22, 3) of the current frame."""
        origin = joints[:, PELVIS].clone()
        origin[:, 1] = 0.0
        return cls(heading_yaw(joints), origin)

    def points_in(self, x: Tensor) -> Tensor:
        """(B, ..., 3) points -> local."""
        shape = x.shape
        flat = x.reshape(shape[0], -1, 3) - self.origin[:, None]
        return (flat @ rot_y(-self.yaw).to(x.dtype).transpose(-1, -2)).reshape(shape)

    def points_out(self, x: Tensor) -> Tensor:
        """(B, ..., 3) local points -> the outer frame."""
        shape = x.shape
        flat = x.reshape(shape[0], -1, 3) @ rot_y(self.yaw).to(x.dtype).transpose(-1, -2)
        return (flat + self.origin[:, None]).reshape(shape)

    def vectors(self, x: Tensor, inverse: bool = False) -> Tensor:
        """(B, ..., 3) direction vectors rotated into (or, inverse, out of) the local frame."""
        shape = x.shape
        r = rot_y(self.yaw if inverse else -self.yaw).to(x.dtype)
        return (x.reshape(shape[0], -1, 3) @ r.transpose(-1, -2)).reshape(shape)

    def rot6d(self, r6: Tensor, inverse: bool = False) -> Tensor:
        """(B, ..., 22, 6) local rotations: only the root's (its two columns) turns."""
        root = self.vectors(r6[..., 0, :].reshape(r6.shape[:-2] + (2, 3)), inverse)
        return torch.cat([root.reshape(r6.shape[:-2] + (1, 6)), r6[..., 1:, :]], dim=-2)


# --- inputs and targets -------------------------------------------------------------------------------

@dataclass
class GoalContext:
    """Per-sequence constants of a batch (outer = start-canonical frame).

    Attributes:
        offsets: (B, 22, 3) bone offsets; goal: (B, 3) metres; hand: (B,) int64 wrist joint;
        goal_bps: (B, P, 3) metres, ball-basis deltas around the goal (outer frame axes);
        goal_verts: (B, K, 3) metres, the goal pose's sampled vertices.
    """

    offsets: Tensor
    goal: Tensor
    hand: Tensor
    goal_bps: Tensor
    goal_verts: Tensor


def build_input(past_states: Tensor, past_verts: Tensor, ctx: GoalContext
                ) -> tuple[Tensor, LocalFrame]:
    """The MNet input of each batch element at its current (last) frame.

    Args:
        past_states: (B, P, 201) the past P frames (oldest first), outer frame; joints must be
            valid for the last one (heading and wrist come from them).
        past_verts: (B, 2, K, 3) the previous and current sampled vertices, outer frame.
        ctx: the sequences' constants.
    Returns:
        x (B, in_dim) and the current local frame.
    """
    b = past_states.shape[0]
    cur = split_state(past_states[:, -1])
    frame = LocalFrame.of(cur.joints)
    past = split_state(past_states)
    rot = frame.rot6d(past.rot6d).reshape(b, -1)                             # (B, P*132)
    trans = frame.points_in(past.root_translation).reshape(b, -1)           # (B, P*3)
    verts = frame.points_in(past_verts)                                      # (B, 2, K, 3)
    vel = verts[:, 1] - verts[:, 0]
    to_goal_pose = frame.points_in(ctx.goal_verts) - verts[:, 1]            # (B, K, 3)
    wrist = cur.joints[torch.arange(b), ctx.hand]                            # (B, 3)
    to_goal = frame.vectors(ctx.goal - wrist)                                # (B, 3)
    goal_bps = frame.vectors(ctx.goal_bps)                                   # (B, P, 3)
    x = torch.cat([rot, trans, ctx.offsets.reshape(b, -1), verts[:, 1].reshape(b, -1),
                   vel.reshape(b, -1), to_goal_pose.reshape(b, -1),
                   torch.exp(-5.0 * to_goal_pose.norm(dim=-1)),
                   to_goal, torch.exp(-5.0 * to_goal.norm(dim=-1, keepdim=True)),
                   goal_bps.reshape(b, -1)], dim=-1)
    return x, frame


@dataclass
class LocalFuture:
    """Future frames in the local frame: rot6d (B, F, 22, 6), trans (B, F, 3), verts (B, F, K, 3),
    wrist (B, F, 3)."""

    rot6d: Tensor
    trans: Tensor
    verts: Tensor
    wrist: Tensor


def decode(out: Tensor, current_state: Tensor, current_verts: Tensor, hand: Tensor,
           frame: LocalFrame) -> LocalFuture:
    """MNet output deltas + the current frame -> predicted future frames (local frame).

    Args:
        out: (B, F, frame_dim); current_state: (B, 201) and current_verts (B, K, 3), outer frame;
        hand: (B,) wrist joint; frame: the current local frame.
    """
    b, f = out.shape[:2]
    k = current_verts.shape[1]
    cur = split_state(current_state)
    rot_c = frame.rot6d(cur.rot6d)                                           # (B, 22, 6)
    trans_c = frame.points_in(cur.root_translation)                         # (B, 3)
    verts_c = frame.points_in(current_verts)                                # (B, K, 3)
    wrist_c = frame.points_in(cur.joints[torch.arange(b), hand])            # (B, 3)
    i = 0
    d_rot = out[..., i:i + ROT_DIM].reshape(b, f, NUM_JOINTS, 6); i += ROT_DIM
    d_trans = out[..., i:i + 3]; i += 3
    d_verts = out[..., i:i + k * 3].reshape(b, f, k, 3); i += k * 3
    d_wrist = out[..., i:i + 3]
    return LocalFuture(rot_c[:, None] + d_rot, trans_c[:, None] + d_trans,
                       verts_c[:, None] + d_verts, wrist_c[:, None] + d_wrist)


def local_targets(future_states: Tensor, future_verts: Tensor, hand: Tensor,
                  frame: LocalFrame) -> LocalFuture:
    """Ground-truth future frames (B, F, 201) / (B, F, K, 3), outer frame -> local."""
    b, f = future_states.shape[:2]
    fut = split_state(future_states)
    wrist = fut.joints[torch.arange(b), :, hand]                             # (B, F, 3)
    return LocalFuture(frame.rot6d(fut.rot6d), frame.points_in(fut.root_translation),
                       frame.points_in(future_verts), frame.points_in(wrist))


def mnet_loss(pred: LocalFuture, target: LocalFuture, current_verts_local: Tensor,
              goal_local: Tensor, weights: LossConfig = LossConfig()) -> tuple[Tensor, dict]:
    """GOAL-style L1 terms: vertices, pose, translation, vertex velocity, wrist-to-goal distance.

    Args:
        pred, target: local futures; current_verts_local: (B, K, 3) the current vertices (local),
        for the first velocity; goal_local: (B, 3) the goal in the local frame.
    """
    def vel(v: Tensor) -> Tensor:
        return torch.diff(torch.cat([current_verts_local[:, None], v], dim=1), dim=1)

    d_pred = (pred.wrist - goal_local[:, None]).norm(dim=-1)
    d_true = (target.wrist - goal_local[:, None]).norm(dim=-1)
    parts = {
        "vertices": (pred.verts - target.verts).abs().mean(),
        "pose": (pred.rot6d - target.rot6d).abs().mean(),
        "trans": (pred.trans - target.trans).abs().mean(),
        "velocity": (vel(pred.verts) - vel(target.verts)).abs().mean(),
        "wrist": (pred.wrist - target.wrist).abs().mean(),
        "goal": (d_pred - d_true).abs().mean(),
    }
    total = (weights.w_vertices * (parts["vertices"] + parts["wrist"]) + weights.w_pose * parts["pose"]
             + weights.w_trans * parts["trans"] + weights.w_velocity * parts["velocity"]
             + weights.w_goal * parts["goal"])
    return total, {k: float(v.detach()) for k, v in parts.items()}


def window_batch(states: Tensor, verts: Tensor, lengths: Tensor, t: Tensor, past: int,
                 future: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Teacher-forcing windows at times t: past frames t-past+1..t and future t+1..t+future,
    indices clamped to [0, length-1] (the start repeats, the end holds: "stop at the goal").

    Args:
        states: (B, T, 201); verts: (B, T, K, 3); lengths: (B,); t: (B,) current frame indices.
    Returns:
        past_states (B, past, 201), past_verts (B, 2, K, 3), future_states (B, future, 201),
        future_verts (B, future, K, 3).
    """
    b = states.shape[0]
    rows = torch.arange(b)[:, None]
    last = (lengths - 1)[:, None]
    p_idx = torch.clamp(t[:, None] + torch.arange(-past + 1, 1)[None], min=0)
    v_idx = torch.clamp(t[:, None] + torch.arange(-1, 1)[None], min=0)
    f_idx = torch.minimum(t[:, None] + torch.arange(1, future + 1)[None], last)
    return states[rows, p_idx], verts[rows, v_idx], states[rows, f_idx], verts[rows, f_idx]


def future_to_states(fut: LocalFuture, frame: LocalFrame, offsets: Tensor) -> tuple[Tensor, Tensor]:
    """Local predictions -> outer-frame pose states (B, F, 201) (joints by FK) and vertices."""
    rot6d = frame.rot6d(fut.rot6d, inverse=True)
    rotmats = sixd_to_matrix(rot6d)                                          # (B, F, 22, 3, 3)
    trans = frame.points_out(fut.trans)
    joints = fk_joints(rotmats, trans, offsets[:, None])
    return pose_state(trans, joints, rotmats), frame.points_out(fut.verts)


@torch.no_grad()
def rollout(model: GoalMNet, start_state: Tensor, start_verts: Tensor, ctx: GoalContext,
            n_frames: int, max_rounds: int = 0) -> Tensor:
    """Generate motions autoregressively, 10 frames a round, re-canonicalising every round.

    Args:
        model: a trained MNet (eval mode is set here).
        start_state: (B, 201) X_0 (outer frame); start_verts: (B, K, 3) its sampled vertices.
        ctx: the sequences' constants.
        n_frames: frames to produce including X_0 (the longest sequence of the batch).
        max_rounds: stop after this many rounds and hold the last pose (0: no cap).
    Returns:
        (B, n_frames, 201) pose states in the outer frame.
    """
    model.eval()
    cfg = model.config
    states = [start_state[:, None]] * cfg.past_frames                        # history, oldest first
    verts = [start_verts[:, None]] * 2
    produced, rounds = 1, 0
    while produced < n_frames:
        if max_rounds and rounds >= max_rounds:
            states.append(states[-1][:, -1:].expand(-1, n_frames - produced, -1))
            break
        past_states = torch.cat(states[-cfg.past_frames:], dim=1)[:, -cfg.past_frames:]
        past_verts = torch.cat(verts[-2:], dim=1)[:, -2:]
        x, frame = build_input(past_states, past_verts, ctx)
        fut = decode(model(x), past_states[:, -1], past_verts[:, -1], ctx.hand, frame)
        new_states, new_verts = future_to_states(fut, frame, ctx.offsets)
        states.append(new_states)
        verts.append(new_verts)
        produced += new_states.shape[1]
        rounds += 1
    return torch.cat(states[cfg.past_frames - 1:], dim=1)[:, :n_frames]


__all__ = ["ResBlock", "GoalMNet", "LocalFrame", "GoalContext", "build_input", "decode",
           "local_targets", "mnet_loss", "window_batch", "future_to_states", "rollout",
           "input_dim", "frame_dim"]
