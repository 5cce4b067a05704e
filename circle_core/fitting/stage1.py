"""Stage I: a subject's body shape and latent marker placement, from frames across their clips.

As MoSh++'s first stage: choose a set of frames with good marker visibility and varied poses from
all the subject's clips, initialise each frame by rigid (SVD) alignment and the stage II pose
solver, then solve jointly for

- the body shape (anny: 6 phenotype values, kept in [0, 1] through a sigmoid),
- each marker's offset ``d`` from its layout vertex, in the rest pose / local surface frame
  (``circle_core.fitting.latent``): its height above the skin is held near the layout's 9.5 mm,
  its slide along the skin is free within a few centimetres (markers are never exactly where a
  layout says),
- the chosen frames' poses,

with the Geman-McClure data term and the priors, by Levenberg-Marquardt on the arrow-shaped
system (per-frame pose blocks eliminated by Schur complement; see :func:`_joint_solve`), with the
robust scale annealed from wide to tight and the markers' slide along the skin released from
tight to loose (free from the start, the slide absorbs the default body's shape error and the
solve settles on a wrong shape). Every few iterations the poses are re-solved alone.

Frame selection (:func:`select_frames`) picks twice the frames needed by farthest-point sampling
of the poses; after the solve, picks with a marker far off while the rest fit (a swap, a ghost, a
jump) are replaced from the reserve and the solve repeated. A layout marker the fitted body
cannot reach in most frames is dropped from the subject with a warning.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from circle_core.atomic import write_json
from circle_core.body.base import posed_skeleton
from circle_core.errors import FitError, SchemaError
from circle_core.fitting.config import FitConfig
from circle_core.fitting.latent import body_skin_weights, skin_markers, vertex_normals
from circle_core.fitting.layout import MarkerLayout
from circle_core.fitting.stage2 import PoseSolver, PoseState
from circle_core.progress import ProgressFn, report

logger = logging.getLogger(__name__)

SUBJECT_FORMAT = "circle.subject-fit/1"


@dataclass
class SubjectFit:
    """Stage I result: one subject's body and latent markers.

    Attributes:
        shape: (S,) body-model shape (anny: phenotype values in [0, 1]).
        layout: the layout restricted to the markers fit (order of every per-marker array).
        offsets_m: (M, 3) metres, each marker's offset from its vertex, rest pose.
        rest_positions: (M, 3) metres, latent markers in the rest pose (vertex + offset).
        skin_weights: (M, 22) skinning weights of the markers' vertices.
        rest_joints: (22, 3) metres, the subject's rest joints.
        body_model: body-model name.
        report: JSON-able summary (frames used, errors, dropped labels, timing).
    """

    shape: np.ndarray
    layout: MarkerLayout
    offsets_m: np.ndarray
    rest_positions: np.ndarray
    skin_weights: np.ndarray
    rest_joints: np.ndarray
    body_model: str
    report: dict = field(default_factory=dict)

    @property
    def labels(self) -> list[str]:
        return self.layout.labels

    @property
    def vertex_ids(self) -> np.ndarray:
        return self.layout.vertex_ids

    @property
    def marker_weights(self) -> np.ndarray:
        return self.layout.weights

    def to_json(self) -> dict:
        return {"format": SUBJECT_FORMAT, "body_model": self.body_model,
                "shape": self.shape.tolist(), "layout": self.layout.to_json(),
                "offsets_m": self.offsets_m.tolist(),
                "rest_positions": self.rest_positions.tolist(),
                "skin_weights": self.skin_weights.tolist(),
                "rest_joints": self.rest_joints.tolist(), "report": self.report}

    def save(self, path: str | Path) -> Path:
        return write_json(path, self.to_json(), indent=None)

    @classmethod
    def from_json(cls, obj: dict, path: str | Path | None = None) -> "SubjectFit":
        if not isinstance(obj, dict) or obj.get("format") != SUBJECT_FORMAT:
            raise SchemaError(path, f"format must be {SUBJECT_FORMAT!r}", where="field format")
        try:
            layout = MarkerLayout.from_json(obj["layout"], path)
            arr = lambda k: np.asarray(obj[k], dtype=np.float64)
            fit = cls(arr("shape"), layout, arr("offsets_m"), arr("rest_positions"),
                      arr("skin_weights"), arr("rest_joints"), str(obj["body_model"]),
                      dict(obj.get("report", {})))
        except KeyError as e:
            raise SchemaError(path, f"missing field {e.args[0]!r}") from None
        m = len(layout)
        for k, shp in (("offsets_m", (m, 3)), ("rest_positions", (m, 3)),
                       ("skin_weights", (m, 22)), ("rest_joints", (22, 3))):
            if getattr(fit, k).shape != shp:
                raise SchemaError(path, f"{k} must be {shp}, not {getattr(fit, k).shape}",
                                  where=f"field {k}")
        return fit

    @classmethod
    def load(cls, path: str | Path) -> "SubjectFit":
        import json

        return cls.from_json(json.loads(Path(path).read_text(encoding="utf-8")), path)


def rest_normals(body, shape: torch.Tensor, vertex_ids: np.ndarray) -> np.ndarray:
    """(K, 3) outward unit normals of ``vertex_ids`` on the rest mesh of ``shape`` (1, S)."""
    with torch.no_grad():
        zeros = lambda n: torch.zeros(1, n, dtype=body.dtype, device=body.device)
        verts = body(shape, zeros(3), zeros(63), zeros(3)).vertices[0]
    return vertex_normals(verts.double().cpu().numpy(), body.faces)[np.asarray(vertex_ids)]


def subject_from_layout(layout: MarkerLayout, body, shape=None,
                        offsets_m: np.ndarray | None = None, report: dict | None = None
                        ) -> SubjectFit:
    """A SubjectFit straight from a layout: markers on their vertices, along the normal.

    The stage I starting point; with the true shape it is also the studio's own marker model
    (tests use it as ground truth).

    Args:
        shape: (S,) shape; default the body's default shape.
        offsets_m: (M, 3) rest-frame offsets; default normal * the layout's offset.
    """
    layout.check_body(body)
    s = (body.default_shape() if shape is None
         else torch.as_tensor(np.asarray(shape), dtype=body.dtype, device=body.device)[None])
    ids = layout.vertex_ids
    if offsets_m is None:
        offsets_m = rest_normals(body, s, ids) * layout.offsets_m[:, None]
    with torch.no_grad():
        zeros = lambda n: torch.zeros(1, n, dtype=body.dtype, device=body.device)
        verts = body(s, zeros(3), zeros(63), zeros(3),
                     vertex_ids=torch.as_tensor(ids, device=body.device)).vertices[0]
        rest_joints = body.rest_joints(s)[0]
    verts = verts.double().cpu().numpy()
    return SubjectFit(shape=s[0].double().cpu().numpy(), layout=layout,
                      offsets_m=np.asarray(offsets_m, dtype=np.float64),
                      rest_positions=verts + offsets_m,
                      skin_weights=body_skin_weights(body, ids).double().cpu().numpy(),
                      rest_joints=rest_joints.double().cpu().numpy(), body_model=body.name,
                      report=dict(report or {}))


# --- frame selection ---------------------------------------------------------------------------

def _gather(clips: Sequence, layout: MarkerLayout) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per clip: (F, M, 3) markers in layout order (NaN where absent) and (M,) presence."""
    arrays, present = [], []
    for clip in clips:
        match = layout.match(list(clip.labels))
        data = np.asarray(clip.markers, dtype=np.float64)
        out = np.full((data.shape[0], len(layout), 3), np.nan)
        out[:, match.layout_index] = data[:, match.data_index]
        arrays.append(out)
        p = np.zeros(len(layout), dtype=bool)
        p[match.layout_index] = True
        present.append(p)
    return arrays, present


