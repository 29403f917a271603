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
of the other surface; different bone labels when the target is labelled.
All exact point-to-triangle distances, float64, mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.closest import ClosestPoints, TriangleBVH
from ..geometry.mesh import boundary_vertices, face_normals, vertex_normals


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


def _statistical_inliers(d: np.ndarray, kappa: float, cap: float) -> np.ndarray:
    ok = np.isfinite(d) & (d <= cap)
    if ok.sum() > 2 and np.isfinite(kappa):
        mu, sd = d[ok].mean(), d[ok].std()
        ok &= d <= mu + kappa * sd
    return ok


class SurfaceCorrespondences:
    """Correspondences from a deforming template to one fixed target surface.

    Parameters
    ----------
    target_vertices, target_faces : the target surface (mm), e.g. a CT isosurface.
    target_labels : optional (M,) bone index per target vertex (template bone indices,
        -1 = unknown); enables label-based rejection.
    template_faces : (F, 3) triangles of the template (topology fixed).
    vertex_bone : (N,) bone label of each template vertex.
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
    ) -> None:
        self.options = options or CorrespondenceOptions()
        self.target_vertices = np.ascontiguousarray(target_vertices, dtype=float)
        self.target_faces = np.ascontiguousarray(target_faces, dtype=np.int64)
        self.template_faces = np.ascontiguousarray(template_faces, dtype=np.int64)
        self.vertex_bone = np.asarray(vertex_bone, dtype=np.int64)
        self.target_labels = None if target_labels is None else np.asarray(target_labels)
        self.target_bvh = TriangleBVH(self.target_vertices, self.target_faces)
        self.target_face_normals = face_normals(self.target_vertices, self.target_faces)
        self.target_vertex_normals = vertex_normals(self.target_vertices, self.target_faces)
        self.target_border = boundary_vertices(self.target_faces, len(self.target_vertices))
        n = len(self.vertex_bone)
        self.template_border = boundary_vertices(self.template_faces, n)
        self._template_bvh: TriangleBVH | None = None
        self._forward_hint: np.ndarray | None = None
        self._backward_hint: np.ndarray | None = None

    # -------------------------------------------------------------- one way each
    def forward(self, positions: np.ndarray, normals: np.ndarray):
        """Template vertices -> target: (hit, inlier mask)."""
        o = self.options
        hit = self.target_bvh.query(positions, hint_faces=self._forward_hint)
        self._forward_hint = hit.face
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

    def backward(self, positions: np.ndarray):
        """Target vertices -> current template surface: (hit, inlier mask)."""
        o = self.options
        if self._template_bvh is None:
            self._template_bvh = TriangleBVH(positions, self.template_faces)
        else:
            self._template_bvh.refit(positions)
        hit = self._template_bvh.query(self.target_vertices, hint_faces=self._backward_hint)
        self._backward_hint = hit.face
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

    def _claimed_by_own_bone(self, fwd: ClosestPoints, bwd: ClosestPoints) -> np.ndarray:
        """Bone-aware forward pairs: True where the target point a template vertex hits is
        nearest (backward closest point) to a triangle of that vertex's own bone.

        Each target vertex ``k`` gets the label ``l_k`` of the bone of the template
        triangle its backward closest point ``z_k`` lies on (labels inferred from the
        current template); a forward hit takes the label of the hit triangle's corner
        with the largest barycentric weight. A vertex of bone ``b`` hitting a target point
        labelled ``l != b`` would slide toward the place another bone already occupies.
        """
        bf = np.where(bwd.face >= 0, bwd.face, 0)
        corner = self.template_faces[bf, np.argmax(bwd.barycentric, axis=1)]
        label = self.vertex_bone[corner]
        ff = np.where(fwd.face >= 0, fwd.face, 0)
        hit_vertex = self.target_faces[ff, np.argmax(fwd.barycentric, axis=1)]
        return label[hit_vertex] == self.vertex_bone

    # -------------------------------------------------------------- blended
    def __call__(self, positions: np.ndarray, progress: float = 0.0) -> SurfaceMatches:
        """Blended displacements for the template at ``positions`` (``progress`` unused)."""
        positions = np.ascontiguousarray(positions, dtype=float)
        n = len(positions)
        normals = vertex_normals(positions, self.template_faces)
        fwd, fok = self.forward(positions, normals)
        bwd, bok = self.backward(positions)
        if self.options.bone_aware and self.target_labels is None:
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

        f = fwd.points - positions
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
