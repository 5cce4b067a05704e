"""Tasks of the dataset stage (paper 3.5): assemble processed clips, import a release. Paths in, summaries out."""

from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE


def _summary(rows: list[dict], dataset_dir: Path, **extra) -> dict:
    kept = [r for r in rows if r["in_dataset"]]
    return {"dataset_dir": str(dataset_dir), "rows": len(rows), "in_dataset": len(kept),
            "minutes": round(sum(r["minutes"] for r in kept), 3),
            "verdicts": {v: sum(1 for r in rows if r["verdict"] == v) for v in ("pass", "inspect", "discard")},
            **extra}


@task(name="assemble-dataset", cache_policy=NO_CACHE)
def assemble(processed_root: str, dataset_dir: str) -> dict:
    """Assemble every processed clip into ``dataset_dir`` (idempotent: content hashes decide)."""
    from circle_core.dataset import build_dataset

    rep = build_dataset(Path(processed_root), Path(dataset_dir))
    out = _summary(rep.rows, rep.dataset_dir, added=rep.added, updated=rep.updated,
                   unchanged=len(rep.unchanged), removed=rep.removed)
    get_run_logger().info("dataset: %d rows (%d in dataset), +%d added, %d updated, %d removed",
                          out["rows"], out["in_dataset"], len(rep.added), len(rep.updated), len(rep.removed))
    return out


@task(name="import-release", cache_policy=NO_CACHE)
def import_release(src: str, dataset_dir: str) -> dict:
    """Copy a folder in the CIRCLE release layout into ``dataset_dir`` and add its manifest rows."""
    from circle_core.dataset import import_release as _import

    rows = _import(Path(src), Path(dataset_dir))
    return _summary(rows, Path(dataset_dir), source=str(src))
