"""The per-session processing stages (paper 3.3–3.4) as plain functions over paths.

``process_session`` (flows/) calls these in order; every per-clip function is one Dask task::

    calibrate_session ─ sync_clip × N ─ fit_subject_stage ─ fit_clip × N ─ render_clip × N ─ qa_session

Layout of ``<workspace>/processed/<session_id>/``::

    calibration.json          A.1 planar offset o, λ, residual
    subject.json              stage I body fit (shape + latent markers)
    qa_report.html            the session's QA report
    <clip_id>/meta.json       clip facts for the dataset (scene, task, kind, frames, outputs, hashes)
    <clip_id>/vr_data.json    synchronized headset track (release format + sync block)
    <clip_id>/<clip_id>.bvh   trimmed, synchronized skeleton, scene frame
    <clip_id>/markers.npz     trimmed labelled markers, metres, scene frame (labels, markers, rate_hz)
    <clip_id>/skeleton.npz    trimmed skeleton joints (F, J, 3) + local rotations (F, J, 3, 3)
    <clip_id>/body.npz        body fit (DESIGN.md keys)
    <clip_id>/qa.json         verdict
    <clip_id>/quarantine.json why the clip could not be processed (stage, file, place, message)
    <clip_id>/stages.json     {stage: key}: a stage whose key (input hashes + config) is unchanged is skipped

Frames: the raw BVH and C3D are in the mocap frame; the headset, the goals and the scenes are in
the VR scene frame. Calibration (supplement A.1) gives their planar offset o, and the mocap data
is moved into the scene frame (p + o), so the dataset's body, headset, goal and scene all agree.
Every write is atomic; a stage writes ``stages.json`` last, so a killed run redoes only the
unfinished stage of each clip.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from circle_core.atomic import load_json, load_npz, sha256_file, sha256_json, write_json, write_npz
from circle_core.errors import InputError

HEAD_BONES = ("Head", "head", "HEAD", "Head_JNT")
TARGET_BONES = {"right": "RightHand", "left": "LeftHand"}
CODE_VERSION = "process/1"  # bump when a stage's output for the same inputs changes


@dataclass
class ProcessConfig:
    """Knobs of the processing stages; logged whole into every clip's meta.json."""
    head_bone: str | None = None         # None: the first of HEAD_BONES in the BVH
    layout: str = "auto"                 # marker layout: shipped name, JSON path, or auto-detect
    fit: bool = True
    render: bool = False                 # egocentric RGB-D + previews (slow; off for fast runs)
    render_width: int = 640
    render_height: int = 480
    render_frame_step: int = 4           # release: every 4th 120 FPS frame -> 30 FPS
    preview: bool = True                 # third-person preview PNG per clip (when fitting)
    scenes_dir: str | None = None        # where the scenes live (default: raw/../scenes)
    device: str = "cpu"

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class ClipStatus:
    clip_id: str
    stage: str
    status: str                          # "done" | "skipped" | "quarantined" | "blocked"
    seconds: float = 0.0
    detail: dict = field(default_factory=dict)


# --- small helpers ---------------------------------------------------------------------------------

def _stages(clip_dir: Path) -> dict:
    p = clip_dir / "stages.json"
    if not p.exists():
        return {}
    try:
        return json.loads(p.read_text())
    except ValueError:
        return {}


def _mark(clip_dir: Path, stage: str, key: str) -> None:
    st = _stages(clip_dir)
    st[stage] = key
    write_json(clip_dir / "stages.json", st)


def _unmark(clip_dir: Path, *stages: str) -> None:
    st = _stages(clip_dir)
    if any(s in st for s in stages):
        for s in stages:
            st.pop(s, None)
        write_json(clip_dir / "stages.json", st)


def _done(clip_dir: Path, stage: str, key: str, outputs: tuple[str, ...]) -> bool:
    return _stages(clip_dir).get(stage) == key and all((clip_dir / o).exists() for o in outputs)


def quarantine(clip_dir: Path, stage: str, err: InputError) -> ClipStatus:
    """Record why a clip cannot go on; later stages skip it and QA discards it."""
    clip_dir.mkdir(parents=True, exist_ok=True)
    write_json(clip_dir / "quarantine.json", {"stage": stage, **err.reason()})
    _unmark(clip_dir, stage, *STAGES[STAGES.index(stage):])
    return ClipStatus(clip_dir.name, stage, "quarantined", detail=err.reason())


