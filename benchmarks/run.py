"""One command for the README's performance and accuracy tables.

    python benchmarks/run.py [--quick] [--skip lowerlimb,image,...] [--json FILE]

Sections (each also runs alone: ``python benchmarks/<name>.py``):

* ``registration`` — per-iteration step timings of whole registrations at the paper's
  two sizes (hand: MyoHand decimated to 7.2k vertices onto a 20k-vertex fused synthetic
  subject; rat-size: the dm_control dog decimated to 35k onto a 50k-vertex subject),
  median over iterations, end-to-end seconds with a warm numba cache, peak memory;
  beside the paper's Table 1, and beside a peer timed in the same run (trimesh's
  closest-point query on the same hand case);
* ``closest``, ``deform``, ``pose``, ``statistics``, ``image`` — the kernels, each with
  its baseline measured in the same run;
* ``demo`` — the demo's accuracy against its known ground truth, over seeds;
* ``first_run`` — ``skelmorph demo`` end to end as a user runs it (a fresh process each
  time): once from an empty numba cache and data cache (every kernel compiled, MyoHand
  built, the subject made: a fresh install), then warm, and warm with the data cache off;
  wall and CPU (user + sys) seconds, the load average before each run, and the kernels
  compiled with their extra specialisations (should be none);
* ``fig2`` — the paper's Fig. 2 comparison (independent bones / one body / skelmorph);
* ``posed`` — issue 4's subjects posed over, near and beyond the joint limits, from the
  rigid start and from the joint search start;
* ``segment`` — image registration: feature preparation for a 512 x 512 x 300 CT and
  image correspondences per iteration at 7.2k vertices beside the paper's 350 ms, and
  (without ``--quick``) the cross-vertebra real-CT case of ``bench_segment.py``;
* ``lowerlimb`` — leave-one-out on the four real lower-limb subjects against peers;
* ``personalise`` — issue 17: MyoLeg's muscles, wraps and inertia carried onto the four
  lower-limb subjects (``bench_personalise.py``): known-truth errors, joint centres vs the
  experts, moment arms vs the template and a linearly scaled model, time end to end; and
  the same for OpenSim's gait2392 and Rajagopal 2016 when a copy of opensim-models is found
  (:func:`skelmorph.datasets.opensim_model`; skipped with its one-line reason otherwise).

Numbers are medians of this run on this machine; the README quotes them with the machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

PAPER_TABLE1 = {  # ms per iteration, C code on a 2.4 GHz quad-core (2010)
    "hand": {"vertices": 7218, "target": 20000, "deformation": 20, "pose": 7, "pca": 7,
             "correspondences": 500, "image_correspondences": 350},
    "rat": {"vertices": 34817, "target": 50000, "deformation": 150, "pose": 40,
            "correspondences": 3000},
}


def _median(history, key):
    vals = [r[key] for r in history if key in r]
    return float(np.median(vals)) if vals else None


def registration(quick: bool = False) -> dict:
    """Per-step timings of whole registrations at hand and rat size."""
    from skelmorph import datasets
    from skelmorph.registration import load_config, register
    from skelmorph.simulate import synthetic_subject
    from skelmorph.simulate.subject import random_joint_rotvecs

    out = {}
    cases = [("hand", lambda: datasets.decimate(datasets.myohand(), 7200), 20_000)]
    if not quick:
        cases.append(("rat-size (dog)", lambda: datasets.dog(target_vertices=35_000), 50_000))
    for name, make, n_target in cases:
        template = make()
        rng = np.random.default_rng(0)
        pose = 0.3 * random_joint_rotvecs(template, rng)
        t0 = time.perf_counter()
        subject = synthetic_subject(template, seed=0, pose=pose, target_vertices=n_target,
                                    voxel_mm=0.75 if name == "hand" else 1.5)
        t_subject = time.perf_counter() - t0
        cfg = load_config()
        if name != "hand":
            cfg["schedule"]["max_iterations"] = 8  # timing, not accuracy, at this size
        register(template, subject, cfg)  # warm numba's cache and the OS caches
        t0 = time.perf_counter()
        res = register(template, subject, cfg)
        total = time.perf_counter() - t0
        h = res.history
        corr = _median(h, "correspondences_ms")
        deform = _median([r for r in h if r["kind"] == "clusters"], "deformation_ms")
        out[name] = {
            "template_vertices": template.n_vertices, "bones": template.n_bones,
            "joints": len(template.joints), "target_vertices": len(subject.target_vertices),
            "iterations": len(h), "correspondences_ms": corr, "deformation_ms": deform,
            "pose_ms": _median(h, "pose_ms"),
            "per_iteration_ms": (corr or 0) + (deform or 0),
            "initial_alignment_s": res.timings["initial_alignment_s"],
            "verdict_s": res.timings["verdict_s"],
            "total_s": total, "subject_s": t_subject,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }
    return out


def demo_accuracy(seeds=(0, 1, 2)) -> dict:
    """The demo's accuracy vs its ground truth, per seed."""
    import tempfile

    from skelmorph.demo import run_demo

    rows = []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as tmp:
            res, m = run_demo(Path(tmp) / "out", seed=seed, quiet=True)
        tr = m["truth"]
        rows.append({"seed": seed, "surface_mean_mm": tr["surface_summary"]["mean"],
                     "surface_p95_worst_mm": tr["surface_summary"]["p95_worst"],
                     "mislabelled_worst": tr["surface_summary"]["mislabelled_worst"],
                     "vertex_error_mean_mm": tr["vertex_error_mean_mm"],
                     "joint_angle_median_deg": tr.get("joint_angle_error_median_deg"),
                     "joints_valid": m["joints_within_limits"],
                     "total_s": res.timings["total_s"]})
    return {"seeds": rows}


