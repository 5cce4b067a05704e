"""Preparation: sampling sequences, rejecting unreachable goals, sorting, plan.json."""

from __future__ import annotations

import dataclasses
import json
import random
import shutil

import numpy as np
import pytest
import trimesh

from circle_core.errors import ConfigError, SceneError, SchemaError
from circle_core.prepare import (KNEELING, PLAN_FORMAT, STANDING, PrepareConfig, ReachModel,
                                 SequenceSpec, TransitionCosts, is_goal_reachable, prepare_plan,
                                 read_plan, sort_sequences, transition_overhead, write_plan)
from circle_core.scenes import SCENE_IDS, build_all_scenes, load_scene
from circle_core.scenes.navigation import occupancy_grid

REACH = ReachModel()


@pytest.fixture(scope="module")
def scenes_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("scenes")
    build_all_scenes(out, seed=0)
    return out


@pytest.fixture(scope="module")
def scenes(scenes_dir):
    return {sid: load_scene(scenes_dir / sid) for sid in SCENE_IDS}


@pytest.fixture(scope="module")
def plan(scenes_dir):
    return prepare_plan(scenes_dir, PrepareConfig(sequences_per_task=2, seed=0))


# --------------------------------------------------------------------------- the plan


def test_plan_covers_every_task(plan, scenes):
    n_tasks = sum(len(sc.regions.tasks) for sc in scenes.values())
    assert n_tasks >= 120
    assert plan.unfilled == {}
    assert len(plan.sequences) == 2 * n_tasks
    ids = [s.sequence_id for s in plan.sequences]
    assert len(set(ids)) == len(ids)
    assert plan.summary()["tasks"] == n_tasks and plan.summary()["scenes"] == len(SCENE_IDS)


def test_every_sampled_goal_is_outside_geometry_and_reachable(plan, scenes):
    for s in plan.sequences:
        sc = scenes[s.scene]
        task = next(t for t in sc.regions.tasks if t.task_id == s.task_id)
        gr, sr = sc.regions.goal(task.goal), sc.regions.start(task.start)
        goal = np.asarray(s.goal)
        assert np.all(goal >= gr.lo - 5e-4) and np.all(goal <= gr.hi + 5e-4), s.sequence_id
        assert np.all(np.asarray(s.start) >= sr.lo - 5e-4) and np.all(np.asarray(s.start) <= sr.hi + 5e-4)
        assert s.start[1] == pytest.approx(0.0)
        assert -180.0 <= s.start_heading_deg < 180.0
        assert not sc.contains(goal[None])[0], s.sequence_id
        assert sc.surface_distance(goal[None])[0] >= REACH.min_clearance_m - 1e-3
        ok, reason = is_goal_reachable(goal, sc, REACH)
        assert ok and reason == s.posture, (s.sequence_id, reason)
        grid = occupancy_grid(sc, REACH.grid_config())
        assert grid.is_navigable(np.array([[s.start[0], s.start[2]]]))[0]


def test_plan_rejects_some_draws_and_reports_why(plan):
    assert sum(plan.rejected.values()) > 0
    assert set(plan.rejected) <= {"inside_geometry", "too_close_to_geometry", "too_far_from_floor",
                                  "too_high", "below_floor", "no_path", "start_not_navigable"}


def test_hands_follow_the_ratio_per_task(scenes_dir):
    p = prepare_plan(scenes_dir, PrepareConfig(sequences_per_task=4, hand_weights=(3.0, 1.0),
                                               scene_ids=("bathroom",)))
    by_task: dict[str, list[str]] = {}
    for s in p.sequences:
        by_task.setdefault(s.task_id, []).append(s.hand)
    assert len(by_task) == 10
    for hands in by_task.values():
        assert sorted(hands) == ["left", "right", "right", "right"]


