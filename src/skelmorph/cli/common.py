"""What several subcommands share: model loading options, target units, and what a
registration prints while it runs (first-run compile notice, one line per level)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TextIO

#: ``--units``: the target mesh file's length unit -> mm per unit.
UNITS_TO_MM = {"mm": 1.0, "m": 1000.0}

#: Modules whose numba kernels (``cache=True``) a surface registration compiles.
REGISTRATION_KERNEL_MODULES = (
    "limits", "pose", "deform", "skeleton", "registration/articulation",
    "correspond/surface", "geometry/closest", "geometry/mesh", "geometry/polar",
    "geometry/rotations",
)

COMPILE_NOTICE = "skelmorph: compiling kernels (once, ~1 min)"


def add_geometry_dir(parser) -> None:
    """Add ``--geometry-dir`` (where an .osim model's mesh files are)."""
    parser.add_argument("--geometry-dir", metavar="DIR",
                        help="folder of an .osim model's mesh files (searched first)")


def load_model(path: str, geometry_dir: str | None = None):
    """:func:`skelmorph.formats.load`, with ``--geometry-dir`` for an .osim model."""
    from .. import formats
    from ..model import TemplateError

    if geometry_dir is None:
        return formats.load(path)
    if Path(path).suffix.lower() != ".osim":
        raise TemplateError(f"--geometry-dir applies to an .osim model, not to {path}")
    return formats.load(path, geometry_dir=geometry_dir)


def kernels_cold() -> bool:
    """True when numba's cache holds no index (``<module>.*.nbi``) for one of the
    registration kernel modules: their first call will compile. Cheap (a few directory
    listings); a cache made stale by a source change is not detected."""
    import numba

    root = Path(__file__).resolve().parent.parent
    extra = Path(numba.config.CACHE_DIR) if numba.config.CACHE_DIR else None
    for module in REGISTRATION_KERNEL_MODULES:
        src = root / f"{module}.py"
        places = [src.parent / "__pycache__"]
        if extra is not None:
            places.append(extra)
        pattern = f"{src.stem}.*.nbi"
        if not any(p.is_dir() and next(p.rglob(pattern), None) is not None for p in places):
            return True
    return False


class LevelLog:
    """A registration ``progress`` callable that prints one line per finished level
    (kind, iterations, last mean displacement and residual, mm) to ``stream``."""

    def __init__(self, stream: TextIO | None = None):
        self.stream = stream if stream is not None else sys.stderr
        self.row: dict | None = None
        self.iterations = 0

    def __call__(self, row: dict) -> None:
        if self.row is not None and row["level"] != self.row["level"]:
            self.close()
        self.row = row
        self.iterations += 1

    def close(self) -> None:
        """Print the level in progress (if any); call once the registration returned."""
        if self.row is None:
            return
        r = self.row
        print(f"skelmorph: level {r['level']} ({r['kind']}): {self.iterations} iterations, "
              f"mean displacement {r['mean_displacement']:.4f} mm, "
              f"residual {r['residual']:.4f} mm", file=self.stream, flush=True)
        self.row, self.iterations = None, 0


def registration_progress(quiet: bool):
    """What a registration run from the command line reports: nothing with ``--quiet``;
    else the compile notice on a cold numba cache, then a bar on a terminal or one log
    line per level off one (a :class:`LevelLog`, to close after the run)."""
    if quiet:
        return False
    if kernels_cold():
        print(COMPILE_NOTICE, file=sys.stderr, flush=True)
    return True if sys.stderr.isatty() else LevelLog()
