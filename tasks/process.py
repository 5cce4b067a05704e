"""Tasks of process_session: each stage is one Prefect task; inside it, one plain Dask task per clip.

Prefect tasks stay coarse (seconds to minutes, a handful per session) and pass paths; the per-clip
fan-out is plain Dask on the cluster at ``dask_address`` (STACK-NOTES: a DaskTaskRunner without a
real server starts a temporary Prefect server per worker). Every Dask future is resolved, so a
failing clip task fails its Prefect task and the flow.
"""

from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from circle_core import process as P


def _map(dask_address: str, fn, items: list, *args, label: str = "") -> list:
    """Run ``fn(item, *args)`` for every item on the Dask cluster; results in order."""
    from distributed import Client, as_completed

    logger = get_run_logger()
    with Client(dask_address, timeout="60s") as client:
        futures = [client.submit(fn, it, *args, key=f"{label}-{it}-{P.sha256_json([str(a) for a in args])[:8]}",
                                 pure=False) for it in items]
        index = {f.key: i for i, f in enumerate(futures)}
        out: list = [None] * len(items)
        done = 0
        for fut in as_completed(futures):
            out[index[fut.key]] = fut.result()  # re-raises a clip task's exception here
            done += 1
            if done % max(1, len(items) // 10) == 0 or done == len(items):
                logger.info("%s: %d/%d clips", label, done, len(items))
    return out


@task(name="calibrate", cache_policy=NO_CACHE, retries=1, retry_delay_seconds=2)
def calibrate(raw_dir: str, out_dir: str) -> dict:
    return P.calibrate_session(Path(raw_dir), Path(out_dir))


def _sync_one(clip_id, raw_dir, out_dir, calibration, config):
    return P.sync_clip(Path(raw_dir), clip_id, Path(out_dir), calibration, config)


@task(name="sync-clips", cache_policy=NO_CACHE)
def sync_clips(raw_dir: str, out_dir: str, clip_ids: list[str], calibration: dict,
               config: P.ProcessConfig, dask_address: str) -> list[P.ClipStatus]:
    return _map(dask_address, _sync_one, clip_ids, raw_dir, out_dir, calibration, config, label="sync")


@task(name="fit-subject", cache_policy=NO_CACHE)
def fit_subject(out_dir: str, clip_ids: list[str], config: P.ProcessConfig) -> dict:
    return P.fit_subject_stage(Path(out_dir), clip_ids, config)


def _fit_one(clip_id, out_dir, config):
    import torch

    torch.set_num_threads(1)  # one clip per worker process; workers already fill the cores
    return P.fit_clip_stage(Path(out_dir), clip_id, config)


@task(name="fit-clips", cache_policy=NO_CACHE)
def fit_clips(out_dir: str, clip_ids: list[str], config: P.ProcessConfig,
              dask_address: str) -> list[P.ClipStatus]:
    return _map(dask_address, _fit_one, clip_ids, out_dir, config, label="fit")


def _render_one(clip_id, raw_dir, out_dir, config):
    return P.render_clip_stage(Path(raw_dir), Path(out_dir), clip_id, config)


@task(name="render-clips", cache_policy=NO_CACHE)
def render_clips(raw_dir: str, out_dir: str, clip_ids: list[str], config: P.ProcessConfig,
                 dask_address: str) -> list[P.ClipStatus]:
    return _map(dask_address, _render_one, clip_ids, raw_dir, out_dir, config, label="render")


def _qa_one(clip_id, out_dir):
    return P.clip_qa_stats(Path(out_dir), clip_id)


@task(name="qa", cache_policy=NO_CACHE)
def qa(out_dir: str, clip_ids: list[str], session_id: str, dask_address: str) -> dict:
    stats = _map(dask_address, _qa_one, clip_ids, out_dir, label="qa")
    return P.qa_session(Path(out_dir), clip_ids, dict(zip(clip_ids, stats)), session_id=session_id)
