"""Every command the README shows, checked against the real command line.

Collected from README.md: each line of its fenced code blocks (``&&`` chains split, a
leading ``$`` prompt dropped) and each inline code span, kept when it starts with
``skelmorph`` (or ``python benchmarks/``). Synopses are expanded into command lines:
an ``[optional]`` part gives a line with it and one without, ``a/b/c`` subcommand
alternatives and ``{x,y}`` suffixes give one line each, ``TARGET...`` is one target, and
UPPER-CASE placeholders take the values of :data:`PARSE_VALUES`.

What each gets:

* **parsed, all of them**, by ``skelmorph.cli.build_parser()``: an unknown subcommand,
  an unknown option or a missing argument fails (argparse's exit 2). A span that names
  only (sub)commands and is no command line by itself (``skelmorph register`` in prose,
  ``skelmorph ssm build/show/sample``, ``skelmorph transfer ...``) is checked to name
  existing subcommands;
* **run**, the cheap ones, with :func:`skelmorph.cli.main` on built-in models and small
  real data (placeholders from :func:`_run_values`): ``info``, ``config``, ``convert``,
  ``render``, ``export`` (``.osim``, ``.xml``; ``.glb`` when pygltflib is installed),
  ``register`` with a fast schedule (``--config`` given a two-level TOML, 8 iterations, a
  1,500-vertex MyoHand onto itself moved and scaled) and ``report`` on its result;
* **parsed only**: ``demo`` (run whole, default schedule, by
  tests/test_cli.py::test_demo_end_to_end), ``cohort``, ``ssm``, ``transfer`` and
  ``segment`` (minutes each; their own tests run them on small data), and ``register``
  as the README writes it without ``--config`` (the default schedule);
* ``python benchmarks/NAME.py [--flags]``: the script exists, declares each flag, and
  ``run.py --only`` names existing sections (the scripts themselves take minutes).
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import importlib.util
import itertools
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

from skelmorph.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

#: Placeholder values for parsing (they need not exist: only the parser sees them).
PARSE_VALUES = {
    "MODEL": "myohand", "IN": "model.osim", "OUT": "out", "PNG": "hand.png",
    "TEMPLATE": "myohand", "TARGET": "target.stl", "FILE": "lowerlimb", "DIR": "cohort",
    "ADDR": "tcp://127.0.0.1:8786", "RESULT": "out", "REF": "ref.nii.gz",
    "TARGET_IMAGE": "ct.nii.gz", "PRESET": "lowerlimb",
}
#: Subcommands whose README lines are run here (the others are parsed only, see above).
RUN = {"info", "config", "convert", "render", "export", "register", "report"}


def _spans(text: str) -> list[str]:
    """Command lines of the fenced blocks, and the inline code spans."""
    out, fenced = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            out += [part.strip() for part in line.split("&&")]
    prose = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    out += re.findall(r"`([^`\n]+)`", prose)
    return [s.removeprefix("$ ").strip() for s in out]


def readme_commands(prefix: str) -> list[str]:
    """Every README span starting with ``prefix`` (e.g. ``"skelmorph "``), in order, once."""
    seen = dict.fromkeys(s for s in _spans(README.read_text(encoding="utf-8"))
                         if s.startswith(prefix))
    return list(seen)


def expand(synopsis: str) -> list[list[str]]:
    """Token lists of the command lines a synopsis stands for (module docstring)."""
    optional = re.findall(r"\[([^\]]*)\]", synopsis)
    if optional:  # with each optional part and without it
        with_it = synopsis.replace(f"[{optional[0]}]", optional[0], 1)
        without = " ".join(synopsis.replace(f"[{optional[0]}]", "", 1).split())
        return expand(with_it) + expand(without)
    tokens = shlex.split(synopsis)[1:]  # without "skelmorph"
    choices = []
    for tok in tokens:
        brace = re.fullmatch(r"(.*)\{([^}]*)\}(.*)", tok)
        if brace:
            choices.append([brace[1] + c + brace[3] for c in brace[2].split(",")])
        elif "/" in tok and not any(ch in tok for ch in ".-") and tok.islower():
            choices.append(tok.split("/"))  # ssm build/show/sample
        else:
            choices.append([tok.removesuffix("...") if tok != "..." else tok])
    return [list(c) for c in itertools.product(*choices)]


def substitute(tokens: list[str], values: dict[str, str]) -> list[str]:
    """UPPER-CASE placeholders (a whole token, or the stem of ``OUT.osim``) replaced."""
    out = []
    for tok in tokens:
        m = re.fullmatch(r"([A-Z][A-Z_]*)(\..+)?", tok)
        if m and m[1] in values:
            tok = values[m[1]] + (m[2] or "")
        out.append(tok)
    return out


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def mention(tokens: list[str]) -> bool:
    """Whether the tokens only name (sub)commands, maybe ending in ``...``, and are not a
    command line by themselves (``skelmorph register`` in prose; ``skelmorph config`` is
    a command)."""
    parser = build_parser()
    for i, tok in enumerate(tokens):
        if tok == "...":
            return i == len(tokens) - 1
        sub = _subcommands(parser)
        if tok not in sub:
            return False
        parser = sub[tok]
    try:
        parse(tokens)
    except pytest.fail.Exception:
        return True
    return False


def check_names(tokens: list[str]) -> None:
    parser = build_parser()
    for tok in tokens:
        if tok == "...":
            assert _subcommands(parser), f"'...' after {tokens}: no subcommands there"
            return
        sub = _subcommands(parser)
        assert tok in sub, f"README names 'skelmorph {' '.join(tokens)}': no {tok!r}"
        parser = sub[tok]


class _UsageError(Exception):
    pass


def _raise(message: str):
    raise _UsageError(message)


def parse(tokens: list[str]) -> argparse.Namespace:
    """The real parser on ``tokens``; a usage error fails the test with its message."""
    parser = build_parser()
    todo = [parser]
    while todo:  # every (sub)parser reports instead of exiting
        p = todo.pop()
        p.error = _raise
        todo += _subcommands(p).values()
    try:
        return parser.parse_args(tokens)
    except _UsageError as exc:
        pytest.fail(f"README command 'skelmorph {' '.join(tokens)}' does not parse: {exc}")


SKELMORPH = readme_commands("skelmorph ")


def test_the_readme_shows_commands():
    """The collector finds the README's commands (a change of format must not empty it)."""
    for expected in ("skelmorph demo -o skelmorph-demo", "skelmorph info myohand",
                     "skelmorph config lowerlimb", "skelmorph render myohand -o hand.png"):
        assert expected in SKELMORPH
    assert len(SKELMORPH) >= 15


