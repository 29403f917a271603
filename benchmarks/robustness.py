"""Robustness on held-out cases, and the verdict's detection table (issue 14).

Every case is a template, a target surface it has never been tuned on, and the truth
(the target's own bones, or the synthetic subject's). A run **succeeds** when every
scored bone is within 1 mm mean symmetric surface distance of its true bone and at most
5 % mislabelled (``../shared/design/evaluation.md``). Its verdict
(:mod:`skelmorph.verdict`, computed without the truth) **flags** it when it is ``suspect``
or ``failed``. The detection table counts the failed runs flagged (must be all) and the
good runs flagged (false alarms, at most 5 %).

Held out: the verdict's thresholds were chosen on MyoHand subjects (the demo's seed 0,
a ``near`` pose, simulated captures) and one lower-limb pair (ICL_MRI -> LHDL_CT, the
default start); none of the cases below but that pair was looked at before this run.

Cases (``--seeds N`` random draws each; the first lower-limb cases of each kind):

* ``lowerlimb-perturbed``: template = subject A's bones (8k vertices, expert frames),
  target = subject B's bones merged, turned by a random rotation of up to 180 deg about a
  random axis and moved by up to half the skeleton's size; 12 ordered pairs;
* ``lowerlimb-missing``: the target without the talus (a bone the template has: the run
  fails by definition; the verdict must flag that bone);
* ``lowerlimb-extra``: the template without the pelvis (anatomy only the target has);
* ``lowerlimb-cropped``: the femur and tibia of the target cut to the half nearest the
  knee (a field of view); their score is the truth crop -> result distance only, and
  a flag on them is neither a detection nor a false alarm;
* ``lowerlimb-mirrored``: the target mirrored (a left limb for a right template);
* ``lowerlimb-posture``: a worse start, closer to unseen subjects (issue 14: starts 6-10 mm
  off there, 3 mm on these pairs): the target scaled anisotropically by 10-15 % (each
  axis of a random frame grown or shrunk) and put in another posture — every moving
  joint of the target's own model (hip, knee, ankle, subtalar) turned about each of its
  degrees of freedom, at the joint's frame, by 3-8 deg either way, the bones below it
  following — then turned and moved as ``lowerlimb-perturbed``; 12 ordered pairs. Held
  out: added after the contact refinement was built, never tuned on;
* ``hand-posed``: MyoHand (2.5k vertices) onto synthetic subjects at random poses within
  the limits, fused at 1 mm, default schedule;
* ``dog-posed``: the dm_control dog (12k vertices) at a random pose within its limits.

``--first-seed K`` starts the draws at K (draw ``i`` is seed ``100 + i`` of the synthetic
subjects, ``1000 + i`` of the lower-limb perturbations).

Lower-limb cases use the shipped preset ``lowerlimb`` (``--default`` for the default
schedule; ``--reseed``: ``schedule.reseed`` on everywhere). Run
``python benchmarks/robustness.py [--seeds N] [--only KIND] [--reseed] [--json F]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from skelmorph import datasets
from skelmorph.metrics import per_bone_surface_metrics, surface_distances
from skelmorph.model import TemplateError
from skelmorph.registration import load_config, register
from skelmorph.simulate import synthetic_subject

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import LOWERLIMB_DATA, make_template, pair_bones  # noqa: E402

SUBJECTS = datasets.LOWERLIMB_SUBJECTS
MEAN_MM, MISLABELLED = 1.0, 0.05
KINDS = ("lowerlimb-perturbed", "lowerlimb-missing", "lowerlimb-extra", "lowerlimb-cropped",
         "lowerlimb-mirrored", "lowerlimb-posture", "hand-posed", "dog-posed")
#: lowerlimb-posture: anisotropic scale 1 +- [10, 15] % per axis; joint turns [3, 8] deg
POSTURE_SCALE, POSTURE_DEG = (0.10, 0.15), (3.0, 8.0)


def _bones_of(subject: str, bones) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    t = datasets.lowerlimb(subject, LOWERLIMB_DATA, bones)
    return {n: t.bone_mesh(n) for n in bones}


def _merged(bones: dict) -> tuple[np.ndarray, np.ndarray]:
    verts, faces, off = [], [], 0
    for v, f in bones.values():
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def _moved(bones: dict, T: np.ndarray) -> dict:
    out = {}
    for n, (v, f) in bones.items():
        w = v @ T[:3, :3].T + T[:3, 3]
        out[n] = (w, f[:, ::-1] if np.linalg.det(T[:3, :3]) < 0 else f)
    return out


def _random_rigid(rng: np.random.Generator, size_mm: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rng.uniform(0, 180)) * axis).as_matrix()
    d = rng.normal(size=3)
    T[:3, 3] = rng.uniform(0, 0.5 * size_mm) * d / np.linalg.norm(d)
    return T


def _rotation_about(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """4x4 of the rotation ``R`` about the point ``centre`` (mm)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ centre
    return T


