"""The marker fitter against ground truth: synthetic clips, the studio, the Plug-in Gait sample.

Fast tests use ``circle_core.fitting.synthetic`` (clips skinned from a known subject: truth for
every joint) and check properties of the pieces: the analytic Jacobian and normal equations
against autograd / dense algebra in float64, the tree-ordered solver against LAPACK, the latent
marker model against the body model's own skinning, layout JSON validation and label matching,
stage I recovering a random body with markers slid off their layout vertices, stage II staying
accurate through gaps and label swaps and flagging what it cannot fit, and the body ``.npz``.
The slow tests fit a studio session (>= 100 clips for the acceptance figure) and the real
Plug-in Gait sample.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from circle_core.atomic import load_npz
from circle_core.body import load_body_model
from circle_core.body.base import posed_skeleton
from circle_core.errors import ConfigError, FitError, PipelineError, SchemaError
from circle_core.fitting import (
    FEW_MARKERS,
    OUTLIERS,
    FitConfig,
    MarkerLayout,
    MarkerSpec,
    SubjectFit,
    fit_clip,
    fit_subject,
    load_layout,
    shipped_layouts,
    subject_from_layout,
    write_body_npz,
)
from circle_core.fitting.latent import (
    MarkerJacobian,
    MarkerSkinning,
    body_skin_weights,
    skin_markers,
    tree_solve,
)
from circle_core.fitting.layout import LAYOUTS_DIR, build_layouts
from circle_core.fitting.priors import PosePrior, right_jacobian_inverse
from circle_core.fitting.synthetic import make_clip, perturbed_subject
from circle_core.rotations import axis_angle_to_matrix, matrix_to_axis_angle

torch.set_num_threads(1)

PIG_SAMPLE = "PiG_Motion-FlatFoot-Full.c3d"


@pytest.fixture(scope="module")
def body():
    return load_body_model("anny")


@pytest.fixture(scope="module")
def body64():
    return load_body_model("anny", dtype=torch.float64)


@pytest.fixture(scope="module")
def studio_layout():
    return load_layout("studio")


@pytest.fixture(scope="module")
def true_subject(body, studio_layout):
    return perturbed_subject(studio_layout, body, np.random.default_rng(0))


def joint_error_mm(fit, joints) -> np.ndarray:
    """(N,) mean 22-joint distance per frame, mm."""
    return np.linalg.norm(fit.joints - joints, axis=-1).mean(axis=1) * 1000.0


# --- layouts -----------------------------------------------------------------------------------

def test_shipped_layouts_load_and_fit_the_body(body):
    assert {"plug-in-gait", "studio"} <= set(shipped_layouts())
    pig = load_layout("plug-in-gait")
    assert len(pig) == 39 and pig.labels[:2] == ["LFHD", "RFHD"]
    studio = load_layout("studio")
    assert len(studio) >= 50 and set(pig.labels) <= set(studio.labels)
    for layout in (pig, studio):
        layout.check_body(body)
        assert np.all(layout.offsets_m == pytest.approx(0.0095))
        # anatomical sanity on the rest body: left markers at -X, right at +X, head on top
        rest = body.rest_vertices(body.default_shape())[0].numpy()
        pos = {lab: rest[v] for lab, v in zip(layout.labels, layout.vertex_ids)}
        for lab, p in pos.items():
            if lab[0] in "LR":
                assert p[0] * (1 if lab[0] == "R" else -1) > 0, lab
        assert pos["LFHD"][1] > pos["C7"][1] > pos["STRN"][1] > pos["LASI"][1] > pos["LKNE"][1]
        assert pos["LHEE"][2] > pos["LTOE"][2]        # heel behind the toe (-Z is forward)
        assert pos["CLAV"][2] < pos["C7"][2]          # sternum in front of the spine


def test_layout_build_is_reproducible(body, tmp_path):
    written = build_layouts(body, tmp_path)
    for path in written:
        assert json.loads(path.read_text()) == json.loads((LAYOUTS_DIR / path.name).read_text())


def test_layout_json_round_trip_and_validation(tmp_path):
    layout = load_layout("plug-in-gait")
    path = layout.save(tmp_path / "mine.json")
    again = load_layout(path)
    assert again.labels == layout.labels and np.array_equal(again.vertex_ids, layout.vertex_ids)
    obj = layout.to_json()
    bad = json.loads(json.dumps(obj))
    bad["markers"][3]["vertex"] = 10 ** 6
    with pytest.raises(SchemaError, match=r"markers\[3\]\.vertex"):
        MarkerLayout.from_json(bad, "x.json")
    bad = json.loads(json.dumps(obj))
    bad["markers"][5]["label"] = bad["markers"][4]["label"]
    with pytest.raises(SchemaError, match="twice"):
        MarkerLayout.from_json(bad, "x.json")
    bad = json.loads(json.dumps(obj))
    del bad["markers"][0]["label"]
    with pytest.raises(SchemaError, match="label"):
        MarkerLayout.from_json(bad, "x.json")
    with pytest.raises(SchemaError, match="format"):
        MarkerLayout.from_json({**obj, "format": "other/1"}, "x.json")
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(SchemaError, match="not valid JSON"):
        load_layout(tmp_path / "broken.json")
    with pytest.raises(SchemaError, match="no layout"):
        load_layout("no-such-layout")


def test_layout_matches_vicon_labels():
    layout = MarkerLayout("t", "anny", 100, [MarkerSpec("LFHD", 1), MarkerSpec("RFHD", 2),
                                             MarkerSpec("C7", 3)])
    m = layout.match(["Subj:rfhd", "LHipAngles", "Subj:LFHD", "Subj:LFHD", "*12"])
    assert m.layout_index.tolist() == [0, 1] and m.data_index.tolist() == [2, 0]
    assert m.missing == ["C7"] and m.duplicates == ["Subj:LFHD"]
    assert m.unused == ["LHipAngles", "*12"]


def test_plug_in_gait_layout_covers_the_sample(samples_dir):
    from circle_core.io.c3d import read_c3d

    data = read_c3d(samples_dir / PIG_SAMPLE)
    m = load_layout("plug-in-gait").match(data.labels)
    # the sample has the full-body set without the upper-arm / forearm wands
    assert len(m.layout_index) == 35
    assert sorted(m.missing) == ["LFRM", "LUPA", "RFRM", "RUPA"]


# --- the latent-marker model and its Jacobian ------------------------------------------------

def _random_pose(n: int, seed: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    aa = torch.randn(n, 22, 3, generator=g, dtype=dtype) * 0.4
    trans = torch.randn(n, 3, generator=g, dtype=dtype)
    return axis_angle_to_matrix(aa), trans


def test_latent_marker_with_zero_offset_is_the_body_vertex(body64, studio_layout):
    shape = body64.default_shape()
    ids = torch.as_tensor(studio_layout.vertex_ids)
    rot, trans = _random_pose(5, 0)
    aa = matrix_to_axis_angle(rot)
    expected = body64(shape, aa[:, 0], aa[:, 1:], trans, vertex_ids=ids).vertices
    rest_j = body64.rest_joints(shape)[0]
    zero = lambda k: torch.zeros(1, k, dtype=torch.float64)  # noqa: E731
    rest_v = body64(shape, zero(3), zero(63), zero(3), vertex_ids=ids).vertices[0]
    weights = body_skin_weights(body64, studio_layout.vertex_ids)
    g, p = posed_skeleton(rot, rest_j[None])
    dense, _ = skin_markers(rest_v, weights, rest_j, g, p, trans)
    sparse, _ = MarkerSkinning(rest_v, weights, rest_j)(g, p, trans)
    assert torch.allclose(dense, expected, atol=1e-6)
    assert torch.allclose(sparse, dense, atol=1e-12)


def test_analytic_jacobian_and_normal_equations(body64, studio_layout):
    shape = body64.default_shape()
    rest_j = body64.rest_joints(shape)[0]
    zero = lambda k: torch.zeros(1, k, dtype=torch.float64)  # noqa: E731
    rest_p = body64(shape, zero(3), zero(63), zero(3),
                    vertex_ids=torch.as_tensor(studio_layout.vertex_ids)).vertices[0] + 0.01
    weights = body_skin_weights(body64, studio_layout.vertex_ids)
    skin = MarkerSkinning(rest_p, weights, rest_j)
    jac = MarkerJacobian(skin)
    rot, trans = _random_pose(3, 1)
    g, p = posed_skeleton(rot, rest_j[None])
    m, q = skin(g, p, trans)
    analytic = jac.jacobian(q, p)                                            # (B, M, 3, 69)

    def markers_after(step, b):
        omega = step[:66].reshape(22, 3)
        delta = (g[b].transpose(-1, -2) @ omega[..., None])[..., 0]
        r = rot[b:b + 1] @ axis_angle_to_matrix(delta)[None]
        gg, pp = posed_skeleton(r, rest_j[None])
        return skin(gg, pp, trans[b:b + 1] + step[66:])[0][0].reshape(-1)

    for b in range(3):
        numeric = torch.autograd.functional.jacobian(
            lambda s: markers_after(s, b), torch.zeros(69, dtype=torch.float64))
        assert torch.allclose(analytic[b].reshape(-1, 69), numeric, atol=1e-10)
    gen = torch.Generator().manual_seed(2)
    e = torch.randn(m.shape, generator=gen, dtype=torch.float64)
    w = torch.rand(m.shape[:2], generator=gen, dtype=torch.float64)
    h, grad = jac.normal_equations(q, p, e, w)
    jf = analytic.reshape(3, -1, 69)
    wf = w.repeat_interleave(3, dim=1)
    h_dense = jf.transpose(1, 2) @ (jf * wf[..., None])
    g_dense = (jf.transpose(1, 2) @ (wf * e.reshape(3, -1))[..., None])[..., 0]
    assert torch.allclose(h.permute(2, 0, 1), h_dense, atol=1e-10)
    assert torch.allclose(grad.t(), g_dense, atol=1e-10)


def test_tree_solve_matches_lapack(body64, studio_layout):
    # a genuine fitter system: J^T W J of the markers + a prior-like diagonal
    shape = body64.default_shape()
    rest_j = body64.rest_joints(shape)[0]
    weights = body_skin_weights(body64, studio_layout.vertex_ids)
    rest_p = torch.randn(len(studio_layout), 3, dtype=torch.float64) * 0.1 + 1.0
    skin = MarkerSkinning(rest_p, weights, rest_j)
    rot, trans = _random_pose(50, 3)
    g, p = posed_skeleton(rot, rest_j[None])
    _, q = skin(g, p, trans)
    gen = torch.Generator().manual_seed(4)
    w = torch.rand(50, len(studio_layout), generator=gen, dtype=torch.float64)
    h, _ = MarkerJacobian(skin).normal_equations(q, p, torch.zeros(50, len(studio_layout), 3,
                                                                   dtype=torch.float64), w)
    h = h + 1e-4 * torch.eye(69, dtype=torch.float64)[..., None]
    rhs = torch.randn(69, 50, generator=gen, dtype=torch.float64)
    expected = torch.linalg.solve(h.permute(2, 0, 1), rhs.t())
    pattern = MarkerJacobian(skin).block_pattern
    # markers bound to sibling joints (a hip marker on pelvis + thigh) couple siblings
    assert pattern[1, 3] and not pattern[20, 21]
    x, ok = tree_solve(h.clone(), rhs, pattern)
    assert ok.all()
    assert ((x - expected).abs().max() / expected.abs().max()).item() < 1e-9
    # a non-positive-definite system is reported, not solved into garbage
    bad = h.clone()
    bad[5, 5, 0] = -1.0
    x, ok = tree_solve(bad, rhs, pattern)
    assert not ok[0] and ok[1:].all() and torch.all(x[0] == 0)


def test_right_jacobian_inverse_linearises_the_log():
    gen = torch.Generator().manual_seed(5)
    theta = torch.randn(20, 3, generator=gen, dtype=torch.float64)
    theta = theta / theta.norm(dim=1, keepdim=True) * torch.linspace(1e-4, 2.8, 20)[:, None]
    delta = torch.randn(20, 3, generator=gen, dtype=torch.float64) * 1e-6
    exact = matrix_to_axis_angle(axis_angle_to_matrix(theta) @ axis_angle_to_matrix(delta))
    linear = theta + (right_jacobian_inverse(theta) @ delta[..., None])[..., 0]
    assert torch.allclose(exact, linear, atol=1e-10)


def test_prior_is_zero_at_rest_and_limits_bind_only_outside(body):
    prior = PosePrior.build(body.rest_joints(body.default_shape())[0], dtype=torch.float64)
    rest = torch.zeros(1, 22, 3, dtype=torch.float64)
    assert prior.cost(rest, torch.tensor([0.004], dtype=torch.float64), 0.2).item() == 0.0
    knee = 4  # left knee: flexion is -X, hyper-extension +X
    bent = rest.clone()
    bent[0, knee, 0] = -1.5
    over = rest.clone()
    over[0, knee, 0] = 0.6
    w0 = torch.tensor([0.0], dtype=torch.float64)
    assert prior.cost(bent, w0, 0.2).item() == 0.0
    assert prior.cost(over, w0, 0.2).item() > 0.0
    h, g, cost = prior.normal_equations(over, w0, 0.2)
    assert cost.item() == pytest.approx(prior.cost(over, w0, 0.2).item())
    assert g[0, knee, 0] > 0  # the gradient pushes the knee back


# --- stage II ------------------------------------------------------------------------------------

def test_stage2_recovers_the_truth_through_gaps_and_swaps(body, true_subject):
    clip = make_clip(body, true_subject, n_frames=360, seed=7, noise_mm=0.7, gap_rate=0.1,
                     swap_pairs=2)
    fit = fit_clip(clip, true_subject, body, FitConfig(device="cpu"))
    err = joint_error_mm(fit, clip.truth_joints)
    assert fit.num_frames == 360 and fit.report["frames"] == 360
    assert np.nanmean(fit.marker_error_mm) < 1.5          # noise: 0.7 mm per axis
    assert err[~clip.swapped].mean() < 3.0 and err.max() < 10.0
    # the swapped pair is rejected where it is swapped, and those frames say so
    flagged = (fit.quality & OUTLIERS) > 0
    assert flagged[clip.swapped].mean() > 0.8
    assert flagged[~clip.swapped].mean() < 0.05
    for arr in (fit.root_orient, fit.pose_body, fit.trans, fit.joints):
        assert np.all(np.isfinite(arr))


def test_stage2_flags_frames_without_markers_and_keeps_them_finite(body, true_subject):
    clip = make_clip(body, true_subject, n_frames=240, seed=8, gap_rate=0.0)
    clip.markers[100:110] = np.nan          # everything occluded
    clip.markers[150:155, 5:] = np.nan      # 5 markers left: below min_markers_frame
    fit = fit_clip(clip, true_subject, body, FitConfig(device="cpu"))
    few = (fit.quality & FEW_MARKERS) > 0
    assert few[100:110].all() and few[150:155].all() and few.sum() == 15
    assert np.isnan(fit.marker_error_mm[100:110]).all()
    assert np.isfinite(fit.marker_error_mm[150:155]).all()
    assert np.all(np.isfinite(fit.joints)) and np.all(np.isfinite(fit.pose_body))
    # interpolated across a 10-frame hole (83 ms): still close to the truth
    assert joint_error_mm(fit, clip.truth_joints)[100:110].max() < 30.0
    assert fit.report["frames_few_markers"] == 15


def test_stage2_span_and_bad_input(body, true_subject):
    clip = make_clip(body, true_subject, n_frames=200, seed=9, gap_rate=0.0)
    part = fit_clip(clip, true_subject, body, FitConfig(device="cpu"), frames=slice(50, 150))
    assert part.num_frames == 100 and part.frame_start == 50
    assert joint_error_mm(part, clip.truth_joints[50:150]).mean() < 3.0
    # a file missing some layout labels fits with the rest and says which
    keep = [i for i, lab in enumerate(clip.labels) if lab not in ("LFIN", "RFIN", "C7")]
    fewer = make_clip(body, true_subject, n_frames=120, seed=9, gap_rate=0.0)
    fewer.labels = [clip.labels[i] for i in keep]
    fewer.markers = fewer.markers[:, keep]
    fit = fit_clip(fewer, true_subject, body, FitConfig(device="cpu"))
    assert sorted(fit.report["markers_missing_from_file"]) == ["C7", "LFIN", "RFIN"]
    assert joint_error_mm(fit, fewer.truth_joints).mean() < 4.0
    # too few labels: a typed error naming the file
    fewer.labels = [f"X{i}" for i in range(len(keep))]
    fewer.path = "clip.c3d"
    with pytest.raises(FitError, match="clip.c3d.*marker labels"):
        fit_clip(fewer, true_subject, body, FitConfig(device="cpu"))
    # nothing visible anywhere: a typed error, not NaN parameters
    blind = make_clip(body, true_subject, n_frames=30, seed=9, gap_rate=0.0)
    blind.markers[:] = np.nan
    with pytest.raises(FitError, match="no frame"):
        fit_clip(blind, true_subject, body, FitConfig(device="cpu"))


def test_config_validation():
    with pytest.raises(ConfigError, match="robust_scale_mm"):
        FitConfig(robust_scale_mm=0).validate()
    with pytest.raises(ConfigError, match="unknown fit settings"):
        FitConfig.from_dict({"iterations": 3})
    assert FitConfig.from_dict(FitConfig().to_dict()) == FitConfig()
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA"):
            FitConfig(device="cuda").torch_device()
        assert FitConfig(device="auto").torch_device().type == "cpu"


# --- stage I -------------------------------------------------------------------------------------

def test_stage1_recovers_shape_and_slid_markers(body, studio_layout):
    """A random body whose markers sit up to 2 cm off the layout's vertices."""
    rng = np.random.default_rng(1)
    truth = perturbed_subject(studio_layout, body, rng, slide_m=0.02)
    clips = [make_clip(body, truth, n_frames=300, seed=20 + i) for i in range(3)]
    subject = fit_subject(clips, studio_layout, body, FitConfig(device="cpu"))
    rel = lambda j: j - j[0]  # noqa: E731 (rest joints relative to the pelvis)
    bones_mm = np.linalg.norm(rel(subject.rest_joints) - rel(truth.rest_joints), axis=1) * 1000
    assert bones_mm.mean() < 8.0
    assert subject.report["mean_marker_error_mm"] < 1.5
    assert np.all((subject.shape >= 0) & (subject.shape <= 1))
    test = make_clip(body, truth, n_frames=240, seed=30)
    fit = fit_clip(test, subject, body, FitConfig(device="cpu"))
    assert joint_error_mm(fit, test.truth_joints).mean() < 6.0
    assert np.nanmean(fit.marker_error_mm) < 2.0
    # the subject survives a JSON round trip
    again = SubjectFit.from_json(json.loads(json.dumps(subject.to_json())))
    assert np.allclose(again.rest_positions, subject.rest_positions)
    assert again.labels == subject.labels


