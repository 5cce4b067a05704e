"""Scenes: the nine built-in rooms, regions.json validation, GLB/OBJ storage, point sampling and
floor navigation."""

from __future__ import annotations

import copy
import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import shapely
import trimesh

from circle_core.errors import NavigationError, SceneError, SchemaError
from circle_core.scenes import (LABEL_IDS, SCENE_IDS, SEMANTIC_LABELS, GridConfig,
                                build_all_scenes, build_occupancy_grid, build_scene, load_regions,
                                load_scene, nearest_free, sample_labelled_points, save_scene,
                                shortest_path)
from circle_core.scenes.navigation import _obstacle_footprint, path_length_m, segment_is_clear
from circle_core.scenes.regions import GOAL_KINDS, parse_regions
from circle_core.scenes.scene import winding_number

GRID = GridConfig()


@pytest.fixture(scope="module")
def scenes():
    return {sid: build_scene(sid) for sid in SCENE_IDS}


@pytest.fixture(scope="module")
def scenes_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("scenes")
    build_all_scenes(out, seed=0)
    return out


@pytest.fixture(scope="module")
def grids(scenes):
    return {sid: build_occupancy_grid(sc, GRID) for sid, sc in scenes.items()}


# --------------------------------------------------------------------------- catalog


def test_every_scene_has_eight_labelled_furniture_pieces(scenes):
    for sid, sc in scenes.items():
        furniture = [n for n, o in sc.objects.items() if o.label not in ("floor", "wall", "other")]
        assert len(furniture) >= 8, (sid, furniture)
        assert all(o.label in LABEL_IDS for o in sc.objects.values())
        assert {o.label for o in sc.objects.values()} >= {"floor", "wall"}


def test_task_count_matches_paper_and_media_room_is_largest(scenes):
    counts = {sid: len(sc.regions.tasks) for sid, sc in scenes.items()}
    assert sum(counts.values()) >= 120
    assert max(counts, key=counts.get) == "media_room"
    for sc in scenes.values():
        ids = [t.task_id for t in sc.regions.tasks]
        assert len(set(ids)) == len(ids)
        assert all(t.startswith(sc.scene_id + ".") for t in ids)
        assert all(g.kind in GOAL_KINDS for g in sc.regions.goal_regions)


def test_rooms_are_metric_y_up_with_floor_at_zero(scenes):
    for sid, sc in scenes.items():
        lo, hi = sc.bounds
        floor = sc.objects["floor"].mesh
        assert floor.bounds[1][1] == pytest.approx(0.0)
        assert -0.11 < lo[1] < 0.0 and 2.0 < hi[1] <= 2.7, sid
        width, depth = hi[0] - lo[0], hi[2] - lo[2]
        assert 3.0 <= width <= 6.8 and 2.4 <= depth <= 6.8, (sid, width, depth)
        # furniture stands on the floor or is wall-mounted, never below it
        for name in sc.furniture():
            assert sc.objects[name].mesh.bounds[0][1] >= -1e-9, (sid, name)


def test_every_object_is_watertight(scenes):
    for sid, sc in scenes.items():
        for name, o in sc.objects.items():
            assert o.mesh.is_watertight and o.mesh.volume > 0, (sid, name)


@pytest.mark.parametrize("seed", [0, 3])
def test_furniture_never_interpenetrates(seed):
    # only rugs may overlap (feet stand in their 1 cm); a seeded jitter must not collide pieces
    for sid in SCENE_IDS:
        sc = build_scene(sid, seed)
        for a, b in itertools.combinations(sc.object_names, 2):
            if "rug" in (a, b) or "bath_mat" in (a, b):
                continue
            ma, mb = sc.objects[a].mesh, sc.objects[b].mesh
            lo = np.maximum(ma.bounds[0], mb.bounds[0])
            hi = np.minimum(ma.bounds[1], mb.bounds[1])
            if np.all(hi - lo > 1e-4):
                vol = trimesh.boolean.intersection([ma, mb], engine="manifold").volume
                assert vol < 1e-6, (seed, sid, a, b, vol)


