"""The level kinds of the schedule, one class each, and their registry :data:`LEVELS`.

=============== ============================================================ ==========
kind            the model fitted at each iteration                            pose after
=============== ============================================================ ==========
``skeleton``    the whole skeleton as one body: a similarity (or ``transform   no
                = "affine"``) transform of the current positions
``articulated`` each joint's subtree turned about its centre, root first        yes
                (:mod:`.articulation`)
``proportions`` one affine of the rest shape under the current pose             no
                (:mod:`.proportions`)
``search``      the joint search again from the current root bone, kept when    no
                it scores better (:mod:`.pose_search`; one iteration)
``bones``       one rigid transform per bone                                    yes
``clusters``    shape matching on clusters of ``cluster_size_relative`` x the   no
                bone scale (:mod:`skelmorph.deform`, paper eq. 1)
=============== ============================================================ ==========

"pose after": the constrained pose follows the level (``schedule.pose`` on; a level's
``pose`` key overrides). A shape model regularises the goals of every level but
``skeleton`` and ``search``.
"""

from __future__ import annotations

import numpy as np

from .. import deform
from ..frames import transformed
from ..geometry.rigid import affine_fit, apply, apply_per_label, kabsch, per_label_kabsch
from ..limits import active_axes
from ..model import Template, TemplateError
from ..verdict import MAX_MATCH_TOLERANCE_MM, other_bone_contact
from .articulation import ArticulatedLevel
from .level import Level, RegistrationState
from .proportions import ProportionsLevel


class SkeletonLevel(Level):
    """``kind = "skeleton"``: the whole skeleton as one body, ``x <- S x`` with ``S`` the
    weighted similarity (``[initial] scale``; rigid without) or affine fit to the goals.
    At its end the rest becomes ``x`` and every frame follows the one transform, so the
    joints keep their rest state."""

    kind = "skeleton"
    options = {"transform": "similarity"}
    shape_model = False

    @classmethod
    def check(cls, spec: dict) -> None:
        if spec.get("transform", "similarity") not in ("similarity", "affine"):
            raise TemplateError("a level's transform must be 'similarity' or 'affine'")

    def build(self, state: RegistrationState) -> bool:
        self.S = np.eye(4)
        return True

    def fit(self, state: RegistrationState, goals: np.ndarray, valid: np.ndarray) -> np.ndarray:
        w = state.masses * valid
        if self.spec.get("transform", "similarity") == "affine":
            S = affine_fit(state.x, goals, w)
        else:
            S = kabsch(state.x, goals, w, scale=bool(state.config["initial"]["scale"]))
        self.S = S @ self.S
        return apply(S, state.x)

    def plasticity(self, state: RegistrationState) -> float:
        return 1.0

    def finish(self, state: RegistrationState) -> None:
        state.xr = state.x.copy()
        state.work = transformed(state.work, self.S, state.xr)


class SearchLevel(Level):
    """``kind = "search"``: the sampled joint search (:mod:`.pose_search`) again from the
    bones' current transforms, read as similarities at the skeleton's current scale
    (:func:`bone_similarities`); two descents, from the root bone at that scale and at
    the template's (the levels' scale is a guess: a fist's first levels may misjudge it),
    the best kept when it beats the current pose; one iteration. Skipped without a target
    surface (image correspondences)."""

    kind = "search"
    shape_model = False
    needs_joints = True
    timing_key = "search_ms"

    def build(self, state: RegistrationState) -> bool:
        return super().build(state) and state.searcher is not None

    def iterations(self, state: RegistrationState) -> int:
        return 1

    def fit(self, state: RegistrationState, goals: np.ndarray, valid: np.ndarray) -> np.ndarray:
        t = state.template
        T_now = bone_similarities(t.rest, state.x, state.masses, t.vertex_bone, t.n_bones)
        search = state.searcher()
        root = search.groups[0].bones[0]
        # the root also at the template's size (rigid fit): the bones' scale is a guess
        rigid = per_label_kabsch(t.rest, state.x, state.masses, t.vertex_bone, t.n_bones)
        found = search.research(T_now, roots=[T_now[root], rigid[root]])
        self.scores = found.scores
        return apply_per_label(found.bone_transforms @ np.linalg.inv(T_now), t.vertex_bone,
                               state.x)

    def row(self) -> dict:
        return {"search_scores": self.scores}


