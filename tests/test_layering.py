"""DESIGN.md layering: circle_core is plain library code and never imports the orchestrator or tracker."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FORBIDDEN = {"prefect", "prefect_dask", "dask", "distributed", "mlflow"}


def _imported_roots(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
    return roots


def test_circle_core_sources_never_import_orchestration_or_tracking():
    files = sorted((REPO / "circle_core").rglob("*.py"))
    assert files, "circle_core has no modules"
    bad = {str(f.relative_to(REPO)): sorted(_imported_roots(f) & FORBIDDEN) for f in files}
    bad = {k: v for k, v in bad.items() if v}
    assert not bad, f"circle_core imports {bad}"


def test_importing_every_circle_core_module_loads_none_of_them():
    # Catches indirect imports too (a core module importing a helper that imports prefect).
    mods = sorted(
        ".".join(p.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")
        for p in (REPO / "circle_core").rglob("*.py")
    )
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        f"print(sorted(k for k in sys.modules if k.split('.')[0] in {sorted(FORBIDDEN)!r}))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]", f"loaded: {res.stdout.strip()}"


def test_the_check_itself_detects_a_forbidden_import(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import os\nfrom prefect import flow\nimport mlflow.pytorch\n")
    assert _imported_roots(f) & FORBIDDEN == {"prefect", "mlflow"}
