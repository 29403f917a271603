"""Vectorised frame carrying (all local fits at once) vs the per-frame Kabsch loop."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.frames import carry_frames, carry_frames_reference, with_positions
from skelmorph.geometry.rotations import rotvec_to_matrix


@pytest.fixture(scope="module", params=["hand", "dog"])
def template(request):
    if request.param == "hand":
        return datasets.decimate(datasets.myohand(), 3000)
    return datasets.dog(target_vertices=8000)


def _new_rest(t, seed=0):
    """A smooth non-rigid change of shape plus noise (every bone changes size and shape)."""
    rng = np.random.default_rng(seed)
    x = t.rest
    return 1.08 * x + 0.4 * np.sin(x / 15.0) * x.std() / 30.0 + rng.normal(0, 0.02, x.shape)


@pytest.mark.parametrize("joints_together", [False, True])
@pytest.mark.parametrize("locality", [0.35, 0.1, np.inf])
def test_matches_per_frame_loop(template, locality, joints_together):
    new = _new_rest(template)
    fast = carry_frames(template, new, locality=locality, joints_together=joints_together)
    ref = carry_frames_reference(template, new, locality=locality,
                                  joints_together=joints_together)
    assert list(fast) == list(ref)  # same frames, same order
    assert len(fast) == len(template.frames)
    for name, M in ref.items():
        np.testing.assert_allclose(fast[name], M, rtol=0, atol=1e-9, err_msg=name)
        assert np.allclose(fast[name][:3, :3].T @ fast[name][:3, :3], np.eye(3), atol=1e-12)
    moved = max(np.abs(M - template.frames[n].matrix).max() for n, M in ref.items())
    assert moved > 1.0  # the frames really moved (mm)


def test_similarity_reproduced_exactly(template):
    """A pure similarity x -> s R x + t carries every frame to s R o + t, axes R."""
    R = rotvec_to_matrix(np.array([0.3, -0.2, 0.5]))
    s, t = 1.15, np.array([10.0, -4.0, 2.5])
    new = s * template.rest @ R.T + t
    for jt in (False, True):
        out = carry_frames(template, new, joints_together=jt)
        for name, f in template.frames.items():
            np.testing.assert_allclose(out[name][:3, 3], s * R @ f.origin + t, atol=1e-8)
            np.testing.assert_allclose(out[name][:3, :3], R @ f.rotation, atol=1e-10)


def test_joints_together_keeps_coinciding_frames_together(template):
    new = _new_rest(template, seed=1)
    out = carry_frames(template, new, joints_together=True)
    n_together = 0
    for j in template.joints:
        fp, fc = template.frames[j.parent_frame], template.frames[j.child_frame]
        if np.allclose(fp.matrix, fc.matrix, atol=1e-9):
            np.testing.assert_array_equal(out[j.parent_frame], out[j.child_frame])
            n_together += 1
    assert n_together > 0


# --------------------------------------------------------------- posed and reshaped
@pytest.fixture(scope="module")
def posed_hand_subject():
    from skelmorph.simulate import synthetic_subject

    hand = datasets.decimate(datasets.myohand(), 2500)
    return hand, synthetic_subject(hand, seed=1, pose="near", fuse=False)


def test_posed_carry_recovers_the_true_joint_states(posed_hand_subject):
    """From the exact positions of a morphed and posed MyoHand, frames carried with the
    bones un-posed first give back the true joint rotations; the plain per-frame carry
    (each frame follows its own bone's local fit) cannot tell the morph from the pose."""
    from skelmorph.metrics import joint_angle_summary
    from skelmorph.skeleton import joint_state

    hand, s = posed_hand_subject
    truth_shifts, truth_rv = s.truth_joint_state()
    posed = joint_angle_summary(with_positions(hand, s.truth_positions, posed=True), truth_rv)
    plain = joint_angle_summary(with_positions(hand, s.truth_positions), truth_rv)
    assert posed["active_median_deg"] < 0.3 and posed["active_max_deg"] < 1.5
    assert posed["fixed_max_deg"] < 1e-9  # welds stay exactly at rest
    assert plain["active_median_deg"] > 1.0 and plain["fixed_max_deg"] > 1.0
    # joint centres (true shifts 0): closer together than the plain carry keeps them; not
    # exact (up to ~3 mm at the wrist, whose child group is all carpals and metacarpals:
    # the bumps' affine part moves that group's fitted pose a little)
    identity = np.tile(np.eye(4), (hand.n_bones, 1, 1))
    assert np.abs(truth_shifts).max() < 1e-9
    shift_posed = np.linalg.norm(joint_state(with_positions(hand,
        s.truth_positions, posed=True), identity)[0], axis=1)
    shift_plain = np.linalg.norm(joint_state(with_positions(hand,
        s.truth_positions), identity)[0], axis=1)
    assert np.median(shift_posed) < 0.4 < np.median(shift_plain)
    assert shift_posed.max() < 3.0


def test_posed_carry_of_a_rigid_motion_moves_frames_with_the_bones(posed_hand_subject):
    """Bones moved rigidly (no change of shape): every frame follows its bone exactly."""
    from skelmorph.frames import carry_frames_posed
    from skelmorph.skeleton import rigid_groups

    hand, s = posed_hand_subject
    T = s.bone_transforms  # rest -> posed of the morphed skeleton: rigid per bone
    x = np.einsum("nij,nj->ni", T[hand.vertex_bone, :3, :3], hand.rest) \
        + T[hand.vertex_bone, :3, 3]
    # poses that keep the welds welded: one transform per rigid group
    groups = rigid_groups(hand)
    out = carry_frames_posed(hand, x, groups)
    index = {n: b for b, n in enumerate(hand.bone_names)}
    for name, M in out.items():
        expect = T[index[hand.frames[name].bone]] @ hand.frames[name].matrix
        np.testing.assert_allclose(M, expect, atol=1e-7, err_msg=name)


@pytest.mark.parametrize("iterations", [3, 100])
def test_posed_carry_matches_the_direct_reference(template, iterations):
    """Moments-based alternation == the same steps on every vertex (MyoHand, dog)."""
    from skelmorph.frames import carry_frames_posed, carry_frames_posed_reference
    from skelmorph.skeleton import rigid_groups

    groups = rigid_groups(template)
    rng = np.random.default_rng(2)
    turn = rotvec_to_matrix(rng.normal(scale=0.2, size=(groups.max() + 1, 3)))
    new = _new_rest(template)
    g = groups[template.vertex_bone]
    centre = new.mean(axis=0)
    new = np.einsum("nij,nj->ni", turn[g], new - centre) + centre  # reshaped, then posed
    fast = carry_frames_posed(template, new, groups, iterations=iterations)
    ref = carry_frames_posed_reference(template, new, groups, iterations=iterations)
    assert list(fast) == list(ref)
    for name, M in ref.items():
        np.testing.assert_allclose(fast[name], M, rtol=0, atol=1e-6, err_msg=name)
