"""The registration schedule: coarse to fine, with plasticity and the pose step.

``register(template, target)`` warps a template onto a target surface (method.md
section 7):

1. initial alignment of the whole skeleton (:mod:`skelmorph.align`), then, by default, a
   sampled search of the joint rotations within their limits that starts the bones posed
   (:mod:`skelmorph.pose_search`);
2. levels, coarse to fine (``[[levels]]`` of the configuration; the default: the whole
   skeleton as one similarity-transformed body, the articulated skeleton, the subject's
   proportions under the pose, the joint search again, the proportions again with the
   joints held together (:class:`Proportions`), shape matching on clusters of
   decreasing size). At each level iterate

       v = correspondences(x)            (skelmorph.correspond)
       x = fit(x + v)                    (the level's model; clusters: skelmorph.deform,
                                          paper eq. 1)

   until the mean displacement ``mean |x_new - x|`` falls below ``tolerance`` (mm);
3. after each level: plasticity ``xr <- xr + p (x - xr)`` and, after the levels named in
   ``pose_levels``, the constrained skeleton pose (:mod:`skelmorph.pose`), which moves
   each bone rigidly so that every joint is within its limits;
4. the result: the subject-specific template, its frames carried with the bones un-posed
   first (joint states are pose, not shape: :func:`skelmorph.frames.carry_frames_posed`)
   and each joint's child frame then put within the limits
   (:func:`skelmorph.pose.project_joint_frames`); the vertices keep the fit.
"""

from __future__ import annotations

import copy
import dataclasses
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from . import deform, pose
from .align import align_skeleton
from .correspond.surface import CorrespondenceOptions, SurfaceCorrespondences
from .geometry.mesh import connected_components, face_and_vertex_normals, face_areas
from .geometry.rigid import (
    affine_fit,
    affine_fit_to_planes,
    apply,
    apply_per_label,
    group_poses_and_affine,
    invert,
    kabsch,
    per_label_kabsch,
)
from .geometry.rotations import kabsch_from_moments
from .model import Template, TemplateError
from .pose_search import PoseSearch, PoseSearchOptions

# ---------------------------------------------------------------------- configuration

#: The kinds of ``[[levels]]`` (see ``default_config.toml``).
LEVEL_KINDS = ("skeleton", "proportions", "articulated", "search", "bones", "clusters")
LEVEL_CORRESPONDENCE_KEYS = ("kappa", "blend")  # [correspondences] keys a level may set


def default_config_path() -> Path:
    return Path(str(resources.files("skelmorph") / "data" / "default_config.toml"))


def presets() -> list[str]:
    """Names of the shipped schedule presets (``skelmorph/data/presets/*.toml``)."""
    return sorted(p.stem for p in (default_config_path().parent / "presets").glob("*.toml"))


