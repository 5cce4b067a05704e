"""Batches of a training set for the models: padded sequences and GOAL's training windows.

``FrameStore`` gathers rows of the training set's per-frame arrays (concatenated over sequences)
with index arrays, so a batch is one fancy-index per array instead of a Python loop per
sequence. On CUDA it first copies the arrays to the GPU (``preload``), so an epoch moves no data
between host and device (the BPS features stay float16 there and are cast per batch); on CPU it
reads the memory-mapped cache files directly.
"""

from __future__ import annotations

import numpy as np
import torch

from circle_core.models.goal_mnet import GoalContext
from circle_core.motion.representation import POSE_DIM


class FrameStore:
    """Batching access to a TrainingSet.

    Args:
        ts: the training set.
        features: per-frame scene features (F, ...) or None (NO-SCENE, GOAL).
        device: where batches live.
        preload: copy the per-frame arrays to ``device`` once (default: on CUDA only).
        goal_subset: (Kg,) positions among the 699 sampled vertices (GOAL), or None.
    """

    def __init__(self, ts, features=None, device: torch.device | str = "cpu", preload: bool | None = None,
                 goal_subset: np.ndarray | None = None):
        self.ts = ts
        self.device = torch.device(device)
        self.preload = self.device.type == "cuda" if preload is None else preload
        self.lengths = np.asarray(ts.arrays["lengths"], dtype=np.int64)
        self.starts = np.asarray(ts.arrays["starts"], dtype=np.int64)
        self.states = self._hold(ts.states)
        self.init = self._hold(ts.init)
        self.features = None
        if features is not None:
            self.features = self._hold(features.reshape(len(features), -1), keep_dtype=True)
        self.verts = None
        if goal_subset is not None:
            self.verts = self._hold(np.asarray(ts.gt_vertices)[:, goal_subset], keep_dtype=True)
        per_seq = {k: torch.as_tensor(np.asarray(ts.arrays[k]), device=self.device)
                   for k in ("offsets", "goals", "hand_joint", "goal_bps")}
        self.offsets, self.goals = per_seq["offsets"].float(), per_seq["goals"].float()
        self.hand, self.goal_bps = per_seq["hand_joint"].long(), per_seq["goal_bps"].float()

    def _hold(self, array, keep_dtype: bool = False):
        if not self.preload:
            return array
        a = np.array(array, dtype=None if keep_dtype else np.float32)  # a writable copy
        return torch.from_numpy(a).to(self.device)

    def _gather(self, src, rows: np.ndarray) -> torch.Tensor:
        """src rows at ``rows`` (any shape of frame indices) as float32 on the device."""
        if isinstance(src, torch.Tensor):
            return src[torch.as_tensor(rows, device=self.device)].float()
        return torch.as_tensor(np.asarray(src[rows.reshape(-1)], dtype=np.float32).reshape(
            rows.shape + tuple(src.shape[1:])), device=self.device)

    def _padded_rows(self, ids) -> tuple[np.ndarray, np.ndarray]:
        lengths = self.lengths[ids]
        t = np.arange(int(lengths.max()))
        valid = t[None] < lengths[:, None]                                   # (B, T)
        rows = self.starts[ids][:, None] + np.minimum(t[None], lengths[:, None] - 1)
        return rows, valid

    def motion(self, ids) -> dict[str, torch.Tensor]:
        """Padded sequences: init / target (B, T, 201), mask (B, T), offsets (B, 22, 3), scene
        (B, T, D) or None; T = the batch's longest; padded frames are zeros."""
        ids = np.asarray(ids, dtype=np.int64)
        rows, valid = self._padded_rows(ids)
        mask = torch.as_tensor(valid, device=self.device)
        keep = mask[..., None].float()
        out = {"init": self._gather(self.init, rows) * keep, "target": self._gather(self.states, rows) * keep,
               "mask": mask, "offsets": self.offsets[torch.as_tensor(ids, device=self.device)], "scene": None}
        if self.features is not None:
            out["scene"] = self._gather(self.features, rows) * keep
        return out

    def goal_context(self, ids) -> GoalContext:
        """Per-sequence constants for GOAL; the goal pose is the ground-truth final pose
        (paper footnote 1)."""
        ids = np.asarray(ids, dtype=np.int64)
        t_ids = torch.as_tensor(ids, device=self.device)
        last = self.starts[ids] + self.lengths[ids] - 1
        return GoalContext(offsets=self.offsets[t_ids], goal=self.goals[t_ids], hand=self.hand[t_ids],
                           goal_bps=self.goal_bps[t_ids], goal_verts=self._gather(self.verts, last))

    def goal_windows(self, ids, t: np.ndarray, past: int, future: int):
        """Teacher-forcing windows at frames ``t`` of sequences ``ids`` (indices clamped to the
        sequence: the start repeats, the end holds).

        Returns:
            past_states (B, past, 201), past_verts (B, 2, Kg, 3), future_states (B, future, 201),
            future_verts (B, future, Kg, 3), the GoalContext.
        """
        ids = np.asarray(ids, dtype=np.int64)
        t = np.asarray(t, dtype=np.int64)[:, None]
        last = (self.lengths[ids] - 1)[:, None]
        base = self.starts[ids][:, None]
        p_rows = base + np.clip(t + np.arange(-past + 1, 1)[None], 0, last)
        v_rows = base + np.clip(t + np.arange(-1, 1)[None], 0, last)
        f_rows = base + np.minimum(t + np.arange(1, future + 1)[None], last)
        return (self._gather(self.states, p_rows), self._gather(self.verts, v_rows),
                self._gather(self.states, f_rows), self._gather(self.verts, f_rows),
                self.goal_context(ids))

    def goal_start(self, ids) -> tuple[torch.Tensor, torch.Tensor, GoalContext]:
        """X_0 (B, 201), its sampled vertices (B, Kg, 3) and the context, for a rollout."""
        ids = np.asarray(ids, dtype=np.int64)
        first = self.starts[ids]
        return self._gather(self.states, first), self._gather(self.verts, first), self.goal_context(ids)


__all__ = ["FrameStore", "POSE_DIM"]
