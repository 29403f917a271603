"""Musculoskeletal models carried with the registration (skelmorph.musculoskeletal): the
local fits against a slow reference, the Modenese fit, the real MyoLeg read / written /
carried, a known synthetic deformation, and ``skelmorph personalise`` on a real subject."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from skelmorph.model import TemplateError
from skelmorph.musculoskeletal import carry as carry_mod
from skelmorph.musculoskeletal.params import fit_fibre_and_slack, mujoco_normalised_length

pytest.importorskip("mujoco")


# ------------------------------------------------------------------ local affine fits
def _slow_local_affine(X, Y, p, k):
    """One point, plain loops: the module docstring's formulas written out."""
    d = np.sqrt(((X - p) ** 2).sum(axis=1))
    idx = np.argsort(d, kind="stable")[:k]
    h = d[idx].mean()
    w = np.array([np.exp(-(d[j] / h) ** 2) for j in idx])
    w = w / w.sum()
    cx = sum(w[i] * X[j] for i, j in enumerate(idx))
    cy = sum(w[i] * Y[j] for i, j in enumerate(idx))
    Cxx = sum(w[i] * np.outer(X[j] - cx, X[j] - cx) for i, j in enumerate(idx))
    Cyx = sum(w[i] * np.outer(Y[j] - cy, X[j] - cx) for i, j in enumerate(idx))
    U, _, Vt = np.linalg.svd(Cyx)
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    s = np.trace(R.T @ Cyx) / np.trace(Cxx)
    e, V = np.linalg.eigh(Cxx)
    Lam = np.zeros((3, 3))
    for i in range(3):
        Lam += max(0.0, carry_mod.FLAT * e.mean() - e[i]) * np.outer(V[:, i], V[:, i])
    A = (Cyx + s * R @ Lam) @ np.linalg.inv(Cxx + Lam)
    return A, cy - A @ cx


def test_local_affines_equal_the_slow_reference():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(300, 3)) * [40.0, 20.0, 10.0]
    Y = X @ rng.normal(0.2, 0.1, (3, 3)).T + X + 3.0 * np.sin(X / 25.0)
    P = rng.normal(size=(40, 3)) * 30.0
    A, t = carry_mod.local_affines(X, Y, P, k=16)
    for i, p in enumerate(P):
        A0, t0 = _slow_local_affine(X, Y, p, 16)
        assert np.allclose(A[i], A0, atol=1e-9)
        assert np.allclose(t[i], t0, atol=1e-7)


def test_points_follow_any_affine_exactly_and_flat_patches_fall_back_to_the_similarity():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(500, 3)) * 30.0
    M = np.array([[1.1, 0.1, 0.0], [-0.05, 0.9, 0.2], [0.0, 0.1, 1.2]])
    Y = X @ M.T + [5.0, -3.0, 10.0]
    P = rng.normal(size=(30, 3)) * 20.0
    assert np.abs(carry_mod.carry_points(X, Y, P) - (P @ M.T + [5.0, -3.0, 10.0])).max() < 1e-6
    # a flat patch (z = 0) under a uniform scaling: off-plane points scale along z too
    flat = np.c_[rng.uniform(-50, 50, (400, 2)), np.zeros(400)]
    moved = carry_mod.carry_points(flat, 1.2 * flat, [[0.0, 0.0, 10.0]])
    assert np.abs(moved - [0.0, 0.0, 12.0]).max() < 1e-6


