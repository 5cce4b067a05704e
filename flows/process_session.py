"""Flow ``process_session`` (paper 3.3–3.4): one raw session -> processed clips with QA verdicts."""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger

from circle_core.process import ProcessConfig, session_out_dir
from tasks import process as T


@flow(name="process_session")
def process_session(raw_dir: str, workspace: str, dask_address: str | None = None,
                    config: ProcessConfig | None = None) -> dict:
    """ingest + calibrate -> sync -> fit (stage I, stage II) -> render -> QA, per-clip on Dask."""
    from circle_core.io.session import read_session
    from infra.dask import dask_client

    config = config or ProcessConfig()
    session = read_session(Path(raw_dir) / "session.json")
    out_dir = str(session_out_dir(Path(workspace), session.session_id))
    clips = list(session.clips)
    logger = get_run_logger()
    logger.info("session %s: %d clips", session.session_id, len(clips))
    with dask_client(dask_address) as client:
        address = client.scheduler.address
        calibration = T.calibrate(raw_dir, out_dir)
        synced = T.sync_clips(raw_dir, out_dir, clips, calibration, config, address)
        if config.fit:
            T.fit_subject(out_dir, clips, config)
            fitted = T.fit_clips(out_dir, clips, config, address)
            if config.render or config.preview:
                T.render_clips(raw_dir, out_dir, clips, config, address)
        else:
            fitted = []
        qa = T.qa(out_dir, clips, session.session_id, address)
    quarantined = sorted({s.clip_id for s in list(synced) + list(fitted) if s.status == "quarantined"})
    summary = {"session_id": session.session_id, "clips": len(clips), "out_dir": out_dir,
               "quarantined": quarantined, **{k: qa[k] for k in ("pass", "inspect", "discard")}}
    logger.info("session %s: %s", session.session_id, summary)
    return summary
