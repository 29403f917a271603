"""Volumes and their physical frames: real CT, round trips, conventions, bad inputs, meshes."""

from __future__ import annotations

import gzip
import json
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.spatial.transform import Rotation

from skelmorph.formats.images import (
    ImageError,
    Volume,
    dice,
    dice_per_label,
    from_lps,
    inside_mask,
    labels_to_meshes,
    load_image,
    rasterize_labels,
    save_image,
    signed_volume,
    to_lps,
)

pytest.importorskip("SimpleITK")
nib = pytest.importorskip("nibabel")

VERTEBRAE = range(26, 34)


def _ct_names(shared_data: Path) -> dict[int, str]:
    doc = json.loads((shared_data / "ct" / "labels.json").read_text())
    table = next(v for k, v in doc.items() if k.startswith("ct_labels"))
    return {int(k): v for k, v in table.items()}


def _rotated_affine(spacing=(0.8, 1.1, 2.0), handed: float = 1.0) -> np.ndarray:
    A = np.eye(4)
    R = Rotation.from_rotvec([0.2, -0.3, 0.5]).as_matrix()
    R[:, 2] *= handed
    A[:3, :3] = R @ np.diag(spacing)
    A[:3, 3] = [10.0, -20.0, 30.0]
    return A


@pytest.fixture(scope="module")
def real_ct(shared_data: Path) -> Volume:
    return load_image(shared_data / "ct" / "example_ct.nii.gz")


@pytest.fixture(scope="module")
def real_labels(shared_data: Path) -> Volume:
    return load_image(shared_data / "ct" / "example_ct_totalseg.nii.gz")


@pytest.fixture(scope="module")
def vertebra_meshes(real_labels: Volume, shared_data: Path):
    names = _ct_names(shared_data)
    return labels_to_meshes(real_labels, {i: names[i] for i in VERTEBRAE})


# --------------------------------------------------------------------------------------
# Real files
# --------------------------------------------------------------------------------------


def test_real_ct_simpleitk_and_nibabel_agree(real_ct: Volume, shared_data: Path):
    path = shared_data / "ct" / "example_ct.nii.gz"
    other = load_image(path, backend="nibabel")
    assert real_ct.shape == other.shape == (122, 101, 112)
    assert np.array_equal(real_ct.data, other.data)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, real_ct.shape, (50, 3)).astype(float)
    assert np.abs(real_ct.index_to_world(idx) - other.index_to_world(idx)).max() < 1e-6
    # nibabel's own RAS world positions, converted, are the ITK (LPS) positions
    img = nib.load(str(path))
    ras = idx @ img.affine[:3, :3].T + img.affine[:3, 3]
    assert np.abs(to_lps(ras, "RAS") - real_ct.index_to_world(idx)).max() < 1e-6
    assert np.allclose(real_ct.spacing, 3.0)
    assert real_ct.data.dtype == np.int32


def test_real_ct_anatomy_in_lps(real_ct: Volume, real_labels: Volume, vertebra_meshes):
    # the label map shares the CT's grid
    assert np.allclose(real_labels.affine, real_ct.affine)
    assert set(np.unique(real_labels.data)) == {0, *VERTEBRAE}
    lumbar = ["vertebrae_L5", "vertebrae_L4", "vertebrae_L3", "vertebrae_L2", "vertebrae_L1"]
    centroids = {}
    for name, (v, f) in vertebra_meshes.items():
        centroids[name] = v.mean(0)
        assert signed_volume(v, f) > 0, name
    for name in lumbar:
        v, f = vertebra_meshes[name]
        width, depth, height = v.max(0) - v.min(0)
        # whole lumbar vertebra: body 35-50 mm wide plus processes; height 25-60 mm
        assert 40.0 < width < 120.0 and 40.0 < depth < 110.0 and 25.0 < height < 60.0, name
        assert 2.0e4 < signed_volume(v, f) < 1.2e5, name
    # superior is +z in LPS: S1 lowest, then L5 ... T12 upwards
    order = ["vertebrae_S1", *lumbar, "vertebrae_T12"]
    z = [centroids[n][2] for n in order]
    assert np.all(np.diff(z) > 10.0), z
    # posterior is +y: the spine lies behind the centre of the body's soft tissue
    body = real_ct.index_to_world(np.argwhere(real_ct.data > -300).astype(float)).mean(0)
    spine = np.mean([centroids[n] for n in lumbar], axis=0)
    assert spine[1] - body[1] > 20.0


