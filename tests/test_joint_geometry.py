"""Knee and ankle joints from the articular surfaces (skelmorph.musculoskeletal.joint_geometry):
the sphere and cylinder fits against exact shapes with noise and a slow reference, the
template's articular regions, and the identity case."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import opensim_model_or_skip

from skelmorph.model import TemplateError
from skelmorph.musculoskeletal import joint_geometry as jg


def _cylinder_points(rng, centre, axis, radius, n=400, half_length=20.0, arc=(0.0, 2.0)):
    """Points on a cylinder patch: angles in ``arc`` (rad), heights in +-half_length."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    B = jg.orthonormal(axis)
    t = rng.uniform(*arc, n)
    h = rng.uniform(-half_length, half_length, n)
    radial = np.cos(t)[:, None] * B[0] + np.sin(t)[:, None] * B[1]
    return centre + h[:, None] * axis + radius * radial, radial


def test_sphere_fit_recovers_an_exact_sphere_with_noise():
    rng = np.random.default_rng(0)
    c, r = np.array([10.0, -40.0, 900.0]), 24.0
    d = rng.normal(size=(300, 3))
    d = d[d[:, 2] > 0]  # a hemisphere (a femoral head is not a whole sphere)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    X = c + r * d
    c0, r0, rms0 = jg.fit_sphere(X)
    assert np.abs(c0 - c).max() < 1e-8 and abs(r0 - r) < 1e-8 and rms0 < 1e-8
    c1, r1, rms1 = jg.fit_sphere(X + rng.normal(0.0, 0.2, X.shape))
    assert np.linalg.norm(c1 - c) < 0.15 and abs(r1 - r) < 0.1
    assert 0.1 < rms1 < 0.3
    with pytest.raises(TemplateError):
        jg.fit_sphere(X[:3])


def _slow_cylinder(X, axis0, step_deg=0.25, span_deg=6.0):
    """Slow obvious reference: every axis on a grid of directions within span_deg of
    axis0; for each, the algebraic circle of the projected points refined by minimising the
    radial residual's spread; the best axis by the residual's RMS."""
    best = None
    B = jg.orthonormal(axis0)
    for u in np.arange(-span_deg, span_deg + 1e-9, step_deg):
        for v in np.arange(-span_deg, span_deg + 1e-9, step_deg):
            a = axis0 + np.tan(np.radians(u)) * B[0] + np.tan(np.radians(v)) * B[1]
            a /= np.linalg.norm(a)
            P = jg.orthonormal(a)
            c2, _ = jg.fit_circle(X @ P.T)
            rho = np.linalg.norm(X @ P.T - c2, axis=1)
            rms = np.sqrt(np.mean((rho - rho.mean()) ** 2))
            if best is None or rms < best[0]:
                best = (rms, a, c2 @ P, rho.mean())
    return best


def test_cylinder_fit_recovers_an_exact_cylinder_from_a_patch_with_noise():
    rng = np.random.default_rng(1)
    c = np.array([-80.0, 55.0, 517.0])
    axis = np.array([0.98, -0.1, 0.17])
    axis /= np.linalg.norm(axis)
    X, radial = _cylinder_points(rng, c, axis, 22.0, arc=(-0.5, 2.2))  # a condyle-like arc
    exact = jg.fit_cylinder(X, normals=radial)
    assert np.degrees(np.arccos(abs(exact.axis @ axis))) < 1e-6
    assert np.linalg.norm(exact.nearest_on_axis(c) - c) < 1e-6
    assert abs(exact.radius - 22.0) < 1e-6 and exact.rms < 1e-6
    noisy = X + rng.normal(0.0, 0.3, X.shape)
    fit = jg.fit_cylinder(noisy, [1.0, 0.0, 0.0])  # started 11 deg off
    assert np.degrees(np.arccos(abs(fit.axis @ axis))) < 1.0
    assert np.linalg.norm(fit.nearest_on_axis(c) - c) < 0.5
    assert abs(fit.radius - 22.0) < 0.3 and fit.axis @ [1.0, 0, 0] > 0  # keeps the sign
    # the slow reference (grid of axes) finds the same axis to its grid step
    rms, a, _, r = _slow_cylinder(noisy, fit.axis)
    assert np.degrees(np.arccos(abs(a @ fit.axis))) <= 0.4
    assert rms >= fit.rms - 1e-9 and abs(r - fit.radius) < 0.3
    with pytest.raises(TemplateError):
        jg.fit_cylinder(X[:4], axis)
    with pytest.raises(TemplateError):
        jg.fit_cylinder(X)


