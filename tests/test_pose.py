"""Joint limits, projection, constrained pose (with cycles) and forward kinematics."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from skelmorph.geometry.rigid import apply, kabsch
from skelmorph.geometry.rotations import (
    equivalent_rotvec,
    matrix_to_rotvec,
    polar_rotation,
    rigid_matrix,
    rotation_distance,
    rotvec_to_matrix,
)
from skelmorph.limits import (
    ANGLE_FLOOR,
    apply_limit_overrides,
    closest_point_on_limits,
    closest_point_on_limits_reference,
    describe_limits,
    limit_value,
    load_limit_overrides,
    project_rotation,
    project_rotations,
    project_shift,
)
from skelmorph.model import Frame, Joint, JointLimits, Template, TemplateError
from skelmorph.pose import bone_moments, bone_transforms_from_targets, constrain_pose
from skelmorph.skeleton import (
    count_cycles,
    forward_kinematics,
    joint_state,
    posed_positions,
    posed_template,
    spanning_tree,
)

# ============================================================================ fixtures


def _frame(name, bone, origin, R=None):
    M = np.eye(4)
    if R is not None:
        M[:3, :3] = R
    M[:3, 3] = origin
    return Frame(name, bone, M)


def _build_leg() -> Template:
    """Femur, tibia, patella, fibula of myo-sim (metres -> mm) with two cycles.

    The patella is joined to both femur and tibia (cycle 1); the fibula to the tibia at
    both ends (cycle 2: two joints between the same bones). Frames coincide at rest, so
    every joint is the identity there.
    """
    trimesh = pytest.importorskip("trimesh")
    myo_sim = pytest.importorskip("myo_sim")
    root = os.path.join(os.path.dirname(myo_sim.__file__), "models", "meshes")

    def mesh(name, offset):
        m = trimesh.load(os.path.join(root, name + ".stl"))
        return name, (np.asarray(m.vertices) + offset) * 1000.0, np.asarray(m.faces)

    bones = [mesh("l_femur", [0, 0, 0]), mesh("l_tibia", [0, -0.40, 0]),
             mesh("l_patella", [0.035, -0.43, 0]), mesh("l_fibula", [0, -0.40, 0])]
    frames, joints = [], []

    def joint(name, parent, child, origin, angles_deg, shift):
        frames.append(_frame(name + "_p", parent, origin))
        frames.append(_frame(name + "_c", child, origin))
        joints.append(Joint(name, parent, child, name + "_p", name + "_c",
                            JointLimits(np.radians(angles_deg), shift)))

    joint("knee", "l_femur", "l_tibia", [0, -408.0, 0], [[3, 3], [5, 5], [10, 120]], 1.0)
    joint("patellofemoral", "l_femur", "l_patella", [35.0, -390, 0],
          [[15, 15], [15, 15], [30, 30]], 5.0)
    joint("patellar_lig", "l_patella", "l_tibia", [35.0, -430, 0],
          [[15, 15], [15, 15], [30, 30]], 5.0)
    joint("tibfib_prox", "l_tibia", "l_fibula", [-20.0, -445, -20], [[3, 3]] * 3, 1.0)
    joint("tibfib_dist", "l_tibia", "l_fibula", [-15.0, -790, -20], [[3, 3]] * 3, 1.0)
    return Template.from_bones(bones, frames, joints).validate()


@pytest.fixture(scope="module")
def leg() -> Template:
    return _build_leg()


@pytest.fixture(scope="module")
def leg_tree(leg) -> Template:
    t = leg.copy()
    t.joints = [j for j in t.joints if j.name in ("knee", "patellofemoral", "tibfib_prox")]
    return t.validate()


@pytest.fixture(scope="module")
def hand() -> Template:
    datasets = pytest.importorskip("skelmorph.datasets")
    if not hasattr(datasets, "myohand"):
        pytest.skip("skelmorph.datasets.myohand is not available")
    try:
        return datasets.myohand()
    except TemplateError as err:
        pytest.skip(str(err))


def perturb(template: Template, rng, rot: float, shift: float) -> np.ndarray:
    """Random rigid transforms (B, 4, 4): rotation ~N(0, rot) rad about each bone's centroid."""
    out = []
    for b in range(template.n_bones):
        c = template.rest[template.vertex_bone == b].mean(0)
        R = rotvec_to_matrix(rng.normal(size=3) * rot)
        out.append(rigid_matrix(R, c - R @ c + rng.normal(size=3) * shift))
    return np.stack(out)


def random_valid_angles(template: Template, rng, scale: float = 0.9,
                        dof_only: bool = False) -> np.ndarray:
    """Random joint rotation vectors strictly inside each joint's limits."""
    r = np.zeros((len(template.joints), 3))
    for k, j in enumerate(template.joints):
        a = j.limits.angles
        for ax in range(3):
            if dof_only and j.dofs[ax] is None:
                continue
            r[k, ax] = rng.uniform(-a[ax, 1], a[ax, 0])
        f = limit_value(r[k], a)
        if f > 1:
            r[k] /= np.sqrt(f)
        r[k] *= scale
    return r


# ============================================================================ limits

angle = st.floats(0.02, np.pi)
tiny = st.sampled_from([0.0, 1e-12, 1e-6, np.radians(2.0)])