def test_open_interiors_are_outside_geometry_closed_bodies_inside(scenes):
    kitchen = scenes["kitchen"]
    # closed: the stove body; open: the middle of the open base cabinet's lower compartment
    stove = kitchen.objects["stove"].mesh
    open_base = kitchen.regions.goal("g2")  # counter_open level0
    assert kitchen.contains(stove.bounds.mean(axis=0)[None])[0]
    assert not kitchen.contains(np.asarray(open_base.center)[None])[0]
    bedroom = scenes["bedroom"]
    wardrobe = bedroom.objects["wardrobe"].mesh
    assert not bedroom.contains(wardrobe.bounds.mean(axis=0)[None])[0]  # hollow, doors open


def test_start_regions_are_on_connected_navigable_floor(scenes, grids):
    rng = np.random.default_rng(0)
    for sid, sc in scenes.items():
        g = grids[sid]
        comps = set()
        for r in sc.regions.start_regions:
            p = rng.uniform(r.lo, r.hi, (100, 3))[:, [0, 2]]
            assert g.is_navigable(p).all(), (sid, r.id)
            comps |= set(g.component_of(p).tolist())
        assert len(comps) == 1, (sid, comps)


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    a = build_all_scenes(tmp_path / "a", seed=0)
    b = build_all_scenes(tmp_path / "b", seed=0)
    c = build_all_scenes(tmp_path / "c", seed=1, scene_ids=["bedroom"])
    for da, db in zip(a, b):
        for f in ("scene.glb", "regions.json"):
            assert (da / f).read_bytes() == (db / f).read_bytes(), (da.name, f)
    assert (c[0] / "scene.glb").read_bytes() != (tmp_path / "a" / "bedroom" / "scene.glb").read_bytes()
    assert [p.name for p in a] == list(SCENE_IDS)


def test_build_all_reports_progress_and_rejects_unknown(tmp_path):
    calls = []
    build_all_scenes(tmp_path, scene_ids=["bathroom"], progress=lambda d, t, l: calls.append((d, t)))
    assert calls[0] == (0, 1) and calls[-1] == (1, 1)
    with pytest.raises(KeyError):
        build_scene("garage")
    with pytest.raises(KeyError):
        build_all_scenes(tmp_path, scene_ids=["garage"])


# --------------------------------------------------------------------------- storage


def test_glb_round_trip_keeps_objects_labels_geometry_and_regions(scenes, scenes_dir):
    for sid in SCENE_IDS:
        built, loaded = scenes[sid], load_scene(scenes_dir / sid)
        assert loaded.scene_id == sid and loaded.path == scenes_dir / sid
        assert list(loaded.objects) == list(built.objects)  # same names, same order
        for name, o in built.objects.items():
            lo = loaded.objects[name]
            assert lo.label == o.label
            assert lo.mesh.is_watertight
            np.testing.assert_allclose(lo.mesh.bounds, o.mesh.bounds, atol=1e-6)
            assert lo.mesh.volume == pytest.approx(o.mesh.volume, rel=1e-5)
        assert loaded.regions.to_json() == built.regions.to_json()
        assert len(loaded.mesh.faces) == len(built.mesh.faces)


def test_glb_has_one_named_node_per_object(scenes_dir):
    s = trimesh.load(scenes_dir / "kitchen" / "scene.glb", force="scene")
    names = sorted(str(n) for n in s.graph.nodes_geometry)
    regions = json.loads((scenes_dir / "kitchen" / "regions.json").read_text())
    assert names == sorted(o["name"] for o in regions["objects"])


def _user_scene(dirpath: Path, mesh_file: str, regions_objects, tasks=None) -> Path:
    dirpath.mkdir(parents=True, exist_ok=True)
    floor = trimesh.creation.box((4, 0.1, 4), trimesh.transformations.translation_matrix((0, -0.05, 0)))
    crate = trimesh.creation.box((0.5, 0.5, 0.5), trimesh.transformations.translation_matrix((1, 0.25, 1)))
    sc = trimesh.Scene()
    sc.add_geometry(floor, node_name="floor_slab", geom_name="floor_slab")
    sc.add_geometry(crate, node_name="crate", geom_name="crate")
    sc.export(dirpath / mesh_file)
    regions = {
        "format": "circle.regions/1", "scene_id": "user_room", "units": "m", "up": "y",
        "objects": regions_objects,
        "start_regions": [{"id": "a", "center": [-1, 0, -1], "size": [0.4, 0.4]}],
        "goal_regions": [{"id": "b", "center": [1, 0.7, 1], "size": [0.2, 0.1, 0.2], "kind": "on_furniture"}],
        "tasks": tasks or [{"task_id": "user_room.0", "start": "a", "goal": "b"}],
    }
    (dirpath / "regions.json").write_text(json.dumps(regions))
    return dirpath


