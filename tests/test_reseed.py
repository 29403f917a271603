"""Re-seeding bones off their place (skelmorph.registration.reseed): on a fused MyoHand
subject made from the real meshes, and on a real lower limb (LHDL_CT's six bones, its
proportions changed by 15 % along two axes, each bone turned 6 deg) whose talus was left
turned on its tibia by a poor start."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import stretched_limb
from scipy.spatial.transform import Rotation

from skelmorph.registration.reseed import chain_of, improved, reseed_captured
from skelmorph.verdict import assess


@pytest.mark.parametrize("bone, onto", [("3distph_r", "3midph_r"),
                                        ("thumbdist_r", "thumbprox_r"),
                                        ("pisiform_r", "triquetrum_r")])
def test_a_captured_bone_goes_back_to_its_place(small_hand, fused_subject, bone, onto):
    """A bone moved onto its neighbour: re-seeded onto the target no other bone claims,
    it ends within 6 mm of its true place (the last level does the rest in a
    registration) and its verdict is ok again; no other bone moves."""
    vb = small_hand.vertex_bone
    b, c = small_hand.bone_names.index(bone), small_hand.bone_names.index(onto)
    x = fused_subject.truth_positions.copy()
    x[vb == b] += x[vb == c].mean(axis=0) - x[vb == b].mean(axis=0)
    tv, tf = fused_subject.target_vertices, fused_subject.target_faces
    before = assess(small_hand, x, tv, tf)
    assert before.bones[b].status == "failed"
    y, after, moved = reseed_captured(small_hand, x, tv, tf, before)
    assert moved == [bone]
    err = np.linalg.norm(y[vb == b] - fused_subject.truth_positions[vb == b], axis=1).mean()
    assert err < 6.0, err
    assert after.bones[b].status == "ok"
    assert assess(small_hand, y, tv, tf).bones[b].status == "ok"
    assert np.array_equal(y[vb != b], x[vb != b])


def test_nothing_moves_on_the_true_bones(small_hand, fused_subject):
    tv, tf = fused_subject.target_vertices, fused_subject.target_faces
    y, _, moved = reseed_captured(small_hand, fused_subject.truth_positions, tv, tf,
                                  assess(small_hand, fused_subject.truth_positions, tv, tf))
    assert moved == [] and np.array_equal(y, fused_subject.truth_positions)


@pytest.fixture(scope="module")
def limb(lowerlimb):
    """:func:`helpers.stretched_limb`: LHDL_CT's bones in other proportions and posture."""
    return stretched_limb()


def test_a_talus_captured_after_a_poor_start_goes_back(limb):
    """The talus turned 50 deg and put 25 mm up its tibia, half inside it (a poor start
    captured by the neighbour): the verdict fails it; the multi-start re-seeding (its
    template shape, rotations about its centroid, translations onto the target no other
    bone claims) puts it back within 1 mm of its place, ok, and no other bone moves."""
    template, truth = limb
    vb = template.vertex_bone
    t, tib = template.bone_index("talus_r"), template.bone_index("tibia_r")
    x = truth.copy()
    sel = vb == t
    c = x[sel].mean(axis=0)
    up = x[vb == tib].mean(axis=0) - c
    up /= np.linalg.norm(up)
    R = Rotation.from_rotvec(np.radians(50.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    x[sel] = (x[sel] - c) @ R.T + c + 25.0 * up
    before = assess(template, x, truth, template.faces)
    assert before.bones[t].status == "failed", before.lines()
    y, after, moved = reseed_captured(template, x, truth, template.faces, before)
    assert "talus_r" in moved
    err = np.linalg.norm(y[sel] - truth[sel], axis=1).mean()
    assert err < 1.0, err
    assert after.bones[t].status == "ok", after.lines()
    assert np.array_equal(y[vb != t], x[vb != t])


def test_the_talus_chain_is_its_calcaneus(limb):
    """A talus re-seeds with its calcaneus (a neighbour at most 3x its size), not with
    its tibia; a patella alone (its only neighbour, the tibia, is 7x it)."""
    template, _ = limb
    names = template.bone_names
    assert [names[b] for b in chain_of(template, names.index("talus_r"))] == \
        ["talus_r", "calcn_r"]
    assert [names[b] for b in chain_of(template, names.index("patella_r"))] == ["patella_r"]


def test_a_reseed_is_kept_only_when_the_verdict_improves(limb):
    """:func:`improved`: the talus moved from its tibia's centre back to its place
    improves; the reverse does not, and nor does it for a group without the talus (a
    bone outside the group rated worse)."""
    template, truth = limb
    vb = template.vertex_bone
    t, tib = template.bone_index("talus_r"), template.bone_index("tibia_r")
    x = truth.copy()
    x[vb == t] += x[vb == tib].mean(axis=0) - x[vb == t].mean(axis=0)
    good = assess(template, truth, truth, template.faces)
    bad = assess(template, x, truth, template.faces)
    assert improved(bad, good, [t])
    assert not improved(good, bad, [t])
    assert not improved(good, bad, [tib])


def test_a_reseed_that_moves_its_joint_apart_is_not_kept(small_hand, fused_subject):
    """The index distal phalanx captured by its middle one (its centroid on it), then
    put on its place turned 180 deg about its second principal axis (as re-seeding put
    posed draw 8's): both are failed, and the turned one lies better on the target
    (matched + coverage - overlap up by more than the 0.05 gain), but its joint is
    further apart — not an improvement. Put back right, it is one."""
    from scipy.spatial.transform import Rotation

    t, vb = small_hand, small_hand.vertex_bone
    tv, tf = fused_subject.target_vertices, fused_subject.target_faces
    b, c = t.bone_index("2distph_r"), t.bone_index("2midph_r")
    truth = fused_subject.truth_positions
    captured = truth.copy()
    captured[vb == b] += truth[vb == c].mean(axis=0) - truth[vb == b].mean(axis=0)
    sel = vb == b
    centre = truth[sel].mean(axis=0)
    axis = np.linalg.svd(truth[sel] - centre, full_matrices=False)[2][1]
    turned = truth.copy()
    turned[sel] = (truth[sel] - centre) @ Rotation.from_rotvec(np.pi * axis).as_matrix().T \
        + centre
    before = assess(t, captured, tv, tf)
    after = assess(t, turned, tv, tf)
    assert before.bones[b].status == after.bones[b].status == "failed"

    def quality(v):
        return v.bones[b].matched + v.bones[b].coverage - v.bones[b].overlap

    assert quality(after) > quality(before) + 0.05
    assert after.bones[b].dislocation > before.bones[b].dislocation
    assert not improved(before, after, [b])
    assert improved(before, assess(t, truth, tv, tf), [b])