def test_the_initial_axis_from_normals_is_the_axis_of_revolution():
    rng = np.random.default_rng(2)
    axis = np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0])
    X, radial = _cylinder_points(rng, np.zeros(3), axis, 15.0, arc=(0.0, 1.5))
    fit = jg.fit_cylinder(X, normals=radial + rng.normal(0.0, 0.05, radial.shape))
    assert np.degrees(np.arccos(abs(fit.axis @ axis))) < 1e-6


# ------------------------------------------------------------------ the real MyoLeg
@pytest.fixture(scope="module")
def myoleg():
    from skelmorph import datasets
    from skelmorph.musculoskeletal.mjcf_model import compile_spec, read_mjcf_model

    t = datasets.myoleg()
    spec = datasets.myoleg_spec()
    msk = read_mjcf_model(spec, {b: t.metadata["bone_body"][b] for b in t.bone_names})
    return t, spec, msk, compile_spec(spec)


def test_tibia_directions_equal_a_slow_reference(myoleg):
    """The tibia's long axis seen from the femur over knee flexion: the vectorised sweep
    against posing the model angle by angle and mapping MuJoCo's own knee and ankle joint
    anchors into the femur's reference frame."""
    import mujoco

    from skelmorph.musculoskeletal.mjcf_model import apply_couplings, reference_qpos

    t, _, _, m = myoleg
    angles = np.radians([-100.0, -45.0, 0.0, 5.0])
    W = jg._mujoco_frames(m, t, "r_femur", "r_tibia", "knee_angle_r", angles)
    d = mujoco.MjData(m)
    q0 = reference_qpos(m)

    def pose(q):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        F = np.eye(4)
        F[:3, :3] = d.xmat[m.body("femur_r").id].reshape(3, 3)
        F[:3, 3] = d.xpos[m.body("femur_r").id]
        return F, np.array(d.xanchor[m.joint("knee_angle_r").id]), np.array(
            d.xanchor[m.joint("ankle_angle_r").id])

    F0, k0, a0 = pose(q0)
    fast = jg.tibia_directions(W, a0 - k0)
    for i, a in enumerate(angles):
        q = q0.copy()
        q[m.jnt_qposadr[m.joint("knee_angle_r").id]] = a
        F, k, an = pose(apply_couplings(m, q[None])[0])
        M = F0 @ np.linalg.inv(F)  # the world at angle a into the femur's reference frame
        v = M[:3, :3] @ (an - k)
        assert np.linalg.norm(fast[i] - v / np.linalg.norm(v)) < 1e-9
    # 100 deg of flexion turns the tibia by about as much (MyoLeg's knee rotations coupled to
    # flexion add some: measured 109 deg)
    turn = np.degrees(np.arccos(np.clip(fast[0] @ fast[2], -1, 1)))
    assert 95.0 < turn < 115.0


def test_convex_hull_depth_of_a_box():
    """Depth inside the hull of a box's corners and a few points inside: exact planes."""
    corners = np.array([[x, y, z] for x in (0, 10) for y in (0, 20) for z in (0, 30)], float)
    inner = np.random.default_rng(3).uniform([1, 1, 1], [9, 19, 29], (50, 3))
    q = np.array([[2.0, 10.0, 15.0], [5.0, 19.5, 15.0], [10.0, 5.0, 5.0]])
    depth = jg.convex_hull_depth(np.vstack([corners, inner]), q)
    assert np.allclose(depth, [2.0, 0.5, 0.0], atol=1e-9)


