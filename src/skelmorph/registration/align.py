"""Initial alignment of a whole template onto a target surface (method.md section 7).

Subjects sit in different scanner frames, so registration starts by finding one
similarity transform ``x -> s R x + t`` of the whole skeleton:

1. area-weighted centroids and principal axes of inertia of both surfaces;
2. the sign flips of the axes: 4 proper rotations (det +1), and the 4 reflections
   only on request (a right limb must not become a left one);
3. each candidate refined by a short similarity ICP with closest points both ways, from
   the centroids and from starts shifted along the target's long axis (``shifts`` x its
   length: a target with anatomy the template lacks, or cut by the field of view, has
   its centroid elsewhere). With ``overlap`` (the rigid start's; the joint search's
   candidates keep the pooled 90 % quantile, :mod:`skelmorph.registration.start`) each
   direction keeps only the pairs of its own estimated overlap (:func:`overlap_pairs`):
   the target's pelvis that a pelvis-less template lacks is left out of the backward
   pairs, a bone the target lacks out of the forward ones, so neither drags the scale
   (the pooled quantile grew such a template 1.34 x, its bones' area ratio 1.15 x, and
   left its femur 107 mm off: ``benchmarks/robustness.py``, ``lowerlimb-extra``);
4. the candidate with the smallest *median* symmetric distance wins (``score``: robust to
   up to half of either surface having no counterpart).

Measured on the held-out lower limbs of ``benchmarks/robustness.py`` (template without
the pelvis onto a target with it): the mean-distance pick started the skeleton upside
down (520-590 mm off), the median pick of the shifted starts 50-80 mm off; on the whole
lower-limb targets (perturbed, or without a bone) both pick the same candidate.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ..geometry.closest import TriangleBVH
from ..geometry.mesh import face_areas
from ..geometry.rigid import apply, kabsch


@dataclass
class Alignment:
    """A similarity transform (4x4, rotation part scaled) and its residual (mm)."""

    matrix: np.ndarray
    residual: float
    candidates: list[float]
    candidate_matrices: list[np.ndarray] | None = None
    mirrored_residual: float | None = None  # best of the mirrored candidates (mm)
    score: float = np.inf  # median symmetric distance (mm), what the candidates compete on


def surface_moments(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted centroid (3,) and covariance (3, 3) of a triangle surface (mm, mm^2)."""
    tri = vertices[faces]
    area = face_areas(vertices, faces)
    w = area / area.sum()
    c = tri.mean(axis=1)
    centroid = w @ c
    d = tri - centroid
    # Exact second moment of a triangle: (sum_i d_i d_i^T + (sum d)(sum d)^T) / 12.
    s = d.sum(axis=1)
    cov = (np.einsum("f,fij,fik->jk", w, d, d) + np.einsum("f,fj,fk->jk", w, s, s)) / 12.0
    return centroid, cov


def inertia_candidates(
    src_v: np.ndarray, src_f: np.ndarray, dst_v: np.ndarray, dst_f: np.ndarray,
    *, allow_reflection: bool = False, scale: bool = True,
) -> list[np.ndarray]:
    """Similarity transforms that map the source's inertia axes onto the target's."""
    cs, Cs = surface_moments(src_v, src_f)
    cd, Cd = surface_moments(dst_v, dst_f)
    es, Vs = np.linalg.eigh(Cs)
    ed, Vd = np.linalg.eigh(Cd)
    s = float(np.sqrt(ed.sum() / es.sum())) if scale else 1.0
    out = []
    for signs in itertools.product((1.0, -1.0), repeat=3):
        R = (Vd * np.array(signs)) @ Vs.T
        if np.linalg.det(R) < 0 and not allow_reflection:
            continue
        T = np.eye(4)
        T[:3, :3] = s * R
        T[:3, 3] = cd - s * R @ cs
        out.append(T)
    return out


#: Overlap estimate of :func:`overlap_pairs`: the exponent of the fractional RMSD (Phillips,
#: Liu & Tomasi's value) and the least overlap share it may choose.
FRMSD_LAMBDA = 3.0
LEAST_OVERLAP = 0.4


def overlap_pairs(d: np.ndarray, lam: float = FRMSD_LAMBDA,
                  least: float = LEAST_OVERLAP) -> np.ndarray:
    """Mask of the pairs (distances ``d``, mm) in the estimated overlap of two surfaces.

    The ``f n`` shortest distances are kept, ``f`` in ``[least, 1]`` minimising the
    fractional RMSD ``FRMSD(f) = RMSD(f) / f^lam`` (Phillips, Liu & Tomasi, "Outlier
    robust ICP for minimizing fractional RMSD", 3DIM 2007): dropping pairs pays only
    while the RMSD falls faster than ``f^lam``, so a surface wholly matched keeps nearly
    all, one with a part the other lacks drops that part's far pairs.
    """
    d = np.asarray(d, float)
    n = len(d)
    order = np.argsort(d, kind="stable")
    k = np.arange(1, n + 1)
    f = k / n
    frmsd = np.sqrt(np.cumsum(d[order] ** 2) / k) / f ** lam
    frmsd[f < least] = np.inf
    keep = np.zeros(n, bool)
    keep[order[: int(np.argmin(frmsd)) + 1]] = True
    return keep


