"""``run_demo``: the main job on the embedded default — studio sessions into the inbox, nightly once.

``circle demo`` (flows/commands/demo.py) calls it and prints what it returns.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path


# A smoke-sized training budget so the demo stays under 15 minutes on 2 cores: the PointNet++
# segmenter pretrains for 40 steps instead of 1000 (~1 h on one core).
DEMO_TRAIN_CONFIG = {"data": {"pointnet2": {"iterations": 40, "train_points_per_scene": 20000}}}


@dataclass
class DemoResult:
    workspace: Path
    nightly: dict                        # what flows.nightly.nightly returned
    seconds: float
    prefect_ui: str | None = None        # where to open the UIs (None: no server was running)
    mlflow_ui: str | None = None
    sessions: list[str] = field(default_factory=list)


def run_demo(workspace: str | Path, sessions: int = 2, sequences: int = 6, subjects: int = 2, seed: int = 0,
             epochs: int = 2, services: bool = True, dask_address: str | None = None,
             progress=None) -> DemoResult:
    """Studio sessions into ``<ws>/inbox``, then ``nightly`` once (process, dataset, train, evaluate, register).

    With ``services`` the workspace's Prefect and MLflow servers are started (or reused) so every run
    shows in their UIs; they keep running afterwards (``circle services down`` stops them).
    """
    from infra.env import configure

    t0 = time.perf_counter()
    ws = Path(workspace).resolve()
    prefect_ui = mlflow_ui = None
    if services:
        from infra import services as S

        p, m = S.start("prefect", ws), S.start("mlflow", ws)
        prefect_ui, mlflow_ui = p.url.removesuffix("/api"), m.url
    configure(ws)  # after the servers: picks their URLs up
    from circle_core.locking import workspace_lock
    from circle_core.studio import StudioConfig, run_studio
    from flows.nightly import nightly

    inbox = ws / "inbox"
    paths = sorted(p for p in inbox.glob("*/session.json"))
    if len(paths) < sessions:
        run_studio(inbox, ws / "scenes", StudioConfig(sessions=sessions, sequences=sequences, subjects=subjects,
                                                       seed=seed), progress=progress)
    with workspace_lock(ws, "pipeline", wait_s=float("inf")):
        result = nightly(str(ws), inbox=str(inbox), dask_address=dask_address, epochs=epochs,
                         train_config=DEMO_TRAIN_CONFIG)
    return DemoResult(ws, result, time.perf_counter() - t0, prefect_ui, mlflow_ui,
                      [p.parent.name for p in sorted(inbox.glob("*/session.json"))])