def test_sites_follow_the_finer_of_surface_and_fit_and_equal_a_slow_reference():
    """:func:`carry_sites` against the brute-force closest point, the sorted neighbour
    distances and the formula written out; exact under an affine; a point on a face smaller
    than the fit's neighbourhood lands on the moved face at the same barycentric place,
    where the 16-vertex fit alone misses it."""
    from scipy.spatial import ConvexHull

    from skelmorph.geometry.closest import closest_points_reference

    rng = np.random.default_rng(5)
    V = rng.normal(size=(42, 3))
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    F = ConvexHull(V).simplices  # 42 vertices: a coarse closed mesh
    X = V * [20.0, 20.0, 150.0]  # long triangles, as a coarse femur's shaft
    Y = X + 4.0 * np.sin(X[:, [2, 0, 1]] / 30.0) + 0.02 * X ** 2 / 50.0
    P = X[F].mean(axis=1) + rng.normal(0.0, 3.0, (len(F), 3))  # near the surface
    got = carry_mod.carry_sites(X, Y, [F[:40], F[40:]], P)
    A, t = carry_mod.local_affines(X, Y, P)
    ref = closest_points_reference(P, X, F)
    took_surface = 0
    for i, p in enumerate(P):
        f = F[ref.face[i]]
        edge = max(np.linalg.norm(X[f[a]] - X[f[b]]) for a, b in ((0, 1), (1, 2), (2, 0)))
        reach = np.sort(np.linalg.norm(X - p, axis=1))[15]
        if edge < reach:
            took_surface += 1
            y = sum(ref.barycentric[i, j] * Y[f[j]] for j in range(3))
            want = y + A[i] @ (p - ref.points[i])
        else:
            want = A[i] @ p + t[i]
        assert np.allclose(got[i], want, atol=1e-8)
    assert 0 < took_surface < len(P)
    M = np.array([[1.1, 0.1, 0.0], [-0.05, 0.9, 0.2], [0.0, 0.1, 1.2]])
    affine = carry_mod.carry_sites(X, X @ M.T + 7.0, [F], P)
    assert np.abs(affine - (P @ M.T + 7.0)).max() < 1e-6
    b = np.array([0.2, 0.3, 0.5])
    on = np.einsum("j,njk->nk", b, X[F])  # a point on every face
    moved = carry_mod.carry_sites(X, Y, [F], on)
    fine = np.array([np.linalg.norm(X[f] - np.roll(X[f], 1, axis=0), axis=1).max()
                     < np.sort(np.linalg.norm(X - q, axis=1))[15]
                     for f, q in zip(F, on, strict=True)])
    assert fine.sum() >= 10
    assert np.abs(moved[fine] - np.einsum("j,njk->nk", b, Y[F[fine]])).max() < 1e-9
    assert np.abs(carry_mod.carry_points(X, Y, on[fine]) - moved[fine]).max() > 0.1


def test_frames_rotate_with_the_polar_rotation_and_radii_scale_along_their_axes():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(400, 3)) * 30.0
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    S = np.diag([1.2, 1.0, 0.8])
    Y = X @ (R @ S).T
    F = np.eye(4)[None].repeat(2, axis=0)
    F[1, :3, 3] = [5.0, 1.0, -2.0]
    out, stretch = carry_mod.carry_frames(X, Y, F)
    assert np.allclose(out[:, :3, :3], R, atol=1e-9)
    assert np.allclose(stretch, [1.2, 1.0, 0.8], atol=1e-9)
    assert np.allclose(out[1, :3, 3], R @ S @ F[1, :3, 3], atol=1e-9)


def test_mesh_volume_of_a_cube():
    import trimesh

    box = trimesh.creation.box(extents=(10.0, 20.0, 30.0))
    assert carry_mod.mesh_volume(box.vertices, box.faces) == pytest.approx(6000.0)


# ------------------------------------------------------------------ Modenese fit
def test_fibre_and_slack_fit_recovers_known_parameters():
    rng = np.random.default_rng(2)
    n = rng.uniform(0.6, 1.4, (200, 5))  # template normalised fibre lengths
    l_opt, l_ts = rng.uniform(50, 150, 5), rng.uniform(20, 300, 5)
    cos_a = np.cos(rng.uniform(0, 0.3, (200, 5)))
    L0, LT = fit_fibre_and_slack(l_ts + l_opt * n * cos_a, n, cos_a)
    assert np.allclose(L0, l_opt) and np.allclose(LT, l_ts)
    with pytest.raises(TemplateError):
        fit_fibre_and_slack(np.ones((10, 2)), np.ones((10, 2)))


def test_mujoco_normalised_length_maps_the_length_range_onto_the_operating_range():
    lr, r = np.array([[100.0, 160.0]]), np.array([[0.75, 1.05]])
    assert np.allclose(mujoco_normalised_length([[100.0], [160.0]], lr, r), [[0.75], [1.05]])


