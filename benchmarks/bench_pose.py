"""Constrained skeleton pose timings (``skelmorph.pose.constrain_pose``).

Cases (the paper's Table 1 reports 7 ms for the hand, 40 ms for the rat, C code in 2010):

* hand: MyoHand (29 bones, 28 joints), decimated to ~7.2k vertices (the paper's hand
  size) and at full resolution (~57k vertices);
* dog: the dm_control dog at ~35k vertices (rat-size), if ``skelmorph.datasets.dog`` is
  available.

Targets: forward kinematics of random joint angles pushed to 1.3x the limits, plus
0.3 mm noise, so that joints really need correcting. Also one sweep of the articulated
fit (``skelmorph.registration.Articulation.fit``, per-bone moments in numba) against its
per-vertex reference (``fit_reference``) in the same run. Masses are computed once, as the
registration does. Prints the median ms per call (and the sweeps used); the machine is
shared, so timings swing between runs. Run: ``python benchmarks/bench_pose.py``.
"""

from __future__ import annotations

import time

import numpy as np

from skelmorph import limits, pose, skeleton
from skelmorph.skeleton import count_cycles


def _targets(template, rng, factor: float = 1.3, noise: float = 0.3) -> np.ndarray:
    r = np.zeros((len(template.joints), 3))
    for k, j in enumerate(template.joints):
        a = j.limits.angles
        for ax in range(3):
            if j.dofs[ax] is not None:
                r[k, ax] = rng.uniform(-a[ax, 1], a[ax, 0])
        f = limits.limit_value(r[k], a)
        if f > 1:
            r[k] /= np.sqrt(f)
    T = skeleton.forward_kinematics(template, r * factor)
    y = skeleton.posed_positions(template, T)
    return y + rng.normal(size=y.shape) * noise


def _time(template, repeats: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    y = _targets(template, rng)
    m = template.vertex_masses()
    res = pose.constrain_pose(template, y, masses=m)  # compile / warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = pose.constrain_pose(template, y, masses=m)
        times.append(time.perf_counter() - t0)
    t_mom = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pose.bone_moments(template, y, m)
        t_mom.append(time.perf_counter() - t0)
    from skelmorph.registration import Articulation

    art = Articulation(template)
    T0 = np.tile(np.eye(4), (template.n_bones, 1, 1))
    lim = limits.joint_arrays(template).angles
    sweep = {}
    for name, fit in (("articulated_ms", art.fit), ("articulated_reference_ms", art.fit_reference)):
        fit(T0, y, m, limits=lim)  # compile / warm up
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fit(T0, y, m, limits=lim)
            ts.append(time.perf_counter() - t0)
        sweep[name] = 1e3 * float(np.median(ts))
    return {
        **sweep,
        "vertices": template.n_vertices,
        "bones": template.n_bones,
        "joints": len(template.joints),
        "cycles": count_cycles(template),
        "median_ms": 1e3 * float(np.median(times)),
        "best_ms": 1e3 * float(np.min(times)),
        "moments_median_ms": 1e3 * float(np.median(t_mom)),
        "sweeps": res.sweeps,
        "all_valid": bool(res.valid.all()),
        "invalid_before": int(np.sum(~pose.constrain_pose(template, y, masses=m,
                                                            max_sweeps=0).valid)),
    }


def run(repeats: int = 5) -> dict:
    """Median milliseconds of ``constrain_pose`` per case (dict of case -> numbers)."""
    from skelmorph import datasets

    out: dict = {}
    hand = datasets.myohand()
    if hasattr(datasets, "decimate"):
        out["hand_7k"] = _time(datasets.decimate(hand, 7218), repeats)
        out["hand_7k"]["paper_ms"] = 7.0
    out["hand_full"] = _time(hand, repeats)
    out["hand_full"]["paper_ms"] = 7.0
    if hasattr(datasets, "dog"):
        try:
            dog = datasets.dog(35_000, skin=False)
        except Exception as err:  # noqa: BLE001 - the dog is optional here
            out["dog"] = {"skipped": str(err)}
        else:
            out["dog"] = _time(dog, repeats)
            out["dog"]["paper_ms"] = 40.0  # the paper's rat
    return out


def main() -> None:
    results = run()
    print(f"{'case':<10} {'verts':>7} {'bones':>5} {'joints':>6} {'invalid':>7} {'sweeps':>6} "
          f"{'median ms':>9} {'best ms':>8} {'moments':>8} {'paper':>6} {'artic.':>7} "
          f"{'per-vertex':>10}")
    for name, r in results.items():
        if "skipped" in r:
            print(f"{name:<10} skipped: {r['skipped']}")
            continue
        print(f"{name:<10} {r['vertices']:>7} {r['bones']:>5} {r['joints']:>6} "
              f"{r['invalid_before']:>7} {r['sweeps']:>6} {r['median_ms']:>9.2f} "
              f"{r['best_ms']:>8.2f} {r['moments_median_ms']:>8.2f} {r['paper_ms']:>6.0f} "
              f"{r['articulated_ms']:>7.2f} {r['articulated_reference_ms']:>10.1f}")


if __name__ == "__main__":
    main()
