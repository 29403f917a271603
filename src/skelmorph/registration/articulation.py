"""Level ``articulated``: hierarchical ICP, each joint's subtree turned about its centre.

The level and its model (:class:`Articulation`, also the pose model of the jointed
``proportions`` level) and its numba kernel (:func:`articulated_sweep_nb`).
"""

from __future__ import annotations

import copy

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

from ..geometry.rigid import apply, apply_per_label, kabsch
from ..geometry.rotations import (
    kabsch_from_moments,
    matrix_to_rotvec_nb,
    polar_rotation_nb,
    rotvec_to_matrix_nb,
)
from ..limits import joint_arrays, project_rotation, project_rotation_nb
from ..model import Template
from ..pose import bone_moments
from ..skeleton import spanning_tree
from .level import Level, RegistrationState


@njit(cache=True)
def articulated_sweep_nb(T, W, Sr, Sg, C, fixed, moving, is_child, joint, sb_flat, sb_start,
                         Ff, Fm, limits, project):
    """One sweep of :class:`Articulation` down the tree, in place on
    the bone transforms ``T`` (B, 4, 4), from per-bone moments of the rest positions ``r``
    and goals ``g``: ``W = sum w``, ``Sr = sum w r``, ``Sg = sum w g``, ``C = sum w g r^T``.

    Step ``s`` turns the bones ``sb_flat[sb_start[s]:sb_start[s + 1]]`` about the centre
    ``c`` of the fixed bone's frame ``T[fixed] Ff`` by the polar rotation of
    ``H = sum w (g - c)(x - c)^T`` (``x = T_b r``), projected into ``limits[joint]``
    when ``project``. Lengths mm, angles rad.
    """
    for s in range(len(fixed)):
        P = T[fixed[s]] @ Ff[s]
        c = P[:3, 3].copy()
        Sx = np.zeros(3)
        Cgx = np.zeros((3, 3))
        Sgs = np.zeros(3)
        Ws = 0.0
        for k in range(sb_start[s], sb_start[s + 1]):
            b = sb_flat[k]
            R = np.ascontiguousarray(T[b, :3, :3])
            t = T[b, :3, 3].copy()
            Sx += R @ Sr[b] + W[b] * t
            Cgx += C[b] @ R.T + np.outer(Sg[b], t)
            Sgs += Sg[b]
            Ws += W[b]
        H = Cgx - np.outer(Sgs, c) - np.outer(c, Sx) + Ws * np.outer(c, c)
        D = np.eye(4)
        Rj = polar_rotation_nb(H)
        D[:3, :3] = Rj
        D[:3, 3] = c - Rj @ c
        if project:
            M = T[moving[s]] @ Fm[s]
            Q = D @ M
            J = np.linalg.inv(P) @ Q if is_child[s] else np.linalg.inv(Q) @ P
            r = matrix_to_rotvec_nb(np.ascontiguousarray(J[:3, :3]))  # one layout
            rp = project_rotation_nb(r, limits[joint[s]])
            if np.max(np.abs(rp - r)) > 1e-9:
                Jp = J.copy()
                Jp[:3, :3] = rotvec_to_matrix_nb(rp)
                Qp = P @ Jp if is_child[s] else P @ np.linalg.inv(Jp)
                D = Qp @ np.linalg.inv(M)
        for k in range(sb_start[s], sb_start[s + 1]):
            b = sb_flat[k]
            T[b] = D @ T[b]



