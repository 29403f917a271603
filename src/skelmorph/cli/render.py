"""``skelmorph render MODEL -o PNG``: a picture of a model with its joint frames."""

from __future__ import annotations

import argparse
from pathlib import Path


def _cmd_render(args: argparse.Namespace) -> int:
    from .. import formats
    from ..results.figures import render_template

    t = formats.load(args.model)
    out = render_template(t, args.output, title=Path(args.model).name)
    print(f"wrote {out}")
    return 0


def add_commands(subparsers) -> None:
    """Add ``render``."""
    s = subparsers.add_parser("render", help="draw a model with its joint frames to a PNG")
    s.add_argument("model")
    s.add_argument("-o", "--output", required=True)
    s.set_defaults(func=_cmd_render)