def quarantined(clip_dir: Path) -> dict | None:
    p = clip_dir / "quarantine.json"
    return load_json(p) if p.exists() else None


STAGES = ("sync", "fit", "render", "qa")


def raw_paths(raw_dir: Path, clip_id: str) -> dict[str, Path]:
    return {"bvh": raw_dir / "mocap" / f"{clip_id}.bvh", "c3d": raw_dir / "mocap" / f"{clip_id}.c3d",
            "vr": raw_dir / "vr" / f"{clip_id}.json"}


def session_out_dir(workspace: Path, session_id: str) -> Path:
    return Path(workspace) / "processed" / session_id


# --- calibration -----------------------------------------------------------------------------------

def calibrate_session(raw_dir: Path, out_dir: Path) -> dict:
    """Solve the A.1 offset from session.json's calibration samples; writes calibration.json."""
    from circle_core.calibration import solve_calibration
    from circle_core.io.session import read_session

    session_path = Path(raw_dir) / "session.json"
    session = read_session(session_path)
    key = sha256_json({"session": sha256_file(session_path), "v": CODE_VERSION})
    out = Path(out_dir) / "calibration.json"
    if out.exists():
        old = load_json(out)
        if old.get("key") == key:
            return old
    if session.calibration is None or len(session.calibration) == 0:
        result = {"offset_m": [0.0, 0.0, 0.0], "lam": None, "residual_m": None, "n": 0,
                  "warning": "session.json has no calibration samples: offset assumed 0"}
    else:
        c = solve_calibration(session.calibration, path=session_path)
        result = {"offset_m": np.asarray(c.offset_m).tolist(), "lam": c.lam, "residual_m": c.residual_m,
                  "max_residual_m": c.max_residual_m, "n": c.n}
    result["key"] = key
    write_json(out, result)
    return result


# --- sync ------------------------------------------------------------------------------------------

def _local_rotmats(motion) -> np.ndarray:
    """(F, J, 3, 3) local joint rotations of a BVH motion, each joint in its own Euler order."""
    from circle_core.rotations import np_euler_to_matrix

    eul = np.deg2rad(motion.rotations_deg)
    orders = motion.rotation_orders()
    out = np.broadcast_to(np.eye(3), (motion.n_frames, motion.n_joints, 3, 3)).copy()
    for order in sorted(set(orders)):
        if not order:
            continue
        js = [j for j, o in enumerate(orders) if o == order]
        out[:, js] = np_euler_to_matrix(eul[:, js, :len(order)], order=order, intrinsic=True)
    # file axes -> world axes (a change of basis; the rotations are the same physical ones)
    from circle_core.frames import vicon_rotation_to_world

    return vicon_rotation_to_world(out, up=motion.up_axis)


def _shift_root(motion, offset_world_m: np.ndarray):
    """A copy of ``motion`` whose root moved by ``offset_world_m`` (world axes, metres)."""
    from circle_core.frames import world_to_vicon

    off = np.asarray(world_to_vicon(np.asarray(offset_world_m, float)[None], motion.units,
                                    motion.up_axis))[0]
    cols = motion.layout.pos_cols[0]
    if np.any(cols < 0):
        raise InputError(motion.path, "the root joint has no position channels", where="HIERARCHY")
    m = motion.trimmed(slice(None))
    m.motion[:, cols] += off
    return m


