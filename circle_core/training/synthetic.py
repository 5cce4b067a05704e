"""A small synthetic reaching set in the studio's truth layout, for tests and benchmarks.

Not the studio (``circle_core.studio`` makes the real synthetic captures): this writes, in seconds,
sessions holding only what ``training.dataset.read_studio_source`` reads, with simple but valid
motion: the body turns and glides from a start region of a built-in scene towards a stand point
while the reaching arm lifts forward and the spine bends; the goal is where the wrist ends (so the
ground truth reaches it exactly). Layout::

    <workspace>/scenes/<scene_id>/{scene.glb, regions.json}
    <workspace>/raw/<session>/session.json
    <workspace>/raw/<session>/truth/clips.json       {clip: {offset_ms, faults, kind, goal}}
    <workspace>/raw/<session>/truth/<clip>.npz       joints (F, 22, 3), shape, root_orient, pose_body, trans
    <workspace>/raw/<session>/vr/<clip>.json         {kind, scene, task, hand, goal}
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from circle_core.atomic import write_json, write_npz

RIGHT_SHOULDER, LEFT_SHOULDER, SPINE1, RIGHT_ELBOW, LEFT_ELBOW = 17, 16, 3, 19, 18


def _smoothstep(x: np.ndarray) -> np.ndarray:
    return x * x * (3.0 - 2.0 * x)


def synthetic_clip(body, start_xz: np.ndarray, heading0: float, rng: np.random.Generator,
                   rate_hz: float = 120.0, hand: str = "right") -> dict[str, np.ndarray]:
    """One reach: arrays root_orient (F, 3), pose_body (F, 63), trans (F, 3), joints (F, 22, 3),
    shape (S,), goal (3,), all metres / radians, Y-up world."""
    n = int(round(rng.uniform(1.2, 2.6) * rate_hz))
    s = _smoothstep(np.linspace(0.0, 1.0, n))[:, None]
    turn = rng.uniform(-1.2, 1.2)
    heading1 = heading0 + turn
    walk = rng.uniform(0.2, 0.9)
    direction = np.array([-np.sin(heading1), -np.cos(heading1)])             # facing (x, z)
    end_xz = start_xz + walk * direction
    heading = heading0 + turn * s[:, 0]
    root_orient = np.zeros((n, 3))
    root_orient[:, 1] = heading                                                # about +Y
    trans = np.zeros((n, 3))
    trans[:, [0, 2]] = start_xz + s * (end_xz - start_xz)
    pose = np.zeros((n, 21, 3))
    shoulder, elbow = (RIGHT_SHOULDER, RIGHT_ELBOW) if hand == "right" else (LEFT_SHOULDER, LEFT_ELBOW)
    pose[:, shoulder - 1, 0] = rng.uniform(0.5, 1.5) * s[:, 0]                 # lift forward (+X)
    pose[:, elbow - 1, 1] = rng.uniform(-0.3, 0.3) * s[:, 0]
    pose[:, SPINE1 - 1, 0] = -rng.uniform(0.0, 0.5) * s[:, 0]                  # bend forward
    shape = body.default_shape()[0].numpy().astype(np.float64)
    if "height" in body.shape_labels:  # anny: subjects of 1.6-1.8 m
        shape[body.shape_labels.index("height")] = rng.uniform(0.3, 0.45)
    with torch.no_grad():
        out = body(torch.as_tensor(shape[None], dtype=torch.float32),
                   torch.as_tensor(root_orient, dtype=torch.float32),
                   torch.as_tensor(pose.reshape(n, 63), dtype=torch.float32),
                   torch.as_tensor(trans, dtype=torch.float32), return_vertices=False)
    joints = out.joints.numpy().astype(np.float64)
    wrist = 21 if hand == "right" else 20
    return {"root_orient": root_orient, "pose_body": pose.reshape(n, 63), "trans": trans,
            "joints": joints, "shape": shape, "goal": joints[-1, wrist].copy()}


def write_synthetic_studio(workspace: str | Path, scene_ids: tuple[str, ...] = ("kitchen", "bedroom"),
                           clips_per_scene: int = 6, sessions: int = 1, seed: int = 0, body=None,
                           rate_hz: float = 120.0, left_hand_every: int = 4) -> Path:
    """Write scenes and studio-style truth sessions under ``workspace``; returns ``<workspace>/raw``.

    Every ``left_hand_every``-th clip reaches with the left hand; each session also gets one
    transition clip (which training must leave out).
    """
    from circle_core.scenes import build_scene, save_scene

    if body is None:
        from circle_core.body import load_body_model

        body = load_body_model("anny")
    ws = Path(workspace)
    rng = np.random.default_rng(seed)
    scenes = {}
    for sid in scene_ids:
        scene = build_scene(sid, seed)
        save_scene(scene, ws / "scenes" / sid)
        scenes[sid] = scene
    k = 0
    for s in range(sessions):
        session = f"synth{s:02d}"
        sdir = ws / "raw" / session
        clips = {}
        for sid in scene_ids:
            regions = scenes[sid].regions.start_regions
            for c in range(clips_per_scene):
                region = regions[int(rng.integers(len(regions)))]
                start = region.lo[[0, 2]] + rng.random(2) * (region.hi[[0, 2]] - region.lo[[0, 2]])
                heading = np.deg2rad(rng.uniform(*region.heading_deg))
                hand = "left" if left_hand_every and (k % left_hand_every == left_hand_every - 1) else "right"
                clip = synthetic_clip(body, start, heading, rng, rate_hz, hand)
                clip_id = f"{sid}_{c:03d}"
                task = f"{sid}.{region.id}.{c % 3}"
                write_npz(sdir / "truth" / f"{clip_id}.npz",
                          **{key: clip[key].astype(np.float32) for key in
                             ("joints", "shape", "root_orient", "pose_body", "trans")},
                          body_model=np.array(body.name))
                write_json(sdir / "vr" / f"{clip_id}.json",
                           {"format": "circle.vr-log/1", "clip_id": clip_id, "kind": "reaching",
                            "scene": sid, "task": task, "hand": hand, "goal": clip["goal"].tolist(),
                            "samples": []})
                clips[clip_id] = {"offset_ms": 0.0, "faults": [], "kind": "reaching",
                                  "goal": clip["goal"].tolist()}
                k += 1
        # one transition clip: not a reach, must not enter the training set
        tr = synthetic_clip(body, np.zeros(2), 0.0, rng, rate_hz)
        write_npz(sdir / "truth" / "transition_000.npz",
                  **{key: tr[key].astype(np.float32) for key in
                     ("joints", "shape", "root_orient", "pose_body", "trans")})
        clips["transition_000"] = {"offset_ms": 0.0, "faults": [], "kind": "transition", "goal": None}
        write_json(sdir / "truth" / "clips.json", clips)
        write_json(sdir / "session.json", {"format": "circle.session/1", "session_id": session,
                                           "mocap": {"rate_hz": rate_hz, "units": "m", "up_axis": "y"},
                                           "clips": sorted(clips)})
    return ws / "raw"


__all__ = ["synthetic_clip", "write_synthetic_studio"]