def bone_similarities(rest: np.ndarray, x: np.ndarray, masses: np.ndarray,
                      labels: np.ndarray, n_labels: int) -> np.ndarray:
    """(L, 4, 4) per-bone similarities ``rest -> x`` sharing one scale ``s``:
    ``T_b = K_b diag(s, s, s, 1)``, ``K_b`` the rigid fit of ``s rest`` onto ``x`` per bone,
    ``s^2 = sum_b sum_i w_i |x_i - xbar_b|^2 / sum_b sum_i w_i |r_i - rbar_b|^2`` (spreads
    about each bone's centroid: the pose does not bias it). The joint search descends
    from the root bone's transform: read rigidly, bones the levels had scaled by
    ~0.85-1.15 sent it down a skeleton at the template's size."""
    w = np.asarray(masses, dtype=float)
    M = np.maximum(np.bincount(labels, weights=w, minlength=n_labels), 1e-300)

    def spread(p: np.ndarray) -> float:
        c = np.stack([np.bincount(labels, weights=w * p[:, k], minlength=n_labels)
                      for k in range(3)], axis=1) / M[:, None]
        return float(np.sum(w * np.sum((p - c[labels]) ** 2, axis=1)))

    s = float(np.sqrt(spread(x) / spread(rest)))
    T = per_label_kabsch(s * rest, x, w, labels, n_labels)
    T[:, :3, :3] *= s
    return T


class BonesLevel(Level):
    """``kind = "bones"``: one weighted rigid (Kabsch) fit per bone (clusters of infinite
    size)."""

    kind = "bones"
    constrained_pose = True

    def fit(self, state: RegistrationState, goals: np.ndarray, valid: np.ndarray) -> np.ndarray:
        w = state.masses * valid + 1e-9 * state.masses
        vb, B = state.work.vertex_bone, state.work.n_bones
        return apply_per_label(per_label_kabsch(state.x, goals, w, vb, B), vb, state.x)


class ClustersLevel(Level):
    """``kind = "clusters"``: shape matching (:class:`skelmorph.deform.ShapeMatcher`, fast
    summation) on clusters of ``cluster_size_relative`` x the bone scale, built on the
    current rest positions (``schedule.cluster_metric``, ``schedule.shape_matching``).
    The vertices where a moving joint's two bones meet (:func:`contact_vertices`,
    ``schedule.contact_relative``, ``contact_zone_relative``; found once per level, at
    joints whose two bones lie on one target part) take their bone's template shape as
    goals (:func:`contact_goals`): a fused target shows no boundary there, and its
    closest points slid a distal phalanx's base onto its middle phalanx (issue 14)."""

    kind = "clusters"
    options = {"cluster_size_relative": None}

    @classmethod
    def check(cls, spec: dict) -> None:
        if not float(spec.get("cluster_size_relative", 0)) > 0:
            raise TemplateError("a 'clusters' level needs cluster_size_relative > 0")

    def build(self, state: RegistrationState) -> bool:
        sched = state.schedule
        size = float(self.spec["cluster_size_relative"]) * state.bone_scale_mm
        clusters = deform.build_clusters(state.xr, state.work.vertex_bone, size,
                                         metric=sched["cluster_metric"], faces=state.work.faces)
        self.matcher = deform.ShapeMatcher(state.xr, state.masses, clusters,
                                           method=sched["shape_matching"])
        # a gap the target can show (wider than the verdict's widest match tolerance) is no
        # contact: relative to the bone scale alone, a MyoLeg talus (288 mm) was all contact
        reach = min(float(sched["contact_relative"]) * state.bone_scale_mm,
                    MAX_MATCH_TOLERANCE_MM)
        zone = float(sched["contact_zone_relative"]) * state.bone_scale_mm
        parts = None if state.bone_target_parts is None else state.bone_target_parts(state.x)
        self.contact = (contact_vertices(state.work, state.x, reach, zone, parts) if reach > 0
                        else np.zeros(len(state.x), dtype=bool))
        return True

    def fit(self, state: RegistrationState, goals: np.ndarray, valid: np.ndarray) -> np.ndarray:
        if self.contact.any():
            goals = contact_goals(state.template, goals, valid & ~self.contact, self.contact,
                                  state.masses)
        return self.matcher.match(goals)