@pytest.mark.parametrize("synopsis", SKELMORPH)
def test_every_readme_command_parses(synopsis):
    for tokens in expand(synopsis):
        if mention(tokens):
            check_names(tokens)
            continue
        args = parse(substitute(tokens, PARSE_VALUES))
        assert callable(args.func)


# ----------------------------------------------------------------------------- run
@pytest.fixture(scope="module")
def run_values(tmp_path_factory, lowerlimb):
    """Placeholders for the commands run here: built-ins, a small real model, a fast
    registration's inputs (its template, its target, a two-level schedule)."""
    from skelmorph import datasets, formats
    from skelmorph.formats.meshes import save_mesh

    tmp = tmp_path_factory.mktemp("readme")
    hand = datasets.decimate(datasets.myohand(), 1500)
    formats.save(hand, tmp / "hand")
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    save_mesh(tmp / "target.ply", 1.05 * hand.rest @ rot.T + 20.0, hand.faces)
    (tmp / "quick.toml").write_text('[schedule]\nmax_iterations = 8\n[[levels]]\n'
                                    'kind = "skeleton"\n[[levels]]\nkind = "bones"\n')
    return tmp, {
        "MODEL": str(tmp / "hand"), "IN": str(lowerlimb / "automatic_ICL_MRI.osim"),
        "TEMPLATE": str(tmp / "hand"), "TARGET": str(tmp / "target.ply"),
        "FILE": str(tmp / "quick.toml"), "PNG": str(tmp / "hand.png"),
        "PRESET": "lowerlimb", "RESULT": str(tmp / "result"),
    }