# ------------------------------------------------------------------ real MyoLeg
@pytest.fixture(scope="module")
def myoleg():
    from skelmorph import datasets
    from skelmorph.musculoskeletal.mjcf_model import read_mjcf_model

    t = datasets.myoleg()
    spec = datasets.myoleg_spec()
    msk = read_mjcf_model(spec, {b: t.metadata["bone_body"][b] for b in t.bone_names})
    return t, spec, msk


def test_myoleg_has_its_muscles_wraps_and_a_patella_in_place(myoleg):
    t, _, msk = myoleg
    assert t.bone_names == ["r_pelvis", "l_pelvis", "r_femur", "r_tibia", "r_patella",
                            "r_talus", "r_foot"]
    assert len(msk.muscles) == 80 and len(msk.tendons) == 80
    kinds = {a.geom_type for a in msk.attachments if a.kind == "geom"}
    assert {"cylinder", "sphere", "ellipsoid"} <= kinds
    assert len(msk.couplings) == 14
    # at the coupled reference pose the patella lies in front of the femur, not inside it
    fem, _ = t.bone_mesh("r_femur")
    pat, _ = t.bone_mesh("r_patella")
    d, _ = cKDTree(fem).query(pat)
    assert np.median(d) > 5.0


def _same(a, b, tol):
    assert a.bodies.keys() == b.bodies.keys()
    for k in a.bodies:
        for f in ("frame", "com", "inertia", "mass"):
            x, y = np.asarray(getattr(a.bodies[k], f)), np.asarray(getattr(b.bodies[k], f))
            size = max(np.abs(x).max(), 1e-300) if f == "inertia" else 1.0  # relative
            assert np.abs(x - y).max() < tol[f] * size, (k, f)
    assert len(a.attachments) == len(b.attachments)
    for x, y in zip(a.attachments, b.attachments, strict=True):
        assert (x.body, x.kind, x.index, x.name) == (y.body, y.kind, y.index, y.name)
        assert np.abs(x.frame - y.frame).max() < tol["frame"], x.name
        assert np.abs(x.size - y.size).max() < tol["frame"], x.name
    for x, y in zip(a.muscles, b.muscles, strict=True):
        assert x.name == y.name and np.abs(x.lengthrange - y.lengthrange).max() < tol["frame"]
    for x, y in zip(a.couplings, b.couplings, strict=True):
        assert np.abs(x.coefficients - y.coefficients).max() < 1e-9
    assert [t.path for t in a.tendons] == [t.path for t in b.tendons]


def test_round_trip_of_the_muscle_data_through_mjcf(myoleg, tmp_path):
    import mujoco

    from skelmorph.musculoskeletal.mjcf_model import read_mjcf_model, save_spec

    t, spec, msk = myoleg
    save_spec(spec, tmp_path / "myoleg.xml")
    again = read_mjcf_model(mujoco.MjSpec.from_file(str(tmp_path / "myoleg.xml")),
                            {b: t.metadata["bone_body"][b] for b in t.bone_names})
    # MuJoCo's XML writer prints 6-8 significant digits: ~1e-4 mm on a model 1 m tall
    _same(msk, again, {"frame": 1e-3, "com": 1e-3, "inertia": 1e-6, "mass": 1e-6})


def test_identity_registration_leaves_everything_unchanged(myoleg):
    from skelmorph.musculoskeletal.mjcf_model import read_mjcf_model
    from skelmorph.musculoskeletal.personalise import carry_registered

    t, spec, msk = myoleg
    out = carry_registered(t, spec, t.rest.copy(), poses=60, joint_centres="carried")
    _same(msk, out.subject_model, {"frame": 1e-6, "com": 1e-6, "inertia": 1e-7, "mass": 1e-9})
    _same(msk, read_mjcf_model(out.spec, {b: t.metadata["bone_body"][b] for b in t.bone_names}),
          {"frame": 1e-6, "com": 1e-6, "inertia": 1e-7, "mass": 1e-9})
    assert all(abs(v["L0_subject_mm"] - v["L0_template_mm"]) < 1e-6 for v in out.muscles.values())
    assert out.check["finite"]


