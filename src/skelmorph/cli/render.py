"""``skelmorph render MODEL -o PNG``: a picture of a model with its joint frames."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import add_geometry_dir


def _cmd_render(args: argparse.Namespace) -> int:
    from ..results.figures import render_template
    from .common import load_model

    t = load_model(args.model, args.geometry_dir)
    out = render_template(t, args.output, title=Path(args.model).name)
    print(f"wrote {out}")
    return 0


def add_commands(subparsers) -> None:
    """Add ``render``."""
    s = subparsers.add_parser("render", help="draw a model with its joint frames to a PNG")
    s.add_argument("model")
    s.add_argument("-o", "--output", required=True)
    add_geometry_dir(s)
    s.set_defaults(func=_cmd_render)
