"""Plain mesh files: exact round trips, cleaning against slow references, checks, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from skelmorph.formats import meshes as M
from skelmorph.fsutil import atomic_file
from skelmorph.model import Template, TemplateError


# ----------------------------------------------------------------------------- helpers
def cube(size: float = 20.0, offset=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * size
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v + np.asarray(offset), f


def sphere(radius: float = 25.0, subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions, radius=radius)
    rng = np.random.default_rng(1)
    # values with full double precision, some tiny, some large
    v = m.vertices + rng.normal(size=m.vertices.shape) * 1e-3
    v[0] = [1e-300, -123456.78901234567, 3.0e-17]
    return v, np.asarray(m.faces)


def clean_reference(v: np.ndarray, f: np.ndarray):
    """Slow, obvious cleaning: loops over faces (the kernel's reference)."""
    used_rows = np.unique(f)
    diag = np.linalg.norm(v[used_rows].max(0) - v[used_rows].min(0))
    seen, kept = set(), []
    for i, (a, b, c) in enumerate(f.tolist()):
        if a == b or b == c or a == c:
            continue
        area = 0.5 * np.linalg.norm(np.cross(v[b] - v[a], v[c] - v[a]))
        if area <= M.DEGENERATE_AREA_REL * diag * diag:
            continue
        key = tuple(sorted((a, b, c)))
        if key in seen:
            continue
        seen.add(key)
        kept.append(i)
    ff = f[kept]
    used = sorted(set(ff.ravel().tolist()))
    new = {old: k for k, old in enumerate(used)}
    return v[used], np.array([[new[x] for x in row] for row in ff.tolist()]).reshape(-1, 3)


def report_reference(v: np.ndarray, f: np.ndarray) -> dict:
    """Slow mesh counts with dicts and a union-find."""
    edge_count: dict[tuple[int, int], int] = {}
    for a, b, c in f.tolist():
        for e in ((a, b), (b, c), (c, a)):
            k = (min(e), max(e))
            edge_count[k] = edge_count.get(k, 0) + 1
    parent = list(range(len(v)))

    def find(i):
        while parent[i] != i:
            i = parent[i]
        return i

    for a, b, c in f.tolist():
        for x, y in ((a, b), (a, c)):
            ra, rb = find(x), find(y)
            if ra != rb:
                parent[ra] = rb
    used = set(f.ravel().tolist())
    return {
        "boundary_edges": sum(1 for n in edge_count.values() if n == 1),
        "nonmanifold_edges": sum(1 for n in edge_count.values() if n > 2),
        "watertight": all(n == 2 for n in edge_count.values()),
        "components": len({find(i) for i in used}),
        "duplicate_faces": len(f) - len({tuple(sorted(r)) for r in f.tolist()}),
        "unreferenced_vertices": len(v) - len(used),
    }


def messy_mesh(seed: int):
    """A random mesh with degenerate, repeated and duplicate faces and stray vertices."""
    rng = np.random.default_rng(seed)
    n = 60
    v = rng.uniform(-30, 30, size=(n, 3))
    f = rng.integers(0, n - 5, size=(150, 3))  # the last vertices stay unreferenced
    f[:10, 1] = f[:10, 0]  # repeated index
    f[10:20] = f[20:30][:, ::-1]  # duplicates (other orientation)
    v[50] = (v[f[30, 0]] + v[f[30, 1]]) / 2  # a zero-area face: midpoint of an edge
    f[30, 2] = 50
    return v, f


# ----------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("ext", ["ply", "obj", "vtp", "off"])
def test_round_trip_exact(tmp_path: Path, ext: str):
    v, f = sphere()
    p = M.save_mesh(tmp_path / f"s.{ext}", v, f)
    v2, f2 = M.load_mesh(p, clean=False)
    assert v2.dtype == np.float64 and f2.dtype == np.int64
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(f2, f)
    v3, f3 = M.load_mesh(p)  # nothing to clean: identical
    np.testing.assert_array_equal(v3, v)
    np.testing.assert_array_equal(f3, f)


def test_stl_round_trip_float32(tmp_path: Path):
    v, f = sphere()
    v[0] = v[1] + 5.0  # keep the big outlier out: STL is float32
    p = M.save_mesh(tmp_path / "s.stl", v, f)
    v2, f2 = M.load_mesh(p)
    assert len(v2) == len(v) and len(f2) == len(f)  # coincident STL corners merged
    # the same triangles (as float32 coordinates), in the same order
    np.testing.assert_allclose(v2[f2], v[f], atol=1e-4 * np.abs(v).max())


def test_obj_fast_path_matches_trimesh(tmp_path: Path):
    import trimesh

    v, f = sphere()
    p = M.save_mesh(tmp_path / "s.obj", v, f)
    m = trimesh.load(p, process=False, maintain_order=True)
    v2, f2 = M.load_mesh(p, clean=False)
    np.testing.assert_array_equal(v2, m.vertices)
    np.testing.assert_array_equal(f2, m.faces)
    # polygons and slashes go through trimesh, which triangulates
    q = tmp_path / "quad.obj"
    q.write_text("v 0 0 0\nv 10 0 0\nv 10 10 0\nv 0 10 0\nvn 0 0 1\nf 1//1 2//1 3//1 4//1\n")
    vq, fq = M.load_mesh(q, check_units=True)
    assert fq.shape == (2, 3) and len(vq) == 4
    assert M.mesh_report(vq, fq)["area"] == pytest.approx(100.0)


def test_ply_fast_path_matches_trimesh(tmp_path: Path, monkeypatch):
    """Binary PLY read without trimesh gives what trimesh's reader gives: vertices, faces,
    per-vertex and per-face data, header fields; other PLY (ASCII, polygons) goes to
    trimesh."""
    v, f = sphere()
    pl = np.arange(len(v), dtype=np.int64) % 7
    cl = np.linspace(0.0, 1.0, len(f))
    p = tmp_path / "s.ply"
    M._write_ply(p, v, f, {"label": pl}, {"weight": cl}, comments=['label_names ["a", "b"]'])
    fast = M._read_any(p)
    monkeypatch.setattr(M, "_read_ply_simple", lambda path: None)
    slow = M._read_any(p)
    for a, b in zip(fast[:2], slow[:2], strict=True):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype
    for a, b in zip(fast[2:4], slow[2:4], strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    assert fast[4].keys() == slow[4].keys() == {"label_names"}
    monkeypatch.undo()
    q = tmp_path / "quad.ply"
    q.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                 "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0\n10 0 0\n10 10 0\n0 10 0\n4 0 1 2 3\n")
    assert M._read_ply_simple(q) is None
    vq, fq = M.load_mesh(q)
    assert fq.shape == (2, 3) and M.mesh_report(vq, fq)["area"] == pytest.approx(100.0)


def test_vtp_polygons_are_triangulated(tmp_path: Path):
    import vtk

    pts = vtk.vtkPoints()
    for p in [(0, 0, 0), (10, 0, 0), (10, 10, 0), (0, 10, 0), (5, 15, 0)]:
        pts.InsertNextPoint(p)
    polys = vtk.vtkCellArray()
    polys.InsertNextCell(5, [0, 1, 2, 4, 3])  # a pentagon
    polys.InsertNextCell(3, [0, 1, 3])
    pd = vtk.vtkPolyData()
    pd.SetPoints(pts)
    pd.SetPolys(polys)
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(str(tmp_path / "poly.vtp"))
    w.SetInputData(pd)
    w.SetDataModeToAppended()  # binary appended, like the real data
    w.Write()
    v, f = M.load_mesh(tmp_path / "poly.vtp", clean=False)
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 2, 4], [0, 4, 3], [0, 1, 3]])
    assert M.mesh_report(v, f[:3])["area"] == pytest.approx(125.0)


