"""Re-seeding captured bones (skelmorph.registration.reseed) on a fused MyoHand subject
made from the real meshes."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph.registration.reseed import reseed_captured
from skelmorph.verdict import assess


@pytest.fixture(scope="module")
def hand(hand2500):
    return hand2500


@pytest.fixture(scope="module")
def subject(fused_hand_subject):
    return fused_hand_subject


@pytest.mark.parametrize("bone, onto", [("3distph_r", "3midph_r"),
                                        ("thumbdist_r", "thumbprox_r"),
                                        ("pisiform_r", "triquetrum_r")])
def test_a_captured_bone_goes_back_to_its_place(hand, subject, bone, onto):
    """A bone moved onto its neighbour: re-seeded onto the uncovered target near it, it
    ends within 6 mm of its true place (measured 2.9-5.0 mm; the last level does the
    rest in a registration) and its verdict is ok again; no other bone moves."""
    vb = hand.vertex_bone
    b, c = hand.bone_names.index(bone), hand.bone_names.index(onto)
    x = subject.truth_positions.copy()
    x[vb == b] += x[vb == c].mean(axis=0) - x[vb == b].mean(axis=0)
    tv, tf = subject.target_vertices, subject.target_faces
    before = assess(hand, x, tv, tf)
    assert before.bones[b].status == "failed"
    y, moved = reseed_captured(hand, x, tv, tf, before)
    assert moved == [bone]
    err = np.linalg.norm(y[vb == b] - subject.truth_positions[vb == b], axis=1).mean()
    assert err < 6.0, err
    assert assess(hand, y, tv, tf).bones[b].status == "ok"
    assert np.array_equal(y[vb != b], x[vb != b])


def test_nothing_moves_on_the_true_bones(hand, subject):
    tv, tf = subject.target_vertices, subject.target_faces
    y, moved = reseed_captured(hand, subject.truth_positions, tv, tf,
                               assess(hand, subject.truth_positions, tv, tf))
    assert moved == [] and np.array_equal(y, subject.truth_positions)
