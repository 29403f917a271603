"""Plain surface meshes: STL, PLY, OBJ, OFF and VTP in, the same out (millimetres).

Reading keeps the file's vertex and face order (trimesh with ``process=False``; VTP
through ``vtk``), converts coordinates to float64 and multiplies them by
``length_scale`` (source units -> mm: 1000 for metres, 10 for cm, 1 for mm).

Cleaning (``clean=True``) removes, in this order, faces that repeat a vertex index,
faces of (numerically) zero area (``area <= DEGENERATE_AREA_REL * L^2`` with ``L`` the
diagonal of the mesh's bounding box), repeated faces (same three vertices in any
order; the first is kept) and vertices that no face references. STL stores every
triangle on its own, so for STL exactly coincident vertices are merged first.

Units check (the bone-size rule): a skeleton whose bounding box is below
``MIN_EXTENT_MM`` (5 mm) along its longest side after scaling is almost surely in
metres (a whole skeleton in metres spans about 0.1-2 units), and so is a single
bone mesh below ``MIN_BONE_EXTENT_MM`` (1 mm: a femur in metres spans 0.45 units,
while the smallest real bones, ear ossicles and sesamoids, span a few mm). The
loaders then raise ``TemplateError`` saying "looks like metres; pass
length_scale=1000". Pass ``check_units=False`` for a truly tiny object.

Writing (:func:`save_mesh`) goes to a temporary file in the target folder and is
renamed into place, so a failure never leaves a half-written file. Float64 is kept
where the format allows it: binary PLY (``double`` properties), OBJ and VTP (ASCII,
17 significant digits, which read back as the same double); STL is float32 by
definition; OFF is written like OBJ.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..fsutil import atomic_file
from ..model import Template, TemplateError

MESH_EXTENSIONS = (".stl", ".ply", ".obj", ".off", ".vtp")
MIN_EXTENT_MM = 5.0  # a whole skeleton
MIN_BONE_EXTENT_MM = 1.0  # one bone mesh
DEGENERATE_AREA_REL = 1e-12

__all__ = [
    "MESH_EXTENSIONS",
    "MIN_BONE_EXTENT_MM",
    "MIN_EXTENT_MM",
    "check_surface",
    "check_units",
    "clean_mesh",
    "load_bones",
    "load_labelled_mesh",
    "load_mesh",
    "mesh_report",
    "save_bones",
    "save_labelled_mesh",
    "save_mesh",
]


# ----------------------------------------------------------------------------- reading
def _read_vtp(path: Path) -> tuple[np.ndarray, np.ndarray, dict, dict, dict]:
    """Read a VTP file with vtk: (points, triangles, point_data, cell_data, field_data).

    Polygons are fan-triangulated (cell data repeated per triangle), strips go through
    ``vtkTriangleFilter``; lines and vertex cells are ignored.
    """
    try:
        import vtk  # noqa: F401
        from vtk.util.numpy_support import vtk_to_numpy
    except ImportError:  # pragma: no cover - vtk is a declared optional dependency
        raise TemplateError(
            f"{path.name}: reading VTP needs the 'vtk' package: pip install vtk"
        ) from None
    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(path))
    # vtk prints its own errors; silence them and check the result instead.
    prev = vtk.vtkObject.GetGlobalWarningDisplay()
    vtk.vtkObject.GlobalWarningDisplayOff()
    try:
        reader.Update()
        pd = reader.GetOutput()
        if reader.GetErrorCode() != 0 or pd is None or pd.GetPoints() is None:
            raise TemplateError(f"{path.name}: not a readable VTP (VTK PolyData) file")
        if pd.GetNumberOfStrips() > 0:
            tri = vtk.vtkTriangleFilter()
            tri.SetInputData(pd)
            tri.PassLinesOff()
            tri.PassVertsOff()
            tri.Update()
            pd = tri.GetOutput()
    finally:
        vtk.vtkObject.SetGlobalWarningDisplay(prev)

    def arrays(data) -> dict:
        out = {}
        for k in range(data.GetNumberOfArrays()):
            arr = data.GetAbstractArray(k)
            name = arr.GetName() or f"array{k}"
            if isinstance(arr, vtk.vtkStringArray):
                out[name] = np.array([arr.GetValue(i) for i in range(arr.GetNumberOfValues())])
            else:
                out[name] = vtk_to_numpy(arr)
        return out

    points = vtk_to_numpy(pd.GetPoints().GetData()).astype(np.float64)
    polys = pd.GetPolys()
    offsets = vtk_to_numpy(polys.GetOffsetsArray()).astype(np.int64)
    conn = vtk_to_numpy(polys.GetConnectivityArray()).astype(np.int64)
    cell_data_all = arrays(pd.GetCellData())
    # cells are ordered verts, lines, polys, strips: keep the rows of the polys
    n_before = pd.GetNumberOfVerts() + pd.GetNumberOfLines()
    n_polys = polys.GetNumberOfCells()
    cell_data = {k: v[n_before:n_before + n_polys] for k, v in cell_data_all.items()}
    faces, face_cell = _triangulate_polygons(offsets, conn, path.name)
    cell_data = {k: v[face_cell] for k, v in cell_data.items()}
    return points, faces, arrays(pd.GetPointData()), cell_data, arrays(pd.GetFieldData())


def _triangulate_polygons(offsets: np.ndarray, conn: np.ndarray, name: str):
    """Fan-triangulate polygons given CSR ``offsets``/``conn``; returns (faces, source cell)."""
    sizes = np.diff(offsets)
    if len(sizes) == 0:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    if np.any(sizes < 3):
        raise TemplateError(
            f"{name}: {int(np.sum(sizes < 3))} polygon cells have fewer than 3 vertices "
            "and cannot be triangulated: remove them"
        )
    if np.all(sizes == 3):
        return conn.reshape(-1, 3), np.arange(len(sizes))
    # fan: (v0, v_k, v_k+1) for k = 1 .. size-2, vectorised over all polygons
    n_tri = sizes - 2
    cell = np.repeat(np.arange(len(sizes)), n_tri)
    k = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    start = offsets[:-1][cell]
    faces = np.stack([conn[start], conn[start + k], conn[start + k + 1]], axis=1)
    return faces, cell


def _read_trimesh(path: Path):
    """Read STL/PLY/OBJ/OFF with trimesh, order kept; returns the Trimesh."""
    import trimesh

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # trimesh's texture guesses
            mesh = trimesh.load(str(path), process=False, force="mesh", maintain_order=True)
    except Exception as exc:  # trimesh raises many types for broken files
        raise TemplateError(f"{path.name}: cannot read mesh ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0] if str(exc) else 'no detail'}); "
                            "check that the file is a valid mesh") from None
    if not hasattr(mesh, "vertices") or not hasattr(mesh, "faces"):
        raise TemplateError(f"{path.name}: no triangle mesh found in the file")
    return mesh


def _read_obj_simple(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """Fast path for OBJ files of ``v x y z`` and triangle ``f a b c`` lines.

    Returns ``None`` (use trimesh) for anything else: polygons, negative indices,
    vertex colours or weights.
    """
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except (UnicodeDecodeError, OSError):
        return None
    v_rows, f_rows = [], []
    for line in text.splitlines():
        if line.startswith("v "):
            v_rows.append(line[2:])
        elif line.startswith("f "):
            f_rows.append(line[2:])
    try:
        v = np.array(" ".join(v_rows).split(), dtype=np.float64)
        tokens = " ".join(f_rows).split()
        if any("/" in tok for tok in tokens[:3]):
            tokens = [tok.split("/", 1)[0] for tok in tokens]
        f = np.array(tokens, dtype=np.int64)
    except ValueError:
        return None
    if len(v) != 3 * len(v_rows) or len(f) != 3 * len(f_rows) or (len(f) and f.min() < 1):
        return None
    return v.reshape(-1, 3), f.reshape(-1, 3) - 1


def _read_any(path: Path):
    """(vertices, faces, point_data, cell_data, field_data) of any supported file."""
    path = Path(path)
    if not path.is_file():
        raise TemplateError(f"mesh file not found: {path}")
    ext = path.suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise TemplateError(
            f"{path.name}: unknown mesh format {ext!r}; use one of {', '.join(MESH_EXTENSIONS)}"
        )
    if ext == ".vtp":
        return _read_vtp(path)
    if ext == ".obj":
        simple = _read_obj_simple(path)
        if simple is not None:
            return *simple, {}, {}, {}
    if ext == ".ply":
        simple = _read_ply_simple(path)
        if simple is not None:
            return simple
    mesh = _read_trimesh(path)
    v = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if f.size and (f.ndim != 2 or f.shape[1] != 3):
        raise TemplateError(f"{path.name}: faces are not triangles and could not be "
                            "triangulated: triangulate the mesh first")
    f = f.reshape(-1, 3)
    point_data, cell_data, field_data = {}, {}, {}
    raw = getattr(mesh, "metadata", {}).get("_ply_raw")
    if raw:
        for elem, key, target in (("vertex", len(v), point_data), ("face", len(f), cell_data)):
            if elem in raw:
                data = raw[elem]["data"]
                items = ([(k, data[k]) for k in data.dtype.names]
                         if isinstance(data, np.ndarray) and data.dtype.names else
                         list(data.items()) if isinstance(data, dict) else [])
                for name, val in items:
                    if name in ("x", "y", "z", "vertex_indices", "vertex_index"):
                        continue
                    val = np.asarray(val)
                    if len(val) == key:
                        target[name] = val.ravel() if val.ndim > 1 and val.shape[1] == 1 else val
    if ext == ".ply":
        field_data.update(_ply_comment_fields(path))
    if ext == ".stl":
        v, f = _merge_coincident(v, f)
    return v, f, point_data, cell_data, field_data


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


def _read_ply_simple(path: Path):
    """Fast path for binary little-endian PLY of triangles (what :func:`_write_ply` writes:
    scalar vertex properties with ``x y z``, a face list of 3 indices, scalar face
    properties), without importing trimesh; ``None`` (use trimesh) for anything else.
    Returns what :func:`_read_any` returns; ``tests/test_meshes.py`` checks it against
    the trimesh path."""
    try:
        with open(path, "rb") as fh:
            if fh.readline().strip() != b"ply":
                return None
            lines = []
            for _ in range(400):
                line = fh.readline()
                if not line:
                    return None
                line = line.strip().decode("ascii")
                if line == "end_header":
                    break
                lines.append(line.split())
            else:
                return None
            body = fh.read()
    except (OSError, UnicodeDecodeError):
        return None
    if ["format", "binary_little_endian", "1.0"] not in lines:
        return None
    elements: list[tuple[str, int, list]] = []
    for words in lines:
        if words[0] == "element" and len(words) == 3:
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            elements[-1][2].append(words[1:])
    if [e[0] for e in elements] != ["vertex", "face"]:
        return None
    (_, nv, vprops), (_, nf, fprops) = elements
    try:
        vdt = [(name, "<" + _PLY_TYPES[kind]) for kind, name in vprops]
        lst = fprops[0]
        if lst[0] != "list" or lst[3] not in ("vertex_indices", "vertex_index"):
            return None
        fdt = [("n", "<" + _PLY_TYPES[lst[1]]), ("i", "<" + _PLY_TYPES[lst[2]], (3,))]
        fdt += [(name, "<" + _PLY_TYPES[kind]) for kind, name in fprops[1:]]
    except (KeyError, IndexError, ValueError):
        return None
    vdt, fdt = np.dtype(vdt), np.dtype(fdt)
    if not {"x", "y", "z"} <= set(vdt.names):
        return None
    if len(body) < nv * vdt.itemsize + nf * fdt.itemsize:
        return None
    vrec = np.frombuffer(body, dtype=vdt, count=nv)
    frec = np.frombuffer(body, dtype=fdt, count=nf, offset=nv * vdt.itemsize)
    if nf and not np.all(frec["n"] == 3):
        return None  # polygons: trimesh triangulates them
    v = np.column_stack([vrec["x"], vrec["y"], vrec["z"]]).astype(np.float64)
    f = frec["i"].astype(np.int64).reshape(-1, 3)
    point_data = {n: vrec[n].copy() for n in vdt.names if n not in ("x", "y", "z")}
    cell_data = {n: frec[n].copy() for n in fdt.names if n not in ("n", "i")}
    return v, f, point_data, cell_data, _ply_comment_fields(path)


def _ply_comment_fields(path: Path) -> dict:
    """Fields written as ``comment <name> <json>`` lines in a PLY header."""
    out = {}
    with open(path, "rb") as fh:
        for _ in range(200):
            line = fh.readline()
            if not line or line.strip() == b"end_header":
                break
            m = re.match(rb"comment\s+(\S+)\s+(\[.*\])\s*$", line)
            if m:
                try:
                    out[m.group(1).decode()] = np.array(json.loads(m.group(2).decode()))
                except (ValueError, UnicodeDecodeError):
                    pass
    return out


def _merge_coincident(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge exactly coincident vertices (first occurrence order kept)."""
    if len(v) == 0:
        return v, f
    _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return v[first[order]], rank[inverse.ravel()][f]


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas ``|(b - a) x (c - a)| / 2`` (units of the vertices, squared)."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def _used_mask(n: int, faces: np.ndarray) -> np.ndarray:
    """Boolean mask of the ``n`` vertices that some face references."""
    mask = np.zeros(n, bool)
    mask[faces.ravel()] = True
    return mask