def test_length_scale_and_units_rule(tmp_path: Path):
    v, f = cube(0.5)  # a 0.5 mm cube, e.g. a 50 cm bone written in metres
    p = M.save_mesh(tmp_path / "m.ply", v, f)
    with pytest.raises(TemplateError, match="looks like metres; pass length_scale=1000"):
        M.load_mesh(p)
    v2, _ = M.load_mesh(p, length_scale=1000)
    np.testing.assert_allclose(v2, v * 1000)
    v3, _ = M.load_mesh(p, check_units=False)
    np.testing.assert_array_equal(v3, v)
    # one small bone (a 3 mm sesamoid) passes; a skeleton that small does not
    M.save_mesh(tmp_path / "s.ply", v * 6, f)
    assert np.ptp(M.load_mesh(tmp_path / "s.ply")[0], axis=0).max() == pytest.approx(3.0)
    with pytest.raises(TemplateError, match="skeleton.*looks like metres"):
        M.load_bones(tmp_path)


# ----------------------------------------------------------------------------- cleaning
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clean_matches_reference(seed: int):
    v, f = messy_mesh(seed)
    got_v, got_f, kv, kf = M.clean_mesh(v, f, return_maps=True)
    ref_v, ref_f = clean_reference(v, f)
    np.testing.assert_array_equal(got_v, ref_v)
    np.testing.assert_array_equal(got_f, ref_f)
    np.testing.assert_array_equal(v[kv], got_v)
    assert len(kf) == len(got_f) < len(f)
    rep = M.mesh_report(got_v, got_f)
    assert rep["degenerate_faces"] == 0 and rep["duplicate_faces"] == 0
    assert rep["unreferenced_vertices"] == 0


