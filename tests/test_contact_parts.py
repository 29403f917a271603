"""One default for both contact mechanisms (issue 14): each decides from the target where
it applies. The contact rule of the ``clusters`` levels (:func:`contact_vertices`) counts a
joint only when the target joins its two bones into one connected part (a fused target
hides the boundary); the contact refinement after the levels only where the target shows
them as two parts (a segmentation's separate bones: the closest points see the
boundary, and each bone's territory is seen). Checked on real meshes: LHDL_CT's ankle
(separate bones, the talar dome 0.03-0.2 mm under the tibia) and a posed MyoHand fused at
1 mm voxels."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import make_target, make_template
from scipy.spatial import cKDTree

from skelmorph.geometry.closest import TriangleBVH
from skelmorph.registration import load_config
from skelmorph.registration.levels import contact_vertices
from skelmorph.registration.target import surface_target
from skelmorph.verdict import other_bone_contact

ANKLE = ("tibia_r", "talus_r", "calcn_r")


def _bone_parts_reference(corr, template, x):
    """Per bone, by a loop: the most frequent connected part (lowest on ties) of the
    target triangles closest to its vertices, one exact query per bone."""
    bvh = TriangleBVH(corr.target_vertices, corr.target_faces)
    out = []
    for b in range(template.n_bones):
        face = bvh.query(x[template.vertex_bone == b]).face
        values, counts = np.unique(corr.target_parts[corr.target_faces[face, 0]],
                                   return_counts=True)
        out.append(values[np.argmax(counts)])
    return np.array(out)


@pytest.fixture(scope="module")
def ankle(lowerlimb):
    """LHDL_CT's tibia, talus and calcaneus (3k vertices) on its own unlabelled target."""
    template = make_template("LHDL_CT", ANKLE, n_vertices=3000)
    corr = surface_target(template, make_target("LHDL_CT", ANKLE),
                          load_config("lowerlimb")["correspondences"]).correspondences
    return template, corr


def test_separate_bones_lie_on_separate_parts_and_close_no_joint(ankle):
    template, corr = ankle
    x = template.rest
    parts = corr.bone_target_parts(x)
    assert np.array_equal(parts, _bone_parts_reference(corr, template, x))
    assert len(set(parts.tolist())) == len(ANKLE)  # three bones, three parts
    scale = 250.0  # contact_relative 0.04 -> reach capped at 1.5 mm, zone 0.25 -> 62 mm
    without = contact_vertices(template, x, 1.5, 0.25 * scale)
    talus = template.vertex_bone == template.bone_index("talus_r")
    assert without[talus].sum() > 20  # the talar dome is within reach of the tibia
    assert not contact_vertices(template, x, 1.5, 0.25 * scale, parts).any()


def test_a_fused_joint_keeps_its_contact(ankle, lowerlimb):
    """The same ankle with its tibia and talus fused into one part (one triangle bridges
    their closest target vertices): the ankle joint's contact is counted again, the
    subtalar one (talus and calcaneus, still two parts) is not — with the parts, the
    contact set is the one without less exactly the vertices whose bones lie apart."""
    template, _ = ankle
    tv, tf = make_target("LHDL_CT", ANKLE)
    tv, tf = np.asarray(tv, dtype=float), np.asarray(tf)
    plain_corr = surface_target(template, (tv, tf), load_config()["correspondences"]
                                ).correspondences
    tibia_part, talus_part = plain_corr.bone_target_parts(template.rest)[:2]
    own = plain_corr.target_parts
    a, b = np.flatnonzero(own == tibia_part), np.flatnonzero(own == talus_part)
    d, k = cKDTree(plain_corr.target_vertices[b]).query(plain_corr.target_vertices[a])
    i, j = a[np.argmin(d)], b[k[np.argmin(d)]]
    third = plain_corr.target_faces[np.any(plain_corr.target_faces == i, axis=1)][0]
    bridge = [i, j, next(v for v in third if v != i)]
    corr = surface_target(template, (plain_corr.target_vertices, np.vstack(
        [plain_corr.target_faces, bridge])), load_config()["correspondences"]
                          ).correspondences
    x = template.rest
    parts = corr.bone_target_parts(x)
    assert np.array_equal(parts, _bone_parts_reference(corr, template, x))
    assert parts[0] == parts[1] != parts[2]
    gated = contact_vertices(template, x, 1.5, 62.5, parts)
    plain = contact_vertices(template, x, 1.5, 62.5)
    other = other_bone_contact(template, x, 1.5)[2]
    joined = parts[template.vertex_bone] == parts[other]
    assert gated.sum() > 20 and (plain & ~joined).sum() > 5  # both kinds occur (31 and 7)
    assert np.array_equal(gated, plain & joined)


