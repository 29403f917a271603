"""The start of a registration (skelmorph.registration.start) on the real MyoHand meshes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skelmorph import datasets
from skelmorph.geometry.rigid import apply
from skelmorph.model import TemplateError
from skelmorph.registration import bone_scale, load_config
from skelmorph.registration.pose_search import PoseSearch
from skelmorph.registration.start import initial_placement
from skelmorph.registration.target import Target, surface_target
from skelmorph.simulate import synthetic_subject
from skelmorph.skeleton import spanning_tree


@pytest.fixture(scope="module")
def hand():
    return datasets.decimate(datasets.myohand(), 2500)


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def _moved(hand, angle_deg: float, axis, shift, scale: float = 1.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = scale * Rotation.from_rotvec(np.radians(angle_deg) * np.asarray(axis)
                                             / np.linalg.norm(axis)).as_matrix()
    T[:3, 3] = shift
    return T


@pytest.mark.parametrize("angle", [35.0, 150.0])
def test_inertia_start_recovers_a_similarity(hand, cfg, angle):
    """The template moved by a known similarity (turned 35 or 150 deg, 8 % larger, 300 mm
    away): the inertia start puts every vertex back within 0.5 mm."""
    T = _moved(hand, angle, [0.3, -1.0, 0.5], [300.0, -120.0, 40.0], scale=1.08)
    target = surface_target(hand, (apply(T, hand.rest), hand.faces), cfg["correspondences"])
    start = initial_placement(hand, target, {**cfg["initial"], "method": "inertia"}, None)
    assert start.bone_transforms is None
    err = np.linalg.norm(apply(start.matrix, hand.rest) - apply(T, hand.rest), axis=1)
    assert err.max() < 0.5, err.max()


def test_search_start_poses_the_bones(hand, cfg):
    """On a posed subject the default start (joint search) returns per-bone transforms and
    the root bone's as the whole skeleton's; the bones end nearer the truth than the best
    rigid start (measured 2026-12: 13.2 vs 23.5 mm mean vertex error; the levels do the
    rest)."""
    s = synthetic_subject(hand, seed=2, pose="near", voxel_mm=1.0, target_vertices=8000)
    target = surface_target(hand, s, cfg["correspondences"])
    search = PoseSearch(hand, target.vertices, target.faces, bone_scale(hand),
                        target_bvh=target.correspondences.target_bvh)
    start = initial_placement(hand, target, cfg["initial"], lambda: search)
    assert start.bone_transforms.shape == (hand.n_bones, 4, 4)
    root = spanning_tree(hand)[1]
    assert np.allclose(start.matrix, start.bone_transforms[root])
    vb = hand.vertex_bone
    posed = np.einsum("nij,nj->ni", start.bone_transforms[vb, :3, :3], hand.rest) \
        + start.bone_transforms[vb, :3, 3]
    rigid = initial_placement(hand, target, {**cfg["initial"], "method": "inertia"}, None)
    err_posed = np.linalg.norm(posed - s.truth_positions, axis=1).mean()
    err_rigid = np.linalg.norm(apply(rigid.matrix, hand.rest) - s.truth_positions, axis=1).mean()
    assert err_posed < 0.75 * err_rigid, (err_posed, err_rigid)


def test_given_identity_and_none(hand, cfg):
    far = surface_target(hand, (hand.rest + 1e4, hand.faces), cfg["correspondences"])
    given = _moved(hand, 10.0, [0, 0, 1], [1.0, 2.0, 3.0])
    assert np.array_equal(initial_placement(hand, far, cfg["initial"], None, given).matrix,
                          given)
    ident = initial_placement(hand, far, {**cfg["initial"], "method": "identity"}, None)
    assert np.array_equal(ident.matrix, np.eye(4))
    with pytest.raises(TemplateError, match="overlap"):
        initial_placement(hand, far, {**cfg["initial"], "method": "none"}, None)
    with pytest.raises(TemplateError, match="4x4"):
        initial_placement(hand, far, cfg["initial"], None, np.eye(3))
    custom = Target(correspondences=lambda x, p: None)  # image correspondences: no surface
    with pytest.raises(TemplateError, match="surface"):
        initial_placement(hand, custom, {**cfg["initial"], "method": "inertia"}, None)


def test_a_mirrored_target_is_detected(hand, cfg):
    """The template's own bones mirrored (a left hand for a right template): the start says
    the target looks mirrored; the same bones unmirrored (turned and moved) do not."""
    M = np.diag([-1.0, 1.0, 1.0, 1.0])
    mirrored = surface_target(hand, (apply(M, hand.rest), hand.faces[:, ::-1]),
                              cfg["correspondences"])
    start = initial_placement(hand, mirrored, {**cfg["initial"], "method": "inertia"}, None)
    assert start.mirrored and "mirrored" in start.mirrored
    T = _moved(hand, 120.0, [1.0, 0.2, 0.0], [50.0, 0.0, 0.0])
    proper = surface_target(hand, (apply(T, hand.rest), hand.faces), cfg["correspondences"])
    assert initial_placement(hand, proper, {**cfg["initial"], "method": "inertia"},
                             None).mirrored is None