def similarity_icp(
    src_v: np.ndarray, src_f: np.ndarray, dst_bvh: TriangleBVH, dst_v: np.ndarray,
    start: np.ndarray, *, iterations: int = 15, scale: bool = True, trim: float = 0.9,
    max_points: int | None = 4000, overlap: bool = False,
) -> Alignment:
    """Refine a similarity transform with closest points both ways (trimmed: the pooled
    pairs up to their ``trim`` quantile or, with ``overlap``, each direction's pairs in
    its own estimated overlap, :func:`overlap_pairs`).

    With ``max_points``, at most that many evenly strided source vertices and target
    vertices are queried each way (the surfaces themselves stay whole): the start only
    needs a few millimetres of accuracy, the levels that follow do the rest.
    """
    T = start.copy()
    src_bvh = None
    step_d = max(1, len(dst_v) // max_points) if max_points else 1
    dst_v = dst_v[::step_d]
    step_s = max(1, len(src_v) // max_points) if max_points else 1
    sub = np.arange(0, len(src_v), step_s)
    for _ in range(max(1, iterations)):
        x = apply(T, src_v)
        fwd = dst_bvh.query(x[sub])
        if src_bvh is None:
            src_bvh = TriangleBVH(x, src_f)
        else:
            src_bvh.refit(x)
        bwd = src_bvh.query(dst_v)
        # Pairs (template point -> target point): forward and backward, trimmed.
        a_src = np.concatenate([x[sub], bwd.points])
        a_dst = np.concatenate([fwd.points, dst_v])
        if overlap:
            keep = np.concatenate([overlap_pairs(fwd.distance), overlap_pairs(bwd.distance)])
        else:
            d = np.concatenate([fwd.distance, bwd.distance])
            keep = d <= np.quantile(d, trim)
        step = kabsch(a_src[keep], a_dst[keep], scale=scale)
        T = step @ T
    x = apply(T, src_v)
    src_bvh.refit(x)
    d_fwd, d_bwd = dst_bvh.query(x[sub]).distance, src_bvh.query(dst_v).distance
    residual = 0.5 * (d_fwd.mean() + d_bwd.mean())
    return Alignment(T, float(residual), [],
                     score=float(0.5 * (np.median(d_fwd) + np.median(d_bwd))))


def align_skeleton(
    src_v: np.ndarray, src_f: np.ndarray, dst_v: np.ndarray, dst_f: np.ndarray,
    *, allow_reflection: bool = False, scale: bool = True, iterations: int = 15,
    dst_bvh: TriangleBVH | None = None, check_mirror: bool = True,
    shifts: tuple[float, ...] = (), overlap: bool = True,
) -> Alignment:
    """Best similarity transform of the whole template onto the target (see module doc).

    With ``check_mirror`` (and reflections not allowed) the 4 mirrored candidates are
    refined too, and the best of their residuals is ``mirrored_residual``: a target much
    better fitted mirrored is the other side (a left limb for a right template).
    ``shifts``: also start each candidate moved by these fractions of the target's length
    along its long axis (:data:`skelmorph.registration.start.SHIFTS`); the best by
    ``score`` wins. ``candidate_matrices`` (the joint search's starts) are unshifted.
    ``overlap``: each ICP direction trimmed to its estimated overlap (module doc, step 3;
    False: the pooled 90 % quantile of the distances both ways).
    """
    bvh = dst_bvh or TriangleBVH(dst_v, dst_f)
    _, cov = surface_moments(dst_v, dst_f)
    ev, evec = np.linalg.eigh(cov)
    length = 2.0 * np.sqrt(3.0 * ev[-1])  # of a uniform rod with the target's long moment
    best: Alignment | None = None
    mirrored = None
    scores = []
    mats = []
    for T0 in inertia_candidates(src_v, src_f, dst_v, dst_f, allow_reflection=True,
                                 scale=scale):
        reflected = np.linalg.det(T0[:3, :3]) < 0
        if reflected and not (allow_reflection or check_mirror):
            continue
        a = similarity_icp(src_v, src_f, bvh, dst_v, T0, iterations=iterations, scale=scale,
                           overlap=overlap)
        if reflected and not allow_reflection:
            mirrored = a.residual if mirrored is None else min(mirrored, a.residual)
            continue
        scores.append(a.residual)
        mats.append(a.matrix)
        for shift in shifts:
            T = T0.copy()
            T[:3, 3] += shift * length * evec[:, -1]
            b = similarity_icp(src_v, src_f, bvh, dst_v, T, iterations=iterations,
                               scale=scale, overlap=overlap)
            a = b if b.score < a.score else a
        if best is None or a.score < best.score:
            best = a
    assert best is not None
    best.candidates = scores
    best.candidate_matrices = mats
    best.mirrored_residual = mirrored
    return best
