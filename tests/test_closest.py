"""TriangleBVH closest points vs the brute-force reference, on real and adversarial meshes."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from skelmorph.geometry.closest import (
    ClosestPoints,
    TriangleBVH,
    closest_on_triangles_reference,
    closest_points_reference,
    point_triangle_closest,
)
from skelmorph.geometry.mesh import sample_surface, vertex_normals
from skelmorph.model import TemplateError

ATOL = 1e-9  # mm


def _myo_mesh(name: str) -> tuple[np.ndarray, np.ndarray]:
    trimesh = pytest.importorskip("trimesh")
    spec = importlib.util.find_spec("myo_sim")
    if spec is None or spec.origin is None:
        pytest.skip("myo_sim is not installed")
    path = Path(spec.origin).parent / "models" / "meshes" / f"{name}.stl"
    if not path.is_file():
        pytest.skip(f"myo_sim mesh {path} not found")
    m = trimesh.load(path, process=True)  # welds the STL's per-face vertices
    return np.asarray(m.vertices) * 1000.0, np.asarray(m.faces, dtype=np.int64)


@pytest.fixture(scope="module")
def lunate():
    """A real carpal bone (MyoHand), mm, ~1.9k vertices / 3.7k faces."""
    return _myo_mesh("lunate")


@pytest.fixture(scope="module")
def femur(lowerlimb):
    trimesh = pytest.importorskip("trimesh")
    m = trimesh.load(lowerlimb / "automatic_ICL_MRI_Geometries" / "femur_r.obj", process=False)
    return np.asarray(m.vertices, dtype=float), np.asarray(m.faces, dtype=np.int64)


def _query_points(vertices, faces, n, seed):
    """Points at all ranges: on the surface, just off it (both sides), near, and far."""
    rng = np.random.default_rng(seed)
    size = np.ptp(vertices, axis=0).max()
    on, fi, _ = sample_surface(vertices, faces, n, seed=seed)
    nrm = vertex_normals(vertices, faces)[faces[fi, 0]]
    k = n // 5
    parts = [
        on[:k],
        on[k : 2 * k] + nrm[k : 2 * k] * rng.uniform(-0.05, 0.05, (k, 1)) * size,
        on[2 * k : 3 * k] + rng.normal(scale=0.01 * size, size=(k, 3)),
        vertices.mean(0) + rng.normal(scale=0.5 * size, size=(k, 3)),
        vertices.mean(0) + rng.normal(scale=5.0 * size, size=(n - 4 * k, 3)),
    ]
    return np.concatenate(parts)


def _check_consistent(res: ClosestPoints, points, vertices, faces):
    """The answer explains itself: q = sum w v[face], |p - q| = distance, w a convex combo."""
    ok = res.face >= 0
    w = res.barycentric[ok]
    assert np.all(w >= 0) and np.allclose(w.sum(1), 1.0, atol=1e-12)
    q = np.einsum("pk,pkj->pj", w, vertices[faces[res.face[ok]]])
    np.testing.assert_allclose(res.points[ok], q, atol=ATOL, rtol=0)
    d = np.linalg.norm(points[ok] - res.points[ok], axis=1)
    np.testing.assert_allclose(res.distance[ok], d, atol=ATOL, rtol=1e-12)


def _check_against_reference(bvh, points, vertices, faces, ref=None):
    res = bvh.query(points)
    if ref is None:
        ref = closest_points_reference(points, vertices, faces)
    np.testing.assert_allclose(res.distance, ref.distance, atol=ATOL, rtol=1e-12)
    _check_consistent(res, points, vertices, faces)
    # the reported face really is at that distance (independent per-face reference)
    d_face, _ = closest_on_triangles_reference(points, vertices[faces[res.face]])
    np.testing.assert_allclose(res.distance, d_face, atol=ATOL, rtol=1e-12)
    return res, ref


def test_real_stl_bone_matches_brute(lunate):
    V, F = lunate
    P = _query_points(V, F, 1500, seed=1)
    ref = closest_points_reference(P, V, F)
    for split in ("sah", "median"):
        for leaf in (1, 4, 9):
            bvh = TriangleBVH(V, F, leaf_size=leaf, split=split)
            res, _ = _check_against_reference(bvh, P, V, F, ref)
    # surface samples really are on the surface
    assert np.all(res.distance[:300] < 1e-9)


def test_real_lowerlimb_femur_matches_brute(femur):
    V, F = femur
    P = _query_points(V, F, 600, seed=2)
    _check_against_reference(TriangleBVH(V, F), P, V, F)


def test_points_on_vertices_and_edges(lunate):
    V, F = lunate
    bvh = TriangleBVH(V, F)
    used = np.unique(F)
    res = bvh.query(V[used])
    assert np.all(res.distance <= 1e-12)
    np.testing.assert_allclose(res.points, V[used], atol=1e-12)
    mid = 0.5 * (V[F[:, 0]] + V[F[:, 1]])
    res = bvh.query(mid)
    assert np.all(res.distance <= 1e-12)
    # centroids lie on their own face's plane inside: distance 0
    cen = V[F].mean(1)
    assert np.all(bvh.query(cen).distance <= 1e-12)


def _adversarial_mesh(seed=0):
    """Random triangles plus zero-area, collinear, duplicate-vertex and sliver triangles."""
    rng = np.random.default_rng(seed)
    V = rng.normal(size=(60, 3)) * 10
    F = [rng.choice(60, 3, replace=False) for _ in range(80)]
    base = len(V)
    extra = [
        [0, 0, 0],  # a point
        [1, 1, 2],  # duplicate vertex: a segment
        [3, 4, 4],
        [5, 6, 5],
    ]
    # collinear, exact: midpoint and an extension
    a, b = V[7], V[8]
    coll = np.array([0.5 * (a + b), a + 2.0 * (b - a), a + 1e-9 * (b - a)])
    sliver = np.array([V[9], V[10], 0.5 * (V[9] + V[10]) + 1e-13 * rng.normal(size=3)])
    V = np.concatenate([V, coll, sliver])
    extra += [
        [7, 8, base],
        [7, base + 1, 8],
        [base + 2, 7, 8],
        [base + 3, base + 4, base + 5],
        [base + 5, base + 3, base + 4],
    ]
    F = np.concatenate([np.array(F), np.array(extra)]).astype(np.int64)
    return V, F


def test_degenerate_triangles_match_brute():
    V, F = _adversarial_mesh()
    rng = np.random.default_rng(3)
    P = np.concatenate(
        [
            rng.normal(size=(3000, 3)) * 15,
            V + rng.normal(size=V.shape) * 1e-6,
            V,
            0.3 * V[F[:, 0]] + 0.7 * V[F[:, 1]],
        ]
    )
    for leaf in (1, 4):
        res, _ = _check_against_reference(TriangleBVH(V, F, leaf_size=leaf), P, V, F)
        assert np.all(np.isfinite(res.distance)) and np.all(np.isfinite(res.barycentric))


def test_only_degenerate_faces():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2], [3, 3, 3], [0, 0, 1]])
    P = np.random.default_rng(4).normal(size=(500, 3)) * 3
    res, _ = _check_against_reference(TriangleBVH(V, F), P, V, F)
    assert np.all(np.isfinite(res.distance))


def test_triangle_kernel_all_regions():
    """Ericson's kernel vs projection-or-edges on random pairs, plus degenerate ones."""
    rng = np.random.default_rng(5)
    n = 20000
    T = rng.normal(size=(n, 3, 3))
    T[:500, 1] = T[:500, 0]  # duplicate vertex
    T[500:1000, 2] = T[500:1000, 0] + 0.37 * (T[500:1000, 1] - T[500:1000, 0])  # collinear
    T[1000:1200] = T[1000:1200, :1]  # all three equal
    P = rng.normal(size=(n, 3)) * 2
    P[1200:1500] = T[1200:1500].mean(1)  # on the face
    P[1500:1800] = T[1500:1800, 2]  # on a vertex
    d, w = point_triangle_closest(P, T)
    d_ref, _ = closest_on_triangles_reference(P, T)
    np.testing.assert_allclose(d, d_ref, atol=1e-12, rtol=1e-10)
    assert np.all(w >= 0) and np.allclose(w.sum(1), 1.0)
    q = np.einsum("pk,pkj->pj", w, T)
    np.testing.assert_allclose(np.linalg.norm(P - q, axis=1), d, atol=1e-12, rtol=1e-10)