def test_same_seed_same_plan_other_seed_differs(scenes_dir, plan, tmp_path):
    cfg = PrepareConfig(sequences_per_task=2, seed=0, scene_ids=("kitchen", "bathroom"))
    a = write_plan(prepare_plan(scenes_dir, cfg), tmp_path / "a.json")
    b = write_plan(prepare_plan(scenes_dir, cfg), tmp_path / "b.json")
    assert a.read_bytes() == b.read_bytes()
    other = prepare_plan(scenes_dir, PrepareConfig(sequences_per_task=2, seed=1, scene_ids=("kitchen",)))
    mine = {s.sequence_id: s.goal for s in plan.sequences if s.scene == "kitchen"}
    assert any(mine[s.sequence_id] != s.goal for s in other.sequences)


def test_task_streams_do_not_depend_on_other_scenes(scenes_dir, plan):
    alone = prepare_plan(scenes_dir, PrepareConfig(sequences_per_task=2, seed=0, scene_ids=("bedroom",)))
    full = {s.sequence_id: s for s in plan.sequences if s.scene == "bedroom"}
    assert {s.sequence_id: s for s in alone.sequences} == full


# --------------------------------------------------------------------------- reachability


def test_goal_inside_closed_cabinet_rejected_open_shelf_interior_accepted(scenes):
    bedroom = scenes["bedroom"]
    dresser = bedroom.objects["dresser"].mesh  # closed body
    ok, reason = is_goal_reachable(dresser.bounds.mean(axis=0), bedroom, REACH)
    assert (ok, reason) == (False, "inside_geometry")
    living = scenes["living_room"]
    shelf = living.regions.goal("g4")  # bookshelf, open compartment
    centre = np.asarray(shelf.center)
    assert not living.contains(centre[None])[0]
    ok, reason = is_goal_reachable(centre, living, REACH)
    assert ok and reason == "standing"
    # the board between two compartments is geometry
    for y in np.linspace(0.1, 1.9, 200):
        p = np.array([centre[0], y, centre[2]])
        if living.contains(p[None])[0]:
            assert is_goal_reachable(p, living, REACH).reason == "inside_geometry"
            break
    else:
        pytest.fail("no shelf board found")


def test_reach_reasons(scenes):
    kitchen = scenes["kitchen"]
    assert tuple(is_goal_reachable([0.0, 2.3, -0.6], kitchen, REACH)) == (False, "too_high")
    assert tuple(is_goal_reachable([0.0, -0.05, -0.6], kitchen, REACH)) == (False, "below_floor")
    assert tuple(is_goal_reachable([0.0, 1.0, -0.6], kitchen, REACH)) == (True, "standing")
    assert tuple(is_goal_reachable([0.0, 0.2, -0.6], kitchen, REACH)) == (True, "crouching")
    # on top of the fridge, at the back against the wall: over 0.9 m from any floor a body fits on
    fridge = kitchen.objects["fridge"].mesh.bounds
    top_back = [fridge.mean(axis=0)[0], fridge[1][1] + 0.1, fridge[0][2] + 0.06]
    assert tuple(is_goal_reachable(top_back, kitchen, REACH)) == (False, "too_far_from_floor")
    # touching the counter top: closer than the wrist's clearance
    counter = kitchen.objects["counter_left"].mesh.bounds
    on_top = [counter.mean(axis=0)[0], counter[1][1] + 0.01, counter.mean(axis=0)[2]]
    assert tuple(is_goal_reachable(on_top, kitchen, REACH)) == (False, "too_close_to_geometry")


def test_longer_arms_never_reject_an_accepted_goal(scenes):
    sc = scenes["media_room"]
    longer = dataclasses.replace(REACH, arm_length_m=REACH.arm_length_m + 0.15)
    grid = occupancy_grid(sc, REACH.grid_config())
    rng = np.random.default_rng(0)
    lo, hi = sc.bounds
    pts = rng.uniform([lo[0], 0.0, lo[2]], [hi[0], 2.3, hi[2]], (300, 3))
    base = [is_goal_reachable(p, sc, REACH, grid).ok for p in pts]
    more = [is_goal_reachable(p, sc, longer, grid).ok for p in pts]
    assert all(m or not b for b, m in zip(base, more))
    assert sum(more) > sum(base) > 30


