"""The target surface: checked, cleaned, and matched (method.md section 1).

:func:`prepare_target` turns bad input into one-line errors and drops CT specks;
:func:`surface_target` builds the correspondences of a registration on it;
:func:`bone_scale` is the length unit of the schedule's ``*_relative`` keys.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ..correspond.surface import CorrespondenceOptions, SurfaceCorrespondences
from ..geometry.mesh import connected_components, edge_face_counts, face_areas
from ..model import Template, TemplateError


def bone_scale(template: Template) -> float:
    """Median over bones of the bounding-box diagonal of each bone (mm)."""
    vb = template.vertex_bone
    lo = np.full((template.n_bones, 3), np.inf)
    hi = np.full((template.n_bones, 3), -np.inf)
    np.minimum.at(lo, vb, template.rest)
    np.maximum.at(hi, vb, template.rest)
    return float(np.median(np.linalg.norm(hi - lo, axis=1)))


def prepare_target(
    vertices: np.ndarray, faces: np.ndarray, template: Template, *, min_area_share: float = 1e-4,
    max_non_manifold_share: float = 0.01,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Check a target surface and drop specks; raise one-line errors for bad input.

    A mesh with more than ``max_non_manifold_share`` of its edges shared by three or more
    triangles is refused (a few, as CT meshing leaves them, are accepted).

    Components whose area is below ``min_area_share`` of the total (CT noise specks)
    are removed. Returns (vertices, faces, report).
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or f.ndim != 2 or len(f) == 0:
        raise TemplateError("the target surface is empty: give a mesh with vertices and triangles")
    if not np.all(np.isfinite(v)):
        raise TemplateError(
            f"the target has {int((~np.isfinite(v).all(1)).sum())} non-finite (NaN/inf) "
            "vertices: repair the mesh"
        )
    if f.min() < 0 or f.max() >= len(v):
        raise TemplateError("a target triangle indexes a vertex that does not exist")
    area = face_areas(v, f)
    if area.sum() <= 0:
        raise TemplateError("the target surface has zero area: check the mesh")
    _, uses = edge_face_counts(f)
    non_manifold = int((uses >= 3).sum())
    if non_manifold > max_non_manifold_share * len(uses):
        raise TemplateError(
            f"the target has {non_manifold} non-manifold edges (shared by 3 or more "
            f"triangles) of {len(uses)}: it is not a surface; repair it (e.g. "
            "trimesh: mesh.process(validate=True), or re-extract the isosurface)")
    ratio = float(np.ptp(v, axis=0).max() / np.ptp(template.rest, axis=0).max())
    if ratio < 1 / 200 or ratio > 200:
        guess = "metres (multiply by 1000)" if ratio < 1 else "micrometres or mm x1000"
        raise TemplateError(
            f"target and template differ in size by x{ratio:.3g}: the target looks like "
            f"{guess}; skelmorph works in millimetres"
        )
    comp = connected_components(f, len(v))
    comp_area = np.bincount(comp[f[:, 0]], weights=area, minlength=comp.max() + 1)
    keep_comp = comp_area >= min_area_share * area.sum()
    n_comp = int((comp_area > 0).sum())
    kept = int(keep_comp.sum())
    if kept > 20 * max(template.n_bones, 1) + 50:
        raise TemplateError(
            f"the target has {kept} sizeable separate pieces for a {template.n_bones}-bone "
            "template: it looks like noise or a point cloud; smooth or clean it first"
        )
    keep_face = keep_comp[comp[f[:, 0]]]
    f = f[keep_face]
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    report = {"components": n_comp, "components_kept": kept,
              "vertices": int(used.sum()), "faces": int(len(f))}
    return v[used], remap[f], report


def labels_of_kept(labels: np.ndarray, vertices: np.ndarray, kept_vertices: np.ndarray
                   ) -> np.ndarray:
    """Labels of the vertices kept by :func:`prepare_target` (same coordinates)."""
    tree = cKDTree(np.asarray(vertices, dtype=float))
    _, idx = tree.query(kept_vertices)
    return np.asarray(labels)[idx]


@dataclass
class Target:
    """What a registration matches against: a surface (``vertices`` (M, 3) mm, ``faces``),
    or only a correspondences callable (images: ``vertices`` is None)."""

    correspondences: Any
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    report: dict = field(default_factory=dict)

    @property
    def has_surface(self) -> bool:
        return self.vertices is not None


def as_surface(target: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices, faces)`` of a target given as a pair, a trimesh-like object (``vertices``
    and ``faces``) or a synthetic subject (``target_vertices``, ``target_faces``)."""
    if hasattr(target, "target_vertices"):
        return target.target_vertices, target.target_faces
    if hasattr(target, "vertices") and hasattr(target, "faces"):
        return np.asarray(target.vertices), np.asarray(target.faces)
    try:
        vertices, faces = target
    except (TypeError, ValueError):
        raise TemplateError(f"a target is (vertices, faces) or a mesh object, got "
                            f"{type(target).__name__}") from None
    return vertices, faces


def surface_target(template: Template, target: Any, options: dict,
                   target_labels: np.ndarray | None = None) -> Target:
    """The checked target surface and its :class:`SurfaceCorrespondences` (options: the
    configuration's ``[correspondences]``); ``target_labels`` (M,) template bone index per
    target vertex (-1 unknown), kept in step with the cleaning."""
    vertices, faces = as_surface(target)
    tv, tf, report = prepare_target(vertices, faces, template)
    if target_labels is not None:
        labels = np.asarray(target_labels)
        if len(labels) != len(vertices):
            raise TemplateError("target_labels needs one label per target vertex")
        target_labels = labels_of_kept(labels, vertices, tv)
    corr = SurfaceCorrespondences(tv, tf, template.faces, template.vertex_bone,
                                  target_labels=target_labels,
                                  options=CorrespondenceOptions(**options))
    return Target(corr, tv, tf, report)
