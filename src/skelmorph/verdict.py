"""How far a registration can be trusted, computed without ground truth.

A residual over the matches a registration kept says nothing about the matches it
dropped: a bone that slid onto its neighbour, or a whole skeleton that diverged, can
keep a small residual over its last 5 % of pairs. The verdict therefore looks at
*every* template vertex and *every* target point (lengths mm):

* per bone ``b``:
  - ``to_target_mean``, ``to_target_p95``: distances of all of its vertices to the target
    surface (exact closest points);
  - ``matched``: the share of its vertices within ``tol`` of the target;
  - ``overlap``: the share of its vertices on another bone's surface (closer than
    ``overlap_mm``) or inside another bone (deeper than ``overlap_mm``, by the side of the
    closest face) — a bone captured by its neighbour sits on it; bones that meet at a
    joint keep a gap. An overlap with a neighbour that is itself largely off the target
    (cut by the field of view) while this bone is on its place is the neighbour's: its
    hidden part, which nothing on the target places, lies on this bone (it is counted
    there, as a reason of a bone already flagged). An overlap with a neighbour that lies
    on the target but claims little of it (``coverage`` below ``suspect``) while this bone
    is on its place is the neighbour's too: the neighbour sits on this bone's place, not
    its own (a femur stretched over a pelvis the template lacks, its grown condyles over
    a right patella); it is rated on the neighbour like its own overlap;
  - ``deformation``: the RMS distance of its vertices from the best similarity, per bone,
    of the template's bone *stretched by the skeleton's stretch* (x -> s R P x + t, ``P``
    the bones' mean stretch, :func:`global_stretch`) over its diagonal — how much its shape changed
    beyond its pose, its size and the whole subject's proportions; a subject 10-15 %
    longer along one axis than the template is not a stretched bone (a plain similarity
    read it so: 4.3-4.5 % on a pelvis, talus, calcaneus), a bone stretched onto anatomy
    the template lacks, or onto a neighbour, changes far more than subjects differ (true
    subjects: <= 0.026);
  - ``coverage``: the target area claimed by the bone (its surface the nearest, within
    ``tol``) over its own area — a bone on its neighbour's place claims little (a fused
    target hides the faces at the joints: true bones claim 0.6-1.0 of their area);
  - ``dislocation``: how far its moving joints came apart (:func:`joint_dislocations`):
    where the parent's and the child's similarities (those of ``deformation``) put the
    child's joint centre, beyond the joint's allowed shift, over the larger bone's
    diagonal, counted on the smaller bone of the joint — a phalanx slid along a fused
    finger lies on the target (~1 mm) and claims its share of it, but its hinge no longer
    meets its neighbour's (posed MyoHand dev draws: right bones beside right partners
    <= 0.031, slid or captured phalanges up to 0.37);
* overall: the symmetric distance over all vertices and all target points, the share of
  target area farther than ``tol`` from the result (``uncovered``: extra anatomy, or
  bones that missed their place) and, given the start, whether the result got worse.

``tol`` is the *match tolerance*: ``tol_factor`` (default 2) x the median edge length of
the target (its resolution), within ``[min_tol_mm, max_tol_mm]``: distances are exact
point-to-triangle ones, and a coarse target's chords stray from the surface they sample
by only ``e^2 / 8 R`` (0.2 mm for 4 mm edges at a 10 mm radius), so the tolerance stops
growing with the edge at 1.5 mm (a 4 mm-edge MRI mesh gave 8.5 mm, and a femur 3.4 mm off
its bone passed as ok). Each bone gets ``ok``, ``suspect``
or ``failed`` with its reasons (:data:`THRESHOLDS`); a bone past ``suspect`` both on
``overlap`` and on ``coverage`` — it lies on a neighbour and claims little target of its
own — is ``failed`` (captured, or a bone the target lacks: each measure alone may sit just
short of ``fail``, 37 % and 52 % for a talus the target lacks, laid on the calcaneus). The
run is ``failed`` when any bone failed or the result is worse than the start,
``suspect`` when any bone is suspect.

Image registrations (no target surface) are rated by :func:`image_verdicts`, from the
image similarity at the start and at the result.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .geometry.closest import TriangleBVH
from .geometry.mesh import face_areas, face_normals, median_edge_length, winding_numbers
from .geometry.rigid import apply, kabsch
from .limits import active_axes, joint_arrays
from .model import Template

#: Status thresholds. A bone is ``failed`` past a ``fail`` value, ``suspect`` past a
#: ``suspect`` value (lengths in multiples of ``tol``). Chosen on the MyoHand demo and
#: ``near`` results, simulated captures and one lower-limb pair; ``deformation`` after the
#: first robustness run's extra-anatomy cases; ``dislocation`` on posed MyoHand draws
#: 0-11 and 23-35 (675 right bones with a right partner: at most 0.031; 12 of 37 wrong
#: bones past 0.06)
#: (``benchmarks/robustness.py`` measures them on held-out cases: lower limbs, the dog,
#: partial and mirrored targets).
THRESHOLDS = {
    "matched": {"suspect": 0.8, "fail": 0.5},          # share of vertices on the target
    "overlap": {"suspect": 0.25, "fail": 0.4},         # share on or inside another bone
    "coverage": {"suspect": 0.55, "fail": 0.4},        # target area claimed / own area
    "deformation": {"suspect": 0.04, "fail": 0.08},    # non-similar change / bone size
    "dislocation": {"suspect": 0.06, "fail": 0.2},     # joint centre gap / bone size
    "to_target_mean": {"suspect": 1.0, "fail": 3.0},   # x tol
    "to_target_p95": {"suspect": 4.0, "fail": 10.0},   # x tol
}

STATUSES = ("ok", "suspect", "failed")

#: Share of a bone's vertices on a neighbour off the target that the neighbour's reasons
#: report (:func:`_overlap_of_unplaced_partners`).
HOSTED_REPORTED = 0.05

#: A re-seeded bone whose mean distance to the target exceeds this x the median bone's is
#: ``suspect`` (:func:`assess`; ICL_MRI -> JIA_MRI, posture draw 2: a talus put back from
#: 5.3 to 1.4 mm of its place, 18 % mislabelled, at 3.4 x; development draws only).
RESEEDED_RATIO = 2.5


@dataclass
class BoneVerdict:
    """One bone's measures (mm, shares in [0, 1]) and its status with the reasons."""

    bone: str
    to_target_mean: float
    to_target_p95: float
    matched: float
    overlap: float
    coverage: float
    deformation: float
    overlaps: str | None
    dislocation: float = 0.0
    dislocated_from: str | None = None  # the joint's other bone
    status: str = "ok"
    reasons: list[str] = field(default_factory=list)
    failed_checks: list[str] = field(default_factory=list)  # THRESHOLDS keys past "fail"
    flagged_checks: list[str] = field(default_factory=list)  # ... past "suspect" or "fail"