def test_identity_gives_the_template_geometry_and_keeps_flexion_signs(myoleg):
    """The template onto itself: the geometric knee is the template's own condyle cylinder,
    a few mm from MyoLeg's pivot (measured 2026-12-16: 3.7 mm, axis 0.8 deg off MyoLeg's),
    the ankle the trochlea's cylinder (MyoLeg's coarse talus: 15 facing vertices); the hip
    is untouched; the hinge axes keep the carried sign; the model simulates."""
    from skelmorph.musculoskeletal.analysis import joint_centres
    from skelmorph.musculoskeletal.personalise import carry_registered

    t, spec, msk, m = myoleg
    out = carry_registered(t, spec, t.rest.copy(), poses=40)
    tj = jg.template_joints(t, m, msk)
    own = jg.geometric_joints(t, tj, t.rest)
    names = {"hip": "hip_flexion_r", "knee": "knee_angle_r", "ankle": "ankle_angle_r"}
    got = joint_centres(out.subject_model, names)
    carried = joint_centres(msk, names)
    assert np.linalg.norm(got["hip"] - carried["hip"]) < 1e-9
    for k in ("knee", "ankle"):
        # to the least-squares solver's tolerance (the root bone's alignment is ~identity)
        assert np.linalg.norm(got[k] - own[k].centre) < 1e-4, k
        # the centre is on the axis of a cylinder that fits the surface
        r = np.linalg.norm(np.cross(own[k].points - own[k].centre, own[k].axis), axis=1)
        assert abs(r.mean() - own[k].fit.radius) < 2.0 and own[k].fit.rms < 3.0
    assert np.linalg.norm(got["knee"] - carried["knee"]) < 5.0
    for k, j in (("knee", "knee_angle_r"), ("ankle", "ankle_angle_r")):
        a_new = out.model.jnt_axis[out.model.joint(j).id]
        a_old = m.jnt_axis[m.joint(j).id]
        assert a_new @ a_old > 0.9, k  # same sign, within 26 deg (MyoLeg's ankle is oblique)
    assert np.degrees(np.arccos(min(1.0, abs(own["knee"].axis @ tj.axes["knee"])))) < 3.0
    # "carried" keeps MyoLeg's pivots exactly
    kept = carry_registered(t, spec, t.rest.copy(), poses=20, joint_centres="carried")
    for k, v in joint_centres(kept.subject_model, names).items():
        assert np.linalg.norm(v - carried[k]) < 1e-6
    assert out.check["finite"]
    with pytest.raises(TemplateError):
        carry_registered(t, spec, t.rest.copy(), joint_centres="nope")


def test_geometric_joints_follow_a_similarity_exactly(myoleg):
    """Rotated, shifted and scaled 1.1x: the same vertices, the centres moved the same way
    (every threshold on the subject side is relative: gaps, residuals)."""
    from scipy.spatial.transform import Rotation

    t, _, msk, m = myoleg
    tj = jg.template_joints(t, m, msk)
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    s = np.array([40.0, -25.0, 10.0])
    a = jg.geometric_joints(t, tj, t.rest)
    b = jg.geometric_joints(t, tj, 1.1 * t.rest @ R.T + s)
    assert set(a) == set(b) == {"knee", "ankle"}
    for k in a:
        assert len(a[k].points) == len(b[k].points)
        assert np.linalg.norm(b[k].centre - (1.1 * R @ a[k].centre + s)) < 1e-5
        assert abs(b[k].axis @ (R @ a[k].axis)) > 1 - 1e-9


