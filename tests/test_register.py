"""End-to-end registration on a small MyoHand subject, and the one-line errors of issue 3."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.model import TemplateError
from skelmorph.registration import Articulation, Proportions, load_config, register
from skelmorph.simulate import synthetic_subject
from skelmorph.simulate.subject import random_joint_rotvecs


@pytest.fixture(scope="module")
def hand():
    return datasets.decimate(datasets.myohand(), 2500)


@pytest.fixture(scope="module")
def subject(hand):
    pose = 0.3 * random_joint_rotvecs(hand, np.random.default_rng(3))
    return synthetic_subject(hand, seed=3, pose=pose, voxel_mm=1.0, target_vertices=8000)


@pytest.fixture(scope="module")
def result(hand, subject, fast_schedule):
    return register(hand, (subject.target_vertices, subject.target_faces), fast_schedule)


def test_end_to_end_accuracy(hand, subject, result):
    err = np.linalg.norm(result.template.rest - subject.truth_positions, axis=1)
    start = np.linalg.norm(hand.rest - subject.truth_positions, axis=1)
    # Measured 2026-12 on this subject: mean vertex error ~1.2 mm (start ~8 mm); the bound
    # leaves a margin of ~2x for platform differences.
    assert err.mean() < 2.5 < start.mean()
    assert result.summary()["final_residual_mm"] < 1.0


def test_map_points_reproduces_positions(result, hand):
    mapped = result.map_points(hand.rest)
    assert np.abs(mapped - result.template.rest).max() < 1e-6


def test_history_and_timings(result):
    h = result.history
    kinds = {r["kind"] for r in h}
    assert kinds == {"skeleton", "proportions", "articulated", "search", "clusters"}
    for r in h:
        step = "search_ms" if r["kind"] == "search" else "deformation_ms"
        for key in ("level", "iteration", "correspondences_ms", step,
                    "mean_displacement", "residual", "valid_share"):
            assert key in r
    searches = [r for r in h if r["kind"] == "search"]
    assert len(searches) == 2 and all(len(r["search_scores"]) == 2 for r in searches)
    assert any("pose_ms" in r for r in h)
    t = result.timings
    assert 0 < t["initial_alignment_s"] < t["total_s"] and 0 < t["levels_s"] <= t["total_s"]
    assert result.pose is not None and result.pose.all_valid


def test_articulation_keeps_joints_within_limits(hand, subject):
    from skelmorph.limits import joint_arrays, limit_value
    from skelmorph.skeleton import joint_state

    art = Articulation(hand)
    T = np.tile(np.eye(4), (hand.n_bones, 1, 1))
    w = hand.vertex_masses()
    for _ in range(3):
        T = art.fit(T, subject.truth_positions, w, limits=joint_arrays(hand).angles)
    _, rv = joint_state(hand, T)
    vals = [min(limit_value(r, j.limits.angles),
                limit_value(-(2 * np.pi - np.linalg.norm(r)) * r / max(np.linalg.norm(r), 1e-12),
                            j.limits.angles))
            for r, j in zip(rv, hand.joints, strict=True)]
    assert max(vals) <= 1.0 + 1e-6
    # rotations about joint centres: joint shifts stay at their rest value (0 for MyoHand)
    sh, _ = joint_state(hand, T)
    assert np.abs(sh).max() < 1e-6


def _one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and msg
    return msg


def test_no_overlap_with_initial_none(hand):
    v = hand.rest + 1e4
    with pytest.raises(TemplateError) as exc:
        register(hand, (v, hand.faces), {"initial": {"method": "none"}})
    assert "overlap" in _one_line(exc)


def test_metre_mismatch(hand):
    with pytest.raises(TemplateError) as exc:
        register(hand, (hand.rest / 1000.0, hand.faces))
    assert "metres" in _one_line(exc)


def test_empty_and_nan_target(hand):
    with pytest.raises(TemplateError) as exc:
        register(hand, (np.zeros((0, 3)), np.zeros((0, 3), int)))
    assert "empty" in _one_line(exc)
    v = hand.rest.copy()
    v[5] = np.nan
    with pytest.raises(TemplateError) as exc:
        register(hand, (v, hand.faces))
    assert "NaN" in _one_line(exc)


def test_many_components(hand):
    rng = np.random.default_rng(0)
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    n = 2000
    v = (tri[None] + rng.uniform(0, 100, size=(n, 1, 3))).reshape(-1, 3)
    f = np.arange(3 * n).reshape(n, 3)
    with pytest.raises(TemplateError) as exc:
        register(hand, (v, f))
    assert "pieces" in _one_line(exc)


def test_unknown_config_keys():
    with pytest.raises(TemplateError) as exc:
        load_config({"schedule": {"tolerence": 0.1}})
    assert "tolerence" in _one_line(exc)
    with pytest.raises(TemplateError) as exc:
        load_config({"shedule": {}})
    _one_line(exc)
    with pytest.raises(TemplateError) as exc:
        load_config({"levels": [{"kind": "voxels"}]})
    _one_line(exc)
    with pytest.raises(TemplateError) as exc:
        load_config({"schedule": {"frame_locality": 0}})
    assert "frame_locality" in _one_line(exc)
    assert load_config("lowerlimb")["schedule"]["frame_locality"] == 0.1
    with pytest.raises(TemplateError) as exc:
        load_config({"levels": [{"kind": "proportions", "kappa": -1}]})
    assert "kappa" in _one_line(exc)
    for key, value in (("blend", 1.5), ("max_iterations", 0), ("poses", "bones")):
        with pytest.raises(TemplateError) as exc:
            load_config({"levels": [{"kind": "proportions", key: value}]})
        assert key in _one_line(exc)


def test_custom_correspondences_skip_the_search_levels(hand, subject, fast_schedule):
    """With correspondences instead of a surface (e.g. an image) the schedule's 'search'
    levels, which need a target surface, are skipped; the registration still converges."""
    from skelmorph.correspond.surface import SurfaceCorrespondences

    corr = SurfaceCorrespondences(subject.target_vertices, subject.target_faces, hand.faces,
                                  hand.vertex_bone)
    start = np.linalg.norm(hand.rest - subject.truth_positions, axis=1).mean()
    res = register(hand, None, fast_schedule, correspondences=corr)
    kinds = {r["kind"] for r in res.history}
    assert "search" not in kinds and "articulated" in kinds
    err = np.linalg.norm(res.template.rest - subject.truth_positions, axis=1).mean()
    assert err < 0.5 * start


def test_proportions_level_beats_an_affine_of_the_posed_skeleton(hand):
    """A posed subject 4 % longer along the forearm and 7-14 % narrower: the rest shape's
    affine under the pose ("proportions") ends closer to the truth than one affine of
    the whole posed skeleton ("skeleton", transform "affine"), which stretches the flexed
    hand along the wrong axes."""
    s = synthetic_subject(hand, seed=0, pose="within", voxel_mm=1.0, target_vertices=8000)
    err = {}
    for name, level in (("proportions", {"kind": "proportions"}),
                        ("affine", {"kind": "skeleton", "transform": "affine"})):
        cfg = {"schedule": {"max_iterations": 8},
               "levels": [{"kind": "skeleton"}, {"kind": "articulated"}, level]}
        res = register(hand, s, cfg)
        err[name] = float(np.linalg.norm(res.template.rest - s.truth_positions, axis=1).mean())
    assert err["proportions"] < 0.85 * err["affine"], err


@pytest.mark.parametrize("mode", ["near", "beyond"])
def test_proportions_with_joints_reaches_an_exact_subject(hand, mode):
    """A subject that is exactly the model of ``poses = "joints"`` (one affine of the rest
    shape, no bumps, posed by forward kinematics near or beyond the limits), started with
    every moving joint turned by ~5 deg and the skeleton 3 % larger (~7 mm off): the
    level converges onto it (slowly: one descent down the joint tree per iteration), its
    point-to-plane misfit down by 1000x and its joints together;
    ``"groups"`` (free rigid groups) reaches it too."""
    from skelmorph.geometry.mesh import face_and_vertex_normals
    from skelmorph.geometry.rigid import apply_per_label
    from skelmorph.limits import active_axes
    from skelmorph.skeleton import forward_kinematics, joint_state

    s = synthetic_subject(hand, seed=0, pose=mode, voxel_mm=1.0, target_vertices=8000,
                          smooth_amplitude_mm=0.0)
    masses = hand.vertex_masses()
    rng = np.random.default_rng(1)
    turn = np.where(active_axes(hand),
                    rng.normal(scale=np.radians(5.0), size=(len(hand.joints), 3)), 0.0)
    start = apply_per_label(forward_kinematics(s.truth, turn), hand.vertex_bone,
                            s.truth_positions)
    c = start.mean(axis=0)
    start = c + 1.03 * (start - c)
    goal = s.truth_positions
    for poses, iterations, tol in (("joints", 80, 0.1), ("groups", 40, 0.01)):
        level = Proportions(hand, start, masses, poses)
        x, energy = start, []
        for _ in range(iterations):
            x = level.fit(x, goal, masses)
            n = face_and_vertex_normals(x, hand.faces)[1]
            energy.append(float(masses @ np.einsum("ij,ij->i", x - goal, n) ** 2))
        err = np.linalg.norm(x - goal, axis=1).mean()
        assert err < tol, (poses, err)
        if poses == "joints":  # forward kinematics: every joint's two frames together
            shifts, _ = joint_state(level.artic.template, level.T)
            assert np.abs(shifts).max() < 1e-6
            assert energy[-1] < 1e-3 * energy[0]


@pytest.mark.parametrize("root", [None, "capitate_r"])
def test_articulation_moments_match_per_vertex_sums(hand, subject, root):
    from skelmorph.limits import joint_arrays

    art = Articulation(hand, root=root)
    rng = np.random.default_rng(0)
    w = hand.vertex_masses() * rng.uniform(0.0, 1.0, hand.n_vertices)
    goals = subject.truth_positions + rng.normal(scale=0.5, size=subject.truth_positions.shape)
    for limits in (None, joint_arrays(hand).angles):
        T = np.tile(np.eye(4), (hand.n_bones, 1, 1))
        for _ in range(3):
            T_ref = art.fit_reference(T, goals, w, limits=limits)
            T = art.fit(T, goals, w, limits=limits)
            assert np.allclose(T, T_ref, atol=1e-8)