def select_frames(arrays: list[np.ndarray], solver: PoseSolver, count: int,
                  min_visible: float, max_candidates: int = 3000,
                  max_jerk_m: float = 0.02) -> list[tuple[int, int]]:
    """Up to ``count`` (clip, frame) pairs, well visible and of varied poses, in pick order.

    Candidates see at least ``min_visible`` of the markers (else the best-visible frames) and
    move smoothly: no marker's second difference ``|x[f+1] - 2 x[f] + x[f-1]|`` above
    ``max_jerk_m`` (a jump or a label switching at that frame). The pose descriptor is each
    candidate's markers in its own rigid body frame (torso SVD), so farthest-point sampling on it
    spreads the choice over poses, not headings. Farthest-point sampling favours the unusual,
    glitches included, so callers should check the picks (``fit_subject`` does).
    """
    total = sum(a.shape[0] for a in arrays)
    step = max(1, total // max_candidates)
    cand = []
    for c, a in enumerate(arrays):
        for f in range(0, a.shape[0], step):
            if 0 < f < a.shape[0] - 1:
                jerk = np.linalg.norm(a[f + 1] - 2 * a[f] + a[f - 1], axis=-1)
                if np.nanmax(jerk, initial=0.0) > max_jerk_m:
                    continue
            cand.append((c, f))
    vis = np.array([np.isfinite(arrays[c][f]).all(axis=-1) for c, f in cand])   # (C, M)
    frac = vis.mean(axis=1)
    keep = frac >= min_visible
    if keep.sum() < count:
        keep = frac >= np.sort(frac)[::-1][min(count, len(frac)) - 1]
    cand = [cf for cf, k in zip(cand, keep) if k]
    vis = vis[keep]
    if len(cand) <= count:
        return cand
    obs = np.stack([np.nan_to_num(arrays[c][f]) for c, f in cand])
    with torch.no_grad():
        init = solver.rigid_init(solver.tensor(obs), torch.as_tensor(vis, device=solver.device))
        local = (init.rotmats[:, 0].transpose(-1, -2)
                 @ (solver.tensor(obs) - init.trans[:, None]).transpose(-1, -2)).transpose(-1, -2)
    desc = np.where(vis[..., None], local.double().cpu().numpy(), 0.0).reshape(len(cand), -1)
    return [cand[i] for i in farthest_point_sampling_nd(desc, count)]


def farthest_point_sampling_nd(points: np.ndarray, count: int) -> np.ndarray:
    """Greedy farthest-point sampling in any dimension, starting at the point nearest the mean.

    ``circle_core.body.sampling`` is 3D only; pose descriptors have 3M dimensions.

    Args:
        points: (N, D).
        count: 1 <= count <= N.
    Returns:
        (count,) int64 indices, in pick order.
    """
    points = np.asarray(points, dtype=np.float64)
    first = int(np.argmin(((points - points.mean(axis=0)) ** 2).sum(axis=1)))
    chosen = [first]
    d2 = ((points - points[first]) ** 2).sum(axis=1)
    for _ in range(1, count):
        i = int(np.argmax(d2))
        chosen.append(i)
        np.minimum(d2, ((points - points[i]) ** 2).sum(axis=1), out=d2)
    return np.array(chosen, dtype=np.int64)


# --- the joint solve -----------------------------------------------------------------------------

@dataclass
class _Stage1Eval:
    cost: float
    state: PoseState
    solver: PoseSolver | None = None
    parts: dict | None = None


def _joint_solve(body, subject: SubjectFit, obs: torch.Tensor, vis: torch.Tensor,
                 state: PoseState, normals: np.ndarray, cfg: FitConfig, annealed: bool = True
                 ) -> tuple[np.ndarray, np.ndarray, PoseState, float]:
    """Levenberg-Marquardt over shape, marker offsets and the K frames' poses together.

    The system has an arrow structure: per-frame pose blocks (69 x 69, the stage II normal
    equations incl. the pose prior) coupled only through the global unknowns g = (shape (S),
    offsets (3M)); the pose blocks are eliminated per frame (Schur complement) and the small
    reduced system in g is solved, then the poses back-substituted. Jacobians: poses analytic
    (``MarkerJacobian``), offsets analytic (``dm/dd = sum_k w_k G_k``), shape by forward-mode
    autodiff through the body model (6 directions).

    Args:
        obs: (K, M, 3) metres (zeros where not visible), vis (K, M) bool, body dtype/device.
        state: initial poses of the K frames.
        normals: (M, 3) rest normals of the markers' vertices.
        annealed: anneal the robust scale and the slide prior (first solve); False starts both
            at their final values (a refinement of a fitted subject).
    Returns:
        shape (S,), offsets (M, 3), poses, final mean marker error (mm).
    """
    dt, dev = body.dtype, body.device
    k_frames, n_markers = vis.shape
    ids = torch.as_tensor(subject.vertex_ids, device=dev)
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=dt, device=dev)
    weights, c, n = t(subject.skin_weights), t(subject.marker_weights), t(normals)
    off = t(subject.layout.offsets_m)
    default = body.default_shape()[0]
    n_shape = default.shape[0]
    # robust scale annealed from a wide start: the initial poses were fit to the default body,
    # whose errors (cm) a tight scale would treat as outliers
    sigmas = [1e-3 * max(cfg.robust_scale_mm, cfg.robust_scale_start_mm * 0.6 ** i
                         if annealed else 0.0) for i in range(cfg.stage1_iterations)]
    visf = vis.to(dt)
    zeros = lambda w: torch.zeros(1, w, dtype=dt, device=dev)
    w_shape = cfg.shape_prior_weight
    # placement priors count once per frame (like the data), so their pull does not fade as
    # frames are added: sigma is then the slide one frame's worth of 1 mm error buys
    per_frame = float(np.sqrt(k_frames))
    w_n = per_frame * 1e-3 / cfg.offset_normal_sigma_m
    # the markers' slide along the skin is released gradually: free from the start, it absorbs
    # the default body's shape error and the solve settles on a wrong shape (seen on synthetic
    # subjects with markers 2 cm off their layout vertex)
    n_it = max(1, cfg.stage1_iterations)
    slide_sigmas = [min(cfg.offset_tangent_sigma_m, cfg.offset_tangent_sigma_start_m
                        * (cfg.offset_tangent_sigma_m / cfg.offset_tangent_sigma_start_m)
                        ** (i / max(1.0, 0.6 * (n_it - 1)))) if annealed
                    else cfg.offset_tangent_sigma_m for i in range(n_it)]
    w_t = per_frame * 1e-3 / slide_sigmas[0]
    nn_t = n[:, :, None] * n[:, None, :]                                      # (M, 3, 3)
    eye3 = torch.eye(3, dtype=dt, device=dev)

    def rest_of(shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rest_v = body(shape[None], zeros(3), zeros(63), zeros(3), vertex_ids=ids).vertices[0]
        return rest_v, body.rest_joints(shape[None])[0]

    def global_cost(shape, d):
        normal = (d * n).sum(-1)
        tangent = d - normal[:, None] * n
        return float((w_shape * (shape - default)).pow(2).sum()
                     + (w_n * (normal - off)).pow(2).sum() + (w_t * tangent).pow(2).sum())

    def evaluate(shape, d, st: PoseState, need: bool, sigma: float) -> _Stage1Eval:
        rest_v, rest_j = rest_of(shape)
        solver = PoseSolver(rest_v + d, weights, c, rest_j, cfg)
        prior_w = solver.prior_weights(vis)
        out = solver._cost_and_system(st, obs, vis, sigma, prior_w, None, need)
        cost = float(out[0].sum()) + global_cost(shape, d)
        if not need:
            return _Stage1Eval(cost, st)
        _, d2, h_pp, g_p, g_rot = out
        m, q, p, g = solver.pose_markers(st)
        e = m - obs                                                          # (K, M, 3)
        s2 = sigma * sigma
        irls = c[None] * visf * (s2 / (s2 + d2)) ** 2                        # (K, M)
        j_pose = solver.jacobian.jacobian(q, p)                              # (K, M, 3, 69)

        def markers_of_shape(sh):
            rv, rj = rest_of(sh)
            gg, pp = posed_skeleton(st.rotmats, rj[None])
            return skin_markers(rv + d, weights, rj, gg, pp, st.trans)[0]
        j_shape = torch.func.jacfwd(markers_of_shape)(shape)                 # (K, M, 3, S)
        j_off = torch.einsum("mk,fkij->fmij", weights, g)                   # (K, M, 3, 3)
        return _Stage1Eval(cost, st, solver, dict(
            h_pp=h_pp, g_p=g_p, g_rot=g_rot, e=e, w=irls, j_pose=j_pose, j_shape=j_shape,
            j_off=j_off))

    def step(shape, d, ev: _Stage1Eval, lam: float):
        f64 = lambda x: x.double()
        pr = ev.parts
        w, e = f64(pr["w"]), f64(pr["e"])
        jp, js, jd = f64(pr["j_pose"]), f64(pr["j_shape"]), f64(pr["j_off"])
        # pose blocks (K, 69, 69) with damping
        h_pp = f64(pr["h_pp"]).permute(2, 0, 1).clone()
        g_p = f64(pr["g_p"]).t()
        diag = torch.diagonal(h_pp, dim1=1, dim2=2)
        diag += lam * diag + 1e-9
        # couplings pose x global: (K, 69, S) and (K, 69, M, 3)
        h_ps = torch.einsum("fmip,fm,fmiq->fpq", jp, w, js)
        h_pd = torch.einsum("fmip,fm,fmiq->fpmq", jp, w, jd)
        h_pg = torch.cat([h_ps, h_pd.reshape(k_frames, 69, -1)], dim=2)      # (K, 69, G)
        # global block
        h_ss = torch.einsum("fmip,fm,fmiq->pq", js, w, js)
        h_sd = torch.einsum("fmip,fm,fmiq->pmq", js, w, jd).reshape(n_shape, -1)
        h_dd_blocks = torch.einsum("fmip,fm,fmiq->mpq", jd, w, jd)            # (M, 3, 3)
        h_dd_blocks = h_dd_blocks + f64(w_n ** 2 * nn_t + w_t ** 2 * (eye3 - nn_t))
        h_ss = h_ss + w_shape ** 2 * torch.eye(n_shape, dtype=torch.float64, device=dev)
        g_s = torch.einsum("fmip,fm,fmi->p", js, w, e) + \
            f64(w_shape ** 2 * (shape - default))
        normal = (d * n).sum(-1)
        g_dp = w_n ** 2 * (normal - off)[:, None] * n + w_t ** 2 * (d - normal[:, None] * n)
        g_d = torch.einsum("fmip,fm,fmi->mp", jd, w, e) + f64(g_dp)
        n_g = n_shape + 3 * n_markers
        h_gg = torch.zeros(n_g, n_g, dtype=torch.float64, device=dev)
        h_gg[:n_shape, :n_shape] = h_ss
        h_gg[:n_shape, n_shape:] = h_sd
        h_gg[n_shape:, :n_shape] = h_sd.t()
        blk = torch.block_diag(*h_dd_blocks)
        h_gg[n_shape:, n_shape:] = blk
        g_g = torch.cat([g_s, g_d.reshape(-1)])
        dg = torch.diagonal(h_gg)
        dg += lam * dg + 1e-9
        # Schur complement on the pose blocks
        x = torch.linalg.solve(h_pp, torch.cat([h_pg, g_p[..., None]], dim=2))   # (K, 69, G+1)
        h_red = h_gg - torch.einsum("fpa,fpb->ab", h_pg, x[..., :n_g])
        g_red = g_g - torch.einsum("fpa,fp->a", h_pg, x[..., n_g])
        delta_g = -torch.linalg.solve(h_red, g_red)
        delta_p = -x[..., n_g] - (x[..., :n_g] @ delta_g)                    # (K, 69)
        new_shape = (shape + delta_g[:n_shape].to(dt)).clamp(0.0, 1.0)
        new_d = d + delta_g[n_shape:].reshape(n_markers, 3).to(dt)
        new_state = PoseSolver.apply(ev.state, delta_p.to(dt).clamp(-1.0, 1.0), pr["g_rot"])
        return new_shape, new_d, new_state

    shape = t(subject.shape).clamp(0.0, 1.0)
    d = t(subject.offsets_m)
    lam = 1e-3
    with torch.no_grad():
        ev = evaluate(shape, d, state, True, sigmas[0])
        for i, sigma in enumerate(sigmas):
            refresh = i > 0 and i % 5 == 0
            if refresh:
                # per-frame pose LM with the current body: cheap, well conditioned, and it
                # re-centres the poses the joint steps move only through the coupled system
                solver = ev.solver
                lam_p = torch.full((k_frames,), cfg.lm_damping, dtype=dt, device=dev)
                st = ev.state
                for _ in range(3):
                    st, lam_p, _ = solver.iterate(st, lam_p, obs, vis, sigma)
                ev = evaluate(shape, d, st, True, sigma)
            if i > 0 and (sigma != sigmas[i - 1] or slide_sigmas[i] != slide_sigmas[i - 1]):
                w_t = per_frame * 1e-3 / slide_sigmas[i]
                ev = evaluate(shape, d, ev.state, True, sigma)
            cand = step(shape, d, ev, lam)
            new = evaluate(*cand, need=False, sigma=sigma)
            logger.debug("stage I LM: cost %.6g -> %.6g (lambda %.1e, sigma %.0f mm)", ev.cost,
                         new.cost, lam, sigma * 1e3)
            if new.cost < ev.cost:
                shape, d = cand[0], cand[1]
                improvement = (ev.cost - new.cost) / max(ev.cost, 1e-30)
                ev = evaluate(shape, d, cand[2], True, sigma)
                lam = max(lam * 0.3, 1e-7)
                if improvement < 1e-6 and i >= 0.6 * n_it:
                    break
            else:
                lam *= 10.0
                if lam > 1e6:
                    break
        rest_v, rest_j = rest_of(shape)
        solver = PoseSolver(rest_v + d, weights, c, rest_j, cfg)
        dist = solver.marker_distances(ev.state, obs) * 1000.0
        err = float((dist * visf).sum() / visf.sum().clamp(min=1.0))
    return (shape.double().cpu().numpy(), d.double().cpu().numpy(), ev.state, err)


def _glitched(solver: PoseSolver, state: PoseState, obs: torch.Tensor, vis: torch.Tensor,
              cfg: FitConfig) -> torch.Tensor:
    """(K,) bool: frames where a marker is beyond ``outlier_mm`` and 5x the frame's median."""
    with torch.no_grad():
        dist = solver.marker_distances(state, obs) * 1000.0
    masked = torch.where(vis, dist, torch.full_like(dist, float("nan")))
    frame_med = masked.nanmedian(dim=1).values                               # (K,)
    # a marker misplaced in the layout is off in every frame (stage I's job to fix), a glitch
    # only in a few: compare with the marker's own typical error too
    marker_med = masked.nanmedian(dim=0).values                              # (M,)
    far = (dist > torch.clamp(5.0 * frame_med[:, None], min=cfg.outlier_mm)) & \
        (dist > 3.0 * torch.nan_to_num(marker_med, nan=0.0)[None] + 10.0)
    return (vis & far).any(dim=1)


def fit_subject(clips: Sequence, layout: MarkerLayout, body, config: FitConfig | None = None,
                progress: ProgressFn | None = None) -> SubjectFit:
    """Stage I: shape and latent markers of one subject from their clips.

    Args:
        clips: MarkerData of the subject's clips (``labels``, ``markers`` (F, M, 3) metres Y-up
            with NaN gaps, ``rate_hz``, optional ``path``).
        layout: the marker layout (labels the clips lack are dropped with a warning).
        body: the body model (its dtype / device are used for the joint solve).
        config: FitConfig.
    Returns:
        SubjectFit (its ``report`` lists frames used, errors, dropped labels).
    Raises:
        FitError: fewer than ``min_markers_clip`` layout labels appear in the clips, or no
            frame shows enough of them.
    """
    cfg = (config or FitConfig()).validate()
    with cfg.threads():
        return _fit_subject(clips, layout, body, cfg, progress)


def _fit_subject(clips: Sequence, layout: MarkerLayout, body, cfg: FitConfig,
                 progress: ProgressFn | None) -> SubjectFit:
    t0 = time.perf_counter()
    if not clips:
        raise FitError(None, "stage I needs at least one clip", where="clips")
    layout.check_body(body)
    arrays, present = _gather(clips, layout)
    seen = np.any(present, axis=0)
    dropped = [m.label for m, s in zip(layout.markers, seen) if not s]
    keep = np.flatnonzero(seen)
    paths = [getattr(c, "path", None) for c in clips]
    if len(keep) < cfg.min_markers_clip:
        raise FitError(paths[0], f"only {len(keep)} of layout {layout.name!r}'s {len(layout)} "
                                 f"labels appear in the clips, need {cfg.min_markers_clip}; "
                                 f"missing {dropped[:12]}", where="labels")
    if dropped:
        logger.warning("stage I: %d layout markers absent from every clip, fit without them: %s",
                       len(dropped), ", ".join(dropped))
    sub_layout = layout.subset(keep)
    arrays = [a[:, keep] for a in arrays]
    subject = subject_from_layout(sub_layout, body)
    normals = rest_normals(body, body.default_shape(), sub_layout.vertex_ids)
    solver_cfg = FitConfig(**{**cfg.to_dict(), "device": str(body.device).split(":")[0]
                              if body.device.type == "cpu" else str(body.device),
                              "dtype": str(body.dtype).replace("torch.", "")})

    def solver_of(subj: SubjectFit) -> PoseSolver:
        t = lambda x: torch.as_tensor(np.asarray(x), dtype=body.dtype, device=body.device)
        return PoseSolver(t(subj.rest_positions), t(subj.skin_weights), t(subj.marker_weights),
                          t(subj.rest_joints), solver_cfg)

    solver = solver_of(subject)
    # twice the frames needed, in pick order: the first K are solved, the rest stand in for
    # picks that turn out glitched (farthest-point sampling favours the unusual)
    picks = select_frames(arrays, solver, 2 * cfg.stage1_frames, cfg.stage1_min_visible)
    picks = [cf for cf in picks
             if np.isfinite(arrays[cf[0]][cf[1]]).all(axis=-1).sum() >= cfg.min_markers_frame]
    if not picks:
        raise FitError(paths[0], f"no frame shows {cfg.min_markers_frame} layout markers",
                       where="stage I frames")

    def frames_of(cfs):
        o = np.stack([arrays[c][f] for c, f in cfs])
        v = np.isfinite(o).all(axis=-1)
        return solver.tensor(np.where(v[..., None], o, 0.0)), torch.as_tensor(v, device=body.device)

    chosen, reserve = picks[:cfg.stage1_frames], picks[cfg.stage1_frames:]
    obs, vis = frames_of(chosen)
    report(progress, 0, cfg.stage1_rounds + 1, "stage I: initial poses")
    state, err0 = solver.solve_with_recovery(obs, vis)
    logger.debug("stage I initial per-frame errors (mm): %s", err0.cpu().numpy().round(1))
    history = [round(float(err0.mean()), 3)]
    # A marker far off in every frame already with the default body (a layout placing it a
    # hand's width from where it is) would drag the wide-scale start of the solve: it sits out
    # the first round and rejoins under the tight scale.
    with torch.no_grad():
        d0 = solver.marker_distances(state, obs) * 1000.0
    typical0 = torch.where(vis, d0, torch.full_like(d0, float("nan"))).nanmedian(dim=0).values
    typical0 = torch.nan_to_num(typical0, nan=0.0)
    suspect = typical0 > torch.clamp(4.0 * typical0.median(), min=2.0 * cfg.outlier_mm)
    logger.debug("stage I: suspect markers %s",
                 [sub_layout.labels[i] for i in torch.nonzero(suspect).flatten().tolist()])
    dropped_frames: list[tuple[int, int]] = []
    err = float("nan")
    done = 0

    def run_round(use_vis: torch.Tensor, annealed: bool) -> None:
        nonlocal subject, state, err, done, solver
        if done > 0:  # poses first, with the current body
            solver = solver_of(subject)
            lam = torch.full((obs.shape[0],), cfg.lm_damping, dtype=body.dtype,
                             device=body.device)
            for _ in range(4):
                state, lam, _ = solver.iterate(state, lam, obs, use_vis,
                                               1e-3 * cfg.robust_scale_mm)
        shape, offsets, state, err = _joint_solve(body, subject, obs, use_vis, state, normals,
                                                  cfg, annealed=annealed)
        subject = subject_from_layout(sub_layout, body, shape=shape, offsets_m=offsets)
        history.append(round(err, 3))
        done += 1
        report(progress, done, cfg.stage1_rounds + 1, f"stage I: round {done}")

    # 1. the joint solve (suspect markers sit out)
    for _ in range(cfg.stage1_rounds):
        run_round(vis & ~suspect[None], annealed=True)
    # 2. with the fitted body, a frame with a marker far off while the others fit is a glitch
    #    (swap, ghost, jump): such frames are replaced once from the reserve and solved again
    solver = solver_of(subject)
    bad = _glitched(solver, state, obs, vis, cfg)
    if bad.any() and reserve:
        good_idx = torch.nonzero(~bad).flatten()
        dropped_frames = [chosen[i] for i in torch.nonzero(bad).flatten().tolist()]
        r_obs, r_vis = frames_of(reserve)
        r_state, _ = solver.solve_with_recovery(r_obs, r_vis)
        r_ok = torch.nonzero(~_glitched(solver, r_state, r_obs, r_vis, cfg)).flatten()
        r_ok = r_ok[:int(bad.sum())]
        chosen = [chosen[i] for i in good_idx.tolist()] + [reserve[i] for i in r_ok.tolist()]
        obs = torch.cat([obs[good_idx], r_obs[r_ok]])
        vis = torch.cat([vis[good_idx], r_vis[r_ok]])
        state = PoseState(torch.cat([state.rotmats[good_idx], r_state.rotmats[r_ok]]),
                          torch.cat([state.trans[good_idx], r_state.trans[r_ok]]))
        logger.debug("stage I: replaced glitched frames %s", dropped_frames)
        run_round(vis & ~suspect[None], annealed=True)
    # 3. the suspects rejoin under the tight scale (those still far off are dropped below)
    if suspect.any():
        run_round(vis, annealed=False)
    # per-marker residual on the chosen frames, with the final subject
    solver = solver_of(subject)
    with torch.no_grad():
        dist = solver.marker_distances(state, obs) * 1000.0
    per_marker = (dist * vis).sum(0) / vis.sum(0).clamp(min=1)
    masked = torch.where(vis, dist, torch.full_like(dist, float("nan")))
    typical = torch.nan_to_num(masked.nanmedian(dim=0).values, nan=0.0).cpu().numpy()
    # a marker the body cannot reach in most frames sits somewhere the layout does not say
    # (beyond what its latent slide can fix): it would be an outlier in every frame, so the
    # subject drops it (warn level) rather than flag every frame
    unfit = [i for i, e in enumerate(typical) if e > 0.5 * cfg.outlier_mm]
    unfit_labels = [sub_layout.labels[i] for i in unfit]
    if unfit and len(sub_layout) - len(unfit) >= cfg.min_markers_clip:
        logger.warning("stage I: markers %s stay %s mm from the fitted body; fit without them",
                       unfit_labels, [round(float(typical[i]), 1) for i in unfit])
        keep_m = [i for i in range(len(sub_layout)) if i not in unfit]
        subject = SubjectFit(subject.shape, sub_layout.subset(keep_m), subject.offsets_m[keep_m],
                             subject.rest_positions[keep_m], subject.skin_weights[keep_m],
                             subject.rest_joints, subject.body_model)
    else:
        unfit_labels = []
    offsets = subject.offsets_m
    normals_kept = rest_normals(body, body.default_shape(), subject.vertex_ids)
    tangent = offsets - (offsets * normals_kept).sum(-1, keepdims=True) * normals_kept
    subject.report = {
        "frames": [{"clip": int(c), "frame": int(f)} for c, f in chosen],
        "clip_paths": [None if p is None else str(p) for p in paths],
        "markers": len(subject.layout),
        "markers_dropped": dropped,
        "markers_unfit": unfit_labels,
        "frames_rejected": [{"clip": int(c), "frame": int(f)} for c, f in dropped_frames],
        "marker_error_mm_by_round": history,
        "mean_marker_error_mm": round(err, 3),
        "per_marker_error_mm": {lab: round(float(e), 2)
                                for lab, e in zip(sub_layout.labels, per_marker.cpu().numpy())},
        "marker_slide_mm_mean": round(float(np.linalg.norm(tangent, axis=1).mean() * 1000), 2),
        "shape": {lab: round(float(v), 4) for lab, v in zip(body.shape_labels, subject.shape)},
        "seconds": round(time.perf_counter() - t0, 2),
    }
    report(progress, cfg.stage1_rounds + 1, cfg.stage1_rounds + 1, "stage I: done")
    return subject


__all__ = ["SubjectFit", "fit_subject", "subject_from_layout", "select_frames", "rest_normals"]
