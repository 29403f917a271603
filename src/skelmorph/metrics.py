"""Accuracy metrics, as ``evaluation.md`` defines them (mm, degrees).

* Surface distances: area-uniform samples of each surface, exact point-to-triangle
  distances to the other (:class:`~skelmorph.geometry.closest.TriangleBVH`).
  ``mean = (mean_{a->b} + mean_{b->a}) / 2``; ``p95`` and ``max`` over the pooled
  distances of both directions.
* Per bone: the registered template bone against the true bone of the same name, plus
  the *mislabelled share*: the fraction of the registered bone's vertices whose nearest
  true bone (among all true bones) is another bone.
* Per pair (:func:`summarise`): the mean over bones of the mean distance, the worst
  bone's p95, the worst bone's mislabelled share.
* Synthetic ground truth: per-vertex errors, frame errors, joint-angle errors.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from .geometry.rotations import rotation_angle, rotation_distance
from .model import Template, TemplateError

__all__ = [
    "axis_angle_error",
    "frame_errors",
    "joint_angle_errors",
    "joint_angle_summary",
    "mislabelled_share",
    "per_bone_surface_metrics",
    "sample_surface",
    "summarise",
    "surface_distances",
    "symmetric_surface_distance",
    "vertex_error_summary",
    "vertex_errors",
]


# ------------------------------------------------------------------------------ helpers
def _mesh(vertices: np.ndarray, faces: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise TemplateError(
            f"{what}: give vertices (n, 3) and faces (m, 3) (got {v.shape} and {f.shape})"
        )
    if len(f) == 0:
        raise TemplateError(f"{what}: the mesh has no triangles")
    if f.min() < 0 or f.max() >= len(v):
        raise TemplateError(f"{what}: a triangle indexes a vertex that does not exist")
    return v, f


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0
                   ) -> np.ndarray:
    """``n`` points uniformly distributed over the surface area (mm), (n, 3).

    Triangle ``t`` is picked with probability ``area_t / total``; inside it, the point
    ``(1 - sqrt(u)) a + sqrt(u) (1 - v) b + sqrt(u) v c`` is uniform (u, v ~ U(0, 1)).
    Points only, from :func:`skelmorph.geometry.mesh.sample_surface`.
    """
    from .geometry.mesh import sample_surface as _sample

    v, f = _mesh(vertices, faces, "sample_surface")
    return np.asarray(_sample(v, f, int(n), seed)[0], dtype=float)


def _bvh(vertices: np.ndarray, faces: np.ndarray):
    from .geometry.closest import TriangleBVH

    return TriangleBVH(vertices, faces)


def surface_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray
                      ) -> np.ndarray:
    """Exact distance (mm) of each point (P, 3) to the triangle mesh ``(vertices, faces)``."""
    v, f = _mesh(vertices, faces, "surface_distances")
    return np.asarray(_bvh(v, f).query(np.asarray(points, dtype=float).reshape(-1, 3))
                      .distance, dtype=float)


def _stats(d_ab: np.ndarray, d_ba: np.ndarray) -> dict[str, float]:
    pooled = np.concatenate([d_ab, d_ba])
    return {
        "mean": 0.5 * (float(d_ab.mean()) + float(d_ba.mean())),
        "p95": float(np.percentile(pooled, 95)),
        "max": float(pooled.max()),
        "a_to_b_mean": float(d_ab.mean()),
        "b_to_a_mean": float(d_ba.mean()),
    }


# ------------------------------------------------------------------------------ surfaces
def symmetric_surface_distance(va: np.ndarray, fa: np.ndarray, vb: np.ndarray, fb: np.ndarray,
                               *, n_samples: int = 5000, seed: int = 0) -> dict[str, float]:
    """Symmetric surface distance between meshes A and B (mm).

    ``n_samples`` area-uniform samples of A against B's triangles and as many of B
    against A's. Returns ``mean = (mean_ab + mean_ba) / 2``, ``p95`` and ``max`` of the
    pooled ``2 n_samples`` distances, ``a_to_b_mean``, ``b_to_a_mean``.
    """
    va, fa = _mesh(va, fa, "symmetric_surface_distance (A)")
    vb, fb = _mesh(vb, fb, "symmetric_surface_distance (B)")
    sa = sample_surface(va, fa, n_samples, seed)
    sb = sample_surface(vb, fb, n_samples, seed + 1)
    d_ab = surface_distances(sa, vb, fb)
    d_ba = surface_distances(sb, va, fa)
    return _stats(d_ab, d_ba)


def mislabelled_share(positions: np.ndarray, template: Template,
                      truth_bones: Mapping[str, tuple[np.ndarray, np.ndarray]]
                      ) -> dict[str, float]:
    """Per bone, the fraction of its vertices whose nearest true bone is another bone.

    The true bones are joined into one mesh whose triangles carry their bone's name;
    the nearest triangle of each registered vertex names its nearest true bone (ties
    between bones at the same distance go to either). Only bones present in both
    ``template`` and ``truth_bones`` are scored.
    """
    positions = _positions(positions, template)
    names = [n for n in template.bone_names if n in truth_bones]
    labels, verts, faces = [], [], []
    offset = 0
    truth_names = list(truth_bones)
    for k, name in enumerate(truth_names):
        v, f = _mesh(*truth_bones[name], f"truth bone {name!r}")
        verts.append(v)
        faces.append(f + offset)
        labels.append(np.full(len(f), k))
        offset += len(v)
    face_label = np.concatenate(labels)
    tree = _bvh(np.concatenate(verts), np.concatenate(faces))
    vid = np.flatnonzero(np.isin(template.vertex_bone,
                                 [template.bone_index(n) for n in names]))
    nearest = face_label[tree.query(positions[vid]).face]
    own = np.array([truth_names.index(template.bone_names[b]) if template.bone_names[b]
                    in truth_bones else -1 for b in range(template.n_bones)])
    wrong = nearest != own[template.vertex_bone[vid]]
    bone_of = template.vertex_bone[vid]
    n_wrong = np.bincount(bone_of, weights=wrong, minlength=template.n_bones)
    n_all = np.bincount(bone_of, minlength=template.n_bones)
    return {n: float(n_wrong[template.bone_index(n)] / max(n_all[template.bone_index(n)], 1))
            for n in names}


def _positions(positions: np.ndarray, template: Template) -> np.ndarray:
    p = np.asarray(positions, dtype=float)
    if p.shape != (template.n_vertices, 3):
        raise TemplateError(
            f"positions must have shape ({template.n_vertices}, 3), one row per template "
            f"vertex (got {p.shape})"
        )
    return p


def per_bone_surface_metrics(positions: np.ndarray, template: Template,
                             truth_bones: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
                             n_samples: int = 5000, seed: int = 0) -> list[dict]:
    """Surface metrics of every bone the template and the truth share (evaluation.md).

    ``positions`` (N, 3): the registered template vertices (mm); ``truth_bones``: true
    bone surfaces by name. One row per shared bone, in template order:
    ``{bone, mean, p95, max, a_to_b_mean, b_to_a_mean, mislabelled}`` where A is the
    registered bone, B the true bone, and ``mislabelled`` is :func:`mislabelled_share`.
    """
    positions = _positions(positions, template)
    names = [n for n in template.bone_names if n in truth_bones]
    if not names:
        raise TemplateError(
            "no bone of the template is among the truth bones: name them alike "
            f"(template: {', '.join(template.bone_names[:5])}...; "
            f"truth: {', '.join(list(truth_bones)[:5])}...)"
        )
    share = mislabelled_share(positions, template, truth_bones)
    rows = []
    for k, name in enumerate(names):
        va, fa = template.bone_mesh(name, positions)
        vb, fb = _mesh(*truth_bones[name], f"truth bone {name!r}")
        row = {"bone": name}
        row.update(symmetric_surface_distance(va, fa, vb, fb, n_samples=n_samples,
                                              seed=seed + 2 * k))
        row["mislabelled"] = share[name]
        rows.append(row)
    return rows


def summarise(rows: Sequence[Mapping]) -> dict[str, float]:
    """Per-pair summary of per-bone rows: the mean over bones of ``mean``, the worst
    ``p95``, the worst ``mislabelled`` (and the worst ``max``) -- whichever the rows carry.
    """
    if not rows:
        raise TemplateError("summarise: no rows (no bone was scored)")
    out: dict[str, float] = {"bones": float(len(rows))}
    if all("mean" in r for r in rows):
        out["mean"] = float(np.mean([r["mean"] for r in rows]))
    for key in ("p95", "mislabelled", "max"):
        if all(key in r for r in rows):
            worst = max(rows, key=lambda r: r[key])
            out[f"{key}_worst"] = float(worst[key])
            out[f"{key}_worst_bone"] = worst.get("bone", "")
    return out


# ------------------------------------------------------------------------------ synthetic truth
def vertex_errors(positions: np.ndarray, truth_positions: np.ndarray, vertex_bone: np.ndarray,
                  bone_names: Sequence[str]) -> list[dict]:
    """Per-bone error to known corresponding positions, ``|x_i - x*_i|`` (mm).

    One row per bone: ``{bone, n, mean, p95, max}``.
    """
    p = np.asarray(positions, dtype=float)
    q = np.asarray(truth_positions, dtype=float)
    vb = np.asarray(vertex_bone, dtype=np.int64).ravel()
    if p.shape != q.shape or p.ndim != 2 or p.shape[1] != 3 or len(vb) != len(p):
        raise TemplateError(
            "vertex_errors: positions, truth_positions (N, 3) and vertex_bone (N,) must agree "
            f"(got {p.shape}, {q.shape}, {vb.shape})"
        )
    e = np.linalg.norm(p - q, axis=1)
    order = np.argsort(vb, kind="stable")
    bounds = np.searchsorted(vb[order], np.arange(len(bone_names) + 1))
    rows = []
    for b, name in enumerate(bone_names):
        eb = e[order[bounds[b]:bounds[b + 1]]]
        if len(eb) == 0:
            continue
        rows.append({"bone": name, "n": int(len(eb)), "mean": float(eb.mean()),
                     "p95": float(np.percentile(eb, 95)), "max": float(eb.max())})
    return rows


def vertex_error_summary(positions: np.ndarray, truth_positions: np.ndarray) -> dict[str, float]:
    """Error over all vertices: ``{mean, p95, max}`` of ``|x_i - x*_i|`` (mm)."""
    e = np.linalg.norm(np.asarray(positions, float) - np.asarray(truth_positions, float), axis=1)
    return {"mean": float(e.mean()), "p95": float(np.percentile(e, 95)), "max": float(e.max())}


def frame_errors(frame_a: np.ndarray, frame_b: np.ndarray) -> tuple[float, float]:
    """``(origin distance mm, rotation angle deg)`` between two 4x4 frames.

    The angle is that of ``R_a^T R_b`` (the rotation taking one frame's axes to the
    other's). Stacks (..., 4, 4) give arrays.
    """
    A = np.asarray(frame_a, dtype=float)
    B = np.asarray(frame_b, dtype=float)
    if A.shape[-2:] != (4, 4) or B.shape[-2:] != (4, 4):
        raise TemplateError(f"frame_errors: give 4x4 frames (got {A.shape} and {B.shape})")
    d = np.linalg.norm(A[..., :3, 3] - B[..., :3, 3], axis=-1)
    R = np.swapaxes(A[..., :3, :3], -1, -2) @ B[..., :3, :3]
    ang = np.degrees(rotation_angle(R))
    if np.ndim(d) == 0:
        return float(d), float(ang)
    return d, ang


def axis_angle_error(axis_a: np.ndarray, axis_b: np.ndarray, *, sign_insensitive: bool = True
                     ) -> float | np.ndarray:
    """Angle (deg) between two axes (..., 3); with ``sign_insensitive`` an axis and its
    opposite are the same (joint axes), so the result lies in [0, 90]."""
    a = np.asarray(axis_a, dtype=float)
    b = np.asarray(axis_b, dtype=float)
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    if np.any(na == 0) or np.any(nb == 0):
        raise TemplateError("axis_angle_error: an axis has zero length")
    c = np.sum(a * b, axis=-1)
    s = np.linalg.norm(np.cross(a, b), axis=-1)
    if sign_insensitive:
        c = np.abs(c)
    ang = np.degrees(np.arctan2(s, c))
    return float(ang) if np.ndim(ang) == 0 else ang


def joint_angle_errors(rotvecs_a: np.ndarray, rotvecs_b: np.ndarray) -> np.ndarray:
    """Per joint, the angle (deg) of the relative rotation ``R(a)^T R(b)``, (J,)."""
    a = np.asarray(rotvecs_a, dtype=float).reshape(-1, 3)
    b = np.asarray(rotvecs_b, dtype=float).reshape(-1, 3)
    if a.shape != b.shape:
        raise TemplateError(
            f"joint_angle_errors: give as many rotation vectors each way (got {a.shape}, "
            f"{b.shape})"
        )
    return np.degrees(rotation_distance(a, b))


def joint_angle_summary(result: Template, truth_rotvecs: np.ndarray) -> dict:
    """Joint angles (deg) of ``result``'s frames (``J = pT^-1 cT``) against true joint
    rotation vectors (J, 3) rad, e.g. :meth:`SyntheticSubject.truth_joint_state`.

    The truth is first projected into the joint limits (:func:`skelmorph.pose.
    project_rotation`): the closest pose a valid result can take (the truth itself for
    joints inside their limits; a subject posed beyond them is scored against its
    nearest valid pose). Errors are summarised over the joints with an active axis
    (:func:`skelmorph.limits.active_axes`): ``active_median_deg``, ``active_max_deg``; and
    ``fixed_max_deg``, the largest error of the others (welds, held at rest within their
    small tolerance). ``errors_deg``: every joint's error (J,), template order.
    """
    from .limits import active_axes, joint_arrays, project_rotations
    from .skeleton import joint_state

    if not result.joints:
        raise TemplateError("joint_angle_summary: the result has no joints")
    _, rv = joint_state(result, np.tile(np.eye(4), (result.n_bones, 1, 1)))
    truth = project_rotations(np.asarray(truth_rotvecs, dtype=float),
                              joint_arrays(result).angles)
    e = joint_angle_errors(rv, truth)
    active = active_axes(result).any(axis=1)
    return {
        "active_median_deg": float(np.median(e[active])) if active.any() else float("nan"),
        "active_max_deg": float(e[active].max()) if active.any() else float("nan"),
        "fixed_max_deg": float(e[~active].max()) if (~active).any() else 0.0,
        "errors_deg": e,
    }
