"""Surface correspondences both ways vs a slow, obviously correct reference."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.correspond.surface import CorrespondenceOptions, SurfaceCorrespondences
from skelmorph.geometry.closest import closest_points_reference


@pytest.fixture(scope="module")
def case():
    t = datasets.decimate(datasets.myohand(), 1500)
    rng = np.random.default_rng(1)
    # Target: the same bones, smoothly displaced (a different surface, same topology).
    target_v = t.rest + 0.8 * np.sin(t.rest / 7.0) + rng.normal(0, 0.05, t.rest.shape)
    return t, target_v, t.faces.copy()


def _reference(positions, faces, target_v, target_f, beta):
    """Forward + backward closest points, blended per vertex, with no rejection."""
    n = len(positions)
    fwd = closest_points_reference(positions, target_v, target_f)
    bwd = closest_points_reference(target_v, positions, faces)
    acc = np.zeros((n, 3))
    wsum = np.zeros(n)
    for k in range(len(target_v)):
        tri = faces[bwd.face[k]]
        for c in range(3):
            acc[tri[c]] += bwd.barycentric[k, c] * (target_v[k] - bwd.points[k])
            wsum[tri[c]] += bwd.barycentric[k, c]
    out = np.empty((n, 3))
    for i in range(n):
        f = fwd.points[i] - positions[i]
        out[i] = (1 - beta) * f + beta * acc[i] / wsum[i] if wsum[i] > 1e-12 else f
    return out


def test_blend_matches_reference(case):
    t, tv, tf = case
    opts = CorrespondenceOptions(blend=0.4, kappa=np.inf, normal_min=-np.inf,
                                 reject_borders=False)
    corr = SurfaceCorrespondences(tv, tf, t.faces, t.vertex_bone, options=opts)
    m = corr(t.rest)
    ref = _reference(t.rest, t.faces, tv, tf, 0.4)
    assert m.valid.all()
    np.testing.assert_allclose(m.displacement, ref, atol=1e-9)
    # A second call (refit + hints) gives the same answer for moved positions.
    moved = t.rest + 0.3
    np.testing.assert_allclose(corr(moved).displacement,
                               _reference(moved, t.faces, tv, tf, 0.4), atol=1e-9)


def test_outlier_rejection(case):
    t, tv, tf = case
    # Flipped target normals: a pair accepted with the right normals (dot >= 0.5) is
    # rejected with flipped ones (dot <= -0.5), and only a few odd pairs pass. (A handful
    # of vertices on folds left by decimation have normals that are pure round-off and
    # do not flip, hence "almost never" rather than "never".)
    m = SurfaceCorrespondences(tv, tf[:, ::-1], t.faces, t.vertex_bone)(t.rest)
    m0 = SurfaceCorrespondences(tv, tf, t.faces, t.vertex_bone)(t.rest)
    assert m0.forward_valid.mean() > 0.8 and m0.backward_valid.mean() > 0.8
    assert (m.forward_valid & m0.forward_valid).mean() < 0.005
    assert (m.backward_valid & m0.backward_valid).mean() < 0.005
    assert m.forward_valid.mean() < 0.05 and m.backward_valid.mean() < 0.05
    # A far-away speck is rejected by the distance statistic.
    speck = tv[:3] + 500.0
    v2 = np.concatenate([tv, speck])
    f2 = np.concatenate([tf, [[len(tv), len(tv) + 1, len(tv) + 2]]])
    m2 = SurfaceCorrespondences(v2, f2, t.faces, t.vertex_bone,
                                options=CorrespondenceOptions(normal_min=-np.inf))(t.rest)
    assert not m2.backward_valid[-3:].any()
    # Labels: target labelled with the next bone everywhere -> pairs are rejected, except
    # where a vertex's closest target point really lies on the next bone (touching bones).
    wrong = (t.vertex_bone + 1) % t.n_bones
    m3 = SurfaceCorrespondences(tv, tf, t.faces, t.vertex_bone, target_labels=wrong)(t.rest)
    assert m3.forward_valid.mean() < 0.05
    right = SurfaceCorrespondences(tv, tf, t.faces, t.vertex_bone,
                                   target_labels=t.vertex_bone)(t.rest)
    # The right labels reject almost nothing beyond the geometric tests.
    assert right.forward_valid.mean() > m0.forward_valid.mean() - 0.01


# ------------------------------------------------------------------ fast path vs numpy
@pytest.fixture(scope="module")
def subject_case():
    """MyoHand decimated, a posed synthetic subject, and a path of template positions
    from the rest shape to the subject's truth (so hints and refits change every call)."""
    from skelmorph.simulate import synthetic_subject
    from skelmorph.simulate.subject import random_joint_rotvecs

    t = datasets.decimate(datasets.myohand(), 2500)
    rng = np.random.default_rng(0)
    sub = synthetic_subject(t, seed=0, pose=0.3 * random_joint_rotvecs(t, rng),
                            target_vertices=6000, voxel_mm=1.0)
    path = [t.rest + a * (sub.truth_positions - t.rest) for a in (0.0, 0.4, 0.7, 0.9, 1.0)]
    return t, sub, path


