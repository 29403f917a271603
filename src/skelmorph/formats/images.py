"""Medical volumes with their physical frames: read, write, sample, mesh, rasterise.

Conventions (what this module assumes)
--------------------------------------
* **World frame: LPS, millimetres** (the ITK / DICOM patient convention): +x towards the
  patient's *left*, +y *posterior*, +z *superior*. NIfTI stores RAS (+x right, +y anterior);
  readers convert, and :func:`to_lps` / :func:`from_lps` convert points (meshes exported in
  RAS, e.g. by 3D Slicer before 4.11 or with ``SPACE=RAS`` in their header).
  RAS <-> LPS is the same map both ways: ``(x, y, z) -> (-x, -y, z)``.
* A :class:`Volume` holds ``data[i, j, k]`` (``i`` varies fastest in the file, i.e. ITK's
  index order; SimpleITK's numpy view ``[k, j, i]`` is transposed on read) and a 4x4
  ``affine`` taking a **0-based voxel index of a voxel centre** to LPS mm:
  ``x = A[:3, :3] @ (i, j, k) + A[:3, 3]`` with ``A[:3, :3] = direction @ diag(spacing)``.
  The direction's columns are the index axes' unit vectors in LPS; it must be orthonormal
  (either handedness). ``affine`` of an ITK image = ``[D diag(s) | origin]``; of a nibabel
  NIfTI image = ``diag(-1, -1, 1, 1) @ img.affine``.
* Files go through SimpleITK (NIfTI ``.nii``/``.nii.gz``, NRRD ``.nrrd``/``.nhdr``,
  MetaImage ``.mha``/``.mhd``, a DICOM series = a directory). ITK picks NIfTI's sform or
  qform; ``backend="nibabel"`` reads NIfTI through nibabel instead (sform if set, else qform).
  The two agree on the real TotalSegmentator CT (tested).
* ``convention_check=True`` refuses files whose physical frame is absent or ambiguous, which
  ITK would otherwise fill in silently with 1 mm / identity: a NIfTI with zero ``pixdim`` or
  with neither qform nor sform (ANALYZE-style, orientation unknown), an NRRD with neither
  ``spacings`` nor ``space directions`` (or with spacings but no ``space directions``), a
  MetaImage without ``ElementSpacing``, a DICOM series without PixelSpacing or
  ImageOrientationPatient. ``convention_check=False`` accepts them with ITK's defaults.
  Zero spacing and non-orthonormal directions are always refused.
* Labels: integer volumes, 0 = background. Meshes from labels are in LPS mm with outward
  normals (counter-clockwise faces seen from outside, positive signed volume).
"""

from __future__ import annotations

import gzip
import re
import struct
import uuid
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit
from scipy import ndimage

from ..fsutil import atomic_directory, atomic_file
from ..model import TemplateError

LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
_ORTHO_TOL = 1e-4
_SUFFIXES = (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd", ".dcm")


class ImageError(TemplateError):
    """An image file or volume is unusable; the message says what is wrong and how to fix it."""


# ---------------------------------------------------------------------------------------
# Volume
# ---------------------------------------------------------------------------------------


@dataclass
class Volume:
    """A scalar 3-D image on a regular grid placed in LPS millimetres.

    ``data`` (I, J, K), indexed ``[i, j, k]``; ``affine`` (4, 4) maps a voxel index
    (0-based, voxel centre) to LPS mm. Booleans become uint8 and floats float32.
    """

    data: np.ndarray
    affine: np.ndarray

    def __post_init__(self) -> None:
        data = np.asarray(self.data)
        if data.dtype == bool:
            data = data.astype(np.uint8)
        elif data.dtype.kind == "f" and data.dtype != np.float32:
            data = data.astype(np.float32)
        elif data.dtype.kind not in "iuf":
            raise ImageError(f"volume data of dtype {data.dtype} is not a scalar number type")
        if data.size == 0:
            raise ImageError(f"volume is empty (shape {data.shape}); give at least 2x2x2 voxels")
        if data.ndim != 3:
            raise ImageError(f"volume is {data.ndim}-D (shape {data.shape}); a 3-D (I, J, K) "
                             "array is needed")
        if min(data.shape) < 2:
            raise ImageError(f"volume of shape {data.shape} is 2-D (a single slice); "
                             "a 3-D volume with at least 2 voxels along each axis is needed")
        affine = np.asarray(self.affine, dtype=float)
        if affine.shape != (4, 4) or not np.all(np.isfinite(affine)):
            raise ImageError("volume affine must be a finite 4x4 matrix (voxel index -> LPS mm)")
        if not np.allclose(affine[3], [0, 0, 0, 1]):
            raise ImageError("volume affine's last row must be [0, 0, 0, 1]")
        spacing = np.linalg.norm(affine[:3, :3], axis=0)
        if np.any(spacing <= 1e-9):
            raise ImageError(f"volume has no spacing (voxel size {spacing.tolist()} mm); "
                             "give each axis a positive voxel size in mm")
        direction = affine[:3, :3] / spacing
        err = np.abs(direction.T @ direction - np.eye(3)).max()
        if err > _ORTHO_TOL:
            raise ImageError(f"volume direction is not orthonormal (|D^T D - I| = {err:.2g}); "
                             "sheared or skewed grids are not supported, resample first")
        self.data = data
        self.affine = affine

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.data.shape)

    @property
    def spacing(self) -> np.ndarray:
        """Voxel size along i, j, k (mm)."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def origin(self) -> np.ndarray:
        """LPS position (mm) of the centre of voxel (0, 0, 0)."""
        return self.affine[:3, 3].copy()

    @property
    def direction(self) -> np.ndarray:
        """(3, 3) orthonormal; column ``a`` is index axis ``a``'s unit vector in LPS."""
        return self.affine[:3, :3] / self.spacing

    def index_to_world(self, index: np.ndarray) -> np.ndarray:
        """Continuous voxel indices (..., 3) -> LPS mm (..., 3)."""
        index = np.asarray(index, dtype=float)
        return index @ self.affine[:3, :3].T + self.affine[:3, 3]

    def world_to_index(self, points: np.ndarray) -> np.ndarray:
        """LPS mm (..., 3) -> continuous voxel indices (..., 3) (not rounded)."""
        points = np.asarray(points, dtype=float)
        inv = np.linalg.inv(self.affine)
        return points @ inv[:3, :3].T + inv[:3, 3]

    def sample(self, points: np.ndarray, order: int = 1, fill: float = 0.0) -> np.ndarray:
        """Intensities at LPS points (..., 3) mm; spline ``order`` (1 = trilinear).

        Points outside the voxel-centre box ``[0, n-1]`` per axis get ``fill``.
        """
        points = np.asarray(points, dtype=float)
        idx = self.world_to_index(points.reshape(-1, 3))
        out = ndimage.map_coordinates(self.data, idx.T, order=order, mode="constant",
                                      cval=fill, output=np.float64, prefilter=order > 1)
        return out.reshape(points.shape[:-1])

    def bounds(self) -> np.ndarray:
        """(2, 3): LPS min and max (mm) of the voxel centres' box (where ``sample`` is defined)."""
        n = np.array(self.shape) - 1.0
        corners = np.array(np.meshgrid([0, n[0]], [0, n[1]], [0, n[2]], indexing="ij"))
        world = self.index_to_world(corners.reshape(3, -1).T)
        return np.stack([world.min(0), world.max(0)])

    def like(self, data: np.ndarray) -> Volume:
        """A volume with new ``data`` (same shape) on this grid."""
        data = np.asarray(data)
        if data.shape != self.data.shape:
            raise ImageError(f"data of shape {data.shape} does not fit grid {self.data.shape}")
        return Volume(data, self.affine.copy())


def affine_from_itk(spacing, origin, direction) -> np.ndarray:
    """4x4 index -> LPS affine from ITK's spacing (3,), origin (3,), direction (9,) row-major."""
    A = np.eye(4)
    A[:3, :3] = np.asarray(direction, dtype=float).reshape(3, 3) * np.asarray(spacing, float)
    A[:3, 3] = origin
    return A


# ---------------------------------------------------------------------------------------
# Conventions
# ---------------------------------------------------------------------------------------


def _flip_xy(points: np.ndarray, convention: str, what: str) -> np.ndarray:
    points = np.array(points, dtype=float)
    if points.shape[-1:] != (3,):
        raise ImageError(f"{what}: points must have shape (..., 3), got {points.shape}")
    conv = str(convention).upper()
    if conv == "LPS":
        return points
    if conv == "RAS":
        points[..., :2] *= -1.0
        return points
    raise ImageError(f"{what}: unknown convention {convention!r}; use 'LPS' or 'RAS'")


def to_lps(points: np.ndarray, convention: str) -> np.ndarray:
    """Points (..., 3) mm given in ``convention`` ('LPS' or 'RAS') -> LPS (a new array)."""
    return _flip_xy(points, convention, "to_lps")


def from_lps(points: np.ndarray, convention: str) -> np.ndarray:
    """LPS points (..., 3) mm -> ``convention`` ('LPS' or 'RAS') (a new array)."""
    return _flip_xy(points, convention, "from_lps")


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------


def _sitk():
    try:
        import SimpleITK as sitk
    except ImportError as exc:  # pragma: no cover - the 'images' extra is missing
        raise ImageError("reading/writing images needs SimpleITK: pip install "
                         "'skelmorph[images]'") from exc
    return sitk


def _format_of(path: Path) -> str:
    if path.is_dir():
        return "dicom"
    name = path.name.lower()
    for suffix in _SUFFIXES:
        if name.endswith(suffix):
            return {".nii.gz": "nifti", ".nii": "nifti", ".nrrd": "nrrd", ".nhdr": "nrrd",
                    ".mha": "meta", ".mhd": "meta", ".dcm": "dicom-file"}[suffix]
    raise ImageError(f"unknown image format {path.name!r}; use one of "
                     f"{', '.join(_SUFFIXES)} or a DICOM series directory")


def _itk_message(exc: Exception) -> str:
    text = str(exc)
    if "ITK ERROR:" in text:
        text = text.split("ITK ERROR:", 1)[1]
        text = re.sub(r"^\s*\w+\(0x[0-9a-fA-F]+\):", "", text)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return "; ".join(lines[:3])[:300] or type(exc).__name__


