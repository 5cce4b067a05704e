"""Stage II: pose and translation of every frame of a clip, for a subject fit by stage I.

The solver is Levenberg-Marquardt over all frames at once (a batch of independent 69-parameter
problems: 22 local joint-rotation increments + translation), with the analytic marker Jacobian of
``circle_core.fitting.latent`` and per-frame damping. Terms per frame:

- data: Geman-McClure robust loss on each visible marker's 3D error (IRLS weights), so a swapped
  or ghost marker stops pulling once it is a few robust scales away; after convergence markers
  beyond ``outlier_mm`` are rejected outright and the frame is solved again;
- pose prior (``circle_core.fitting.priors``), boosted where markers are missing (as MoSh++);
- temporal smoothness (fine level only): each local rotation and the translation against the
  midpoint of the neighbouring frames' current values (Jacobi style: neighbours held fixed
  within an iteration, which keeps the per-frame systems independent).

Coarse to fine: every ``keyframe_stride``-th usable frame is solved from a per-segment
initialisation (the root by rigid SVD alignment of the torso markers, then each segment by a
Procrustes fit of its markers about its joint, parents first) with an annealed robust scale;
keyframes left with a high error or a marker far off are re-initialised from their nearest good
keyframe and solved again (kept only if better); then every frame starts from the slerp
interpolation of the keyframes and takes a few smoothed LM iterations, and the frames that lost
a marker to outlier rejection a few more. Frames with too few markers are interpolated from
their fitted neighbours and flagged (``result.FEW_MARKERS``).

Linear algebra: the normal equations are built in closed form from the markers' lever arms
(``latent.MarkerJacobian``) and solved by a block-sparse Cholesky over the kinematic tree
(``latent.tree_solve``), vectorised over frames - batched LAPACK on 69x69 systems was the
bottleneck (measured: ~10x slower on one core).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from circle_core.body.base import posed_skeleton
from circle_core.errors import FitError
from circle_core.fitting.config import FitConfig
from circle_core.fitting.latent import (
    NUM_JOINTS,
    MarkerJacobian,
    MarkerSkinning,
    tree_solve,
)
from circle_core.fitting.priors import PosePrior, right_jacobian_inverse
from circle_core.fitting.result import FEW_MARKERS, HIGH_ERROR, OUTLIERS, ClipFit
from circle_core.progress import ProgressFn, report
from circle_core.rotations import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_quat_xyzw,
    quat_slerp,
    quat_xyzw_to_matrix,
)
from circle_core.skeleton import SMPLX_JOINT_NAMES, SMPLX_PARENTS

logger = logging.getLogger(__name__)

# Joints whose skinning weight marks a marker as "torso" for the rigid initialisation.
_TORSO = tuple(SMPLX_JOINT_NAMES.index(n) for n in ("pelvis", "spine1", "spine2", "spine3"))
# Chain levels for the coarse level's proximal-to-distal annealing: a marker joins the data term
# once the level of its dominant joint is reached, so distal markers cannot twist proximal joints
# into a wrong basin while those are still far off (distal joints meanwhile rest on the prior).
_CHAIN_LEVEL = {
    "pelvis": 0, "spine1": 0, "spine2": 0, "spine3": 0,
    "left_hip": 1, "right_hip": 1, "left_collar": 1, "right_collar": 1, "neck": 1, "head": 1,
    "left_shoulder": 1, "right_shoulder": 1,
    "left_knee": 2, "right_knee": 2, "left_elbow": 2, "right_elbow": 2,
    "left_ankle": 3, "right_ankle": 3, "left_foot": 3, "right_foot": 3, "left_wrist": 3,
    "right_wrist": 3,
}
_JOINT_LEVEL = tuple(_CHAIN_LEVEL[n] for n in SMPLX_JOINT_NAMES)


@dataclass
class PoseState:
    """Poses of a batch of frames.

    Attributes:
        rotmats: (B, 22, 3, 3) local joint rotations (joint 0 = root orientation).
        trans: (B, 3) metres.
    """

    rotmats: Tensor
    trans: Tensor

    def __getitem__(self, idx) -> "PoseState":
        return PoseState(self.rotmats[idx], self.trans[idx])

    def assign(self, idx, other: "PoseState") -> None:
        self.rotmats[idx] = other.rotmats
        self.trans[idx] = other.trans

    def clone(self) -> "PoseState":
        return PoseState(self.rotmats.clone(), self.trans.clone())


@dataclass
class Smoothing:
    """Targets of the temporal term for a batch (neighbours' midpoints, held fixed).

    Attributes:
        rotmats: (B, 22, 3, 3) target local rotations.
        trans: (B, 3) metres, target translation.
        rot_weight: (B,) metres per radian (0 at clip ends).
        trans_weight: (B,) unitless.
    """

    rotmats: Tensor
    trans: Tensor
    rot_weight: Tensor
    trans_weight: Tensor

    def __getitem__(self, idx) -> "Smoothing":
        return Smoothing(self.rotmats[idx], self.trans[idx], self.rot_weight[idx],
                         self.trans_weight[idx])


class PoseSolver:
    """Batched LM pose solver for one subject's latent markers (module docstring).

    Args:
        rest_positions: (M, 3) metres, the subject's latent markers in the rest pose.
        skin_weights: (M, 22) their skinning weights.
        marker_weights: (M,) data-term weights.
        rest_joints: (22, 3) metres, the subject's rest joints.
        config: FitConfig.
    """

    def __init__(self, rest_positions: Tensor, skin_weights: Tensor, marker_weights: Tensor,
                 rest_joints: Tensor, config: FitConfig):
        self.config = config
        self.p = rest_positions
        self.w = skin_weights
        self.c = marker_weights
        self.rest_joints = rest_joints
        self.dtype, self.device = rest_positions.dtype, rest_positions.device
        self.skinning = MarkerSkinning(rest_positions, skin_weights, rest_joints)
        self.jacobian = MarkerJacobian(self.skinning)
        self.prior = PosePrior.build(rest_joints, dtype=self.dtype, device=self.device)
        # torso markers for the rigid initialisation
        self.torso = skin_weights[:, list(_TORSO)].sum(dim=1) >= 0.5         # (M,)
        idx = torch.arange(3 * NUM_JOINTS, device=self.device).reshape(NUM_JOINTS, 3)
        self._block_index = (idx[:, :, None].expand(-1, -1, 3), idx[:, None, :].expand(-1, 3, -1))
        levels = torch.as_tensor(_JOINT_LEVEL, device=self.device)
        self.level = levels[skin_weights.argmax(dim=1)]                      # (M,)

    # -- helpers --

    def tensor(self, x) -> Tensor:
        return torch.as_tensor(x, dtype=self.dtype, device=self.device)

    def pose_markers(self, state: PoseState) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Posed markers (B, M, 3), carried points q, posed joints P (pre-trans), rotations G."""
        g, p = posed_skeleton(state.rotmats, self.rest_joints[None])
        m, q = self.skinning(g, p, state.trans)
        return m, q, p, g

    def joints(self, state: PoseState) -> Tensor:
        """(B, 22, 3) metres, world joints."""
        _, p = posed_skeleton(state.rotmats, self.rest_joints[None])
        return p + state.trans[:, None]

    def prior_weights(self, vis: Tensor) -> Tensor:
        """(B,) neutral-pull weight, boosted by the fraction of missing markers."""
        missing = 1.0 - vis.to(self.dtype).mean(dim=1)
        return self.config.prior_weight * (1.0 + self.config.prior_missing_boost * missing)

    # -- initialisation --

    def rigid_init(self, obs: Tensor, vis: Tensor) -> PoseState:
        """Rest pose + the rigid (SVD / Kabsch) motion best aligning the rest markers.

        Torso markers are used when at least 3 are visible (limbs move relative to the A-pose),
        otherwise all visible markers.

        Args:
            obs: (B, M, 3) metres (anything where not visible).
            vis: (B, M) bool.
        """
        batch = obs.shape[0]
        torso = vis & self.torso[None]
        use = torch.where((torso.sum(dim=1, keepdim=True) >= 3), torso, vis).to(self.dtype)
        w = use / use.sum(dim=1, keepdim=True).clamp(min=1.0)                # (B, M)
        x = self.p[None].expand(batch, -1, -1)                               # rest markers
        y = torch.where(vis[..., None], obs, torch.zeros_like(obs))
        xm = (w[..., None] * x).sum(dim=1)
        ym = (w[..., None] * y).sum(dim=1)
        cov = torch.einsum("bm,bmi,bmj->bij", w, x - xm[:, None], y - ym[:, None])
        u, _, vh = torch.linalg.svd(cov.double())
        d = torch.sign(torch.linalg.det(vh.transpose(-1, -2) @ u.transpose(-1, -2)))
        fix = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
        rot = (vh.transpose(-1, -2) @ fix @ u.transpose(-1, -2)).to(self.dtype)  # y = R x + t
        pelvis = self.rest_joints[0]
        # model: y = R (x - pelvis) + pelvis + trans
        trans = ym - (rot @ (xm - pelvis)[..., None])[..., 0] - pelvis
        rotmats = torch.eye(3, dtype=self.dtype, device=self.device).repeat(batch, NUM_JOINTS, 1, 1)
        rotmats[:, 0] = rot
        return PoseState(rotmats, trans)

    def segment_init(self, obs: Tensor, vis: Tensor) -> PoseState:
        """Per-segment rotations from the markers, root first (the solver's starting point).

        The root comes from :meth:`rigid_init`; then, parents before children, each joint's
        global rotation is the weighted Procrustes fit, about its joint (placed by the parent's
        rotation), of the rest-pose markers bound to it (skinning weight >= 0.3) to the observed
        ones. A segment with fewer than two such markers visible keeps its parent's rotation
        (local identity). Unlike starting every limb from the A-pose, this finds twisted limbs
        (a reaching arm's upper arm turned 90 degrees) that Gauss-Newton from the A-pose can
        settle wrongly for.

        Args:
            obs: (B, M, 3) metres; vis: (B, M) bool.
        """
        root = self.rigid_init(obs, vis)
        batch = obs.shape[0]
        rest = self.rest_joints
        glob = [root.rotmats[:, 0]]
        pos = [rest[0][None] + root.trans]
        bound = self.w >= 0.3                                               # (M, 22)
        for j in range(1, NUM_JOINTS):
            par = SMPLX_PARENTS[j]
            p_j = pos[par] + (glob[par] @ (rest[j] - rest[par]))                # (B, 3)
            pos.append(p_j)
            sel = torch.nonzero(bound[:, j]).flatten()
            rot = glob[par]
            if len(sel) >= 2:
                wt = self.w[sel, j][None] * vis[:, sel].to(self.dtype)         # (B, n)
                a = self.p[sel] - rest[j]                                      # (n, 3) rest
                y = torch.where(vis[:, sel, None], obs[:, sel], p_j[:, None]) - p_j[:, None]
                cov = torch.einsum("bn,ni,bnj->bij", wt, a, y).double()
                u, sv, vh = torch.linalg.svd(cov)
                d = torch.sign(torch.linalg.det(vh.transpose(-1, -2) @ u.transpose(-1, -2)))
                fix = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d],
                                                   -1))
                fitted = (vh.transpose(-1, -2) @ fix @ u.transpose(-1, -2)).to(self.dtype)
                # two independent directions needed: else the twist is arbitrary
                ok = ((wt > 0).sum(dim=1) >= 2) & (sv[:, 1] > 1e-3 * sv[:, 0].clamp(min=1e-12))
                rot = torch.where(ok[:, None, None], fitted, rot)
            glob.append(rot)
        g = torch.stack(glob, dim=1)                                           # (B, 22, 3, 3)
        parents = torch.as_tensor([max(p, 0) for p in SMPLX_PARENTS], device=self.device)
        local = g[:, parents].transpose(-1, -2) @ g
        local[:, 0] = g[:, 0]
        return PoseState(local, root.trans)

    # -- one LM iteration --

    def _cost_and_system(self, state: PoseState, obs: Tensor, vis: Tensor, sigma: float,
                         prior_w: Tensor, smooth: Smoothing | None, need_system: bool):
        m, q, p, g = self.pose_markers(state)
        e = m - obs                                                          # (B, M, 3)
        d2 = (e * e).sum(dim=-1)                                             # (B, M)
        s2 = sigma * sigma
        cw = self.c[None] * vis.to(self.dtype)
        cost = (cw * s2 * d2 / (s2 + d2)).sum(dim=1)
        aa = matrix_to_axis_angle(state.rotmats)                             # (B, 22, 3)
        if not need_system:
            cost = cost + self.prior.cost(aa, prior_w, self.config.limit_weight)
            if smooth is not None:
                rel = matrix_to_axis_angle(smooth.rotmats.transpose(-1, -2) @ state.rotmats)
                dt = state.trans - smooth.trans
                cost = cost + smooth.rot_weight ** 2 * (rel ** 2).sum(dim=(1, 2)) + \
                    smooth.trans_weight ** 2 * (dt ** 2).sum(dim=1)
            return cost, d2
        hb, gb, cp = self.prior.normal_equations(aa, prior_w, self.config.limit_weight)
        cost = cost + cp
        ht = gt = None
        if smooth is not None:
            rel = matrix_to_axis_angle(smooth.rotmats.transpose(-1, -2) @ state.rotmats)
            ws = smooth.rot_weight[:, None, None]
            rs = rel * ws                                                    # (B, 22, 3)
            js = right_jacobian_inverse(rel) * ws[..., None]                 # (B, 22, 3, 3)
            dt = state.trans - smooth.trans
            wt2 = smooth.trans_weight ** 2
            cost = cost + (rs ** 2).sum(dim=(1, 2)) + wt2 * (dt ** 2).sum(dim=1)
            hb = hb + js.transpose(-1, -2) @ js
            gb = gb + (js.transpose(-1, -2) @ rs[..., None])[..., 0]
            ht, gt = wt2, wt2[:, None] * dt
        batch = d2.shape[0]
        irls = cw * (s2 / (s2 + d2)) ** 2                                    # (B, M)
        h, grad = self.jacobian.normal_equations(q, p, e, irls)             # (69, 69, B), (69, B)
        # prior / smoothness blocks are in local delta = G^T omega: H_omega = G H_delta G^T
        hb = g @ hb @ g.transpose(-1, -2)                                    # (B, 22, 3, 3)
        gb = (g @ gb[..., None])[..., 0]
        rows, cols = self._block_index
        h[rows, cols] += hb.permute(1, 2, 3, 0)
        grad[:3 * NUM_JOINTS] += gb.reshape(batch, -1).t()
        if ht is not None:
            for a in range(3):
                h[3 * NUM_JOINTS + a, 3 * NUM_JOINTS + a] += ht
            grad[3 * NUM_JOINTS:] += gt.t()
        return cost, d2, h, grad, g

    @staticmethod
    def apply(state: PoseState, step: Tensor, global_rotmats: Tensor) -> PoseState:
        """Apply a step in (omega, trans) coordinates.

        ``R_j <- R_j exp(delta_j)`` with ``delta_j = G_j^T omega_j``; ``trans <- trans + t``.

        Args:
            step: (B, 69).
            global_rotmats: (B, 22, 3, 3) G at the linearisation point.
        """
        omega = step[:, :3 * NUM_JOINTS].reshape(-1, NUM_JOINTS, 3)
        delta = (global_rotmats.transpose(-1, -2) @ omega[..., None])[..., 0]
        return PoseState(state.rotmats @ axis_angle_to_matrix(delta),
                         state.trans + step[:, 3 * NUM_JOINTS:])

    def iterate(self, state: PoseState, lam: Tensor, obs: Tensor, vis: Tensor, sigma: float,
                smooth: Smoothing | None = None) -> tuple[PoseState, Tensor, Tensor]:
        """One damped Gauss-Newton step per frame, kept where it lowers that frame's cost.

        Args:
            state: current poses (B frames).
            lam: (B,) LM damping per frame.
            obs: (B, M, 3) metres, zeros where not visible.
            vis: (B, M) bool, markers in the data term.
            sigma: Geman-McClure scale, metres.
            smooth: temporal targets, or None.
        Returns:
            new state, new damping, per-frame cost.
        """
        prior_w = self.prior_weights(vis)
        cost, _, h, grad, g_rot = self._cost_and_system(state, obs, vis, sigma, prior_w, smooth,
                                                         True)
        diag = torch.diagonal(h, dim1=0, dim2=1)                             # (B, 69) view
        # Marquardt damping on the diagonal, plus a floor so a direction no term constrains
        # (a frame whose markers all vanished) does not make the system singular
        diag += lam[:, None] * diag + 1e-7 * (1.0 + diag.mean(dim=1, keepdim=True))
        delta, solved = tree_solve(h, -grad, self.jacobian.block_pattern)
        # keep steps sane: at most ~1 rad per joint and axis, 1 m of translation
        delta = delta.clamp(-1.0, 1.0)
        cand = self.apply(state, delta, g_rot)
        new_cost, _ = self._cost_and_system(cand, obs, vis, sigma, prior_w, smooth, False)
        better = (new_cost < cost) & solved
        out = PoseState(torch.where(better[:, None, None, None], cand.rotmats, state.rotmats),
                        torch.where(better[:, None], cand.trans, state.trans))
        lam = torch.where(better, (lam * 0.3).clamp(min=1e-7), (lam * 10.0).clamp(max=1e7))
        return out, lam, torch.where(better, new_cost, cost)

    def marker_distances(self, state: PoseState, obs: Tensor) -> Tensor:
        """(B, M) metres, fitted-to-observed marker distance (meaningless where not visible)."""
        m, _, _, _ = self.pose_markers(state)
        return (m - obs).norm(dim=-1)

    # -- a batch of independent frames (keyframes, stage I frames) --

    def solve_independent(self, obs: Tensor, vis: Tensor, state: PoseState | None = None,
                          iterations: int | None = None) -> PoseState:
        """Frames solved independently (from :meth:`segment_init` unless ``state`` is given),
        ``iterations`` LM steps with the robust scale annealed from wide to tight."""
        cfg = self.config
        n = cfg.coarse_iterations if iterations is None else iterations
        n_chain = 0 if state is not None else min(cfg.chain_iterations, n // 2)
        out = []
        for sl in _chunks(obs.shape[0], cfg.chunk_frames):
            o, v = obs[sl], vis[sl]
            s = self.segment_init(o, v) if state is None else state[sl].clone()
            lam = torch.full((o.shape[0],), cfg.lm_damping, dtype=self.dtype, device=self.device)
            for i in range(n):
                use = v
                if i < n_chain:  # proximal to distal: levels 0..3 over the first iterations
                    top = (i * 4) // n_chain
                    use = v & (self.level <= top)[None]
                s, lam, _ = self.iterate(s, lam, o, use, _annealed_sigma(cfg, i, n))
            out.append(s)
        return PoseState(torch.cat([s.rotmats for s in out]), torch.cat([s.trans for s in out]))

    def robust_error_mm(self, state: PoseState, obs: Tensor, vis: Tensor
                        ) -> tuple[Tensor, Tensor]:
        """Per frame: mean marker error with each marker capped at ``outlier_mm`` (mm), and the
        number of markers beyond ``outlier_mm``."""
        d = self.marker_distances(state, obs) * 1000.0
        far = (vis & (d > self.config.outlier_mm)).sum(dim=1)
        d = torch.where(vis, d.clamp(max=self.config.outlier_mm), torch.zeros_like(d))
        return d.sum(dim=1) / vis.sum(dim=1).clamp(min=1), far

    def solve_with_recovery(self, obs: Tensor, vis: Tensor,
                            order: np.ndarray | None = None) -> tuple[PoseState, Tensor]:
        """Independent frames, then failed ones re-started from their nearest good frame.

        A frame failed when its capped mean error exceeds ``recover_mm`` or any marker is beyond
        ``outlier_mm`` (a limb stuck in a wrong basin; a swapped pair looks the same, so a retry
        is kept only where it lowers the capped error).

        Args:
            obs, vis: (B, M, 3), (B, M).
            order: (B,) frame numbers (nearest = closest number); default 0..B-1.
        Returns:
            state and (B,) capped mean error, mm.
        """
        cfg = self.config
        state = self.solve_independent(obs, vis)
        err, far = self.robust_error_mm(state, obs, vis)
        order = np.arange(obs.shape[0]) if order is None else np.asarray(order)
        tried = torch.zeros_like(far, dtype=torch.bool)
        for _ in range(cfg.recover_passes):
            failed = (err > cfg.recover_mm) | (far > 0)
            bad = (failed & ~tried).cpu().numpy()
            good = (~failed).cpu().numpy()
            if not bad.any() or not good.any():
                break
            good_idx = np.flatnonzero(good)
            bad_idx = np.flatnonzero(bad)
            nearest = good_idx[np.abs(order[bad_idx, None] - order[good_idx][None]).argmin(1)]
            bi = torch.as_tensor(bad_idx, device=self.device)
            ni = torch.as_tensor(nearest, device=self.device)
            init = state[ni].clone()
            # move the borrowed pose by the shift of the markers both frames see
            both = (vis[bi] & vis[ni]).to(self.dtype)[..., None]
            shift = ((obs[bi] - obs[ni]) * both).sum(1) / both.sum(1).clamp(min=1.0)
            init.trans = init.trans + shift
            retry = self.solve_independent(obs[bi], vis[bi], init)
            retry_err, retry_far = self.robust_error_mm(retry, obs[bi], vis[bi])
            take = retry_err < err[bi]
            # a frame that did not improve is not tried again from the same neighbour
            tried[bi[~take]] = True
            if take.any():
                state.assign(bi[take], retry[take])
                err[bi[take]] = retry_err[take]
                far[bi[take]] = retry_far[take]
        return state, err


def _chunks(n: int, size: int):
    for start in range(0, n, size):
        yield slice(start, min(n, start + size))


def _annealed_sigma(cfg: FitConfig, i: int, n: int) -> float:
    """Robust scale (metres) at iteration i of n: geometric from start to final over 70 %."""
    t = min(1.0, i / max(1.0, 0.7 * (n - 1)))
    start, final = cfg.robust_scale_start_mm, cfg.robust_scale_mm
    return 1e-3 * start * (final / start) ** t


def interpolate_states(key_frames: np.ndarray, keys: PoseState, frames: np.ndarray) -> PoseState:
    """Slerp (rotations) / lerp (translation) between keyframes; held beyond the ends.

    Args:
        key_frames: (K,) increasing frame numbers of ``keys``.
        keys: K poses.
        frames: (F,) frame numbers to fill.
    """
    key_frames = np.asarray(key_frames, dtype=np.float64)
    frames = np.asarray(frames, dtype=np.float64)
    if len(key_frames) == 1:
        idx = torch.zeros(len(frames), dtype=torch.long, device=keys.trans.device)
        return PoseState(keys.rotmats[idx].clone(), keys.trans[idx].clone())
    hi = np.clip(np.searchsorted(key_frames, frames, side="right"), 1, len(key_frames) - 1)
    lo = hi - 1
    alpha = np.clip((frames - key_frames[lo]) / (key_frames[hi] - key_frames[lo]), 0.0, 1.0)
    dev, dt = keys.trans.device, keys.trans.dtype
    lo_t, hi_t = torch.as_tensor(lo, device=dev), torch.as_tensor(hi, device=dev)
    a = torch.as_tensor(alpha, dtype=dt, device=dev)
    quats = matrix_to_quat_xyzw(keys.rotmats)                                # (K, 22, 4)
    q = quat_slerp(quats[lo_t], quats[hi_t], a[:, None].expand(-1, NUM_JOINTS))
    trans = (1 - a)[:, None] * keys.trans[lo_t] + a[:, None] * keys.trans[hi_t]
    return PoseState(quat_xyzw_to_matrix(q), trans)


def smoothing_targets(state: PoseState, rot_weight: float, trans_weight: float) -> Smoothing:
    """Midpoints of each frame's two neighbours (weights 0 at the first and last frame)."""
    n = state.trans.shape[0]
    quats = matrix_to_quat_xyzw(state.rotmats)
    prev = torch.cat([quats[:1], quats[:-1]])
    nxt = torch.cat([quats[1:], quats[-1:]])
    sign = torch.where((prev * nxt).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(quats.dtype)
    mid = quat_xyzw_to_matrix(prev + sign * nxt)
    tprev = torch.cat([state.trans[:1], state.trans[:-1]])
    tnext = torch.cat([state.trans[1:], state.trans[-1:]])
    w = torch.ones(n, dtype=state.trans.dtype, device=state.trans.device)
    if n >= 1:
        w[0] = 0.0
        w[-1] = 0.0
    return Smoothing(mid, 0.5 * (tprev + tnext), rot_weight * w, trans_weight * w)


def solver_for_subject(subject, body, marker_index: np.ndarray | None, config: FitConfig
                       ) -> PoseSolver:
    """A PoseSolver on the subject's latent markers (``marker_index`` selects a subset)."""
    dev, dt = config.torch_device(), config.torch_dtype()
    idx = np.arange(len(subject.labels)) if marker_index is None else np.asarray(marker_index)
    t = lambda x: torch.as_tensor(np.asarray(x)[idx], dtype=dt, device=dev)
    return PoseSolver(t(subject.rest_positions), t(subject.skin_weights),
                      t(subject.marker_weights),
                      torch.as_tensor(subject.rest_joints, dtype=dt, device=dev), config)


def fit_clip(markers, subject, body, config: FitConfig | None = None,
             frames: slice | None = None, progress: ProgressFn | None = None) -> ClipFit:
    """Stage II: fit pose + translation to every frame of one clip.

    Args:
        markers: MarkerData (``labels`` (M,), ``markers`` (F, M, 3) metres Y-up with NaN gaps,
            ``rate_hz``; ``path`` used in messages when present).
        subject: SubjectFit from :func:`circle_core.fitting.stage1.fit_subject`.
        body: the body model the subject was fit with.
        config: FitConfig (default settings when None).
        frames: optional span of the clip's frames (e.g. the trimmed span); default all.
        progress: optional ``progress(done, total, label)``.
    Returns:
        ClipFit over the span.
    Raises:
        FitError: fewer than ``min_markers_clip`` subject labels in the clip, or no frame with
            ``min_markers_frame`` visible markers.
    """
    cfg = (config or FitConfig()).validate()
    with cfg.threads():
        return _fit_clip(markers, subject, body, cfg, frames, progress)


def _fit_clip(markers, subject, body, cfg: FitConfig, frames: slice | None,
              progress: ProgressFn | None) -> ClipFit:
    t0 = time.perf_counter()
    path = getattr(markers, "path", None)
    match = subject.layout.match(list(markers.labels))
    if len(match.layout_index) < cfg.min_markers_clip:
        raise FitError(path, f"only {len(match.layout_index)} of the subject's "
                             f"{len(subject.labels)} marker labels are in the file, need "
                             f"{cfg.min_markers_clip}; missing {match.missing[:12]}",
                       where="labels")
    data = np.asarray(markers.markers)
    span = slice(None) if frames is None else frames
    first = span.indices(data.shape[0])[0] if data.shape[0] else 0
    data = data[span][:, match.data_index].astype(np.float64)                # (F, K, 3)
    n_frames = data.shape[0]
    if n_frames == 0:
        raise FitError(path, "no frames to fit", where=f"frames {span}")
    vis_np = np.isfinite(data).all(axis=-1)
    n_vis = vis_np.sum(axis=1)
    usable = n_vis >= cfg.min_markers_frame
    if not usable.any():
        raise FitError(path, f"no frame has {cfg.min_markers_frame} visible markers of the "
                             f"layout (best: {int(n_vis.max())})", where="all frames")
    solver = solver_for_subject(subject, body, match.layout_index, cfg)
    obs = solver.tensor(np.where(vis_np[..., None], data, 0.0))
    vis = torch.as_tensor(vis_np, device=solver.device)
    report(progress, 0, 3, "fit: keyframes")

    # 1. Coarse level: every k-th usable frame, independent, with recovery.
    usable_idx = np.flatnonzero(usable)
    keys = usable_idx[::cfg.keyframe_stride]
    if keys[-1] != usable_idx[-1]:
        keys = np.append(keys, usable_idx[-1])
    kt = torch.as_tensor(keys, device=solver.device)
    key_state, key_err = solver.solve_with_recovery(obs[kt], vis[kt], order=keys)
    t_coarse = time.perf_counter()
    report(progress, 1, 3, "fit: all frames")

    # 2. Fine level: interpolate, then smoothed LM on every frame; unusable frames carry no data.
    state = interpolate_states(keys, key_state, np.arange(n_frames))
    data_vis = vis & torch.as_tensor(usable, device=solver.device)[:, None]
    lam = torch.full((n_frames,), cfg.lm_damping, dtype=solver.dtype, device=solver.device)
    sigma = 1e-3 * cfg.robust_scale_mm

    def smoothed_pass(use_vis: Tensor, frames: Tensor | None = None) -> None:
        """One LM iteration on all frames (or only ``frames``, indices)."""
        nonlocal state, lam
        targets = smoothing_targets(state, cfg.smooth_rot_weight, cfg.smooth_trans_weight)
        if frames is not None:
            s, lam[frames], _ = solver.iterate(state[frames], lam[frames], obs[frames],
                                               use_vis[frames], sigma, targets[frames])
            state.assign(frames, s)
            return
        for sl in _chunks(n_frames, cfg.chunk_frames):
            s, lam[sl], _ = solver.iterate(state[sl], lam[sl], obs[sl], use_vis[sl], sigma,
                                           targets[sl])
            state.assign(sl, s)

    for _ in range(cfg.fine_iterations):
        smoothed_pass(data_vis)
    # 3. Outlier rejection, then a few more iterations without the rejected markers.
    dist = torch.cat([solver.marker_distances(state[sl], obs[sl])
                      for sl in _chunks(n_frames, cfg.chunk_frames)])
    rejected = data_vis & (dist > 1e-3 * cfg.outlier_mm)
    used = data_vis & ~rejected
    if rejected.any():
        # only the frames that lost a marker (and their neighbours, through smoothness) move
        hit = rejected.any(dim=1).to(solver.dtype)[None, None]
        near = torch.nn.functional.max_pool1d(hit, 5, stride=1, padding=2)[0, 0] > 0
        frames_hit = torch.nonzero(near).flatten()
        for _ in range(cfg.reject_iterations):
            smoothed_pass(used, frames_hit)
    t_fine = time.perf_counter()
    report(progress, 2, 3, "fit: results")

    # 4. Frames without enough markers: interpolated between fitted neighbours.
    few = ~usable | (used.sum(dim=1) < cfg.min_markers_frame).cpu().numpy()
    if few.any() and (~few).any():
        good = np.flatnonzero(~few)
        dev = solver.device
        filled = interpolate_states(good, state[torch.as_tensor(good, device=dev)],
                                    np.flatnonzero(few))
        state.assign(torch.as_tensor(np.flatnonzero(few), device=dev), filled)

    with torch.no_grad():
        joints = torch.cat([solver.joints(state[sl])
                            for sl in _chunks(n_frames, cfg.chunk_frames)])
        dist = torch.cat([solver.marker_distances(state[sl], obs[sl])
                          for sl in _chunks(n_frames, cfg.chunk_frames)])
        aa = matrix_to_axis_angle(state.rotmats)
    measured = used.clone()
    few_t = torch.as_tensor(few, device=solver.device)
    measured[few_t] = vis[few_t]  # unfit frames: report the error over what is visible
    n_meas = measured.sum(dim=1)
    err_mm = torch.where(measured, dist, torch.zeros_like(dist)).sum(dim=1) * 1000.0 / \
        n_meas.clamp(min=1)
    err_mm = torch.where(n_meas > 0, err_mm, torch.full_like(err_mm, math.nan))
    err_np = err_mm.cpu().numpy().astype(np.float64)
    n_out = rejected.sum(dim=1).cpu().numpy()
    quality = np.zeros(n_frames, dtype=np.uint8)
    quality[few] |= FEW_MARKERS
    quality[n_out > 0] |= OUTLIERS
    quality[np.nan_to_num(err_np, nan=0.0) > cfg.high_error_mm] |= HIGH_ERROR
    aa_np = aa.cpu().numpy().astype(np.float64)
    elapsed = time.perf_counter() - t0
    fitted = ~few
    rep = {
        "frames": int(n_frames),
        "frame_start": int(first),
        "markers_matched": int(len(match.layout_index)),
        "markers_missing_from_file": list(match.missing),
        "labels_unused": len(match.unused),
        "duplicate_labels": list(match.duplicates),
        "mean_marker_error_mm": _finite_mean(err_np[fitted]),
        "median_marker_error_mm": _finite_median(err_np[fitted]),
        "p95_marker_error_mm": _finite_pct(err_np[fitted], 95),
        "frames_few_markers": int(few.sum()),
        "frames_with_outliers": int((n_out > 0).sum()),
        "frames_high_error": int(((quality & HIGH_ERROR) > 0).sum()),
        "outlier_markers": int(n_out.sum()),
        "keyframes": int(len(keys)),
        "keyframes_high_error": int((key_err > cfg.recover_mm).sum()),
        "seconds": round(elapsed, 3),
        "seconds_by_level": {"coarse": round(t_coarse - t0, 3),
                             "fine": round(t_fine - t_coarse, 3),
                             "finish": round(t0 + elapsed - t_fine, 3)},
        "frames_per_s": round(n_frames / max(elapsed, 1e-9), 1),
        "device": str(solver.device),
        "config": cfg.to_dict(),
    }
    if match.missing:
        logger.warning("%s: %d layout markers absent from the file, fit with the other %d: %s",
                       path or "clip", len(match.missing), len(match.layout_index),
                       ", ".join(match.missing))
    report(progress, 3, 3, "fit: done")
    return ClipFit(
        root_orient=aa_np[:, 0], pose_body=aa_np[:, 1:].reshape(n_frames, 63),
        trans=state.trans.cpu().numpy().astype(np.float64),
        joints=joints.cpu().numpy().astype(np.float64), marker_error_mm=err_np,
        quality=quality, markers_used=used.sum(dim=1).cpu().numpy().astype(np.int64),
        outliers=n_out.astype(np.int64), frame_start=int(first),
        rate_hz=float(markers.rate_hz), report=rep)


def _finite_mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return round(float(x.mean()), 3) if len(x) else None


def _finite_median(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return round(float(np.median(x)), 3) if len(x) else None


def _finite_pct(x: np.ndarray, q: float) -> float | None:
    x = x[np.isfinite(x)]
    return round(float(np.percentile(x, q)), 3) if len(x) else None


__all__ = ["fit_clip", "PoseSolver", "PoseState", "Smoothing", "interpolate_states",
           "smoothing_targets", "solver_for_subject"]