def _demo_process(out: Path, env: dict) -> dict:
    """One ``skelmorph demo -o out -q`` in a fresh process: wall, CPU (user + sys) s."""
    import os
    import shutil
    import subprocess

    shutil.rmtree(out, ignore_errors=True)
    load = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "skelmorph.cli", "demo", "-o", str(out), "-q"],
                   env=env, check=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    metrics = json.loads((out / "metrics.json").read_text())
    return {"wall_s": wall, "cpu_s": cpu, "load_before": load,
            "surface_mean_mm": metrics["truth"]["surface_summary"]["mean"],
            "registration_s": metrics["timings"]["total_s"]}


def first_run(warm_repeats: int = 3) -> dict:
    """The demo end to end from an empty numba cache and an empty data cache (a fresh
    install: kernels compiled, MyoHand built and decimated, the subject synthesised),
    then warm (both caches filled), and warm with the data cache off
    (``SKELMORPH_CACHE=off``: only the kernels cached)."""
    import os
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "numba-cache"
        cache.mkdir()
        env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), MPLBACKEND="Agg",
                   SKELMORPH_CACHE=str(Path(tmp) / "skelmorph-cache"))
        cold = _demo_process(Path(tmp) / "out", env)
        kernels = sorted(p.name.split(".py")[0] for p in cache.rglob("*.nbi"))
        extra = sorted(p.name for p in cache.rglob("*.nbc") if not p.name.endswith(".1.nbc"))
        warm = [_demo_process(Path(tmp) / "out", env) for _ in range(warm_repeats)]
        no_data = _demo_process(Path(tmp) / "out", dict(env, SKELMORPH_CACHE="off"))
    return {"cold": cold, "warm": warm, "warm_without_data_cache": no_data,
            "kernels_compiled": len(kernels), "extra_specialisations": extra,
            "warm_median_wall_s": float(np.median([w["wall_s"] for w in warm])),
            "warm_median_cpu_s": float(np.median([w["cpu_s"] for w in warm]))}


def _print_first_run(r: dict) -> None:
    c = r["cold"]
    print("\nskelmorph demo end to end (fresh process; load average before each run):")
    print(f"  cold caches:      {c['wall_s']:.1f} s wall, {c['cpu_s']:.1f} s CPU "
          f"(load {c['load_before']:.1f}); {r['kernels_compiled']} kernels compiled, "
          f"extra specialisations: {r['extra_specialisations'] or 'none'}")
    rows = [("warm:", w) for w in r["warm"]]
    rows.append(("warm, no data cache:", r["warm_without_data_cache"]))
    for label, w in rows:
        print(f"  {label:<21}{w['wall_s']:.1f} s wall, {w['cpu_s']:.1f} s CPU "
              f"(load {w['load_before']:.1f}; registration {w['registration_s']:.1f} s)")


def _section(name: str, quick: bool):
    if name == "registration":
        return registration(quick)
    if name == "demo":
        return demo_accuracy((0,) if quick else (0, 1, 2))
    if name == "first_run":
        return first_run(1 if quick else 3)
    if name == "posed":
        import bench_posed

        return bench_posed.run(seeds=(0,) if quick else (0, 1))
    if name == "segment":
        import bench_segment

        out = {"speed": bench_segment.speed()}
        if not quick:
            out["cross_vertebra_ct"] = bench_segment.cross_vertebra_ct()
        return out
    if name == "lowerlimb":
        import lowerlimb

        return lowerlimb.run(pairs=2 if quick else "all", verbose=False)
    if name == "personalise":
        import bench_personalise

        from skelmorph import datasets
        from skelmorph.model import TemplateError

        subjects = ("LHDL_CT",) if quick else ("LHDL_CT", "ICL_MRI", "JIA_MRI", "TLEM2_CT")
        seeds = (0,) if quick else (0, 1, 2)
        out = {"myoleg": bench_personalise.run(subjects=subjects, seeds=seeds, verbose=True)}
        for template in ("gait2392", "rajagopal2016"):  # the README's OpenSim-template rows
            try:
                datasets.opensim_model(template)
            except TemplateError as exc:
                print(f"\npersonalise {template}: skipped ({exc})")
                continue
            out[template] = bench_personalise.run_osim(subjects, seeds, verbose=True,
                                                       template=template)
        return out
    if name == "cohort":
        import bench_cohort

        return bench_cohort.run(quick=quick, progress=False)
    if name == "robustness":
        import robustness

        kinds = ("lowerlimb-mirrored", "hand-posed") if quick else robustness.KINDS
        return robustness.run(kinds, seeds=1, verbose=False)
    module = __import__({"closest": "bench_closest", "deform": "bench_deform",
                         "pose": "bench_pose", "statistics": "bench_statistics",
                         "image": "bench_image", "fig2": "fig2"}[name])
    return module.run(repeats=3 if quick else 5) if name != "fig2" else module.run()


