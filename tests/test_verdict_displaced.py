"""The verdict on bones that sit on a neighbour's place (skelmorph.verdict, issue 14):

* a bone on the target but claiming little of it, over a neighbour that is on its place,
  carries that neighbour's overlap itself (the extra-anatomy run JIA_MRI -> ICL_MRI: a
  femur grown over a pelvis the template lacks, its condyles over a right patella, was
  only ``suspect`` and the patella ``failed``);
* a bone on a neighbour and claiming little target of its own fails, even when each
  measure alone is short of ``fail`` (the missing-talus run ICL_MRI -> JIA_MRI: a talus
  the target lacks, laid on the calcaneus at 37 % overlap and 52 % coverage, was only
  ``suspect``).

Real LHDL_CT bones (the template's own, 3000 vertices), placed by construction."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import load_subject, make_target, make_template

from skelmorph.geometry.closest import TriangleBVH
from skelmorph.verdict import THRESHOLDS, assess, other_bone_contact

SUBJECT = "LHDL_CT"
KNEE = ("femur_r", "tibia_r", "patella_r", "talus_r", "calcn_r")
ANKLE = ("tibia_r", "talus_r", "calcn_r")


def _bone(verdict, name):
    return next(b for b in verdict.bones if b.bone == name)


@pytest.fixture(scope="module")
def grown_femur(lowerlimb):
    """(template without the pelvis, target = the true bones with it (anatomy the
    template lacks, as in the run), positions: the femur grown 1.3 x about its knee end,
    laid onto the target where it is more than 3 mm off it and onto the patella within
    6 mm of it; the other bones on their place)."""
    template = make_template(SUBJECT, KNEE, n_vertices=3000)
    tv, tf = make_target(SUBJECT, ("pelvis", *KNEE))
    x = template.rest.copy()
    vb = template.vertex_bone
    femur = vb == template.bone_index("femur_r")
    f = x[femur]
    axis = np.linalg.svd(f - f.mean(axis=0), full_matrices=False)[2][0]
    knee = x[vb == template.bone_index("patella_r")].mean(axis=0)
    if (knee - f.mean(axis=0)) @ axis > 0:
        axis = -axis
    end = f[np.argmin((f - f.mean(axis=0)) @ axis)]
    f = end + 1.3 * (f - end)
    hit = TriangleBVH(tv, tf).query(f)
    far = hit.distance > 3.0
    f[far] = hit.points[far]
    on_patella = TriangleBVH(*load_subject(SUBJECT).bones["patella_r"]).query(f)
    near = on_patella.distance < 6.0
    f[near] = on_patella.points[near]
    x[femur] = f
    return template, (tv, tf), x


def test_a_femur_over_a_right_patella_carries_its_overlap(grown_femur, monkeypatch):
    """The construction gives the femur 59 % coverage and the patella 17 % of its vertices
    on it: the thresholds are moved past those values (coverage suspect 0.65, overlap
    0.1 / 0.15), so that without the rule the patella would fail and the femur be only
    suspect; with it the femur fails and the patella is ok."""
    template, (tv, tf), x = grown_femur
    monkeypatch.setitem(THRESHOLDS["coverage"], "suspect", 0.65)
    monkeypatch.setitem(THRESHOLDS["overlap"], "suspect", 0.1)
    monkeypatch.setitem(THRESHOLDS["overlap"], "fail", 0.15)
    v = assess(template, x, tv, tf)
    femur, patella = _bone(v, "femur_r"), _bone(v, "patella_r")
    # the case is what the rule is about: the femur on the target, claiming little of it,
    # and the patella on its place with more than the overlap's fail share on the femur
    assert femur.matched >= THRESHOLDS["matched"]["suspect"]
    assert THRESHOLDS["coverage"]["fail"] < femur.coverage < 0.65
    assert patella.matched >= 0.99 and patella.coverage > 0.9
    dist, depth, other = other_bone_contact(template, x, v.tolerance_mm)
    on_femur = ((dist < 0.5) | (depth > 0.5)) & (other == template.bone_index("femur_r"))
    pat = template.vertex_bone == template.bone_index("patella_r")
    assert on_femur[pat].mean() > 0.15
    assert femur.status == "failed" and "overlap" in femur.failed_checks, femur.reasons
    assert any("patella_r's vertices, on their place" in r for r in femur.reasons)
    assert patella.status == "ok", patella.reasons
    assert patella.overlap < 0.1


def test_the_true_bones_stay_ok(grown_femur):
    template, (tv, tf), _ = grown_femur
    v = assess(template, template.rest, tv, tf)
    assert v.status == "ok", v.lines()


@pytest.fixture(scope="module")
def talus_on_calcaneus(lowerlimb):
    """(template with the talus, target without it, positions: the talus moved 20 mm
    toward the calcaneus and laid onto the target where it is within 8 mm of it)."""
    template = make_template(SUBJECT, ANKLE, n_vertices=3000)
    tv, tf = make_target(SUBJECT, ("tibia_r", "calcn_r"))
    x = template.rest.copy()
    vb = template.vertex_bone
    talus = vb == template.bone_index("talus_r")
    towards = x[vb == template.bone_index("calcn_r")].mean(axis=0) - x[talus].mean(axis=0)
    t = x[talus] + 20.0 * towards / np.linalg.norm(towards)
    hit = TriangleBVH(tv, tf).query(t)
    lay = hit.distance < 8.0
    t[lay] = hit.points[lay]
    x[talus] = t
    return template, (tv, tf), x


def test_a_talus_the_target_lacks_laid_on_the_calcaneus_fails(talus_on_calcaneus,
                                                              monkeypatch):
    """The construction puts the talus 84 % on the calcaneus at 5 % coverage; the fail
    values are moved past them (overlap 0.9, coverage 0.01) so that each alone is only
    suspect, as in the run: together they fail it."""
    template, (tv, tf), x = talus_on_calcaneus
    monkeypatch.setitem(THRESHOLDS["overlap"], "fail", 0.9)
    monkeypatch.setitem(THRESHOLDS["coverage"], "fail", 0.01)
    v = assess(template, x, tv, tf)
    talus = _bone(v, "talus_r")
    assert {"overlap", "coverage"} <= set(talus.flagged_checks)
    assert not {"overlap", "coverage"} & set(talus.failed_checks)
    assert talus.status == "failed", talus.reasons
    assert any("a bone the target lacks" in r for r in talus.reasons)
    assert v.status == "failed"
    # one measure alone stays suspect: the same talus with its overlap not counted
    monkeypatch.setitem(THRESHOLDS["overlap"], "suspect", 0.95)
    monkeypatch.setitem(THRESHOLDS["overlap"], "fail", 0.99)
    talus = _bone(assess(template, x, tv, tf), "talus_r")
    assert "coverage" in talus.flagged_checks and "overlap" not in talus.flagged_checks
    assert not any("a bone the target lacks" in r for r in talus.reasons)
