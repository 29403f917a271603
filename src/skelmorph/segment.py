"""Segment bones in a CT / MRI image by registering a template with image correspondences.

``segment(template, reference_image, target_image)`` (method.md section 6, paper section
3.2): the template is registered in a *reference* image (its rest positions, or
``reference_positions``, in that image's physical LPS mm); at each vertex ``i`` the
reference image gives a feature vector ``a_i`` (histogram moments in three balls plus the
inside / outside means along the normal, or an intensity profile along the normal). In the
*target* image the registration schedule (:func:`skelmorph.registration.register`) then
moves every vertex along its normal to the candidate whose features best match ``a_i``,
and the deformation model (shape matching, constrained pose) regularises those goals.
Output: the subject-specific model, a label volume on the target grid (label ``b + 1``
inside bone ``b``; NIfTI + NRRD with names in ``labels.json`` / a 3D Slicer color table),
bone meshes in the image's physical frame (LPS, or RAS on request), and, given a
ground-truth label volume (any grid: resampled onto the target's in physical space),
Dice per bone and surface distances.

Features that carry across scans (issue 15): for a CT template from a scan of another
voxel size, or of a bone edge contrast unlike the target's (label-free on the target:
the band's ``p95 - p50`` in HU around the template's known surface in its scan and
around the start in the target), the default (``feature = "auto"``,
:func:`learnt_features_carry`) is an intensity model, not a learnt feature: the outward
``edge_level_hu`` crossing nearest each vertex
(:class:`skelmorph.correspond.image.HounsfieldEdgeFeatures`; traced on real 1.5 mm CT of
other people, the learnt moments' goals lay 1.4-2.3 mm from the truth even with the
template on it, the edge's 0.4-0.7 mm). Otherwise CT intensities are Hounsfield units,
used as they are; MRI is mapped per scan to the 2nd-98th percentiles of the intensities in a band
of ``band_mm`` around the placed template (its bone edge); the feature ranges come from
that band in the reference image (not whole-volume percentiles); the ball radii are at
least one voxel (``sigma0_mm`` raised to the coarsest voxel size); features are computed
only in a box around the template (``crop``: its start position plus the search, kernel
and band margins; a vertex that leaves it gets no match).

A search that cannot jump bones: per level a half-range (:func:`level_ranges`:
``range_start_mm`` for the whole-skeleton and per-bone levels, ``range_cluster_factor``
x the cluster size, at least ``range_min_voxels`` voxels, for the clusters levels),
parabolic sub-sample refinement of the best offset, outlier rejection on by default
(median + ``kappa`` MAD per bone, :class:`RobustCorrespondences`, :func:`gate_limits`),
a leash (no goal farther than ``leash_mm`` + ``leash_relative`` x the lever arm from the
vertex's start, :func:`leash_radii`), and a rigid whole-skeleton level (``[initial]
scale = false`` by default: the start carries the scale; free by default with the edges
feature) whose scale, if freed, is held in ``[scale_min, scale_max]`` of the start's.
With the edges, a vertex whose normal line has no crossing (a template process longer
than the target's, in soft tissue) takes the closest agreeing edge point of the target's
iso-surface within the level's range (``edge_closest``,
:class:`skelmorph.correspond.image.TwoWayEdgeCorrespondences`), as a surface's closest
point would. A vertex without a kept match moves with its matched neighbours
(:func:`fill_unmatched`, at voxels <= ``fill_max_voxel_mm``) rather than pinning its
shape-matching cluster.
Each bone gets a label-free verdict
(:func:`skelmorph.verdict.image_bone_checks`: ``ok`` / ``suspect`` / ``failed``, with
a ground truth also ``failed`` when worse than the start) in
``metrics["verdicts"]``.

Schedule for images (:data:`IMAGE_LEVELS`, **(choice)**): a whole-skeleton level, one
rigid transform per bone (with the constrained pose), then shape matching on clusters of
0.6, 0.35, 0.2, 0.12, 0.07 x bone scale, 30 iterations at most per level; long bones
(lower limbs) get the levels and pose of the surface preset ``lowerlimb`` (finer clusters,
no constrained pose).
The start is the identity (both images in one physical frame), a given 4x4 placement (LPS
mm; the CLI reads text matrices, ITK / 3D Slicer transform files
(:func:`skelmorph.formats.images.load_transform`) and landmark pairs
(:func:`skelmorph.formats.images.landmark_transform`)), or ``"threshold"``: the target
image's own iso-surface at ``start_threshold`` (marching cubes of the image itself, no
ground truth) and the surface registration's robust start on it
(:func:`threshold_start`).

Options (the ``[segment]`` section of a configuration; the other sections go to
:func:`skelmorph.registration.load_config`): see :data:`SEGMENT_DEFAULTS`.
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .formats.images import (
    ImageError,
    Volume,
    dice_per_label,
    labels_to_meshes,
    load_image,
    rasterize_labels,
    resample_labels,
)
from .model import Template, TemplateError
from .verdict import image_bone_checks

#: The ``[segment] feature`` choices (:func:`choose_feature` resolves ``"auto"``).
FEATURES = ("auto", "moments", "profiles", "edges")

#: Options of the ``[segment]`` configuration section.
SEGMENT_DEFAULTS: dict[str, Any] = {
    "feature": "auto",            # "moments" (paper), "profiles" (SOFA's NCC profiles),
                                  # "edges" (CT: the level_hu crossing, nothing learnt), or
                                  # "auto": edges for a CT template from a scan of another
                                  # voxel size or bone edge contrast
                                  # (learnt_features_carry), else moments
    "carry_contrast_ratio": 1.2,  # auto: learnt features carry between two CT scans of one
                                  # voxel size if the band's p95 - p50 (HU) agree within
                                  # this factor (learnt_features_carry)
    "edge_level_hu": 200.0,       # edges: the bone edge's Hounsfield level
    "edge_closest": True,         # edges: a vertex whose normal line has no crossing takes
                                  # the closest edge point of the target within the search
                                  # range (TwoWayEdgeCorrespondences; false: none)
    "edge_blend": -1.0,           # edges: >= 0: also the target's edge points -> template
                                  # (backward), weight beta where both exist; < 0: off
    "edge_normal_min": 0.5,       # ... an edge point pairs only where its outward normal
                                  # and the template's agree (dot >= this)
    "sigma0_mm": 1.0,             # histogram moments: ball radii (1, 2.5, 4.5) * sigma0,
                                  # sigma0 raised to the coarsest voxel size (>= 2 voxels wide)
    "moments_method": "band",     # exact balls computed lazily in the narrow band the
                                  # search reads; "fft" (whole volume) or "gaussian"
    "directional": True,          # moments: + inside / outside means along the normal
    "intensity": "auto",          # "ct" (HU as is), "mri" (per scan, band around the
                                  # template), "none", or "auto" (ct when < -100 HU is seen)
    "band_mm": 8.0,               # half-width of that band and of the feature-range band
    "profile_samples": 11,        # profiles: samples along the normal
    "profile_length_mm": 10.0,    # profiles: length along the normal
    "profile_sigma_mm": 0.0,      # profiles: Gaussian pre-smoothing of the image
    "range_mode": "levels",       # "levels": half-range per level (below); "linear": the
                                  # paper's range_start_mm -> range_end_mm over the schedule
    "range_start_mm": 10.0,       # search half-range of the skeleton and bones levels
    "range_end_mm": 2.5,          # range_mode = "linear": half-range at the end
    "range_cluster_factor": 0.25,  # clusters levels: range = factor x cluster size ...
    "range_min_voxels": 2.0,      # ... clamped to [this x the coarsest voxel, range_start]
    "n_samples": 20,              # candidates along each normal
    "refine": True,               # sub-sample (parabolic) refinement of the best offset
    "threshold": 0.2,             # minimal similarity of an accepted candidate
    "kappa": 2.5,                 # > 0: reject displacements longer than
                                  # median + kappa * 1.4826 MAD (at least + 1 voxel)
    "kappa_levels": "all",        # ... in every level, or "rigid" (skeleton, bones only)
    "gate_per_bone": True,        # that median / MAD per bone (a bone must not be held
                                  # by the others' smaller moves)
    "leash_mm": -1.0,             # reject goals farther than this from the vertex's start
                                  # position (< 0: range_start_mm; 0: no leash), so that
                                  # the search cannot walk onto a neighbouring bone
    "leash_relative": 0.05,       # ... plus this x the vertex's distance from its bone's
                                  # centroid at the start (a start's error grows with it)
    "fill_unmatched": 10,         # an unmatched (or rejected) vertex moves with its
                                  # neighbours: this many sweeps of their mean
                                  # (fill_unmatched; 0: it stays, pinning its cluster) ...
    "fill_max_voxel_mm": 2.0,     # ... where the features' voxel is at most this (mm): at
                                  # 3 mm a vertebra's thin parts are one voxel, unchecked
    "scale_min": 0.7,             # whole-skeleton level: its scale is kept in
    "scale_max": 1.4,             # [scale_min, scale_max] of the start's
    "crop": True,                 # features only in a box around the template (+ margin)
    "start": "identity",          # "identity" or "threshold" (see module docstring)
    "start_threshold": None,      # iso-level of the target image for start = "threshold"
    "start_scale": True,          # the threshold start may scale the template
    "min_inside": 0.5,            # refuse a template with less than this share in the image
}

#: Long bones' image levels stop when the mean vertex displacement falls below this (mm;
#: the surface default, 0.03 mm, stopped the MRI phantom's two finest levels after 7 and 3
#: iterations while its toes still moved 0.3 mm per iteration: a fifth of the foot, averaged
#: out; foot 0.65 mm; 0.01: 0.61 mm; this: 0.58 mm, each level then runs its 30 iterations).
#: Not for the other templates: the 3 mm MRI vertebra pairs drifted on (2.54 -> 2.64 mm).
IMAGE_TOLERANCE_MM = 0.003

#: Registration levels used for images (see the module docstring).
IMAGE_LEVELS: list[dict] = [
    {"kind": "skeleton"},
    {"kind": "bones"},
    {"kind": "clusters", "cluster_size_relative": 0.6},
    {"kind": "clusters", "cluster_size_relative": 0.35},
    {"kind": "clusters", "cluster_size_relative": 0.2},
    {"kind": "clusters", "cluster_size_relative": 0.12},
    {"kind": "clusters", "cluster_size_relative": 0.07},
]




def image_config(config: str | Path | Mapping | None = None, template: Template | None = None
                 ) -> tuple[dict, dict]:
    """(registration configuration, segment options) from a TOML path, a dict or None.

    The image defaults (levels :data:`IMAGE_LEVELS`, ``max_iterations = 30``) are laid over
    the registration's, then the user's sections; ``[segment]`` goes to the segment options.
    With a ``template`` whose bones are long (the surface registration's rule,
    :func:`skelmorph.registration.config.automatic_schedule`: lower limbs), the levels and
    the pose switch are the surface preset's (``lowerlimb``: finer clusters, the
    constrained pose off), for its reasons (OpenSim joints of these models encode the
    template subject's scanned pose) and the levels stop at :data:`IMAGE_TOLERANCE_MM`; the
    choice is named in ``options["image_schedule"]``.
    Every key and type is checked by the registration's one validator
    (:mod:`skelmorph.registration.config`) before any work starts.
    """
    from .registration.config import check_section, load_config, read_config

    user = read_config(config)
    seg = check_section(SEGMENT_DEFAULTS, user.pop("segment", {}), "segment")
    if seg["feature"] not in FEATURES:
        raise TemplateError(f"unknown feature {seg['feature']!r}; use one of "
                            f"{', '.join(map(repr, FEATURES))}")
    if seg["start"] not in ("identity", "threshold"):
        raise TemplateError(f"unknown start {seg['start']!r}; use 'identity' or 'threshold'")
    for key, choices in (("intensity", ("auto", "ct", "mri", "none")),
                         ("kappa_levels", ("rigid", "all")),
                         ("range_mode", ("levels", "linear"))):
        if seg[key] not in choices:
            raise TemplateError(f"segment.{key} = {seg[key]!r} unknown: use one of "
                                f"{', '.join(map(repr, choices))}")
    if not (isinstance(seg["fill_unmatched"], int) and seg["fill_unmatched"] >= 0):
        raise TemplateError("segment.fill_unmatched must be an integer >= 0 (sweeps), got "
                            f"{seg['fill_unmatched']!r}")
    if not (seg["edge_blend"] <= 1.0 and -1.0 <= seg["edge_normal_min"] <= 1.0):
        raise TemplateError("segment.edge_blend must be <= 1 (< 0: off) and edge_normal_min "
                            f"in [-1, 1], got {seg['edge_blend']}, {seg['edge_normal_min']}")
    if not seg["carry_contrast_ratio"] >= 1.0:
        raise TemplateError("segment.carry_contrast_ratio must be >= 1 (a factor), got "
                            f"{seg['carry_contrast_ratio']}")
    if not 0 < seg["scale_min"] <= 1.0 <= seg["scale_max"]:
        raise TemplateError("segment.scale_min must be in (0, 1] and scale_max >= 1 "
                            f"(got {seg['scale_min']}, {seg['scale_max']})")
    if (seg["kappa"] < 0 or seg["leash_relative"] < 0 or seg["band_mm"] <= 0
            or seg["range_start_mm"] <= 0):
        raise TemplateError("segment.kappa and leash_relative must be >= 0, "
                            "band_mm and range_start_mm > 0")
    # the whole-skeleton level is rigid unless [initial] scale is set: the start (a given
    # transform or the threshold start) carries the scale; with the edges feature (goals
    # on the target's own edges, nothing learnt elsewhere) :func:`segment` lets it scale,
    # within [scale_min, scale_max] (issue 15's 1.5 mm CT pairs, vertebrae of two people
    # and levels: 1.52 -> 1.13 mm; learnt moments drifted in size: the 3 mm MRI 42 -> 19 mm)
    base = {"levels": copy.deepcopy(IMAGE_LEVELS), "schedule": {"max_iterations": 30},
            "initial": {"scale": False}}
    schedule = "image default"
    if template is not None:
        from .registration.config import automatic_schedule

        name, why = automatic_schedule(template)
        if name != "default":  # long bones: the surface preset's finer clusters and pose
            # (lowerlimb: 0.3 -> 0.02 x the bone scale, no constrained pose; the default
            # levels stop at 16 mm clusters on a 233 mm foot, too stiff: 1.24 mm)
            preset = read_config(name)
            base["levels"] = preset["levels"]
            base["schedule"]["pose"] = preset.get("schedule", {}).get("pose", True)
            base["schedule"]["tolerance"] = IMAGE_TOLERANCE_MM  # the feet's toes
            schedule = f"image long bones ({why})"
    if "levels" in user:
        schedule = "given levels"
    seg["image_schedule"] = schedule
    seg["initial_scale_given"] = "scale" in user.get("initial", {})  # the user chose it
    return load_config(user, base=base), seg


# ---------------------------------------------------------------------------- result


@dataclass
class SegmentationResult:
    """What :func:`segment` returns.

    Attributes
    ----------
    registration : :class:`skelmorph.registration.RegistrationResult` in the target image.
    labels : label volume on the target grid, ``b + 1`` inside bone ``b`` (uint8).
    meshes : ``{bone name: (vertices (V, 3) LPS mm, faces (F, 3))}`` of the result.
    metrics : ``{"bones": [per-bone rows], "mean_distance", "mean_dice", ...}``; the
        distance and Dice entries exist only when a ground truth was given.
    start_positions : (N, 3) the template at the start in the target image (mm).
    reference_positions : (N, 3) the template in the reference image (mm).
    target_image : the target volume (kept for pictures).
    truth_meshes : ground-truth bone surfaces by bone name (or None).
    truth_labels : ground-truth labels remapped to ``b + 1`` on the target grid (or None).
    timings : seconds of each stage.
    """

    registration: Any
    labels: Volume
    meshes: dict[str, tuple[np.ndarray, np.ndarray]]
    metrics: dict
    start_positions: np.ndarray
    reference_positions: np.ndarray
    target_image: Volume
    truth_meshes: dict | None = None
    truth_labels: Volume | None = None
    options: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    @property
    def template(self) -> Template:
        """The subject-specific template (registered positions, frames carried)."""
        return self.registration.template


# ---------------------------------------------------------------------------- helpers


def _volume(image: Volume | str | Path, what: str) -> Volume:
    if isinstance(image, Volume):
        return image
    if isinstance(image, (str, Path)):
        try:
            return load_image(image)
        except ImageError as exc:
            raise ImageError(f"{what}: {exc}") from None
    raise ImageError(f"{what} must be a Volume or an image path, got {type(image).__name__}")


def _check_inside(points: np.ndarray, image: Volume, what: str, min_inside: float) -> None:
    """Refuse a template (bounding box) that lies (mostly) outside the image bounds."""
    lo, hi = image.bounds()
    inside = np.all((points >= lo) & (points <= hi), axis=1).mean()
    if inside < min_inside:
        box = np.stack([points.min(0), points.max(0)])
        raise TemplateError(
            f"{what}: only {100 * inside:.0f}% of the template lies inside the image "
            f"(template box {np.round(box, 1).tolist()} mm LPS, image box "
            f"{np.round(np.stack([lo, hi]), 1).tolist()} mm): place the template in the "
            "image's physical frame (LPS mm), give an initial transform, or use start = "
            "'threshold'"
        )


def isosurface(image: Volume, level: float, *, step: int = 1
               ) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes surface of ``image`` at ``level`` (LPS mm; ``step`` voxel stride)."""
    from skimage.measure import marching_cubes

    data = np.asarray(image.data, dtype=np.float32)
    if not (data.min() < level < data.max()):
        raise ImageError(f"iso-level {level} is outside the image's intensity range "
                         f"[{data.min():.4g}, {data.max():.4g}]; choose a bone threshold "
                         "inside it")
    verts, faces, _, _ = marching_cubes(np.pad(data, 1, mode="constant",
                                               constant_values=data.min()),
                                        level, step_size=int(step))
    return image.index_to_world(verts - 1.0), faces.astype(np.int64)


def edge_points_near(image: Volume, level: float, start: np.ndarray, faces: np.ndarray,
                     reach_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(points, outward normals) of ``image``'s ``level`` iso-surface (marching cubes;
    :func:`skelmorph.correspond.image.oriented_edge_points`) within ``reach_mm`` of the
    ``start`` surface (``faces``): the CT bone edge that the two-way edge
    correspondences may pair with (none when the level is outside the image's range)."""
    from .correspond.image import oriented_edge_points
    from .geometry.closest import TriangleBVH

    data = np.asarray(image.data)
    if data.size == 0 or not (data.min() < level < data.max()):
        return np.zeros((0, 3)), np.zeros((0, 3))
    points, normals = oriented_edge_points(image, *isosurface(image, level))
    near = TriangleBVH(start, faces).query(points, max_distance=reach_mm).face >= 0
    return points[near], normals[near]


def threshold_start(template: Template, image: Volume, level: float, *, scale: bool = True
                    ) -> tuple[np.ndarray, list[str]]:
    """(4x4 similarity taking the template onto ``image``'s bone surface, warnings).

    The target's own bone surface: marching cubes of the image at ``level`` (e.g. 200 HU
    for CT), with a 2-voxel stride above 2e5 voxels (a start needs no sub-voxel detail),
    checked and cleaned like any target surface; then the surface registration's robust
    start (:func:`skelmorph.registration.start.initial_placement`, ``method =
    "inertia"``: inertia candidates, also shifted along the target's long axis, each
    refined by similarity ICP, the best by median symmetric distance; the mirrored fit
    compared: a target of the other side is reported in the warnings). Uses no ground
    truth.
    """
    from .registration.config import load_config
    from .registration.start import initial_placement
    from .registration.target import surface_target

    step = 2 if np.prod(image.shape) > 2e5 else 1
    tv, tf = isosurface(image, level, step=step)
    cfg = load_config()
    target = surface_target(template, (tv, tf), cfg["correspondences"])
    initial = dict(cfg["initial"], method="inertia", scale=bool(scale), mirror="refuse")
    start = initial_placement(template, target, initial, None)
    return start.matrix, [] if start.mirrored is None else [
        f"{start.mirrored}: image registration does not mirror the template; give a "
        "template of the same side"]


def choose_feature(feature: str, mode: str, learnt_carries: bool) -> str:
    """The feature for ``[segment] feature = feature`` (``"auto"`` resolved): ``"edges"``
    for CT (``mode``) when features learnt in the reference image would not carry to the
    target (``learnt_carries`` false, :func:`learnt_features_carry`), else ``"moments"``.
    ``"edges"`` needs CT."""
    if feature == "auto":
        return "edges" if mode == "ct" and not learnt_carries else "moments"
    if feature == "edges" and mode != "ct":
        raise ImageError(f"feature 'edges' reads Hounsfield units: the target looks like "
                         f"{mode.upper()}; use 'moments' or 'profiles' (or [segment] "
                         "intensity = 'ct' if it is a CT)")
    return feature


def make_features(image: Volume, options: Mapping, ranges: np.ndarray | None = None):
    """The feature object of ``options['feature']`` on ``image`` (see :data:`SEGMENT_DEFAULTS`)."""
    from .correspond.image import (
        HistogramMomentFeatures,
        HounsfieldEdgeFeatures,
        IntensityProfileFeatures,
    )

    if options["feature"] == "edges":
        return HounsfieldEdgeFeatures(image, float(options["edge_level_hu"]))

    if options["feature"] == "moments":
        return HistogramMomentFeatures(image, float(options["sigma0_mm"]),
                                       method=options["moments_method"], ranges=ranges,
                                       directional=bool(options.get("directional", False)))
    return IntensityProfileFeatures(image, int(options["profile_samples"]),
                                    float(options["profile_length_mm"]),
                                    sigma_mm=float(options["profile_sigma_mm"]))


def crop_volume(image: Volume, points: np.ndarray, margin_mm: float) -> Volume:
    """The sub-volume of ``image`` over the index box of ``points`` (LPS mm) plus
    ``margin_mm`` on every side (same voxels, affine moved to the box's first voxel)."""
    idx = image.world_to_index(np.asarray(points, float).reshape(-1, 3))
    margin = float(margin_mm) / image.spacing
    lo = np.clip(np.floor(idx.min(0) - margin).astype(int), 0, np.array(image.shape) - 2)
    hi = np.clip(np.ceil(idx.max(0) + margin).astype(int) + 1, lo + 2, image.shape)
    affine = image.affine.copy()
    affine[:3, 3] = image.index_to_world(lo.astype(float))
    data = np.asarray(image.data)[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    return Volume(data, affine)


def band_samples(image: Volume, positions: np.ndarray, faces: np.ndarray,
                 half_width_mm: float, n_steps: int = 9) -> np.ndarray:
    """Intensities (trilinear) at ``positions + t n``, ``t`` in ``[-w, w]`` mm along the
    vertex normals (LPS mm): the band around a placed template; values outside dropped."""
    from .correspond.image import sample_lines
    from .geometry.mesh import vertex_normals

    n = vertex_normals(positions, faces)
    n = n / np.maximum(np.linalg.norm(n, axis=1), 1e-12)[:, None]
    stack = np.ascontiguousarray(np.asarray(image.data, np.float32)[..., None])
    vals = sample_lines(stack, np.linalg.inv(image.affine), positions, n,
                        np.linspace(-half_width_mm, half_width_mm, int(n_steps))).ravel()
    return vals[np.isfinite(vals)]


CT_BELOW = -100.0  # a 0.1st percentile below this (HU: fat -100, air -1000) means CT


def intensity_mode(image: Volume, mode: str) -> str:
    """``mode``, or for ``"auto"``: ``"ct"`` when the image's 0.1st percentile is below
    :data:`CT_BELOW` = -100 (Hounsfield units of fat and air; a crop around a vertebra has
    no air but has fat), else ``"mri"`` (magnitudes >= 0 up to noise: the real MRI here
    reaches -13 at its 0.1st percentile)."""
    if mode != "auto":
        return mode
    data = np.asarray(image.data).ravel()
    sub = data[:: max(1, data.size // 200_000)]
    return "ct" if np.percentile(sub, 0.1) < CT_BELOW else "mri"


def normalise_intensity(image: Volume, mode: str, positions: np.ndarray, faces: np.ndarray,
                        band_mm: float) -> tuple[Volume, dict]:
    """(image for the features, how): CT (``"ct"``) and ``"none"`` as given (Hounsfield
    units are absolute across scans); MRI (``"mri"``) mapped per scan to
    ``1000 (I - p2) / (p98 - p2)``, ``p2``/``p98`` the 2nd / 98th percentiles of the
    intensities in the band ``band_mm`` around the template placed at ``positions`` (LPS
    mm), i.e. around this scan's bone edge."""
    if mode in ("ct", "none"):
        return image, {"intensity": mode}
    vals = band_samples(image, positions, faces, band_mm)
    if len(vals) < 10:
        raise ImageError("MRI normalisation: the band around the template lies outside the "
                         "image; place the template in the image first")
    lo, hi = np.percentile(vals, [2.0, 98.0])
    if not hi > lo:
        raise ImageError(f"MRI normalisation: the image is flat around the template "
                         f"({lo:.4g}); check the placement")
    data = (np.asarray(image.data, np.float32) - np.float32(lo)) * np.float32(1000.0 / (hi - lo))
    return image.like(data), {"intensity": "mri", "band_p2": float(lo), "band_p98": float(hi)}


def level_ranges(levels: list[dict], bone_scale_mm: float, voxel_mm: float,
                 options: Mapping) -> list[float]:
    """Search half-range (mm) of each level: ``range_start_mm`` for whole-skeleton and
    per-bone levels; for ``clusters`` levels ``clamp(range_cluster_factor x cluster size,
    range_min_voxels x voxel_mm, range_start_mm)``, cluster size =
    ``cluster_size_relative x bone_scale_mm`` (the finer the level, the shorter the search:
    it cannot reach a neighbouring bone)."""
    top = float(options["range_start_mm"])
    low = min(top, float(options["range_min_voxels"]) * float(voxel_mm))
    out = []
    for spec in levels:
        if spec.get("kind") == "clusters":
            size = float(spec["cluster_size_relative"]) * float(bone_scale_mm)
            out.append(float(np.clip(float(options["range_cluster_factor"]) * size, low, top)))
        else:
            out.append(top)
    return out


def grouped_median(values: np.ndarray, groups: np.ndarray, n_groups: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(median (G,), count (G,)) of ``values`` (P,) per group id in ``[0, n_groups)``:
    one lexsort, the mean of the two middle values for an even count; NaN for an empty
    group."""
    values = np.asarray(values, float)
    groups = np.asarray(groups, np.int64)
    count = np.bincount(groups, minlength=n_groups)
    order = np.lexsort((values, groups))
    sorted_v = values[order]
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    lo = first + np.maximum(count - 1, 0) // 2
    hi = first + count // 2
    med = np.full(n_groups, np.nan)
    has = count > 0
    med[has] = 0.5 * (sorted_v[lo[has]] + sorted_v[np.minimum(hi[has], len(values) - 1)])
    return med, count


def gate_limits(lengths: np.ndarray, kappa: float, floor_mm: float,
                groups: np.ndarray | None = None, min_count: int = 10) -> np.ndarray:
    """Longest accepted displacement (P,) mm of each match: ``median + max(kappa x 1.4826
    MAD, floor_mm)`` of the lengths (P,); with ``groups`` (P,) (the bone id >= 0 of each match) the
    median and MAD are those of the match's group where it holds at least ``min_count``
    matches (else the global ones): a bone that must move farther than the others (a
    foot 6 % shorter than the template's, beside a tibia that fits) is not cut by their
    small moves, while a match unlike the rest of its bone still is."""
    med = np.median(lengths)
    mad = 1.4826 * np.median(np.abs(lengths - med))
    limit = np.full(len(lengths), med + max(kappa * mad, floor_mm))
    if groups is not None and len(lengths):
        g = np.asarray(groups, np.int64)  # bone ids >= 0
        n_g = int(g.max()) + 1
        g_med, count = grouped_median(lengths, g, n_g)
        g_mad = 1.4826 * grouped_median(np.abs(lengths - g_med[g]), g, n_g)[0]
        own = count[g] >= int(min_count)
        limit = np.where(own, g_med[g] + np.maximum(kappa * g_mad[g], floor_mm), limit)
    return limit


def leash_radii(start: np.ndarray, vertex_bone: np.ndarray, n_bones: int, leash_mm: float,
                relative: float) -> np.ndarray:
    """Per-vertex leash (N,) mm: ``leash_mm + relative x |x_i - c_b|``, ``x_i`` the vertex
    at the start (N, 3) mm and ``c_b`` its bone's centroid there. A similarity start is
    trusted to ``leash_mm`` in translation, but its errors of rotation and proportion grow
    with the lever arm (3 degrees or 5 % of size: 0.05 x the distance; a foot 8 % shorter
    than the template's, fitted about its centroid, leaves the heel ~11 mm off at 106 mm
    from it), so the trust in the start grows with it too; 0 everywhere when ``leash_mm``
    is 0 (no leash)."""
    start = np.asarray(start, float)
    vb = np.asarray(vertex_bone, np.int64)
    if leash_mm <= 0:
        return np.zeros(len(start))
    count = np.maximum(np.bincount(vb, minlength=n_bones), 1)[:, None]
    centre = np.stack([np.bincount(vb, start[:, a], minlength=n_bones) for a in range(3)],
                      axis=1) / count
    return float(leash_mm) + float(relative) * np.linalg.norm(start - centre[vb], axis=1)


def level_of(progress: float, n_levels: int) -> int:
    """The level that ``progress`` falls in; the driver reports
    ``progress = (level + iteration / iterations) / n_levels``."""
    return int(min(max(np.floor(float(progress) * n_levels + 1e-9), 0), n_levels - 1))


class LevelRange:
    """``progress -> half-range (mm)`` of the level that ``progress`` falls in."""

    def __init__(self, ranges: list[float]) -> None:
        self.ranges = [float(r) for r in ranges]

    def level(self, progress: float) -> int:
        return level_of(progress, len(self.ranges))

    def __call__(self, progress: float) -> float:
        return self.ranges[self.level(progress)]


def _truth_meshes(truth: Volume, ids: Mapping[int, str]) -> dict[str, tuple]:
    data = np.asarray(truth.data)
    present = set(np.unique(data).tolist())
    for label, name in ids.items():
        if int(label) not in present:
            raise ImageError(f"ground truth: label {int(label)} (bone {name!r}) is empty; "
                             "check the label ids (--truth-ids) or drop that bone")
    return labels_to_meshes(truth, ids)


def _bone_size(points: np.ndarray) -> float:
    """RMS distance (mm) of a bone's vertices to their centroid."""
    return float(np.sqrt(((points - points.mean(0)) ** 2).sum(1).mean()))


def _same_grid(a: Volume, b: Volume) -> bool:
    return a.shape == b.shape and np.allclose(a.affine, b.affine, atol=1e-4)


def same_scan(a: Volume, b: Volume) -> bool:
    """Whether two volumes are one scan: the same grid and the same voxel values."""
    return a is b or (_same_grid(a, b) and np.array_equal(np.asarray(a.data),
                                                          np.asarray(b.data)))


def band_contrast(image: Volume, positions: np.ndarray, faces: np.ndarray,
                  band_mm: float) -> float:
    """The bone edge's contrast around a placed template (intensity units, HU for CT):
    ``p95 - p50`` of the intensities in the band of ``band_mm`` along the vertex normals
    (:func:`band_samples`, read from a crop of the band alone): the cortex's level above
    the band's middle (soft tissue, marrow and cortex mixed)."""
    box = crop_volume(image, positions, float(band_mm) + 2.0 * float(image.spacing.max()))
    vals = band_samples(box, positions, faces, band_mm)
    if len(vals) < 10:
        return float("nan")
    p50, p95 = np.percentile(vals, [50.0, 95.0])
    return float(p95 - p50)


def learnt_features_carry(reference: Volume, target: Volume, *,
                          reference_positions: np.ndarray | None = None,
                          start: np.ndarray | None = None, faces: np.ndarray | None = None,
                          band_mm: float = 8.0, contrast_ratio: float = 1.2,
                          mode: str = "ct") -> dict:
    """Whether per-vertex features learnt in ``reference`` can be compared in ``target``,
    label-free on the target: ``{"carries": bool, "why": str, "contrast_reference",
    "contrast_target", "contrast_ratio"}``.

    They carry for one scan (:func:`same_scan`); otherwise only if both hold:

    * the same voxel size (within 0.05 mm per axis, in any axis order): the features are
      ball statistics at the coarser voxel and the partial-volume blur differs (issue 15,
      real CT at 3 -> 1.5 mm: with the template laid onto the truth the learnt moments'
      goals fell 1.4-2.3 mm from it, the edges' 0.4-0.7);
    * for CT (``mode``; Hounsfield units, absolute, so levels compare as they are) given
      the template's ``reference_positions`` (on its label surface in ``reference``, where
      the surface is known), its ``start`` in the target and the ``faces``: the bone
      edge's contrast ``C = p95 - p50`` of the band intensities (:func:`band_contrast`) is
      alike in both, ``1 / contrast_ratio <= C_target / C_reference <= contrast_ratio``.
      The moments compare absolute levels and spreads in balls, normalised by the
      reference band's ranges, so a cortex ``c`` times brighter moves each order-0 / 1
      feature by about ``(c - 1)`` x its share of that range and the best match off the
      surface. Measured (issue 15 development cases, start 3 mm off, ``|ln ratio|``):
      two subjects' 1 mm CT phantoms 0.07 (the moments: 0.43 mm, the edges 0.45-0.64),
      two vertebrae of one real 3 mm scan 0.02-0.06, another person's real CT 0.33-0.80
      (the two 1.5 mm crops 0.33 / 0.41, where the moments ended 2.1-2.4 mm and the edges
      1.4-1.5); the tolerance ``ln 1.2 = 0.18`` lies between. The target's band is read
      around the start (no labels): moving it 4.7 mm more changed ``|ln ratio|`` by <= 0.1.
    """
    out: dict = {"carries": True, "why": "one scan", "contrast_reference": None,
                 "contrast_target": None, "contrast_ratio": None}
    if same_scan(reference, target):
        return out
    if not np.allclose(np.sort(reference.spacing), np.sort(target.spacing), atol=0.05):
        out.update(carries=False, why="voxel sizes differ")
        return out
    out["why"] = "same voxel size"
    if mode == "ct" and reference_positions is not None and start is not None \
            and faces is not None:
        c_ref = band_contrast(reference, reference_positions, faces, band_mm)
        c_tgt = band_contrast(target, start, faces, band_mm)
        ratio = c_tgt / c_ref if c_ref > 0 else float("nan")
        out.update(contrast_reference=round(c_ref, 1), contrast_target=round(c_tgt, 1),
                   contrast_ratio=round(ratio, 3))
        if not (np.isfinite(ratio) and 1.0 / contrast_ratio <= ratio <= contrast_ratio):
            out.update(carries=False, why=f"bone edge contrast differs (x {ratio:.2f})")
        else:
            out["why"] = "same voxel size and bone edge contrast"
    return out


def evaluate(template: Template, positions: np.ndarray, labels: Volume, truth: Volume,
             truth_ids: Mapping[int, str], *, n_samples: int = 5000) -> tuple[dict, dict, Volume]:
    """(metrics, truth meshes, truth labels as ``b + 1``) of a segmentation vs a truth.

    Per bone: Dice of the label volumes (a truth on another grid or axis direction is first
    resampled onto the labels' grid, nearest neighbour in physical space), symmetric
    mean / p95 surface distance (mm) of the registered bone to the
    truth label's marching-cubes surface, mislabelled share.
    """
    from .metrics import per_bone_surface_metrics, summarise

    if not _same_grid(labels, truth):
        truth = resample_labels(truth, labels)
    meshes = _truth_meshes(truth, truth_ids)
    remapped = np.zeros(truth.shape, dtype=np.uint8)
    data = np.asarray(truth.data)
    for label, name in truth_ids.items():
        if name in template.bone_names:
            remapped[data == int(label)] = template.bone_index(name) + 1
    truth_b = truth.like(remapped)
    dsc = dice_per_label(labels, truth_b)
    rows = per_bone_surface_metrics(positions, template, meshes, n_samples=n_samples)
    for row in rows:
        row["dice"] = dsc.get(template.bone_index(row["bone"]) + 1, float("nan"))
    summary = summarise(rows)
    metrics = {"bones": rows, "mean_distance": summary["mean"],
               "p95_worst": summary["p95_worst"],
               "mean_dice": float(np.nanmean([r["dice"] for r in rows]))}
    return metrics, meshes, truth_b


def fill_unmatched(displacement: np.ndarray, valid: np.ndarray, adjacency,
                   iterations: int) -> np.ndarray:
    """Displacements (N, 3) mm with each unmatched vertex's (``valid`` false) replaced by
    the mean of its mesh neighbours', ``iterations`` Jacobi sweeps of
    ``d_i <- sum_j A_ij d_j / sum_j A_ij`` over the unmatched vertices only, from 0 (the
    matched ones fixed; ``adjacency`` (N, N) sparse, :func:`skelmorph.geometry.mesh.
    vertex_adjacency`): a harmonic fill-in that reaches ``iterations`` rings and fades
    towards 0 (stay) beyond. The clusters levels' shape matching fits every vertex's goal
    with its mass (the validity does not weigh it, :class:`skelmorph.registration.levels.
    ClustersLevel`), so an unmatched vertex left at 0 pins its cluster where it is; on the
    1.5 mm CT pairs a quarter of the vertices found no edge or were gated, and the fine
    levels crept (issue 15 trace: goals 0.6-0.8 mm from the truth, the surface still
    1.05-1.13 mm from it after 30 iterations per level). :func:`segment` fills only where
    the features' voxel is at most ``[segment] fill_max_voxel_mm`` (2 mm): on the 3 mm CT
    and MRI vertebra pairs the unmatched vertices are the thin parts the image does not
    resolve, and the template's own shape there (pinned) was the better guess."""
    d = np.where(np.asarray(valid)[:, None], np.asarray(displacement, float), 0.0)
    free = ~np.asarray(valid, bool)
    if iterations <= 0 or not free.any() or free.all():
        return d
    adjacency = adjacency.tocsr()
    deg = np.diff(adjacency.indptr)  # the entries of a row (weights 1: its neighbours)
    rows = np.flatnonzero(free & (deg > 0))
    sub = adjacency[rows]  # only the unmatched rows are updated
    weight = 1.0 / np.asarray(sub.sum(axis=1)).ravel()[:, None]
    for _ in range(int(iterations)):
        d[rows] = (sub @ d) * weight
    return d


class RobustCorrespondences:
    """Wrap a correspondences callable: outlier rejection and a scale guard.

    Rejection: accepted displacements longer than ``median + max(kappa * 1.4826 MAD,
    floor_mm)`` of the accepted lengths are dropped (one pass; robust statistics, so a
    share of matches on a neighbouring bone cannot widen the gate); with ``groups`` (the
    vertices' bones, ``[segment] gate_per_bone``) the median and MAD are each bone's
    (:func:`gate_limits`); ``kappa = 0`` keeps
    all; so does ``reject(progress)`` false (``[segment] kappa_levels = "rigid"``: the
    clusters levels ungated; measured before the per-bone gate, on the 1 mm CT phantom
    0.53 -> 0.45 mm, the foot's parts that must move most are no longer cut, but on the
    held-out real CT vertebrae 1.24 -> 1.48 mm and on the 3 mm MRI 1.47 -> 1.95 mm: the
    default gates every level). Leash (``leash_mm > 0``, a scalar or one per vertex,
    :func:`leash_radii`): a goal farther than it from the
    vertex's ``start`` position is dropped
    (the search trusts the start to that distance and cannot walk, iteration by
    iteration, onto a neighbouring bone). Scale guard: while ``guard(progress)`` is true
    (the whole-skeleton level), the matches' weighted similarity scale (``masses`` x
    valid, Umeyama) is limited so that the template's scale relative to ``start`` (N, 3)
    stays in ``scale_bounds``: the radial part ``(s - s') R (x - c)`` is taken off every
    accepted displacement, which leaves the rotation and translation of the fit unchanged
    and its scale ``s'``. Matches keep
    ``displacement``, ``valid``, ``similarity``.
    """

    def __init__(self, inner, kappa: float = 2.5, *, floor_mm: float = 0.0,
                 masses: np.ndarray | None = None, start: np.ndarray | None = None,
                 scale_bounds: tuple[float, float] | None = None, guard=None,
                 leash_mm: float | np.ndarray = 0.0, reject=None,
                 groups: np.ndarray | None = None, adjacency=None,
                 fill_iterations: int = 0) -> None:
        self.inner = inner
        self.adjacency = adjacency
        self.fill_iterations = int(fill_iterations)
        self.groups = None if groups is None else np.asarray(groups, np.int64)
        self.reject = reject
        self.leash_mm = np.asarray(leash_mm, float)
        self.kappa = float(kappa)
        self.floor_mm = float(floor_mm)
        self.masses = None if masses is None else np.asarray(masses, float)
        self.start = None if start is None else np.asarray(start, float)
        self.scale_bounds = scale_bounds
        self.guard = guard

    def __call__(self, positions: np.ndarray, progress: float = 0.0):
        from .correspond.image import ImageMatches

        m = self.inner(positions, progress)
        disp = np.asarray(m.displacement, float)
        length = np.linalg.norm(disp, axis=1)
        ok = m.valid.copy()
        if self.kappa > 0 and ok.sum() > 2 and (self.reject is None or self.reject(progress)):
            limit = gate_limits(length[ok], self.kappa, self.floor_mm,
                                None if self.groups is None else self.groups[ok])
            keep = np.zeros(len(ok), bool)
            keep[ok] = length[ok] <= limit + 1e-9
            ok &= keep
        if np.any(self.leash_mm > 0) and self.start is not None:
            goal = np.asarray(positions, float) + disp
            ok &= np.linalg.norm(goal - self.start, axis=1) <= self.leash_mm
        disp = np.where(ok[:, None], disp, 0.0)
        if (self.scale_bounds is not None and self.guard is not None and self.guard(progress)
                and ok.sum() > 3):
            disp = self._guard_scale(np.asarray(positions, float), disp, ok)
        if self.adjacency is not None and self.fill_iterations > 0:
            disp = fill_unmatched(disp, ok, self.adjacency, self.fill_iterations)
        return ImageMatches(disp, ok, np.asarray(m.similarity))

    def _guard_scale(self, x: np.ndarray, disp: np.ndarray, ok: np.ndarray) -> np.ndarray:
        from .geometry.rigid import kabsch

        w = (np.ones(len(x)) if self.masses is None else self.masses) * ok
        S = kabsch(x, x + disp, w, scale=True)
        s = float(np.cbrt(np.linalg.det(S[:3, :3])))
        s_now = 1.0
        if self.start is not None:
            A = kabsch(self.start, x, self.masses, scale=True)
            s_now = float(np.cbrt(np.linalg.det(A[:3, :3])))
        lo, hi = self.scale_bounds
        s_new = float(np.clip(s * s_now, lo, hi) / s_now)
        if abs(s_new - s) < 1e-12 or s <= 0:
            return disp
        R = S[:3, :3] / s
        c = (w[:, None] * x).sum(0) / w.sum()
        return disp - np.where(ok[:, None], (s - s_new) * (x - c) @ R.T, 0.0)


def _band_stats(reference, target) -> dict | None:
    """How much of the feature volumes the band features computed (None: not bricked)."""
    out = {}
    for name, feat in (("reference", reference), ("target", target)):
        b = getattr(feat, "bricks", None)
        if b is None:
            return None
        out[name] = {"bricks_computed": b.n_computed, "bricks": b.n_bricks,
                     "voxels_computed": b.n_computed * b.pool.shape[1] ** 3,
                     "compute_s": round(b.compute_s, 3)}
    return out


def _bone_scores(features, reference_features: np.ndarray, positions: np.ndarray,
                 faces: np.ndarray, vertex_bone: np.ndarray, n_bones: int) -> np.ndarray:
    """Mean image similarity (n_bones,) of each bone's vertices where they are (offset 0)."""
    from .geometry.mesh import vertex_normals

    n = vertex_normals(positions, faces)
    sim = features.search(positions, n, reference_features, range_mm=0.0, n_samples=1,
                          threshold=-np.inf, refine=False).similarity
    sim = np.where(np.isfinite(sim), sim, 0.0)
    return np.array([sim[vertex_bone == b].mean() for b in range(n_bones)])


# ---------------------------------------------------------------------------- segment


def segment(template: Template, reference_image: Volume | str | Path,
            target_image: Volume | str | Path, *, reference_positions: np.ndarray | None = None,
            feature: str | None = None, config: str | Path | Mapping | None = None,
            ground_truth: Volume | str | Path | None = None,
            truth_ids: Mapping[int, str] | None = None,
            initial_transform: np.ndarray | str | None = None,
            progress: bool = False) -> SegmentationResult:
    """Register ``template`` into ``target_image`` with image correspondences.

    Parameters
    ----------
    template : the model (mm); its rest positions sit in ``reference_image`` unless
        ``reference_positions`` (N, 3) LPS mm are given.
    reference_image, target_image : :class:`Volume` or image paths (LPS mm).
    feature : one of :data:`FEATURES` (overrides ``[segment] feature``).
    config : TOML path or dict: registration sections plus ``[segment]``.
    ground_truth : optional label volume on the target grid; ``truth_ids`` maps its label
        ids to bone names (default ``b + 1 -> bone b``, the phantoms' convention).
    initial_transform : 4x4 similarity of the template into the target (mm), or
        ``"threshold"`` (:func:`threshold_start`), or None (``[segment] start``).
    """
    from .correspond.image import ImageCorrespondences, TwoWayEdgeCorrespondences
    from .geometry.mesh import vertex_adjacency, vertex_normals
    from .geometry.rigid import apply
    from .registration import register
    from .registration.target import bone_scale

    times: dict[str, float] = {}
    t_all = time.perf_counter()
    if not isinstance(template, Template):
        raise TemplateError(f"segment needs a Template, got {type(template).__name__}")
    template.validate()
    cfg, opts = image_config(config, template)
    if feature is not None:
        if feature not in FEATURES:
            raise TemplateError(f"unknown feature {feature!r}; use one of "
                                f"{', '.join(map(repr, FEATURES))}")
        opts["feature"] = feature
    ref_img = _volume(reference_image, "reference image")
    tgt_img = _volume(target_image, "target image")
    ref_pos = template.rest if reference_positions is None else reference_positions
    ref_pos = np.asarray(ref_pos, dtype=float)
    if ref_pos.shape != template.rest.shape:
        raise TemplateError(f"reference_positions must have shape {template.rest.shape} (one "
                            f"row per template vertex), got {ref_pos.shape}")
    truth = ids = None
    truth_resampled = False
    if ground_truth is not None:  # checked before the (long) registration
        truth = _volume(ground_truth, "ground truth")
        ids = ({b + 1: name for b, name in enumerate(template.bone_names)} if truth_ids is None
               else {int(k): str(v) for k, v in truth_ids.items()})
        unknown = [n for n in ids.values() if n not in template.bone_names]
        if unknown:
            raise TemplateError(f"truth ids name bones the template lacks: {unknown[:3]}; "
                                f"the template's bones: {', '.join(template.bone_names[:6])}")
        if not _same_grid(tgt_img, truth):  # compare in physical space: onto the target grid
            truth = resample_labels(truth, tgt_img)
            truth_resampled = True
        present = set(np.unique(np.asarray(truth.data)).tolist())
        for label, name in ids.items():
            if label not in present:
                raise ImageError(f"ground truth: label {label} (bone {name!r}) is empty"
                                 + (" on the target grid (resampled in physical space: do "
                                    "the label map and the image overlap?)"
                                    if truth_resampled else "")
                                 + "; check the label ids (--truth-ids) or drop that bone")
    min_inside = float(opts["min_inside"])
    _check_inside(ref_pos, ref_img, "reference image", min_inside)

    # start (before the features: the target's features are made around it)
    t0 = time.perf_counter()
    start_warnings: list[str] = []
    if isinstance(initial_transform, str) or (initial_transform is None
                                              and opts["start"] == "threshold"):
        mode = initial_transform or opts["start"]
        if mode != "threshold":
            raise TemplateError(f"initial_transform {mode!r} unknown; use a 4x4 matrix or "
                                "'threshold'")
        if opts["start_threshold"] is None:
            raise TemplateError("start = 'threshold' needs [segment] start_threshold (the "
                                "target's bone intensity level, e.g. 200 for CT in HU)")
        T0, start_warnings = threshold_start(template, tgt_img, float(opts["start_threshold"]),
                                             scale=bool(opts["start_scale"]))
    elif initial_transform is None:
        T0 = np.eye(4)
    else:
        T0 = np.asarray(initial_transform, dtype=float)
        if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
            raise TemplateError("initial_transform must be a finite 4x4 matrix (mm)")
    times["start_s"] = time.perf_counter() - t0
    start = apply(T0, template.rest)
    _check_inside(start, tgt_img, "target image", min_inside)

    # features: kernels at least two voxels wide, only in a box around the template,
    # intensities CT-absolute or MRI-normalised around the bone edge, ranges from the band
    t0, c0 = time.perf_counter(), time.process_time()
    mode_ref = intensity_mode(ref_img, opts["intensity"])
    mode_tgt = intensity_mode(tgt_img, opts["intensity"])
    if mode_ref != mode_tgt:
        raise ImageError(f"the reference image looks like {mode_ref.upper()} and the target "
                         f"like {mode_tgt.upper()}; set [segment] intensity to compare them")
    band = float(opts["band_mm"])
    carry = (learnt_features_carry(ref_img, tgt_img, reference_positions=ref_pos,
                                   start=start, faces=template.faces, band_mm=band,
                                   contrast_ratio=float(opts["carry_contrast_ratio"]),
                                   mode=mode_tgt)
             if opts["feature"] == "auto" else {"carries": None, "why": "feature given"})
    opts["feature"] = choose_feature(opts["feature"], mode_tgt, bool(carry["carries"]))
    edges = opts["feature"] == "edges"  # read in the target alone: its voxel sets the scale
    if edges and not opts["initial_scale_given"]:
        cfg["initial"]["scale"] = True  # goals on the target's own edges: scale is safe
    voxel = float(tgt_img.spacing.max() if edges
                  else max(ref_img.spacing.max(), tgt_img.spacing.max()))
    opts["sigma0_mm"] = max(float(opts["sigma0_mm"]), voxel)
    same = tgt_img is ref_img and np.allclose(T0, np.eye(4))  # one image, one feature box
    margin = (float(opts["range_start_mm"]) + 7.0 * float(opts["sigma0_mm"])
              + 0.5 * float(opts["profile_length_mm"]) + band)
    if edges:  # an intensity model read in the target alone: the reference is not prepared
        tgt_n = crop_volume(tgt_img, start, margin) if opts["crop"] else tgt_img
        how_ref, how_tgt = {"intensity": "not read (edges)"}, {"intensity": mode_tgt}
        ref_feat = make_features(tgt_n, opts)
    else:
        box_pts = np.concatenate([ref_pos, start]) if same else ref_pos
        ref_c = crop_volume(ref_img, box_pts, margin) if opts["crop"] else ref_img
        tgt_c = ((ref_c if same else crop_volume(tgt_img, start, margin)) if opts["crop"]
                 else tgt_img)
        ref_n, how_ref = normalise_intensity(ref_c, mode_ref, ref_pos, template.faces, band)
        tgt_n, how_tgt = (ref_n, how_ref) if same else normalise_intensity(
            tgt_c, mode_tgt, start, template.faces, band)
        ref_feat = make_features(ref_n, opts)
    normals = vertex_normals(ref_pos, template.faces)
    if hasattr(ref_feat, "learn_ranges"):
        ref_feat.learn_ranges(ref_pos, normals, band)
    reference_features = ref_feat.reference(ref_pos, normals)
    ranges = getattr(ref_feat, "ranges", None)
    tgt_feat = ref_feat if same or edges else make_features(tgt_n, opts, ranges)
    levels = cfg["levels"]
    if opts["range_mode"] == "levels":
        range_fn = LevelRange(level_ranges(levels, bone_scale(template), voxel, opts))
    else:
        range_fn = None
    if hasattr(tgt_feat, "prepare"):  # the band the first level's search reads
        first = range_fn(0.0) if range_fn is not None else float(opts["range_start_mm"])
        tgt_feat.prepare(start, vertex_normals(start, template.faces), first,
                         int(opts["n_samples"]))
    times["features_s"] = time.perf_counter() - t0
    times["features_cpu_s"] = time.process_time() - c0

    corr = ImageCorrespondences(tgt_feat, reference_features, template.faces,
                                range_start_mm=float(opts["range_start_mm"]),
                                range_end_mm=float(opts["range_end_mm"]),
                                n_samples=int(opts["n_samples"]),
                                threshold=float(opts["threshold"]), range_fn=range_fn,
                                refine=bool(opts["refine"]))
    n_lv = len(levels)
    leash = float(opts["range_start_mm"]) if opts["leash_mm"] < 0 else float(opts["leash_mm"])
    leash_mm = leash_radii(start, template.vertex_bone, template.n_bones, leash,
                           float(opts["leash_relative"]))
    backward = float(opts["edge_blend"]) >= 0
    if edges and (opts["edge_closest"] or backward):
        corr = TwoWayEdgeCorrespondences(
            corr, *edge_points_near(tgt_n, float(opts["edge_level_hu"]), start,
                                    template.faces, float(leash_mm.max())),
            closest=bool(opts["edge_closest"]),
            beta=float(opts["edge_blend"]) if backward else None,
            normal_min=float(opts["edge_normal_min"]))
    skeleton_levels = {i for i, spec in enumerate(levels) if spec.get("kind") == "skeleton"}
    gated = {i for i, spec in enumerate(levels)
             if opts["kappa_levels"] == "all" or spec.get("kind") != "clusters"}
    corr = RobustCorrespondences(
        corr, float(opts["kappa"]), floor_mm=voxel, masses=template.vertex_masses(),
        start=start, scale_bounds=(float(opts["scale_min"]), float(opts["scale_max"])),
        guard=lambda p: level_of(p, n_lv) in skeleton_levels,
        leash_mm=leash_mm,
        reject=lambda p: level_of(p, n_lv) in gated,
        groups=template.vertex_bone if opts["gate_per_bone"] else None,
        adjacency=vertex_adjacency(template.faces, template.n_vertices),
        fill_iterations=(int(opts["fill_unmatched"])
                         if voxel <= float(opts["fill_max_voxel_mm"]) else 0))
    t0 = time.perf_counter()
    reg = register(template, None, cfg, correspondences=corr, initial_transform=T0,
                   progress=progress)
    times["registration_s"] = time.perf_counter() - t0
    start_scores = _bone_scores(tgt_feat, reference_features, start, template.faces,
                                template.vertex_bone, template.n_bones)
    final_scores = _bone_scores(tgt_feat, reference_features, reg.template.rest,
                                template.faces, template.vertex_bone, template.n_bones)
    size_ratio = np.array([_bone_size(reg.template.rest[template.vertex_bone == b])
                           / _bone_size(start[template.vertex_bone == b])
                           for b in range(template.n_bones)])
    valid_last = reg.history[-1]["valid_share"] if reg.history else 0.0
    moved = np.array([np.linalg.norm(reg.template.rest[template.vertex_bone == b].mean(0)
                                     - start[template.vertex_bone == b].mean(0))
                      for b in range(template.n_bones)])

    t0 = time.perf_counter()
    result_t = reg.template
    labels = rasterize_labels(result_t.rest, result_t.faces, result_t.vertex_bone, tgt_img)
    meshes = {name: result_t.bone_mesh(b) for b, name in enumerate(result_t.bone_names)}
    times["labels_s"] = time.perf_counter() - t0
    truth_meshes = truth_b = extra = None
    d_start = d_final = None
    if truth is not None:  # the truth also rates the result against its start
        from .metrics import per_bone_surface_metrics

        t0 = time.perf_counter()
        extra, truth_meshes, truth_b = evaluate(result_t, result_t.rest, labels, truth, ids)
        start_rows = {r["bone"]: r["mean"] for r in
                      per_bone_surface_metrics(start, template, truth_meshes)}
        for row in extra["bones"]:
            row["start_mean"] = start_rows.get(row["bone"], float("nan"))
        final_rows = {r["bone"]: r["mean"] for r in extra["bones"]}
        d_start = np.array([start_rows.get(n, np.nan) for n in template.bone_names])
        d_final = np.array([final_rows.get(n, np.nan) for n in template.bone_names])
        times["metrics_s"] = time.perf_counter() - t0
    checks = image_bone_checks(start_scores, final_scores, size_ratio, valid_last,
                               moved_mm=moved, trusted_mm=leash if leash > 0 else np.inf,
                               start_truth_mm=d_start, final_truth_mm=d_final)
    bone_verdicts = [c[0] for c in checks]
    corr_ms = [h["correspondences_ms"] for h in reg.history]
    metrics: dict = {
        "feature": opts["feature"], "feature_choice": carry,
        "image_schedule": opts["image_schedule"],
        "n_vertices": template.n_vertices,
        "n_bones": template.n_bones, "iterations": len(reg.history),
        "correspondences_ms_median": float(np.median(corr_ms)) if corr_ms else float("nan"),
        "final_valid_share": reg.history[-1]["valid_share"] if reg.history else float("nan"),
        "initial_transform": T0.tolist(),
        "target_shape": list(tgt_img.shape), "target_spacing_mm": tgt_img.spacing.tolist(),
        "feature_box_shape": list(tgt_n.shape), "sigma0_mm": float(opts["sigma0_mm"]),
        "feature_band": _band_stats(ref_feat, tgt_feat),
        "intensity": {"reference": how_ref, "target": how_tgt},
        "search_ranges_mm": (range_fn.ranges if range_fn is not None else None),
        "fill_unmatched_sweeps": corr.fill_iterations,
        "edge_points": (len(corr.inner.points) if isinstance(corr.inner,
                                                            TwoWayEdgeCorrespondences)
                        else 0),
        "verdicts": dict(zip(template.bone_names, bone_verdicts, strict=True)),
        "verdict_reasons": {n: c[1] for n, c in zip(template.bone_names, checks, strict=True)
                            if c[0] != "ok"},
        "verdict": ("failed" if "failed" in bone_verdicts or start_warnings else
                    "suspect" if "suspect" in bone_verdicts else "ok"),
        "start_warnings": start_warnings,
        "similarity_start": start_scores.tolist(), "similarity_final": final_scores.tolist(),
        "size_ratio": size_ratio.tolist(),
    }
    if extra is not None:
        metrics.update(extra)
        metrics["truth_resampled"] = truth_resampled
    times["total_s"] = time.perf_counter() - t_all
    metrics["timings_s"] = dict(times)
    return SegmentationResult(
        registration=reg, labels=labels, meshes=meshes, metrics=metrics,
        start_positions=start, reference_positions=ref_pos, target_image=tgt_img,
        truth_meshes=truth_meshes, truth_labels=truth_b, options=opts, timings=times)


# ---------------------------------------------------------------------------- writing


def _contours(ax, mask2d: np.ndarray, extent, colour, style="-") -> None:
    if mask2d.any() and not mask2d.all():
        ax.contour(mask2d.T.astype(float), levels=[0.5], colors=[colour], linewidths=0.8,
                   linestyles=style, extent=extent, origin="lower")


def render_overlay(image: Volume, labels: Volume, path: str | Path, *,
                   truth: Volume | None = None, title: str | None = None) -> Path:
    """Three orthogonal slices (through the labels' centre) with label contours (PNG).

    Result contours in colour (one per bone), truth contours dashed white.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lab = np.asarray(labels.data)
    idx = np.argwhere(lab > 0)
    centre = (idx.mean(0).round().astype(int) if len(idx)
              else np.array(image.shape) // 2)
    sp = image.spacing
    n_bones = int(lab.max())
    cmap = plt.get_cmap("tab10")
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.6), dpi=100)
    names = ("i-j (axial-like)", "i-k", "j-k")
    for ax, axis, name in zip(axes, (2, 1, 0), names, strict=True):
        sl = [slice(None)] * 3
        sl[axis] = int(centre[axis])
        img2d = np.asarray(image.data)[tuple(sl)].astype(float)
        l2d = lab[tuple(sl)]
        t2d = None if truth is None else np.asarray(truth.data)[tuple(sl)]
        axes_kept = [a for a in range(3) if a != axis]
        extent = (0, img2d.shape[0] * sp[axes_kept[0]], 0, img2d.shape[1] * sp[axes_kept[1]])
        lo, hi = np.percentile(img2d, [1, 99])
        ax.imshow(img2d.T, cmap="gray", origin="lower", extent=extent, vmin=lo, vmax=hi)
        for b in range(1, n_bones + 1):
            _contours(ax, l2d == b, extent, cmap((b - 1) % 10))
            if t2d is not None:
                _contours(ax, t2d == b, extent, "white", "--")
        ax.set_title(f"{name}, slice {int(centre[axis])}", fontsize=9)
        ax.set_xlabel("mm")
    fig.suptitle(title or "segmentation (colour) vs truth (dashed white)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path



def label_table(template: Template) -> dict:
    """The label map's names: ``{"labels": [{"value": b + 1, "name", "color" (RGB 0-255)}],
    ...}``, the shape of 3D Slicer's segmentation / color-table conventions."""
    import matplotlib

    cmap = matplotlib.colormaps["tab20"]
    rows = []
    for b, name in enumerate(template.bone_names):
        rgb = [int(round(255 * c)) for c in cmap(b % 20)[:3]]
        rows.append({"value": b + 1, "name": name, "color": rgb})
    return {"labels": rows, "background": 0, "frame": "image grid (LPS mm affine)"}


def write_slicer_color_table(table: dict, path: str | Path) -> Path:
    """3D Slicer's color-table text (``.ctbl``): ``value name R G B A`` per line."""
    lines = ["# Color table file (3D Slicer); skelmorph segment labels", "0 background 0 0 0 0"]
    for row in table["labels"]:
        r, g, b = row["color"]
        lines.append(f"{row['value']} {row['name'].replace(' ', '_')} {r} {g} {b} 255")
    path = Path(path)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_segmentation(result: SegmentationResult, out_dir: str | Path, *,
                       pictures: bool = True, mesh_frame: str = "lps") -> Path:
    """Write ``out_dir`` atomically: ``model/`` (native), the label map on the target grid
    (``labels.nii.gz`` and ``labels.nrrd``, ``b + 1`` in bone ``b``) with its names
    (``labels.json``, :func:`label_table`; ``labels.ctbl``, a 3D Slicer color table),
    ``meshes/`` (one PLY per bone in the image's physical frame: LPS mm, or RAS with
    ``mesh_frame="ras"``), ``metrics.json``, and pictures (``registration.png``,
    ``convergence.png``, ``overlay.png``). Returns ``out_dir``."""
    if mesh_frame not in ("lps", "ras"):
        raise ImageError(f"unknown mesh frame {mesh_frame!r}; use 'lps' or 'ras'")
    from .formats.images import save_image
    from .formats.meshes import save_mesh
    from .formats.native import save_native
    from .fsutil import atomic_directory, to_jsonable
    from .metrics import surface_distances

    out_dir = Path(out_dir)
    with atomic_directory(out_dir, marker="metrics.json") as tmp:
        save_native(result.template, tmp / "model")
        save_image(result.labels, tmp / "labels.nii.gz")
        save_image(result.labels, tmp / "labels.nrrd")
        table = label_table(result.template)
        (tmp / "labels.json").write_text(json.dumps(table, indent=1), encoding="utf-8")
        write_slicer_color_table(table, tmp / "labels.ctbl")
        (tmp / "meshes").mkdir()
        flip = np.array([-1.0, -1.0, 1.0]) if mesh_frame == "ras" else np.ones(3)
        for b, (name, (v, f)) in enumerate(result.meshes.items()):
            safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in name)
            # x, y sign flips keep the orientation (det +1): faces stay as they are
            save_mesh(tmp / "meshes" / f"{b:03d}_{safe}.ply", v * flip, f)
        if pictures:
            t = result.template
            if result.truth_meshes:
                names = list(result.truth_meshes)
                sizes = [len(result.truth_meshes[n][0]) for n in names]
                tv = np.concatenate([result.truth_meshes[n][0] for n in names])
                starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
                tf = np.concatenate([result.truth_meshes[n][1] + s
                                     for n, s in zip(names, starts, strict=True)])
                err = surface_distances(t.rest, tv, tf)
                label = "distance to the truth surface"
            else:
                tv, tf = t.rest, t.faces
                err = np.linalg.norm(t.rest - result.start_positions, axis=1)
                label = "displacement from the start (no truth given)"
            from .results.figures import plot_convergence, render_registration

            render_registration(result.start_positions, t.rest, t.faces, tv, tf, err,
                                tmp / "registration.png", title=f"segmentation: {label}")
            if result.registration.history:
                plot_convergence(result.registration.history, tmp / "convergence.png")
            render_overlay(result.target_image, result.labels, tmp / "overlay.png",
                           truth=result.truth_labels)
        result.metrics["mesh_frame"] = mesh_frame.upper()
        text = json.dumps(to_jsonable(result.metrics), indent=1)
        (tmp / "metrics.json").write_text(text, encoding="utf-8")
    return out_dir