def test_on_a_real_subject_the_geometric_knee_and_ankle_are_near_the_experts(lowerlimb):
    """MyoLeg registered onto LHDL_CT by a short schedule (the CLI test's): the knee and
    ankle pivots from the articular surfaces against the experts' frames (measured
    2026-12-16: knee 1.5 mm, ankle 2.4 mm; the full schedule: 1.6 / 2.6 mm), and against
    MyoLeg's pivots carried by the same registration (about 5 and 10 mm)."""
    import warnings

    from helpers import load_subject

    from skelmorph import datasets
    from skelmorph.geometry.rigid import apply, invert
    from skelmorph.musculoskeletal.analysis import joint_centres
    from skelmorph.musculoskeletal.personalise import carry_registered, personalise

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        subject = load_subject("LHDL_CT")
        auto = datasets.lowerlimb("LHDL_CT", lowerlimb)
    cfg = {"initial": {"method": "inertia"},
           "schedule": {"pose": False, "frame_locality": 0.1, "max_iterations": 8},
           "levels": [{"kind": "skeleton"}, {"kind": "bones"}]
           + [{"kind": "clusters", "cluster_size_relative": c} for c in (0.3, 0.1, 0.04)]}
    res = personalise("myoleg", (auto.rest, auto.faces), config=cfg, poses=40)
    carried = carry_registered(res.registration.source, datasets.myoleg_spec(),
                               res.registration.template.rest, poses=20,
                               joint_centres="carried")
    names = {"knee": "knee_angle_r", "ankle": "ankle_angle_r"}
    expert = {"knee": subject.expert["knee_r_parent"], "ankle": subject.expert["ankle_r_child"]}
    err = {}
    for label, out in (("geometry", res), ("carried", carried)):
        c = joint_centres(out.subject_model, names)
        back = invert(out.alignment)
        err[label] = {k: float(np.linalg.norm(apply(back, c[k][None])[0] - expert[k].origin))
                      for k in names}
    assert err["geometry"]["knee"] <= 2.5 and err["geometry"]["ankle"] <= 3.5, err
    for k in names:
        assert err["geometry"][k] < err["carried"][k] - 2.0, err
    # the hinge axes: the experts' z within 4 deg (measured 1.3 and 2.0 deg, full schedule)
    for k, j in names.items():
        ax = invert(res.alignment)[:3, :3] @ _world_axis(res.model, j)
        assert np.degrees(np.arccos(min(1.0, abs(ax @ expert[k].matrix[:3, 2])))) < 4.0, k
    assert res.check["finite"]
    # the condyles are found on the subject's femur, not on the template's mesh: the same
    # registration seen through a template decimated to a half and a quarter of its
    # vertices (each carried where the registration moves its nearest point of the full
    # template) gives the same knee (measured 2026-12-22 on the full schedule's LHDL_CT and
    # ICL_MRI registrations, MyoLeg and gait2392: identical)
    from skelmorph.geometry.closest import TriangleBVH
    from skelmorph.musculoskeletal.mjcf_model import compile_spec, read_mjcf_model

    t = res.registration.source
    spec = datasets.myoleg_spec()
    Yw = apply(res.alignment, res.registration.template.rest)
    target = (apply(res.alignment, auto.rest), auto.faces)
    full = jg.geometric_joints(t, jg.template_joints(
        t, compile_spec(spec), read_mjcf_model(spec, t.metadata["bone_body"])), Yw, target)
    for share in (0.5, 0.25):
        t2 = datasets.decimate(t, int(share * t.n_vertices))
        assert t2.n_vertices < 0.6 * t.n_vertices
        cp = TriangleBVH(t.rest, t.faces).query(t2.rest)
        Y2 = np.einsum("ij,ijk->ik", cp.barycentric, Yw[t.faces[cp.face]])
        tj2 = jg.template_joints(t2, compile_spec(spec),
                                 read_mjcf_model(spec, t2.metadata["bone_body"]))
        coarse = jg.geometric_joints(t2, tj2, Y2, target)
        assert np.linalg.norm(coarse["knee"].centre - full["knee"].centre) < 0.1, share
        assert abs(coarse["knee"].axis @ full["knee"].axis) > np.cos(np.radians(0.1)), share


def _world_axis(m, joint: str) -> np.ndarray:
    import mujoco

    from skelmorph.musculoskeletal.mjcf_model import reference_qpos

    d = mujoco.MjData(m)
    d.qpos[:] = reference_qpos(m)
    mujoco.mj_kinematics(m, d)
    return np.array(d.xaxis[m.joint(joint).id])


