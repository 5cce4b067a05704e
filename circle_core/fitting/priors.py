"""The pose prior of the marker fitter: needs no download and no training data.

MoSh++ uses a Gaussian-mixture pose prior learnt from CMU mocap on SMPL's skeleton; we have neither
the data licence nor the skeleton, so the prior is built from anatomy alone:

1. **Neutral pull**: ``prior_weight * theta_j`` for every body joint j, where ``theta_j`` is the
   joint's local rotation (axis-angle, radians) relative to the rest pose. Weak (a radian costs
   like a few millimetres of marker error): it only decides the directions the markers leave
   free (a hand's roll with one finger marker, how the bend splits between the 3 spine joints).
2. **Joint-angle limits**: the local rotation, expressed in an anatomical frame of the joint
   (flexion axis, twist axis along the bone, third axis), must stay in a box of textbook ranges
   (knee and elbow nearly hinges, hips and ankles limited, spine split over three joints). The
   penalty is a hinge ``limit_weight * max(0, |component| beyond the range)``, zero inside. The
   box is on axis-angle components, which approximates Euler ranges to within a few degrees for
   the moderate angles where limits bind.

Both are residuals with analytic Jacobians w.r.t. the fitter's right-multiplied increments
(``d log(R exp(delta)) = J_r^-1(theta) delta``, the inverse right Jacobian of SO(3)), so the
Gauss-Newton solver uses them directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from circle_core.fitting.latent import skew
from circle_core.skeleton import SMPLX_JOINT_NAMES

NUM_JOINTS = len(SMPLX_JOINT_NAMES)

# Ranges (lo, hi) in radians of the RIGHT side's local axis-angle components in world-aligned rest
# axes X (subject's right), Y (up), Z (backwards); the left side mirrors them (x, y, z) ->
# (x, -y, -z). Hip flexion is +X, knee flexion -X, ankle dorsiflexion +X, spine forward bend -X.
_WORLD_AXIS_RANGES: dict[str, tuple[tuple[float, float], ...]] = {
    "spine1": ((-0.8, 0.4), (-0.5, 0.5), (-0.45, 0.45)),
    "spine2": ((-0.6, 0.35), (-0.45, 0.45), (-0.4, 0.4)),
    "spine3": ((-0.6, 0.35), (-0.45, 0.45), (-0.4, 0.4)),
    "neck": ((-0.8, 0.7), (-0.9, 0.9), (-0.6, 0.6)),
    "head": ((-0.7, 0.6), (-0.8, 0.8), (-0.5, 0.5)),
    "right_hip": ((-0.6, 2.4), (-0.8, 0.8), (-0.5, 1.2)),
    "right_knee": ((-2.7, 0.15), (-0.45, 0.45), (-0.25, 0.25)),
    "right_ankle": ((-1.0, 0.9), (-0.7, 0.7), (-0.6, 0.6)),
    "right_foot": ((-0.7, 0.9), (-0.25, 0.25), (-0.25, 0.25)),
    "right_collar": ((-0.35, 0.35), (-0.4, 0.4), (-0.3, 0.5)),
    "right_shoulder": ((-3.0, 3.0), (-3.0, 3.0), (-3.0, 3.0)),
}
# Arm joints in a bone frame: (flexion, twist along the bone, third axis) ranges.
_BONE_FRAME_RANGES: dict[str, tuple[tuple[float, float], ...]] = {
    # anny's A-pose already bends the elbow by ~0.73 rad: straightening is negative flexion
    "right_elbow": ((-0.85, 2.0), (-1.7, 1.7), (-0.35, 0.35)),
    # generous: the hand's roll and bend move no joint, and a wrist limit that binds fights data
    "right_wrist": ((-1.8, 1.8), (-1.0, 1.0), (-1.8, 1.8)),
}
_BONE_CHILD = {"elbow": "wrist", "wrist": None}
_COLLAR_NEUTRAL_GAIN = 5.0  # neutral-pull multiplier of the collars (see PosePrior.build)


@dataclass
class PosePrior:
    """Anatomical pose prior (module docstring), built for one rest skeleton.

    Attributes:
        frames: (22, 3, 3) rows = anatomical axes of each joint in rest world coordinates.
        lower, upper: (22, 3) radians, limit box per anatomical component (root: unbounded).
        neutral_weight: (22,) per-joint multiplier of the neutral pull (root 0: free).
    """

    frames: Tensor
    lower: Tensor
    upper: Tensor
    neutral_weight: Tensor

    @classmethod
    def build(cls, rest_joints: np.ndarray | Tensor, dtype=torch.float32,
              device: str | torch.device = "cpu") -> "PosePrior":
        """
        Args:
            rest_joints: (22, 3) metres, rest pose, Y up, facing -Z (for the arm bone frames).
        """
        rest = np.asarray(torch.as_tensor(rest_joints).detach().cpu(), dtype=np.float64)
        names = {n: i for i, n in enumerate(SMPLX_JOINT_NAMES)}
        frames = np.tile(np.eye(3), (NUM_JOINTS, 1, 1))
        big = 10.0
        lower = np.full((NUM_JOINTS, 3), -big)
        upper = np.full((NUM_JOINTS, 3), big)
        mirror = np.array([1.0, -1.0, -1.0])
        for name, ranges in _WORLD_AXIS_RANGES.items():
            lo, hi = np.array(ranges).T
            sides = [(name, lo, hi)]
            if name.startswith("right_"):
                # mirror (x, y, z) -> (x, -y, -z): a negated component swaps its bounds
                llo = np.where(mirror > 0, lo, -hi)
                lhi = np.where(mirror > 0, hi, -lo)
                sides.append(("left_" + name[6:], llo, lhi))
            for n, a, b in sides:
                lower[names[n]], upper[names[n]] = a, b
        fwd = np.array([0.0, 0.0, -1.0])
        for name, ranges in _BONE_FRAME_RANGES.items():
            lo, hi = np.array(ranges).T
            for side in ("right", "left"):
                j = names[f"{side}_{name[6:]}"]
                child = _BONE_CHILD[name[6:]]
                if child is not None:
                    bone = rest[names[f"{side}_{child}"]] - rest[j]
                else:  # wrist: continue the forearm direction
                    bone = rest[j] - rest[names[f"{side}_elbow"]]
                twist = bone / np.linalg.norm(bone)
                # flexion moves the distal bone forwards: axis k with k x twist ~ forward
                flex = np.cross(twist, fwd)
                flex /= np.linalg.norm(flex)
                third = np.cross(flex, twist)
                frames[j] = np.stack([flex, twist, third])
                lower[j], upper[j] = lo, hi
        lower[0], upper[0] = -big, big  # root orientation is free
        neutral = np.ones(NUM_JOINTS)
        neutral[0] = 0.0
        # The clavicles carry almost no markers (only the shoulder marker, partly) yet move the
        # whole arm: without a firmer pull a raised arm can settle with a shrugged collar and a
        # mis-turned upper arm (seen on studio reaches). Anatomically they move little.
        for name in ("left_collar", "right_collar"):
            neutral[names[name]] = _COLLAR_NEUTRAL_GAIN
        t = lambda x: torch.as_tensor(x, dtype=dtype, device=device)
        return cls(t(frames), t(lower), t(upper), t(neutral))

    def to(self, dtype=None, device=None) -> "PosePrior":
        f = lambda x: x.to(dtype=dtype or x.dtype, device=device or x.device)
        return PosePrior(f(self.frames), f(self.lower), f(self.upper), f(self.neutral_weight))

    def residuals(self, local_axis_angle: Tensor, prior_weight: float | Tensor,
                  limit_weight: float) -> Tensor:
        """Prior residuals (for autograd users: stage I).

        Args:
            local_axis_angle: (B, 22, 3) radians, local joint rotations (joint 0 = root, free).
            prior_weight: scalar or (B,) weight of the neutral pull, metres per radian.
            limit_weight: weight of the limit hinge, metres per radian.
        Returns:
            (B, 22, 6) residuals, metres-equivalent: [neutral (3), limit excess (3)].
        """
        w = torch.as_tensor(prior_weight, dtype=local_axis_angle.dtype,
                            device=local_axis_angle.device)
        w = w.reshape(-1, 1, 1) if w.dim() else w
        neutral = w * self.neutral_weight[:, None] * local_axis_angle
        anat = torch.einsum("jac,...jc->...ja", self.frames, local_axis_angle)
        excess = torch.relu(anat - self.upper) - torch.relu(self.lower - anat)
        return torch.cat([neutral, limit_weight * excess], dim=-1)

    def cost(self, local_axis_angle: Tensor, prior_weight: Tensor, limit_weight: float) -> Tensor:
        """(B,) sum of squared prior residuals (the cheap path of :meth:`normal_equations`)."""
        w = prior_weight[:, None, None] * self.neutral_weight[None, :, None]
        anat = torch.einsum("jac,njc->nja", self.frames, local_axis_angle)
        excess = torch.relu(anat - self.upper) + torch.relu(self.lower - anat)
        return ((w * local_axis_angle) ** 2).sum(dim=(1, 2)) + \
            limit_weight ** 2 * (excess ** 2).sum(dim=(1, 2))

    def normal_equations(self, local_axis_angle: Tensor, prior_weight: Tensor,
                         limit_weight: float) -> tuple[Tensor, Tensor, Tensor]:
        """Gauss-Newton blocks of the prior w.r.t. right-multiplied increments.

        Args:
            local_axis_angle: (B, 22, 3) radians.
            prior_weight: (B,) neutral weight per frame (boosted where markers are missing).
            limit_weight: limit hinge weight.
        Returns:
            H (B, 22, 3, 3) diagonal blocks J^T J, g (B, 22, 3) J^T r, cost (B,) sum r^2.
        """
        jr_inv = right_jacobian_inverse(local_axis_angle)                   # (B, 22, 3, 3)
        w = prior_weight[:, None, None] * self.neutral_weight[None, :, None]  # (B, 22, 1)
        r_n = w * local_axis_angle                                          # (B, 22, 3)
        j_n = w[..., None] * jr_inv                                         # (B, 22, 3, 3)
        anat = torch.einsum("jac,njc->nja", self.frames, local_axis_angle)
        over, under = anat > self.upper, anat < self.lower
        r_l = limit_weight * (torch.where(over, anat - self.upper, anat.new_zeros(()))
                              + torch.where(under, anat - self.lower, anat.new_zeros(())))
        active = (over | under).to(anat.dtype)                               # (B, 22, 3)
        # d anat / d delta = F_j J_r^-1; only active rows count
        j_l = limit_weight * active[..., None] * torch.einsum("jac,njcd->njad", self.frames,
                                                              jr_inv)
        h = j_n.transpose(-1, -2) @ j_n + j_l.transpose(-1, -2) @ j_l
        g = (j_n.transpose(-1, -2) @ r_n[..., None])[..., 0] + \
            (j_l.transpose(-1, -2) @ r_l[..., None])[..., 0]
        cost = (r_n ** 2).sum(dim=(1, 2)) + (r_l ** 2).sum(dim=(1, 2))
        return h, g, cost


def right_jacobian_inverse(theta: Tensor) -> Tensor:
    """Inverse right Jacobian of SO(3): ``log(exp(theta) exp(delta)) ~ theta + J_r^-1 delta``.

    ``J_r^-1 = I + [theta]x / 2 + (1/t^2 - (1 + cos t) / (2 t sin t)) [theta]x^2``, t = |theta|;
    the series ``1/12 + t^2/720`` below 1e-2 rad.

    Args:
        theta: (..., 3) radians, |theta| < pi.
    Returns:
        (..., 3, 3).
    """
    t = theta.norm(dim=-1, keepdim=True)[..., None]                         # (..., 1, 1)
    small = t < 1e-2
    # clamped below pi, where J_r^-1 is singular (only the free root gets there)
    ts = torch.where(small, torch.ones_like(t), t.clamp(max=3.1))
    coef = torch.where(small, 1.0 / 12.0 + t ** 2 / 720.0,
                       1.0 / ts ** 2 - (1.0 + torch.cos(ts)) / (2.0 * ts * torch.sin(ts)))
    k = skew(theta)
    eye = torch.eye(3, dtype=theta.dtype, device=theta.device)
    return eye + 0.5 * k + coef * (k @ k)


__all__ = ["PosePrior", "right_jacobian_inverse"]
