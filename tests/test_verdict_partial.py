"""The verdict on a target cut by the field of view (skelmorph.verdict): a bone whose
hidden, extrapolated part sinks into a right neighbour carries that overlap itself; the
neighbour is not called captured. Real LHDL_CT tibia, talus and calcaneus; the tibia of
the target cut to its proximal half, as a knee scan shows it."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import load_subject, make_template

from skelmorph.geometry.closest import TriangleBVH
from skelmorph.verdict import THRESHOLDS, assess

ANKLE = ("tibia_r", "talus_r", "calcn_r")


def _proximal_half(v: np.ndarray, f: np.ndarray, away_from: np.ndarray):
    """The half of a long bone's mesh farther from ``away_from`` along its long axis."""
    c = v.mean(axis=0)
    axis = np.linalg.svd(v - c, full_matrices=False)[2][0]
    if (away_from - c) @ axis > 0:
        axis = -axis
    keep = ((v[f] - c) @ axis).min(axis=1) >= 0.0
    used = np.unique(f[keep])
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return v[used], remap[f[keep]], c, axis


@pytest.fixture(scope="module")
def cropped_ankle(lowerlimb):
    """(template, target with the tibia cut to its proximal half, the template's positions
    with the tibia's hidden plafond laid onto the talus, the tibia's hidden vertices)."""
    template = make_template("LHDL_CT", ANKLE, n_vertices=3000)
    s = load_subject("LHDL_CT")
    talus_v, talus_f = s.bones["talus_r"]
    tib_v, tib_f, centre, axis = _proximal_half(*s.bones["tibia_r"], talus_v.mean(axis=0))
    parts = [(tib_v, tib_f), (talus_v, talus_f), s.bones["calcn_r"]]
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    target = (np.concatenate([v for v, _ in parts]),
              np.concatenate([f + o for (_, f), o in zip(parts, offsets, strict=True)]))
    x = template.rest.copy()
    tibia = template.vertex_bone == template.bone_index("tibia_r")
    hidden = np.flatnonzero(tibia & ((x - centre) @ axis < 0))
    hit = TriangleBVH(talus_v, talus_f).query(x[hidden])
    near = hit.distance < 16.0  # the plafond and malleolus: laid onto the talus
    x[hidden[near]] = hit.points[near]
    return template, target, x, hidden


@pytest.fixture(autouse=True)
def overlap_threshold(monkeypatch):
    """This construction lays 19 % of the talus under the tibia (the registration that
    showed it, ICL_MRI -> JIA_MRI cropped in benchmarks/robustness.py, 30 %): the overlap
    thresholds are lowered below that share, so that the talus would be flagged without
    the rule, and the rule's effect is what the tests see."""
    monkeypatch.setitem(THRESHOLDS["overlap"], "suspect", 0.1)
    monkeypatch.setitem(THRESHOLDS["overlap"], "fail", 0.15)


def _bone(verdict, name):
    return next(b for b in verdict.bones if b.bone == name)


def test_a_cropped_bones_hidden_part_on_a_right_neighbour_is_its_own_flag(cropped_ankle):
    template, (tv, tf), x, _ = cropped_ankle
    v = assess(template, x, tv, tf)
    talus, tibia = _bone(v, "talus_r"), _bone(v, "tibia_r")
    assert talus.status == "ok", talus.reasons
    assert tibia.status != "ok" and tibia.matched < 0.8, tibia
    assert any("talus_r" in r and "off the target" in r for r in tibia.reasons), tibia.reasons
    assert v.status != "ok"  # the run is still flagged, by the bone that is off the target


def test_the_same_overlap_with_the_whole_tibia_on_the_target_flags_the_talus(
        cropped_ankle, lowerlimb):
    """Uncut target: the tibia is on the target, so a talus under its sunk plafond is what
    the overlap says (the rule only moves an overlap onto a bone already off the target)."""
    template, _, x, _ = cropped_ankle
    s = load_subject("LHDL_CT")
    parts = [s.bones[n] for n in ANKLE]
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    tv = np.concatenate([v for v, _ in parts])
    tf = np.concatenate([f + o for (_, f), o in zip(parts, offsets, strict=True)])
    talus = _bone(assess(template, x, tv, tf), "talus_r")
    assert talus.status != "ok" and talus.overlaps == "tibia_r", talus


def test_a_talus_captured_beside_a_cropped_tibia_still_fails(cropped_ankle):
    """A talus moved onto the calcaneus is off its place (its coverage collapses): its
    overlap still counts against it, whatever the cropped tibia does."""
    template, (tv, tf), x, _ = cropped_ankle
    x = x.copy()
    vb = template.vertex_bone
    ta, ca = template.bone_index("talus_r"), template.bone_index("calcn_r")
    x[vb == ta] += x[vb == ca].mean(axis=0) - x[vb == ta].mean(axis=0)
    talus = _bone(assess(template, x, tv, tf), "talus_r")
    assert talus.status == "failed", talus


def test_a_cropped_bones_hidden_part_does_not_dislocate_its_neighbour(cropped_ankle):
    """The tibia's hidden distal half swung 20 deg about its centroid (an extrapolation
    gone astray): the tibia's similarity puts the ankle's centre far from the talus's
    (past the ``suspect`` threshold), but the tibia is largely off the target and the
    talus on its place: the talus is not called dislocated; the tibia is flagged."""
    from scipy.spatial.transform import Rotation

    from skelmorph.geometry.rigid import kabsch
    from skelmorph.verdict import global_stretch, joint_dislocations

    template, target, _, hidden = cropped_ankle
    vb = template.vertex_bone
    tib, tal = template.bone_index("tibia_r"), template.bone_index("talus_r")
    x = template.rest.copy()
    c = x[vb == tib].mean(axis=0)
    long_axis = np.linalg.svd(x[vb == tib] - c, full_matrices=False)[2][0]
    across = np.cross(long_axis, [1.0, 0.0, 0.0])
    R = Rotation.from_rotvec(np.radians(20) * across / np.linalg.norm(across)).as_matrix()
    x[hidden] = (x[hidden] - c) @ R.T + c
    P = global_stretch(template.rest, x, vb)
    S = np.stack([kabsch(template.rest[vb == b] @ P.T, x[vb == b], scale=True)
                  for b in range(template.n_bones)])
    diagonal = np.array([np.linalg.norm(np.ptp(x[vb == b], axis=0))
                         for b in range(template.n_bones)])
    ankle = next(k for k, j in enumerate(template.joints) if {j.parent, j.child} ==
                 {"tibia_r", "talus_r"})
    raw = joint_dislocations(template, S, P, diagonal)[ankle]
    assert raw > THRESHOLDS["dislocation"]["suspect"], raw
    v = assess(template, x, *target)
    talus = v.bones[tal]
    assert talus.dislocated_from != "tibia_r" and talus.status == "ok", v.lines()
    assert talus.dislocation < 0.1 * THRESHOLDS["dislocation"]["suspect"], talus
    assert v.bones[tib].status != "ok"
