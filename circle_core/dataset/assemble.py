"""Dataset assembly: processed clips -> the CIRCLE release layout + manifest, Table 1 and splits.

Processed clips live in ``<workspace>/processed/<session_id>/<clip_id>/`` with ``meta.json``
(written by the process stage: clip_id, session_id, subject_id, scene, task, kind, hand, goal,
rate_hz, frames, input_hash, outputs {role: file name}) and ``qa.json``. Assembly copies each kept
clip into ``dataset/<sequence_name>/`` under the release's names::

    <sequence_name>.bvh  <sequence_name>.npz  vr_data.json  <sequence_name>_rgb.mp4  <sequence_name>_d.npy

and writes ``manifest.parquet`` (one row per clip, discarded ones included with their reasons),
``stats.md`` and ``splits/{random,task,scene}.json``. Rerunning changes nothing; a new session adds
exactly its rows; a clip whose content changed is replaced atomically (folder rename).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from circle_core.atomic import load_json, sha256_file, sha256_json, write_bytes, write_json, write_text
from circle_core.dataset.splits import SplitConfig, make_splits
from circle_core.dataset.stats import stats_markdown
from circle_core.errors import SchemaError

MANIFEST_COLUMNS = ("clip_id", "session_id", "subject_id", "scene", "task", "kind", "hand", "frames",
                    "minutes", "verdict", "reasons", "sequence_name", "in_dataset", "content_hash",
                    "input_hash", "goal_x", "goal_y", "goal_z", "body_model", "source")
# role in meta["outputs"] -> file name in the release layout ({n} = sequence name)
RELEASE_NAMES = {"bvh": "{n}.bvh", "body": "{n}.npz", "vr_data": "vr_data.json", "rgb": "{n}_rgb.mp4",
                 "depth": "{n}_d.npy", "depth_mkv": "{n}_d.mkv", "camera": "{n}_camera.json",
                 "preview": "{n}_preview.png", "qa": "qa.json"}
_SAFE = re.compile(r"[^A-Za-z0-9_\-]+")


@dataclass
class AssembleConfig:
    keep_verdicts: tuple[str, ...] = ("pass", "inspect")  # discarded clips stay out of dataset/
    splits: SplitConfig = field(default_factory=SplitConfig)


@dataclass
class AssembleReport:
    rows: list[dict]
    added: list[str]
    updated: list[str]
    unchanged: list[str]
    removed: list[str]
    dataset_dir: Path


def _safe(s: str) -> str:
    return _SAFE.sub("-", str(s)).strip("-") or "none"


def sequence_name(meta: dict) -> str:
    """Release-style folder name ``<scene>.<task>.<session>.<kind>.<clip>`` (stable, unique)."""
    task = str(meta.get("task") or "none")
    task_local = task.split(".")[-1] if task.startswith(str(meta.get("scene", ""))) else task
    return ".".join(_safe(x) for x in (meta["scene"], task_local, meta["session_id"], meta["kind"],
                                       meta["clip_id"]))


def processed_clips(processed_root: Path) -> list[tuple[Path, dict, dict]]:
    """[(clip_dir, meta, qa)] of every processed clip that has both meta.json and qa.json, sorted."""
    out = []
    for meta_path in sorted(Path(processed_root).glob("*/*/meta.json")):
        qa_path = meta_path.parent / "qa.json"
        if not qa_path.exists():
            continue  # a clip still in flight (or killed before QA) is not part of the dataset yet
        meta = load_json(meta_path)
        for key in ("clip_id", "session_id", "scene", "kind", "frames", "rate_hz"):
            if key not in meta:
                raise SchemaError(meta_path, f"missing field {key!r}", where=f"field {key}")
        out.append((meta_path.parent, meta, load_json(qa_path)))
    return out


def _content_hash(clip_dir: Path, meta: dict, qa: dict) -> str:
    files = {role: sha256_file(clip_dir / name) for role, name in sorted(meta.get("outputs", {}).items())
             if (clip_dir / name).exists()}
    return sha256_json({"files": files, "verdict": qa.get("verdict"), "reasons": qa.get("reasons"),
                        "name": sequence_name(meta)})


def manifest_row(clip_dir: Path, meta: dict, qa: dict, keep: tuple[str, ...]) -> dict:
    goal = meta.get("goal") or [None, None, None]
    frames = int(meta["frames"])
    return {
        "clip_id": str(meta["clip_id"]), "session_id": str(meta["session_id"]),
        "subject_id": str(meta.get("subject_id", "")), "scene": str(meta["scene"]),
        "task": str(meta.get("task") or ""), "kind": str(meta["kind"]), "hand": str(meta.get("hand") or ""),
        "frames": frames, "minutes": frames / float(meta["rate_hz"]) / 60.0,
        "verdict": str(qa.get("verdict", "discard")), "reasons": json.dumps(qa.get("reasons", [])),
        "sequence_name": sequence_name(meta), "in_dataset": qa.get("verdict") in keep,
        "content_hash": _content_hash(clip_dir, meta, qa), "input_hash": str(meta.get("input_hash", "")),
        "goal_x": goal[0], "goal_y": goal[1], "goal_z": goal[2],
        "body_model": str(meta.get("body_model", "")), "source": str(clip_dir),
    }


def read_manifest(dataset_dir: Path) -> list[dict]:
    p = Path(dataset_dir) / "manifest.parquet"
    if not p.exists():
        return []
    import pyarrow.parquet as pq

    return pq.read_table(p).to_pylist()


def write_manifest(dataset_dir: Path, rows: list[dict]) -> Path:
    """Atomically write ``manifest.parquet``; rows sorted by (session_id, clip_id) so reruns are identical."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = sorted(rows, key=lambda r: (r["session_id"], r["clip_id"]))
    schema = pa.schema([("clip_id", pa.string()), ("session_id", pa.string()), ("subject_id", pa.string()),
                        ("scene", pa.string()), ("task", pa.string()), ("kind", pa.string()),
                        ("hand", pa.string()), ("frames", pa.int64()), ("minutes", pa.float64()),
                        ("verdict", pa.string()), ("reasons", pa.string()), ("sequence_name", pa.string()),
                        ("in_dataset", pa.bool_()), ("content_hash", pa.string()),
                        ("input_hash", pa.string()), ("goal_x", pa.float64()), ("goal_y", pa.float64()),
                        ("goal_z", pa.float64()), ("body_model", pa.string()), ("source", pa.string())])
    table = pa.Table.from_pylist([{k: r.get(k) for k in MANIFEST_COLUMNS} for r in rows], schema=schema)
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    return write_bytes(Path(dataset_dir) / "manifest.parquet", buf.getvalue())


