"""The template of the other side (:mod:`skelmorph.mirror`) on the real MyoHand, and a
mirrored real lower limb registered by the mirrored template (the start detects it)."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import make_target, make_template, pair_bones

from skelmorph import datasets
from skelmorph.geometry.mesh import face_normals
from skelmorph.limits import limit_value
from skelmorph.mirror import lateral_axis, mirrored, reflection
from skelmorph.simulate.subject import random_joint_rotvecs
from skelmorph.skeleton import forward_kinematics, joint_angles


@pytest.fixture(scope="module")
def hand():
    return datasets.myohand()


def test_mirrored_twice_is_the_template(hand):
    back = mirrored(mirrored(hand))
    assert np.abs(back.rest - hand.rest).max() < 1e-9
    assert np.array_equal(back.faces, hand.faces)
    for name, f in hand.frames.items():
        assert np.abs(back.frames[name].matrix - f.matrix).max() < 1e-9
    for a, b in zip(back.joints, hand.joints, strict=True):
        assert np.array_equal(a.limits.angles, b.limits.angles)
    assert back.metadata["mirrored"] is False


def test_the_mirror_is_a_right_handed_model_of_the_other_side(hand):
    m = mirrored(hand)
    n = lateral_axis(hand)
    assert np.allclose(n, [0, 1, 0])  # MuJoCo, z up: y across the body
    S = reflection(n, hand.rest.mean(axis=0))
    assert np.allclose(m.rest, hand.rest @ S[:3, :3].T + S[:3, 3])
    for f in m.frames.values():
        assert np.linalg.det(f.rotation) == pytest.approx(1.0)
    # outward normals stay outward: the mirrored normals are the reflected ones
    assert np.allclose(face_normals(m.rest, m.faces), face_normals(hand.rest, hand.faces)
                       @ S[:3, :3].T, atol=1e-9)
    m.validate()


def test_mirrored_poses_keep_their_place_in_the_limits(hand):
    """A pose of the template, reflected (bones ``S B S``), is a pose of the mirror whose
    joint angles are ``-F_k r`` and lie as far inside the mirrored limits as ``r`` did in
    the template's."""
    m = mirrored(hand)
    S = reflection(lateral_axis(hand), hand.rest.mean(axis=0))
    r = random_joint_rotvecs(hand, np.random.default_rng(3), "beyond")
    B = forward_kinematics(hand, r)
    r_m, _ = joint_angles(m, S @ B @ S)
    inside = [limit_value(r[j], jt.limits.angles) for j, jt in enumerate(hand.joints)]
    inside_m = [limit_value(r_m[j], jt.limits.angles) for j, jt in enumerate(m.joints)]
    assert np.allclose(inside, inside_m, atol=1e-9)
    flips = np.abs(np.abs(r_m) - np.abs(r)).max()
    assert flips < 1e-9  # each component kept or negated
    assert np.any(np.sign(r_m) != np.sign(r))  # and some negated (a real reflection)


@pytest.mark.slow
def test_a_mirrored_lower_limb_is_registered_by_the_mirrored_template(lowerlimb, fast_schedule):
    """ICL_MRI's template onto LHDL_CT's bones reflected (a left limb): the start finds it
    mirrored, registers the mirrored template, says so, and the verdict does not fail."""
    from skelmorph.registration import register

    bones = tuple(pair_bones("ICL_MRI", "LHDL_CT"))
    template = make_template("ICL_MRI", bones, n_vertices=4000)
    tv, tf = make_target("LHDL_CT", bones)
    S = reflection([1.0, 0.0, 0.0], tv.mean(axis=0))
    tv = tv @ S[:3, :3].T + S[:3, 3]
    res = register(template, (tv, tf[:, ::-1]), "lowerlimb")
    assert res.mirrored
    assert res.template.metadata["mirrored"] is True
    assert any("mirrored" in r for r in res.verdict.notes)
    assert res.verdict.status != "failed", res.verdict.lines()
    refused = register(template, (tv, tf[:, ::-1]), {
        "initial": {"mirror": "refuse"}, "schedule": {"max_iterations": 2},
        "levels": [{"kind": "skeleton"}]})
    assert not refused.mirrored and refused.verdict.status == "failed"


@pytest.mark.parametrize("suffix", [".xml", ".osim"])
def test_a_mirrored_model_is_written_and_read_back(hand, tmp_path, suffix):
    """The mirror of MyoHand is a valid model for the exporters: MJCF and OpenSim give back
    its vertices and its (swapped) limits."""
    from skelmorph import formats

    m = mirrored(hand)
    path = tmp_path / f"mirror{suffix}"
    formats.save(m, str(path))
    back = formats.load(str(path))
    assert np.abs(back.rest - m.rest).max() < 1e-4  # MJCF writes 6 digits in metres
    for a, b in zip(back.joints, m.joints, strict=True):
        assert np.allclose(a.limits.angles, b.limits.angles, atol=1e-9)
