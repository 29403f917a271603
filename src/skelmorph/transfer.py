"""Applications of a registration (paper section 4.5, method.md section 8).

Geometry transfer (:func:`transfer_surfaces`, :func:`transfer_geometry`)
-----------------------------------------------------------------------
Template soft tissues (skin, muscles: ``template.surfaces``) follow the registered bones.
The bone vertices and the soft-tissue vertices form **one point set** with one shared
label, so that :func:`skelmorph.deform.build_clusters` builds Euclidean clusters
``ζ_i = {j : |xr_j - xr_i| < S}`` that span bone and soft tissue (and, near a joint,
several bones: the tissue around a joint is pulled by both). Bone vertices farther than
the largest cluster size from every soft-tissue vertex are left out: every cluster they
could join holds only fixed bone vertices. The remaining bone vertices are thinned to one
per cubic voxel of side ``bone_spacing_relative * S`` carrying the summed mass of its
voxel (they only carry the bones' motion), and clusters are centred on a greedy subsample
with spacing ``centre_spacing_relative * S`` (``None``: one cluster per vertex, as the
paper); both only cut the work (the dog: 51k bone + 17k skin vertices). Rest positions
``xr`` are the source template's; masses are lumped triangle areas (mm^2). Starting from
the soft tissue moved
rigidly with the bone of its nearest bone vertex (or from a given guess), iterate

    g_j = y_j (subject position) for bone vertices,   g_j = x_j for soft tissue,
    x = shape_match(g),   x_j <- y_j for bone vertices (they stay fixed),

until the mean soft-tissue displacement falls below ``tolerance`` (mm), with the cluster
size decreasing over ``levels`` (``S_k = cluster_size_relative * bone_scale * 2^(L-1-k)``;
coarse clusters first converge faster, as the paper notes). ``bone_scale`` is
:func:`skelmorph.registration.bone_scale` of the source (median bone bounding-box diagonal).

Animation transfer (:func:`skelmorph.formats.motion.play_motion`)
-----------------------------------------------------------------
Forward kinematics over a breadth-first spanning tree (cycles broken,
:func:`skelmorph.skeleton.spanning_tree`): each joint gets ``J = J_rest [R(r), t]`` on the
*subject's* frames, propagated from the root to the leaves, so one motion
(:class:`skelmorph.formats.motion.Motion`) animates every subject registered from the
template. :func:`skelmorph.skeleton.joint_angles` (re-exported here as :func:`joint_angles`)
is the inverse (bone transforms -> rotations, shifts).

Pose tracking (:func:`track_poses`, paper Fig. 7)
-------------------------------------------------
A known subject (bones rigid, ``S = inf``) registered to a sequence of targets in other
poses: frame 0 runs the levels ``skeleton`` (rigid, no scale, no initial alignment: the
targets share the subject's frame) and ``bones``; each later frame starts from the
previous frame's posed subject and runs ``bones`` only. Each ``bones`` level ends with the
constrained pose (joint limits). Joint angles per frame come out by :func:`joint_angles`.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .formats.motion import Motion
from .geometry.rigid import per_label_kabsch
from .model import Surface, Template, TemplateError
from .skeleton import joint_angles  # re-exported: it lives beside forward_kinematics

__all__ = [
    "TrackingResult",
    "TransferInfo",
    "joint_angles",
    "posed_surfaces",
    "track_poses",
    "transfer_geometry",
    "transfer_surfaces",
]


# ============================================================================ geometry
@dataclass
class TransferInfo:
    """What :func:`transfer_surfaces` did: per level its cluster size (mm), iterations and
    final mean soft-tissue displacement (mm), plus the number of bone vertices used."""

    levels: list[dict] = field(default_factory=list)
    bone_vertices_used: int = 0
    soft_vertices: int = 0
    seconds: float = 0.0


def _surface_masses(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Lumped masses (mm^2): a third of each adjacent triangle's area; isolated: tiny."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    m = np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(v))
    pos = m[m > 0]
    m[m <= 0] = pos.min() * 1e-3 if len(pos) else 1.0
    return m


def _select_surfaces(source: Template, surfaces) -> list[Surface]:
    if surfaces is None:
        out = list(source.surfaces)
    else:
        out = []
        by_name = {s.name: s for s in source.surfaces}
        for s in surfaces:
            if isinstance(s, Surface):
                out.append(s)
            elif s in by_name:
                out.append(by_name[s])
            else:
                raise TemplateError(f"unknown surface {s!r}; the template's surfaces are: "
                                    f"{', '.join(by_name) or 'none'}")
    if not out:
        raise TemplateError("there is no soft tissue to transfer: the template has no "
                            "surfaces (e.g. datasets.dog(skin=True))")
    return out


def _check_pair(source: Template, subject: Template) -> None:
    if source.n_vertices != subject.n_vertices or source.bone_names != subject.bone_names:
        raise TemplateError(
            "source and subject must share the template's bones and vertices (the subject "
            "is a registration result of the source): got "
            f"{source.n_vertices} vs {subject.n_vertices} vertices")


def _voxel_subsample(points: np.ndarray, masses: np.ndarray, candidates: np.ndarray,
                     spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """One representative per cubic voxel of side ``spacing`` (mm) among ``candidates``,
    carrying the summed mass of its voxel (the voxel's first vertex in index order)."""
    if not spacing > 0 or len(candidates) == 0:
        return candidates, masses[candidates]
    keys = np.floor(points[candidates] / spacing).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    mass = np.bincount(inverse.ravel(), weights=masses[candidates], minlength=len(first))
    order = np.argsort(first)
    return candidates[first[order]], mass[order]


def rigid_surface_guess(source: Template, subject: Template, points: np.ndarray) -> np.ndarray:
    """Points moved by the rigid (Kabsch) transform of the bone of their nearest bone vertex."""
    T = per_label_kabsch(source.rest, subject.rest, source.vertex_masses(),
                         source.vertex_bone, source.n_bones)
    _, idx = cKDTree(source.rest).query(points)
    Tb = T[source.vertex_bone[idx]]
    return np.einsum("nij,nj->ni", Tb[:, :3, :3], points) + Tb[:, :3, 3]


def transfer_surfaces(
    source: Template,
    subject: Template,
    surfaces: Sequence[str | Surface] | None = None,
    *,
    cluster_size_relative: float = 0.5,
    levels: int = 2,
    iterations: int = 60,
    tolerance: float = 1e-3,
    bone_spacing_relative: float = 0.25,
    centre_spacing_relative: float | None = 0.5,
    method: str = "direct",
    initial: Callable[[np.ndarray], np.ndarray] | None = None,
    info: TransferInfo | None = None,
) -> list[Surface]:
    """The source's soft tissues carried onto the subject's bones (module doc), mm.

    Parameters
    ----------
    source : the template that carries the surfaces (rest = bones the tissues fit).
    subject : the same bones at their subject-specific positions (``subject.rest``),
        e.g. ``RegistrationResult.template``.
    surfaces : names or :class:`Surface` objects (default: all of ``source.surfaces``).
    cluster_size_relative : final cluster size, a fraction of the source's bone scale.
    levels : cluster sizes ``S * 2^(levels-1) ... S``, coarse to fine.
    iterations : at most this many shape-matching iterations per level.
    tolerance : a level stops when the mean soft-tissue displacement (mm) is below it.
    bone_spacing_relative, centre_spacing_relative : thinning of the bone vertices and
        spacing of the cluster centres, fractions of the final cluster size (module doc).
    method : summation method of :class:`skelmorph.deform.ShapeMatcher`.
    initial : a function mapping the source soft-tissue points to a first guess
        (default: rigid with the nearest bone; :func:`transfer_geometry` passes
        ``RegistrationResult.map_points``).
    info : a :class:`TransferInfo` to fill in (optional).

    Returns the new surfaces (same names and triangles, new vertices).
    """
    import time

    from .deform import ShapeMatcher, build_clusters
    from .registration import bone_scale

    t0 = time.perf_counter()
    _check_pair(source, subject)
    chosen = _select_surfaces(source, surfaces)
    if not cluster_size_relative > 0:
        raise TemplateError(f"cluster_size_relative must be > 0 (got {cluster_size_relative})")
    if int(levels) < 1:
        raise TemplateError(f"levels must be >= 1 (got {levels})")
    soft_rest = np.concatenate([s.vertices for s in chosen])
    soft_mass = np.concatenate([_surface_masses(s.vertices, s.faces) for s in chosen])
    S = float(cluster_size_relative) * bone_scale(source)
    sizes = [S * 2.0 ** (levels - 1 - k) for k in range(int(levels))]
    # bone vertices within reach of the soft tissue (others share no cluster with it)
    d, _ = cKDTree(soft_rest).query(source.rest, distance_upper_bound=max(sizes))
    near = np.flatnonzero(np.isfinite(d))
    near, bone_mass = _voxel_subsample(source.rest, source.vertex_masses(), near,
                                       float(bone_spacing_relative) * sizes[-1])
    bone_rest = source.rest[near]
    bone_goal = subject.rest[near]
    nb = len(near)
    xr = np.concatenate([bone_rest, soft_rest])
    masses = np.concatenate([bone_mass, soft_mass])
    labels = np.zeros(len(xr), dtype=np.int64)
    guess = rigid_surface_guess(source, subject, soft_rest) if initial is None else \
        np.asarray(initial(soft_rest), dtype=float).reshape(-1, 3)
    x = np.concatenate([bone_goal, guess])
    report = info if info is not None else TransferInfo()
    report.bone_vertices_used, report.soft_vertices = nb, len(soft_rest)
    for size in sizes:
        spacing = float(centre_spacing_relative) * size if centre_spacing_relative else None
        clusters = build_clusters(xr, labels, size, centre_spacing=spacing)
        matcher = ShapeMatcher(xr, masses, clusters, method=method)
        disp = np.inf
        it = 0
        while it < int(iterations):
            it += 1
            new = matcher.match(x)  # goals: bones at the subject, soft tissue where it is
            new[:nb] = bone_goal
            disp = float(np.linalg.norm(new[nb:] - x[nb:], axis=1).mean())
            x = new
            if disp < tolerance:
                break
        report.levels.append({"cluster_size_mm": size, "iterations": it,
                              "mean_displacement_mm": disp, "clusters": clusters.n_clusters})
    report.seconds = time.perf_counter() - t0
    out, start = [], nb
    for s in chosen:
        n = len(s.vertices)
        out.append(Surface(s.name, x[start:start + n].copy(), s.faces.copy()))
        start += n
    return out


def transfer_geometry(result, surfaces: Sequence[str | Surface] | None = None,
                      **kwargs) -> list[Surface]:
    """:func:`transfer_surfaces` from a :class:`~skelmorph.registration.RegistrationResult`.

    The first guess is ``result.map_points`` (rigid per bone plus the interpolated
    non-rigid residual); the result's bones are kept fixed.
    """
    kwargs.setdefault("initial", result.map_points)
    return transfer_surfaces(result.source, result.template, surfaces, **kwargs)


# ============================================================================ animation
def posed_surfaces(template: Template, bone_transforms: np.ndarray,
                   surfaces: Sequence[Surface] | None = None) -> list[Surface]:
    """Surfaces moved rigidly with the bone of each vertex's nearest bone vertex (mm)."""
    surfaces = template.surfaces if surfaces is None else surfaces
    tree = cKDTree(template.rest)
    out = []
    for s in surfaces:
        _, idx = tree.query(s.vertices)
        Tb = np.asarray(bone_transforms)[template.vertex_bone[idx]]
        v = np.einsum("nij,nj->ni", Tb[:, :3, :3], s.vertices) + Tb[:, :3, 3]
        out.append(Surface(s.name, v, s.faces.copy()))
    return out


# ============================================================================ tracking
@dataclass
class TrackingResult:
    """What :func:`track_poses` returns (mm, rad).

    Attributes
    ----------
    joint_rotvecs, joint_shifts : (F, J, 3) per frame, FK convention (:func:`joint_angles`).
    bone_transforms : (F, B, 4, 4) subject rest -> frame.
    residual : (F,) mean distance (mm) of the posed subject to each target.
    joints_valid : (F,) all joints within their limits after the pose step.
    iterations : (F,) registration iterations per frame.
    seconds : (F,) wall time per frame.
    """

    joint_rotvecs: np.ndarray
    joint_shifts: np.ndarray
    bone_transforms: np.ndarray
    residual: np.ndarray
    joints_valid: np.ndarray
    iterations: np.ndarray
    seconds: np.ndarray

    def motion(self, template: Template, fps: float = 30.0) -> Motion:
        """The tracked poses as a :class:`Motion` of ``template`` (root transforms kept)."""
        from .skeleton import spanning_tree

        _, root, _ = spanning_tree(template)
        return Motion(times=np.arange(len(self.residual)) / fps,
                      joint_rotvecs=self.joint_rotvecs, shifts=self.joint_shifts,
                      root_transforms=self.bone_transforms[:, root],
                      joint_names=[j.name for j in template.joints],
                      metadata={"source": "track_poses", "fps": fps,
                                "root_bone": template.bone_names[root]})


TRACKING_KAPPA = 6.0  # reject pairs beyond mean + 6 std (not 2.5): once most bones fit,
# the spread is tiny and small bones' (fingertips') pairs would all be rejected
TRACKING_TOLERANCE_MM = 0.002


def _merge(base: dict, extra: dict | None) -> dict:
    out = copy.deepcopy(base)
    for section, values in (extra or {}).items():
        if section == "levels" or not isinstance(values, dict):
            continue
        out.setdefault(section, {}).update(values)
    return out


#: Iterations per tracking level: bones start near their pose, so each level is short,
#: but the fingertips need the full count to settle to < 0.1 degree.
TRACKING_MAX_ITERATIONS = 30


def track_poses(subject: Template, targets: Sequence, config: dict | None = None, *,
                progress: bool = False) -> TrackingResult:
    """Joint angles of a known subject in each of a sequence of targets (module doc).

    Parameters
    ----------
    subject : the subject-specific template (bones kept rigid).
    targets : a sequence of ``(vertices (M,3) mm, faces (K,3))`` surfaces in other poses,
        in the subject's frame, ordered in time (small changes from frame to frame).
    config : extra configuration sections merged onto the tracking schedule (e.g.
        ``{"schedule": {"max_iterations": 60}}``); its ``levels`` are ignored (the levels
        are fixed: ``skeleton`` + ``bones`` for frame 0, ``bones`` afterwards). Tracking
        defaults: no initial alignment and no scale, correspondence rejection at
        ``kappa = 6`` std, level tolerance 0.002 mm.
    """
    import time

    from .geometry.closest import TriangleBVH
    from .registration import register
    from .skeleton import posed_positions, posed_template

    subject.validate()
    targets = list(targets)
    if not targets:
        raise TemplateError("track_poses needs at least one target surface")
    base = {"initial": {"method": "identity", "scale": False},
            "correspondences": {"kappa": TRACKING_KAPPA},
            "schedule": {"tolerance": TRACKING_TOLERANCE_MM,
                         "max_iterations": TRACKING_MAX_ITERATIONS}}
    first = _merge(base, config)
    first["levels"] = [{"kind": "skeleton"}, {"kind": "bones"}]
    later = _merge(base, config)
    later["levels"] = [{"kind": "bones"}]
    F, B, J = len(targets), subject.n_bones, len(subject.joints)
    T_all = np.empty((F, B, 4, 4))
    rot = np.empty((F, J, 3))
    shift = np.empty((F, J, 3))
    residual = np.empty(F)
    valid = np.zeros(F, dtype=bool)
    iters = np.zeros(F, dtype=int)
    secs = np.zeros(F)
    T_prev = np.tile(np.eye(4), (B, 1, 1))
    current = subject
    for f, target in enumerate(targets):
        tf0 = time.perf_counter()
        if hasattr(target, "vertices") and hasattr(target, "faces"):
            target = (np.asarray(target.vertices), np.asarray(target.faces))
        tv, tfc = np.asarray(target[0], dtype=float), np.asarray(target[1], dtype=np.int64)
        res = register(current, (tv, tfc), first if f == 0 else later, progress=progress)
        T_f = res.bone_transforms @ T_prev
        # re-orthonormalise (products of many rigid fits drift by rounding)
        U, _, Vt = np.linalg.svd(T_f[:, :3, :3])
        T_f[:, :3, :3] = U @ Vt
        T_all[f] = T_f
        rot[f], shift[f] = joint_angles(subject, T_f)
        pos = posed_positions(subject, T_f)
        residual[f] = float(TriangleBVH(tv, tfc).query(pos).distance.mean())
        valid[f] = bool(res.pose is None or np.all(res.pose.valid))
        iters[f] = len(res.history)
        current = posed_template(subject, T_f)
        T_prev = T_f
        secs[f] = time.perf_counter() - tf0
    return TrackingResult(joint_rotvecs=rot, joint_shifts=shift, bone_transforms=T_all,
                          residual=residual, joints_valid=valid, iterations=iters,
                          seconds=secs)