def _nifti_header(path: Path) -> dict:
    opener = gzip.open if path.name.lower().endswith(".gz") else open
    with opener(path, "rb") as fh:
        head = fh.read(540)
    for endian in "<>":
        if len(head) >= 348 and struct.unpack(endian + "i", head[:4])[0] == 348:
            return {"pixdim": struct.unpack(endian + "8f", head[76:108]),
                    "qform": struct.unpack(endian + "h", head[252:254])[0],
                    "sform": struct.unpack(endian + "h", head[254:256])[0],
                    "dim": struct.unpack(endian + "8h", head[40:56]),
                    "bitpix": struct.unpack(endian + "h", head[72:74])[0],
                    "vox_offset": struct.unpack(endian + "f", head[108:112])[0]}
        if len(head) >= 540 and struct.unpack(endian + "i", head[:4])[0] == 540:
            return {"pixdim": struct.unpack(endian + "8d", head[104:168]),
                    "qform": struct.unpack(endian + "i", head[344:348])[0],
                    "sform": struct.unpack(endian + "i", head[348:352])[0],
                    "dim": struct.unpack(endian + "8q", head[16:80]),
                    "bitpix": struct.unpack(endian + "h", head[14:16])[0],
                    "vox_offset": struct.unpack(endian + "q", head[168:176])[0]}
    raise ImageError(f"{path.name}: not a NIfTI-1/2 file (bad header size field)")


def _nifti_expected_bytes(h: dict) -> int:
    """Bytes a NIfTI file must hold: ``vox_offset`` + the voxels of ``dim`` at ``bitpix``."""
    dim = h["dim"]
    n_dim = int(dim[0])
    if not 1 <= n_dim <= 7:
        raise ImageError(f"NIfTI header dim[0] = {n_dim} is not in 1..7")
    n_vox = int(np.prod([max(int(d), 1) for d in dim[1:n_dim + 1]]))
    return int(h["vox_offset"]) + n_vox * int(h["bitpix"]) // 8


def _check_nifti_size(path: Path, h: dict) -> None:
    """Refuse a NIfTI file (``.nii`` or ``.nii.gz``) holding fewer bytes than its header
    announces: a truncated download or copy (ITK would fill the rest with zeros)."""
    need = _nifti_expected_bytes(h)
    if path.name.lower().endswith(".gz"):
        have = 0
        try:
            with gzip.open(path, "rb") as fh:
                while chunk := fh.read(1 << 22):
                    have += len(chunk)
                    if have >= need:
                        break
        except (EOFError, OSError, zlib.error):
            pass  # a truncated stream: ``have`` is what could be read
    else:
        have = path.stat().st_size
    if have < need:
        raise ImageError(f"{path.name}: truncated ({have} of the {need} bytes its header "
                         "announces); download or copy it again")


def _text_header(path: Path, stop: str) -> dict[str, str]:
    with open(path, "rb") as fh:
        raw = fh.read(65536)
    fields: dict[str, str] = {}
    for line in raw.split(b"\n"):
        line = line.decode("latin-1").strip()
        if path.suffix.lower() in (".nrrd", ".nhdr") and not line:
            break
        m = re.match(r"([^:=#]+?)\s*[:=]=?\s*(.*)", line)
        if m:
            fields[m.group(1).strip().lower()] = m.group(2).strip()
        if stop and line.lower().startswith(stop):
            break
    return fields


def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", text)]


def _has_zero(text: str) -> bool:
    """A header list of spacings holds a zero or negative value ('nan'/'none' axes skipped)."""
    return any(not (x > 0) for x in _numbers(text))


def _has_zero_vector(text: str) -> bool:
    """An NRRD 'space directions' field holds an all-zero vector."""
    vectors = re.findall(r"\(([^)]*)\)", text)
    return any(all(x == 0 for x in _numbers(v)) for v in vectors)


def _check_header(path: Path, fmt: str) -> None:
    """Refuse files whose spacing or orientation is absent (ITK would default them)."""
    name = path.name
    if fmt == "nifti":
        h = _nifti_header(path)
        pix = np.array(h["pixdim"][1:4], dtype=float)
        if not np.all(np.isfinite(pix)) or np.any(pix == 0):
            raise ImageError(f"{name}: no spacing (NIfTI pixdim[1:4] = {pix.tolist()}); fix the "
                             "header's voxel size, or pass convention_check=False to assume 1 mm")
        if h["qform"] <= 0 and h["sform"] <= 0:
            raise ImageError(f"{name}: unknown direction (NIfTI qform_code = sform_code = 0); "
                             "set a qform/sform, or pass convention_check=False for identity")
        _check_nifti_size(path, h)
    elif fmt == "nrrd":
        f = _text_header(path, "")
        if _has_zero(f.get("spacings", "")) or _has_zero_vector(f.get("space directions", "")):
            raise ImageError(f"{name}: no spacing (an NRRD axis has zero voxel size); fix the "
                             "header's spacings / space directions")
        if "spacings" not in f and "space directions" not in f:
            raise ImageError(f"{name}: no spacing (NRRD without 'spacings' or 'space directions');"
                             " add one, or pass convention_check=False to assume 1 mm")
        if "space directions" not in f:
            raise ImageError(f"{name}: unknown direction (NRRD without 'space directions'); add "
                             "it, or pass convention_check=False for identity")
    elif fmt == "meta":
        f = _text_header(path, "elementdatafile")
        if _has_zero(f.get("elementspacing", f.get("elementsize", ""))):
            raise ImageError(f"{name}: no spacing (ElementSpacing = "
                             f"{f.get('elementspacing', f.get('elementsize'))}); give positive "
                             "voxel sizes in mm")
        if "elementspacing" not in f and "elementsize" not in f:
            raise ImageError(f"{name}: no spacing (MetaImage without ElementSpacing); add it, "
                             "or pass convention_check=False to assume 1 mm")


