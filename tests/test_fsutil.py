"""All-or-nothing writers (:mod:`skelmorph.fsutil`): files and folders appear whole or not
at all, side files move in before their main file, and the umask is respected."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from skelmorph.formats import save_mesh
from skelmorph.fsutil import (
    atomic_directory,
    atomic_file,
    cache_dir,
    code_key,
    disk_cached,
    read_pickle,
    write_pickle,
    write_text_atomic,
)
from skelmorph.model import TemplateError


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield 0o027
    os.umask(old)


def test_written_files_and_folders_respect_the_umask(tmp_path, umask_027):
    text = write_text_atomic(tmp_path / "new" / "a.txt", "x")
    v = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    mesh = save_mesh(tmp_path / "m.ply", v, np.array([[0, 1, 2]]))
    with atomic_directory(tmp_path / "folder", marker="done.txt") as tmp:
        (tmp / "done.txt").write_text("1")
    assert _mode(text) == _mode(mesh) == 0o666 & ~umask_027  # 0o640, not mkstemp's 0o600
    assert _mode(tmp_path / "folder") == 0o777 & ~umask_027  # 0o750, not mkdtemp's 0o700
    assert _mode(tmp_path / "new") == 0o777 & ~umask_027


def test_an_interrupted_file_leaves_the_old_one(tmp_path):
    path = write_text_atomic(tmp_path / "a.txt", "old")
    with pytest.raises(KeyboardInterrupt), atomic_file(path) as staged:
        staged.write_text("half")
        raise KeyboardInterrupt
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_side_files_move_in_and_the_main_file_last(tmp_path):
    path = tmp_path / "model.osim"
    with atomic_file(path) as staged:
        (staged.parent / "Geometry").mkdir()
        (staged.parent / "Geometry" / "bone.vtp").write_text("mesh")
        staged.write_text("model")
        assert not path.exists()
    assert path.read_text() == "model" and (tmp_path / "Geometry" / "bone.vtp").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Geometry", "model.osim"]


def test_a_folder_is_replaced_whole_or_not_at_all(tmp_path):
    out = tmp_path / "out"
    with atomic_directory(out, marker="done.txt") as tmp:
        (tmp / "done.txt").write_text("first")
    with pytest.raises(RuntimeError), atomic_directory(out, marker="done.txt") as tmp:
        (tmp / "done.txt").write_text("second")
        raise RuntimeError("disk full")
    assert (out / "done.txt").read_text() == "first"
    with atomic_directory(out, marker="done.txt") as tmp:
        (tmp / "done.txt").write_text("third")
    assert (out / "done.txt").read_text() == "third"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "mine.txt").write_text("keep")
    with pytest.raises(TemplateError, match="not an earlier skelmorph output"):
        with atomic_directory(tmp_path / "data", marker="done.txt"):
            pass
    assert [p.name for p in (tmp_path / "data").iterdir()] == ["mine.txt"]


def test_a_path_under_a_file_is_a_one_line_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for writer in (lambda: write_text_atomic(blocker / "a" / "b.txt", "y"),
                   lambda: atomic_directory(blocker / "out", marker="m").__enter__()):
        with pytest.raises(TemplateError, match="is a file, not a folder") as exc:
            writer()
        assert "\n" not in str(exc.value)
    assert [p.name for p in tmp_path.iterdir()] == ["file"] and blocker.read_text() == "x"


def test_disk_cache_builds_once_rebuilds_damage_and_prunes(tmp_path, monkeypatch):
    monkeypatch.setenv("SKELMORPH_CACHE", str(tmp_path / "cache"))
    assert cache_dir() == tmp_path / "cache"
    calls = []

    def build():
        calls.append(1)
        return {"x": np.arange(5.0)}

    stale = tmp_path / "cache" / "demo" / f"thing-{'0' * 16}.pickle"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"from older code")
    a = disk_cached("demo/thing", build, write_pickle, read_pickle, suffix=".pickle")
    entry = tmp_path / "cache" / "demo" / f"thing-{code_key()}.pickle"
    assert entry.is_file() and not stale.exists()  # the other code's entry is removed
    b = disk_cached("demo/thing", build, write_pickle, read_pickle, suffix=".pickle")
    assert len(calls) == 1
    np.testing.assert_array_equal(a["x"], b["x"])
    entry.write_bytes(b"damaged")  # a damaged entry is built again, not an error
    c = disk_cached("demo/thing", build, write_pickle, read_pickle, suffix=".pickle")
    assert len(calls) == 2 and read_pickle(entry)["x"].tolist() == c["x"].tolist()


def test_disk_cache_off_and_unwritable(tmp_path, monkeypatch):
    monkeypatch.setenv("SKELMORPH_CACHE", "off")
    assert cache_dir() is None
    assert disk_cached("t", lambda: 3, write_pickle, read_pickle) == 3
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("SKELMORPH_CACHE", str(blocker))  # cannot be written: only slower
    assert disk_cached("t", lambda: 4, write_pickle, read_pickle) == 4
    monkeypatch.delenv("SKELMORPH_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "skelmorph"