@pytest.mark.parametrize("seed", [0, 3])
def test_report_matches_reference(seed: int):
    v, f = messy_mesh(seed)
    rep = M.mesh_report(v, f)
    ref = report_reference(v, f)
    for k, val in ref.items():
        assert rep[k] == val, k
    assert rep["n_vertices"] == len(v) and rep["n_faces"] == len(f)
    assert rep["degenerate_faces"] >= 11  # 10 repeated indices + the midpoint face


def test_report_on_simple_shapes():
    v, f = cube()
    rep = M.mesh_report(v, f)
    assert rep["watertight"] and rep["components"] == 1 and rep["boundary_edges"] == 0
    assert rep["area"] == pytest.approx(6 * 400.0)
    v2, f2 = cube(offset=(100, 0, 0))
    both_v, both_f = np.vstack([v, v2]), np.vstack([f, f2 + 8])
    assert M.mesh_report(both_v, both_f)["components"] == 2
    open_rep = M.mesh_report(v, f[1:])
    assert open_rep["boundary_edges"] == 3 and not open_rep["watertight"]
    # a fin on edge (0, 1): that edge has three faces
    fin_v = np.vstack([v, [[-5, -5, 10]]])
    fin_f = np.vstack([f, [[0, 1, 8]]])
    assert M.mesh_report(fin_v, fin_f)["nonmanifold_edges"] == 1


def test_real_zero_area_faces_removed(lowerlimb: Path):
    p = lowerlimb / "automatic_JIA_MRI_Geometries" / "femur_r.obj"
    v0, f0 = M.load_mesh(p, clean=False)
    rep0 = M.mesh_report(v0, f0)
    assert rep0["degenerate_faces"] > 400  # the data README: ~500 zero-area faces
    v, f = M.load_mesh(p)
    dup = M.mesh_report(v0, f0[~M._degenerate_mask(v0, f0)])["duplicate_faces"]
    assert len(f0) - len(f) == rep0["degenerate_faces"] + dup
    rep = M.mesh_report(v, f)
    assert rep["degenerate_faces"] == 0 and rep["unreferenced_vertices"] == 0
    assert rep["area"] == pytest.approx(rep0["area"], rel=1e-9)  # zero-area faces only


