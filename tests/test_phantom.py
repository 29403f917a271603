"""CT / MRI phantoms from real bone meshes: geometry and contrast match the ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from skelmorph.formats.images import ImageError, labels_to_meshes, signed_volume
from skelmorph.simulate.phantom import (
    CORTICAL,
    SOFT,
    TRABECULAR,
    ct_phantom,
    mri_phantom,
    phantom_tissues,
)


def _bone(lowerlimb: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.load(lowerlimb / "automatic_ICL_MRI_Geometries" / f"{name}.obj")
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)


@pytest.fixture(scope="module")
def patella(lowerlimb: Path):
    return _bone(lowerlimb, "patella_r")


@pytest.fixture(scope="module")
def ct(patella):
    return ct_phantom([patella], spacing=1.0)


def _distances(mesh: tuple[np.ndarray, np.ndarray], bone: tuple[np.ndarray, np.ndarray]):
    """(mesh vertices -> bone surface, bone vertices -> nearest mesh vertex) distances (mm).

    The second is an upper bound of the distance to the mesh surface (a stricter test).
    """
    step = max(1, len(mesh[0]) // 4000)
    there = trimesh.proximity.closest_point(trimesh.Trimesh(*bone, process=False),
                                            mesh[0][::step])[1]
    back = cKDTree(mesh[0]).query(bone[0])[0]
    return there, back


def test_ct_phantom_labels_give_back_the_mesh(patella, ct):
    image, labels = ct
    assert image.shape == labels.shape and np.allclose(image.affine, labels.affine)
    assert np.allclose(image.spacing, 1.0) and image.data.dtype == np.float32
    assert set(np.unique(labels.data)) == {0, 1}
    volume = trimesh.Trimesh(*patella).volume
    assert abs(np.count_nonzero(labels.data) - volume) < 0.03 * volume
    # margin: the bone's box plus 10 mm on each side
    lo, hi = image.bounds()
    assert np.all(lo <= patella[0].min(0) - 9.9) and np.all(hi >= patella[0].max(0) + 9.0)
    mesh = labels_to_meshes(labels)["1"]
    assert signed_volume(*mesh) > 0
    there, back = _distances(mesh, patella)
    assert there.mean() < 0.3 and there.max() < 1.0  # within one 1 mm voxel
    assert back.mean() < 0.5 and back.max() < 1.0


def test_ct_phantom_contrast(patella, ct):
    image, labels = ct
    classes, _ = phantom_tissues([patella], spacing=1.0)
    hu = image.data
    deep = classes.data == TRABECULAR
    assert abs(np.median(hu[deep]) - 300.0) < 40.0
    assert np.median(hu[classes.data == CORTICAL]) > 700.0
    assert abs(np.median(hu[classes.data == SOFT]) - 40.0) < 40.0
    air = ndimage.binary_erosion(classes.data == 0, iterations=3)  # away from tissue
    assert abs(np.median(hu[air]) + 1000.0) < 5.0
    # noise: 20 HU in flat regions (air far from tissue); blur does not touch noise
    assert 17.0 < np.std(hu[air]) < 23.0
    # cortical shell is ~1.5 mm thick: a thin fraction of the bone
    frac = np.count_nonzero(classes.data == CORTICAL) / np.count_nonzero(labels.data)
    assert 0.2 < frac < 0.6
    # determinism by seed
    again, _ = ct_phantom([patella], spacing=1.0)
    other, _ = ct_phantom([patella], spacing=1.0, seed=1)
    assert np.array_equal(again.data, hu) and not np.array_equal(other.data, hu)


def test_mri_phantom_anisotropic(patella):
    grid = dict(spacing=(0.3, 0.3, 1.0), margin_mm=6.0, soft_tissue_mm=3.0)
    image, labels = mri_phantom([patella], blur_mm=0.3, **grid)
    assert np.allclose(image.spacing, [0.3, 0.3, 1.0])
    classes, _ = phantom_tissues([patella], **grid)
    med = {c: np.median(image.data[classes.data == c]) for c in range(4)}
    assert med[CORTICAL] < med[SOFT] < med[TRABECULAR]  # dark shell, bright marrow
    assert med[0] < med[SOFT] / 4
    # Rician background: mean sigma*sqrt(pi/2) for a zero signal
    background = ndimage.binary_erosion(classes.data == 0, iterations=3)
    assert abs(image.data[background].mean() - 20.0 * np.sqrt(np.pi / 2)) < 1.0
    mesh = labels_to_meshes(labels)["1"]
    there, back = _distances(mesh, patella)
    assert there.mean() < 0.3 and there.max() < 1.0  # the largest voxel side is 1 mm
    assert back.mean() < 0.5 and back.max() < 1.0


def test_two_bones_get_their_own_labels(lowerlimb: Path, patella):
    talus = _bone(lowerlimb, "talus_r")
    image, labels = ct_phantom([patella, talus], spacing=2.0, noise_hu=0.0)
    assert set(np.unique(labels.data)) == {0, 1, 2}
    meshes = labels_to_meshes(labels, {1: "patella", 2: "talus"})
    for name, bone in (("patella", patella), ("talus", talus)):
        centre = meshes[name][0].mean(0)
        assert np.linalg.norm(centre - bone[0].mean(0)) < 3.0


def test_phantom_errors(patella):
    with pytest.raises(ImageError, match="at least one bone"):
        ct_phantom([])
    with pytest.raises(ImageError, match="positive voxel sizes"):
        ct_phantom([patella], spacing=(1.0, 0.0, 1.0))
    tiny = (patella[0] * 0.01 + 100.0, patella[1])  # a 0.5 mm bone on a 5 mm grid
    with pytest.raises(ImageError, match="covers no voxel"):
        ct_phantom([tiny], spacing=5.0)