def _target_labels(t, sub):
    """Bone of the nearest truth vertex per target vertex; every 7th unknown (-1)."""
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(sub.truth_positions).query(sub.target_vertices)
    labels = t.vertex_bone[nearest].astype(np.int64)
    labels[::7] = -1
    return labels


def _ties(hit_normals, other_normals, normal_min):
    """Where the two normals' dot product equals ``normal_min`` to round-off."""
    dot = np.einsum("ij,ij->i", hit_normals, other_normals)
    return np.abs(dot - normal_min) <= 1e-12


def _assert_ties(corr, positions, f_bad, b_bad):
    """Forward vertices ``f_bad`` / backward target vertices ``b_bad`` whose masks differ
    between the two paths must be ties of the normal test (dot = normal_min to round-off)."""
    from skelmorph.geometry.mesh import face_normals, vertex_normals

    o = corr.options
    hit_f = corr.target_bvh.query(positions[f_bad]).face
    vn = vertex_normals(positions, corr.template_faces)[f_bad]
    assert _ties(vn, corr.target_face_normals[hit_f], o.normal_min).all()
    hit_b = corr._template_bvh.query(corr.target_vertices[b_bad]).face
    tn = face_normals(positions, corr.template_faces[hit_b])
    assert _ties(corr.target_vertex_normals[b_bad], tn, o.normal_min).all()
    return hit_b


def _assert_same(corr, positions, fm, rm):
    """Masks equal (up to normal-test ties), displacements to 1e-9 mm elsewhere."""
    np.testing.assert_array_equal(fm.forward_distance, rm.forward_distance)
    np.testing.assert_array_equal(fm.backward_distance, rm.backward_distance)
    f_bad = np.flatnonzero(fm.forward_valid != rm.forward_valid)
    b_bad = np.flatnonzero(fm.backward_valid != rm.backward_valid)
    hit_b = _assert_ties(corr, positions, f_bad, b_bad)
    touched = np.zeros(len(positions), dtype=bool)
    touched[f_bad] = True
    touched[corr.template_faces[hit_b].ravel()] = True  # a backward tie moves 3 corners
    keep = ~touched
    np.testing.assert_array_equal(fm.valid[keep], rm.valid[keep])
    np.testing.assert_allclose(fm.displacement[keep], rm.displacement[keep], rtol=0, atol=1e-9)
    assert keep.mean() > 0.99


@pytest.mark.parametrize("kind", ["plain", "labelled", "holes"])
@pytest.mark.parametrize("bone_aware", [False, True, "exclusive"])
def test_fast_path_matches_numpy_reference(subject_case, kind, bone_aware):
    """Fast kernels vs the numpy reference over a registration-like path of positions:
    an unlabelled target, a labelled one (with unknowns), and both surfaces with holes
    (every 9th target and every 11th template triangle removed: open borders)."""
    t, sub, path = subject_case
    labels = _target_labels(t, sub) if kind == "labelled" else None
    tf, faces = sub.target_faces, t.faces
    if kind == "holes":
        tf = tf[np.arange(len(tf)) % 9 != 0]
        faces = faces[np.arange(len(faces)) % 11 != 0]
    opts = CorrespondenceOptions(bone_aware=bool(bone_aware),
                                 exclusive=bone_aware == "exclusive")
    make = lambda method: SurfaceCorrespondences(  # noqa: E731
        sub.target_vertices, tf, faces, t.vertex_bone,
        target_labels=labels, options=opts, method=method)
    fast, ref = make("numba"), make("numpy")
    if kind == "holes":
        assert fast.target_border.any() and fast.template_border.any()
    n_rejected = 0
    for x in path:  # same sequence of positions: same hints, same refits
        fm, rm = fast(x), ref(x)
        _assert_same(fast, x, fm, rm)
        n_rejected += (~fm.forward_valid).sum() + (~fm.backward_valid).sum()
    assert n_rejected > 0  # the rejection tests were exercised
    assert fm.valid.mean() > 0.9


def test_fast_forward_backward_match_reference_pieces(subject_case):
    """The public one-way methods agree with their numpy references too."""
    from skelmorph.geometry.mesh import vertex_normals

    t, sub, path = subject_case
    labels = _target_labels(t, sub)
    fast = SurfaceCorrespondences(sub.target_vertices, sub.target_faces, t.faces,
                                  t.vertex_bone, target_labels=labels)
    ref = SurfaceCorrespondences(sub.target_vertices, sub.target_faces, t.faces,
                                 t.vertex_bone, target_labels=labels, method="numpy")
    x = path[2]
    n = vertex_normals(x, t.faces)
    (hf, okf), (hr, okr) = fast.forward(x, n), ref.forward(x, n)
    np.testing.assert_array_equal(hf.face, hr.face)
    (bf, bokf), (br, bokr) = fast.backward(x), ref.backward(x)
    np.testing.assert_array_equal(bf.face, br.face)
    _assert_ties(fast, x, np.flatnonzero(okf != okr), np.flatnonzero(bokf != bokr))
    assert (~okf).sum() > 0 and (~bokf).sum() > 0