def _dicom_series(path: Path, convention_check: bool):
    sitk = _sitk()
    ids = sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(path))
    if not ids:
        raise ImageError(f"{path}: directory holds no DICOM series; give a NIfTI/NRRD/MHA file "
                         "or a folder of DICOM slices")
    if len(ids) > 1:
        raise ImageError(f"{path}: directory holds {len(ids)} DICOM series; give the folder of "
                         "one series")
    files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path), ids[0])
    if convention_check:
        info = sitk.ImageFileReader()
        info.SetFileName(files[0])
        info.ReadImageInformation()
        for tag, what in (("0028|0030", "no spacing (PixelSpacing 0028,0030 absent)"),
                          ("0020|0037", "unknown direction (ImageOrientationPatient absent)")):
            if not info.HasMetaDataKey(tag):
                raise ImageError(f"{path}: {what}; pass convention_check=False to accept "
                                 "ITK's defaults")
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(files)
    return reader.Execute()


def _from_sitk(image, where: str) -> Volume:
    sitk = _sitk()
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise ImageError(f"{where}: {image.GetNumberOfComponentsPerPixel()} components per "
                         "voxel; skelmorph reads scalar volumes (split the channels first)")
    dim = image.GetDimension()
    if dim == 4 and image.GetSize()[3] == 1:
        image = image[:, :, :, 0]
        dim = 3
    if dim != 3:
        raise ImageError(f"{where}: is a {dim}-D image (size {image.GetSize()}); a 3-D volume "
                         "is needed")
    data = sitk.GetArrayFromImage(image).transpose(2, 1, 0)
    affine = affine_from_itk(image.GetSpacing(), image.GetOrigin(), image.GetDirection())
    try:
        return Volume(data, affine)
    except ImageError as exc:
        raise ImageError(f"{where}: {exc}") from None


def _load_nibabel(path: Path) -> Volume:
    try:
        import nibabel as nib
    except ImportError as exc:  # pragma: no cover
        raise ImageError("backend='nibabel' needs nibabel: pip install 'skelmorph[images]'") \
            from exc
    img = nib.load(str(path))
    data = np.asanyarray(img.dataobj)
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ImageError(f"{path.name}: is a {data.ndim}-D image (shape {data.shape}); a 3-D "
                         "volume is needed")
    try:
        return Volume(data, LPS_FROM_RAS @ img.affine)
    except ImageError as exc:
        raise ImageError(f"{path.name}: {exc}") from None


def load_image(path: str | Path, *, convention_check: bool = True,
               backend: str = "simpleitk") -> Volume:
    """Read a 3-D scalar volume (NIfTI, NRRD, MetaImage, DICOM series folder) in LPS mm.

    ``backend``: ``"simpleitk"`` (all formats) or ``"nibabel"`` (NIfTI only). See the module
    docstring for ``convention_check``. Raises :class:`ImageError` with a one-line message.
    """
    path = Path(path)
    if not path.exists():
        raise ImageError(f"image not found: {path}")
    fmt = _format_of(path)
    if convention_check and fmt in ("nifti", "nrrd", "meta"):
        _check_header(path, fmt)
    elif fmt == "nifti":
        _check_nifti_size(path, _nifti_header(path))
    if backend == "nibabel":
        if fmt != "nifti":
            raise ImageError(f"{path.name}: backend='nibabel' reads NIfTI only; use "
                             "backend='simpleitk'")
        return _load_nibabel(path)
    if backend != "simpleitk":
        raise ImageError(f"unknown image backend {backend!r}; use 'simpleitk' or 'nibabel'")
    sitk = _sitk()
    try:
        if fmt == "dicom":
            image = _dicom_series(path, convention_check)
        else:
            image = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        message = _itk_message(exc)
        if "orthonormal" in message:
            raise ImageError(f"{path.name}: direction is not orthonormal ({message}); sheared "
                             "or skewed grids are not supported, resample first") from None
        raise ImageError(f"cannot read {path.name}: {message}") from None
    return _from_sitk(image, path.name)


# ---------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------


