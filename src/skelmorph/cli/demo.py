"""``skelmorph demo``: MyoHand registered onto a synthetic fused, noisy subject
(:mod:`skelmorph.demo`)."""

from __future__ import annotations

import argparse


def _cmd_demo(args: argparse.Namespace) -> int:
    from ..demo import run_demo
    from ..fsutil import check_output_directory
    from .common import registration_progress
    from .register import verdict_exit_code

    check_output_directory(args.output, marker="metrics.json")
    progress = registration_progress(args.quiet)
    try:
        result, _ = run_demo(args.output, seed=args.seed, quiet=args.quiet, progress=progress)
    finally:
        if hasattr(progress, "close"):
            progress.close()
    return verdict_exit_code(result.verdict)


def add_commands(subparsers) -> None:
    """Add ``demo``."""
    s = subparsers.add_parser("demo", help="MyoHand onto a synthetic fused, noisy subject")
    s.add_argument("-o", "--output", default="skelmorph-demo")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("-q", "--quiet", action="store_true")
    s.set_defaults(func=_cmd_demo)