@st.composite
def limits(draw, degenerate=True):
    a = np.array([[draw(angle), draw(angle)] for _ in range(3)])
    if degenerate:
        mode = draw(st.sampled_from(["full", "hinge", "one_zero", "half"]))
        if mode == "hinge":  # two axes (four maxima) near zero
            axis = draw(st.integers(0, 2))
            for k in range(3):
                if k != axis:
                    a[k] = [draw(tiny), draw(tiny)]
        elif mode == "one_zero":
            a[draw(st.integers(0, 2))] = [0.0, 0.0]
        elif mode == "half":  # flexion only: a- = 0
            a[draw(st.integers(0, 2)), 1] = 0.0
    return a


vec = st.lists(st.floats(-2 * np.pi, 2 * np.pi), min_size=3, max_size=3).map(np.array)


def test_limit_value_by_hand():
    a = np.array([[0.5, 0.25], [1.0, 2.0], [0.1, 0.1]])
    assert limit_value(np.array([0.25, -1.0, 0.0]), a) == pytest.approx(0.25 + 0.25)
    assert limit_value(np.array([-0.25, 1.0, 0.05]), a) == pytest.approx(1 + 1 + 0.25)
    # a zero maximum: only 0 (to rounding) is valid on that side
    z = np.array([[1.0, 0.0], [1.0, 1.0], [1.0, 1.0]])
    assert limit_value(np.array([0.5, 0.0, 0.0]), z) == pytest.approx(0.25)
    assert limit_value(np.array([-1e-15, 0.0, 0.0]), z) <= 1e-11
    assert limit_value(np.array([-1e-6, 0.0, 0.0]), z) > 1
    # batched
    r = np.array([[0.25, -1.0, 0.0], [0.5, 0.0, 0.0]])
    np.testing.assert_allclose(limit_value(r, np.stack([a, a])), [0.5, 1.0])
    with pytest.raises(TemplateError):
        limit_value(np.zeros(2), a)


@settings(max_examples=300, deadline=None)
@given(vec, limits())
def test_closest_point_properties(v, a):
    x = closest_point_on_limits(v, a)
    f = limit_value(x, a)
    assert f <= 1 + 1e-9  # on or inside
    np.testing.assert_array_equal(closest_point_on_limits(x, a), x)  # idempotent
    if limit_value(v, a) <= 1:
        np.testing.assert_array_equal(x, v)  # valid points unchanged
    else:
        assert f == pytest.approx(1.0, abs=1e-9) or np.any(
            np.where(v >= 0, a[:, 0], a[:, 1]) < ANGLE_FLOOR)
    # signs are kept (the projection stays in the octant of v)
    assert np.all(x * v >= 0)
    # matches the slow bisection reference
    np.testing.assert_allclose(x, closest_point_on_limits_reference(v, a), atol=1e-8)
    # zero maxima force the coordinate to 0
    e = np.where(v >= 0, a[:, 0], a[:, 1])
    if limit_value(v, a) > 1:
        assert np.all(x[e < ANGLE_FLOOR] == 0)


def _surface_samples(a: np.ndarray, n: int = 300) -> np.ndarray:
    """Dense points on the eight-octant surface: unit-sphere points ``w`` on an (n, 2n)
    grid of polar angles, scaled per coordinate by the maxima of their octant."""
    phi, theta = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n))
    w = np.stack([np.sin(phi) * np.cos(theta), np.sin(phi) * np.sin(theta), np.cos(phi)],
                 -1).reshape(-1, 3)
    return w * np.where(w >= 0, a[:, 0], a[:, 1])


@settings(max_examples=40, deadline=None)
@given(vec, limits(degenerate=False))
def test_closest_point_beats_dense_sampling(v, a):
    assume(limit_value(v, a) > 1.0 + 1e-6)
    x = closest_point_on_limits(v, a)
    samples = _surface_samples(a)
    d_samples = np.linalg.norm(samples - v, axis=1)
    d = np.linalg.norm(x - v)
    assert d <= d_samples.min() + 1e-12  # no surface point is closer
    # and it is not far from the best sample (the sampling resolution bounds the gap)
    assert d_samples.min() - d <= 0.05 * a.max()