def _to_sitk(volume: Volume, data: np.ndarray | None = None):
    sitk = _sitk()
    data = volume.data if data is None else data
    image = sitk.GetImageFromArray(np.ascontiguousarray(data.transpose(2, 1, 0)))
    image.SetSpacing([float(s) for s in volume.spacing])
    image.SetOrigin([float(o) for o in volume.origin])
    image.SetDirection([float(d) for d in volume.direction.ravel()])
    return image


def _dicom_pixels(data: np.ndarray) -> np.ndarray:
    values = np.rint(data) if data.dtype.kind == "f" else data
    lo, hi = float(values.min()), float(values.max())
    for dtype in (np.int16, np.uint16):
        info = np.iinfo(dtype)
        if info.min <= lo and hi <= info.max:
            return values.astype(dtype)
    raise ImageError(f"DICOM stores 16-bit integers; intensities span [{lo}, {hi}]: rescale, "
                     "or save as NIfTI/NRRD/MHA")


def _write_dicom_series(volume: Volume, folder: Path) -> None:
    """One 2-D DICOM file per k slice, positions and orientation from the affine."""
    sitk = _sitk()
    pixels = _dicom_pixels(volume.data)
    image = _to_sitk(volume, pixels)
    D = volume.direction
    uid = "1.2.826.0.1.3680043.2.1125." + str(uuid.uuid4().int)[:30]
    orientation = "\\".join(f"{v:.10g}" for v in (*D[:, 0], *D[:, 1]))
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    n_slices = volume.shape[2]
    for k in range(n_slices):
        sl = image[:, :, k]
        position = volume.index_to_world([0.0, 0.0, float(k)])
        tags = {
            "0008|0060": "CT", "0008|0008": "DERIVED\\SECONDARY",
            "0008|103e": "skelmorph volume", "0020|000e": uid,
            "0020|000d": uid + ".1", "0008|0018": f"{uid}.2.{k + 1}",
            "0020|0037": orientation,
            "0020|0032": "\\".join(f"{v:.10g}" for v in position),
            "0020|0013": str(k + 1), "0018|0050": f"{volume.spacing[2]:.10g}",
            "0028|1052": "0", "0028|1053": "1",
        }
        for tag, value in tags.items():
            sl.SetMetaData(tag, value)
        writer.SetFileName(str(folder / f"slice_{k:04d}.dcm"))
        writer.Execute(sl)


def save_image(volume: Volume, path: str | Path) -> Path:
    """Write ``volume`` atomically (temporary file or folder, then rename) and return the path.

    The suffix picks the format (``.nii``, ``.nii.gz``, ``.nrrd``, ``.mha``, ``.mhd``); a
    path without suffix (or an existing directory) is written as a DICOM series of 16-bit
    integer slices (floats rounded). A left-handed grid read back from DICOM comes back with
    its k axis reversed (the same voxels at the same LPS positions).
    """
    sitk = _sitk()
    if not isinstance(volume, Volume):
        raise ImageError(f"save_image needs a Volume, got {type(volume).__name__}")
    path = Path(path)
    if not path.parent.is_dir():
        raise ImageError(f"cannot save {path.name}: folder {path.parent} does not exist")
    is_dicom = path.is_dir() or (not path.suffix and not path.exists())
    fmt = "dicom" if is_dicom else _format_of(path)
    if fmt == "dicom-file":
        raise ImageError(f"{path.name}: DICOM is written as a series folder; give a path "
                         "without suffix")
    try:
        if fmt == "dicom":
            with atomic_directory(path, marker=None) as tmp:
                _write_dicom_series(volume, tmp)
            return path
        # detached data files (.mhd -> .raw/.zraw, .nhdr -> .raw...) move first, header last
        with atomic_file(path) as staged:
            sitk.WriteImage(_to_sitk(volume), str(staged), useCompression=fmt != "nifti"
                            or path.name.lower().endswith(".gz"))
        return path
    except RuntimeError as exc:
        raise ImageError(f"cannot write {path.name}: {_itk_message(exc)}") from None


# ---------------------------------------------------------------------------------------
# Labels <-> meshes
# ---------------------------------------------------------------------------------------


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume (mm^3) enclosed by a triangle mesh; > 0 when normals point outward."""
    v = np.asarray(vertices, dtype=float)[np.asarray(faces)]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def labels_to_meshes(labels: Volume, ids: Mapping[int, str] | None = None, *,
                     smooth: bool = True) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Marching-cubes surface of each label, in LPS mm, outward normals.

    ``ids`` maps label id -> mesh name (default: every non-zero label present, named by its
    id). Each label's mask is cropped to its bounding box and zero-padded, so every surface
    is closed; with ``smooth`` the mask is Gaussian-blurred (sigma 0.5 voxel, which keeps
    1-voxel-thin plates) before the 0.5 iso-surface is taken. Returns
    ``{name: (vertices (V, 3) float, faces (F, 3) int)}``.
    """
    from skimage.measure import marching_cubes

    data = np.asarray(labels.data)
    if data.dtype.kind not in "iu":
        if not np.all(np.equal(np.mod(data, 1), 0)):
            raise ImageError("labels_to_meshes needs an integer label volume")
        data = data.astype(np.int64)
    if ids is None:
        present = np.unique(data)
        ids = {int(i): str(int(i)) for i in present if i != 0}
        if not ids:
            raise ImageError("label volume is empty (all zero); nothing to mesh")
    boxes = ndimage.find_objects(np.where(data > 0, data, 0).astype(np.int64))
    meshes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for label, name in ids.items():
        label = int(label)
        box = boxes[label - 1] if 0 < label <= len(boxes) else None
        if box is None:
            raise ImageError(f"label {label} ({name!r}) is empty in the label volume; "
                             "check the id or drop it from ids")
        mask = np.pad((data[box] == label).astype(np.float32), 2)
        if smooth:
            mask = ndimage.gaussian_filter(mask, 0.5, mode="constant")
        verts, faces, _, _ = marching_cubes(mask, 0.5)
        offset = np.array([s.start for s in box], dtype=float) - 2.0
        world = labels.index_to_world(verts + offset)
        faces = faces.astype(np.int64)
        if signed_volume(world, faces) < 0:
            faces = faces[:, ::-1].copy()
        meshes[name] = (world, faces)
    return meshes


