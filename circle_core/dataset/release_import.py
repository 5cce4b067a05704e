"""Import a folder already in the CIRCLE release layout, so a user with the published data can
go straight to training.

A release sequence folder holds exactly one ``.bvh``, one ``.npz`` (AMASS/MoSh layout: ``poses``
(N,165) axis-angle, ``trans``, ``betas``, ``gender``, ``mocap_frame_rate`` or legacy
``mocap_framerate``) and ``vr_data.json``. Folder names look like
``<scene-chunk>.<task>.<n>.reaching.<id>`` (peers.md); scene and task come from them.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from circle_core.atomic import sha256_json, write_npz
from circle_core.dataset.assemble import (AssembleConfig, read_manifest, write_dataset_files)
from circle_core.errors import InputError, SchemaError


def _parse_name(name: str) -> tuple[str, str, str]:
    """(scene, task, kind) from ``<scene>.<task>.<n>.<kind>.<id>``; tolerant of fewer parts."""
    parts = name.split(".")
    kind = "transition" if "transition" in parts else "reaching"
    scene = parts[0] if parts else name
    task = f"{scene}.{parts[1]}" if len(parts) > 1 else scene
    return scene, task, kind


def read_release_sequence(folder: Path) -> dict:
    """Validate one release sequence folder and return its manifest facts."""
    bvh = sorted(folder.glob("*.bvh"))
    npz = sorted(folder.glob("*.npz"))
    vr = folder / "vr_data.json"
    if len(bvh) != 1 or len(npz) != 1 or not vr.exists():
        raise SchemaError(folder, f"expected exactly one .bvh, one .npz and vr_data.json, found "
                                  f"{len(bvh)} .bvh, {len(npz)} .npz, vr_data.json "
                                  f"{'present' if vr.exists() else 'missing'}")
    try:
        vr_data = json.loads(vr.read_text())
    except ValueError as e:
        raise SchemaError(vr, f"unreadable JSON ({e})") from e
    for key in ("bvh_trim_indices", "goal", "data"):
        if key not in vr_data:
            raise SchemaError(vr, f"missing field {key!r}", where=f"field {key}")
    with np.load(npz[0], allow_pickle=False) as z:
        keys = set(z.files)
        rate = float(z["mocap_frame_rate"] if "mocap_frame_rate" in keys else
                     z["mocap_framerate"] if "mocap_framerate" in keys else 120.0)
        if "trans" not in keys:
            raise SchemaError(npz[0], "missing array 'trans'", where="key trans")
        frames = int(z["trans"].shape[0])
        body_model = str(z["body_model"]) if "body_model" in keys else "smplx"
    return {"bvh": bvh[0], "npz": npz[0], "vr_data": vr, "goal": [float(g) for g in vr_data["goal"]],
            "frames": frames, "rate_hz": rate, "body_model": body_model,
            "target_bone": vr_data.get("target_bone", "RightHand")}


def import_release(src: Path, dataset_dir: Path, config: AssembleConfig | None = None,
                   progress=None) -> list[dict]:
    """Copy every release sequence under ``src`` into ``dataset_dir`` and add manifest rows.

    Rows get ``session_id = "import:<src folder name>"`` and verdict ``pass`` (the release was
    curated). Re-importing the same folder changes nothing.
    """
    from circle_core.progress import report

    config = config or AssembleConfig()
    src, dataset_dir = Path(src), Path(dataset_dir)
    folders = sorted(p for p in src.iterdir() if p.is_dir() and (p / "vr_data.json").exists()) \
        if src.is_dir() else []
    if not folders:
        raise InputError(src, "no sequence folders (with vr_data.json) found in the CIRCLE release layout")
    rows = {(r["session_id"], r["clip_id"]): r for r in read_manifest(dataset_dir)}
    session = f"import:{src.name}"
    for i, folder in enumerate(folders):
        info = read_release_sequence(folder)
        scene, task, kind = _parse_name(folder.name)
        dest = dataset_dir / folder.name
        if not dest.exists():
            tmp = dataset_dir / f".tmp-{folder.name}"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            shutil.copy2(info["bvh"], tmp / f"{folder.name}.bvh")
            shutil.copy2(info["vr_data"], tmp / "vr_data.json")
            with np.load(info["npz"], allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            arrays.setdefault("body_model", np.array(info["body_model"]))
            if "mocap_frame_rate" not in arrays:
                arrays["mocap_frame_rate"] = np.array(info["rate_hz"])
            write_npz(tmp / f"{folder.name}.npz", **arrays)
            tmp.rename(dest)
        g = info["goal"]
        rows[(session, folder.name)] = {
            "clip_id": folder.name, "session_id": session, "subject_id": "", "scene": scene,
            "task": task, "kind": kind, "hand": "right" if "Right" in info["target_bone"] else "left",
            "frames": info["frames"], "minutes": info["frames"] / info["rate_hz"] / 60.0,
            "verdict": "pass", "reasons": "[]", "sequence_name": folder.name, "in_dataset": True,
            "content_hash": sha256_json({"name": folder.name, "frames": info["frames"], "goal": g}),
            "input_hash": "", "goal_x": g[0], "goal_y": g[1], "goal_z": g[2],
            "body_model": info["body_model"], "source": str(folder),
        }
        report(progress, i + 1, len(folders), folder.name)
    all_rows = list(rows.values())
    write_dataset_files(dataset_dir, all_rows, config.splits)
    return all_rows
