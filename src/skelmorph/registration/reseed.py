"""Recovery of captured bones: a bone the verdict found on its neighbour is re-seeded.

A small bone that slid onto its neighbour (a distal phalanx on the middle one, a talus
on the calcaneus) leaves its own place on the target uncovered. For each bone the
verdict rates ``failed`` for overlap or coverage (:mod:`skelmorph.verdict`):

1. the *uncovered* target points near it — farther than the match tolerance from every
   result bone, within ``reach`` x its diagonal of its centroid — are its candidate place;
2. when they add up to at least ``min_area`` of its area, the bone is moved rigidly onto
   them: its centroid onto theirs, then a rigid ICP (point to point, trimmed) onto them;
3. the move is kept when the bone's own verdict measures improve (more of it on the
   target, less on other bones).

The registration then runs its last level again from there (:func:`register`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.closest import TriangleBVH
from ..geometry.rigid import apply, kabsch
from ..model import Template
from ..verdict import Verdict, assess

#: Verdict checks whose failure means "captured": the bone is re-seeded.
CAPTURE_CHECKS = ("overlap", "coverage")


def _uncovered(template: Template, x: np.ndarray, tv: np.ndarray, tol: float) -> np.ndarray:
    """Target vertices farther than ``tol`` from the result surface."""
    return TriangleBVH(x, template.faces).query(tv).distance > tol


def _rigid_icp(points: np.ndarray, target: np.ndarray, iterations: int = 20,
               trim: float = 0.8) -> np.ndarray:
    """4x4 rigid transform of ``points`` onto the point set ``target`` (trimmed pairs)."""
    tree = cKDTree(target)
    T = np.eye(4)
    for _ in range(iterations):
        p = apply(T, points)
        d, i = tree.query(p)
        keep = d <= np.quantile(d, trim)
        T = kabsch(p[keep], target[i[keep]]) @ T
    return T


def reseed_captured(template: Template, x: np.ndarray, tv: np.ndarray, tf: np.ndarray,
                    verdict: Verdict, *, reach: float = 3.0, min_area: float = 0.3,
                    target_bvh: TriangleBVH | None = None) -> tuple[np.ndarray, list[str]]:
    """Positions (N, 3) mm with the captured bones of ``verdict`` moved onto their
    uncovered place (module docstring), and the names of the bones moved."""
    x = np.asarray(x, dtype=float).copy()
    vb = template.vertex_bone
    moved = []
    for bv in verdict.bones:
        if not set(bv.failed_checks) & set(CAPTURE_CHECKS):
            continue
        b = template.bone_index(bv.bone)
        sel = vb == b
        free = _uncovered(template, x, tv, verdict.tolerance_mm)
        centre = x[sel].mean(axis=0)
        diagonal = float(np.linalg.norm(np.ptp(x[sel], axis=0)))
        near = free & (np.linalg.norm(tv - centre, axis=1) < reach * diagonal)
        if near.sum() < min_area * sel.sum():
            continue
        place = tv[near]
        start = np.eye(4)
        start[:3, 3] = place.mean(axis=0) - centre
        T = _rigid_icp(apply(start, x[sel]), place) @ start
        trial = x.copy()
        trial[sel] = apply(T, x[sel])
        after = assess(template, trial, tv, tf, target_bvh=target_bvh).bones[b]
        if after.matched >= bv.matched and after.overlap < bv.overlap \
                and after.coverage > bv.coverage:
            x = trial
            moved.append(bv.bone)
    return x, moved
