"""Cohort registration on Dask and the real-data studies of the shape model.

Three studies, each a function returning a dict (``run`` does all three):

* :func:`lower_limb` — the four real subjects of ``../shared/data/lowerlimb`` (bones
  femur_r, tibia_r, patella_r, talus_r, calcn_r; TLEM2 has no pelvis), registered as a
  cohort (Dask local cluster) from one template (ICL_MRI decimated to 6000 vertices;
  each target = a subject's five bones merged into one unlabelled surface). Then
  leave-one-out: a model built from the three other registered instances + the template
  projects the fourth (:func:`skelmorph.statistics.reconstruction_error`, per bone, mm,
  pose excluded), for 0 modes (the mean shape only) up to all; the same with the
  synthetic one-mode :func:`~skelmorph.statistics.scaling_model` for comparison, and
  the template's shape alone (``template_only``: the scaling model with 0 modes).
* :func:`synthetic_hand` — MyoHand (decimated to 3000 vertices) subjects made from three
  *known* generating modes (per-bone elongation, per-bone thickening, smooth
  per-bone bumps) plus a random pose, fused into CT-like surfaces
  (:func:`skelmorph.simulate.synthetic_subject`), registered as a cohort (2 workers);
  the model's first modes are compared with the generating ones (principal angles, in
  the area-weighted metric, after removing per-bone rigid motion), and with a model
  built from the ground-truth instances (what a perfect registration would give).
* :func:`noisy_projection` — a new subject of the same modes with a noisy target,
  registered without and with the learnt model (``register(..., shape_model=)``) and
  with the scaling model: vertex error to the truth (mm) and the projection time per
  iteration (``history[i]['statistics_ms']``).

Run ``python benchmarks/bench_cohort.py [--quick] [--study NAME]``; it prints the
tables and writes ``bench_cohort.json`` in the working folder (``--out`` to change).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from skelmorph.datasets import LOWERLIMB_SUBJECTS as LL_SUBJECTS

# The studies' setup (bones, generating modes) is shared with tests/test_statistics_real.py,
# in tests/helpers.py.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import LL_BONES, LOWERLIMB_DATA, MODE_NAMES, mode_subjects  # noqa: E402


def load_lower_limb(subject: str, folder: Path = LOWERLIMB_DATA):
    """One lower-limb subject's five shared bones, with their frames and joints (mm)."""
    from skelmorph.datasets import lowerlimb

    return lowerlimb(subject, folder, LL_BONES)


def _round(x, nd=3):
    if isinstance(x, dict):
        return {k: _round(v, nd) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_round(v, nd) for v in x]
    if isinstance(x, (float, np.floating)):
        return round(float(x), nd)
    if isinstance(x, np.ndarray):
        return _round(x.tolist(), nd)
    return x


# ---------------------------------------------------------------------------- studies
def lower_limb(out_dir: Path, *, n_vertices: int = 6000, n_workers: int = 2, config=None,
               progress: bool = True) -> dict:
    """Register the four subjects from ICL_MRI, then leave-one-out reconstruction."""
    from skelmorph import datasets
    from skelmorph.cohort import build_from_cohort, cohort_instances, register_cohort
    from skelmorph.statistics import reconstruction_error, scaling_model

    template = datasets.decimate(load_lower_limb("ICL_MRI"), n_vertices)
    targets = {}
    for s in LL_SUBJECTS:
        t = load_lower_limb(s)
        targets[s] = (t.rest, t.faces)
    t0 = time.perf_counter()
    res = register_cohort(template, targets, out_dir, config=config, n_workers=n_workers,
                          progress=progress)
    wall = time.perf_counter() - t0
    _, instances = cohort_instances(out_dir)
    loo = {}
    scaling = scaling_model(template)
    for held in instances:
        model = build_from_cohort(out_dir, exclude=[held], include_template=True)
        P = instances[held].rest
        by_k = {f"{k}_modes": dict(zip(template.bone_names,
                                       reconstruction_error(model, P, k), strict=True))
                for k in range(model.n_modes + 1)}
        by_k["template_only"] = dict(zip(template.bone_names,
                                         reconstruction_error(scaling, P, 0), strict=True))
        by_k["scaling_model"] = dict(zip(template.bone_names,
                                         reconstruction_error(scaling, P, 1), strict=True))
        loo[held] = by_k
    mean_over = {key: float(np.mean([np.mean(list(loo[h][key].values())) for h in loo]))
                 for key in next(iter(loo.values()))}
    return {
        "template_vertices": template.n_vertices,
        "cohort_wall_s": wall,
        "n_workers": n_workers,
        "registration": [{k: r[k] for k in ("subject", "status", "time_s",
                                             "to_target_mean_mm", "to_target_p95_mm",
                                             "joints_within_limits", "bones", "error")}
                         for r in res.rows],
        "leave_one_out_mm": loo,
        "leave_one_out_mean_mm": mean_over,
    }


