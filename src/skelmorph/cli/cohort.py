"""``skelmorph cohort`` (one template onto many subjects, Dask) and ``skelmorph ssm build |
show | sample`` (a statistical shape model of a cohort folder); the library side is
:mod:`skelmorph.cohort` and :mod:`skelmorph.statistics`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..model import TemplateError


def _parse_coefficients(text: str) -> list[float]:
    """``--coefficients 1.5,-0.5``: mode coefficients in sigmas."""
    try:
        vals = [float(x) for x in text.replace(" ", "").split(",") if x != ""]
    except ValueError:
        raise TemplateError(
            f"--coefficients {text!r}: give comma-separated numbers in sigmas, e.g. 1.5,-0.5"
        ) from None
    return vals


def _cmd_cohort(args: argparse.Namespace) -> int:
    from ..cohort import SUMMARY_CSV, register_cohort

    res = register_cohort(
        args.template, args.targets, args.output, config=args.config,
        scheduler=args.scheduler, n_workers=args.workers, progress=not args.quiet,
    )
    print(res.table())
    n_fail = len(res.failed)
    print(f"{len(res.succeeded)} registered, {n_fail} failed, {res.wall_s:.1f} s; "
          f"summary in {Path(args.output) / SUMMARY_CSV}")
    return 1 if n_fail else 0


def _cmd_ssm_build(args: argparse.Namespace) -> int:
    from ..cohort import build_from_cohort

    model = build_from_cohort(args.cohort, scale=args.scale, n_modes=args.modes,
                              include_template=args.include_template)
    model.save(args.output)
    ratios = ", ".join(f"{r:.3f}" for r in model.explained_variance_ratio[:5])
    print(f"shape model: {model.n_training} instances, {model.n_modes} modes, "
          f"{model.n_vertices} vertices, {model.n_bones} bones")
    print("sigma (mm): " + ", ".join(f"{s:.3g}" for s in model.sigma[:5]) +
          f"; explained variance: {ratios}")
    print(f"wrote {args.output}")
    return 0


def _load_model_and_template(args: argparse.Namespace):
    """The shape model (``.npz``) and the template it was built on, as given on the line."""
    from ..formats import load as load_model
    from ..statistics import ShapeModel

    return ShapeModel.load(args.model), load_model(args.template)


def _cmd_ssm_show(args: argparse.Namespace) -> int:
    from ..statistics import render_modes

    model, template = _load_model_and_template(args)
    render_modes(model, template, args.output, modes=args.modes, extent=args.extent)
    print(f"wrote {args.output}")
    return 0


def _cmd_ssm_sample(args: argparse.Namespace) -> int:
    from ..cohort import sample_shapes
    from ..formats.native import save_native
    from ..fsutil import to_jsonable, write_text_atomic

    model, template = _load_model_and_template(args)
    out = Path(args.output)
    if args.random is not None:
        if args.random < 1:
            raise TemplateError(f"--random {args.random}: give a number of samples >= 1")
        rng = np.random.default_rng(args.seed)
        coeffs = [list(c) for c in rng.standard_normal((args.random, model.n_modes))]
        folders = [out / f"sample_{i:03d}" for i in range(args.random)]
    else:
        coeffs = [_parse_coefficients(args.coefficients) if args.coefficients else []]
        folders = [out]
    for folder, shape in zip(folders, sample_shapes(model, template, coeffs), strict=True):
        save_native(shape, folder)
    if args.random is not None:
        write_text_atomic(out / "coefficients.json", json.dumps(
            to_jsonable({f.name: c for f, c in zip(folders, coeffs, strict=True)}), indent=1))
    print(f"wrote {len(folders)} model folder(s) under {out}")
    return 0


def add_commands(subparsers) -> None:
    """Add ``cohort`` and ``ssm {build,show,sample}`` to the skelmorph command line."""
    s = subparsers.add_parser("cohort", help="register a template to many subjects (Dask)")
    s.add_argument("template", help="model folder, .osim, MJCF .xml, mesh(es), or myohand/dog")
    s.add_argument("targets", nargs="+", metavar="TARGET",
                   help="mesh files or models (their bones merged), one per subject")
    s.add_argument("-o", "--output", required=True, help="cohort folder (resumable)")
    s.add_argument("--scheduler", help="address of a running Dask scheduler "
                   "(default: a local cluster; 'inline': no Dask)")
    s.add_argument("--workers", type=int, help="local cluster workers (default: cores)")
    s.add_argument("--config", help="TOML schedule (see `skelmorph config`)")
    s.add_argument("-q", "--quiet", action="store_true")
    s.set_defaults(func=_cmd_cohort)

    s = subparsers.add_parser("ssm", help="statistical shape model of a cohort")
    ssm = s.add_subparsers(dest="ssm_command", required=True)
    b = ssm.add_parser("build", help="build a shape model from a cohort folder")
    b.add_argument("cohort", help="folder written by `skelmorph cohort`")
    b.add_argument("-o", "--output", required=True, help="model file (.npz)")
    b.add_argument("--scale", action="store_true", help="remove each bone's scale too")
    b.add_argument("--modes", type=int, help="keep the first K modes")
    b.add_argument("--include-template", action="store_true",
                   help="add the template as one more training shape")
    b.set_defaults(func=_cmd_ssm_build)

    b = ssm.add_parser("show", help="draw the first modes (-/+ extent sigma) to a PNG")
    b.add_argument("model", help="shape model (.npz)")
    b.add_argument("--template", required=True, help="the template the model was built on")
    b.add_argument("-o", "--output", required=True, help="PNG file")
    b.add_argument("--modes", type=int, default=3)
    b.add_argument("--extent", type=float, default=3.0, help="in sigmas")
    b.set_defaults(func=_cmd_ssm_show)

    b = ssm.add_parser("sample", help="write synthesised shapes as native model folders")
    b.add_argument("model", help="shape model (.npz)")
    b.add_argument("--template", required=True, help="the template the model was built on")
    b.add_argument("-o", "--output", required=True, help="output folder")
    g = b.add_mutually_exclusive_group()
    g.add_argument("--coefficients", help="c1,c2,... in sigmas (default: the mean)")
    g.add_argument("--random", type=int, help="N random shapes (coefficients ~ N(0, 1))")
    b.add_argument("--seed", type=int, default=0)
    b.set_defaults(func=_cmd_ssm_sample)
