"""Re-seeding captured bones (skelmorph.registration.reseed) on a fused MyoHand subject
made from the real meshes."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph.registration.reseed import reseed_captured
from skelmorph.verdict import assess


@pytest.mark.parametrize("bone, onto", [("3distph_r", "3midph_r"),
                                        ("thumbdist_r", "thumbprox_r"),
                                        ("pisiform_r", "triquetrum_r")])
def test_a_captured_bone_goes_back_to_its_place(small_hand, fused_subject, bone, onto):
    """A bone moved onto its neighbour: re-seeded onto the uncovered target near it, it
    ends within 6 mm of its true place (measured 2.9-5.0 mm; the last level does the
    rest in a registration) and its verdict is ok again; no other bone moves."""
    vb = small_hand.vertex_bone
    b, c = small_hand.bone_names.index(bone), small_hand.bone_names.index(onto)
    x = fused_subject.truth_positions.copy()
    x[vb == b] += x[vb == c].mean(axis=0) - x[vb == b].mean(axis=0)
    tv, tf = fused_subject.target_vertices, fused_subject.target_faces
    before = assess(small_hand, x, tv, tf)
    assert before.bones[b].status == "failed"
    y, moved = reseed_captured(small_hand, x, tv, tf, before)
    assert moved == [bone]
    err = np.linalg.norm(y[vb == b] - fused_subject.truth_positions[vb == b], axis=1).mean()
    assert err < 6.0, err
    assert assess(small_hand, y, tv, tf).bones[b].status == "ok"
    assert np.array_equal(y[vb != b], x[vb != b])


def test_nothing_moves_on_the_true_bones(small_hand, fused_subject):
    tv, tf = fused_subject.target_vertices, fused_subject.target_faces
    y, moved = reseed_captured(small_hand, fused_subject.truth_positions, tv, tf,
                               assess(small_hand, fused_subject.truth_positions, tv, tf))
    assert moved == [] and np.array_equal(y, fused_subject.truth_positions)
