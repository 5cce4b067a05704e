"""The Scene: named, labelled object meshes plus their regions, and their GLB/OBJ storage.

On disk a scene is a folder ``<scene_id>/`` holding ``scene.glb`` (one node per object, the node
named after the object; glTF is Y-up metres, which is our world frame) and ``regions.json`` (see
``regions.py``; it maps object names to semantic labels). A user's own scene may be any single
``.glb`` / ``.gltf`` / ``.obj`` in the folder plus a regions.json they wrote; objects the
regions file does not list get label ``"other"``.

Geometric queries used by preparation live here too: ``Scene.contains`` (is a point inside any
object's volume) and ``Scene.surface_distance``; and ``sample_labelled_points`` for training a
point-cloud segmenter on the scenes.
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import NamedTuple

import numpy as np
import trimesh

from circle_core.atomic import write_bytes
from circle_core.errors import SceneError, SchemaError
from circle_core.scenes.regions import LABEL_IDS, Regions, load_regions, write_regions

MESH_NAMES = ("scene.glb", "scene.gltf", "scene.obj")
MESH_SUFFIXES = (".glb", ".gltf", ".obj")
REGIONS_NAME = "regions.json"

# RGBA per label for the saved meshes (renderers and viewers); unknown labels get grey.
LABEL_COLORS: dict[str, tuple[int, int, int, int]] = {
    "floor": (190, 180, 165, 255), "wall": (235, 232, 225, 255), "table": (150, 105, 60, 255),
    "chair": (120, 80, 45, 255), "shelf": (170, 130, 90, 255), "cabinet": (200, 190, 170, 255),
    "bed": (90, 110, 160, 255), "sofa": (110, 130, 100, 255), "toilet": (245, 245, 245, 255),
    "sink": (230, 235, 240, 255), "counter": (120, 120, 125, 255), "wardrobe": (160, 120, 85, 255),
    "washer": (240, 240, 240, 255), "dryer": (225, 225, 230, 255), "tv": (20, 20, 25, 255),
    "tv_stand": (80, 60, 45, 255), "bathtub": (250, 250, 250, 255),
    "nightstand": (140, 100, 70, 255), "desk": (160, 115, 70, 255), "fridge": (210, 215, 220, 255),
    "stove": (60, 60, 60, 255), "rack": (100, 100, 105, 255), "basket": (180, 150, 100, 255),
    "plant": (60, 130, 60, 255), "lamp": (230, 210, 150, 255), "bench": (130, 90, 60, 255),
    "speaker": (40, 40, 40, 255), "appliance": (190, 190, 195, 255),
}
_GREY = (150, 150, 150, 255)

# Above this many faces per query chunk the winding-number fallback is chunked (memory bound).
_WINDING_CHUNK = 2_000_000


class SceneObject(NamedTuple):
    """One object: its mesh (metres, Y-up world) and semantic label."""

    mesh: trimesh.Trimesh
    label: str


@dataclass
class Scene:
    """A furnished scene: objects by name, their regions, and where it was loaded from.

    ``mesh`` is all objects concatenated (metres, Y-up world, floor at y = 0); ``face_object``
    gives, per face of ``mesh``, the index of its object in ``object_names``.
    """

    scene_id: str
    objects: dict[str, SceneObject]
    regions: Regions
    path: Path | None = None
    cache: dict = field(default_factory=dict, repr=False, compare=False)  # derived data (grids)

    @property
    def object_names(self) -> list[str]:
        return list(self.objects)

    @cached_property
    def mesh(self) -> trimesh.Trimesh:
        return trimesh.util.concatenate([o.mesh for o in self.objects.values()])

    @cached_property
    def face_object(self) -> np.ndarray:
        """(F,) int index into ``object_names`` for each face of ``mesh``."""
        counts = [len(o.mesh.faces) for o in self.objects.values()]
        return np.repeat(np.arange(len(counts)), counts)

    def labels(self) -> set[str]:
        return {o.label for o in self.objects.values()}

    def furniture(self) -> list[str]:
        """Names of objects that are not floor or wall."""
        return [n for n, o in self.objects.items() if o.label not in ("floor", "wall")]

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounds of all geometry, metres."""
        return self.mesh.bounds

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Which points lie inside some object's volume.

        points: (N, 3) metres, Y-up world. Returns (N,) bool.
        Watertight objects use trimesh's ray-parity ``contains``; open (non-watertight) objects,
        common in user scenes, use the generalized winding number (> 0.5), because ray parity is
        undefined on an open surface.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        inside = np.zeros(len(points), dtype=bool)
        for obj in self.objects.values():
            lo, hi = obj.mesh.bounds
            cand = np.flatnonzero(~inside & np.all((points >= lo) & (points <= hi), axis=1))
            if len(cand) == 0:
                continue
            if obj.mesh.is_watertight:
                inside[cand] = obj.mesh.contains(points[cand])
            else:
                inside[cand] = winding_number(obj.mesh, points[cand]) > 0.5
        return inside

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) metres from each point (N, 3) to the nearest scene surface."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        _, dist, _ = trimesh.proximity.closest_point(self.mesh, points)
        return dist