def test_refit_equals_fresh_build(lunate):
    V, F = lunate
    rng = np.random.default_rng(6)
    size = np.ptp(V, axis=0).max()
    bvh = TriangleBVH(V, F)
    P = _query_points(V, F, 800, seed=7)
    for it in range(3):
        k = rng.normal(size=(3, 3))
        # smooth deformation: bend + twist + stretch, amplitudes ~10% of the size
        W = V + 0.1 * size * np.sin(2 * np.pi * (V - V.mean(0)) @ k / size)
        bvh.refit(W)
        res = bvh.query(P)
        fresh = TriangleBVH(W, F).query(P)
        np.testing.assert_allclose(res.distance, fresh.distance, atol=1e-12, rtol=1e-13)
        if it == 0:
            ref = closest_points_reference(P, W, F)
            np.testing.assert_allclose(res.distance, ref.distance, atol=ATOL, rtol=1e-12)
            _check_consistent(res, P, W, F)
    with pytest.raises(TemplateError):
        bvh.refit(V[:-1])


def test_hint_faces_never_change_the_answer(lunate):
    V, F = lunate
    bvh = TriangleBVH(V, F)
    P = _query_points(V, F, 1000, seed=8)
    plain = bvh.query(P)
    rng = np.random.default_rng(9)
    for hints in (
        plain.face,  # the right answer
        rng.integers(0, len(F), len(P)),  # random faces
        np.full(len(P), -1),  # none
        rng.integers(-5, len(F) + 5, len(P)),  # some out of range: ignored
    ):
        res = bvh.query(P, hint_faces=hints)
        np.testing.assert_allclose(res.distance, plain.distance, atol=1e-12, rtol=1e-13)
        _check_consistent(res, P, V, F)
    with pytest.raises(TemplateError):
        bvh.query(P, hint_faces=plain.face[:-1])


