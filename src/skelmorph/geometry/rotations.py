"""Rotation vectors, rotation matrices and batched rigid fits (vectorised numpy).

Conventions
-----------
* A rotation vector ``r = theta * u`` (rad) rotates by ``theta`` about the unit axis
  ``u`` (right hand). ``rotvec_to_matrix`` is Rodrigues' formula
  ``R = I + sin(theta) K + (1 - cos(theta)) K^2`` with ``K = [u]_x``.
* ``matrix_to_rotvec`` returns the principal vector, ``|r| = theta in [0, pi]``.
  The same rotation is also ``r' = -(2 pi - theta) u`` (:func:`equivalent_rotvec`).
* Quaternions are ``(w, x, y, z)`` with ``w = cos(theta/2)``.
* A rigid transform is a 4x4 matrix ``[[R, t], [0, 1]]``: ``x -> R x + t``.

Every function accepts leading batch dimensions (``(..., 3)``, ``(..., 3, 3)``).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

from .polar import polar_rotation_3x3

__all__ = [
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "rotvec_to_quat",
    "quat_to_rotvec",
    "matrix_to_quat",
    "equivalent_rotvec",
    "compose",
    "rotation_angle",
    "rotation_distance",
    "skew",
    "rigid_matrix",
    "polar_rotation",
    "kabsch_from_moments",
    "equivalent_rotvec_nb",
    "rotvec_to_quat_nb",
    "rotation_distance_nb",
    "rotvec_to_matrix_nb",
    "matrix_to_rotvec_nb",
    "polar_rotation_nb",
]

_SMALL = 1e-6  # below this angle (rad) the trigonometric ratios use their Taylor series


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix ``[v]_x`` with ``[v]_x w = v x w``, shape (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -v[..., 2], v[..., 1]
    K[..., 1, 0], K[..., 1, 2] = v[..., 2], -v[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -v[..., 1], v[..., 0]
    return K


def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (rad), by Rodrigues.

    ``R = cos(theta) I + sin(theta) [u]_x + (1 - cos(theta)) u u^T``. Delegates to
    :class:`scipy.spatial.transform.Rotation`, which was faster than a numpy version here.
    """
    r = np.asarray(r, dtype=float)
    R = Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix()
    return R.reshape(r.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) ``(w, x, y, z)`` with ``w >= 0`` of rotation matrices.

    Shepperd's method: the largest of ``(trace, R00, R11, R22)`` picks the stable formula,
    so it is accurate everywhere, including near ``theta = pi``.
    """
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    n = len(R)
    q = np.empty((n, 4))
    d0, d1, d2 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = d0 + d1 + d2
    choice = np.argmax(np.stack([tr, d0, d1, d2], axis=1), axis=1)
    # case trace
    i = choice == 0
    s = np.sqrt(np.maximum(tr[i] + 1.0, 0.0)) * 2.0  # 4 w
    q[i, 0] = 0.25 * s
    q[i, 1] = (R[i, 2, 1] - R[i, 1, 2]) / s
    q[i, 2] = (R[i, 0, 2] - R[i, 2, 0]) / s
    q[i, 3] = (R[i, 1, 0] - R[i, 0, 1]) / s
    # case R00 largest
    i = choice == 1
    s = np.sqrt(np.maximum(1.0 + d0[i] - d1[i] - d2[i], 0.0)) * 2.0  # 4 x
    q[i, 0] = (R[i, 2, 1] - R[i, 1, 2]) / s
    q[i, 1] = 0.25 * s
    q[i, 2] = (R[i, 0, 1] + R[i, 1, 0]) / s
    q[i, 3] = (R[i, 0, 2] + R[i, 2, 0]) / s
    i = choice == 2
    s = np.sqrt(np.maximum(1.0 + d1[i] - d0[i] - d2[i], 0.0)) * 2.0  # 4 y
    q[i, 0] = (R[i, 0, 2] - R[i, 2, 0]) / s
    q[i, 1] = (R[i, 0, 1] + R[i, 1, 0]) / s
    q[i, 2] = 0.25 * s
    q[i, 3] = (R[i, 1, 2] + R[i, 2, 1]) / s
    i = choice == 3
    s = np.sqrt(np.maximum(1.0 + d2[i] - d0[i] - d1[i], 0.0)) * 2.0  # 4 z
    q[i, 0] = (R[i, 1, 0] - R[i, 0, 1]) / s
    q[i, 1] = (R[i, 0, 2] + R[i, 2, 0]) / s
    q[i, 2] = (R[i, 1, 2] + R[i, 2, 1]) / s
    q[i, 3] = 0.25 * s
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q.reshape(shape + (4,))


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Principal rotation vectors (..., 3), ``|r| in [0, pi]``, of quaternions (..., 4)."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0, -q, q)
    w = q[..., 0]
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    th = 2.0 * np.arctan2(s, w)
    zero = s == 0
    # theta / sin(theta/2) is accurate from atan2 for any s > 0; its limit at s = 0 is 2 / w
    ratio = np.where(zero, 2.0 / np.where(w > 0, w, 1.0), th / np.where(zero, 1.0, s))
    return ratio[..., None] * v


def rotvec_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) ``(cos(theta/2), u sin(theta/2))`` of rotation vectors."""
    r = np.asarray(r, dtype=float)
    th = np.linalg.norm(r, axis=-1)
    small = th < _SMALL
    safe = np.where(small, 1.0, th)
    k = np.where(small, 0.5 - th * th / 48.0, np.sin(0.5 * safe) / safe)
    return np.concatenate([np.cos(0.5 * th)[..., None], k[..., None] * r], axis=-1)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Principal rotation vectors (..., 3), ``|r| = theta in [0, pi]``, of matrices (..., 3, 3)."""
    return quat_to_rotvec(matrix_to_quat(R))


def equivalent_rotvec(r: np.ndarray) -> np.ndarray:
    """The other rotation vector of the same rotation: ``r' = -(2 pi - theta) u``.

    For ``theta = 0`` (identity, no axis) ``r`` itself is returned.
    """
    r = np.asarray(r, dtype=float)
    th = np.linalg.norm(r, axis=-1, keepdims=True)
    zero = th == 0
    scale = np.where(zero, 1.0, -(2.0 * np.pi - th) / np.where(zero, 1.0, th))
    return scale * r


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, v1 = a[..., :1], a[..., 1:]
    w2, v2 = b[..., :1], b[..., 1:]
    w = w1 * w2 - np.sum(v1 * v2, axis=-1, keepdims=True)
    v = w1 * v2 + w2 * v1 + np.cross(v1, v2)
    return np.concatenate([w, v], axis=-1)


def compose(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Principal rotation vector of ``R(r1) R(r2)`` (apply ``r2`` first), shape (..., 3)."""
    return quat_to_rotvec(_quat_mul(rotvec_to_quat(r1), rotvec_to_quat(r2)))


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle ``theta in [0, pi]`` (rad) of rotation matrices (..., 3, 3)."""
    q = matrix_to_quat(R)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def rotation_distance(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Geodesic distance on SO(3) (rad, in [0, pi]): the angle of ``R(r1)^T R(r2)``.

    Computed from quaternions, ``2 atan2(|v|, |w|)`` of ``q1^-1 q2``, which is accurate
    for small and large angles alike.
    """
    q1 = rotvec_to_quat(r1)
    q1 = np.concatenate([q1[..., :1], -q1[..., 1:]], axis=-1)
    q = _quat_mul(q1, rotvec_to_quat(r2))
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def rigid_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 rigid transforms (..., 4, 4) ``[[R, t], [0, 1]]`` from (..., 3, 3) and (..., 3)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def polar_rotation(H: np.ndarray) -> np.ndarray:
    """The rotation maximising ``trace(R^T H)``: ``U diag(1, 1, det(U V^T)) V^T``.

    ``H = U S V^T`` (SVD), shape (..., 3, 3). Always a proper rotation (det +1), never a
    reflection: when ``det(U V^T) < 0`` the singular direction of the smallest singular
    value is flipped.
    """
    U, _, Vt = np.linalg.svd(np.asarray(H, dtype=float))
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def kabsch_from_moments(mass: np.ndarray, sum_src: np.ndarray, sum_dst: np.ndarray,
                        cross: np.ndarray) -> np.ndarray:
    """Batched weighted Kabsch from sufficient statistics, shape (B, 4, 4).

    For each batch ``b`` the transform ``T = {R, t}`` minimising
    ``sum_i m_i |R src_i + t - dst_i|^2`` given only
    ``mass = sum m``, ``sum_src = sum m src``, ``sum_dst = sum m dst`` and
    ``cross = sum m dst src^T``:
    centroids ``s = sum_src / mass``, ``d = sum_dst / mass``; centred cross-covariance
    ``H = cross - mass d s^T``; ``R = polar_rotation(H)`` (det +1), ``t = d - R s``.
    Batches with ``mass <= 0`` get the identity.
    """
    mass = np.asarray(mass, dtype=float).reshape(-1)
    sum_src = np.asarray(sum_src, dtype=float).reshape(-1, 3)
    sum_dst = np.asarray(sum_dst, dtype=float).reshape(-1, 3)
    cross = np.asarray(cross, dtype=float).reshape(-1, 3, 3)
    ok = mass > 0
    safe = np.where(ok, mass, 1.0)
    cs = sum_src / safe[:, None]
    cd = sum_dst / safe[:, None]
    H = cross - safe[:, None, None] * cd[:, :, None] * cs[:, None, :]
    R = polar_rotation(H)
    R[~ok] = np.eye(3)
    t = cd - np.einsum("bij,bj->bi", R, cs)
    t[~ok] = 0.0
    return rigid_matrix(R, t)


