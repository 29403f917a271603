"""``skelmorph report RESULT -o report.html``: one self-contained HTML page of a result."""

from __future__ import annotations

import argparse


def _cmd_report(args: argparse.Namespace) -> int:
    from ..results.html import write_report

    out = write_report(args.result, args.output, max_faces=args.max_faces)
    print(f"wrote {out}")
    return 0


def add_commands(subparsers) -> None:
    """Add ``report RESULT_DIR -o report.html``."""
    s = subparsers.add_parser("report", help="one self-contained HTML page of a result folder")
    s.add_argument("result", help="a registration result folder (from `skelmorph register`)")
    s.add_argument("-o", "--output", default="report.html")
    s.add_argument("--max-faces", type=int, default=30_000,
                   help="triangles per layer in the 3D view (default 30000)")
    s.set_defaults(func=_cmd_report)
