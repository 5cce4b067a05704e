"""``run_demo``: the main job on the embedded default — studio sessions into the inbox, nightly once.

``circle demo`` (flows/commands/demo.py) calls it and prints what it returns.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path


# A smoke-sized training budget so the demo stays under 15 minutes on 2 cores. PointNet++ is the
# cost: at the defaults one pretraining step took 6-24 s and one scene's features 30 s on a busy
# 2-core machine (1000 steps ~1 h). Here: 20 steps on 1024-point blocks with a quarter of the
# centroids (~3 s a step, ~3 s a scene), and 10k-point scene clouds (features, BPS nearest points).
# "inspect" clips train and test too: in a demo this small QA flags reaches that end 1.0-1.1 cm from
# the goal (bound 1 cm) as "inspect", and with "pass" only both test reaches of seed 1 were left out.
DEMO_TRAIN_CONFIG = {
    "data": {"scene_points": 10_000, "verdicts": ["pass", "inspect"],
             "pointnet2": {"iterations": 20, "batch_size": 4, "points_per_block": 1024,
                           "sa_centroids": [256, 64, 16, 4], "sa_neighbours": 16,
                           "train_points_per_scene": 10_000}},
    "preview_sequences": 1,
}


def warm_worker() -> float:
    """Import what the per-clip stages import, load the numba BVH scanner from its cache and the
    body model (one Dask task per worker while the studio runs); returns the seconds it took."""
    import tempfile

    t0 = time.perf_counter()
    import circle_core.fitting  # noqa: F401  (torch + the fitting stages)
    import circle_core.qa  # noqa: F401
    import circle_core.sync  # noqa: F401
    from circle_core.body import load_body_model
    from circle_core.io.bvh import read_bvh
    from circle_core.io.c3d import read_c3d  # noqa: F401

    with tempfile.TemporaryDirectory(prefix="circle-warm-") as d:
        p = Path(d) / "warm.bvh"
        p.write_text(_WARM_BVH)
        read_bvh(p, units="cm", up="y")
    load_body_model("anny")
    return time.perf_counter() - t0


_WARM_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  End Site
  {
    OFFSET 0 10 0
  }
}
MOTION
Frames: 2
Frame Time: 0.008333
0 0 0 0 0 0
1 0 0 0 0 0
"""


def random_split_test_count(inbox: Path) -> tuple[int, int]:
    """(test, total) reaching sequences of the inbox's sessions in the dataset's random split,
    computed from the VR logs the way dataset assembly names and splits them (QA may drop some)."""
    from circle_core.atomic import load_json
    from circle_core.dataset.assemble import sequence_name
    from circle_core.dataset.splits import SplitConfig, assign_split

    cfg, test, total = SplitConfig(), 0, 0
    for vr in sorted(Path(inbox).glob("*/vr/*.json")):
        log = load_json(vr)
        if log.get("kind") != "reaching":
            continue
        session_id = load_json(vr.parents[1] / "session.json")["session_id"]
        name = sequence_name({**log, "session_id": session_id})
        total += 1
        test += assign_split("random", name, log.get("task"), log["scene"], cfg) == "test"
    return test, total


def check_test_sequences(inbox: Path, seed: int) -> None:
    from circle_core.errors import ConfigError

    test, total = random_split_test_count(inbox)
    if test == 0:
        raise ConfigError(inbox, f"none of the {total} reaching sequences falls in the random split's test "
                                 f"part, so there would be nothing to evaluate; choose another --seed "
                                 f"(was {seed}) or more --sequences", where="--seed")


@dataclass
class DemoResult:
    workspace: Path
    nightly: dict                        # what flows.nightly.nightly returned
    seconds: float
    prefect_ui: str | None = None        # where to open the UIs (None: no server was running)
    mlflow_ui: str | None = None
    sessions: list[str] = field(default_factory=list)


# seed 1: two of the eight reaches fall in the random split's test part (split.py's hash, 15 %);
# with seed 0 all twelve reaches of 2 x 6 were training ones and the evaluation had nothing to test.
DEMO_SEED = 1


def run_demo(workspace: str | Path, sessions: int = 2, sequences: int = 4, subjects: int = 2,
             seed: int = DEMO_SEED, epochs: int = 2, services: bool = True, dask_address: str | None = None,
             progress=None, render: bool = False, preview: bool = True) -> DemoResult:
    """Studio sessions into ``<ws>/inbox``, then ``nightly`` once (process, dataset, train, evaluate,
    register the best).

    With ``services`` the workspace's Prefect and MLflow servers are started (or reused) so every run
    shows in their UIs; they keep running afterwards (``circle services down`` stops them). The render
    stage draws each clip's third-person preview (in the QA report); ``render`` adds the egocentric
    RGB-D videos (several minutes more on 2 cores).
    """
    from concurrent.futures import ThreadPoolExecutor
    from contextlib import ExitStack

    from infra.env import configure

    t0 = time.perf_counter()
    ws = Path(workspace).resolve()
    prefect_ui = mlflow_ui = None
    with ExitStack() as stack:
        # The slow start-ups overlap the studio (2 cores): the servers come up in threads, and the
        # Dask workers import torch / numba / the body model while the studio writes the sessions.
        servers = None
        if services:
            from infra import services as S

            pool = stack.enter_context(ThreadPoolExecutor(2))
            servers = [pool.submit(S.start, name, ws) for name in ("prefect", "mlflow")]
        if dask_address is None:
            from infra.dask import dask_client

            client = stack.enter_context(dask_client(None))
            dask_address = client.scheduler.address
            warm = [client.submit(warm_worker, workers=[w], allow_other_workers=False, pure=False,
                                  key=f"warm-{i}") for i, w in enumerate(client.scheduler_info()["workers"])]
        else:
            warm = []
        from circle_core.studio import StudioConfig, run_studio

        inbox = ws / "inbox"
        if len(list(inbox.glob("*/session.json"))) < sessions:
            run_studio(inbox, ws / "scenes", StudioConfig(sessions=sessions, sequences=sequences,
                                                           subjects=subjects, seed=seed), progress=progress)
        check_test_sequences(inbox, seed)  # minutes before the evaluation would find none
        if servers is not None:
            p, m = (f.result() for f in servers)
            prefect_ui, mlflow_ui = p.url.removesuffix("/api"), m.url
        configure(ws)  # after the servers (picks their URLs up) and before Prefect is imported
        from circle_core.locking import workspace_lock
        from flows.nightly import nightly

        for f in warm:
            f.result()
        with workspace_lock(ws, "pipeline", wait_s=float("inf")):
            result = nightly(str(ws), inbox=str(inbox), dask_address=dask_address, epochs=epochs,
                             render=render, preview=preview, train_config=DEMO_TRAIN_CONFIG)
    return DemoResult(ws, result, time.perf_counter() - t0, prefect_ui, mlflow_ui,
                      [p.parent.name for p in sorted(inbox.glob("*/session.json"))])