_RAY_SHIFT = (3.14159e-6, 2.71828e-6)  # perturb ray columns off mesh edges/vertices


@njit(cache=True)
def _signed_crossings(tri, n_i, n_j, n_k, di, dj):
    """Signed crossings of k-rays at (i+di, j+dj) with triangles (index coords).

    ``out[i, j, c]`` accumulates +-1 for a crossing at depth z with ``c = floor(z) + 1``
    (clipped to [0, n_k]); the cumulative sum over c is the winding number of each voxel.
    """
    out = np.zeros((n_i, n_j, n_k + 1), dtype=np.int32)
    for f in range(tri.shape[0]):
        a0, a1, a2 = tri[f, 0, 0], tri[f, 0, 1], tri[f, 0, 2]
        b0, b1, b2 = tri[f, 1, 0], tri[f, 1, 1], tri[f, 1, 2]
        c0, c1, c2 = tri[f, 2, 0], tri[f, 2, 1], tri[f, 2, 2]
        d = (b0 - a0) * (c1 - a1) - (c0 - a0) * (b1 - a1)
        if d == 0.0:
            continue
        sign = 1 if d > 0 else -1
        i_lo = max(0, int(np.ceil(min(a0, b0, c0) - di)))
        i_hi = min(n_i - 1, int(np.floor(max(a0, b0, c0) - di)))
        j_lo = max(0, int(np.ceil(min(a1, b1, c1) - dj)))
        j_hi = min(n_j - 1, int(np.floor(max(a1, b1, c1) - dj)))
        for i in range(i_lo, i_hi + 1):
            x = i + di
            for j in range(j_lo, j_hi + 1):
                y = j + dj
                wb = ((x - a0) * (c1 - a1) - (c0 - a0) * (y - a1)) / d
                wc = ((b0 - a0) * (y - a1) - (x - a0) * (b1 - a1)) / d
                wa = 1.0 - wb - wc
                if wa < 0.0 or wb < 0.0 or wc < 0.0:
                    continue
                z = wa * a2 + wb * b2 + wc * c2
                c = int(np.floor(z)) + 1
                if c < 0:
                    c = 0
                if c <= n_k:
                    out[i, j, c] += sign
    return out


def inside_mask(vertices: np.ndarray, faces: np.ndarray, reference: Volume) -> np.ndarray:
    """Boolean (I, J, K): voxel centres of ``reference`` inside a closed mesh (LPS mm).

    Winding number along k-rays (signed ray crossings), so either global orientation works
    and nested or overlapping closed shells count correctly; holes in the mesh give streaks.
    """
    tri = reference.world_to_index(np.asarray(vertices, float)[np.asarray(faces)])
    shape = reference.shape
    mask = np.zeros(shape, dtype=bool)
    if len(tri) == 0:
        return mask
    lo = np.clip(np.floor(tri.reshape(-1, 3).min(0)).astype(int), 0, np.array(shape) - 1)
    hi = np.clip(np.ceil(tri.reshape(-1, 3).max(0)).astype(int) + 1, 0, np.array(shape))
    if np.any(hi <= lo):
        return mask
    sub = tri - np.array([lo[0], lo[1], 0.0])
    counts = _signed_crossings(np.ascontiguousarray(sub), int(hi[0] - lo[0]),
                               int(hi[1] - lo[1]), shape[2], *_RAY_SHIFT)
    winding = np.cumsum(counts[:, :, :-1], axis=2)
    mask[lo[0]:hi[0], lo[1]:hi[1], :] = winding != 0
    return mask


def rasterize_labels(vertices: np.ndarray, faces: np.ndarray, vertex_bone: np.ndarray,
                     reference: Volume) -> Volume:
    """Label volume on ``reference``'s grid: ``b + 1`` inside bone ``b``, 0 elsewhere.

    ``vertex_bone`` (V,) gives each vertex's bone index (0-based); a face belongs to its
    first vertex's bone. Where bones overlap, the higher bone index wins.
    """
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    vertex_bone = np.asarray(vertex_bone, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertex_bone) != len(vertices):
        raise ImageError("rasterize_labels: vertices (V, 3) and vertex_bone (V,) must match")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ImageError("rasterize_labels: faces index vertices out of range")
    face_bone = vertex_bone[faces[:, 0]] if faces.size else np.zeros(0, np.int64)
    n_bones = int(vertex_bone.max()) + 1 if len(vertex_bone) else 0
    dtype = np.uint8 if n_bones < 255 else np.int32
    out = np.zeros(reference.shape, dtype=dtype)
    for b in range(n_bones):
        mask = inside_mask(vertices, faces[face_bone == b], reference)
        out[mask] = b + 1
    return reference.like(out)