def winding_number(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Generalized winding number of ``mesh`` at ``points`` (Jacobson et al. 2013).

    points: (N, 3). Returns (N,) float: ~1 inside a closed surface, ~0 outside, in between for
    open surfaces. Sum of signed solid angles (Van Oosterom-Strackee) over faces / 4 pi.
    """
    tri = mesh.triangles  # (F, 3, 3)
    out = np.zeros(len(points))
    step = max(1, _WINDING_CHUNK // max(1, len(tri)))
    for s in range(0, len(points), step):
        p = points[s:s + step]
        v = tri[None, :, :, :] - p[:, None, None, :]  # (n, F, 3, 3)
        ln = np.linalg.norm(v, axis=-1)  # (n, F, 3)
        a, b, c = v[..., 0, :], v[..., 1, :], v[..., 2, :]
        det = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        la, lb, lc = ln[..., 0], ln[..., 1], ln[..., 2]
        den = (la * lb * lc + np.einsum("nfi,nfi->nf", a, b) * lc
               + np.einsum("nfi,nfi->nf", b, c) * la + np.einsum("nfi,nfi->nf", c, a) * lb)
        out[s:s + step] = 2.0 * np.arctan2(det, den).sum(axis=1) / (4.0 * np.pi)
    return out


def sample_labelled_points(scene: Scene, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``n`` points on the scene surfaces with their semantic label ids.

    Points are spread over objects by surface area, with at least one point per object so every
    label present in the scene appears. Deterministic given ``seed``.
    Returns points (n, 3) float32 metres, Y-up world, and labels (n,) int64 ids into
    ``SEMANTIC_LABELS``.
    """
    names = scene.object_names
    if n < len(names):
        raise ValueError(f"n must be >= the number of objects ({len(names)}), got {n}")
    areas = np.array([scene.objects[k].mesh.area for k in names], dtype=np.float64)
    counts = _allocate(n, areas)
    pts, labs = [], []
    for k, name, cnt in zip(range(len(names)), names, counts):
        obj = scene.objects[name]
        sub_seed = (seed * 1_000_003 + zlib.crc32(name.encode())) % (2**32)
        p, _ = trimesh.sample.sample_surface(obj.mesh, int(cnt), seed=sub_seed)
        pts.append(np.asarray(p, dtype=np.float32))
        labs.append(np.full(int(cnt), LABEL_IDS.get(obj.label, 0), dtype=np.int64))
    return np.concatenate(pts), np.concatenate(labs)


def _allocate(n: int, weights: np.ndarray) -> np.ndarray:
    """Split ``n`` into integer counts proportional to ``weights``, each >= 1 (largest remainder)."""
    m = len(weights)
    share = (n - m) * weights / weights.sum()
    counts = np.floor(share).astype(np.int64)
    rest = (n - m) - counts.sum()
    counts[np.argsort(-(share - counts), kind="stable")[:rest]] += 1
    return counts + 1


# ---------------------------------------------------------------------------------------------
# storage


def scene_to_glb(scene: Scene) -> bytes:
    """Encode the scene's objects as GLB bytes: one node and one mesh per object, named."""
    out = trimesh.Scene()
    for name, obj in scene.objects.items():
        m = obj.mesh.copy()
        m.visual = trimesh.visual.ColorVisuals(
            m, vertex_colors=np.tile(LABEL_COLORS.get(obj.label, _GREY), (len(m.vertices), 1)))
        out.add_geometry(m, node_name=name, geom_name=name)
    return out.export(file_type="glb")


def save_scene(scene: Scene, out_dir: str | Path) -> Path:
    """Write ``<out_dir>/scene.glb`` and ``<out_dir>/regions.json`` atomically; returns out_dir.

    The regions' object list is rewritten from the scene's objects so the labels always match.
    """
    out_dir = Path(out_dir)
    regions = dataclasses.replace(scene.regions,
                                  objects={n: o.label for n, o in scene.objects.items()})
    write_bytes(out_dir / "scene.glb", scene_to_glb(scene))
    write_regions(out_dir / REGIONS_NAME, regions)
    return out_dir


def find_scene_mesh(scene_dir: str | Path) -> Path:
    """The mesh file of a scene folder: scene.glb/.gltf/.obj, else the only .glb/.gltf/.obj there."""
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise SceneError(scene_dir, "not a scene folder (expected a folder with scene.glb and "
                                    "regions.json)")
    for name in MESH_NAMES:
        if (scene_dir / name).is_file():
            return scene_dir / name
    found = sorted(p for p in scene_dir.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if len(found) != 1:
        raise SceneError(scene_dir, f"expected scene.glb (or exactly one .glb/.gltf/.obj file), "
                                    f"found {len(found)}: {[p.name for p in found][:5]}")
    return found[0]


def load_meshes(mesh_path: str | Path) -> dict[str, trimesh.Trimesh]:
    """Load a GLB/GLTF/OBJ as ``{object name: mesh in world coordinates}``.

    GLB/GLTF: one entry per node holding a triangle mesh (node transforms applied), named after
    the node. OBJ: one entry per ``o``/``g`` object. Raises SceneError naming the file when it
    cannot be read or holds no triangles.
    """
    mesh_path = Path(mesh_path)
    suffix = mesh_path.suffix.lower()
    try:
        if mesh_path.stat().st_size == 0:
            raise SceneError(mesh_path, "file is empty (expected a GLB/GLTF/OBJ mesh)")
        if suffix == ".obj":
            loaded = trimesh.load(mesh_path, force="scene", split_objects=True,
                                  group_material=False)
        else:
            loaded = trimesh.load(mesh_path, force="scene")
    except SceneError:
        raise
    except Exception as e:  # trimesh raises many types on corrupt input
        raise SceneError(mesh_path, f"cannot read mesh ({type(e).__name__}: {e})") from None
    meshes: dict[str, trimesh.Trimesh] = {}
    for node in loaded.graph.nodes_geometry:
        transform, geom_name = loaded.graph[node]
        geom = loaded.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        m = geom.copy()
        m.apply_transform(transform)
        name = str(node)
        k = 1
        while name in meshes:  # glTF allows duplicate node names
            name = f"{node}.{k}"
            k += 1
        meshes[name] = m
    if not meshes:
        raise SceneError(mesh_path, "holds no triangle meshes (expected at least one object)")
    bad = [n for n, m in meshes.items() if not np.all(np.isfinite(m.vertices))]
    if bad:
        raise SceneError(mesh_path, f"object {bad[0]!r} has non-finite vertex coordinates")
    return meshes


def load_scene(scene_dir: str | Path) -> Scene:
    """Load ``<scene_dir>/scene.glb`` (or a user's GLB/OBJ) and its regions.json.

    Objects not listed in regions.json get label "other"; an object listed there but missing from
    the mesh raises SchemaError naming that field.
    """
    scene_dir = Path(scene_dir)
    mesh_path = find_scene_mesh(scene_dir)
    regions_path = scene_dir / REGIONS_NAME
    regions = load_regions(regions_path)
    meshes = load_meshes(mesh_path)
    for i, name in enumerate(regions.objects):
        if name not in meshes:
            raise SchemaError(regions_path, f"names object {name!r}, which {mesh_path.name} does "
                                            f"not have (it has {len(meshes)} objects, e.g. "
                                            f"{list(meshes)[:4]})", where=f"field objects[{i}].name")
    # canonical order: as regions.json lists them (the order they were built in), then the rest
    order = [n for n in regions.objects] + [n for n in meshes if n not in regions.objects]
    objects = {n: SceneObject(meshes[n], regions.objects.get(n, "other")) for n in order}
    return Scene(regions.scene_id, objects, regions, path=scene_dir)