@pytest.mark.parametrize("mesh_file", ["room.glb", "scene.obj"])
def test_user_scene_loads_and_unlisted_objects_are_other(tmp_path, mesh_file):
    d = _user_scene(tmp_path / "u", mesh_file, [{"name": "floor_slab", "label": "floor"}])
    sc = load_scene(d)
    assert sc.scene_id == "user_room"
    assert sc.objects["floor_slab"].label == "floor"
    assert sc.objects["crate"].label == "other"
    assert sc.contains(np.array([[1.0, 0.25, 1.0]]))[0]
    assert not sc.contains(np.array([[0.0, 0.25, 0.0]]))[0]


def test_regions_object_missing_from_mesh_is_a_schema_error(tmp_path):
    d = _user_scene(tmp_path / "u", "scene.glb", [{"name": "floor_slab", "label": "floor"},
                                                  {"name": "sofa_9", "label": "sofa"}])
    with pytest.raises(SchemaError) as e:
        load_scene(d)
    assert e.value.where == "field objects[1].name" and "sofa_9" in e.value.message


def test_unreadable_or_empty_scene_file_raises_scene_error_naming_it(tmp_path):
    d = _user_scene(tmp_path / "u", "scene.glb", [])
    (d / "scene.glb").write_bytes(b"")
    with pytest.raises(SceneError) as e:
        load_scene(d)
    assert e.value.path == d / "scene.glb" and "empty" in e.value.message
    (d / "scene.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage-not-a-real-file")
    with pytest.raises(SceneError) as e:
        load_scene(d)
    assert e.value.path == d / "scene.glb"
    (d / "scene.glb").unlink()
    with pytest.raises(SceneError):
        load_scene(d)  # no mesh file at all
    with pytest.raises(SceneError):
        load_scene(tmp_path / "does_not_exist")


def test_missing_regions_json_is_a_schema_error(tmp_path):
    d = _user_scene(tmp_path / "u", "scene.glb", [])
    (d / "regions.json").unlink()
    with pytest.raises(SchemaError) as e:
        load_scene(d)
    assert e.value.path == d / "regions.json"


def test_save_scene_writes_current_labels(tmp_path, scenes):
    sc = build_scene("bathroom")
    out = save_scene(sc, tmp_path / "bath")
    regions = load_regions(out / "regions.json")
    assert regions.objects == {n: o.label for n, o in sc.objects.items()}


# --------------------------------------------------------------------------- regions.json


@pytest.fixture(scope="module")
def valid_regions(scenes):
    return scenes["media_room"].regions.to_json()


def _mutated(valid, fn):
    obj = copy.deepcopy(valid)
    fn(obj)
    return obj


@pytest.mark.parametrize("mutate, where, words", [
    (lambda o: o["tasks"][3].pop("goal"), "field tasks[3].goal", "missing"),
    (lambda o: o["tasks"][3].update(goal="g99"), "field tasks[3].goal", "g99"),
    (lambda o: o["tasks"][2].update(start=7), "field tasks[2].start", "a string"),
    (lambda o: o["goal_regions"][1].update(center=[0, "high", 1]), "field goal_regions[1].center", "3 numbers"),
    (lambda o: o["goal_regions"][1].update(center=[0, float("nan"), 1]), "field goal_regions[1].center", "finite"),
    (lambda o: o["start_regions"][0].update(size=[0.4, float("inf")]), "field start_regions[0].size", "finite"),
    (lambda o: o["start_regions"][0].update(size=[0.4, -1]), "field start_regions[0].size", ">= 0"),
    (lambda o: o["start_regions"][0].update(heading_deg=[90, -90]), "field start_regions[0].heading_deg", "lo <= hi"),
    (lambda o: o["goal_regions"][0].update(kind="in_the_fridge"), "field goal_regions[0].kind", "in_the_fridge"),
    (lambda o: o["goal_regions"][2].update(id="g0"), "field goal_regions[2].id", "unique"),
    (lambda o: o["objects"][4].update(label="spaceship"), "field objects[4].label", "spaceship"),
    (lambda o: o.update(format="circle.regions/2"), "field format", "circle.regions/1"),
    (lambda o: o.update(units="cm"), "field units", "'m'"),
    (lambda o: o.pop("start_regions"), "field start_regions", "missing"),
    (lambda o: o.update(tasks=[]), "field tasks", "non-empty"),
    (lambda o: o["tasks"].__setitem__(1, ["s0", "g0"]), "field tasks[1]", "an object"),
    (lambda o: o["goal_regions"][0].update(size=[0.1, 0.1, True]), "field goal_regions[0].size", "3 numbers"),
])
def test_malformed_regions_raise_schema_error_naming_the_field(tmp_path, valid_regions, mutate, where, words):
    bad = _mutated(valid_regions, mutate)
    path = tmp_path / "regions.json"
    path.write_text(json.dumps(bad))  # NaN/Infinity are written as JSON's non-standard literals
    with pytest.raises(SchemaError) as e:
        load_regions(path)
    assert e.value.where == where
    assert words in e.value.message
    assert e.value.path == path and str(path) in str(e.value)