def test_uniform_scaling_scales_every_length_and_the_mass_by_its_volume(myoleg):
    from skelmorph.musculoskeletal.personalise import carry_registered

    t, spec, msk = myoleg
    out = carry_registered(t, spec, 1.1 * t.rest, align=False, poses=60,
                           joint_centres="carried")
    kept = [n for n, b in msk.bodies.items() if b.bones]
    for n in kept:
        assert out.subject_model.bodies[n].mass == pytest.approx(1.331 * msk.bodies[n].mass)
    # a muscle whose path runs on bodies with bones only scales by 1.1 exactly; those to
    # the toes (a body without a template bone, moved rigidly) do not
    site_body = {a.name: a.body for a in msk.attachments if a.kind == "site"}
    geom_body = {a.name: a.body for a in msk.attachments if a.kind == "geom"}
    tendon_bodies = {t_.name: {site_body[e[1]] if e[0] == "site" else geom_body[e[1]]
                               for e in t_.path if e[0] in ("site", "geom")}
                     for t_ in msk.tendons}
    scaled = [m for m in msk.muscles if tendon_bodies[m.tendon] <= set(kept)]
    assert len(scaled) >= 30  # of the right leg's 40
    for m in scaled:
        v = out.muscles[m.name]
        assert v["L0_subject_mm"] / v["L0_template_mm"] == pytest.approx(1.1, rel=1e-6), m.name
    assert out.check["finite"]


def test_a_rigid_motion_moves_every_body_site_and_geom_of_the_compiled_model(myoleg):
    """The whole template turned 20 deg and shifted: the patched, compiled model's bodies,
    sites and geoms lie where the motion takes them (MyoLeg's pelvis is oriented by an
    ``euler`` that must not win over the new ``quat``)."""
    from scipy.spatial.transform import Rotation

    from skelmorph.musculoskeletal.mjcf_model import read_mjcf_model
    from skelmorph.musculoskeletal.personalise import carry_registered

    t, spec, msk = myoleg
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    T[:3, 3] = [30.0, -20.0, 15.0]
    out = carry_registered(t, spec, t.rest @ T[:3, :3].T + T[:3, 3], align=False, poses=40)
    again = read_mjcf_model(out.spec, {b: t.metadata["bone_body"][b] for b in t.bone_names})
    moved = {n for n, b in msk.bodies.items() if b.bones}
    for n in moved:
        assert np.abs(again.bodies[n].frame - T @ msk.bodies[n].frame).max() < 1e-6, n
        assert np.abs(again.bodies[n].com - (T[:3, :3] @ msk.bodies[n].com + T[:3, 3])
                      ).max() < 1e-6, n
    for a0, a1 in zip(msk.attachments, again.attachments, strict=True):
        if a0.body in moved and a0.kind in ("site", "geom"):
            assert np.abs(a1.frame[:3, 3] - (T @ a0.frame)[:3, 3]).max() < 1e-6, a0.name
    assert out.check["finite"]


def test_known_deformation_is_carried_within_half_a_millimetre(myoleg):
    """Template warped by a known smooth deformation and per-bone scaling: path points
    within 10 mm of their bone and wrap centres <= 0.5 mm; every site within 3.5 mm
    (sites 30-80 mm off the bone extrapolate the warp's curvature)."""
    from skelmorph.musculoskeletal.personalise import carry_registered
    from skelmorph.musculoskeletal.synthetic import carry_errors, known_deformation

    t, spec, msk = myoleg
    Y, truth = known_deformation(t, msk, seed=0)
    out = carry_registered(t, spec, Y, align=False, poses=60, joint_centres="carried")
    err = carry_errors(t, msk, out.subject_model, truth)
    near, far, wraps = err["site_near"], err["site_far"], err["geom_centre"]
    # measured 2026-12-16 (seed 0): near max 0.19 mm, wraps max 0.14 mm, far max 2.1 mm
    assert len(near) > 100 and max(near) <= 0.5
    assert max(wraps) <= 0.5
    assert max(far) <= 3.5
    assert out.check["finite"]