def test_max_distance(lunate):
    V, F = lunate
    bvh = TriangleBVH(V, F)
    P = _query_points(V, F, 1000, seed=10)
    full = bvh.query(P)
    for md in (0.0, 0.5, 3.0, float(np.median(full.distance))):
        res = bvh.query(P, max_distance=md)
        near = full.distance <= md
        np.testing.assert_allclose(res.distance[near], full.distance[near], atol=1e-12)
        assert np.all(res.face[near] >= 0)
        assert np.all(np.isinf(res.distance[~near])) and np.all(res.face[~near] == -1)
        assert np.all(np.isnan(res.barycentric[~near]))
        # hints beyond range must not leak in
        res_h = bvh.query(P, max_distance=md, hint_faces=full.face)
        np.testing.assert_array_equal(np.isinf(res_h.distance), ~near)
    # vertices are at distance exactly 0: kept with max_distance=0
    assert np.all(bvh.query(V[F[:, 0]], max_distance=0.0).face >= 0)


def test_single_triangle_and_small_inputs():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2]])
    bvh = TriangleBVH(V, F)
    res = bvh.query(np.array([0.2, 0.2, 5.0]))
    assert res.face.tolist() == [0]
    np.testing.assert_allclose(res.points, [[0.2, 0.2, 0.0]], atol=1e-15)
    np.testing.assert_allclose(res.distance, [5.0])
    np.testing.assert_allclose(res.barycentric, [[0.6, 0.2, 0.2]], atol=1e-15)
    res = bvh.query(np.array([[2.0, 2.0, 0.0], [-1.0, -1.0, 0.0]]))
    np.testing.assert_allclose(res.points, [[0.5, 0.5, 0.0], [0.0, 0.0, 0.0]], atol=1e-15)
    empty = bvh.query(np.zeros((0, 3)))
    assert len(empty) == 0 and empty.points.shape == (0, 3)


def test_bad_input_raises_one_line_errors():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    for bad_v, bad_f in (
        (V, np.array([[0, 1, 3]])),  # index out of range
        (V, np.zeros((0, 3), dtype=int)),  # no faces
        (V, np.array([[0.0, 1, 2]])),  # float faces
        (V[:, :2], np.array([[0, 1, 2]])),  # 2-D vertices
        (np.array([[0.0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]])),
    ):
        with pytest.raises(TemplateError) as e:
            TriangleBVH(bad_v, bad_f)
        assert "\n" not in str(e.value)
    bvh = TriangleBVH(V, np.array([[0, 1, 2]]))
    with pytest.raises(TemplateError):
        bvh.query(np.zeros((4, 2)))
    with pytest.raises(TemplateError):
        bvh.query(np.array([[np.inf, 0, 0]]))
    with pytest.raises(TemplateError):
        bvh.query(np.zeros((1, 3)), max_distance=-1.0)
    with pytest.raises(TemplateError):
        TriangleBVH(V, np.array([[0, 1, 2]]), leaf_size=0)


def test_one_thread_and_all_threads_give_the_same_answer(lunate):
    """Small queries run on one thread (geometry.threads.threads_for): each point's answer
    is bit-identical to the same point's in a large (parallel) query, and the thread count
    comes back afterwards."""
    import numba

    from skelmorph.geometry import threads

    v, f = lunate
    bvh = TriangleBVH(v, f)
    rng = np.random.default_rng(3)
    big = 4 * threads.SERIAL_BELOW
    p = v[rng.integers(0, len(v), big)] + rng.normal(scale=0.5, size=(big, 3))
    before = numba.get_num_threads()
    with threads.threads_for(big) as used:
        assert used == before
    with threads.threads_for(10) as used:
        assert used == 1 and numba.get_num_threads() == 1
    assert numba.get_num_threads() == before
    whole = bvh.query(p)  # all threads
    for n in (1, 100, threads.SERIAL_BELOW - 1):
        part = bvh.query(p[:n])  # one thread
        np.testing.assert_array_equal(part.face, whole.face[:n])
        np.testing.assert_array_equal(part.distance, whole.distance[:n])
        np.testing.assert_array_equal(part.points, whole.points[:n])
        np.testing.assert_array_equal(part.barycentric, whole.barycentric[:n])