def test_label_meshes_are_outward_and_match_voxel_volume(real_labels: Volume, vertebra_meshes):
    v, f = vertebra_meshes["vertebrae_L3"]
    mesh = trimesh.Trimesh(v, f, process=False)
    normals = mesh.vertex_normals
    nearest = real_labels.data
    out_idx = np.rint(real_labels.world_to_index(v + 2.0 * normals)).astype(int)
    in_idx = np.rint(real_labels.world_to_index(v - 1.0 * normals)).astype(int)
    outside = nearest[tuple(out_idx.T)] != 29
    inside = nearest[tuple(in_idx.T)] == 29
    assert outside.mean() > 0.9 and inside.mean() > 0.8
    voxels = np.count_nonzero(real_labels.data == 29) * 27.0
    assert abs(signed_volume(v, f) - voxels) < 0.1 * voxels


# --------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["v.nii.gz", "v.nii", "v.nrrd", "v.mha", "v.mhd"])
@pytest.mark.parametrize("dtype", [np.int16, np.float32])
def test_round_trip_preserves_affine_and_data(tmp_path: Path, name: str, dtype):
    rng = np.random.default_rng(1)
    data = (rng.normal(0, 500, (6, 7, 5))).astype(dtype)
    vol = Volume(data, _rotated_affine())
    out = save_image(vol, tmp_path / name)
    back = load_image(out)
    assert np.abs(back.affine - vol.affine).max() < 1e-6
    assert back.data.dtype == data.dtype and np.array_equal(back.data, data)
    leftovers = {p.name for p in tmp_path.iterdir()} - {name, "v.raw", "v.zraw"}
    assert not leftovers  # written atomically: no temporary files remain


def test_round_trip_real_label_map(tmp_path: Path, real_labels: Volume):
    back = load_image(save_image(real_labels, tmp_path / "labels.nrrd"))
    assert np.array_equal(back.data, real_labels.data)
    assert np.abs(back.affine - real_labels.affine).max() < 1e-6


def test_dicom_series_round_trip(tmp_path: Path):
    rng = np.random.default_rng(2)
    data = rng.integers(-1000, 2000, (6, 7, 5)).astype(np.int16)
    vol = Volume(data, _rotated_affine())
    folder = save_image(vol, tmp_path / "series")
    assert folder.is_dir() and len(list(folder.iterdir())) == 5
    back = load_image(folder)
    assert np.abs(back.affine - vol.affine).max() < 1e-5
    assert np.array_equal(back.data, data)
    # overwrite an existing series in place
    save_image(Volume(data[::-1].copy(), vol.affine), folder)
    assert np.array_equal(load_image(folder).data, data[::-1])


def test_dicom_left_handed_grid_keeps_physical_positions(tmp_path: Path):
    rng = np.random.default_rng(3)
    data = rng.integers(0, 1000, (4, 5, 6)).astype(np.int16)
    vol = Volume(data, _rotated_affine(handed=-1.0))
    back = load_image(save_image(vol, tmp_path / "lh"))
    idx = np.argwhere(np.ones(vol.shape, bool)).astype(float)
    mapped = np.rint(back.world_to_index(vol.index_to_world(idx))).astype(int)
    assert np.array_equal(back.data[tuple(mapped.T)], data[tuple(idx.astype(int).T)])


# --------------------------------------------------------------------------------------
# Conventions and sampling
# --------------------------------------------------------------------------------------


def test_ras_lps_conversions():
    ras = np.array([[10.0, 20.0, 30.0], [-1.0, 2.0, -3.0]])
    lps = to_lps(ras, "RAS")
    assert np.array_equal(lps, [[-10.0, -20.0, 30.0], [1.0, -2.0, -3.0]])
    assert np.array_equal(from_lps(lps, "RAS"), ras)
    assert np.array_equal(to_lps(ras, "lps"), ras) and to_lps(ras, "LPS") is not ras
    assert np.array_equal(to_lps(ras[0], "RAS"), lps[0])
    with pytest.raises(ImageError, match="unknown convention"):
        to_lps(ras, "RAI")