def contact_vertices(template: Template, x: np.ndarray, reach_mm: float, zone_mm: float,
                     bone_part: np.ndarray | None = None) -> np.ndarray:
    """(N,) True where a vertex lies within ``reach_mm`` of (or inside) the surface of a
    bone it is joined to by a moving joint (active axes) and within ``zone_mm`` of that
    joint's centre (the parent frame's origin of ``template``, whose frames are at ``x``),
    mm: where a joint's two bones meet, a fused target shows no boundary between them
    (:func:`skelmorph.verdict.other_bone_contact`). Bones welded into one rigid group,
    bones side by side without a joint (two fingers) and a joint's bones away from its
    centre (a forearm's two shafts) are not counted. ``bone_part`` (B,): the target part
    each bone lies on (``SurfaceCorrespondences.bone_target_parts``); a joint counts only
    when its two bones lie on one part: where the target shows them apart (a
    segmentation's separate bones), its closest points see the boundary."""
    B = template.n_bones
    joint_of = np.full((B + 1, B + 1), -1)  # last row/column: "no bone" (-1)
    centres = np.zeros((len(template.joints) + 1, 3))
    for j, (joint, moving) in enumerate(zip(template.joints, active_axes(template),
                                            strict=True)):
        if not moving.any():
            continue
        p, c = template.bone_index(joint.parent), template.bone_index(joint.child)
        if bone_part is None or bone_part[p] == bone_part[c]:
            joint_of[p, c] = joint_of[c, p] = j
            centres[j] = template.frames[joint.parent_frame].origin
    dist, depth, other = other_bone_contact(template, x, reach_mm)
    j = joint_of[template.vertex_bone, other]
    near = ((dist < reach_mm) | (depth > 0)) & (j >= 0)
    return near & (np.linalg.norm(x - centres[j], axis=1) < zone_mm)


def contact_goals(template: Template, goals: np.ndarray, seen: np.ndarray,
                  contact: np.ndarray, masses: np.ndarray, min_seen: float = 0.25
                  ) -> np.ndarray:
    """Goals (N, 3) with each ``contact`` vertex's replaced by its bone's template shape:
    ``g_i = S_b r_i``, ``S_b`` the weighted similarity (Umeyama) of the template's rest
    ``r`` onto the goals of the bone's ``seen`` vertices (matched, not in contact), for
    each bone with at least ``min_seen`` of its vertices seen (mm). Where the target
    closes a joint, the boundary between the two bones is the template's (its articular
    ends, scaled and posed by the rest of the bone), not the closest points' guess."""
    out = np.array(goals, dtype=float, copy=True)
    vb = template.vertex_bone
    order = np.argsort(vb, kind="stable")  # each bone's vertices: one slice of order
    start = np.concatenate([[0], np.cumsum(np.bincount(vb, minlength=template.n_bones))])
    n_seen = np.bincount(vb, weights=seen, minlength=template.n_bones)
    for b in np.flatnonzero(np.bincount(vb, weights=contact, minlength=template.n_bones)):
        own = order[start[b]:start[b + 1]]
        if n_seen[b] < max(min_seen * len(own), 4):
            continue
        fit, fill = own[seen[own]], own[contact[own]]
        S = kabsch(template.rest[fit], goals[fit], masses[fit], scale=True)
        out[fill] = apply(S, template.rest[fill])
    return out


#: kind -> level class, in the order of the table above.
LEVELS: dict[str, type[Level]] = {cls.kind: cls for cls in (
    SkeletonLevel, ArticulatedLevel, ProportionsLevel, SearchLevel, BonesLevel, ClustersLevel)}