def sync_clip(raw_dir: Path, clip_id: str, out_dir: Path, calibration: dict,
              config: ProcessConfig | None = None) -> ClipStatus:
    """Read one clip's BVH, C3D and VR log; synchronize; write the trimmed outputs in the scene frame."""
    from circle_core.io.bvh import read_bvh, write_bvh
    from circle_core.io.c3d import read_c3d
    from circle_core.io.session import read_session
    from circle_core.io.vr_data import write_vr_data
    from circle_core.io.vrlog import read_vr_log
    from circle_core.sync import config_dict, synchronize

    config = config or ProcessConfig()
    t0 = time.perf_counter()
    raw_dir, clip_dir = Path(raw_dir), Path(out_dir) / clip_id
    paths = raw_paths(raw_dir, clip_id)
    try:
        missing = [str(p) for p in paths.values() if not p.exists()]
        if missing:
            raise InputError(missing[0], "file missing from the raw session")
        key = sha256_json({"inputs": {k: sha256_file(p) for k, p in paths.items()},
                           "session": sha256_file(raw_dir / "session.json"),
                           "calibration": calibration.get("offset_m"), "sync": config_dict(),
                           "head_bone": config.head_bone, "v": CODE_VERSION})
        outputs = ("vr_data.json", f"{clip_id}.bvh", "markers.npz", "skeleton.npz", "meta.json")
        if _done(clip_dir, "sync", key, outputs) and not (clip_dir / "quarantine.json").exists():
            return ClipStatus(clip_id, "sync", "skipped")
        (clip_dir / "quarantine.json").unlink(missing_ok=True)
        session = read_session(raw_dir / "session.json")
        units, up = session.mocap.units, session.mocap.up_axis
        log = read_vr_log(paths["vr"])
        motion = read_bvh(paths["bvh"], units=units, up=up)
        head_name = config.head_bone or next((h for h in HEAD_BONES if h in motion.joint_names), None)
        if head_name is None:
            raise InputError(paths["bvh"], f"no head bone (looked for {', '.join(HEAD_BONES)})",
                             where="HIERARCHY")
        joints_world = motion.positions_world()
        head = joints_world[:, motion.joint_index(head_name)]
        markers = read_c3d(paths["c3d"], up=up)
        if markers.markers.shape[0] != motion.n_frames:
            raise InputError(paths["c3d"], f"{markers.markers.shape[0]} frames but the BVH has "
                                           f"{motion.n_frames}", where="frames")
        meta = log.meta
        hand = (getattr(meta, "hand", None) or "right").lower()
        goal = getattr(meta, "goal", None)
        vr, res = synchronize(head, log.t_ms, log.position, log.quat_xyzw, rate_hz=motion.rate_hz,
                              target_bone=TARGET_BONES.get(hand, "RightHand"), goal=goal,
                              prior_offset_ms=getattr(meta, "mocap_request_ms", None), path=paths["vr"])
        start, end = (int(x) for x in vr.bvh_trim_indices)
        if end - start < 2:
            raise InputError(paths["vr"], f"headset and mocap overlap in only {end - start} frames "
                                          f"at offset {res.offset_ms:.0f} ms", where="sync")
        o = np.asarray(calibration.get("offset_m", [0, 0, 0]), dtype=np.float64)  # mocap -> scene
        clip_dir.mkdir(parents=True, exist_ok=True)
        write_vr_data(clip_dir / "vr_data.json", vr)
        write_bvh(clip_dir / f"{clip_id}.bvh", _shift_root(motion, o), frames=(start, end))
        write_npz(clip_dir / "markers.npz", labels=np.asarray(markers.labels, dtype=str),
                  markers=(markers.markers[start:end] + o).astype(np.float32),
                  rate_hz=np.float64(markers.rate_hz))
        write_npz(clip_dir / "skeleton.npz", joint_names=np.asarray(motion.joint_names, dtype=str),
                  positions=(joints_world[start:end] + o).astype(np.float32),
                  local_rotmats=_local_rotmats(motion)[start:end].astype(np.float32),
                  rate_hz=np.float64(motion.rate_hz))
        sync = res
        write_json(clip_dir / "meta.json", {
            "clip_id": clip_id, "session_id": session.session_id, "subject_id": session.subject.id,
            "scene": getattr(meta, "scene", None) or "unknown", "task": getattr(meta, "task", None),
            "kind": getattr(meta, "kind", None) or "reaching", "hand": hand,
            "sequence_id": getattr(meta, "sequence_id", None),
            "goal": None if goal is None else np.asarray(goal, float).tolist(),
            "rate_hz": motion.rate_hz, "frames": end - start, "raw_frames": motion.n_frames,
            "bvh_trim_indices": [start, end], "head_bone": head_name,
            "calibration_offset_m": o.tolist(),
            "sync": {"offset_ms": sync.offset_ms, "confidence": sync.confidence, "method": sync.method,
                     "low_confidence": bool(sync.low_confidence), "reason": sync.reason},
            "input_hash": key, "config": config.to_json(),
            "outputs": {"vr_data": "vr_data.json", "bvh": f"{clip_id}.bvh"},
        })
        write_npz(clip_dir / "sync_curve.npz", lags_ms=np.asarray(sync.curve_offsets_ms, np.float32),
                  corr=np.asarray(sync.curve_r, np.float32))
        _unmark(clip_dir, "fit", "render", "qa")
        _mark(clip_dir, "sync", key)
        return ClipStatus(clip_id, "sync", "done", time.perf_counter() - t0,
                          {"offset_ms": sync.offset_ms, "low_confidence": bool(sync.low_confidence)})
    except InputError as e:
        return quarantine(clip_dir, "sync", e)


