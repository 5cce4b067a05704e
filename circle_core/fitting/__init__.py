"""Body fitting to labelled markers, MoSh++-like, in torch on the project's body model.

    from circle_core.fitting import FitConfig, fit_subject, fit_clip, load_layout, write_body_npz
    layout = load_layout("plug-in-gait")               # or "studio", or a user's JSON path
    subject = fit_subject(clips, layout, body, FitConfig())   # stage I, once per subject
    fit = fit_clip(clips[0], subject, body, FitConfig())      # stage II, per clip
    write_body_npz(out / "clip.npz", fit, subject, clips[0].rate_hz, body)

Stage I (``stage1``): the subject's shape and each marker's latent placement, from frames chosen
across their clips. Stage II (``stage2``): pose + translation of every frame, batched over frames,
coarse to fine, robust to gaps, swaps and ghosts. Modules: ``config`` (FitConfig), ``layout``
(marker layouts and the shipped JSONs), ``latent`` (marker skinning, analytic Jacobian, the
tree-structured solver), ``priors`` (anatomical pose prior), ``result`` (ClipFit, quality flags,
the body ``.npz`` writer), ``synthetic`` (self-contained test clips with truth).

Clips are ``circle_core.io.c3d.MarkerData`` (or anything with ``labels``, ``markers`` (F, M, 3)
metres Y-up with NaN gaps, ``rate_hz``, optional ``path``).
"""

from circle_core.fitting.config import FitConfig
from circle_core.fitting.layout import MarkerLayout, MarkerSpec, load_layout, shipped_layouts
from circle_core.fitting.result import (
    FEW_MARKERS,
    HIGH_ERROR,
    OUTLIERS,
    QUALITY_FLAGS,
    ClipFit,
    write_body_npz,
)
from circle_core.fitting.stage1 import SubjectFit, fit_subject, subject_from_layout
from circle_core.fitting.stage2 import fit_clip

__all__ = ["FitConfig", "MarkerLayout", "MarkerSpec", "load_layout", "shipped_layouts",
           "SubjectFit", "fit_subject", "subject_from_layout", "ClipFit", "fit_clip",
           "write_body_npz", "FEW_MARKERS", "OUTLIERS", "HIGH_ERROR", "QUALITY_FLAGS"]
