"""``skelmorph convert IN OUT``: a model from one format to another (the output path picks
the format)."""

from __future__ import annotations

import argparse

from .common import add_geometry_dir


def _cmd_convert(args: argparse.Namespace) -> int:
    from .. import formats
    from .common import load_model

    out = formats.save(load_model(args.input, args.geometry_dir), args.output)
    print(f"wrote {out}")
    return 0


def add_commands(subparsers) -> None:
    """Add ``convert``."""
    s = subparsers.add_parser("convert", help="convert a model between formats")
    s.add_argument("input")
    s.add_argument("output", help="a folder (native), .osim or .xml (MJCF)")
    add_geometry_dir(s)
    s.set_defaults(func=_cmd_convert)
