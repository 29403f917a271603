"""What a registration leaves on disk, written all at once (no half-written folder).

::

    OUT/
      model/            the subject-specific template (native format, frames moved)
      source/           the input template (native format), for reports and transfer
      target.ply        the target surface as registered against (mm)
      meshes/           one PLY per registered bone
      metrics.json      distances to the target per bone, pose validity, timings,
                        ``config_sha256`` (the configuration's fingerprint,
                        :func:`skelmorph.registration.config_hash`)
                        (+ errors against the ground truth when it is known)
      history.json      one row per iteration (step times, displacement, residual)
      before_after.png  template vs target before and after, per-vertex error map (mm)
      convergence.png   residual and displacement per iteration, levels marked
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..fsutil import atomic_directory, to_jsonable
from ..geometry.closest import TriangleBVH
from ..geometry.rigid import apply
from ..model import up_vector


def registration_metrics(result, target, truth=None) -> dict:
    """Distances (mm) of the result to the target per bone; truth errors when known.

    ``truth`` is an object with ``truth_positions`` (N,3) and ``joint_rotvecs`` (J,3)
    (e.g. a :class:`skelmorph.simulate.SyntheticSubject`).
    """
    from ..metrics import joint_angle_summary, per_bone_surface_metrics, summarise, vertex_errors
    from ..registration.config import config_hash

    tv, tf = np.asarray(target[0], float), np.asarray(target[1], np.int64)
    t = result.template
    d = TriangleBVH(tv, tf).query(t.rest).distance
    back = TriangleBVH(t.rest, t.faces).query(tv).distance
    bones = []
    for b, name in enumerate(t.bone_names):
        db = d[t.vertex_bone == b]
        bones.append({"bone": name, "mean_mm": float(db.mean()),
                      "p95_mm": float(np.percentile(db, 95))})
    out = {
        "to_target_mean_mm": float(d.mean()),
        "to_target_p95_mm": float(np.percentile(d, 95)),
        "target_to_result_mean_mm": float(back.mean()),
        "bones": bones,
        "joints_within_limits": None if result.pose is None else bool(np.all(result.pose.valid)),
        "timings": result.timings,
        "iterations": len(result.history),
        "verdict": None if result.verdict is None else result.verdict.as_dict(),
        "schedule": result.schedule,
        "mirrored": result.mirrored,
        "config_sha256": config_hash(result.config) if result.config is not None else None,
    }
    if truth is not None:
        err = vertex_errors(t.rest, truth.truth_positions, t.vertex_bone, t.bone_names)
        out["truth"] = {"vertex_errors": err}
        allv = np.linalg.norm(t.rest - truth.truth_positions, axis=1)
        out["truth"]["vertex_error_mean_mm"] = float(allv.mean())
        out["truth"]["vertex_error_p95_mm"] = float(np.percentile(allv, 95))
        if hasattr(truth, "truth_bones"):
            rows = per_bone_surface_metrics(t.rest, t, truth.truth_bones(), n_samples=2000)
            out["truth"]["surface"] = rows
            out["truth"]["surface_summary"] = summarise(rows)
        if t.joints and hasattr(truth, "truth_joint_state"):
            ja = joint_angle_summary(t, truth.truth_joint_state()[1])
            out["truth"]["joint_angle_error_median_deg"] = ja["active_median_deg"]
            out["truth"]["joint_angle_error_max_deg"] = ja["active_max_deg"]
            out["truth"]["joint_angle_error_fixed_max_deg"] = ja["fixed_max_deg"]
    return out


def write_registration(result, target, out: str | Path, truth=None) -> dict:
    """Write the folder described in the module docstring; returns the metrics."""
    from ..formats.meshes import save_bones, save_mesh
    from ..formats.native import save_native
    from .figures import plot_convergence, render_registration

    with atomic_directory(out, marker="metrics.json") as tmp:
        metrics = registration_metrics(result, target, truth)
        save_native(result.template, tmp / "model")
        save_native(result.source, tmp / "source")
        if target is not None:
            save_mesh(tmp / "target.ply", np.asarray(target[0], float),
                      np.asarray(target[1], np.int64))
        save_bones(result.template, tmp / "meshes")
        (tmp / "metrics.json").write_text(json.dumps(to_jsonable(metrics), indent=1))
        (tmp / "history.json").write_text(json.dumps(to_jsonable(result.history), indent=0))
        t = result.template
        err = TriangleBVH(np.asarray(target[0], float), np.asarray(target[1], np.int64)).query(
            t.rest).distance
        before = apply(result.initial_transform, result.source.rest)
        render_registration(before, t.rest, t.faces, target[0], target[1], err,
                             tmp / "before_after.png", title="skelmorph registration",
                             up=up_vector(t))
        plot_convergence(result.history, tmp / "convergence.png")
    return metrics


def print_summary(result, metrics: dict) -> None:
    """A short table of per-bone distances and per-step timings."""
    h = result.history
    print(f"schedule {result.schedule}")
    if result.mirrored:
        print("the target is the other side: the template was registered mirrored")
    print(f"iterations {len(h)}  levels {len({r['level'] for r in h})}  "
          f"total {result.timings['total_s']:.2f} s")
    steps = [r for r in h if "deformation_ms" in r]  # iterations (not the joint searches)
    if steps:
        c = np.median([r["correspondences_ms"] for r in steps])
        d = np.median([r["deformation_ms"] for r in steps])
        print(f"per iteration (median): correspondences {c:.1f} ms, deformation {d:.1f} ms")
    searches = [r["search_ms"] for r in h if "search_ms" in r]
    if searches:
        print(f"joint searches: {len(searches)}, {sum(searches):.0f} ms in all")
    print(f"result -> target: mean {metrics['to_target_mean_mm']:.3f} mm, "
          f"p95 {metrics['to_target_p95_mm']:.3f} mm; target -> result mean "
          f"{metrics['target_to_result_mean_mm']:.3f} mm")
    if metrics.get("joints_within_limits") is not None:
        print(f"all joints within limits: {metrics['joints_within_limits']}")
    if result.verdict is not None:
        v = result.verdict
        print(f"verdict: {v.status} ({len(v.failed)} bones failed, {len(v.suspect)} suspect; "
              f"match tolerance {v.tolerance_mm:.2f} mm)")
    if "truth" in metrics:
        tr = metrics["truth"]
        if "surface_summary" in tr:
            sm = tr["surface_summary"]
            print(f"vs true bones: symmetric surface distance {sm['mean']:.3f} mm (mean over "
                  f"bones), worst p95 {sm['p95_worst']:.3f} mm, worst mislabelled "
                  f"{100 * sm['mislabelled_worst']:.1f} %")
        print(f"vs ground truth: vertex error mean {tr['vertex_error_mean_mm']:.3f} mm, "
              f"p95 {tr['vertex_error_p95_mm']:.3f} mm", end="")
        if "joint_angle_error_median_deg" in tr:
            print(f"; joint angle error (moving joints) median "
                  f"{tr['joint_angle_error_median_deg']:.2f} deg, max "
                  f"{tr['joint_angle_error_max_deg']:.2f} deg, fixed joints max "
                  f"{tr['joint_angle_error_fixed_max_deg']:.2f} deg")
        else:
            print()
