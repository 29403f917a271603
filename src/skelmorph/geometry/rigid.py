"""Optimal rigid transforms (Horn / Kabsch), mass-weighted, never a reflection."""

from __future__ import annotations

import numpy as np


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
           scale: bool = False) -> np.ndarray:
    """The 4x4 transform ``T`` minimising ``sum_i w_i |T src_i - dst_i|^2``.

    ``R = U diag(1, 1, det(U V^T)) V^T`` from the SVD of the weighted
    cross-covariance ``sum w (dst - d̄)(src - s̄)^T = U S V^T``; det R = +1 always.
    With ``scale=True`` the similarity (Umeyama) scale is included.
    Points in mm; ``src`` and ``dst`` shape (n, 3).
    """
    src = np.asarray(src, dtype=float).reshape(-1, 3)
    dst = np.asarray(dst, dtype=float).reshape(-1, 3)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=float)
    W = w.sum()
    T = np.eye(4)
    if len(src) == 0 or W <= 0:
        return T
    cs = (w[:, None] * src).sum(0) / W
    cd = (w[:, None] * dst).sum(0) / W
    a, b = src - cs, dst - cd
    H = (w[:, None] * b).T @ a
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    D = np.array([1.0, 1.0, d])
    R = (U * D) @ Vt
    s = 1.0
    if scale:
        var = (w * (a * a).sum(1)).sum()
        s = float((S * D).sum() / var) if var > 0 else 1.0
    T[:3, :3] = s * R
    T[:3, 3] = cd - s * R @ cs
    return T


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (n, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def apply_per_label(T: np.ndarray, labels: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Each point moved by its label's transform: ``T[labels[i]] points[i]``; ``T`` (L, 4, 4),
    ``labels`` (n,) int, ``points`` (n, 3)."""
    return np.einsum("nij,nj->ni", T[labels, :3, :3], points) + T[labels, :3, 3]


def affine_fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """4x4 affine ``A`` minimising ``sum w |A src - dst|^2`` (weighted least squares, mm);
    the similarity (:func:`kabsch` with scale) where the fit would reflect or degenerate."""
    X = np.c_[src, np.ones(len(src))]
    sw = np.sqrt(np.maximum(w, 0.0))[:, None]
    M, *_ = np.linalg.lstsq(X * sw, dst * sw, rcond=None)
    A = np.eye(4)
    A[:3, :] = M.T
    if np.linalg.det(A[:3, :3]) <= 0:
        return kabsch(src, dst, w, scale=True)
    return A


def group_poses_and_affine(rest: np.ndarray, new: np.ndarray, w: np.ndarray,
                           label: np.ndarray, n_groups: int, *, iterations: int = 100,
                           tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Rigid poses ``P`` (G, 4, 4) of point groups and one affine ``A`` (4, 4) with
    ``new ~ P_label (A rest)`` (weighted least squares, mm): alternating ``P_g =
    Kabsch(A rest -> new)`` per group and ``A = affine fit(rest -> P^-1 new)`` until ``A``
    changes by less than ``tol``, each step from per-group moments of ``[rest, 1]`` and
    ``new`` gathered once (O(G) per step). ``A`` is kept free of a rigid motion
    (:func:`affine_gauge` about the weighted centroid): the poses take it.
    """
    from .rotations import kabsch_from_moments

    r1 = np.c_[rest, np.ones(len(rest))]  # homogeneous rest points (N, 4)
    W = np.bincount(label, weights=w, minlength=n_groups)
    Sr = np.stack([np.bincount(label, weights=w * r1[:, k], minlength=n_groups)
                   for k in range(4)], axis=1)  # sum w [r, 1]   (G, 4)
    Sx = np.stack([np.bincount(label, weights=w * new[:, k], minlength=n_groups)
                   for k in range(3)], axis=1)  # sum w x        (G, 3)
    Cxr = np.empty((n_groups, 3, 4))  # sum w x [r, 1]^T
    for i in range(3):
        for k in range(4):
            Cxr[:, i, k] = np.bincount(label, weights=w * new[:, i] * r1[:, k],
                                       minlength=n_groups)
    Rr = r1.T @ (w[:, None] * r1)  # sum w [r, 1][r, 1]^T (4, 4)
    c = Sr[:, :3].sum(axis=0) / max(W.sum(), 1e-300)  # the skeleton's centroid
    A = np.eye(4)[:3]  # the affine, 3 x 4
    for _ in range(max(int(iterations), 1)):
        P = kabsch_from_moments(W, Sr @ A.T, Sx, Cxr @ A.T)
        R, t = P[:, :3, :3], P[:, :3, 3]
        # sum over groups of sum w (R^T (x - t)) [r, 1]^T, then the normal equations
        B = np.einsum("gji,gjk->ik", R, Cxr - t[:, :, None] * Sr[:, None, :])
        A_new = np.linalg.lstsq(Rr, B.T, rcond=None)[0].T
        if np.linalg.det(A_new[:, :3]) <= 0:  # degenerate or reflecting: stop there
            break
        A_new = affine_gauge(A_new, c)
        step = np.abs(A_new - A).max()
        A = A_new
        if step <= tol:
            break
    return kabsch_from_moments(W, Sr @ A.T, Sx, Cxr @ A.T), np.vstack([A, [0, 0, 0, 1.0]])


def affine_gauge(A: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The affine (3 x 4) ``A`` less a rigid motion: symmetric linear part (polar), the
    point ``c`` fixed. Poses ``P_g G^-1`` with ``G A`` fit as well as ``P_g`` with ``A`` for
    any rigid ``G``; this picks one."""
    U, _, Vt = np.linalg.svd(A[:, :3])
    L = (U @ Vt).T @ A[:, :3]
    return np.c_[L, c - L @ c]


def affine_fit_to_planes(src: np.ndarray, dst: np.ndarray, normals: np.ndarray,
                         w: np.ndarray, point_weight: float = 0.05) -> np.ndarray:
    """4x4 affine ``A`` minimising ``sum w [(n . (A src - dst))^2 + mu |A src - dst|^2]``
    (point-to-plane with a little point-to-point, ``mu = point_weight``; mm).

    Point-to-plane lets a surface slide along itself: the sides of a long bone do not
    hold back its length, which only its ends observe. One 12 x 12 solve.
    """
    src = np.asarray(src, dtype=float)
    r1 = np.c_[src, np.ones(len(src))]
    w = np.maximum(np.asarray(w, dtype=float), 0.0)
    Z = (normals[:, :, None] * r1[:, None, :]).reshape(len(src), 12)
    H = Z.T @ (w[:, None] * Z) + point_weight * np.kron(np.eye(3), r1.T @ (w[:, None] * r1))
    b = Z.T @ (w * np.einsum("ij,ij->i", normals, dst)) + point_weight * (
        (w[:, None] * dst).T @ r1).ravel()
    M = np.linalg.lstsq(H, b, rcond=None)[0].reshape(3, 4)
    A = np.vstack([M, [0.0, 0.0, 0.0, 1.0]])
    if np.linalg.det(A[:3, :3]) <= 0:
        return affine_fit(src, dst, w)
    return A


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transforms, one ``(4, 4)`` or a stack ``(..., 4, 4)``:
    ``[R, t]^-1 = [R^T, -R^T t]``."""
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def per_label_kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray,
                     labels: np.ndarray, n_labels: int) -> np.ndarray:
    """(L, 4, 4) optimal rigid transforms ``src -> dst`` of each label group at once.

    Moments per group by ``np.bincount`` (no loop over points): ``M = sum w``,
    ``sum w src``, ``sum w dst``, ``C = sum w dst src^T``; then batched SVDs.
    """
    from .rotations import kabsch_from_moments

    w = np.asarray(weights, dtype=float)
    M = np.bincount(labels, weights=w, minlength=n_labels)
    ss = np.stack([np.bincount(labels, weights=w * src[:, k], minlength=n_labels)
                   for k in range(3)], axis=1)
    sd = np.stack([np.bincount(labels, weights=w * dst[:, k], minlength=n_labels)
                   for k in range(3)], axis=1)
    C = np.empty((n_labels, 3, 3))
    for i in range(3):
        for j in range(3):
            C[:, i, j] = np.bincount(labels, weights=w * dst[:, i] * src[:, j],
                                     minlength=n_labels)
    return kabsch_from_moments(M, ss, sd, C)
