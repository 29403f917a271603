"""The ``skelmorph`` command line: thin — parses, calls the library, prints.

Every foreseeable bad input ends in one line ``skelmorph: error: ...`` and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .model import Template, TemplateError


def _fmt_table(rows: list[list], header: list[str]) -> str:
    cells = [header] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def info_text(template: Template, name: str = "") -> str:
    """The ``skelmorph info`` report: bones, joints with limits (degrees), cycles, units."""
    from .formats.meshes import mesh_report

    out = []
    lo, hi = template.bounding_box()
    out.append(f"model      {name}")
    out.append(f"units      {template.units}")
    out.append(f"bones      {template.n_bones}   vertices {template.n_vertices}   "
               f"faces {len(template.faces)}")
    out.append(f"joints     {len(template.joints)}   cycles {template.cycles()}   "
               f"frames {len(template.frames)}   surfaces {len(template.surfaces)}")
    out.append("bbox (mm)  " + " ".join(f"{a:.1f}..{b:.1f}" for a, b in zip(lo, hi, strict=True)))
    rows = []
    for b, bone in enumerate(template.bone_names):
        v, f = template.bone_mesh(b)
        r = mesh_report(v, f)
        rows.append([bone, len(v), len(f), f"{r['area']:.1f}", "yes" if r["watertight"] else "no"])
    out.append("")
    out.append(_fmt_table(rows, ["bone", "vertices", "faces", "area mm2", "watertight"]))
    if template.joints:
        rows = []
        for j in template.joints:
            d = j.limits.degrees
            dof = ",".join(x for x in j.dofs if x) or "-"
            rows.append([j.name, j.parent, j.child,
                         " ".join(f"{d[k, 0]:.0f}/{d[k, 1]:.0f}" for k in range(3)),
                         f"{j.limits.shift:.2g}", dof])
        out.append("")
        out.append(_fmt_table(rows, ["joint", "parent", "child", "max deg x+/x- y+/y- z+/z-",
                                     "shift mm", "dofs"]))
    return "\n".join(out)


def load_target(path: str) -> tuple[np.ndarray, np.ndarray]:
    """A target surface: a mesh file, or any model whose bones are merged (unlabelled)."""
    from . import formats
    from .formats.meshes import load_mesh

    p = Path(path)
    if p.suffix.lower() in formats.MESH_SUFFIXES and p.is_file():
        return load_mesh(p)
    t = formats.load(path)
    return t.rest, t.faces


def _cmd_info(args) -> int:
    from . import formats

    print(info_text(formats.load(args.model), args.model))
    return 0


def _cmd_convert(args) -> int:
    from . import formats

    out = formats.save(formats.load(args.input), args.output)
    print(f"wrote {out}")
    return 0


def _cmd_render(args) -> int:
    from . import formats
    from .report import render_template

    t = formats.load(args.model)
    out = render_template(t, args.output, title=Path(args.model).name)
    print(f"wrote {out}")
    return 0


def _cmd_register(args) -> int:
    from . import formats
    from .outputs import print_summary, write_registration
    from .registration import register

    template = formats.load(args.template)
    target = load_target(args.target)
    result = register(template, target, args.config, progress=not args.quiet)
    metrics = write_registration(result, target, args.output)
    print_summary(result, metrics)
    print(f"wrote {args.output}")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    run_demo(args.output, seed=args.seed, quiet=args.quiet)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="skelmorph",
        description="Warp a generic skeleton template onto a subject (surface or image).",
    )
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("info", help="bones, joints, limits, cycles, units of a model")
    s.add_argument("model", help="model folder, .osim, MJCF .xml, mesh(es), or myohand/dog")
    s.set_defaults(func=_cmd_info)

    s = sub.add_parser("convert", help="convert a model between formats")
    s.add_argument("input")
    s.add_argument("output", help="a folder (native), .osim or .xml (MJCF)")
    s.set_defaults(func=_cmd_convert)

    s = sub.add_parser("render", help="draw a model with its joint frames to a PNG")
    s.add_argument("model")
    s.add_argument("-o", "--output", required=True)
    s.set_defaults(func=_cmd_render)

    s = sub.add_parser("register", help="register a template onto a target surface")
    s.add_argument("template")
    s.add_argument("target", help="a mesh file (e.g. a CT isosurface) or a model (merged)")
    s.add_argument("-o", "--output", required=True, help="output folder")
    s.add_argument("--config", help="TOML schedule (see `skelmorph config`)")
    s.add_argument("-q", "--quiet", action="store_true")
    s.set_defaults(func=_cmd_register)

    s = sub.add_parser("config", help="print the default registration schedule (TOML)")
    s.set_defaults(func=lambda a: print(_default_config_text()) or 0)

    s = sub.add_parser("demo", help="MyoHand onto a synthetic fused, noisy subject")
    s.add_argument("-o", "--output", default="skelmorph-demo")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("-q", "--quiet", action="store_true")
    s.set_defaults(func=_cmd_demo)

    # Subcommands that live beside their capability (each module's add_cli).
    from importlib import import_module

    for module in PLUGIN_MODULES:
        try:
            mod = import_module(f"skelmorph.{module}")
        except ModuleNotFoundError as exc:  # an optional extra is not installed
            if exc.name and exc.name.startswith("skelmorph") and exc.name != f"skelmorph.{module}":
                raise
            continue
        mod.add_cli(sub)
    return p


#: Modules that add their own subcommands: cohort/ssm, transfer/export, report, segment.
PLUGIN_MODULES = ("cohort", "transfer", "html_report", "segment")


def _default_config_text() -> str:
    from .registration import default_config_path

    return default_config_path().read_text()


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    return f"skelmorph: warning: {message}\n"


def main(argv: list[str] | None = None) -> int:
    import warnings

    warnings.formatwarning = _one_line_warning
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except TemplateError as exc:
        print(f"skelmorph: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"skelmorph: error: file not found: {exc.filename}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("skelmorph: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
