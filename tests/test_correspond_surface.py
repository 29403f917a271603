"""Surface correspondences both ways vs a slow, obviously correct reference."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.correspond.surface import CorrespondenceOptions, SurfaceCorrespondences
from skelmorph.geometry.closest import closest_points_brute


@pytest.fixture(scope="module")
def case():
    t = datasets.decimate(datasets.myohand(), 1500)
    rng = np.random.default_rng(1)
    # Target: the same bones, smoothly displaced (a different surface, same topology).
    target_v = t.rest + 0.8 * np.sin(t.rest / 7.0) + rng.normal(0, 0.05, t.rest.shape)
    return t, target_v, t.faces.copy()


def _reference(positions, faces, target_v, target_f, beta):
    """Forward + backward closest points, blended per vertex, with no rejection."""
    n = len(positions)
    fwd = closest_points_brute(positions, target_v, target_f)
    bwd = closest_points_brute(target_v, positions, faces)
    acc = np.zeros((n, 3))
    wsum = np.zeros(n)
    for k in range(len(target_v)):
        tri = faces[bwd.face[k]]
        for c in range(3):
            acc[tri[c]] += bwd.barycentric[k, c] * (target_v[k] - bwd.points[k])
            wsum[tri[c]] += bwd.barycentric[k, c]
    out = np.empty((n, 3))
    for i in range(n):
        f = fwd.points[i] - positions[i]
        out[i] = (1 - beta) * f + beta * acc[i] / wsum[i] if wsum[i] > 1e-12 else f
    return out


def test_blend_matches_reference(case):
    t, tv, tf = case
    opts = CorrespondenceOptions(blend=0.4, kappa=np.inf, normal_min=-np.inf,
                                 reject_borders=False)
    corr = SurfaceCorrespondences(tv, tf, t.faces, t.vertex_bone, options=opts)
    m = corr(t.rest)
    ref = _reference(t.rest, t.faces, tv, tf, 0.4)
    assert m.valid.all()
    np.testing.assert_allclose(m.displacement, ref, atol=1e-9)
    # A second call (refit + hints) gives the same answer for moved positions.
    moved = t.rest + 0.3
    np.testing.assert_allclose(corr(moved).displacement,
                               _reference(moved, t.faces, tv, tf, 0.4), atol=1e-9)


def test_outlier_rejection(case):
    t, tv, tf = case
    # Flipped target normals: a pair accepted with the right normals (dot >= 0.5) is
    # rejected with flipped ones (dot <= -0.5), and only a few odd pairs pass. (A handful
    # of vertices on folds left by decimation have normals that are pure round-off and
    # do not flip, hence "almost never" rather than "never".)
    m = SurfaceCorrespondences(tv, tf[:, ::-1], t.faces, t.vertex_bone)(t.rest)
    m0 = SurfaceCorrespondences(tv, tf, t.faces, t.vertex_bone)(t.rest)
    assert m0.forward_valid.mean() > 0.8 and m0.backward_valid.mean() > 0.8
    assert (m.forward_valid & m0.forward_valid).mean() < 0.005
    assert (m.backward_valid & m0.backward_valid).mean() < 0.005
    assert m.forward_valid.mean() < 0.05 and m.backward_valid.mean() < 0.05
    # A far-away speck is rejected by the distance statistic.
    speck = tv[:3] + 500.0
    v2 = np.concatenate([tv, speck])
    f2 = np.concatenate([tf, [[len(tv), len(tv) + 1, len(tv) + 2]]])
    m2 = SurfaceCorrespondences(v2, f2, t.faces, t.vertex_bone,
                                options=CorrespondenceOptions(normal_min=-np.inf))(t.rest)
    assert not m2.backward_valid[-3:].any()
    # Labels: target labelled with the next bone everywhere -> pairs are rejected, except
    # where a vertex's closest target point really lies on the next bone (touching bones).
    wrong = (t.vertex_bone + 1) % t.n_bones
    m3 = SurfaceCorrespondences(tv, tf, t.faces, t.vertex_bone, target_labels=wrong)(t.rest)
    assert m3.forward_valid.mean() < 0.05
    right = SurfaceCorrespondences(tv, tf, t.faces, t.vertex_bone,
                                   target_labels=t.vertex_bone)(t.rest)
    # The right labels reject almost nothing beyond the geometric tests.
    assert right.forward_valid.mean() > m0.forward_valid.mean() - 0.01