def _run_lines() -> list[str]:
    return [s for s in SKELMORPH if s.split()[1] in RUN]


def _prepare(tokens: list[str], tmp: Path, values: dict[str, str]) -> list[str] | None:
    """Concrete arguments for a README line of :data:`RUN`, or None when it is not run."""
    command = tokens[0]
    if command == "register" and "--config" not in tokens:
        return None  # the default schedule: parsed only (module docstring)
    if command == "export" and tokens[-1].endswith(".glb") and \
            importlib.util.find_spec("pygltflib") is None:
        return None
    vals = dict(values)
    out_name = {"register": "result", "report": "report.html"}.get(command, "out-" + "-".join(
        t.replace(".", "_") for t in tokens[1:]))
    vals["OUT"] = str(tmp / ("result" if command in ("register", "report") else out_name))
    args = substitute(tokens, vals)
    # relative outputs the README writes (hand.png, report.html) go into the folder
    return [str(tmp / a) if i and args[i - 1] == "-o" and not Path(a).is_absolute() else a
            for i, a in enumerate(args)]


def test_cheap_readme_commands_run(run_values, capsys):
    """The README's cheap commands, run in README order (``register`` before ``report``):
    exit 0 and their output written."""
    tmp, values = run_values
    lines = sorted(_run_lines(), key=lambda s: s.split()[1] == "report")
    ran = []
    for synopsis in lines:
        for tokens in expand(synopsis):
            if mention(tokens):
                continue
            args = _prepare(tokens, tmp, values)
            if args is None:
                continue
            rc = None
            with contextlib.suppress(SystemExit):
                rc = main(args)
            assert rc == 0, f"README command {synopsis!r} as {args}: exit {rc}"
            if "-o" in args:
                assert Path(args[args.index("-o") + 1]).exists(), args
            ran.append(args[0])
    capsys.readouterr()
    assert {"info", "config", "convert", "render", "export", "register", "report"} <= set(ran)
    assert (tmp / "result" / "metrics.json").is_file()


# ----------------------------------------------------------------------- benchmarks
def _declared_flags(script: Path) -> set[str]:
    tree = ast.parse(script.read_text(encoding="utf-8"))
    return {a.value for node in ast.walk(tree) if isinstance(node, ast.Call)
            and getattr(node.func, "attr", "") == "add_argument"
            for a in node.args if isinstance(a, ast.Constant) and str(a.value).startswith("--")}


def _sections(script: Path) -> tuple[str, ...]:
    tree = ast.parse(script.read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "SECTIONS":
            return ast.literal_eval(node.value)
    raise AssertionError(f"{script}: no SECTIONS")


@pytest.mark.parametrize("line", readme_commands("python benchmarks/"))
def test_readme_benchmark_commands_exist(line):
    tokens = shlex.split(line)
    script = ROOT / tokens[1]
    assert script.is_file(), f"README runs {tokens[1]}, which does not exist"
    flags = _declared_flags(script)
    for i, tok in enumerate(tokens[2:], start=2):
        if tok.startswith("--"):
            assert tok in flags, f"README: {script.name} has no option {tok} ({sorted(flags)})"
            if tok == "--only" and script.name == "run.py":
                unknown = set(tokens[i + 1].split(",")) - set(_sections(script))
                assert not unknown, f"README: run.py --only names unknown sections {unknown}"


def test_config_prints_under_an_ascii_locale(capsys):
    """``skelmorph config`` reads its UTF-8 TOML as UTF-8 whatever the locale (a library
    that sets the C locale, as found by the run above in the whole suite, made the
    defaults' ``—`` a UnicodeDecodeError)."""
    import locale

    before = locale.setlocale(locale.LC_ALL)
    locale.setlocale(locale.LC_ALL, "C")
    try:
        assert main(["config"]) == 0 and main(["config", "lowerlimb"]) == 0
    finally:
        locale.setlocale(locale.LC_ALL, before)
    assert "[[levels]]" in capsys.readouterr().out