def _posture(subject: str, bones: dict, rng: np.random.Generator) -> dict:
    """``bones`` (the subject's, scanner frame) scaled anisotropically and re-posed at its
    own model's moving joints (``lowerlimb-posture`` in the module docstring)."""
    model = datasets.lowerlimb(subject, LOWERLIMB_DATA, tuple(bones))
    centre = _merged(bones)[0].mean(axis=0)
    Q = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    grow = rng.uniform(*POSTURE_SCALE, size=3) * rng.choice([-1.0, 1.0], size=3)
    S = np.eye(4)
    S[:3, :3] = Q @ np.diag(1.0 + grow) @ Q.T
    S[:3, 3] = centre - S[:3, :3] @ centre
    place = {n: S.copy() for n in bones}  # each bone's transform, scanner frame -> target
    below: dict[str, list[str]] = {}
    for j in model.joints:
        below.setdefault(j.parent, []).append(j.child)

    def subtree(n: str) -> list[str]:
        return [n] + [m for c in below.get(n, []) for m in subtree(c)]

    for j in model.joints:  # parents before children (the model's order)
        axes = [k for k, dof in enumerate(j.dofs) if dof is not None]
        if not axes or j.child not in bones:
            continue
        frame = place[j.child] @ model.frames[j.child_frame].matrix  # the moved joint frame
        R = np.eye(3)
        for k in axes:  # each degree of freedom, about the frame's own axis
            angle = np.radians(rng.uniform(*POSTURE_DEG)) * rng.choice([-1.0, 1.0])
            axis = frame[:3, k] / np.linalg.norm(frame[:3, k])
            R = Rotation.from_rotvec(angle * axis).as_matrix() @ R
        turn = _rotation_about(R, frame[:3, 3])
        for n in subtree(j.child):
            if n in place:
                place[n] = turn @ place[n]
    return {n: _moved({n: m}, place[n])[n] for n, m in bones.items()}


def _crop(v: np.ndarray, f: np.ndarray, towards: np.ndarray, keep: float):
    """The part of a long bone within ``keep`` x its length of its end nearest ``towards``."""
    c = v.mean(axis=0)
    axis = np.linalg.svd(v - c, full_matrices=False)[2][0]
    s = (v - c) @ axis
    if (towards - c) @ axis < 0:
        s = -s
    limit = s.max() - keep * np.ptp(s)
    inside = s[f].min(axis=1) >= limit
    used = np.unique(f[inside])
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return v[used], remap[f[inside]]


