"""Flow ``build_dataset`` (paper 3.5): processed clips -> the CIRCLE release layout, manifest, Table 1, splits."""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from tasks import dataset as T


def dataset_dir(workspace: str | Path) -> Path:
    return Path(workspace) / "dataset"


@flow(name="build_dataset")
def build_dataset(workspace: str, import_dir: str | None = None) -> dict:
    """Assemble ``<ws>/processed`` into ``<ws>/dataset``; with ``import_dir``, import that release instead."""
    out = str(dataset_dir(workspace))
    if import_dir is not None:
        return T.import_release(import_dir, out)
    return T.assemble(str(Path(workspace) / "processed"), out)
