"""Statistical shape model: build, project, synthesise, save/load, pictures.

The cohort is the real MyoHand (29 bones, decimated to the paper's 7.2k vertices) warped
by three known, smooth, mutually orthogonal shape fields, then moved by a random rigid
motion per bone (a pose the model must remove) plus small noise.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skelmorph.frames import with_positions
from skelmorph.model import TemplateError
from skelmorph.skeleton import count_cycles
from skelmorph.statistics import (
    ShapeModel,
    ShapeModelError,
    align_to_mean,
    build_shape_model,
    principal_angles,
    project,
    project_reference,
    reconstruction_error,
    render_modes,
    scaling_model,
    scores,
    synthesise,
    transform_points,
    transform_points_reference,
    without_bone_motion,
)

AMPLITUDES = (4.0, 2.0, 1.0)  # mm, area-weighted RMS of each generating field
N_INSTANCES = 20
# the arrays of a saved model (module docstring of skelmorph.statistics, "File format")
ARRAY_NAMES = ("mean", "modes", "sigma", "explained_variance_ratio", "vertex_bone", "faces",
               "masses")


# ---------------------------------------------------------------------------- cohort
def _wdot(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> float:
    return float(np.sum(w[:, None] * a * b))


def _without_rigid(template, field: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``field`` minus its W-projection on each bone's infinitesimal rigid motions
    (3 translations, 3 rotations ``ω × (x - x̄_b)`` about the rest bone's centroid)."""
    out = np.empty_like(field)
    for b in range(template.n_bones):
        idx = np.flatnonzero(template.vertex_bone == b)
        wb = w[idx]
        xt = template.rest[idx] - np.average(template.rest[idx], axis=0, weights=wb)
        rigid = [np.tile(e, (len(idx), 1)) for e in np.eye(3)]
        rigid += [np.cross(e, xt) for e in np.eye(3)]
        B = np.stack([r.ravel() for r in rigid], axis=1)
        w3 = np.repeat(wb, 3)
        coef = np.linalg.solve(B.T @ (w3[:, None] * B), B.T @ (w3 * field[idx].ravel()))
        out[idx] = (field[idx].ravel() - B @ coef).reshape(-1, 3)
    return out


def _tangent_fields(template, w: np.ndarray) -> list[np.ndarray]:
    """Three smooth shape fields, free of per-bone rigid motion, W-orthonormal.

    Per bone, in its principal axes ``u``: (1) a stretch along the long axis, (2) a bend
    (quadratic in the long coordinate, along the second axis), (3) a thickening across the
    long axis whose sign alternates between bones. Each bone's infinitesimal translations
    and rotations are projected out (W-metric), then the fields are Gram-Schmidt'ed.
    """
    raw = [np.zeros_like(template.rest) for _ in range(3)]
    for b in range(template.n_bones):
        idx = np.flatnonzero(template.vertex_bone == b)
        wb = w[idx]
        xt = template.rest[idx] - np.average(template.rest[idx], axis=0, weights=wb)
        _, vec = np.linalg.eigh((wb[:, None] * xt).T @ xt)
        ax = vec[:, ::-1]
        u = xt @ ax
        length = np.sqrt(np.average(u[:, 0] ** 2, weights=wb))
        raw[0][idx] = u[:, :1] * ax[:, 0]
        raw[1][idx] = 0.3 * length * ((u[:, 0] / length) ** 2)[:, None] * ax[:, 1]
        raw[2][idx] = (u[:, 1:2] * ax[:, 1] + u[:, 2:3] * ax[:, 2]) * (1.0 if b % 3 == 0 else -0.5)
    out: list[np.ndarray] = []
    for f in raw:
        f = _without_rigid(template, f, w)
        for g in out:
            f = f - _wdot(f, g, w) * g
        out.append(f / np.sqrt(_wdot(f, f, w)))
    return out


