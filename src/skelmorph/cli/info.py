"""``skelmorph info MODEL``: bones, joints with their limits, cycles and units of a model."""

from __future__ import annotations

import argparse

from ..model import Template
from .common import add_geometry_dir, load_model


def info_text(template: Template, name: str = "") -> str:
    """The ``skelmorph info`` report: bones, joints with limits (degrees), cycles, units."""
    from ..formats.meshes import mesh_report
    from ..results.tables import format_table
    from ..skeleton import count_cycles

    out = []
    lo, hi = template.bounding_box()
    out.append(f"model      {name}")
    out.append(f"units      {template.units}")
    out.append(f"bones      {template.n_bones}   vertices {template.n_vertices}   "
               f"faces {len(template.faces)}")
    out.append(f"joints     {len(template.joints)}   cycles {count_cycles(template)}   "
               f"frames {len(template.frames)}   surfaces {len(template.surfaces)}")
    out.append("bbox (mm)  " + " ".join(f"{a:.1f}..{b:.1f}" for a, b in zip(lo, hi, strict=True)))
    rows = []
    for b, bone in enumerate(template.bone_names):
        v, f = template.bone_mesh(b)
        r = mesh_report(v, f)
        rows.append([bone, len(v), len(f), f"{r['area']:.1f}", "yes" if r["watertight"] else "no"])
    out.append("")
    out.append(format_table(rows, ["bone", "vertices", "faces", "area mm2", "watertight"]))
    if template.joints:
        rows = []
        for j in template.joints:
            d = j.limits.degrees
            dof = ",".join(x for x in j.dofs if x) or "-"
            rows.append([j.name, j.parent, j.child,
                         " ".join(f"{d[k, 0]:.0f}/{d[k, 1]:.0f}" for k in range(3)),
                         f"{j.limits.shift:.2g}", dof])
        out.append("")
        out.append(format_table(rows, ["joint", "parent", "child", "max deg x+/x- y+/y- z+/z-",
                                       "shift mm", "dofs"]))
    return "\n".join(out)


def _cmd_info(args: argparse.Namespace) -> int:

    print(info_text(load_model(args.model, args.geometry_dir), args.model))
    return 0


def add_commands(subparsers) -> None:
    """Add ``info``."""
    s = subparsers.add_parser("info", help="bones, joints, limits, cycles, units of a model")
    s.add_argument("model", help="model folder, .osim, MJCF .xml, mesh(es), or myohand/dog")
    add_geometry_dir(s)
    s.set_defaults(func=_cmd_info)