def test_a_carry_of_slid_vertices_follows_the_surface_not_the_slide(myoleg):
    """The known deformation with every vertex slid 0.5 mm rms along the surface (what a
    registration leaves free): the carry (:func:`carry.carry_model`, which smooths the
    slide out first: :func:`carry.slide_free_targets`) keeps path points within 10 mm of
    the bone to 0.8 mm, wrap centres to 0.8 mm and their axes to 1.5 deg."""
    from skelmorph.musculoskeletal.synthetic import carry_errors, known_deformation

    t, _, msk = myoleg
    Y, truth = known_deformation(t, msk, seed=0, slide_mm=0.5)
    bones = {b: (t.rest[t.bone_vertices(b)], Y[t.bone_vertices(b)], t.bone_mesh(b)[1])
             for b in t.bone_names}
    err = carry_errors(t, msk, carry_mod.carry_model(msk, bones), truth)
    # measured 2026-12-22 (seed 0): near max 0.57 mm, wraps 0.45 mm, axes 0.66 deg; the
    # local fits on the slid vertices as registered: 1.24 mm, 2.23 mm, 4.47 deg
    assert len(err["site_near"]) > 100 and err["site_near"].max() <= 0.8
    assert err["geom_centre"].max() <= 0.8
    assert err["geom_axis_deg"].max() <= 1.5



def test_known_deformation_can_slide_the_vertices_along_the_surface(myoleg):
    """``slide_mm``: each vertex moves in its deformed surface's tangent plane (against the
    normals computed here), by about ``sqrt(2) slide_mm`` rms, and leaves the unslid mesh by
    far less than it moves (measured: median 0.12 of 0.60 mm on MyoLeg's coarse femur, set
    by the facets' angles); the attached points' truth is the same deformation."""
    from skelmorph.geometry.closest import TriangleBVH
    from skelmorph.musculoskeletal.synthetic import known_deformation

    t, _, msk = myoleg
    Y, truth = known_deformation(t, msk, seed=2)
    Ys, truth_s = known_deformation(t, msk, seed=2, slide_mm=0.5)
    assert np.array_equal(truth.K, truth_s.K) and np.array_equal(truth.phase, truth_s.phase)
    for b in ("r_femur", "r_tibia"):
        vid = t.bone_vertices(b)
        faces = t.bone_mesh(b)[1]
        tri = Y[vid][faces]
        n = np.zeros((len(vid), 3))
        for f, c in zip(faces, np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                        strict=True):
            n[f] += c
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        step = Ys[vid] - Y[vid]
        assert np.abs(np.einsum("ij,ij->i", step, n)).max() < 1e-9
        assert 0.6 < np.sqrt((step ** 2).sum(axis=1).mean()) < 0.8
        off = TriangleBVH(Y[vid], faces).query(Ys[vid]).distance
        assert np.median(off) < 0.3 * np.median(np.linalg.norm(step, axis=1))



def _slow_slide_free(X, Y, F, k, width, passes, cap):
    """:func:`carry.slide_free_targets` written out: the bone's affine by least squares, per
    vertex the sorted neighbours, the weighted quadratic least squares of the rest with its
    ridge (``np.linalg.lstsq`` on the stacked
    rows), the tangent-plane step and the cap on the total step, in plain loops."""
    n = np.zeros((len(X), 3))
    for f in F:
        c = np.cross(Y[f[1]] - Y[f[0]], Y[f[2]] - Y[f[0]])
        for v in f:
            n[v] += c
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    lin, quad = carry_mod.SLIDE_RIDGE
    Bb = np.linalg.lstsq(np.c_[X, np.ones(len(X))], Y, rcond=None)[0]  # the bone's affine
    base = np.c_[X, np.ones(len(X))] @ Bb
    Y0, Y = Y.copy(), Y.copy()
    for _ in range(passes):
        new = Y.copy()
        for j in range(len(X)):
            d = np.linalg.norm(X - X[j], axis=1)
            idx = np.argsort(d, kind="stable")[:k]
            h = min(d[idx].mean(), width)
            rows, rhs = [], []
            for i in idx:
                z = (X[i] - X[j]) / h
                m = [1.0, *z] + [z[a] * z[b] for a in range(3) for b in range(a, 3)]
                sw = np.sqrt(np.exp(-(d[i] / h) ** 2))
                rows.append(sw * np.array(m))
                rhs.append(sw * (Y[i] - base[i]))
            rows, rhs = np.array(rows), np.array(rhs)
            tr = np.trace(rows.T @ rows) / 10
            for a in range(1, 10):
                r = np.zeros(10)
                r[a] = np.sqrt((lin if a < 4 else quad) * tr)
                rows = np.vstack([rows, r])
                rhs = np.vstack([rhs, np.zeros(3)])
            c = np.linalg.lstsq(rows, rhs, rcond=None)[0]
            step = base[j] + c[0] - Y[j]
            new[j] = Y[j] + step - (step @ n[j]) * n[j]
            total = new[j] - Y0[j]
            if np.linalg.norm(total) > cap:
                new[j] = Y0[j] + total * cap / np.linalg.norm(total)
        Y = new
    return Y


