"""Accuracy metrics against brute-force references and known answers (real meshes)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skelmorph.geometry.closest import closest_points_reference
from skelmorph.metrics import (
    axis_angle_error,
    frame_errors,
    joint_angle_errors,
    mislabelled_share,
    per_bone_surface_metrics,
    sample_surface,
    summarise,
    surface_distances,
    symmetric_surface_distance,
    vertex_error_summary,
    vertex_errors,
)
from skelmorph.model import Template, TemplateError


@pytest.fixture(scope="module")
def bones():
    """Three real MyoHand bones, decimated to keep brute-force references quick."""
    datasets = pytest.importorskip("skelmorph.datasets")
    from skelmorph.simulate import decimate_closed

    try:
        hand = datasets.myohand()
    except TemplateError as exc:
        pytest.skip(str(exc))
    out = []
    for name in ("capitate_r", "lunate_r", "3mc_r"):
        v, f = decimate_closed(*hand.bone_mesh(name), 600)
        out.append((name, v, f))
    return out


@pytest.fixture(scope="module")
def template(bones) -> Template:
    return Template.from_bones(bones)


def test_surface_distances_match_brute_force(bones):
    _, v, f = bones[0]
    rng = np.random.default_rng(1)
    pts = v.mean(0) + rng.normal(scale=np.ptp(v, axis=0), size=(800, 3))
    ref = closest_points_reference(pts, v, f).distance
    assert np.allclose(surface_distances(pts, v, f), ref, atol=1e-9)


def test_symmetric_distance_matches_brute_force_reference(bones):
    (_, va, fa), (_, vb, fb) = bones[0], bones[1]
    vb = vb + (va.mean(0) - vb.mean(0))  # overlapping, different shapes
    r = symmetric_surface_distance(va, fa, vb, fb, n_samples=1500, seed=4)
    sa = sample_surface(va, fa, 1500, 4)
    sb = sample_surface(vb, fb, 1500, 5)
    d_ab = closest_points_reference(sa, vb, fb).distance
    d_ba = closest_points_reference(sb, va, fa).distance
    assert r["a_to_b_mean"] == pytest.approx(d_ab.mean(), abs=1e-9)
    assert r["b_to_a_mean"] == pytest.approx(d_ba.mean(), abs=1e-9)
    assert r["mean"] == pytest.approx(0.5 * (d_ab.mean() + d_ba.mean()), abs=1e-9)
    pooled = np.concatenate([d_ab, d_ba])
    assert r["p95"] == pytest.approx(np.percentile(pooled, 95), abs=1e-9)
    assert r["max"] == pytest.approx(pooled.max(), abs=1e-9)
    assert r["mean"] > 0.3  # two different bones


def test_identical_meshes_give_zero(bones):
    _, v, f = bones[2]
    r = symmetric_surface_distance(v, f, v.copy(), f.copy())
    assert r["mean"] < 1e-9 and r["max"] < 1e-9


def test_plane_patch_offset_gives_d():
    # a patch of a plane, tilted, and its copy moved by d along the normal
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.linspace(0, 40, 9), np.linspace(0, 30, 7), indexing="ij"), -1)
    p2 = g.reshape(-1, 2)
    i, j = np.meshgrid(np.arange(8), np.arange(6), indexing="ij")
    k = (i * 7 + j).ravel()
    F = np.concatenate([np.stack([k, k + 7, k + 1], 1), np.stack([k + 1, k + 7, k + 8], 1)])
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    V = np.c_[p2, np.zeros(len(p2))] @ R.T
    n = R[:, 2]
    d = 1.7
    r = symmetric_surface_distance(V, F, V + d * n, F, n_samples=2000)
    assert r["mean"] == pytest.approx(d, abs=1e-9)
    assert r["p95"] == pytest.approx(d, abs=1e-9)
    assert r["max"] == pytest.approx(d, abs=1e-9)


def test_convex_hull_offset_gives_d(bones):
    import trimesh

    _, v, _ = bones[0]
    hull = trimesh.Trimesh(v, process=False).convex_hull
    centre = hull.centroid
    # a sphere from the hull: project its vertices on a sphere, then a larger sphere
    dirs = hull.vertices - centre
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radius, d = 8.0, 0.6
    inner = centre + radius * dirs
    outer = centre + (radius + d) * dirs
    r = symmetric_surface_distance(inner, hull.faces, outer, hull.faces, n_samples=3000)
    # flat facets of a sphere lie slightly inside it: the distance is d up to the sag
    edge = np.linalg.norm(inner[hull.edges[:, 0]] - inner[hull.edges[:, 1]], axis=1).max()
    sag = edge**2 / (8 * radius)
    assert abs(r["mean"] - d) < sag + 1e-6


def test_per_bone_metrics_and_mislabelled_share(bones, template):
    truth = {name: (v, f) for name, v, f in bones}
    rows = per_bone_surface_metrics(template.rest, template, truth, n_samples=1000)
    assert [r["bone"] for r in rows] == [b[0] for b in bones]
    assert all(r["mean"] < 1e-9 and r["mislabelled"] == 0.0 for r in rows)
    # swap the labels of two bones in the truth: every vertex of both is now mislabelled
    (na, va, fa), (nb, vb, fb) = bones[0], bones[1]
    swapped = dict(truth)
    swapped[na], swapped[nb] = (vb, fb), (va, fa)
    rows = per_bone_surface_metrics(template.rest, template, swapped, n_samples=1000)
    by = {r["bone"]: r for r in rows}
    assert by[na]["mislabelled"] > 0.95 and by[nb]["mislabelled"] > 0.95
    assert by[bones[2][0]]["mislabelled"] == 0.0
    assert by[na]["mean"] > 1.0
    s = summarise(rows)
    assert s["mean"] == pytest.approx(np.mean([r["mean"] for r in rows]))
    assert s["p95_worst"] == max(r["p95"] for r in rows)
    assert s["mislabelled_worst"] == max(r["mislabelled"] for r in rows)


def test_mislabelled_share_matches_brute_force(bones, template):
    truth = {name: (v, f) for name, v, f in bones}
    rng = np.random.default_rng(3)
    # move the registered bones towards each other so that some vertices cross over
    centre = template.rest.mean(0)
    pos = template.rest + 0.5 * (centre - template.rest) + rng.normal(scale=0.5,
                                                                     size=template.rest.shape)
    share = mislabelled_share(pos, template, truth)
    d = np.stack([closest_points_reference(pos, v, f).distance for _, v, f in bones], axis=1)
    nearest = d.argmin(axis=1)
    for b, (name, _, _) in enumerate(bones):
        vid = template.vertex_bone == b
        assert share[name] == pytest.approx(np.mean(nearest[vid] != b), abs=1e-12)
    assert any(0 < s < 1 for s in share.values())  # a partial case, not all-or-nothing


def test_vertex_errors_known_offsets(template):
    shift = np.array([0.5, 1.0, 2.0])[template.vertex_bone]
    direction = np.array([0.0, 0.6, 0.8])
    rows = vertex_errors(template.rest + shift[:, None] * direction, template.rest,
                         template.vertex_bone, template.bone_names)
    for b, row in enumerate(rows):
        d = [0.5, 1.0, 2.0][b]
        assert row["mean"] == pytest.approx(d) and row["max"] == pytest.approx(d)
        assert row["p95"] == pytest.approx(d) and row["n"] == np.sum(template.vertex_bone == b)
    s = summarise(rows)
    assert s["max_worst"] == pytest.approx(2.0) and s["mean"] == pytest.approx(3.5 / 3)
    all_rows = vertex_error_summary(template.rest + shift[:, None] * direction, template.rest)
    assert all_rows["max"] == pytest.approx(2.0)
    with pytest.raises(TemplateError):
        vertex_errors(template.rest[:5], template.rest, template.vertex_bone, template.bone_names)


def test_frame_axis_and_joint_angle_errors():
    rng = np.random.default_rng(7)
    A = np.eye(4)
    A[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    A[:3, 3] = rng.normal(size=3) * 10
    delta = Rotation.from_rotvec(np.radians(12.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    B = A.copy()
    B[:3, :3] = A[:3, :3] @ delta
    B[:3, 3] += [3.0, 4.0, 0.0]
    dist, ang = frame_errors(A, B)
    assert dist == pytest.approx(5.0) and ang == pytest.approx(12.0)
    d2, a2 = frame_errors(np.stack([A, A]), np.stack([A, B]))
    assert np.allclose(d2, [0, 5]) and np.allclose(a2, [0, 12], atol=1e-6)
    x = np.array([1.0, 0, 0])
    y30 = np.array([np.cos(np.radians(30)), np.sin(np.radians(30)), 0])
    assert axis_angle_error(x, y30) == pytest.approx(30.0)
    assert axis_angle_error(x, -x) == pytest.approx(0.0)
    assert axis_angle_error(x, -x, sign_insensitive=False) == pytest.approx(180.0)
    assert axis_angle_error(x, -y30) == pytest.approx(30.0)
    r = rng.normal(size=(5, 3))
    u = r / np.linalg.norm(r, axis=1, keepdims=True)
    e = joint_angle_errors(r, r + np.radians(7.0) * u)
    assert np.allclose(e, 7.0, atol=1e-6)
    # about a different axis: the angle of R(a)^T R(b), checked with scipy
    b = rng.normal(size=(5, 3))
    ref = (Rotation.from_rotvec(r).inv() * Rotation.from_rotvec(b)).magnitude()
    assert np.allclose(joint_angle_errors(r, b), np.degrees(ref))
    # near pi the angle is still exact
    assert joint_angle_errors(np.zeros((1, 3)), [[0, 0, np.pi - 1e-9]])[0] == pytest.approx(
        180.0, abs=1e-6)


def test_joint_angle_summary_scores_against_the_nearest_valid_pose():
    """A result exactly at the truth scores 0; a truth beyond the limits is scored against
    its projection, so the valid result that sits on the limit scores 0 too; welds apart."""
    from skelmorph import datasets
    from skelmorph.limits import active_axes, joint_arrays, limit_value, project_rotations
    from skelmorph.metrics import joint_angle_summary
    from skelmorph.simulate import random_joint_rotvecs
    from skelmorph.skeleton import forward_kinematics, posed_template

    hand = datasets.decimate(datasets.myohand(), 2500)
    rng = np.random.default_rng(4)
    beyond = random_joint_rotvecs(hand, rng, "beyond")
    ang = joint_arrays(hand).angles
    active = active_axes(hand).any(axis=1)
    assert np.all(limit_value(beyond[active], ang[active]) > 1.0 - 1e-9)
    on_limit = project_rotations(beyond, ang)
    result = posed_template(hand, forward_kinematics(hand, on_limit))
    ja = joint_angle_summary(result, beyond)
    assert ja["active_median_deg"] < 1e-6 and ja["active_max_deg"] < 1e-6
    assert ja["fixed_max_deg"] < 1e-6
    # every moving joint turned 5 deg further about its first active axis: errors of 5 deg
    off = on_limit.copy()
    turn = np.radians(5.0) * np.eye(3)[np.argmax(active_axes(hand)[active], 1)]
    off[active] = (Rotation.from_rotvec(on_limit[active]) * Rotation.from_rotvec(turn)
                   ).as_rotvec()
    ja = joint_angle_summary(posed_template(hand, forward_kinematics(hand, off)), beyond)
    np.testing.assert_allclose(ja["errors_deg"][active], 5.0, atol=1e-6)
    assert ja["active_median_deg"] == pytest.approx(5.0) and ja["fixed_max_deg"] < 1e-6
    assert ja["errors_deg"].shape == (len(hand.joints),)
