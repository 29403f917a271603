"""Real-data evaluation: surface registration of the four lower-limb subjects, 12 pairs.

Follows ``../shared/design/evaluation.md``. For each ordered pair (template A, target B)
of ICL_MRI, JIA_MRI, LHDL_CT, TLEM2_CT:

* **Bones**: those both subjects have: pelvis (the ``pelvis_no_sacrum`` mesh, bone name
  ``pelvis`` as the loader names it after its body) unless TLEM2_CT is in the pair,
  femur_r, tibia_r, patella_r, talus_r, calcn_r.
* **Geometry and frames.** The bones are the STAPLE (``automatic_*``) meshes: all bones
  of a subject sit in its scanner frame, in their scanned arrangement, and JIA_MRI's
  pelvis only exists there. The expert frames live in the ``manual_*`` models, whose
  meshes are the *same bones* (automatic vertices lie on the manual surfaces: 0.000 mm
  for pelvis, patella, talus, calcaneus, ~0.5-1 mm for the remeshed femur and tibia) but
  placed by the manual model's default pose: each bone sits 1-3 degrees and up to 36 mm
  away from its scanned place, differently per bone. So each expert frame is mapped
  into the scanner frame by its bone's rigid transform manual -> automatic (a
  point-to-surface ICP of the automatic vertices onto the manual mesh, residual listed
  by ``helpers.load_subject``, tests/helpers.py).
* **Template**: A's bones with A's expert frames and A's (STAPLE) joints, decimated to
  ~8,000 vertices. **Target**: B's bones concatenated into one unlabelled mesh (the
  method never sees B's labels); truth: B's separate bones.
* **Start**: skelmorph's automatic start (``initial.method = "inertia"``); every peer
  starts from the same ``initial_transform``.
* **Surface metrics** (:mod:`skelmorph.metrics`): per bone the symmetric mean distance,
  p95 and mislabelled share; per pair the mean over bones, the worst p95, the worst
  mislabelled share.
* **Frames**: hip centre = origin of ``hip_r_child`` (on the femur; the femoral head
  centre); knee = ``knee_r_parent`` (on the femur); ankle = ``ankle_r_child`` (on the
  talus). In these OpenSim models the knee and ankle CustomJoints rotate their one free
  coordinate (``knee_angle_r``, ``ankle_angle_r``) about the joint frame's **z** axis
  (``TransformAxis rotation1 = (0, 0, 1)``, checked when loading), so the joint axis is
  the frame's third column; axis errors are sign-insensitive angles in degrees. The
  carried frames (skelmorph: the result template's frames; peers:
  :func:`skelmorph.frames.carry_frames` on their registered positions, a local
  similarity fit near each frame) are compared with B's expert frames, and, for
  reference, STAPLE's automatic frames of B with the same expert frames.

Run ``python benchmarks/lowerlimb.py [--pairs N] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

from skelmorph.datasets import LOWERLIMB_SUBJECTS as SUBJECTS
from skelmorph.geometry.rigid import apply
from skelmorph.registration import register

# The evaluation protocol (subjects with expert frames, pair template and target, metrics,
# peers) is shared with tests/test_lowerlimb.py, in tests/helpers.py.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import (  # noqa: E402
    CONFIG,
    PEERS,
    evaluate,
    frame_table,
    load_subject,
    make_target,
    make_template,
    pair_bones,
)


def run_pair(a: str, b: str, methods=None, config=None, verbose: bool = True) -> dict:
    """Register A onto B with skelmorph and the peers; metrics of each (see module doc)."""
    methods = tuple(methods or ("skelmorph", *PEERS))
    config = CONFIG if config is None else config
    bones = tuple(pair_bones(a, b))
    template = make_template(a, bones)
    tv, tf = make_target(b, bones)
    sb = load_subject(b)
    truth = {n: sb.bones[n] for n in bones}
    out = {"template": a, "target": b, "bones": list(bones),
           "template_vertices": template.n_vertices, "target_vertices": len(tv),
           "staple_vs_expert": frame_table(sb.staple, sb.expert), "methods": {}}
    t0 = time.perf_counter()
    res = register(template, (tv, tf), config)
    t_sm = time.perf_counter() - t0
    start = res.initial_transform
    if "skelmorph" in methods:
        ev = evaluate(res.positions, template, truth, sb.expert)
        ev["time_s"] = t_sm
        ev["frames_returned"] = frame_table(res.template.frames, sb.expert)
        ev["joints_valid"] = res.summary()["joints_valid"]
        out["methods"]["skelmorph"] = ev
    ev = evaluate(apply(start, template.rest), template, truth, sb.expert)
    ev["time_s"] = res.timings["initial_alignment_s"]
    out["methods"]["start (initial alignment)"] = ev
    for name in methods:
        if name == "skelmorph":
            continue
        t0 = time.perf_counter()
        x = PEERS[name](template, tv, tf, start)
        ev = evaluate(x, template, truth, sb.expert)
        ev["time_s"] = time.perf_counter() - t0
        out["methods"][name] = ev
    if verbose:
        print_pair(out)
    return out


def all_pairs() -> list[tuple[str, str]]:
    return list(itertools.permutations(SUBJECTS, 2))


def run(pairs="all", methods=None, config=None, verbose: bool = True) -> dict:
    """Evaluate ``pairs`` ('all', an int n for the first n, or a list of (A, B)).

    ``methods``: 'skelmorph' and names of ``helpers.PEERS`` (default: all);
    ``config``: skelmorph's configuration (default :data:`CONFIG`; ``{}`` = library defaults).

    Returns ``{"pairs": [run_pair results], "average": {method: averages}}``.
    """
    if pairs == "all":
        pairs = all_pairs()
    elif isinstance(pairs, int):
        pairs = all_pairs()[:pairs]
    results = [run_pair(a, b, methods, config, verbose) for a, b in pairs]
    out = {"pairs": results, "average": average(results)}
    if verbose:
        print_average(out["average"], len(results))
    return out


_KEYS = ("mean", "p95_worst", "mislabelled_worst")
_FRAME_KEYS = ("hip_mm", "knee_mm", "knee_deg", "ankle_mm", "ankle_deg")


def average(results: list[dict]) -> dict:
    """Per method, the averages over pairs of the pair summaries, frame errors and time."""
    methods = list(results[0]["methods"]) if results else []
    out = {}
    for m in methods:
        rows = [r["methods"][m] for r in results if m in r["methods"]]
        avg = {k: float(np.mean([x["summary"][k] for x in rows])) for k in _KEYS}
        avg["mean_max_over_pairs"] = float(max(x["summary"]["mean"] for x in rows))
        avg["mislabelled_max_over_pairs"] = float(
            max(x["summary"]["mislabelled_worst"] for x in rows))
        for k in _FRAME_KEYS:
            vals = [x["frames"][k] for x in rows if k in x["frames"]]
            if vals:
                avg[k] = float(np.mean(vals))
        avg["time_s"] = float(np.mean([x["time_s"] for x in rows]))
        out[m] = avg
    staple = [r["staple_vs_expert"] for r in results]
    out["STAPLE automatic frames (reference)"] = {
        k: float(np.mean([s[k] for s in staple if k in s])) for k in _FRAME_KEYS
        if any(k in s for s in staple)}
    return out


def _fmt(v, spec=".2f"):
    return "-" if v is None else format(v, spec)


def print_pair(r: dict) -> None:
    print(f"\n{r['template']} -> {r['target']}  (template {r['template_vertices']} vertices, "
          f"target {r['target_vertices']})")
    bones = r["bones"]
    head = f"{'method':30s} {'mean':>6s} {'p95w':>6s} {'misl%':>6s} " + " ".join(
        f"{b[:8]:>8s}" for b in bones) + "  hip_mm knee_mm/deg ankle_mm/deg  time_s"
    print(head)
    for m, ev in r["methods"].items():
        s, fr = ev["summary"], ev["frames"]
        per = " ".join(f"{x['mean']:4.2f}/{100 * x['mislabelled']:<3.0f}"[:8].rjust(8)
                       for x in ev["bones"])
        print(f"{m:30s} {s['mean']:6.2f} {s['p95_worst']:6.2f} {100 * s['mislabelled_worst']:6.1f} "
              f"{per}  {_fmt(fr.get('hip_mm')):>6s} {_fmt(fr.get('knee_mm'))}/"
              f"{_fmt(fr.get('knee_deg'))} {_fmt(fr.get('ankle_mm'))}/"
              f"{_fmt(fr.get('ankle_deg'))}  {ev['time_s']:6.1f}")
    st = r["staple_vs_expert"]
    print(f"{'STAPLE frames vs expert':30s} {'':27s}{' ' * 9 * len(bones)}"
          f"{_fmt(st.get('hip_mm')):>6s} {_fmt(st.get('knee_mm'))}/{_fmt(st.get('knee_deg'))} "
          f"{_fmt(st.get('ankle_mm'))}/{_fmt(st.get('ankle_deg'))}")


def print_average(avg: dict, n_pairs: int) -> None:
    print(f"\nAverage over {n_pairs} pairs (mean = mean over bones; p95w, misl = worst bone; "
          "max = worst pair)")
    print(f"{'method':36s} {'mean':>6s} {'max':>6s} {'p95w':>6s} {'misl%':>6s} {'max%':>6s} "
          f"{'hip_mm':>7s} {'knee_mm':>7s} {'knee°':>6s} {'ankle_mm':>8s} {'ankle°':>6s} "
          f"{'time_s':>6s}")
    for m, a in avg.items():
        if "mean" not in a:
            print(f"{m:36s} {'':41s} {_fmt(a.get('hip_mm')):>7s} {_fmt(a.get('knee_mm')):>7s} "
                  f"{_fmt(a.get('knee_deg')):>6s} {_fmt(a.get('ankle_mm')):>8s} "
                  f"{_fmt(a.get('ankle_deg')):>6s}")
            continue
        print(f"{m:36s} {a['mean']:6.2f} {a['mean_max_over_pairs']:6.2f} {a['p95_worst']:6.2f} "
              f"{100 * a['mislabelled_worst']:6.1f} {100 * a['mislabelled_max_over_pairs']:6.1f} "
              f"{_fmt(a.get('hip_mm')):>7s} {_fmt(a.get('knee_mm')):>7s} "
              f"{_fmt(a.get('knee_deg')):>6s} {_fmt(a.get('ankle_mm')):>8s} "
              f"{_fmt(a.get('ankle_deg')):>6s} {a['time_s']:6.1f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=None, help="only the first N of the 12 pairs")
    p.add_argument("--pair", nargs=2, metavar=("A", "B"), help="one pair, e.g. ICL_MRI LHDL_CT")
    p.add_argument("--skelmorph-only", action="store_true", help="no peers")
    p.add_argument("--defaults", action="store_true",
                   help="skelmorph with the library's default schedule instead of CONFIG")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    args = p.parse_args(argv)
    pairs = [tuple(args.pair)] if args.pair else (args.pairs or "all")
    methods = ("skelmorph",) if args.skelmorph_only else None
    out = run(pairs, methods, config={} if args.defaults else None)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