def test_slide_free_targets_equal_the_slow_reference_and_keep_an_affine():
    """The vectorised tangential smoothing against :func:`_slow_slide_free` (two bones'
    faces, a coarse ellipsoid-like mesh, a width cap that binds for some vertices, a step
    cap that binds or not); an
    affine deformation is an exact fixed point; a slide along the surface is mostly
    undone."""
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(7)
    V = rng.normal(size=(120, 3))
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    F = ConvexHull(V).simplices
    X = V * [25.0, 25.0, 120.0]
    Y = X + 3.0 * np.sin(X[:, [2, 0, 1]] / 60.0)
    for cap in (10.0, 0.01):  # a cap that does not bind, one that does
        got = carry_mod.slide_free_targets(X, Y, [F[:100], F[100:]], k=40, width_mm=40.0,
                                           passes=2, cap_mm=cap)
        want = _slow_slide_free(X, Y, F, 40, 40.0, 2, cap)
        assert np.abs(got - want).max() < 1e-8
        assert np.abs(got - Y).max() > 1e-3 * min(cap, 1.0)  # something moved: can fail
    M = np.array([[1.1, 0.1, 0.0], [-0.05, 0.9, 0.2], [0.0, 0.1, 1.2]])
    affine = X @ M.T + 7.0
    assert np.abs(carry_mod.slide_free_targets(X, affine, [F]) - affine).max() < 1e-9
    n = np.zeros_like(X)
    tri = affine[F]
    np.add.at(n, F, np.repeat(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, None],
                              3, axis=1))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    r = rng.normal(0.0, 0.5, X.shape)
    slid = affine + r - np.einsum("ij,ij->i", r, n)[:, None] * n
    back = carry_mod.slide_free_targets(X, slid, [F])
    before = np.linalg.norm(slid - affine, axis=1)
    after = np.linalg.norm(back - affine, axis=1)
    # measured: rms 0.70 -> 0.16 mm
    assert np.sqrt((after ** 2).mean()) < 0.5 * np.sqrt((before ** 2).mean())


# ------------------------------------------------------------------ real subject, CLI
def test_personalise_cli_on_a_real_subject(lowerlimb, tmp_path, capsys):
    import mujoco
    from helpers import fast_personalise_config

    from skelmorph.cli import main

    cfg = fast_personalise_config(tmp_path)  # the lowerlimb preset, shortened
    out = tmp_path / "subject.xml"
    rc = main(["personalise", "myoleg", str(lowerlimb / "automatic_LHDL_CT.osim"), "-o",
               str(out), "--config", str(cfg), "--poses", "60", "-q"])
    text = capsys.readouterr().out
    assert rc == 0, text  # 3 would be a failed verdict or a model that did not simulate
    assert "MuJoCo: 500 steps under gravity" in text and "finite" in text
    assert "muscles whose paths changed most" in text
    m = mujoco.MjModel.from_xml_path(str(out))
    assert m.nu == 80
    d = mujoco.MjData(m)
    d.ctrl[:] = 0.3
    for _ in range(100):
        mujoco.mj_step(m, d)
    assert np.all(np.isfinite(d.qpos))
    assert np.all(d.ten_length > 0)


