"""Generalised winding numbers (skelmorph.geometry.mesh.winding_numbers) against a
triangle-by-triangle loop and trimesh's ray test, on a real bone; and the verdict's inside
test built on them (skelmorph.verdict.other_bone_contact with ``deep``): a bone engulfed
by a neighbour deeper than the contact reach counts as overlapping it (issue 14: a femur
grown 1.5 x swallowed a patella that then showed no overlap at all)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from helpers import load_subject, make_target, make_template

from skelmorph.geometry.mesh import winding_numbers
from skelmorph.verdict import assess, other_bone_contact

SUBJECT = "LHDL_CT"


def _solid_angle_loop(vertices, faces, p):
    """Slow reference: each triangle's solid angle (Van Oosterom & Strackee) in a loop."""
    total = 0.0
    for f in faces:
        a, b, c = (np.asarray(vertices[i], dtype=float) - p for i in f)
        la, lb, lc = (math.sqrt(float(v @ v)) for v in (a, b, c))
        num = float(a @ np.cross(b, c))
        den = la * lb * lc + float(a @ b) * lc + float(b @ c) * la + float(c @ a) * lb
        total += 2.0 * math.atan2(num, den)
    return abs(total) / (4.0 * math.pi)


@pytest.fixture(scope="module")
def talus(lowerlimb):
    v, f = load_subject(SUBJECT).bones["talus_r"]
    mesh = trimesh.Trimesh(v, f, process=False)
    mesh = mesh.simplify_quadric_decimation(face_count=600) if len(f) > 600 else mesh
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def test_winding_numbers_match_the_loop_and_trimesh(talus):
    v, f = talus
    rng = np.random.default_rng(0)
    lo, hi = v.min(axis=0) - 5.0, v.max(axis=0) + 5.0
    points = rng.uniform(lo, hi, size=(60, 3))
    w = winding_numbers(v, f, points, chunk_elements=5000)  # several chunks
    ref = np.array([_solid_angle_loop(v, f, p) for p in points])
    np.testing.assert_allclose(w, ref, atol=1e-9)
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight  # the decimated real talus is closed: ray parity is defined
    inside = mesh.contains(points)
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(w > 0.5, inside)


@pytest.fixture(scope="module")
def engulfed_patella(lowerlimb):
    """(template femur + patella + tibia, target = the true bones, positions: the patella
    shrunk to 0.4 and put at the centroid of the femur's distal 90 mm, inside it)."""
    bones = ("femur_r", "tibia_r", "patella_r")
    template = make_template(SUBJECT, bones, n_vertices=3000)
    tv, tf = make_target(SUBJECT, bones)
    x = template.rest.copy()
    vb = template.vertex_bone
    femur, patella = (vb == template.bone_index(b) for b in ("femur_r", "patella_r"))
    f = x[femur]
    axis = np.linalg.svd(f - f.mean(axis=0), full_matrices=False)[2][0]
    if (x[patella].mean(axis=0) - f.mean(axis=0)) @ axis < 0:
        axis = -axis
    s = (f - f.mean(axis=0)) @ axis
    distal = f[s > s.max() - 90.0].mean(axis=0)
    p = x[patella]
    x[patella] = distal + 0.4 * (p - p.mean(axis=0))
    return template, (tv, tf), x


def test_an_engulfed_bone_overlaps_its_host(engulfed_patella):
    template, (tv, tf), x = engulfed_patella
    pat = template.vertex_bone == template.bone_index("patella_r")
    fem = template.bone_index("femur_r")
    reach = 1.5
    dist, depth, other = other_bone_contact(template, x, reach)
    shallow = ((dist < 0.5) | (depth > 0.5))[pat].mean()
    dist, depth, other = other_bone_contact(template, x, reach, deep=True)
    deep = ((dist < 0.5) | (depth > 0.5))[pat]
    assert shallow < 0.25 < 0.9 < deep.mean(), (shallow, deep.mean())
    assert np.all(other[pat][deep] == fem)
    assert depth[pat].max() > 3.0 * reach
    v = assess(template, x, tv, tf)
    patella = next(b for b in v.bones if b.bone == "patella_r")
    assert "overlap" in patella.flagged_checks and patella.overlaps == "femur_r", patella
    assert patella.status == "failed"
    # and nothing of it on the true bones
    assert assess(template, template.rest, tv, tf).status == "ok"
