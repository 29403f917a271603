"""All-or-nothing writes: a file or a folder is built beside its final place, then renamed.

* :func:`atomic_file`: write a file (and any side files it refers to) in a hidden staging
  folder beside it, then move it into place with ``os.replace``;
* :func:`atomic_directory`: build a whole folder beside its final place, then rename it
  into place;
* :func:`disk_cached`: derived data that is slow to build (a decimated built-in template,
  the demo's subject), kept in the user's cache folder (:func:`cache_dir`) under a key of
  the code and package versions that made it.

Nothing half-written is left on an error or a ``KeyboardInterrupt``. Staging folders are
made with ``mkdir`` (mode ``0o777`` less the umask), so what is written respects the
umask like any ordinary file or folder.
"""

from __future__ import annotations

import functools
import os
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .model import TemplateError


def _check_parents(out: Path) -> None:
    """Raise a one-line :class:`TemplateError` when an existing ancestor of ``out`` is a
    file rather than a folder (nothing could be written there)."""
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise TemplateError(f"cannot write {out}: {parent} is a file, not a folder; "
                                    "choose another path")
            return


def _hidden_sibling(path: Path, kind: str) -> Path:
    """A new, unused hidden name beside ``path``: ``.<name>.<random>.<kind>``."""
    return path.with_name(f".{path.name}.{secrets.token_hex(4)}.{kind}")


def _staging_folder(beside: Path) -> Path:
    """A new empty hidden folder next to ``beside`` (its parents made as needed)."""
    beside.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = _hidden_sibling(beside, "tmp")
        try:
            tmp.mkdir()  # mode 0o777 & ~umask
            return tmp
        except FileExistsError:
            continue


@contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield where to write ``path``: the same name inside a hidden staging folder beside it.

    When the block succeeds, whatever else was written in the staging folder (side files
    such as an ``.mhd`` header's ``.raw`` data, or an ``.osim``'s geometry folder) moves
    into ``path``'s folder first, and ``path`` itself last, each by ``os.replace``. On any
    error (``KeyboardInterrupt`` included) the staging folder is removed and ``path`` is
    left as it was. Parent folders are created.
    """
    path = Path(path)
    _check_parents(path)
    tmp = _staging_folder(path)
    try:
        staged = tmp / path.name
        yield staged
        for item in sorted(tmp.rglob("*")):  # parents sort before their contents
            if item == staged:
                continue
            dest = path.parent / item.relative_to(tmp)
            if item.is_dir():
                dest.mkdir(exist_ok=True)
            else:
                os.replace(item, dest)
        os.replace(staged, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` through :func:`atomic_file`; returns ``path``."""
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def check_output_directory(out: str | Path, *, marker: str | None) -> None:
    """Raise a one-line :class:`TemplateError` when :func:`atomic_directory` could not write
    the folder ``out`` (an ancestor is a file; ``out`` is a file; with a ``marker``, ``out``
    holds other data): callers check before long work."""
    out = Path(out)
    _check_parents(out)
    if out.exists():
        if marker is None and not out.is_dir():
            raise TemplateError(f"{out} exists and is a file, not a folder: choose another path")
        if marker is not None and (not out.is_dir() or (any(out.iterdir())
                                                        and not (out / marker).exists())):
            raise TemplateError(
                f"{out} exists and is not an earlier skelmorph output (no {marker}): "
                "choose another path"
            )


@contextmanager
def atomic_directory(out: str | Path, *, marker: str | None) -> Iterator[Path]:
    """Yield a staging folder that replaces the folder ``out`` only if the block succeeds.

    With a ``marker``, ``out`` may exist only if it is empty or holds ``marker`` (a file of
    an earlier output of the same kind): a folder of other data is never overwritten.
    With ``marker=None`` an existing folder ``out`` is replaced whatever it holds (the
    caller decided it is one of its own, e.g. a DICOM series). On any error
    (``KeyboardInterrupt`` included) the staging folder is removed and ``out`` is left as
    it was.
    """
    out = Path(out)
    check_output_directory(out, marker=marker)
    tmp = _staging_folder(out)
    try:
        yield tmp
        if out.exists():
            old = _hidden_sibling(out, "old")
            out.rename(old)
            try:
                tmp.rename(out)
            except BaseException:
                old.rename(out)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def to_jsonable(obj):
    """``obj`` with numpy arrays/scalars and paths turned into JSON types.

    Non-finite floats become the strings ``"inf"``, ``"-inf"``, ``"nan"`` (strict JSON
    has no such numbers); mapping keys become strings.
    """
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not np.isfinite(obj):
        return str(obj)
    return obj


# ------------------------------------------------------------------------------ disk cache
#: Environment variable naming the cache folder (``off``: no disk cache).
CACHE_ENV = "SKELMORPH_CACHE"


def cache_dir() -> Path | None:
    """The folder for derived data that is slow to build: ``$SKELMORPH_CACHE``, else
    ``$XDG_CACHE_HOME/skelmorph``, else ``~/.cache/skelmorph``; ``None`` when
    ``SKELMORPH_CACHE=off``."""
    value = os.environ.get(CACHE_ENV, "").strip()
    if value.lower() == "off":
        return None
    if value:
        return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(base).expanduser() if base else Path.home() / ".cache") / "skelmorph"


@functools.cache
def code_key() -> str:
    """16 hex digits of a hash of what cached data depends on: the versions of the
    packages that build it and every source file of skelmorph (any code change gives a
    new key, so nothing stale is ever read)."""
    import hashlib
    from importlib import metadata

    h = hashlib.sha256()
    for dist in ("myo-sim", "mujoco", "dm-control", "fast-simplification", "numpy",
                 "scipy", "scikit-image"):
        try:
            h.update(f"{dist}={metadata.version(dist)};".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{dist}=none;".encode())
    root = Path(__file__).resolve().parent
    for src in sorted(root.rglob("*.py")):
        h.update(src.relative_to(root).as_posix().encode())
        h.update(src.read_bytes())
    return h.hexdigest()[:16]


def disk_cached(name: str, build, write, read, *, suffix: str = ""):
    """``read(path)`` of the cache entry ``<cache_dir>/<name>-<code_key><suffix>`` when it
    exists, else ``build()``, written there by ``write(value, path)`` (an atomic writer)
    for the next time, and the entries of ``name`` under other keys removed. A damaged
    entry is rebuilt; an unwritable cache costs only the time; with the cache off
    (:func:`cache_dir`) this is ``build()``."""
    root = cache_dir()
    path = None if root is None else root / f"{name}-{code_key()}{suffix}"
    if path is not None and path.exists():
        try:
            return read(path)
        except Exception:  # noqa: BLE001 - any damage to a cache entry: build it again
            pass
    value = build()
    if path is not None:
        try:
            write(value, path)
            for old in path.parent.glob(f"{Path(name).name}-{'?' * 16}{suffix}"):
                if old == path:
                    continue
                if old.is_dir():
                    shutil.rmtree(old)
                else:
                    old.unlink()
        except (OSError, TemplateError):
            pass
    return value


def write_pickle(value, path: str | Path) -> None:
    """Pickle ``value`` to ``path`` atomically (for :func:`disk_cached`; the cache is the
    user's own, keyed on this code, so its pickles are never foreign)."""
    import pickle

    with atomic_file(path) as tmp:
        tmp.write_bytes(pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL))


def read_pickle(path: str | Path):
    """What :func:`write_pickle` wrote."""
    import pickle

    return pickle.loads(Path(path).read_bytes())
