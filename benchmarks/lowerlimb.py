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
  by :func:`load_subject`).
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
import functools
import itertools
import json
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skelmorph.datasets import decimate
from skelmorph.formats.opensim import load_osim
from skelmorph.frames import carry_frames
from skelmorph.geometry.closest import TriangleBVH
from skelmorph.geometry.rigid import apply, kabsch
from skelmorph.metrics import axis_angle_error, per_bone_surface_metrics, summarise
from skelmorph.model import Frame, Template, TemplateError
from skelmorph.registration import register

sys.path.insert(0, str(Path(__file__).resolve().parent))
from peers import PEERS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "lowerlimb"
SUBJECTS = ("ICL_MRI", "JIA_MRI", "LHDL_CT", "TLEM2_CT")
BONES = ("pelvis", "femur_r", "tibia_r", "patella_r", "talus_r", "calcn_r")
#: evaluated joint -> (frame name, whether its z axis is scored)
JOINT_FRAMES = {"hip": ("hip_r_child", False), "knee": ("knee_r_parent", True),
                "ankle": ("ankle_r_child", True)}
TEMPLATE_VERTICES = 8000
#: Gaussian width of the local similarity fit that carries a frame (fraction of the bone's
#: diagonal, :func:`skelmorph.frames.carry_frames`), the same for every method. The library
#: default 0.35 (sigma ~160 mm on a femur) lets the shaft decide where the femoral head
#: centre goes; 0.1 keeps the fit near the joint. Both are reported.
FRAME_LOCALITY = 0.1

#: The schedule used here (merged onto the defaults), and why:
#: * ``pose = false``: the template's joints come from OpenSim models (knee and ankle
#:   hinges with zero shift, the patella *welded* to the tibia); they hold A's scanned pose,
#:   not B's, and the constrained pose then pulls the bones off the target (ICL_MRI ->
#:   LHDL_CT: mean 0.53 -> 3.8 mm, patella 12 mm, talus 36 % mislabelled).
#: * finer cluster levels (0.3 ... 0.02 of the bone scale, i.e. ~50 -> ~3.4 mm): the default
#:   stops at 0.2 (~34 mm clusters), too stiff for subject-specific bone shape (ICL_MRI ->
#:   LHDL_CT: 1.49 mm with the default levels, 0.53 down to 0.04, 0.28 down to 0.02).
CONFIG = "lowerlimb"  # the shipped preset skelmorph/data/presets/lowerlimb.toml


@dataclass
class Subject:
    """One subject: bones (scanner frame, mm), expert and STAPLE frames (4x4, mm)."""

    name: str
    bones: dict[str, tuple[np.ndarray, np.ndarray]]
    expert: dict[str, Frame]
    staple: dict[str, Frame]
    joints: list
    manual_to_scan_residual: dict[str, float]


def _manual_to_scan(auto_v: np.ndarray, man_v: np.ndarray, man_f: np.ndarray,
                    iterations: int = 40) -> tuple[np.ndarray, float]:
    """Rigid T (4x4) with ``T @ manual ~ automatic``, and the mean residual (mm).

    Point-to-surface ICP of the automatic vertices onto the manual mesh, started from the
    centroid offset (the two differ by 1-3 degrees only).
    """
    bvh = TriangleBVH(man_v, man_f)
    T = np.eye(4)  # automatic -> manual
    T[:3, 3] = man_v.mean(0) - auto_v.mean(0)
    full = auto_v
    auto_v = auto_v[np.random.default_rng(0).permutation(len(auto_v))[:3000]]
    for _ in range(iterations):
        q = bvh.query(apply(T, auto_v))
        step = kabsch(apply(T, auto_v), q.points)
        T = step @ T
    res = float(bvh.query(apply(T, full)).distance.mean())
    return np.linalg.inv(T), res


def _joint_axis_is_z(model: Template, joint: str) -> bool:
    axes = model.metadata["opensim"]["joints"][joint]["axes"]
    free = [a for a in axes if a["kind"] == "rotation" and a["coordinate"]]
    return len(free) == 1 and free[0]["frame_axis"] == 2 and free[0]["misalignment_deg"] < 1e-6


