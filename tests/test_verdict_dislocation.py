"""The verdict's joint dislocation (skelmorph.verdict.joint_dislocations) on the real
MyoHand meshes: a phalanx slid along its fused finger onto its neighbour's part is
flagged when every other check passes it; the true pose, and a phalanx turned about its
joint, are not."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from skelmorph.geometry.rigid import apply, kabsch
from skelmorph.verdict import THRESHOLDS, assess, global_stretch, joint_dislocations


def _joint_centres(template, truth, bone: str) -> tuple[np.ndarray, np.ndarray]:
    """The true centres (mm) of ``bone``'s proximal joint and of its child's joint."""
    proximal = next(j for j in template.joints if j.child == bone)
    distal = next(j for j in template.joints if j.parent == bone)
    return (truth.frames[proximal.child_frame].origin,
            truth.frames[distal.child_frame].origin)


def test_the_true_pose_is_not_dislocated(small_hand, fused_subject):
    s = fused_subject
    v = assess(small_hand, s.truth_positions, s.target_vertices, s.target_faces)
    worst = max(b.dislocation for b in v.bones)
    assert worst < 0.25 * THRESHOLDS["dislocation"]["suspect"], worst


def test_a_phalanx_slid_along_its_fused_finger_is_flagged(small_hand, fused_subject,
                                                        monkeypatch):
    """The index middle phalanx slid 20 % of its length toward the wrist (5.6 mm, onto
    the proximal phalanx's part of the fused finger), as on posed draw 30: it stays on
    the target (matched, coverage and distances pass), only its hinge no longer meets its
    neighbour's. Held still, the proximal phalanx now holds a quarter of it deeper than
    the contact reach, which the overlap's inside test also sees (on draw 30 the
    neighbour had moved too); with the overlap not counted, the dislocation alone flags
    it."""
    s = fused_subject
    vb = small_hand.vertex_bone
    b = small_hand.bone_index("2midph_r")
    a, c = _joint_centres(small_hand, s.truth, "2midph_r")
    x = s.truth_positions.copy()
    x[vb == b] -= 0.2 * (c - a)
    bv = assess(small_hand, x, s.target_vertices, s.target_faces).bones[b]
    assert set(bv.flagged_checks) == {"overlap", "dislocation"}, bv.reasons
    monkeypatch.setitem(THRESHOLDS["overlap"], "suspect", 0.99)
    monkeypatch.setitem(THRESHOLDS["overlap"], "fail", 0.999)
    bv = assess(small_hand, x, s.target_vertices, s.target_faces).bones[b]
    assert bv.flagged_checks == ["dislocation"], (bv.flagged_checks, bv.reasons)
    assert bv.status == "suspect" and bv.dislocated_from in ("2proxph_r", "2distph_r")
    assert any("came apart" in r for r in bv.reasons), bv.reasons


def test_a_phalanx_turned_about_its_joint_is_not_dislocated(small_hand, fused_subject):
    """The ring distal phalanx flexed 25 deg further about its joint centre: its joint
    has not come apart (the measure reads only where the joint centre is)."""
    s = fused_subject
    vb = small_hand.vertex_bone
    b = small_hand.bone_index("4distph_r")
    joint = next(j for j in small_hand.joints if j.child == "4distph_r")
    frame = s.truth.frames[joint.child_frame]
    R = Rotation.from_rotvec(np.radians(25) * frame.rotation[:, 0]).as_matrix()
    x = s.truth_positions.copy()
    x[vb == b] = (x[vb == b] - frame.origin) @ R.T + frame.origin
    bv = assess(small_hand, x, s.target_vertices, s.target_faces).bones[b]
    assert bv.dislocation < 0.25 * THRESHOLDS["dislocation"]["suspect"], bv.dislocation
    assert "dislocation" not in bv.flagged_checks


def test_joint_dislocations_match_a_per_joint_reference(small_hand, fused_subject):
    """The vectorised measure against a loop over the joints, on the true bones with
    every bone moved by a random 0-3 mm shift."""
    rng = np.random.default_rng(3)
    t, vb = small_hand, small_hand.vertex_bone
    x = fused_subject.truth_positions + rng.uniform(0, 3, (t.n_bones, 3))[vb]
    P = global_stretch(t.rest, x, vb)
    stretched = t.rest @ P.T
    S = np.stack([kabsch(stretched[vb == b], x[vb == b], scale=True)
                  for b in range(t.n_bones)])
    diagonal = np.array([np.linalg.norm(np.ptp(x[vb == b], axis=0))
                         for b in range(t.n_bones)])
    fast = joint_dislocations(t, S, P, diagonal)
    for k, j in enumerate(t.joints):
        p, c = t.bone_index(j.parent), t.bone_index(j.child)
        o = P @ t.frames[j.child_frame].origin
        gap = np.linalg.norm(apply(S[p], o[None])[0] - apply(S[c], o[None])[0])
        moving = any(d is not None for d in j.dofs)
        expected = max(gap - j.limits.shift, 0.0) / max(diagonal[p], diagonal[c])
        assert np.isclose(fast[k], expected if moving else 0.0, atol=1e-12), j.name
    assert fast.max() > 0.01  # the shifts did move joints apart
