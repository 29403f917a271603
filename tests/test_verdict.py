"""The verdict without ground truth (skelmorph.verdict) on a fused, noisy MyoHand subject
made from the real meshes: no false alarm on the true bones, and each kind of failure
flagged with its reason."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph.cli import main
from skelmorph.formats.meshes import save_mesh
from skelmorph.formats.native import save_native
from skelmorph.verdict import THRESHOLDS, assess


def _status(verdict) -> dict[str, str]:
    return {b.bone: b.status for b in verdict.bones}


def test_the_true_bones_are_ok(small_hand, fused_subject):
    s = fused_subject
    v = assess(small_hand, s.truth_positions, s.target_vertices, s.target_faces)
    assert v.status == "ok", v.lines()
    assert all(b.matched > THRESHOLDS["matched"]["suspect"] for b in v.bones)
    assert v.uncovered < 0.05 and v.symmetric_mean < 0.5 * v.tolerance_mm


@pytest.mark.parametrize("bone, onto", [("2distph_r", "2midph_r"), ("lunate_r", "scaphoid_r")])
def test_a_captured_bone_fails(small_hand, fused_subject, bone, onto):
    """A bone moved onto its neighbour (its centroid on the neighbour's) keeps a small
    distance to the fused target, but sits on the neighbour: it fails, naming it."""
    x = fused_subject.truth_positions.copy()
    vb, names = small_hand.vertex_bone, small_hand.bone_names
    b, c = names.index(bone), names.index(onto)
    x[vb == b] += x[vb == c].mean(axis=0) - x[vb == b].mean(axis=0)
    v = assess(small_hand, x, fused_subject.target_vertices, fused_subject.target_faces,
               start_positions=fused_subject.truth_positions)
    bv = v.bones[b]
    assert bv.status == "failed" and bv.overlaps == onto, bv
    assert any("captured" in r or "place taken" in r for r in bv.reasons), bv.reasons
    assert v.status == "failed"
    far = [n for n in names if n not in (bone, onto)
           and np.linalg.norm(x[vb == names.index(n)].mean(0) - x[vb == b].mean(0)) > 40]
    assert all(_status(v)[n] == "ok" for n in far)


def test_a_diverged_run_fails_and_is_worse_than_its_start(small_hand, fused_subject):
    x = fused_subject.truth_positions + [60.0, -20.0, 10.0]
    v = assess(small_hand, x, fused_subject.target_vertices, fused_subject.target_faces,
               start_positions=fused_subject.truth_positions)
    assert v.status == "failed"
    assert any("farther from the target than its start" in r for r in v.reasons)
    assert sum(b.status == "failed" for b in v.bones) >= 0.8 * small_hand.n_bones


def test_a_bone_missing_from_the_target_is_flagged(small_hand, fused_subject):
    """The target without the thumb's distal phalanx (as if outside the field of view):
    that bone is not ok, and says it lies off the target."""
    tv, tf = fused_subject.target_vertices, fused_subject.target_faces
    b = small_hand.bone_names.index("thumbdist_r")
    centre = fused_subject.truth_positions[small_hand.vertex_bone == b].mean(axis=0)
    radius = 0.6 * np.ptp(fused_subject.truth_positions[small_hand.vertex_bone == b], axis=0).max()
    keep = np.linalg.norm(tv[tf].mean(axis=1) - centre, axis=1) > radius
    v = assess(small_hand, fused_subject.truth_positions, tv, tf[keep])
    bv = v.bones[b]
    assert bv.status != "ok" and any("on the target" in r for r in bv.reasons), bv


def test_register_cli_exits_3_on_a_failed_verdict(tmp_path, small_hand, capsys):
    """A registration that cannot reach its target (a start on nothing, one short rigid
    level): the folder is written, one warning per failed bone, exit code 3."""
    save_native(small_hand, tmp_path / "hand")
    save_mesh(tmp_path / "far.ply", small_hand.rest + [0.0, 0.0, 400.0], small_hand.faces)
    (tmp_path / "cfg.toml").write_text(
        '[initial]\nmethod = "identity"\n[[levels]]\nkind = "bones"\nmax_iterations = 1\n')
    rc = main(["register", str(tmp_path / "hand"), str(tmp_path / "far.ply"), "-o",
               str(tmp_path / "out"), "--config", str(tmp_path / "cfg.toml"), "-q"])
    err = capsys.readouterr().err
    assert rc == 3
    assert (tmp_path / "out" / "metrics.json").is_file()
    warnings = [line for line in err.splitlines() if line.startswith("warning: failed: bone")]
    assert len(warnings) == small_hand.n_bones


def test_a_bone_stretched_beyond_a_similarity_is_flagged(small_hand, fused_subject):
    """The third metacarpal's far half stretched to twice its length (as a bone
    pulled onto anatomy the template lacks): its deformation beyond a similarity is
    reported; the true bones' stays below the suspect threshold."""
    s = fused_subject
    v0 = assess(small_hand, s.truth_positions, s.target_vertices, s.target_faces)
    assert max(b.deformation for b in v0.bones) < THRESHOLDS["deformation"]["suspect"]
    x = fused_subject.truth_positions.copy()
    b = small_hand.bone_names.index("3mc_r")
    sel = small_hand.vertex_bone == b
    c = x[sel].mean(axis=0)
    axis = np.linalg.svd(x[sel] - c, full_matrices=False)[2][0]
    along = (x[sel] - c) @ axis
    x[sel] += np.maximum(along, 0.0)[:, None] * axis
    bv = assess(small_hand, x, fused_subject.target_vertices, fused_subject.target_faces).bones[b]
    assert bv.deformation > THRESHOLDS["deformation"]["suspect"], bv.deformation
    assert bv.status != "ok" and any("shape changed" in r for r in bv.reasons), bv.reasons