class Articulation:
    """Articulated (hierarchical) ICP step: subtree rotations about joint centres.

    Down the spanning tree of the joints (:func:`skelmorph.skeleton.spanning_tree`), root
    first: the whole skeleton takes its rigid fit to the goals, then for each joint the
    subtree beyond it (all bones farther from the root) rotates about the joint centre
    ``c`` by ``R = argmin sum_i w_i |R (x_i - c) - (g_i - c)|^2`` (Kabsch with a fixed
    centre). The whole subtree's vertices vote for one joint rotation, so a small distal
    bone follows its finger instead of sliding onto the neighbouring bone. The sums run
    over per-bone moments of the rest positions and goals, gathered once per sweep
    (O(N + J x subtree bones), not O(J x N): :func:`articulated_sweep_nb`;
    :meth:`fit_reference` is the per-vertex version it is tested against). Given
    ``limits`` the joint rotation is projected into them
    (:func:`skelmorph.limits.project_rotation`) and the subtree turned accordingly.
    All lengths mm; ``T`` are (B, 4, 4) rigid transforms of ``template.rest``.
    ``root``: the root bone (default :func:`skelmorph.skeleton.spanning_tree`'s).
    """

    def __init__(self, template: Template, root: str | int | None = None) -> None:
        order, root, _ = spanning_tree(template, root)
        index = {n: b for b, n in enumerate(template.bone_names)}
        self.root = root
        children: dict[int, list[int]] = {b: [] for b in range(template.n_bones)}
        self.steps = []  # (joint index, fixed bone, moving bone, moving is child)
        seen = {root}
        for j in order:
            jt = template.joints[j]
            p, c = index[jt.parent], index[jt.child]
            fixed, moving = (p, c) if p in seen else (c, p)
            seen.add(moving)
            children[fixed].append(moving)
            self.steps.append((j, fixed, moving, moving == c))

        def below(b: int) -> list[int]:
            out = [b]
            for k in children[b]:
                out += below(k)
            return out

        self.subtree_bones = [np.array(below(m)) for _, _, m, _ in self.steps]
        # the tree as arrays for articulated_sweep_nb
        steps = np.array(self.steps, dtype=np.int64).reshape(-1, 4)
        self._joint, self._fixed, self._moving = (np.ascontiguousarray(steps[:, k])
                                                   for k in range(3))
        self._is_child = steps[:, 3].astype(bool)
        self._sb_start = np.cumsum([0] + [len(b) for b in self.subtree_bones]).astype(np.int64)
        self._sb_flat = np.concatenate([np.zeros(0, dtype=np.int64)] + self.subtree_bones
                                       ).astype(np.int64)
        self._take_frames(template)

    def _take_frames(self, template: Template) -> None:
        self.template = template
        fr = template.frames
        self.fixed_frame = []
        self.moving_frame = []
        for j, _, _, is_child in self.steps:
            jt = template.joints[j]
            pf, cf = fr[jt.parent_frame].matrix, fr[jt.child_frame].matrix
            self.fixed_frame.append(pf if is_child else cf)
            self.moving_frame.append(cf if is_child else pf)
        self._Ff = np.array(self.fixed_frame, dtype=float).reshape(-1, 4, 4)
        self._Fm = np.array(self.moving_frame, dtype=float).reshape(-1, 4, 4)

    def reshaped(self, template: Template) -> Articulation:
        """The same bones, joints and tree with ``template``'s rest shape and frames (a
        reshaped copy of the template this was built from)."""
        out = copy.copy(self)
        out._take_frames(template)
        return out

    def fit(self, T: np.ndarray, goals: np.ndarray, weights: np.ndarray, *,
            limits: np.ndarray | None = None) -> np.ndarray:
        """One sweep down the tree; returns the new (B, 4, 4) transforms.

        ``limits``: (J, 3, 2) angle maxima (rad, as :attr:`JointLimits.angles`) that each
        joint rotation is projected into; ``None``: the rotations are free."""
        # per bone: W = sum w, Sr = sum w r, Sg = sum w g, C = sum w g r^T (rest r)
        W, Sr, Sg, C = bone_moments(self.template, goals, weights).raw

        # the whole skeleton's rigid fit: sum w x = R Sr + W t, sum w g x^T = C R^T + Sg t^T
        R, tb = T[:, :3, :3], T[:, :3, 3]
        Sx = np.einsum("bij,bj->i", R, Sr) + W @ tb
        Cgx = np.einsum("bij,bkj->ik", C, R) + Sg.T @ tb
        G = kabsch_from_moments(W.sum(), Sx, Sg.sum(axis=0), Cgx)[0]
        T = np.ascontiguousarray(G[None] @ T)
        lim = (np.zeros((1, 3, 2)) if limits is None
               else np.require(limits, dtype=float, requirements=["C", "W"]))
        articulated_sweep_nb(T, W, Sr, Sg, C, self._fixed, self._moving, self._is_child,
                                  self._joint, self._sb_flat, self._sb_start, self._Ff,
                                  self._Fm, lim, limits is not None)
        return T

    def fit_reference(self, T: np.ndarray, goals: np.ndarray, weights: np.ndarray, *,
                      limits: np.ndarray | None = None) -> np.ndarray:
        """:meth:`fit` by per-vertex sums (slow, obviously correct; for tests and
        benchmarks): the whole skeleton's Kabsch, then down the tree each subtree's
        ``argmin_R sum w |R (x - c) - (g - c)|^2`` by an SVD over its vertices."""
        t = self.template
        T = T.copy()
        x = apply_per_label(T, t.vertex_bone, t.rest)
        G = kabsch(x, goals, weights)
        T, x = G[None] @ T, apply(G, x)
        for (j, fixed, moving, is_child), sb, Ff, Fm in zip(
                self.steps, self.subtree_bones, self.fixed_frame, self.moving_frame,
                strict=True):
            sv = np.isin(t.vertex_bone, sb)
            P = T[fixed] @ Ff
            c = P[:3, 3]
            U, _, Vt = np.linalg.svd((weights[sv, None] * (goals[sv] - c)).T @ (x[sv] - c))
            R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
            D = np.eye(4)
            D[:3, :3], D[:3, 3] = R, c - R @ c
            if limits is not None:
                Q = D @ T[moving] @ Fm
                J = np.linalg.inv(P) @ Q if is_child else np.linalg.inv(Q) @ P
                Jp = J.copy()
                Jp[:3, :3] = Rotation.from_rotvec(project_rotation(
                    Rotation.from_matrix(J[:3, :3]).as_rotvec(), limits[j])).as_matrix()
                Qp = P @ Jp if is_child else P @ np.linalg.inv(Jp)
                D = Qp @ np.linalg.inv(T[moving] @ Fm)
            T[sb] = D[None] @ T[sb]
            x[sv] = apply(D, x[sv])
        return T


class ArticulatedLevel(Level):
    """``kind = "articulated"``: one :class:`Articulation` sweep per iteration from the bones'
    current rigid transforms; with the constrained pose on (``schedule.pose``, followed by
    it) each joint rotation is kept within its limits during the sweep too."""

    kind = "articulated"
    constrained_pose = True
    needs_joints = True

    def build(self, state: RegistrationState) -> bool:
        if not super().build(state):
            return False
        self.model = Articulation(state.work)
        self.T = np.tile(np.eye(4), (state.work.n_bones, 1, 1))
        self.limits = (joint_arrays(state.work).angles
                       if state.pose_on and self.pose_follows() else None)
        return True

    def fit(self, state: RegistrationState, goals: np.ndarray, valid: np.ndarray) -> np.ndarray:
        w = state.masses * valid + 1e-9 * state.masses
        self.T = self.model.fit(self.T, goals, w, limits=self.limits)
        return apply_per_label(self.T, state.work.vertex_bone, state.work.rest)
