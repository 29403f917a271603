"""Bones that nearly touch (issue 14): the contact refinement after the levels
(:meth:`skelmorph.correspond.surface.SurfaceCorrespondences.contact_refined`,
``[schedule] contact_refine``) on real ankles, where LHDL_CT's talar dome lies 0.03-0.2 mm
under its tibial plafond."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import load_subject, make_target, make_template

from skelmorph.geometry.closest import TriangleBVH, point_triangle_closest
from skelmorph.geometry.mesh import face_and_vertex_normals
from skelmorph.metrics import mislabelled_share, per_bone_surface_metrics
from skelmorph.registration import load_config, register
from skelmorph.registration.target import surface_target
from skelmorph.verdict import match_tolerance, other_bone_contact

ANKLE = ("tibia_r", "talus_r", "calcn_r")


@pytest.fixture(scope="module")
def ankle(lowerlimb):
    """LHDL_CT's tibia, talus and calcaneus: a 3k-vertex template of them with its talus
    pushed 70 % of the way into the gap toward the tibia where they are within 1 mm (within
    the 0.1-0.3 mm surface error of a registration), the unlabelled target, the truth."""
    template = make_template("LHDL_CT", ANKLE, n_vertices=3000)
    s = load_subject("LHDL_CT")
    truth = {n: s.bones[n] for n in ANKLE}
    x = template.rest.copy()
    talus = np.flatnonzero(template.vertex_bone == template.bone_index("talus_r"))
    hit = TriangleBVH(*truth["tibia_r"]).query(x[talus])
    near = talus[hit.distance < 1.0]
    x[near] += 0.7 * (hit.points[hit.distance < 1.0] - x[near])
    return template, x, make_target("LHDL_CT", ANKLE), truth, near


def _refined(template, target, x):
    """``contact_refined`` as ``register`` calls it: vertices within the match tolerance
    of another bone that the target shows on another part, moved at most that far; also
    returns that contact mask."""
    corr = surface_target(template, target, load_config("lowerlimb")["correspondences"]
                          ).correspondences
    tol = match_tolerance(corr.target_vertices, corr.target_faces)
    dist, _, other = other_bone_contact(template, x, tol)
    part = corr.bone_target_parts(x)
    near = (dist <= tol) & (part[template.vertex_bone] != part[other])
    return (*corr.contact_refined(x, near, tol), near)


def test_a_talus_pushed_toward_its_tibia_goes_back_onto_its_own_surface(ankle):
    template, x, target, truth, pushed = ankle
    before = mislabelled_share(x, template, truth)["talus_r"]
    assert before > 0.03, before  # the case: measured 8.9 % of the talus on the tibia
    y, moved, near = _refined(template, target, x)
    after = mislabelled_share(y, template, truth)
    assert after["talus_r"] <= 0.01, after  # measured 0.0 %
    assert after["tibia_r"] <= mislabelled_share(x, template, truth)["tibia_r"]
    # the pushed talus vertices moved, onto the target's talus; unmoved ones stayed put
    assert moved[pushed].mean() > 0.8, moved[pushed].mean()
    assert np.array_equal(y[~moved], x[~moved]) and not moved[~near].any()
    assert TriangleBVH(*truth["talus_r"]).query(y[pushed[moved[pushed]]]).distance.max() < 1e-6
    # and no bone's surface got farther from its truth than the chords of a mesh whose
    # vertices now lie on a convex surface (decimated vertices sit 0.1-0.3 mm outside it):
    # measured talus 0.117 -> 0.124 mm
    for r0, r1 in zip(per_bone_surface_metrics(x, template, truth, n_samples=800),
                      per_bone_surface_metrics(y, template, truth, n_samples=800), strict=True):
        assert r1["mean"] <= r0["mean"] + 0.01, (r0, r1)


def test_a_moved_vertex_goes_to_the_closest_point_of_its_territory(ankle):
    """Against a brute-force reference: every moved vertex is at the closest point, over
    all target triangles with two corners claimed by its bone, and at most ``tol`` away."""
    template, x, target, *_ = ankle
    corr = surface_target(template, target, load_config("lowerlimb")["correspondences"]
                          ).correspondences
    tol = match_tolerance(corr.target_vertices, corr.target_faces)
    y, moved = corr.contact_refined(x, other_bone_contact(template, x, tol)[0] <= tol, tol)
    fnormals, _ = face_and_vertex_normals(x, template.faces)
    owner = corr._owners(TriangleBVH(*target).query(x), TriangleBVH(x, template.faces).query(
        corr.target_vertices), fnormals)[0]
    for i in np.flatnonzero(moved):
        mine = (owner[corr.target_faces] == template.vertex_bone[i]).sum(axis=1) >= 2
        tri = corr.target_vertices[corr.target_faces[mine]]
        d, _ = point_triangle_closest(np.repeat(x[i][None], len(tri), axis=0), tri)
        assert abs(np.linalg.norm(y[i] - x[i]) - d.min()) < 1e-9
        assert d.min() <= tol


@pytest.mark.slow
def test_a_cross_subject_talus_ends_on_its_own_bone(lowerlimb):
    """The failing pair cut down: TLEM2_CT's ankle (3k vertices) onto LHDL_CT's, preset
    ``lowerlimb``. Without the contact refinement the talus ends more than 1 % on the tibia
    (the 12-pair benchmark: 2.9 %); with it, at most 1 %, and no bone more than 0.02 mm
    farther off (measured: talus 0.385 -> 0.397 mm, the chords of a 3k-vertex mesh whose
    contact vertices now lie on the target surface; the tibia within 0.01)."""
    template = make_template("TLEM2_CT", ANKLE, n_vertices=3000)
    s = load_subject("LHDL_CT")
    truth = {n: s.bones[n] for n in ANKLE}
    target = make_target("LHDL_CT", ANKLE)
    rows = {}
    for refine in (False, True):
        cfg = load_config("lowerlimb")
        cfg["schedule"]["contact_refine"] = refine
        res = register(template, target, cfg)
        rows[refine] = {r["bone"]: r for r in per_bone_surface_metrics(
            res.template.rest, template, truth, n_samples=1500)}
    assert rows[False]["talus_r"]["mislabelled"] > 0.01, rows[False]["talus_r"]
    assert max(r["mislabelled"] for r in rows[True].values()) <= 0.01, rows[True]
    for n in ANKLE:
        assert rows[True][n]["mean"] <= rows[False][n]["mean"] + 0.02, (n, rows)
