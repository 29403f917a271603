"""Group poses with one affine, and the point-to-plane affine (geometry.rigid), on MyoHand."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.geometry.mesh import face_and_vertex_normals
from skelmorph.geometry.rigid import (
    affine_fit_to_planes,
    apply,
    apply_per_label,
    group_poses_and_affine,
)
from skelmorph.geometry.rotations import rotvec_to_matrix
from skelmorph.skeleton import rigid_groups


@pytest.fixture(scope="module")
def hand():
    return datasets.decimate(datasets.myohand(), 2500)


def _affine(rng, centre):
    """A random symmetric stretch (0.85-1.15 along random axes) about ``centre``."""
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    L = Q @ np.diag(rng.uniform(0.85, 1.15, 3)) @ Q.T
    A = np.eye(4)
    A[:3, :3] = L
    A[:3, 3] = centre - L @ centre
    return A


def affine_fit_to_planes_reference(src, dst, normals, w, point_weight):
    """The least-squares rows written out: n.(A s - d) and sqrt(mu) (A s - d)_k."""
    rows, rhs = [], []
    for s, d, n, wi in zip(src, dst, normals, w, strict=True):
        s1, sw = np.r_[s, 1.0], np.sqrt(wi)
        rows.append(sw * np.kron(n, s1))
        rhs.append(sw * n @ d)
        for k in range(3):
            row = np.zeros(12)
            row[4 * k:4 * k + 4] = s1
            rows.append(np.sqrt(point_weight) * sw * row)
            rhs.append(np.sqrt(point_weight) * sw * d[k])
    M = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0].reshape(3, 4)
    return np.vstack([M, [0, 0, 0, 1.0]])


def test_point_to_plane_affine_matches_rows_and_recovers_a_stretch(hand):
    rng = np.random.default_rng(0)
    x = hand.rest
    n = face_and_vertex_normals(x, hand.faces)[1]
    w = hand.vertex_masses()
    A = _affine(rng, x.mean(axis=0))
    dst = apply(A, x) + rng.normal(scale=0.3, size=x.shape)
    fast = affine_fit_to_planes(x, dst, n, w, point_weight=0.05)
    np.testing.assert_allclose(fast, affine_fit_to_planes_reference(x, dst, n, w, 0.05), atol=1e-8)
    exact = affine_fit_to_planes(x, apply(A, x), n, w)
    np.testing.assert_allclose(exact, A, atol=1e-8)


def test_point_to_plane_lets_a_surface_slide_along_itself(hand):
    """One ICP step towards a metacarpal 8 % longer: goals = closest points on the longer
    surface (only the ends see the length; along the sides they pull across the surface).
    The point-to-plane fit follows the ends much further than the point-to-point fit,
    held back by every side pair."""
    from skelmorph.geometry.closest import closest_points_reference
    from skelmorph.geometry.rigid import affine_fit

    b = hand.bone_index("3mc_r")
    vid = hand.vertex_bone == b
    x = hand.rest[vid]
    faces = np.searchsorted(np.flatnonzero(vid), hand.faces[np.all(vid[hand.faces], axis=1)])
    n = face_and_vertex_normals(x, faces)[1]
    c = x.mean(axis=0)
    u = np.linalg.svd(x - c, full_matrices=False)[2][0]  # long axis
    longer = x + 0.08 * ((x - c) @ u)[:, None] * u
    goals = closest_points_reference(x, longer, faces).points
    w = np.ones(len(x))
    def stretch(A):
        return float(u @ A[:3, :3] @ u)
    p2plane, p2point = stretch(affine_fit_to_planes(x, goals, n, w)), stretch(
        affine_fit(x, goals, w))
    assert p2plane - 1.0 > 2.0 * (p2point - 1.0) and p2plane > 1.02


def test_group_poses_and_affine_recover_a_posed_stretch(hand):
    """x = P_g (A rest) exactly: the poses come back and the affine up to the rigid motion
    that the poses take (A is returned symmetric about the centroid)."""
    rng = np.random.default_rng(1)
    groups = rigid_groups(hand)
    label = groups[hand.vertex_bone]
    G = int(groups.max()) + 1
    w = hand.vertex_masses()
    centre = (w[:, None] * hand.rest).sum(0) / w.sum()
    A = _affine(rng, centre)
    P = np.tile(np.eye(4), (G, 1, 1))
    P[:, :3, :3] = rotvec_to_matrix(rng.normal(scale=0.3, size=(G, 3)))
    P[:, :3, 3] = rng.normal(scale=5.0, size=(G, 3))
    x = apply_per_label(P, label, apply(A, hand.rest))
    P_fit, A_fit = group_poses_and_affine(hand.rest, x, w, label, G, iterations=500, tol=1e-12)
    np.testing.assert_allclose(apply_per_label(P_fit, label, apply(A_fit, hand.rest)), x,
                               atol=1e-5)
    np.testing.assert_allclose(A_fit, A, atol=1e-6)
    np.testing.assert_allclose(P_fit, P, atol=1e-5)