def lowerlimb_cases(kind: str, seeds: int, first_seed: int = 0):
    """(name, template, target (v, f), truth bones, bones scored b_to_a only)."""
    pairs = [(a, b) for a in SUBJECTS for b in SUBJECTS if a != b]
    if kind not in ("lowerlimb-perturbed", "lowerlimb-posture"):
        pairs = pairs[::3]  # 4 of the 12 pairs
    for a, b in pairs:
        bones = tuple(pair_bones(a, b))
        template = make_template(a, bones)
        truth = _bones_of(b, bones)
        size = float(np.ptp(_merged(truth)[0], axis=0).max())
        for seed in range(first_seed, first_seed + seeds):
            rng = np.random.default_rng(1000 + seed)
            name = f"{kind} {a}->{b} seed {seed}"
            partial: tuple[str, ...] = ()
            tpl, tru = template, dict(truth)
            if kind == "lowerlimb-missing":
                tru.pop("talus_r", None)
            elif kind == "lowerlimb-extra" and "pelvis" in bones:
                tpl = template.select_bones([n for n in bones if n != "pelvis"])
            elif kind == "lowerlimb-extra":
                continue
            elif kind == "lowerlimb-cropped":
                knee = truth["patella_r"][0].mean(axis=0)
                for n in ("femur_r", "tibia_r"):
                    tru[n] = _crop(*truth[n], knee, 0.5)
                partial = ("femur_r", "tibia_r")
            elif kind == "lowerlimb-mirrored":
                M = np.diag([-1.0, 1.0, 1.0, 1.0])
                M[0, 3] = 2 * _merged(truth)[0][:, 0].mean()
                tru = _moved(tru, M)
            elif kind == "lowerlimb-posture":
                tru = _posture(b, tru, rng)
            turned = kind in ("lowerlimb-perturbed", "lowerlimb-posture")
            T = _random_rigid(rng, size) if turned else np.eye(4)
            tru = _moved(tru, T)
            target = _merged(tru)
            if kind == "lowerlimb-extra":
                tru = {n: m for n, m in tru.items() if n != "pelvis"}
            yield name, tpl, target, tru, partial


def synthetic_cases(kind: str, seeds: int, first_seed: int = 0):
    if kind == "hand-posed":
        template = datasets.decimate(datasets.myohand(), 2500)
        voxel, n_target = 1.0, 8000
    else:
        template = datasets.decimate(datasets.dog(), 12000)
        voxel, n_target = 1.5, 30000
    for seed in range(first_seed, first_seed + seeds):
        s = synthetic_subject(template, seed=100 + seed, pose="within", voxel_mm=voxel,
                              target_vertices=n_target)
        yield (f"{kind} seed {seed}", template, (s.target_vertices, s.target_faces),
               s.truth_bones(), ())


def score(x: np.ndarray, template, truth: dict, partial, verdict=None) -> dict:
    """Per-bone mean (mm), mislabelled share and success of positions ``x`` against the
    truth; a template bone the target lacks (absent from ``truth``) is a bone the verdict
    (when given) must flag."""
    rows = per_bone_surface_metrics(x, template, truth, n_samples=1500)
    tree = cKDTree(x)
    for r in rows:
        if r["bone"] in partial:  # the visible part only: truth crop -> result
            va, fa = template.bone_mesh(r["bone"], x)
            crop = truth[r["bone"]][0]
            r["mean"] = float(surface_distances(crop, va, fa).mean())
            nearest = template.vertex_bone[tree.query(crop)[1]]
            r["mislabelled"] = float(np.mean(nearest != template.bone_index(r["bone"])))
    good = {r["bone"]: bool(r["mean"] <= MEAN_MM and r["mislabelled"] <= MISLABELLED)
            for r in rows}
    missing = [n for n in template.bone_names if n not in truth]
    flagged = set() if verdict is None else {b.bone for b in verdict.bones
                                             if b.status != "ok"}
    whole = {n: g for n, g in good.items() if n not in partial}
    return {"bones": {r["bone"]: [round(r["mean"], 3), round(r["mislabelled"], 3)]
                      for r in rows},
            "worst_mean_mm": max(r["mean"] for r in rows),
            "worst_mislabelled": max(r["mislabelled"] for r in rows),
            "mean_of_bones_mm": float(np.mean([r["mean"] for r in rows])),
            # a run succeeds when every bone it can place is right and none is missing
            "success": all(good.values()) and not missing,
            "missing": missing,
            # per bone: bad ones (a bone the target lacks is bad) and how many were flagged,
            # good ones and how many were flagged (false alarms); a cropped bone counts in
            # neither: "only x % on the target" is what it should say
            "bad_bones": sum(not g for g in whole.values()) + len(missing),
            "bad_bones_flagged": sum(not g and n in flagged for n, g in whole.items())
            + sum(n in flagged for n in missing),
            "good_bones": sum(whole.values()),
            "good_bones_flagged": sum(g and n in flagged for n, g in whole.items()),
            "partial_flagged": sum(n in flagged for n in partial)}