def test_stage1_errors(body, studio_layout):
    clip = make_clip(body, subject_from_layout(studio_layout, body), n_frames=20, seed=1)
    clip.labels = [f"X{i}" for i in range(len(clip.labels))]
    clip.path = "s/c.c3d"
    with pytest.raises(FitError, match="labels"):
        fit_subject([clip], studio_layout, body, FitConfig(device="cpu"))
    with pytest.raises(FitError, match="at least one clip"):
        fit_subject([], studio_layout, body)


# --- the body npz ------------------------------------------------------------------------------

def test_body_npz_has_the_amass_keys(body, true_subject, tmp_path):
    clip = make_clip(body, true_subject, n_frames=60, seed=3, gap_rate=0.0)
    fit = fit_clip(clip, true_subject, body, FitConfig(device="cpu"))
    path = write_body_npz(tmp_path / "c.npz", fit, true_subject, clip.rate_hz, body)
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    n = 60
    assert d["trans"].shape == (n, 3) and d["root_orient"].shape == (n, 3)
    assert d["pose_body"].shape == (n, 63) and d["poses"].shape == (n, 165)
    assert np.array_equal(d["poses"][:, :3], d["root_orient"])
    assert np.array_equal(d["poses"][:, 3:66], d["pose_body"])
    assert np.all(d["poses"][:, 66:] == 0)
    assert d["joints"].shape == (n, 22, 3) and d["marker_error_mm"].shape == (n,)
    assert d["quality"].dtype == np.uint8 and d["quality"].shape == (n,)
    assert str(d["body_model"]) == "anny" and float(d["mocap_frame_rate"]) == 120.0
    assert d["betas"].shape == (6,) and np.allclose(d["betas"], d["phenotype"])
    assert str(d["gender"]) in ("male", "female", "neutral")
    assert list(d["frame_range"]) == [0, n]
    # the joints are the body model's joints of the written parameters
    out = body(torch.as_tensor(d["betas"])[None], torch.as_tensor(d["root_orient"]),
               torch.as_tensor(d["pose_body"]), torch.as_tensor(d["trans"]),
               return_vertices=False)
    assert np.abs(out.joints.numpy() - d["joints"]).max() < 1e-4
    fit.pose_body[3, 5] = np.nan
    with pytest.raises(PipelineError, match="pose_body"):
        write_body_npz(tmp_path / "bad.npz", fit, true_subject, clip.rate_hz, body)
    assert not (tmp_path / "bad.npz").exists()


