"""Where a fused target closes a joint (issue 14): the clusters levels' contact rule.

``contact_vertices`` marks the vertices within reach of a bone they are joined to by a
moving joint, checked against a brute-force reference; ``contact_goals`` gives them their
bone's template shape, fitted to the bone's other goals; a fast registration of a posed
hand (the held-in draw 4 of ``benchmarks/robustness.py --only hand-posed``) checks that the
distal phalanx that ended on its middle phalanx without the rule does not with it."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph.geometry.closest import TriangleBVH
from skelmorph.geometry.rigid import apply
from skelmorph.geometry.rotations import rotvec_to_matrix
from skelmorph.limits import active_axes
from skelmorph.registration.levels import contact_goals, contact_vertices


def _contact_reference(template, x, reach):
    """Per vertex, brute force: within ``reach`` (or inside, by the closest face's normal)
    of a bone joined to its own by a joint with an active axis."""
    vb = template.vertex_bone
    partners = {b: set() for b in range(template.n_bones)}
    for joint, moving in zip(template.joints, active_axes(template), strict=True):
        if moving.any():
            p, c = template.bone_index(joint.parent), template.bone_index(joint.child)
            partners[p].add(c)
            partners[c].add(p)
    face_bone = vb[template.faces[:, 0]]
    out = np.zeros(len(x), dtype=bool)
    for b in range(template.n_bones):
        for c in partners[b]:
            fc = template.faces[face_bone == c]
            hit = TriangleBVH(x, fc).query(x[vb == b])
            tri = x[fc[hit.face]]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            inside = np.einsum("ij,ij->i", x[vb == b] - hit.points, n) < 0
            out[vb == b] |= (hit.distance < reach) | (inside & (hit.distance < 2 * reach))
    return out


def test_contact_vertices_match_reference(small_hand):
    t = small_hand
    x = t.rest.copy()
    # push the ring finger's middle phalanx against the middle finger's (no joint between)
    a, b = t.bone_index("3midph_r"), t.bone_index("4midph_r")
    gap = TriangleBVH(x, t.faces[t.vertex_bone[t.faces[:, 0]] == a]).query(
        x[t.vertex_bone == b]).distance.min()
    d = x[t.vertex_bone == a].mean(axis=0) - x[t.vertex_bone == b].mean(axis=0)
    x[t.vertex_bone == b] += (gap - 0.2) * d / np.linalg.norm(d)
    reach = 1.0
    got = contact_vertices(t, x, reach)
    ref = _contact_reference(t, x, reach)
    # a vertex inside a joined bone deeper than 2 x reach is flagged by contact_vertices
    # only if that bone is its nearest within reach: none here
    assert got.sum() > 20
    assert np.array_equal(got, ref)
    # the distal phalanges touch their middle phalanges at rest; side-by-side fingers are
    # no joint: the pushed phalanx is flagged only where it meets its own chain
    dist = t.vertex_bone == t.bone_index("3distph_r")
    assert got[dist].any()
    near_a = TriangleBVH(x, t.faces[t.vertex_bone[t.faces[:, 0]] == a]).query(x).distance
    assert not got[(t.vertex_bone == b) & (near_a < 0.5)].any()


def test_contact_goals_take_the_template_shape(small_hand):
    t = small_hand
    rng = np.random.default_rng(3)
    S = np.tile(np.eye(4), (t.n_bones, 1, 1))
    for b in range(t.n_bones):
        S[b, :3, :3] = rng.uniform(0.9, 1.1) * rotvec_to_matrix(rng.normal(scale=0.3, size=3))
        S[b, :3, 3] = rng.normal(scale=20.0, size=3)
    goals = np.einsum("nij,nj->ni", S[t.vertex_bone, :3, :3], t.rest) + S[t.vertex_bone, :3, 3]
    contact = rng.random(t.n_vertices) < 0.2
    few = t.vertex_bone == t.bone_index("lunate_r")
    contact[few] = rng.random(few.sum()) < 0.9  # too few seen: left as is
    noisy = goals + contact[:, None] * rng.normal(scale=2.0, size=goals.shape)
    seen = ~contact
    out = contact_goals(t, noisy, seen, contact, t.vertex_masses())
    fixed = contact & ~few
    assert np.abs(out[fixed] - goals[fixed]).max() < 1e-8
    assert np.array_equal(out[~fixed], noisy[~fixed])
    # one bone by hand: the similarity of its seen vertices applied to its rest
    b = t.bone_index("3distph_r")
    sel = t.vertex_bone == b
    assert np.allclose(out[sel & contact], apply(S[b], t.rest[sel & contact]))


@pytest.mark.slow
def test_posed_hand_distal_phalanx_keeps_its_joint(small_hand, fast_schedule):
    """Draw 4 of the hand-posed benchmark (seed 104), fast schedule: without the rule the
    middle finger's distal phalanx ends on its middle phalanx (its base vertices nearer the
    true middle phalanx: 8 % mislabelled in the benchmark's default schedule)."""
    from skelmorph.metrics import mislabelled_share
    from skelmorph.registration import register
    from skelmorph.simulate import synthetic_subject

    s = synthetic_subject(small_hand, seed=104, pose="within", voxel_mm=1.0,
                          target_vertices=8000)
    target = (s.target_vertices, s.target_faces)
    on = register(small_hand, target, fast_schedule)
    off = register(small_hand, target, {**fast_schedule,
                                        "schedule": {**fast_schedule["schedule"],
                                                     "contact_relative": 0.0}})
    share_on = mislabelled_share(on.positions, small_hand, s.truth_bones())
    share_off = mislabelled_share(off.positions, small_hand, s.truth_bones())
    assert share_on["3distph_r"] <= 0.05
    assert share_off["3distph_r"] > share_on["3distph_r"]
