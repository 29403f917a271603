"""The ``search`` level compares the current pose with a new joint search (issue 14).

The current pose is read as per-bone similarities sharing the skeleton's scale
(:func:`skelmorph.registration.levels.bone_similarities`), and the new descent starts
from the root bone at that scale. Read rigidly, the descent started from a skeleton at
the template's size (subjects are 0.85-1.15 x), which still beat a current pose the early
levels had left a few mm off: on posed MyoHand subjects the thumb chain and a distal
phalanx ended on their neighbours.
"""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph.geometry.rigid import kabsch, per_label_kabsch
from skelmorph.geometry.rotations import rotvec_to_matrix
from skelmorph.metrics import per_bone_surface_metrics
from skelmorph.registration import bone_scale, register
from skelmorph.registration.levels import bone_similarities
from skelmorph.registration.pose_search import PoseSearch
from skelmorph.simulate import synthetic_subject


def bone_similarities_reference(rest, x, masses, labels, n_labels):
    """Slow reference: one loop over bones for the spreads, one weighted Kabsch each."""
    num = den = 0.0
    for b in range(n_labels):
        sel = labels == b
        w = masses[sel]
        for p, acc in ((x[sel], "num"), (rest[sel], "den")):
            c = (w[:, None] * p).sum(axis=0) / w.sum()
            val = float((w * ((p - c) ** 2).sum(axis=1)).sum())
            if acc == "num":
                num += val
            else:
                den += val
    s = np.sqrt(num / den)
    T = np.empty((n_labels, 4, 4))
    for b in range(n_labels):
        sel = labels == b
        T[b] = kabsch(s * rest[sel], x[sel], masses[sel])
        T[b, :3, :3] *= s
    return T


def test_bone_similarities_recover_scaled_bone_poses(small_hand):
    """Bones each turned and moved, all scaled by 1.12: the fit recovers every transform,
    as the slow reference does."""
    rng = np.random.default_rng(5)
    t = small_hand
    truth = np.tile(np.eye(4), (t.n_bones, 1, 1))
    truth[:, :3, :3] = 1.12 * rotvec_to_matrix(rng.normal(scale=0.6, size=(t.n_bones, 3)))
    truth[:, :3, 3] = rng.normal(scale=30.0, size=(t.n_bones, 3))
    x = np.einsum("nij,nj->ni", truth[t.vertex_bone, :3, :3], t.rest)
    x += truth[t.vertex_bone, :3, 3]
    m = t.vertex_masses()
    T = bone_similarities(t.rest, x, m, t.vertex_bone, t.n_bones)
    np.testing.assert_allclose(T, truth, atol=1e-8)
    ref = bone_similarities_reference(t.rest, x, m, t.vertex_bone, t.n_bones)
    np.testing.assert_allclose(T, ref, atol=1e-8)


@pytest.fixture(scope="module")
def posed_hand(small_hand):
    """MyoHand at a random pose within its limits (the robustness benchmark's hand seed 3,
    whose index distal phalanx the search level used to send onto its middle phalanx),
    fused at 1 mm."""
    return synthetic_subject(small_hand, seed=103, pose="within", voxel_mm=1.0,
                             target_vertices=8000)


def _per_bone_error(t, T, truth_positions):
    vb = t.vertex_bone
    x = np.einsum("nij,nj->ni", T[vb, :3, :3], t.rest) + T[vb, :3, 3]
    err = np.linalg.norm(x - truth_positions, axis=1)
    return np.bincount(vb, err, t.n_bones) / np.bincount(vb, minlength=t.n_bones)


def test_search_level_descends_at_the_bones_scale(small_hand, posed_hand):
    """From the true positions (bones ~0.85-1.15 x the template's size): the search again
    keeps the true pose, and its descent from the root read as a similarity lands every
    bone within 4 mm of its truth; read rigidly (before: a skeleton at the template's
    size) the same descent ends ~10 mm off (median bone)."""
    t, s = small_hand, posed_hand
    ps = PoseSearch(t, s.target_vertices, s.target_faces, bone_scale(t))
    m, root = t.vertex_masses(), ps.groups[0].bones[0]
    T_now = bone_similarities(t.rest, s.truth_positions, m, t.vertex_bone, t.n_bones)
    found = ps.research(T_now)
    new, now = found.scores
    assert now < new
    np.testing.assert_array_equal(found.bone_transforms, T_now)
    T_desc = ps._descend(T_now[root])[0]
    assert _per_bone_error(t, T_desc, s.truth_positions).max() < 4.0
    rigid = per_label_kabsch(t.rest, s.truth_positions, m, t.vertex_bone, t.n_bones)
    T_rigid = ps._descend(rigid[root])[0]
    assert np.median(_per_bone_error(t, T_rigid, s.truth_positions)) > 5.0


def test_posed_hand_registers_every_bone_with_an_honest_verdict(small_hand, posed_hand):
    """The whole registration of that posed hand (default schedule): every finger and
    thumb bone within 1 mm of its true bone and at most 5 % mislabelled (before: the
    index distal phalanx 9.3 mm off, 100 % on its neighbour), and no bone rated failed."""
    res = register(small_hand, posed_hand)
    rows = per_bone_surface_metrics(res.template.rest, small_hand, posed_hand.truth_bones(),
                                    n_samples=1500)
    digits = [r for r in rows if "ph" in r["bone"] or r["bone"].startswith(("thumb", "1mc"))]
    assert len(digits) == 16
    for r in digits:
        assert r["mean"] < 1.0 and r["mislabelled"] <= 0.05, r
    assert all(b.status != "failed" for b in res.verdict.bones)
    assert res.verdict.status != "failed"


def test_research_keeps_the_best_of_several_roots(small_hand, posed_hand):
    """A current pose 15 mm off: the search again from two root placements (that pose's
    root, and the true one) keeps the better descent, which beats both the current pose
    and the descent from the wrong root alone."""
    t, s = small_hand, posed_hand
    ps = PoseSearch(t, s.target_vertices, s.target_faces, bone_scale(t))
    root = ps.groups[0].bones[0]
    T_true = bone_similarities(t.rest, s.truth_positions, t.vertex_masses(), t.vertex_bone,
                               t.n_bones)
    off = T_true.copy()
    off[:, :3, 3] += np.array([0.0, 15.0, 0.0])
    one = ps.research(off)
    both = ps.research(off, roots=[off[root], T_true[root]])
    np.testing.assert_array_equal(both.start, T_true[root])
    assert both.score < min(one.score, both.scores[1])
