"""The results folder of a registration (:mod:`skelmorph.results.folder`), and the README's
Python example, on a small real case: MyoHand's index finger moved off its place."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.formats.native import load_native
from skelmorph.model import TemplateError
from skelmorph.results import write_registration

FINGER = ["2mc_r", "2proxph_r", "2midph_r", "2distph_r"]
QUICK = {"schedule": {"max_iterations": 8},
         "levels": [{"kind": "skeleton"}, {"kind": "bones"}]}
SHIFT_MM = np.array([3.0, -2.0, 1.0])
FOLDER_FILES = ("model/skeleton.json", "source/skeleton.json", "target.ply", "metrics.json",
                "history.json", "before_after.png", "convergence.png")


@pytest.fixture(scope="module")
def finger():
    pytest.importorskip("myo_sim")
    return datasets.decimate(datasets.myohand(), 3000).select_bones(FINGER)


@pytest.fixture(scope="module")
def registration(finger):
    from skelmorph.registration import register

    target = (finger.rest + SHIFT_MM, finger.faces)
    return register(finger, target, QUICK, progress=False), target


def test_the_folder_holds_every_file_and_per_bone_metrics(registration, tmp_path):
    result, target = registration
    out = tmp_path / "out"
    metrics = write_registration(result, target, out)
    for name in FOLDER_FILES:
        assert (out / name).is_file(), name
    assert sorted(p.stem for p in (out / "meshes").iterdir()) == sorted(FINGER)
    saved = json.loads((out / "metrics.json").read_text())
    assert [b["bone"] for b in saved["bones"]] == FINGER
    for b in saved["bones"]:
        assert np.isfinite(b["mean_mm"]) and np.isfinite(b["p95_mm"]) and b["mean_mm"] >= 0
    assert saved["to_target_mean_mm"] == pytest.approx(metrics["to_target_mean_mm"])
    assert saved["to_target_mean_mm"] < 0.5  # the target is the finger itself, moved
    assert saved["iterations"] == len(json.loads((out / "history.json").read_text()))
    model = load_native(out / "model")
    np.testing.assert_allclose(model.rest, result.template.rest, atol=1e-9)
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no staging folder left


def test_nothing_half_written_on_an_error_or_an_interrupt(registration, tmp_path,
                                                          monkeypatch):
    result, target = registration
    out = tmp_path / "out"
    write_registration(result, target, out)
    before = (out / "metrics.json").read_text()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    # the last picture is drawn after every other file was written
    monkeypatch.setattr("skelmorph.results.figures.plot_convergence", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_registration(result, target, out)
    assert (out / "metrics.json").read_text() == before  # the earlier result is intact
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(TemplateError, match="not an earlier skelmorph output"):
        write_registration(result, target, other)
    assert [p.name for p in other.iterdir()] == ["notes.txt"]


def test_an_output_under_a_file_is_a_one_line_error(registration, finger, tmp_path, capsys):
    from skelmorph.cli import main
    from skelmorph.formats import save, save_mesh

    result, target = registration
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(TemplateError, match="is a file, not a folder") as exc:
        write_registration(result, target, blocker / "sub" / "out")
    assert "\n" not in str(exc.value)
    assert blocker.read_text() == "x"
    # through the command line: one line, exit code 2, nothing written
    save(finger, tmp_path / "finger")
    save_mesh(tmp_path / "target.ply", *target)
    config = tmp_path / "quick.toml"
    config.write_text('[schedule]\nmax_iterations = 4\n[[levels]]\nkind = "skeleton"\n')
    capsys.readouterr()
    rc = main(["register", str(tmp_path / "finger"), str(tmp_path / "target.ply"), "-o",
               str(blocker / "out"), "--config", str(config), "-q"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("skelmorph: error:") and "\n" not in err and "is a file" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt", "finger", "quick.toml",
                                                           "target.ply"]


def test_the_readme_python_example_runs(finger, tmp_path, monkeypatch):
    """The README's "## Python" block, run as written on the small finger: the built-in
    hand is replaced by the finger, ``ct_bones.stl`` is the finger moved by a few mm."""
    from skelmorph.formats import save_mesh

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("## Python"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.setattr(datasets, "myohand", lambda **kwargs: finger.copy())
    monkeypatch.chdir(tmp_path)
    save_mesh("ct_bones.stl", finger.rest + SHIFT_MM, finger.faces)
    landmarks = finger.rest[::40]
    namespace = {"landmarks_on_template": landmarks}
    exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
    saved = re.search(r'formats\.save\(subject, "([^"]+)"\)', code).group(1)
    assert (tmp_path / saved).is_file(), saved
    assert namespace["subject"].bone_names == FINGER
    moved = namespace["landmarks_on_subject"] - landmarks
    assert np.abs(moved - SHIFT_MM).max() < 1.0  # measured below 0.1 mm
