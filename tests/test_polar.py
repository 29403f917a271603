"""Rotation factor of the polar decomposition: Newton fast path vs the SVD reference."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

from skelmorph.geometry.polar import polar_rotation_3x3, polar_rotations, polar_rotations_reference


def _random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def _assert_rotations(R, atol=1e-12):
    eye = np.broadcast_to(np.eye(3), R.shape)
    assert np.abs(R @ np.swapaxes(R, -1, -2) - eye).max() < atol
    assert np.abs(np.linalg.det(R) - 1.0).max() < atol


def _objective(R, A):
    """trace(R^T A): the polar / Kabsch rotation maximises it over det +1 rotations."""
    return np.einsum("kij,kij->k", R, A)


def test_random_matrices_match_svd_where_det_positive():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(20000, 3, 3)) * rng.uniform(1e-3, 1e3, size=(20000, 1, 1))
    R, newton = polar_rotations(A, return_newton=True)
    _assert_rotations(R)
    ref = polar_rotations_reference(A)
    _assert_rotations(ref)
    det = np.linalg.det(A)
    s = np.linalg.svd(A, compute_uv=False)
    well = (det > 0) & (s[:, 0] / s[:, 2] < 1e6)
    assert well.sum() > 5000
    assert np.abs(R - ref)[well].max() < 1e-12
    # Newton answered every positive-det, well-conditioned matrix; negative det fell back
    assert newton[well].all()
    assert not newton[det < 0].any()
    # everywhere (negative det too) the answer is the closest proper rotation
    sep = (s[:, 1] - s[:, 2]) / s[:, 0] > 1e-3
    assert np.abs(R - ref)[sep].max() < 1e-10
    assert np.all(_objective(R, A) >= _objective(ref, A) - 1e-11 * s[:, 0])


def test_negative_determinant_gives_flipped_kabsch_rotation():
    rng = np.random.default_rng(1)
    Q = _random_rotations(rng, 500)
    V = _random_rotations(rng, 500)
    s = np.stack([np.full(500, 3.0), np.full(500, 2.0), np.full(500, 1.0)], axis=1)
    A = (Q * s[:, None, :]) @ V.transpose(0, 2, 1)
    A[:, :, :] = A @ np.diag([1.0, 1.0, -1.0])  # det < 0: a reflection's polar factor
    assert np.all(np.linalg.det(A) < 0)
    R = polar_rotations(A)
    _assert_rotations(R)
    # A = Q S V^T diag(1,1,-1): the answer flips the smallest singular direction
    Vf = np.diag([1.0, 1.0, -1.0]) @ V
    expected = Q @ np.diag([1.0, 1.0, -1.0]) @ Vf.transpose(0, 2, 1)
    assert np.abs(R - expected).max() < 1e-12


def test_rank_one_and_two_matrices():
    rng = np.random.default_rng(2)
    r1 = rng.normal(size=(2000, 3, 1)) * rng.normal(size=(2000, 1, 3))
    r2 = rng.normal(size=(2000, 3, 2)) @ rng.normal(size=(2000, 2, 3))
    for A in (r1, r2):
        R = polar_rotations(A)
        _assert_rotations(R)
        ref = polar_rotations_reference(A)
        norm = np.linalg.norm(A, axis=(1, 2))
        # optimal: as large a trace(R^T A) as the SVD answer (rank 1 is not unique)
        assert np.all(np.abs(_objective(R, A) - _objective(ref, A)) < 1e-12 * norm)
    # rank 2 has a unique closest rotation: equal to the SVD answer
    R2 = polar_rotations(r2)
    s = np.linalg.svd(r2, compute_uv=False)
    sep = s[:, 1] / s[:, 0] > 1e-3
    assert np.abs(R2 - polar_rotations_reference(r2))[sep].max() < 1e-9


def test_near_singular_positive_det_matches_truth():
    rng = np.random.default_rng(3)
    n = 3000
    U, V = _random_rotations(rng, n), _random_rotations(rng, n)
    s = np.stack([np.ones(n), rng.uniform(0.1, 1.0, n), 10.0 ** rng.uniform(-15, -4, n)], 1)
    A = (U * s[:, None, :]) @ V.transpose(0, 2, 1)
    R, newton = polar_rotations(A, return_newton=True)
    _assert_rotations(R)
    truth = U @ V.transpose(0, 2, 1)
    assert np.abs(R - truth).max() < 1e-12
    assert newton.any() and not newton.all()  # both paths were taken


def test_rotations_and_rotation_times_spd_are_recovered():
    rng = np.random.default_rng(4)
    Q = _random_rotations(rng, 1000)
    R = polar_rotations(Q)
    assert np.abs(R - Q).max() < 1e-13
    B = rng.normal(size=(1000, 3, 3))
    H = B @ B.transpose(0, 2, 1) + 0.1 * np.eye(3)
    R = polar_rotations(Q @ H)
    assert np.abs(R - Q).max() < 1e-10


def test_special_inputs():
    R = polar_rotations(np.zeros((2, 3, 3)))
    assert np.array_equal(R, np.broadcast_to(np.eye(3), (2, 3, 3)))
    one = polar_rotations(np.diag([2.0, 3.0, 4.0]))
    assert one.shape == (3, 3) and np.allclose(one, np.eye(3), atol=1e-15)
    assert polar_rotations(np.zeros((0, 3, 3))).shape == (0, 3, 3)
    with pytest.raises(ValueError, match="NaN"):
        polar_rotations(np.full((1, 3, 3), np.nan))
    with pytest.raises(ValueError, match=r"\(K, 3, 3\)"):
        polar_rotations(np.zeros((4, 2, 3)))


@njit(cache=True)
def _call_from_numba(A):
    out = np.empty_like(A)
    flags = np.empty(A.shape[0], dtype=np.bool_)
    for k in range(A.shape[0]):
        flags[k] = polar_rotation_3x3(A[k], out[k])
    return out, flags


def test_per_matrix_function_is_numba_callable():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(200, 3, 3))
    out, flags = _call_from_numba(A)
    R, newton = polar_rotations(A, return_newton=True)
    assert np.abs(out - R).max() < 1e-14 and np.array_equal(flags, newton)
    nan = _call_from_numba(np.full((1, 3, 3), np.inf))[0]
    assert np.isnan(nan).all()
