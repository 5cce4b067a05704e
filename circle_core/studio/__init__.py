"""The synthetic capture studio: a kinematic actor performs a plan, simulated sensors record it.

It stands in for the paper's VR headset + Vicon rig (sections 3.1-3.3) and writes raw sessions in
exactly the formats a real capture produces (DESIGN.md "Raw session"), plus the ground truth every
later stage is tested against (``truth/``, DESIGN.md "Contracts").

    from circle_core.studio import StudioConfig, run_studio
    sessions = run_studio("raw", "scenes", StudioConfig(sessions=2, sequences=6, seed=1))

Modules: ``config`` (knobs), ``actor`` (walking / reaching motion), ``ik`` (analytic two-bone IK),
``markers`` (the Vicon marker set on the skin), ``sensors`` (headset clock, marker noise, gaps,
faults), ``session`` (one session's files and truth).
"""

from circle_core.studio.config import ActorConfig, StudioConfig
from circle_core.studio.session import (
    SHOGUN_NAMES,
    Subject,
    build_rig,
    capture_session,
    make_subjects,
    reach_model_for,
    run_studio,
    session_plan,
)

__all__ = ["ActorConfig", "StudioConfig", "Subject", "SHOGUN_NAMES", "make_subjects", "build_rig",
           "capture_session", "session_plan", "reach_model_for", "run_studio"]