# --- real data and the studio (slow) ---------------------------------------------------------

def test_plug_in_gait_sample_fits(body, samples_dir, tmp_path):
    from circle_core.io.c3d import read_c3d

    data = read_c3d(samples_dir / PIG_SAMPLE)
    subject = fit_subject([data], load_layout("plug-in-gait"), body, FitConfig(device="cpu"))
    assert sorted(subject.report["markers_dropped"]) == ["LFRM", "LUPA", "RFRM", "RUPA"]
    fit = fit_clip(data, subject, body, FitConfig(device="cpu"))
    # real skin and marker wobble: a few mm, no frame lost
    assert 0.5 < fit.report["mean_marker_error_mm"] < 5.0
    assert fit.report["frames_few_markers"] == 0
    write_body_npz(tmp_path / "pig.npz", fit, subject, data.rate_hz, body)
    assert load_npz(tmp_path / "pig.npz")["joints"].shape == (data.markers.shape[0], 22, 3)


def _studio_accuracy(body, session: Path, layout_name: str = "studio") -> dict:
    from circle_core.io.c3d import read_c3d

    files = sorted((session / "mocap").glob("*.c3d"))
    clips = [read_c3d(f) for f in files]
    offset = np.asarray(json.loads((session / "truth" / "session.json").read_text())
                        ["planar_offset_m"])
    clips_json = json.loads((session / "truth" / "clips.json").read_text())
    subject = fit_subject(clips, load_layout(layout_name), body, FitConfig(device="cpu"))
    marker, joint, joint_clean = [], [], []
    for f, c in zip(files, clips):
        fit = fit_clip(c, subject, body, FitConfig(device="cpu"))
        truth = load_npz(session / "truth" / f"{f.stem}.npz")
        err = joint_error_mm(fit, truth["joints"] - offset)   # truth is in the scene frame
        marker.append(fit.marker_error_mm)
        joint.append(err)
        swap = clips_json[f.stem].get("fault_details", {}).get("marker_swap")
        clean = np.ones(len(err), dtype=bool)
        if swap:
            clean[swap["frames"][0]:swap["frames"][1]] = False
        joint_clean.append(err[clean])
    return {"clips": len(clips), "marker_mm": float(np.nanmean(np.concatenate(marker))),
            "joint_mm": float(np.concatenate(joint).mean()),
            "joint_unaffected_mm": float(np.concatenate(joint_clean).mean())}