@dataclass
class Verdict:
    """The whole registration's verdict (see the module docstring)."""

    status: str
    tolerance_mm: float
    bones: list[BoneVerdict]
    to_target_mean: float
    target_to_result_mean: float
    uncovered: float
    start_symmetric_mean: float | None = None
    symmetric_mean: float = 0.0
    reasons: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # what the user should know (mirrored)

    @property
    def failed(self) -> list[BoneVerdict]:
        return [b for b in self.bones if b.status == "failed"]

    @property
    def suspect(self) -> list[BoneVerdict]:
        return [b for b in self.bones if b.status == "suspect"]

    def as_dict(self) -> dict:
        return asdict(self)

    def lines(self) -> list[str]:
        """One line per bone that is not ok, then the run's own reasons and notes."""
        out = [f"{b.status}: bone {b.bone}: {'; '.join(b.reasons)}"
               for b in self.bones if b.status != "ok"]
        return (out + [f"{self.status}: {r}" for r in self.reasons]
                + [f"note: {n}" for n in self.notes])


#: The widest match tolerance (mm): a chord strays ``e^2 / 8R`` from its surface, so a
#: coarser target's edge does not widen it further (module docstring).
MAX_MATCH_TOLERANCE_MM = 1.5


def match_tolerance(target_vertices: np.ndarray, target_faces: np.ndarray, *,
                    tol_factor: float = 2.0, min_tol_mm: float = 0.5,
                    max_tol_mm: float = MAX_MATCH_TOLERANCE_MM) -> float:
    """``tol_factor`` x the target's median edge length (mm), within ``[min_tol_mm,
    max_tol_mm]``."""
    edge = median_edge_length(target_vertices, target_faces)
    return min(max(float(tol_factor) * edge, float(min_tol_mm)), float(max_tol_mm))


