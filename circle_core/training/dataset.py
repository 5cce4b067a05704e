"""The training set: reaching sequences at 20 FPS in the models' form, cached on disk.

Sources (``open_source``):

- a **dataset** folder in the DESIGN.md layout: ``manifest.parquet`` (reaching rows in the dataset
  with an accepted QA verdict), ``<seq>/<seq>.npz`` (body fit: trans, root_orient, pose_body or
  AMASS ``poses``, betas, mocap_frame_rate, body_model), ``<seq>/vr_data.json`` (goal,
  target_bone) and ``splits/{random,task,scene}.json``;
- a **studio** raw folder (``<root>/<session>/truth/{clips.json,<clip>.npz}`` + ``vr/<clip>.json``):
  the synthetic studio's ground truth, straight, with splits made by ``circle_core.dataset.splits``
  (for tests, and for results tables before the dataset stage has run).

Per sequence (``build_training_set``): frames resampled to 20 FPS (longer reaches keep their last
240 frames: the reach itself), the body model's joints and the K = 699 sampled vertices, the pose
states in the sequence's canonical frame (``motion.representation``), the paper's initialized
motion (``motion.init``; X_c = medoid final pose of the whole dataset, per reaching hand), and the
scene features of the initialized motion: BPS deltas (``features.bps``) and, on demand, PointNet++
features (``features.pointnet2``, network trained on the training scenes). GOAL gets the BPS of
the goal's surroundings.

Cache: ``<cache>/<key>/`` where key hashes the source's content (manifest + splits + scenes, or
the studio truth files) and the ``DataConfig``; arrays are ``.npy`` files concatenated over
sequences (``starts`` / ``lengths`` index them), memory-mapped when read. A build holds a lock,
so parallel training jobs wait for one build instead of repeating it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from circle_core.atomic import atomic_path, load_npz, sha256_file, sha256_json, write_json, write_npz
from circle_core.errors import ConfigError, InputError, SchemaError
from circle_core.features.bps import ball_basis, cylinder_basis, cylinder_points, nearest_deltas
from circle_core.features.nn import PointIndex
from circle_core.models.config import DataConfig
from circle_core.motion.init import ConstantPose, constant_pose_medoid, goal_heading, initialize_motion
from circle_core.motion.representation import (
    LEFT_WRIST,
    PELVIS,
    RIGHT_WRIST,
    CanonicalFrame,
    resample_indices,
    skeleton_offsets,
    split_state,
    states_from_body,
)
from circle_core.progress import ProgressFn, report
from circle_core.rotations import matrix_to_axis_angle

logger = logging.getLogger(__name__)

CACHE_FORMAT = "circle.trainset/1"  # bump when cached arrays change meaning
SPLIT_NAMES = ("random", "task", "scene")
HANDS = {"right": RIGHT_WRIST, "left": LEFT_WRIST}


# --- sources ------------------------------------------------------------------------------------------

@dataclass
class SequenceRecord:
    """One reaching sequence as read from a source (world frame, source rate).

    Attributes:
        name: sequence name (unique); scene, task: ids; hand: "right" | "left".
        goal: (3,) metres, Y-up world, the goal wrist position.
        rate_hz: frame rate of the arrays.
        shape: (S,) body shape; root_orient (N, 3), pose_body (N, 63) axis-angle radians;
        trans (N, 3) metres; body_model: its name; path: the file it came from (for errors).
    """

    name: str
    scene: str
    task: str
    hand: str
    goal: np.ndarray
    rate_hz: float
    shape: np.ndarray
    root_orient: np.ndarray
    pose_body: np.ndarray
    trans: np.ndarray
    body_model: str
    path: Path


@dataclass
class Source:
    """Where sequences come from: its records, splits, scenes folder and a content hash."""

    kind: str                                   # "dataset" | "studio"
    root: Path
    records: list[SequenceRecord]
    splits: dict[str, dict[str, list[str]]]     # split -> {"train": names, "test": names}
    scenes_dir: Path
    content_hash: str


def _hand_of(value: str | None) -> str:
    v = (value or "right").lower()
    return "left" if v.startswith("left") else "right"


def _npz_body(path: Path) -> dict:
    try:
        z = load_npz(path)
    except (OSError, ValueError) as e:
        raise InputError(path, f"unreadable body .npz ({e})") from None
    if "trans" not in z:
        raise SchemaError(path, "missing array 'trans' (expected the body fit layout of DESIGN.md)",
                          where="key trans")
    n = len(z["trans"])
    if "root_orient" in z and "pose_body" in z:
        root_orient, pose_body = z["root_orient"], z["pose_body"]
    elif "poses" in z:  # AMASS / CIRCLE release layout
        root_orient, pose_body = z["poses"][:, :3], z["poses"][:, 3:66]
    else:
        raise SchemaError(path, "expected root_orient + pose_body or AMASS poses (N, 165)",
                          where="key root_orient")
    pose_body = np.asarray(pose_body).reshape(n, -1)
    if root_orient.shape != (n, 3) or pose_body.shape != (n, 63):
        raise SchemaError(path, f"expected root_orient ({n}, 3) and pose_body ({n}, 63), got "
                                f"{root_orient.shape} and {pose_body.shape}", where="key pose_body")
    shape = z.get("phenotype", z.get("betas", z.get("shape")))
    if shape is None:
        raise SchemaError(path, "missing the body shape (betas / phenotype / shape)", where="key betas")
    rate = z.get("mocap_frame_rate", z.get("mocap_framerate", z.get("rate_hz")))
    return {"trans": np.asarray(z["trans"], np.float64), "root_orient": np.asarray(root_orient, np.float64),
            "pose_body": pose_body.astype(np.float64), "shape": np.asarray(shape, np.float64).reshape(-1),
            "rate_hz": None if rate is None else float(rate),
            "body_model": str(z["body_model"]) if "body_model" in z else None}


def _find_scenes_dir(root: Path, scenes_dir: str | Path | None) -> Path:
    if scenes_dir is not None:
        return Path(scenes_dir)
    for cand in (root.parent / "scenes", root / "scenes", root.parent.parent / "scenes"):
        if cand.is_dir():
            return cand
    return root.parent / "scenes"


def read_dataset_source(dataset_dir: str | Path, verdicts: tuple[str, ...] = ("pass",),
                        scenes_dir: str | Path | None = None) -> Source:
    """Reaching sequences of a dataset folder (DESIGN.md layout) and its split files."""
    from circle_core.dataset.assemble import read_manifest

    root = Path(dataset_dir)
    manifest = root / "manifest.parquet"
    if not manifest.exists():
        raise InputError(root, "no manifest.parquet (expected a dataset folder; run `circle dataset "
                               "build` first)")
    rows = [r for r in read_manifest(root) if r.get("kind") == "reaching"
            and r.get("in_dataset", True) and r.get("verdict") in verdicts]
    records = []
    for r in rows:
        name = r["sequence_name"]
        npz = root / name / f"{name}.npz"
        vr = root / name / "vr_data.json"
        body = _npz_body(npz)
        try:
            vr_data = json.loads(vr.read_text())
        except (OSError, ValueError) as e:
            raise SchemaError(vr, f"unreadable vr_data.json ({e})") from None
        goal = vr_data.get("goal")
        if goal is None or len(goal) != 3:
            raise SchemaError(vr, f"a reaching sequence needs goal [x, y, z], got {goal!r}",
                              where="field goal")
        records.append(SequenceRecord(
            name=name, scene=str(r["scene"]), task=str(r.get("task") or ""),
            hand=_hand_of(r.get("hand") or vr_data.get("target_bone")),
            goal=np.asarray(goal, np.float64), rate_hz=body["rate_hz"] or 120.0, shape=body["shape"],
            root_orient=body["root_orient"], pose_body=body["pose_body"], trans=body["trans"],
            body_model=body["body_model"] or str(r.get("body_model") or "anny"), path=npz))
    splits = {}
    for split in SPLIT_NAMES:
        f = root / "splits" / f"{split}.json"
        if f.exists():
            try:
                content = json.loads(f.read_text())
                splits[split] = {"train": list(content["train"]), "test": list(content["test"])}
            except (ValueError, KeyError, TypeError) as e:
                raise SchemaError(f, f"expected {{'train': [...], 'test': [...]}} ({e})") from None
    scenes = _find_scenes_dir(root, scenes_dir)
    hashes = {"manifest": sha256_file(manifest),
              "splits": {s: sha256_file(root / "splits" / f"{s}.json") for s in splits},
              "scenes": _scenes_hash(scenes, {r.scene for r in records})}
    return Source("dataset", root, records, splits, scenes, sha256_json(hashes))


def read_studio_source(raw_root: str | Path, scenes_dir: str | Path | None = None) -> Source:
    """Reaching clips of studio sessions, from their ground truth (never from the pipeline).

    Sensor faults (marker swaps, gaps, joint jumps in the BVH) leave the true motion intact, so
    those clips stay; a ``static`` take (the actor never reaches) or a reach the headset did not
    see completed is left out.
    """
    from circle_core.dataset.splits import SplitConfig, make_splits

    root = Path(raw_root)
    sessions = sorted(p.parent.parent for p in root.glob("*/truth/clips.json"))
    if (root / "truth" / "clips.json").exists():
        sessions = [root]
        root = root.parent
    if not sessions:
        raise InputError(raw_root, "no studio sessions (expected <session>/truth/clips.json)")
    records, file_hashes = [], {}
    for session in sessions:
        clips_path = session / "truth" / "clips.json"
        try:
            clips = json.loads(clips_path.read_text())
        except (OSError, ValueError) as e:
            raise SchemaError(clips_path, f"unreadable JSON ({e})") from None
        rate_hz = 120.0
        session_json = session / "session.json"
        if session_json.exists():
            try:
                rate_hz = float(json.loads(session_json.read_text())["mocap"]["rate_hz"])
            except (ValueError, KeyError, TypeError):
                pass
        for clip_id, info in sorted(clips.items()):
            if (info.get("kind") != "reaching" or "static" in (info.get("faults") or [])
                    or info.get("completed") is False):
                continue
            npz = session / "truth" / f"{clip_id}.npz"
            vr = session / "vr" / f"{clip_id}.json"
            vr_info = {}
            if vr.exists():
                try:
                    vr_info = json.loads(vr.read_text())
                except ValueError as e:
                    raise SchemaError(vr, f"unreadable JSON ({e})") from None
                vr_info.pop("samples", None)
            body = _npz_body(npz)
            goal = info.get("goal", vr_info.get("goal"))
            if goal is None:
                raise SchemaError(clips_path, "a reaching clip needs a goal", where=f"field {clip_id}.goal")
            name = f"{session.name}.{clip_id}"
            scene = str(vr_info.get("scene") or info.get("scene") or "")
            records.append(SequenceRecord(
                name=name, scene=scene, task=str(vr_info.get("task") or info.get("task") or scene),
                hand=_hand_of(vr_info.get("hand") or info.get("hand")), goal=np.asarray(goal, np.float64),
                rate_hz=body["rate_hz"] or rate_hz, shape=body["shape"],
                root_orient=body["root_orient"], pose_body=body["pose_body"], trans=body["trans"],
                body_model=body["body_model"] or "anny", path=npz))
            file_hashes[name] = [sha256_file(npz), sha256_json(info), sha256_json(vr_info)]
    rows = [{"sequence_name": r.name, "task": r.task, "scene": r.scene} for r in records]
    splits = {k: {"train": v["train"], "test": v["test"]}
              for k, v in make_splits(rows, SplitConfig()).items()}
    scenes = _find_scenes_dir(root, scenes_dir)
    content = sha256_json({"files": file_hashes, "scenes": _scenes_hash(scenes, {r.scene for r in records})})
    return Source("studio", root, records, splits, scenes, content)


def open_source(path: str | Path, verdicts: tuple[str, ...] = ("pass",),
                scenes_dir: str | Path | None = None) -> Source:
    """A dataset folder (has manifest.parquet) or a studio raw folder (has */truth/clips.json)."""
    p = Path(path)
    if (p / "manifest.parquet").exists():
        return read_dataset_source(p, verdicts, scenes_dir)
    if list(p.glob("*/truth/clips.json")) or (p / "truth" / "clips.json").exists():
        return read_studio_source(p, scenes_dir)
    raise InputError(p, "neither a dataset folder (manifest.parquet) nor studio sessions "
                        "(<session>/truth/clips.json)")


def _scenes_hash(scenes_dir: Path, scene_ids: set[str]) -> dict:
    out = {}
    for sid in sorted(scene_ids):
        d = scenes_dir / sid
        out[sid] = ({f.name: sha256_file(f) for f in sorted(d.iterdir()) if f.is_file()}
                    if d.is_dir() else None)
    return out


# --- the cached training set ----------------------------------------------------------------------

@dataclass
class TrainingSet:
    """A built training set (canonical frame per sequence; see the module docstring).

    Per sequence i (arrays of length S): ``names``, ``scenes``, ``tasks``, ``hand_joint`` (S,),
    ``lengths`` (S,) frames at 20 FPS, ``starts`` (S,) first row in the frame arrays, ``offsets``
    (S, 22, 3) metres, ``goals`` (S, 3) metres canonical, ``yaw`` (S,) radians and ``origin``
    (S, 3) metres of the canonical frame, ``shapes`` (S, D) body shapes, ``goal_bps`` (S, P, 3).
    Per frame (F = sum of lengths): ``states`` (F, 201) ground truth, ``init`` (F, 201) the
    initialized motion, ``gt_vertices`` (F, 699, 3) float16 the ground truth's sampled vertices,
    ``body`` world body parameters {"root_orient", "pose_body", "trans"} (F, ...).
    """

    root: Path
    key: str
    data_hash: str
    config: DataConfig
    source_kind: str
    source_root: Path
    scenes_dir: Path
    body_model: str
    names: list[str]
    scenes: list[str]
    tasks: list[str]
    splits: dict[str, dict[str, list[int]]]
    constants: dict[str, ConstantPose]
    arrays: dict[str, np.ndarray]
    frames: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.names)

    def __getattr__(self, name):
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        frames = self.__dict__.get("frames", {})
        if name in frames:
            return frames[name]
        raise AttributeError(name)

    def frame_slice(self, i: int) -> slice:
        s = int(self.arrays["starts"][i])
        return slice(s, s + int(self.arrays["lengths"][i]))

    def split_indices(self, split: str, part: str) -> list[int]:
        if split not in self.splits:
            raise ConfigError(None, f"split {split!r} not in this dataset (has {sorted(self.splits)})",
                              where="--split")
        return list(self.splits[split][part])

    def canonical_frame(self, i: int) -> CanonicalFrame:
        return CanonicalFrame(torch.tensor(float(self.arrays["yaw"][i]), dtype=torch.float64),
                              torch.as_tensor(self.arrays["origin"][i], dtype=torch.float64))

    def features(self, kind: str, progress: ProgressFn | None = None, train_scenes=None) -> np.ndarray:
        """Per-frame scene features: "bps" (F, 1723, 3) float16 or "pointnet2" (F, 256) float32.

        Built on first use and cached. PointNet++ is trained on ``train_scenes`` (default all
        scenes of this set; the scene split passes its training scenes so test rooms stay unseen).
        """
        if kind == "bps":
            path = self.root / "bps.npy"
            if not path.exists():
                _build_bps(self, path, progress)
            return np.load(path, mmap_mode="r", allow_pickle=False)
        if kind == "pointnet2":
            scenes = sorted(set(train_scenes) if train_scenes is not None else set(self.scenes))
            sub = self.root / f"pointnet2-{sha256_json({'scenes': scenes, 'cfg': self.config.pointnet2.to_dict()})[:16]}"
            path = sub / "frames.npy"
            if not path.exists():
                _build_pointnet2(self, sub, scenes, progress)
            return np.load(path, mmap_mode="r", allow_pickle=False)
        raise ConfigError(None, f"unknown feature kind {kind!r}; expected 'bps' or 'pointnet2'",
                          where="features")

    def pointnet2_checkpoint(self, train_scenes) -> Path:
        scenes = sorted(set(train_scenes))
        return self.root / f"pointnet2-{sha256_json({'scenes': scenes, 'cfg': self.config.pointnet2.to_dict()})[:16]}" / "model.pt"


def training_set_key(source: Source, config: DataConfig) -> str:
    cfg = dataclasses.asdict(config)
    cfg.pop("pointnet2")  # PointNet++ features live in their own sub-folder
    return sha256_json({"format": CACHE_FORMAT, "source": source.content_hash, "config": cfg})[:20]


def default_cache_dir(path: str | Path) -> Path:
    """``<workspace>/cache/training`` for ``<workspace>/dataset`` (or a studio ``<workspace>/raw``)."""
    return Path(path).resolve().parent / "cache" / "training"


def build_training_set(path: str | Path, config: DataConfig | None = None,
                       cache_dir: str | Path | None = None, scenes_dir: str | Path | None = None,
                       features: tuple[str, ...] = (), progress: ProgressFn | None = None,
                       body=None) -> TrainingSet:
    """Build (or load from cache) the training set of a dataset or studio folder.

    Args:
        path: a dataset folder or studio raw folder (``open_source``).
        config: the data config (default ``DataConfig()``).
        cache_dir: where cached sets live (default ``<workspace>/cache/training``).
        scenes_dir: the scenes folder (default ``<workspace>/scenes``).
        features: scene features to build now ("bps", "pointnet2"); others are built on use.
        progress: progress(done, total, label).
        body: an already loaded body model (else ``config.body_model`` is loaded).
    Returns:
        the TrainingSet (cached arrays memory-mapped).
    """
    from circle_core.locking import workspace_lock

    config = config or DataConfig()
    if config.init_heading not in ("start", "goal"):
        raise ConfigError(None, f"init_heading must be 'start' or 'goal', not {config.init_heading!r}",
                          where="DataConfig.init_heading")
    source = open_source(path, config.verdicts, scenes_dir)
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir(path)
    key = training_set_key(source, config)
    root = cache_dir / key
    with workspace_lock(cache_dir, name=f"trainset-{key}", wait_s=math.inf):
        if not (root / "index.json").exists():
            _build_motion(source, config, root, progress, body)
        ts = load_training_set(root)
        for kind in features:
            ts.features(kind, progress)
    return ts


def load_training_set(root: str | Path) -> TrainingSet:
    """Open a built training set folder."""
    root = Path(root)
    try:
        index = json.loads((root / "index.json").read_text())
    except (OSError, ValueError) as e:
        raise InputError(root, f"not a built training set ({e})") from None
    arrays = load_npz(root / "sequences.npz")
    frames = {k: np.load(root / f"{k}.npy", mmap_mode="r", allow_pickle=False)
              for k in ("states", "init", "gt_vertices")}
    frames["body"] = load_npz(root / "body.npz")
    constants = {h: ConstantPose(torch.as_tensor(arrays[f"xc_{h}"]), index["constants"][h])
                 for h in index["constants"]}
    from circle_core.models.config import from_dict

    return TrainingSet(root=root, key=index["key"], data_hash=index["data_hash"],
                       config=from_dict(DataConfig, index["config"]), source_kind=index["source_kind"],
                       source_root=Path(index["source_root"]), scenes_dir=Path(index["scenes_dir"]),
                       body_model=index["body_model"], names=index["names"], scenes=index["scenes"],
                       tasks=index["tasks"], splits=index["splits"], constants=constants,
                       arrays=arrays, frames=frames)


# --- building ------------------------------------------------------------------------------------------

def _load_body(name: str, body):
    if body is not None:
        return body
    from circle_core.body import load_body_model

    return load_body_model(name)


@torch.no_grad()
def _body_states(body, rec: SequenceRecord, idx: np.ndarray, vertex_ids: torch.Tensor):
    """World states (T, 201), sampled vertices (T, K, 3), rest joints (22, 3) of a record's frames."""
    shape = torch.as_tensor(rec.shape[None], dtype=torch.float32)
    root_orient = torch.as_tensor(rec.root_orient[idx], dtype=torch.float32)
    pose_body = torch.as_tensor(rec.pose_body[idx], dtype=torch.float32)
    trans = torch.as_tensor(rec.trans[idx], dtype=torch.float32)
    out = body(shape, root_orient, pose_body, trans, vertex_ids=vertex_ids)
    states = states_from_body(root_orient.double(), pose_body.double(), out.joints.double())
    return states, out.vertices.double(), body.rest_joints(shape)[0].double()