@pytest.mark.slow
def test_studio_session_small(body, tmp_path_factory):
    from circle_core.studio import StudioConfig, run_studio

    work = tmp_path_factory.mktemp("fit_studio")
    (session,) = run_studio(work / "raw", work / "scenes",
                            StudioConfig(sessions=1, sequences=3, seed=5, gap_rate=0.1,
                                         swap_rate=1.0))
    acc = _studio_accuracy(body, session)
    assert acc["marker_mm"] <= 5.0 and acc["joint_mm"] <= 15.0
    assert acc["joint_unaffected_mm"] <= 15.0


@pytest.mark.acceptance
def test_studio_hundred_clips_acceptance(body, tmp_path_factory):
    """The issue's figure: >= 100 studio clips, 10 % gaps, default noise, swaps."""
    from circle_core.studio import StudioConfig, run_studio

    work = tmp_path_factory.mktemp("fit_studio100")
    sessions = run_studio(work / "raw", work / "scenes",
                          StudioConfig(sessions=5, sequences=13, subjects=5, seed=3,
                                       gap_rate=0.1, swap_rate=0.5))
    results = [_studio_accuracy(body, s) for s in sessions]
    clips = sum(r["clips"] for r in results)
    assert clips >= 100
    for r in results:
        assert r["marker_mm"] <= 5.0 and r["joint_mm"] <= 15.0
        assert r["joint_unaffected_mm"] <= 15.0