def peer_rows(name: str, kind: str, template, target, truth, partial) -> list[dict]:
    """The fast peers (``tests/helpers.py`` PEERS: trimesh rigid ICP with scale, then per
    bone) from skelmorph's own rigid start (the same for both), scored alike."""
    from helpers import rigid_icp_per_bone, rigid_icp_skeleton

    from skelmorph.registration import load_config
    from skelmorph.registration.start import initial_placement
    from skelmorph.registration.target import surface_target

    cfg = load_config("lowerlimb")
    tgt = surface_target(template, target, cfg["correspondences"])
    start = initial_placement(template, tgt, cfg["initial"], None).matrix
    rows = []
    for peer, fit in (("rigid ICP + scale", rigid_icp_skeleton),
                      ("per-bone rigid ICP", rigid_icp_per_bone)):
        x = fit(template, tgt.vertices, tgt.faces, start)
        rows.append({"case": name, "kind": kind, "peer": peer,
                     **score(x, template, truth, partial)})
    return rows


def run(kinds=KINDS, seeds: int = 1, default: bool = False, verbose: bool = True,
        peers: bool = False, first_seed: int = 0, reseed: bool = False) -> dict:
    rows, peer_results = [], []
    for kind in kinds:
        cases = (lowerlimb_cases(kind, seeds, first_seed) if kind.startswith("lowerlimb")
                 else synthetic_cases(kind, seeds, first_seed))
        config = None if (default or not kind.startswith("lowerlimb")) else "lowerlimb"
        if kind == "dog-posed":
            config = {"schedule": {"max_iterations": 8}}
        if reseed:  # schedule.reseed on over the chosen schedule
            config = load_config(config)
            config["schedule"]["reseed"] = True
        for name, template, target, truth, partial in cases:
            t0 = time.perf_counter()
            try:
                res = register(template, target, config)
            except TemplateError as exc:
                rows.append({"case": name, "kind": kind, "error": str(exc), "success": False,
                             "flagged": True, "verdict": "error", "bad_bones": 1,
                             "bad_bones_flagged": 1, "good_bones": 0,
                             "good_bones_flagged": 0})
                continue
            row = {"case": name, "kind": kind, "time_s": time.perf_counter() - t0,
                   "verdict": res.verdict.status,
                   # a cropped bone "only x % on the target" is right: not a flag of the run
                   "flagged": any(b.status != "ok" for b in res.verdict.bones
                                  if b.bone not in partial) or bool(res.verdict.reasons),
                   "verdict_lines": res.verdict.lines()[:6],
                   **score(res.template.rest, template, truth, partial, res.verdict)}
            rows.append(row)
            if peers and kind.startswith("lowerlimb"):
                peer_results += peer_rows(name, kind, template, target, truth, partial)
            if verbose:
                print(f"{name:44s} {'ok ' if row['success'] else 'BAD'} worst "
                      f"{row['worst_mean_mm']:7.2f} mm {100 * row['worst_mislabelled']:5.1f} % "
                      f"verdict {row['verdict']:8s} {row['time_s']:5.1f} s", flush=True)
    return {"rows": rows, "detection": detection(rows), "peers": peer_results,
            "config": ("default" if default else "lowerlimb preset for lower limbs")
            + (", schedule.reseed on" if reseed else "")}


