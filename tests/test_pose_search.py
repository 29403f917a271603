"""The sampled joint search that starts registrations of posed subjects (pose_search.py)."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.geometry.rigid import apply
from skelmorph.limits import active_axes, limit_value
from skelmorph.registration import bone_scale, register
from skelmorph.registration.align import align_skeleton
from skelmorph.registration.pose_search import PoseSearch, PoseSearchOptions
from skelmorph.simulate import synthetic_subject
from skelmorph.simulate.subject import random_joint_rotvecs
from skelmorph.skeleton import forward_kinematics


@pytest.fixture(scope="module")
def hand():
    return datasets.decimate(datasets.myohand(), 2500)


@pytest.fixture(scope="module")
def posed(hand):
    """A MyoHand subject over the whole range of its limits (seed 0), fused, 1 mm voxels."""
    return synthetic_subject(hand, seed=0, pose="within", voxel_mm=1.0, target_vertices=8000)


@pytest.fixture(scope="module")
def search(hand, posed):
    return PoseSearch(hand, posed.target_vertices, posed.target_faces, bone_scale(hand))


def test_groups_follow_the_active_joints(hand, search):
    """One group per joint with active axes, plus the root; every bone in exactly one."""
    active = active_axes(hand)
    assert len(search.groups) == 1 + int(active.any(axis=1).sum())
    bones = sorted(b for g in search.groups for b in g.bones)
    assert bones == list(range(hand.n_bones))
    for g in search.groups[1:]:
        # every sample lies inside margin x the limits (ellipsoid octants)
        ang = np.broadcast_to(hand.joints[g.joint].limits.angles, (len(g.samples), 3, 2))
        assert np.all(limit_value(g.samples, ang) <= search.options.margin**2 + 1e-12)
        assert np.all(g.samples[:, ~g.active] == 0)


def test_sampled_rotations_match_forward_kinematics(hand, search):
    """A group placed by its joint rotation, T_m = T_f Fc R Fc^-1, is what forward
    kinematics gives the moving bone for the same rotation vector (slow reference)."""
    rng = np.random.default_rng(3)
    rot = random_joint_rotvecs(hand, rng, "within")
    T = forward_kinematics(hand, rot)
    for g in search.groups[1:]:
        fixed_bone = search.groups[g.fixed_group].bones[0]
        moved = search._moved(T[fixed_bone], g, rot[g.joint][None])[0]
        np.testing.assert_allclose(moved, T[g.bones[0]], atol=1e-9)


def test_search_finds_the_pose_of_a_posed_subject(hand, posed, search):
    """From the whole-skeleton starts, the search places every bone near its truth:
    the forearm within a few mm, the median active joint within 15 degrees (a coarse
    start: the registration levels refine it)."""
    al = align_skeleton(hand.rest, hand.faces, posed.target_vertices, posed.target_faces,
                        iterations=6)
    found = search.run(al.candidate_matrices)
    vb = hand.vertex_bone
    x = np.einsum("nij,nj->ni", found.bone_transforms[vb, :3, :3], hand.rest)
    x += found.bone_transforms[vb, :3, 3]
    err = np.linalg.norm(x - posed.truth_positions, axis=1)
    assert err[vb == 0].mean() < 8.0
    active = active_axes(hand).any(axis=1)
    ang = np.degrees(np.linalg.norm(found.rotvecs - posed.joint_rotvecs, axis=1))[active]
    assert np.median(ang) < 15.0
    assert found.score == min(found.scores)


def test_registration_of_a_posed_subject_with_the_search_start(hand, posed, fast_schedule):
    """The default start (search) registers a subject posed over its whole range, which
    the rigid start ('inertia') gets wrong (38 mm off: benchmarks/bench_posed.py)."""
    res = register(hand, posed, fast_schedule)
    err = np.linalg.norm(res.template.rest - posed.truth_positions, axis=1)
    assert res.config["initial"]["method"] == "search"
    assert err.mean() < 8.0
    assert res.pose.all_valid


def test_search_of_a_rest_pose_subject_stays_at_rest(hand):
    """A subject in the rest pose (only its shape changed): the search keeps the joints
    near rest (within two grid steps), the forearm where it is."""
    s = synthetic_subject(hand, seed=1, pose=np.zeros((len(hand.joints), 3)), voxel_mm=1.0,
                          target_vertices=8000)
    ps = PoseSearch(hand, s.target_vertices, s.target_faces, bone_scale(hand),
                    options=PoseSearchOptions(passes=1))
    al = align_skeleton(hand.rest, hand.faces, s.target_vertices, s.target_faces,
                        iterations=6)
    found = ps.run(al.candidate_matrices)
    active = active_axes(hand).any(axis=1)
    ang = np.degrees(np.linalg.norm(found.rotvecs[active], axis=1))
    assert np.median(ang) <= 2 * ps.options.step_deg
    forearm = apply(found.bone_transforms[0], hand.rest[hand.vertex_bone == 0])
    assert np.linalg.norm(forearm - s.truth_positions[hand.vertex_bone == 0], axis=1).mean() < 8


def test_score_prefers_the_true_pose(hand, posed, search):
    """The symmetric score of the true pose is lower than that of the true pose with the
    index finger (proximal phalanx and below) turned 30 degrees about its MCP joint, or
    with the whole skeleton shifted 5 mm."""
    from skelmorph.geometry.rotations import rotvec_to_matrix

    T = posed.template_transforms
    base = search.evaluate(T)
    g = next(g for g in search.groups if hand.bone_names[g.bones[0]] == "2proxph_r")
    F = T[search.groups[g.fixed_group].bones[0]] @ search.frames.child_frames[g.joint]
    D = np.eye(4)
    D[:3, :3] = rotvec_to_matrix(F[:3, 0] * np.radians(30.0))
    D[:3, 3] = F[:3, 3] - D[:3, :3] @ F[:3, 3]
    finger = [b for b, n in enumerate(hand.bone_names) if n.startswith("2") and "ph" in n]
    bent = T.copy()
    bent[finger] = D[None] @ T[finger]
    assert base < search.evaluate(bent)
    shifted = T.copy()
    shifted[:, :3, 3] += np.array([5.0, 0.0, 0.0])
    assert base < search.evaluate(shifted)


def test_research_from_the_true_pose_stays_there(hand, posed, search):
    """Searching again from the true pose keeps every bone within ~1.5 mm of it: the
    descent from the true root either scores worse (the pose is kept) or lands beside it."""
    found = search.research(posed.template_transforms)
    vb = hand.vertex_bone
    x = np.einsum("nij,nj->ni", found.bone_transforms[vb, :3, :3], hand.rest)
    x += found.bone_transforms[vb, :3, 3]
    err = np.linalg.norm(x - posed.truth_positions, axis=1)
    per_bone = np.bincount(vb, err, hand.n_bones) / np.bincount(vb, minlength=hand.n_bones)
    truth_err = np.linalg.norm(
        np.einsum("nij,nj->ni", posed.template_transforms[vb, :3, :3], hand.rest)
        + posed.template_transforms[vb, :3, 3] - posed.truth_positions, axis=1)
    assert per_bone.max() < truth_err.max() + 1.5
    assert found.score <= min(found.scores) + 1e-12
