"""Mesh kernels (normals, areas, edges, borders, components, adjacency, sampling) vs references."""

from __future__ import annotations

import importlib.util
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from skelmorph.geometry.closest import TriangleBVH
from skelmorph.geometry.mesh import (
    boundary_vertices,
    connected_components,
    edge_face_counts,
    edges_unique,
    face_and_vertex_normals,
    face_areas,
    face_normals,
    nonmanifold_edges,
    remove_degenerate_faces,
    sample_surface,
    vertex_adjacency,
    vertex_normals,
)
from skelmorph.model import TemplateError

trimesh = pytest.importorskip("trimesh")


@pytest.fixture(scope="module")
def bone():
    """A real closed bone surface (MyoHand lunate), mm."""
    spec = importlib.util.find_spec("myo_sim")
    if spec is None or spec.origin is None:
        pytest.skip("myo_sim is not installed")
    path = Path(spec.origin).parent / "models" / "meshes" / "lunate.stl"
    m = trimesh.load(path, process=True)
    return np.asarray(m.vertices) * 1000.0, np.asarray(m.faces, dtype=np.int64)


@pytest.fixture(scope="module")
def two_bones(bone):
    """Two copies of the bone, the second shifted: two components, plus an isolated vertex."""
    V, F = bone
    V2 = np.concatenate([V, V + [50.0, 0, 0], [[1e3, 0, 0]]])
    F2 = np.concatenate([F, F + len(V)])
    return V2, F2


def test_face_normals_and_areas_match_trimesh(bone):
    V, F = bone
    m = trimesh.Trimesh(V, F, process=False)
    np.testing.assert_allclose(face_areas(V, F), m.area_faces, rtol=1e-12, atol=1e-14)
    n = face_normals(V, F)
    ok = m.area_faces > 1e-12
    np.testing.assert_allclose(n[ok], m.face_normals[ok], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(n[ok], axis=1), 1.0, atol=1e-12)
    # a closed outward surface: the divergence theorem gives its volume from the normals
    vol = np.sum(face_areas(V, F) * np.einsum("ij,ij->i", n, V[F].mean(1))) / 3.0
    assert vol == pytest.approx(m.volume, rel=1e-9)


def test_degenerate_faces_get_zero_normals():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2], [0, 0, 3], [0, 1, 3]])
    n = face_normals(V, F)
    np.testing.assert_array_equal(n[:2], 0.0)
    np.testing.assert_allclose(n[2], [0, 0, 1])
    np.testing.assert_allclose(face_areas(V, F), [0.0, 0.0, 0.5])


def test_vertex_normals_area_weighted_reference(bone):
    V, F = bone
    ref = np.zeros_like(V)
    cross = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    for f, c in zip(F, cross, strict=True):  # obviously correct loop over faces
        for i in f:
            ref[i] += c
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(vertex_normals(V, F), ref, atol=1e-12)
    # isolated vertex -> zero normal
    Vx = np.concatenate([V, [[0.0, 0, 0]]])
    assert np.all(vertex_normals(Vx, F)[-1] == 0)


def test_face_and_vertex_normals_kernel_matches_numpy(bone, two_bones):
    """The numba one-pass kernel equals face_normals / vertex_normals (the references)."""
    for V, F in (bone, two_bones):
        fn, vn = face_and_vertex_normals(V, F)
        np.testing.assert_allclose(fn, face_normals(V, F), rtol=0, atol=1e-14)
        np.testing.assert_allclose(vn, vertex_normals(V, F), rtol=0, atol=1e-14)
        assert fn.shape == (len(F), 3) and vn.shape == (len(V), 3)
    assert np.all(vn[-1] == 0)  # two_bones' isolated vertex
    # degenerate faces: zero face normals, and they add nothing to their vertices
    V = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2], [0, 0, 3], [0, 1, 3]])
    fn, vn = face_and_vertex_normals(V, F)
    np.testing.assert_array_equal(fn[:2], 0.0)
    np.testing.assert_allclose(fn[2], [0, 0, 1])
    np.testing.assert_allclose(vn, vertex_normals(V, F), atol=1e-15)
    np.testing.assert_array_equal(vn[2], 0.0)
    with pytest.raises(TemplateError):
        face_and_vertex_normals(V, np.array([[0, 1, 9]]))


def test_edges_and_counts_vs_python_reference(bone):
    V, F = bone
    m = trimesh.Trimesh(V, F, process=False)
    e = edges_unique(F)
    ref = np.unique(np.sort(m.edges_unique, axis=1), axis=0)
    np.testing.assert_array_equal(e, ref)
    edges, counts = edge_face_counts(F)
    c = Counter(
        tuple(sorted(map(int, p))) for f in F for p in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))
    )
    assert dict(zip(map(tuple, edges.tolist()), counts.tolist(), strict=True)) == dict(c)
    assert m.is_watertight == bool(np.all(counts == 2))
    np.testing.assert_array_equal(edges, e)  # the same rows in the same (lexicographic) order
    Fd = np.vstack([F, [[5, 5, 7]]])  # a face with a repeated vertex counts (5, 5) as given
    ed, cd = edge_face_counts(Fd)
    ref_rows, ref_counts = np.unique(np.sort(np.concatenate(
        [Fd[:, [0, 1]], Fd[:, [1, 2]], Fd[:, [2, 0]]]), axis=1), axis=0, return_counts=True)
    np.testing.assert_array_equal(ed, ref_rows)
    np.testing.assert_array_equal(cd, ref_counts)


