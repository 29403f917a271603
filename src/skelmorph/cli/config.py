"""``skelmorph config [PRESET]``: print the default registration schedule, or a shipped
preset (TOML, merged over the defaults when used)."""

from __future__ import annotations

import argparse


def default_config_text() -> str:
    """The default registration schedule, as the TOML text shipped with skelmorph."""
    from ..registration import default_config_path

    return default_config_path().read_text(encoding="utf-8")


def preset_text(name: str) -> str:
    """The TOML text of the shipped preset ``name`` (it overrides the defaults)."""
    from ..model import TemplateError
    from ..registration import default_config_path, presets

    if name not in presets():
        raise TemplateError(f"unknown preset {name!r}; the presets: {', '.join(presets())}")
    return (default_config_path().parent / "presets" / f"{name}.toml").read_text(encoding="utf-8")


def _cmd_config(args: argparse.Namespace) -> int:
    name = args.preset or args.config
    print(default_config_text() if name is None else preset_text(name))
    return 0


def add_commands(subparsers) -> None:
    """Add ``config``."""
    s = subparsers.add_parser("config", help="print the default registration schedule (TOML)")
    s.add_argument("preset", nargs="?", default=None,
                   help="print this shipped preset instead (e.g. lowerlimb)")
    s.add_argument("--config", help="the same as PRESET")
    s.set_defaults(func=_cmd_config)
