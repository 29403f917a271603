"""Exact closest points on triangle meshes: a numba AABB tree (BVH), and a slow reference.

For a query point ``p`` and a mesh with triangles ``(a_f, b_f, c_f)`` the answer is

    f* = argmin_f  min_{q in T_f} |p - q|,    q* = u a + v b + w c,   u + v + w = 1, u, v, w >= 0,

The tree (binned-SAH AABB hierarchy, leaves of ``leaf_size`` triangles, children stored
side by side) is traversed per point with an explicit stack, nearer child first, pruning
every box farther than the best squared distance so far. Inside the search, a nearly
branch-free kernel gives each triangle's squared distance as the minimum over its three
clamped edge projections and (when inside and non-degenerate) its plane projection:
every candidate is a point of the triangle, so it never under-estimates. The winning
triangle is then evaluated once more with Ericson's region method (Real-Time Collision
Detection, 5.1.5), with an explicit fallback to the three edges for degenerate
(zero-area, collinear, duplicate-vertex) triangles, which gives the reported point,
distance and barycentrics. Distances are in the units of the input (mm in skelmorph).
Everything is float64; the queries run in parallel over points (numba ``prange``), on one
thread for small queries (:func:`skelmorph.geometry.threads.threads_for`).

The tree is built once per topology and *refit* (bounds recomputed, O(m)) when vertices
move, which is what the backward query onto a deforming template needs every iteration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from skelmorph.geometry.mesh import as_points
from skelmorph.geometry.threads import threads_for
from skelmorph.model import TemplateError

__all__ = [
    "ClosestPoints",
    "TriangleBVH",
    "closest_on_triangles_reference",
    "closest_points_reference",
    "point_triangle_closest",
]

# Triangles with |ab x ac|^2 <= _DEGENERATE_REL * (|ab|^2 + |ac|^2)^2 are treated as segments
# (sin of the smallest angle below ~1e-8): the face-region division would be meaningless.
_DEGENERATE_REL = 1e-16
_BLOCK = 64  # points per parallel work item (one traversal stack per item)


@dataclass
class ClosestPoints:
    """Closest points on a triangle mesh, one per query point.

    Attributes
    ----------
    points : (P, 3) float64
        Closest surface points ``q = sum_k barycentric[k] * vertices[faces[face, k]]``.
    distance : (P,) float64
        ``|p - q|``; ``inf`` where nothing lies within ``max_distance``.
    face : (P,) int64
        Index of the triangle holding ``q``; ``-1`` where nothing lies within range.
    barycentric : (P, 3) float64
        Weights of the face's three vertices (non-negative, sum 1); ``nan`` where face = -1.
    """

    points: np.ndarray
    distance: np.ndarray
    face: np.ndarray
    barycentric: np.ndarray

    def __len__(self) -> int:
        return len(self.distance)


# --------------------------------------------------------------------------------------
# Point-triangle kernel
# --------------------------------------------------------------------------------------


@nb.njit(cache=True, inline="always")
def _segment_closest(px, py, pz, ax, ay, az, bx, by, bz):
    """Parameter t in [0, 1] of the closest point a + t (b - a) and its squared distance."""
    ex = bx - ax
    ey = by - ay
    ez = bz - az
    ee = ex * ex + ey * ey + ez * ez
    t = 0.0
    if ee > 0.0:
        t = ((px - ax) * ex + (py - ay) * ey + (pz - az) * ez) / ee
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
    dx = ax + t * ex - px
    dy = ay + t * ey - py
    dz = az + t * ez - pz
    return t, dx * dx + dy * dy + dz * dz


@nb.njit(cache=True)
def _degenerate_closest(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Closest point on the union of the three edges (for zero-area triangles)."""
    t, d2 = _segment_closest(px, py, pz, ax, ay, az, bx, by, bz)
    best = d2
    u = 1.0 - t
    v = t
    w = 0.0
    t, d2 = _segment_closest(px, py, pz, bx, by, bz, cx, cy, cz)
    if d2 < best:
        best = d2
        u = 0.0
        v = 1.0 - t
        w = t
    t, d2 = _segment_closest(px, py, pz, cx, cy, cz, ax, ay, az)
    if d2 < best:
        best = d2
        u = t
        v = 0.0
        w = 1.0 - t
    return best, u, v, w


