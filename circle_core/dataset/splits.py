"""Train/test splits of the reaching sequences (paper 5.1, CIRCLE release issue #4).

- ``random``: 85/15 of reaching sequences;
- ``task``: ~15 % of tasks (start/goal region pairs) held out (the paper: 109 train / 19 test);
- ``scene``: the media room and the clothes closet held out.

Assignment is by a seeded hash of the sequence (or task) name, not by shuffling a list, so adding
sessions never moves a sequence that was already assigned.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

SPLITS = ("random", "task", "scene")


@dataclass(frozen=True)
class SplitConfig:
    seed: int = 0
    test_fraction: float = 0.15                       # paper: 453 / (2565 + 453) ≈ 0.15
    task_test_fraction: float = 0.15                  # paper: 19 / 128 tasks
    test_scenes: tuple[str, ...] = ("media_room", "clothes_closet")


def unit_hash(key: str, seed: int) -> float:
    """A stable pseudo-random number in [0, 1) for ``key`` (SHA-256, so stable across machines)."""
    h = hashlib.sha256(f"{seed}:{key}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2.0 ** 64


def assign_split(split: str, sequence_name: str, task: str, scene: str, config: SplitConfig) -> str:
    """'train' or 'test' for one reaching sequence under ``split``."""
    if split == "random":
        return "test" if unit_hash(sequence_name, config.seed) < config.test_fraction else "train"
    if split == "task":
        return "test" if unit_hash(f"task:{task}", config.seed) < config.task_test_fraction else "train"
    if split == "scene":
        return "test" if scene in config.test_scenes else "train"
    raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")


def make_splits(rows: list[dict], config: SplitConfig) -> dict[str, dict]:
    """Split files' content for every split.

    Args:
        rows: manifest rows of reaching sequences in the dataset (keys sequence_name, task, scene).
    Returns:
        {split: {"format": "circle.split/1", "split", "seed", "train": [...], "test": [...]}} with
        sorted sequence names.
    """
    out = {}
    for split in SPLITS:
        parts: dict[str, list[str]] = {"train": [], "test": []}
        for r in rows:
            parts[assign_split(split, r["sequence_name"], r["task"], r["scene"], config)].append(
                r["sequence_name"])
        out[split] = {"format": "circle.split/1", "split": split, "seed": config.seed,
                      "train": sorted(parts["train"]), "test": sorted(parts["test"])}
    return out