def _vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a = face_areas(vertices, faces) / 3.0
    return np.bincount(faces.ravel(), weights=np.repeat(a, 3), minlength=len(vertices))


def global_stretch(rest: np.ndarray, positions: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """The skeleton's stretch ``P`` (3x3, symmetric, det 1), rest -> positions: per bone
    ``b`` the best affine ``x -> A_b x + t`` (least squares, mm) polar-decomposed,
    ``A_b = U_b P_b`` (``P_b = V S V^T`` from ``A_b = W S V^T``) with its rotation ``U_b``
    dropped and its size divided out (``P_b / det(P_b)^(1/3)``), averaged over the bones
    weighted by their vertex counts.

    A bone of a subject with other proportions, turned by its joints, is ``s R_b P`` of
    the template's (the joint turns act after the stretch): dropping each bone's own
    rotation makes ``P`` the proportions whatever the pose (the best affine of the whole
    skeleton would read a bent knee as a shortened limb); one bone stretched onto a
    neighbour weighs only its share."""
    r = np.asarray(rest, dtype=float)
    y = np.asarray(positions, dtype=float)
    total, weight = np.zeros((3, 3)), 0
    for b in np.unique(labels):
        sel = labels == b
        if sel.sum() < 4:
            continue
        a, c = r[sel] - r[sel].mean(axis=0), y[sel] - y[sel].mean(axis=0)
        A = np.linalg.lstsq(a, c, rcond=None)[0].T  # c ~ a A^T
        _, S, Vt = np.linalg.svd(A)
        if S.min() <= 0:
            continue
        total += sel.sum() * ((Vt.T * (S / np.prod(S) ** (1 / 3))) @ Vt)
        weight += sel.sum()
    return total / weight if weight else np.eye(3)


def joint_dislocations(template: Template, similarities: np.ndarray, stretch: np.ndarray,
                       diagonals: np.ndarray) -> np.ndarray:
    """(J,) per joint, how far it came apart (dimensionless): with ``S_b`` the similarity
    (4x4) of bone ``b``'s template shape stretched by ``stretch`` (``P``, 3x3) onto its
    result and ``o`` the child's joint frame origin at rest (mm),

        dislocation = max(0, |S_p(P o) - S_c(P o)| - t_max) / max(d_p, d_c)

    — the parent and the child disagree on where the joint is (a rotation about it moves
    no joint centre; ``t_max`` the joint's allowed shift, ``d`` the bones' diagonals at
    the result, mm). 0 for welded joints (no active axis): the registration does not hold
    a welded group's bones at their joints."""
    if not template.joints:
        return np.zeros(0)
    jp, jc, _, Fc, _, shift_max = joint_arrays(template)
    o = Fc[:, :3, 3] @ np.asarray(stretch, dtype=float).T
    S = np.asarray(similarities, dtype=float)
    by_parent = np.einsum("jik,jk->ji", S[jp, :3, :3], o) + S[jp, :3, 3]
    by_child = np.einsum("jik,jk->ji", S[jc, :3, :3], o) + S[jc, :3, 3]
    gap = np.maximum(np.linalg.norm(by_parent - by_child, axis=1) - shift_max, 0.0)
    size = np.maximum(np.maximum(diagonals[jp], diagonals[jc]), 1e-9)
    return np.where(active_axes(template).any(axis=1), gap / size, 0.0)


def other_bone_contact(template: Template, positions: np.ndarray, reach_mm: float,
                       deep: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per vertex, against the surfaces of the *other* bones (mm): the distance to the
    nearest one (inf beyond ``reach_mm``), how deep the vertex lies inside it (0 when
    outside; the side from the normal of the closest face), and that bone (-1).

    One BVH per bone, queried with the other bones' vertices inside its box widened by
    ``reach_mm``. With ``deep``, a vertex farther than ``reach_mm`` from a bone's surface
    but inside it (closest face's normal away from it, confirmed by a winding number
    > 1/2: :func:`~skelmorph.geometry.mesh.winding_numbers`) gets that depth and, when
    no surface is within reach, that bone: a bone engulfed by a grown neighbour."""
    x = np.asarray(positions, dtype=float)
    vb = template.vertex_bone
    face_bone = vb[template.faces[:, 0]]
    dist = np.full(len(x), np.inf)
    depth = np.zeros(len(x))
    bone = np.full(len(x), -1, dtype=np.int64)
    for c in range(template.n_bones):
        fc = template.faces[face_bone == c]
        own = vb == c
        if len(fc) == 0 or not own.any():
            continue
        lo, hi = x[own].min(axis=0) - reach_mm, x[own].max(axis=0) + reach_mm
        cand = np.flatnonzero(~own & np.all((x > lo) & (x < hi), axis=1))
        if len(cand) == 0:
            continue
        hit = TriangleBVH(x, fc).query(x[cand], max_distance=np.inf if deep else reach_mm)
        normals = face_normals(x, fc)
        d = hit.distance
        ok = d <= reach_mm
        look = slice(None) if deep else ok  # deep: every point has its closest face
        side = np.einsum("ij,ij->i", x[cand[look]] - hit.points[look],
                         normals[hit.face[look]])
        if deep:
            far = np.flatnonzero(~ok & (side < 0))
            sel = far[winding_numbers(x, fc, x[cand[far]]) > 0.5]
            inside = cand[sel]
            depth[inside] = np.maximum(depth[inside], d[sel])
            bone[inside[bone[inside] < 0]] = c
            side = side[ok]
        cand, d = cand[ok], d[ok]
        nearer = d < dist[cand]
        dist[cand[nearer]] = d[nearer]
        bone[cand[nearer]] = c
        depth[cand] = np.maximum(depth[cand], np.where(side < 0, d, 0.0))
    return dist, depth, bone


def assess(template: Template, positions: np.ndarray, target_vertices: np.ndarray,
           target_faces: np.ndarray, *, start_positions: np.ndarray | None = None,
           target_bvh: TriangleBVH | None = None, tol_factor: float = 2.0,
           min_tol_mm: float = 0.5, overlap_mm: float = 0.5,
           reseeded: tuple[str, ...] = ()) -> Verdict:
    """The verdict of the template at ``positions`` (N, 3) mm on the target surface.

    ``reseeded``: bones the registration found off their place and re-seeded
    (:mod:`skelmorph.registration.reseed`); each is ``suspect`` unless its mean distance to
    the target is within :data:`RESEEDED_RATIO` x the median bone's, or 0.25 ``tol`` (a
    bone put back only part of the way fits its place worse than the bones that never
    left theirs).

    ``start_positions``: where the registration started (after the initial alignment);
    a result whose symmetric distance to the target exceeds the start's fails.
    """
    x = np.asarray(positions, dtype=float)
    tv = np.asarray(target_vertices, dtype=float)
    tf = np.asarray(target_faces, dtype=np.int64)
    vb, faces = template.vertex_bone, template.faces
    B = template.n_bones
    tol = match_tolerance(tv, tf, tol_factor=tol_factor, min_tol_mm=min_tol_mm)
    bvh = target_bvh or TriangleBVH(tv, tf)
    d_fwd = bvh.query(x).distance
    on_target = d_fwd <= tol
    d_other, depth, other = other_bone_contact(template, x, max(2.0 * overlap_mm, tol),
                                               deep=True)
    overlapping = (d_other < overlap_mm) | (depth > overlap_mm)
    # target points are claimed by the bone whose surface is nearest
    result_bvh = TriangleBVH(x, faces)
    back = result_bvh.query(tv)
    d_back = back.distance
    owner = vb[faces[back.face, 0]]
    t_area = _vertex_areas(tv, tf)
    near = d_back <= tol
    claimed = np.bincount(owner[near], weights=t_area[near], minlength=B)
    bone_area = np.bincount(vb, weights=_vertex_areas(x, faces), minlength=B)

    count = np.maximum(np.bincount(vb, minlength=B), 1)
    mean_b = np.bincount(vb, weights=d_fwd, minlength=B) / count
    matched_b = np.bincount(vb, weights=on_target, minlength=B) / count
    coverage_b = np.divide(claimed, bone_area, out=np.zeros(B), where=bone_area > 0)
    overlapping, hosted = _overlap_of_unplaced_partners(overlapping, other, vb, matched_b,
                                                         coverage_b)
    overlap_b = np.bincount(vb, weights=overlapping, minlength=B) / count
    P = global_stretch(template.rest, x, vb)
    stretched = template.rest @ P.T
    similarity = np.tile(np.eye(4), (B, 1, 1))
    diagonal = np.ones(B)
    for b in range(B):
        sel = vb == b
        if sel.any():
            similarity[b] = kabsch(stretched[sel], x[sel], scale=True)
            diagonal[b] = float(np.linalg.norm(np.ptp(x[sel], axis=0)))
    dislocation, dislocated_from = _dislocation_of_bones(
        template, joint_dislocations(template, similarity, P, diagonal), diagonal,
        matched_b, coverage_b)
    bones = []
    for b, name in enumerate(template.bone_names):
        sel = vb == b
        residual = np.linalg.norm(apply(similarity[b], stretched[sel]) - x[sel], axis=1)
        partner = other[sel & overlapping]
        partner = partner[partner >= 0]
        bones.append(BoneVerdict(
            bone=name, to_target_mean=float(mean_b[b]),
            to_target_p95=float(np.percentile(d_fwd[sel], 95)) if sel.any() else 0.0,
            matched=float(matched_b[b]), overlap=float(overlap_b[b]),
            coverage=float(coverage_b[b]),
            deformation=float(np.sqrt((residual ** 2).mean()) / max(diagonal[b], 1e-9)),
            overlaps=(template.bone_names[int(np.bincount(partner).argmax())]
                      if len(partner) else None),
            dislocation=float(dislocation[b]),
            dislocated_from=(template.bone_names[dislocated_from[b]]
                             if dislocated_from[b] >= 0 else None)))
    for bv in bones:
        _rate(bv, tol)
    for b, a, share, displaced in hosted:
        _rate_hosted(bones[b], template.bone_names[a], share, displaced)
    median = float(np.median([bv.to_target_mean for bv in bones])) if bones else 0.0
    for bv in bones:
        if bv.bone in reseeded and bv.to_target_mean > max(RESEEDED_RATIO * median,
                                                           0.25 * tol):
            bv.reasons.append(
                f"re-seeded after a capture, it fits the target "
                f"{bv.to_target_mean / max(median, 1e-9):.1f} x worse than the median bone "
                f"({bv.to_target_mean:.2f} vs {median:.2f} mm): put back only part of the way?")
            bv.status = STATUSES[max(STATUSES.index(bv.status), 1)]

    symmetric = 0.5 * (float(d_fwd.mean()) + float(d_back.mean()))
    verdict = Verdict(
        status="ok", tolerance_mm=tol, bones=bones, to_target_mean=float(d_fwd.mean()),
        target_to_result_mean=float(d_back.mean()),
        uncovered=float(t_area[~near].sum() / t_area.sum()), symmetric_mean=symmetric)
    if start_positions is not None:
        s = np.asarray(start_positions, dtype=float)
        d_start = 0.5 * (float(bvh.query(s).distance.mean())
                         + float(TriangleBVH(s, faces).query(tv).distance.mean()))
        verdict.start_symmetric_mean = d_start
        if symmetric > d_start:
            verdict.reasons.append(f"the result is farther from the target than its start "
                                   f"(symmetric mean {symmetric:.2f} mm vs {d_start:.2f} mm)")
    worst = max((STATUSES.index(b.status) for b in bones), default=0)
    verdict.status = "failed" if verdict.reasons else STATUSES[worst]
    return verdict


def _placement(matched: np.ndarray, coverage: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per bone (B,): on the target (``matched`` at least its ``suspect`` threshold) and on
    its place (also ``coverage`` at least its ``suspect`` threshold)."""
    on_target = matched >= THRESHOLDS["matched"]["suspect"]
    return on_target, on_target & (coverage >= THRESHOLDS["coverage"]["suspect"])


def _dislocation_of_bones(template: Template, per_joint: np.ndarray, diagonals: np.ndarray,
                          matched: np.ndarray, coverage: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Per bone (B,), the largest dislocation of the joints it is the smaller bone of (a
    phalanx slides along its finger, the metacarpal does not), and that joint's other
    bone (-1: none).

    A joint whose other bone is largely off the target (matched below the ``suspect``
    threshold: cut by the field of view) while this bone is on its place (matched and
    coverage at least ``suspect``) does not count: the other bone's similarity is fitted
    to a hidden part the registration only extrapolates (a femur cropped to its knee half
    put the hip centre 9 % of its size from the pelvis's; that bone is flagged already),
    as :func:`_overlap_of_unplaced_partners` gives such an overlap to the partner."""
    B = template.n_bones
    worst, other = np.zeros(B), np.full(B, -1, dtype=np.int64)
    if len(per_joint) == 0:
        return worst, other
    on_target, placed = _placement(matched, coverage)
    jp, jc = joint_arrays(template)[:2]
    child_smaller = diagonals[jc] <= diagonals[jp]
    bone = np.where(child_smaller, jc, jp)
    partner = np.where(child_smaller, jp, jc)
    counted = (per_joint > 0) & ~(~on_target[partner] & placed[bone])
    for k in np.argsort(per_joint):  # ascending: the largest is written last
        if counted[k]:
            worst[bone[k]], other[bone[k]] = per_joint[k], partner[k]
    return worst, other


def _overlap_of_unplaced_partners(overlapping: np.ndarray, other: np.ndarray,
                                  vertex_bone: np.ndarray, matched: np.ndarray,
                                  coverage: np.ndarray
                                  ) -> tuple[np.ndarray, list[tuple[int, int, float, bool]]]:
    """The overlapping vertices (N,) that count against their own bone, and the overlaps
    given to the partner instead: ``(partner, bone, share of bone's vertices, displaced)``.

    Where bone ``a`` is on its place (matched and coverage at least ``suspect``) and lies
    on or inside bone ``c`` that is not, the overlap is ``c``'s:

    * ``c`` largely off the target (matched below ``suspect``: a bone cut by the field of
      view, whose hidden part the registration can only extrapolate): ``c``'s hidden part
      on ``a`` (a cropped tibia's extrapolated plafond sinking into a right talus);
      ``displaced`` False — ``c`` is already flagged for being off the target, the share
      is only reported;
    * ``c`` on the target but claiming little of it (matched at least, coverage below
      ``suspect``): ``c`` sits on ``a``'s place, not on its own (a femur grown over a
      pelvis the template lacks, its condyles over a right patella); ``displaced`` True —
      the share is rated on ``c`` as its own overlap (:func:`_rate_hosted`).

    A pair is returned when it holds at least :data:`HOSTED_REPORTED` of ``a``'s vertices
    (below, it could not have flagged ``a``: the overlap thresholds are 0.25+)."""
    on_target, placed = _placement(matched, coverage)
    partner = np.maximum(other, 0)
    given = overlapping & (other >= 0) & ~placed[partner] & placed[vertex_bone]
    if not given.any():
        return overlapping, []
    B = len(matched)
    count = np.maximum(np.bincount(vertex_bone, minlength=B), 1)
    pair = np.bincount(vertex_bone[given] * B + partner[given], minlength=B * B).reshape(B, B)
    hosted = [(int(c), int(a), float(pair[a, c] / count[a]), bool(on_target[c]))
              for a, c in zip(*np.nonzero(pair >= HOSTED_REPORTED * count[:, None]),
                              strict=True)]
    return overlapping & ~given, hosted


def _rate_hosted(bv: BoneVerdict, bone: str, share: float, displaced: bool) -> None:
    """Add to ``bv`` (the partner ``c`` of :func:`_overlap_of_unplaced_partners`) the
    ``share`` of bone ``bone``'s vertices that lie on or inside it; when ``displaced``,
    rated as its own overlap: its coverage is past ``suspect`` already, so a share past
    the overlap's ``suspect`` fails it (on a neighbour and claiming little of its own,
    as in :func:`_rate`)."""
    if not displaced:
        bv.reasons.append(
            f"{100 * share:.0f} % of bone {bone}'s vertices lie on or inside it where it is "
            "off the target (its hidden part, not that bone, is misplaced)")
        return
    bv.reasons.append(
        f"{100 * share:.0f} % of bone {bone}'s vertices, on their place, lie on or inside it "
        f"while it claims only {100 * bv.coverage:.0f} % of its own area of target: it sits "
        f"on bone {bone}'s place, not its own")
    if share > THRESHOLDS["overlap"]["suspect"]:
        bv.flagged_checks.append("overlap")
        bv.failed_checks.append("overlap")
        bv.status = "failed"


def _rate(bv: BoneVerdict, tol: float) -> None:
    """Set ``bv.status`` and its reasons from :data:`THRESHOLDS`."""
    checks = [
        ("matched", bv.matched, False,
         f"only {100 * bv.matched:.0f} % of its vertices lie on the target (within "
         f"{tol:.2f} mm): off its place, cropped by the field of view, or missing"),
        ("overlap", bv.overlap, True,
         f"{100 * bv.overlap:.0f} % of its vertices lie on or inside bone {bv.overlaps} "
         "(captured by a neighbour?)"),
        ("coverage", bv.coverage, False,
         f"it is the nearest bone to only {100 * bv.coverage:.0f} % of its own area of "
         "target (its place taken by another bone, or outside the target)"),
        ("deformation", bv.deformation, True,
         f"its shape changed by {100 * bv.deformation:.1f} % of its size beyond a similarity "
         "of the skeleton's stretch (stretched onto anatomy the template lacks?)"),
        ("dislocation", bv.dislocation, True,
         f"its joint with bone {bv.dislocated_from} came apart by "
         f"{100 * bv.dislocation:.0f} % of the larger bone's size (slid along a fused "
         "target onto its neighbour's part?)"),
        ("to_target_mean", bv.to_target_mean / tol, True,
         f"mean distance to the target {bv.to_target_mean:.2f} mm"),
        ("to_target_p95", bv.to_target_p95 / tol, True,
         f"95 % of its vertices within {bv.to_target_p95:.2f} mm of the target"),
    ]
    level = 0
    for key, value, above, message in checks:
        t = THRESHOLDS[key]
        bad_fail = value > t["fail"] if above else value < t["fail"]
        bad_suspect = value > t["suspect"] if above else value < t["suspect"]
        if bad_fail or bad_suspect:
            level = max(level, 2 if bad_fail else 1)
            bv.reasons.append(message)
            bv.flagged_checks.append(key)
        if bad_fail:
            bv.failed_checks.append(key)
    if {"overlap", "coverage"} <= set(bv.flagged_checks) and level < 2:
        level = 2  # on a neighbour and claiming little of its own: module docstring
        bv.reasons.append("it lies on another bone and claims little target of its own: "
                          "captured, or a bone the target lacks")
    bv.status = STATUSES[level]


def image_verdicts(start_scores: np.ndarray, final_scores: np.ndarray, size_ratio: np.ndarray,
             valid_share: float, *, moved_mm: np.ndarray | None = None,
             trusted_mm: float = np.inf, start_truth_mm: np.ndarray | None = None,
             final_truth_mm: np.ndarray | None = None) -> list[str]:
    """Per bone ``"ok"`` / ``"suspect"`` / ``"failed"`` of an *image* registration (the
    statuses of :func:`image_bone_checks`)."""
    return [status for status, _ in image_bone_checks(
        start_scores, final_scores, size_ratio, valid_share, moved_mm=moved_mm,
        trusted_mm=trusted_mm, start_truth_mm=start_truth_mm, final_truth_mm=final_truth_mm)]


def image_bone_checks(start_scores: np.ndarray, final_scores: np.ndarray,
                      size_ratio: np.ndarray, valid_share: float, *,
                      moved_mm: np.ndarray | None = None, trusted_mm: float = np.inf,
                      start_truth_mm: np.ndarray | None = None,
                      final_truth_mm: np.ndarray | None = None) -> list[tuple[str, str]]:
    """Per bone ``(status, reason)`` of an image registration.

    Without ground truth (there is no target surface to measure against): ``failed`` when
    the bone's image similarity at the result is below its similarity at the start (the
    registration made it worse by its own measure) or its centroid moved farther than
    ``trusted_mm`` from the start (it left the region the start is trusted to: likely a
    neighbouring bone); ``suspect`` when its size changed by more than 15 %, or fewer
    than half of the last matches were accepted. With a ground truth (``start_truth_mm``,
    ``final_truth_mm``: mean surface distance (mm) of the bone to its true surface at the
    start and at the result, NaN where the truth lacks the bone): ``failed`` whenever the
    result is farther from the truth than the start, whatever the label-free checks say
    (a result worse than its start is never reported ok)."""
    n = len(start_scores)
    moved = np.zeros(n) if moved_mm is None else np.asarray(moved_mm, float)
    d0 = np.full(n, np.nan) if start_truth_mm is None else np.asarray(start_truth_mm, float)
    d1 = np.full(n, np.nan) if final_truth_mm is None else np.asarray(final_truth_mm, float)
    out = []
    for b in range(n):
        s0, s1, r = float(start_scores[b]), float(final_scores[b]), float(size_ratio[b])
        if np.isfinite(d0[b]) and np.isfinite(d1[b]) and d1[b] > d0[b]:
            out.append(("failed", f"worse than its start against the ground truth "
                                  f"({d0[b]:.2f} -> {d1[b]:.2f} mm)"))
        elif s1 < s0 - 1e-6:
            out.append(("failed", f"image similarity fell from {s0:.3f} to {s1:.3f}"))
        elif moved[b] > trusted_mm:
            out.append(("failed", f"moved {moved[b]:.1f} mm from its start (trusted to "
                                  f"{trusted_mm:.1f} mm): likely on a neighbouring bone"))
        elif not (0.85 <= r <= 1.0 / 0.85):
            out.append(("suspect", f"size changed by {100 * (r - 1):+.0f} %"))
        elif valid_share < 0.5:
            out.append(("suspect", f"only {100 * valid_share:.0f} % of the last image matches "
                                   "were accepted"))
        else:
            out.append(("ok", ""))
    return out
