"""The dataset stage (paper 3.5): assembly into the CIRCLE release layout, manifest, Table 1,
splits, and import of a folder already in the release layout."""

from circle_core.dataset.assemble import (AssembleConfig, AssembleReport, build_dataset, read_manifest,
                                          sequence_name)
from circle_core.dataset.release_import import import_release
from circle_core.dataset.splits import SPLITS, SplitConfig, make_splits
from circle_core.dataset.stats import stats_markdown, table1

__all__ = ["AssembleConfig", "AssembleReport", "build_dataset", "read_manifest", "sequence_name",
           "import_release", "SPLITS", "SplitConfig", "make_splits", "stats_markdown", "table1"]
