"""As-rigid-as-possible regularisation by shape matching on vertex clusters.

Method (Gilles, Reveret & Pai 2010, section 3.3; ``method.md`` section 2). Each cluster
``ζ_i = {j on the bone of i : d(xr_j, xr_i) < S}`` (``d`` Euclidean or geodesic along
the bone's mesh edges; a cluster never spans two bones) is matched rigidly to the goals
``g_j = x_j + v_j``:

* ``M_i = Σ m_j``, ``x̄r_i = Σ m_j xr_j / M_i``, ``ḡ_i = Σ m_j g_j / M_i``;
* ``A_i = Σ m_j (g_j − ḡ_i)(xr_j − x̄r_i)^T = Σ m_j g_j xr_j^T − M_i ḡ_i x̄r_i^T``;
* ``R_i`` = rotation of the polar decomposition of ``A_i`` (det +1, never a reflection;
  :mod:`skelmorph.geometry.polar`);
* paper eq. 1, the average over the ``c_j`` clusters that contain ``j``::

      x_j = (1/c_j) Σ_{i ∋ j} [R_i (xr_j − x̄r_i) + ḡ_i]
          = (1/c_j) [(Σ_{i∋j} R_i) xr_j + Σ_{i∋j} (ḡ_i − R_i x̄r_i)]

  (for symmetric distances with one cluster per vertex, ``{i ∋ j} = ζ_j``).

Both steps are sums over sets (vertices of a cluster; clusters containing a vertex), and
neighbouring sets overlap heavily. **Fast summation** (Rivers & James 2007 on
unstructured points): sets are visited in an order where each set ``i`` has a parent
``k`` already summed, ``Σ_{ζi} u = Σ_{ζk} u + Σ_{ζi∖ζk} u − Σ_{ζk∖ζi} u``; the gain of
parent ``k`` for ``i`` (terms saved) is ``2|ζk ∩ ζi| − |ζk| − 1``. The order is a
maximum-gain spanning forest grown by propagation (Prim's algorithm with a priority
queue, candidate parents = the nearest sets of the same bone); sets without a parent of
positive gain start fresh sums. Trees are capped in size so that the forest splits into
independent chunks summed in parallel.

All coordinates are made bone-local inside (rest minus the bone's rest centroid, goals
minus the bone's goal centroid) before any sum, so that summing differences along long
chains loses no precision to the millimetre offsets of the world frame.

Units: positions in mm, masses in any consistent unit (e.g. Voronoi area, mm^2).
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.sparse as sp
from numba import njit, prange
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from .geometry.mesh import as_points
from .geometry.polar import polar_rotations_block
from .geometry.threads import threads_for
from .model import TemplateError

__all__ = [
    "Clusters",
    "ShapeMatcher",
    "SummationPlan",
    "apply_plasticity",
    "build_clusters",
    "shape_match_reference",
    "summation_plan",
]

METHODS = ("fast", "direct", "sparse")


# ====================================================================== clusters
@dataclass
class Clusters:
    """Vertex clusters, one CSR row per cluster.

    Attributes
    ----------
    indptr : (K+1,) int64
        ``indices[indptr[i]:indptr[i+1]]`` are cluster ``i``'s member vertices, sorted.
    indices : (nnz,) int64
    centres : (K,) int64
        The vertex each cluster is centred on (member of its own cluster).
    bone : (K,) int64
        Bone label of each cluster (all its members carry it).
    vertex_bone : (N,) int64
        Bone label of each vertex.
    size : float
        Cluster size ``S`` (mm); ``inf`` means one cluster per bone.
    metric : str
        ``'euclidean'`` or ``'geodesic'``.
    """

    indptr: np.ndarray
    indices: np.ndarray
    centres: np.ndarray
    bone: np.ndarray
    vertex_bone: np.ndarray
    size: float = np.inf
    metric: str = "euclidean"
    _plan: SummationPlan | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.indptr = np.ascontiguousarray(self.indptr, dtype=np.int64).ravel()
        self.indices = np.ascontiguousarray(self.indices, dtype=np.int64).ravel()
        self.centres = np.ascontiguousarray(self.centres, dtype=np.int64).ravel()
        self.bone = np.ascontiguousarray(self.bone, dtype=np.int64).ravel()
        self.vertex_bone = np.ascontiguousarray(self.vertex_bone, dtype=np.int64).ravel()
        self.size = float(self.size)

    @property
    def n_clusters(self) -> int:
        return len(self.indptr) - 1

    @property
    def n_vertices(self) -> int:
        return len(self.vertex_bone)

    @property
    def counts(self) -> np.ndarray:
        """Members per cluster ``|ζ_i|``, shape (K,)."""
        return np.diff(self.indptr)

    @property
    def vertex_counts(self) -> np.ndarray:
        """Number of clusters containing each vertex ``c_j``, shape (N,)."""
        return np.bincount(self.indices, minlength=self.n_vertices)

    def members(self, i: int) -> np.ndarray:
        return self.indices[self.indptr[i] : self.indptr[i + 1]]

    def membership(self) -> sp.csr_matrix:
        """Binary (cluster x vertex) CSR matrix."""
        data = np.ones(len(self.indices))
        return sp.csr_matrix(
            (data, self.indices, self.indptr), shape=(self.n_clusters, self.n_vertices)
        )

    def validate(self) -> Clusters:
        """Check the structure; raise :class:`TemplateError` with a one-line fix."""
        K, N = self.n_clusters, self.n_vertices
        if K < 1 or self.indptr[0] != 0 or np.any(np.diff(self.indptr) < 1):
            raise TemplateError("every cluster needs at least one member vertex (check indptr)")
        if self.indptr[-1] != len(self.indices):
            raise TemplateError("clusters: indptr[-1] must equal len(indices)")
        if len(self.centres) != K or len(self.bone) != K:
            raise TemplateError("clusters: give one centre and one bone label per cluster")
        if self.indices.min() < 0 or self.indices.max() >= N:
            raise TemplateError("clusters: a member index is outside the vertex array")
        if self.centres.min() < 0 or self.centres.max() >= N:
            raise TemplateError("clusters: a centre index is outside the vertex array")
        rows = np.repeat(np.arange(K), self.counts)
        if np.any(self.vertex_bone[self.indices] != self.bone[rows]):
            raise TemplateError("a cluster spans two bones: build clusters per bone")
        d = np.diff(self.indices)
        starts = self.indptr[1:-1]
        d[starts[starts < len(d) + 1] - 1] = 1  # row boundaries need not increase
        if np.any(d <= 0):
            raise TemplateError("clusters: members must be sorted and unique within each cluster")
        if np.any(self.vertex_counts == 0):
            n = int(np.sum(self.vertex_counts == 0))
            raise TemplateError(
                f"{n} vertices belong to no cluster; every vertex needs one (use build_clusters)"
            )
        return self


@njit(cache=True, parallel=True)
def _grid_neighbours(q, pts, order, skeys, lo, cell, dims, r2, ptr, out, count_only):
    """Points of ``pts`` strictly within ``sqrt(r2)`` of each query ``q[a]``, found in the
    27 grid cells around it. ``count_only``: ``out[a]`` = their number; else their
    indices, sorted, in ``out[ptr[a]:ptr[a + 1]]`` (ptr from a counting pass)."""
    for a in prange(q.shape[0]):
        cx = min(max(int(np.floor((q[a, 0] - lo[0]) / cell)), 0), dims[0] - 1)
        cy = min(max(int(np.floor((q[a, 1] - lo[1]) / cell)), 0), dims[1] - 1)
        cz = min(max(int(np.floor((q[a, 2] - lo[2]) / cell)), 0), dims[2] - 1)
        n = 0 if count_only else ptr[a]
        for x in range(max(cx - 1, 0), min(cx + 2, dims[0])):
            for y in range(max(cy - 1, 0), min(cy + 2, dims[1])):
                for z in range(max(cz - 1, 0), min(cz + 2, dims[2])):
                    key = (x * dims[1] + y) * dims[2] + z
                    s = np.searchsorted(skeys, key)
                    while s < len(skeys) and skeys[s] == key:
                        p = order[s]
                        d0 = pts[p, 0] - q[a, 0]
                        d1 = pts[p, 1] - q[a, 1]
                        d2 = pts[p, 2] - q[a, 2]
                        if d0 * d0 + d1 * d1 + d2 * d2 < r2:
                            if not count_only:
                                out[n] = p
                            n += 1
                        s += 1
        if count_only:
            out[a] = n
        else:
            out[ptr[a] : ptr[a + 1]] = np.sort(out[ptr[a] : ptr[a + 1]])


def _radius_rows(pts: np.ndarray, queries: np.ndarray, radius: float, max_entries: int):
    """CSR rows of local indices of ``pts`` within ``radius`` (strict) of each query."""
    lo = pts.min(axis=0)
    extent = float(np.ptp(pts, axis=0).max()) if len(pts) > 1 else 0.0
    cell = max(radius, extent / 2.0**20, 1e-300)
    cells = np.floor((pts - lo) / cell).astype(np.int64)
    dims = cells.max(axis=0) + 1
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    order = np.argsort(keys, kind="stable").astype(np.int64)
    skeys = keys[order]
    q = np.ascontiguousarray(queries, dtype=np.float64)
    counts = np.empty(len(q), dtype=np.int64)
    r2 = radius * radius
    ptr = np.zeros(len(q) + 1, dtype=np.int64)
    with threads_for(len(q)):  # queries are independent: same rows on any threads
        _grid_neighbours(q, pts, order, skeys, lo, cell, dims, r2, ptr, counts, True)
    np.cumsum(counts, out=ptr[1:])
    if ptr[-1] > max_entries:
        raise TemplateError(
            f"clusters of size {radius:g} mm would hold {ptr[-1]:,} memberships (limit "
            f"{max_entries:,}): use a smaller size, size=inf, or centre_spacing"
        )
    out = np.empty(ptr[-1], dtype=np.int64)
    with threads_for(len(q)):
        _grid_neighbours(q, pts, order, skeys, lo, cell, dims, r2, ptr, out, False)
    return ptr, out


@njit(cache=True)
def _greedy_centres(ptr, idx, n):
    covered = np.zeros(n, dtype=np.bool_)
    chosen = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        if not covered[i]:
            chosen[i] = True
            for t in range(ptr[i], ptr[i + 1]):
                covered[idx[t]] = True
    return np.flatnonzero(chosen)


def _bone_graph(pts: np.ndarray, faces_local: np.ndarray) -> sp.csr_matrix:
    e = np.concatenate([faces_local[:, [0, 1]], faces_local[:, [1, 2]], faces_local[:, [2, 0]]])
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    e = np.unique(e, axis=0)
    w = np.linalg.norm(pts[e[:, 0]] - pts[e[:, 1]], axis=1)
    # csgraph treats explicit zeros as missing edges: coincident vertices stay joined
    w = np.maximum(w, 1e-12)
    n = len(pts)
    return sp.csr_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n))


def _geodesic_rows(graph, sources: np.ndarray, radius: float, max_entries: int, chunk: int = 64):
    n = graph.shape[0]
    ptrs, idxs = [np.zeros(1, dtype=np.int64)], []
    total = 0
    step = max(1, min(chunk, int(2e7 // max(n, 1))))
    for s in range(0, len(sources), step):
        D = dijkstra(graph, directed=False, indices=sources[s : s + step], limit=radius)
        r, c = np.nonzero(D < radius)
        cnt = np.bincount(r, minlength=len(D))
        total += len(c)
        if total > max_entries:
            raise TemplateError(
                f"geodesic clusters of size {radius:g} mm exceed {max_entries:,} memberships: "
                "use a smaller size, size=inf, or centre_spacing"
            )
        ptrs.append(np.cumsum(cnt) + ptrs[-1][-1])
        idxs.append(c.astype(np.int64))
    ptr = np.concatenate(ptrs)
    idx = np.concatenate(idxs) if idxs else np.zeros(0, dtype=np.int64)
    return ptr, idx


def build_clusters(
    rest: np.ndarray,
    vertex_bone: np.ndarray,
    size: float,
    *,
    metric: str = "euclidean",
    faces: np.ndarray | None = None,
    centre_spacing: float | None = None,
    max_entries: int = 200_000_000,
) -> Clusters:
    """Clusters ``ζ_i = {j on the bone of i : d(xr_j, xr_i) < size}``, one per centre.

    Parameters
    ----------
    rest : (N, 3) reference positions ``xr`` (mm).
    vertex_bone : (N,) integer bone label per vertex. Clusters never span two bones.
    size : cluster size ``S`` (mm, > 0). ``inf`` gives one cluster per bone (its centre:
        the vertex nearest the bone's centroid), i.e. a rigid transform per bone.
    metric : ``'euclidean'`` (uniform-grid radius search per bone) or ``'geodesic'``
        (shortest path along the mesh edges of the bone, ``scipy.sparse.csgraph.dijkstra``
        with ``limit=size``; needs ``faces``). Both are symmetric, so with one cluster per
        vertex the clusters containing ``j`` are exactly ``ζ_j``.
    faces : (F, 3) triangles (needed for ``'geodesic'``).
    centre_spacing : None (default, as in the paper: one cluster centred on every
        vertex) or a spacing (mm): centres are then a greedy subsample in vertex order in
        which every vertex lies within ``centre_spacing`` (Euclidean) of a centre; any
        vertex still in no cluster (geodesic metric) becomes a centre as well. It cuts
        the work for large sizes; ``centre_spacing < size`` is required.
    max_entries : refuse (TemplateError) to build more memberships than this.
    """
    xr = as_points(rest, "rest")
    N = len(xr)
    vb = np.asarray(vertex_bone)
    if vb.shape != (N,) or not np.issubdtype(vb.dtype, np.integer):
        raise TemplateError(f"vertex_bone must be ({N},) integers, one bone label per vertex")
    vb = vb.astype(np.int64)
    size = float(size)
    if not size > 0:
        raise TemplateError(f"cluster size must be > 0 mm (got {size}); use inf for rigid bones")
    if metric not in ("euclidean", "geodesic"):
        raise TemplateError(f"metric must be 'euclidean' or 'geodesic' (got {metric!r})")
    if metric == "geodesic" and faces is None and np.isfinite(size):
        raise TemplateError("geodesic clusters need the triangles: pass faces=")
    if centre_spacing is not None:
        centre_spacing = float(centre_spacing)
        if not (0 < centre_spacing < size):
            raise TemplateError(
                f"centre_spacing must lie in (0, size={size:g}) mm (got {centre_spacing})"
            )
    F = None
    if faces is not None:
        F = np.asarray(faces)
        if F.ndim != 2 or F.shape[1] != 3 or (F.size and (F.min() < 0 or F.max() >= N)):
            raise TemplateError(f"faces must be (F, 3) vertex indices in [0, {N})")
        F = F.astype(np.int64)

    bones = np.unique(vb)
    by_bone = np.argsort(vb, kind="stable")
    bounds = np.searchsorted(vb[by_bone], bones)
    bounds = np.append(bounds, N)

    if not np.isfinite(size):
        ptr = np.zeros(len(bones) + 1, dtype=np.int64)
        rows, centres = [], []
        for b in range(len(bones)):
            vid = np.sort(by_bone[bounds[b] : bounds[b + 1]])
            c = xr[vid].mean(axis=0)
            centres.append(vid[np.argmin(((xr[vid] - c) ** 2).sum(1))])
            rows.append(vid)
            ptr[b + 1] = ptr[b] + len(vid)
        return Clusters(ptr, np.concatenate(rows), np.array(centres), bones, vb, size, metric)

    ptr_parts, idx_parts, centre_parts = [], [], []
    offset = 0
    for b in range(len(bones)):
        vid = np.sort(by_bone[bounds[b] : bounds[b + 1]])
        pts = np.ascontiguousarray(xr[vid])
        n = len(vid)
        if centre_spacing is not None:
            sptr, sidx = _radius_rows(pts, pts, centre_spacing, max_entries)
            loc_centres = _greedy_centres(sptr, sidx, n)
        else:
            loc_centres = np.arange(n, dtype=np.int64)
        if metric == "euclidean":
            ptr, idx = _radius_rows(pts, pts[loc_centres], size, max_entries)
        else:
            remap = np.full(N, -1, dtype=np.int64)
            remap[vid] = np.arange(n)
            fl = remap[F] if F is not None and len(F) else np.zeros((0, 3), dtype=np.int64)
            fl = fl[(fl >= 0).all(axis=1)]
            graph = _bone_graph(pts, fl)
            ptr, idx = _geodesic_rows(graph, loc_centres, size, max_entries)
            if centre_spacing is not None:
                missing = np.flatnonzero(np.bincount(idx, minlength=n) == 0)
                if len(missing):
                    p2, i2 = _geodesic_rows(graph, missing, size, max_entries)
                    ptr = np.concatenate([ptr, p2[1:] + ptr[-1]])
                    idx = np.concatenate([idx, i2])
                    loc_centres = np.concatenate([loc_centres, missing])
        ptr_parts.append(ptr[1:] + offset)
        offset += ptr[-1]
        idx_parts.append(vid[idx])
        centre_parts.append(vid[loc_centres])
    indptr = np.concatenate([np.zeros(1, dtype=np.int64)] + ptr_parts)
    centres = np.concatenate(centre_parts)
    cl = Clusters(indptr, np.concatenate(idx_parts), centres, vb[centres], vb, size, metric)
    if offset > max_entries:
        raise TemplateError(
            f"clusters of size {size:g} mm hold {offset:,} memberships (limit {max_entries:,}): "
            "use a smaller size, size=inf, or centre_spacing"
        )
    return cl


# ====================================================================== fast summation
@dataclass
class SummationPlan:
    """An order of sets for fast summation, with each set's added / removed items.

    Set ``order[p]`` (processing position ``p``) is summed as the sum of its parent set
    ``parent[p]`` (``-1``: a fresh sum from zero), plus the items
    ``add_idx[add_ptr[p]:add_ptr[p+1]]`` minus ``rem_idx[rem_ptr[p]:rem_ptr[p+1]]``.
    Positions ``chunk_ptr[c]:chunk_ptr[c+1]`` form whole trees, independent of other
    chunks (summed in parallel).
    """

    order: np.ndarray
    parent: np.ndarray
    add_ptr: np.ndarray
    add_idx: np.ndarray
    rem_ptr: np.ndarray
    rem_idx: np.ndarray
    chunk_ptr: np.ndarray
    n_sets: int
    n_items: int
    n_trees: int
    direct_terms: int
    plan_terms: int
    build_seconds: float = 0.0

    @property
    def terms_saved(self) -> float:
        """Share of summed terms saved against direct sums, in [0, 1).

        A fresh set costs ``|ζ_i|`` terms, a set from its parent ``|ζi∖ζk| + |ζk∖ζi| + 1``
        (the copy of the parent's sum counts as one term, as in the paper's gain).
        """
        return 1.0 - self.plan_terms / max(self.direct_terms, 1)

    def sum(self, values: np.ndarray) -> np.ndarray:
        """``out[s] = Σ_{t in set s} values[t]``, ``values`` (n_items, C) -> (n_sets, C)."""
        v = np.ascontiguousarray(values, dtype=np.float64)
        out = np.empty((self.n_sets, v.shape[1]))
        _plan_sum(
            self.order,
            self.parent,
            self.add_ptr,
            self.add_idx,
            self.rem_ptr,
            self.rem_idx,
            self.chunk_ptr,
            v,
            out,
        )
        return out


@njit(cache=True, parallel=True)
def _pair_overlaps(indptr, indices, a, b, out):
    for e in prange(len(a)):
        i, k = a[e], b[e]
        p, pe = indptr[i], indptr[i + 1]
        q, qe = indptr[k], indptr[k + 1]
        n = 0
        while p < pe and q < qe:
            x, y = indices[p], indices[q]
            if x == y:
                n += 1
                p += 1
                q += 1
            elif x < y:
                p += 1
            else:
                q += 1
        out[e] = n


@njit(cache=True)
def _prim_forest(n, adj_ptr, adj_dst, adj_gain, max_tree):
    """Maximum-gain spanning forest grown by propagation; trees capped at max_tree sets."""
    visited = np.zeros(n, dtype=np.bool_)
    order = np.empty(n, dtype=np.int64)
    parent = np.empty(n, dtype=np.int64)
    tree_start = np.empty(n + 1, dtype=np.int64)
    n_trees = 0
    pos = 0
    next_free = 0
    heap = [(0.0, np.int64(0), np.int64(0))]
    heap.pop()
    while pos < n:
        root = -1
        while len(heap) > 0:  # the best frontier set of the tree just closed
            _g, _k, i = heapq.heappop(heap)
            if not visited[i]:
                root = i
                break
        heap = [(0.0, np.int64(0), np.int64(0))]
        heap.pop()
        if root < 0:
            while visited[next_free]:
                next_free += 1
            root = next_free
        tree_start[n_trees] = pos
        n_trees += 1
        visited[root] = True
        order[pos] = root
        parent[pos] = -1
        pos += 1
        size = 1
        for t in range(adj_ptr[root], adj_ptr[root + 1]):
            if not visited[adj_dst[t]]:
                heapq.heappush(heap, (-adj_gain[t], np.int64(root), adj_dst[t]))
        while len(heap) > 0 and size < max_tree:
            _g, k, i = heapq.heappop(heap)
            if visited[i]:
                continue
            visited[i] = True
            order[pos] = i
            parent[pos] = k
            pos += 1
            size += 1
            for t in range(adj_ptr[i], adj_ptr[i + 1]):
                if not visited[adj_dst[t]]:
                    heapq.heappush(heap, (-adj_gain[t], np.int64(i), adj_dst[t]))
    tree_start[n_trees] = n
    return order, parent, tree_start[: n_trees + 1].copy()


@njit(cache=True, parallel=True)
def _diff_counts(order, parent, indptr, indices, n_add, n_rem):
    for p in prange(len(order)):
        i = order[p]
        k = parent[p]
        if k < 0:
            n_add[p] = indptr[i + 1] - indptr[i]
            n_rem[p] = 0
            continue
        a, ae = indptr[i], indptr[i + 1]
        b, be = indptr[k], indptr[k + 1]
        na = 0
        nr = 0
        while a < ae or b < be:
            if b >= be or (a < ae and indices[a] < indices[b]):
                na += 1
                a += 1
            elif a >= ae or indices[b] < indices[a]:
                nr += 1
                b += 1
            else:
                a += 1
                b += 1
        n_add[p] = na
        n_rem[p] = nr


@njit(cache=True, parallel=True)
def _diff_fill(order, parent, indptr, indices, add_ptr, add_idx, rem_ptr, rem_idx):
    for p in prange(len(order)):
        i = order[p]
        k = parent[p]
        a, ae = indptr[i], indptr[i + 1]
        na = add_ptr[p]
        if k < 0:
            for t in range(a, ae):
                add_idx[na] = indices[t]
                na += 1
            continue
        b, be = indptr[k], indptr[k + 1]
        nr = rem_ptr[p]
        while a < ae or b < be:
            if b >= be or (a < ae and indices[a] < indices[b]):
                add_idx[na] = indices[a]
                na += 1
                a += 1
            elif a >= ae or indices[b] < indices[a]:
                rem_idx[nr] = indices[b]
                nr += 1
                b += 1
            else:
                a += 1
                b += 1


@njit(cache=True, parallel=True)
def _plan_sum(order, parent, add_ptr, add_idx, rem_ptr, rem_idx, chunk_ptr, values, out):
    C = values.shape[1]
    for c in prange(len(chunk_ptr) - 1):
        for p in range(chunk_ptr[c], chunk_ptr[c + 1]):
            s = order[p]
            k = parent[p]
            if k < 0:
                for d in range(C):
                    out[s, d] = 0.0
            else:
                for d in range(C):
                    out[s, d] = out[k, d]
            for t in range(add_ptr[p], add_ptr[p + 1]):
                j = add_idx[t]
                for d in range(C):
                    out[s, d] += values[j, d]
            for t in range(rem_ptr[p], rem_ptr[p + 1]):
                j = rem_idx[t]
                for d in range(C):
                    out[s, d] -= values[j, d]


@njit(cache=True, parallel=True)
def _csr_sum(indptr, indices, values, out):
    C = values.shape[1]
    for s in prange(len(indptr) - 1):
        for d in range(C):
            out[s, d] = 0.0
        for t in range(indptr[s], indptr[s + 1]):
            j = indices[t]
            for d in range(C):
                out[s, d] += values[j, d]


def _build_plan(
    indptr: np.ndarray,
    indices: np.ndarray,
    n_items: int,
    positions: np.ndarray,
    groups: np.ndarray,
    *,
    n_candidates: int = 8,
    max_tree: int | None = None,
    n_chunks: int | None = None,
) -> SummationPlan:
    """Fast-summation plan for any CSR set system (rows sorted).

    Candidate parents of a set are its ``n_candidates`` nearest sets (by ``positions``)
    with the same ``groups`` label; exact overlaps are counted for those pairs only.
    """
    t0 = time.perf_counter()
    K = len(indptr) - 1
    sizes = np.diff(indptr)
    positions = np.asarray(positions, dtype=np.float64)
    if max_tree is None:
        max_tree = max(256, K // 32)
    # one tree, sets of different groups pushed far apart along x
    _, grank = np.unique(groups, return_inverse=True)
    span = float(np.ptp(positions, axis=0).max()) if K > 1 else 0.0
    shifted = positions.copy()
    shifted[:, 0] += grank * (3.0 * span + 1.0)
    kq = min(n_candidates + 1, K)
    if kq > 1:
        _, nb = cKDTree(shifted).query(shifted, k=kq, workers=-1)
        nb = nb[:, 1:]
        src = np.repeat(np.arange(K), nb.shape[1])
        dst = nb.ravel()
        ok = (dst < K) & (dst != src)
        src, dst = src[ok], dst[ok]
        ok = grank[src] == grank[dst]
        src, dst = src[ok], dst[ok]
        lo, hi = np.minimum(src, dst), np.maximum(src, dst)
        key = np.unique(lo * K + hi)
        a, b = key // K, key % K
    else:
        a = b = np.zeros(0, dtype=np.int64)
    inter = np.empty(len(a), dtype=np.int64)
    _pair_overlaps(indptr, indices, a.astype(np.int64), b.astype(np.int64), inter)
    # directed edges parent -> child, gain = 2|ζk ∩ ζi| − |ζk| − 1
    par = np.concatenate([a, b])
    chi = np.concatenate([b, a])
    gain = np.concatenate([2 * inter - sizes[a] - 1, 2 * inter - sizes[b] - 1])
    ok = gain > 0
    par, chi, gain = par[ok], chi[ok], gain[ok].astype(np.float64)
    srt = np.argsort(par, kind="stable")
    par, chi, gain = par[srt], chi[srt].astype(np.int64), gain[srt]
    adj_ptr = np.zeros(K + 1, dtype=np.int64)
    np.cumsum(np.bincount(par, minlength=K), out=adj_ptr[1:])
    order, parent, tree_ptr = _prim_forest(K, adj_ptr, chi, gain, int(max_tree))
    n_add = np.empty(K, dtype=np.int64)
    n_rem = np.empty(K, dtype=np.int64)
    _diff_counts(order, parent, indptr, indices, n_add, n_rem)
    add_ptr = np.zeros(K + 1, dtype=np.int64)
    rem_ptr = np.zeros(K + 1, dtype=np.int64)
    np.cumsum(n_add, out=add_ptr[1:])
    np.cumsum(n_rem, out=rem_ptr[1:])
    add_idx = np.empty(add_ptr[-1], dtype=np.int64)
    rem_idx = np.empty(rem_ptr[-1], dtype=np.int64)
    _diff_fill(order, parent, indptr, indices, add_ptr, add_idx, rem_ptr, rem_idx)
    cost = n_add + n_rem + (parent >= 0)
    # group whole trees into balanced chunks
    if n_chunks is None:
        n_chunks = 8 * numba.get_num_threads()
    cum = np.cumsum(cost)[tree_ptr[1:] - 1] if K else np.zeros(0)
    total = float(cum[-1]) if len(cum) else 0.0
    targets = total * np.arange(1, n_chunks) / n_chunks
    cut = np.searchsorted(cum, targets)
    chunk_ptr = np.unique(np.concatenate([[0], tree_ptr[1:][cut], [K]])).astype(np.int64)
    return SummationPlan(
        order=order,
        parent=parent,
        add_ptr=add_ptr,
        add_idx=add_idx,
        rem_ptr=rem_ptr,
        rem_idx=rem_idx,
        chunk_ptr=chunk_ptr,
        n_sets=K,
        n_items=int(n_items),
        n_trees=len(tree_ptr) - 1,
        direct_terms=int(sizes.sum()),
        plan_terms=int(cost.sum()),
        build_seconds=time.perf_counter() - t0,
    )


def summation_plan(
    clusters: Clusters,
    rest: np.ndarray | None = None,
    *,
    n_candidates: int = 8,
    max_tree: int | None = None,
) -> SummationPlan:
    """Fast-summation order of the clusters (sums over each cluster's member vertices).

    Candidate parents of cluster ``i`` are the ``n_candidates`` clusters of the same bone
    whose centres are nearest to its centre (positions from ``rest``; without ``rest``
    the centre's vertex index stands in, a weak proxy: pass ``rest``). Among candidates,
    the forest maximises the paper's gain ``2|ζk ∩ ζi| − |ζk| − 1`` greedily (Prim).
    ``max_tree`` caps a tree's size (default ``max(256, K // 32)``) so that chunks of
    trees run in parallel. The result is cached on the clusters when ``rest`` is given
    and the defaults are used.
    """
    default = n_candidates == 8 and max_tree is None
    if default and clusters._plan is not None and rest is not None:
        return clusters._plan
    if rest is None:
        pos = np.zeros((clusters.n_clusters, 3))
        pos[:, 0] = clusters.centres
    else:
        pos = as_points(rest, "rest")[clusters.centres]
    plan = _build_plan(
        clusters.indptr,
        clusters.indices,
        clusters.n_vertices,
        pos,
        clusters.bone,
        n_candidates=n_candidates,
        max_tree=max_tree,
    )
    if default and rest is not None:
        clusters._plan = plan
    return plan


# ====================================================================== shape matching


@njit(cache=True, parallel=True)
def _goal_terms(g, cg, vb, xr, m, out):
    for j in prange(g.shape[0]):
        b = vb[j]
        w = m[j]
        for r in range(3):
            gr = w * (g[j, r] - cg[b, r])
            out[j, r] = gr
            for c in range(3):
                out[j, 3 + 3 * r + c] = gr * xr[j, c]


@njit(cache=True, parallel=True, error_model="numpy")
def _cluster_matrices(S, M, Sx, A):
    """``A_i = Σ m g xr^T − ḡ_i (Σ m xr)^T`` (bone-local coordinates)."""
    for i in prange(S.shape[0]):
        inv = 1.0 / M[i]
        for r in range(3):
            gb = S[i, r] * inv
            for c in range(3):
                A[i, r, c] = S[i, 3 + 3 * r + c] - gb * Sx[i, c]


@njit(cache=True, parallel=True)
def _cluster_polar(A, R, newton):
    n = A.shape[0]
    for b in prange((n + 63) // 64):
        polar_rotations_block(A, R, newton, b * 64, min((b + 1) * 64, n))


@njit(cache=True, parallel=True, error_model="numpy")
def _cluster_finish(S, M, Sx, A, R, Apinv, beta, V):
    """``V_i = [T_i (9), ḡ_i − T_i x̄r_i (3)]``, ``T_i = (1−β) R_i + β A_i Aqq_i^+``."""
    for i in prange(S.shape[0]):
        inv = 1.0 / M[i]
        if beta > 0.0:
            for r in range(3):
                for c in range(3):
                    aff = 0.0
                    for t in range(3):
                        aff += A[i, r, t] * Apinv[i, t, c]
                    V[i, 3 * r + c] = (1.0 - beta) * R[i, r, c] + beta * aff
        else:
            for r in range(3):
                for c in range(3):
                    V[i, 3 * r + c] = R[i, r, c]
        for r in range(3):
            d = S[i, r] * inv
            for c in range(3):
                d -= V[i, 3 * r + c] * Sx[i, c] * inv
            V[i, 9 + r] = d


@njit(cache=True, parallel=True)
def _blend_back(B, xr, inv_count, cg, vb, x):
    for j in prange(B.shape[0]):
        b = vb[j]
        for r in range(3):
            v = B[j, 9 + r]
            for c in range(3):
                v += B[j, 3 * r + c] * xr[j, c]
            x[j, r] = v * inv_count[j] + cg[b, r]


@njit(cache=True)
def _bone_means_kernel(points, labels, out):
    cnt = np.zeros(out.shape[0])
    out[:] = 0.0
    for j in range(points.shape[0]):
        b = labels[j]
        cnt[b] += 1.0
        for r in range(3):
            out[b, r] += points[j, r]
    for b in range(out.shape[0]):
        if cnt[b] > 0:
            for r in range(3):
                out[b, r] /= cnt[b]


def _bone_means(points: np.ndarray, labels: np.ndarray, n_labels: int) -> np.ndarray:
    """Per-bone mean of ``points`` (n_labels, 3); labels in ``[0, n_labels)``."""
    out = np.empty((n_labels, 3))
    _bone_means_kernel(points, labels, out)
    return out


class ShapeMatcher:
    """Shape matching of goals on fixed clusters (paper eq. 1), reusable across iterations.

    Parameters
    ----------
    rest : (N, 3) reference positions ``xr`` (mm).
    masses : (N,) lumped masses ``m_j >= 0`` (e.g. Voronoi areas); each cluster needs a
        positive total.
    clusters : from :func:`build_clusters`.
    method : how the per-set sums are taken (all give the same result to rounding):

        * ``'fast'`` (default): the fast-summation plan (:func:`summation_plan`) in numba,
          for the cluster sums and for the back-sum over the clusters containing each
          vertex. The default because it was the fastest for every case measured
          (``benchmarks/bench_deform.py``, single-thread CPU ms per call, fast / direct /
          sparse: hand 7.2k vertices ~30 members 1.7 / 2.6 / 4.3, ~300 members
          1.0 / 19 / 21; rat-size 35k ~30 members 13 / 18 / 22, ~300 members
          15 / 107 / 111): it sums 77-99% fewer terms, and its cost barely grows with
          the cluster size.
        * ``'direct'``: plain CSR sums in a parallel numba loop (no plan).
        * ``'sparse'``: scipy sparse (cluster x vertex) products, the baseline.

        The rotations are the same numba Higham polar iteration in every method.
    affine_ratio : ``β`` in [0, 1] (SOFA's ``affineRatio``): each cluster's transform is
        ``(1 − β) R_i + β A_i (Aqq_i)^+`` with ``Aqq_i = Σ m (xr − x̄r)(xr − x̄r)^T`` (its
        pseudo-inverse, precomputed with the rest); ``β = 0`` (default) is the paper's
        rigid shape matching. ``β > 0`` does not reproduce rigid motions exactly on flat
        clusters (there ``A Aqq^+`` is the rotation times the projector on the plane).
    plan : an already built plan of ``clusters`` (else built here, and cached on them).

    Attributes
    ----------
    last_timing : dict of ms for the last :meth:`match` call (``'sums'``,
        ``'rotations'``, ``'back_sums'``, ``'total'``).
    last_newton_share : share of clusters whose rotation came from the Newton iteration
        (the rest from the SVD fallback) in the last call.
    """

    def __init__(
        self,
        rest: np.ndarray,
        masses: np.ndarray,
        clusters: Clusters,
        *,
        method: str = "fast",
        affine_ratio: float = 0.0,
        plan: SummationPlan | None = None,
    ) -> None:
        if method not in METHODS:
            raise TemplateError(f"method must be one of {METHODS} (got {method!r})")
        xr = as_points(rest, "rest")
        N = len(xr)
        if clusters.n_vertices != N:
            raise TemplateError(
                f"clusters were built for {clusters.n_vertices} vertices, rest has {N}: "
                "rebuild the clusters for this template"
            )
        clusters.validate()
        m = np.asarray(masses, dtype=np.float64)
        if m.shape != (N,) or not np.all(np.isfinite(m)) or np.any(m < 0):
            raise TemplateError(f"masses must be ({N},) finite and >= 0 (e.g. Voronoi areas)")
        beta = float(affine_ratio)
        if not 0.0 <= beta <= 1.0:
            raise TemplateError(f"affine_ratio must lie in [0, 1] (got {affine_ratio})")
        self.clusters = clusters
        self.method = method
        self.affine_ratio = beta
        self.masses = np.ascontiguousarray(m)
        _, self._vb = np.unique(clusters.vertex_bone, return_inverse=True)
        self._vb = self._vb.astype(np.int64)
        self._n_bones = int(self._vb.max()) + 1
        cnt = clusters.vertex_counts.astype(np.float64)
        self._inv_count = 1.0 / cnt
        self.last_timing: dict[str, float] = {}
        self.last_newton_share = 1.0

        P = clusters.membership()
        PT = P.T.tocsr()
        PT.sort_indices()
        self._P, self._PT = P, PT
        symmetric = np.array_equal(clusters.centres, np.arange(N)) and (
            np.array_equal(PT.indptr, P.indptr) and np.array_equal(PT.indices, P.indices)
        )
        self.symmetric = bool(symmetric)
        self.plan = self.back_plan = None
        if method == "fast":
            self.plan = plan if plan is not None else summation_plan(clusters, xr)
            if symmetric:
                self.back_plan = self.plan
            else:
                self.back_plan = _build_plan(
                    PT.indptr.astype(np.int64),
                    PT.indices.astype(np.int64),
                    clusters.n_clusters,
                    xr,
                    clusters.vertex_bone,
                )
        K = clusters.n_clusters
        self._Abuf = np.empty((K, 3, 3))
        self._Rbuf = np.empty((K, 3, 3))
        self._V = np.empty((K, 12))
        self._newton = np.empty(K, dtype=np.bool_)
        self.set_rest(xr)

    # ------------------------------------------------------------------ sums
    def _sum_clusters(self, values: np.ndarray) -> np.ndarray:
        if self.method == "fast":
            return self.plan.sum(values)
        if self.method == "direct":
            out = np.empty((self.clusters.n_clusters, values.shape[1]))
            _csr_sum(self.clusters.indptr, self.clusters.indices, values, out)
            return out
        return np.asarray(self._P @ values)

    def _sum_back(self, values: np.ndarray) -> np.ndarray:
        if self.method == "fast":
            return self.back_plan.sum(values)
        if self.method == "direct":
            out = np.empty((self.clusters.n_vertices, values.shape[1]))
            _csr_sum(
                self._PT.indptr.astype(np.int64), self._PT.indices.astype(np.int64), values, out
            )
            return out
        return np.asarray(self._PT @ values)

    # ------------------------------------------------------------------ API
    def set_rest(self, rest: np.ndarray) -> None:
        """New reference positions ``xr`` (plasticity): recompute the constant sums.

        ``M_i = Σ m``, ``Σ m xr`` (and, for ``affine_ratio > 0``, ``Aqq_i``) with direct
        parallel sums, in bone-local coordinates.
        """
        xr = as_points(rest, "rest")
        if xr.shape != (self.clusters.n_vertices, 3):
            raise TemplateError(f"rest must keep the shape {(self.clusters.n_vertices, 3)}")
        self.rest = xr
        self._origin = _bone_means(xr, self._vb, self._n_bones)
        self._xr_local = np.ascontiguousarray(xr - self._origin[self._vb])
        m = self.masses
        xl = self._xr_local
        cols = [m[:, None], m[:, None] * xl]
        if self.affine_ratio > 0:
            cols.append((m[:, None, None] * xl[:, :, None] * xl[:, None, :]).reshape(-1, 9))
        vals = np.ascontiguousarray(np.concatenate(cols, axis=1))
        S = np.empty((self.clusters.n_clusters, vals.shape[1]))
        _csr_sum(self.clusters.indptr, self.clusters.indices, vals, S)
        self._M = np.ascontiguousarray(S[:, 0])
        if np.any(self._M <= 0):
            i = int(np.flatnonzero(self._M <= 0)[0])
            raise TemplateError(
                f"cluster {i} (centred on vertex {self.clusters.centres[i]}) has zero total "
                "mass: give every vertex a positive mass (e.g. its Voronoi area)"
            )
        self._Sx = np.ascontiguousarray(S[:, 1:4])
        if self.affine_ratio > 0:
            xb = self._Sx / self._M[:, None]
            Aqq = S[:, 4:13].reshape(-1, 3, 3) - self._M[:, None, None] * (
                xb[:, :, None] * xb[:, None, :]
            )
            self._Apinv = np.ascontiguousarray(np.linalg.pinv(Aqq, rcond=1e-10, hermitian=True))
        else:
            self._Apinv = np.zeros((1, 3, 3))

    def match(self, goals: np.ndarray) -> np.ndarray:
        """Regularised positions ``x`` (N, 3) mm for the goals ``g = x + v`` (N, 3) mm."""
        t0 = time.perf_counter()
        g = as_points(goals, "goals")
        if g.shape != self.rest.shape:
            raise TemplateError(f"goals must have the shape of rest {self.rest.shape}")
        cg = _bone_means(g, self._vb, self._n_bones)
        terms = np.empty((len(g), 12))
        _goal_terms(g, cg, self._vb, self._xr_local, self.masses, terms)
        S = self._sum_clusters(terms)
        t1 = time.perf_counter()
        _cluster_matrices(S, self._M, self._Sx, self._Abuf)
        _cluster_polar(self._Abuf, self._Rbuf, self._newton)
        _cluster_finish(
            S, self._M, self._Sx, self._Abuf, self._Rbuf, self._Apinv, self.affine_ratio, self._V
        )
        t2 = time.perf_counter()
        B = np.ascontiguousarray(self._sum_back(self._V))
        x = np.empty_like(g)
        _blend_back(B, self._xr_local, self._inv_count, cg, self._vb, x)
        t3 = time.perf_counter()
        self.last_newton_share = float(self._newton.mean()) if len(self._newton) else 1.0
        self.last_timing = {
            "sums": 1e3 * (t1 - t0),
            "rotations": 1e3 * (t2 - t1),
            "back_sums": 1e3 * (t3 - t2),
            "total": 1e3 * (t3 - t0),
        }
        return x

    @property
    def rotations(self) -> np.ndarray:
        """(K, 3, 3) cluster rotations ``R_i`` of the last :meth:`match` call."""
        return self._Rbuf.copy()


def shape_match_reference(
    rest: np.ndarray,
    masses: np.ndarray,
    clusters: Clusters,
    goals: np.ndarray,
    affine_ratio: float = 0.0,
) -> np.ndarray:
    """Slow, obviously correct shape matching (a Python loop over clusters, numpy SVD)."""
    xr = np.asarray(rest, dtype=np.float64)
    g = np.asarray(goals, dtype=np.float64)
    m = np.asarray(masses, dtype=np.float64)
    acc = np.zeros_like(xr)
    cnt = np.zeros(len(xr))
    for i in range(clusters.n_clusters):
        idx = clusters.members(i)
        w = m[idx]
        xb = (w[:, None] * xr[idx]).sum(0) / w.sum()
        gb = (w[:, None] * g[idx]).sum(0) / w.sum()
        p, q = xr[idx] - xb, g[idx] - gb
        A = (w[:, None] * q).T @ p
        U, _s, Vt = np.linalg.svd(A)
        D = np.diag([1.0, 1.0, 1.0 if np.linalg.det(U @ Vt) >= 0 else -1.0])
        T = U @ D @ Vt
        if affine_ratio > 0:
            Aqq = (w[:, None] * p).T @ p
            T = (1 - affine_ratio) * T + affine_ratio * A @ np.linalg.pinv(
                Aqq, rcond=1e-10, hermitian=True
            )
        acc[idx] += p @ T.T + gb
        cnt[idx] += 1
    return acc / cnt[:, None]


def apply_plasticity(rest: np.ndarray, current: np.ndarray, rate: float = 1.0) -> np.ndarray:
    """New reference positions ``xr + rate (x − xr)`` (mm); ``rate = 1`` makes ``x`` the rest.

    After calling, give the result to :meth:`ShapeMatcher.set_rest`.
    """
    xr = as_points(rest, "rest")
    x = as_points(current, "current")
    if x.shape != xr.shape:
        raise TemplateError(f"current {x.shape} and rest {xr.shape} must have the same shape")
    rate = float(rate)
    if not 0.0 <= rate <= 1.0:
        raise TemplateError(f"plasticity rate must lie in [0, 1] (got {rate})")
    if rate == 1.0:
        return x.copy()  # exactly x (xr + (x - xr) can differ from x by rounding)
    return xr + rate * (x - xr)