@pytest.fixture(scope="module")
def limb(lowerlimb):
    """:func:`helpers.stretched_limb`: LHDL_CT's bones in other proportions and posture."""
    from helpers import stretched_limb

    return stretched_limb()


def _beyond_similarity(template, x, b) -> float:
    """The RMS distance of bone ``b`` from its best plain similarity (no stretch) / diagonal."""
    from skelmorph.geometry.rigid import apply, kabsch

    sel = template.vertex_bone == b
    S = kabsch(template.rest[sel], x[sel], scale=True)
    r = np.linalg.norm(apply(S, template.rest[sel]) - x[sel], axis=1)
    return float(np.sqrt((r ** 2).mean()) / np.linalg.norm(np.ptp(x[sel], axis=0)))


def test_a_subject_in_other_proportions_is_no_stretched_bone(limb):
    """A whole limb stretched 15 % along two axes: beyond a plain similarity the patella
    changed by 4.2 % (past the suspect threshold: the false alarm of the posture runs);
    beyond a similarity of the skeleton's stretch, by nothing, and no bone is flagged for
    its shape or place. (The 6 deg turns about each bone's *centroid* do pull its joints
    apart — the knee by 8 % of the femur, 35 mm —, which the dislocation check reports.)"""
    template, x = limb
    plain = max(_beyond_similarity(template, x, b) for b in range(template.n_bones))
    assert plain > THRESHOLDS["deformation"]["suspect"], plain
    v = assess(template, x, x, template.faces)
    assert all(set(b.flagged_checks) <= {"dislocation"} for b in v.bones), v.lines()
    assert not v.reasons, v.lines()
    assert max(b.deformation for b in v.bones) < 1e-6


def test_a_bone_stretched_onto_its_neighbour_is_still_flagged(limb):
    """In the same proportions, the talus's half nearest the tibia stretched 2x toward
    it: the skeleton's stretch does not explain it; its shape change is reported."""
    template, x = limb
    x = x.copy()
    vb = template.vertex_bone
    t = template.bone_index("talus_r")
    sel = vb == t
    c = x[sel].mean(axis=0)
    up = x[vb == template.bone_index("tibia_r")].mean(axis=0) - c
    up /= np.linalg.norm(up)
    along = (x[sel] - c) @ up
    x[sel] += np.maximum(along, 0.0)[:, None] * up
    bv = assess(template, x, x, template.faces).bones[t]
    assert bv.deformation > THRESHOLDS["deformation"]["suspect"], bv.deformation
    assert bv.status != "ok" and any("shape changed" in r for r in bv.reasons), bv.reasons
