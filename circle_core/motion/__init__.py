"""Reaching motion as the models see it: the 201-value pose state, 20 FPS / 240-frame sequences,
the per-sequence canonical frame (``representation``) and the paper's motion initialization
(``init``)."""

from circle_core.motion.init import ConstantPose, constant_pose_medoid, initialize_motion
from circle_core.motion.representation import (MAX_FRAMES, POSE_DIM, TARGET_RATE_HZ, CanonicalFrame,
                                               fk_joints, pose_state, resample_indices,
                                               skeleton_offsets, split_state, states_from_body)

__all__ = ["ConstantPose", "constant_pose_medoid", "initialize_motion", "MAX_FRAMES", "POSE_DIM",
           "TARGET_RATE_HZ", "CanonicalFrame", "fk_joints", "pose_state", "resample_indices",
           "skeleton_offsets", "split_state", "states_from_body"]