# --- fitting ---------------------------------------------------------------------------------------

@dataclass
class ClipMarkers:
    """MarkerData-like view of a processed clip's markers.npz (what the fitter reads)."""
    labels: list[str]
    markers: np.ndarray  # (F, M, 3) metres, scene frame, NaN gaps
    rate_hz: float
    path: Path


def load_clip_markers(clip_dir: Path) -> ClipMarkers:
    z = load_npz(clip_dir / "markers.npz")
    return ClipMarkers([str(s) for s in z["labels"]], z["markers"].astype(np.float64),
                       float(z["rate_hz"]), clip_dir / "markers.npz")


def choose_layout(name: str, labels: list[str]):
    """The marker layout: a shipped name or JSON path; "auto" picks the shipped layout covering
    the most of ``labels``."""
    from circle_core.fitting import load_layout, shipped_layouts

    if name != "auto":
        return load_layout(name)
    best, best_n = None, -1
    for cand in shipped_layouts():
        lay = load_layout(cand)
        n = len(lay.match(labels).layout_index)
        if n > best_n:
            best, best_n = lay, n
    return best


def _active_clips(out_dir: Path, clip_ids: list[str], stage: str) -> list[str]:
    return [c for c in clip_ids if (Path(out_dir) / c / "stages.json").exists()
            and stage in _stages(Path(out_dir) / c) and not (Path(out_dir) / c / "quarantine.json").exists()]


def fit_subject_stage(out_dir: Path, clip_ids: list[str], config: ProcessConfig | None = None,
                      fit_config=None) -> dict:
    """Stage I over the session's synced clips; writes subject.json (skipped when inputs unchanged)."""
    from circle_core.body import load_body_model
    from circle_core.errors import FitError
    from circle_core.fitting import FitConfig, fit_subject
    from circle_core.fitting.stage1 import SubjectFit

    config = config or ProcessConfig()
    fit_config = fit_config or FitConfig()
    out_dir = Path(out_dir)
    clips = _active_clips(out_dir, clip_ids, "sync")
    key = sha256_json({"clips": {c: _stages(out_dir / c)["sync"] for c in clips},
                       "layout": config.layout, "fit": asdict(fit_config), "v": CODE_VERSION})
    target = out_dir / "subject.json"
    state = out_dir / "subject.key"
    if target.exists() and state.exists() and state.read_text() == key:
        return {"status": "skipped", "clips": len(clips)}
    if not clips:
        return {"status": "no_clips", "clips": 0}
    data = [load_clip_markers(out_dir / c) for c in clips]
    layout = choose_layout(config.layout, data[0].labels)
    body = load_body_model("anny")
    try:
        subject = fit_subject(data, layout, body, fit_config)
    except FitError as e:
        for c in clips:
            quarantine(out_dir / c, "fit", e)
        return {"status": "failed", "reason": e.reason()}
    subject.save(target)
    from circle_core.atomic import write_text

    write_text(state, key)
    return {"status": "done", "clips": len(clips), "layout": layout.name if hasattr(layout, "name") else "",
            "report": subject.report if isinstance(subject, SubjectFit) else {}}