def load_config(config: str | Path | dict | None = None) -> dict[str, Any]:
    """The schedule as a dict: the defaults, updated by a TOML file, a preset or a dict.

    A preset is a name from ``skelmorph/data/presets`` (e.g. ``"lowerlimb"``).
    Sections are merged key by key; a given ``levels`` list replaces the default one.
    Unknown sections or keys raise a one-line :class:`TemplateError`.
    """
    with open(default_config_path(), "rb") as fh:
        cfg = tomllib.load(fh)
    if config is None:
        return cfg
    if isinstance(config, (str, Path)):
        path = Path(config)
        if not path.is_file() and str(config) in presets():
            path = default_config_path().parent / "presets" / f"{config}.toml"
        if not path.is_file():
            raise TemplateError(
                f"configuration file not found: {path} (presets: {', '.join(presets())})"
            )
        try:
            with open(path, "rb") as fh:
                user = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise TemplateError(f"configuration {path} is not valid TOML: {exc}") from None
    else:
        user = copy.deepcopy(config)
    for section, values in user.items():
        if section not in cfg:
            raise TemplateError(
                f"unknown configuration section [{section}]; known: {', '.join(cfg)}"
            )
        if section == "levels":
            cfg["levels"] = list(values)
            continue
        for key, value in values.items():
            if key not in cfg[section]:
                raise TemplateError(
                    f"unknown key {key!r} in [{section}]; known: {', '.join(cfg[section])}"
                )
            cfg[section][key] = value
    if not float(cfg["schedule"]["frame_locality"]) > 0:
        raise TemplateError("schedule.frame_locality must be > 0 (a fraction of the bone "
                            "diagonal; inf: one rigid fit of the whole bone)")
    for level in cfg["levels"]:
        kind = level.get("kind")
        if kind not in LEVEL_KINDS:
            raise TemplateError(
                f"level kind {kind!r} unknown: use one of {', '.join(map(repr, LEVEL_KINDS))}"
            )
        if level.get("transform", "similarity") not in ("similarity", "affine"):
            raise TemplateError("a level's transform must be 'similarity' or 'affine'")
        if "kappa" in level and not float(level["kappa"]) > 0:
            raise TemplateError("a level's kappa must be > 0 (inf keeps every pair)")
        if "max_iterations" in level and not int(level["max_iterations"]) >= 1:
            raise TemplateError("a level's max_iterations must be >= 1")
        if "blend" in level and not 0.0 <= float(level["blend"]) <= 1.0:
            raise TemplateError("a level's blend must lie in [0, 1] (the weight of the "
                                "target->template pairs)")
        if level.get("poses", "groups") not in ("groups", "joints"):
            raise TemplateError("a 'proportions' level's poses must be 'groups' or 'joints'")
        if kind == "clusters" and not (level.get("cluster_size_relative", 0) > 0):
            raise TemplateError("a 'clusters' level needs cluster_size_relative > 0")
    return cfg


# ---------------------------------------------------------------------- result