# ============================================================================ numba kernels
# Scalar versions of the functions above for use inside other numba kernels (one
# rotation per call, no batch dimensions); tested against them in tests/test_rotations.py.
@njit(cache=True)
def equivalent_rotvec_nb(r):
    th = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    out = r.copy()
    if th > 0.0:
        sc = -(2.0 * np.pi - th) / th
        for k in range(3):
            out[k] = sc * r[k]
    return out


@njit(cache=True)
def rotvec_to_quat_nb(r):
    th = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    q = np.empty(4)
    q[0] = np.cos(0.5 * th)
    k = 0.5 - th * th / 48.0 if th < 1e-6 else np.sin(0.5 * th) / th
    for i in range(3):
        q[i + 1] = k * r[i]
    return q


@njit(cache=True)
def rotation_distance_nb(a, b):
    """Angle of ``R(a)^T R(b)`` (rad), from quaternions."""
    qa = rotvec_to_quat_nb(a)
    qb = rotvec_to_quat_nb(b)
    w = qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3]
    # vector part of conj(qa) * qb
    vx = qa[0] * qb[1] - qb[0] * qa[1] - (qa[2] * qb[3] - qa[3] * qb[2])
    vy = qa[0] * qb[2] - qb[0] * qa[2] - (qa[3] * qb[1] - qa[1] * qb[3])
    vz = qa[0] * qb[3] - qb[0] * qa[3] - (qa[1] * qb[2] - qa[2] * qb[1])
    return 2.0 * np.arctan2(np.sqrt(vx * vx + vy * vy + vz * vz), abs(w))