def test_real_vtp_reads_like_vtk(lowerlimb: Path):
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    p = lowerlimb / "manual_ICL_MRI_Geometries" / "talus_r.vtp"
    r = vtk.vtkXMLPolyDataReader()
    r.SetFileName(str(p))
    r.Update()
    pts = vtk_to_numpy(r.GetOutput().GetPoints().GetData()).astype(float)
    v, f = M.load_mesh(p, clean=False)
    np.testing.assert_array_equal(v, pts)
    assert f.shape == (r.GetOutput().GetNumberOfPolys(), 3)


# ----------------------------------------------------------------------------- checks
def test_check_surface():
    v, f = cube()
    assert M.check_surface(v, f, "cube", allow_open=False, allow_nonmanifold=False)["watertight"]
    with pytest.raises(TemplateError, match="open: 3 boundary edges"):
        M.check_surface(v, f[1:], "lid", allow_open=False)
    M.check_surface(v, f[1:], "lid")  # open is allowed by default
    fin_v, fin_f = np.vstack([v, [[-5, -5, 10]]]), np.vstack([f, [[0, 1, 8]]])
    with pytest.raises(TemplateError, match="1 non-manifold edges"):
        M.check_surface(fin_v, fin_f, "fin", allow_nonmanifold=False)
    with pytest.raises(TemplateError, match="empty"):
        M.check_surface(np.zeros((0, 3)), np.zeros((0, 3), int), "nothing")
    bad = v.copy()
    bad[2] = np.nan
    with pytest.raises(TemplateError, match="1 vertices have NaN"):
        M.check_surface(bad, f, "nan")


# ----------------------------------------------------------------------------- bad files
def test_bad_inputs(tmp_path: Path):
    with pytest.raises(TemplateError, match="not found"):
        M.load_mesh(tmp_path / "absent.ply")
    (tmp_path / "x.xyz").write_text("1 2 3\n")
    with pytest.raises(TemplateError, match="unknown mesh format"):
        M.load_mesh(tmp_path / "x.xyz")
    (tmp_path / "junk.ply").write_bytes(b"\x00\x01garbage" * 10)
    with pytest.raises(TemplateError, match="junk.ply"):
        M.load_mesh(tmp_path / "junk.ply")
    (tmp_path / "junk.vtp").write_text("<VTKFile nope")
    with pytest.raises(TemplateError, match="junk.vtp"):
        M.load_mesh(tmp_path / "junk.vtp")
    (tmp_path / "empty.obj").write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(TemplateError, match="empty"):
        M.load_mesh(tmp_path / "empty.obj")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 10 0 0\nv nan 10 0\nf 1 2 3\n")
    with pytest.raises(TemplateError, match="NaN/inf"):
        M.load_mesh(tmp_path / "nan.obj")
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 10 0 0\nv 20 0 0\nf 1 2 3\n")
    with pytest.raises(TemplateError, match="degenerate"):
        M.load_mesh(tmp_path / "flat.obj")
    with pytest.raises(TemplateError, match="cannot write"):
        M.save_mesh(tmp_path / "a.xyz", *cube())
    with pytest.raises(TemplateError, match="does not exist"):
        M.save_mesh(tmp_path / "a.ply", np.zeros((3, 3)), [[0, 1, 3]])


def test_save_is_atomic(tmp_path: Path, monkeypatch):
    v, f = cube()
    target = M.save_mesh(tmp_path / "c.ply", v, f)
    before = target.read_bytes()

    def broken(path, *a, **k):
        Path(path).write_bytes(b"half")
        raise OSError("disk full")

    monkeypatch.setattr(M, "_write_ply", broken)
    with pytest.raises(OSError):
        M.save_mesh(target, v * 2, f)
    assert target.read_bytes() == before  # old file intact
    with pytest.raises(OSError):
        M.save_mesh(tmp_path / "new.ply", v, f)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.ply"]  # no temp file left