def test_reach_envelope_matches_its_formula():
    # standing: shoulder 1.0-1.47 m, lean 0.3, arm 0.58 -> at shoulder height the reach is 0.88 m
    assert REACH.arm_length_m + STANDING.forward_lean_m == pytest.approx(0.88)
    assert REACH.max_height_m == pytest.approx(1.47 + 0.58)
    assert REACH.max_floor_distance_m == pytest.approx(0.58 + KNEELING.forward_lean_m)


# --------------------------------------------------------------------------- sorting


def test_sorted_order_loads_each_scene_once_and_costs_no_more(plan):
    seqs = plan.sequences
    switches = sum(1 for a, b in zip(seqs, seqs[1:]) if a.scene != b.scene) + 1
    assert switches == len({s.scene for s in seqs}) == plan.overhead_sorted.scene_resets
    assert plan.overhead_sorted.total_s <= plan.overhead_unsorted.total_s
    assert plan.overhead_unsorted.scene_resets > plan.overhead_sorted.scene_resets
    # each task's sequences are contiguous
    seen, prev = set(), None
    for s in seqs:
        if s.task_id != prev:
            assert s.task_id not in seen
            seen.add(s.task_id)
        prev = s.task_id


def test_sorting_a_shuffled_plan(plan):
    shuffled = list(plan.sequences)
    random.Random(0).shuffle(shuffled)
    order = sort_sequences(shuffled)
    assert sorted(s.sequence_id for s in order) == sorted(s.sequence_id for s in shuffled)
    before, after = transition_overhead(shuffled), transition_overhead(order)
    assert after.scene_resets == len({s.scene for s in shuffled})
    assert after.total_s <= before.total_s
    assert after.task_changes == len({s.task_id for s in shuffled}) - after.scene_resets


def test_transition_overhead_counts_named_costs():
    def seq(sid, task, scene, start_x, goal_x):
        return SequenceSpec(sid, task, scene, (start_x, 0.0, 0.0), 0.0, (goal_x, 1.0, 0.0), "right")

    order = [seq("a.0.0", "a.0", "a", 0.0, 1.0), seq("a.0.1", "a.0", "a", 3.0, 1.0),
             seq("a.1.0", "a.1", "a", 1.0, 2.0), seq("b.0.0", "b.0", "b", 0.0, 0.0)]
    costs = TransitionCosts(scene_reset_s=60, task_change_s=5, per_sequence_s=1, walk_speed_mps=0.5)
    o = transition_overhead(order, costs)
    assert (o.scene_resets, o.task_changes, o.sequences) == (2, 1, 4)
    assert o.walk_m == pytest.approx(2.0 + 0.0)  # 1 -> 3, then 1 -> 1; no walk across scenes
    assert o.total_s == pytest.approx(2 * 60 + 5 + 4 * 1 + 2.0 / 0.5)


# --------------------------------------------------------------------------- plan.json


def test_plan_json_round_trip(plan, tmp_path):
    path = plan.write_plan(tmp_path / "plan.json")
    obj = json.loads(path.read_text())
    assert obj["format"] == PLAN_FORMAT and obj["seed"] == 0
    first = obj["sequences"][0]
    assert set(first) >= {"sequence_id", "task_id", "scene", "start", "start_heading_deg", "goal", "hand"}
    back = read_plan(path)
    assert type(plan).read_plan(path).sequences == plan.sequences
    assert back.sequences == plan.sequences
    assert back.config == plan.config
    assert back.overhead_sorted == plan.overhead_sorted.__class__(
        **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in dataclasses.asdict(plan.overhead_sorted).items()})
    assert back.summary()["rejected"] == plan.summary()["rejected"]


@pytest.mark.parametrize("mutate, where", [
    (lambda o: o["sequences"][5].update(hand="both"), "field sequences[5].hand"),
    (lambda o: o["sequences"][2].pop("goal"), "field sequences[2].goal"),
    (lambda o: o["sequences"][1].update(start=[0, 0]), "field sequences[1].start"),
    (lambda o: o["sequences"][1].update(goal=[0, float("nan"), 0]), "field sequences[1].goal"),
    (lambda o: o.update(format="circle.plan/0"), "field format"),
    (lambda o: o["config"].update(sequences_per_task=0), "field config.sequences_per_task"),
    (lambda o: o["config"].update(hands=["right", "tail"]), "field config.hands"),
])
def test_malformed_plan_raises_schema_error_naming_the_field(plan, tmp_path, mutate, where):
    obj = plan.to_json()
    mutate(obj)
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(obj))
    with pytest.raises(SchemaError) as e:
        read_plan(path)
    assert e.value.where == where and e.value.path == path


