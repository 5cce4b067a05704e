"""Configuration of the synthetic capture studio: the actor, the sensors and the session set.

Every knob of ``circle studio`` lives in :class:`StudioConfig`; the actor's motion style in
:class:`ActorConfig`. Defaults follow the paper where it gives a number (120 FPS mocap, 1 cm task
completion, 9.5 mm marker-to-skin distance) and a Quest-2-like headset otherwise. The whole config
is written into every session's ``truth/clips.json`` so a dataset says how it was made.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from circle_core.errors import ConfigError


@dataclass(frozen=True)
class ActorConfig:
    """How the synthetic actor moves (seconds, metres, degrees)."""

    mocap_rate_hz: float = 120.0        # paper 3.1: Vicon at 120 FPS; the actor is sampled on it
    step_length_per_height: float = 0.32  # nominal step (one foot to the other) / body height
    swing_s: float = 0.40               # one foot's swing time at a full step
    double_support_s: float = 0.12      # both feet down between steps
    turn_step_deg: float = 40.0         # at most this much turning per step
    turn_in_place_deg: float = 25.0     # larger heading changes at rest are stepped in place
    foot_clearance_m: float = 0.07      # swing foot apex above its plant
    stance_width_per_hip: float = 0.95  # foot's lateral offset from the pelvis / rest hip offset
    pelvis_sway_m: float = 0.02         # lateral pelvis shift toward the stance foot
    pelvis_yaw_swing_deg: float = 4.0   # pelvis rotates with the swing leg
    arm_swing_gain: float = 0.35        # hand fore-aft offset / opposite foot's fore-aft offset
    max_leg_extension: float = 0.985    # legs never lock straighter than this (of hip-ankle length)
    reaction_s: tuple[float, float] = (0.4, 0.9)   # standing still before the first step
    reach_s: tuple[float, float] = (0.9, 1.6)      # posture change into the reach
    hold_s: tuple[float, float] = (0.4, 0.8)       # holding the goal before the app ends the clip
    retract_s: tuple[float, float] = (0.8, 1.2)    # transition: back to standing
    arrive_idle_s: tuple[float, float] = (0.3, 0.6)  # transition: standing at the next start
    comfortable_reach: float = 0.86     # shoulder-wrist distance at the goal / arm length
    max_reach: float = 0.985            # never straighter than this (IK clamp)
    max_pelvis_drop_per_leg: float = 0.6   # deepest crouch, fraction of leg length
    max_spine_flex_deg: float = 82.5    # deepest forward bend: trunk lean, half hip, half spine
    max_heel_raise_deg: float = 28.0    # tiptoe for high shelves
    head_noise_deg: float = 5.0         # band-limited head wander (sync needs velocity structure)
    head_noise_hz: float = 0.6          # its bandwidth
    static_sway_m: float = 0.003        # the "static" fault: how little the actor moves
    completion_m: float = 0.01          # paper 3.4: wrist within 1 cm of the goal
    max_penetration_m: float = 0.05     # a goal only reachable deeper inside furniture is skipped
    refine_steps: int = 60              # Adam steps of the final reach refinement on the body model
    refine_tol_m: float = 0.0005        # skip the refinement when FK already agrees this well


@dataclass(frozen=True)
class StudioConfig:
    """Everything ``circle studio`` varies. Times in ms unless named otherwise.

    Rates (``*_rate``) of faults are probabilities per clip; ``gap_rate`` is the expected fraction
    of marker samples lost to occlusion spans.
    """

    sessions: int = 1                   # raw sessions to capture
    sequences: int = 4                  # reaching sequences per session (from its plan)
    subjects: int = 1                   # distinct bodies; session i is captured by subject i % K
    seed: int = 0                       # everything derives from it: same seed, same bytes
    body_model: str = "anny"            # DESIGN.md default body model
    latency_ms: tuple[float, float] = (30.0, 500.0)  # headset->mocap start latency, uniform
    stop_latency_ms: tuple[float, float] = (20.0, 150.0)  # mocap keeps recording after the app stops
    headset_hz: float = 72.0            # Quest 2 display rate; samples are irregular around it
    headset_jitter_ms: float = 1.5      # std of the sample interval jitter
    headset_drop_rate: float = 0.01     # probability that a sample is dropped
    headset_epoch_ms: tuple[float, float] = (1.0e5, 1.0e7)  # headset clock at session start
    headset_offset_m: float = 0.5       # A.1 planar offset o: |o| drawn up to this (per session)
    calibration_poses: int = 24         # head poses recorded for the A.1 alignment
    marker_noise_mm: float = 0.7        # Vicon reconstruction noise, std per coordinate
    marker_offset_mm: float = 9.5       # paper / MoSh++: marker centre above the skin
    gap_rate: float = 0.003             # fraction of marker samples occluded (NaN, residual -1)
    gap_frames: tuple[int, int] = (4, 60)  # occlusion span length range, frames
    swap_rate: float = 0.0              # P(clip has a marker label swap over a span)
    jump_rate: float = 0.0              # P(clip has a joint-value jump in the skeleton)
    static_rate: float = 0.0            # P(reaching clip where the actor barely moves)
    transitions: bool = True            # record transition clips between sequences
    bvh_units: str = "mm"               # Shogun-style export units of the skeleton BVH
    bvh_up_axis: str = "z"              # and its up axis (session.json mocap block says which)
    actor: ActorConfig = field(default_factory=ActorConfig)

    def __post_init__(self) -> None:
        problems = []
        if self.sessions < 1 or self.sequences < 1 or self.subjects < 1:
            problems.append(f"sessions, sequences and subjects must be >= 1, got "
                            f"{self.sessions}, {self.sequences}, {self.subjects}")
        lo, hi = self.latency_ms
        if not 0.0 <= lo <= hi:
            problems.append(f"latency_ms must be 0 <= LO <= HI, got {self.latency_ms}")
        if not 10.0 <= self.headset_hz <= 1000.0:
            problems.append(f"headset_hz must be in [10, 1000], got {self.headset_hz}")
        if self.headset_jitter_ms < 0 or self.headset_jitter_ms > 0.3 * 1000.0 / self.headset_hz:
            problems.append(f"headset_jitter_ms must be in [0, 30% of the sample interval], got "
                            f"{self.headset_jitter_ms}")
        if self.marker_noise_mm < 0:
            problems.append(f"marker_noise_mm must be >= 0, got {self.marker_noise_mm}")
        for name in ("gap_rate", "swap_rate", "jump_rate", "static_rate", "headset_drop_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                problems.append(f"{name} must be in [0, 1], got {v}")
        if self.gap_rate > 0.5:
            problems.append(f"gap_rate must be <= 0.5 (fraction of samples), got {self.gap_rate}")
        if self.bvh_units not in ("mm", "cm", "m") or self.bvh_up_axis not in ("y", "z"):
            problems.append(f"bvh_units / bvh_up_axis must be mm|cm|m / y|z, got "
                            f"{self.bvh_units!r} / {self.bvh_up_axis!r}")
        if problems:
            raise ConfigError(None, "; ".join(problems), where="StudioConfig")

    def to_dict(self) -> dict:
        """JSON-able copy (tuples as lists), for truth/clips.json and logging."""
        return dataclasses.asdict(self)

    def replace(self, **changes) -> "StudioConfig":
        return dataclasses.replace(self, **changes)


__all__ = ["ActorConfig", "StudioConfig"]