@njit(cache=True)
def rotvec_to_matrix_nb(r):
    th = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    if th < 1e-6:
        a = 1.0 - th * th / 6.0
        b = 0.5 - th * th / 24.0
    else:
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / (th * th)
    c = 1.0 - b * th * th
    R = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            R[i, j] = b * r[i] * r[j]
        R[i, i] += c
    R[0, 1] -= a * r[2]
    R[1, 0] += a * r[2]
    R[0, 2] += a * r[1]
    R[2, 0] -= a * r[1]
    R[1, 2] -= a * r[0]
    R[2, 1] += a * r[0]
    return R


@njit(cache=True)
def matrix_to_rotvec_nb(R):
    """Principal rotation vector (|r| <= pi) of a rotation matrix (Shepperd's quaternion)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    q = np.empty(4)
    if tr >= R[0, 0] and tr >= R[1, 1] and tr >= R[2, 2]:
        s = 2.0 * np.sqrt(max(tr + 1.0, 0.0))
        q[0] = 0.25 * s
        q[1] = (R[2, 1] - R[1, 2]) / s
        q[2] = (R[0, 2] - R[2, 0]) / s
        q[3] = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] >= R[1, 1] and R[0, 0] >= R[2, 2]:
        s = 2.0 * np.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        q[0] = (R[2, 1] - R[1, 2]) / s
        q[1] = 0.25 * s
        q[2] = (R[0, 1] + R[1, 0]) / s
        q[3] = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] >= R[2, 2]:
        s = 2.0 * np.sqrt(max(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 0.0))
        q[0] = (R[0, 2] - R[2, 0]) / s
        q[1] = (R[0, 1] + R[1, 0]) / s
        q[2] = 0.25 * s
        q[3] = (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(max(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 0.0))
        q[0] = (R[1, 0] - R[0, 1]) / s
        q[1] = (R[0, 2] + R[2, 0]) / s
        q[2] = (R[1, 2] + R[2, 1]) / s
        q[3] = 0.25 * s
    if q[0] < 0.0:
        for i in range(4):
            q[i] = -q[i]
    vn = np.sqrt(q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    out = np.zeros(3)
    if vn > 0.0:
        th = 2.0 * np.arctan2(vn, q[0])
        for i in range(3):
            out[i] = th / vn * q[i + 1]
    return out


@njit(cache=True)
def polar_rotation_nb(H):
    """Rotation factor of the polar decomposition of ``H`` (det +1): geometry.polar."""
    out = np.empty((3, 3))
    polar_rotation_3x3(np.ascontiguousarray(H), out)
    return out

