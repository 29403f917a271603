"""Cohort registration on Dask, resumability, failures, and the ``cohort``/``ssm`` CLI.

One local Dask cluster (2 worker processes) serves the whole module; the subjects are
three small ellipsoid "bones" (486 vertices) scaled and moved, so each registration
takes a few seconds, plus one subject whose mesh has NaN coordinates.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pytest

from skelmorph.cli.cohort import add_commands
from skelmorph.cohort import (
    CohortResult,
    _subject_names,
    build_from_cohort,
    cohort_instances,
    register_cohort,
    sample_shapes,
    select_bones,
)
from skelmorph.formats.meshes import save_mesh
from skelmorph.formats.native import load_native
from skelmorph.model import Frame, Template, TemplateError
from skelmorph.registration import config_hash, load_config
from skelmorph.statistics import ShapeModel, pose_like_template, synthesise

distributed = pytest.importorskip("dask.distributed")
trimesh = pytest.importorskip("trimesh")

CONFIG = {
    "initial": {"icp_iterations": 6},
    "levels": [
        {"kind": "skeleton"},
        {"kind": "bones"},
        {"kind": "clusters", "cluster_size_relative": 0.5},
    ],
    "schedule": {"max_iterations": 12},
}
SCALES = [(1.08, 0.95, 1.0), (0.92, 1.05, 1.1), (1.0, 1.12, 0.9)]


def _ellipsoid(centre, radii):
    m = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(m.vertices) * radii + centre, np.asarray(m.faces)


def _template() -> Template:
    bones = [("a", *_ellipsoid([0, 0, 0], [10, 4, 4])),
             ("b", *_ellipsoid([25, 0, 0], [8, 3, 3])),
             ("c", *_ellipsoid([0, 15, 0], [5, 5, 3]))]
    frames = []
    for name, centre in (("a", [5, 0, 0]), ("b", [25, 0, 0]), ("c", [0, 15, 0])):
        M = np.eye(4)
        M[:3, 3] = centre
        frames.append(Frame(f"{name}_frame", name, M))
    return Template.from_bones(bones, frames)


def _subject(template: Template, k: int) -> np.ndarray:
    """Ground truth of subject ``k``: an anisotropic scaling and a shift (same vertices)."""
    return template.rest * np.asarray(SCALES[k]) + np.array([3.0, -2.0, 1.0]) * k


@pytest.fixture(scope="module")
def cohort(tmp_path_factory, cluster):
    """Three good subjects (two PLY files, one array pair) and one NaN mesh, registered."""
    root = tmp_path_factory.mktemp("cohort")
    template = _template()
    truths = [_subject(template, k) for k in range(3)]
    files = []
    for k in range(2):
        files.append(save_mesh(root / f"subj{k}.ply", truths[k], template.faces))
    bad = truths[0].copy()
    bad[5] = np.nan
    bad_file = root / "broken.obj"
    bad_file.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in bad)
                        + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in template.faces))
    targets = {"subj0": files[0], "subj1": files[1], "arrays": (truths[2], template.faces),
               "broken": bad_file}
    out = root / "out"
    t0 = time.perf_counter()
    res = register_cohort(template, targets, out, config=CONFIG,
                          scheduler=cluster.scheduler_address, progress=False)
    wall = time.perf_counter() - t0
    truth = {"subj0": truths[0], "subj1": truths[1], "arrays": truths[2]}
    return {"root": root, "out": out, "template": template, "result": res, "truth": truth,
            "targets": targets, "wall": wall, "bad_file": bad_file}


def test_cohort_registers_and_reports_the_failure(cohort):
    res: CohortResult = cohort["result"]
    out = cohort["out"]
    status = {r["subject"]: r["status"] for r in res.rows}
    assert status == {"subj0": "done", "subj1": "done", "arrays": "done", "broken": "failed"}
    assert [r["subject"] for r in res.rows] == ["subj0", "subj1", "arrays", "broken"]
    assert sorted(res.failed) == ["broken"]
    err = (out / "broken" / "error.txt").read_text()
    assert "NaN" in err and "Traceback" in err
    assert "NaN" in res.rows[3]["error"] and "\n" not in res.rows[3]["error"]
    assert not (out / "broken" / "metrics.json").exists()
    for name, truth in cohort["truth"].items():
        for f in ("metrics.json", "history.json", "model/skeleton.json", "before_after.png"):
            assert (out / name / f).is_file(), (name, f)
        row = next(r for r in res.rows if r["subject"] == name)
        assert row["to_target_mean_mm"] < 0.5  # measured 0.07-0.22 mm
        assert set(row["bones"]) == {"a", "b", "c"} and row["time_s"] > 0
        reg = load_native(out / name / "model")
        # the instance is close to the true corresponding vertices (an ellipsoid lets
        # vertices slide: measured 0.35-0.45 mm); the template is 1.1-7.2 mm from them
        moved = np.linalg.norm(cohort["template"].rest - truth, axis=1).mean()
        err = np.linalg.norm(reg.rest - truth, axis=1).mean()
        assert err < 0.6 and err < 0.6 * moved, (name, err, moved)
    assert (out / "template" / "skeleton.json").is_file()


def test_summary_files(cohort):
    out = cohort["out"]
    rows = json.loads((out / "summary.json").read_text())
    assert [r["subject"] for r in rows] == ["subj0", "subj1", "arrays", "broken"]
    lines = (out / "summary.csv").read_text().strip().splitlines()
    header = lines[0].split(",")
    assert header[:3] == ["subject", "status", "time_s"]
    assert {"a_mean_mm", "b_mean_mm", "c_mean_mm", "joints_within_limits"} <= set(header)
    assert len(lines) == 5
    subj0 = dict(zip(header, lines[1].split(","), strict=False))
    assert float(subj0["a_mean_mm"]) == pytest.approx(rows[0]["bones"]["a"])


def test_resumed_run_redoes_nothing(cohort, cluster):
    out = cohort["out"]
    stamps = {n: (out / n / "metrics.json").stat().st_mtime_ns for n in cohort["truth"]}
    # Nothing to run: an unreachable scheduler is never contacted.
    res = register_cohort(cohort["template"], cohort["targets"], out, config=CONFIG,
                          scheduler="tcp://127.0.0.1:9", progress=False, retry_failed=False)
    assert [r["status"] for r in res.rows] == ["resumed"] * 3 + ["failed"]
    assert "NaN" in res.rows[3]["error"]
    assert res.wall_s < 5
    # The default retries the failed subject only (it fails again); the others stay.
    res = register_cohort(cohort["template"], cohort["targets"], out, config=CONFIG,
                          scheduler=cluster.scheduler_address, progress=False)
    assert [r["status"] for r in res.rows] == ["resumed"] * 3 + ["failed"]
    assert {n: (out / n / "metrics.json").stat().st_mtime_ns for n in stamps} == stamps
    first = json.loads((out / "summary.json").read_text())
    assert first[0]["to_target_mean_mm"] == cohort["result"].rows[0]["to_target_mean_mm"]


def test_failed_subject_is_redone_once_fixed(cohort, cluster, tmp_path):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(cohort["out"], out)
    stamp = (out / "subj0" / "metrics.json").stat().st_mtime_ns
    template = cohort["template"]
    targets = dict(cohort["targets"])
    targets["broken"] = (_subject(template, 1), template.faces)  # repaired
    res = register_cohort(template, targets, out, config=CONFIG,
                          scheduler=cluster.scheduler_address, progress=False)
    assert [r["status"] for r in res.rows] == ["resumed"] * 3 + ["done"]
    assert not (out / "broken" / "error.txt").exists()
    assert (out / "broken" / "metrics.json").is_file()
    assert (out / "subj0" / "metrics.json").stat().st_mtime_ns == stamp


def test_changed_config_redoes_the_subjects(cohort, tmp_path):
    # a folder registered under one schedule is not "resumed" under another
    import shutil

    out = tmp_path / "out"
    shutil.copytree(cohort["out"], out)
    stored = json.loads((out / "subj0" / "metrics.json").read_text())
    assert stored["config_sha256"] == config_hash(load_config(CONFIG))
    other = dict(CONFIG, schedule={"max_iterations": 6})
    targets = {k: cohort["targets"][k] for k in ("subj0", "arrays")}
    res = register_cohort(cohort["template"], targets, out, config=other,
                          scheduler="inline", progress=False)
    assert [r["status"] for r in res.rows] == ["done", "done"]
    redone = json.loads((out / "subj0" / "metrics.json").read_text())
    assert redone["config_sha256"] == config_hash(load_config(other)) != stored["config_sha256"]
    # and the same schedule again resumes them
    res = register_cohort(cohort["template"], targets, out, config=other,
                          scheduler="inline", progress=False)
    assert [r["status"] for r in res.rows] == ["resumed", "resumed"]


def test_default_local_cluster_and_bad_inputs(cohort, tmp_path):
    template = cohort["template"]
    # a cluster of its own (n_workers=1), closed at the end; the one subject fails
    res = register_cohort(template, [cohort["bad_file"]], tmp_path / "own", config=CONFIG,
                          n_workers=1, progress=False)
    assert res.rows[0]["subject"] == "broken" and res.rows[0]["status"] == "failed"
    assert (tmp_path / "own" / "broken" / "error.txt").is_file()
    with pytest.raises(TemplateError, match="no targets"):
        register_cohort(template, [], tmp_path / "x", scheduler="inline")
    with pytest.raises(TemplateError, match="truths"):
        register_cohort(template, [cohort["bad_file"]], tmp_path / "x", truths=[1, 2],
                        scheduler="inline")
    with pytest.raises(TemplateError, match="unknown configuration section"):
        register_cohort(template, [cohort["bad_file"]], tmp_path / "x", config={"nope": {}},
                        scheduler="inline")
    other = _template()
    other.rest = other.rest * 2.0
    other.current = other.rest.copy()
    with pytest.raises(TemplateError, match="another template"):
        register_cohort(other, cohort["targets"], cohort["out"], scheduler="inline")
    # a subject folder holding something else is reported, not overwritten
    (tmp_path / "own" / "intruder").mkdir()
    (tmp_path / "own" / "intruder" / "notes.txt").write_text("mine")
    res = register_cohort(template, {"intruder": cohort["bad_file"]}, tmp_path / "own",
                          scheduler="inline", progress=False)
    assert res.rows[0]["status"] == "failed" and "not a skelmorph result" in res.rows[0]["error"]
    assert (tmp_path / "own" / "intruder" / "notes.txt").read_text() == "mine"
    res = register_cohort(template, [42], tmp_path / "y", scheduler="inline", progress=False)
    assert res.rows[0]["status"] == "failed" and "not understood" in res.rows[0]["error"]


def test_subject_names_are_unique_and_safe(tmp_path):
    a = tmp_path / "x" / "knee scan.stl"
    b = tmp_path / "y" / "knee scan.stl"
    arr = (np.zeros((3, 3)), np.zeros((1, 3)))
    names = [n for n, _ in _subject_names([a, b, arr, tmp_path / "template.ply"])]
    assert names == ["knee_scan", "knee_scan_2", "subject_002", "template_2"]


def test_build_from_cohort(cohort):
    out = cohort["out"]
    template, inst = cohort_instances(out)
    assert sorted(inst) == ["arrays", "subj0", "subj1"]
    model = build_from_cohort(out)
    assert model.n_training == 3 and model.n_modes == 2
    assert model.bone_names == ["a", "b", "c"]
    assert build_from_cohort(out, include_template=True).n_training == 4
    assert build_from_cohort(out, exclude=["arrays"]).n_training == 2
    # the training shapes are in the model's span: projected back exactly
    from skelmorph.statistics import reconstruction_error

    err = reconstruction_error(model, inst["subj1"].rest, None)
    assert np.all(err < 1e-6)
    with pytest.raises(TemplateError, match="not a cohort folder"):
        build_from_cohort(cohort["root"])
    with pytest.raises(TemplateError, match="at least 2"):
        build_from_cohort(out, subjects=["subj0"])


def _cli(argv):
    p = argparse.ArgumentParser(prog="skelmorph")
    sub = p.add_subparsers(dest="command", required=True)
    add_commands(sub)
    args = p.parse_args([str(a) for a in argv])
    return args.func(args)


def test_ssm_cli_build_show_sample(cohort, tmp_path, capsys):
    out = cohort["out"]
    npz = tmp_path / "model.npz"
    assert _cli(["ssm", "build", out, "-o", npz, "--include-template"]) == 0
    model = ShapeModel.load(npz)
    assert model.n_training == 4 and "4 instances" in capsys.readouterr().out
    assert _cli(["ssm", "build", out, "-o", tmp_path / "k1.npz", "--modes", "1",
                 "--scale"]) == 0
    k1 = ShapeModel.load(tmp_path / "k1.npz")
    assert k1.n_modes == 1 and k1.scale_aligned

    png = tmp_path / "modes.png"
    assert _cli(["ssm", "show", npz, "--template", out / "template", "-o", png,
                 "--modes", "2"]) == 0
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[0] > 100 and img[..., :3].std() > 0.05

    one = tmp_path / "one"
    assert _cli(["ssm", "sample", npz, "--template", out / "template", "-o", one,
                 "--coefficients", "1.5,-1"]) == 0
    shape = load_native(one)
    template = load_native(out / "template")
    expected = pose_like_template(model, template, [synthesise(model, [1.5, -1.0])])[0]
    assert np.allclose(shape.rest, expected, atol=1e-4)  # PLY stores float32
    assert shape.metadata["shape_model_coefficients_sigma"] == [1.5, -1.0]
    # frames follow their bones: bone "b" moved, its frame moved with it
    vb = template.bone_vertices("b")
    shift = shape.rest[vb].mean(0) - template.rest[vb].mean(0)
    moved = shape.frames["b_frame"].origin - template.frames["b_frame"].origin
    assert np.linalg.norm(moved - shift) < 0.25 * np.linalg.norm(shift) + 0.05

    many = tmp_path / "many"
    assert _cli(["ssm", "sample", npz, "--template", out / "template", "-o", many,
                 "--random", "3", "--seed", "4"]) == 0
    coeffs = json.loads((many / "coefficients.json").read_text())
    assert sorted(coeffs) == ["sample_000", "sample_001", "sample_002"]
    again = tmp_path / "again"
    _cli(["ssm", "sample", npz, "--template", out / "template", "-o", again,
          "--random", "3", "--seed", "4"])
    assert json.loads((again / "coefficients.json").read_text()) == coeffs
    a = load_native(many / "sample_001").rest
    assert np.allclose(a, load_native(again / "sample_001").rest)
    assert not np.allclose(a, load_native(many / "sample_000").rest)

    with pytest.raises(TemplateError, match="comma-separated"):
        _cli(["ssm", "sample", npz, "--template", out / "template", "-o", one,
              "--coefficients", "1,x"])
    with pytest.raises(TemplateError, match="coefficients given"):
        _cli(["ssm", "sample", npz, "--template", out / "template", "-o", one,
              "--coefficients", "1,1,1,1,1"])
    with pytest.raises(TemplateError, match="template the model was built from"):
        sample_shapes(model, select_bones(template, ["a", "b"]), [[0.0]])


def test_cohort_cli_reports_failures(cohort, cluster, capsys):
    targets = [cohort["out"].parent / "subj0.ply", cohort["bad_file"]]
    rc = _cli(["cohort", cohort["out"] / "template", *targets, "-o", cohort["out"],
               "--scheduler", cluster.scheduler_address, "--config",
               _write_config(cohort["root"]), "-q"])
    text = capsys.readouterr().out
    assert rc == 1  # one subject failed
    assert "resumed" in text and "failed" in text and "1 registered, 1 failed" in text


def _write_config(folder) -> str:
    """CONFIG as a TOML file (the cohort fixture's schedule, so its subjects resume)."""
    path = folder / "quick.toml"
    path.write_text(
        "[initial]\nicp_iterations = 6\n[schedule]\nmax_iterations = 12\n"
        "[[levels]]\nkind = \"skeleton\"\n[[levels]]\nkind = \"bones\"\n"
        "[[levels]]\nkind = \"clusters\"\ncluster_size_relative = 0.5\n"
    )
    assert load_config(str(path)) == load_config(CONFIG)
    return str(path)
