"""``skelmorph convert IN OUT``: a model from one format to another (the output path picks
the format)."""

from __future__ import annotations

import argparse


def _cmd_convert(args: argparse.Namespace) -> int:
    from .. import formats

    out = formats.save(formats.load(args.input), args.output)
    print(f"wrote {out}")
    return 0


def add_commands(subparsers) -> None:
    """Add ``convert``."""
    s = subparsers.add_parser("convert", help="convert a model between formats")
    s.add_argument("input")
    s.add_argument("output", help="a folder (native), .osim or .xml (MJCF)")
    s.set_defaults(func=_cmd_convert)
