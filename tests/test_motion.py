"""circle_core.motion: the 201-value pose state, 20 FPS resampling, the canonical frame and the
paper's motion initialization."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from circle_core.errors import ConfigError
from circle_core.motion.init import (ConstantPose, constant_pose_medoid, goal_heading, initialize_motion,
                                     remove_heading)
from circle_core.motion.representation import (POSE_DIM, CanonicalFrame, fk_joints, heading_yaw,
                                               pad_frames, pose_state, resample_indices, rot_y,
                                               skeleton_offsets, split_state, states_from_body)
from circle_core.rotations import axis_angle_to_matrix, sixd_to_matrix

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def body():
    from circle_core.body import load_body_model

    return load_body_model("anny")


def _random_pose(body, n: int, seed: int = 0, yaw=None):
    """(shape, root_orient, pose_body, trans, out) of n random plausible frames."""
    g = torch.Generator().manual_seed(seed)
    root = torch.zeros(n, 3)
    root[:, 1] = (torch.rand(n, generator=g) * 2 - 1) * math.pi if yaw is None else yaw
    root[:, 0] = (torch.rand(n, generator=g) - 0.5) * 0.4
    pose = (torch.rand(n, 21, 3, generator=g) - 0.5) * 0.6
    trans = (torch.rand(n, 3, generator=g) - 0.5) * 2.0
    shape = body.default_shape()
    return shape, root, pose, trans, body(shape, root, pose, trans, return_vertices=False)


def test_pose_state_layout_and_round_trip():
    g = torch.Generator().manual_seed(1)
    rot = axis_angle_to_matrix(torch.randn(4, 22, 3, generator=g, dtype=torch.float64))
    joints = torch.randn(4, 22, 3, generator=g, dtype=torch.float64)
    states = pose_state(joints[:, 0], joints, rot)
    assert states.shape == (4, POSE_DIM) == (4, 201)
    parts = split_state(states)
    assert torch.equal(parts.root_translation, joints[:, 0])
    assert torch.equal(parts.joints, joints)
    assert torch.allclose(parts.rotmats(), rot, atol=1e-12)
    with pytest.raises(ValueError):
        split_state(torch.zeros(3, 200))


def test_resample_120_to_20_takes_every_sixth_frame_ending_on_the_last():
    idx = resample_indices(601, 120.0, 20.0)  # 5 s
    assert np.array_equal(idx, np.arange(0, 601, 6))
    end = resample_indices(600, 120.0)        # 599 / 120 s: the goal frame 599 is kept
    assert len(end) == 100 and end[-1] == 599 and end[0] == 5 and np.all(np.diff(end) == 6)
    start = resample_indices(600, 120.0, anchor="start")
    assert start[0] == 0 and start[-1] == 594 and np.all(np.diff(start) == 6)
    odd = resample_indices(1000, 100.0, 20.0)
    assert np.array_equal(odd, np.arange(4, 1000, 5))
    uneven = resample_indices(73, 72.0, 20.0)  # a 72 Hz source: nearest frames, never past the end
    assert uneven[-1] == 72 and uneven[0] >= 0 and np.all(np.diff(uneven) >= 3)
    assert len(resample_indices(1, 120.0)) == 1
    with pytest.raises(ValueError):
        resample_indices(10, 120.0, anchor="middle")


def test_pad_frames_mask():
    x = np.arange(10, dtype=np.float32).reshape(5, 2)
    out, mask = pad_frames(x, 8)
    assert out.shape == (8, 2) and mask.tolist() == [True] * 5 + [False] * 3
    assert np.all(out[5:] == 0) and np.array_equal(out[:5], x)
    t_out, t_mask = pad_frames(torch.as_tensor(x), 3)
    assert t_out.shape == (3, 2) and bool(t_mask.all())


def test_heading_of_rest_pose_is_zero_and_follows_root_yaw(body):
    for yaw in (0.0, 0.7, -2.5, 3.0):
        _, _, _, _, out = _random_pose(body, 1, yaw=yaw)
        # the random pose leans the spine/legs but the hips still tell the heading
        shape = body.default_shape()
        rest = body(shape, torch.tensor([[0.0, yaw, 0.0]]), torch.zeros(1, 21, 3), torch.zeros(1, 3),
                    return_vertices=False).joints[0]
        got = float(heading_yaw(rest))
        assert math.isclose(math.remainder(got - yaw, 2 * math.pi), 0.0, abs_tol=1e-5)


def test_states_from_body_and_fk_reproduce_the_body_models_joints(body):
    shape, root, pose, trans, out = _random_pose(body, 16, seed=3)
    states = states_from_body(root.double(), pose.double(), out.joints.double())
    parts = split_state(states)
    offsets = skeleton_offsets(body.rest_joints(shape)[0].double())
    assert torch.all(offsets[0] == 0)
    fk = fk_joints(parts.rotmats(), parts.root_translation, offsets)
    assert torch.allclose(fk, out.joints.double(), atol=1e-5)


def test_canonical_frame_puts_the_start_at_the_origin_facing_minus_z(body):
    shape, root, pose, trans, out = _random_pose(body, 6, seed=5)
    states = states_from_body(root.double(), pose.double(), out.joints.double())
    frame = CanonicalFrame.of_start(split_state(states[0]).joints)
    canon = frame.states_to_canonical(states)
    c0 = split_state(canon[0])
    assert abs(float(c0.root_translation[0])) < 1e-9 and abs(float(c0.root_translation[2])) < 1e-9
    assert math.isclose(float(c0.root_translation[1]), float(states[0, 1]), abs_tol=1e-9)  # height kept
    assert abs(float(heading_yaw(c0.joints))) < 1e-9
    back = frame.states_to_world(canon)
    assert torch.allclose(back, states, atol=1e-9)
    # forward kinematics commutes with the change of frame (offsets are frame-free)
    offsets = skeleton_offsets(body.rest_joints(shape)[0].double())
    cp = split_state(canon)
    assert torch.allclose(fk_joints(cp.rotmats(), cp.root_translation, offsets), cp.joints, atol=1e-5)
    pts = torch.randn(1, 10, 3, dtype=torch.float64)
    assert torch.allclose(frame.points_to_world(frame.points_to_canonical(pts)), pts, atol=1e-12)
    vec = torch.randn(1, 4, 3, dtype=torch.float64)
    assert torch.allclose(frame.vectors_to_canonical(vec).norm(dim=-1), vec.norm(dim=-1))


def _states(body, n, seed, yaw=None):
    shape, root, pose, trans, out = _random_pose(body, n, seed=seed, yaw=yaw)
    return states_from_body(root.double(), pose.double(), out.joints.double()), \
        skeleton_offsets(body.rest_joints(shape)[0].double())


def _turned(states, yaw, shift=(0.0, 0.0, 0.0)):
    """The same poses turned about +Y by ``yaw`` and moved on the floor."""
    frame = CanonicalFrame(torch.tensor(yaw, dtype=torch.float64), torch.tensor(shift, dtype=torch.float64))
    return frame.states_to_world(states)


def test_remove_heading_is_invariant_to_a_yaw_of_the_whole_body(body):
    states, _ = _states(body, 1, seed=7, yaw=0.3)
    turned = _turned(states, 1.6, (2.0, 0.0, -1.0))  # same pose, other heading and place
    assert torch.allclose(remove_heading(states[0]), remove_heading(turned[0]), atol=1e-9)
    yaw = heading_yaw(split_state(states[0]).joints)
    assert abs(float(heading_yaw(split_state(_turned(states, -float(yaw))[0]).joints))) < 1e-9


def test_medoid_picks_the_central_pose_whatever_the_headings(body):
    a, _ = _states(body, 1, seed=11, yaw=0.0)
    outlier, _ = _states(body, 1, seed=99, yaw=0.0)
    near1 = _turned(a, 2.0, (1.0, 0.0, 1.0))   # a's pose, turned and moved
    near2 = _turned(a, -1.0)
    finals = torch.cat([outlier, near1, a, near2])
    xc = constant_pose_medoid(finals, names=["out", "n1", "a", "n2"])
    assert xc.source in ("n1", "a", "n2")
    assert torch.allclose(xc.local_rotmats.double(), remove_heading(a[0]), atol=1e-6)
    with pytest.raises(ConfigError):
        constant_pose_medoid(torch.zeros(0, POSE_DIM))
    back = ConstantPose.from_dict(xc.to_dict())
    assert torch.equal(back.local_rotmats, xc.local_rotmats) and back.source == xc.source


@pytest.mark.parametrize("hand", [21, 20])
def test_initialization_starts_at_x0_ends_with_the_wrist_on_the_goal(body, hand):
    x0_states, offsets = _states(body, 1, seed=21, yaw=0.8)
    final, _ = _states(body, 1, seed=22)
    xc = constant_pose_medoid(final)
    goal = torch.tensor([0.4, 1.1, -0.9], dtype=torch.float64)
    t = 37
    init = initialize_motion(x0_states[0], offsets, goal, t, xc, hand_joint=hand)
    assert init.shape == (t, POSE_DIM)
    assert torch.equal(init[0], x0_states[0])                              # X_0 itself
    parts = split_state(init)
    assert torch.allclose(parts.joints[-1, hand], goal, atol=1e-9)          # wrist on g
    # root translation: a straight line at constant speed from X_0's to X^_T's
    p = parts.root_translation
    assert torch.allclose(p[1:] - p[:-1], (p[-1] - p[0])[None] / (t - 1), atol=1e-9)
    # constant local rotations after frame 0, turned to the start heading
    rot = parts.rotmats()
    assert torch.allclose(rot[1:], rot[1:2].expand_as(rot[1:]), atol=1e-9)
    assert math.isclose(float(heading_yaw(parts.joints[5])), float(heading_yaw(parts.joints[0])),
                        abs_tol=1e-6)
    # joints are FK of (X_c, p_t): the state is self-consistent
    assert torch.allclose(fk_joints(rot, p, offsets), parts.joints, atol=1e-9)
    with pytest.raises(ConfigError):
        initialize_motion(x0_states[0], offsets, goal, 1, xc)
    # turned to face the goal instead: still ends on g, now facing it
    facing = initialize_motion(x0_states[0], offsets, goal, t, xc, hand, goal_heading(x0_states[0], goal))
    fp = split_state(facing)
    assert torch.allclose(fp.joints[-1, hand], goal, atol=1e-9)
    want = math.atan2(-(float(goal[0]) - float(p[0, 0])), -(float(goal[2]) - float(p[0, 2])))
    assert math.isclose(math.remainder(float(heading_yaw(fp.joints[3])) - want, 2 * math.pi), 0.0,
                        abs_tol=1e-6)


def test_rot_y_convention_matches_regions_heading():
    # heading h faces (-sin h, 0, -cos h) (regions.json); Ry(h) maps -Z onto it
    for h in (0.0, 0.5, -2.0):
        r = rot_y(torch.tensor(h, dtype=torch.float64))
        f = r @ torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
        assert torch.allclose(f, torch.tensor([-math.sin(h), 0.0, -math.cos(h)], dtype=torch.float64))
        assert torch.allclose(sixd_to_matrix(torch.cat([r[:, 0], r[:, 1]])), r)
