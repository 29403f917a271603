"""The ``skelmorph`` command line: thin — parses, calls the library, prints.

One module per subcommand (or small group), each with ``add_commands(subparsers)``:

==============  ==========================================
module          subcommands
==============  ==========================================
:mod:`.info`    ``info``
:mod:`.convert` ``convert``
:mod:`.render`  ``render``
:mod:`.register` ``register``
:mod:`.config`  ``config``
:mod:`.demo`    ``demo``
:mod:`.cohort`  ``cohort``, ``ssm build | show | sample``
:mod:`.transfer` ``transfer geometry | motion``, ``export``
:mod:`.report`  ``report``
:mod:`.segment` ``segment``
:mod:`.personalise` ``personalise``
==============  ==========================================

Handlers import the library lazily, so ``skelmorph --help`` stays fast. Every
foreseeable bad input ends in one line ``skelmorph: error: ...`` and exit code 2.
"""

from __future__ import annotations

import argparse
import sys

from ..model import TemplateError
from . import (
    cohort,
    config,
    convert,
    demo,
    info,
    personalise,
    register,
    render,
    report,
    segment,
    transfer,
)

#: The subcommand modules, in the order ``skelmorph --help`` lists them.
COMMAND_MODULES = (info, convert, render, register, config, demo, cohort, transfer, report,
                   segment, personalise)


def build_parser() -> argparse.ArgumentParser:
    """The ``skelmorph`` argument parser with every subcommand."""
    p = argparse.ArgumentParser(
        prog="skelmorph",
        description="Warp a generic skeleton template onto a subject (surface or image).",
    )
    sub = p.add_subparsers(dest="command", required=True)
    for module in COMMAND_MODULES:
        module.add_commands(sub)
    return p


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    return f"skelmorph: warning: {message}\n"


#: Library advice (Python keywords) -> what the command line offers instead.
CLI_ADVICE = (
    ("pass length_scale=1000 (or check_units=False for a truly tiny object)",
     "pass --units m if it is a target mesh in metres"),
    ("pass geometry_dir= to", "pass --geometry-dir set to"),
)


def cli_message(exc: BaseException) -> str:
    """The error's one line, its advice worded for the command line."""
    text = " ".join(str(exc).split())
    for python, cli in CLI_ADVICE:
        text = text.replace(python, cli)
    return text


def _interrupted(exc: BaseException) -> bool:
    """A Ctrl-C that surfaced inside compiled code as a ``SystemError``."""
    seen = exc
    while seen is not None:
        if isinstance(seen, KeyboardInterrupt):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def main(argv: list[str] | None = None) -> int:
    """Run ``skelmorph`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit code."""
    import warnings

    warnings.formatwarning = _one_line_warning
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe is reported here, not at exit
        return code
    except TemplateError as exc:
        print(f"skelmorph: error: {cli_message(exc)}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"skelmorph: error: file not found: {exc.filename}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("skelmorph: interrupted (nothing half-written is left)", file=sys.stderr)
        return 130
    except SystemError as exc:
        if not _interrupted(exc):
            raise
        print("skelmorph: interrupted (nothing half-written is left)", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of stdout left (``skelmorph demo | head``)
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit
        print("skelmorph: standard output was closed by its reader; stopped (nothing "
              "half-written is left)", file=sys.stderr)
        return 141


if __name__ == "__main__":
    sys.exit(main())
