"""``skelmorph config``: print the default registration schedule (TOML)."""

from __future__ import annotations

import argparse


def default_config_text() -> str:
    """The default registration schedule, as the TOML text shipped with skelmorph."""
    from ..registration import default_config_path

    return default_config_path().read_text()


def _cmd_config(args: argparse.Namespace) -> int:
    print(default_config_text())
    return 0


def add_commands(subparsers) -> None:
    """Add ``config``."""
    s = subparsers.add_parser("config", help="print the default registration schedule (TOML)")
    s.set_defaults(func=_cmd_config)
