"""``skelmorph personalise TEMPLATE BONES -o subject.xml|.osim``: a subject-specific
musculoskeletal model (:func:`skelmorph.musculoskeletal.personalise.personalise`).

TEMPLATE: ``myoleg``, a MuJoCo MJCF ``.xml`` or an OpenSim ``.osim`` with muscles
(``gait2392`` / ``rajagopal2016``: :func:`skelmorph.datasets.opensim_model`; the subject is
then written as ``.osim``, the template's XML patched, and checked in OpenSim).
BONES: the subject's bone surfaces -- one mesh file, a folder of meshes, a model (e.g. an
``.osim``), or a label map from a segmented CT / MRI (``.nii.gz``, ``.nrrd``, ``.mha``:
every label's surface), merged.
Prints the per-bone fit, the verdict, the MuJoCo check and the muscles whose paths changed
most. Exit codes: 0 ok; 3 the registration's verdict is ``failed`` or the model did not
simulate (the model is written all the same); 2 bad input (one line, nothing written).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import UNITS_TO_MM, registration_progress


def _cmd_personalise(args: argparse.Namespace) -> int:
    from ..model import TemplateError
    from ..musculoskeletal.osim_template import OsimMusculoskeletal
    from ..musculoskeletal.personalise import load_bones, load_msk_template, personalise
    from ..registration import load_config
    from .register import verdict_exit_code

    out = Path(args.output)
    if out.suffix.lower() not in (".xml", ".osim"):
        raise TemplateError(f"{out}: write the subject model as MuJoCo MJCF (.xml) or "
                            "OpenSim (.osim, the right leg)")
    if out.exists() and out.is_dir():
        raise TemplateError(f"{out} is a folder: give the .xml file to write")
    if out.suffix.lower() == ".osim":  # refused before the registration runs (the OpenSim
        # template's check needs it too)
        from ..musculoskeletal.opensim_model import require_opensim

        require_opensim()
    load_config(args.config)
    _, source = load_msk_template(args.template)  # a bad template: refused before the bones
    is_osim = isinstance(source, OsimMusculoskeletal)
    if is_osim and out.suffix.lower() != ".osim":
        raise TemplateError(f"{out}: an OpenSim template's subject is written as .osim")
    bones = [b for b in args.bones.split(",") if b] if args.bones else None
    target = load_bones(args.bones_input, length_scale=UNITS_TO_MM[args.units])
    progress = registration_progress(args.quiet)
    try:
        result = personalise(args.template, target, config=args.config, bones=bones,
                             progress=progress, poses=args.poses,
                             joint_centres=args.joint_centres)
    finally:
        if hasattr(progress, "close"):
            progress.close()
    result.save(out)
    reg = result.registration
    print(f"schedule {reg.schedule}")
    print(f"{'bone':<12} {'to target mm':>12}  verdict")
    for b in reg.verdict.bones if reg.verdict is not None else []:
        print(f"{b.bone:<12} {b.to_target_mean:>12.2f}  {b.status}")
    if reg.verdict is not None:
        print(f"verdict: {reg.verdict.status}")
    chk = result.check
    if is_osim:
        _print_osim_check(chk)
    else:
        _print_mujoco_check(result, out)
    print("muscles whose paths changed most (mean length over the range of motion, L0):")
    for name, dl, dl0 in result.changed_muscles(args.top):
        print(f"  {name:<16} length {100 * dl:+6.1f} %   L0 {100 * dl0:+6.1f} %")
    t = result.timings
    print("time: " + ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in t.items()))
    print(f"wrote {out}")
    code = verdict_exit_code(reg.verdict)
    return 3 if not chk["finite"] else code


def _print_osim_check(chk: dict) -> None:
    print(f"OpenSim: loads, initSystem; lengths over {len(chk['coordinates'])} coordinate "
          f"sweeps {'finite' if chk['finite'] else 'NOT FINITE'}; largest second difference "
          "of a muscle length (mm), subject / template:")
    print("  " + ", ".join(f"{c} {chk['max_jump_mm'][c]:.2f} / "
                           f"{chk['template_max_jump_mm'][c]:.2f}" for c in chk["coordinates"]))
    moved = chk.get("conditional_points_moved", {})
    if moved:
        print(f"conditional path points whose range ends moved to reconnect the path: "
              f"{len(moved)}")
    wraps = chk.get("wraps_refit", {})
    if wraps:
        print(f"wrap objects re-fitted to keep their muscles' points outside: {len(wraps)} "
              f"(largest shift {max(v['shift_mm'] for v in wraps.values()):.1f} mm)")
    for r in chk.get("points_entering_wraps", [])[:5]:
        print(f"  WARNING: {r['point']} inside {r['wrap']} at {r['coordinate']} "
              f"{r['angle']:.2f} rad ({r['clearance_mm']:.1f} mm; template "
              f"{r['template_clearance_mm']:.1f} mm outside)")


def _print_mujoco_check(result, out: Path) -> None:
    chk = result.check
    print(f"MuJoCo: {chk['steps']} steps under gravity {chk['gravity']} with muscles at "
          f"{chk['activation']}: {'finite' if chk['finite'] else 'NOT FINITE'}; shortest "
          f"tendon {chk['tendon_min_mm']:.1f} mm")
    if out.suffix.lower() == ".osim":
        from ..musculoskeletal.mjcf_model import sample_poses
        from ..musculoskeletal.opensim_model import compare_lengths, compare_moment_arms

        cmp = compare_lengths(result.model, out, sample_poses(result.model, 30, 1))
        print(f"OpenSim: loads, initSystem; {cmp['within_1pct']} of {cmp['n']} muscle lengths "
              "within 1 % of MuJoCo's over 30 poses")
        arms = compare_moment_arms(result.model, out, ["hip_flexion_r", "knee_angle_r",
                                                       "ankle_angle_r"])
        print("OpenSim moment arms vs MuJoCo's (largest difference): " + ", ".join(
            f"{j} {v['max_abs_mm']:.2f} mm" for j, v in arms.items()))


def add_commands(subparsers) -> None:
    """Add ``personalise``."""
    s = subparsers.add_parser("personalise",
                              help="a subject-specific musculoskeletal model (MuJoCo, OpenSim)")
    s.add_argument("template", help="myoleg, gait2392, rajagopal2016 (a local copy of "
                                    "opensim-models), a MuJoCo MJCF .xml or an OpenSim .osim "
                                    "with muscles")
    s.add_argument("bones_input", metavar="BONES",
                   help="the subject's bones: a mesh file, a folder of meshes, a model or "
                        "a label map (.nii.gz, .nrrd, .mha)")
    s.add_argument("-o", "--output", required=True,
                   help="the subject model: .xml (MuJoCo) or .osim (OpenSim, right leg)")
    s.add_argument("--config", help="TOML schedule (see `skelmorph config`)")
    s.add_argument("--bones", help="register only these template bones (comma-separated)")
    s.add_argument("--units", choices=sorted(UNITS_TO_MM), default="mm",
                   help="length unit of a bone mesh file (default mm)")
    s.add_argument("--poses", type=int, default=300,
                   help="poses sampled over the range of motion for the muscles (300)")
    s.add_argument("--joint-centres", choices=("geometry", "carried"), default="geometry",
                   help="knee and ankle pivots and axes from the subject's articular "
                        "surfaces (geometry, default) or the template's carried (carried)")
    s.add_argument("--top", type=int, default=5, help="muscles listed (5)")
    s.add_argument("-q", "--quiet", action="store_true")
    s.set_defaults(func=_cmd_personalise)