def test_hinge_projection():
    a = np.array([[1.5, 0.3], [0.0, 0.0], [1e-6, 1e-6]])  # hinge about x
    x = closest_point_on_limits(np.array([0.7, 0.3, -0.2]), a)
    assert x[1] == 0.0
    assert abs(x[2]) <= 1e-6
    assert x[0] == pytest.approx(0.7, abs=1e-6)  # the thin z axis takes ~1e-7
    x = closest_point_on_limits(np.array([-1.0, 0.1, 0.4]), a)
    np.testing.assert_allclose(x, [-0.3, 0.0, 0.0], atol=1e-6)
    # a 2-degree hinge behaves like a thin ellipsoid
    a2 = np.array([[1.5, 0.3], [np.radians(2)] * 2, [np.radians(2)] * 2])
    x = project_rotation(np.array([0.5, 0.2, 0.0]), a2)
    assert limit_value(x, a2) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(x, closest_point_on_limits_reference(np.array([0.5, 0.2, 0]), a2),
                               atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(vec, limits())
def test_project_rotation_properties(v, a):
    assume(np.linalg.norm(v) <= np.pi)  # a principal rotation vector
    p = project_rotation(v, a)
    assert limit_value(p, a) <= 1 + 1e-9
    np.testing.assert_array_equal(project_rotation(p, a), p)
    if limit_value(v, a) <= 1:
        np.testing.assert_array_equal(p, v)
    # no worse (in rotation change) than either Euclidean candidate
    change = rotation_distance(p, v)
    for cand in (v, equivalent_rotvec(v)):
        assert change <= rotation_distance(closest_point_on_limits(cand, a), v) + 1e-12


def test_equivalent_vector_wins():
    a = np.array([[0.5, 0.9 * np.pi], [1.0, 1.0], [1.0, 1.0]])
    r = np.array([0.95 * np.pi, 0.0, 0.0])  # +171 deg about x; allowed: +29 deg or -162 deg
    p = project_rotation(r, a)
    np.testing.assert_allclose(p, [-0.9 * np.pi, 0, 0], atol=1e-12)
    assert rotation_distance(p, r) == pytest.approx(0.15 * np.pi)
    # a half turn: the principal vector is outside, the other one (same rotation) inside
    r = np.array([np.pi, 0.0, 0.0])
    b = np.array([[0.5, np.pi], [1.0, 1.0], [1.0, 1.0]])
    p = project_rotation(r, b)
    np.testing.assert_allclose(p, [-np.pi, 0, 0])
    np.testing.assert_allclose(rotvec_to_matrix(p), rotvec_to_matrix(r), atol=1e-12)


def test_project_rotations_batched():
    rng = np.random.default_rng(0)
    R = rng.uniform(-3, 3, (50, 3))
    a = rng.uniform(0.05, 2.0, (50, 3, 2))
    out = project_rotations(R, a)
    for k in range(50):
        np.testing.assert_array_equal(out[k], project_rotation(R[k], a[k]))
    np.testing.assert_allclose(closest_point_on_limits(R, a),
                               [closest_point_on_limits(R[k], a[k]) for k in range(50)])


def test_project_shift():
    t = np.array([3.0, 4.0, 0.0])
    np.testing.assert_allclose(project_shift(t, 1.0), [0.6, 0.8, 0.0])
    np.testing.assert_array_equal(project_shift(t, 10.0), t)
    np.testing.assert_array_equal(project_shift(t, np.inf), t)
    np.testing.assert_array_equal(project_shift(t, 0.0), np.zeros(3))
    with pytest.raises(TemplateError):
        project_shift(t, -1.0)


# ============================================================================ rigid fits


def test_bone_moments_and_fits_match_references(leg):
    rng = np.random.default_rng(1)
    T = perturb(leg, rng, 0.2, 5.0)
    y = posed_positions(leg, T) + rng.normal(size=leg.rest.shape) * 0.5
    m = leg.vertex_masses()
    mo = bone_moments(leg, y, m)
    fits = bone_transforms_from_targets(leg, y, m)
    for b in range(leg.n_bones):
        i = leg.vertex_bone == b
        x, yy, w = leg.rest[i], y[i], m[i]
        W = w.sum()
        xb, yb = w @ x / W, w @ yy / W
        assert mo.mass[b] == pytest.approx(W)
        np.testing.assert_allclose(mo.rest_centroid[b], xb)
        np.testing.assert_allclose(mo.target_centroid[b], yb)
        np.testing.assert_allclose(mo.cross[b], ((yy - yb) * w[:, None]).T @ (x - xb),
                                   rtol=1e-10, atol=1e-6)
        np.testing.assert_allclose(mo.rest_cross[b], ((x - xb) * w[:, None]).T @ (x - xb),
                                   rtol=1e-10, atol=1e-6)
        ref = kabsch(x, yy, w)
        np.testing.assert_allclose(fits[b], ref, atol=1e-9)
        err = np.sum(w * np.sum((apply(ref, x) - yy) ** 2, axis=1))
        assert mo.error(fits)[b] == pytest.approx(err, rel=1e-8)
    # raw sums for kabsch_from_moments agree
    M, sx, sy, C = mo.raw
    vb = leg.vertex_bone
    np.testing.assert_allclose(sy, np.stack([np.bincount(vb, weights=m * y[:, k])
                                             for k in range(3)], 1), rtol=1e-10)
    np.testing.assert_allclose(C[2], np.einsum("n,ni,nj->ij", m[vb == 2], y[vb == 2],
                                               leg.rest[vb == 2]), rtol=1e-9)
    assert np.linalg.det(fits[:, :3, :3]) == pytest.approx(np.ones(leg.n_bones))


def test_posed_positions_reference(leg):
    rng = np.random.default_rng(2)
    T = perturb(leg, rng, 0.5, 20.0)
    ref = np.einsum("nij,nj->ni", T[leg.vertex_bone, :3, :3], leg.rest) + T[leg.vertex_bone, :3, 3]
    np.testing.assert_allclose(posed_positions(leg, T), ref, atol=1e-10)
    with pytest.raises(TemplateError):
        posed_positions(leg, T[:2])


# ============================================================================ constrained pose


def reference_constrain_pose(template, targets, masses, max_sweeps, tol, target_sweeps,
                             margin):
    """Slow vertex-based implementation of the same sweeps (kabsch on vertex arrays)."""
    x, y, m, vb = template.rest, targets, masses, template.vertex_bone
    B = template.n_bones
    idx = [np.flatnonzero(vb == b) for b in range(B)]
    T = np.stack([kabsch(x[i], y[i], m[i]) for i in idx])
    names = template.bone_names
    J = template.joints

    def posed(b):
        return apply(T[b], x[idx[b]])

    def rotation_fit(src, dst, w):
        return polar_rotation((dst * w[:, None]).T @ src)

    def turn(side, W, centre):
        G = rigid_matrix(W, centre - W @ centre)
        for b in side:
            T[b] = G @ T[b]

    def state(j):
        P = T[names.index(J[j].parent)] @ template.frames[J[j].parent_frame].matrix
        Q = T[names.index(J[j].child)] @ template.frames[J[j].child_frame].matrix
        r = matrix_to_rotvec(P[:3, :3].T @ Q[:3, :3])
        a = J[j].limits.angles
        return P, Q, r, min(limit_value(r, a), limit_value(equivalent_rotvec(r), a))

    for sweep in range(max_sweeps):
        label = list(range(B))
        corrected = False
        for j, joint in enumerate(J):
            p, c = names.index(joint.parent), names.index(joint.child)
            same = label[p] == label[c]
            P, Q, r, val = state(j)
            d = Q[:3, 3] - P[:3, 3]
            tmax, a = joint.limits.shift, joint.limits.angles
            if not (np.linalg.norm(d) <= tmax + tol and val <= 1 + tol):
                corrected = True
                sp = [p] if same else [b for b in range(B) if label[b] == label[p]]
                sc = [c] if same else [b for b in range(B) if label[b] == label[c]]
                goal = {b: (y[idx[b]] if sweep < target_sweeps else posed(b)) for b in sp + sc}
                Mp = sum(m[idx[b]].sum() for b in sp)
                Mc = sum(m[idx[b]].sum() for b in sc)
                dn = np.linalg.norm(d)
                if dn > tmax:
                    k = 1 - (1 - margin) * tmax / dn
                    for b in sp:
                        T[b, :3, 3] += Mc / (Mp + Mc) * k * d
                    for b in sc:
                        T[b, :3, 3] -= Mp / (Mp + Mc) * k * d
                P, Q, _, _ = state(j)
                for side, centre in ((sp, P[:3, 3].copy()), (sc, Q[:3, 3].copy())):
                    src = np.concatenate([posed(b) - centre for b in side])
                    dst = np.concatenate([goal[b] - centre for b in side])
                    w = np.concatenate([m[idx[b]] for b in side])
                    turn(side, rotation_fit(src, dst, w), centre)
                P, Q, r, val = state(j)
                if val > (1 - margin) ** 2:
                    Rs = rotvec_to_matrix(project_rotation(r, a * (1 - margin)))
                    if Mc <= Mp:
                        turn(sc, P[:3, :3] @ Rs @ Q[:3, :3].T, Q[:3, 3].copy())
                    else:
                        turn(sp, Q[:3, :3] @ Rs.T @ P[:3, :3].T, P[:3, 3].copy())
                both = sp + sc
                G = kabsch(np.concatenate([posed(b) for b in both]),
                           np.concatenate([goal[b] for b in both]),
                           np.concatenate([m[idx[b]] for b in both]))
                for b in both:
                    T[b] = G @ T[b]
            if not same:
                old = label[c]
                label = [label[p] if lb == old else lb for lb in label]
        if not corrected:
            break
    return T


@pytest.mark.parametrize("target_sweeps", [1, 0])
def test_constrain_pose_matches_vertex_reference(leg, target_sweeps):
    rng = np.random.default_rng(3)
    y = posed_positions(leg, perturb(leg, rng, 0.05, 1.0))
    m = leg.vertex_masses()
    res = constrain_pose(leg, y, masses=m, max_sweeps=3, target_sweeps=target_sweeps)
    ref = reference_constrain_pose(leg, y, m, 3, 1e-6, target_sweeps, 1e-3)
    np.testing.assert_allclose(res.bone_transforms, ref, atol=1e-7)
    assert res.sweeps >= 1


def test_cyclic_skeleton_converges(leg):
    assert count_cycles(leg) == 2
    m = leg.vertex_masses()
    for seed in range(8):
        rng = np.random.default_rng(seed)
        y = posed_positions(leg, perturb(leg, rng, 0.05, 1.0))
        before = constrain_pose(leg, y, masses=m, max_sweeps=0)
        assert not before.valid.all()  # the test is not vacuous
        res = constrain_pose(leg, y, masses=m)
        assert res.valid.all(), (seed, res.limit_values, np.linalg.norm(res.shifts, axis=1))
        assert res.sweeps < 20
        assert np.all(res.limit_values <= 1 + 1e-6)
        assert np.all(np.linalg.norm(res.shifts, axis=1)
                      <= np.array([j.limits.shift for j in leg.joints]) + 1e-6)
        # a rigid motion of each bone, and frames follow
        np.testing.assert_allclose(res.positions, posed_positions(leg, res.bone_transforms))
        R = res.bone_transforms[:, :3, :3]
        np.testing.assert_allclose(np.einsum("bji,bjk->bik", R, R), np.tile(np.eye(3), (4, 1, 1)),
                                   atol=1e-10)


def test_within_limits_targets_are_reproduced(leg_tree, leg):
    rng = np.random.default_rng(4)
    for _ in range(3):
        r = random_valid_angles(leg_tree, rng)
        T = forward_kinematics(leg_tree, r)
        y = posed_positions(leg_tree, T)
        res = constrain_pose(leg_tree, y)
        assert res.sweeps == 0 and res.valid.all()
        np.testing.assert_allclose(res.bone_transforms, res.initial_transforms, atol=0)
        np.testing.assert_allclose(res.bone_transforms, T, atol=1e-8)
        np.testing.assert_allclose(res.rotvecs, r, atol=1e-10)
        assert np.abs(res.positions - y).max() < 1e-8
        assert res.rms < 1e-4  # from moments: cancellation limits it to ~1e-6 mm here
    # the cyclic leg at rest is valid as it is
    res = constrain_pose(leg, leg.rest)
    assert res.sweeps == 0 and res.valid.all()


def test_beyond_limits_come_back(leg_tree):
    knee = [j.name for j in leg_tree.joints].index("knee")
    r = np.zeros((len(leg_tree.joints), 3))
    r[knee] = [0.0, 0.0, -np.radians(150.0)]  # the knee allows 120 deg of flexion about -z
    y = posed_positions(leg_tree, forward_kinematics(leg_tree, r))
    res = constrain_pose(leg_tree, y)
    assert res.valid.all()
    assert res.sweeps == 1  # a tree is settled in one sweep
    np.testing.assert_allclose(res.rotvecs[knee], [0, 0, -np.radians(120.0) * (1 - 1e-3)],
                               atol=1e-9)
    assert res.angles_deg[knee, 2] == pytest.approx(-120.0 * (1 - 1e-3))
    # the tibia (lighter than the femur) was turned back; the result fits better than
    # clamping the joint angle in forward kinematics
    clamped = posed_positions(leg_tree, forward_kinematics(leg_tree, project_rotations(
        r, np.array([j.limits.angles for j in leg_tree.joints]))))
    m = leg_tree.vertex_masses()
    rms_clamped = np.sqrt(np.sum(m * np.sum((clamped - y) ** 2, 1)) / m.sum())
    assert 0 < res.rms < rms_clamped


def _spheres(shift_limit: float):
    """Two concentric icospheres (radii 10 and 20 mm) joined at their common centre."""
    trimesh = pytest.importorskip("trimesh")
    s1 = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    s2 = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    c = np.array([5.0, -3.0, 2.0])
    frames = [_frame("a", "inner", c), _frame("b", "outer", c)]
    joint = Joint("j", "inner", "outer", "a", "b",
                  JointLimits(np.full((3, 2), np.pi / 2), shift_limit))
    return Template.from_bones([("inner", s1.vertices + c, s1.faces),
                                ("outer", s2.vertices + c, s2.faces)], frames, [joint]).validate()


def test_mass_split_two_bones():
    t = _spheres(shift_limit=1.0)
    Mp, Mc = t.bone_masses()
    assert Mc == pytest.approx(4 * Mp, rel=1e-6)  # area ~ r^2
    u, w = np.array([3.0, 1.0, 0.0]), np.array([-2.0, 0.5, 1.0])
    y = t.rest + np.where((t.vertex_bone == 0)[:, None], u, w)
    res = constrain_pose(t, y, margin=0.0)
    d = w - u  # the joint shift ct - pt after the per-bone fits
    k = 1 - 1.0 / np.linalg.norm(d)
    np.testing.assert_allclose(res.bone_transforms[0, :3, 3], u + Mc / (Mp + Mc) * k * d,
                               atol=1e-9)
    np.testing.assert_allclose(res.bone_transforms[1, :3, 3], w - Mp / (Mp + Mc) * k * d,
                               atol=1e-9)
    np.testing.assert_allclose(res.bone_transforms[:, :3, :3], np.tile(np.eye(3), (2, 1, 1)),
                               atol=1e-9)
    assert np.linalg.norm(res.shifts[0]) == pytest.approx(1.0)
    assert res.valid.all()


def test_pose_result_frames_and_errors(leg):
    rng = np.random.default_rng(5)
    y = posed_positions(leg, perturb(leg, rng, 0.05, 1.0))
    res = constrain_pose(leg, y)
    fr = res.frames(leg)
    assert set(fr) == set(leg.frames)
    k = leg.bone_index("l_tibia")
    np.testing.assert_allclose(fr["knee_c"], res.bone_transforms[k] @ leg.frames["knee_c"].matrix)
    assert res.angles_deg.shape == (5, 3) and res.joint_names[0] == "knee"
    assert res.rms >= res.rms_initial
    with pytest.raises(TemplateError, match="targets"):
        constrain_pose(leg, y[:-1])
    with pytest.raises(TemplateError, match="masses"):
        constrain_pose(leg, y, masses=np.ones(3))
    bad = y.copy()
    bad[0, 0] = np.nan
    with pytest.raises(TemplateError, match="non-finite"):
        constrain_pose(leg, bad)


# ============================================================================ kinematics


def test_spanning_tree_breaks_cycles(leg):
    order, root, off = spanning_tree(leg)
    assert root == leg.bone_index("l_femur")  # the heaviest bone that is never a child
    names = [leg.joints[j].name for j in off]
    assert sorted(names) == ["patellar_lig", "tibfib_dist"]
    assert len(order) == leg.n_bones - 1 and not set(order) & set(off)
    order2, root2, off2 = spanning_tree(leg, root="l_patella")
    assert root2 == leg.bone_index("l_patella") and len(off2) == 2
    with pytest.raises(TemplateError, match="unknown bone"):
        spanning_tree(leg, root="skull")


def test_forward_kinematics_round_trip(leg_tree, leg):
    assert np.allclose(forward_kinematics(leg, np.zeros((5, 3))), np.eye(4))
    rng = np.random.default_rng(6)
    r = random_valid_angles(leg_tree, rng, scale=1.0)
    t = rng.normal(size=r.shape) * 0.3
    T = forward_kinematics(leg_tree, r, t)
    shifts, rotvecs = joint_state(leg_tree, T)
    np.testing.assert_allclose(rotvecs, r, atol=1e-12)
    np.testing.assert_allclose(shifts, t, atol=1e-10)
    assert np.allclose(T[0], np.eye(4))  # the root stays
    # mapping input; an off-tree joint is ignored on the cyclic leg
    by_name = {j.name: r[k] for k, j in enumerate(leg_tree.joints)}
    T2 = forward_kinematics(leg, by_name)
    np.testing.assert_allclose(T2, forward_kinematics(leg_tree, r), atol=1e-12)
    by_name["patellar_lig"] = np.array([0.3, 0.0, 0.0])
    np.testing.assert_allclose(forward_kinematics(leg, by_name), T2, atol=1e-12)
    with pytest.raises(TemplateError, match="unknown joint"):
        forward_kinematics(leg, {"elbow": np.zeros(3)})
    with pytest.raises(TemplateError, match="shape"):
        forward_kinematics(leg, np.zeros((2, 3)))
    # another root, with a root transform: the joints are the same
    G = rigid_matrix(rotvec_to_matrix(np.array([0.1, 0.2, 0.3])), np.array([1.0, 2.0, 3.0]))
    T3 = forward_kinematics(leg_tree, r, t, root="l_fibula", root_transform=G)
    np.testing.assert_allclose(T3[leg_tree.bone_index("l_fibula")], G)
    s3, r3 = joint_state(leg_tree, T3)
    np.testing.assert_allclose(r3, r, atol=1e-12)
    np.testing.assert_allclose(s3, t, atol=1e-9)


def test_forward_kinematics_relative_to_rest_joint():
    """Frames that differ at rest: J_new = J_rest . {t, R(r)}."""
    t = _spheres(shift_limit=np.inf)
    Rr = rotvec_to_matrix(np.array([0.0, 0.4, 0.0]))
    t.frames["b"].matrix[:3, :3] = Rr  # the child frame is turned at rest
    t.frames["b"].matrix[:3, 3] += [1.0, 0.0, 0.0]
    J_rest = np.linalg.inv(t.frames["a"].matrix) @ t.frames["b"].matrix
    r, s = np.array([[0.1, -0.2, 0.3]]), np.array([[0.5, 0.0, -0.5]])
    T = forward_kinematics(t, r, s)
    shifts, rotvecs = joint_state(t, T)
    J = rigid_matrix(rotvec_to_matrix(rotvecs[0]), shifts[0])
    np.testing.assert_allclose(J, J_rest @ rigid_matrix(rotvec_to_matrix(r[0]), s[0]),
                               atol=1e-12)


def test_posed_template(leg):
    rng = np.random.default_rng(7)
    T = perturb(leg, rng, 0.3, 10.0)
    out = posed_template(leg, T)
    out.validate()
    np.testing.assert_allclose(out.rest, posed_positions(leg, T))
    np.testing.assert_allclose(out.current, out.rest)
    k = leg.bone_index("l_patella")
    np.testing.assert_allclose(out.frames["patellar_lig_p"].matrix,
                               T[k] @ leg.frames["patellar_lig_p"].matrix)
    # the joints of the posed template are those of the transforms
    s1, r1 = joint_state(leg, T)
    s2, r2 = joint_state(out, np.tile(np.eye(4), (leg.n_bones, 1, 1)))
    np.testing.assert_allclose(r1, r2, atol=1e-12)
    np.testing.assert_allclose(s1, s2, atol=1e-9)
    np.testing.assert_array_equal(leg.rest, _build_leg().rest)  # the input is untouched


# ============================================================================ overrides


def test_limit_overrides(tmp_path, leg):
    path = tmp_path / "limits.toml"
    path.write_text('[knee]\nangles_deg = [[5, 5], [5, 5], [10, 130]]\nshift_mm = 2.5\n'
                    '[tibfib_prox]\nshift_mm = 0.25\n')
    over = load_limit_overrides(path)
    assert set(over) == {"knee", "tibfib_prox"}
    out = apply_limit_overrides(leg, over)
    np.testing.assert_allclose(out.joint("knee").limits.degrees, [[5, 5], [5, 5], [10, 130]])
    assert out.joint("knee").limits.shift == 2.5
    assert out.joint("tibfib_prox").limits.shift == 0.25
    np.testing.assert_array_equal(out.joint("tibfib_prox").limits.angles,
                                  leg.joint("tibfib_prox").limits.angles)  # kept
    assert leg.joint("knee").limits.shift == 1.0  # the input is untouched
    rows = describe_limits(out)
    assert rows[0]["joint"] == "knee" and rows[0]["angles_deg"][2] == [10.0, 130.0]
    assert rows[0]["shift_mm"] == 2.5

    with pytest.raises(TemplateError, match="unknown joint 'elbow'.*knee"):
        apply_limit_overrides(leg, {"elbow": JointLimits()})
    for text, msg in [("[knee]\nangles_deg = [[5, 5], [5, 5]]\n", "angles_deg"),
                      ("[knee]\nangles_deg = [[5, -5], [5, 5], [5, 5]]\n", "angles_deg"),
                      ("[knee]\nshift_mm = -1\n", "shift_mm"),
                      ("[knee]\nspeed = 3\n", "unknown keys"),
                      ("knee = 3\n", "table"),
                      ("[knee\n", "TOML")]:
        path.write_text(text)
        with pytest.raises(TemplateError, match=msg):
            load_limit_overrides(path)
    with pytest.raises(TemplateError, match="not found"):
        load_limit_overrides(tmp_path / "missing.toml")


# ============================================================================ MyoHand


def test_myohand_forward_kinematics_and_pose(hand):
    assert hand.n_bones == 29 and len(hand.joints) == 28
    rng = np.random.default_rng(8)
    m = hand.vertex_masses()
    for _ in range(2):
        r = random_valid_angles(hand, rng, scale=0.95, dof_only=True)
        T = forward_kinematics(hand, r)
        shifts, rotvecs = joint_state(hand, T)
        np.testing.assert_allclose(rotvecs, r, atol=1e-12)
        np.testing.assert_allclose(shifts, 0, atol=1e-9)
        res = constrain_pose(hand, posed_positions(hand, T), masses=m)
        assert res.sweeps == 0 and res.valid.all()
        np.testing.assert_allclose(res.rotvecs, r, atol=1e-6)
        np.testing.assert_allclose(res.bone_transforms, T, atol=1e-6)


def test_myohand_rigid_groups_and_limits_of_frames(hand):
    from skelmorph.limits import active_axes
    from skelmorph.pose import joints_within_limits
    from skelmorph.skeleton import rigid_groups

    g = rigid_groups(hand)
    active = active_axes(hand).any(axis=1)
    # a tree: one group for the root plus one per moving joint; welds share their group
    assert g.max() + 1 == 1 + active.sum()
    for joint, moves in zip(hand.joints, active, strict=True):
        same = g[hand.bone_index(joint.parent)] == g[hand.bone_index(joint.child)]
        assert same != moves, joint.name
    assert joints_within_limits(hand).all()  # at rest
    r = random_valid_angles(hand, np.random.default_rng(3), scale=0.9, dof_only=True)
    posed = posed_template(hand, forward_kinematics(hand, r))
    assert joints_within_limits(posed).all()
    j = [jt.name for jt in hand.joints].index("2midph_r")  # a hinge: flexion only
    r[j] = [1.3 * hand.joints[j].limits.angles[0, 0], 0.0, 0.0]  # 30 % past its flexion
    beyond = posed_template(hand, forward_kinematics(hand, r))
    valid = joints_within_limits(beyond)
    assert not valid[j] and valid.sum() == len(valid) - 1


def test_myohand_joint_frames_projected_one_by_one(hand):
    """Child frames moved so each joint sits at its projection: all valid, valid joints
    untouched, the projected states equal project_rotations / project_shift of the
    states, parent frames and bones unchanged, projecting twice changes nothing."""
    from skelmorph.pose import frames_pose, joints_within_limits, project_joint_frames

    rng = np.random.default_rng(5)
    r = random_valid_angles(hand, rng, scale=1.0, dof_only=True)
    r[::3] *= 1.4  # a third of the joints beyond their limits
    t = posed_template(hand, forward_kinematics(hand, r))
    for j in t.joints[::4]:  # and some shifted 0.8 mm (limit 0.5 mm)
        t.frames[j.child_frame].matrix[:3, 3] += 0.8 * rng.normal(size=3) / np.sqrt(3)
    before = frames_pose(t)
    assert not before.valid.all() and before.valid.any()
    moved = project_joint_frames(t)
    out = t.copy()
    for name, M in moved.items():
        out.frames[name].matrix = M
    after = frames_pose(out)
    assert joints_within_limits(out).all()
    ang = np.array([j.limits.angles for j in t.joints])
    expect = project_rotations(before.rotvecs, ang)
    np.testing.assert_allclose(
        np.array([_as_matrix(a) for a in after.rotvecs]),
        np.array([_as_matrix(e) for e in expect]), atol=1e-9)
    tmax = np.array([j.limits.shift for j in t.joints])
    np.testing.assert_allclose(np.linalg.norm(after.shifts, axis=1),
                               np.minimum(np.linalg.norm(before.shifts, axis=1), tmax),
                               atol=1e-9)
    for k, j in enumerate(t.joints):
        np.testing.assert_array_equal(out.frames[j.parent_frame].matrix,
                                      t.frames[j.parent_frame].matrix)
        if before.valid[k]:
            np.testing.assert_allclose(out.frames[j.child_frame].matrix,
                                       t.frames[j.child_frame].matrix, atol=1e-9)
    np.testing.assert_array_equal(out.rest, t.rest)
    again = project_joint_frames(out)
    for name, M in again.items():
        np.testing.assert_allclose(M, out.frames[name].matrix, atol=1e-9)


def _as_matrix(r):
    """A rotation vector as its rotation matrix (r and r' are the same rotation)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(r).as_matrix()


def test_myohand_beyond_limits_are_projected(hand):
    rng = np.random.default_rng(9)
    m = hand.vertex_masses()
    r = random_valid_angles(hand, rng, scale=1.0, dof_only=True) * 1.6
    ang = np.array([j.limits.angles for j in hand.joints])
    assert np.any(limit_value(r, ang) > 1.2)
    y = posed_positions(hand, forward_kinematics(hand, r))
    y += rng.normal(size=y.shape) * 0.2
    res = constrain_pose(hand, y, masses=m)
    assert res.valid.all()
    assert np.all(res.limit_values <= 1 + 1e-6)
    assert res.sweeps <= 2
    # joints pushed beyond a DoF limit end on it (projected), up to the margin
    clamped = project_rotations(r, ang)
    far = limit_value(r, ang) > 1.5
    np.testing.assert_allclose(res.rotvecs[far], clamped[far], atol=np.radians(8))


def test_myohand_with_a_carpal_cycle(hand):
    t = hand.copy()
    s, c = t.bone_index("scaphoid_r"), t.bone_index("capitate_r")
    mid = 0.5 * (t.rest[t.vertex_bone == s].mean(0) + t.rest[t.vertex_bone == c].mean(0))
    t.frames["sc:p"] = _frame("sc:p", "scaphoid_r", mid)
    t.frames["sc:c"] = _frame("sc:c", "capitate_r", mid)
    t.joints.append(Joint("scaphocapitate", "scaphoid_r", "capitate_r", "sc:p", "sc:c",
                          JointLimits(np.radians(np.full((3, 2), 5.0)), 1.0)))
    t.validate()
    assert count_cycles(t) == 1
    rng = np.random.default_rng(10)
    m = t.vertex_masses()
    r = random_valid_angles(hand, rng, scale=0.8, dof_only=True)
    y = posed_positions(hand, forward_kinematics(hand, r))
    y = posed_positions(t, perturb(t, rng, 0.02, 0.3)) - t.rest + y
    res = constrain_pose(t, y, masses=m)
    assert res.valid.all(), (res.sweeps, res.limit_values.max())
    assert res.sweeps < 20


def central_root_reference(template):
    """Plain breadth-first search over the rigid groups from every group."""
    from skelmorph.skeleton import rigid_groups

    label = rigid_groups(template)
    G = label.max() + 1
    nbrs = {g: set() for g in range(G)}
    for j in template.joints:
        a, b = label[template.bone_index(j.parent)], label[template.bone_index(j.child)]
        if a != b:
            nbrs[a].add(b)
            nbrs[b].add(a)
    costs = []
    for g in range(G):
        hops, frontier, d = {g: 0}, [g], 0
        while frontier:
            d += 1
            frontier = [n for f in frontier for n in nbrs[f] if n not in hops]
            for n in frontier:
                hops.setdefault(n, d)
        costs.append(sum(hops.get(label[b], G) for b in range(template.n_bones)))
    centre = int(np.argmin(costs))
    mass = template.bone_masses()
    return max((b for b in range(template.n_bones) if label[b] == centre), key=lambda b: mass[b])


def test_central_root(hand, leg):
    from skelmorph.skeleton import central_root, rigid_groups

    root = central_root(hand)
    g = rigid_groups(hand)
    assert g[root] == g[hand.bone_index("capitate_r")]  # the palm, not the forearm
    assert root == central_root_reference(hand)
    assert central_root(leg) == central_root_reference(leg)


def test_limit_kernels_are_compiled_for_writable_arrays_only():
    """Read-only limits (e.g. a frozen model's) reach the kernels as writable C arrays, so
    each kernel has one specialisation (a read-only array type compiled them again)."""
    from skelmorph import limits

    a = np.full((4, 3, 2), 0.5)
    a.setflags(write=False)
    r = np.array([[1.0, 0.0, 0.0]] * 4)
    expected = limits.project_rotations(r, a.copy())
    np.testing.assert_array_equal(limits.project_rotations(r, a), expected)
    np.testing.assert_array_equal(limits.project_rotation(r[0], a[0]), expected[0])
    for kernel in (limits._project_rotations_nb, limits.project_rotation_nb):
        for sig in kernel.signatures:
            arrays = [t for t in sig if hasattr(t, "mutable")]
            assert all(t.mutable and t.layout == "C" for t in arrays), sig
