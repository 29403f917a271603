"""Rotation vectors, quaternions and the batched Kabsch from moments."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from skelmorph.geometry.rigid import apply, kabsch
from skelmorph.geometry.rotations import (
    compose,
    equivalent_rotvec,
    kabsch_from_moments,
    matrix_to_quat,
    matrix_to_rotvec,
    polar_rotation,
    quat_to_rotvec,
    rigid_matrix,
    rotation_angle,
    rotation_distance,
    rotvec_to_matrix,
    rotvec_to_quat,
    skew,
)


def random_rotvecs(rng, n, max_angle=np.pi):
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * rng.uniform(0, max_angle, n)[:, None]


def test_rotvec_matrix_round_trip_and_reference():
    rng = np.random.default_rng(0)
    r = random_rotvecs(rng, 500)
    R = rotvec_to_matrix(r)
    np.testing.assert_allclose(R, Rotation.from_rotvec(r).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(matrix_to_rotvec(R), r, atol=1e-12)
    # batch shapes are kept
    assert rotvec_to_matrix(r.reshape(5, 100, 3)).shape == (5, 100, 3, 3)
    assert matrix_to_rotvec(R.reshape(5, 100, 3, 3)).shape == (5, 100, 3)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-3, np.pi - 1e-9, np.pi])
def test_matrix_to_rotvec_extreme_angles(angle):
    rng = np.random.default_rng(1)
    u = rng.normal(size=(20, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = angle * u
    back = matrix_to_rotvec(Rotation.from_rotvec(r).as_matrix())
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), angle, atol=1e-12)
    # same rotation (at pi the sign of the axis is free)
    np.testing.assert_allclose(rotvec_to_matrix(back), Rotation.from_rotvec(r).as_matrix(),
                               atol=1e-12)
    if angle < np.pi - 1e-6:
        np.testing.assert_allclose(back, r, atol=1e-12 * max(1.0, angle))


def test_quaternions():
    rng = np.random.default_rng(2)
    r = random_rotvecs(rng, 300)
    q = rotvec_to_quat(r)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    ref = Rotation.from_rotvec(r).as_quat(scalar_first=True)
    ref[ref[:, 0] < 0] *= -1
    np.testing.assert_allclose(q, ref, atol=1e-14)
    np.testing.assert_allclose(matrix_to_quat(rotvec_to_matrix(r)), ref, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotvec(-q), r, atol=1e-12)  # q and -q: same rotation


def test_equivalent_rotvec_is_the_same_rotation():
    rng = np.random.default_rng(3)
    r = random_rotvecs(rng, 200)
    e = equivalent_rotvec(r)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 2 * np.pi - np.linalg.norm(r, axis=1))
    np.testing.assert_allclose(rotvec_to_matrix(e), rotvec_to_matrix(r), atol=1e-12)
    np.testing.assert_allclose(equivalent_rotvec(e), r, atol=1e-12)
    np.testing.assert_array_equal(equivalent_rotvec(np.zeros(3)), np.zeros(3))


def test_compose_and_distance():
    rng = np.random.default_rng(4)
    a, b = random_rotvecs(rng, 100), random_rotvecs(rng, 100)
    np.testing.assert_allclose(rotvec_to_matrix(compose(a, b)),
                               rotvec_to_matrix(a) @ rotvec_to_matrix(b), atol=1e-12)
    d = rotation_distance(a, b)
    ref = (Rotation.from_rotvec(a).inv() * Rotation.from_rotvec(b)).magnitude()
    np.testing.assert_allclose(d, ref, atol=1e-12)
    np.testing.assert_allclose(rotation_angle(rotvec_to_matrix(a)), np.linalg.norm(a, axis=1),
                               atol=1e-12)
    # tiny distances stay accurate (no arccos of ~1)
    np.testing.assert_allclose(rotation_distance(a, compose(a, np.array([1e-9, 0, 0]))), 1e-9,
                               rtol=1e-6)


def test_skew_and_rigid_matrix():
    v, w = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.1, -4.0])
    np.testing.assert_allclose(skew(v) @ w, np.cross(v, w))
    R = rotvec_to_matrix(np.array([0.1, 0.2, 0.3]))
    T = rigid_matrix(R, np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(T[:3, :3], R)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    assert rigid_matrix(np.tile(R, (4, 1, 1)), np.zeros((4, 3))).shape == (4, 4, 4)


def _moments(src, dst, w):
    return (w.sum(), (w[:, None] * src).sum(0), (w[:, None] * dst).sum(0),
            np.einsum("n,ni,nj->ij", w, dst, src))


def test_kabsch_from_moments_matches_svd_reference():
    rng = np.random.default_rng(5)
    B = 12
    masses, ss, sd, cr, refs = [], [], [], [], []
    for b in range(B):
        n = rng.integers(3, 40)
        src = rng.normal(size=(n, 3)) * rng.uniform(1, 50)
        T = rigid_matrix(rotvec_to_matrix(random_rotvecs(rng, 1)[0]), rng.normal(size=3) * 20)
        dst = apply(T, src) + rng.normal(size=(n, 3)) * (0.0 if b < 3 else 2.0)
        w = rng.uniform(0.1, 3.0, n)
        m, s, d, c = _moments(src, dst, w)
        masses.append(m), ss.append(s), sd.append(d), cr.append(c)
        refs.append(kabsch(src, dst, w))
        if b < 3:
            np.testing.assert_allclose(kabsch(src, dst, w), T, atol=1e-9)
    out = kabsch_from_moments(np.array(masses), np.array(ss), np.array(sd), np.array(cr))
    np.testing.assert_allclose(out, np.array(refs), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(out[:, :3, :3]), 1.0, atol=1e-12)


def test_kabsch_from_moments_never_reflects():
    rng = np.random.default_rng(6)
    src = rng.normal(size=(30, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a mirror image: the best *reflection* is exact
    w = np.ones(30)
    out = kabsch_from_moments(*[np.asarray(a)[None] for a in _moments(src, dst, w)])[0]
    assert np.linalg.det(out[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(out, kabsch(src, dst, w), atol=1e-9)
    # zero mass: identity
    np.testing.assert_array_equal(
        kabsch_from_moments(np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3)),
                            np.zeros((1, 3, 3)))[0], np.eye(4))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=9, max_size=9))
def test_polar_rotation_is_a_rotation(entries):
    H = np.array(entries).reshape(3, 3)
    R = polar_rotation(H)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) > 0
    # R maximises trace(R^T H) over rotations: no random rotation does better
    rng = np.random.default_rng(0)
    best = np.trace(R.T @ H)
    others = rotvec_to_matrix(random_rotvecs(rng, 200))
    assert np.all(np.einsum("nij,ij->n", others, H) <= best + 1e-9 * (1 + np.abs(H).sum()))


def test_numba_scalar_kernels_match_the_batched_functions():
    """The scalar numba versions (used inside other kernels) equal the vectorised ones,
    near 0, near pi and in between."""
    from skelmorph.geometry import rotations as rot

    rng = np.random.default_rng(7)
    r = np.concatenate([random_rotvecs(rng, 200), 1e-8 * rng.normal(size=(5, 3)),
                        [[0.0, 0.0, np.pi - 1e-7], [0.3, -0.4, 0.5]]])
    H = rng.normal(size=(50, 3, 3))
    for k, v in enumerate(r):
        R = rotvec_to_matrix(v)
        assert np.allclose(rot.rotvec_to_matrix_nb(v), R, atol=1e-12)
        assert np.allclose(rotvec_to_matrix(rot.matrix_to_rotvec_nb(R)), R, atol=1e-9)
        assert np.allclose(rot.equivalent_rotvec_nb(v), equivalent_rotvec(v), atol=1e-12)
        q, qn = rot.rotvec_to_quat_nb(v), rotvec_to_quat(v)
        assert np.allclose(q, qn, atol=1e-12)
        w = r[(k + 1) % len(r)]
        assert np.isclose(rot.rotation_distance_nb(v, w), rotation_distance(v, w), atol=1e-9)
    for A in H:
        assert np.allclose(rot.polar_rotation_nb(A), polar_rotation(A), atol=1e-9)
