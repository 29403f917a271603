"""Closest-point correspondences between the template and a target surface, both ways.

Per iteration (method.md section 1), with ``x`` the current template positions:

* forward: each template vertex ``i`` -> closest point ``y_i`` on the target,
  ``f_i = y_i - x_i``;
* backward: each target vertex ``k`` -> closest point ``z_k`` on the *current*
  template (triangle ``t``, barycentric ``w``); ``y_k - z_k`` is given to the
  triangle's three vertices with weights ``w`` and averaged per vertex (``b_i``);
* blend: ``v_i = (1 - beta) f_i + beta b_i`` where both exist, ``f_i`` (or ``b_i``)
  where only one does.

Outlier rejection, each way: distance above ``mean + kappa * std``; normals that
disagree (``n_template . n_target < normal_min``); a closest point on an open border
of the other surface; different bone labels when the target is labelled. Backward pairs
come from **reciprocal** target parts: the template point ``z_k`` that target vertex
``k`` hits has its own forward closest point ``y(z_k)`` (the forward points of its
triangle's corners, weighted by ``w``); vertex ``k`` is reciprocal when ``|y_k - y(z_k)|
<= reciprocal |y_k - z_k| + s`` (``s``: the target's median edge). A connected part of the
target (a separate bone of a segmentation) at least half as large as the template's
largest bone that is **unclaimed** — the template area whose forward closest points land
on it is below a third of its own area — and mostly (over half) not reciprocal is anatomy
the template lacks (a pelvis beyond a femur, a fibula
beside a tibia): it is nearest to a template bone whose own closest target lies elsewhere,
and would otherwise pull that bone over it; its backward pairs are dropped. Within a kept
part every pair stays (a bone end the template does not reach yet is not reciprocal but
must pull). A target fused into one part keeps all its pairs, and so does a small part (a
finger's bone that a wrong pose left uncovered must still pull its template bone back).

**Exclusive target points** (``bone_aware`` and ``exclusive``, unlabelled target): each
target vertex ``k`` is claimed by one template bone, ``l_k``, the bone of the template
triangle its backward closest point ``z_k`` lies on, when their normals agree
(``dot >= normal_min``); otherwise by none (contact-aware: the calcaneus facet just under a
talus is the other side of a contact, or a gap). A template vertex ``i`` of bone ``b``
whose forward closest point lies on a target point not claimed by ``b`` (where two bones
touch in a fused target: a talus vertex beyond its true surface, over or inside the
calcaneus) does not keep that pair: it takes instead the closest target vertex claimed by
``b``, ``t_j``, ``j = argmin_{k: l_k = b} |t_k - x_i|`` (one k-d tree over ``(t_k, L l_k)``
with ``L`` above the scene's extent), refined to the closest point on the triangles around
``t_j``, with the normal test on that triangle's normal and the border test (not on an
open border: a bone cut by the field of view is not pulled toward the cut), and at most
``exclusive_reach`` x the bone's thickness (the smallest side of its bounding box) and
``exclusive_ratio`` x the vertex's distance
to the target (+ ``s``) away (a part of a bone out of its territory; not a bone captured by
its neighbour, which the re-seeding handles, nor the end of a bone cut by the field of
view, near another bone and far from its own cut part). Without ``exclusive``
such a pair is only rejected, and a part of a bone that the template has and the target's
bone lacks has no pull back.

**Contact refinement** (:meth:`SurfaceCorrespondences.contact_refined`, after the levels,
``[schedule] contact_refine``): the same exclusive pairs, applied in full. Where two
target bones nearly touch (a talar dome 0.03-0.2 mm under the tibial plafond) a template
vertex within the surface error (0.1-0.3 mm) of its bone can lie nearer the neighbour; the
cluster fit, which averages ~3 mm clusters, cannot bring it back across so thin a gap.
Each vertex at a contact (within the verdict's match tolerance ``tol`` of another
template bone) whose closest target point its bone does not claim is therefore put on
the exact closest point of its bone's territory (the target triangles its bone claims)
when that moves it at most ``tol`` and passes the ratio, normal and border tests above;
no other vertex moves (one tree per bone over its territory, once per registration).
``register`` refines only contacts of bones on two connected target parts
(:meth:`SurfaceCorrespondences.bone_target_parts`): on a fused target the territories at
a closed joint are the result's own guess. All exact point-to-triangle distances, float64, mm.

Speed: the two tree queries (each hinted by the last iteration's faces) plus fused numba
kernels for the rest: template face and vertex normals in one pass, the rejection tests
per hit, and the barycentric scatter and blend.
``method="numpy"`` runs the plain numpy reference (same results up to round-off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from ..geometry.closest import ClosestPoints, TriangleBVH, point_triangle_closest
from ..geometry.mesh import (
    boundary_vertices,
    connected_components,
    face_and_vertex_normals,
    face_areas,
    face_normals,
    median_edge_length,
    vertex_normals,
)
from ..model import TemplateError


@dataclass
class SurfaceMatches:
    """Per-template-vertex displacement toward the target (mm) and whether it exists."""

    displacement: np.ndarray  # (N, 3)
    valid: np.ndarray  # (N,) bool
    forward_distance: np.ndarray  # (N,) distance of each vertex to the target (unfiltered)
    backward_distance: np.ndarray  # (M,) distance of each target vertex to the template
    forward_valid: np.ndarray  # (N,) bool
    backward_valid: np.ndarray  # (M,) bool

    @property
    def residual(self) -> float:
        """Mean distance (mm) of the accepted template vertices to the target."""
        d = self.forward_distance[self.forward_valid]
        return float(d.mean()) if len(d) else float("inf")


@dataclass
class CorrespondenceOptions:
    """Outlier rejection and blending (see the module docstring)."""

    blend: float = 0.5  # beta: weight of the backward term
    kappa: float = 2.5  # reject distances above mean + kappa * std
    normal_min: float = 0.5  # reject when n_template . n_target < normal_min
    reject_borders: bool = True
    use_labels: bool = True  # reject pairs whose bone labels differ (labelled targets)
    bone_aware: bool = False  # unlabelled target: reject forward pairs to target points
    #                          whose nearest template bone is another bone
    max_distance: float = np.inf  # absolute cap (mm)
    reciprocal: float = 0.5  # keep backward pairs with |y_k - y(z_k)| <= this |y_k - z_k| + s
    exclusive: bool = False  # with bone_aware: a vertex whose closest target point another
    #                        bone claims takes the closest target vertex its own bone claims
    exclusive_reach: float = 0.25  # ... when within this x its bone's thickness
    exclusive_ratio: float = 3.0  # ... and within this x its closest target distance + s


#: Above this many distances for one bone, :meth:`SurfaceCorrespondences._own_closest`
#: uses a k-d tree of the bone's claimed target vertices instead of a scan.
OWN_SCAN_MAX = 4_000_000


@nb.njit(cache=True, parallel=True)
def _nearest_in_ranges(points, bones, vertices, order, start):
    """Per point ``p``: the index ``order[j]``, ``start[b] <= j < start[b + 1]`` (``b`` =
    ``bones[p]``), of the vertex nearest to it; -1 for an empty range (ties: the first)."""
    n = points.shape[0]
    out = np.full(n, -1, dtype=np.int64)
    for p in nb.prange(n):
        b = bones[p]
        best = np.inf
        for j in range(start[b], start[b + 1]):
            v = order[j]
            dx = vertices[v, 0] - points[p, 0]
            dy = vertices[v, 1] - points[p, 1]
            dz = vertices[v, 2] - points[p, 2]
            d = dx * dx + dy * dy + dz * dz
            if d < best:
                best = d
                out[p] = v
    return out


def _on_border(hit: ClosestPoints, faces: np.ndarray, border: np.ndarray) -> np.ndarray:
    """True where a closest point lies on an open border of the surface it hit.

    A point is on the border when every vertex of its triangle that carries barycentric
    weight (> 1e-9) is a border vertex (it lies on a border edge or vertex).
    """
    if not border.any():
        return np.zeros(len(hit.face), dtype=bool)
    f = np.where(hit.face >= 0, hit.face, 0)
    corner_border = border[faces[f]]
    weighted = hit.barycentric > 1e-9
    return np.all(corner_border | ~weighted, axis=1) & (hit.face >= 0)


def reciprocal_pairs(target_vertices: np.ndarray, bwd: ClosestPoints,
                     forward_points: np.ndarray, template_faces: np.ndarray,
                     ratio: float, slack: float) -> np.ndarray:
    """(M,) True where target vertex ``k``'s backward pair is reciprocal (module docstring):
    ``|y_k - sum_j w_j y(c_j)| <= ratio |y_k - z_k| + slack`` over the corners ``c_j`` of
    the template triangle it hits (mm)."""
    f = np.where(bwd.face >= 0, bwd.face, 0)
    back = np.einsum("mj,mjd->md", bwd.barycentric, forward_points[template_faces[f]])
    gap = np.linalg.norm(target_vertices - back, axis=1)
    return (gap <= ratio * bwd.distance + slack) & (bwd.face >= 0)


def _statistical_inliers(d: np.ndarray, kappa: float, cap: float) -> np.ndarray:
    ok = np.isfinite(d) & (d <= cap)
    if ok.sum() > 2 and np.isfinite(kappa):
        mu, sd = d[ok].mean(), d[ok].std()
        ok &= d <= mu + kappa * sd
    return ok


# --------------------------------------------------------------------------------------
# numba kernels of the fast path (the numpy code in SurfaceCorrespondences._reference_*
# is the slow, obviously correct reference they are tested against)
# --------------------------------------------------------------------------------------


@nb.njit(cache=True, inline="always")
def _argmax3(w, i):
    """Index of the largest of ``w[i, 0:3]``, the first on ties (``np.argmax``'s rule)."""
    j = 0
    best = w[i, 0]
    if w[i, 1] > best:
        j = 1
        best = w[i, 1]
    if w[i, 2] > best:
        j = 2
    return j


@nb.njit(cache=True, inline="always")
def _hit_on_border(face, bary, i, faces, border):
    """``_on_border`` for one hit: every corner carrying weight (> 1e-9) is a border vertex."""
    f = face[i]
    if f < 0:
        return False
    for c in range(3):
        if not border[faces[f, c]] and bary[i, c] > 1e-9:
            return False
    return True


@nb.njit(cache=True)
def _forward_tests(
    ok, face, bary, normals, target_face_normals, target_faces, target_border,
    target_labels, vertex_bone, normal_min, test_normals, test_borders, test_labels,
):  # fmt: skip
    """In place ``ok[i] &=`` normal, border and label tests of forward hit ``i``."""
    for i in range(ok.shape[0]):
        if not ok[i]:
            continue
        f = face[i] if face[i] >= 0 else 0
        if test_normals:
            dot = (
                normals[i, 0] * target_face_normals[f, 0]
                + normals[i, 1] * target_face_normals[f, 1]
                + normals[i, 2] * target_face_normals[f, 2]
            )
            if not (dot >= normal_min):
                ok[i] = False
                continue
        if test_borders and _hit_on_border(face, bary, i, target_faces, target_border):
            ok[i] = False
            continue
        if test_labels:
            lab = target_labels[target_faces[f, _argmax3(bary, i)]]
            if lab >= 0 and lab != vertex_bone[i]:
                ok[i] = False


@nb.njit(cache=True)
def _backward_tests(
    ok, face, bary, target_vertex_normals, template_face_normals, template_faces,
    template_border, target_labels, vertex_bone, normal_min, test_normals, test_borders,
    test_labels,
):  # fmt: skip
    """In place ``ok[k] &=`` normal, border and label tests of backward hit ``k``."""
    for k in range(ok.shape[0]):
        if not ok[k]:
            continue
        f = face[k] if face[k] >= 0 else 0
        if test_normals:
            dot = (
                target_vertex_normals[k, 0] * template_face_normals[f, 0]
                + target_vertex_normals[k, 1] * template_face_normals[f, 1]
                + target_vertex_normals[k, 2] * template_face_normals[f, 2]
            )
            if not (dot >= normal_min):
                ok[k] = False
                continue
        if test_borders and _hit_on_border(face, bary, k, template_faces, template_border):
            ok[k] = False
            continue
        if test_labels:
            lab = target_labels[k]
            if lab >= 0 and lab != vertex_bone[template_faces[f, 0]]:
                ok[k] = False


@nb.njit(cache=True)
def _claimed_tests(fok, fwd_face, fwd_bary, bwd_face, bwd_bary, target_faces, template_faces,
                   vertex_bone):
    """In place ``fok[i] &=`` :meth:`SurfaceCorrespondences._claimed_by_own_bone`."""
    for i in range(fok.shape[0]):
        if not fok[i]:
            continue
        ff = fwd_face[i] if fwd_face[i] >= 0 else 0
        k = target_faces[ff, _argmax3(fwd_bary, i)]
        bf = bwd_face[k] if bwd_face[k] >= 0 else 0
        if vertex_bone[template_faces[bf, _argmax3(bwd_bary, k)]] != vertex_bone[i]:
            fok[i] = False


@nb.njit(cache=True)
def blend_both_ways(positions, fwd_points, fok, target_vertices, bwd_points, bwd_face,
                    bwd_bary, bok, template_faces, beta):
    """Scatter ``y_k - z_k`` to the hit triangles' corners with weights ``w`` (ascending k,
    as ``np.bincount`` sums), average per vertex, blend with the forward vectors:
    ``(1 - beta) f_i + beta b_i`` where both exist, ``f_i`` or ``b_i`` where one does
    (displacements (N, 3) mm, valid (N,)). Shared by the surface and the CT edge targets
    (:class:`skelmorph.correspond.image.TwoWayEdgeCorrespondences`)."""
    n = positions.shape[0]
    acc = np.zeros((n, 3))
    wsum = np.zeros(n)
    for k in range(bok.shape[0]):
        if not bok[k]:
            continue
        f = bwd_face[k]
        v0 = target_vertices[k, 0] - bwd_points[k, 0]
        v1 = target_vertices[k, 1] - bwd_points[k, 1]
        v2 = target_vertices[k, 2] - bwd_points[k, 2]
        for c in range(3):
            i = template_faces[f, c]
            w = bwd_bary[k, c]
            wsum[i] += w
            acc[i, 0] += w * v0
            acc[i, 1] += w * v1
            acc[i, 2] += w * v2
    disp = np.zeros((n, 3))
    valid = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        has_b = wsum[i] > 1e-12
        if fok[i]:
            valid[i] = True
            for a in range(3):
                fa = fwd_points[i, a] - positions[i, a]
                if has_b:
                    disp[i, a] = (1.0 - beta) * fa + beta * (acc[i, a] / wsum[i])
                else:
                    disp[i, a] = fa
        elif has_b:
            valid[i] = True
            for a in range(3):
                disp[i, a] = acc[i, a] / wsum[i]
    return disp, valid


# --------------------------------------------------------------------------------------


class SurfaceCorrespondences:
    """Correspondences from a deforming template to one fixed target surface.

    Parameters
    ----------
    target_vertices, target_faces : the target surface (mm), e.g. a CT isosurface.
    target_labels : optional (M,) bone index per target vertex (template bone indices,
        -1 = unknown); enables label-based rejection.
    template_faces : (F, 3) triangles of the template (topology fixed).
    vertex_bone : (N,) bone label of each template vertex.
    method : "numba" (default: normals, rejection tests and scatter in fused kernels) or
        "numpy" (the slow reference, same results up to round-off).
    """

    def __init__(
        self,
        target_vertices: np.ndarray,
        target_faces: np.ndarray,
        template_faces: np.ndarray,
        vertex_bone: np.ndarray,
        *,
        target_labels: np.ndarray | None = None,
        options: CorrespondenceOptions | None = None,
        method: str = "numba",
    ) -> None:
        if method not in ("numba", "numpy"):
            raise TemplateError(
                f"SurfaceCorrespondences: method must be 'numba' or 'numpy', got {method!r}"
            )
        self.method = method
        self.options = options or CorrespondenceOptions()
        self.target_vertices = np.ascontiguousarray(target_vertices, dtype=float)
        self.target_faces = np.ascontiguousarray(target_faces, dtype=np.int64)
        self.template_faces = np.ascontiguousarray(template_faces, dtype=np.int64)
        self.vertex_bone = np.ascontiguousarray(vertex_bone, dtype=np.int64)
        self.target_labels = None if target_labels is None else np.asarray(target_labels)
        self._labels64 = (
            np.zeros(0, dtype=np.int64) if self.target_labels is None
            else np.ascontiguousarray(self.target_labels, dtype=np.int64)
        )  # fmt: skip
        self.target_bvh = TriangleBVH(self.target_vertices, self.target_faces)
        self.target_face_normals = face_normals(self.target_vertices, self.target_faces)
        self.target_vertex_normals = vertex_normals(self.target_vertices, self.target_faces)
        self.target_border = boundary_vertices(self.target_faces, len(self.target_vertices))
        self.target_edge = median_edge_length(self.target_vertices, self.target_faces)
        self.target_parts = connected_components(self.target_faces, len(self.target_vertices))
        corners = self.target_faces.ravel()
        self._ring_faces = np.argsort(corners, kind="stable") // 3  # faces of each vertex,
        self._ring_start = np.concatenate(  # vertex k's: _ring_faces[start[k]:start[k+1]]
            [[0], np.cumsum(np.bincount(corners, minlength=len(self.target_vertices)))])
        self.target_part_areas = np.bincount(
            self.target_parts[self.target_faces[:, 0]],
            weights=face_areas(self.target_vertices, self.target_faces))
        n = len(self.vertex_bone)
        self.template_border = boundary_vertices(self.template_faces, n)
        order = np.argsort(self.vertex_bone, kind="stable")
        starts = np.flatnonzero(np.diff(self.vertex_bone[order], prepend=-1))
        self._bone_runs = (order, starts, self.vertex_bone[order][starts])
        self._template_bvh: TriangleBVH | None = None
        self._forward_hint: np.ndarray | None = None
        self._backward_hint: np.ndarray | None = None

    def bone_target_parts(self, positions: np.ndarray) -> np.ndarray:
        """(B,) per template bone, the connected part of the target (``target_parts``: a
        separate bone of a segmentation, or the bones a fused target joins) that holds
        most of the closest target points of its vertices at ``positions`` (N, 3) mm (ties:
        the lower part). Two bones on one part: the target shows no boundary between
        them; on two: it does."""
        face = self.target_bvh.query(np.ascontiguousarray(positions, dtype=float)).face
        part = self.target_parts[self.target_faces[face, 0]]
        n_parts, n_bones = int(self.target_parts.max()) + 1, int(self.vertex_bone.max()) + 1
        counts = np.bincount(self.vertex_bone * n_parts + part, minlength=n_bones * n_parts)
        return counts.reshape(n_bones, n_parts).argmax(axis=1)

    # -------------------------------------------------------------- the two queries
    def _query_forward(self, positions: np.ndarray) -> ClosestPoints:
        hit = self.target_bvh.query(positions, hint_faces=self._forward_hint)
        self._forward_hint = hit.face
        return hit

    def _query_backward(self, positions: np.ndarray) -> ClosestPoints:
        if self._template_bvh is None:
            self._template_bvh = TriangleBVH(positions, self.template_faces)
        else:
            self._template_bvh.refit(positions)
        hit = self._template_bvh.query(self.target_vertices, hint_faces=self._backward_hint)
        self._backward_hint = hit.face
        return hit

    def _use_labels(self) -> bool:
        return bool(self.options.use_labels and self.target_labels is not None)

    # -------------------------------------------------------------- one way each
    def forward(self, positions: np.ndarray, normals: np.ndarray):
        """Template vertices -> target: (hit, inlier mask). ``normals`` (N, 3): unit vertex
        normals of the template at ``positions``."""
        if self.method == "numpy":
            return self.forward_reference(positions, normals)
        o = self.options
        positions = np.ascontiguousarray(positions, dtype=float)
        hit = self._query_forward(positions)
        ok = _statistical_inliers(hit.distance, o.kappa, o.max_distance)
        _forward_tests(
            ok, hit.face, hit.barycentric, np.ascontiguousarray(normals, dtype=float),
            self.target_face_normals, self.target_faces, self.target_border, self._labels64,
            self.vertex_bone, float(o.normal_min), bool(np.isfinite(o.normal_min)),
            bool(o.reject_borders and self.target_border.any()), self._use_labels(),
        )  # fmt: skip
        return hit, ok

    def backward(self, positions: np.ndarray, *, template_face_normals: np.ndarray | None = None):
        """Target vertices -> current template surface: (hit, inlier mask).

        ``template_face_normals`` (F, 3): unit face normals of the template at ``positions``
        when the caller has them already (computed here otherwise).
        """
        if self.method == "numpy":
            return self.backward_reference(positions)
        o = self.options
        positions = np.ascontiguousarray(positions, dtype=float)
        hit = self._query_backward(positions)
        ok = _statistical_inliers(hit.distance, o.kappa, o.max_distance)
        test_normals = bool(np.isfinite(o.normal_min))
        if test_normals and template_face_normals is None:
            template_face_normals, _ = face_and_vertex_normals(
                positions, self.template_faces, check=False
            )
        elif template_face_normals is None:
            template_face_normals = np.zeros((1, 3))
        _backward_tests(
            ok, hit.face, hit.barycentric, self.target_vertex_normals,
            np.ascontiguousarray(template_face_normals, dtype=float), self.template_faces,
            self.template_border, self._labels64, self.vertex_bone, float(o.normal_min),
            test_normals, bool(o.reject_borders and self.template_border.any()),
            self._use_labels(),
        )  # fmt: skip
        return hit, ok

    def _claimed_by_own_bone(self, fwd: ClosestPoints, bwd: ClosestPoints) -> np.ndarray:
        """Bone-aware forward pairs: True where the target point a template vertex hits is
        nearest (backward closest point) to a triangle of that vertex's own bone.

        Each target vertex ``k`` gets the label ``l_k`` of the bone of the template
        triangle its backward closest point ``z_k`` lies on (labels inferred from the
        current template); a forward hit takes the label of the hit triangle's corner
        with the largest barycentric weight. A vertex of bone ``b`` hitting a target point
        labelled ``l != b`` would slide toward the place another bone already occupies.
        """
        return ~self._owners(fwd, bwd)[1]

    def _owners(self, fwd: ClosestPoints, bwd: ClosestPoints,
                template_face_normals: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
        """``(l, foreign)``: the bone ``l_k`` claiming each target vertex (the bone of its
        backward closest point's largest-weight corner), and per template vertex whether
        its forward hit (largest-weight corner) is claimed by another bone. With
        ``template_face_normals`` (F, 3), a target vertex whose normal disagrees with the
        template triangle it hits (``dot < normal_min``: the other side of a contact, a
        calcaneus facet under a talus) is claimed by none (``l_k = -1``)."""
        bf = np.where(bwd.face >= 0, bwd.face, 0)
        owner = self.vertex_bone[self.template_faces[bf, np.argmax(bwd.barycentric, axis=1)]]
        if template_face_normals is not None and np.isfinite(self.options.normal_min):
            dot = np.einsum("ij,ij->i", self.target_vertex_normals, template_face_normals[bf])
            owner = np.where(dot >= self.options.normal_min, owner, -1)
        ff = np.where(fwd.face >= 0, fwd.face, 0)
        hit_vertex = self.target_faces[ff, np.argmax(fwd.barycentric, axis=1)]
        return owner, owner[hit_vertex] != self.vertex_bone

    def _own_closest(self, positions: np.ndarray, which: np.ndarray, owner: np.ndarray
                     ) -> np.ndarray:
        """(len(which),) index of the closest target vertex claimed by each listed template
        vertex's bone (-1: its bone claims none).

        The target vertices sorted by the bone claiming them; each listed vertex scans its
        own bone's (one numba pass, ``sum_b listed_b x claimed_b`` distances: ~0.6 M on the
        demo's hand); a bone whose product exceeds :data:`OWN_SCAN_MAX` uses a k-d tree of
        the vertices it claims instead."""
        bones = self.vertex_bone[which]
        out = np.full(len(which), -1, dtype=np.int64)
        if len(which) == 0:
            return out
        n_bones = int(self.vertex_bone.max()) + 1
        valid = (owner >= 0) & (owner < n_bones)
        order = np.flatnonzero(valid)[np.argsort(owner[valid], kind="stable")]
        start = np.concatenate([[0], np.cumsum(np.bincount(owner[valid], minlength=n_bones))])
        claimed = np.diff(start)
        listed = np.bincount(bones, minlength=n_bones)
        big = listed * claimed > OWN_SCAN_MAX
        scan = ~big[bones]
        if scan.any():
            out[scan] = _nearest_in_ranges(
                np.ascontiguousarray(positions[which[scan]]), bones[scan], self.target_vertices,
                order, start)
        for b in np.flatnonzero(big):
            rows = np.flatnonzero(bones == b)
            mine = order[start[b]:start[b + 1]]
            out[rows] = mine[cKDTree(self.target_vertices[mine]).query(positions[which[rows]])[1]]
        return out

    def _closest_on_ring(self, points: np.ndarray, j: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Closest points (P, 3) to ``points`` on the triangles around target vertex
        ``j[p]`` each (exact point-to-triangle), the triangle of each and its barycentric
        weights (P, 3)."""
        start, count = self._ring_start[j], np.diff(self._ring_start)[j]
        row = np.repeat(np.arange(len(j)), count)
        first = np.cumsum(count) - count
        faces = self._ring_faces[start[row] + np.arange(len(row)) - first[row]]
        tri = self.target_vertices[self.target_faces[faces]]
        d, bary = point_triangle_closest(points[row], tri)
        pick = np.lexsort((d, row))[first]  # the nearest triangle of each row
        return np.einsum("pj,pjd->pd", bary[pick], tri[pick]), faces[pick], bary[pick]

    def _bone_thickness(self, positions: np.ndarray) -> np.ndarray:
        """(n_bones,) smallest side of each bone's bounding box at ``positions`` (mm; 0 for
        a bone without vertices): the size of a long bone's ends, not its length."""
        order, starts, bones = self._bone_runs
        p = positions[order]
        out = np.zeros(int(self.vertex_bone.max()) + 1)
        out[bones] = (np.maximum.reduceat(p, starts, axis=0)
                      - np.minimum.reduceat(p, starts, axis=0)).min(axis=1)
        return out

    def _own_closest_reference(self, positions: np.ndarray, which: np.ndarray,
                               owner: np.ndarray) -> np.ndarray:
        """Slow reference of :meth:`_own_closest` (brute force per bone, numpy)."""
        out = np.full(len(which), -1, dtype=np.int64)
        for b in np.unique(self.vertex_bone[which]):
            mine = np.flatnonzero(owner == b)
            rows = np.flatnonzero(self.vertex_bone[which] == b)
            if len(mine) == 0:
                continue
            for r in rows:
                d = np.linalg.norm(self.target_vertices[mine] - positions[which[r]], axis=1)
                out[r] = mine[np.argmin(d)]
        return out

    def _exclusive(self, positions: np.ndarray, normals: np.ndarray,
                   template_face_normals: np.ndarray, fwd: ClosestPoints, bwd: ClosestPoints,
                   fok: np.ndarray, reference: bool = False) -> np.ndarray:
        """Exclusive target points (module docstring): forward points (N, 3) with each
        vertex whose hit another bone claims sent to its own bone's closest claimed target
        vertex; ``fok`` updated in place (that pair's normal test, its reach)."""
        owner, foreign = self._owners(fwd, bwd, template_face_normals)
        which = np.flatnonzero(foreign)
        points = fwd.points.copy()
        fok[which] = False
        if len(which) == 0:
            return points
        find = self._own_closest_reference if reference else self._own_closest
        j = find(positions, which, owner)
        got = j >= 0
        which, j = which[got], j[got]
        points[which], face, bary = self._closest_on_ring(positions[which], j)
        o = self.options
        reach = o.exclusive_reach * self._bone_thickness(positions)[self.vertex_bone[which]]
        d = np.linalg.norm(points[which] - positions[which], axis=1)
        ok = (d <= np.minimum(reach, o.max_distance)) & (
            d <= o.exclusive_ratio * fwd.distance[which] + self.target_edge)
        if np.isfinite(o.normal_min):
            dot = np.einsum("ij,ij->i", normals[which], self.target_face_normals[face])
            ok &= dot >= o.normal_min
        if o.reject_borders and self.target_border.any():  # not toward a cut (open border)
            ok &= ~np.all(self.target_border[self.target_faces[face]] | (bary <= 1e-9), axis=1)
        fok[which] = ok
        return points

    def contact_refined(self, positions: np.ndarray, at_contact: np.ndarray,
                        max_move: float) -> tuple[np.ndarray, np.ndarray]:
        """Contact refinement (module docstring): ``(positions', moved)``, the positions
        (N, 3) mm with each vertex ``i`` of ``at_contact`` (N,) whose closest target point
        its bone ``b`` does not claim moved to the exact closest point of ``b``'s territory
        (the target triangles with at least two corners claimed by ``b``), when that is at
        most ``max_move`` mm away, within ``exclusive_ratio`` x its distance to the target +
        ``s``, its normal agrees and it is not on an open border; and the (N,) mask of the
        vertices moved. Unlabelled targets only (a labelled one: nothing moves)."""
        x = np.ascontiguousarray(positions, dtype=float)
        out, moved = x.copy(), np.zeros(len(x), dtype=bool)
        if self.target_labels is not None or not np.any(at_contact):
            return out, moved
        fnormals, vnormals = face_and_vertex_normals(x, self.template_faces, check=False)
        fwd = self._query_forward(x)
        owner, foreign = self._owners(fwd, self._query_backward(x), fnormals)
        cand = np.flatnonzero(foreign & np.asarray(at_contact, dtype=bool))
        claims = owner[self.target_faces]
        o = self.options
        for b in np.unique(self.vertex_bone[cand]):
            faces = np.flatnonzero((claims == b).sum(axis=1) >= 2)
            rows = cand[self.vertex_bone[cand] == b]
            if len(faces) == 0:
                continue
            hit = TriangleBVH(self.target_vertices, self.target_faces[faces]).query(
                x[rows], max_distance=max_move)
            f = faces[np.where(hit.face >= 0, hit.face, 0)]
            ok = np.isfinite(hit.distance) & (
                hit.distance <= o.exclusive_ratio * fwd.distance[rows] + self.target_edge)
            if np.isfinite(o.normal_min):
                ok &= np.einsum("ij,ij->i", vnormals[rows],
                                self.target_face_normals[f]) >= o.normal_min
            if o.reject_borders and self.target_border.any():
                ok &= ~np.all(self.target_border[self.target_faces[f]]
                              | (hit.barycentric <= 1e-9), axis=1)
            out[rows[ok]] = hit.points[ok]
            moved[rows[ok]] = True
        return out, moved

    def _reciprocal(self, positions: np.ndarray, fwd: ClosestPoints, bwd: ClosestPoints,
                    bok: np.ndarray) -> None:
        """In place ``bok &=``: not on a target part the template lacks (unclaimed and
        mostly not reciprocal, module docstring; nothing dropped when ``reciprocal`` is
        inf or the target is one part)."""
        parts = self.target_parts
        if not np.isfinite(self.options.reciprocal) or parts.max() == 0:
            return
        n_parts = len(self.target_part_areas)
        ff = np.where(fwd.face >= 0, fwd.face, 0)
        hit_part = parts[self.target_faces[ff, 0]]
        face_area = face_areas(positions, self.template_faces)
        area = np.bincount(self.template_faces[:, 0], minlength=len(positions),
                           weights=face_area)
        largest_bone = np.bincount(self.vertex_bone[self.template_faces[:, 0]],
                                   weights=face_area).max()
        claimed = np.bincount(hit_part, weights=area, minlength=n_parts)
        candidate = ((claimed < self.target_part_areas / 3.0)
                     & (self.target_part_areas >= 0.5 * largest_bone))
        if not candidate.any():  # no big unclaimed part: the reciprocity test is moot
            return
        recip = reciprocal_pairs(self.target_vertices, bwd, fwd.points, self.template_faces,
                                 self.options.reciprocal, self.target_edge)
        share = np.bincount(parts, weights=recip, minlength=n_parts) / np.bincount(parts)
        bok &= ~(candidate & (share < 0.5))[parts]

    # -------------------------------------------------------------- blended
    def __call__(self, positions: np.ndarray, progress: float = 0.0) -> SurfaceMatches:
        """Blended displacements for the template at ``positions`` (``progress`` unused)."""
        if self.method == "numpy":
            return self.matches_reference(positions)
        positions = np.ascontiguousarray(positions, dtype=float)
        fnormals, vnormals = face_and_vertex_normals(positions, self.template_faces, check=False)
        fwd, fok = self.forward(positions, vnormals)
        bwd, bok = self.backward(positions, template_face_normals=fnormals)
        self._reciprocal(positions, fwd, bwd, bok)
        fwd_points = fwd.points
        if self.options.bone_aware and self.target_labels is None:
            if self.options.exclusive:
                fwd_points = self._exclusive(positions, vnormals, fnormals, fwd, bwd, fok)
            else:
                _claimed_tests(
                    fok, fwd.face, fwd.barycentric, bwd.face, bwd.barycentric,
                    self.target_faces, self.template_faces, self.vertex_bone,
                )  # fmt: skip
        disp, valid = blend_both_ways(
            positions, fwd_points, fok, self.target_vertices, bwd.points, bwd.face,
            bwd.barycentric, bok, self.template_faces, float(self.options.blend),
        )  # fmt: skip
        return SurfaceMatches(
            displacement=disp,
            valid=valid,
            forward_distance=fwd.distance,
            backward_distance=bwd.distance,
            forward_valid=fok,
            backward_valid=bok,
        )

    # -------------------------------------------------------------- numpy reference
    def forward_reference(self, positions: np.ndarray, normals: np.ndarray):
        """Slow reference of :meth:`forward` (numpy)."""
        o = self.options
        hit = self._query_forward(np.ascontiguousarray(positions, dtype=float))
        ok = _statistical_inliers(hit.distance, o.kappa, o.max_distance)
        f = np.where(hit.face >= 0, hit.face, 0)
        if np.isfinite(o.normal_min):
            ok &= np.einsum("ij,ij->i", normals, self.target_face_normals[f]) >= o.normal_min
        if o.reject_borders:
            ok &= ~_on_border(hit, self.target_faces, self.target_border)
        if o.use_labels and self.target_labels is not None:
            corner = self.target_labels[self.target_faces[f]]
            lab = corner[np.arange(len(f)), np.argmax(hit.barycentric, axis=1)]
            ok &= (lab < 0) | (lab == self.vertex_bone)
        return hit, ok

    def backward_reference(self, positions: np.ndarray):
        """Slow reference of :meth:`backward` (numpy)."""
        o = self.options
        positions = np.ascontiguousarray(positions, dtype=float)
        hit = self._query_backward(positions)
        ok = _statistical_inliers(hit.distance, o.kappa, o.max_distance)
        f = np.where(hit.face >= 0, hit.face, 0)
        if np.isfinite(o.normal_min):
            tn = face_normals(positions, self.template_faces[f])
            ok &= np.einsum("ij,ij->i", self.target_vertex_normals, tn) >= o.normal_min
        if o.reject_borders:
            ok &= ~_on_border(hit, self.template_faces, self.template_border)
        if o.use_labels and self.target_labels is not None:
            bone = self.vertex_bone[self.template_faces[f, 0]]
            ok &= (self.target_labels < 0) | (self.target_labels == bone)
        return hit, ok

    def matches_reference(self, positions: np.ndarray) -> SurfaceMatches:
        """Slow reference of :meth:`__call__` (numpy, bincount scatter)."""
        positions = np.ascontiguousarray(positions, dtype=float)
        n = len(positions)
        normals = vertex_normals(positions, self.template_faces)
        fwd, fok = self.forward_reference(positions, normals)
        bwd, bok = self.backward_reference(positions)
        self._reciprocal(positions, fwd, bwd, bok)
        fwd_points = fwd.points
        if self.options.bone_aware and self.target_labels is None:
            if self.options.exclusive:
                fwd_points = self._exclusive(
                    positions, normals, face_normals(positions, self.template_faces), fwd, bwd,
                    fok, reference=True)
            else:
                fok &= self._claimed_by_own_bone(fwd, bwd)

        # Backward vectors y_k - z_k spread to the hit triangle's corners with weights w.
        vec = self.target_vertices[bok] - bwd.points[bok]
        w = bwd.barycentric[bok]
        corners = self.template_faces[bwd.face[bok]]
        acc = np.zeros((n, 3))
        wsum = np.bincount(corners.ravel(), weights=w.ravel(), minlength=n)
        for axis in range(3):
            acc[:, axis] = np.bincount(
                corners.ravel(), weights=(w * vec[:, axis : axis + 1]).ravel(), minlength=n
            )
        has_b = wsum > 1e-12
        back = np.zeros((n, 3))
        back[has_b] = acc[has_b] / wsum[has_b, None]

        f = fwd_points - positions
        beta = self.options.blend
        disp = np.zeros((n, 3))
        both = fok & has_b
        disp[both] = (1.0 - beta) * f[both] + beta * back[both]
        only_f = fok & ~has_b
        disp[only_f] = f[only_f]
        only_b = has_b & ~fok
        disp[only_b] = back[only_b]
        return SurfaceMatches(
            displacement=disp,
            valid=fok | has_b,
            forward_distance=fwd.distance,
            backward_distance=bwd.distance,
            forward_valid=fok,
            backward_valid=bok,
        )
