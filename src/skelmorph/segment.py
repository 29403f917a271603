"""Segment bones in a CT / MRI image by registering a template with image correspondences.

``segment(template, reference_image, target_image)`` (method.md section 6, paper section
3.2): the template is registered in a *reference* image (its rest positions, or
``reference_positions``, in that image's physical LPS mm); at each vertex ``i`` the
reference image gives a feature vector ``a_i`` (histogram moments in three balls, or an
intensity profile along the normal). In the *target* image the registration schedule
(:func:`skelmorph.registration.register`) then moves every vertex along its normal to the
candidate whose features best match ``a_i`` (search range shrinking from
``range_start_mm`` to ``range_end_mm``), and the deformation model (shape matching,
constrained pose) regularises those goals. Output: the subject-specific model, a label
volume on the target grid (label ``b + 1`` inside bone ``b``), bone meshes, and, given a
ground-truth label volume, Dice per bone and surface distances.

Schedule for images (:data:`IMAGE_LEVELS`, **(choice)**): a whole-skeleton similarity level
(fixes residual global scale / placement of the start), one rigid transform per bone (with
the constrained pose), then shape matching on clusters of 0.6, 0.35, 0.2, 0.12, 0.07 x bone
scale, 30 iterations at most per level (the image matches are noisy, so levels rarely reach
the 0.02 mm tolerance; the two finest levels took the lower-limb CT phantom from 1.60 to
1.46 mm mean surface distance). The
start is the identity (both images in one physical frame), a given 4x4 similarity, or
``"threshold"``: the template is similarity-aligned
(:func:`skelmorph.registration.align.align_skeleton`) onto the target image's own
iso-surface at ``start_threshold`` (marching cubes of the image itself, no ground
truth), for subjects scanned in different frames. The surface inertia alignment of
``[initial] method`` is never run on the template itself.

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
)
from .model import Template, TemplateError

#: Options of the ``[segment]`` configuration section.
SEGMENT_DEFAULTS: dict[str, Any] = {
    "feature": "moments",         # "moments" (paper) or "profiles" (SOFA's NCC profiles)
    "sigma0_mm": 1.0,             # histogram moments: ball radii (1, 2.5, 4.5) * sigma0
    "moments_method": "fft",      # exact balls by FFT, or "gaussian" (separable approx.)
    "profile_samples": 11,        # profiles: samples along the normal
    "profile_length_mm": 10.0,    # profiles: length along the normal
    "profile_sigma_mm": 0.0,      # profiles: Gaussian pre-smoothing of the image
    "range_start_mm": 20.0,       # search half-range at the start of the schedule
    "range_end_mm": 2.5,          # ... and at its end (paper: 20 -> 5 mm; 2.5 measured better)
    "n_samples": 20,              # candidates along each normal
    "threshold": 0.2,             # minimal similarity of an accepted candidate
    "kappa": 0.0,                 # > 0: reject displacements longer than mean + kappa * std
    "start": "identity",          # "identity" or "threshold" (see module docstring)
    "start_threshold": None,      # iso-level of the target image for start = "threshold"
    "start_scale": True,          # the threshold start may scale the template
    "min_inside": 0.5,            # refuse a template with less than this share in the image
}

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


def image_config(config: str | Path | Mapping | None = None) -> tuple[dict, dict]:
    """(registration configuration, segment options) from a TOML path, a dict or None.

    The image defaults (levels :data:`IMAGE_LEVELS`, ``max_iterations = 30``) are laid over
    the registration's, then the user's sections; ``[segment]`` goes to the segment options.
    Every key and type is checked by the registration's one validator
    (:mod:`skelmorph.registration.config`) before any work starts.
    """
    from .registration.config import check_section, load_config, read_config

    user = read_config(config)
    seg = check_section(SEGMENT_DEFAULTS, user.pop("segment", {}), "segment")
    if seg["feature"] not in ("moments", "profiles"):
        raise TemplateError(f"unknown feature {seg['feature']!r}; use 'moments' or 'profiles'")
    if seg["start"] not in ("identity", "threshold"):
        raise TemplateError(f"unknown start {seg['start']!r}; use 'identity' or 'threshold'")
    base = {"levels": copy.deepcopy(IMAGE_LEVELS), "schedule": {"max_iterations": 30}}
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


def threshold_start(positions: np.ndarray, faces: np.ndarray, image: Volume, level: float, *,
                    scale: bool = True) -> np.ndarray:
    """4x4 similarity taking the template (``positions``, mm) onto ``image``'s iso-surface.

    The target's own bone surface: marching cubes of the image at ``level`` (e.g. 200 HU
    for CT), with a 2-voxel stride above 2e5 voxels (a start needs no sub-voxel detail);
    then :func:`skelmorph.registration.align.align_skeleton` (inertia axes + similarity
    ICP). Uses no ground truth.
    """
    from .registration.align import align_skeleton

    step = 2 if np.prod(image.shape) > 2e5 else 1
    tv, tf = isosurface(image, level, step=step)
    return align_skeleton(np.asarray(positions, float), np.asarray(faces, np.int64), tv, tf,
                          scale=scale).matrix


def make_features(image: Volume, options: Mapping, ranges: np.ndarray | None = None):
    """The feature object of ``options['feature']`` on ``image`` (see :data:`SEGMENT_DEFAULTS`)."""
    from .correspond.image import HistogramMomentFeatures, IntensityProfileFeatures

    if options["feature"] == "moments":
        return HistogramMomentFeatures(image, float(options["sigma0_mm"]),
                                       method=options["moments_method"], ranges=ranges)
    return IntensityProfileFeatures(image, int(options["profile_samples"]),
                                    float(options["profile_length_mm"]),
                                    sigma_mm=float(options["profile_sigma_mm"]))


def _truth_meshes(truth: Volume, ids: Mapping[int, str]) -> dict[str, tuple]:
    data = np.asarray(truth.data)
    present = set(np.unique(data).tolist())
    for label, name in ids.items():
        if int(label) not in present:
            raise ImageError(f"ground truth: label {int(label)} (bone {name!r}) is empty; "
                             "check the label ids (--truth-ids) or drop that bone")
    return labels_to_meshes(truth, ids)


def _same_grid(a: Volume, b: Volume) -> bool:
    return a.shape == b.shape and np.allclose(a.affine, b.affine, atol=1e-4)


def evaluate(template: Template, positions: np.ndarray, labels: Volume, truth: Volume,
             truth_ids: Mapping[int, str], *, n_samples: int = 5000) -> tuple[dict, dict, Volume]:
    """(metrics, truth meshes, truth labels as ``b + 1``) of a segmentation vs a truth.

    Per bone: Dice of the label volumes (truth resampled onto nothing: both must share the
    target grid), symmetric mean / p95 surface distance (mm) of the registered bone to the
    truth label's marching-cubes surface, mislabelled share.
    """
    from .metrics import per_bone_surface_metrics, summarise

    if not _same_grid(labels, truth):
        raise ImageError(f"ground truth grid {truth.shape} differs from the target image's "
                         f"{labels.shape} (or its affine); give labels on the target grid")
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


class RobustCorrespondences:
    """Wrap a correspondences callable: reject accepted displacements whose length exceeds
    ``mean + kappa * std`` of the accepted lengths (one pass), like the surface pairs'
    rejection (method.md section 6). Matches keep ``displacement``, ``valid``, ``residual``.
    """

    def __init__(self, inner, kappa: float = 2.5) -> None:
        self.inner = inner
        self.kappa = float(kappa)

    def __call__(self, positions: np.ndarray, progress: float = 0.0):
        from .correspond.image import ImageMatches

        m = self.inner(positions, progress)
        length = np.linalg.norm(m.displacement, axis=1)
        ok = m.valid.copy()
        if ok.sum() > 2:
            d = length[ok]
            ok &= length <= d.mean() + self.kappa * d.std() + 1e-9
        return ImageMatches(np.where(ok[:, None], m.displacement, 0.0), ok,
                            np.asarray(m.similarity))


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
    feature : ``"moments"`` or ``"profiles"`` (overrides ``[segment] feature``).
    config : TOML path or dict: registration sections plus ``[segment]``.
    ground_truth : optional label volume on the target grid; ``truth_ids`` maps its label
        ids to bone names (default ``b + 1 -> bone b``, the phantoms' convention).
    initial_transform : 4x4 similarity of the template into the target (mm), or
        ``"threshold"`` (:func:`threshold_start`), or None (``[segment] start``).
    """
    from .correspond.image import ImageCorrespondences
    from .geometry.mesh import vertex_normals
    from .geometry.rigid import apply
    from .registration import register

    times: dict[str, float] = {}
    t_all = time.perf_counter()
    if not isinstance(template, Template):
        raise TemplateError(f"segment needs a Template, got {type(template).__name__}")
    template.validate()
    cfg, opts = image_config(config)
    if feature is not None:
        if feature not in ("moments", "profiles"):
            raise TemplateError(f"unknown feature {feature!r}; use 'moments' or 'profiles'")
        opts["feature"] = feature
    ref_img = _volume(reference_image, "reference image")
    tgt_img = _volume(target_image, "target image")
    ref_pos = template.rest if reference_positions is None else reference_positions
    ref_pos = np.asarray(ref_pos, dtype=float)
    if ref_pos.shape != template.rest.shape:
        raise TemplateError(f"reference_positions must have shape {template.rest.shape} (one "
                            f"row per template vertex), got {ref_pos.shape}")
    truth = ids = None
    if ground_truth is not None:  # checked before the (long) registration
        truth = _volume(ground_truth, "ground truth")
        ids = ({b + 1: name for b, name in enumerate(template.bone_names)} if truth_ids is None
               else {int(k): str(v) for k, v in truth_ids.items()})
        unknown = [n for n in ids.values() if n not in template.bone_names]
        if unknown:
            raise TemplateError(f"truth ids name bones the template lacks: {unknown[:3]}; "
                                f"the template's bones: {', '.join(template.bone_names[:6])}")
        present = set(np.unique(np.asarray(truth.data)).tolist())
        for label, name in ids.items():
            if label not in present:
                raise ImageError(f"ground truth: label {label} (bone {name!r}) is empty; "
                                 "check the label ids (--truth-ids) or drop that bone")
        if not _same_grid(tgt_img, truth):
            raise ImageError(f"ground truth grid {truth.shape} differs from the target "
                             f"image's {tgt_img.shape} (or its affine); give labels on the "
                             "target grid")
    min_inside = float(opts["min_inside"])
    _check_inside(ref_pos, ref_img, "reference image", min_inside)

    # reference features at the template in the reference image
    t0 = time.perf_counter()
    ref_feat = make_features(ref_img, opts)
    normals = vertex_normals(ref_pos, template.faces)
    reference_features = ref_feat.reference(ref_pos, normals)
    ranges = getattr(ref_feat, "ranges", None)
    tgt_feat = ref_feat if tgt_img is ref_img else make_features(tgt_img, opts, ranges)
    times["features_s"] = time.perf_counter() - t0

    # start
    t0 = time.perf_counter()
    if isinstance(initial_transform, str) or (initial_transform is None
                                              and opts["start"] == "threshold"):
        mode = initial_transform or opts["start"]
        if mode != "threshold":
            raise TemplateError(f"initial_transform {mode!r} unknown; use a 4x4 matrix or "
                                "'threshold'")
        if opts["start_threshold"] is None:
            raise TemplateError("start = 'threshold' needs [segment] start_threshold (the "
                                "target's bone intensity level, e.g. 200 for CT in HU)")
        T0 = threshold_start(template.rest, template.faces, tgt_img,
                             float(opts["start_threshold"]), scale=bool(opts["start_scale"]))
    elif initial_transform is None:
        T0 = np.eye(4)
    else:
        T0 = np.asarray(initial_transform, dtype=float)
        if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
            raise TemplateError("initial_transform must be a finite 4x4 matrix (mm)")
    times["start_s"] = time.perf_counter() - t0
    start = apply(T0, template.rest)
    _check_inside(start, tgt_img, "target image", min_inside)

    corr = ImageCorrespondences(tgt_feat, reference_features, template.faces,
                                range_start_mm=float(opts["range_start_mm"]),
                                range_end_mm=float(opts["range_end_mm"]),
                                n_samples=int(opts["n_samples"]),
                                threshold=float(opts["threshold"]))
    if float(opts["kappa"]) > 0:
        corr = RobustCorrespondences(corr, float(opts["kappa"]))
    t0 = time.perf_counter()
    reg = register(template, None, cfg, correspondences=corr, initial_transform=T0,
                   progress=progress)
    times["registration_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    result_t = reg.template
    labels = rasterize_labels(result_t.rest, result_t.faces, result_t.vertex_bone, tgt_img)
    meshes = {name: result_t.bone_mesh(b) for b, name in enumerate(result_t.bone_names)}
    times["labels_s"] = time.perf_counter() - t0
    corr_ms = [h["correspondences_ms"] for h in reg.history]
    metrics: dict = {
        "feature": opts["feature"], "n_vertices": template.n_vertices,
        "n_bones": template.n_bones, "iterations": len(reg.history),
        "correspondences_ms_median": float(np.median(corr_ms)) if corr_ms else float("nan"),
        "final_valid_share": reg.history[-1]["valid_share"] if reg.history else float("nan"),
        "initial_transform": T0.tolist(),
        "target_shape": list(tgt_img.shape), "target_spacing_mm": tgt_img.spacing.tolist(),
    }
    truth_meshes = truth_b = None
    if truth is not None:
        t0 = time.perf_counter()
        extra, truth_meshes, truth_b = evaluate(result_t, result_t.rest, labels, truth, ids)
        metrics.update(extra)
        times["metrics_s"] = time.perf_counter() - t0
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



def write_segmentation(result: SegmentationResult, out_dir: str | Path, *,
                       pictures: bool = True) -> Path:
    """Write ``out_dir`` atomically: ``model/`` (native), ``labels.nii.gz``, ``meshes/``
    (one PLY per bone), ``metrics.json``, and pictures (``registration.png``,
    ``convergence.png``, ``overlay.png``). Returns ``out_dir``."""
    from .formats.images import save_image
    from .formats.meshes import save_mesh
    from .formats.native import save_native
    from .fsutil import atomic_directory, to_jsonable
    from .metrics import surface_distances

    out_dir = Path(out_dir)
    with atomic_directory(out_dir, marker="metrics.json") as tmp:
        save_native(result.template, tmp / "model")
        save_image(result.labels, tmp / "labels.nii.gz")
        (tmp / "meshes").mkdir()
        for b, (name, (v, f)) in enumerate(result.meshes.items()):
            safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in name)
            save_mesh(tmp / "meshes" / f"{b:03d}_{safe}.ply", v, f)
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
        text = json.dumps(to_jsonable(result.metrics), indent=1)
        (tmp / "metrics.json").write_text(text, encoding="utf-8")
    return out_dir
