"""The synthetic actor: walking, reaching and standing motion in the body model's pose parameters.

The actor is kinematic and analytic. Per 120-FPS frame it computes a handful of *drivers* (pelvis
position and orientation, spine bend, head aim, ankle targets with foot pitch, hand targets) and
turns them into the body's local joint rotations with forward kinematics and two-bone IK
(``ik.py``), in the body model's conventions (``circle_core.body.base``: world-aligned rest
frames, ``root_orient`` about the rest pelvis, ``trans`` added). Everything is vectorised over
frames; only the footstep plan loops over steps.

- **Walking** (:func:`plan_footsteps`, :func:`foot_tracks`): a path from the navigation grid is
  smoothed and cut into stance frames one step apart (turning in place where the heading changes
  a lot); feet alternate between them with swings that lift before they move and land
  vertically, with heel-toe roll (toe-up at heel strike pivoting on the heel, heel rise before
  toe-off pivoting on the ball), so a planted foot's lowest point never slides. The pelvis passes
  the middle of the support at every landing (monotone cubic in time, hence smooth velocity),
  sways toward the stance foot and drops only as much as the legs need to reach the ground.
- **Reaching** (:func:`plan_reach`): candidate stances around the goal (navigable floor in the
  start's floor component) times candidate postures (pelvis drop = crouch, lean = hip and spine
  flexion, tiptoe, side bend) are scored at once (the posture grid is posed once per subject and
  rotated onto each stance); the cheapest few are posed in full (arm IK to the goal, head looking
  at it, the free hand on its knee when bent over) and checked against the scene through a
  caller-supplied collision function, trying other elbow directions where they collide. During
  the clip the posture blends in while the hand follows a Bezier path that rises first and
  arrives along the final forearm; wrists bend so hands never point into the surface near the
  goal or the floor; :func:`refine_reach` closes the last fraction of a millimetre on the real
  body model's FK when needed.
- **Standing** and the **static** fault: micro sway only.

The head always wanders a little (band-limited noise) on top of looking where the actor goes and
then at the goal: the headset-mocap synchronisation needs structure in the head's velocity.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.ndimage import gaussian_filter1d, maximum_filter1d
from scipy.spatial.transform import Rotation

from circle_core.skeleton import SMPLX_JOINT_NAMES, SMPLX_PARENTS, forward_kinematics_np, \
    offsets_from_rest_joints
from circle_core.studio.config import ActorConfig
from circle_core.studio.ik import (
    heading_forward,
    heading_of,
    heading_right,
    local_from_global,
    normalize,
    rot_x,
    rot_y,
    rot_z,
    smoothstep5,
    two_bone_ik,
)

J = {name: i for i, name in enumerate(SMPLX_JOINT_NAMES)}
SIDE_SIGN = {"left": -1.0, "right": 1.0}  # body right is +X at rest
_UP = np.array([0.0, 1.0, 0.0])
# Hanging hands stay above this height (a crouch rests them forward), and turn flat below the next.
_HAND_MIN_Y = 0.22
_HAND_FLAT_Y = 0.45
# The hand's wrist-to-finger-tip axis stays this far above the floor (below it the hand turns up):
# a hand on the floor would become the body's lowest point, which the foot-sliding metric tracks;
# 4.5 cm still let the palm and curled fingers touch the floor.
_HAND_CLEARANCE_M = 0.09
# The reaching hand arrives along its final forearm from this far back (x arm length).
_APPROACH_ARM = 0.35
# Leaning forward more than this, the free hand moves to rest on its knee.
_LEAN_HAND_ON_KNEE = (np.radians(25.0), np.radians(55.0))


def wrap_angle(a):
    """Angles wrapped to (-pi, pi]."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


# ------------------------------------------------------------------------------------------------
# The subject's rest skeleton
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BodyDims:
    """Rest-pose measurements of one subject (metres, Y-up world, zero pose, zero trans).

    Attributes:
        rest: (22, 3) rest joints.
        height_m: standing height (rest mesh top minus sole).
        heel_back_m: how far behind the ankle the heel's ground contact lies.
    """

    rest: np.ndarray
    height_m: float
    heel_back_m: float = 0.05

    @classmethod
    def from_rest(cls, rest_joints: np.ndarray, rest_vertices: np.ndarray | None = None
                  ) -> "BodyDims":
        """From rest joints (22, 3) and optionally the rest mesh (V, 3), both metres Y up."""
        rest = np.asarray(rest_joints, dtype=np.float64).reshape(22, 3)
        if rest_vertices is not None:
            v = np.asarray(rest_vertices, dtype=np.float64)
            height = float(v[:, 1].max() - v[:, 1].min())
            # heel: the rearmost sole vertices (within 2 cm of the ground) under each ankle
            sole = v[v[:, 1] < v[:, 1].min() + 0.02]
            ank = rest[J["right_ankle"]]
            near = sole[np.abs(sole[:, 0] - ank[0]) < 0.05]
            heel_back = float(np.clip(near[:, 2].max() - ank[2], 0.02, 0.10)) if len(near) else 0.05
        else:
            height = float(rest[J["head"], 1] * 1.1)
            heel_back = 0.05
        return cls(rest=rest, height_m=height, heel_back_m=heel_back)

    def bone(self, a: str, b: str) -> float:
        return float(np.linalg.norm(self.rest[J[b]] - self.rest[J[a]]))

    @property
    def leg_length(self) -> float:
        return self.bone("right_hip", "right_knee") + self.bone("right_knee", "right_ankle")

    @property
    def arm_length(self) -> float:
        return self.bone("right_shoulder", "right_elbow") + self.bone("right_elbow", "right_wrist")

    @property
    def hip_half_width(self) -> float:
        return float(abs(self.rest[J["right_hip"], 0] - self.rest[J["pelvis"], 0]))

    @property
    def pelvis_height(self) -> float:
        return float(self.rest[J["pelvis"], 1])

    @property
    def ankle_height(self) -> float:
        return float(self.rest[J["right_ankle"], 1])

    @property
    def shoulder_height(self) -> float:
        return float(self.rest[J["right_shoulder"], 1])

    @property
    def hand_length(self) -> float:
        """Wrist joint to finger tips, metres (0.108 x height, Drillis & Contini)."""
        return 0.108 * self.height_m


# ------------------------------------------------------------------------------------------------
# Drivers -> pose
# ------------------------------------------------------------------------------------------------

@dataclass
class Drivers:
    """Per-frame posture controls (F frames). Angles in radians, positions metres, world.

    Attributes:
        pelvis_pos: (F, 3) pelvis joint position.
        pelvis_yaw: (F,) heading (0 faces -Z, counter-clockwise from above).
        pelvis_pitch: (F,) forward tilt (hip flexion of the whole trunk).
        pelvis_roll: (F,) tilt toward the body's right.
        spine_flex / spine_lateral / spine_twist: (F,) summed over spine1..3: forward bend, bend
            toward the right, turn to the left.
        head_yaw / head_pitch: (F,) head relative to the upper spine, summed over neck and head;
            pitch positive looks down.
        collar_raise: (2, F) shoulder shrug, left and right.
        ankle: (2, F, 3) ankle targets, left and right.
        foot_rot: (2, F, 3, 3) global foot (ankle joint) orientation.
        toe_rot: (2, F, 3, 3) global toe (foot joint) orientation.
        knee_pole: (2, F, 3) direction each knee bends toward.
        hand: (2, F, 3) wrist targets.
        elbow_pole: (2, F, 3) direction each elbow points to.
        hand_away: optional (2, F, 3): a surface normal scaled by a weight in [0, 1]; the hand
            (which otherwise continues the forearm) bends at the wrist so it does not point into
            that surface (fingers through a wall, a shelf, the floor).
    """

    pelvis_pos: np.ndarray
    pelvis_yaw: np.ndarray
    pelvis_pitch: np.ndarray
    pelvis_roll: np.ndarray
    spine_flex: np.ndarray
    spine_lateral: np.ndarray
    spine_twist: np.ndarray
    head_yaw: np.ndarray
    head_pitch: np.ndarray
    collar_raise: np.ndarray
    ankle: np.ndarray
    foot_rot: np.ndarray
    toe_rot: np.ndarray
    knee_pole: np.ndarray
    hand: np.ndarray
    elbow_pole: np.ndarray
    hand_away: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return len(self.pelvis_yaw)


@dataclass
class Pose:
    """The body pose a set of drivers produces (F frames).

    Attributes:
        local_rotmats: (F, 22, 3, 3) local joint rotations (world-aligned rest frames).
        global_rotmats: (F, 22, 3, 3).
        joints: (F, 22, 3) metres, Y-up world.
        trans: (F, 3) metres: the body model's ``trans``.
        leg_error: (2, F) metres, ankle target misses (unreachable targets).
        arm_error: (2, F) metres, wrist target misses.
    """

    local_rotmats: np.ndarray
    global_rotmats: np.ndarray
    joints: np.ndarray
    trans: np.ndarray
    leg_error: np.ndarray
    arm_error: np.ndarray

    def root_orient(self) -> np.ndarray:
        """(F, 3) axis-angle radians."""
        return Rotation.from_matrix(self.local_rotmats[:, 0]).as_rotvec()

    def pose_body(self) -> np.ndarray:
        """(F, 63) axis-angle radians, joints 1..21."""
        f = len(self.local_rotmats)
        return Rotation.from_matrix(self.local_rotmats[:, 1:].reshape(-1, 3, 3)).as_rotvec() \
            .reshape(f, 63)


def _chain_position(dims: BodyDims, glob: dict[int, np.ndarray], pos: dict[int, np.ndarray],
                    j: int) -> np.ndarray:
    p = SMPLX_PARENTS[j]
    off = dims.rest[j] - dims.rest[p]
    return pos[p] + glob[p] @ off