def test_config_validation():
    with pytest.raises(ConfigError):
        PrepareConfig(sequences_per_task=0)
    with pytest.raises(ConfigError):
        PrepareConfig(hands=("right",), hand_weights=(1.0, 1.0))
    with pytest.raises(ConfigError):
        PrepareConfig(hand_weights=(0.0, 0.0))
    c = PrepareConfig(sequences_per_task=3, scene_ids=("bedroom",))
    assert PrepareConfig.from_json(json.loads(json.dumps(c.to_json()))) == c


# --------------------------------------------------------------------------- a user's scene


def test_user_scene_with_goal_inside_a_box_reports_unfilled(tmp_path):
    d = tmp_path / "scenes" / "crate_room"
    d.mkdir(parents=True)
    sc = trimesh.Scene()
    sc.add_geometry(trimesh.creation.box((4, 0.1, 4), trimesh.transformations.translation_matrix((0, -0.05, 0))),
                    node_name="floor", geom_name="floor")
    sc.add_geometry(trimesh.creation.box((0.6, 0.6, 0.6), trimesh.transformations.translation_matrix((1, 0.3, 1))),
                    node_name="crate", geom_name="crate")
    sc.export(d / "scene.glb")
    regions = {
        "format": "circle.regions/1", "scene_id": "crate_room",
        "objects": [{"name": "floor", "label": "floor"}, {"name": "crate", "label": "cabinet"}],
        "start_regions": [{"id": "s", "center": [-1, 0, -1], "size": [0.4, 0.4]}],
        "goal_regions": [{"id": "inside", "center": [1, 0.3, 1], "size": [0.2, 0.2, 0.2], "kind": "inside_cabinet"},
                         {"id": "on", "center": [1, 0.75, 1], "size": [0.2, 0.1, 0.2], "kind": "on_furniture"}],
        "tasks": [{"task_id": "crate_room.0", "start": "s", "goal": "inside"},
                  {"task_id": "crate_room.1", "start": "s", "goal": "on"}],
    }
    (d / "regions.json").write_text(json.dumps(regions))
    p = prepare_plan(tmp_path / "scenes", PrepareConfig(sequences_per_task=2, max_tries=20))
    assert p.unfilled == {"crate_room.0": 2}
    assert p.rejected["inside_geometry"] == 40
    assert [s.task_id for s in p.sequences] == ["crate_room.1"] * 2
    assert p.summary()["unfilled"] == {"crate_room.0": 2}
    # a single scene folder works as the scenes folder too
    assert len(prepare_plan(d, PrepareConfig(sequences_per_task=1, max_tries=5)).sequences) == 1


def test_scenes_folder_errors(tmp_path, scenes_dir):
    with pytest.raises(SceneError):
        prepare_plan(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SceneError):
        prepare_plan(tmp_path / "empty")
    with pytest.raises(SceneError):
        prepare_plan(scenes_dir, PrepareConfig(scene_ids=("garage",)))


def test_task_ids_must_be_unique_across_scenes(tmp_path, scenes_dir):
    for sid in ("bathroom", "bedroom"):
        shutil.copytree(scenes_dir / sid, tmp_path / sid)
    regions = json.loads((tmp_path / "bedroom" / "regions.json").read_text())
    regions["tasks"][2]["task_id"] = "bathroom.0"
    (tmp_path / "bedroom" / "regions.json").write_text(json.dumps(regions))
    with pytest.raises(SchemaError) as e:
        prepare_plan(tmp_path, PrepareConfig(sequences_per_task=1))
    assert e.value.where == "field tasks[2].task_id" and "bathroom" in e.value.message