@functools.lru_cache(maxsize=8)
def load_subject(name: str, root: str = str(DATA)) -> Subject:
    """Load subject ``name``: STAPLE bones, expert frames mapped to the scanner frame."""
    root_p = Path(root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        auto = load_osim(root_p / f"automatic_{name}.osim", missing_geometry="skip")
        manual = load_osim(root_p / f"manual_{name}.osim", missing_geometry="skip")
    for joint in ("knee_r", "ankle_r"):
        for model in (auto, manual):
            if not _joint_axis_is_z(model, joint):
                raise TemplateError(f"{name}: the {joint} axis is not the frame's z axis")
    bones = {b: auto.bone_mesh(b) for b in BONES if b in auto.bone_names}
    expert, residual = {}, {}
    for b in bones:
        if b not in manual.bone_names:
            continue
        T, res = _manual_to_scan(bones[b][0], *manual.bone_mesh(b))
        residual[b] = res
        for fr in manual.frames_of(b):
            expert[fr.name] = Frame(fr.name, b, T @ fr.matrix, fr.kind)
    staple = {n: f for n, f in auto.frames.items() if f.bone in bones}
    joints = [j for j in auto.joints if j.parent in bones and j.child in bones]
    return Subject(name, bones, expert, staple, joints, residual)


def pair_bones(a: str, b: str, root: str = str(DATA)) -> list[str]:
    sa, sb = load_subject(a, root), load_subject(b, root)
    return [n for n in BONES if n in sa.bones and n in sb.bones]


@functools.lru_cache(maxsize=8)
def make_template(a: str, bones: tuple[str, ...], n_vertices: int = TEMPLATE_VERTICES,
                  root: str = str(DATA)) -> Template:
    """A's bones (decimated to ~``n_vertices``) with A's expert frames and joints."""
    s = load_subject(a, root)
    frames = [f for f in s.expert.values() if f.bone in bones]
    joints = [j for j in s.joints if j.parent in bones and j.child in bones]
    names = {f.name for f in frames}
    joints = [j for j in joints if j.parent_frame in names and j.child_frame in names]
    full = Template.from_bones([(n, *s.bones[n]) for n in bones], frames=frames, joints=joints)
    full.validate()
    return decimate(full, n_vertices)


def make_target(b: str, bones: tuple[str, ...], root: str = str(DATA)
                ) -> tuple[np.ndarray, np.ndarray]:
    """B's bones as one unlabelled mesh (vertices, faces)."""
    s = load_subject(b, root)
    verts, faces, off = [], [], 0
    for n in bones:
        v, f = s.bones[n]
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def frame_table(frames: dict, reference: dict) -> dict:
    """Errors of the evaluated joint frames: ``{joint}_mm`` and ``{joint}_deg`` (z axis)."""
    out = {}
    for joint, (name, with_axis) in JOINT_FRAMES.items():
        if name not in frames or name not in reference:
            continue
        F = np.asarray(frames[name].matrix if isinstance(frames[name], Frame) else frames[name])
        G = reference[name].matrix
        out[f"{joint}_mm"] = float(np.linalg.norm(F[:3, 3] - G[:3, 3]))
        if with_axis:
            out[f"{joint}_deg"] = float(axis_angle_error(F[:3, 2], G[:3, 2]))
    return out


def evaluate(positions: np.ndarray, template: Template, truth: dict, expert: dict) -> dict:
    """Per-bone surface metrics, their pair summary and the carried frames' errors.

    Frames are carried from ``template`` to ``positions`` by
    :func:`skelmorph.frames.carry_frames` with ``FRAME_LOCALITY`` (``frames``) and with the
    library default 0.35 (``frames_default_locality``); skelmorph's row adds the frames
    its result returns (``frames_returned``: carried with the bones un-posed first,
    :func:`skelmorph.frames.with_positions` ``posed=True``).
    """
    rows = per_bone_surface_metrics(positions, template, truth)
    return {"bones": rows, "summary": summarise(rows),
            "frames": frame_table(carry_frames(template, positions, locality=FRAME_LOCALITY),
                                  expert),
            "frames_default_locality": frame_table(carry_frames(template, positions), expert)}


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

    ``methods``: 'skelmorph' and names of :data:`peers.PEERS` (default: all);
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
