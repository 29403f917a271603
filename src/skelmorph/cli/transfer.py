"""``skelmorph transfer geometry | motion`` (soft tissue or a motion onto a registered
subject) and ``skelmorph export`` (a model, optionally animated, as .osim, .xml or .glb);
the library side is :mod:`skelmorph.transfer` and :mod:`skelmorph.formats.motion`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..model import Template, TemplateError
from .common import add_geometry_dir, load_model

if TYPE_CHECKING:
    from ..formats.motion import Motion


def _load_motion(path: str, template: Template, fps: float) -> Motion:
    """The motion named on the command line: a file (.mot/.sto, joint-axis .csv, qpos
    .npy/.txt) or 'fist' (MyoHand), read for ``template``."""
    from ..formats import motion as mo

    if path == "fist":
        return mo.motion_from_qpos(template, mo.myohand_fist_qpos(template), fps=fps,
                                   source="myohand fist (skelmorph)")
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in (".mot", ".sto"):
        return mo.read_mot(p, template)
    if suffix == ".csv":
        return mo.read_joint_csv(p, template)
    if suffix in (".npy", ".txt"):
        if not p.is_file():
            raise TemplateError(f"motion file not found: {p}")
        q = np.load(p) if suffix == ".npy" else np.loadtxt(p, ndmin=2)
        return mo.motion_from_qpos(template, q, fps=fps, source=str(p))
    raise TemplateError(f"{p.name}: a motion is a .mot/.sto (OpenSim), .csv (joint axes), "
                        ".npy/.txt (MuJoCo qpos rows) or 'fist' (MyoHand)")


def _write_motion_output(template: Template, motion: Motion | None, out: str, fps: float
                         ) -> Path:
    """Write a model (and its motion) to ``out``; the suffix picks the format."""
    from .. import formats
    from ..formats import motion as mo
    from ..formats.gltf import save_gltf

    p = Path(out)
    suffix = p.suffix.lower()
    if suffix == ".glb":
        return save_gltf(template, p, motion=motion, fps=fps)
    if motion is not None and suffix == ".csv":
        return mo.write_joint_csv(p, motion, template)
    if motion is not None and suffix == ".mot":
        return mo.write_mot(p, motion, template)
    if motion is None and suffix in (".osim", ".xml", ".mjcf") or (motion is None and not suffix):
        return formats.save(template, p)
    raise TemplateError(f"{p.name}: write a motion to .glb, .csv or .mot, a model to .osim, "
                        ".xml (MJCF), .glb or a folder")


def _cmd_transfer_geometry(args: argparse.Namespace) -> int:
    from .. import formats
    from ..formats.native import save_native
    from ..transfer import TransferInfo, transfer_surfaces

    result = Path(args.result)
    if not (result / "model").exists():
        raise TemplateError(f"{result} is not a registration result folder (no model/)")
    subject = formats.load(result / "model")
    src_path = args.source or (result / "source" if (result / "source").exists() else None)
    if src_path is None:
        raise TemplateError("the result folder has no source/ template: pass --source MODEL "
                            "(the template that was registered, with its surfaces)")
    source = formats.load(str(src_path))
    info = TransferInfo()
    new = transfer_surfaces(source, subject, args.surface or None,
                            cluster_size_relative=args.cluster_size, info=info)
    out = subject.copy()
    names = {s.name for s in new}
    out.surfaces = [s for s in out.surfaces if s.name not in names] + new
    save_native(out, args.output)
    for lv in info.levels:
        print(f"cluster size {lv['cluster_size_mm']:.1f} mm: {lv['iterations']} iterations, "
              f"last mean displacement {lv['mean_displacement_mm']:.4f} mm")
    print(f"wrote {args.output} ({len(new)} surfaces, {info.seconds:.1f} s)")
    return 0


def _cmd_transfer_motion(args: argparse.Namespace) -> int:
    from .. import formats

    subject = formats.load(args.model)
    reader = formats.load(args.source) if args.source else subject
    motion = _load_motion(args.motion, reader, args.fps)
    if args.source:
        motion.check(subject)
    out = _write_motion_output(subject, motion, args.output, args.fps)
    print(f"wrote {out} ({motion.n_frames} frames)")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    if args.motion and Path(args.output).suffix.lower() != ".glb":
        raise TemplateError("--motion goes only with a .glb output")
    template = load_model(args.model, args.geometry_dir)
    motion = _load_motion(args.motion, template, args.fps) if args.motion else None
    out = _write_motion_output(template, motion, args.output, args.fps)
    print(f"wrote {out}")
    return 0


def add_commands(subparsers) -> None:
    """Add ``transfer geometry``, ``transfer motion`` and ``export`` to a subparsers object."""
    s = subparsers.add_parser("transfer", help="carry soft tissue or a motion onto a subject")
    sub = s.add_subparsers(dest="transfer_command", required=True)
    g = sub.add_parser("geometry", help="template soft tissues onto a registered subject")
    g.add_argument("result", help="a registration result folder (from `skelmorph register`)")
    g.add_argument("-o", "--output", required=True, help="output model folder (native)")
    g.add_argument("--source", help="the registered template (default: RESULT/source)")
    g.add_argument("--surface", action="append", help="surface name (repeatable; default all)")
    g.add_argument("--cluster-size", type=float, default=0.5,
                   help="final cluster size, fraction of the bone scale (default 0.5)")
    g.set_defaults(func=_cmd_transfer_geometry)
    m = sub.add_parser("motion", help="play a motion on a subject and write it")
    m.add_argument("model", help="the subject model (folder, .osim, .xml, ...)")
    m.add_argument("motion", help=".mot/.sto, joint-axis .csv, qpos .npy/.txt, or 'fist'")
    m.add_argument("-o", "--output", required=True, help="OUT.glb, OUT.csv or OUT.mot")
    m.add_argument("--source", help="read the motion with this template (default: MODEL)")
    m.add_argument("--fps", type=float, default=30.0)
    m.set_defaults(func=_cmd_transfer_motion)
    e = subparsers.add_parser("export", help="write a model as .osim, MJCF .xml or glTF .glb")
    e.add_argument("model")
    e.add_argument("output", help="OUT.osim, OUT.xml or OUT.glb")
    e.add_argument("--motion", help="with .glb: a motion to animate (see `transfer motion`)")
    e.add_argument("--fps", type=float, default=30.0)
    add_geometry_dir(e)
    e.set_defaults(func=_cmd_export)