@dataclass
class RegistrationResult:
    """What :func:`register` returns.

    Attributes
    ----------
    template : the subject-specific template (rest = registered positions, frames moved).
    source : the input template (unchanged).
    bone_transforms : (B, 4, 4) each bone's optimal rigid (similarity for the initial
        alignment included) transform from the source's rest to the result.
    initial_transform : (4, 4) the initial whole-skeleton similarity transform (with the
        joint search start: the root bone's, the other bones posed from it).
    history : one dict per iteration: level, iteration, times (ms) of each step,
        mean displacement (mm), residual (mean template -> target distance, mm).
    pose : the last constrained-pose result (joint angles, shifts, validity).
    config : the configuration used.
    """

    template: Template
    source: Template
    bone_transforms: np.ndarray
    initial_transform: np.ndarray
    history: list[dict] = field(default_factory=list)
    pose: Any = None
    config: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    @property
    def positions(self) -> np.ndarray:
        return self.template.rest

    def map_points(self, points: np.ndarray, *, k: int = 8) -> np.ndarray:
        """Carry other points (landmarks, soft tissue; mm) through the fitted deformation.

        Each point moves by the rigid transform of the bone of its nearest template
        vertex, plus the inverse-distance-weighted non-rigid residual
        ``x_i - T_b(i) xr_i`` of its ``k`` nearest template vertices.
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        src = self.source.rest
        tree = cKDTree(src)
        k = min(k, len(src))
        d, idx = tree.query(pts, k=k)
        d, idx = d.reshape(len(pts), k), idx.reshape(len(pts), k)
        vb = self.source.vertex_bone
        T = self.bone_transforms
        rigid_v = np.einsum("nij,nj->ni", T[vb, :3, :3], src) + T[vb, :3, 3]
        residual = self.positions - rigid_v
        w = 1.0 / np.maximum(d, 1e-9) ** 2
        w /= w.sum(axis=1, keepdims=True)
        bone = vb[idx[:, 0]]
        moved = np.einsum("nij,nj->ni", T[bone, :3, :3], pts) + T[bone, :3, 3]
        return moved + np.einsum("nk,nkj->nj", w, residual[idx])

    def summary(self) -> dict:
        h = self.history
        return {
            "iterations": len(h),
            "levels": len({r["level"] for r in h}),
            "final_residual_mm": h[-1]["residual"] if h else None,
            "joints_valid": None if self.pose is None else bool(np.all(self.pose.valid)),
            **self.timings,
        }


# ---------------------------------------------------------------------- checks


def bone_scale(template: Template) -> float:
    """Median over bones of the bounding-box diagonal of each bone (mm)."""
    vb = template.vertex_bone
    lo = np.full((template.n_bones, 3), np.inf)
    hi = np.full((template.n_bones, 3), -np.inf)
    np.minimum.at(lo, vb, template.rest)
    np.maximum.at(hi, vb, template.rest)
    return float(np.median(np.linalg.norm(hi - lo, axis=1)))


def prepare_target(
    vertices: np.ndarray, faces: np.ndarray, template: Template, *, min_area_share: float = 1e-4
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Check a target surface and drop specks; raise one-line errors for bad input.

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


# ---------------------------------------------------------------------- schedule


def _pose_step(template: Template, x: np.ndarray, masses: np.ndarray):
    """Constrained pose on the current positions; returns (corrected x, PoseResult).

    Each bone's correction ``D_b = T_constrained T_fit^-1`` is applied to its current
    (deformed) vertices, so the elastic shape is kept and only the pose changes.
    """
    fit = per_label_kabsch(template.rest, x, masses, template.vertex_bone, template.n_bones)
    res = pose.constrain_pose(template, x, masses=masses)
    D = res.bone_transforms @ np.linalg.inv(fit)
    return apply_per_label(D, template.vertex_bone, x), res


def _frames_within_limits(result: Template, x: np.ndarray, masses: np.ndarray):
    """Move ``result``'s joint frames into the limits (in place); their PoseResult.

    Per joint (:func:`skelmorph.pose.project_joint_frames`) when each frame serves one
    joint, else by the constrained pose of the bones' frames."""
    try:
        moved = pose.project_joint_frames(result)
        sweeps = 0
    except TemplateError:  # frames shared by joints: move whole bones' frames
        res = pose.constrain_pose(result, x, masses=masses)
        moved, sweeps = res.frames(result), res.sweeps
    for name, matrix in moved.items():
        result.frames[name].matrix = matrix
    out = pose.frames_pose(result)
    out.sweeps = sweeps
    return out


def _transform_template(work: Template, A: np.ndarray, positions: np.ndarray) -> Template:
    """``work`` with rest ``positions`` (= A applied to its rest) and frames moved by ``A``:
    origin ``o -> A o``, axes rotated by the rotation factor of ``A``'s polar decomposition."""
    out = work.with_positions(positions, move_frames=False)
    U, _, Vt = np.linalg.svd(A[:3, :3])
    R = U @ Vt
    for name, fr in work.frames.items():
        m = fr.matrix.copy()
        m[:3, :3] = R @ m[:3, :3]
        m[:3, 3] = A[:3, :3] @ m[:3, 3] + A[:3, 3]
        out.frames[name].matrix = m
    return out


