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
