"""Rotation factor of the polar decomposition of 3x3 matrices, never a reflection.

For ``A = R H`` (``R`` orthogonal, ``H`` symmetric positive semi-definite) with
``det A > 0``, ``R`` is the rotation that maximises ``trace(R^T A)``; it is what shape
matching needs (``A = sum m (g - ḡ)(xr - x̄r)^T``). Where ``det A <= 0`` the orthogonal
polar factor would be a reflection, so we return instead the closest *proper* rotation
``U diag(1, 1, det(U V^T)) V^T`` from the SVD ``A = U S V^T`` (the Kabsch answer, which
equals the polar factor whenever ``det A > 0``).

Fast path: Higham's scaled Newton iteration (Higham 1986, "Computing the polar
decomposition with applications")::

    X_0 = A / |A|_F,   X_{k+1} = (g_k X_k + X_k^{-T} / g_k) / 2,
    g_k = sqrt(|X_k^{-1}|_F / |X_k|_F)

(Frobenius-norm scaling), which converges quadratically in 5-9 steps. ``X^{-T}`` is the
cofactor matrix over the determinant. The SVD fallback (in numba too) handles
``det A <= tiny * |A|_F^3`` (reflections, rank 1 and rank 2 matrices: flat and linear
clusters happen on real meshes) and any matrix on which Newton does not converge in
``_MAX_ITER`` steps. A zero matrix gives the identity. The fallback is a one-sided
Jacobi SVD in registers (LAPACK through numba costs ~15 us a call, this ~0.5 us).

Batches run :func:`polar_rotations_block`: blocks of 64 matrices iterated in lock-step
(structure of arrays, ``error_model="numpy"`` so that no division check blocks SIMD),
about 3x faster than one matrix at a time on AVX2.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = [
    "polar_rotation_3x3",
    "polar_rotations",
    "polar_rotations_block",
    "polar_rotations_reference",
]

_MAX_ITER = 40
# Relative determinant below which the SVD answers (the matrix is a reflection or
# numerically rank deficient: det/|A|_F^3 ~ sigma_min/sigma_max for balanced others).
_DET_TINY = 1e-12
# Newton stops when |X_{k+1} - X_k|_F <= _TOL: the iteration is quadratic, the error of
# X_{k+1} is then about _TOL^2 / 2 (~5e-15), which saves the last, idle iteration.
_TOL = 1e-7


@njit(cache=True, error_model="numpy")
def _svd_rotation(A: np.ndarray, out: np.ndarray) -> None:
    """``out = U diag(1, 1, det(U V^T)) V^T`` from an SVD of ``A`` (3x3), in registers.

    One-sided Jacobi (Hestenes): plane rotations ``V`` orthogonalise the columns of
    ``B = A V`` (then ``B = U S``). Columns with ``s_k <= 1e-13 s_1`` (rank 1 and 2) get
    ``u_k`` completed orthonormally; the sign flip goes on the smallest singular value.
    """
    b = np.empty((3, 3))
    v = np.zeros((3, 3))
    for r in range(3):
        v[r, r] = 1.0
        for c in range(3):
            b[r, c] = A[r, c]
    # columns with squared norm under 1e-30 |A|_F^2 count as zero (rank deficiency)
    tiny = 0.0
    for r in range(3):
        for c in range(3):
            tiny += A[r, c] * A[r, c]
    tiny *= 1e-30
    for _sweep in range(30):
        rotated = False
        for p in range(2):
            for q in range(p + 1, 3):
                alpha = b[0, p] * b[0, p] + b[1, p] * b[1, p] + b[2, p] * b[2, p]
                beta = b[0, q] * b[0, q] + b[1, q] * b[1, q] + b[2, q] * b[2, q]
                gamma = b[0, p] * b[0, q] + b[1, p] * b[1, q] + b[2, p] * b[2, q]
                if abs(gamma) <= 1e-15 * np.sqrt(alpha * beta) or min(alpha, beta) <= tiny:
                    continue
                zeta = (beta - alpha) / (2.0 * gamma)
                t = (1.0 if zeta >= 0.0 else -1.0) / (abs(zeta) + np.sqrt(1.0 + zeta * zeta))
                if t == 0.0:
                    continue
                rotated = True
                cs = 1.0 / np.sqrt(1.0 + t * t)
                sn = cs * t
                for r in range(3):
                    bp, bq = b[r, p], b[r, q]
                    b[r, p] = cs * bp - sn * bq
                    b[r, q] = sn * bp + cs * bq
                    vp, vq = v[r, p], v[r, q]
                    v[r, p] = cs * vp - sn * vq
                    v[r, q] = sn * vp + cs * vq
        if not rotated:
            break
    s = np.empty(3)
    for k in range(3):
        s[k] = np.sqrt(b[0, k] * b[0, k] + b[1, k] * b[1, k] + b[2, k] * b[2, k])
    # sort columns by singular value, descending
    i0, i1, i2 = 0, 1, 2
    if s[i0] < s[i1]:
        i0, i1 = i1, i0
    if s[i1] < s[i2]:
        i1, i2 = i2, i1
    if s[i0] < s[i1]:
        i0, i1 = i1, i0
    idx = (i0, i1, i2)
    u = np.empty((3, 3))
    vs = np.empty((3, 3))
    for k in range(3):
        for r in range(3):
            vs[r, k] = v[r, idx[k]]
    s0 = s[i0]
    # u_0
    if s0 > 0.0:
        for r in range(3):
            u[r, 0] = b[r, i0] / s0
    else:
        u[0, 0], u[1, 0], u[2, 0] = 1.0, 0.0, 0.0
    # u_1
    if s[i1] > 1e-13 * s0:
        for r in range(3):
            u[r, 1] = b[r, i1] / s[i1]
    else:
        # the axis least aligned with u_0, made orthogonal to it
        ax = 0
        if abs(u[1, 0]) < abs(u[ax, 0]):
            ax = 1
        if abs(u[2, 0]) < abs(u[ax, 0]):
            ax = 2
        for r in range(3):
            u[r, 1] = (1.0 if r == ax else 0.0) - u[ax, 0] * u[r, 0]
        n1 = np.sqrt(u[0, 1] ** 2 + u[1, 1] ** 2 + u[2, 1] ** 2)
        for r in range(3):
            u[r, 1] /= n1
    # u_2
    if s[i2] > 1e-13 * s0 and s[i1] > 1e-13 * s0:
        for r in range(3):
            u[r, 2] = b[r, i2] / s[i2]
    else:
        u[0, 2] = u[1, 0] * u[2, 1] - u[2, 0] * u[1, 1]
        u[1, 2] = u[2, 0] * u[0, 1] - u[0, 0] * u[2, 1]
        u[2, 2] = u[0, 0] * u[1, 1] - u[1, 0] * u[0, 1]
    det_u = (
        u[0, 0] * (u[1, 1] * u[2, 2] - u[1, 2] * u[2, 1])
        - u[0, 1] * (u[1, 0] * u[2, 2] - u[1, 2] * u[2, 0])
        + u[0, 2] * (u[1, 0] * u[2, 1] - u[1, 1] * u[2, 0])
    )
    det_v = (
        vs[0, 0] * (vs[1, 1] * vs[2, 2] - vs[1, 2] * vs[2, 1])
        - vs[0, 1] * (vs[1, 0] * vs[2, 2] - vs[1, 2] * vs[2, 0])
        + vs[0, 2] * (vs[1, 0] * vs[2, 1] - vs[1, 1] * vs[2, 0])
    )
    sign = 1.0 if det_u * det_v >= 0.0 else -1.0
    for r in range(3):
        for c in range(3):
            out[r, c] = u[r, 0] * vs[c, 0] + u[r, 1] * vs[c, 1] + sign * u[r, 2] * vs[c, 2]


@njit(cache=True, error_model="numpy")
def polar_rotation_3x3(A: np.ndarray, out: np.ndarray) -> bool:
    """Write the rotation factor of one 3x3 ``A`` into ``out`` (numba-callable).

    Returns True when the Newton iteration answered, False when the SVD fallback did
    (or ``A`` is zero: identity). Non-finite ``A`` gives NaN.
    """
    nrm2 = 0.0
    finite = True
    for r in range(3):
        for c in range(3):
            v = A[r, c]
            if not np.isfinite(v):
                finite = False
            nrm2 += v * v
    if not finite:
        for r in range(3):
            for c in range(3):
                out[r, c] = np.nan
        return False
    if nrm2 == 0.0:
        for r in range(3):
            for c in range(3):
                out[r, c] = 1.0 if r == c else 0.0
        return False
    inv_n = 1.0 / np.sqrt(nrm2)
    x00 = A[0, 0] * inv_n
    x01 = A[0, 1] * inv_n
    x02 = A[0, 2] * inv_n
    x10 = A[1, 0] * inv_n
    x11 = A[1, 1] * inv_n
    x12 = A[1, 2] * inv_n
    x20 = A[2, 0] * inv_n
    x21 = A[2, 1] * inv_n
    x22 = A[2, 2] * inv_n
    # cofactors of X (C = det(X) X^{-T})
    c00 = x11 * x22 - x12 * x21
    c01 = x12 * x20 - x10 * x22
    c02 = x10 * x21 - x11 * x20
    det = x00 * c00 + x01 * c01 + x02 * c02
    # |X|_F = 1 here, so det is the relative determinant det(A)/|A|_F^3
    if not det > _DET_TINY:
        _svd_rotation(A, out)
        return False
    converged = False
    for _ in range(_MAX_ITER):
        c00 = x11 * x22 - x12 * x21
        c01 = x12 * x20 - x10 * x22
        c02 = x10 * x21 - x11 * x20
        c10 = x02 * x21 - x01 * x22
        c11 = x00 * x22 - x02 * x20
        c12 = x01 * x20 - x00 * x21
        c20 = x01 * x12 - x02 * x11
        c21 = x02 * x10 - x00 * x12
        c22 = x00 * x11 - x01 * x10
        det = x00 * c00 + x01 * c01 + x02 * c02
        if not det > 0.0:
            break
        nx = (
            x00 * x00
            + x01 * x01
            + x02 * x02
            + x10 * x10
            + x11 * x11
            + x12 * x12
            + x20 * x20
            + x21 * x21
            + x22 * x22
        )
        nc = (
            c00 * c00
            + c01 * c01
            + c02 * c02
            + c10 * c10
            + c11 * c11
            + c12 * c12
            + c20 * c20
            + c21 * c21
            + c22 * c22
        )
        # |X^{-1}|_F = |C|_F / det
        g = np.sqrt(np.sqrt(nc / nx) / det)
        a = 0.5 * g
        b = 0.5 / (g * det)
        y00 = a * x00 + b * c00
        y01 = a * x01 + b * c01
        y02 = a * x02 + b * c02
        y10 = a * x10 + b * c10
        y11 = a * x11 + b * c11
        y12 = a * x12 + b * c12
        y20 = a * x20 + b * c20
        y21 = a * x21 + b * c21
        y22 = a * x22 + b * c22
        delta = (
            (y00 - x00) ** 2
            + (y01 - x01) ** 2
            + (y02 - x02) ** 2
            + (y10 - x10) ** 2
            + (y11 - x11) ** 2
            + (y12 - x12) ** 2
            + (y20 - x20) ** 2
            + (y21 - x21) ** 2
            + (y22 - x22) ** 2
        )
        x00, x01, x02 = y00, y01, y02
        x10, x11, x12 = y10, y11, y12
        x20, x21, x22 = y20, y21, y22
        if delta <= _TOL * _TOL:
            converged = True
            break
    if not converged:
        _svd_rotation(A, out)
        return False
    out[0, 0] = x00
    out[0, 1] = x01
    out[0, 2] = x02
    out[1, 0] = x10
    out[1, 1] = x11
    out[1, 2] = x12
    out[2, 0] = x20
    out[2, 1] = x21
    out[2, 2] = x22
    return True


_BLOCK = 64


@njit(cache=True, error_model="numpy")
def polar_rotations_block(
    A: np.ndarray, out: np.ndarray, newton: np.ndarray, start: int, stop: int
) -> None:
    """Rotation factors of ``A[start:stop]`` into ``out``, the same answers as
    :func:`polar_rotation_3x3` (numba-callable).

    The Newton iteration runs on a structure-of-arrays copy of the block, all lanes in
    lock-step until every lane has converged, so that the compiler vectorises it (SIMD,
    ~3x faster than one matrix at a time). Lanes that need the SVD fallback (zero,
    non-finite, ``det <= tiny``, not converged) iterate on the identity and are answered
    by :func:`polar_rotation_3x3` at the end. ``newton[k]`` tells which path answered.
    """
    B = stop - start
    x = np.empty((9, B))
    d = np.empty(B)
    ok = np.empty(B, dtype=np.bool_)
    for lane in range(B):
        k = start + lane
        n2 = 0.0
        for r in range(3):
            for c in range(3):
                n2 += A[k, r, c] * A[k, r, c]
        good = np.isfinite(n2) and n2 > 0.0
        inv = 1.0 / np.sqrt(n2) if good else 0.0
        for r in range(3):
            for c in range(3):
                x[3 * r + c, lane] = A[k, r, c] * inv
        det = (
            x[0, lane] * (x[4, lane] * x[8, lane] - x[5, lane] * x[7, lane])
            - x[1, lane] * (x[3, lane] * x[8, lane] - x[5, lane] * x[6, lane])
            + x[2, lane] * (x[3, lane] * x[7, lane] - x[4, lane] * x[6, lane])
        )
        good = good and det > _DET_TINY
        ok[lane] = good
        if not good:
            for e in range(9):
                x[e, lane] = 0.0
            x[0, lane] = 1.0
            x[4, lane] = 1.0
            x[8, lane] = 1.0
    tol2 = _TOL * _TOL
    for _ in range(_MAX_ITER):
        for lane in range(B):
            x00 = x[0, lane]
            x01 = x[1, lane]
            x02 = x[2, lane]
            x10 = x[3, lane]
            x11 = x[4, lane]
            x12 = x[5, lane]
            x20 = x[6, lane]
            x21 = x[7, lane]
            x22 = x[8, lane]
            c00 = x11 * x22 - x12 * x21
            c01 = x12 * x20 - x10 * x22
            c02 = x10 * x21 - x11 * x20
            c10 = x02 * x21 - x01 * x22
            c11 = x00 * x22 - x02 * x20
            c12 = x01 * x20 - x00 * x21
            c20 = x01 * x12 - x02 * x11
            c21 = x02 * x10 - x00 * x12
            c22 = x00 * x11 - x01 * x10
            det = x00 * c00 + x01 * c01 + x02 * c02
            nx = x00 * x00 + x01 * x01 + x02 * x02 + x10 * x10 + x11 * x11
            nx += x12 * x12 + x20 * x20 + x21 * x21 + x22 * x22
            nc = c00 * c00 + c01 * c01 + c02 * c02 + c10 * c10 + c11 * c11
            nc += c12 * c12 + c20 * c20 + c21 * c21 + c22 * c22
            g = np.sqrt(np.sqrt(nc / nx) / det)
            a = 0.5 * g
            b = 0.5 / (g * det)
            y00 = a * x00 + b * c00
            y01 = a * x01 + b * c01
            y02 = a * x02 + b * c02
            y10 = a * x10 + b * c10
            y11 = a * x11 + b * c11
            y12 = a * x12 + b * c12
            y20 = a * x20 + b * c20
            y21 = a * x21 + b * c21
            y22 = a * x22 + b * c22
            dd = (y00 - x00) ** 2 + (y01 - x01) ** 2 + (y02 - x02) ** 2
            dd += (y10 - x10) ** 2 + (y11 - x11) ** 2 + (y12 - x12) ** 2
            dd += (y20 - x20) ** 2 + (y21 - x21) ** 2 + (y22 - x22) ** 2
            d[lane] = dd
            x[0, lane] = y00
            x[1, lane] = y01
            x[2, lane] = y02
            x[3, lane] = y10
            x[4, lane] = y11
            x[5, lane] = y12
            x[6, lane] = y20
            x[7, lane] = y21
            x[8, lane] = y22
        done = True
        for lane in range(B):
            if not d[lane] <= tol2:  # NaN lanes count as not converged
                done = False
                break
        if done:
            break
    for lane in range(B):
        k = start + lane
        if ok[lane] and d[lane] <= tol2:
            for r in range(3):
                for c in range(3):
                    out[k, r, c] = x[3 * r + c, lane]
            newton[k] = True
        else:
            newton[k] = polar_rotation_3x3(A[k], out[k])


@njit(cache=True, parallel=True)
def _polar_batch(A: np.ndarray, out: np.ndarray, newton: np.ndarray) -> None:
    n = A.shape[0]
    for i in prange((n + _BLOCK - 1) // _BLOCK):
        polar_rotations_block(A, out, newton, i * _BLOCK, min((i + 1) * _BLOCK, n))


def _as_batch(A: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(A, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected matrices of shape (K, 3, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: matrices contain NaN or inf; check the inputs that built them")
    return np.ascontiguousarray(arr.reshape(-1, 3, 3))


def polar_rotations(A: np.ndarray, *, return_newton: bool = False):
    """Rotation factors of a batch of 3x3 matrices (det +1 always).

    Parameters
    ----------
    A : (K, 3, 3) or (..., 3, 3) float array, finite.
    return_newton : also return a (K,) bool array, True where the Newton iteration
        answered and False where the SVD fallback did.

    Returns
    -------
    R : array of A's shape, each ``R[k]`` a rotation (``R^T R = I``, ``det R = +1``):
        the polar factor of ``A[k]`` when ``det A[k] > 0``, else the closest rotation
        ``U diag(1, 1, det(U V^T)) V^T``.
    """
    shape = np.shape(A)
    batch = _as_batch(A, "polar_rotations")
    out = np.empty_like(batch)
    newton = np.empty(len(batch), dtype=np.bool_)
    if len(batch):
        _polar_batch(batch, out, newton)
    out = out.reshape(shape)
    return (out, newton) if return_newton else out


def polar_rotations_reference(A: np.ndarray) -> np.ndarray:
    """Reference: ``U diag(1, 1, det(U V^T)) V^T`` from ``numpy.linalg.svd``, batched."""
    shape = np.shape(A)
    batch = _as_batch(A, "polar_rotations_reference")
    U, _s, Vt = np.linalg.svd(batch)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    U = U.copy()
    U[:, :, 2] *= d[:, None]
    return (U @ Vt).reshape(shape)
