"""Where a fused target closes a joint (issue 14): the clusters levels' contact rule.

``contact_vertices`` marks the vertices within reach of a bone they are joined to by a
moving joint and near that joint's centre, checked against a brute-force reference;
``contact_goals`` gives them their bone's template shape, fitted to the bone's other
goals; a short registration of a posed hand (draw 4 of ``benchmarks/robustness.py --only
hand-posed``, a development draw) checks that the distal phalanx that ended on its middle
phalanx without the rule does not with it, and that the verdict calls the result ok."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph.geometry.closest import TriangleBVH
from skelmorph.geometry.rigid import apply
from skelmorph.geometry.rotations import rotvec_to_matrix
from skelmorph.limits import active_axes
from skelmorph.registration.levels import contact_goals, contact_vertices


def _contact_reference(template, x, reach, zone):
    """Per vertex, by one exact query per bone: its nearest other bone within ``reach``,
    kept when a joint with an active axis joins the two and the vertex lies within
    ``zone`` of that joint's centre (its parent frame's origin)."""
    vb = template.vertex_bone
    face_bone = vb[template.faces[:, 0]]
    d = np.stack([TriangleBVH(x, template.faces[face_bone == c]).query(x).distance
                  for c in range(template.n_bones)], axis=1)
    d[np.arange(len(x)), vb] = np.inf
    nearest = d.argmin(axis=1)
    out = np.zeros(len(x), dtype=bool)
    for joint, moving in zip(template.joints, active_axes(template), strict=True):
        if not moving.any():
            continue
        p, c = template.bone_index(joint.parent), template.bone_index(joint.child)
        centre = template.frames[joint.parent_frame].origin
        pair = ((vb == p) & (nearest == c)) | ((vb == c) & (nearest == p))
        out |= pair & (d.min(axis=1) < reach) & (np.linalg.norm(x - centre, axis=1) < zone)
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
    reach, zone = 1.0, 6.0
    got = contact_vertices(t, x, reach, zone)
    ref = _contact_reference(t, x, reach, zone)
    assert got.sum() > 20
    assert np.array_equal(got, ref)
    # a forearm's two shafts touch along their length; only the part by the joint's
    # centre is a joint's contact
    wide = contact_vertices(t, x, reach, 1e4)
    assert wide.sum() > got.sum()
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
def test_posed_hand_distal_phalanx_keeps_its_joint(small_hand):
    """Draw 4 of the hand-posed benchmark (seed 104), default schedule at 8 iterations per
    level (issue 4's posed setting): without the rule the middle finger's distal phalanx
    ends with its base on its middle phalanx (8 % of it nearer the true middle phalanx, 0.05
    mm from its own truth) and the verdict says ok, an unflagged failure; with it the run
    succeeds (every bone <= 1 mm, <= 5 % mislabelled) and its verdict is ok."""
    from skelmorph.metrics import per_bone_surface_metrics
    from skelmorph.registration import register
    from skelmorph.simulate import synthetic_subject

    s = synthetic_subject(small_hand, seed=104, pose="within", voxel_mm=1.0,
                          target_vertices=8000)
    target, truth = (s.target_vertices, s.target_faces), s.truth_bones()
    rows = {}
    for contact in (0.04, 0.0):
        res = register(small_hand, target, {"schedule": {"max_iterations": 8,
                                                         "contact_relative": contact}})
        rows[contact] = {r["bone"]: r for r in per_bone_surface_metrics(
            res.positions, small_hand, truth, n_samples=500)}, res.verdict
    on, verdict = rows[0.04]
    off, _ = rows[0.0]
    assert off["3distph_r"]["mislabelled"] > 0.05  # the failure the rule fixes
    assert on["3distph_r"]["mislabelled"] <= 0.05
    assert max(r["mislabelled"] for r in on.values()) <= 0.05
    assert max(r["mean"] for r in on.values()) <= 1.0
    assert verdict.status == "ok"