class Articulation:
    """Articulated (hierarchical) ICP step: subtree rotations about joint centres.

    Down the spanning tree of the joints (:func:`skelmorph.pose.spanning_tree`), root
    first: the whole skeleton takes its rigid fit to the goals, then for each joint the
    subtree beyond it (all bones farther from the root) rotates about the joint centre
    ``c`` by ``R = argmin sum_i w_i |R (x_i - c) - (g_i - c)|^2`` (Kabsch with a fixed
    centre). The whole subtree's vertices vote for one joint rotation, so a small distal
    bone follows its finger instead of sliding onto the neighbouring bone. The sums run
    over per-bone moments of the rest positions and goals, gathered once per sweep
    (O(N + J x subtree bones), not O(J x N): :func:`skelmorph.pose.articulated_sweep_nb`;
    :meth:`fit_reference` is the per-vertex version it is tested against). Given
    ``limits`` the joint rotation is projected into them
    (:func:`skelmorph.pose.project_rotation`) and the subtree turned accordingly.
    All lengths mm; ``T`` are (B, 4, 4) rigid transforms of ``template.rest``.
    ``root``: the root bone (default :func:`skelmorph.pose.spanning_tree`'s).
    """

    def __init__(self, template: Template, root: str | int | None = None) -> None:
        order, root, _ = pose.spanning_tree(template, root)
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
        # the tree as arrays for pose.articulated_sweep_nb
        steps = np.array(self.steps, dtype=np.int64).reshape(-1, 4)
        self._joint, self._fixed, self._moving = steps[:, 0], steps[:, 1], steps[:, 2]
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
        W, Sr, Sg, C = pose.bone_moments(self.template, goals, weights).raw

        # the whole skeleton's rigid fit: sum w x = R Sr + W t, sum w g x^T = C R^T + Sg t^T
        R, tb = T[:, :3, :3], T[:, :3, 3]
        Sx = np.einsum("bij,bj->i", R, Sr) + W @ tb
        Cgx = np.einsum("bij,bkj->ik", C, R) + Sg.T @ tb
        G = kabsch_from_moments(W.sum(), Sx, Sg.sum(axis=0), Cgx)[0]
        T = np.ascontiguousarray(G[None] @ T)
        lim = (np.zeros((1, 3, 2)) if limits is None
               else np.ascontiguousarray(limits, dtype=float))
        pose.articulated_sweep_nb(T, W, Sr, Sg, C, self._fixed, self._moving, self._is_child,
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
                Jp[:3, :3] = Rotation.from_rotvec(pose.project_rotation(
                    Rotation.from_matrix(J[:3, :3]).as_rotvec(), limits[j])).as_matrix()
                Qp = P @ Jp if is_child else P @ np.linalg.inv(Jp)
                D = Qp @ np.linalg.inv(T[moving] @ Fm)
            T[sb] = D[None] @ T[sb]
            x[sv] = apply(D, x[sv])
        return T


class Proportions:
    """Level ``proportions``: the subject's proportions under the current pose (mm).

    ``x = T_b (A rest)``: one affine ``A`` of the similarity-aligned template's rest shape
    (``aligned``), posed per bone by ``T_b``. Each iteration un-poses the goals and normals
    with the current ``T_b`` and fits ``A`` point-to-plane
    (:func:`skelmorph.geometry.rigid.affine_fit_to_planes`: surfaces may slide along
    themselves), then refits the poses to the goals:

    * ``poses = "groups"``: each group of rigidly joined bones
      (:func:`skelmorph.pose.rigid_groups`) takes its own rigid fit (Kabsch); groups may
      drift apart at their joints, so a rough pose can still settle;
    * ``poses = "joints"``: the reshaped skeleton is posed by forward kinematics from the
      current joint rotations (the joints held together) and fitted by
      :class:`Articulation` rooted at the central rigid group
      (:func:`skelmorph.pose.central_root`); each rigid group stays one body (weld
      axes held at 0), moving axes are free (the pose step and the final frames keep
      the limits): a fused, curled finger cannot slide along itself into its
      metacarpal. Its frames are carried as everywhere else (local similarity fits,
      ``locality``; each joint's two frames together), so a subject that is exactly
      this model is a fixed point (``tests/test_register.py``).
    """

    def __init__(self, aligned: Template, x: np.ndarray, masses: np.ndarray,
                 poses: str = "groups", locality: float = 0.35) -> None:
        self.aligned = aligned
        self.locality = locality
        self.masses = masses
        self.jointed = poses == "joints"
        self.bone_group = pose.rigid_groups(aligned)
        self.label = self.bone_group[aligned.vertex_bone]
        self.n_groups = int(self.bone_group.max()) + 1
        P, A = group_poses_and_affine(aligned.rest, x, masses, self.label, self.n_groups)
        self.T = P[self.bone_group]  # (B, 4, 4): aligned rest shaped by A -> positions
        if self.jointed:
            self.artic = Articulation(self._shaped(A),
                                      root=pose.central_root(aligned))
            # each rigid group one body (weld axes 0), moving axes free
            self.limits = np.repeat(np.where(pose.active_axes(aligned), np.pi, 0.0)[:, :, None],
                                    2, axis=2)
            self.rotvecs = pose.joint_angles(self.artic.template, self.T)[0]

    def _shaped(self, A: np.ndarray) -> Template:
        """The template reshaped by ``A``, its frames carried with each joint's two frames
        together (joints at rest), as frames are carried everywhere else."""
        return self.aligned.with_positions(apply(A, self.aligned.rest), locality=self.locality,
                                           joints_together=True)

    def fit(self, x: np.ndarray, goals: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """One iteration; the new positions (N, 3)."""
        vb = self.aligned.vertex_bone
        R, t = self.T[vb, :3, :3], self.T[vb, :3, 3]
        normals = face_and_vertex_normals(x, self.aligned.faces)[1]
        A = affine_fit_to_planes(self.aligned.rest, np.einsum("nji,nj->ni", R, goals - t),
                                 np.einsum("nji,nj->ni", R, normals), weights)
        w = weights + 1e-9 * self.masses
        if self.jointed:
            # The new shape moves the joint centres, so the poses rebuilt from the joint
            # rotations may fit worse than the old shape refitted: keep whichever of the
            # two fits the goals better (point-to-plane, sum w ((x - g).n)^2, as A is).
            best = None
            for artic in (self.artic.reshaped(self._shaped(A)), self.artic):
                T = pose.forward_kinematics(artic.template, self.rotvecs, root=artic.root,
                                            root_transform=self.T[artic.root])
                T = artic.fit(T, goals, w, limits=self.limits)
                new = apply_per_label(T, vb, artic.template.rest)
                energy = float(w @ np.einsum("ij,ij->i", new - goals, normals) ** 2)
                if best is None or energy < best[0]:
                    best = (energy, artic, T, new)
            _, self.artic, self.T, new = best
            self.rotvecs = pose.joint_angles(self.artic.template, self.T)[0]
            return new
        shaped = apply(A, self.aligned.rest)
        P = per_label_kabsch(shaped, goals, w, self.label, self.n_groups)
        self.T = P[self.bone_group]
        return apply_per_label(P, self.label, shaped)


def register(
    template: Template,
    target: tuple[np.ndarray, np.ndarray] | Any = None,
    config: str | Path | dict | None = None,
    *,
    correspondences: Callable | None = None,
    target_labels: np.ndarray | None = None,
    initial_transform: np.ndarray | None = None,
    shape_model: Any = None,
    progress: bool | Callable[[dict], None] = False,
) -> RegistrationResult:
    """Warp ``template`` onto a target surface and return a :class:`RegistrationResult`.

    Parameters
    ----------
    template : the generic skeleton (mm), validated first.
    target : ``(vertices (M,3) mm, faces (K,3))`` or any object with ``vertices`` and
        ``faces`` attributes (trimesh.Trimesh, a synthetic subject). May be None when
        ``correspondences`` is given.
    correspondences : instead of a surface, any callable ``(positions (N,3), progress
        in [0, 1]) -> matches`` with ``displacement (N,3)``, ``valid (N,)`` and
        ``residual`` (mm), e.g. image correspondences along normals
        (:mod:`skelmorph.correspond.image`). The initial alignment is then ``none``
        (physical coordinates) unless ``initial_transform`` is given.
    config : a TOML path or dict overriding the defaults (see ``default_config.toml``).
    target_labels : optional (M,) template bone index per target vertex (-1 = unknown).
    initial_transform : optional 4x4 similarity to use instead of the automatic start.
    shape_model : a :class:`skelmorph.statistics.ShapeModel` of this template: its
        projection regularises the goals (configuration section ``[statistics]``).
    progress : True for a progress bar, or a callable receiving each history row.
    """
    t_start = time.perf_counter()
    cfg = load_config(config)
    template.validate()
    if correspondences is None:
        if target is None:
            raise TemplateError("register needs a target surface or a correspondences object")
        if hasattr(target, "target_vertices"):
            target = (target.target_vertices, target.target_faces)
        elif hasattr(target, "vertices") and hasattr(target, "faces"):
            target = (np.asarray(target.vertices), np.asarray(target.faces))
        tv, tf, target_report = prepare_target(target[0], target[1], template)
        if target_labels is not None:
            labels = np.asarray(target_labels)
            if len(labels) != len(target[0]):
                raise TemplateError("target_labels needs one label per target vertex")
            target_labels = _remap_labels(labels, target[0], tv)
        corr = SurfaceCorrespondences(
            tv, tf, template.faces, template.vertex_bone, target_labels=target_labels,
            options=CorrespondenceOptions(**cfg["correspondences"]),
        )
    else:
        corr, tv, tf, target_report = correspondences, None, None, {"kind": "custom"}
        if initial_transform is None:
            cfg["initial"]["method"] = "identity"
    masses = template.vertex_masses()
    sched = cfg["schedule"]
    scale_mm = bone_scale(template)

    search_cache: list[PoseSearch] = []

    def searcher() -> PoseSearch:
        """The joint search on this target (built once, used by the start and levels)."""
        if not search_cache:
            if tv is None:
                raise TemplateError("the joint search needs a target surface, not custom "
                                    "correspondences: drop the 'search' start and levels")
            search_cache.append(PoseSearch(
                template, tv, tf, scale_mm, target_bvh=corr.target_bvh,
                options=PoseSearchOptions(**cfg["pose_search"])))
        return search_cache[0]

    # 1. initial alignment
    t0 = time.perf_counter()
    init = cfg["initial"]
    posed = None
    if initial_transform is not None:
        T0 = np.asarray(initial_transform, dtype=float).reshape(4, 4)
    elif init["method"] in ("inertia", "search"):
        alignment = align_skeleton(
            template.rest, template.faces, tv, tf,
            allow_reflection=init["allow_reflection"], scale=init["scale"],
            iterations=init["icp_iterations"], dst_bvh=corr.target_bvh,
        )
        T0 = alignment.matrix
        if init["method"] == "search" and template.joints:
            posed = searcher().run(alignment.candidate_matrices).bone_transforms
            T0 = posed[pose.spanning_tree(template)[1]]
    elif init["method"] == "identity":
        T0 = np.eye(4)
    elif init["method"] == "none":
        lo = np.maximum(template.rest.min(0), tv.min(0))
        hi = np.minimum(template.rest.max(0), tv.max(0))
        if np.any(lo > hi):
            raise TemplateError(
                "template and target do not overlap (their bounding boxes are disjoint): "
                "use initial.method = 'inertia' or give an initial transform"
            )
        T0 = np.eye(4)
    else:
        raise TemplateError(
            f"initial.method {init['method']!r} unknown: use 'search', 'inertia', 'identity' "
            "or 'none'")
    t_init = time.perf_counter() - t0

    # The template, similarity-aligned: its rest positions and frames are the new reference.
    work = template.with_positions(apply(T0, template.rest), locality=sched["frame_locality"])
    aligned = work  # the template, similarity-aligned, at rest
    if posed is not None:  # the pose search's start: the bones posed, frames following
        work = work.with_positions(apply_per_label(posed, template.vertex_bone, template.rest),
                                   locality=sched["frame_locality"])
    masses = work.vertex_masses()
    x = work.rest.copy()
    xr = work.rest.copy()
    history: list[dict] = []
    pose_result = None
    report = _progress_reporter(progress, cfg)
    t_levels = time.perf_counter()

    # A level may set its own outlier rejection (kappa) and backward weight (blend) on the
    # surface correspondences built here; a caller's own correspondences are left as
    # they are.
    base_options = corr.options if isinstance(corr, SurfaceCorrespondences) else None
    for li, level in enumerate(cfg["levels"]):
        kind = level["kind"]
        matcher = None
        if base_options is not None:
            corr.options = dataclasses.replace(base_options, **{
                key: float(level.get(key, getattr(base_options, key)))
                for key in LEVEL_CORRESPONDENCE_KEYS})
        t_build = time.perf_counter()
        if kind == "clusters":
            size = float(level["cluster_size_relative"]) * scale_mm
            clusters = deform.build_clusters(
                xr, work.vertex_bone, size, metric=sched["cluster_metric"], faces=work.faces
            )
            matcher = deform.ShapeMatcher(xr, masses, clusters, method=sched["shape_matching"])
        if kind == "proportions":
            if not work.joints:
                continue
            proportions = Proportions(aligned, x, masses, level.get("poses", "groups"),
                                      locality=sched["frame_locality"])
        if kind == "articulated":
            if not work.joints:
                continue
            artic = Articulation(work)
            T_bones = np.tile(np.eye(4), (work.n_bones, 1, 1))
            limits = (pose.joint_arrays(work).angles
                      if sched["pose"] and kind in sched["pose_levels"] else None)
        if kind == "search":
            if not work.joints or tv is None:  # custom (image) correspondences: no surface
                continue
            T_now = per_label_kabsch(template.rest, x, masses, work.vertex_bone, work.n_bones)
            found = searcher().research(T_now)
            new_x = apply_per_label(found.bone_transforms @ invert(T_now), work.vertex_bone, x)
            disp = float(np.linalg.norm(new_x - x, axis=1).mean())
            x = new_x
            xr = xr + float(sched["plasticity"]) * (x - xr)
            work = work.with_positions(xr, locality=sched["frame_locality"])
            search_ms = 1e3 * (time.perf_counter() - t_build)
            tc = time.perf_counter()
            m = corr(x, (li + 1.0) / len(cfg["levels"]))
            history.append({"level": li, "kind": kind, "iteration": 0, "search_ms": search_ms,
                            "correspondences_ms": 1e3 * (time.perf_counter() - tc),
                            "search_scores": found.scores, "mean_displacement": disp,
                            "residual": float(m.residual), "valid_share": float(m.valid.mean())})
            report(history[-1])
            continue
        S_level = np.eye(4)
        build_ms = 1e3 * (time.perf_counter() - t_build)
        n_iterations = int(level.get("max_iterations", sched["max_iterations"]))
        for it in range(n_iterations):
            tc = time.perf_counter()
            m = corr(x, (li + it / float(n_iterations)) / len(cfg["levels"]))
            tc = time.perf_counter() - tc
            goals = x + m.displacement
            ts = 0.0
            if shape_model is not None and kind != "skeleton":
                ts = time.perf_counter()
                goals = _project_goals(shape_model, goals, cfg["statistics"])
                ts = time.perf_counter() - ts
            td = time.perf_counter()
            if kind == "skeleton":
                w = masses * m.valid
                if level.get("transform", "similarity") == "affine":
                    S = affine_fit(x, goals, w)
                else:
                    S = kabsch(x, goals, w, scale=init["scale"])
                new_x = apply(S, x)
                S_level = S @ S_level
            elif kind == "proportions":
                new_x = proportions.fit(x, goals, masses * m.valid)
            elif kind == "articulated":
                w = masses * m.valid + 1e-9 * masses
                T_bones = artic.fit(T_bones, goals, w, limits=limits)
                new_x = apply_per_label(T_bones, work.vertex_bone, work.rest)
            elif kind == "bones":
                w = masses * m.valid + 1e-9 * masses
                new_x = apply_per_label(
                    per_label_kabsch(x, goals, w, work.vertex_bone, work.n_bones),
                    work.vertex_bone, x)
            else:
                new_x = matcher.match(goals)
            td = time.perf_counter() - td
            disp = float(np.linalg.norm(new_x - x, axis=1).mean())
            x = new_x
            row = {
                "level": li, "kind": kind, "iteration": it,
                "correspondences_ms": 1e3 * tc, "deformation_ms": 1e3 * td,
                "statistics_ms": 1e3 * ts,
                "mean_displacement": disp,
                "residual": float(m.residual),
                "valid_share": float(m.valid.mean()),
            }
            if it == 0:
                row["cluster_build_ms"] = build_ms
            history.append(row)
            report(row)
            if disp < sched["tolerance"]:
                break
        # End of level (method.md sections 2, 4, 5): plasticity xr <- xr + p (x - xr), the
        # frames follow xr, then the constrained pose moves bones rigidly into the limits.
        rate = 1.0 if kind == "skeleton" else float(sched["plasticity"])
        xr = xr + rate * (x - xr)
        if kind == "skeleton":
            # One transform moved every bone: the frames follow it exactly (rotation part
            # by polar decomposition), so joints keep their rest state even when affine.
            work = _transform_template(work, S_level, xr)
        else:
            work = work.with_positions(xr, locality=sched["frame_locality"])
        if kind in sched["pose_levels"] and sched["pose"] and work.joints:
            tp = time.perf_counter()
            x, pose_result = _pose_step(work, x, masses)
            xr = xr + rate * (x - xr)
            work = work.with_positions(xr, locality=sched["frame_locality"])
            history[-1]["pose_ms"] = 1e3 * (time.perf_counter() - tp)
            history[-1]["joints_valid"] = bool(np.all(pose_result.valid))
    report(None)

    t_final = time.perf_counter()
    # The result's frames: carried with the bones un-posed first (joint states are pose,
    # not shape), then, with the constrained pose on, each joint's child frame put at the
    # joint's projection into the limits (the bones and clusters levels let bones turn
    # off their joint axes); the vertices keep the registration's fit.
    result_template = template.with_positions(x, posed=True, locality=sched["frame_locality"])
    if sched["pose"] and work.joints:
        pose_result = _frames_within_limits(result_template, x, masses)
    t_final = time.perf_counter() - t_final
    result_template.metadata = dict(template.metadata)
    result_template.metadata["registration"] = {"target": target_report}
    bone_T = per_label_kabsch(template.rest, x, template.vertex_masses(),
                              template.vertex_bone, template.n_bones)
    timings = {
        "initial_alignment_s": t_init,
        "levels_s": time.perf_counter() - t_levels - t_final,
        "final_pose_s": t_final,
        "total_s": time.perf_counter() - t_start,
    }
    return RegistrationResult(
        template=result_template, source=template, bone_transforms=bone_T,
        initial_transform=T0, history=history, pose=pose_result,
        config=cfg, timings=timings,
    )


def _project_goals(model, goals: np.ndarray, opts: dict) -> np.ndarray:
    """Goals regularised by the shape model (configuration ``[statistics]``)."""
    from .statistics import project

    k = int(opts["modes"]) or None
    proj = project(model, goals, n_modes=k, clamp=float(opts["clamp"]))
    w = float(opts["weight"])
    return proj if w >= 1.0 else (1.0 - w) * goals + w * proj


def _remap_labels(labels, vertices, kept_vertices):
    """Labels of the vertices kept by :func:`prepare_target` (same coordinates)."""
    tree = cKDTree(np.asarray(vertices, dtype=float))
    _, idx = tree.query(kept_vertices)
    return np.asarray(labels)[idx]


def _progress_reporter(progress, cfg):
    if callable(progress):
        return lambda row: row is not None and progress(row)
    if not progress:
        return lambda row: None
    from tqdm import tqdm

    total = len(cfg["levels"]) * int(cfg["schedule"]["max_iterations"])
    bar = tqdm(total=total, unit="it", desc="registering", leave=False, disable=None)

    def report(row):
        if row is None:
            bar.close()
            return
        bar.set_postfix(level=row["level"], disp=f"{row['mean_displacement']:.3f}",
                        res=f"{row['residual']:.3f}")
        bar.update(1)

    return report