def test_volume_frame_and_trilinear_sampling():
    A = _rotated_affine()
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in (5, 6, 7)], indexing="ij"), -1)
    data = (2.0 * ijk[..., 0] - 3.0 * ijk[..., 1] + 0.5 * ijk[..., 2]).astype(np.float32)
    vol = Volume(data, A)
    assert np.allclose(vol.spacing, [0.8, 1.1, 2.0])
    assert np.allclose(vol.direction.T @ vol.direction, np.eye(3))
    assert np.allclose(vol.origin, [10.0, -20.0, 30.0])
    rng = np.random.default_rng(4)
    idx = rng.uniform(0, [4, 5, 6], (100, 3))
    pts = vol.index_to_world(idx)
    assert np.allclose(vol.world_to_index(pts), idx)
    expected = 2.0 * idx[:, 0] - 3.0 * idx[:, 1] + 0.5 * idx[:, 2]
    assert np.allclose(vol.sample(pts), expected, atol=1e-4)  # trilinear is exact on linear
    far = vol.index_to_world([[-2.0, 1.0, 1.0], [1.0, 1.0, 9.0]])
    assert np.all(vol.sample(far, fill=-7.0) == -7.0)
    lo, hi = vol.bounds()
    assert np.all(pts >= lo - 1e-9) and np.all(pts <= hi + 1e-9)


# --------------------------------------------------------------------------------------
# Bad inputs: one-line errors
# --------------------------------------------------------------------------------------


def _nifti(path: Path, data, affine, *, qform=1, sform=1, pixdim=None) -> Path:
    img = nib.Nifti1Image(np.asarray(data, np.float32), affine)
    img.set_qform(affine if qform else None, code=qform)
    img.set_sform(affine if sform else None, code=sform)
    nib.save(img, str(path))
    if pixdim is not None:  # patch the header bytes: nibabel would rewrite pixdim itself
        raw = bytearray(path.read_bytes())
        raw[80:92] = struct.pack("<3f", *pixdim)
        path.write_bytes(bytes(raw))
    return path