def test_invalid_json_names_the_line(tmp_path):
    path = tmp_path / "regions.json"
    path.write_text('{\n "format": "circle.regions/1",\n "scene_id": oops\n}')
    with pytest.raises(SchemaError) as e:
        load_regions(path)
    assert e.value.where.startswith("line 3")


def test_valid_regions_parse_and_round_trip(valid_regions):
    r = parse_regions(valid_regions, "x.json")
    assert r.to_json() == valid_regions
    assert r.goal("g0").kind == valid_regions["goal_regions"][0]["kind"]
    np.testing.assert_allclose(r.goal("g0").hi - r.goal("g0").lo, valid_regions["goal_regions"][0]["size"])


# --------------------------------------------------------------------------- geometry queries


def test_labelled_points_cover_all_labels_and_lie_on_surfaces(scenes):
    sc = scenes["kitchen"]
    pts, labels = sample_labelled_points(sc, 20000, seed=0)
    assert pts.shape == (20000, 3) and pts.dtype == np.float32
    assert labels.shape == (20000,) and labels.dtype == np.int64
    assert set(labels.tolist()) == {LABEL_IDS[o.label] for o in sc.objects.values()}
    assert sc.surface_distance(pts[::50].astype(np.float64)).max() < 1e-4
    # a point's label is the label of the object whose surface it lies on
    for name in ("fridge", "stove"):
        m = sc.objects[name].mesh
        _, d, _ = trimesh.proximity.closest_point(m, pts[labels == LABEL_IDS[name]][:50].astype(float))
        assert d.max() < 1e-4
    p2, l2 = sample_labelled_points(sc, 20000, seed=0)
    p3, _ = sample_labelled_points(sc, 20000, seed=1)
    assert np.array_equal(pts, p2) and np.array_equal(labels, l2)
    assert not np.array_equal(pts, p3)


def test_labelled_points_small_budget_still_has_every_object(scenes):
    sc = scenes["media_room"]
    pts, labels = sample_labelled_points(sc, len(sc.objects), seed=0)
    assert len(pts) == len(sc.objects)
    assert set(labels.tolist()) == {LABEL_IDS[o.label] for o in sc.objects.values()}
    assert SEMANTIC_LABELS[0] == "other" and LABEL_IDS["wall"] == SEMANTIC_LABELS.index("wall")


def test_winding_number_agrees_with_ray_contains_and_handles_open_meshes():
    rng = np.random.default_rng(0)
    closed = trimesh.creation.box((1, 0.6, 0.8))
    pts = rng.uniform(-0.7, 0.7, (2000, 3))
    wn = winding_number(closed, pts)
    assert np.array_equal(wn > 0.5, closed.contains(pts))
    assert np.allclose(wn, np.round(wn), atol=1e-6)  # exactly 0 or 1 for a closed surface
    # remove a cube's top: its centre still counts as inside (5 of 6 faces' solid angle)
    open_top = trimesh.creation.box((1, 1, 1))
    open_top.update_faces(open_top.face_normals[:, 1] < 0.9)
    assert not open_top.is_watertight
    assert winding_number(open_top, np.zeros((1, 3)))[0] == pytest.approx(5 / 6, abs=0.05)


