"""Synthetic subjects from the real MyoHand meshes: determinism, ground truth, fusion."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skelmorph.frames import with_positions
from skelmorph.geometry.closest import closest_points_reference
from skelmorph.geometry.rigid import kabsch
from skelmorph.model import Template, TemplateError
from skelmorph.simulate import (
    fuse_surfaces,
    make_manifold,
    random_joint_rotvecs,
    synthetic_subject,
    taubin_smooth,
    voxelize,
)
from skelmorph.simulate.subject import _face_components, _open_edge_count, fill_cavities

datasets = pytest.importorskip("skelmorph.datasets")


@pytest.fixture(scope="module")
def hand() -> Template:
    try:
        return datasets.myohand()
    except TemplateError as exc:  # myo-sim missing
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def subject(hand):
    return synthetic_subject(hand, seed=3)


def _bone(hand: Template, name: str):
    return hand.bone_mesh(name)


def _winding_inside(points, vertices, faces, chunk=2000):
    """Reference inside test: generalised winding number (sum of solid angles / 4 pi)."""
    out = np.empty(len(points), dtype=bool)
    tri = vertices[faces]
    for lo in range(0, len(points), chunk):
        p = points[lo:lo + chunk, None, None, :]
        r = tri[None] - p  # (k, F, 3, 3)
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.einsum("kfj,kfj->kf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("kfj,kfj->kf", a, b) * lc
               + np.einsum("kfj,kfj->kf", b, c) * la + np.einsum("kfj,kfj->kf", c, a) * lb)
        w = 2 * np.arctan2(num, den).sum(axis=1) / (4 * np.pi)
        out[lo:lo + chunk] = w > 0.5
    return out


# ------------------------------------------------------------------------------ imaging kernels
def test_voxelize_matches_winding_number_reference(hand):
    from skelmorph.simulate import decimate_closed

    v, f = decimate_closed(*_bone(hand, "capitate_r"), 400)  # a real, closed, coarse bone
    assert _open_edge_count(f) == 0
    occ, origin = voxelize([(v, f)], 1.0)
    idx = np.argwhere(np.ones(occ.shape, dtype=bool))
    centres = origin + 1.0 * idx
    ref = _winding_inside(centres, v, f).reshape(occ.shape)
    assert ref.sum() > 500  # the bone is a few thousand mm^3
    assert np.array_equal(occ, ref)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fill_cavities_matches_scipy(seed):
    """One labelling pass fills exactly what scipy's iterated dilation fills: random
    blobs with cavities, tunnels to the border and regions touching every face."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    occ = ndimage.gaussian_filter(rng.random((23, 31, 17)), 1.5) > 0.5
    occ[3:12, 3:12, 3:12] = True
    occ[5:9, 5:9, 5:9] = False  # a closed cavity
    occ[0, 10:14, 2:5] = False  # open to the border
    np.testing.assert_array_equal(fill_cavities(occ), ndimage.binary_fill_holes(occ))
    assert fill_cavities(occ)[6, 6, 6]


def test_voxelize_union_does_not_cancel_overlaps(hand):
    v, f = _bone(hand, "lunate_r")
    alone, _ = voxelize([(v, f)], 1.0)
    both, _ = voxelize([(v, f), (v + [2.0, 0, 0], f)], 1.0)
    assert both.sum() > alone.sum()  # an overlap counted twice would be outside
    with pytest.raises(TemplateError, match="voxel_mm"):
        voxelize([(v, f)], -1.0)


def test_fuse_surfaces_merges_touching_bones_only(hand):
    v, f = _bone(hand, "capitate_r")
    width = np.ptp(v, axis=0)
    touching = [(v, f), (v + [0.8 * width[0], 0, 0], f)]
    apart = [(v, f), (v + [3.0 * width[0], 0, 0], f)]
    fused = {}
    for key, meshes, expected in (("touching", touching, 1), ("apart", apart, 2)):
        tv, tf = fuse_surfaces(meshes, 0.75, target_vertices=3000)
        assert _open_edge_count(tf) == 0
        assert _face_components(len(tv), tf)[0] == expected
        fused[key] = (tv, tf)
    # deterministic, and close to the input surface (union of the two apart copies)
    tv, tf = fused["apart"]
    tv2, tf2 = fuse_surfaces(apart, 0.75, target_vertices=3000)
    assert np.array_equal(tv, tv2) and np.array_equal(tf, tf2)
    union_v = np.concatenate([m[0] for m in apart])
    union_f = np.concatenate([apart[0][1], apart[1][1] + len(v)])
    d = closest_points_reference(tv[::5], union_v, union_f).distance
    assert d.mean() < 0.75 * 0.5 and d.max() < 2 * 0.75