def synthetic_hand(out_dir: Path, *, n_subjects: int = 8, n_vertices: int = 3000,
                   n_workers: int = 2, config=None, progress: bool = True) -> dict:
    """Known generating modes -> fused targets -> cohort -> model -> principal angles."""
    from skelmorph import datasets
    from skelmorph.cohort import build_from_cohort, register_cohort
    from skelmorph.statistics import build_shape_model, principal_angles, without_bone_motion

    template = datasets.decimate(datasets.myohand(), n_vertices)
    t0 = time.perf_counter()
    subjects, coeffs, fields = mode_subjects(template, n_subjects)
    make_s = time.perf_counter() - t0
    names = {f"hand_{i:02d}": s for i, s in enumerate(subjects)}
    t0 = time.perf_counter()
    res = register_cohort(template, names, out_dir, config=config, n_workers=n_workers,
                          progress=progress, truths=subjects)
    wall = time.perf_counter() - t0
    model = build_from_cohort(out_dir)
    truth_model = build_shape_model([s.truth_positions for s in subjects], template)
    w = template.vertex_masses()
    rigid_free = without_bone_motion(fields, template.rest, template.vertex_bone, w)
    k = len(fields)
    per_mode = {name: float(principal_angles(model.modes[:k], rigid_free[i:i + 1], w)[0])
                for i, name in enumerate(MODE_NAMES)}
    return {
        "template_vertices": template.n_vertices,
        "n_subjects": n_subjects,
        "subjects_s": make_s,
        "cohort_wall_s": wall,
        "registration_truth_error_mm": [r["truth_vertex_error_mean_mm"] for r in res.rows],
        "to_target_mean_mm": [r["to_target_mean_mm"] for r in res.rows],
        "failed": res.failed,
        "model_sigma_mm": model.sigma[:6],
        "truth_model_sigma_mm": truth_model.sigma[:6],
        "angles_model_vs_generating_deg": principal_angles(model.modes[:k], rigid_free, w),
        "angles_truth_model_vs_generating_deg": principal_angles(truth_model.modes[:k],
                                                                 rigid_free, w),
        "angles_model_vs_truth_model_deg": principal_angles(model.modes[:k],
                                                            truth_model.modes[:k], w),
        "angle_of_each_generating_mode_to_model_span_deg": per_mode,
        "_model": model,
        "_template": template,
    }


def noisy_projection(model, template, *, n_subjects: int = 3, noise_mm: float = 0.4,
                     seed: int = 50, config=None) -> dict:
    """New subjects of the generating modes, noisy targets: without / with the model.

    Per variant: the per-subject vertex errors to the truth (mm) and their median, and
    the median per-iteration projection and deformation times (ms).
    """
    from skelmorph.registration import register
    from skelmorph.statistics import scaling_model

    subjects, _, _ = mode_subjects(template, n_subjects, seed=seed, noise_mm=noise_mm)
    out = {"noise_mm": noise_mm, "model_modes": model.n_modes, "n_subjects": n_subjects}
    for label, sm in (("without", None), ("learnt_model", model),
                      ("scaling_model", scaling_model(template))):
        errs, p95, res, its, stat, deform, wall = [], [], [], [], [], [], []
        for subject in subjects:
            t0 = time.perf_counter()
            r = register(template, subject, config, shape_model=sm)
            wall.append(time.perf_counter() - t0)
            err = np.linalg.norm(r.template.rest - subject.truth_positions, axis=1)
            errs.append(float(err.mean()))
            p95.append(float(np.percentile(err, 95)))
            res.append(r.history[-1]["residual"])
            its.append(len(r.history))
            stat += [h["statistics_ms"] for h in r.history if h["statistics_ms"] > 0]
            deform += [h["deformation_ms"] for h in r.history if "deformation_ms" in h]
        out[label] = {
            "vertex_error_mean_mm": errs,
            "vertex_error_mean_median_mm": float(np.median(errs)),
            "vertex_error_p95_mm": p95,
            "residual_mm": res,
            "iterations": its,
            "statistics_ms_median": float(np.median(stat)) if stat else 0.0,
            "deformation_ms_median": float(np.median(deform)),
            "total_s": wall,
        }
    return out