# --------------------------------------------------------------------------- navigation


def _cells_in(g, bounds):
    """Occupied flags of the grid cells whose centres lie inside an object's x-z bounds."""
    c = g.center_of(np.argwhere(np.ones(g.shape, dtype=bool)))
    inside = np.all((c >= bounds[0][[0, 2]]) & (c <= bounds[1][[0, 2]]), axis=1)
    return g.occupied.reshape(-1)[inside]


def test_grid_marks_thin_panels_and_table_tops_but_not_rugs(scenes, grids):
    g = grids["bathroom"]
    rack = _cells_in(g, scenes["bathroom"].objects["towel_rack"].mesh.bounds)  # 0.9-1.3 m, 10 cm deep
    assert len(rack) > 0 and rack.mean() > 0.3
    mat = _cells_in(g, scenes["bathroom"].objects["bath_mat"].mesh.bounds)  # 1 cm: stepped over
    assert len(mat) > 50 and not mat.any()
    gd = grids["dining_room"]
    top = _cells_in(gd, scenes["dining_room"].objects["dining_table"].mesh.bounds)
    assert top.all()  # the whole table top, though only its legs touch the floor


def test_navigable_cells_keep_a_body_radius_from_obstacles(scenes, grids):
    for sid in ("living_room", "kitchen"):
        g = grids[sid]
        foot = _obstacle_footprint(scenes[sid], GRID)
        cells = g.navigable_cells[:: max(1, len(g.navigable_cells) // 400)]
        # the corners of a navigable cell are its farthest points from its centre
        corners = (g.center_of(cells)[:, None, :] + np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]])
                   * g.resolution_m / 2).reshape(-1, 2)
        d = shapely.distance(foot, shapely.points(corners))
        assert d.min() >= GRID.body_radius_m - 1e-9, sid


def _dense(path: np.ndarray, step: float = 0.002) -> np.ndarray:
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        out.append(a + np.linspace(0, 1, n)[1:, None] * (b - a))
    return np.concatenate(out)


def test_paths_between_free_points_never_enter_blocked_cells(scenes, grids):
    rng = np.random.default_rng(1)
    for sid in ("media_room", "dining_room", "bedroom", "clothes_closet"):
        g = grids[sid]
        foot = _obstacle_footprint(scenes[sid], GRID)
        main = np.bincount(g.components[g.navigable]).argmax()
        cells = np.argwhere(g.components == main)
        for _ in range(6):
            a, b = g.center_of(cells[rng.choice(len(cells), 2, replace=False)])
            path = shortest_path(g, a, b)
            assert np.allclose(path[0], a) and np.allclose(path[-1], b)
            dense = _dense(path)
            assert g.is_navigable(dense).all(), sid
            assert shapely.distance(foot, shapely.points(dense)).min() >= GRID.body_radius_m - 1e-9
            assert path_length_m(path) >= np.linalg.norm(b - a) - 1e-9


def test_path_goes_around_an_obstacle_in_the_way(scenes, grids):
    g = grids["dining_room"]
    a, b = np.array([0.0, -1.2]), np.array([0.0, 1.4])  # the table is in between
    assert not segment_is_clear(g, a, b)
    path = shortest_path(g, a, b)
    assert len(path) > 2 and path_length_m(path) > np.linalg.norm(b - a) + 0.3
    assert g.is_navigable(_dense(path)).all()


def test_nearest_free_and_path_errors(grids):
    g = grids["kitchen"]
    inside_island = np.array([0.0, 0.35])
    assert not g.is_navigable(inside_island[None])[0]
    snapped = nearest_free(g, inside_island)
    assert g.is_navigable(snapped[None])[0]
    assert np.linalg.norm(snapped - inside_island) < 1.2
    free = g.center_of(g.navigable_cells[:1])[0]
    assert np.array_equal(nearest_free(g, free), free)
    with pytest.raises(NavigationError):
        shortest_path(g, inside_island, snapped)
    # two navigable cells in different components have no path
    comps = [np.argwhere(g.components == k)[0] for k in range(1, g.components.max() + 1)]
    if len(comps) > 1:
        with pytest.raises(NavigationError):
            shortest_path(g, g.center_of(comps[0][None])[0], g.center_of(comps[1][None])[0])