def fit_clip_stage(out_dir: Path, clip_id: str, config: ProcessConfig | None = None,
                   fit_config=None) -> ClipStatus:
    """Stage II for one synced clip; writes body.npz (DESIGN.md keys) and updates meta.json."""
    from circle_core.body import load_body_model
    from circle_core.fitting import FitConfig, fit_clip, write_body_npz
    from circle_core.fitting.stage1 import SubjectFit

    config = config or ProcessConfig()
    fit_config = fit_config or FitConfig()
    t0 = time.perf_counter()
    clip_dir = Path(out_dir) / clip_id
    if quarantined(clip_dir) or "sync" not in _stages(clip_dir):
        return ClipStatus(clip_id, "fit", "blocked")
    subject_path = Path(out_dir) / "subject.json"
    if not subject_path.exists():
        return ClipStatus(clip_id, "fit", "blocked", detail={"reason": "no subject fit"})
    key = sha256_json({"sync": _stages(clip_dir)["sync"], "subject": sha256_file(subject_path),
                       "fit": asdict(fit_config), "v": CODE_VERSION})
    if _done(clip_dir, "fit", key, ("body.npz",)):
        return ClipStatus(clip_id, "fit", "skipped")
    try:
        subject = SubjectFit.load(subject_path)
        markers = load_clip_markers(clip_dir)
        body = load_body_model(subject.body_model)
        fit = fit_clip(markers, subject, body, fit_config)
        meta = load_json(clip_dir / "meta.json")
        write_body_npz(clip_dir / "body.npz", fit, subject, markers.rate_hz, body)
    except InputError as e:
        return quarantine(clip_dir, "fit", e)
    meta["outputs"]["body"] = "body.npz"
    meta["body_model"] = subject.body_model
    meta["fit"] = {"marker_error_mm": float(np.nanmean(fit.marker_error_mm)),
                   "flagged_frames": int(np.count_nonzero(fit.quality))}
    write_json(clip_dir / "meta.json", meta)
    _unmark(clip_dir, "render", "qa")
    _mark(clip_dir, "fit", key)
    return ClipStatus(clip_id, "fit", "done", time.perf_counter() - t0, meta["fit"])


# --- rendering -------------------------------------------------------------------------------------

def _scenes_dir(raw_dir: Path, config: ProcessConfig) -> Path:
    return Path(config.scenes_dir) if config.scenes_dir else Path(raw_dir).parent.parent / "scenes"


def render_clip_stage(raw_dir: Path, out_dir: Path, clip_id: str,
                      config: ProcessConfig | None = None) -> ClipStatus:
    """Egocentric RGB-D video + preview for one fitted clip (skipped when rendering is off)."""
    config = config or ProcessConfig()
    clip_dir = Path(out_dir) / clip_id
    if quarantined(clip_dir) or "fit" not in _stages(clip_dir):
        return ClipStatus(clip_id, "render", "blocked")
    if not (config.render or config.preview):
        return ClipStatus(clip_id, "render", "skipped")
    from circle_core.body import load_body_model
    from circle_core.render import RenderConfig
    from circle_core.render.egocentric import render_fitted_clip
    from circle_core.scenes import load_scene

    t0 = time.perf_counter()
    meta = load_json(clip_dir / "meta.json")
    rc = RenderConfig(width=config.render_width, height=config.render_height,
                      frame_step=config.render_frame_step)
    key = sha256_json({"fit": _stages(clip_dir)["fit"], "render": config.render, "preview": config.preview,
                       "rc": [rc.width, rc.height, rc.frame_step], "v": CODE_VERSION})
    if _stages(clip_dir).get("render") == key:
        return ClipStatus(clip_id, "render", "skipped")
    try:
        scene = load_scene(_scenes_dir(raw_dir, config) / meta["scene"])
        body = load_body_model(meta.get("body_model", "anny"))
        if config.render:
            result, preview = render_fitted_clip(scene, body, clip_dir / "body.npz", clip_dir / "vr_data.json",
                                                 clip_dir, clip_id, rc, preview=config.preview)
            for role, p in result.paths.items():
                meta["outputs"][{"rgb": "rgb", "depth": "depth", "depth_mkv": "depth_mkv",
                                 "camera": "camera"}.get(role, role)] = Path(p).name
        else:
            from circle_core.render import render_preview

            z = load_npz(clip_dir / "body.npz")
            import torch

            n = len(z["trans"])
            idx = np.linspace(0, n - 1, min(n, 5)).round().astype(int)
            with torch.no_grad():
                shape = torch.as_tensor(z["betas"], dtype=torch.float32)[None]
                outb = body(shape, torch.as_tensor(z["root_orient"][idx]), torch.as_tensor(z["pose_body"][idx]),
                            torch.as_tensor(z["trans"][idx]))
            preview = render_preview(scene, outb.vertices.numpy(), body.faces, meta.get("goal"),
                                     clip_dir / f"{clip_id}_preview.png", title=clip_id)
        if preview is not None:
            meta["outputs"]["preview"] = Path(preview.path).name
    except InputError as e:
        return quarantine(clip_dir, "render", e)
    write_json(clip_dir / "meta.json", meta)
    _unmark(clip_dir, "qa")
    _mark(clip_dir, "render", key)
    return ClipStatus(clip_id, "render", "done", time.perf_counter() - t0)


