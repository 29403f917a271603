"""``skelmorph segment TEMPLATE --reference REF TARGET -o OUT``: bones segmented in a CT /
MRI image by registration with image correspondences (:mod:`skelmorph.segment`).

Exit codes: 0 ok or suspect; 3 the verdict is ``failed`` (a bone's image similarity fell,
it left the region its start is trusted to, or, with ``--truth``, it ended farther from
the truth than its start); 2 bad input. One ``warning:`` line per bad bone (stderr)."""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

from ..model import TemplateError

#: ``--feature``'s choices: :data:`skelmorph.segment.FEATURES` (not imported here, so that
#: building the parser loads no handler's library; ``tests/test_cli.py`` checks they agree).
FEATURE_CHOICES = ("auto", "moments", "profiles", "edges")


def _cmd_segment(args: argparse.Namespace) -> int:
    from .. import formats
    from ..segment import segment, write_segmentation

    template = formats.load(args.template)
    ref_positions = None
    if args.reference_positions:
        placed = formats.load(args.reference_positions)
        if placed.rest.shape != template.rest.shape:
            raise TemplateError(f"--reference-positions {args.reference_positions}: "
                                f"{placed.n_vertices} vertices, the template has "
                                f"{template.n_vertices}; give the same model placed in the "
                                "reference image")
        ref_positions = placed.rest
    truth_ids = None
    if args.truth_ids:
        try:
            raw = json.loads(Path(args.truth_ids).read_text(encoding="utf-8"))
            truth_ids = {int(k): str(v) for k, v in raw.items()}
        except (OSError, ValueError, AttributeError) as exc:
            raise TemplateError(f"--truth-ids {args.truth_ids}: not a JSON object "
                                f"{{label id: bone name}} ({exc})") from None
    config: Any = args.config
    if args.start_threshold is not None:
        base: dict = {}
        if args.config:
            path = Path(args.config)
            if not path.is_file():
                raise TemplateError(f"configuration file not found: {path}")
            try:
                base = tomllib.loads(path.read_text(encoding="utf-8"))
            except tomllib.TOMLDecodeError as exc:
                raise TemplateError(f"configuration {path} is not valid TOML: {exc}") from None
        base.setdefault("segment", {}).update(start="threshold",
                                              start_threshold=float(args.start_threshold))
        config = base
    initial = None
    if args.initial_transform and args.landmarks:
        raise TemplateError("give either --initial-transform or --landmarks, not both")
    if args.initial_transform:
        from ..formats.images import load_transform

        initial = load_transform(args.initial_transform, frame=args.transform_frame,
                                 invert=args.invert_transform)
    if args.landmarks:
        from ..formats.images import landmark_transform, load_landmarks

        a, _ = load_landmarks(args.landmarks[0], frame=args.transform_frame)
        b, _ = load_landmarks(args.landmarks[1], frame=args.transform_frame)
        initial = landmark_transform(a, b, scale=not args.rigid_landmarks)
    result = segment(template, args.reference, args.target, reference_positions=ref_positions,
                     feature=args.feature, config=config, ground_truth=args.truth,
                     truth_ids=truth_ids, initial_transform=initial, progress=True)
    write_segmentation(result, args.output, pictures=not args.no_pictures,
                       mesh_frame="ras" if args.ras else "lps")
    m = result.metrics
    line = (f"segmented {m['n_bones']} bones ({m['n_vertices']} vertices) in "
            f"{result.timings['total_s']:.1f} s, {m['iterations']} iterations")
    line += f", verdict {m['verdict']}"
    if "mean_distance" in m:
        line += (f"; mean surface distance {m['mean_distance']:.2f} mm, "
                 f"mean Dice {m['mean_dice']:.3f}")
    print(line + f" -> {args.output}")
    for warning in m.get("start_warnings", []):
        print(f"warning: start: {warning}", file=sys.stderr)
    for name, reason in m.get("verdict_reasons", {}).items():
        print(f"warning: {name}: {m['verdicts'][name]} ({reason})", file=sys.stderr)
    return 3 if m["verdict"] == "failed" else 0


def add_commands(subparsers) -> None:
    """Add ``segment``."""
    p = subparsers.add_parser(
        "segment", help="register a template into a CT/MRI image (image correspondences)",
        description="Register TEMPLATE (placed in the reference image) into TARGET_IMAGE "
                    "with image features learnt in the reference image; write the model, "
                    "a label volume, meshes, metrics and pictures to OUT.")
    p.add_argument("template", metavar="TEMPLATE", help="any model path (skelmorph formats)")
    p.add_argument("--reference", required=True, metavar="REF_IMAGE",
                   help="image in which TEMPLATE (or --reference-positions) is registered")
    p.add_argument("target", metavar="TARGET_IMAGE", help="image to segment")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="output folder")
    p.add_argument("--reference-positions", metavar="MODEL",
                   help="the same model placed in the reference image (default: TEMPLATE)")
    p.add_argument("--feature", choices=FEATURE_CHOICES, default=None,
                   help="image feature (default: [segment] feature, 'auto': 'edges' for a "
                        "CT template from a scan of another voxel size, else 'moments')")
    p.add_argument("--initial-transform", metavar="FILE",
                   help="placement of TEMPLATE in TARGET_IMAGE: a 4x4 text matrix "
                        "(x_target = M x_template, LPS mm; see --transform-frame) or an ITK "
                        "transform file (.tfm/.h5/.mat, 3D Slicer's saved transforms: LPS, "
                        "resampling direction, inverted on reading)")
    p.add_argument("--landmarks", nargs=2, metavar=("TEMPLATE_POINTS", "IMAGE_POINTS"),
                   help="start from corresponding landmarks (>= 3, same order) on the "
                        "template and in TARGET_IMAGE: the least-squares similarity between "
                        "them; 3D Slicer markups (.mrk.json, .fcsv: their coordinate "
                        "system is read) or text 'x y z' per line (see --transform-frame)")
    p.add_argument("--rigid-landmarks", action="store_true",
                   help="the landmark start without scale (rigid)")
    p.add_argument("--transform-frame", choices=("lps", "ras"), default="lps",
                   help="frame of a 4x4 text matrix or a text landmark file (default lps; "
                        "ras: 3D Slicer's scene)")
    p.add_argument("--invert-transform", action="store_true",
                   help="invert the --initial-transform (a file written the other way)")
    p.add_argument("--ras", action="store_true",
                   help="write the bone meshes in RAS (default: LPS, the image frame)")
    p.add_argument("--truth", metavar="LABELS",
                   help="ground-truth labels (any grid: resampled onto the target's in "
                        "physical space, nearest neighbour)")
    p.add_argument("--truth-ids", metavar="JSON",
                   help="JSON {label id: bone name} for --truth (default: b+1 -> bone b)")
    p.add_argument("--start-threshold", type=float, default=None, metavar="LEVEL",
                   help="start automatically: the target's iso-surface at LEVEL (e.g. 200 "
                        "HU), then the surface registration's robust start on it")
    p.add_argument("--config", metavar="FILE", help="TOML: registration sections + [segment]")
    p.add_argument("--no-pictures", action="store_true", help="skip the PNG pictures")
    p.set_defaults(func=_cmd_segment)