def test_on_a_fused_hand_the_gate_removes_only_joints_shown_apart(fused_subject):
    """A posed MyoHand fused at 1 mm voxels (``fused_subject``), at its truth: the contact
    set with the parts is the one without less the vertices whose bones lie apart."""
    s = fused_subject
    t = s.truth  # the template at its truth, frames included (the joints' centres)
    corr = surface_target(t, (s.target_vertices, s.target_faces),
                          load_config()["correspondences"]).correspondences
    x = t.rest
    parts = corr.bone_target_parts(x)
    assert np.array_equal(parts, _bone_parts_reference(corr, t, x))
    gated = contact_vertices(t, x, 1.0, 6.25, parts)  # MyoHand: 0.04, 0.25 x bone scale
    plain = contact_vertices(t, x, 1.0, 6.25)
    joined = parts[t.vertex_bone] == parts[other_bone_contact(t, x, 1.0)[2]]
    assert gated.sum() > 10 and (plain & ~joined).any()  # both kinds occur (14 and 4)
    assert np.array_equal(gated, plain & joined)


def test_one_default_for_both_contact_mechanisms():
    """The preset ``lowerlimb`` sets neither mechanism: it takes the defaults."""
    default, preset = load_config()["schedule"], load_config("lowerlimb")["schedule"]
    for key in ("contact_relative", "contact_zone_relative", "contact_refine"):
        assert preset[key] == default[key], key
    assert default["contact_relative"] > 0 and default["contact_refine"] is True


@pytest.mark.slow
def test_on_a_fused_hand_the_refinement_leaves_fused_contacts_alone(small_hand):
    """Draw 5 of the hand-posed benchmark (seed 105, a development draw), default schedule
    without the refinement and without the exclusive target points (the result this was
    measured on; with them the draw's worst bone is already 30 % and refining everywhere
    adds 4 points): refined at every contact, as the preset ``lowerlimb`` did on
    main, a bone ends far more mislabelled (measured 6 -> 20 %: on a fused target the
    territories are the result's own guess); refined only where the target shows the two
    bones apart (``register``'s test), no bone gets more than one point worse."""
    from skelmorph.metrics import mislabelled_share
    from skelmorph.registration import register
    from skelmorph.simulate import synthetic_subject
    from skelmorph.verdict import match_tolerance

    s = synthetic_subject(small_hand, seed=105, pose="within", voxel_mm=1.0,
                          target_vertices=8000)
    target, truth = (s.target_vertices, s.target_faces), s.truth_bones()
    cfg = load_config({"schedule": {"contact_refine": False}})
    for level in cfg["levels"]:
        level["exclusive"] = False
    x = register(small_hand, target, cfg).positions
    corr = surface_target(small_hand, target, load_config()["correspondences"]
                          ).correspondences
    tol = match_tolerance(corr.target_vertices, corr.target_faces)
    dist, _, other = other_bone_contact(small_hand, x, tol)
    part = corr.bone_target_parts(x)
    every = dist <= tol
    apart = every & (part[small_hand.vertex_bone] != part[other])
    before = mislabelled_share(x, small_hand, truth)
    everywhere = mislabelled_share(corr.contact_refined(x, every, tol)[0], small_hand, truth)
    gated = mislabelled_share(corr.contact_refined(x, apart, tol)[0], small_hand, truth)
    assert max(everywhere.values()) > max(before.values()) + 0.05, (before, everywhere)
    for bone, share in gated.items():
        assert share <= before[bone] + 0.01, (bone, before[bone], share)