def test_make_manifold_unzips_pinched_edge():
    # two closed tetrahedra sharing the edge (0, 1): that edge is used by four triangles
    V = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0.5], [0, 1, 0.5], [-1, 0, 0.5], [0, -1, 0.5]],
                 float)

    def tetra(a, b, c, d):  # outward-oriented faces of tetrahedron (a, b, c, d)
        F = np.array([[a, b, c], [a, c, d], [a, d, b], [b, d, c]])
        P = V[F]
        n = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
        centre = V[[a, b, c, d]].mean(axis=0)
        flip = np.einsum("ij,ij->i", n, P[:, 0] - centre) < 0
        F[flip] = F[flip][:, ::-1]
        return F

    F = np.concatenate([tetra(0, 1, 2, 3), tetra(0, 1, 4, 5)])
    assert _open_edge_count(F) == 1
    V2, F2 = make_manifold(V, F)
    assert _open_edge_count(F2) == 0
    assert len(V2) == len(V) + 2  # both ends of the pinched edge duplicated
    assert np.allclose(V2[F2], V[F])  # geometry unchanged
    # a manifold input comes back unchanged
    V3, F3 = make_manifold(V, tetra(0, 1, 2, 3))
    assert len(V3) == 4 and _open_edge_count(F3) == 0


def test_taubin_reduces_noise_keeps_size(hand):
    v, f = _bone(hand, "lunate_r")
    rng = np.random.default_rng(0)
    noisy = v + rng.normal(scale=0.2, size=v.shape)
    smooth = taubin_smooth(noisy, f, 10)
    err_noisy = np.linalg.norm(noisy - v, axis=1).mean()
    err_smooth = np.linalg.norm(smooth - v, axis=1).mean()
    assert err_smooth < 0.7 * err_noisy
    assert abs(np.ptp(smooth, axis=0).max() / np.ptp(v, axis=0).max() - 1) < 0.03


# ------------------------------------------------------------------------------ subjects
def test_pose_sampling_respects_limits(hand):
    from skelmorph.limits import limit_value

    rng = np.random.default_rng(0)
    for mode, (lo, hi) in (("within", (0, 1)), ("near", (0.8, 1)), ("beyond", (1, 1.2))):
        r = random_joint_rotvecs(hand, rng, mode)
        for j, joint in enumerate(hand.joints):
            if all(d is None for d in joint.dofs):
                assert np.all(r[j] == 0)
                continue
            f = limit_value(r[j], joint.limits)
            assert lo**2 - 1e-9 <= f <= hi**2 + 1e-9, (mode, joint.name, f)
            # rotation only about the joint's DoF axes
            for k, d in enumerate(joint.dofs):
                if d is None:
                    assert r[j, k] == 0
    with pytest.raises(TemplateError, match="pose"):
        random_joint_rotvecs(hand, rng, "sideways")


def test_subject_is_deterministic_by_seed(hand):
    a = synthetic_subject(hand, seed=5, fuse=False)
    b = synthetic_subject(hand, seed=5, fuse=False)
    c = synthetic_subject(hand, seed=6, fuse=False)
    assert np.array_equal(a.truth_positions, b.truth_positions)
    assert np.array_equal(a.target_vertices, b.target_vertices)
    assert np.array_equal(a.joint_rotvecs, b.joint_rotvecs)
    assert not np.allclose(a.truth_positions, c.truth_positions)


def test_identity_settings_give_the_template(hand):
    s = synthetic_subject(hand, pose=np.zeros((len(hand.joints), 3)), scale_range=(1, 1),
                          smooth_amplitude_mm=0.0, fuse=False, noise_mm=0.0)
    assert np.allclose(s.truth_positions, hand.rest, atol=1e-9)
    assert np.allclose(s.target_vertices, hand.rest, atol=1e-9)
    for name, fr in hand.frames.items():
        assert np.allclose(s.truth.frames[name].matrix, fr.matrix, atol=1e-9)
    with pytest.raises(TemplateError, match="pose must be"):
        synthetic_subject(hand, pose=np.zeros((3, 3)), fuse=False)


