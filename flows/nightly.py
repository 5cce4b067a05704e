"""Flow ``nightly``: inbox -> process new or changed sessions -> dataset -> train + evaluate -> best model.

Idempotent: a raw session is processed when its input content hash (every file but ``truth/``)
differs from the one recorded after its last successful processing, in ``<ws>/nightly/state.json``;
training runs when the dataset's manifest changed since the last trained one (or nothing was
trained yet). Two runs never overlap: the caller holds the workspace lock (``circle nightly`` does;
the deployment's runner does too, inside ``nightly_locked``).
"""

from __future__ import annotations

import time
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE

STATE_VERSION = "nightly/1"


def inbox_dir(workspace: str | Path, inbox: str | Path | None = None) -> Path:
    return Path(inbox) if inbox else Path(workspace) / "inbox"


def state_path(workspace: str | Path) -> Path:
    return Path(workspace) / "nightly" / "state.json"


def read_state(workspace: str | Path) -> dict:
    import json

    p = state_path(workspace)
    try:
        st = json.loads(p.read_text())
    except (OSError, ValueError):
        return {"version": STATE_VERSION, "sessions": {}, "trained_manifest": None}
    st.setdefault("sessions", {})
    st.setdefault("trained_manifest", None)
    return st


def write_state(workspace: str | Path, state: dict) -> None:
    from circle_core.atomic import write_json

    write_json(state_path(workspace), {**state, "version": STATE_VERSION})


def session_input_hash(raw_dir: Path) -> str:
    """Content hash of a raw session: every file except ``truth/`` (the studio's answers)."""
    from circle_core.atomic import sha256_file, sha256_json

    files = sorted(p for p in Path(raw_dir).rglob("*") if p.is_file()
                   and p.relative_to(raw_dir).parts[0] != "truth")
    return sha256_json({str(p.relative_to(raw_dir)): sha256_file(p) for p in files})


def find_sessions(inbox: Path) -> list[Path]:
    """Raw session folders directly under the inbox (those with a session.json), sorted."""
    return sorted(p.parent for p in Path(inbox).glob("*/session.json")) if Path(inbox).is_dir() else []


@task(name="discover-sessions", cache_policy=NO_CACHE)
def discover(workspace: str, inbox: str) -> list[dict]:
    """[{raw_dir, session_id, input_hash, reason}] of inbox sessions new or changed since last processed."""
    from circle_core.io.session import read_session

    state = read_state(workspace)["sessions"]
    todo = []
    for raw in find_sessions(Path(inbox)):
        sid = read_session(raw / "session.json").session_id
        h = session_input_hash(raw)
        prev = state.get(sid)
        if prev is None or prev.get("input_hash") != h:
            todo.append({"raw_dir": str(raw.resolve()), "session_id": sid, "input_hash": h,
                         "reason": "new" if prev is None else "inputs changed"})
    get_run_logger().info("inbox %s: %d session(s) to process", inbox, len(todo))
    return todo


@task(name="record-session", cache_policy=NO_CACHE)
def record_session(workspace: str, item: dict, summary: dict) -> None:
    state = read_state(workspace)
    state["sessions"][item["session_id"]] = {"input_hash": item["input_hash"], "raw_dir": item["raw_dir"],
                                             "processed_at": time.strftime("%Y-%m-%d %H:%M:%S"),
                                             "summary": summary}
    write_state(workspace, state)


def manifest_hash(workspace: str | Path) -> str | None:
    from circle_core.atomic import sha256_file

    p = Path(workspace) / "dataset" / "manifest.parquet"
    return sha256_file(p) if p.exists() else None


def train_and_evaluate(workspace: str, dataset_dir: str, splits: tuple[str, ...], epochs: int,
                       dask_address: str | None, train_config: dict | None = None) -> dict:
    """Train the four models and evaluate them per split (flows/train_models.py, flows/evaluate_models.py)."""
    from flows.evaluate_models import evaluate_models
    from flows.train_models import train_models

    out = {}
    for split in splits:
        trained = train_models(workspace=workspace, split=split, dataset_dir=dataset_dir, config=train_config,
                               epochs=epochs, dask_address=dask_address)
        # evaluation reads each run's config back from its checkpoint: no epochs/config to pass
        rows = evaluate_models(workspace=workspace, split=split, dataset_dir=dataset_dir)
        out[split] = {"trained": trained, "evaluation": rows}
    return {"status": "done", "splits": out}


@flow(name="nightly")
def nightly(workspace: str, inbox: str | None = None, dask_address: str | None = None, epochs: int = 2,
            splits: tuple[str, ...] = ("random",), train: bool = True, render: bool = False,
            preview: bool = False, train_config: dict | None = None) -> dict:
    """Process what arrived in the inbox, rebuild the dataset, retrain and evaluate, register the best.

    Without ``dask_address`` one local cluster, started on first need, serves every session and the
    training (each flow would otherwise start its own: ~5-10 s and fresh worker imports each time).
    """
    from contextlib import ExitStack

    from circle_core.process import ProcessConfig
    from flows.build_dataset import build_dataset
    from flows.process_session import process_session
    from infra.dask import dask_client

    logger = get_run_logger()
    inbox = str(inbox_dir(workspace, inbox))
    with ExitStack() as stack:
        address = dask_address

        def cluster() -> str:
            nonlocal address
            if address is None:
                address = stack.enter_context(dask_client(None)).scheduler.address
            return address

        t0 = time.perf_counter()
        timings = {}  # wall seconds per stage, for the demo's summary and the logs
        todo = discover(workspace, inbox)
        processed = []
        for item in todo:
            summary = process_session(item["raw_dir"], workspace, dask_address=cluster(),
                                      config=ProcessConfig(render=render, preview=preview))
            record_session(workspace, item, summary)
            processed.append(summary)
        timings["process"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        dataset = build_dataset(workspace)
        timings["dataset"] = time.perf_counter() - t0
        result = {"inbox": inbox, "processed": processed, "dataset": dataset,
                  "training": {"status": "skipped"}, "timings_s": timings}
        mh = manifest_hash(workspace)
        state = read_state(workspace)
        if not train:
            result["training"] = {"status": "disabled"}
        elif dataset["in_dataset"] == 0:
            result["training"] = {"status": "skipped", "reason": "the dataset is empty"}
        elif state.get("trained_manifest") == mh:
            result["training"] = {"status": "skipped", "reason": "dataset unchanged since the last training"}
        else:
            t0 = time.perf_counter()
            result["training"] = train_and_evaluate(workspace, dataset["dataset_dir"], tuple(splits), epochs,
                                                    cluster(), train_config)
            if result["training"]["status"] == "done":
                state = read_state(workspace)
                state["trained_manifest"] = mh
                write_state(workspace, state)
            timings["train_evaluate"] = time.perf_counter() - t0
    logger.info("nightly: %d session(s) processed, dataset %d clips, training %s; stage seconds %s",
                len(processed), dataset["in_dataset"], result["training"]["status"],
                {k: round(v, 1) for k, v in timings.items()})
    return result


@flow(name="nightly-scheduled")
def nightly_locked(workspace: str, inbox: str | None = None, dask_address: str | None = None,
                   epochs: int = 2, train: bool = True, wait_s: float = 3600.0) -> dict:
    """The deployment's entry point: ``nightly`` under the workspace lock (waits up to ``wait_s``)."""
    from circle_core.locking import workspace_lock

    with workspace_lock(workspace, "pipeline", wait_s=wait_s):
        return nightly(workspace, inbox=inbox, dask_address=dask_address, epochs=epochs, train=train)