# ----------------------------------------------------------------------------- bones
def test_bones_round_trip(tmp_path: Path):
    v1, f1 = cube()
    v2, f2 = sphere()
    t = Template.from_bones([("femur", v1, f1), ("tibia", v2, f2)])
    paths = M.save_bones(t, tmp_path / "bones", ext="obj")
    assert [p.name for p in paths] == ["femur.obj", "tibia.obj"]
    t2 = M.load_bones(tmp_path / "bones")
    assert t2.bone_names == ["femur", "tibia"]
    np.testing.assert_array_equal(t2.rest, t.rest)
    np.testing.assert_array_equal(t2.faces, t.faces)
    t3 = M.load_bones({"b": paths[1], "a": paths[0]})
    assert t3.bone_names == ["b", "a"]
    t3.validate()


def test_bones_errors(tmp_path: Path):
    with pytest.raises(TemplateError, match="not found"):
        M.load_bones(tmp_path / "nope")
    (tmp_path / "d").mkdir()
    with pytest.raises(TemplateError, match="no mesh files"):
        M.load_bones(tmp_path / "d")
    v, f = cube(0.01)  # metres
    M.save_mesh(tmp_path / "d" / "a.ply", v, f)
    M.save_mesh(tmp_path / "d" / "b.ply", v + 0.001, f)
    with pytest.raises(TemplateError, match="looks like metres"):
        M.load_bones(tmp_path / "d")
    t = M.load_bones(tmp_path / "d", length_scale=1000)
    assert np.ptp(t.rest, axis=0).max() == pytest.approx(11.0)
    M.save_mesh(tmp_path / "d" / "a.obj", v, f)
    with pytest.raises(TemplateError, match="two files"):
        M.load_bones(tmp_path / "d")
    t.bone_names[0] = "a/b"
    with pytest.raises(TemplateError, match="not a valid file name"):
        M.save_bones(t, tmp_path / "out")


@pytest.mark.parametrize("ext", ["vtp", "ply"])
def test_labelled_mesh_round_trip(tmp_path: Path, ext: str):
    v1, f1 = cube()
    v2, f2 = sphere()
    v3, f3 = cube(offset=(200, 0, 0))
    t = Template.from_bones([("pelvis", v1, f1), ("femur_r", v2, f2), ("tibia_r", v3, f3)])
    p = M.save_labelled_mesh(t, tmp_path / f"all.{ext}")
    t2 = M.load_labelled_mesh(p)
    assert t2.bone_names == t.bone_names
    np.testing.assert_array_equal(t2.rest, t.rest)
    np.testing.assert_array_equal(t2.faces, t.faces)
    np.testing.assert_array_equal(t2.vertex_bone, t.vertex_bone)
    with pytest.raises(TemplateError, match="no point or cell data named 'tissue'"):
        M.load_labelled_mesh(p, label="tissue")


def test_labelled_mesh_cell_and_string_labels(tmp_path: Path):
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk

    # two cubes sharing vertex indices across a label boundary, labels on cells as strings
    v, f = cube()
    pd = vtk.vtkPolyData()
    pts = vtk.vtkPoints()
    pts.SetData(numpy_to_vtk(v))
    pd.SetPoints(pts)
    cells = vtk.vtkCellArray()
    for tri in f:
        cells.InsertNextCell(3, [int(x) for x in tri])
    pd.SetPolys(cells)
    names = vtk.vtkStringArray()
    names.SetName("bone")
    for k in range(len(f)):
        names.InsertNextValue("lid" if k < 2 else "box")
    pd.GetCellData().AddArray(names)
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(str(tmp_path / "s.vtp"))
    w.SetInputData(pd)
    w.Write()
    t = M.load_labelled_mesh(tmp_path / "s.vtp")
    assert t.bone_names == ["lid", "box"]
    assert len(t.bone_faces("lid")) == 2 and len(t.bone_faces("box")) == 10
    assert t.n_vertices == 4 + 8  # the lid's 4 corners are duplicated
    t.validate()
    # point labels that disagree inside a triangle are an error
    pl = np.zeros(len(v), int)
    pl[0] = 1
    with atomic_file(tmp_path / "p.ply") as staged:
        M._write_ply(staged, v, f, {"bone": pl})
    with pytest.raises(TemplateError, match="join vertices of different"):
        M.load_labelled_mesh(tmp_path / "p.ply")