def pose_from_drivers(dims: BodyDims, d: Drivers, arms: bool = True) -> Pose:
    """Turn drivers into local joint rotations (see module docstring).

    Args:
        dims: the subject's rest skeleton.
        d: drivers for F frames.
        arms: solve the arm IK (False leaves the arms at rest: cheaper when only the trunk
            matters, e.g. scoring reach candidates).
    Returns:
        Pose.
    """
    n = d.n_frames
    rest = dims.rest
    glob: dict[int, np.ndarray] = {}
    pos: dict[int, np.ndarray] = {}
    # 1. Pelvis.  # (F, 3, 3)
    glob[0] = rot_y(d.pelvis_yaw) @ rot_x(-d.pelvis_pitch) @ rot_z(-d.pelvis_roll)
    pos[0] = d.pelvis_pos
    # 2. Spine, split evenly over its three joints; neck and head share the head aim.
    spine_local = rot_y(d.spine_twist / 3) @ rot_x(-d.spine_flex / 3) @ rot_z(-d.spine_lateral / 3)
    head_local = rot_y(d.head_yaw / 2) @ rot_x(-d.head_pitch / 2)
    locals_: dict[int, np.ndarray] = {}
    for j in (3, 6, 9):
        locals_[j] = spine_local
    locals_[12] = locals_[15] = head_local
    locals_[13] = rot_z(-d.collar_raise[0])
    locals_[14] = rot_z(d.collar_raise[1])
    for j in (3, 6, 9, 12, 13, 14, 15):
        p = SMPLX_PARENTS[j]
        pos[j] = _chain_position(dims, glob, pos, j)
        glob[j] = glob[p] @ locals_[j]
    # 3. Legs: hip position from the pelvis, two-bone IK to the ankle target.
    leg_err = np.zeros((2, n))
    for k, (hip, knee, ankle, toe) in enumerate(((1, 4, 7, 10), (2, 5, 8, 11))):
        pos[hip] = _chain_position(dims, glob, pos, hip)
        sol = two_bone_ik(pos[hip], d.ankle[k], rest[hip], rest[knee], rest[ankle],
                          rest_pole=np.array([0.0, 0.0, -1.0]), pole=d.knee_pole[k],
                          max_extension=0.9995)
        glob[hip], glob[knee] = sol.upper_global, sol.lower_global
        pos[knee], pos[ankle] = sol.mid, sol.end
        glob[ankle] = d.foot_rot[k]
        glob[toe] = d.toe_rot[k]
        pos[toe] = _chain_position(dims, glob, pos, toe)
        leg_err[k] = sol.reach_error
    # 4. Arms: shoulder from the collar, two-bone IK to the wrist target, hand follows forearm.
    arm_err = np.zeros((2, n))
    for k, (collar, sho, elb, wri) in enumerate(((13, 16, 18, 20), (14, 17, 19, 21))):
        pos[sho] = _chain_position(dims, glob, pos, sho)
        sol = None
        if arms:
            rest_pole = _arm_rest_pole(dims, sho, elb, wri)
            sol = two_bone_ik(pos[sho], d.hand[k], rest[sho], rest[elb], rest[wri],
                              rest_pole=rest_pole, pole=d.elbow_pole[k], max_extension=0.9995)
            glob[sho], glob[elb] = sol.upper_global, sol.lower_global
            arm_err[k] = sol.reach_error
        else:
            glob[sho] = glob[elb] = glob[collar]
        glob[wri] = glob[elb]
        if arms and d.hand_away is not None:
            glob[wri] = _wrist_away(glob[elb], rest[wri] - rest[elb], d.hand_away[k])
        if arms:
            pos[wri] = _chain_position(dims, glob, pos, wri) if sol is None else sol.end
            glob[wri] = _hand_above_floor(glob[wri], rest[wri] - rest[elb], pos[wri],
                                          dims.hand_length, _HAND_CLEARANCE_M)
    global_rotmats = np.stack([glob[j] for j in range(22)], axis=1)
    local = local_from_global(global_rotmats, SMPLX_PARENTS)
    trans = d.pelvis_pos - rest[0]
    fk = forward_kinematics_np(local, offsets_from_rest_joints(rest), trans)
    return Pose(local_rotmats=local, global_rotmats=fk.global_rotmats, joints=fk.positions,
                trans=trans, leg_error=leg_err, arm_error=arm_err)


def _wrist_away(elbow_rot: np.ndarray, rest_forearm: np.ndarray, away: np.ndarray
                ) -> np.ndarray:
    """Global wrist rotations (F, 3, 3): the forearm's, bent so the hand's direction keeps an
    angle away from the surface normal ``away`` (F, 3; its length is the weight)."""
    w = np.clip(np.linalg.norm(away, axis=1), 0.0, 1.0)
    if not np.any(w > 0):
        return elbow_rot
    n = normalize(away)
    f = normalize(elbow_rot @ rest_forearm)                                    # (F, 3)
    # lift the direction until it leans at least ~15 degrees away from the surface
    into = np.sum(f * n, axis=1)
    want = normalize(f + np.maximum(0.0, 0.25 - into)[:, None] * n)
    want = normalize((1 - w)[:, None] * f + w[:, None] * want)
    return _rotation_between(f, want) @ elbow_rot


def _hand_above_floor(wrist_rot: np.ndarray, rest_forearm: np.ndarray, wrist_pos: np.ndarray,
                      hand_length: float, clearance: float = 0.03) -> np.ndarray:
    """Global wrist rotations (F, 3, 3) bent up just enough that the finger tips (the hand
    continues the forearm at rest) stay ``clearance`` above the floor."""
    h = normalize(wrist_rot @ rest_forearm)                                    # (F, 3)
    need = np.clip((clearance - wrist_pos[:, 1]) / hand_length, -1.0, 0.999)   # min h_y
    low = h[:, 1] < need
    if not np.any(low):
        return wrist_rot
    flat = normalize(h * [1.0, 0.0, 1.0], fallback=np.array([0.0, 0.0, -1.0]))
    want = flat * np.sqrt(1.0 - need * need)[:, None] + need[:, None] * _UP
    out = wrist_rot.copy()
    out[low] = _rotation_between(h[low], want[low]) @ wrist_rot[low]
    return out


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(F, 3, 3) the smallest rotations taking unit vectors a (F, 3) onto b (F, 3)."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=1)
    c = np.clip(np.sum(a * b, axis=1), -1.0, 1.0)
    angle = np.arctan2(s, c)
    rotvec = normalize(axis, fallback=np.array([1.0, 0.0, 0.0])) * angle[:, None]
    return Rotation.from_rotvec(rotvec).as_matrix()


def _arm_rest_pole(dims: BodyDims, sho: int, elb: int, wri: int) -> np.ndarray:
    """The rest arm's bend direction (the elbow's offset from the shoulder-wrist line); anny's
    A-pose arm is bent, so this is well defined; a straight arm would bend backward."""
    s, e, w = dims.rest[sho], dims.rest[elb], dims.rest[wri]
    line = normalize(w - s)
    off = (e - s) - np.dot(e - s, line) * line
    if np.linalg.norm(off) < 1e-3:
        return np.array([0.0, 0.0, 1.0])
    return off / np.linalg.norm(off)


# ------------------------------------------------------------------------------------------------
# Footsteps
# ------------------------------------------------------------------------------------------------

@dataclass
class FootPlan:
    """Where and when the feet are planted.

    Attributes:
        frames_xz: (N+1, 2) metres: stance frames (pelvis reference on the floor), frame 0 = start.
        frames_yaw: (N+1,) radians, unwrapped.
        plants: per foot (left, right), a list of (t_on_s, t_off_s, frame index) stance intervals;
            the first starts at -inf, the last ends at +inf.
        first_lift_s / last_land_s: time of the first lift-off and of the last landing
            (equal to ``start_s`` when no step is taken).
        key_t / key_xz / key_yaw: pelvis keys (mid double support).
        swings: list of (foot, t_off_s, t_on_s).
    """

    frames_xz: np.ndarray
    frames_yaw: np.ndarray
    plants: list[list[tuple[float, float, int]]]
    first_lift_s: float
    last_land_s: float
    key_t: np.ndarray
    key_xz: np.ndarray
    key_yaw: np.ndarray
    swings: list[tuple[int, float, float]] = field(default_factory=list)

    @property
    def n_steps(self) -> int:
        return len(self.swings)


def smooth_path(path_xz: np.ndarray, spacing_m: float = 0.02, sigma_m: float = 0.25) -> np.ndarray:
    """Resample a polyline evenly and round its corners (Gaussian in arclength, ends fixed).

    Args:
        path_xz: (N, 2) metres.
    Returns:
        (M, 2) metres, first and last points unchanged.
    """
    p = np.asarray(path_xz, dtype=np.float64).reshape(-1, 2)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    p = p[keep]
    if len(p) < 2:
        return p
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    m = max(2, int(np.ceil(s[-1] / spacing_m)) + 1)
    si = np.linspace(0.0, s[-1], m)
    q = np.stack([np.interp(si, s, p[:, 0]), np.interp(si, s, p[:, 1])], axis=1)
    if len(p) > 2 and m > 4:
        sig = min(sigma_m / spacing_m, m / 6.0)
        # smooth the deviation from the straight start->end chord so the ends stay put
        chord = q[0] + (si / si[-1])[:, None] * (q[-1] - q[0])
        dev = gaussian_filter1d(q - chord, sig, axis=0, mode="constant")
        w = np.minimum(1.0, np.minimum(si, si[-1] - si) / max(3 * sigma_m, 1e-6))
        q = chord + (q - chord) * (1 - w[:, None]) + dev * w[:, None]
    return q


