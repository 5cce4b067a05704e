"""The prepare_session flow through its tasks, on the temporary Prefect backend."""

from __future__ import annotations

import json


def test_prepare_session_flow_builds_scenes_and_writes_a_plan(tmp_path, prefect_harness):
    from flows.prepare_session import prepare_session

    plan_path = prepare_session(str(tmp_path / "scenes"), str(tmp_path / "plan.json"),
                                sequences_per_task=1, seed=3)
    plan = json.loads(open(plan_path).read())
    assert plan["format"] == "circle.plan/1"
    assert len({s["scene"] for s in plan["sequences"]}) == 9
    assert len(plan["sequences"]) >= 120
    assert len(list((tmp_path / "scenes").glob("*/scene.glb"))) == 9


def test_prepare_task_fn_runs_without_a_server(tmp_path):
    from tasks.prepare import build_scenes, prepare_plan

    scenes = build_scenes.fn(str(tmp_path / "scenes"), 0)
    out = prepare_plan.fn(scenes, str(tmp_path / "p.json"), 1, 0)
    assert json.loads(open(out).read())["summary"]["sequences"] >= 120