def _label_array(x) -> np.ndarray:
    return np.asarray(x.data if isinstance(x, Volume) else x)


def dice(a: Volume | np.ndarray, b: Volume | np.ndarray, label: int) -> float:
    """Dice overlap ``2|A∩B| / (|A|+|B|)`` of ``label`` in two label volumes on one grid.

    NaN when the label is absent from both.
    """
    A, B = _label_array(a), _label_array(b)
    if A.shape != B.shape:
        raise ImageError(f"dice: label volumes differ in shape {A.shape} vs {B.shape}; "
                         "rasterise both on one grid")
    ma, mb = A == label, B == label
    total = int(ma.sum()) + int(mb.sum())
    return float("nan") if total == 0 else 2.0 * int(np.count_nonzero(ma & mb)) / total


def dice_per_label(a: Volume | np.ndarray, b: Volume | np.ndarray) -> dict[int, float]:
    """``{label: dice}`` for every non-zero label present in either volume."""
    A, B = _label_array(a), _label_array(b)
    labels = np.union1d(np.unique(A), np.unique(B))
    return {int(k): dice(A, B, int(k)) for k in labels if k != 0}


# ---------------------------------------------------------------------------------------
# Physical-space resampling and transforms
# ---------------------------------------------------------------------------------------


def resample_labels(labels: Volume, grid: Volume) -> Volume:
    """``labels`` resampled onto ``grid``'s voxels (nearest neighbour, physical LPS space):
    each voxel of ``grid`` takes the label of the ``labels`` voxel nearest to its centre,
    0 outside. Any grid, spacing or axis direction on either side."""
    M = np.linalg.inv(labels.affine) @ grid.affine  # grid index -> labels index
    data = np.asarray(labels.data)
    out = ndimage.affine_transform(data, M[:3, :3], offset=M[:3, 3], output_shape=grid.shape,
                                   order=0, mode="constant", cval=0, prefilter=False)
    return grid.like(out.astype(data.dtype, copy=False))


#: RAS <-> LPS for 4x4 point transforms (its own inverse).
_FLIP = np.diag([-1.0, -1.0, 1.0, 1.0])


def _itk_transform_matrix(path: Path) -> np.ndarray:
    """The 4x4 (LPS mm) of a linear ITK transform file, as stored (ITK's resampling
    direction: it maps points of the fixed / output space to the moving / input space)."""
    sitk = _sitk()
    try:
        tx = sitk.ReadTransform(str(path))
    except RuntimeError as exc:
        raise ImageError(f"cannot read transform {path.name}: {_itk_message(exc)}") from None
    probe = np.array([[0.0, 0, 0], [100.0, 0, 0], [0, 100.0, 0], [0, 0, 100.0],
                      [37.0, -52.0, 81.0]])
    mapped = np.array([tx.TransformPoint(tuple(float(c) for c in p)) for p in probe])
    T = np.eye(4)
    T[:3, 3] = mapped[0]
    T[:3, :3] = (mapped[1:4] - mapped[0]).T / 100.0
    if not np.allclose(T[:3, :3] @ probe[4] + T[:3, 3], mapped[4], atol=1e-6 * 100):
        raise ImageError(f"{path.name}: the transform ({tx.GetName()}) is not linear; give "
                         "a linear (rigid, similarity or affine) transform")
    return T