@torch.no_grad()
def init_vertices(body, shape: np.ndarray, init_states: torch.Tensor, rest_joints: torch.Tensor,
                  first_vertices: torch.Tensor, vertex_ids: torch.Tensor) -> torch.Tensor:
    """Sampled vertices of an initialized motion (canonical frame).

    Frame 0 is the captured start body; frames 1.. share X_c's rotations, so one body pose is
    skinned and moved with the root. Returns (T, K, 3) metres.
    """
    parts = split_state(init_states[1:2])
    rot = parts.rotmats()[0]                                                  # (22, 3, 3)
    aa = matrix_to_axis_angle(rot.double()).float()
    pelvis = rest_joints[PELVIS].float()
    out = body(torch.as_tensor(shape[None], dtype=torch.float32), aa[:1], aa[None, 1:],
               (init_states[1, :3].float() - pelvis)[None], vertex_ids=vertex_ids)
    moved = out.vertices[0].double()[None] + (init_states[1:, :3] - init_states[1, :3])[:, None]
    return torch.cat([first_vertices[None].double(), moved], dim=0)


def _build_motion(source: Source, config: DataConfig, root: Path, progress, body) -> None:
    """Pass 1: motion arrays, X_c, initialization, goal BPS; written to ``root``."""
    records = source.records
    if not records:
        raise InputError(source.root, "no reaching sequences with an accepted QA verdict "
                                      f"(verdicts {list(config.verdicts)})")
    models = sorted({r.body_model for r in records})
    if len(models) > 1:
        raise InputError(source.root, f"sequences use several body models {models}; expected one")
    body = _load_body(models[0] if models[0] else config.body_model, body)
    vertex_ids = torch.as_tensor(body.bps_vertex_ids)
    tmp = root.parent / f".tmp-{root.name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    kept, seq, states_l, verts_l, body_l = [], [], [], [], []
    skipped = []
    for n, rec in enumerate(records):
        report(progress, n, len(records), f"motion {rec.name}")
        idx = resample_indices(len(rec.trans), rec.rate_hz, config.target_rate_hz)
        if len(idx) > config.max_frames:
            idx = idx[-config.max_frames:]
        if len(idx) < config.min_frames:
            skipped.append(rec.name)
            continue
        states_w, verts_w, rest = _body_states(body, rec, idx, vertex_ids)
        frame = CanonicalFrame.of_start(split_state(states_w[0]).joints)
        states_c = frame.states_to_canonical(states_w)
        verts_c = frame.points_to_canonical(verts_w)
        goal_c = frame.points_to_canonical(torch.as_tensor(rec.goal[None], dtype=torch.float64))[0]
        kept.append(rec)
        seq.append({"offsets": skeleton_offsets(rest).numpy(), "goal": goal_c.numpy(),
                    "yaw": float(frame.yaw_rad), "origin": frame.origin.numpy(),
                    "shape": rec.shape.astype(np.float32), "hand": HANDS[rec.hand],
                    "length": len(idx), "rest": rest.numpy()})
        states_l.append(states_c.float().numpy())
        verts_l.append(verts_c.to(torch.float16).numpy())
        body_l.append((rec.root_orient[idx], rec.pose_body[idx], rec.trans[idx]))
    if skipped:
        logger.warning("training set: %d sequences shorter than %d frames at %g FPS left out (e.g. %s)",
                       len(skipped), config.min_frames, config.target_rate_hz, skipped[0])
    if not kept:
        raise InputError(source.root, f"no reaching sequence has {config.min_frames}+ frames at "
                                      f"{config.target_rate_hz} FPS")
    # X_c per hand: medoid of the final poses (canonical frame) of that hand's sequences.
    constants = {}
    for hand in ("right", "left"):
        ids = [i for i, r in enumerate(kept) if r.hand == hand]
        if ids:
            finals = torch.stack([torch.as_tensor(states_l[i][-1]) for i in ids]).double()
            constants[hand] = constant_pose_medoid(finals, [kept[i].name for i in ids])
    if "right" not in constants:
        constants["right"] = constants["left"]
    if "left" not in constants:
        constants["left"] = constants["right"]
    # The initialized motions and the goal BPS.
    init_l, goal_bps = [], []
    ball = ball_basis(config.bps.goal_ball_points, config.bps.goal_ball_radius_m, config.bps.basis_seed)
    indices = _scene_indices(source.scenes_dir, {r.scene for r in kept}, config, tmp.parent)
    for i, rec in enumerate(kept):
        report(progress, i, len(kept), f"init {rec.name}")
        s = seq[i]
        x0, goal = torch.as_tensor(states_l[i][0]).double(), torch.as_tensor(s["goal"]).double()
        init = initialize_motion(x0, torch.as_tensor(s["offsets"]).double(), goal, s["length"],
                                 constants[rec.hand], s["hand"],
                                 goal_heading(x0, goal) if config.init_heading == "goal" else None)
        init_l.append(init.float().numpy())
        frame = CanonicalFrame(torch.tensor(s["yaw"], dtype=torch.float64), torch.as_tensor(s["origin"]))
        around = torch.as_tensor(ball, dtype=torch.float64) + torch.as_tensor(s["goal"])[None]
        deltas, _ = nearest_deltas(frame.points_to_world(around).numpy(), indices[rec.scene])
        goal_bps.append(frame.vectors_to_canonical(torch.as_tensor(deltas, dtype=torch.float64)).float().numpy())
    lengths = np.array([s["length"] for s in seq], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    write_npz(tmp / "sequences.npz", compressed=False,
              offsets=np.stack([s["offsets"] for s in seq]).astype(np.float32),
              rest_joints=np.stack([s["rest"] for s in seq]).astype(np.float32),
              goals=np.stack([s["goal"] for s in seq]).astype(np.float32),
              yaw=np.array([s["yaw"] for s in seq]), origin=np.stack([s["origin"] for s in seq]),
              shapes=np.stack([s["shape"] for s in seq]).astype(np.float32),
              hand_joint=np.array([s["hand"] for s in seq], dtype=np.int64),
              lengths=lengths, starts=starts, goal_bps=np.stack(goal_bps).astype(np.float32),
              xc_right=constants["right"].local_rotmats.numpy().astype(np.float32),
              xc_left=constants["left"].local_rotmats.numpy().astype(np.float32))
    for name, parts in (("states", states_l), ("init", init_l), ("gt_vertices", verts_l)):
        with atomic_path(tmp / f"{name}.npy") as t:
            np.save(t, np.concatenate(parts), allow_pickle=False)
    write_npz(tmp / "body.npz", compressed=False,
              root_orient=np.concatenate([b[0] for b in body_l]).astype(np.float32),
              pose_body=np.concatenate([b[1] for b in body_l]).astype(np.float32),
              trans=np.concatenate([b[2] for b in body_l]).astype(np.float32))
    name_to_i = {r.name: i for i, r in enumerate(kept)}
    splits = {split: {part: [name_to_i[n] for n in names if n in name_to_i]
                      for part, names in parts.items()} for split, parts in source.splits.items()}
    write_json(tmp / "index.json", {
        "format": CACHE_FORMAT, "key": root.name, "data_hash": source.content_hash,
        "config": dataclasses.asdict(config), "source_kind": source.kind,
        "source_root": str(source.root), "scenes_dir": str(source.scenes_dir),
        "body_model": body.name, "names": [r.name for r in kept], "scenes": [r.scene for r in kept],
        "tasks": [r.task for r in kept], "hands": [r.hand for r in kept], "splits": splits,
        "skipped_short": skipped, "constants": {h: c.source for h, c in constants.items()}})
    shutil.rmtree(root, ignore_errors=True)
    os.replace(tmp, root)
    report(progress, len(records), len(records), "motion")


def scene_cloud(scenes_dir: Path, scene_id: str, config: DataConfig, cache: Path
                ) -> tuple[np.ndarray, np.ndarray]:
    """The scene point cloud S (N, 3) float32 metres Y-up world and its labels (N,), cached."""
    from circle_core.scenes import load_scene, sample_labelled_points

    scene_dir = Path(scenes_dir) / scene_id
    key = sha256_json({"scene": _scenes_hash(Path(scenes_dir), {scene_id}), "n": config.scene_points,
                       "seed": config.scene_point_seed})[:16]
    path = cache / "scene_points" / f"{scene_id}-{key}.npz"
    if path.exists():
        z = load_npz(path)
        return z["points"], z["labels"]
    if not scene_dir.is_dir():
        raise InputError(scene_dir, f"scene {scene_id!r} not found (expected <scenes>/{scene_id}/scene.glb)")
    points, labels = sample_labelled_points(load_scene(scene_dir), config.scene_points,
                                            config.scene_point_seed)
    write_npz(path, points=points.astype(np.float32), labels=labels.astype(np.int64))
    return points.astype(np.float32), labels


def _scene_indices(scenes_dir: Path, scene_ids: set[str], config: DataConfig, cache: Path,
                   method: str = "auto") -> dict[str, PointIndex]:
    """One nearest-neighbour index per scene cloud; "grid" where every frame of every sequence is
    queried (the per-cell lists pay off after ~150k queries; a sequence asks ~220k)."""
    return {s: PointIndex(scene_cloud(scenes_dir, s, config, cache)[0], method=method)
            for s in sorted(scene_ids)}


def sequence_queries(ts: TrainingSet, i: int, body, cyl_basis: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Canonical BPS query points of sequence i's initialized motion: body vertices (T, K, 3) and
    cylinder points (T, P, 3)."""
    sl = ts.frame_slice(i)
    init = torch.as_tensor(np.array(ts.init[sl]), dtype=torch.float64)
    verts = init_vertices(body, ts.arrays["shapes"][i], init,
                          torch.as_tensor(ts.arrays["rest_joints"][i], dtype=torch.float64),
                          torch.as_tensor(np.asarray(ts.gt_vertices[sl][0], dtype=np.float32)),
                          torch.as_tensor(body.bps_vertex_ids))
    cyl = cylinder_points(init[:, [0, 2]].numpy(), cyl_basis)
    return verts.numpy().astype(np.float32), cyl


def _to_world(ts: TrainingSet, i: int, points: np.ndarray) -> np.ndarray:
    frame = ts.canonical_frame(i)
    shape = points.shape
    return frame.points_to_world(torch.as_tensor(points.reshape(1, -1, 3), dtype=torch.float64))[0] \
        .numpy().reshape(shape)


def _build_bps(ts: TrainingSet, path: Path, progress) -> None:
    """BPS deltas (F, K + P, 3) float16 of every sequence's initialized motion (canonical axes)."""
    cfg = ts.config.bps
    body = _load_body(ts.body_model, None)
    basis = cylinder_basis(cfg.num_cylinder_points, cfg.cylinder_radius_m, cfg.cylinder_height_m,
                           cfg.basis_seed)
    indices = _scene_indices(ts.scenes_dir, set(ts.scenes), ts.config, ts.root.parent, method="grid")
    n_points = len(body.bps_vertex_ids) + len(basis)
    total = int(ts.arrays["lengths"].sum())
    with atomic_path(path) as tmp:
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float16, shape=(total, n_points, 3))
        for i in range(len(ts)):
            report(progress, i, len(ts), "bps features")
            verts, cyl = sequence_queries(ts, i, body, basis)
            queries = np.concatenate([verts, cyl], axis=1)
            deltas, _ = nearest_deltas(_to_world(ts, i, queries), indices[ts.scenes[i]])
            frame = ts.canonical_frame(i)
            d = frame.vectors_to_canonical(torch.as_tensor(deltas.reshape(1, -1, 3), dtype=torch.float64))
            out[ts.frame_slice(i)] = d.numpy().reshape(deltas.shape).astype(np.float16)
        out.flush()
        del out
    report(progress, len(ts), len(ts), "bps features")


def _build_pointnet2(ts: TrainingSet, sub: Path, train_scenes: list[str], progress) -> None:
    """Train PointNet++ on the training scenes (if not cached), then F_t (F, 256) of every frame."""
    from circle_core.features.pointnet2 import (load_pointnet2,
                                                pointnet2_frame_features, save_pointnet2,
                                                scene_point_features, train_pointnet2)
    from circle_core.scenes import load_scene, sample_labelled_points

    cfg = ts.config
    sub.mkdir(parents=True, exist_ok=True)
    model_path = sub / "model.pt"
    device = "cuda" if torch.cuda.is_available() else "cpu"
    if model_path.exists():
        model, _ = load_pointnet2(model_path, device)
    else:
        clouds = []
        for s in train_scenes:
            scene = load_scene(ts.scenes_dir / s)
            clouds.append(sample_labelled_points(scene, cfg.pointnet2.train_points_per_scene,
                                                 cfg.pointnet2.seed))
        model, summary = train_pointnet2(clouds, cfg.pointnet2, device,
                                         progress=lambda d, t, l: report(progress, d, t, l))
        save_pointnet2(model_path, model, {"scenes": train_scenes, **summary,
                                           "note": "trained on the studio scenes' labelled point "
                                                   "clouds (S3DIS weights are not obtainable here)"})
    body = _load_body(ts.body_model, None)
    basis = cylinder_basis(cfg.bps.num_cylinder_points, cfg.bps.cylinder_radius_m,
                           cfg.bps.cylinder_height_m, cfg.bps.basis_seed)
    per_scene = {}
    for s in sorted(set(ts.scenes)):
        points, _ = scene_cloud(ts.scenes_dir, s, cfg, ts.root.parent)
        feats_path = sub / f"scene-{s}.npy"
        if feats_path.exists():
            feats = np.load(feats_path, allow_pickle=False)
        else:
            feats, _ = scene_point_features(model, points, seed=cfg.pointnet2.seed)
            with atomic_path(feats_path) as tmp:
                np.save(tmp, feats, allow_pickle=False)
        per_scene[s] = (PointIndex(points, method="grid"), feats)
    total = int(ts.arrays["lengths"].sum())
    out = np.zeros((total, 256), dtype=np.float32)
    for i in range(len(ts)):
        report(progress, i, len(ts), "pointnet2 features")
        index, feats = per_scene[ts.scenes[i]]
        verts, cyl = sequence_queries(ts, i, body, basis)
        verts_w = _to_world(ts, i, verts)
        _, cyl_nn = nearest_deltas(_to_world(ts, i, cyl), index)
        out[ts.frame_slice(i)] = pointnet2_frame_features(verts_w, cyl_nn, index, feats)
    with atomic_path(sub / "frames.npy") as tmp:
        np.save(tmp, out, allow_pickle=False)


__all__ = ["SequenceRecord", "Source", "read_dataset_source", "read_studio_source", "open_source",
           "TrainingSet", "build_training_set", "load_training_set", "training_set_key",
           "default_cache_dir", "scene_cloud", "sequence_queries", "init_vertices", "HANDS"]