def _plafond_reference(V, F, tibia, off, normals, comp, up, pivot):
    """:func:`jg._plafond_component` the slow way: every plafond vertex against every
    off-leg triangle (brute-force closest points), votes counted one by one."""
    from collections import Counter

    from skelmorph.geometry.closest import closest_points_reference

    near = np.linalg.norm(V - pivot, axis=1) <= jg.TROCHLEA_REACH_MM
    faces = np.array([f for f in F if all(off[f] & near[f])])
    votes = Counter()
    for i in range(len(V)):
        if not (tibia[i] and near[i] and normals[i] @ up <= -jg.FACING_COS):
            continue
        c = closest_points_reference(V[i][None], V, faces)
        d = c.points[0] - V[i]
        if d @ up <= -jg.FACING_COS * np.linalg.norm(d):
            votes[int(comp[faces[c.face[0], 0]])] += 1
    return votes.most_common(1)[0][0] if votes else None


@pytest.mark.parametrize("name", ["LHDL_CT", "ICL_MRI", "JIA_MRI", "TLEM2_CT"])
def test_the_tibial_plafond_faces_the_talus(lowerlimb, name):
    """The four subjects' own bones (STAPLE's meshes and labels, no registration): the
    component the tibial plafond faces (:func:`jg._plafond_component`) is the talus's --
    not the fibula beside the tibia (a separate component of JIA_MRI's tibia mesh, which
    MyoLeg, lacking a fibula, leaves unlabelled: the component nearest the tibia was the
    fibula there), nor the calcaneus below -- and equals the brute-force reference. Pivot:
    the talus's centroid; up: from it to the tibia's."""
    import warnings

    from skelmorph import datasets
    from skelmorph.geometry.mesh import connected_components, vertex_normals

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        auto = datasets.lowerlimb(name, lowerlimb)
    V, F = auto.rest, auto.faces
    bone = auto.vertex_bone
    tib, tal = auto.bone_names.index("tibia_r"), auto.bone_names.index("talus_r")
    tibia = bone == tib
    off = ~tibia & np.isin(bone, [i for i, b in enumerate(auto.bone_names)
                                  if b not in ("femur_r", "patella_r", "fibula_r")])
    pivot = V[bone == tal].mean(axis=0)
    up = V[tibia].mean(axis=0) - pivot
    up /= np.linalg.norm(up)
    nv = vertex_normals(V, F)
    comp = connected_components(F, len(V))
    got = jg._plafond_component(V, F, tibia, off, nv, comp, up, pivot)
    talus = np.bincount(comp[bone == tal]).argmax()
    assert got == talus
    assert got == _plafond_reference(V, F, tibia, off, nv, comp, up, pivot)


def test_the_distal_tibia_carries_the_ankle_pivot_where_the_whole_bone_does_not():
    """gait2392's tibia stretched 1.1x along its length from the knee (an affine: the truth
    of where its ankle pivot goes is known): the rigid fit of the vertices within
    :data:`jg.TROCHLEA_REACH_MM` of the pivot (:func:`jg._rigid` with a centre) puts it within the
    stretch of the patch (2.0 mm), the whole bone's rigid fit about half the 43 mm
    lengthening off (what put the
    trochlea search 20-24 mm off on JIA_MRI and TLEM2_CT); both against Kabsch of the same
    vertices done here by SVD."""

    from skelmorph.musculoskeletal.osim_template import read_osim_msk

    path = opensim_model_or_skip("gait2392")
    src = read_osim_msk(path)
    t = src.template
    knee = next(a for a in src.model.attachments if a.kind == "joint" and a.name == "knee_r")
    ankle = next(a for a in src.model.attachments if a.kind == "joint" and a.name == "ankle_r")
    k, p = knee.frame[:3, 3], ankle.frame[:3, 3]
    u = (p - k) / np.linalg.norm(p - k)
    A = np.eye(3) + 0.1 * np.outer(u, u)
    X = t.rest.copy()
    vid = np.concatenate([t.bone_vertices(b) for b in ("tibia_r", "fibula")])
    X[vid] = (t.rest[vid] - k) @ A.T + k
    truth = A @ (p - k) + k

    def svd_kabsch(a, b):
        ca, cb = a.mean(axis=0), b.mean(axis=0)
        U, _, Wt = np.linalg.svd((a - ca).T @ (b - cb))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Wt.T @ U.T))])
        R = Wt.T @ D @ U.T
        return R, cb - R @ ca

    near = vid[np.linalg.norm(t.rest[vid] - p, axis=1) <= jg.TROCHLEA_REACH_MM]
    T = jg._rigid(t, X, ["tibia_r", "fibula"], p, jg.TROCHLEA_REACH_MM)
    R, s = svd_kabsch(t.rest[near], X[near])
    assert np.allclose(T[:3, :3], R, atol=1e-9) and np.allclose(T[:3, 3], s, atol=1e-6)
    # the local fit errs by the stretch between the patch's centroid and the pivot
    local = np.linalg.norm(T[:3, :3] @ p + T[:3, 3] - truth)
    assert local <= 0.1 * np.linalg.norm(t.rest[near].mean(axis=0) - p) + 0.5 and local < 3.0
    W = jg._rigid(t, X, ["tibia_r", "fibula"])
    assert np.linalg.norm(W[:3, :3] @ p + W[:3, 3] - truth) > 15.0