SECTIONS = ("registration", "closest", "deform", "pose", "statistics", "image", "segment",
            "demo", "first_run", "fig2", "posed", "lowerlimb", "cohort", "robustness",
            "personalise")


def _print_segment(r: dict) -> None:
    v = r["speed"]
    k = v["kernels (wall and CPU, same run)"]
    band = v["feature_band"]
    print(f"\nImage registration (skelmorph segment), {v['n_vertices']} vertices, target CT "
          f"{'x'.join(map(str, v['target_shape']))} (load average "
          f"{k['load_average'][0]:.1f} on {k['cores']} cores):")
    print(f"  feature preparation {v['features_s (reference + target)']:.2f} s wall, "
          f"{v['features_cpu_s']:.2f} s CPU (narrow band: reference "
          f"{band['reference']['bricks_computed']} + target "
          f"{band['target']['bricks_computed']} bricks of 8^3; target <= 3 s)")
    print(f"  image correspondences {k['correspondences_ms']['wall']:.1f} ms wall, "
          f"{k['correspondences_ms']['cpu']:.1f} ms CPU per call; in the registration "
          f"median {v['correspondences_ms_median']:.1f} ms (target <= 50 ms; paper "
          f"{v['paper_ms']} ms)")


def _print_registration(r: dict) -> None:
    print("\nPer iteration, median ms (this run) vs the paper's Table 1 (2010, quad-core C):")
    print(f"{'case':16s} {'verts':>6s} {'target':>7s} {'corresp.':>9s} {'deform':>7s} "
          f"{'pose':>6s} {'paper corr.':>11s} {'paper def.':>10s} {'start s':>8s} "
          f"{'verdict s':>9s} {'total s':>8s} {'peak MB':>8s}")
    for name, v in r.items():
        p = PAPER_TABLE1["hand" if name == "hand" else "rat"]
        print(f"{name:16s} {v['template_vertices']:6d} {v['target_vertices']:7d} "
              f"{v['correspondences_ms']:9.1f} {v['deformation_ms'] or 0:7.1f} "
              f"{v['pose_ms'] or 0:6.1f} {p['correspondences']:11d} {p['deformation']:10d} "
              f"{v['initial_alignment_s']:8.1f} {v['verdict_s']:9.2f} {v['total_s']:8.1f} "
              f"{v['peak_rss_mb']:8.0f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, smaller cases")
    ap.add_argument("--only", help="comma-separated sections: " + ",".join(SECTIONS))
    ap.add_argument("--skip", default="", help="comma-separated sections to skip")
    ap.add_argument("--json", default=str(HERE / "results" / "benchmark.json"))
    args = ap.parse_args(argv)
    names = args.only.split(",") if args.only else [s for s in SECTIONS
                                                   if s not in args.skip.split(",")]
    results = {"machine": {"python": platform.python_version(), "cpu": platform.processor(),
                           "cores": __import__("os").cpu_count(),
                           "date": time.strftime("%Y-%m-%d %H:%M")}}
    for name in names:
        t0 = time.perf_counter()
        print(f"\n=== {name} ===", flush=True)
        results[name] = _section(name, args.quick)
        results[name + "_seconds"] = time.perf_counter() - t0
        if name == "registration":
            _print_registration(results[name])
        elif name == "segment":
            _print_segment(results[name])
        elif name == "first_run":
            _print_first_run(results[name])
        elif name == "posed":
            import bench_posed

            bench_posed.print_table(results[name])
        elif name == "robustness":
            import robustness

            robustness.print_tables(results[name])
        elif name == "cohort":
            import bench_cohort

            bench_cohort.print_tables(results[name])
        elif name == "personalise":
            pass  # bench_personalise printed its tables as it ran
        else:
            print(json.dumps(results[name], indent=1, default=float)[:4000])
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1, default=float))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
