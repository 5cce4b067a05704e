"""The circle CLI: fast help, one-line errors with exit code 2 on bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "prefect", "mlflow", "trimesh", "scipy", "dask", "anny", "cv2")


def run_cli(*args: str, cwd: Path = REPO, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flows.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "PYTHONPATH": str(REPO)})


def test_help_lists_commands_and_imports_nothing_heavy():
    res = run_cli("--help")
    assert res.returncode == 0, res.stderr
    for cmd in ("scenes", "prepare", "models"):
        assert cmd in res.stdout
    code = ("import sys, flows.cli\n"
            f"print(','.join(sorted(m for m in {HEAVY!r} if m in sys.modules)))")
    loaded = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert loaded.returncode == 0, loaded.stderr
    assert loaded.stdout.strip() == "", f"heavy modules imported at start-up: {loaded.stdout}"


def test_unknown_option_is_a_usage_error():
    res = run_cli("prepare", "--no-such-option")
    assert res.returncode == 2


def _scene_dir(tmp_path: Path, regions: dict | str) -> Path:
    import trimesh

    d = tmp_path / "scenes" / "box_room"
    d.mkdir(parents=True)
    trimesh.Scene({"table": trimesh.creation.box((1, 0.75, 1))}).export(d / "scene.glb")
    (d / "regions.json").write_text(regions if isinstance(regions, str) else json.dumps(regions))
    return d


@pytest.mark.parametrize("regions, field", [
    ("{not json", None),
    ({"format": "circle.regions/1", "scene_id": "box_room", "start_regions": [], "goal_regions": []},
     "start_regions"),
])
def test_malformed_regions_json_gives_one_line_error_exit_2(tmp_path, regions, field):
    d = _scene_dir(tmp_path, regions)
    res = run_cli("prepare", "--scenes", str(d.parent), "--out", str(tmp_path / "plan.json"))
    assert res.returncode == 2, (res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip() and "%" not in ln
             and not ln.startswith(("prepare", "scenes"))]
    assert "Traceback" not in res.stderr
    err = [ln for ln in lines if "error" in ln]
    assert len(err) == 1, res.stderr
    assert "regions.json" in err[0]
    if field:
        assert field in err[0]
    assert not (tmp_path / "plan.json").exists()


def test_unreadable_scene_file_gives_one_line_error_exit_2(tmp_path):
    d = tmp_path / "scenes" / "broken"
    d.mkdir(parents=True)
    (d / "scene.glb").write_bytes(b"this is not a glb file")
    (d / "regions.json").write_text(json.dumps({"format": "circle.regions/1", "scene_id": "broken"}))
    res = run_cli("prepare", "--scenes", str(d.parent), "--out", str(tmp_path / "plan.json"))
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr
    assert "broken" in res.stderr
