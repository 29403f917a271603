"""The command line on real models: info, convert, render, register, clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from skelmorph import datasets, formats
from skelmorph.cli import main


def test_info_myohand(capsys):
    assert main(["info", "myohand"]) == 0
    out = capsys.readouterr().out
    assert "bones      29" in out and "joints     28" in out and "units      mm" in out
    assert "pro_sup_r" in out  # DoF names and limits in degrees are listed
    assert "90/90" in out


def test_convert_and_render(tmp_path, capsys, lowerlimb):
    src = lowerlimb / "automatic_ICL_MRI.osim"
    assert main(["convert", str(src), str(tmp_path / "icl")]) == 0
    a, b = formats.load(src), formats.load(tmp_path / "icl")
    np.testing.assert_array_equal(a.rest, b.rest)
    assert [j.name for j in a.joints] == [j.name for j in b.joints]
    assert main(["convert", str(tmp_path / "icl"), str(tmp_path / "icl.xml")]) == 0
    assert main(["render", str(tmp_path / "icl"), "-o", str(tmp_path / "icl.png")]) == 0
    assert (tmp_path / "icl.png").stat().st_size > 10_000


def test_register_cli_end_to_end(tmp_path, capsys):
    hand = datasets.decimate(datasets.myohand(), 1500)
    formats.save(hand, tmp_path / "hand")
    from skelmorph.formats.meshes import save_mesh

    # Target: the same hand, moved and slightly scaled (one merged, unlabelled surface).
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    save_mesh(tmp_path / "target.ply", 1.05 * hand.rest @ rot.T + 20.0, hand.faces)
    cfg = tmp_path / "quick.toml"
    cfg.write_text('[schedule]\nmax_iterations = 8\n[[levels]]\nkind = "skeleton"\n'
                   '[[levels]]\nkind = "bones"\n')
    rc = main(["register", str(tmp_path / "hand"), str(tmp_path / "target.ply"), "-o",
               str(tmp_path / "out"), "--config", str(cfg), "-q"])
    assert rc == 0
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["to_target_mean_mm"] < 0.5
    for name in ("model/skeleton.json", "before_after.png", "convergence.png",
                 "history.json"):
        assert (tmp_path / "out" / name).exists()
    assert len(list((tmp_path / "out" / "meshes").iterdir())) == hand.n_bones


def test_demo_end_to_end(tmp_path, capsys):
    """The README's first command: the embedded MyoHand job, with its printed summary
    (default schedule: joint searches included), pictures and accuracy vs the truth."""
    assert main(["demo", "-o", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    assert "per iteration (median): correspondences" in out
    assert "joint searches: 2" in out
    assert "all joints within limits: True" in out
    m = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    # measured 2026-12-13: 0.54 mm (seed 0)
    assert m["truth"]["surface_summary"]["mean"] < 1.0
    for name in ("before_after.png", "convergence.png", "history.json", "model/skeleton.json"):
        assert (tmp_path / "demo" / name).exists()


def test_demo_inputs_come_back_from_the_cache():
    """The demo's template and subject are read back from the data cache as they were made
    (the registration never is: nothing else of the demo is cached)."""
    from skelmorph.demo import DEMO_VERTICES, demo_inputs

    tpl, subject, _ = demo_inputs(seed=1)
    tpl2, again, cached = demo_inputs(seed=1)
    assert cached and tpl2.n_vertices == tpl.n_vertices and len(tpl.rest) > 0.9 * DEMO_VERTICES
    np.testing.assert_array_equal(again.target_vertices, subject.target_vertices)
    np.testing.assert_array_equal(again.target_faces, subject.target_faces)
    np.testing.assert_array_equal(again.truth_positions, subject.truth_positions)
    np.testing.assert_array_equal(again.truth.rest, subject.truth.rest)


def test_a_closed_stdout_is_one_line_not_a_traceback():
    """``skelmorph ... | head`` where the reader leaves early: exit 141, one line on stderr."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "skelmorph.cli", "config"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before anything is written
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141
    assert "Traceback" not in err and err.strip().count("\n") == 0
    assert "standard output was closed" in err


@pytest.mark.parametrize(
    "args, message",
    [
        (["info", "/no/such/model.osim"], "does not exist"),
        (["register", "myohand", "/no/target.stl", "-o", "x"], "does not exist"),
    ],
)
def test_errors_are_one_line(args, message, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and err.startswith("skelmorph: error:")


def test_metre_target_is_refused(tmp_path, capsys):
    hand = datasets.decimate(datasets.myohand(), 1500)
    from skelmorph.formats.meshes import save_mesh

    save_mesh(tmp_path / "metres.ply", hand.rest / 1000.0, hand.faces)
    out = tmp_path / "out"
    assert main(["register", "myohand", str(tmp_path / "metres.ply"), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "metres" in err
    assert not out.exists()


def test_every_subcommand_is_available(capsys):
    from skelmorph.cli import COMMAND_MODULES, build_parser

    parser = build_parser()
    names = set(parser._subparsers._group_actions[0].choices)
    for command in ("info", "convert", "render", "register", "config", "demo", "cohort", "ssm",
                    "transfer", "export", "report", "segment"):
        assert command in names, f"subcommand {command} missing (modules {COMMAND_MODULES})"


def test_the_parser_imports_no_heavy_module():
    """``skelmorph --help`` stays fast: building the parser loads no handler's library."""
    import subprocess
    import sys

    heavy = ("numba", "scipy", "matplotlib", "trimesh", "dask", "skelmorph.registration",
             "skelmorph.cohort", "skelmorph.segment", "skelmorph.transfer", "skelmorph.results")
    code = ("import sys; from skelmorph.cli import build_parser; build_parser(); "
            f"print(sorted(m for m in sys.modules if m.startswith({heavy!r})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


def test_the_feature_choices_are_the_segment_features():
    """The parser's copy of the feature names (kept light) is the library's."""
    from skelmorph.cli.segment import FEATURE_CHOICES
    from skelmorph.segment import FEATURES

    assert FEATURE_CHOICES == FEATURES


def test_config_prints_the_defaults_and_presets(capsys):
    """``skelmorph config`` prints the defaults, ``config lowerlimb`` (or ``--config``) the
    preset; an unknown preset is one line."""
    assert main(["config"]) == 0
    assert "[[levels]]" in capsys.readouterr().out
    for argv in (["config", "lowerlimb"], ["config", "--config", "lowerlimb"]):
        assert main(argv) == 0
        assert "frame_locality = 0.1" in capsys.readouterr().out
    assert main(["config", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown preset" in err[0]