def _random_pose(
    template, x: np.ndarray, rng, angle: float = 0.6, shift: float = 20.0, scale: float = 0.0
) -> np.ndarray:
    """Each bone moved by its own random rotation (about its centroid) and translation
    (and, with ``scale``, a random similarity scale ``1 ± scale``)."""
    out = x.copy()
    for b in range(template.n_bones):
        idx = np.flatnonzero(template.vertex_bone == b)
        R = Rotation.from_rotvec(rng.normal(size=3) * angle / np.sqrt(3)).as_matrix()
        s = 1.0 + rng.uniform(-scale, scale)
        c = template.rest[idx].mean(axis=0)  # fixed per bone: the motion ignores x's shape
        out[idx] = s * (x[idx] - c) @ R.T + c + rng.uniform(-shift, shift, 3)
    return out


def _make_cohort(
    template,
    fields,
    *,
    seed: int,
    pose: bool = True,
    noise: float = 0.01,
    scale: float = 0.0,
    n: int = N_INSTANCES,
) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, len(fields)))
    noises = rng.normal(scale=noise, size=(n, *template.rest.shape))
    pose_rng = np.random.default_rng(seed + 1000)
    out = []
    for zs, e in zip(z, noises, strict=True):
        x = template.rest + sum(zk * a * f for zk, a, f in zip(zs, AMPLITUDES, fields, strict=True))
        x = x + e
        if pose:
            x = _random_pose(template, x, pose_rng, scale=scale)
        out.append(x)
    return out


@pytest.fixture(scope="module")
def hand():
    datasets = pytest.importorskip("skelmorph.datasets")
    return datasets.decimate(datasets.myohand(), 7200)


@pytest.fixture(scope="module")
def weights(hand):
    m = hand.vertex_masses()
    return m / m.sum()


@pytest.fixture(scope="module")
def fields(hand, weights):
    return _tangent_fields(hand, weights)


@pytest.fixture(scope="module")
def cohort(hand, fields):
    return _make_cohort(hand, fields, seed=1)


@pytest.fixture(scope="module")
def model(hand, cohort):
    return build_shape_model(cohort, hand)


