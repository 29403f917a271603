"""The template data model: masses, cycles, validation with one-line errors."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph import Frame, Joint, JointLimits, Template, TemplateError, datasets
from skelmorph.frames import with_positions
from skelmorph.skeleton import count_cycles


@pytest.fixture(scope="module")
def hand():
    return datasets.decimate(datasets.myohand(), 3000)


def _two_bones(lowerlimb):
    from skelmorph.formats.meshes import load_mesh

    geo = lowerlimb / "automatic_ICL_MRI_Geometries"
    bones = [(n, *load_mesh(geo / f"{n}.obj")) for n in ("femur_r", "patella_r", "tibia_r")]
    return bones


def test_masses_are_barycentric_areas(hand):
    m = hand.vertex_masses()
    assert m.sum() == pytest.approx(hand.face_areas().sum())
    # Slow reference: one third of each face's area to each of its corners.
    ref = np.zeros(hand.n_vertices)
    for f, a in zip(hand.faces, hand.face_areas(), strict=True):
        ref[f] += a / 3
    np.testing.assert_allclose(m[ref > 0], ref[ref > 0], rtol=1e-12)
    assert hand.bone_masses().shape == (hand.n_bones,)


def test_cycles_counted(lowerlimb):
    bones = _two_bones(lowerlimb)
    frames = [Frame(f"{b}_f{k}", b, np.eye(4)) for b in ("femur_r", "patella_r", "tibia_r")
              for k in range(2)]
    joints = [
        Joint("knee", "femur_r", "tibia_r", "femur_r_f0", "tibia_r_f0"),
        Joint("patellofemoral", "femur_r", "patella_r", "femur_r_f1", "patella_r_f0"),
        Joint("patellar_ligament", "tibia_r", "patella_r", "tibia_r_f1", "patella_r_f1"),
    ]
    t = Template.from_bones(bones, frames, joints).validate()
    assert count_cycles(t) == 1


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda t: setattr(t.joints[0], "child", "humerus"), "unknown bone 'humerus'"),
        (lambda t: t.rest.__setitem__((5, 1), np.nan), "non-finite"),
        (lambda t: setattr(t, "units", "m"), "millimetres"),
        (lambda t: setattr(t.joints[0], "limits", JointLimits(np.full((3, 2), 4.0))),
         "limit angles must lie in"),
        (lambda t: setattr(t.joints[0], "limits", JointLimits(np.full((3, 2), -0.1))),
         "limit angles must lie in"),
        (lambda t: setattr(t, "faces", t.faces[:0]), "no vertices or no triangles"),
        (lambda t: setattr(t.joints[0], "parent_frame", "nowhere"), "unknown frame"),
    ],
)
def test_validation_errors(hand, mutate, message):
    t = hand.copy()
    mutate(t)
    with pytest.raises(TemplateError, match=message) as info:
        t.validate()
    assert "\n" not in str(info.value)


def test_degenerate_bone_and_metres(hand):
    t = hand.copy()
    vid = t.bone_vertices(3)
    t.rest[vid] = t.rest[vid[0]]
    with pytest.raises(TemplateError, match="degenerate"):
        t.validate()
    t = hand.copy()
    t.rest = t.rest / 1000.0
    t.current = t.rest.copy()
    with pytest.raises(TemplateError, match="looks like metres"):
        t.validate()


def test_with_positions_moves_frames_exactly_under_similarity(hand):
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    s, t = 1.12, np.array([10.0, -4.0, 7.0])
    moved = with_positions(hand, 1.12 * hand.rest @ q.T + t)
    for name, f in hand.frames.items():
        g = moved.frames[name]
        np.testing.assert_allclose(g.origin, s * q @ f.origin + t, atol=1e-8)
        np.testing.assert_allclose(g.rotation, q @ f.rotation, atol=1e-10)


def test_select_bones_keeps_frames_joints_and_order(hand):
    from skelmorph.cohort import select_bones

    names = ["2midph_r", "2proxph_r", "2mc_r"]  # index finger, given out of template order
    s = hand.select_bones(names)
    assert s.bone_names == names and s.n_bones == 3
    kept = set(names)
    assert [j.name for j in s.joints] == [j.name for j in hand.joints
                                          if j.parent in kept and j.child in kept]
    assert len(s.joints) == 2
    assert sorted(s.frames) == sorted(f.name for f in hand.frames.values() if f.bone in kept)
    for n in names:  # same meshes and frames, as copies
        v, f = s.bone_mesh(n)
        v0, f0 = hand.bone_mesh(n)
        np.testing.assert_array_equal(v, v0)
        np.testing.assert_array_equal(f, f0)
    for name, fr in s.frames.items():
        np.testing.assert_array_equal(fr.matrix, hand.frames[name].matrix)
        assert fr is not hand.frames[name]
    assert s.joints[0] is not hand.joint(s.joints[0].name)
    assert s.metadata["bones_selected"] == names
    s.validate()
    alias = select_bones(hand, names)  # the cohort module's name for it
    np.testing.assert_array_equal(alias.rest, s.rest)
    assert alias.bone_names == s.bone_names and sorted(alias.frames) == sorted(s.frames)
    with pytest.raises(TemplateError, match="unknown bone"):
        hand.select_bones(["zz"])
