"""Issue 15: starting on a new scan (transform files, LPS vs RAS), truth in physical space,
truncated NIfTI, outputs loaded elsewhere (label map + names, meshes LPS / RAS)."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from skelmorph.formats.images import (
    ImageError,
    Volume,
    labels_to_meshes,
    load_image,
    load_transform,
    resample_labels,
    save_image,
)

F = np.diag([-1.0, -1.0, 1.0, 1.0])


def _placement(seed: int = 0) -> np.ndarray:
    from skelmorph.geometry.rotations import rotvec_to_matrix

    rng = np.random.default_rng(seed)
    M = np.eye(4)
    M[:3, :3] = 1.07 * rotvec_to_matrix(rng.normal(0, 0.2, 3))
    M[:3, 3] = rng.normal(0, 20, 3)
    return M


def test_text_matrix_lps_and_ras(tmp_path: Path):
    M = _placement()
    np.savetxt(tmp_path / "lps.txt", M, header="template -> target, LPS mm")
    assert np.allclose(load_transform(tmp_path / "lps.txt"), M)
    # the same placement written in RAS (3D Slicer's scene): x_ras = F x_lps
    np.savetxt(tmp_path / "ras.txt", F @ M @ F)
    got = load_transform(tmp_path / "ras.txt", frame="ras")
    p = np.array([12.0, -30.0, 55.0, 1.0])
    assert np.allclose(got @ p, M @ p)
    assert np.allclose(load_transform(tmp_path / "lps.txt", invert=True), np.linalg.inv(M))


def test_itk_and_slicer_transform_files(tmp_path: Path):
    """An ITK file holds the resampling transform (target -> template, LPS): read with
    SimpleITK it is the inverse of the placement, whatever the centre of rotation."""
    import SimpleITK as sitk

    M = _placement(1)
    inv = np.linalg.inv(M)
    tx = sitk.AffineTransform(3)
    tx.SetCenter((10.0, -5.0, 30.0))
    c = np.array([10.0, -5.0, 30.0])
    tx.SetMatrix(inv[:3, :3].ravel().tolist())
    tx.SetTranslation((inv[:3, 3] + inv[:3, :3] @ c - c).tolist())  # T(x) = A(x-c)+c+t
    for name in ("placed.tfm", "placed.h5"):
        sitk.WriteTransform(tx, str(tmp_path / name))
        assert np.allclose(load_transform(tmp_path / name), M, atol=1e-9)
    # a hand-written ITK text file as 3D Slicer saves a linear transform (LPS, inverse)
    R = inv[:3, :3]
    text = ("#Insight Transform File V1.0\n#Transform 0\n"
            "Transform: AffineTransform_double_3_3\n"
            f"Parameters: {' '.join(map(repr, R.ravel().tolist() + inv[:3, 3].tolist()))}\n"
            "FixedParameters: 0 0 0\n")
    (tmp_path / "Slicer.txt").write_text(text)
    assert np.allclose(load_transform(tmp_path / "Slicer.txt"), M, atol=1e-9)


def test_bad_transform_files(tmp_path: Path):
    (tmp_path / "few.txt").write_text("1 0 0\n0 1 0\n")
    (tmp_path / "words.txt").write_text("a b c d\n")
    (tmp_path / "last.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n1 0 0 1\n")
    for name, msg in (("few.txt", "16 numbers"), ("words.txt", "not a 4x4"),
                      ("last.txt", "last row"), ("missing.tfm", "not found")):
        with pytest.raises(ImageError, match=msg) as info:
            load_transform(tmp_path / name)
        assert "\n" not in str(info.value)


def test_resample_labels_in_physical_space(shared_data: Path):
    """The real label map stored with its i axis reversed (same voxels, other direction)
    resamples back onto the original grid exactly; a loop over voxels agrees."""
    labels = load_image(shared_data / "ct" / "example_ct_totalseg.nii.gz")
    A = labels.affine.copy()
    n = labels.shape[0]
    A[:3, 3] = labels.index_to_world(np.array([n - 1.0, 0, 0]))
    A[:3, 0] = -labels.affine[:3, 0]
    flipped = Volume(np.ascontiguousarray(np.asarray(labels.data)[::-1]), A)
    assert not np.allclose(flipped.affine, labels.affine)
    back = resample_labels(flipped, labels)
    assert np.array_equal(np.asarray(back.data), np.asarray(labels.data))
    # coarser grid: each voxel takes the nearest label (plain loop on a few voxels)
    G = labels.affine.copy()
    G[:3, :3] *= 2.0
    coarse = Volume(np.zeros((60, 50, 55), np.uint8), G)
    out = np.asarray(resample_labels(labels, coarse).data)
    rng = np.random.default_rng(0)
    for idx in rng.integers(0, [60, 50, 55], (50, 3)):
        w = coarse.index_to_world(idx.astype(float))
        j = np.rint(labels.world_to_index(w)).astype(int)
        inside = np.all((j >= 0) & (j < labels.shape))
        want = labels.data[tuple(j)] if inside else 0
        assert out[tuple(idx)] == want


def test_truncated_nifti_is_refused(tmp_path: Path, shared_data: Path):
    src = (shared_data / "ct" / "example_ct_sm.nii.gz").read_bytes()
    cut = tmp_path / "cut.nii.gz"
    cut.write_bytes(src[: len(src) // 2])
    with pytest.raises(ImageError, match="truncated") as info:
        load_image(cut)
    assert "\n" not in str(info.value)
    with pytest.raises(ImageError, match="truncated"):
        load_image(cut, convention_check=False)
    # a complete stream that holds fewer voxels than the header says
    raw = gzip.decompress(src)
    short = tmp_path / "short.nii.gz"
    short.write_bytes(gzip.compress(raw[:-1000]))
    with pytest.raises(ImageError, match="truncated"):
        load_image(short)
    plain = tmp_path / "short.nii"
    plain.write_bytes(raw[:-10])
    with pytest.raises(ImageError, match="truncated"):
        load_image(plain)
    full = tmp_path / "full.nii.gz"
    full.write_bytes(src)
    assert load_image(full).shape == (122, 101, 30)


def test_cli_new_scan_with_transform_truth_and_outputs(shared_data: Path, tmp_path: Path):
    """Real CT: the template (L3 label surface) on another grid frame: the target is the
    same scan stored with its i axis reversed and shifted 40 mm (another scanner frame).
    The CLI starts from a 4x4 RAS text file (a hand placement 3 mm off), compares with
    the label map given on the *original* grid (resampled in physical space), writes a
    label map + names and RAS meshes."""
    from skelmorph.cli import main as cli_main
    from skelmorph.formats.meshes import load_mesh
    from skelmorph.formats.native import save_native
    from skelmorph.model import Template

    ct = load_image(shared_data / "ct" / "example_ct.nii.gz")
    seg_path = shared_data / "ct" / "example_ct_totalseg.nii.gz"
    labels = load_image(seg_path)
    v, f = labels_to_meshes(labels, {29: "vertebrae_L3"})["vertebrae_L3"]
    save_native(Template.from_bones([("vertebrae_L3", v, f)]), tmp_path / "template")
    # the target: same voxels, i axis reversed, origin moved 40 mm
    A = ct.affine.copy()
    A[:3, 3] = ct.index_to_world(np.array([ct.shape[0] - 1.0, 0, 0])) + [0, 0, 40.0]
    A[:3, 0] = -ct.affine[:3, 0]
    target = Volume(np.ascontiguousarray(np.asarray(ct.data)[::-1]), A)
    save_image(target, tmp_path / "target.nii.gz")
    M = np.eye(4)
    M[:3, 3] = [0, 0, 40.0] + np.array([2.0, -2.0, 1.0])  # the placement, 3 mm off
    np.savetxt(tmp_path / "start_ras.txt", F @ M @ F)
    (tmp_path / "ids.json").write_text(json.dumps({"29": "vertebrae_L3"}))
    truth = Volume(np.asarray(labels.data), labels.affine.copy())
    truth.affine[:3, 3] += [0, 0, 40.0]
    save_image(truth, tmp_path / "truth.nii.gz")  # original grid, moved like the scan
    (tmp_path / "cfg.toml").write_text("[segment]\nsigma0_mm = 3.0\n[schedule]\n"
                                       "max_iterations = 8\n")
    out = tmp_path / "out"
    rc = cli_main(["segment", str(tmp_path / "template"), "--reference",
                   str(shared_data / "ct" / "example_ct.nii.gz"),
                   str(tmp_path / "target.nii.gz"), "-o", str(out),
                   "--initial-transform", str(tmp_path / "start_ras.txt"),
                   "--transform-frame", "ras", "--truth", str(tmp_path / "truth.nii.gz"),
                   "--truth-ids", str(tmp_path / "ids.json"), "--config",
                   str(tmp_path / "cfg.toml"), "--no-pictures", "--ras"])
    assert rc == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["truth_resampled"] is True
    assert metrics["mean_distance"] < 1.5  # from a 3 mm start, 3 mm voxels
    assert metrics["verdict"] in ("ok", "suspect")
    assert metrics["mesh_frame"] == "RAS"
    # label map on the target grid, names for 3D Slicer
    lab = load_image(out / "labels.nrrd")
    assert lab.shape == target.shape and np.allclose(lab.affine, target.affine, atol=1e-4)
    assert np.array_equal(np.asarray(lab.data), np.asarray(load_image(
        out / "labels.nii.gz").data))
    table = json.loads((out / "labels.json").read_text())
    assert table["labels"][0]["value"] == 1 and table["labels"][0]["name"] == "vertebrae_L3"
    assert (out / "labels.ctbl").read_text().splitlines()[2].startswith("1 vertebrae_L3 ")
    # the mesh in RAS is the LPS result with x, y negated
    mv, _ = load_mesh(next((out / "meshes").glob("*.ply")))
    from skelmorph.formats.native import load_native

    res = load_native(out / "model")
    assert np.allclose(mv, res.rest * [-1, -1, 1], atol=1e-4)


def test_landmark_files_and_the_landmark_placement(tmp_path: Path):
    """3D Slicer markups (.mrk.json in LPS, .fcsv in RAS) and text landmarks give the same
    LPS points; the least-squares similarity recovers a known placement; bad landmark
    sets are one-line errors."""
    from skelmorph.formats.images import landmark_transform, load_landmarks
    from skelmorph.geometry.rigid import apply

    rng = np.random.default_rng(3)
    src = rng.normal(0, 30, (5, 3))
    M = _placement(1)
    dst = apply(M, src)
    ras = dst * [-1, -1, 1]
    (tmp_path / "a.mrk.json").write_text(json.dumps({"markups": [{
        "type": "Fiducial", "coordinateSystem": "LPS",
        "controlPoints": [{"label": f"p{i}", "position": list(p)} for i, p in enumerate(dst)]}]}))
    lines = ["# Markups fiducial file version = 4.11", "# CoordinateSystem = RAS",
             "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID"]
    lines += [f"vtkMRMLMarkupsFiducialNode_{i},{x},{y},{z},0,0,0,1,1,1,0,p{i},," for i, (x, y, z)
              in enumerate(ras)]
    (tmp_path / "b.fcsv").write_text("\n".join(lines) + "\n")
    np.savetxt(tmp_path / "c.txt", ras, header="RAS text")
    np.savetxt(tmp_path / "src.txt", src, delimiter=",")
    a, labels = load_landmarks(tmp_path / "a.mrk.json")
    b, labels_b = load_landmarks(tmp_path / "b.fcsv")
    c, _ = load_landmarks(tmp_path / "c.txt", frame="ras")
    assert labels == labels_b == [f"p{i}" for i in range(5)]
    assert np.allclose(a, dst) and np.allclose(b, dst) and np.allclose(c, dst)
    s, _ = load_landmarks(tmp_path / "src.txt")
    assert np.allclose(landmark_transform(s, a), M, atol=1e-9)
    rigid = landmark_transform(s, a, scale=False)
    assert np.isclose(np.linalg.det(rigid[:3, :3]), 1.0)
    with pytest.raises(ImageError, match="3 template points but 5"):
        landmark_transform(s[:3], a)
    with pytest.raises(ImageError, match="at least 3"):
        landmark_transform(s[:2], a[:2])
    with pytest.raises(ImageError, match="one line"):
        landmark_transform(np.outer(np.arange(4.0), [1, 2, 3]), a[:4])
    (tmp_path / "bad.txt").write_text("1 2\n")
    with pytest.raises(ImageError, match="bad.txt: not a landmark file"):
        load_landmarks(tmp_path / "bad.txt")
    with pytest.raises(ImageError, match="not found"):
        load_landmarks(tmp_path / "missing.fcsv")


def test_cli_landmark_start_on_real_ct(shared_data: Path, tmp_path: Path):
    """Real CT: the L3 template started by four landmarks marked 3 mm off in the scan (a
    Slicer .fcsv in RAS): the CLI places it by their similarity and registers it."""
    from skelmorph.cli import main as cli_main
    from skelmorph.formats.native import save_native
    from skelmorph.model import Template

    ct = shared_data / "ct" / "example_ct.nii.gz"
    labels = load_image(shared_data / "ct" / "example_ct_totalseg.nii.gz")
    v, f = labels_to_meshes(labels, {29: "vertebrae_L3"})["vertebrae_L3"]
    save_native(Template.from_bones([("vertebrae_L3", v, f)]), tmp_path / "template")
    pick = [int(np.argmin(v[:, 0])), int(np.argmax(v[:, 0])), int(np.argmin(v[:, 1])),
            int(np.argmax(v[:, 2]))]
    np.savetxt(tmp_path / "template_pts.txt", v[pick])
    marked = (v[pick] + [2.0, -2.0, 1.0]) * [-1, -1, 1]
    (tmp_path / "image.fcsv").write_text("# CoordinateSystem = RAS\n" + "".join(
        f"n{i},{x},{y},{z},0,0,0,1,1,1,0,L{i},,\n" for i, (x, y, z) in enumerate(marked)))
    (tmp_path / "cfg.toml").write_text("[segment]\nsigma0_mm = 3.0\n[schedule]\n"
                                       "max_iterations = 8\n")
    (tmp_path / "ids.json").write_text(json.dumps({"29": "vertebrae_L3"}))
    out = tmp_path / "out"
    rc = cli_main(["segment", str(tmp_path / "template"), "--reference", str(ct), str(ct),
                   "-o", str(out), "--landmarks", str(tmp_path / "template_pts.txt"),
                   str(tmp_path / "image.fcsv"), "--rigid-landmarks", "--truth",
                   str(shared_data / "ct" / "example_ct_totalseg.nii.gz"), "--truth-ids",
                   str(tmp_path / "ids.json"), "--config", str(tmp_path / "cfg.toml"),
                   "--no-pictures"])
    metrics = json.loads((out / "metrics.json").read_text())
    T = np.array(metrics["initial_transform"])
    assert np.allclose(T[:3, :3], np.eye(3), atol=1e-9)
    assert np.allclose(T[:3, 3], [2.0, -2.0, 1.0], atol=1e-9)
    assert rc == 0 and metrics["mean_distance"] < 1.0
    both = ["segment", str(tmp_path / "template"), "--reference", str(ct), str(ct), "-o",
            str(tmp_path / "o2"), "--landmarks", str(tmp_path / "template_pts.txt"),
            str(tmp_path / "image.fcsv"), "--initial-transform", str(tmp_path / "x.txt")]
    assert cli_main(both) == 2