def _row_keys(rows: np.ndarray, n: int) -> np.ndarray:
    """One integer (or, for huge ``n``, one void) key per row of small non-negative ints."""
    k = rows.shape[1]
    if n ** k < 2 ** 62:
        key = np.zeros(len(rows), np.int64)
        for c in range(k):
            key = key * n + rows[:, c]
        return key
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    return rows.view(np.dtype((np.void, 8 * k))).ravel()


def _degenerate_mask(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces that repeat an index or whose area is <= DEGENERATE_AREA_REL * diag^2."""
    if len(faces) == 0:
        return np.zeros(0, bool)
    rep = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    used = vertices[_used_mask(len(vertices), faces)]
    diag = float(np.linalg.norm(np.ptp(used, axis=0))) if len(used) else 0.0
    return rep | (face_areas(vertices, faces) <= DEGENERATE_AREA_REL * diag * diag)


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, *, return_maps: bool = False):
    """Remove degenerate and repeated faces and unreferenced vertices.

    Returns ``(vertices, faces)`` or, with ``return_maps``, also ``(kept_vertices,
    kept_faces)``: the indices into the input of the vertices and faces that remain.
    Order of what remains is kept.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    keep = ~_degenerate_mask(v, f)
    if keep.any():
        idx = np.flatnonzero(keep)
        _, first = np.unique(_row_keys(np.sort(f[idx], axis=1), len(v)), return_index=True)
        dup_free = np.zeros(len(f), bool)
        dup_free[idx[first]] = True
        keep &= dup_free
    kept_faces = np.flatnonzero(keep)
    f = f[kept_faces]
    kept_vertices = np.flatnonzero(_used_mask(len(v), f))
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[kept_vertices] = np.arange(len(kept_vertices))
    out = (v[kept_vertices], remap[f])
    return (*out, kept_vertices, kept_faces) if return_maps else out


def check_units(vertices: np.ndarray, what: str, minimum: float = MIN_EXTENT_MM) -> None:
    """Raise if the bounding box's longest side is below ``minimum`` mm (metres?)."""
    if len(vertices) == 0:
        return
    extent = float(np.ptp(vertices, axis=0).max())
    if extent < minimum:
        raise TemplateError(
            f"{what} spans only {extent:.3g} mm (< {minimum:g} mm): it looks like metres; "
            "pass length_scale=1000 (or check_units=False for a truly tiny object)"
        )


def _finite_or_raise(v: np.ndarray, what: str) -> None:
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise TemplateError(
            f"{what}: {int(bad.sum())} vertices have NaN/inf coordinates: repair or remove them"
        )


def _load(path, clean: bool, length_scale: float, check_units_: bool):
    """Shared body of the loaders: returns (v, f, point_data, cell_data, field_data)."""
    path = Path(path)
    v, f, pdata, cdata, fdata = _read_any(path)
    if len(v) == 0 or len(f) == 0:
        raise TemplateError(f"{path.name}: the mesh is empty ({len(v)} vertices, {len(f)} "
                            "triangles): check the file")
    if f.min() < 0 or f.max() >= len(v):
        raise TemplateError(f"{path.name}: a face indexes a vertex that does not exist")
    _finite_or_raise(v, path.name)
    if not (np.isfinite(length_scale) and length_scale > 0):
        raise TemplateError(f"length_scale must be a positive number (got {length_scale})")
    v = v * float(length_scale) if length_scale != 1.0 else v
    if clean:
        v, f, kv, kf = clean_mesh(v, f, return_maps=True)
        pdata = {k: a[kv] for k, a in pdata.items()}
        cdata = {k: a[kf] for k, a in cdata.items()}
        if len(f) == 0:
            raise TemplateError(f"{path.name}: every triangle is degenerate (zero area): "
                                "check the file")
    if check_units_:
        check_units(v, path.name, MIN_BONE_EXTENT_MM)
    return v, f, pdata, cdata, fdata


def load_mesh(path, *, clean: bool = True, length_scale: float = 1.0,
              check_units: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Read one triangle mesh; returns ``(vertices (n,3) float64 mm, faces (m,3) int64)``.

    Parameters
    ----------
    path : STL, PLY, OBJ, OFF or VTP file.
    clean : remove degenerate/repeated faces and unreferenced vertices (see module doc).
    length_scale : multiply coordinates by this to get mm (1000 for metres).
    check_units : apply the bone-size rule (extent >= 1 mm for one mesh, see module doc).
    """
    v, f, *_ = _load(path, clean, length_scale, check_units)
    return v, f


# ----------------------------------------------------------------------------- writing
def _check_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise TemplateError(f"save_mesh needs vertices (n,3) and faces (m,3), got {v.shape} and "
                            f"{f.shape}")
    f = f.astype(np.int64)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise TemplateError("save_mesh: a face indexes a vertex that does not exist")
    return v, f


def _write_ply(path: Path, v, f, point_data=None, cell_data=None, comments=()) -> None:
    """Binary little-endian PLY: double x y z, int vertex_indices, optional int/float props."""
    point_data, cell_data = point_data or {}, cell_data or {}

    def prop(name, arr):
        kind = "int" if np.issubdtype(arr.dtype, np.integer) else "double"
        return f"property {kind} {name}\n", (np.int32 if kind == "int" else np.float64)

    header = ["ply\n", "format binary_little_endian 1.0\n", "comment written by skelmorph\n"]
    header += [f"comment {c}\n" for c in comments]
    header.append(f"element vertex {len(v)}\n")
    header += [f"property double {c}\n" for c in "xyz"]
    vdt = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    for name, arr in point_data.items():
        line, dt = prop(name, arr)
        header.append(line)
        vdt.append((name, np.dtype(dt).newbyteorder("<")))
    header.append(f"element face {len(f)}\n")
    header.append("property list uchar int vertex_indices\n")
    fdt = [("n", "u1"), ("i", "<i4", (3,))]
    for name, arr in cell_data.items():
        line, dt = prop(name, arr)
        header.append(line)
        fdt.append((name, np.dtype(dt).newbyteorder("<")))
    header.append("end_header\n")
    vrec = np.empty(len(v), dtype=vdt)
    vrec["x"], vrec["y"], vrec["z"] = v[:, 0], v[:, 1], v[:, 2]
    for name, arr in point_data.items():
        vrec[name] = arr
    frec = np.empty(len(f), dtype=fdt)
    frec["n"] = 3
    frec["i"] = f
    for name, arr in cell_data.items():
        frec[name] = arr
    with open(path, "wb") as fh:
        fh.write("".join(header).encode("ascii"))
        fh.write(vrec.tobytes())
        fh.write(frec.tobytes())


def _fmt_rows(a: np.ndarray, prefix: str, fmt: str) -> str:
    """Rows of ``a`` as text lines ``prefix a0 a1 ...``, each value formatted by ``fmt``.

    Floats are written ``%.17g``, which reads back as exactly the same double.
    """
    a = np.asarray(a)
    if a.ndim == 1:
        a = a[:, None]
    if a.size == 0:
        return ""
    values = (a.astype(np.int64) if fmt == "%d" else a.astype(np.float64)).ravel().tolist()
    line = prefix + " ".join([fmt] * a.shape[1]) + "\n"
    return (line * a.shape[0]) % tuple(values)


def write_obj(path: Path, v, f) -> None:
    """Plain ASCII OBJ of vertices ``v`` (N, 3, as given, usually mm) and triangles ``f``
    (written in place, not atomically: :func:`save_mesh` is the atomic writer)."""
    with open(path, "w", encoding="ascii") as fh:
        fh.write("# written by skelmorph (units as given, usually mm)\n")
        fh.write(_fmt_rows(v, "v ", "%.17g"))
        fh.write(_fmt_rows(f + 1, "f ", "%d"))


def _write_off(path: Path, v, f) -> None:
    with open(path, "w", encoding="ascii") as fh:
        fh.write(f"OFF\n{len(v)} {len(f)} 0\n")
        fh.write(_fmt_rows(v, "", "%.17g"))
        fh.write(_fmt_rows(np.column_stack([np.full(len(f), 3), f]), "", "%d"))


def _write_stl(path: Path, v, f) -> None:
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    with open(path, "wb") as fh:
        fh.write(trimesh.exchange.stl.export_stl(mesh))


def _vtk_array_xml(name: str, arr: np.ndarray, ncomp: int = 1) -> str:
    if arr.dtype.kind in "US":
        raise TemplateError(f"VTP data array {name!r}: string values are written as field data "
                            "only")
    if np.issubdtype(arr.dtype, np.integer):
        kind, fmt = "Int64", "%d"
    else:
        kind, fmt = "Float64", "%.17g"
    text = _fmt_rows(np.asarray(arr).reshape(-1, ncomp), "", fmt)
    return (f'<DataArray type="{kind}" Name="{name}" NumberOfComponents="{ncomp}" '
            f'format="ascii">\n{text}</DataArray>\n')


def write_vtp(path: Path, v, f, point_data=None, cell_data=None, field_data=None) -> None:
    """ASCII VTP (readable by OpenSim 4 / Simbody and by vtk), Float64 points, with optional
    point, cell and (string) field data (written in place, not atomically)."""
    from xml.sax.saxutils import escape

    point_data, cell_data, field_data = point_data or {}, cell_data or {}, field_data or {}
    parts = ['<?xml version="1.0"?>\n',
             '<VTKFile type="PolyData" version="0.1" byte_order="LittleEndian">\n<PolyData>\n']
    if field_data:
        parts.append("<FieldData>\n")
        for name, vals in field_data.items():
            vals = [str(x) for x in vals]
            # vtkStringArray in ASCII: each string as its characters' codes, 0-terminated
            codes = " ".join(" ".join(str(b) for b in s.encode("utf-8")) + " 0" for s in vals)
            parts.append(f'<DataArray type="String" Name="{escape(name)}" '
                         f'NumberOfTuples="{len(vals)}" format="ascii">\n{codes}\n</DataArray>\n')
        parts.append("</FieldData>\n")
    parts.append(f'<Piece NumberOfPoints="{len(v)}" NumberOfVerts="0" NumberOfLines="0" '
                 f'NumberOfStrips="0" NumberOfPolys="{len(f)}">\n')
    parts.append("<PointData>\n" + "".join(_vtk_array_xml(k, a) for k, a in point_data.items())
                 + "</PointData>\n")
    parts.append("<CellData>\n" + "".join(_vtk_array_xml(k, a) for k, a in cell_data.items())
                 + "</CellData>\n")
    parts.append("<Points>\n" + _vtk_array_xml("Points", v, 3) + "</Points>\n")
    parts.append("<Polys>\n")
    parts.append('<DataArray type="Int64" Name="connectivity" format="ascii">\n'
                 + _fmt_rows(f, "", "%d") + "</DataArray>\n")
    parts.append('<DataArray type="Int64" Name="offsets" format="ascii">\n'
                 + _fmt_rows(np.arange(1, len(f) + 1).reshape(-1, 1) * 3, "", "%d")
                 + "</DataArray>\n")
    parts.append("</Polys>\n</Piece>\n</PolyData>\n</VTKFile>\n")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("".join(parts))


def save_mesh(path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write one triangle mesh; the format follows the extension (see module doc).

    Coordinates are written as given (the library's unit is mm). Atomic: a temporary
    file in the same folder is renamed onto ``path``. Returns ``path``.
    """
    path = Path(path)
    v, f = _check_arrays(vertices, faces)
    ext = path.suffix.lower()
    writers = {".ply": _write_ply, ".obj": write_obj, ".off": _write_off, ".stl": _write_stl,
               ".vtp": write_vtp}
    if ext not in writers:
        raise TemplateError(f"{path.name}: cannot write mesh format {ext!r}; use one of "
                            f"{', '.join(MESH_EXTENSIONS)}")
    with atomic_file(path) as tmp:
        writers[ext](tmp, v, f)
    return path


# ----------------------------------------------------------------------------- checks
def mesh_report(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Counts that describe a triangle mesh (areas in the vertices' units squared, mm^2).

    Keys: ``n_vertices``, ``n_faces``, ``area``, ``watertight`` (every edge shared by
    exactly two faces), ``nonmanifold_edges`` (edges of > 2 faces), ``boundary_edges``
    (edges of one face), ``components`` (connected through shared vertices, isolated
    vertices not counted), ``degenerate_faces``, ``duplicate_faces``,
    ``unreferenced_vertices``, ``nonfinite_vertices``.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    nonfinite = int((~np.isfinite(v).all(axis=1)).sum())
    rep = {"n_vertices": len(v), "n_faces": len(f), "nonfinite_vertices": nonfinite}
    if len(f) == 0:
        rep.update(area=0.0, watertight=False, nonmanifold_edges=0, boundary_edges=0,
                   components=0, degenerate_faces=0, duplicate_faces=0,
                   unreferenced_vertices=len(v))
        return rep
    n = len(v)
    edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(_row_keys(edges, n), return_counts=True)
    used = np.flatnonzero(_used_mask(n, f))
    adj = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, labels = connected_components(adj, directed=False)
    with np.errstate(invalid="ignore"):
        area = float(np.nansum(face_areas(v, f)))
        degenerate = int(_degenerate_mask(v, f).sum()) if nonfinite == 0 else -1
    rep.update(
        area=area,
        watertight=bool(np.all(counts == 2)),
        nonmanifold_edges=int(np.sum(counts > 2)),
        boundary_edges=int(np.sum(counts == 1)),
        components=len(np.unique(labels[used])),
        degenerate_faces=degenerate,
        duplicate_faces=int(len(f) - len(np.unique(_row_keys(np.sort(f, axis=1), n)))),
        unreferenced_vertices=int(n - len(used)),
    )
    return rep


def check_surface(vertices: np.ndarray, faces: np.ndarray, name: str, *,
                  allow_open: bool = True, allow_nonmanifold: bool = True) -> dict:
    """Check a bone surface; return :func:`mesh_report` or raise a one-line TemplateError.

    Always required: at least one vertex and one triangle, finite coordinates, valid
    indices. On request: closed (no boundary edges) and manifold (no edge of > 2 faces).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        raise TemplateError(f"surface {name!r} is empty ({len(v)} vertices, {len(f)} triangles): "
                            "give it a mesh")
    if f.min() < 0 or f.max() >= len(v):
        raise TemplateError(f"surface {name!r}: a triangle indexes a vertex that does not exist")
    rep = mesh_report(v, f)
    if rep["nonfinite_vertices"]:
        raise TemplateError(f"surface {name!r}: {rep['nonfinite_vertices']} vertices have NaN/inf "
                            "coordinates: repair or remove them")
    if not allow_nonmanifold and rep["nonmanifold_edges"]:
        raise TemplateError(
            f"surface {name!r}: {rep['nonmanifold_edges']} non-manifold edges (shared by > 2 "
            "triangles): repair the mesh (e.g. remove duplicate faces, split the edges)"
        )
    if not allow_open and rep["boundary_edges"]:
        raise TemplateError(
            f"surface {name!r} is open: {rep['boundary_edges']} boundary edges; close the holes "
            "(e.g. trimesh.repair.fill_holes) or pass allow_open=True"
        )
    return rep


# ----------------------------------------------------------------------------- bones
def _bone_files(directory: Path) -> dict[str, Path]:
    files = sorted(p for p in directory.iterdir()
                   if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS)
    if not files:
        raise TemplateError(f"no mesh files ({', '.join(MESH_EXTENSIONS)}) in {directory}")
    out: dict[str, Path] = {}
    for p in files:
        if p.stem in out:
            raise TemplateError(f"bone {p.stem!r} has two files in {directory} "
                                f"({out[p.stem].name}, {p.name}): keep one")
        out[p.stem] = p
    return out


def load_bones(source: Mapping[str, str | os.PathLike] | str | os.PathLike, *,
               length_scale: float = 1.0, clean: bool = True,
               check_units: bool = True) -> Template:
    """A template of bare bones, one mesh per bone (no frames, no joints).

    ``source`` maps bone name -> mesh file (order kept), or is a folder whose mesh
    files are the bones (name = file stem, sorted by name). Coordinates are
    multiplied by ``length_scale`` (to mm); the bone-size rule is applied to the
    whole skeleton.
    """
    if isinstance(source, Mapping):
        files = {str(k): Path(p) for k, p in source.items()}
        where = "the given files"
    else:
        directory = Path(source)
        if not directory.is_dir():
            raise TemplateError(f"bone folder not found: {directory} (give a folder of mesh "
                                "files or a mapping name -> file)")
        files = _bone_files(directory)
        where = str(directory)
    if not files:
        raise TemplateError("load_bones needs at least one bone mesh")
    bones = []
    for name, p in files.items():
        v, f = load_mesh(p, clean=clean, length_scale=length_scale, check_units=False)
        bones.append((name, v, f))
    t = Template.from_bones(
        bones,
        metadata={"source": where, "files": {n: str(p) for n, p in files.items()},
                  "length_scale": float(length_scale)},
    )
    if check_units:
        _check_units_template(t)
    return t


def _check_units_template(t: Template) -> None:
    check_units(t.rest, f"the skeleton ({t.n_bones} bones)")


def load_labelled_mesh(path, label: str = "bone", *, length_scale: float = 1.0,
                       clean: bool = True, check_units: bool = True) -> Template:
    """A template from one mesh whose cells or points carry a bone label.

    The label is the point or cell data array ``label`` (VTP, or a PLY vertex/face
    property); cell data wins when both exist. Integer labels are mapped to names
    through a string field named ``<label>_names`` (VTP field data, or a PLY header
    line ``comment <label>_names ["a", "b"]``) indexed by the label value; without it
    bones are named ``bone_<value>``. String labels are the names. Bones are ordered by
    label value (integers) or by first appearance (strings). With point labels every
    triangle's three vertices must agree; with cell labels shared vertices are
    duplicated so that no triangle spans two bones.
    """
    path = Path(path)
    v, f, pdata, cdata, fdata = _load(path, clean, length_scale, False)
    if label in cdata:
        face_label = np.asarray(cdata[label]).ravel()
    elif label in pdata:
        vl = np.asarray(pdata[label]).ravel()
        face_label = vl[f[:, 0]]
        mixed = (vl[f[:, 1]] != face_label) | (vl[f[:, 2]] != face_label)
        if mixed.any():
            raise TemplateError(
                f"{path.name}: {int(mixed.sum())} triangles join vertices of different "
                f"{label!r} labels: label the cells instead, or split the bones"
            )
    else:
        avail = sorted(set(pdata) | set(cdata))
        raise TemplateError(f"{path.name}: no point or cell data named {label!r}; "
                            f"available: {', '.join(avail) or 'none'}")
    names_field = fdata.get(f"{label}_names")
    if face_label.dtype.kind in "US":
        values = list(dict.fromkeys(face_label.tolist()))
        names = [str(x) for x in values]
    else:
        if face_label.dtype.kind == "f":
            if not np.all(face_label == np.round(face_label)):
                raise TemplateError(f"{path.name}: {label!r} values must be integers or strings")
        face_label = face_label.astype(np.int64)
        values = np.unique(face_label).tolist()
        if names_field is not None:
            names_field = [str(x) for x in np.asarray(names_field).ravel()]
            bad = [x for x in values if not 0 <= x < len(names_field)]
            if bad:
                raise TemplateError(f"{path.name}: label values {bad} have no entry in the "
                                    f"'{label}_names' field ({len(names_field)} names)")
            names = [names_field[x] for x in values]
        else:
            names = [f"bone_{x}" for x in values]
    bones = []
    for val, name in zip(values, names, strict=True):
        sel = f[face_label == val]
        used, local = np.unique(sel, return_inverse=True)
        bones.append((name, v[used], local.reshape(-1, 3)))
    if len(set(names)) != len(names):
        raise TemplateError(f"{path.name}: bone names from {label!r} are not unique")
    t = Template.from_bones(bones, metadata={"source": str(path), "label": label,
                                             "length_scale": float(length_scale)})
    if check_units:
        _check_units_template(t)
    return t


def save_labelled_mesh(template: Template, path, label: str = "bone",
                       positions: np.ndarray | None = None) -> Path:
    """Write all bones as one mesh (VTP or PLY) with integer point and cell ``label``.

    Bone names go in the ``<label>_names`` field (see :func:`load_labelled_mesh`).
    """
    path = Path(path)
    pos = template.rest if positions is None else np.asarray(positions, dtype=np.float64)
    v, f = _check_arrays(pos, template.faces)
    pl = template.vertex_bone.astype(np.int64)
    cl = pl[f[:, 0]]
    ext = path.suffix.lower()
    if ext == ".vtp":
        write = lambda tmp: write_vtp(tmp, v, f, {label: pl}, {label: cl},  # noqa: E731
                                       {f"{label}_names": template.bone_names})
    elif ext == ".ply":
        if any(re.search(r"\s", n) for n in template.bone_names):
            raise TemplateError("PLY label names cannot contain whitespace: use VTP")
        comment = f"{label}_names {json.dumps(template.bone_names)}"
        write = lambda tmp: _write_ply(tmp, v, f, {label: pl}, {label: cl},  # noqa: E731
                                       comments=[comment])
    else:
        raise TemplateError(f"{path.name}: a labelled mesh is written as .vtp or .ply")
    with atomic_file(path) as tmp:
        write(tmp)
    return path


def save_bones(template: Template, directory, ext: str = "ply",
               positions: np.ndarray | None = None) -> list[Path]:
    """Write each bone to ``directory/<bone>.<ext>`` (rest positions unless given).

    Each file is written atomically; bone names must be usable as file names.
    """
    directory = Path(directory)
    ext = "." + ext.lower().lstrip(".")
    if ext not in MESH_EXTENSIONS:
        raise TemplateError(f"cannot write bones as {ext!r}; use one of "
                            f"{', '.join(MESH_EXTENSIONS)}")
    for name in template.bone_names:
        if not name or re.search(r'[\\/:*?"<>|\x00]', name) or name in (".", ".."):
            raise TemplateError(f"bone name {name!r} is not a valid file name: rename the bone")
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for b, name in enumerate(template.bone_names):
        v, f = template.bone_mesh(b, positions)
        out.append(save_mesh(directory / f"{name}{ext}", v, f))
    return out
