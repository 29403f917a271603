"""Targets that are not the template's anatomy exactly (issue 14): anatomy only the target
has (reciprocal backward pairs, :func:`skelmorph.correspond.surface.reciprocal_pairs`, keep
a real femur off the pelvis), and bones cut by the field of view."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import load_subject, make_target, make_template, pair_bones

from skelmorph.correspond.surface import SurfaceCorrespondences, reciprocal_pairs
from skelmorph.geometry.closest import TriangleBVH
from skelmorph.metrics import per_bone_surface_metrics, surface_distances
from skelmorph.registration import load_config, register

PAIR = ("ICL_MRI", "JIA_MRI")


def test_reciprocal_pairs_match_a_loop_reference(small_hand, fused_subject):
    corr = SurfaceCorrespondences(fused_subject.target_vertices, fused_subject.target_faces,
                                  small_hand.faces, small_hand.vertex_bone)
    x = small_hand.rest + np.array([1.5, -0.5, 0.8])
    fwd = corr.target_bvh.query(x)
    bwd = TriangleBVH(x, small_hand.faces).query(corr.target_vertices)
    fast = reciprocal_pairs(corr.target_vertices, bwd, fwd.points, small_hand.faces, 0.5, 0.7)
    for k in range(0, len(fast), 37):
        corners = small_hand.faces[bwd.face[k]]
        back = sum(bwd.barycentric[k, j] * fwd.points[corners[j]] for j in range(3))
        gap = float(np.sqrt(np.sum((corr.target_vertices[k] - back) ** 2)))
        assert fast[k] == (gap <= 0.5 * bwd.distance[k] + 0.7)
    assert 0.05 < fast.mean() < 1.0  # some pairs are not reciprocal, most are


@pytest.mark.slow
def test_a_femur_is_not_pulled_over_a_pelvis_the_template_lacks(lowerlimb):
    """ICL_MRI's bones without the pelvis onto JIA_MRI's with it: the femur stays on its
    true bone (it was stretched 34 mm over the pelvis without reciprocal pairs)."""
    a, b = PAIR
    bones = tuple(pair_bones(a, b))
    template = make_template(a, bones).select_bones(
        [n for n in bones if n != "pelvis"])
    s = load_subject(b)
    target = make_target(b, bones)
    truth = {n: s.bones[n] for n in bones if n != "pelvis"}

    def femur_error(reciprocal: float) -> tuple[float, object]:
        cfg = load_config("lowerlimb")
        cfg["correspondences"]["reciprocal"] = reciprocal
        res = register(template, target, cfg)
        rows = per_bone_surface_metrics(res.template.rest, template, truth, n_samples=800)
        return next(r["mean"] for r in rows if r["bone"] == "femur_r"), res.verdict

    error, verdict = femur_error(0.5)
    assert error < 1.0  # measured 0.26 mm
    assert next(v for v in verdict.bones if v.bone == "femur_r").status == "ok"
    assert femur_error(np.inf)[0] > 5.0  # measured 34.5 mm: the test can fail


@pytest.mark.slow
def test_a_target_cut_by_the_field_of_view(lowerlimb):
    """LHDL_CT's bones with the femur and tibia cut to the half nearest the knee (a knee
    scan's field of view): ICL_MRI's template fits the visible parts within 1 mm, and the
    verdict says the cut bones are not wholly on the target (never ``ok``) while the whole
    bones are."""
    a, b = "ICL_MRI", "LHDL_CT"
    bones = tuple(pair_bones(a, b))
    template = make_template(a, bones, n_vertices=4000)
    s = load_subject(b)
    knee = s.bones["patella_r"][0].mean(axis=0)
    parts = {n: s.bones[n] for n in bones}
    for n in ("femur_r", "tibia_r"):
        v, f = parts[n]
        axis = np.linalg.svd(v - v.mean(axis=0), full_matrices=False)[2][0]
        t = (v - v.mean(axis=0)) @ axis * np.sign((knee - v.mean(axis=0)) @ axis)
        keep = t[f].min(axis=1) >= t.max() - 0.5 * np.ptp(t)
        used = np.unique(f[keep])
        remap = np.full(len(v), -1)
        remap[used] = np.arange(len(used))
        parts[n] = (v[used], remap[f[keep]])
    verts, faces, off = [], [], 0
    for v, f in parts.values():
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    res = register(template, (np.concatenate(verts), np.concatenate(faces)), "lowerlimb")
    rated = {v.bone: v for v in res.verdict.bones}
    for n in ("femur_r", "tibia_r"):
        va, fa = template.bone_mesh(n, res.template.rest)
        assert surface_distances(parts[n][0], va, fa).mean() < 1.0  # visible part
        assert rated[n].status != "ok" and rated[n].matched < 0.8
    for n in ("patella_r", "talus_r", "calcn_r"):
        assert rated[n].status == "ok", rated[n].reasons


def test_overlap_pairs_match_a_loop_reference():
    """:func:`overlap_pairs` keeps the m shortest distances, m minimising
    RMSD(m) / (m / n)^3 over m >= 0.4 n, written out here one m at a time; a set with a far
    part (30 % at 20-40 mm) drops that part, a set without one keeps nearly all."""
    from skelmorph.registration.align import overlap_pairs

    rng = np.random.default_rng(3)
    near = np.abs(rng.normal(0.0, 1.0, 700))
    for d in (np.concatenate([near, rng.uniform(20.0, 40.0, 300)]), near):
        n = len(d)
        s = np.sort(d)
        cost = [np.sqrt(np.mean(s[:m] ** 2)) / (m / n) ** 3 if m >= 0.4 * n else np.inf
                for m in range(1, n + 1)]
        m = int(np.argmin(cost)) + 1
        keep = overlap_pairs(d)
        assert keep.sum() == m and np.all(d[keep] <= s[m - 1])
    assert overlap_pairs(np.concatenate([near, rng.uniform(20.0, 40.0, 300)])).sum() <= 700
    assert overlap_pairs(near).mean() > 0.9


def test_a_template_without_the_pelvis_starts_at_its_size(lowerlimb):
    """JIA_MRI's bones without the pelvis onto ICL_MRI's with it, the rigid start alone:
    with each ICP direction trimmed to its own overlap the start's scale is within 3 % of
    the bones' true size ratio (sqrt of their areas' ratio; measured 1.164 vs 1.153) and the
    femur's centroid within 30 mm (22 mm); the pooled 90 % quantile grew it 1.340 x and left
    the femur 107 mm off (the levels then stretched it over the pelvis: the test can fail)."""
    from skelmorph.geometry.mesh import face_areas
    from skelmorph.geometry.rigid import apply
    from skelmorph.registration.align import align_skeleton
    from skelmorph.registration.start import SHIFTS

    a, b = "JIA_MRI", "ICL_MRI"
    bones = tuple(pair_bones(a, b))
    template = make_template(a, bones).select_bones([n for n in bones if n != "pelvis"])
    s = load_subject(b)
    tv, tf = make_target(b, bones)
    truth_scale = np.sqrt(sum(face_areas(*s.bones[n]).sum() for n in template.bone_names)
                          / face_areas(template.rest, template.faces).sum())
    femur = template.vertex_bone == template.bone_index("femur_r")

    def start(overlap: bool) -> tuple[float, float]:
        al = align_skeleton(template.rest, template.faces, tv, tf, iterations=8,
                            shifts=SHIFTS, overlap=overlap)
        off = apply(al.matrix, template.rest)[femur].mean(0) - s.bones["femur_r"][0].mean(0)
        return float(np.cbrt(np.linalg.det(al.matrix[:3, :3]))), float(np.linalg.norm(off))

    scale, femur_off = start(True)
    assert abs(scale / truth_scale - 1) < 0.03 and femur_off < 30.0, (scale, femur_off)
    scale, femur_off = start(False)
    assert scale / truth_scale - 1 > 0.1 and femur_off > 60.0, (scale, femur_off)