def run(out_dir: Path | None = None, *, quick: bool = False, studies=("lower_limb",
        "synthetic_hand", "noisy_projection"), progress: bool = True) -> dict:
    """All studies; ``quick`` uses smaller templates, fewer subjects and a short schedule."""
    import os

    root = Path(out_dir or tempfile.mkdtemp(prefix="bench_cohort_"))
    cfg = None
    if quick:
        cfg = {"levels": [{"kind": "skeleton"}, {"kind": "bones"},
                          {"kind": "clusters", "cluster_size_relative": 0.4}],
               "schedule": {"max_iterations": 15}}
    res: dict = {"cores": os.cpu_count(), "quick": quick, "folder": str(root)}
    if "lower_limb" in studies:
        if LOWERLIMB_DATA.is_dir():
            res["lower_limb"] = lower_limb(root / "lowerlimb",
                                           n_vertices=2000 if quick else 6000,
                                           config=cfg, progress=progress)
        else:
            res["lower_limb"] = f"skipped: {LOWERLIMB_DATA} not found"
    if "synthetic_hand" in studies or "noisy_projection" in studies:
        hand = synthetic_hand(root / "hand", n_subjects=6 if quick else 8,
                              n_vertices=1500 if quick else 3000, config=cfg,
                              progress=progress)
        model, template = hand.pop("_model"), hand.pop("_template")
        if "synthetic_hand" in studies:
            res["synthetic_hand"] = hand
        if "noisy_projection" in studies:
            res["noisy_projection"] = noisy_projection(model, template, config=cfg)
    return _round(res)


def print_tables(res: dict) -> None:
    ll = res.get("lower_limb")
    if isinstance(ll, dict):
        print(f"\nLOWER LIMB: template ICL_MRI, {ll['template_vertices']} vertices; "
              f"cohort {ll['cohort_wall_s']:.0f} s on {ll['n_workers']} workers")
        for r in ll["registration"]:
            print(f"  {r['subject']:<10s} {r['status']:<7s} {r['time_s'] or 0:7.1f} s  "
                  f"to target mean {r['to_target_mean_mm']} mm, p95 {r['to_target_p95_mm']}"
                  f" mm, joints ok {r['joints_within_limits']}")
        print("  leave-one-out reconstruction error (mm, mean over bones):")
        keys = list(next(iter(ll["leave_one_out_mm"].values())))
        print("  " + "held out".ljust(10) + "".join(k.rjust(15) for k in keys))
        for held, by_k in ll["leave_one_out_mm"].items():
            print("  " + held.ljust(10) + "".join(
                f"{np.mean(list(by_k[k].values())):15.3f}" for k in keys))
        print("  " + "mean".ljust(10) + "".join(
            f"{ll['leave_one_out_mean_mm'][k]:15.3f}" for k in keys))
        print("  per bone (all modes | scaling model):")
        for held, by_k in ll["leave_one_out_mm"].items():
            allk = [k for k in keys if k.endswith("_modes")][-1]
            print(f"    {held:<10s} " + ", ".join(
                f"{b} {by_k[allk][b]:.2f}|{by_k['scaling_model'][b]:.2f}" for b in by_k[allk]))
    elif ll:
        print(ll)
    h = res.get("synthetic_hand")
    if h:
        print(f"\nSYNTHETIC HAND: {h['n_subjects']} subjects, {h['template_vertices']} "
              f"vertices; cohort {h['cohort_wall_s']:.0f} s; failed {h['failed']}")
        print(f"  registration vertex error vs truth (mm): {h['registration_truth_error_mm']}")
        print(f"  sigma model {h['model_sigma_mm']}  truth model {h['truth_model_sigma_mm']}")
        print(f"  principal angles (deg) model vs generating: "
              f"{h['angles_model_vs_generating_deg']}")
        print(f"  truth model vs generating: {h['angles_truth_model_vs_generating_deg']}")
        print(f"  model vs truth model: {h['angles_model_vs_truth_model_deg']}")
        print(f"  each generating mode to the model's 3-mode span: "
              f"{h['angle_of_each_generating_mode_to_model_span_deg']}")
    p = res.get("noisy_projection")
    if p:
        print(f"\nNOISY TARGET (noise {p['noise_mm']} mm), model of {p['model_modes']} modes:")
        for label in ("without", "learnt_model", "scaling_model"):
            r = p[label]
            print(f"  {label:<14s} vertex error mean per subject {r['vertex_error_mean_mm']} "
                  f"mm (median {r['vertex_error_mean_median_mm']:.3f}), residual "
                  f"{r['residual_mm']} mm, projection {r['statistics_ms_median']:.2f} ms/it, "
                  f"deformation {r['deformation_ms_median']:.2f} ms/it")


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--study", action="append",
                    choices=["lower_limb", "synthetic_hand", "noisy_projection"])
    ap.add_argument("--folder", help="cohort folders (default: a temporary folder)")
    ap.add_argument("--out", default="bench_cohort.json")
    a = ap.parse_args()
    result = run(a.folder, quick=a.quick,
                 studies=tuple(a.study or ("lower_limb", "synthetic_hand",
                                           "noisy_projection")))
    print_tables(result)
    Path(a.out).write_text(json.dumps(result, indent=1))
    print(f"\nwrote {a.out}")
