"""CT and MRI phantoms simulated from real bone meshes, with exact ground truth.

Each bone mesh (closed, mm, LPS world) is rasterised on an axis-aligned grid
(:func:`skelmorph.formats.images.rasterize_labels`); tissue classes come from two Euclidean
distance transforms (in mm, anisotropic voxels honoured):

* **cortical** bone: voxels of bone ``b`` within ``cortical_mm`` of ``b``'s boundary voxels
  (a voxel whose 6-neighbours carry another label), so touching bones keep their shells;
* **trabecular** bone / marrow: the rest of each bone;
* **soft tissue**: non-bone voxels within ``soft_tissue_mm`` of any bone;
* **air** / background: everything else.

The class image is mapped to intensities, blurred by a Gaussian of ``blur_mm`` (the
partial-volume effect of the scanner's point-spread function, per axis in mm) and noised:
Gaussian noise for CT (HU), Rician noise for MRI (magnitude of a complex signal with
Gaussian noise on both channels). Labels are ``b + 1`` for bone ``b`` (0 = background).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import ndimage

from ..formats.images import ImageError, Volume, rasterize_labels

AIR, SOFT, TRABECULAR, CORTICAL = 0, 1, 2, 3


def _grid(bones: Sequence[tuple[np.ndarray, np.ndarray]], spacing, margin_mm: float) -> Volume:
    spacing = np.broadcast_to(np.asarray(spacing, dtype=float), (3,)).copy()
    if np.any(~np.isfinite(spacing)) or np.any(spacing <= 0):
        raise ImageError(f"phantom spacing must be 3 positive voxel sizes in mm, got {spacing}")
    points = np.concatenate([np.asarray(v, dtype=float).reshape(-1, 3) for v, _ in bones])
    lo = points.min(0) - margin_mm
    hi = points.max(0) + margin_mm
    shape = np.ceil((hi - lo) / spacing).astype(int) + 1
    if np.prod(shape.astype(float)) > 4e8:
        raise ImageError(f"phantom grid {shape.tolist()} is too large; use coarser spacing "
                         "or fewer bones")
    affine = np.eye(4)
    affine[:3, :3] = np.diag(spacing)
    affine[:3, 3] = lo
    return Volume(np.zeros(tuple(shape), dtype=np.uint8), affine)


def phantom_tissues(bones: Sequence[tuple[np.ndarray, np.ndarray]], *, spacing=(1.0, 1.0, 1.0),
                    margin_mm: float = 10.0, cortical_mm: float = 1.5,
                    soft_tissue_mm: float = 8.0) -> tuple[Volume, Volume]:
    """(tissue classes, labels) on a grid covering the bones plus ``margin_mm``.

    Classes: 0 air, 1 soft tissue, 2 trabecular bone / marrow, 3 cortical bone (uint8).
    """
    if len(bones) == 0:
        raise ImageError("phantom needs at least one bone mesh (vertices, faces)")
    grid = _grid(bones, spacing, margin_mm)
    sizes = [len(np.asarray(v).reshape(-1, 3)) for v, _ in bones]
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    vertices = np.concatenate([np.asarray(v, dtype=float).reshape(-1, 3) for v, _ in bones])
    faces = np.concatenate([np.asarray(f, dtype=np.int64) + s for (_, f), s in
                            zip(bones, starts, strict=True)])
    vertex_bone = np.repeat(np.arange(len(bones)), sizes)
    labels = rasterize_labels(vertices, faces, vertex_bone, grid)
    lab = labels.data.astype(np.int32)
    bone = lab > 0
    boxes = ndimage.find_objects(lab, max_label=len(bones))
    for b, box in enumerate(boxes):
        if box is None:
            raise ImageError(f"bone {b} covers no voxel at spacing {grid.spacing.tolist()} mm; "
                             "use finer spacing or check that the mesh is closed")
    boundary = np.zeros_like(bone)
    padded = np.pad(lab, 1, mode="edge")
    core = padded[1:-1, 1:-1, 1:-1]
    for axis in range(3):
        for step in (-1, 1):
            neighbour = np.roll(padded, step, axis=axis)[1:-1, 1:-1, 1:-1]
            boundary |= bone & (neighbour != core)
    sampling = grid.spacing
    classes = np.full(grid.shape, AIR, dtype=np.uint8)
    classes[bone] = TRABECULAR
    # distance transforms per bone, on crops: bone b lies in its box, and no voxel outside
    # the box grown by soft_tissue_mm is within soft_tissue_mm of bone b
    grow = np.ceil(soft_tissue_mm / sampling).astype(int) + 1
    for b, box in enumerate(boxes):
        wide = tuple(slice(max(0, s.start - g), min(n, s.stop + g))
                     for s, g, n in zip(box, grow, grid.shape, strict=True))
        near = ndimage.distance_transform_edt(lab[wide] != b + 1, sampling=sampling)
        classes[wide][(~bone[wide]) & (near <= soft_tissue_mm)] = SOFT
        own = lab[box] == b + 1
        depth = ndimage.distance_transform_edt(~(boundary[box] & own), sampling=sampling)
        classes[box][own & (depth < cortical_mm)] = CORTICAL
    return grid.like(classes), labels


def _finish(classes: Volume, values: Sequence[float], blur_mm: float) -> np.ndarray:
    image = np.asarray(values, dtype=np.float32)[classes.data]
    if blur_mm > 0:
        image = ndimage.gaussian_filter(image, blur_mm / classes.spacing, mode="nearest")
    return image


def ct_phantom(bones: Sequence[tuple[np.ndarray, np.ndarray]], *, spacing=(1.0, 1.0, 1.0),
               margin_mm: float = 10.0, cortical_mm: float = 1.5, hu_cortical: float = 1200.0,
               hu_trabecular: float = 300.0, hu_soft: float = 40.0, hu_air: float = -1000.0,
               soft_tissue_mm: float = 8.0, blur_mm: float = 0.5, noise_hu: float = 20.0,
               seed: int = 0) -> tuple[Volume, Volume]:
    """A CT-like volume (HU, float32) and its label volume (``b + 1`` in bone ``b``).

    ``bones``: closed meshes ``(vertices (V, 3) mm LPS, faces (F, 3))``. ``spacing`` (mm,
    scalar or per axis); the grid is axis-aligned, covering the bones plus ``margin_mm``.
    """
    classes, labels = phantom_tissues(bones, spacing=spacing, margin_mm=margin_mm,
                                      cortical_mm=cortical_mm, soft_tissue_mm=soft_tissue_mm)
    image = _finish(classes, (hu_air, hu_soft, hu_trabecular, hu_cortical), blur_mm)
    if noise_hu > 0:
        rng = np.random.default_rng(seed)
        image += rng.normal(0.0, noise_hu, image.shape).astype(np.float32)
    return classes.like(image), labels


def mri_phantom(bones: Sequence[tuple[np.ndarray, np.ndarray]], *, spacing=(0.5, 0.5, 1.0),
                margin_mm: float = 10.0, cortical_mm: float = 1.5, i_cortical: float = 30.0,
                i_marrow: float = 700.0, i_soft: float = 350.0, i_background: float = 0.0,
                soft_tissue_mm: float = 8.0, blur_mm: float = 0.5, noise: float = 20.0,
                seed: int = 0) -> tuple[Volume, Volume]:
    """A T1-weighted-MRI-like volume (float32, arbitrary units) and its label volume.

    Cortical bone is dark (no signal), fatty marrow bright, soft tissue mid-grey,
    background dark; Rician noise of scale ``noise`` (so the background is not zero-mean).
    Anisotropic voxels such as ``(0.3, 0.3, 1.0)`` mm are supported.
    """
    classes, labels = phantom_tissues(bones, spacing=spacing, margin_mm=margin_mm,
                                      cortical_mm=cortical_mm, soft_tissue_mm=soft_tissue_mm)
    image = _finish(classes, (i_background, i_soft, i_marrow, i_cortical), blur_mm)
    if noise > 0:
        rng = np.random.default_rng(seed)
        real = image + rng.normal(0.0, noise, image.shape).astype(np.float32)
        imag = rng.normal(0.0, noise, image.shape).astype(np.float32)
        image = np.sqrt(real * real + imag * imag)
    return classes.like(image), labels