def test_personalise_cli_refuses_bad_input_in_one_line(tmp_path, capsys):
    from skelmorph.cli import main

    assert main(["personalise", "myoleg", "nope.stl", "-o", str(tmp_path / "s.txt")]) == 2
    assert main(["personalise", "myohand", "nope.stl", "-o", str(tmp_path / "s.xml")]) == 2
    assert main(["personalise", "myoleg", str(tmp_path / "missing.stl"), "-o",
                 str(tmp_path / "s.xml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("skelmorph: error:") for e in err)
    assert not (tmp_path / "s.xml").exists()


# ------------------------------------------------------------------ OpenSim
def test_opensim_model_loads_and_matches_mujoco_lengths(myoleg, tmp_path):
    """The right leg of MyoLeg written as .osim: loads, initSystem()s; its muscle lengths
    equal MuJoCo's over random poses wherever no wrap is active (rounding only), and every
    one within 1 % (the wraps: measured worst 0.35 %)."""
    pytest.importorskip("opensim")
    from skelmorph.musculoskeletal.mjcf_model import compile_spec, sample_poses
    from skelmorph.musculoskeletal.opensim_model import (
        compare_lengths,
        compare_moment_arms,
        mjcf_to_osim,
    )

    _, spec, _ = myoleg
    m = compile_spec(spec)
    path = mjcf_to_osim(m, tmp_path / "leg.osim")
    assert (tmp_path / "leg_Geometry" / "r_femur.stl").exists()
    out = compare_lengths(m, path, sample_poses(m, 20, seed=3))
    assert out["n"] == 40
    assert out["within_1pct"] == 40
    assert out["median_relative"] < 1e-9  # the same kinematics: exact where nothing wraps
    # moment arms over each joint's range, OpenSim's computeMomentArm vs MuJoCo's finite
    # differences (measured: max 0.38 / 0.45 mm at the hip / knee; at the ankle one
    # muscle at one angle differs by 9 mm, a wrap changing side within MuJoCo's step)
    arms = compare_moment_arms(m, path, ["hip_flexion_r", "knee_angle_r", "ankle_angle_r"])
    assert arms["hip_flexion_r"]["max_abs_mm"] < 0.5 and arms["knee_angle_r"]["max_abs_mm"] < 0.5
    assert all(v["median_rel"] < 1e-3 and len(v["muscles"]) >= 10 for v in arms.values())


def test_personalised_model_exports_to_opensim(myoleg, tmp_path):
    pytest.importorskip("opensim")
    from skelmorph.musculoskeletal.mjcf_model import sample_poses
    from skelmorph.musculoskeletal.opensim_model import compare_lengths
    from skelmorph.musculoskeletal.personalise import carry_registered
    from skelmorph.musculoskeletal.synthetic import known_deformation

    t, spec, msk = myoleg
    Y, _ = known_deformation(t, msk, seed=1)
    out = carry_registered(t, spec, Y, align=False, poses=60)
    path = out.save(tmp_path / "subject.osim")
    cmp = compare_lengths(out.model, path, sample_poses(out.model, 20, seed=3))
    # measured 2026-12-16: 39 of 40; gluteus maximus 3 wraps its cylinder the other way
    # round in one of the two tools at some poses of this distorted subject (46 %)
    assert cmp["n"] == 40 and cmp["within_1pct"] >= 39 and cmp["median_relative"] < 1e-9
    with pytest.raises(TemplateError):
        out.save(tmp_path / "subject.txt")


def test_bones_from_a_label_map(tmp_path):
    pytest.importorskip("SimpleITK")
    from skelmorph.formats.images import Volume, save_image
    from skelmorph.musculoskeletal.personalise import load_bones

    data = np.zeros((30, 20, 20), dtype=np.uint8)
    data[3:12, 4:16, 4:16] = 1
    data[16:27, 5:15, 5:15] = 2
    affine = np.diag([0.5, 0.5, 0.5, 1.0])
    path = save_image(Volume(data, affine), tmp_path / "labels.nii.gz")
    v, f = load_bones(path)
    # two closed boxes, 4.5 x 6 x 6 mm and 5.5 x 5 x 5 mm (0.5 mm voxels)
    from skelmorph.geometry.mesh import connected_components
    from skelmorph.musculoskeletal.carry import mesh_volume

    comp = connected_components(f, len(v))
    assert len(np.unique(comp)) == 2
    vols = sorted(mesh_volume(v[comp == c], np.searchsorted(np.flatnonzero(comp == c),
                                                            f[comp[f[:, 0]] == c]))
                  for c in np.unique(comp))
    assert vols[0] == pytest.approx(5.5 * 5 * 5, rel=0.15)
    assert vols[1] == pytest.approx(4.5 * 6 * 6, rel=0.15)
