"""A robust start for posed subjects: a sampled search over the joints, root first.

A whole-skeleton rigid start (:mod:`skelmorph.registration.align`) cannot fit a hand made into a
fist: the closest points pull every finger toward the wrong bone, and the articulated
ICP that follows (one rotation per joint, :class:`skelmorph.registration.Articulation`) only
finds the nearest local minimum. The search below instead *samples* each joint's
rotations over its limits (widened by ``margin``, so subjects posed a little beyond
them are found too) and keeps the best, walking the spanning tree from the root:

1. **groups**: the bones joined by joints without an active axis (carpals, the
   metacarpals of the palm) move as one rigid group; each joint with active axes
   starts a new group, placed by its parent group and its joint rotation;
2. **root**: each candidate start (the whole-skeleton alignments of
   :func:`skelmorph.registration.align.align_skeleton`), turned ``spins`` times about the root
   group's long axis (a pronated forearm), is refined on the root group alone by a
   trimmed rigid ICP toward the target; the ``keep_starts`` best go on;
3. **greedy descent**: for each active joint in tree order, every rotation of a grid
   (``step_deg``) inside ``margin x`` its limit ellipsoid octants moves the joint's group
   ``T_m = T_f Fc R Fc^-1`` (``Fc`` the child frame; a parent reached from its child
   turns by ``R^-1``, as in :func:`skelmorph.skeleton.forward_kinematics`); the cost of a
   sample is the mean over the group's sample points of ``min(d, cap)^2``, with ``d``
   the distance to the target, counted as ``cap^2`` where the normals disagree or where
   the closest target point is already *claimed* (within ``claim`` mm) by a placed group
   other than the parent — so a finger cannot settle on its neighbour's place; the best
   sample is then snapped by a short rigid ICP free of the joint (on unclaimed target
   points), so that a root a few mm off does not send the fingers astray;
4. with ``passes > 1`` the posed skeleton is refitted as a whole (a similarity ICP on
   the pairs that already fit) and the descent repeated from its root;
5. each candidate's pose is scored symmetrically (the forward cost above plus the same
   capped cost of target points to the posed skeleton) and the best pose wins.

Measured (``benchmarks/bench_posed.py``): it turns the failures of the rigid start on
posed hands (100-200 mm off) into registrations a few mm off; near the limits the
root bone alone is too ambiguous (a long forearm bone slides by ~5 mm in its ICP
basin) and a wrong wrist sends some fingers to the wrong place.

Costs are in mm^2, lengths mm, angles rad. One BVH query per joint evaluates all its
samples at once (:class:`skelmorph.geometry.closest.TriangleBVH`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.closest import TriangleBVH
from ..geometry.mesh import face_normals, sample_surface
from ..geometry.rigid import apply, invert, kabsch
from ..geometry.rotations import rotvec_to_matrix
from ..limits import active_axes, joint_arrays, limit_value
from ..model import Template
from ..skeleton import spanning_forest


@dataclass
class PoseSearchOptions:
    """Settings of :class:`PoseSearch` (lengths relative to the bone scale, see register)."""

    step_deg: float = 10.0  # grid step of each active axis
    margin: float = 1.25  # search inside margin x the limits
    points_per_group: int = 100  # sample points per rigid group
    cap_relative: float = 0.2  # cost cap: cap = cap_relative * bone scale (mm)
    claim_relative: float = 0.1  # claim radius = claim_relative * bone scale (mm)
    normal_min: float = 0.3  # a sample point whose normal disagrees costs cap^2
    refinements: int = 2  # finer grids around the best sample (step / 3, step / 9)
    snap_iterations: int = 5  # rigid ICP of each group after its grid, free of the joint
    root_iterations: int = 12  # trimmed rigid ICP of the root group per start
    spins: int = 8  # turns of each start about the root group's long axis
    keep_starts: int = 3  # root starts searched down the tree
    passes: int = 2  # descents per start, each from the previous pose refitted as a whole
    whole_iterations: int = 10  # similarity ICP iterations of the posed skeleton
    target_points: int = 4000  # target vertices used for the symmetric score


@dataclass
class _Group:
    bones: list[int]
    joint: int  # the joint that places this group (-1 for a root)
    fixed_group: int  # the group it hangs from (-1 for a root)
    moving_is_child: bool = True
    samples: np.ndarray | None = None  # (S, 3) rotation vectors of the grid
    points: np.ndarray | None = None  # (n, 3) template points
    normals: np.ndarray | None = None  # (n, 3)
    active: np.ndarray | None = None  # (3,) bool active axes of the joint


@dataclass
class PoseSearchResult:
    """The best pose: per-bone similarity transforms (template rest -> target, mm)."""

    bone_transforms: np.ndarray  # (B, 4, 4)
    start: np.ndarray  # (4, 4) the root candidate that won
    score: float  # symmetric capped cost (mm^2)
    scores: list[float] = field(default_factory=list)  # one per candidate
    rotvecs: np.ndarray | None = None  # (J, 3) chosen joint rotations (rad), tree joints


class PoseSearch:
    """Sampled joint search of ``template`` onto a target surface (module docstring).

    Parameters
    ----------
    template : the template (mm) with joints, limits and frames.
    target_vertices, target_faces : the target surface (mm).
    bone_scale : the template's bone scale (mm, :func:`skelmorph.registration.bone_scale`).
    target_bvh : the target's BVH when already built.
    """

    def __init__(self, template: Template, target_vertices: np.ndarray,
                 target_faces: np.ndarray, bone_scale: float, *,
                 target_bvh: TriangleBVH | None = None,
                 options: PoseSearchOptions | None = None) -> None:
        self.template = template
        self.options = o = options or PoseSearchOptions()
        self.tv = np.asarray(target_vertices, dtype=float)
        self.tf = np.asarray(target_faces, dtype=np.int64)
        self.bvh = target_bvh or TriangleBVH(self.tv, self.tf)
        self.target_normals = face_normals(self.tv, self.tf)
        self.target_tree = cKDTree(self.tv)
        step = max(1, len(self.tv) // o.target_points)
        self.target_sample = self.tv[::step]
        self.cap = o.cap_relative * bone_scale
        self.claim = o.claim_relative * bone_scale
        self.groups = self._groups()
        self.frames = joint_arrays(template)

    # ------------------------------------------------------------------ setup
    def _groups(self) -> list[_Group]:
        t, o = self.template, self.options
        forest = spanning_forest(t)
        jarr = joint_arrays(t)
        active = active_axes(t)
        groups = [_Group([r], -1, -1) for r in forest.roots]
        group_of = {r: g for g, r in enumerate(forest.roots)}
        for j, pk in zip(forest.order, forest.parent_known, strict=True):
            fixed, moving = (jarr.parent[j], jarr.child[j]) if pk else (jarr.child[j],
                                                                       jarr.parent[j])
            if not active[j].any():
                group_of[moving] = group_of[fixed]
                groups[group_of[fixed]].bones.append(int(moving))
                continue
            g = _Group([int(moving)], int(j), group_of[fixed], bool(pk))
            g.samples = self._grid(jarr.angles[j], active[j])
            g.active = active[j]
            group_of[moving] = len(groups)
            groups.append(g)
        normals = face_normals(t.rest, t.faces)
        for gi, g in enumerate(groups):
            fid = np.flatnonzero(np.isin(t.vertex_bone[t.faces[:, 0]], g.bones))
            g.points, f, _ = sample_surface(t.rest, t.faces[fid], o.points_per_group, seed=gi)
            g.normals = normals[fid[f]]
        return groups

    def _grid(self, angles: np.ndarray, active: np.ndarray) -> np.ndarray:
        """Rotation vectors on a grid of step ``step_deg`` inside margin x the limits."""
        o = self.options
        step = np.radians(o.step_deg)
        axes = []
        for k in range(3):
            if not active[k]:
                axes.append(np.zeros(1))
                continue
            lo, hi = -o.margin * angles[k, 1], o.margin * angles[k, 0]
            n = max(2, int(np.ceil((hi - lo) / step)) + 1)
            axes.append(np.linspace(lo, hi, n))
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        keep = limit_value(grid, np.broadcast_to(angles, (len(grid), 3, 2))) <= o.margin**2
        keep |= np.all(grid == 0, axis=1)
        return grid[keep]

    # ------------------------------------------------------------------ costs
    def _point_costs(self, x: np.ndarray, n: np.ndarray, allowed: np.ndarray | None,
                     claimed_by: np.ndarray) -> np.ndarray:
        """Capped squared distances of points ``x`` (..., 3) with normals ``n``."""
        shape = x.shape[:-1]
        hit = self.bvh.query(x.reshape(-1, 3))
        cost = np.minimum(hit.distance, self.cap) ** 2
        nt = self.target_normals[np.maximum(hit.face, 0)]
        bad = np.einsum("ij,ij->i", n.reshape(-1, 3), nt) < self.options.normal_min
        owner = claimed_by[self.tf[np.maximum(hit.face, 0), 0]]
        if allowed is not None:
            bad |= ~allowed[owner + 1]
        cost[bad] = self.cap**2
        return cost.reshape(shape)

    def _claim(self, x: np.ndarray, group: int, claimed_by: np.ndarray) -> None:
        """Mark the target vertices within the claim radius of points ``x`` as ``group``'s."""
        near = self.target_tree.query_ball_point(x, self.claim, return_sorted=False)
        idx = np.fromiter(itertools.chain.from_iterable(near), dtype=np.int64)
        free = idx[claimed_by[idx] < 0]
        claimed_by[free] = group

    # ------------------------------------------------------------------ search
    def _rigid_icp(self, T: np.ndarray, g: _Group, iterations: int, normal_min: float, *,
                   trim: float | None = None, allowed: np.ndarray | None = None,
                   claimed_by: np.ndarray | None = None) -> np.ndarray:
        """Rigid ICP of group ``g``'s points toward the target from ``T`` (its scale kept).

        Pairs need agreeing normals (``>= normal_min``); then either the ``trim`` share
        of the nearest (the root's start) or those within ``cap`` on target points not
        claimed by groups outside ``allowed`` (a group's snap, free of its joint, so that
        errors of the groups above do not carry down).
        """
        for _ in range(iterations):
            x = apply(T, g.points)
            hit = self.bvh.query(x)
            n = g.normals @ (T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))).T
            ok = np.einsum("ij,ij->i", n, self.target_normals[hit.face]) >= normal_min
            if trim is not None and ok.sum() >= 10:
                ok &= hit.distance <= np.quantile(hit.distance[ok], trim)
            if allowed is not None:
                ok &= hit.distance < self.cap
                ok &= allowed[claimed_by[self.tf[hit.face, 0]] + 1]
            if ok.sum() < 10:
                break
            T = kabsch(x[ok], hit.points[ok]) @ T
        return T

    def _allowed(self, gi: int) -> np.ndarray | None:
        """Whose claims group ``gi`` may use: nobody's (-1), its own, its parent's."""
        g = self.groups[gi]
        if g.joint < 0:
            return None
        allowed = np.zeros(len(self.groups) + 1, dtype=bool)
        allowed[[0, g.fixed_group + 1, gi + 1]] = True
        return allowed

    def _descend(self, start: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Greedy joint search from a root start; (bone transforms, rotvecs, fwd cost)."""
        G = np.zeros((len(self.groups), 4, 4))
        rot = np.zeros((len(self.template.joints), 3))
        claimed_by = np.full(len(self.tv), -1, dtype=np.int64)
        total, count = 0.0, 0
        for gi, g in enumerate(self.groups):
            allowed = self._allowed(gi)
            if g.joint < 0:
                G[gi] = start
                best_cost = self._group_costs(G[gi][None], g, None, claimed_by)[0]
            else:
                samples = g.samples
                for level in range(1 + self.options.refinements):
                    if level:  # a finer grid around the best so far
                        samples = rot[g.joint] + self._offsets(g, level)
                    Ts = self._moved(G[g.fixed_group], g, samples)
                    costs = self._group_costs(Ts, g, allowed, claimed_by)
                    best = int(np.argmin(costs))
                    G[gi], rot[g.joint], best_cost = Ts[best], samples[best], costs[best]
                if self.options.snap_iterations:
                    T_snap = self._rigid_icp(G[gi], g, self.options.snap_iterations,
                                             self.options.normal_min, allowed=allowed,
                                             claimed_by=claimed_by)
                    c_snap = self._group_costs(T_snap[None], g, allowed, claimed_by)[0]
                    if c_snap < best_cost:
                        G[gi], best_cost = T_snap, c_snap
            total += float(best_cost) * len(g.points)
            count += len(g.points)
            self._claim(apply(G[gi], g.points), gi, claimed_by)
        return self._bone_transforms(G), rot, total / max(count, 1)

    def _group_costs(self, Ts: np.ndarray, g: _Group, allowed: np.ndarray | None,
                     claimed_by: np.ndarray) -> np.ndarray:
        """(S,) mean capped cost of group ``g`` placed by each of ``Ts`` (S, 4, 4)."""
        x = np.einsum("sij,nj->sni", Ts[:, :3, :3], g.points) + Ts[:, None, :3, 3]
        scale = np.cbrt(np.linalg.det(Ts[:, :3, :3]))
        n = np.einsum("sij,nj->sni", Ts[:, :3, :3], g.normals) / scale[:, None, None]
        return self._point_costs(x, n, allowed, claimed_by).mean(axis=1)

    def evaluate(self, bone_transforms: np.ndarray) -> float:
        """The symmetric score (mm^2) of a given pose (B, 4, 4; template rest -> target),
        with the claims of :meth:`run`, each group placed by its first bone's transform."""
        T = np.asarray(bone_transforms, dtype=float)
        claimed_by = np.full(len(self.tv), -1, dtype=np.int64)
        total, count = 0.0, 0
        for gi, g in enumerate(self.groups):
            total += self._group_costs(T[g.bones[0]][None], g, self._allowed(gi),
                                       claimed_by)[0] * len(g.points)
            count += len(g.points)
            self._claim(apply(T[g.bones[0]], g.points), gi, claimed_by)
        return self._score(T, total / max(count, 1))

    def research(self, bone_transforms: np.ndarray,
                 roots: list[np.ndarray] | None = None) -> PoseSearchResult:
        """Search again from a registration's current pose (B, 4, 4 transforms, template
        rest -> now): a descent from each of ``roots`` (4x4 placements of the root bone;
        default: its current transform); the best result when it scores better than the
        current pose, else the current pose. ``scores``: [best descent, current]."""
        T_now = np.asarray(bone_transforms, dtype=float)
        root = self.groups[0].bones[0]
        best = None
        for R in (roots if roots is not None else [T_now[root]]):
            T, rot, fwd = self._descend(np.asarray(R, dtype=float))
            score = self._score(T, fwd)
            if best is None or score < best[0]:
                best = (score, T, rot, R)
        assert best is not None
        score, T, rot, R = best
        now = self.evaluate(T_now)
        if score < now:
            return PoseSearchResult(T, np.asarray(R, dtype=float), score, [score, now], rot)
        return PoseSearchResult(T_now.copy(), T_now[root], now, [score, now], None)

    def _moved(self, T_fixed: np.ndarray, g: _Group, rotvecs: np.ndarray) -> np.ndarray:
        """(S, 4, 4) transforms of group ``g`` for joint rotations ``rotvecs`` (S, 3)."""
        F = self.frames.child_frames[g.joint]
        M = np.tile(np.eye(4), (len(rotvecs), 1, 1))
        M[:, :3, :3] = rotvec_to_matrix(rotvecs if g.moving_is_child else -rotvecs)
        return T_fixed[None] @ F[None] @ M @ invert(F)[None]

    def _offsets(self, g: _Group, level: int) -> np.ndarray:
        """Grid offsets of a refinement: +-step / 3^level on the active axes, 5 per axis."""
        h = np.radians(self.options.step_deg) / 3.0**level
        axes = [np.linspace(-h, h, 5) if g.active[k] else np.zeros(1) for k in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)

    def _bone_transforms(self, G: np.ndarray) -> np.ndarray:
        T = np.tile(np.eye(4), (self.template.n_bones, 1, 1))
        for gi, g in enumerate(self.groups):
            T[g.bones] = G[gi]
        return T

    def _score(self, T: np.ndarray, forward: float) -> float:
        """Symmetric capped cost: forward (template points) + backward (target points)."""
        pts = np.concatenate([apply(T[g.bones[0]], g.points) for g in self.groups])
        d, _ = cKDTree(pts).query(self.target_sample)
        return forward + float(np.mean(np.minimum(d, self.cap) ** 2))

    def _root_starts(self, starts: list[np.ndarray]) -> list[np.ndarray]:
        """Each start spun about the root group's long axis, root-fitted; the best kept.

        A whole-skeleton start gets a posed limb's long bones right up to a spin about
        their axis (a pronated forearm): ``spins`` turns about the root group's principal
        axis (through its centroid) are each refined by :meth:`_rigid_icp` and ranked by
        the root group's capped cost; the ``keep_starts`` best are searched further.
        """
        o = self.options
        g = self.groups[0]
        c = g.points.mean(axis=0)
        axis = np.linalg.eigh(np.cov((g.points - c).T))[1][:, -1]
        out = []
        none = np.full(len(self.tv), -1, dtype=np.int64)
        for S in starts:
            for k in range(o.spins):
                Rk = rotvec_to_matrix(axis * (2 * np.pi * k / o.spins))
                spin = np.eye(4)
                spin[:3, :3] = Rk
                spin[:3, 3] = c - Rk @ c
                T = self._rigid_icp(np.asarray(S, dtype=float) @ spin, g, o.root_iterations,
                                    0.5, trim=0.8)
                R = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
                cost = self._point_costs(apply(T, g.points), g.normals @ R.T, None, none)
                out.append((float(cost.mean()), T))
        out.sort(key=lambda item: item[0])
        return [T for _, T in out[: o.keep_starts]]

    def _whole_fit(self, T: np.ndarray) -> np.ndarray:
        """Similarity ``D`` of the posed skeleton (bone transforms ``T``) onto the target.

        A robust ICP on the pairs that already fit: forward pairs closer than ``cap / 2``
        with agreeing normals, and target points closer than ``cap / 2`` to the posed
        points (closest points both ways keep a long root bone from sliding). Groups
        placed wrongly (a finger on the wrong side) are beyond the cap and do not pull.
        """
        D = np.eye(4)
        pts = np.concatenate([apply(T[g.bones[0]], g.points) for g in self.groups])
        nrm = np.concatenate([g.normals @ (T[g.bones[0]][:3, :3]).T for g in self.groups])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        near = 0.5 * self.cap
        for _ in range(self.options.whole_iterations):
            x = apply(D, pts)
            hit = self.bvh.query(x)
            n = nrm @ (D[:3, :3] / np.cbrt(np.linalg.det(D[:3, :3]))).T
            ok = np.einsum("ij,ij->i", n, self.target_normals[hit.face]) >= self.options.normal_min
            ok &= hit.distance < near
            d_back, i_back = cKDTree(x).query(self.target_sample)
            back = d_back < near
            if ok.sum() + back.sum() < 10:
                break
            src = np.concatenate([x[ok], x[i_back[back]]])
            dst = np.concatenate([hit.points[ok], self.target_sample[back]])
            D = kabsch(src, dst, scale=True) @ D
        return D

    def run(self, starts: list[np.ndarray]) -> PoseSearchResult:
        """Search from each start (4x4 similarity of the whole template); keep the best."""
        best = None
        scores = []
        for S in self._root_starts(starts):
            root = self.groups[0].bones[0]
            T, rot, fwd = self._descend(np.asarray(S, dtype=float))
            for _ in range(self.options.passes - 1):
                T, rot, fwd = self._descend(self._whole_fit(T) @ T[root])
            score = self._score(T, fwd)
            scores.append(score)
            if best is None or score < best.score:
                best = PoseSearchResult(T, np.asarray(S, dtype=float), score, rotvecs=rot)
        assert best is not None
        best.scores = scores
        return best
