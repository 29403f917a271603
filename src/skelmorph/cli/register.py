"""``skelmorph register TEMPLATE TARGET -o OUT``: register a template onto a target surface
and write the results folder (:mod:`skelmorph.results.folder`).

Exit codes: 0 ok; 3 the result's verdict is ``failed`` (a bone failed, or the result is
worse than its start: the folder is written, one ``warning:`` line per bad bone on
stderr); 2 bad input (one ``skelmorph: error:`` line, nothing written).
"""

from __future__ import annotations

import argparse

from .common import UNITS_TO_MM, add_geometry_dir, load_model, registration_progress


def _cmd_register(args: argparse.Namespace) -> int:
    from .. import formats
    from ..fsutil import check_output_directory
    from ..registration import load_config, register
    from ..results.folder import print_summary, write_registration

    # everything that can be refused is checked before the registration runs
    check_output_directory(args.output, marker="metrics.json")
    load_config(args.config)  # None: chosen from the template by register
    template = load_model(args.template, args.geometry_dir)
    target = formats.load_target(args.target, length_scale=UNITS_TO_MM[args.units])
    progress = registration_progress(args.quiet)
    try:
        result = register(template, target, args.config, progress=progress)
    finally:
        if hasattr(progress, "close"):
            progress.close()
    metrics = write_registration(result, target, args.output)
    print_summary(result, metrics)
    print(f"wrote {args.output}")
    return verdict_exit_code(result.verdict)


def verdict_exit_code(verdict) -> int:
    """Print one warning line per suspect or failed bone (stderr); 3 when the verdict is
    ``failed``, else 0."""
    import sys

    if verdict is None:
        return 0
    for line in verdict.lines():
        print(f"warning: {line}", file=sys.stderr)
    return 3 if verdict.status == "failed" else 0


def add_commands(subparsers) -> None:
    """Add ``register``."""
    s = subparsers.add_parser("register", help="register a template onto a target surface")
    s.add_argument("template")
    s.add_argument("target", help="a mesh file (e.g. a CT isosurface) or a model (merged)")
    s.add_argument("-o", "--output", required=True, help="output folder")
    s.add_argument("--config", help="TOML schedule (see `skelmorph config`)")
    s.add_argument("--units", choices=sorted(UNITS_TO_MM), default="mm",
                   help="length unit of a target mesh file (default mm; m for metres)")
    add_geometry_dir(s)
    s.add_argument("-q", "--quiet", action="store_true")
    s.set_defaults(func=_cmd_register)