def test_bad_method_raises():
    from skelmorph.model import TemplateError

    v = np.eye(3)
    f = np.array([[0, 1, 2]])
    with pytest.raises(TemplateError, match="method"):
        SurfaceCorrespondences(v, f, f, np.zeros(3, dtype=int), method="fortran")


def test_own_closest_matches_brute_force(case):
    """Per listed vertex, the closest target vertex claimed by its own bone (the numba scan
    of its bone's vertices, or their k-d tree), as a brute-force search per bone finds it;
    -1 where its bone claims none."""
    t, tv, tf = case
    corr = SurfaceCorrespondences(tv, tf, t.faces, t.vertex_bone)
    rng = np.random.default_rng(3)
    owner = rng.integers(0, t.n_bones, len(tv))
    owner[owner == 5] = 4  # bone 5 claims no target vertex
    x = t.rest + rng.normal(0, 2.0, t.rest.shape)
    which = rng.choice(len(x), 400, replace=False)
    which = np.union1d(which, np.flatnonzero(t.vertex_bone == 5)[:3])
    fast = corr._own_closest(x, which, owner)
    ref = corr._own_closest_reference(x, which, owner)
    np.testing.assert_array_equal(fast, ref)
    import skelmorph.correspond.surface as surface

    with pytest.MonkeyPatch.context() as mp:  # every bone through its k-d tree instead
        mp.setattr(surface, "OWN_SCAN_MAX", 0)
        np.testing.assert_array_equal(corr._own_closest(x, which, owner), ref)
    none = t.vertex_bone[which] == 5
    assert none.any() and (fast[none] == -1).all() and (fast[~none] >= 0).all()
    assert (owner[fast[~none]] == t.vertex_bone[which[~none]]).all()


def test_exclusive_pair_goes_to_own_territory():
    """Two boxes 2 mm apart in one fused target: vertices of bone 0 pushed into the gap,
    nearer bone 1's target, are matched (exclusive) to bone 0's own target, not rejected
    (bone_aware only) or pulled onto bone 1."""
    import trimesh

    a = trimesh.creation.box((10.0, 10.0, 10.0)).subdivide().subdivide()
    b = a.copy()
    b.apply_translation((0.0, 0.0, -12.0))  # 2 mm gap below a
    tv = np.concatenate([a.vertices, b.vertices])
    tf = np.concatenate([a.faces, b.faces + len(a.vertices)])
    x = tv.copy()
    vb = np.repeat([0, 1], len(a.vertices))
    bottom = np.flatnonzero((vb == 0) & (np.abs(x[:, 2] + 5.0) < 1e-9)
                            & (np.abs(x[:, 0]) < 3) & (np.abs(x[:, 1]) < 3))
    x[bottom, 2] -= 1.6  # 0.4 mm above b's top face, 1.6 mm below a's bottom
    res = {}
    for exclusive in (False, True):
        opts = CorrespondenceOptions(bone_aware=True, exclusive=exclusive)
        corr = SurfaceCorrespondences(tv, tf, np.concatenate([a.faces, b.faces + len(a.vertices)]),
                                      vb, options=opts)
        res[exclusive] = corr(x), SurfaceCorrespondences(
            tv, tf, corr.template_faces, vb, options=opts, method="numpy")(x)
    for m in res[False]:
        assert not m.forward_valid[bottom].any()
    for m in res[True]:
        assert m.forward_valid[bottom].all()
        goal = x[bottom] + m.displacement[bottom]
        # pulled up, toward a's bottom face (z = -5), never down onto b (top z = -7)
        assert (goal[:, 2] > x[bottom, 2] + 0.5).all()


def test_closest_on_ring_matches_brute_force(case):
    """The closest point on the triangles around a target vertex, against a search of
    every triangle that has that vertex as a corner."""
    from skelmorph.geometry.closest import point_triangle_closest

    t, tv, tf = case
    corr = SurfaceCorrespondences(tv, tf, t.faces, t.vertex_bone)
    rng = np.random.default_rng(4)
    j = rng.choice(len(tv), 60, replace=False)
    p = tv[j] + rng.normal(0, 1.5, (60, 3))
    points, faces, _ = corr._closest_on_ring(p, j)
    for q, k, got, f in zip(p, j, points, faces, strict=True):
        ring = np.flatnonzero((tf == k).any(axis=1))
        tri = tv[tf[ring]]
        d, bary = point_triangle_closest(np.repeat(q[None], len(ring), 0), tri)
        best = np.argmin(d)
        assert k in tf[f]
        np.testing.assert_allclose(np.linalg.norm(got - q), d[best], atol=1e-9)
        np.testing.assert_allclose(got, bary[best] @ tri[best], atol=1e-9)
