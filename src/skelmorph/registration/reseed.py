"""Recovery of captured or badly fitted bones: a local multi-start re-seeding.

A small bone that slid onto its neighbour (a distal phalanx on the middle one, a talus on
the tibia after a poor start) leaves its own place on the target uncovered; one fitted
across two places is deformed; one slid along a fused target has its joint come apart.
Each bone the verdict (:mod:`skelmorph.verdict`) does not rate ``ok`` for its place, its
shape or its joint (a reason from :data:`RESEED_CHECKS`) is re-seeded
as a *group*: the bone alone, then, when that does not make it ``ok``, its *chain* — the
bone with its joint neighbours no larger than ``chain_size`` x it (the talus with the
calcaneus). For a group ``G`` (lengths mm, ``tol`` the verdict's match tolerance):

1. *shape*: each bone of ``G`` restarts from the template's own bone, stretched by the
   skeleton's proportions (:func:`skelmorph.verdict.global_stretch`), at its best
   similarity onto its current vertices (the shape the levels gave it may be the
   capture's);
2. *place*: the target points no other bone claims (farther than ``tol`` from the other
   bones' surface) within ``reach`` x the diagonal of ``G`` of its centroid;
3. *hypotheses*: rotations about the centroid of ``G`` (none; 30 and 60 deg either way
   about each of its principal axes; 180 deg about each) x translations (none; onto the
   centroid of the place; onto each of ``clusters`` k-means centres of it), each refined
   by a trimmed rigid ICP onto the place — all at once: one KD-tree query per iteration,
   batched Kabsch;
4. *score*, a robust symmetric cost with ``c = cap x tol``::

       cost = mean_{v in G} (c if v is within tol of another bone else min(d(v, target), c))
            + mean_{p in place} min(d(p, G), c)

   (far template, template on a neighbour, uncovered target each cost up to ``c``);
5. the cheapest hypothesis is refitted — the registration's last ``schedule.reseed_levels``
   levels run again from it (:func:`skelmorph.registration.driver.register`; without a
   ``refit``, taken as it is) — and kept only when the verdict of the result rates the
   bones better and no joint of the group further apart (:func:`improved`); else the
   registration stays where it was.

Only a local failure is re-seeded: when more than a quarter of the bones (and more
than two) are flagged, the run diverged as a whole and nothing moves.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.cluster.vq import kmeans2
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..geometry.closest import TriangleBVH
from ..geometry.rigid import apply, kabsch
from ..model import Template
from ..verdict import STATUSES, Verdict, assess, global_stretch

#: Verdict checks whose warning means "not in its place, its shape or its joint":
#: re-seeded. Not ``matched`` alone: a bone largely off the target that still claims its
#: share of it (coverage) and lies on no neighbour is cut by the field of view (a
#: forearm's shafts at a hand scan's edge; re-seeding them slid them along themselves:
#: posed MyoHand draws 0, 5, 11, 24, radius 3.6 -> 7.1 % mislabelled on draw 24).
RESEED_CHECKS = ("overlap", "coverage", "deformation", "dislocation")


def reseed_candidates(verdict: Verdict) -> list[int]:
    """Indices of the bones rated suspect or failed for a reason of :data:`RESEED_CHECKS`."""
    return [b for b, bv in enumerate(verdict.bones)
            if bv.status != "ok" and set(bv.flagged_checks) & set(RESEED_CHECKS)]


def chain_of(template: Template, bone: int, chain_size: float = 3.0) -> list[int]:
    """``bone`` with its joint neighbours (parent and children) whose rest diagonal is at
    most ``chain_size`` x its own (a talus with its calcaneus, not with its tibia)."""
    names, vb = template.bone_names, template.vertex_bone
    diagonal = np.array([np.linalg.norm(np.ptp(template.rest[vb == b], axis=0))
                         for b in range(template.n_bones)])
    out = [bone]
    for j in template.joints:
        for a, b in ((j.parent, j.child), (j.child, j.parent)):
            if a == names[bone] and b in names:
                other = names.index(b)
                if other not in out and diagonal[other] <= chain_size * diagonal[bone]:
                    out.append(other)
    return out


def _hypothesis_rotations(points: np.ndarray) -> np.ndarray:
    """(H, 3, 3): identity; +-30, +-60 deg about each principal axis of ``points``; 180 deg
    about each."""
    axes = np.linalg.svd(points - points.mean(axis=0), full_matrices=False)[2]
    rotvecs = [np.zeros(3)]
    for a in axes:
        rotvecs += [np.radians(deg) * a for deg in (-60, -30, 30, 60, 180)]
    return Rotation.from_rotvec(np.array(rotvecs)).as_matrix()


def _batched_kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(H, 4, 4) rigid transforms minimising ``sum_i w_hi |T_h src_hi - dst_hi|^2`` for
    (H, n, 3) point sets (Kabsch, det +1)."""
    W = np.maximum(w.sum(axis=1), 1e-12)[:, None]
    cs = np.einsum("hn,hnk->hk", w, src) / W
    cd = np.einsum("hn,hnk->hk", w, dst) / W
    M = np.einsum("hn,hni,hnj->hij", w, dst - cd[:, None], src - cs[:, None])
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    U[:, :, 2] *= d[:, None]
    R = U @ Vt
    T = np.tile(np.eye(4), (len(src), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = cd - np.einsum("hij,hj->hi", R, cs)
    return T


def _apply_batched(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(H, n, 3) points ``points`` (n, 3) or (H, n, 3) moved by each (H, 4, 4)."""
    if points.ndim == 2:
        return np.einsum("hij,nj->hni", T[:, :3, :3], points) + T[:, None, :3, 3]
    return np.einsum("hij,hnj->hni", T[:, :3, :3], points) + T[:, None, :3, 3]


def _multi_start(points: np.ndarray, place: np.ndarray, *, clusters: int, iterations: int,
                 trim: float, seed: int = 0) -> np.ndarray:
    """(H, 4, 4): each hypothesis (module docstring, step 3) refined by a trimmed rigid ICP
    of ``points`` (n, 3) onto ``place`` (m, 3)."""
    centre = points.mean(axis=0)
    k = min(clusters, len(place))
    centres = kmeans2(place, k, minit="++", seed=seed)[0] if k > 1 else place[:0]
    shifts = np.vstack([np.zeros(3), place.mean(axis=0) - centre, centres - centre])
    R = _hypothesis_rotations(points)
    H = len(R) * len(shifts)
    T = np.tile(np.eye(4), (H, 1, 1))
    T[:, :3, :3] = np.repeat(R, len(shifts), axis=0)
    T[:, :3, 3] = (centre - np.einsum("hij,j->hi", T[:, :3, :3], centre)
                   + np.tile(shifts, (len(R), 1)))
    tree = cKDTree(place)
    for _ in range(iterations):
        p = _apply_batched(T, points)
        d, i = tree.query(p.reshape(-1, 3))
        d = d.reshape(H, -1)
        keep = (d <= np.quantile(d, trim, axis=1)[:, None]).astype(float)
        T = _batched_kabsch(p, place[i.reshape(H, -1)], keep) @ T
    return T


def _cost(moved: np.ndarray, place: np.ndarray, target_tree: cKDTree,
          others: TriangleBVH | None, tol: float, cap: float) -> np.ndarray:
    """(H,) robust symmetric cost of each hypothesis ``moved`` (H, n, 3) (module docstring,
    step 4), ``c = cap``."""
    H, n = moved.shape[:2]
    flat = moved.reshape(-1, 3)
    fwd = np.minimum(target_tree.query(flat, distance_upper_bound=cap)[0], cap)
    if others is not None:
        fwd[others.query(flat, max_distance=tol).distance <= tol] = cap
    back = np.array([np.minimum(cKDTree(m).query(place, distance_upper_bound=cap)[0], cap)
                     .mean() for m in moved])
    return fwd.reshape(H, n).mean(axis=1) + back


def _reseed_group(template: Template, x: np.ndarray, tv: np.ndarray, verdict: Verdict,
                  group: list[int], stretched: np.ndarray, *, target_tree: cKDTree,
                  reach: float, min_area: float, clusters: int, iterations: int,
                  trim: float, cap: float, n_points: int) -> np.ndarray | None:
    """``x`` with ``group`` at its best hypothesis (module docstring, steps 1-4), or None
    when its place is too small."""
    vb, tol = template.vertex_bone, verdict.tolerance_mm
    sel = np.isin(vb, group)
    start = x.copy()
    for b in group:  # 1. the template's own shape, at its best similarity
        own = vb == b
        start[own] = apply(kabsch(stretched[own], x[own], scale=True), stretched[own])
    other_faces = template.faces[~sel[template.faces[:, 0]]]
    others = TriangleBVH(x, other_faces) if len(other_faces) else None
    claimed = np.zeros(len(tv), dtype=bool)
    if others is not None:
        claimed = others.query(tv, max_distance=tol).distance <= tol
    centre = x[sel].mean(axis=0)
    diagonal = float(np.linalg.norm(np.ptp(x[sel], axis=0)))
    place = tv[~claimed & (np.linalg.norm(tv - centre, axis=1) < reach * diagonal)]
    if len(place) < min_area * sel.sum():
        return None
    idx = np.flatnonzero(sel)
    idx = idx[np.linspace(0, len(idx) - 1, min(n_points, len(idx))).astype(int)]
    T = _multi_start(start[idx], place, clusters=clusters, iterations=iterations, trim=trim)
    cost = _cost(_apply_batched(T, start[idx]), place, target_tree, others, tol, cap * tol)
    trial = x.copy()
    trial[sel] = apply(T[int(np.argmin(cost))], start[sel])
    return trial


def improved(before: Verdict, after: Verdict, group: list[int], min_gain: float = 0.05
             ) -> bool:
    """Whether ``after`` rates the bones of ``group`` better than ``before`` (module
    docstring, step 5): no bone rated worse, the group's largest joint dislocation
    (:func:`skelmorph.verdict.joint_dislocations`) not larger, and the group's statuses
    better, or the same with ``matched + coverage - overlap`` summed over the group up by
    ``min_gain``. (Without the dislocation, posed MyoHand draw 5's ring distal phalanx,
    rated failed for an overlap while 6 % mislabelled, went to a place 24 % on its
    neighbour, its joint apart by 9 % of the middle phalanx, rated only suspect.)"""
    rank = [STATUSES.index(bv.status) for bv in before.bones]
    new = [STATUSES.index(bv.status) for bv in after.bones]
    if any(n > r for n, r in zip(new, rank, strict=True)):
        return False
    if (max(after.bones[b].dislocation for b in group)
            > max(before.bones[b].dislocation for b in group)):
        return False
    r0, r1 = sum(rank[b] for b in group), sum(new[b] for b in group)
    return r1 < r0 or (r1 == r0 and _quality(after, group) >= _quality(before, group) + min_gain)


def _quality(verdict: Verdict, group: list[int]) -> float:
    return sum(verdict.bones[b].matched + verdict.bones[b].coverage - verdict.bones[b].overlap
               for b in group)


#: ``refit(positions, reseeded) -> (positions, verdict, commit)``: the registration's last
#: level(s) run again from ``positions`` without changing its state, the verdict of their
#: result (the bones ``reseeded`` named to it) and a callable that makes that result the
#: registration's state.
Refit = Callable[[np.ndarray, tuple[str, ...]],
                 tuple[np.ndarray, Verdict, Callable[[], None]]]


def reseed_captured(template: Template, x: np.ndarray, tv: np.ndarray, tf: np.ndarray,
                    verdict: Verdict, *, refit: Refit | None = None, reach: float = 3.0,
                    min_area: float = 0.3, chain_size: float = 3.0, clusters: int = 4,
                    iterations: int = 15, trim: float = 0.8, cap: float = 3.0,
                    n_points: int = 600, min_gain: float = 0.05, max_share: float = 0.25,
                    target_bvh: TriangleBVH | None = None
                    ) -> tuple[np.ndarray, Verdict, list[str]]:
    """The bones of ``verdict`` that are not ok for their place or shape re-seeded (module
    docstring): the positions (N, 3) mm, their verdict and the names of the bones moved.

    Each group's best hypothesis goes through ``refit`` (None: taken as it is) and is kept
    (``commit``) when :func:`improved`; a bone whose own re-seeding leaves it not ok is
    tried again with its chain. More than ``max_share`` of the bones (and more than 2)
    flagged is a run that diverged as a whole: nothing is re-seeded."""
    x = np.asarray(x, dtype=float).copy()
    tv = np.asarray(tv, dtype=float)
    candidates = reseed_candidates(verdict)
    moved: list[str] = []
    if not candidates or len(candidates) > max(2.0, max_share * template.n_bones):
        return x, verdict, moved  # none, or a diverged run: nothing local to recover
    target_tree = cKDTree(tv)
    stretched = template.rest @ global_stretch(template.rest, x, template.vertex_bone).T
    for b in candidates:
        if template.bone_names[b] in moved:
            continue
        chain = chain_of(template, b, chain_size)
        for group in ([b], chain) if len(chain) > 1 else ([b],):
            trial = _reseed_group(template, x, tv, verdict, group, stretched,
                                  target_tree=target_tree, reach=reach, min_area=min_area,
                                  clusters=clusters, iterations=iterations, trim=trim,
                                  cap=cap, n_points=n_points)
            if trial is None:
                continue
            names = tuple(template.bone_names[g] for g in group + [
                template.bone_index(n) for n in moved if template.bone_index(n) not in group])
            if refit is None:
                y, after = trial, assess(template, trial, tv, tf, target_bvh=target_bvh,
                                         reseeded=names)
                commit = None
            else:
                y, after, commit = refit(trial, names)
            if not improved(verdict, after, group, min_gain):
                continue
            if commit is not None:
                commit()
            x, verdict = y, after
            moved += [template.bone_names[g] for g in group
                      if template.bone_names[g] not in moved]
            if verdict.bones[b].status == "ok":
                break
    return x, verdict, moved