def test_truth_is_morphed_then_posed_template(hand, subject):
    from skelmorph.skeleton import forward_kinematics, posed_positions

    morphed = with_positions(hand, subject.params["morphed_rest"], joints_together=True)
    T = forward_kinematics(morphed, subject.joint_rotvecs)
    assert np.allclose(subject.bone_transforms, T)
    assert np.allclose(subject.truth_positions, posed_positions(morphed, T))
    assert np.array_equal(subject.truth.rest, subject.truth_positions)
    for name, fr in morphed.frames.items():
        assert np.allclose(subject.truth.frames[name].matrix, T[hand.bone_index(fr.bone)]
                           @ fr.matrix)
    # each truth bone is a rigid motion of its morphed bone, but not of the template bone
    # (the morphology really changed its shape)
    shape_change = []
    for b in range(hand.n_bones):
        vid = hand.vertex_bone == b
        R = kabsch(morphed.rest[vid], subject.truth_positions[vid])
        moved = morphed.rest[vid] @ R[:3, :3].T + R[:3, 3]
        assert np.abs(moved - subject.truth_positions[vid]).max() < 1e-6
        R0 = kabsch(hand.rest[vid], subject.truth_positions[vid])
        moved0 = hand.rest[vid] @ R0[:3, :3].T + R0[:3, 3]
        shape_change.append(np.linalg.norm(moved0 - subject.truth_positions[vid], axis=1).mean())
    assert np.median(shape_change) > 0.3
    # ... and that change of shape has no rigid part per bone beyond the skeleton's
    # scaling: the bumps turn no bone, so every bone rotation is pose
    p = subject.params
    A = p["scale_axes"].T @ np.diag(p["scales"]) @ p["scale_axes"]
    scaled = (hand.rest - p["scale_centre"]) @ A.T + p["scale_centre"]
    masses = hand.vertex_masses()
    for b in range(hand.n_bones):
        vid = hand.vertex_bone == b
        np.testing.assert_allclose(kabsch(scaled[vid], morphed.rest[vid], masses[vid]),
                                   np.eye(4), atol=1e-9)
    # the morphology alone leaves every joint at its rest state (a joint's two frames are
    # carried together through the shape change), so only the pose moves the joints
    from skelmorph.skeleton import joint_state

    s0, r0 = joint_state(morphed, np.tile(np.eye(4), (hand.n_bones, 1, 1)))
    s_rest, r_rest = joint_state(hand, np.tile(np.eye(4), (hand.n_bones, 1, 1)))
    assert np.abs(s0 - s_rest).max() < 1e-9 and np.abs(r0 - r_rest).max() < 1e-9
    for b in range(hand.n_bones):
        vid = hand.vertex_bone == b
        fit = kabsch(hand.rest[vid], subject.truth_positions[vid], masses[vid])
        assert np.allclose(subject.template_transforms[b], fit, atol=1e-9)
    shifts, rotvecs = subject.truth_joint_state()
    from skelmorph.geometry.rigid import invert

    for j, joint in enumerate(hand.joints):
        J = invert(subject.truth.frames[joint.parent_frame].matrix) @ subject.truth.frames[
            joint.child_frame].matrix
        assert np.allclose(shifts[j], J[:3, 3], atol=1e-9)
        R = Rotation.from_rotvec(rotvecs[j]).as_matrix()
        assert np.allclose(R, J[:3, :3], atol=1e-9)


def test_fused_target_is_closed_close_and_merged(hand, subject):
    from skelmorph.metrics import symmetric_surface_distance

    tv, tf = subject.target_vertices, subject.target_faces
    assert 15_000 <= len(tv) <= 25_000
    assert _open_edge_count(tf) == 0  # watertight 2-manifold
    n_components = _face_components(len(tv), tf)[0]
    assert n_components < hand.n_bones  # touching bones (carpals) fused
    d = symmetric_surface_distance(tv, tf, subject.truth.rest, subject.truth.faces,
                                   n_samples=3000)
    voxel = subject.params["voxel_mm"]
    assert d["mean"] < 0.5 * voxel and d["p95"] < voxel
    assert subject.params["timings"]["total_s"] > 0