def detection(rows: list[dict]) -> dict:
    """Runs: failed ones flagged, good ones flagged (false alarms); the same per bone."""
    bad = [r for r in rows if not r["success"]]
    good = [r for r in rows if r["success"]]
    return {"runs": len(rows), "success_rate": len(good) / max(len(rows), 1),
            "failed_runs": len(bad), "failed_flagged": sum(r["flagged"] for r in bad),
            "good_runs": len(good), "good_flagged": sum(r["flagged"] for r in good),
            **{k: sum(r[k] for r in rows)
               for k in ("bad_bones", "bad_bones_flagged", "good_bones",
                         "good_bones_flagged")}}


def print_tables(result: dict) -> None:
    print(f"\nconfiguration: {result['config']}")
    print("flagged bad / false alarms: runs (any bone flagged), then bones (a bone the "
          "target lacks counts as bad)")
    print(f"{'kind':22s} {'runs':>4s} {'success':>8s} {'mean of bones':>14s} "
          f"{'worst bone':>10s} {'flagged bad':>11s} {'false alarms':>12s} "
          f"{'bones: bad flagged':>18s} {'false alarms':>12s}")
    by_kind: dict[str, list] = {}
    for r in result["rows"]:
        by_kind.setdefault(r["kind"], []).append(r)
    for kind, rows in by_kind.items():
        d = detection(rows)
        ok = [r for r in rows if "mean_of_bones_mm" in r]
        mob = np.median([r["mean_of_bones_mm"] for r in ok]) if ok else float("nan")
        worst = np.median([r["worst_mean_mm"] for r in ok]) if ok else float("nan")
        print(f"{kind:22s} {d['runs']:4d} {100 * d['success_rate']:7.0f}% {mob:11.2f} mm "
              f"{worst:7.2f} mm {_counts(d)}")
    d = result["detection"]
    print(f"{'all':22s} {d['runs']:4d} {100 * d['success_rate']:7.0f}%{'':28s} {_counts(d)}")
    if result.get("peers"):
        print("\npeers on the same lower-limb runs (skelmorph's rigid start), success rate:")
        kinds = sorted({r["kind"] for r in result["peers"]})
        for peer in sorted({r["peer"] for r in result["peers"]}):
            cells = []
            for kind in kinds:
                rs = [r for r in result["peers"] if r["peer"] == peer and r["kind"] == kind]
                cells.append(f"{kind} {sum(r['success'] for r in rs)}/{len(rs)}")
            print(f"  {peer:20s} " + "  ".join(cells))


def _counts(d: dict) -> str:
    return (f"{d['failed_flagged']:5d}/{d['failed_runs']:<5d} {d['good_flagged']:6d}/"
            f"{d['good_runs']:<5d} {d['bad_bones_flagged']:12d}/{d['bad_bones']:<5d} "
            f"{d['good_bones_flagged']:6d}/{d['good_bones']:<5d}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=1, help="random draws per case")
    p.add_argument("--first-seed", type=int, default=0,
                   help="the first draw (held-out draws: past those a change was built on)")
    p.add_argument("--only", help="comma-separated kinds: " + ",".join(KINDS))
    p.add_argument("--default", action="store_true", help="the default schedule everywhere")
    p.add_argument("--peers", action="store_true",
                   help="also the fast peers on the lower-limb runs")
    p.add_argument("--reseed", action="store_true",
                   help="schedule.reseed on (the re-seeding of captured bones) everywhere")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    kinds = args.only.split(",") if args.only else KINDS
    result = run(kinds, args.seeds, args.default, peers=args.peers, first_seed=args.first_seed,
                 reseed=args.reseed)
    print_tables(result)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