@nb.njit(cache=True)
def _triangle_closest(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Squared distance and barycentric (u, v, w) of the closest point of triangle abc to p.

    Ericson's Voronoi-region method; degenerate triangles fall back to their edges.
    """
    abx = bx - ax
    aby = by - ay
    abz = bz - az
    acx = cx - ax
    acy = cy - ay
    acz = cz - az
    nx = aby * acz - abz * acy
    ny = abz * acx - abx * acz
    nz = abx * acy - aby * acx
    n2 = nx * nx + ny * ny + nz * nz
    s = abx * abx + aby * aby + abz * abz + acx * acx + acy * acy + acz * acz
    if n2 <= _DEGENERATE_REL * s * s:
        return _degenerate_closest(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz)

    apx = px - ax
    apy = py - ay
    apz = pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    u = 1.0
    v = 0.0
    w = 0.0
    if d1 <= 0.0 and d2 <= 0.0:
        pass  # vertex a
    else:
        bpx = px - bx
        bpy = py - by
        bpz = pz - bz
        d3 = abx * bpx + aby * bpy + abz * bpz
        d4 = acx * bpx + acy * bpy + acz * bpz
        if d3 >= 0.0 and d4 <= d3:
            u = 0.0  # vertex b
            v = 1.0
        else:
            vc = d1 * d4 - d3 * d2
            if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
                t = d1 / (d1 - d3)  # edge ab; d1 - d3 = |ab|^2 > 0
                u = 1.0 - t
                v = t
            else:
                cpx = px - cx
                cpy = py - cy
                cpz = pz - cz
                d5 = abx * cpx + aby * cpy + abz * cpz
                d6 = acx * cpx + acy * cpy + acz * cpz
                if d6 >= 0.0 and d5 <= d6:
                    u = 0.0  # vertex c
                    w = 1.0
                else:
                    vb = d5 * d2 - d1 * d6
                    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
                        t = d2 / (d2 - d6)  # edge ac
                        u = 1.0 - t
                        w = t
                    else:
                        va = d3 * d6 - d5 * d4
                        e1 = d4 - d3
                        e2 = d5 - d6
                        if va <= 0.0 and e1 >= 0.0 and e2 >= 0.0:
                            t = e1 / (e1 + e2)  # edge bc
                            u = 0.0
                            v = 1.0 - t
                            w = t
                        else:
                            den = va + vb + vc
                            if va < 0.0 or vb < 0.0 or vc < 0.0 or not (den > 0.0):
                                # rounding put us in no region cleanly: use the edges
                                return _degenerate_closest(
                                    px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz
                                )
                            v = vb / den
                            w = vc / den
                            u = 1.0 - v - w
                            if u < 0.0:
                                u = 0.0
    qx = u * ax + v * bx + w * cx - px
    qy = u * ay + v * by + w * cy - py
    qz = u * az + v * bz + w * cz - pz
    return qx * qx + qy * qy + qz * qz, u, v, w


@nb.njit(cache=True)
def _triangles_closest_batch(points, tri):
    """Kernel for :func:`point_triangle_closest`: one point against one triangle each."""
    n = points.shape[0]
    d2 = np.empty(n)
    bary = np.empty((n, 3))
    for i in range(n):
        d, u, v, w = _triangle_closest(
            points[i, 0], points[i, 1], points[i, 2],
            tri[i, 0], tri[i, 1], tri[i, 2], tri[i, 3], tri[i, 4], tri[i, 5],
            tri[i, 6], tri[i, 7], tri[i, 8],
        )  # fmt: skip
        d2[i] = d
        bary[i, 0] = u
        bary[i, 1] = v
        bary[i, 2] = w
    return d2, bary


def point_triangle_closest(points: np.ndarray, triangles: np.ndarray):
    """Closest point of triangle ``triangles[i]`` (shape (P, 3, 3)) to ``points[i]``.

    Returns ``(distance (P,), barycentric (P, 3))``: the same kernel the tree uses.
    """
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    t = np.ascontiguousarray(triangles, dtype=np.float64).reshape(-1, 9)
    if len(p) != len(t):
        raise TemplateError(
            f"point_triangle_closest: {len(p)} points but {len(t)} triangles; give one each"
        )
    d2, bary = _triangles_closest_batch(p, t)
    return np.sqrt(d2), bary


# --------------------------------------------------------------------------------------
# Tree construction
# --------------------------------------------------------------------------------------


@nb.njit(cache=True)
def _select(order, keys, lo, hi, k):
    """Reorder ``order[lo:hi]`` so that ``keys[order[k]]`` is the k-th smallest (quickselect)."""
    hi = hi - 1
    while hi > lo:
        mid = (lo + hi) // 2
        # median of three as pivot
        a = keys[order[lo]]
        b = keys[order[mid]]
        c = keys[order[hi]]
        if a < b:
            if b < c:
                pivot = b
            elif a < c:
                pivot = c
            else:
                pivot = a
        else:
            if a < c:
                pivot = a
            elif b < c:
                pivot = c
            else:
                pivot = b
        i = lo
        j = hi
        while i <= j:
            while keys[order[i]] < pivot:
                i += 1
            while keys[order[j]] > pivot:
                j -= 1
            if i <= j:
                tmp = order[i]
                order[i] = order[j]
                order[j] = tmp
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return


@nb.njit(cache=True)
def _face_boxes(vertices, faces):
    """Per-face box corners and box centres, each (m, 3)."""
    m = faces.shape[0]
    fmin = np.empty((m, 3))
    fmax = np.empty((m, 3))
    cen = np.empty((m, 3))
    for f in range(m):
        a = faces[f, 0]
        b = faces[f, 1]
        c = faces[f, 2]
        for k in range(3):
            lo = min(vertices[a, k], vertices[b, k], vertices[c, k])
            hi = max(vertices[a, k], vertices[b, k], vertices[c, k])
            fmin[f, k] = lo
            fmax[f, k] = hi
            cen[f, k] = 0.5 * (lo + hi)
    return fmin, fmax, cen


@nb.njit(cache=True)
def _build_tree(centroids, fmin, fmax, leaf_size, sah, n_bins):
    """Top-down build; returns (order, left, first, count, n_nodes, depth).

    Node ``i`` is a leaf when ``count[i] > 0`` (faces ``order[first:first+count]``), else
    its children are ``left[i]`` and ``left[i] + 1``. Children always follow their parent,
    so bounds can be refit in one reverse sweep.
    """
    m = centroids.shape[0]
    order = np.arange(m)
    max_nodes = max(2 * m, 1)
    left = np.full(max_nodes, -1, dtype=np.int64)
    first = np.zeros(max_nodes, dtype=np.int64)
    count = np.zeros(max_nodes, dtype=np.int64)
    st_node = np.empty(max_nodes + 1, dtype=np.int64)
    st_lo = np.empty(max_nodes + 1, dtype=np.int64)
    st_hi = np.empty(max_nodes + 1, dtype=np.int64)
    st_depth = np.empty(max_nodes + 1, dtype=np.int64)
    keys = np.empty(m)
    bin_count = np.zeros(n_bins, dtype=np.int64)
    bin_lo = np.empty((n_bins, 3))
    bin_hi = np.empty((n_bins, 3))
    right_area = np.empty(n_bins)
    right_count = np.empty(n_bins, dtype=np.int64)
    n_nodes = 1
    depth = 1
    top = 0
    if m == 0:
        return order, left, first, count, 1, 1
    st_node[0] = 0
    st_lo[0] = 0
    st_hi[0] = m
    st_depth[0] = 1
    top = 1
    while top > 0:
        top -= 1
        node = st_node[top]
        lo = st_lo[top]
        hi = st_hi[top]
        dep = st_depth[top]
        if dep > depth:
            depth = dep
        cnt = hi - lo
        if cnt <= leaf_size:
            first[node] = lo
            count[node] = cnt
            continue
        cmin0 = np.inf
        cmin1 = np.inf
        cmin2 = np.inf
        cmax0 = -np.inf
        cmax1 = -np.inf
        cmax2 = -np.inf
        for i in range(lo, hi):
            f = order[i]
            cmin0 = min(cmin0, centroids[f, 0])
            cmin1 = min(cmin1, centroids[f, 1])
            cmin2 = min(cmin2, centroids[f, 2])
            cmax0 = max(cmax0, centroids[f, 0])
            cmax1 = max(cmax1, centroids[f, 1])
            cmax2 = max(cmax2, centroids[f, 2])
        ext0 = cmax0 - cmin0
        ext1 = cmax1 - cmin1
        ext2 = cmax2 - cmin2
        axis = 0
        ext = ext0
        cmin = cmin0
        if ext1 > ext:
            axis = 1
            ext = ext1
            cmin = cmin1
        if ext2 > ext:
            axis = 2
            ext = ext2
            cmin = cmin2
        mid = lo + cnt // 2
        if ext > 0.0:
            split_done = False
            if sah:
                # binned surface-area heuristic along the longest centroid axis
                scale = n_bins * (1.0 - 1e-9) / ext
                for b in range(n_bins):
                    bin_count[b] = 0
                    for k in range(3):
                        bin_lo[b, k] = np.inf
                        bin_hi[b, k] = -np.inf
                for i in range(lo, hi):
                    f = order[i]
                    b = int((centroids[f, axis] - cmin) * scale)
                    if b >= n_bins:
                        b = n_bins - 1
                    bin_count[b] += 1
                    for k in range(3):
                        bin_lo[b, k] = min(bin_lo[b, k], fmin[f, k])
                        bin_hi[b, k] = max(bin_hi[b, k], fmax[f, k])
                # sweep from the right: area and count of bins b..n_bins-1
                rl0 = np.inf
                rl1 = np.inf
                rl2 = np.inf
                rh0 = -np.inf
                rh1 = -np.inf
                rh2 = -np.inf
                rc = 0
                for b in range(n_bins - 1, 0, -1):
                    rc += bin_count[b]
                    if bin_count[b] > 0:
                        rl0 = min(rl0, bin_lo[b, 0])
                        rl1 = min(rl1, bin_lo[b, 1])
                        rl2 = min(rl2, bin_lo[b, 2])
                        rh0 = max(rh0, bin_hi[b, 0])
                        rh1 = max(rh1, bin_hi[b, 1])
                        rh2 = max(rh2, bin_hi[b, 2])
                    right_count[b] = rc
                    if rc > 0:
                        dx = rh0 - rl0
                        dy = rh1 - rl1
                        dz = rh2 - rl2
                        right_area[b] = dx * dy + dy * dz + dz * dx
                    else:
                        right_area[b] = 0.0
                ll0 = np.inf
                ll1 = np.inf
                ll2 = np.inf
                lh0 = -np.inf
                lh1 = -np.inf
                lh2 = -np.inf
                lc = 0
                best_cost = np.inf
                best_bin = -1
                for b in range(n_bins - 1):
                    lc += bin_count[b]
                    if bin_count[b] > 0:
                        ll0 = min(ll0, bin_lo[b, 0])
                        ll1 = min(ll1, bin_lo[b, 1])
                        ll2 = min(ll2, bin_lo[b, 2])
                        lh0 = max(lh0, bin_hi[b, 0])
                        lh1 = max(lh1, bin_hi[b, 1])
                        lh2 = max(lh2, bin_hi[b, 2])
                    rcb = right_count[b + 1]
                    if lc == 0 or rcb == 0:
                        continue
                    dx = lh0 - ll0
                    dy = lh1 - ll1
                    dz = lh2 - ll2
                    cost = (dx * dy + dy * dz + dz * dx) * lc + right_area[b + 1] * rcb
                    if cost < best_cost:
                        best_cost = cost
                        best_bin = b
                if best_bin >= 0:
                    # partition: faces in bins <= best_bin go left
                    i = lo
                    j = hi - 1
                    while i <= j:
                        f = order[i]
                        b = int((centroids[f, axis] - cmin) * scale)
                        if b >= n_bins:
                            b = n_bins - 1
                        if b <= best_bin:
                            i += 1
                        else:
                            order[i] = order[j]
                            order[j] = f
                            j -= 1
                    if i > lo and i < hi:
                        mid = i
                        split_done = True
            if not split_done:
                for i in range(lo, hi):
                    keys[order[i]] = centroids[order[i], axis]
                _select(order, keys, lo, hi, mid)
        # else: all centroids coincide, split by count in the current order
        c0 = n_nodes
        n_nodes += 2
        left[node] = c0
        count[node] = 0
        st_node[top] = c0 + 1
        st_lo[top] = mid
        st_hi[top] = hi
        st_depth[top] = dep + 1
        top += 1
        st_node[top] = c0
        st_lo[top] = lo
        st_hi[top] = mid
        st_depth[top] = dep + 1
        top += 1
    return order, left, first, count, n_nodes, depth


_TRI_COLS = 16  # a(3), e0 = b - a (3), e1 = c - a (3), 1/|e0|^2, 1/|e1|^2, 1/|c - b|^2,
# 1/|e0 x e1|^2 (0 when degenerate), e0.e0, e0.e1, e1.e1: 128 bytes per triangle


@nb.njit(cache=True)
def _refit(vertices, faces, order, left, first, count, n_nodes, leaves, tri, box):
    """Fill leaf-ordered per-triangle search data ``tri`` and recompute node boxes ``box``.

    ``tri[i]`` describes face ``order[i]`` (see ``_TRI_COLS``); ``box[j] = (min, max)``.
    Triangles and leaves first, then inner nodes children-first (children follow parents).
    Serial on purpose: ~0.3 ms for 14k faces, less than a parallel region costs on a busy
    2-core machine.
    """
    m = order.shape[0]
    for i in range(m):
        f = order[i]
        a = faces[f, 0]
        b = faces[f, 1]
        c = faces[f, 2]
        ax = vertices[a, 0]
        ay = vertices[a, 1]
        az = vertices[a, 2]
        e0x = vertices[b, 0] - ax
        e0y = vertices[b, 1] - ay
        e0z = vertices[b, 2] - az
        e1x = vertices[c, 0] - ax
        e1y = vertices[c, 1] - ay
        e1z = vertices[c, 2] - az
        d00 = e0x * e0x + e0y * e0y + e0z * e0z
        d01 = e0x * e1x + e0y * e1y + e0z * e1z
        d11 = e1x * e1x + e1y * e1y + e1z * e1z
        e2x = vertices[c, 0] - vertices[b, 0]
        e2y = vertices[c, 1] - vertices[b, 1]
        e2z = vertices[c, 2] - vertices[b, 2]
        d22 = e2x * e2x + e2y * e2y + e2z * e2z
        nx = e0y * e1z - e0z * e1y
        ny = e0z * e1x - e0x * e1z
        nz = e0x * e1y - e0y * e1x
        n2 = nx * nx + ny * ny + nz * nz
        s = d00 + d11
        tri[i, 0] = ax
        tri[i, 1] = ay
        tri[i, 2] = az
        tri[i, 3] = e0x
        tri[i, 4] = e0y
        tri[i, 5] = e0z
        tri[i, 6] = e1x
        tri[i, 7] = e1y
        tri[i, 8] = e1z
        tri[i, 9] = 1.0 / d00 if d00 > 0.0 else 0.0
        tri[i, 10] = 1.0 / d11 if d11 > 0.0 else 0.0
        tri[i, 11] = 1.0 / d22 if d22 > 0.0 else 0.0
        tri[i, 12] = 1.0 / n2 if n2 > _DEGENERATE_REL * s * s else 0.0
        tri[i, 13] = d00
        tri[i, 14] = d01
        tri[i, 15] = d11
    for k in range(leaves.shape[0]):
        node = leaves[k]
        c = count[node]
        lo0 = np.inf
        lo1 = np.inf
        lo2 = np.inf
        hi0 = -np.inf
        hi1 = -np.inf
        hi2 = -np.inf
        s0 = first[node]
        for i in range(s0, s0 + c):
            f = order[i]
            for j in range(3):
                vi = faces[f, j]
                x = vertices[vi, 0]
                y = vertices[vi, 1]
                z = vertices[vi, 2]
                lo0 = min(lo0, x)
                lo1 = min(lo1, y)
                lo2 = min(lo2, z)
                hi0 = max(hi0, x)
                hi1 = max(hi1, y)
                hi2 = max(hi2, z)
        box[node, 0] = lo0
        box[node, 1] = lo1
        box[node, 2] = lo2
        box[node, 3] = hi0
        box[node, 4] = hi1
        box[node, 5] = hi2
    for node in range(n_nodes - 1, -1, -1):
        if count[node] == 0:
            a = left[node]
            b = a + 1
            for j in range(3):
                box[node, j] = min(box[a, j], box[b, j])
                box[node, 3 + j] = max(box[a, 3 + j], box[b, 3 + j])


# --------------------------------------------------------------------------------------
# Queries
# --------------------------------------------------------------------------------------


@nb.njit(cache=True, inline="always")
def _box_d2(box, node, px, py, pz):
    """Squared distance from p to the box of ``node`` (0 inside); branch-free."""
    t0 = max(box[node, 0] - px, px - box[node, 3], 0.0)
    t1 = max(box[node, 1] - py, py - box[node, 4], 0.0)
    t2 = max(box[node, 2] - pz, pz - box[node, 5], 0.0)
    return t0 * t0 + t1 * t1 + t2 * t2


@nb.njit(cache=True, inline="always")
def _search_d2(px, py, pz, tri, i):
    """Squared distance from p to leaf triangle ``i``, nearly branch-free (search only).

    min over: the three edges (clamped projections) and, when the plane projection has
    barycentrics in [0, 1] and the triangle is not degenerate, the projection itself.
    Every candidate is a point of the triangle, so this is never below the true distance.
    """
    rx = px - tri[i, 0]
    ry = py - tri[i, 1]
    rz = pz - tri[i, 2]
    e0x = tri[i, 3]
    e0y = tri[i, 4]
    e0z = tri[i, 5]
    e1x = tri[i, 6]
    e1y = tri[i, 7]
    e1z = tri[i, 8]
    d20 = rx * e0x + ry * e0y + rz * e0z
    d21 = rx * e1x + ry * e1y + rz * e1z
    t = min(max(d20 * tri[i, 9], 0.0), 1.0)
    fx = rx - t * e0x
    fy = ry - t * e0y
    fz = rz - t * e0z
    best = fx * fx + fy * fy + fz * fz
    t = min(max(d21 * tri[i, 10], 0.0), 1.0)
    fx = rx - t * e1x
    fy = ry - t * e1y
    fz = rz - t * e1z
    best = min(best, fx * fx + fy * fy + fz * fz)
    rbx = rx - e0x
    rby = ry - e0y
    rbz = rz - e0z
    e2x = e1x - e0x
    e2y = e1y - e0y
    e2z = e1z - e0z
    t = min(max((rbx * e2x + rby * e2y + rbz * e2z) * tri[i, 11], 0.0), 1.0)
    fx = rbx - t * e2x
    fy = rby - t * e2y
    fz = rbz - t * e2z
    best = min(best, fx * fx + fy * fy + fz * fz)
    inv = tri[i, 12]
    v = (tri[i, 15] * d20 - tri[i, 14] * d21) * inv
    w = (tri[i, 13] * d21 - tri[i, 14] * d20) * inv
    if v >= 0.0 and w >= 0.0 and v + w <= 1.0 and inv > 0.0:
        fx = rx - v * e0x - w * e1x
        fy = ry - v * e0y - w * e1y
        fz = rz - v * e0z - w * e1z
        best = min(best, fx * fx + fy * fy + fz * fz)
    return best


@nb.njit(cache=True, parallel=True)
def _query(
    points, tri, order, inv_order, box, left, first, count, depth, max_d2, hints, use_hints,
    faces, vertices,
):  # fmt: skip
    """Nearest triangle per point: iterative depth-first traversal, nearer child first.

    Returns (closest points, distance, face, barycentric); face -1 (distance inf, nan
    elsewhere) when no triangle lies within ``max_d2``.
    """
    n = points.shape[0]
    out_face = np.full(n, -1, dtype=np.int64)
    q = np.full((n, 3), np.nan)
    bary = np.full((n, 3), np.nan)
    dist = np.full(n, np.inf)
    n_blocks = (n + _BLOCK - 1) // _BLOCK
    stack_size = depth + 4
    m = tri.shape[0]
    for blk in nb.prange(n_blocks):
        st_node = np.empty(stack_size, dtype=np.int64)
        st_d2 = np.empty(stack_size)
        for p in range(blk * _BLOCK, min(n, (blk + 1) * _BLOCK)):
            px = points[p, 0]
            py = points[p, 1]
            pz = points[p, 2]
            best = max_d2  # strict "<" below: callers pass nextafter(max_distance^2, inf)
            bf = -1
            if use_hints:
                h = hints[p]
                if h >= 0 and h < m:
                    i = inv_order[h]
                    d = _search_d2(px, py, pz, tri, i)
                    if d < best:
                        best = d
                        bf = i
            top = 0
            node = 0
            if _box_d2(box, 0, px, py, pz) >= best:
                node = -1
            while node >= 0:
                c = count[node]
                if c > 0:
                    s = first[node]
                    for i in range(s, s + c):
                        d = _search_d2(px, py, pz, tri, i)
                        if d < best:
                            best = d
                            bf = i
                    node = -1
                else:
                    a = left[node]
                    b = a + 1
                    da = _box_d2(box, a, px, py, pz)
                    db = _box_d2(box, b, px, py, pz)
                    if db < da:
                        t = a
                        a = b
                        b = t
                        td = da
                        da = db
                        db = td
                    if da < best:
                        if db < best:
                            st_node[top] = b
                            st_d2[top] = db
                            top += 1
                        node = a
                        continue
                    node = -1
                # pop the next node still worth visiting
                while top > 0:
                    top -= 1
                    if st_d2[top] < best:
                        node = st_node[top]
                        break
            if bf >= 0:
                f = order[bf]
                out_face[p] = f
                _finish_point(p, points, f, faces, vertices, q, dist, bary)
    return q, dist, out_face, bary


@nb.njit(cache=True, inline="always")
def _finish_point(p, points, f, faces, vertices, q, dist, bary):
    """Exact closest point of face ``f`` to point ``p`` by Ericson's regions, into the outputs."""
    a = faces[f, 0]
    b = faces[f, 1]
    c = faces[f, 2]
    d2, u, v, w = _triangle_closest(
        points[p, 0], points[p, 1], points[p, 2],
        vertices[a, 0], vertices[a, 1], vertices[a, 2],
        vertices[b, 0], vertices[b, 1], vertices[b, 2],
        vertices[c, 0], vertices[c, 1], vertices[c, 2],
    )  # fmt: skip
    bary[p, 0] = u
    bary[p, 1] = v
    bary[p, 2] = w
    for k in range(3):
        q[p, k] = u * vertices[a, k] + v * vertices[b, k] + w * vertices[c, k]
    dist[p] = np.sqrt(d2)




def _as_faces(faces: np.ndarray, n_vertices: int, what: str) -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise TemplateError(f"{what}: faces must have shape (m, 3), got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise TemplateError(f"{what}: faces must be integer vertex indices, got {f.dtype}")
    f = np.ascontiguousarray(f, dtype=np.int64)
    if f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise TemplateError(
            f"{what}: face indices must lie in [0, {n_vertices}), got [{f.min()}, {f.max()}]"
        )
    return f


def _as_points(points: np.ndarray, what: str) -> np.ndarray:
    """Query points (P, 3), a single (3,) point as one row."""
    p = np.asarray(points, dtype=np.float64)
    return as_points(p[None, :] if p.shape == (3,) else p, f"{what} query points")


class TriangleBVH:
    """Axis-aligned bounding-box tree over a triangle mesh, for exact closest points.

    Parameters
    ----------
    vertices : (n, 3) float
        Vertex positions (mm).
    faces : (m, 3) int
        Triangles as vertex indices. Degenerate triangles are allowed.
    leaf_size : int
        Maximal number of triangles per leaf.
    split : {"sah", "median"}
        Binned surface-area heuristic (default; faster queries) or object-median split
        along the longest centroid axis (slightly faster build).

    Notes
    -----
    Build is O(m log m); :meth:`refit` keeps the tree's topology and recomputes the boxes in
    O(m), which stays exact (only looser) after any motion of the vertices.
    """

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        leaf_size: int = 4,
        split: str = "sah",
    ) -> None:
        v = as_points(vertices, "TriangleBVH vertices")
        f = _as_faces(faces, len(v), "TriangleBVH")
        if len(f) == 0:
            raise TemplateError("TriangleBVH: the mesh has no faces; give at least one triangle")
        if int(leaf_size) < 1:
            raise TemplateError(f"TriangleBVH: leaf_size must be >= 1, got {leaf_size}")
        if split not in ("sah", "median"):
            raise TemplateError(f"TriangleBVH: split must be 'sah' or 'median', got {split!r}")
        self.faces = f
        self.n_vertices = len(v)
        self.leaf_size = int(leaf_size)
        self.split = split
        fmin, fmax, centroids = _face_boxes(v, f)
        order, left, first, count, n_nodes, depth = _build_tree(
            centroids, fmin, fmax, self.leaf_size, split == "sah", 12
        )
        self._order = order
        self._inv_order = np.empty_like(order)
        self._inv_order[order] = np.arange(len(order))
        self._left = left[:n_nodes].copy()
        self._first = first[:n_nodes].copy()
        self._count = count[:n_nodes].copy()
        self.n_nodes = int(n_nodes)
        self._leaves = np.flatnonzero(self._count > 0).astype(np.int64)
        self.depth = int(depth)
        self._tri = np.empty((len(f), _TRI_COLS))
        self._box = np.empty((self.n_nodes, 6))
        self.vertices = v
        self._refit_arrays()

    def _refit_arrays(self) -> None:
        _refit(
            self.vertices, self.faces, self._order, self._left, self._first, self._count,
            self.n_nodes, self._leaves, self._tri, self._box,
        )  # fmt: skip
        diag2 = float(np.sum((self._box[0, 3:] - self._box[0, :3]) ** 2))
        self._slack2 = 1e-12 * diag2 + 1e-300

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def refit(self, vertices: np.ndarray) -> None:
        """Move the vertices (same topology) and recompute all bounds, O(m)."""
        v = as_points(vertices, "TriangleBVH.refit vertices")
        if len(v) != self.n_vertices:
            raise TemplateError(
                f"TriangleBVH.refit: expected {self.n_vertices} vertices, got {len(v)}; "
                "build a new tree for a different mesh"
            )
        self.vertices = v
        self._refit_arrays()

    def query(
        self,
        points: np.ndarray,
        *,
        max_distance: float = np.inf,
        hint_faces: np.ndarray | None = None,
    ) -> ClosestPoints:
        """Exact closest points of the mesh to ``points`` (P, 3).

        ``max_distance`` (mm): points with no surface within it get distance inf, face -1.
        ``hint_faces`` (P,) int: a face per point (e.g. last iteration's answer; -1 or any
        out-of-range index for none) whose distance seeds the search bound. It never changes
        the distance found, only the time (~10% fewer nodes visited on coherent iterations).
        """
        p = _as_points(points, "TriangleBVH.query")
        max_distance = float(max_distance)
        if not (max_distance >= 0):
            raise TemplateError(f"TriangleBVH.query: max_distance must be >= 0, got {max_distance}")
        if np.isfinite(max_distance):
            # the search kernel's rounding differs from the exact kernel's by ~eps * size^2:
            # search with some slack, then keep exactly the answers within max_distance
            max_d2 = max_distance * max_distance * (1.0 + 1e-9) + self._slack2
        else:
            max_d2 = np.inf
        if hint_faces is None:
            hints = np.empty(0, dtype=np.int64)
            use = False
        else:
            hints = np.ascontiguousarray(hint_faces, dtype=np.int64).reshape(-1)
            if len(hints) != len(p):
                raise TemplateError(
                    f"TriangleBVH.query: hint_faces has {len(hints)} entries for {len(p)} points"
                )
            use = True
        with threads_for(len(p)):  # points are independent: same answer on any threads
            q, dist, face, bary = _query(
                p, self._tri, self._order, self._inv_order, self._box, self._left,
                self._first, self._count, self.depth, max_d2, hints, use, self.faces,
                self.vertices,
            )  # fmt: skip
        if np.isfinite(max_distance):
            out = dist > max_distance
            if out.any():
                q[out] = np.nan
                bary[out] = np.nan
                dist[out] = np.inf
                face[out] = -1
        return ClosestPoints(points=q, distance=dist, face=face, barycentric=bary)


# --------------------------------------------------------------------------------------
# Slow reference
# --------------------------------------------------------------------------------------


def closest_on_segment_reference(rx, ry, rz, ex, ey, ez):
    """Clamped parameter t and squared distance from r to the segment 0 -> e (componentwise)."""
    ee = ex * ex + ey * ey + ez * ez
    safe = np.where(ee > 0, ee, 1.0)
    t = np.where(ee > 0, np.clip((rx * ex + ry * ey + rz * ez) / safe, 0.0, 1.0), 0.0)
    fx, fy, fz = rx - t * ex, ry - t * ey, rz - t * ez
    return t, fx * fx + fy * fy + fz * fz


def _brute_candidates(p, a, b, c, want_bary=True):
    """Squared distance and barycentrics of p's closest point on triangles abc.

    Arguments broadcast against each other (last axis = xyz). The closest point is the
    orthogonal projection onto the plane when its barycentrics are all >= 0 and the
    triangle is not degenerate; otherwise the nearest of the three edges' closest points.
    """
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    e0x, e0y, e0z = b[..., 0] - ax, b[..., 1] - ay, b[..., 2] - az
    e1x, e1y, e1z = c[..., 0] - ax, c[..., 1] - ay, c[..., 2] - az
    e2x, e2y, e2z = c[..., 0] - b[..., 0], c[..., 1] - b[..., 1], c[..., 2] - b[..., 2]
    nx = e0y * e1z - e0z * e1y
    ny = e0z * e1x - e0x * e1z
    nz = e0x * e1y - e0y * e1x
    n2 = nx * nx + ny * ny + nz * nz
    s = e0x * e0x + e0y * e0y + e0z * e0z + e1x * e1x + e1y * e1y + e1z * e1z
    flat = n2 > _DEGENERATE_REL * s * s
    n2s = np.where(flat, n2, 1.0)
    rx, ry, rz = p[..., 0] - ax, p[..., 1] - ay, p[..., 2] - az
    # projection q = a + v e0 + w e1 with (v, w) from the sub-triangle areas (signed, via n)
    h = (rx * nx + ry * ny + rz * nz) / n2s
    qx, qy, qz = rx - h * nx, ry - h * ny, rz - h * nz  # q - a
    # v = area(a, q, c) / area(a, b, c), w = area(a, b, q) / area(a, b, c)
    v = (qy * e1z - qz * e1y) * nx + (qz * e1x - qx * e1z) * ny + (qx * e1y - qy * e1x) * nz
    v = v / n2s
    w = (e0y * qz - e0z * qy) * nx + (e0z * qx - e0x * qz) * ny + (e0x * qy - e0y * qx) * nz
    w = w / n2s
    u = 1.0 - v - w
    inside = flat & (u >= 0) & (v >= 0) & (w >= 0)
    gx, gy, gz = rx - v * e0x - w * e1x, ry - v * e0y - w * e1y, rz - v * e0z - w * e1z
    d_in = np.where(inside, gx * gx + gy * gy + gz * gz, np.inf)
    t_ab, d_ab = closest_on_segment_reference(rx, ry, rz, e0x, e0y, e0z)
    t_ac, d_ac = closest_on_segment_reference(rx, ry, rz, e1x, e1y, e1z)
    t_bc, d_bc = closest_on_segment_reference(rx - e0x, ry - e0y, rz - e0z, e2x, e2y, e2z)
    if not want_bary:
        return np.minimum(np.minimum(d_in, d_ab), np.minimum(d_ac, d_bc)), None
    cand = np.stack(np.broadcast_arrays(d_in, d_ab, d_ac, d_bc))
    which = np.argmin(cand, axis=0)
    d2 = np.min(cand, axis=0)
    zero = np.zeros_like(d2)
    bu = np.choose(which, [u + zero, 1 - t_ab + zero, 1 - t_ac + zero, zero])
    bv = np.choose(which, [v + zero, t_ab + zero, zero, 1 - t_bc + zero])
    bw = np.choose(which, [w + zero, zero, t_ac + zero, t_bc + zero])
    return d2, np.stack([bu, bv, bw], axis=-1)


def closest_points_reference(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, chunk: int = 200_000
) -> ClosestPoints:
    """Reference closest points by testing every point against every triangle (numpy).

    Independent of the tree and of Ericson's kernel: the closest point of a triangle is
    either the orthogonal projection onto its plane (if inside: barycentrics from signed
    sub-triangle areas all >= 0) or the closest point of one of its three edges; zero-area
    triangles use their edges only. O(P m);
    ``chunk`` bounds the point-face pairs held in memory at once.
    """
    p = _as_points(points, "closest_points_reference")
    v = as_points(vertices, "closest_points_reference vertices")
    f = _as_faces(faces, len(v), "closest_points_reference")
    if len(f) == 0:
        raise TemplateError("closest_points_reference: the mesh has no faces")
    n = len(p)
    best_f = np.empty(n, dtype=np.int64)
    A, B, C = v[f[:, 0]][None], v[f[:, 1]][None], v[f[:, 2]][None]
    step = max(1, chunk // len(f))
    for lo in range(0, n, step):
        d2, _ = _brute_candidates(p[lo : lo + step, None, :], A, B, C, want_bary=False)
        best_f[lo : lo + len(d2)] = np.argmin(d2, axis=1)
    # barycentrics (and the distance, by the same formulas) of each point's winning face
    tri = v[f[best_f]]
    best_d2, best_w = _brute_candidates(p, tri[:, 0], tri[:, 1], tri[:, 2])
    q = np.einsum("pk,pkj->pj", best_w, tri)
    return ClosestPoints(points=q, distance=np.sqrt(best_d2), face=best_f, barycentric=best_w)


def closest_on_triangles_reference(points: np.ndarray, triangles: np.ndarray):
    """Reference for :func:`point_triangle_closest`: ``(distance (P,), barycentric (P, 3))``
    of ``points[i]`` against ``triangles[i]`` (P, 3, 3), by projection-or-edges."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    d2, w = _brute_candidates(p, t[:, 0], t[:, 1], t[:, 2])
    return np.sqrt(d2), w