def _install_clip(clip_dir: Path, meta: dict, dest: Path) -> None:
    """Copy one clip into ``dest`` atomically: build a sibling temp folder, then swap it in."""
    name = dest.name
    tmp = dest.parent / f".tmp-{name}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for role, fname in sorted(meta.get("outputs", {}).items()):
        src = clip_dir / fname
        if src.exists():
            target = RELEASE_NAMES.get(role, "{n}_" + role + Path(fname).suffix).format(n=name)
            shutil.copy2(src, tmp / target)
    shutil.copy2(clip_dir / "qa.json", tmp / "qa.json")
    old = dest.parent / f".old-{name}"
    if dest.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(dest, old)
    os.replace(tmp, dest)
    shutil.rmtree(old, ignore_errors=True)


def write_dataset_files(dataset_dir: Path, rows: list[dict], splits: SplitConfig) -> None:
    """manifest.parquet, stats.md (Table 1 over the clips in the dataset) and the split files."""
    write_manifest(dataset_dir, rows)
    kept = [r for r in rows if r["in_dataset"]]
    write_text(dataset_dir / "stats.md", stats_markdown(kept))
    reaching = [r for r in kept if r["kind"] == "reaching"]
    for split, content in make_splits(reaching, splits).items():
        write_json(dataset_dir / "splits" / f"{split}.json", content)


def build_dataset(processed_root: Path, dataset_dir: Path, config: AssembleConfig | None = None,
                  progress=None) -> AssembleReport:
    """Assemble every processed clip into ``dataset_dir`` (idempotent)."""
    from circle_core.progress import report

    config = config or AssembleConfig()
    dataset_dir = Path(dataset_dir)
    dataset_dir.mkdir(parents=True, exist_ok=True)
    old = {(r["session_id"], r["clip_id"]): r for r in read_manifest(dataset_dir)}
    clips = processed_clips(processed_root)
    rows, added, updated, unchanged = [], [], [], []
    for i, (clip_dir, meta, qa) in enumerate(clips):
        row = manifest_row(clip_dir, meta, qa, config.keep_verdicts)
        key = (row["session_id"], row["clip_id"])
        prev = old.pop(key, None)
        dest = dataset_dir / row["sequence_name"]
        same = prev is not None and prev["content_hash"] == row["content_hash"] and \
            prev["in_dataset"] == row["in_dataset"] and (dest.exists() == row["in_dataset"])
        if not same:
            if row["in_dataset"]:
                _install_clip(clip_dir, meta, dest)
            elif dest.exists():
                shutil.rmtree(dest)
            (updated if prev is not None else added).append(row["sequence_name"])
        else:
            unchanged.append(row["sequence_name"])
        rows.append(row)
        report(progress, i + 1, len(clips), row["sequence_name"])
    # imported (release) rows have no processed source: keep them
    kept_imports = [r for r in old.values() if r.get("session_id", "").startswith("import")]
    removed = [r["sequence_name"] for r in old.values() if r not in kept_imports]
    for name in removed:
        shutil.rmtree(dataset_dir / name, ignore_errors=True)
    rows += kept_imports
    write_dataset_files(dataset_dir, rows, config.splits)
    return AssembleReport(rows, added, updated, unchanged, removed, dataset_dir)
