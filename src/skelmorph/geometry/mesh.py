"""Small vectorised triangle-mesh kernels (numpy / scipy.sparse; no loops over elements),
and one numba kernel (:func:`face_and_vertex_normals`) for the per-iteration hot path.

Meshes are ``vertices (n, 3) float`` (mm) and ``faces (m, 3) int`` (vertex indices).
"""

from __future__ import annotations

import numba as nb
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components as _cc

from skelmorph.model import TemplateError

__all__ = [
    "as_points",
    "face_normals",
    "face_and_vertex_normals",
    "face_areas",
    "median_edge_length",
    "vertex_normals",
    "edges_unique",
    "edge_face_counts",
    "boundary_vertices",
    "nonmanifold_edges",
    "connected_components",
    "vertex_adjacency",
    "sample_surface",
    "remove_degenerate_faces",
    "winding_numbers",
]


def as_points(points: np.ndarray, what: str) -> np.ndarray:
    """``points`` as a C-contiguous float64 (N, 3) array (mm); a one-line
    :class:`TemplateError` when the shape is wrong or a coordinate is NaN or inf."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise TemplateError(f"{what} must have shape (N, 3) (points in mm), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise TemplateError(f"{what} contains NaN or inf: repair or remove those points")
    return np.ascontiguousarray(p)


def _check(vertices: np.ndarray | None, faces: np.ndarray, n_vertices: int | None = None):
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise TemplateError(f"faces must have shape (m, 3), got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise TemplateError(f"faces must be integer vertex indices, got dtype {f.dtype}")
    f = f.astype(np.int64, copy=False)
    v = None
    if vertices is not None:
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise TemplateError(f"vertices must have shape (n, 3), got {v.shape}")
        n_vertices = len(v)
    if n_vertices is not None and f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise TemplateError(
            f"face indices must lie in [0, {n_vertices}), got [{f.min()}, {f.max()}]"
        )
    return v, f


def _cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(b - a) x (c - a)`` per face: twice the area times the unit normal."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return np.cross(b - a, c - a)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit face normals ``(b-a) x (c-a) / |(b-a) x (c-a)|`` (m, 3); zero where degenerate."""
    v, f = _check(vertices, faces)
    n = _cross(v, f)
    length = np.linalg.norm(n, axis=1)
    out = np.zeros_like(n)
    ok = length > 0
    out[ok] = n[ok] / length[ok, None]
    return out


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas ``|(b-a) x (c-a)| / 2`` (m,), mm^2."""
    v, f = _check(vertices, faces)
    return 0.5 * np.linalg.norm(_cross(v, f), axis=1)


def median_edge_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Median length (mm) of the triangles' edges, each counted once per face (a surface's
    resolution); 0 without faces."""
    tri = np.asarray(vertices, dtype=float)[np.asarray(faces)]
    if not len(tri):
        return 0.0
    return float(np.median(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (n, 3): normalised sum of ``(b-a) x (c-a)`` of the
    incident faces. Zero for isolated vertices or where the sum vanishes."""
    v, f = _check(vertices, faces)
    n = _cross(v, f)  # length = 2 * area: area weighting for free
    acc = _scatter_rows(f, n, len(v))
    length = np.linalg.norm(acc, axis=1)
    ok = length > 0
    acc[ok] /= length[ok, None]
    acc[~ok] = 0.0
    return acc


@nb.njit(cache=True)
def _face_and_vertex_normals(vertices, faces):
    """Kernel of :func:`face_and_vertex_normals` (same operations, in the same order, as
    :func:`face_normals` and :func:`vertex_normals`: one pass over faces, ascending)."""
    n = vertices.shape[0]
    m = faces.shape[0]
    fn = np.zeros((m, 3))
    acc = np.zeros((n, 3))
    for f in range(m):
        a = faces[f, 0]
        b = faces[f, 1]
        c = faces[f, 2]
        e0x = vertices[b, 0] - vertices[a, 0]
        e0y = vertices[b, 1] - vertices[a, 1]
        e0z = vertices[b, 2] - vertices[a, 2]
        e1x = vertices[c, 0] - vertices[a, 0]
        e1y = vertices[c, 1] - vertices[a, 1]
        e1z = vertices[c, 2] - vertices[a, 2]
        nx = e0y * e1z - e0z * e1y
        ny = e0z * e1x - e0x * e1z
        nz = e0x * e1y - e0y * e1x
        length = np.sqrt(nx * nx + ny * ny + nz * nz)
        if length > 0.0:
            fn[f, 0] = nx / length
            fn[f, 1] = ny / length
            fn[f, 2] = nz / length
        for k in range(3):
            v = faces[f, k]
            acc[v, 0] += nx
            acc[v, 1] += ny
            acc[v, 2] += nz
    for i in range(n):
        length = np.sqrt(acc[i, 0] * acc[i, 0] + acc[i, 1] * acc[i, 1] + acc[i, 2] * acc[i, 2])
        if length > 0.0:
            acc[i, 0] /= length
            acc[i, 1] /= length
            acc[i, 2] /= length
        else:
            acc[i, 0] = 0.0
            acc[i, 1] = 0.0
            acc[i, 2] = 0.0
    return fn, acc


def face_and_vertex_normals(
    vertices: np.ndarray, faces: np.ndarray, *, check: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (m, 3) and area-weighted unit vertex normals (n, 3) in one pass.

    The same quantities as :func:`face_normals` and :func:`vertex_normals` (their slow
    references): ``n_f = (b-a) x (c-a) / |.|`` (zero where degenerate) and
    ``n_i = sum_{f ∋ i} (b-a) x (c-a)`` normalised (zero where it vanishes), equal to
    them up to round-off. numba; ``check=False`` skips validating the inputs (hot loops
    whose faces were checked once).
    """
    if check:
        v, f = _check(vertices, faces)
    else:
        v, f = vertices, faces
    v = np.ascontiguousarray(v, dtype=np.float64)
    f = np.ascontiguousarray(f, dtype=np.int64)
    return _face_and_vertex_normals(v, f)


def _scatter_rows(faces: np.ndarray, values: np.ndarray, n_vertices: int) -> np.ndarray:
    """``out[i] = sum of values[f] over faces f incident to vertex i`` via a sparse product."""
    m = len(faces)
    rows = faces.reshape(-1)
    cols = np.repeat(np.arange(m), 3)
    incidence = sp.csr_matrix((np.ones(3 * m), (rows, cols)), shape=(n_vertices, m))
    return np.asarray(incidence @ values)


def _sorted_edges(faces: np.ndarray) -> np.ndarray:
    """All 3m directed face edges with each row sorted (min, max), shape (3m, 2)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.sort(e, axis=1)


def _unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique sorted edges (e, 2), lexicographic order, and their face counts (e,).

    Each edge ``(i, j)``, ``i <= j``, is the integer key ``i * n + j`` (``n`` = largest
    index + 1): one 1-D ``np.unique`` of the keys, the same rows in the same order as
    ``np.unique(edges, axis=0)`` (which sorts void-typed rows, ~6x slower)."""
    e = _sorted_edges(faces)
    n = np.int64(e.max()) + 1
    keys, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
    return np.stack([keys // n, keys % n], axis=1), counts.astype(np.int64)


def edges_unique(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges ``(i, j)`` with ``i < j`` (e, 2), sorted lexicographically."""
    _, f = _check(None, faces)
    if len(f) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    return _unique_edges(f)[0]


def edge_face_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique edges (e, 2) and how many faces use each (e,): 1 = open border, 2 = manifold
    interior, >= 3 = non-manifold. A face with a repeated vertex counts its edges as given."""
    _, f = _check(None, faces)
    if len(f) == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
    return _unique_edges(f)


def boundary_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Vertices on open borders (n,) bool: endpoints of edges used by exactly one face."""
    _, f = _check(None, faces, n_vertices)
    edges, counts = edge_face_counts(f)
    out = np.zeros(int(n_vertices), dtype=bool)
    out[edges[counts == 1].reshape(-1)] = True
    return out


def nonmanifold_edges(faces: np.ndarray) -> np.ndarray:
    """Edges shared by three or more faces (k, 2)."""
    edges, counts = edge_face_counts(faces)
    return edges[counts >= 3]


def connected_components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Component label per vertex (n,) int64, connectivity through face edges; labels are
    ordered by each component's smallest vertex index. Isolated vertices get their own."""
    adj = vertex_adjacency(faces, n_vertices)
    _, labels = _cc(adj, directed=False)
    # relabel by first occurrence so the labelling is canonical
    _, first = np.unique(labels, return_index=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[labels]


def vertex_adjacency(
    faces: np.ndarray,
    n_vertices: int,
    weighted_by: np.ndarray | None = None,
) -> sp.csr_matrix:
    """Symmetric vertex adjacency (n, n) CSR matrix over the mesh edges.

    ``weighted_by=None``: entries 1. ``weighted_by=vertices (n, 3)``: entries are the edge
    lengths |x_i - x_j| (mm), for graph geodesics (``scipy.sparse.csgraph.dijkstra``).
    Zero-length edges are stored as a tiny positive length so they stay edges.
    """
    _, f = _check(None, faces, n_vertices)
    n = int(n_vertices)
    e = edges_unique(f)
    e = e[e[:, 0] != e[:, 1]]
    if weighted_by is None:
        w = np.ones(len(e))
    else:
        x = np.asarray(weighted_by, dtype=np.float64)
        if x.shape != (n, 3):
            raise TemplateError(
                f"vertex_adjacency: weighted_by must be vertex positions ({n}, 3), got {x.shape}"
            )
        w = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
        w = np.maximum(w, np.finfo(float).tiny)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    return sp.csr_matrix((np.concatenate([w, w]), (rows, cols)), shape=(n, n))


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` points uniformly distributed over the surface area (deterministic per seed).

    Faces are drawn with probability proportional to area; inside a face, barycentrics
    ``(1 - sqrt(r1), sqrt(r1)(1 - r2), sqrt(r1) r2)`` are uniform. Returns ``points (n, 3)``,
    ``face_index (n,)``, ``barycentric (n, 3)`` (weights of the face's three vertices).
    """
    v, f = _check(vertices, faces)
    n = int(n)
    if n < 0:
        raise TemplateError(f"sample_surface: n must be >= 0, got {n}")
    area = face_areas(v, f)
    total = area.sum()
    if not (total > 0):
        raise TemplateError("sample_surface: the mesh has zero total area; nothing to sample")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(area)
    face_index = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    face_index = np.minimum(face_index, len(f) - 1).astype(np.int64)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    points = np.einsum("pk,pkj->pj", bary, v[f[face_index]])
    return points, face_index, bary


def remove_degenerate_faces(
    vertices: np.ndarray, faces: np.ndarray, eps: float = 1e-12
) -> tuple[np.ndarray, np.ndarray]:
    """Drop faces with a repeated vertex index or area <= ``eps * mean squared edge length``.

    Returns ``(faces_kept (k, 3), kept_index (k,))``; vertices are left as they are.
    """
    v, f = _check(vertices, faces)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    edge2 = (
        np.einsum("ij,ij->i", b - a, b - a)
        + np.einsum("ij,ij->i", c - b, c - b)
        + np.einsum("ij,ij->i", a - c, a - c)
    ) / 3.0
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    keep = ~repeated & (area > eps * edge2)
    idx = np.flatnonzero(keep)
    return f[idx], idx


def winding_numbers(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                    chunk_elements: int = 500_000) -> np.ndarray:
    """Generalised winding numbers (P,) of a triangle mesh about ``points`` (P, 3) mm:
    ``w(p) = |sum_f Omega_f(p)| / 4 pi``, with each triangle's solid angle seen from ``p``
    (Van Oosterom & Strackee 1983; ``a, b, c`` its corners relative to ``p``)

        tan(Omega / 2) = a . (b x c) / (|a||b||c| + (a.b)|c| + (b.c)|a| + (c.a)|b|)

    ~1 inside a closed mesh, ~0 outside, in between near the holes of an open one
    (Jacobson et al. 2013). Vectorised over points x faces, ``chunk_elements`` pairs at a
    time."""
    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    out = np.zeros(len(P))
    if len(F) == 0 or len(P) == 0:
        return out
    step = max(1, chunk_elements // len(F))
    corners = V[F]  # (m, 3, 3)
    for i in range(0, len(P), step):  # chunks of points, not a loop over vertices
        r = corners[None] - P[i:i + step, None, None, :]  # (k, m, 3, 3)
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        num = np.einsum("kmi,kmi->km", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("kmi,kmi->km", a, b) * lc
               + np.einsum("kmi,kmi->km", b, c) * la + np.einsum("kmi,kmi->km", c, a) * lb)
        out[i:i + step] = np.abs(2.0 * np.arctan2(num, den).sum(axis=1)) / (4.0 * np.pi)
    return out