def test_flexion_angles_run_from_the_reference_to_the_farther_end():
    """From the reference pose's angle (clipped into the range) to the range's end farther
    from it, either flexion sign: gait2392's -120..+10 deg knee from 0 to -120 deg (its 10
    deg of hyperextension left out), Rajagopal's 0..120 deg from 0 to 120 deg."""
    lo, hi = np.radians([-120.0, 10.0])
    got = jg.flexion_angles(lo, hi, 0.0, 13)
    assert got[0] == 0.0 and got[-1] == lo and len(got) == 13 and np.all(np.diff(got) < 0)
    got = jg.flexion_angles(0.0, np.radians(120.0), 0.0, 5)
    assert np.allclose(got, np.radians([0.0, 30.0, 60.0, 90.0, 120.0]))
    # a reference outside the range is clipped into it
    assert np.allclose(jg.flexion_angles(0.1, 2.0, -0.3, 3), [0.1, 1.05, 2.0])


def test_the_condyles_sector_is_swept_from_extension_to_full_flexion(myoleg):
    """The tibia's directions that set the condyles' sector (:func:`jg.template_joints`,
    :func:`osim_template_joints`) start at the reference pose's tibia (knee to ankle) and
    turn about the knee's axis to one side only, by the range's flexion end: gait2392's
    120 deg, not the 130 deg of its whole range (its +10 deg of hyperextension added the
    anterior-distal condyles: TLEM2_CT's knee 4.5 mm off the experts, 2026-12-22); MyoLeg's
    the same (its range has no hyperextension)."""

    from skelmorph.musculoskeletal.osim_template import osim_template_joints, read_osim_msk

    def sweep(tj):
        down = tj.anchors["ankle"] - tj.anchors["knee"]
        assert np.linalg.norm(tj.tibia[0] - down / np.linalg.norm(down)) < 1e-9
        return np.degrees(jg._angles_about(tj.tibia, tj.axes["knee"], tj.tibia[0]))

    t, _, msk, m = myoleg
    lo, hi = np.degrees(m.jnt_range[m.joint("knee_angle_r").id])
    ang = sweep(jg.template_joints(t, m, msk))
    flexion = max(abs(lo), abs(hi))
    assert np.all(ang <= 1e-6) or np.all(ang >= -1e-6)
    assert abs(np.abs(ang).max() - flexion) < 3.0  # coupled rotations add some: 120.7 deg
    path = opensim_model_or_skip("gait2392")
    src = read_osim_msk(path)
    ang = sweep(osim_template_joints(src, src.template))
    assert np.all(ang <= 1e-6) or np.all(ang >= -1e-6)
    assert abs(np.abs(ang).max() - 120.0) < 0.5  # a pure hinge: the range's -120 deg end
