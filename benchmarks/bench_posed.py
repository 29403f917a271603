"""Issue 4's real cases: MyoHand registered onto subjects posed over, near and beyond
its joint limits, from the two automatic starts.

    python benchmarks/bench_posed.py

Template: MyoHand decimated to 2,500 vertices; subjects: ``synthetic_subject(pose=mode)``
(rotations at a random fraction of each joint's limit surface: ``within`` [0, 1],
``near`` [0.8, 1], ``beyond`` [1, 1.2]), fused at 1 mm, 8,000 vertices; the default
schedule with 8 iterations per level. Per run: mean vertex error to the truth (mm),
mean per-bone surface distance, worst mislabelled share, joint-angle error median and
max over the moving joints (deg; :func:`skelmorph.metrics.joint_angle_summary`: the truth
projected into the limits, so ``beyond`` is scored against its nearest valid pose), and
whether every joint of the returned model is within its limits. Starts: ``inertia``
(rigid whole skeleton) and ``search`` (the default: :mod:`skelmorph.registration.pose_search`).
"""

from __future__ import annotations

import json
import time

import numpy as np

from skelmorph import datasets
from skelmorph.metrics import joint_angle_summary, per_bone_surface_metrics
from skelmorph.pose import joints_within_limits
from skelmorph.registration import load_config, register
from skelmorph.simulate import synthetic_subject


def run(modes=("within", "near", "beyond"), seeds=(0, 1), starts=("inertia", "search"),
        n_vertices: int = 2500) -> dict:
    hand = datasets.decimate(datasets.myohand(), n_vertices)
    rows = []
    for mode in modes:
        for seed in seeds:
            s = synthetic_subject(hand, seed=seed, pose=mode, voxel_mm=1.0,
                                  target_vertices=8000)
            _, rv_true = s.truth_joint_state()
            for start in starts:
                cfg = load_config()
                cfg["initial"]["method"] = start
                cfg["schedule"]["max_iterations"] = 8
                t0 = time.perf_counter()
                res = register(hand, s, cfg)
                dt = time.perf_counter() - t0
                bones = per_bone_surface_metrics(res.template.rest, hand, s.truth_bones(),
                                                 n_samples=500)
                ja = joint_angle_summary(res.template, rv_true)
                rows.append({
                    "mode": mode, "seed": seed, "start": start, "time_s": dt,
                    "vertex_error_mm": float(np.linalg.norm(
                        res.template.rest - s.truth_positions, axis=1).mean()),
                    "surface_mean_mm": float(np.mean([b["mean"] for b in bones])),
                    "mislabelled_worst": float(max(b["mislabelled"] for b in bones)),
                    "joint_angle_median_deg": ja["active_median_deg"],
                    "joint_angle_max_deg": ja["active_max_deg"],
                    "fixed_joint_max_deg": ja["fixed_max_deg"],
                    "joints_valid": bool(joints_within_limits(res.template).all()),
                })
    return {"rows": rows}


def print_table(result: dict) -> None:
    print(f"{'mode':7s} {'seed':>4s} {'start':8s} {'vertex mm':>9s} {'surface mm':>10s} "
          f"{'mislab.':>7s} {'angle med':>9s} {'max':>5s} {'valid':>5s} {'s':>5s}")
    for r in result["rows"]:
        print(f"{r['mode']:7s} {r['seed']:4d} {r['start']:8s} {r['vertex_error_mm']:9.2f} "
              f"{r['surface_mean_mm']:10.2f} {r['mislabelled_worst']:7.2f} "
              f"{r['joint_angle_median_deg']:9.1f} {r['joint_angle_max_deg']:5.1f} "
              f"{str(r['joints_valid']):>5s} "
              f"{r['time_s']:5.1f}")


if __name__ == "__main__":
    out = run()
    print_table(out)
    print(json.dumps(out, default=float)[:2000])
