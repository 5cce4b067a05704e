"""The paper's training loss (Sec. 4): weighted L1 on root translation, joints, 6D rotations and
joints by forward kinematics of the predicted rotations and root, averaged over real frames.

L = w_trans |p - p^| + w_joint |J - J^| + w_rot |R - R^| + w_FK |J - FK(R^, p^)|

Each term is a mean absolute error per value (metres for positions, 6D units for rotations) over
the valid frames, so the weights compare like with like whatever the sequence lengths.
"""

from __future__ import annotations

from torch import Tensor

from circle_core.models.config import LossConfig
from circle_core.motion.representation import fk_joints, split_state
from circle_core.rotations import sixd_to_matrix


def masked_l1(a: Tensor, b: Tensor, mask: Tensor) -> Tensor:
    """Mean |a - b| over the valid frames. a, b: (B, T, ...); mask: (B, T) bool."""
    diff = (a - b).abs().reshape(a.shape[0], a.shape[1], -1).mean(-1)        # (B, T)
    m = mask.to(diff.dtype)
    return (diff * m).sum() / m.sum().clamp_min(1.0)


def motion_loss(pred: Tensor, target: Tensor, mask: Tensor, offsets: Tensor,
                weights: LossConfig = LossConfig()) -> tuple[Tensor, dict[str, float]]:
    """The paper's four-term L1 loss.

    Args:
        pred: (B, T, 201) predicted pose states.
        target: (B, T, 201) ground truth, same frame.
        mask: (B, T) bool, True on real frames.
        offsets: (B, 22, 3) metres, each sequence's bone offsets (``skeleton_offsets``).
        weights: the four weights.
    Returns:
        the scalar loss and its unweighted parts {"trans", "joint", "rot", "fk"} as floats.
    """
    p, t = split_state(pred), split_state(target)
    fk = fk_joints(sixd_to_matrix(p.rot6d), p.root_translation, offsets[:, None])  # (B, T, 22, 3)
    parts = {
        "trans": masked_l1(p.root_translation, t.root_translation, mask),
        "joint": masked_l1(p.joints, t.joints, mask),
        "rot": masked_l1(p.rot6d, t.rot6d, mask),
        "fk": masked_l1(fk, t.joints, mask),
    }
    total = (weights.w_trans * parts["trans"] + weights.w_joint * parts["joint"]
             + weights.w_rot * parts["rot"] + weights.w_fk * parts["fk"])
    return total, {k: float(v.detach()) for k, v in parts.items()}


__all__ = ["masked_l1", "motion_loss"]