def _bad_files(tmp: Path) -> list[tuple[Path, str]]:
    d = np.zeros((4, 5, 6))
    raw = np.zeros(4 * 5 * 6, np.uint8).tobytes()
    shear = np.array([[1.0, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    (tmp / "nospace.nrrd").write_bytes(b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 4 5 6\n"
                                       b"encoding: raw\n\n" + raw)
    (tmp / "zero.mha").write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 4 5 6\n"
                                   b"ElementSpacing = 0 1 1\nElementType = MET_UCHAR\n"
                                   b"ElementDataFile = LOCAL\n" + raw)
    (tmp / "shear.mha").write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 4 5 6\n"
                                    b"ElementSpacing = 1 1 1\nTransformMatrix = 1 0 0 0.5 1 0 "
                                    b"0 0 1\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n"
                                    + raw)
    (tmp / "image.png").write_bytes(b"\x89PNG")
    return [
        (tmp / "missing.nii.gz", "not found"),
        (tmp / "image.png", "unknown image format"),
        (_nifti(tmp / "zero.nii", d, np.eye(4), qform=0, sform=0, pixdim=(0, 0, 0)),
         "no spacing"),
        (tmp / "nospace.nrrd", "no spacing"),
        (tmp / "zero.mha", "no spacing"),
        (_nifti(tmp / "nocode.nii", d, np.diag([2.0, 2, 2, 1]), qform=0, sform=0),
         "unknown direction"),
        (_nifti(tmp / "shear.nii", d, shear, qform=0), "not orthonormal"),
        (tmp / "shear.mha", "not orthonormal"),
        (_nifti(tmp / "flat.nii", np.zeros((4, 5)), np.eye(4)), "2-D"),
        (_nifti(tmp / "slice.nii", np.zeros((4, 5, 1)), np.eye(4)), "2-D"),
        (tmp, "no DICOM series"),
    ]


def test_bad_files_give_one_line_errors(tmp_path: Path):
    for path, words in _bad_files(tmp_path):
        with pytest.raises(ImageError, match=words) as info:
            load_image(path)
        assert "\n" not in str(info.value), path.name


def test_convention_check_off_accepts_itk_defaults(tmp_path: Path):
    path = _nifti(tmp_path / "nocode.nii", np.zeros((4, 5, 6)), np.diag([2.0, 2, 2, 1]),
                  qform=0, sform=0)
    vol = load_image(path, convention_check=False)
    assert vol.shape == (4, 5, 6)


def test_bad_volumes(tmp_path: Path):
    with pytest.raises(ImageError, match="2-D"):
        Volume(np.zeros((4, 5)), np.eye(4))
    with pytest.raises(ImageError, match="empty"):
        Volume(np.zeros((0, 5, 5)), np.eye(4))
    with pytest.raises(ImageError, match="no spacing"):
        Volume(np.zeros((3, 3, 3)), np.diag([1.0, 0.0, 1.0, 1.0]))
    shear = np.eye(4)
    shear[0, 1] = 0.3
    with pytest.raises(ImageError, match="not orthonormal"):
        Volume(np.zeros((3, 3, 3)), shear)
    with pytest.raises(ImageError, match="empty"):
        labels_to_meshes(Volume(np.zeros((4, 4, 4), np.uint8), np.eye(4)))
    labels = np.zeros((6, 6, 6), np.uint8)
    labels[2:4, 2:4, 2:4] = 3
    with pytest.raises(ImageError, match="label 5 .* is empty"):
        labels_to_meshes(Volume(labels, np.eye(4)), {3: "a", 5: "b"})
    with pytest.raises(ImageError, match="DICOM stores 16-bit"):
        save_image(Volume(np.full((3, 3, 3), 1e6, np.float32), np.eye(4)), tmp_path / "dcm")


# --------------------------------------------------------------------------------------
# Rasterisation and dice
# --------------------------------------------------------------------------------------


def _winding_number(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Slow reference: generalised winding number (solid angles, Van Oosterom-Strackee)."""
    out = []
    for chunk in np.array_split(points, max(1, len(points) // 500)):
        a, b, c = (triangles[None, :, k] - chunk[:, None] for k in range(3))  # (P, F, 3)
        la, lb, lc = (np.sqrt((x * x).sum(2)) for x in (a, b, c))
        det = (a[..., 0] * (b[..., 1] * c[..., 2] - b[..., 2] * c[..., 1])
               + a[..., 1] * (b[..., 2] * c[..., 0] - b[..., 0] * c[..., 2])
               + a[..., 2] * (b[..., 0] * c[..., 1] - b[..., 1] * c[..., 0]))
        den = (la * lb * lc + (a * b).sum(2) * lc + (b * c).sum(2) * la + (c * a).sum(2) * lb)
        out.append(2.0 * np.arctan2(det, den).sum(1) / (4.0 * np.pi))
    return np.concatenate(out)


def test_inside_mask_matches_winding_number(lowerlimb: Path):
    mesh = trimesh.load(lowerlimb / "automatic_ICL_MRI_Geometries" / "talus_r.obj")
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    lo = v.min(0) - 3.0
    spacing = np.array([2.5, 2.0, 3.0])
    A = np.eye(4)
    A[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.15]).as_matrix() @ np.diag(spacing)
    A[:3, 3] = lo - 5.0
    shape = tuple(np.ceil((v.max(0) - lo + 16.0) / spacing).astype(int))
    grid = Volume(np.zeros(shape, np.uint8), A)
    fast = inside_mask(v, f, grid)
    assert fast.sum() > 100
    # check the voxels next to the surface (where errors would be) and a random sample
    near = ndimage.binary_dilation(fast) & ~ndimage.binary_erosion(fast)
    rng = np.random.default_rng(5)
    some = rng.random(shape) < 0.03
    idx = np.argwhere(near | some)
    slow = np.abs(_winding_number(grid.index_to_world(idx.astype(float)), v[f])) > 0.5
    assert len(idx) > 500 and slow.any() and not slow.all()
    assert np.array_equal(fast[tuple(idx.T)], slow)
    # reversed orientation and the label volume give the same voxels
    assert np.array_equal(inside_mask(v, f[:, ::-1], grid), fast)
    labels = rasterize_labels(v, f, np.zeros(len(v), int), grid)
    assert np.array_equal(labels.data == 1, fast)


def test_dice():
    a = np.zeros((4, 4, 4), int)
    b = np.zeros((4, 4, 4), int)
    a[:2] = 1
    b[1:3] = 1
    b[3] = 2
    assert dice(a, a, 1) == 1.0
    assert dice(a, b, 1) == pytest.approx(2 * 16 / (32 + 32))
    assert dice(a, b, 2) == 0.0
    assert np.isnan(dice(a, b, 7))
    per = dice_per_label(Volume(a, np.eye(4)), Volume(b, np.eye(4)))
    assert set(per) == {1, 2} and per[1] == pytest.approx(0.5)
    with pytest.raises(ImageError, match="differ in shape"):
        dice(a, b[:3], 1)


def test_nifti_header_reader_handles_gzip(tmp_path: Path):
    path = _nifti(tmp_path / "z.nii", np.zeros((4, 5, 6)), np.eye(4), qform=0, sform=0,
                  pixdim=(0, 0, 0))
    gz = tmp_path / "z.nii.gz"
    gz.write_bytes(gzip.compress(path.read_bytes()))
    with pytest.raises(ImageError, match="no spacing"):
        load_image(gz)
