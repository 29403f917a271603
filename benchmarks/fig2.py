"""The paper's Fig. 2 comparison on a posed MyoHand subject.

(a) bones registered independently: per-bone ICP, no pose step (levels: skeleton, bones,
    clusters; ``schedule.pose = false``), from the rigid whole-skeleton start;
(b) the whole skeleton as one body: one similarity, then clusters allowed to cross bones
    (every vertex labelled 0, so clusters and shape matching ignore bone boundaries);
(c) skelmorph: the default schedule (joint search start and levels, articulated levels
    with the constrained pose).

For each: per-bone symmetric surface distance to the true bones (mm), mislabelled share,
joint-angle error (deg) vs the truth, and a picture ``benchmarks/results/fig2_<case>.png``.
Run ``python benchmarks/fig2.py [--seed N] [--pose near|within|beyond|FRACTION]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from skelmorph import datasets
from skelmorph.frames import with_positions
from skelmorph.metrics import joint_angle_summary, per_bone_surface_metrics
from skelmorph.registration import register
from skelmorph.results.figures import render_registration
from skelmorph.simulate import synthetic_subject
from skelmorph.simulate.subject import random_joint_rotvecs

RESULTS = Path(__file__).resolve().parent / "results"

CLUSTERS = [{"kind": "clusters", "cluster_size_relative": r} for r in (0.6, 0.35, 0.2)]
RIGID_START = {"method": "inertia"}  # the joint search start is part of (c), not (a), (b)
CASES = {
    "independent": {"initial": RIGID_START, "schedule": {"pose": False},
                    "levels": [{"kind": "skeleton"}, {"kind": "bones"}, *CLUSTERS]},
    "one_body": {"initial": RIGID_START, "schedule": {"pose": False},
                 "levels": [{"kind": "skeleton"}, *CLUSTERS]},
    "skelmorph": None,
}


def _one_body(template):
    """The template as one body: one bone label, no frames or joints (same vertices)."""
    t = template.copy()
    t.vertex_bone = np.zeros_like(template.vertex_bone)
    t.bone_names = ["skeleton"]
    t.frames = {}
    t.joints = []
    return t


def run(seed: int = 0, pose: str | float = 0.3, vertices: int = 7200) -> dict:
    """Register the three ways; returns {case: {bones: [...], summary}} and writes pictures."""
    template = datasets.decimate(datasets.myohand(), vertices)
    if isinstance(pose, str):
        rotvecs = pose
    else:
        rotvecs = float(pose) * random_joint_rotvecs(template, np.random.default_rng(seed))
    subject = synthetic_subject(template, seed=seed, pose=rotvecs)
    target = (subject.target_vertices, subject.target_faces)
    truth = subject.truth_bones()
    _, rv_true = subject.truth_joint_state()
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = {}
    for case, cfg in CASES.items():
        t0 = time.perf_counter()
        if case == "one_body":
            # clusters cross bones: labels all 0 (the joints are dropped with them)
            res = register(_one_body(template), target, cfg)
        else:
            res = register(template, target, cfg)
        x = res.template.rest
        rows = per_bone_surface_metrics(x, template, truth, n_samples=2000)
        # joint angles of the result's bones, the same way for the three: frames carried
        # by the registered positions (bones un-posed first, frames.with_positions)
        ja = joint_angle_summary(with_positions(template, x, posed=True), rv_true)
        out[case] = {
            "bones": rows,
            "surface_mean_mm": float(np.mean([r["mean"] for r in rows])),
            "surface_worst_mm": float(max(r["mean"] for r in rows)),
            "mislabelled_worst": float(max(r["mislabelled"] for r in rows)),
            "joint_angle_error_median_deg": ja["active_median_deg"],
            "joint_angle_error_max_deg": ja["active_max_deg"],
            "seconds": time.perf_counter() - t0,
        }
        err = np.linalg.norm(x - subject.truth_positions, axis=1)
        render_registration(res.source.rest, x, template.faces, *target, err,
                            RESULTS / f"fig2_{case}.png", title=f"Fig. 2: {case}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pose", default="0.3", help="near|within|beyond or a fraction")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    pose = a.pose if a.pose in ("near", "within", "beyond") else float(a.pose)
    out = run(a.seed, pose)
    print(f"{'case':12s} {'surf mean':>9s} {'worst':>7s} {'mislab':>7s} {'JA med':>7s} "
          f"{'JA max':>7s} {'s':>6s}")
    for case, r in out.items():
        print(f"{case:12s} {r['surface_mean_mm']:9.3f} {r['surface_worst_mm']:7.2f} "
              f"{r['mislabelled_worst']:7.2f} {r['joint_angle_error_median_deg']:7.2f} "
              f"{r['joint_angle_error_max_deg']:7.1f} {r['seconds']:6.1f}")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
