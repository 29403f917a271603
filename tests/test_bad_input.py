"""The bad-input catalogue: every foreseeable bad input to the command line ends in exactly
one line ``skelmorph: error: ...`` on stderr, exit code 2, no traceback, and nothing
written at the output path."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from skelmorph.cli import main
from skelmorph.formats.meshes import save_mesh

LOWERLIMB = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lowerlimb"
TETRA_V = np.array([[0.0, 0, 0], [40, 0, 0], [0, 40, 0], [0, 0, 40]])
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def _ply(path: Path, v=TETRA_V, f=TETRA_F) -> str:
    save_mesh(path, v, f)
    return str(path)


def _obj(path: Path, v, f) -> str:
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in v)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f))
    return str(path)


@pytest.fixture(scope="module")
def native_model(tmp_path_factory) -> Path:
    """A real model (the ICL lower limb) in the native format, to break by hand."""
    folder = tmp_path_factory.mktemp("native") / "model"
    assert main(["convert", str(LOWERLIMB / "automatic_ICL_MRI.osim"), str(folder)]) == 0
    return folder


def _broken_native(native_model: Path, tmp: Path, edit) -> str:
    folder = tmp / "broken_model"
    shutil.copytree(native_model, folder)
    doc = json.loads((folder / "skeleton.json").read_text())
    edit(doc)
    (folder / "skeleton.json").write_text(json.dumps(doc))
    return str(folder)


def _case(name: str, tmp: Path, native_model: Path) -> tuple[list[str], Path, str]:
    """(arguments, output path, a word the message must hold) for one bad input."""
    out = tmp / "out"
    hand = "myohand"
    if name == "missing file":
        return ["register", hand, str(tmp / "no.stl"), "-o", str(out)], out, "does not exist"
    if name == "empty mesh":
        (tmp / "empty.obj").write_text("")
        return ["register", hand, str(tmp / "empty.obj"), "-o", str(out)], out, "empty"
    if name == "NaN vertices":
        v = TETRA_V.copy()
        v[1, 0] = np.nan
        return ["register", hand, _obj(tmp / "nan.obj", v, TETRA_F), "-o", str(out)], out, "NaN"
    if name == "metres":
        return (["register", hand, _ply(tmp / "m.ply", TETRA_V / 1000.0), "-o", str(out)], out,
                "--units m")
    if name == "degenerate":
        v = np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0]])
        return (["register", hand, _obj(tmp / "flat.obj", v, [[0, 1, 2]]), "-o", str(out)], out,
                "")
    if name == "non-manifold":  # three triangles on one edge
        v = np.array([[0.0, 0, 0], [0, 0, 40], [40, 0, 0], [-30, 30, 0], [-30, -30, 0]])
        f = [[0, 1, 2], [0, 1, 3], [0, 1, 4]]
        return (["register", hand, _obj(tmp / "fan.obj", v, f), "-o", str(out)], out,
                "non-manifold")
    if name == "truncated PLY":
        full = Path(_ply(tmp / "full.ply")).read_bytes()
        (tmp / "cut.ply").write_bytes(full[: len(full) // 2])
        return ["register", hand, str(tmp / "cut.ply"), "-o", str(out)], out, ""
    if name == "broken XML":
        (tmp / "m.osim").write_text("<OpenSimDocument><Model>")
        return ["convert", str(tmp / "m.osim"), str(out)], out, "XML"
    if name == "missing geometry":
        text = (LOWERLIMB / "automatic_ICL_MRI.osim").read_text()
        (tmp / "alone.osim").write_text(text)  # its meshes are not beside it
        return ["convert", str(tmp / "alone.osim"), str(out)], out, "--geometry-dir"
    if name == "bad JSON":
        folder = tmp / "json_model"
        shutil.copytree(native_model, folder)
        (folder / "skeleton.json").write_text("{ not json")
        return ["convert", str(folder), str(out)], out, "JSON"
    if name == "unknown bone":
        def edit(doc):
            doc["joints"][0]["parent"] = "humerus"
        return ["convert", _broken_native(native_model, tmp, edit), str(out)], out, "humerus"
    if name == "angles_deg lots":
        def edit(doc):
            doc["joints"][0]["limits"]["angles_deg"] = "lots"
        return ["convert", _broken_native(native_model, tmp, edit), str(out)], out, "angles_deg"
    if name == "frame origin of 2 numbers":
        def edit(doc):
            doc["frames"][0]["origin"] = [1.0, 2.0]
        return ["convert", _broken_native(native_model, tmp, edit), str(out)], out, "origin"
    if name == "bad TOML":
        (tmp / "bad.toml").write_text("[schedule\nmax_iterations = ")
        return (["register", hand, _ply(tmp / "t.ply"), "-o", str(out), "--config",
                 str(tmp / "bad.toml")], out, "")
    if name == "tolerance abc":
        (tmp / "tol.toml").write_text('[schedule]\ntolerance = "abc"\n')
        return (["register", hand, _ply(tmp / "t.ply"), "-o", str(out), "--config",
                 str(tmp / "tol.toml")], out, "tolerance")
    if name == "output under a file":
        (tmp / "file.txt").write_text("x")
        out = tmp / "file.txt" / "out"
        return ["register", hand, _ply(tmp / "t.ply"), "-o", str(out)], out, "is a file"
    if name == "output folder of other data":
        out.mkdir()
        (out / "thesis.tex").write_text("precious")
        return ["register", hand, _ply(tmp / "t.ply"), "-o", str(out)], out / "metrics.json", \
            "not an earlier skelmorph output"
    if name == "unknown output suffix":
        out = tmp / "out.txt"
        return ["convert", str(native_model), str(out)], out, "unknown model suffix"
    if name == "geometry-dir on a non-osim model":
        return (["convert", hand, str(out), "--geometry-dir", str(tmp)], out,
                "--geometry-dir applies to an .osim")
    raise AssertionError(name)


CASES = ["non-manifold", "missing file", "empty mesh", "NaN vertices", "metres", "degenerate",
         "truncated PLY", "broken XML", "missing geometry", "bad JSON", "unknown bone",
         "angles_deg lots", "frame origin of 2 numbers", "bad TOML", "tolerance abc",
         "output under a file", "output folder of other data", "unknown output suffix",
         "geometry-dir on a non-osim model"]


@pytest.mark.parametrize("name", CASES)
def test_bad_input_is_one_line(name, tmp_path, native_model, capsys):
    args, out, word = _case(name, tmp_path, native_model)
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("skelmorph: error:")]
    assert len(errors) == 1 and "Traceback" not in err, err
    assert all(line.startswith("skelmorph: ") for line in lines), err  # warnings: one line
    assert word in errors[0], errors[0]
    assert not out.exists()


def test_output_folder_is_checked_before_the_registration(tmp_path, native_model, capsys,
                                                          monkeypatch):
    # the output is refused before any registration work (it used to be after it)
    import skelmorph.registration as registration

    def no_registration(*args, **kwargs):
        raise AssertionError("registration ran before the output folder was checked")

    monkeypatch.setattr(registration, "register", no_registration)
    args, out, _ = _case("output folder of other data", tmp_path, native_model)
    assert main(args) == 2
    assert "not an earlier skelmorph output" in capsys.readouterr().err


def test_ctrl_c_while_writing_leaves_nothing(tmp_path, capsys, monkeypatch):
    # Ctrl-C inside compiled code surfaces as SystemError; it is an interruption, one line
    import skelmorph.results.folder as folder

    def interrupted(*args, **kwargs):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("<built-in function> returned a result with an exception set") \
                from exc

    monkeypatch.setattr(folder, "write_registration", interrupted)
    out = tmp_path / "out"
    schedule = tmp_path / "one.toml"
    schedule.write_text('[schedule]\nmax_iterations = 1\n[[levels]]\nkind = "skeleton"\n')
    from skelmorph import datasets

    hand = datasets.decimate(datasets.myohand(), 600)
    target = _ply(tmp_path / "hand.ply", hand.rest, hand.faces)
    assert main(["register", "myohand", target, "-o", str(out), "--config", str(schedule),
                 "-q"]) == 130
    err = capsys.readouterr().err.strip()
    assert err == "skelmorph: interrupted (nothing half-written is left)"
    assert not out.exists()