def _frame_file(path: str | Path, frame: str, what: str) -> Path:
    """``path`` as a Path after checking that it exists and that ``frame`` is known."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{what} file not found: {path}")
    if frame not in ("lps", "ras"):
        raise ImageError(f"unknown {what} frame {frame!r}; use 'lps' or 'ras'")
    return path


def load_transform(path: str | Path, *, frame: str = "lps", invert: bool = False
                   ) -> np.ndarray:
    """A 4x4 placement ``x_target = M x_template`` (LPS mm) from a file.

    * ``.tfm`` / ``.h5`` / ``.hdf5`` / ``.mat`` / a ``.txt`` starting with ``#Insight``:
      an ITK transform file (SimpleITK ``ReadTransform``; 3D Slicer's saved linear
      transforms are such files). ITK files are in **LPS** and hold the *resampling*
      transform, target -> template; the placement is its inverse. So a transform that
      moves the template onto the target in 3D Slicer (its "to parent" in Slicer's RAS
      scene), saved from Slicer, gives that placement here. ``frame`` is ignored.
    * any other text file: 16 numbers, the 4x4 placement row by row (``#`` comments), in
      LPS, or in RAS with ``frame="ras"`` (then ``M_lps = F M_ras F``, ``F =
      diag(-1, -1, 1, 1)``).

    ``invert=True`` inverts the result (a file written the other way round).
    """
    path = _frame_file(path, frame, "transform")
    name = path.name.lower()
    head = path.read_bytes()[:64]
    if name.endswith((".tfm", ".h5", ".hdf5", ".mat")) or head.startswith(b"#Insight"):
        M = np.linalg.inv(_itk_transform_matrix(path))
    else:
        try:
            values = np.loadtxt(path, comments="#", delimiter=None, ndmin=1,
                                converters=None).ravel()
        except ValueError as exc:
            raise ImageError(f"{path.name}: not a 4x4 matrix of numbers ({exc})") from None
        if values.size != 16:
            raise ImageError(f"{path.name}: {values.size} numbers; a 4x4 matrix (16 numbers, "
                             "row by row) is needed")
        M = values.reshape(4, 4)
        if frame == "ras":
            M = _FLIP @ M @ _FLIP
    if not np.all(np.isfinite(M)) or not np.allclose(M[3], [0, 0, 0, 1]) or \
            abs(np.linalg.det(M[:3, :3])) < 1e-9:
        raise ImageError(f"{path.name}: not an invertible 4x4 transform with last row "
                         "[0, 0, 0, 1]")
    return np.linalg.inv(M) if invert else M


def load_landmarks(path: str | Path, *, frame: str = "lps") -> tuple[np.ndarray, list[str]]:
    """(points (P, 3) LPS mm, labels) from a landmark file.

    * ``.mrk.json``: a 3D Slicer markups file (its ``coordinateSystem``, LPS or RAS, is
      read; the first markup's control points);
    * ``.fcsv``: a 3D Slicer fiducial list (``# CoordinateSystem = RAS`` / ``LPS`` or the
      older ``0`` / ``1`` header; rows ``id, x, y, z, ..., label, ...``);
    * any other text file: one ``x y z`` per line (space- or comma-separated, ``#``
      comments), in LPS, or in RAS with ``frame="ras"``; labels ``1, 2, ...``.
    """
    import json

    path = _frame_file(path, frame, "landmark")
    name = path.name.lower()
    text = path.read_text(encoding="utf-8", errors="replace")
    try:
        if name.endswith(".json"):
            markup = json.loads(text)["markups"][0]
            system = str(markup.get("coordinateSystem", "LPS")).lower()
            rows = markup["controlPoints"]
            pts = np.array([[float(v) for v in r["position"]] for r in rows]).reshape(-1, 3)
            labels = [str(r.get("label", i + 1)) for i, r in enumerate(rows)]
        elif name.endswith(".fcsv"):
            m = re.search(r"#\s*CoordinateSystem\s*=\s*(\w+)", text)
            system = {"0": "ras", "1": "lps"}.get(m.group(1), m.group(1).lower()) if m \
                else "ras"
            rows = [line.split(",") for line in text.splitlines()
                    if line.strip() and not line.lstrip().startswith("#")]
            pts = np.array([[float(v) for v in r[1:4]] for r in rows]).reshape(-1, 3)
            labels = [r[11].strip() if len(r) > 11 else str(i + 1) for i, r in enumerate(rows)]
        else:
            rows = [line.split("#")[0].replace(",", " ").split() for line in text.splitlines()]
            rows = [r for r in rows if r]
            if any(len(r) != 3 for r in rows):
                raise ValueError("every line needs three numbers x y z")
            pts = np.array([[float(v) for v in r] for r in rows]).reshape(-1, 3)
            system, labels = frame, [str(i + 1) for i in range(len(rows))]
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise ImageError(f"{path.name}: not a landmark file ({type(exc).__name__}: {exc})") \
            from None
    if system not in ("lps", "ras"):
        raise ImageError(f"{path.name}: unknown coordinate system {system!r}")
    if not np.all(np.isfinite(pts)):
        raise ImageError(f"{path.name}: landmark coordinates must be finite numbers")
    return (to_lps(pts, "ras") if system == "ras" else pts), labels


def landmark_transform(template_points: np.ndarray, image_points: np.ndarray, *,
                       scale: bool = True) -> np.ndarray:
    """The 4x4 similarity (``scale``) or rigid placement ``x_image = M x_template`` (LPS mm)
    that best maps corresponding landmarks (least squares, Umeyama); at least three
    landmarks, not on one line."""
    from ..geometry.rigid import kabsch

    a = np.asarray(template_points, float).reshape(-1, 3)
    b = np.asarray(image_points, float).reshape(-1, 3)
    if len(a) != len(b):
        raise ImageError(f"landmarks: {len(a)} template points but {len(b)} image points; "
                         "give the same landmarks in the same order")
    if len(a) < 3:
        raise ImageError(f"landmarks: {len(a)} given; at least 3 (not on one line) are needed")
    for pts, what in ((a, "template"), (b, "image")):
        sv = np.linalg.svd(pts - pts.mean(0), compute_uv=False)
        if sv[1] <= 1e-6 * max(sv[0], 1e-12):
            raise ImageError(f"landmarks: the {what} points lie on one line; a placement "
                             "needs at least 3 landmarks spread in a plane")
    return kabsch(a, b, scale=scale)
