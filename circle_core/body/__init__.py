"""The body model behind one small interface: anny by default, SMPL-X optionally.

    body = load_body_model()                      # anny, float32, CPU; cached build
    out = body(shape, root_orient, pose_body, trans)   # out.joints (B, 22, 3), out.vertices
    fast = body(shape, root_orient, pose_body, trans, vertex_ids=marker_vertex_ids)

Semantics (frame, rest pose, FK) are in ``circle_core.body.base``. The anny model is built once
per machine (``build_body_model``, ~1-3 min; ``make`` runs it as "model build") into
``model_cache_dir()``; later loads take well under a second. SMPL-X needs the user's own model
files (``CIRCLE_SMPLX_DIR``) and the ``smplx`` package.
"""

from __future__ import annotations

from pathlib import Path

import torch

from circle_core.body.base import NUM_BPS_VERTICES, NUM_JOINTS, BodyModel, BodyOutput
from circle_core.errors import ConfigError
from circle_core.progress import ProgressFn

BODY_MODELS = ("anny", "smplx")


def load_body_model(name: str = "anny", cache_dir: str | Path | None = None,
                    device: str | torch.device = "cpu",
                    dtype: torch.dtype = torch.float32) -> BodyModel:
    """Load a body model.

    Args:
        name: ``"anny"`` (default; built and cached on first use) or ``"smplx"`` (model files from
            ``$CIRCLE_SMPLX_DIR``).
        cache_dir: model cache folder (default ``circle_core.workspace.model_cache_dir()``).
        device: torch device of the model's buffers.
        dtype: float32 (default) or float64.
    Returns:
        a :class:`BodyModel` in eval mode.
    """
    if name == "anny":
        from circle_core.body.anny_backend import AnnyBody

        model = AnnyBody.load(cache_dir, device=device, dtype=dtype)
    elif name == "smplx":
        from circle_core.body.smplx_backend import SmplxBody

        model = SmplxBody.load(device=device, dtype=dtype)
    else:
        raise ConfigError(None, f"unknown body model {name!r}, expected one of {BODY_MODELS}",
                          where="body_model")
    return model.eval()


def build_body_model(name: str = "anny", cache_dir: str | Path | None = None,
                     force: bool = False, progress: ProgressFn | None = None) -> Path | None:
    """Set-up step ("model build"): build and cache a body model so later loads are fast.

    Logs its progress (logger ``circle_core.body.*``) and calls ``progress(done, total, label)``.

    Args:
        name: ``"anny"``; ``"smplx"`` has nothing to build (returns None after checking that its
            model files load).
        cache_dir: model cache folder (default ``model_cache_dir()``).
        force: rebuild even if the cache exists.
    Returns:
        the cache file (anny) or None (smplx).
    """
    if name == "anny":
        from circle_core.body.anny_backend import build_anny_model

        return build_anny_model(cache_dir, force=force, progress=progress)
    if name == "smplx":
        from circle_core.body.smplx_backend import SmplxBody

        SmplxBody.load()
        return None
    raise ConfigError(None, f"unknown body model {name!r}, expected one of {BODY_MODELS}",
                      where="body_model")


__all__ = ["BodyModel", "BodyOutput", "NUM_JOINTS", "NUM_BPS_VERTICES", "BODY_MODELS",
           "load_body_model", "build_body_model"]
