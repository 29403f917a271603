"""The start of a registration: where the template is placed before the first level.

``[initial] method`` (method.md section 7):

* ``"inertia"``: one similarity of the whole skeleton — centroids and principal axes of
  inertia, their sign flips, each refined by a short similarity ICP both ways, each
  direction trimmed to its own estimated overlap
  (:func:`skelmorph.registration.align.align_skeleton`);
* ``"search"`` (default): the inertia start (its ICP trimmed at the pooled 90 % quantile:
  on a posed hand the overlap trim read the fingers' pose as missing anatomy and started
  MyoHand draw 0 worse, 2.9 -> 5.3 mm after three levels), then the sampled joint search
  within the limits (:mod:`skelmorph.registration.pose_search`), so a posed subject starts posed;
  templates without joints fall back to ``"inertia"``;
* ``"identity"``: the template as it is (same physical frame; image correspondences);
* ``"none"``: as ``"identity"``, after checking that template and target overlap.

A caller's own ``initial_transform`` (4x4 similarity) replaces all of them. The automatic
starts also fit the template mirrored: when the mirrored fit is much better
(:data:`MIRROR_RATIO`) the target is the other side and the start says so
(:attr:`Start.mirrored`); the registration then registers the mirrored template
(``[initial] mirror = "auto"``, :mod:`skelmorph.mirror`) or fails (``"refuse"``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..frames import with_positions
from ..geometry.rigid import apply, apply_per_label
from ..model import Template, TemplateError
from ..skeleton import spanning_tree
from .align import align_skeleton
from .level import RegistrationState
from .target import Target

#: The target looks mirrored when its best mirrored fit's residual is below this share of
#: the best proper fit's.
MIRROR_RATIO = 0.6

#: Starts shifted along the target's long axis (x its length) for the rigid start.
SHIFTS = (-0.3, -0.15, 0.15, 0.3)


@dataclass
class Start:
    """The placement the levels start from (lengths mm).

    ``matrix``: (4, 4) the whole skeleton's similarity (with the joint search: the root
    bone's); ``bone_transforms``: (B, 4, 4) per-bone transforms of the joint search (the
    bones posed), or None; ``mirrored``: why the target looks like the other side, or None.
    """

    matrix: np.ndarray
    bone_transforms: np.ndarray | None = None
    mirrored: str | None = None


def initial_placement(template: Template, target: Target, initial: dict,
                      searcher: Callable | None,
                      initial_transform: np.ndarray | None = None) -> Start:
    """The start (module docstring) of ``template`` on ``target``; ``initial`` is the
    configuration's ``[initial]`` table, ``searcher()`` the joint search on the target."""
    if initial_transform is not None:
        T = np.asarray(initial_transform, dtype=float)
        if T.shape not in ((4, 4), (16,)) or not np.all(np.isfinite(T)):
            raise TemplateError("initial_transform must be a finite 4x4 matrix")
        return Start(T.reshape(4, 4))
    method = initial["method"]
    if method == "identity":
        return Start(np.eye(4))
    if not target.has_surface:
        raise TemplateError(f"initial.method {method!r} needs a target surface: give an "
                            "initial transform, or use initial.method = 'identity'")
    tv, tf = target.vertices, target.faces
    if method == "none":
        lo = np.maximum(template.rest.min(0), tv.min(0))
        hi = np.minimum(template.rest.max(0), tv.max(0))
        if np.any(lo > hi):
            raise TemplateError(
                "template and target do not overlap (their bounding boxes are disjoint): "
                "use initial.method = 'inertia' or give an initial transform")
        return Start(np.eye(4))
    search = method == "search" and bool(template.joints) and searcher is not None
    alignment = align_skeleton(
        template.rest, template.faces, tv, tf, allow_reflection=initial["allow_reflection"],
        scale=initial["scale"], iterations=initial["icp_iterations"],
        dst_bvh=target.correspondences.target_bvh,
        shifts=() if search else SHIFTS,  # the joint search starts from the unshifted ones
        overlap=not search)  # posed: the misfit is the pose, not anatomy one side lacks
    m, proper = alignment.mirrored_residual, min(alignment.candidates)
    mirrored = None
    if m is not None and m < MIRROR_RATIO * proper:
        mirrored = (f"the target looks mirrored (the other side: fitted mirrored {m:.1f} mm "
                    f"vs {proper:.1f} mm)")
        if initial["mirror"] == "auto":  # the caller registers the mirrored template
            return Start(alignment.matrix, mirrored=mirrored)
    if search:
        posed = searcher().run(alignment.candidate_matrices).bone_transforms
        return Start(posed[spanning_tree(template)[1]], posed, mirrored)
    return Start(alignment.matrix, mirrored=mirrored)


def starting_state(template: Template, start: Start, config: dict, bone_scale_mm: float,
                   searcher: Callable | None) -> RegistrationState:
    """The levels' state at the start: the template similarity-aligned (its rest and frames
    the new reference, ``aligned``), posed by the joint search when it ran; ``x = xr``."""
    locality = float(config["schedule"]["frame_locality"])
    aligned = with_positions(template, apply(start.matrix, template.rest), locality=locality)
    work = aligned
    if start.bone_transforms is not None:  # the joint search's start: the bones posed
        work = with_positions(aligned, apply_per_label(
            start.bone_transforms, template.vertex_bone, template.rest), locality=locality)
    return RegistrationState(template, aligned, work, work.rest.copy(), work.rest.copy(),
                             work.vertex_masses(), bone_scale_mm, config, searcher)