# --- QA --------------------------------------------------------------------------------------------

def clip_signals(clip_dir: Path):
    """ClipSignals of one processed clip, and the report profiles."""
    from circle_core.qa import ClipSignals

    meta = load_json(clip_dir / "meta.json")
    sk = load_npz(clip_dir / "skeleton.npz")
    mk = load_npz(clip_dir / "markers.npz")
    wrist, fit_err = None, None
    if (clip_dir / "body.npz").exists():
        z = load_npz(clip_dir / "body.npz")
        wrist = z["joints"][:, 21 if meta.get("hand") != "left" else 20]
        fit_err = z["marker_error_mm"]
    return ClipSignals(clip_id=meta["clip_id"], kind=meta["kind"], rate_hz=float(meta["rate_hz"]),
                       joint_positions=sk["positions"], local_rotmats=sk["local_rotmats"],
                       markers=mk["markers"], wrist=wrist,
                       goal=None if meta.get("goal") is None else np.asarray(meta["goal"]),
                       sync=meta.get("sync"), fit_error_mm=fit_err)


def clip_qa_stats(out_dir: Path, clip_id: str, qa_config=None) -> dict:
    """Per-clip QA numbers (one Dask task); {} for a quarantined clip."""
    from circle_core.qa import QAConfig, clip_statistics

    clip_dir = Path(out_dir) / clip_id
    if quarantined(clip_dir) or "sync" not in _stages(clip_dir):
        return {}
    return clip_statistics(clip_signals(clip_dir), qa_config or QAConfig())


def qa_session(out_dir: Path, clip_ids: list[str], stats: dict[str, dict], qa_config=None,
               session_id: str = "") -> dict:
    """Verdicts from the session's own distribution; writes qa.json per clip and qa_report.html."""
    from circle_core.qa import QAConfig, max_joint_acceleration, max_local_angular_velocity, session_verdicts
    from circle_core.qa_report import ClipReport, write_report

    qa_config = qa_config or QAConfig()
    out_dir = Path(out_dir)
    kinds, quarantine_reasons = {}, {}
    for c in clip_ids:
        cd = out_dir / c
        q = quarantined(cd)
        if q is not None:
            quarantine_reasons[c] = [q]
        if (cd / "meta.json").exists():
            kinds[c] = load_json(cd / "meta.json").get("kind", "reaching")
    live = {c: s for c, s in stats.items() if s}
    verdicts = session_verdicts(live, kinds, qa_config, quarantine=quarantine_reasons)
    reports = []
    for c in clip_ids:
        cd = out_dir / c
        v = verdicts.get(c)
        if v is None:
            continue
        cd.mkdir(parents=True, exist_ok=True)
        if not (cd / "meta.json").exists():  # quarantined before any output: a minimal meta for the manifest
            write_json(cd / "meta.json", {"clip_id": c, "session_id": session_id, "scene": "unknown",
                                          "kind": "unknown", "frames": 0, "rate_hz": 120.0, "outputs": {}})
        write_json(cd / "qa.json", v.to_json())
        rep = ClipReport(c, kinds.get(c, "unknown"), v.verdict, v.reasons, v.checks)
        if c in live:
            sig = clip_signals(cd)
            rep.rate_hz = sig.rate_hz
            _, rep.acc_profile = max_joint_acceleration(sig.joint_positions, sig.rate_hz)
            _, rep.angvel_profile = max_local_angular_velocity(sig.local_rotmats, sig.rate_hz)
            rep.fit_error_mm = sig.fit_error_mm
            if (cd / "sync_curve.npz").exists():
                sc = load_npz(cd / "sync_curve.npz")
                rep.sync_lags_ms, rep.sync_curve = sc["lags_ms"], sc["corr"]
                rep.sync_offset_ms = (sig.sync or {}).get("offset_ms")
            meta = load_json(cd / "meta.json")
            prev = meta.get("outputs", {}).get("preview")
            if prev:
                rep.preview_png = cd / prev
        reports.append(rep)
    counts = {k: sum(1 for v in verdicts.values() if v.verdict == k) for k in ("pass", "inspect", "discard")}
    write_report(out_dir / "qa_report.html", session_id or out_dir.name, reports, counts)
    return {"verdicts": {c: v.verdict for c, v in verdicts.items()}, **counts}