def test_boundary_vertices_open_mesh(bone):
    V, F = bone
    assert not boundary_vertices(F, len(V)).any()  # closed bone
    keep = np.ones(len(F), dtype=bool)
    keep[[0, 100, 101]] = False
    Fo = F[keep]
    b = boundary_vertices(Fo, len(V))
    # reference: vertices of edges seen once
    c = Counter(
        tuple(sorted(map(int, p))) for f in Fo for p in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))
    )
    ref = np.zeros(len(V), dtype=bool)
    for (i, j), k in c.items():
        if k == 1:
            ref[[i, j]] = True
    np.testing.assert_array_equal(b, ref)
    assert set(np.flatnonzero(b)) <= set(F[~keep].ravel())


def test_nonmanifold_edges():
    F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # three faces on edge (0, 1)
    np.testing.assert_array_equal(nonmanifold_edges(F), [[0, 1]])
    assert len(nonmanifold_edges(F[:2])) == 0


def test_connected_components_vs_trimesh(two_bones):
    V, F = two_bones
    labels = connected_components(F, len(V))
    ref = trimesh.graph.connected_component_labels(trimesh.graph.face_adjacency(F), len(F))
    # every face's vertices share a label, and face partitions agree with trimesh
    assert np.all(labels[F[:, 0]] == labels[F[:, 1]]) and np.all(labels[F[:, 1]] == labels[F[:, 2]])
    pairs = set(zip(labels[F[:, 0]].tolist(), ref.tolist(), strict=True))
    assert len(pairs) == len(set(ref.tolist())) == len(set(labels[F[:, 0]].tolist()))
    assert labels.max() + 1 == len(set(ref.tolist())) + 1  # + the isolated vertex
    assert labels[0] == 0 and labels[-1] == labels.max()


def test_vertex_adjacency_weights_and_geodesics():
    # a flat 5 x 5 grid of unit squares split into triangles
    n = 6
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    V = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[:-1, 1:].ravel(),
        idx[1:, :-1].ravel(),
        idx[1:, 1:].ravel(),
    )
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    A = vertex_adjacency(F, len(V))
    assert sp.issparse(A) and (A != A.T).nnz == 0
    assert A.nnz == 2 * len(edges_unique(F))
    W = vertex_adjacency(F, len(V), weighted_by=V)
    i, j = W.nonzero()
    np.testing.assert_allclose(np.asarray(W[i, j]).ravel(), np.linalg.norm(V[i] - V[j], axis=1))
    dist = dijkstra(W, indices=0)
    # corner to corner along the diagonals: 5 * sqrt(2)
    assert dist[n * n - 1] == pytest.approx(5 * np.sqrt(2))
    assert dist[n - 1] == pytest.approx(5.0)
    with pytest.raises(TemplateError):
        vertex_adjacency(F, len(V), weighted_by=V[:-1])


def test_sample_surface_uniform_deterministic_and_on_surface(bone):
    V, F = bone
    p1, f1, w1 = sample_surface(V, F, 4000, seed=3)
    p2, f2, w2 = sample_surface(V, F, 4000, seed=3)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(f1, f2)
    p3, _, _ = sample_surface(V, F, 4000, seed=4)
    assert not np.allclose(p1, p3)
    assert np.all(w1 >= 0) and np.allclose(w1.sum(1), 1)
    np.testing.assert_allclose(p1, np.einsum("pk,pkj->pj", w1, V[F[f1]]), atol=1e-12)
    assert np.all(TriangleBVH(V, F).query(p1).distance < 1e-9)
    # area-uniform: two triangles with areas 1 and 3 get 1/4 and 3/4 of the samples
    Vt = np.array([[0.0, 0, 0], [2, 0, 0], [0, 1, 0], [10, 0, 0], [16, 0, 0], [10, 1, 0]])
    Ft = np.array([[0, 1, 2], [3, 4, 5]])
    n = 20000
    _, fi, wt = sample_surface(Vt, Ft, n, seed=0)
    share = np.mean(fi == 0)
    assert abs(share - 0.25) < 4 * np.sqrt(0.25 * 0.75 / n)
    # uniform inside a triangle: mean barycentric is the centroid (1/3 each)
    np.testing.assert_allclose(wt.mean(0), 1 / 3, atol=4 * np.sqrt(1 / 18 / n))
    with pytest.raises(TemplateError):
        sample_surface(Vt, np.array([[0, 0, 1]]), 10)


def test_remove_degenerate_faces():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1e-15, 1e-15, 0]])
    F = np.array([[0, 1, 3], [0, 1, 2], [0, 0, 3], [1, 3, 2], [0, 4, 1]])
    kept, idx = remove_degenerate_faces(V, F)
    np.testing.assert_array_equal(idx, [0, 3])
    np.testing.assert_array_equal(kept, F[[0, 3]])


def test_bad_faces_raise():
    V = np.zeros((3, 3))
    with pytest.raises(TemplateError):
        face_normals(V, np.array([[0, 1, 3]]))
    with pytest.raises(TemplateError):
        edges_unique(np.array([[0, 1]]))
    with pytest.raises(TemplateError):
        boundary_vertices(np.array([[0, 1, 5]]), 3)