def _principal_angles_deg(A: np.ndarray, B: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Principal angles (deg) between span(A rows) and span(B rows), (K, 3N), W-metric."""
    sw = np.repeat(np.sqrt(w), 3)
    qa, _ = np.linalg.qr((A * sw).T)
    qb, _ = np.linalg.qr((B * sw).T)
    cos = np.linalg.svd(qa.T @ qb, compute_uv=False)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


# ---------------------------------------------------------------------------- build
def test_modes_span_the_generating_fields(model, fields, weights, hand):
    assert model.n_vertices == hand.n_vertices and model.n_bones == hand.n_bones == 29
    assert model.n_training == N_INSTANCES and not model.synthetic
    F = np.stack([f.ravel() for f in fields])
    angles = _principal_angles_deg(model.modes[:3], F, weights)
    print("principal angles between recovered and generating subspaces (deg):", angles)
    assert angles.max() < 2.0
    # each recovered mode matches one generating field (distinct amplitudes order them)
    for k in range(3):
        cos = abs(np.sum(np.repeat(weights, 3) * model.modes[k] * F[k]))
        assert cos > 0.99, (k, cos)
    evr = model.explained_variance_ratio
    print("explained variance ratio:", evr[:5])
    assert evr[:3].sum() > 0.999
    assert np.all(np.diff(evr) <= 1e-15) and evr.sum() <= 1 + 1e-12
    assert model.sigma[3] < 0.01 * model.sigma[2]


def test_modes_are_orthonormal_in_the_area_metric(model, weights):
    w3 = np.repeat(weights, 3)
    gram = (model.modes * w3) @ model.modes.T
    np.testing.assert_allclose(gram, np.eye(model.n_modes), atol=1e-10)
    np.testing.assert_allclose(model.weights, weights)


def test_pose_is_removed(hand, fields, model):
    """The same shapes without the per-bone rigid motions give the same model."""
    still = build_shape_model(_make_cohort(hand, fields, seed=1, pose=False), hand)
    np.testing.assert_allclose(still.mean, model.mean, atol=1e-6)
    np.testing.assert_allclose(still.sigma, model.sigma, rtol=1e-6)
    w3 = np.repeat(model.weights, 3)
    overlap = np.abs((model.modes[:3] * w3) @ still.modes[:3].T)
    np.testing.assert_allclose(overlap, np.eye(3), atol=1e-6)


def test_mean_is_in_the_template_gauge(model, hand, fields):
    """The mean's bones sit on the template's rest bones (rest + mean field, no pose)."""
    al, T = align_to_mean(model, hand.rest)
    R = T[:, :3, :3]
    angle = np.degrees(Rotation.from_matrix(R).magnitude())
    assert angle.max() < 0.5
    # the mean is close to the rest shape plus the cohort's mean coefficients (< 2 mm)
    assert np.sqrt(np.sum(model.weights * np.sum((model.mean - hand.rest) ** 2, 1))) < 2.0


def test_scale_option_removes_per_bone_scale(hand, fields, weights):
    scaled = _make_cohort(hand, fields, seed=3, scale=0.05)
    with_scale = build_shape_model(scaled, hand, scale=True)
    without = build_shape_model(scaled, hand, scale=False)
    assert with_scale.scale_aligned and not without.scale_aligned
    # random per-bone scale is uncorrelated noise for the rigid model: it leaks in there
    assert without.explained_variance_ratio[:3].sum() < 0.99
    assert (
        with_scale.explained_variance_ratio[:3].sum() > without.explained_variance_ratio[:3].sum()
    )


def test_n_modes_truncates(hand, cohort, model):
    small = build_shape_model(cohort, hand, n_modes=2)
    assert small.n_modes == 2
    np.testing.assert_allclose(small.sigma, model.sigma[:2])
    np.testing.assert_allclose(small.explained_variance_ratio, model.explained_variance_ratio[:2])


def test_unweighted_metric(hand, cohort, fields):
    uniform = build_shape_model(cohort, hand, weighted=False)
    np.testing.assert_array_equal(uniform.masses, np.ones(hand.n_vertices))
    w = np.full(hand.n_vertices, 1.0 / hand.n_vertices)
    gram = (uniform.modes * np.repeat(w, 3)) @ uniform.modes.T
    np.testing.assert_allclose(gram, np.eye(uniform.n_modes), atol=1e-10)
    # the generating fields are rigid-free in the area metric; in the uniform metric the
    # model sees them without their (uniform-metric) rigid parts
    expected = np.stack([_without_rigid(hand, f, w).ravel() for f in fields])
    angles = _principal_angles_deg(uniform.modes[:3], expected, w)
    print("uniform metric: principal angles (deg)", angles)
    assert angles.max() < 2.0


def test_build_errors(hand, cohort):
    with pytest.raises(ShapeModelError, match="at least 2"):
        build_shape_model(cohort[:1], hand)
    with pytest.raises(ShapeModelError, match="vertices"):
        build_shape_model([cohort[0], cohort[1][:-5]], hand)
    with pytest.raises(ShapeModelError, match="template="):
        build_shape_model(cohort[:3])
    bad = cohort[2].copy()
    bad[7, 1] = np.nan
    with pytest.raises(ShapeModelError, match="non-finite"):
        build_shape_model([cohort[0], bad], hand)
    # Templates carry their own labels and masses
    t1, t2 = with_positions(hand, cohort[0]), with_positions(hand, cohort[1])
    assert build_shape_model([t1, t2]).n_modes == 1


# ---------------------------------------------------------------------------- project
def test_span_instance_is_reproduced_in_any_pose(hand, model):
    rng = np.random.default_rng(11)
    y = synthesise(model, [1.5, -2.0, 0.7, 1.0])
    P = _random_pose(hand, y, rng, angle=1.5, shift=50.0)
    Q = project(model, P)
    assert np.abs(Q - P).max() < 1e-6


def test_span_instance_is_reproduced_scale_aligned(hand, fields):
    scaled = _make_cohort(hand, fields, seed=4, scale=0.05, n=8)
    m = build_shape_model(scaled, hand, scale=True)
    rng = np.random.default_rng(12)
    P = _random_pose(hand, synthesise(m, [-1.0, 2.0, 0.5]), rng, scale=0.1)
    assert np.abs(project(m, P) - P).max() < 1e-6


@pytest.mark.parametrize("scale", [False, True])
def test_project_matches_reference(hand, cohort, scale):
    m = build_shape_model(cohort[:8], hand, scale=scale)
    rng = np.random.default_rng(2)
    P = _random_pose(hand, cohort[9] + rng.normal(scale=0.5, size=cohort[9].shape), rng, scale=0.05)
    for clamp in (np.inf, 1.0):
        fast = project(m, P, clamp=clamp, n_modes=5)
        slow = project_reference(m, P, clamp=clamp, n_modes=5)
        np.testing.assert_allclose(fast, slow, atol=1e-8)


def test_transform_points_matches_reference(hand):
    rng = np.random.default_rng(3)
    B = hand.n_bones
    A = rng.normal(size=(B, 3, 3))
    before, after = rng.normal(size=(B, 3)), rng.normal(size=(B, 3))
    P = rng.normal(size=(hand.n_vertices, 3)) * 50
    np.testing.assert_allclose(
        transform_points(P, hand.vertex_bone, A, before, after),
        transform_points_reference(P, hand.vertex_bone, A, before, after),
        atol=1e-10,
    )


def test_noisy_instance_gets_closer(hand, model):
    rng = np.random.default_rng(5)
    clean = _random_pose(hand, synthesise(model, [1.0, -1.0, 0.5]), rng)
    noisy = clean + rng.normal(scale=0.5, size=clean.shape)
    before = np.sqrt(np.mean(np.sum((noisy - clean) ** 2, axis=1)))
    after = np.sqrt(np.mean(np.sum((project(model, noisy, n_modes=3) - clean) ** 2, axis=1)))
    print(f"RMS error to the clean shape: noisy {before:.3f} mm, projected {after:.3f} mm")
    assert after < 0.2 * before


def test_clamping(hand, model):
    far = synthesise(model, [10.0, 0.0, -7.0])
    np.testing.assert_allclose(project(model, far), synthesise(model, [3.0, 0.0, -3.0]), atol=1e-6)
    np.testing.assert_allclose(project(model, far, clamp=np.inf), far, atol=1e-6)
    np.testing.assert_allclose(
        project(model, far, clamp=2.0), synthesise(model, [2, 0, -2]), atol=1e-6
    )
    c = scores(model, far)[:3] / model.sigma[:3]
    np.testing.assert_allclose(c, [10.0, 0.0, -7.0], atol=1e-6)


def test_project_with_no_modes_places_the_mean(hand, model):
    rng = np.random.default_rng(6)
    T_pose = _random_pose(hand, model.mean, rng)
    np.testing.assert_allclose(project(model, T_pose, n_modes=0), T_pose, atol=1e-6)


def test_project_errors(model):
    with pytest.raises(ShapeModelError, match="shape"):
        project(model, np.zeros((10, 3)))
    with pytest.raises(ShapeModelError, match="n_modes"):
        project(model, model.mean, n_modes=model.n_modes + 1)
    with pytest.raises(ShapeModelError, match="coefficients"):
        synthesise(model, np.zeros(model.n_modes + 1))


def test_scaling_model_keeps_only_scaling(hand, fields, weights):
    sm = scaling_model(hand, sigma=0.05)
    assert sm.synthetic and sm.n_modes == 1 and sm.n_training == 0
    centre = np.average(hand.rest, axis=0, weights=weights)
    scaled = centre + 1.1 * (hand.rest - centre)  # whole skeleton, +10 % (2 sigma)
    # a bend of 1.5 mm RMS that is no scaling (W-orthogonal to it and to rigid motion)
    bend = fields[1] - _wdot(fields[1], sm.mode(0), weights) * sm.mode(0)
    bend *= 1.5 / np.sqrt(_wdot(bend, bend, weights))
    target = _random_pose(hand, scaled, np.random.default_rng(9))
    posed_bend = _random_pose(hand, scaled + bend, np.random.default_rng(9))
    Q = project(sm, posed_bend)
    np.testing.assert_allclose(Q, target, atol=1e-6)
    np.testing.assert_allclose(scores(sm, posed_bend) / sm.sigma, [2.0], atol=1e-9)
    # beyond 3 sigma (15 %) the scaling is clamped
    big = centre + 1.3 * (hand.rest - centre)
    np.testing.assert_allclose(scores(sm, project(sm, big)) / sm.sigma, [3.0], atol=1e-9)
    with pytest.raises(ShapeModelError, match="sigma"):
        scaling_model(hand, sigma=0.0)


def test_synthesise_extrapolates(model):
    y = synthesise(model, [5.0, -4.0])
    expected = model.mean + 5.0 * model.sigma[0] * model.mode(0)
    expected -= 4.0 * model.sigma[1] * model.mode(1)
    np.testing.assert_allclose(y, expected, atol=1e-12)
    np.testing.assert_array_equal(synthesise(model, []), model.mean)


def test_reconstruction_error(hand, model):
    rng = np.random.default_rng(7)
    y = _random_pose(hand, synthesise(model, [2.0, 1.0, -1.0]), rng)
    errors = [reconstruction_error(model, y, n_modes=k) for k in range(4)]
    assert errors[0].shape == (hand.n_bones,)
    means = [float(e.mean()) for e in errors]
    print("reconstruction error by number of modes (mm):", means)
    assert means[0] > means[1] > means[2] > means[3]
    assert errors[3].max() < 1e-6


def test_leave_one_out(hand, cohort):
    """A held-out subject of the cohort is rebuilt to about the noise level by 3 modes."""
    held_out = cohort[0]
    m = build_shape_model(cohort[1:], hand, n_modes=3)
    err = reconstruction_error(m, held_out, n_modes=3)
    err0 = reconstruction_error(m, held_out, n_modes=0)
    print("leave-one-out error, 3 modes:", err.mean(), "mean only:", err0.mean())
    assert err.mean() < 0.05 < err0.mean()


# ---------------------------------------------------------------------------- files
def test_save_load_roundtrip(tmp_path, model):
    path = model.save(tmp_path / "hand.shapemodel")  # any suffix: the name is kept
    assert path.name == "hand.shapemodel" and path.exists()
    back = ShapeModel.load(path)
    for name in ARRAY_NAMES:
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
    assert back.bone_names == model.bone_names
    assert (back.scale_aligned, back.n_training, back.synthetic) == (
        model.scale_aligned,
        model.n_training,
        model.synthetic,
    )
    np.testing.assert_array_equal(project(back, model.mean), project(model, model.mean))


def _write_npz(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


@pytest.mark.parametrize(
    "case",
    [
        "missing",
        "text",
        "npz_no_header",
        "other_format",
        "future_version",
        "missing_array",
        "bad_json",
    ],
)
def test_load_bad_files(tmp_path, model, case):
    import json

    path = tmp_path / "bad.npz"
    good = {k: getattr(model, k) for k in ARRAY_NAMES}
    header = {
        "format": "skelmorph.shape_model",
        "version": 1,
        "units": "mm",
        "bone_names": model.bone_names,
        "scale_aligned": False,
        "n_training": 2,
        "synthetic": False,
    }
    if case == "missing":
        path = tmp_path / "nothing.npz"
    elif case == "text":
        path.write_text("mean,modes\n1,2\n")
    elif case == "npz_no_header":
        _write_npz(path, **good)
    elif case == "other_format":
        _write_npz(path, header=np.array(json.dumps(header | {"format": "other"})), **good)
    elif case == "future_version":
        _write_npz(path, header=np.array(json.dumps(header | {"version": 99})), **good)
    elif case == "missing_array":
        del good["modes"]
        _write_npz(path, header=np.array(json.dumps(header)), **good)
    elif case == "bad_json":
        _write_npz(path, header=np.array("{not json"), **good)
    with pytest.raises(ShapeModelError) as info:
        ShapeModel.load(path)
    assert "\n" not in str(info.value)


# ---------------------------------------------------------------------------- pictures
def test_pose_like_template_keeps_joints_at_their_rest_transforms(model, hand):
    from skelmorph.frames import carry_frames
    from skelmorph.statistics import pose_like_template

    assert hand.joints and count_cycles(hand) == 0
    shape = synthesise(model, [3.0, -3.0, 2.0])
    mean_posed, posed = pose_like_template(model, hand, [model.mean, shape])
    # the mean goes onto the template's rest bones (up to the mean-vs-rest shape change)
    assert np.sqrt(np.mean(np.sum((mean_posed - hand.rest) ** 2, axis=1))) < 3.0
    # every bone kept its shape (a rigid placement of the synthesised bone)
    for b in range(hand.n_bones):
        idx = np.flatnonzero(hand.vertex_bone == b)
        d0 = np.linalg.norm(shape[idx[1:]] - shape[idx[0]], axis=1)
        d1 = np.linalg.norm(posed[idx[1:]] - posed[idx[0]], axis=1)
        np.testing.assert_allclose(d1, d0, atol=1e-8)
    # the joints connect as in the template's rest pose
    frames = carry_frames(hand, posed)
    for j in hand.joints:
        J_shape = np.linalg.inv(frames[j.parent_frame]) @ frames[j.child_frame]
        J_rest = (
            np.linalg.inv(hand.frames[j.parent_frame].matrix) @ hand.frames[j.child_frame].matrix
        )
        np.testing.assert_allclose(J_shape, J_rest, atol=1e-6)


def test_render_modes_writes_a_picture(tmp_path, model, hand):
    import matplotlib.image as mpimg

    path = render_modes(model, hand, tmp_path / "modes.png", modes=2, dpi=60)
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 300
    rgb = img[..., :3].reshape(-1, 3)
    non_white = np.mean(np.any(rgb < 0.95, axis=1))
    assert 0.02 < non_white < 0.9
    assert len(np.unique((rgb * 255).astype(np.uint8), axis=0)) > 20


# ---------------------------------------------------------------------------- comparing spans
def test_without_bone_motion_and_principal_angles(hand, weights):
    w = hand.vertex_masses()  # any scale: both functions normalise the weights
    rng = np.random.default_rng(0)
    vb = hand.vertex_bone
    x = hand.rest
    # rigid motions per bone vanish; a per-bone scaling survives (unless scale=True)
    rigid = np.zeros_like(x)
    for b in range(hand.n_bones):
        idx = vb == b
        c = np.average(x[idx], axis=0, weights=w[idx])
        rigid[idx] = rng.normal(size=3) + np.cross(rng.normal(size=3), x[idx] - c)
    assert np.abs(without_bone_motion(rigid, x, vb, w)).max() < 1e-9
    centred = x - np.stack([np.average(x[vb == b], axis=0, weights=w[vb == b])
                            for b in range(hand.n_bones)])[vb]
    assert np.allclose(without_bone_motion(centred, x, vb, w), centred, atol=1e-9)
    assert np.abs(without_bone_motion(centred, x, vb, w, scale=True)).max() < 1e-9
    # a random field: the same as the normal-equations reference of this file
    g = rng.normal(size=x.shape)
    np.testing.assert_allclose(without_bone_motion(g, x, vb, w),
                               _without_rigid(hand, g, weights), atol=1e-9)
    # principal angles: a reference computation (Björck-Golub via explicit Gram matrices)
    a, b = rng.normal(size=(2, len(x), 3)), rng.normal(size=(3, len(x), 3))
    ang = principal_angles(a, b, w)
    W = np.repeat(w / w.sum(), 3)
    A, B = a.reshape(2, -1), b.reshape(3, -1)
    Ga, Gb, Gab = (A * W) @ A.T, (B * W) @ B.T, (A * W) @ B.T
    La, Lb = np.linalg.cholesky(Ga), np.linalg.cholesky(Gb)
    M = np.linalg.solve(La, Gab) @ np.linalg.inv(Lb).T
    ref = np.degrees(np.arccos(np.clip(np.linalg.svd(M, compute_uv=False), -1, 1)))
    assert np.allclose(ang, ref, atol=1e-6)
    mixed = np.stack([a[0] + 2 * a[1], a[1]])
    assert np.allclose(principal_angles(a, mixed, w), 0.0, atol=1e-5)
    with pytest.raises(TemplateError, match="same vertices"):
        principal_angles(a[:, :10], b, w)