def _stance_frames(path_xz: np.ndarray, start_yaw: float, end_yaw: float, step_m: float,
                   cfg: ActorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Stance frames from start to end: turn in place, walk the path, turn to ``end_yaw``."""
    path = smooth_path(path_xz)
    xz = [path[0]]
    yaw = [float(start_yaw)]
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0
    turn_max = np.radians(cfg.turn_step_deg)

    def turn_to(target: float) -> None:
        delta = float(wrap_angle(target - yaw[-1]))
        n = int(np.ceil(abs(delta) / turn_max))
        for _ in range(n):
            xz.append(xz[-1].copy())
            yaw.append(yaw[-1] + delta / n)

    if length > 0.12:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        tangent = np.gradient(path, s, axis=0)
        head = np.unwrap(heading_of(np.stack([tangent[:, 0], np.zeros(len(s)), tangent[:, 1]], 1)))
        # start heading: turn in place first when the path leaves far to the side
        if abs(wrap_angle(head[0] - yaw[-1])) > np.radians(cfg.turn_in_place_deg):
            turn_to(float(head[0]))
        n_walk = max(1, int(np.ceil(length / step_m)))
        for k in range(1, n_walk + 1):
            sk = length * k / n_walk
            h = float(np.interp(sk, s, head))
            prev = yaw[-1]
            h = prev + float(wrap_angle(h - prev))
            # limit the per-step turn; the rest is made up by the final turn
            h = prev + float(np.clip(h - prev, -turn_max, turn_max))
            xz.append(np.array([np.interp(sk, s, path[:, 0]), np.interp(sk, s, path[:, 1])]))
            yaw.append(h)
    elif length > 1e-6:
        xz.append(path[-1].copy())
        yaw.append(yaw[-1])
    # end heading: the last frame takes it directly when close, else turn in place
    if abs(wrap_angle(end_yaw - yaw[-1])) > np.radians(cfg.turn_in_place_deg) or len(xz) == 1:
        turn_to(float(end_yaw))
    else:
        yaw[-1] = yaw[-1] + float(wrap_angle(end_yaw - yaw[-1]))
    return np.array(xz), np.unwrap(np.array(yaw))


def plan_footsteps(dims: BodyDims, cfg: ActorConfig, path_xz: np.ndarray, start_yaw: float,
                   end_yaw: float, start_s: float, rng: np.random.Generator) -> FootPlan:
    """Plan steps along ``path_xz`` starting at time ``start_s``.

    Args:
        dims: rest skeleton (step length scales with height).
        cfg: actor style.
        path_xz: (N, 2) metres, first = where the actor stands, last = where it ends.
        start_yaw / end_yaw: radians.
        start_s: time of the first lift-off.
        rng: for small per-step timing variation.
    Returns:
        FootPlan.
    """
    step_m = cfg.step_length_per_height * dims.height_m
    frames_xz, frames_yaw = _stance_frames(path_xz, start_yaw, end_yaw, step_m, cfg)
    n = len(frames_xz) - 1
    plants: list[list[tuple[float, float, int]]] = [[(-np.inf, np.inf, 0)], [(-np.inf, np.inf, 0)]]
    key_t, key_xz, key_yaw = [start_s - 1e-3], [frames_xz[0]], [frames_yaw[0]]
    swings: list[tuple[int, float, float]] = []
    if n == 0:
        return FootPlan(frames_xz, frames_yaw, plants, start_s, start_s, np.array(key_t),
                        np.array(key_xz), np.array(key_yaw), swings)
    # The first foot: toward the first turn, else the right.
    first_turn = frames_yaw[1] - frames_yaw[0]
    foot = 0 if first_turn > 1e-3 else 1
    # Steps: 1..n land on frames 1..n alternating feet, a final one squares up on frame n.
    targets = list(range(1, n + 1)) + [n]
    t = start_s
    where = [0, 0]  # current frame of each foot
    for i, frame in enumerate(targets):
        a = _foot_xz(dims, cfg, frames_xz[where[foot]], frames_yaw[where[foot]], foot)
        b = _foot_xz(dims, cfg, frames_xz[frame], frames_yaw[frame], foot)
        dist = float(np.linalg.norm(b - a))
        turn = abs(frames_yaw[frame] - frames_yaw[where[foot]])
        if dist < 0.02 and turn < np.radians(3.0):
            # nothing to do for this foot (e.g. squaring step already square)
            foot = 1 - foot
            continue
        swing = cfg.swing_s * float(np.clip(0.55 + 0.45 * dist / (2.0 * step_m), 0.6, 1.05))
        swing *= float(rng.uniform(0.95, 1.05))
        t_off, t_on = t, t + swing
        # close the current plant, open the new one
        on0, _, fr0 = plants[foot][-1]
        plants[foot][-1] = (on0, t_off, fr0)
        plants[foot].append((t_on, np.inf, frame))
        swings.append((foot, t_off, t_on))
        where[foot] = frame
        ds = cfg.double_support_s * float(rng.uniform(0.9, 1.1))
        key_t.append(t_on + 0.1 * ds)
        key_xz.append(0.5 * (frames_xz[where[0]] + frames_xz[where[1]]))
        key_yaw.append(0.5 * (frames_yaw[where[0]] + frames_yaw[where[1]]))
        t = t_on + ds
        foot = 1 - foot
    last_land = swings[-1][2] if swings else start_s
    return FootPlan(frames_xz, frames_yaw, plants, swings[0][1] if swings else start_s, last_land,
                    np.array(key_t), np.array(key_xz), np.array(key_yaw), swings)


def _foot_xz(dims: BodyDims, cfg: ActorConfig, frame_xz: np.ndarray, yaw: float, foot: int
             ) -> np.ndarray:
    """Ankle ground position of ``foot`` (0 left, 1 right) standing on a stance frame."""
    side = -1.0 if foot == 0 else 1.0
    right = heading_right(yaw)[0, [0, 2]]
    fwd = heading_forward(yaw)[0, [0, 2]]
    ankle = dims.rest[J["left_ankle"] if foot == 0 else J["right_ankle"]]
    fwd_off = -(ankle[2] - dims.rest[0, 2])  # rest ankle ahead of the pelvis (-Z is forward)
    return frame_xz + side * cfg.stance_width_per_hip * dims.hip_half_width * right + fwd_off * fwd


# ------------------------------------------------------------------------------------------------
# Gait evaluation
# ------------------------------------------------------------------------------------------------

@dataclass
class FootTrack:
    """Per-frame foot state of both feet (from :func:`foot_tracks`).

    Attributes:
        ankle: (2, F, 3) ankle targets; foot_rot / toe_rot: (2, F, 3, 3); yaw: (2, F);
        planted: (2, F) bool; fwd_offset: (2, F) metres, ankle ahead of the pelvis.
    """

    ankle: np.ndarray
    foot_rot: np.ndarray
    toe_rot: np.ndarray
    yaw: np.ndarray
    planted: np.ndarray


# heel-toe roll: toe-up at heel strike, heel rise before toe-off
_TOE_UP = np.radians(12.0)
_HEEL_RISE = np.radians(25.0)
_TOE_UP_S = 0.12
_HEEL_RISE_S = 0.34


def _foot_pose(dims: BodyDims, foot: int, xz: np.ndarray, yaw: np.ndarray, pitch: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ankle position and foot/toe rotations of a foot on the ground (N samples).

    ``pitch`` > 0 lifts the toes about the heel contact; < 0 lifts the heel about the ball (toes
    stay flat on the floor). ``xz`` (N, 2) is the flat foot's ankle ground position.
    """
    a_j, b_j = (7, 10) if foot == 0 else (8, 11)
    rest_a, rest_b = dims.rest[a_j], dims.rest[b_j]
    ry = rot_y(yaw)
    ankle_flat = np.stack([xz[:, 0], np.full(len(xz), rest_a[1]), xz[:, 1]], axis=1)
    foot_rot = ry @ rot_x(pitch)
    # ball pivot (heel rise)
    ball = ankle_flat + ry @ (rest_b - rest_a)
    ankle_heel_rise = ball + (foot_rot @ (rest_a - rest_b))
    # heel pivot (toe up): heel contact on the floor behind the ankle
    heel_rest = np.array([rest_a[0], 0.0, rest_a[2] + dims.heel_back_m])
    heel = ankle_flat + ry @ (heel_rest - rest_a)
    ankle_toe_up = heel + (foot_rot @ (rest_a - heel_rest))
    up = (pitch > 0)[:, None]
    ankle = np.where(up, ankle_toe_up, ankle_heel_rise)
    toe_rot = np.where(up[..., None], foot_rot, ry)
    return ankle, foot_rot, toe_rot


def foot_tracks(dims: BodyDims, cfg: ActorConfig, plan: FootPlan, t: np.ndarray,
                heel_raise: np.ndarray | None = None) -> FootTrack:
    """Evaluate both feet at times ``t`` (F,) seconds.

    Args:
        heel_raise: optional (F,) radians of extra tiptoe (reaching high), applied while planted.
    """
    f = len(t)
    ankle = np.zeros((2, f, 3))
    foot_rot = np.zeros((2, f, 3, 3))
    toe_rot = np.zeros((2, f, 3, 3))
    yaw_out = np.zeros((2, f))
    planted = np.zeros((2, f), dtype=bool)
    extra = np.zeros(f) if heel_raise is None else heel_raise
    for foot in (0, 1):
        plants = plan.plants[foot]
        xz_p = np.array([_foot_xz(dims, cfg, plan.frames_xz[fr], plan.frames_yaw[fr], foot)
                         for _, _, fr in plants])
        yaw_p = np.array([plan.frames_yaw[fr] for _, _, fr in plants])
        on = np.array([p[0] for p in plants])
        off = np.array([p[1] for p in plants])
        k = np.clip(np.searchsorted(on, t, side="right") - 1, 0, len(plants) - 1)
        in_stance = t <= off[k]
        # pitch while planted: toe-up fading after landing, heel rising before lift-off
        since_on = t - on[k]
        to_off = off[k] - t
        pitch = np.where(np.isfinite(on[k]),
                         _TOE_UP * (1.0 - smoothstep5(since_on / _TOE_UP_S)), 0.0)
        pitch = pitch - np.where(np.isfinite(off[k]),
                                 _HEEL_RISE * (1.0 - smoothstep5(to_off / _HEEL_RISE_S)), 0.0)
        pitch = pitch - extra
        a_st, fr_st, tr_st = _foot_pose(dims, foot, xz_p[k], yaw_p[k], pitch)
        ankle[foot], foot_rot[foot], toe_rot[foot] = a_st, fr_st, tr_st
        yaw_out[foot] = yaw_p[k]
        planted[foot] = in_stance
        # swings: between off[k] and on[k+1]
        sw = ~in_stance
        if sw.any():
            idx = np.flatnonzero(sw)
            kk = k[idx]
            t0, t1 = off[kk], on[kk + 1]
            tau = np.clip((t[idx] - t0) / (t1 - t0), 0.0, 1.0)
            # end poses of the swing: heel risen at lift-off, toe up at landing
            a0, r0, _ = _foot_pose(dims, foot, xz_p[kk], yaw_p[kk], np.full(len(idx), -_HEEL_RISE))
            a1, r1, _ = _foot_pose(dims, foot, xz_p[kk + 1], yaw_p[kk + 1],
                                   np.full(len(idx), _TOE_UP))
            # horizontal motion only once the foot is off the floor, ending before it lands:
            # a foot that slides while lowest is what the foot-sliding metric counts
            u = smoothstep5((tau - 0.2) / 0.66)
            lift = np.sin(np.pi * tau) ** 1.2                # vertical arc
            a = a0 + (a1 - a0) * u[:, None]
            a[:, 1] += cfg.foot_clearance_m * lift * min(1.0, 0.4 + float(
                np.linalg.norm(xz_p[kk + 1][0] - xz_p[kk][0])) / 0.3)
            yaw_s = yaw_p[kk] + (yaw_p[kk + 1] - yaw_p[kk]) * u
            pitch_s = -_HEEL_RISE + (_TOE_UP + _HEEL_RISE) * smoothstep5(tau)
            rot = rot_y(yaw_s) @ rot_x(pitch_s)
            # the toes leave the floor flat and land pitched with the foot (toe-up)
            toe_pitch = _TOE_UP * smoothstep5(tau)
            ankle[foot, idx] = a
            foot_rot[foot, idx] = rot
            toe_rot[foot, idx] = rot_y(yaw_s) @ rot_x(toe_pitch)
            yaw_out[foot, idx] = yaw_s
    return FootTrack(ankle=ankle, foot_rot=foot_rot, toe_rot=toe_rot, yaw=yaw_out, planted=planted)


def band_noise(rng: np.random.Generator, n: int, rate_hz: float, bandwidth_hz: float) -> np.ndarray:
    """(n,) smooth zero-mean noise of unit standard deviation (Gaussian-filtered white noise)."""
    sigma = rate_hz / (2.0 * np.pi * max(bandwidth_hz, 1e-3))
    pad = int(4 * sigma) + 1
    x = gaussian_filter1d(rng.standard_normal(n + 2 * pad), sigma)[pad:pad + n]
    sd = float(np.std(x))
    return x / sd if sd > 1e-12 else x


# ------------------------------------------------------------------------------------------------
# Reaching postures
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ReachPose:
    """A final reaching posture and where it stands.

    Angles radians, lengths metres. ``stance_xz`` / ``yaw`` is the stance frame the feet stand on.
    """

    goal: tuple[float, float, float]
    hand: str                  # "left" | "right"
    stance_xz: tuple[float, float]
    yaw: float
    drop: float = 0.0          # pelvis lowered by this (crouch)
    lean: float = 0.0          # trunk forward: half hip flexion (pelvis pitch), half spine
    lateral: float = 0.0       # spine bend toward the hand's side
    heel: float = 0.0          # tiptoe
    back_shift: float = 0.0    # pelvis moved back to balance a lean
    score: float = 0.0         # the plan's cost (lower is better)
    collisions: int = 0        # 1 when the final posture penetrates the scene by > 1 cm
    penetration_m: float = 0.0  # deepest planned penetration of the final posture
    reach_ratio: float = 0.0   # shoulder-goal distance / arm length
    surface_normal: tuple[float, float, float] | None = None  # nearest surface -> goal, unit
    elbow: int = 0             # ELBOW_MODES index of the reaching elbow

    @property
    def side(self) -> int:
        return 0 if self.hand == "left" else 1


def _posture_drivers(dims: BodyDims, cfg: ActorConfig, stance_xz: np.ndarray, yaw: np.ndarray,
                     drop: np.ndarray, lean: np.ndarray, lateral: np.ndarray, twist: np.ndarray,
                     heel: np.ndarray, back_shift: np.ndarray, side_sign: np.ndarray) -> Drivers:
    """Drivers of a standing/reaching posture for N candidates (arms hanging)."""
    n = len(yaw)
    fwd = heading_forward(yaw)
    ankles = np.zeros((2, n, 3))
    frot = np.zeros((2, n, 3, 3))
    trot = np.zeros((2, n, 3, 3))
    for foot in (0, 1):
        xz = _foot_xz_batch(dims, cfg, stance_xz, yaw, foot)
        a, fr, tr = _foot_pose(dims, foot, xz, yaw, -heel)
        ankles[foot], frot[foot], trot[foot] = a, fr, tr
    heel_lift = _heel_lift(dims, heel)
    pelvis = np.stack([stance_xz[:, 0], np.full(n, dims.pelvis_height) - drop + heel_lift,
                       stance_xz[:, 1]], axis=1) - fwd * back_shift[:, None]
    knee_pole = _knee_pole(yaw, 0.25)
    return Drivers(
        pelvis_pos=pelvis, pelvis_yaw=yaw, pelvis_pitch=0.5 * lean, pelvis_roll=np.zeros(n),
        spine_flex=0.5 * lean, spine_lateral=lateral * side_sign, spine_twist=twist,
        head_yaw=np.zeros(n), head_pitch=np.zeros(n), collar_raise=np.zeros((2, n)),
        ankle=ankles, foot_rot=frot, toe_rot=trot, knee_pole=knee_pole,
        hand=np.zeros((2, n, 3)), elbow_pole=np.zeros((2, n, 3)))


def _foot_xz_batch(dims: BodyDims, cfg: ActorConfig, frame_xz: np.ndarray, yaw: np.ndarray,
                   foot: int) -> np.ndarray:
    side = -1.0 if foot == 0 else 1.0
    right = heading_right(yaw)[:, [0, 2]]
    fwd = heading_forward(yaw)[:, [0, 2]]
    ankle = dims.rest[J["left_ankle"] if foot == 0 else J["right_ankle"]]
    fwd_off = -(ankle[2] - dims.rest[0, 2])
    return frame_xz + side * cfg.stance_width_per_hip * dims.hip_half_width * right + fwd_off * fwd


def _heel_lift(dims: BodyDims, heel: np.ndarray) -> np.ndarray:
    """How much tiptoeing by ``heel`` radians raises the ankle (ball pivot)."""
    v = dims.rest[J["right_ankle"]] - dims.rest[J["right_foot"]]
    a, b = v[1], v[2]
    return (a * np.cos(heel) + b * np.sin(heel)) - a


def _knee_pole(yaw: np.ndarray, outward: float) -> np.ndarray:
    """(2, N, 3) knee bend directions: forward, a little outward."""
    fwd = heading_forward(yaw)
    right = heading_right(yaw)
    return np.stack([normalize(fwd - outward * right), normalize(fwd + outward * right)])


@dataclass(frozen=True)
class PostureGrid:
    """Candidate reaching postures evaluated once per subject and hand, at the origin facing -Z.

    Attributes:
        drop / lean / lateral / heel / back: (P,) posture values (see :class:`ReachPose`).
        shoulder: (P, 3) metres: the reaching shoulder at stance (0, 0), heading 0.
        points: (P, K, 3) metres: body sample points (trunk, head, legs) for collision scoring.
        leg_ok: (P,) the legs reach the floor in that posture.
    """

    drop: np.ndarray
    lean: np.ndarray
    lateral: np.ndarray
    heel: np.ndarray
    back: np.ndarray
    shoulder: np.ndarray
    points: np.ndarray
    leg_ok: np.ndarray
    joints: np.ndarray
    global_rotmats: np.ndarray


_POSTURE_CACHE: dict = {}


def posture_grid(dims: BodyDims, cfg: ActorConfig, hand: str) -> PostureGrid:
    """The :class:`PostureGrid` of a subject and hand (cached per rest skeleton)."""
    key = (dims.rest.tobytes(), dims.height_m, cfg, hand)
    if key in _POSTURE_CACHE:
        return _POSTURE_CACHE[key]
    max_drop = cfg.max_pelvis_drop_per_leg * dims.leg_length
    drops = max_drop * np.linspace(0.0, 1.0, 11)
    leans = np.radians(np.arange(0.0, cfg.max_spine_flex_deg + 1e-6, 7.5))
    laterals = np.radians([0.0, 12.0, 24.0])
    heels = np.radians(np.linspace(0.0, cfg.max_heel_raise_deg, 3))
    d, l, la = (a.ravel() for a in np.meshgrid(drops, leans, laterals, indexing="ij"))
    h = np.zeros_like(d)
    # tiptoe only standing (nearly) upright
    up_l, up_h = (a.ravel() for a in np.meshgrid(leans[leans <= np.radians(8.0)], heels[1:],
                                                 indexing="ij"))
    d = np.concatenate([d, np.zeros_like(up_l)])
    l = np.concatenate([l, up_l])
    la = np.concatenate([la, np.zeros_like(up_l)])
    h = np.concatenate([h, up_h])
    n = len(d)
    back = 0.12 * np.sin(l) * (dims.shoulder_height - dims.pelvis_height)
    drv = _posture_drivers(dims, cfg, np.zeros((n, 2)), np.zeros(n), d, l, la, np.zeros(n), h,
                           back, np.full(n, SIDE_SIGN[hand]))
    pose = pose_from_drivers(dims, drv, arms=False)
    sho = J["left_shoulder"] if hand == "left" else J["right_shoulder"]
    grid = PostureGrid(drop=d, lean=l, lateral=la, heel=h, back=back,
                       shoulder=pose.joints[:, sho].copy(), points=_body_sample_points(pose.joints),
                       leg_ok=pose.leg_error.max(axis=0) < 1e-3, joints=pose.joints,
                       global_rotmats=pose.global_rotmats)
    _POSTURE_CACHE[key] = grid
    return grid


def plan_reach(dims: BodyDims, cfg: ActorConfig, goal: np.ndarray, hand: str,
               candidates_xz: np.ndarray, contains=None, collide=None,
               n_checked: int = 48, surface_normal: tuple[float, float, float] | None = None
               ) -> ReachPose:
    """Choose where to stand and how to bend to put the wrist on ``goal``.

    Every (stance candidate, heading, posture) triple is scored at once: the posture grid's
    shoulders are computed once per subject at the origin and moved to each stance by a rotation
    about +Y (the posture does not depend on where it stands). The cheapest few hundred are then
    checked for body points inside furniture.

    Args:
        dims: rest skeleton.
        cfg: actor style.
        goal: (3,) metres, Y-up world: the wrist target.
        hand: "left" or "right".
        candidates_xz: (C, 2) metres: stance positions to consider (navigable floor reachable from
            the start, see :func:`stance_candidates`); at least one.
        contains: optional callable (P, 3) -> (P,) bool, True inside furniture (``Scene.contains``):
            body sample points inside count against a candidate.
        collide: optional callable (global_rotmats (K, 22, 3, 3), joints (K, 22, 3)) -> (K,)
            metres, the deepest penetration of the posed body into the scene (e.g. skinned skin
            vertices against ``SceneCollider``); preferred over ``contains`` when given.
        n_checked: how many of the cheapest candidates get the collision check (plus the best
            of each stance, so a blocked stance does not hide the others); the best half of
            them that still collide also try the other elbow directions.
        surface_normal: the direction from the surface nearest to the goal toward it (the hand
            bends away from that surface); kept in the returned ReachPose.
    Returns:
        the chosen ReachPose; its ``reach_ratio`` > ``cfg.max_reach`` means the goal is out of
        reach from every candidate (the clip will not complete).
    """
    goal = np.asarray(goal, dtype=np.float64).reshape(3)
    cand = np.asarray(candidates_xz, dtype=np.float64).reshape(-1, 2)
    if len(cand) == 0:
        raise ValueError("plan_reach needs at least one stance candidate")
    grid = posture_grid(dims, cfg, hand)
    # 1. Headings: toward the goal, +-30 degrees (the search lines the shoulder up).
    to_goal = goal[[0, 2]][None] - cand
    base = heading_of(np.stack([to_goal[:, 0], np.zeros(len(cand)), to_goal[:, 1]], 1))
    offsets = np.radians(np.arange(-30.0, 30.1, 7.5))
    yaw = base[:, None] + offsets[None]                                        # (C, Y)
    c, sn = np.cos(yaw), np.sin(yaw)
    # 2. Shoulder of every (stance, heading, posture): R_y(yaw) @ s + stance.  # (C, Y, P, 3)
    sx, sy, sz = grid.shoulder[:, 0], grid.shoulder[:, 1], grid.shoulder[:, 2]
    wx = cand[:, 0, None, None] + c[..., None] * sx + sn[..., None] * sz
    wz = cand[:, 1, None, None] - sn[..., None] * sx + c[..., None] * sz
    vx, vy, vz = goal[0] - wx, goal[1] - sy[None, None], goal[2] - wz
    dist = np.sqrt(vx * vx + vy * vy + vz * vz)
    ratio = dist / dims.arm_length
    # forward of each heading: (-sin, 0, -cos); goal in front of the shoulder, not behind
    ahead = (-(sn[..., None]) * vx - c[..., None] * vz) / np.maximum(dist, 1e-9)
    # 3. Cost: comfortable arm extension, little effort.
    effort = (1.2 * grid.lean ** 2 + 2.0 * (grid.drop / dims.leg_length) ** 2
              + 1.5 * grid.heel ** 2 + 0.3 * grid.lateral ** 2 + 5.0 * ~grid.leg_ok)
    cost = (40.0 * (ratio - cfg.comfortable_reach) ** 2 + 300.0 * np.maximum(0, ratio - cfg.max_reach)
            + effort[None, None] + 0.05 * np.abs(offsets)[None, :, None]
            + 2.0 * np.maximum(0.0, 0.2 - ahead))
    feasible = ratio <= cfg.max_reach
    full = cost + 100.0 * ~feasible                                            # (C, Y, P)
    flat = full.ravel()
    # 4. Collision check on a diverse shortlist: the best few per stance plus the best overall.
    per_stance = np.argsort(full.reshape(len(cand), -1), axis=1, kind="stable")[:, :1]
    picks = (np.arange(len(cand))[:, None] * full[0].size + per_stance).ravel()
    best = np.argsort(flat, kind="stable")[:n_checked]
    top = np.unique(np.concatenate([best, picks[np.argsort(flat[picks], kind="stable")][:n_checked]]))
    ci, yi, pi = np.unravel_index(top, cost.shape)
    coll = np.zeros(len(top), dtype=np.int64)
    penalty = np.zeros(len(top))
    elbow = np.zeros(len(top), dtype=np.int64)
    if collide is not None:
        def depth_of(sel: np.ndarray, mode: int) -> np.ndarray:
            pose = final_pose(dims, cfg, cand[ci[sel]], yaw[ci[sel], yi[sel]], grid.drop[pi[sel]],
                              grid.lean[pi[sel]], grid.lateral[pi[sel]], grid.heel[pi[sel]],
                              grid.back[pi[sel]], goal, hand, surface_normal,
                              elbow=np.full(len(sel), mode))
            return np.asarray(collide(pose.global_rotmats, pose.joints), dtype=np.float64)

        depth = depth_of(np.arange(len(top)), 0)
        # the other elbow directions, for the best candidates that still collide
        order = np.argsort(flat[top] + 300.0 * depth, kind="stable")[:n_checked // 2]
        retry = order[depth[order] > 0.01]
        for mode in range(1, len(ELBOW_MODES)):
            if len(retry) == 0:
                break
            dm = depth_of(retry, mode) + 0.002 * mode  # a small preference for the natural elbow
            better = dm < depth[retry]
            depth[retry[better]] = dm[better]
            elbow[retry[better]] = mode
        coll = (depth > 0.01).astype(np.int64)
        penalty = 300.0 * depth  # 3 per cm of the deepest penetration
    elif contains is not None:
        pts = grid.points[pi]                                                  # (T, K, 3)
        cy, sy_ = np.cos(yaw[ci, yi])[:, None], np.sin(yaw[ci, yi])[:, None]
        world = np.stack([cand[ci, 0, None] + cy * pts[..., 0] + sy_ * pts[..., 2], pts[..., 1],
                          cand[ci, 1, None] - sy_ * pts[..., 0] + cy * pts[..., 2]], axis=-1)
        coll = np.asarray(contains(world.reshape(-1, 3)), dtype=bool).reshape(pts.shape[:2]) \
            .sum(axis=1)
        penalty = 1.5 * coll
    total = flat[top] + penalty
    k = int(np.argmin(total))
    b_c, b_y, b_p = int(ci[k]), int(yi[k]), int(pi[k])
    return ReachPose(goal=tuple(float(x) for x in goal), hand=hand,
                     stance_xz=(float(cand[b_c, 0]), float(cand[b_c, 1])),
                     yaw=float(yaw[b_c, b_y]), drop=float(grid.drop[b_p]),
                     lean=float(grid.lean[b_p]), lateral=float(grid.lateral[b_p]),
                     heel=float(grid.heel[b_p]), back_shift=float(grid.back[b_p]),
                     score=float(total[k]), collisions=int(coll[k]),
                     penetration_m=float(depth[k]) if collide is not None else 0.0,
                     reach_ratio=float(ratio[b_c, b_y, b_p]),
                     surface_normal=surface_normal, elbow=int(elbow[k]))


ELBOW_MODES = ("down", "out", "up")  # where the reaching elbow points


def _reach_elbow_pole(mode: np.ndarray, side: float, yaw: np.ndarray, reach_dir: np.ndarray
                      ) -> np.ndarray:
    """(N, 3) elbow bend directions of the reaching arm for ``ELBOW_MODES`` indices (N,):
    down and out (the default, out only when reaching up), straight out, or up and out
    (reaching over or around something)."""
    right = heading_right(yaw)
    back = -heading_forward(yaw)
    up_amount = np.clip(reach_dir[:, 1], 0.0, 1.0)[:, None]
    down = normalize(side * 0.7 * right - (1 - up_amount) * _UP)
    out = normalize(side * right + 0.3 * back)
    up = normalize(side * 0.6 * right + 0.8 * _UP)
    mode = np.asarray(mode)[:, None]
    return np.where(mode == 0, down, np.where(mode == 1, out, up))


def final_pose(dims: BodyDims, cfg: ActorConfig, stance_xz: np.ndarray, yaw: np.ndarray,
               drop: np.ndarray, lean: np.ndarray, lateral: np.ndarray, heel: np.ndarray,
               back: np.ndarray, goal: np.ndarray, hand: str,
               surface_normal: tuple[float, float, float] | None = None,
               elbow: np.ndarray | None = None) -> Pose:
    """The full body at the end of a reach for N candidate (stance, posture) pairs: the reaching
    wrist on ``goal``, the other arm hanging (as :func:`synthesize_clip` ends).

    Args:
        stance_xz: (N, 2) metres; yaw, drop, lean, lateral, heel, back: (N,) (ReachPose units).
        goal: (3,) metres. hand: "left" | "right".
        elbow: optional (N,) ``ELBOW_MODES`` indices (default 0, down and out).
    """
    n = len(yaw)
    side = SIDE_SIGN[hand]
    k = 0 if hand == "left" else 1
    d = _posture_drivers(dims, cfg, stance_xz, yaw, drop, lean, lateral, np.zeros(n), heel, back,
                         np.full(n, side))
    pose = pose_from_drivers(dims, d, arms=False)
    fwd, right = heading_forward(yaw), heading_right(yaw)
    goal = np.asarray(goal, dtype=np.float64)
    # the actor looks at the goal (as synthesize_clip ends), which moves the head
    d.head_yaw, d.head_pitch = _head_angles(pose.joints[:, 15], pose.global_rotmats[:, 9],
                                            np.broadcast_to(goal, (n, 3)))
    for arm, sho in ((0, 16), (1, 17)):
        sgn = -1.0 if arm == 0 else 1.0
        if arm == k:
            d.hand[arm] = np.broadcast_to(goal, (n, 3))
            v1 = normalize(goal[None] - pose.joints[:, sho])
            mode = np.zeros(n, dtype=np.int64) if elbow is None else np.asarray(elbow)
            d.elbow_pole[arm] = _reach_elbow_pole(mode, sgn, yaw, v1)
            d.collar_raise[arm] = np.radians(12.0) * np.clip(
                (goal[1] - dims.shoulder_height) / 0.4, 0.0, 1.0)
        else:
            abd = np.radians(5.0)
            v = sgn * np.sin(abd) * right - np.cos(abd) * _UP + np.sin(np.radians(6.0)) * fwd
            d.hand[arm] = _free_hand(pose.joints, arm, yaw, lean,
                                     pose.joints[:, sho] + 0.94 * dims.arm_length * v)
            d.elbow_pole[arm] = normalize(-fwd + sgn * 0.5 * right - 0.2 * _UP)
    away = np.zeros((2, n, 3))
    low = np.clip((_HAND_FLAT_Y - d.hand[:, :, 1]) / 0.2, 0.0, 1.0)
    away[:] = low[..., None] * _UP
    if surface_normal is not None:
        away[k] = np.asarray(surface_normal)
    d.hand_away = away
    return pose_from_drivers(dims, d)


def reach_envelope(dims: BodyDims, cfg: ActorConfig, hand: str = "right"
                   ) -> list[tuple[str, tuple[float, float], float]]:
    """What this actor can reach, in the terms of preparation's reach model.

    For each trunk lean of the posture grid: the shoulder heights the actor reaches standing
    (with tiptoe) and crouching, and the horizontal shoulder shift toward the goal (the smallest
    over that height range, so the box is conservative). ``circle_core.prepare.Posture`` takes
    these as (name, shoulder_height_m, forward_lean_m).

    Returns:
        list of (name, (lowest, highest) shoulder height in metres, forward shift in metres).
    """
    grid = posture_grid(dims, cfg, hand)
    out = []
    upright = grid.lateral == 0
    for lean in np.unique(grid.lean):
        for name, sel in (("standing", grid.drop == 0), ("crouching", grid.drop > 0)):
            m = upright & sel & grid.leg_ok & np.isclose(grid.lean, lean)
            if not m.any():
                continue
            h = grid.shoulder[m, 1]
            fwd = -grid.shoulder[m, 2]  # heading 0 faces -Z
            label = name if lean < np.radians(50) else "bending"
            out.append((label, (float(h.min()), float(h.max())), float(max(0.0, fwd.min()))))
    return out


def _body_sample_points(joints: np.ndarray) -> np.ndarray:
    """(N, P, 3) points along the trunk, head and legs of posed joints (N, 22, 3): joints plus
    bone midpoints, for cheap collision scoring of candidate postures."""
    bones = [(0, 3), (3, 6), (6, 9), (9, 12), (12, 15), (1, 4), (2, 5), (4, 7), (5, 8), (9, 16),
             (9, 17), (0, 1), (0, 2)]
    mids = np.stack([(joints[:, a] + joints[:, b]) / 2 for a, b in bones], axis=1)
    keep = joints[:, [0, 3, 6, 9, 12, 15, 4, 5, 16, 17]]
    up = normalize(joints[:, 15] - joints[:, 12])
    centre = joints[:, 15] + 0.07 * up
    head = [centre + 0.06 * up]
    for axis in (np.array([1.0, 0, 0]), np.array([0, 0, 1.0])):
        for sgn in (-1.0, 1.0):
            head.append(centre + sgn * 0.085 * axis)
    return np.concatenate([keep, mids, np.stack(head, axis=1)], axis=1)


def stance_candidates(goal: np.ndarray, grid, component: int | None = None,
                      max_radius_m: float = 1.1, spacing_m: float = 0.1,
                      max_count: int = 80) -> np.ndarray:
    """Stance positions near a goal: navigable cells of ``grid`` (a scenes ``OccupancyGrid``)
    within ``max_radius_m`` horizontally, in floor ``component`` (None: any), thinned to one per
    ``spacing_m`` square and at most ``max_count`` (the nearest kept).

    Returns:
        (C, 2) metres, x/z; empty when no navigable floor is near.
    """
    goal = np.asarray(goal, dtype=np.float64).reshape(3)
    cells = grid.navigable_within(goal[[0, 2]], max_radius_m)
    if len(cells) == 0:
        return np.zeros((0, 2))
    pts = grid.center_of(cells)
    if component is not None:
        pts = pts[grid.component_of(pts) == component]
    if len(pts) == 0:
        return np.zeros((0, 2))
    # thin: one point per spacing square (the first in row-major order, deterministic)
    key = np.floor(pts / spacing_m).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    pts = pts[np.sort(first)]
    dist = np.linalg.norm(pts - goal[[0, 2]], axis=1)
    return pts[np.argsort(dist, kind="stable")[:max_count]]


# ------------------------------------------------------------------------------------------------
# Clips
# ------------------------------------------------------------------------------------------------

@dataclass
class Motion:
    """One clip's motion at the mocap rate.

    Attributes:
        rate_hz: frames per second (120).
        pose: the Pose (local rotations, joints (F, 22, 3), trans).
        drivers: the drivers it came from.
        t_s: (F,) seconds from the clip's first frame.
        events: named frame indices and times (``first_step``, ``reach_start``, ``reach_done``,
            ``end``).
        reach: the final ReachPose (reaching clips) or None.
        planted: (2, F) bool, which feet were planted.
    """

    rate_hz: float
    pose: Pose
    drivers: Drivers
    t_s: np.ndarray
    events: dict = field(default_factory=dict)
    reach: ReachPose | None = None
    planted: np.ndarray | None = None
    rest: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return len(self.t_s)


def _pchip(t_keys: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Monotone cubic through keys, constant outside; handles a single key."""
    if len(t_keys) == 1:
        return np.broadcast_to(values[0], (len(t),) + values.shape[1:]).copy()
    f = PchipInterpolator(t_keys, values, axis=0, extrapolate=False)
    out = f(np.clip(t, t_keys[0], t_keys[-1]))
    return out


def synthesize_clip(dims: BodyDims, cfg: ActorConfig, rng: np.random.Generator,
                    path_xz: np.ndarray, start_yaw: float, end_yaw: float,
                    initial_reach: ReachPose | None = None, final_reach: ReachPose | None = None,
                    lead_in_s: float | None = None, tail_s: float | None = None,
                    look_points: np.ndarray | None = None) -> Motion:
    """One clip: (retract from ``initial_reach``), walk ``path_xz``, (reach ``final_reach``).

    Args:
        dims: rest skeleton; cfg: style; rng: all randomness of this clip.
        path_xz: (N, 2) metres: where the actor stands first (the previous stance for a
            transition) to where it ends (the reach stance, or the next start).
        start_yaw / end_yaw: radians; end_yaw is ignored when ``final_reach`` is given (its yaw).
        initial_reach: the posture the clip starts in (transition clips).
        final_reach: the posture it ends in (reaching clips), None to end standing.
        lead_in_s: standing time before anything moves (default: a reaction time).
        tail_s: time after the last movement (default: hold for reaches, idle otherwise).
        look_points: optional (K, 3) points of interest the head glances at while walking.
    Returns:
        Motion.
    """
    rate = cfg.mocap_rate_hz
    lead = float(rng.uniform(*cfg.reaction_s)) if lead_in_s is None else float(lead_in_s)
    retract = float(rng.uniform(*cfg.retract_s)) if initial_reach is not None else 0.0
    if final_reach is not None:
        end_yaw = final_reach.yaw
    # 1. Footsteps start after the reaction time (and most of the retraction).
    step_start = lead + 0.6 * retract
    plan = plan_footsteps(dims, cfg, path_xz, start_yaw, end_yaw, step_start, rng)
    walk_end = plan.last_land_s + cfg.double_support_s
    if final_reach is not None:
        reach_s = float(rng.uniform(*cfg.reach_s))
        reach_s *= 0.8 + 0.4 * min(1.0, (final_reach.lean + final_reach.drop * 2) / 1.2)
        reach_t0 = max(walk_end - 0.25, lead + retract) if plan.n_steps else lead + retract
        hold = float(rng.uniform(*cfg.hold_s)) if tail_s is None else float(tail_s)
        end_s = reach_t0 + reach_s + hold
    else:
        reach_s = 0.0
        reach_t0 = np.inf
        idle = float(rng.uniform(*cfg.arrive_idle_s)) if tail_s is None else float(tail_s)
        end_s = max(walk_end, lead + retract) + idle
    n = int(np.ceil(end_s * rate)) + 1
    t = np.arange(n) / rate
    # 2. Feet.
    w_reach = smoothstep5((t - reach_t0) / max(reach_s, 1e-6)) if final_reach else np.zeros(n)
    w_init = (1.0 - smoothstep5((t - lead) / max(retract, 1e-6))) if initial_reach else np.zeros(n)
    heel = np.zeros(n)
    if final_reach is not None:
        heel += w_reach * final_reach.heel
    if initial_reach is not None:
        heel += w_init * initial_reach.heel
    feet = foot_tracks(dims, cfg, plan, t, heel_raise=heel)
    # 3. Pelvis: keys at mid double support, sway toward the stance foot.
    xz = _pchip(plan.key_t, plan.key_xz, t)
    yaw = _pchip(plan.key_t, plan.key_yaw[:, None], t)[:, 0]
    sway = np.zeros(n)
    yaw_osc = np.zeros(n)
    for foot, t_off, t_on in plan.swings:
        m = (t > t_off) & (t < t_on)
        phase = np.sin(np.pi * (t[m] - t_off) / (t_on - t_off))
        stance_side = 1.0 if foot == 0 else -1.0  # left swinging -> stand on the right (+X)
        sway[m] += cfg.pelvis_sway_m * phase * stance_side
        # the swing leg's hip advances: right leg swinging turns the pelvis left (+yaw)
        yaw_osc[m] += np.radians(cfg.pelvis_yaw_swing_deg) * phase * (1.0 if foot == 1 else -1.0)
    walking = _walk_weight(plan, t)
    right = heading_right(yaw)
    fwd = heading_forward(yaw)
    pelvis = np.stack([xz[:, 0], np.full(n, dims.pelvis_height), xz[:, 1]], axis=1)
    pelvis += right * (sway * walking)[:, None]
    pelvis_yaw = yaw + yaw_osc * walking
    lean = np.radians(4.0) * walking
    drop = 0.012 * walking
    lateral = np.zeros(n)
    back = np.zeros(n)
    twist = -yaw_osc * walking  # the thorax counter-rotates
    heel_lift = _heel_lift(dims, heel)
    for pose_w, rp in ((w_reach, final_reach), (w_init, initial_reach)):
        if rp is None:
            continue
        lean = lean + pose_w * rp.lean
        drop = drop + pose_w * rp.drop
        lateral = lateral + pose_w * rp.lateral * SIDE_SIGN[rp.hand]
        back = back + pose_w * rp.back_shift
    pelvis[:, 1] += heel_lift - drop
    pelvis -= fwd * back[:, None]
    d = Drivers(
        pelvis_pos=pelvis, pelvis_yaw=pelvis_yaw, pelvis_pitch=0.5 * lean,
        pelvis_roll=np.zeros(n), spine_flex=0.5 * lean, spine_lateral=lateral, spine_twist=twist,
        head_yaw=np.zeros(n), head_pitch=np.zeros(n), collar_raise=np.zeros((2, n)),
        ankle=feet.ankle, foot_rot=feet.foot_rot, toe_rot=feet.toe_rot,
        knee_pole=_knee_pole(0.5 * (feet.yaw[0] + feet.yaw[1]), 0.25),
        hand=np.zeros((2, n, 3)), elbow_pole=np.zeros((2, n, 3)))
    # 4. Legs must reach the ground: lower the pelvis where they cannot (smoothly).
    _fit_pelvis_height(dims, cfg, d, rate)
    # 5. Arms: hanging and swinging, blending into the reach / out of the initial reach. The
    # trunk (pelvis, spine, legs) is fixed from here on: posed once for the arm and head aims.
    trunk = pose_from_drivers(dims, d, arms=False)
    _arm_targets(dims, cfg, d, feet, walking, rate, trunk)
    for pose_w, rp in ((w_reach, final_reach), (w_init, initial_reach)):
        if rp is not None:
            _blend_hand_to_goal(dims, cfg, d, rp, pose_w, trunk)
    # 6. Head: look ahead / at the goal, plus wander.
    _head_aim(dims, cfg, d, rng, rate, plan, final_reach, w_reach, initial_reach, w_init,
              look_points, trunk)
    pose = pose_from_drivers(dims, d)
    events = {"first_step_s": float(plan.first_lift_s) if plan.n_steps else None,
              "last_step_s": float(plan.last_land_s) if plan.n_steps else None,
              "n_steps": plan.n_steps, "end_s": float(t[-1])}
    if final_reach is not None:
        events["reach_start_s"] = float(reach_t0)
        events["reach_done_s"] = float(reach_t0 + reach_s)
    motion = Motion(rate_hz=rate, pose=pose, drivers=d, t_s=t, events=events, reach=final_reach,
                    planted=feet.planted, rest=dims.rest)
    motion.events["w_reach"] = w_reach
    return motion


def _walk_weight(plan: FootPlan, t: np.ndarray, ramp_s: float = 0.35) -> np.ndarray:
    """(F,) 1 while stepping, easing in before the first lift-off and out after the last landing."""
    if not plan.n_steps:
        return np.zeros(len(t))
    up = smoothstep5((t - (plan.first_lift_s - ramp_s * 0.5)) / ramp_s)
    down = 1.0 - smoothstep5((t - plan.last_land_s) / ramp_s)
    return up * down


def _fit_pelvis_height(dims: BodyDims, cfg: ActorConfig, d: Drivers, rate: float) -> None:
    """Lower ``d.pelvis_pos[:, 1]`` where a leg cannot reach its ankle target, smoothly."""
    glob0 = rot_y(d.pelvis_yaw) @ rot_x(-d.pelvis_pitch) @ rot_z(-d.pelvis_roll)
    need = np.zeros(d.n_frames)
    for k, hip in enumerate((1, 2)):
        l1 = dims.bone(SMPLX_JOINT_NAMES[hip], SMPLX_JOINT_NAMES[hip + 3])
        l2 = dims.bone(SMPLX_JOINT_NAMES[hip + 3], SMPLX_JOINT_NAMES[hip + 6])
        reach = (l1 + l2) * cfg.max_leg_extension
        hip_pos = d.pelvis_pos + glob0 @ (dims.rest[hip] - dims.rest[0])
        delta = hip_pos - d.ankle[k]
        dh2 = delta[:, 0] ** 2 + delta[:, 2] ** 2
        max_dy = np.sqrt(np.maximum(reach * reach - dh2, 1e-6))
        need = np.maximum(need, delta[:, 1] - max_dy)
    need = np.maximum(need, 0.0)
    if need.max() <= 0:
        return
    width = max(1, int(0.18 * rate))
    smooth = gaussian_filter1d(maximum_filter1d(need, size=width), 0.05 * rate)
    d.pelvis_pos[:, 1] -= np.maximum(smooth, need)


def _arm_targets(dims: BodyDims, cfg: ActorConfig, d: Drivers, feet: FootTrack,
                 walking: np.ndarray, rate: float, trunk: Pose | None = None) -> None:
    """Hanging, gently swinging arms (each opposite to its leg)."""
    n = d.n_frames
    pose = trunk if trunk is not None else pose_from_drivers(dims, d, arms=False)
    fwd = heading_forward(d.pelvis_yaw)
    right = heading_right(d.pelvis_yaw)
    for k, (sho, ankle_other) in enumerate(((16, 1), (17, 0))):
        side = -1.0 if k == 0 else 1.0
        shoulder = pose.joints[:, sho]
        # fore-aft offset of the opposite foot relative to the pelvis
        rel = np.sum((feet.ankle[ankle_other] - d.pelvis_pos) * fwd, axis=1)
        swing = np.clip(cfg.arm_swing_gain * rel / dims.leg_length, -0.6, 0.6) * walking
        swing = gaussian_filter1d(swing, 0.04 * rate) + np.radians(6.0)
        length = 0.94 * dims.arm_length
        abd = np.radians(5.0)
        v = (side * np.sin(abd) * right
             - (np.cos(abd) * np.cos(swing))[:, None] * _UP
             + (np.cos(abd) * np.sin(swing))[:, None] * fwd)
        target = _free_hand(pose.joints, k, d.pelvis_yaw, d.pelvis_pitch + d.spine_flex,
                            shoulder + length * v)
        d.hand[k] = target
        d.elbow_pole[k] = normalize(-fwd + side * 0.5 * right - 0.2 * _UP)
    low = np.clip((_HAND_FLAT_Y - d.hand[:, :, 1]) / 0.2, 0.0, 1.0)           # (2, F)
    d.hand_away = low[..., None] * _UP[None, None]
    del n


def _free_hand(joints: np.ndarray, k: int, yaw: np.ndarray, lean: np.ndarray,
               hanging: np.ndarray) -> np.ndarray:
    """(F, 3) target of a hand not reaching: hanging, moving onto its knee as the trunk leans
    forward (people prop a bent-over trunk on a knee), and never below ``_HAND_MIN_Y``."""
    knee = joints[:, 4 if k == 0 else 5]
    side = -1.0 if k == 0 else 1.0
    on_knee = knee + 0.07 * _UP + 0.03 * heading_forward(yaw) + side * 0.03 * heading_right(yaw)
    lo, hi = _LEAN_HAND_ON_KNEE
    b = smoothstep5((np.asarray(lean) - lo) / (hi - lo))[:, None]
    target = (1 - b) * hanging + b * on_knee
    target[:, 1] = np.maximum(target[:, 1], _HAND_MIN_Y)
    return target


def _blend_hand_to_goal(dims: BodyDims, cfg: ActorConfig, d: Drivers, rp: ReachPose,
                        w: np.ndarray, trunk: Pose | None = None) -> None:
    """Move the reaching hand from its hanging target to the goal as ``w`` goes 0 -> 1.

    The path is a cubic Bezier relative to the moving shoulder: it leaves the hanging hand
    upward (to above the goal's height when the goal is higher) and arrives along the final
    forearm, the line the final arm occupies, which the reach plan checked against the scene,
    so the hand does not sweep through a counter or a cabinet front. It ends exactly on the
    goal."""
    k = rp.side
    if not np.any(w > 0):
        return
    pose = trunk if trunk is not None else pose_from_drivers(dims, d, arms=False)
    sho = 16 if k == 0 else 17
    shoulder = pose.joints[:, sho]
    goal = np.asarray(rp.goal)
    end = final_pose(dims, cfg, np.array([rp.stance_xz]), np.array([rp.yaw]),
                     np.array([rp.drop]), np.array([rp.lean]), np.array([rp.lateral]),
                     np.array([rp.heel]), np.array([rp.back_shift]), goal, rp.hand,
                     rp.surface_normal, elbow=np.array([rp.elbow]))
    wri, elb = (20, 18) if k == 0 else (21, 19)
    forearm = normalize(end.joints[0, wri] - end.joints[0, elb])
    v0 = d.hand[k] - shoulder
    v1 = goal[None] - shoulder
    # first control point: up (and a little forward) from the hanging hand, to above the goal's
    # height when it is higher, so the hand rises before it extends over a counter or a shelf
    lift = np.clip(goal[1] + 0.12 - d.hand[k][:, 1], 0.05, 0.6)[:, None]
    c1 = v0 + lift * _UP + 0.12 * heading_forward(d.pelvis_yaw)
    c2 = v1 - _APPROACH_ARM * dims.arm_length * forearm[None]
    ww = w[:, None]
    target = shoulder + ((1 - ww) ** 3 * v0 + 3 * (1 - ww) ** 2 * ww * c1
                         + 3 * (1 - ww) * ww ** 2 * c2 + ww ** 3 * v1)
    d.hand[k] = np.where(ww >= 1.0, goal[None], target)
    # elbow: as planned (down and out by default)
    reach_pole = _reach_elbow_pole(np.full(d.n_frames, rp.elbow), SIDE_SIGN[rp.hand],
                                   d.pelvis_yaw, normalize(v1))
    d.elbow_pole[k] = normalize((1 - ww) * d.elbow_pole[k] + ww * reach_pole)
    raise_amt = np.radians(12.0) * np.clip((goal[1] - dims.shoulder_height) / 0.4, 0.0, 1.0)
    d.collar_raise[k] = d.collar_raise[k] + w * raise_amt
    if rp.surface_normal is not None:
        if d.hand_away is None:
            d.hand_away = np.zeros((2, d.n_frames, 3))
        d.hand_away[k] = (1 - ww) * d.hand_away[k] + ww * np.asarray(rp.surface_normal)[None]


def _head_aim(dims: BodyDims, cfg: ActorConfig, d: Drivers, rng: np.random.Generator,
              rate: float, plan: FootPlan, final_reach: ReachPose | None, w_reach: np.ndarray,
              initial_reach: ReachPose | None, w_init: np.ndarray,
              look_points: np.ndarray | None, trunk: Pose | None = None) -> None:
    """Head yaw/pitch relative to the thorax: look along the way, then at the goal, plus wander."""
    n = d.n_frames
    pose = trunk if trunk is not None else pose_from_drivers(dims, d, arms=False)
    head = pose.joints[:, 15]
    thorax_rot = pose.global_rotmats[:, 9]
    # where to look: 1.5 m ahead along the walking direction, on the floor
    ahead_xz = _pchip(plan.key_t, plan.key_xz, np.arange(n) / rate + 1.0)
    look = np.stack([ahead_xz[:, 0], np.zeros(n), ahead_xz[:, 1]], axis=1)
    fwd = heading_forward(d.pelvis_yaw)
    look = np.where((np.linalg.norm(look - d.pelvis_pos * [1, 0, 1], axis=1) < 0.5)[:, None],
                    head + 1.5 * fwd - [0, 1.0, 0], look)
    if look_points is not None and len(look_points):
        pick = np.asarray(look_points)[rng.integers(len(look_points))]
        glance = np.exp(-0.5 * ((np.arange(n) / rate - rng.uniform(0, n / rate)) / 0.6) ** 2)
        look = look + glance[:, None] * (pick[None] - look)
    for rp, w in ((final_reach, w_reach), (initial_reach, w_init)):
        if rp is not None:
            # gaze leads the hand: look at the goal a bit before the reach
            wl = np.clip(w * 1.6, 0, 1)
            look = look + wl[:, None] * (np.asarray(rp.goal)[None] - look)
    yaw, pitch = _head_angles(head, thorax_rot, look)
    sigma = 0.12 * rate
    yaw = gaussian_filter1d(yaw, sigma, mode="nearest")
    pitch = gaussian_filter1d(pitch, sigma, mode="nearest")
    amp = np.radians(cfg.head_noise_deg)
    d.head_yaw = yaw + amp * band_noise(rng, n, rate, cfg.head_noise_hz)
    d.head_pitch = pitch + 0.6 * amp * band_noise(rng, n, rate, cfg.head_noise_hz)


def _head_angles(head: np.ndarray, thorax_rot: np.ndarray, look: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Head yaw / pitch (radians, relative to the upper spine, within neck limits) that point
    the head from ``head`` (N, 3) at ``look`` (N, 3)."""
    local = np.einsum("nji,nj->ni", thorax_rot, look - head)  # in the thorax frame
    yaw = np.clip(heading_of(local), -np.radians(70), np.radians(70))
    pitch = np.arctan2(-local[:, 1], np.hypot(local[:, 0], local[:, 2]))
    return yaw, np.clip(pitch, -np.radians(35), np.radians(60))


def synthesize_static(dims: BodyDims, cfg: ActorConfig, rng: np.random.Generator,
                      xz: np.ndarray, yaw: float, duration_s: float) -> Motion:
    """The "static" fault: the actor stands at ``xz`` for ``duration_s`` and barely moves
    (millimetre sway, a degree of head motion): no velocity structure for sync to lock on."""
    path = np.asarray(xz, dtype=np.float64).reshape(1, 2)
    m = synthesize_clip(dims, replace(cfg, head_noise_deg=0.4), rng, path, yaw, yaw,
                        lead_in_s=duration_s, tail_s=0.0)
    n = m.n_frames
    d = m.drivers
    sway = cfg.static_sway_m
    d.pelvis_pos[:, 0] += sway * band_noise(rng, n, cfg.mocap_rate_hz, 0.3)
    d.pelvis_pos[:, 2] += sway * band_noise(rng, n, cfg.mocap_rate_hz, 0.3)
    _arm_targets(dims, cfg, d, foot_tracks(dims, cfg, plan_footsteps(
        dims, cfg, path, yaw, yaw, 0.0, rng), m.t_s), np.zeros(n), cfg.mocap_rate_hz)
    m.pose = pose_from_drivers(dims, d)
    return m


# ------------------------------------------------------------------------------------------------
# Final refinement on the real body model
# ------------------------------------------------------------------------------------------------

@dataclass
class RefineResult:
    """What :func:`refine_reach` did.

    Attributes:
        error_before_m / error_after_m: wrist-goal distance on the body model's FK at the hold.
        steps: Adam steps taken (0 when FK already agreed).
    """

    error_before_m: float
    error_after_m: float
    steps: int


def refine_reach(body, shape, motion: Motion, cfg: ActorConfig) -> RefineResult:
    """Close the last millimetres of the reach on the real body model (torch FK).

    The analytic IK runs on the same rest joints, so usually the body model already agrees to
    float precision; when it does not (another backend, float32 round-off in long chains), a few
    Adam steps on the spine and the reaching arm's local rotations at the final frame fix it, and
    the correction is blended in with the reach weight, so the motion stays smooth.

    Args:
        body: a ``circle_core.body.BodyModel``.
        shape: (1, S) the subject's shape.
        motion: a reaching Motion (modified in place: its pose's local rotations and joints).
        cfg: ``refine_steps`` and ``refine_tol_m``.
    Returns:
        RefineResult.
    """
    import torch

    rp = motion.reach
    if rp is None:
        return RefineResult(0.0, 0.0, 0)
    wrist = J["left_wrist"] if rp.hand == "left" else J["right_wrist"]
    goal = torch.tensor(rp.goal, dtype=body.dtype)
    aa = torch.as_tensor(Rotation.from_matrix(motion.pose.local_rotmats[-1]).as_rotvec(),
                         dtype=body.dtype)                                     # (22, 3)
    trans = torch.as_tensor(motion.pose.trans[-1:], dtype=body.dtype)

    def wrist_of(a: torch.Tensor) -> torch.Tensor:
        out = body(shape, a[None, 0], a[None, 1:].reshape(1, 63), trans, return_vertices=False)
        return out.joints[0, wrist]

    with torch.no_grad():
        before = float(torch.linalg.norm(wrist_of(aa) - goal))
    if before <= cfg.refine_tol_m:
        return RefineResult(before, before, 0)
    chain = [3, 6, 9] + ([13, 16, 18] if rp.hand == "left" else [14, 17, 19])
    delta = torch.zeros(len(chain), 3, dtype=body.dtype, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=0.01)
    idx = torch.tensor(chain)
    steps = 0
    for steps in range(1, cfg.refine_steps + 1):
        opt.zero_grad()
        a = aa.index_add(0, idx, delta)
        err = wrist_of(a) - goal
        loss = (err * err).sum() + 1e-4 * (delta * delta).sum()
        loss.backward()
        opt.step()
        if float(torch.linalg.norm(err)) < 0.1 * cfg.refine_tol_m:
            break
    with torch.no_grad():
        a = aa.index_add(0, idx, delta)
        after = float(torch.linalg.norm(wrist_of(a) - goal))
    if after < before:
        w = motion.events["w_reach"]
        dl = delta.detach().cpu().numpy().astype(np.float64)
        local = motion.pose.local_rotmats
        for c, j in enumerate(chain):
            base = Rotation.from_matrix(local[:, j]).as_rotvec()
            local[:, j] = Rotation.from_rotvec(base + w[:, None] * dl[c][None]).as_matrix()
        fk = forward_kinematics_np(local, offsets_from_rest_joints(motion.rest),
                                   motion.pose.trans)
        motion.pose.joints = fk.positions
        motion.pose.global_rotmats = fk.global_rotmats
    return RefineResult(before, min(before, after), steps)


__all__ = [
    "BodyDims", "Drivers", "Pose", "pose_from_drivers", "FootPlan", "plan_footsteps",
    "smooth_path", "FootTrack", "foot_tracks", "band_noise", "ReachPose", "plan_reach",
    "stance_candidates", "PostureGrid", "posture_grid", "reach_envelope", "final_pose", "Motion", "synthesize_clip", "synthesize_static", "RefineResult",
    "refine_reach", "wrap_angle",
]
