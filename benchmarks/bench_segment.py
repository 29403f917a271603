"""Image segmentation by template registration (``skelmorph.segment``): accuracy and speed.

Cases (real bone geometry from ``../shared/data``; the phantoms' truth is exact):

* **ct_lowerlimb**: reference = 1 mm CT phantom of ICL_MRI's tibia, talus, calcaneus with
  its own bones (decimated to 7,200 vertices, the paper's hand size) as the template;
  target = 1 mm CT phantom of LHDL_CT's same bones (another subject, another scanner
  frame). Start: the template similarity-aligned onto the target image's own 200 HU
  iso-surface (``start = "threshold"``, no ground truth used). Per bone: symmetric mean
  / p95 surface distance to LHDL_CT's true meshes, Dice against the phantom labels,
  mislabelled share; image correspondences per iteration (ms) and total time.
* **mri_lowerlimb**: the same with T1-like MRI phantoms of talus + calcaneus at
  0.5 x 0.5 x 1.0 mm (start: the marrow iso-surface at 525).
* **real_ct_vertebrae**: TotalSegmentator's real CT (3 mm voxels) and its vertebra labels
  S1..T11 (ids 26-33): the label surfaces are the template (no joints), perturbed by a
  known rigid motion per vertebra (3 deg, 2 mm) plus a global shift of (3, -2, 4) mm,
  and brought back by image registration with reference = the same scan (features learnt
  at the label surfaces). Distances to the label surfaces before / after.

* **cross_vertebra_ct / cross_vertebra_mri** (the real-image, cross-shape cases): the
  template is one vertebra's label surface in the real CT (TotalSegmentator, 3 mm voxels)
  or MRI (its merged vertebra label split into connected pieces), the target is *another*
  vertebra of the scan: a different bone shape, as across subjects. Start: the template
  moved onto the target vertebra's label centroid plus a (2, -2, 1) mm error (3 mm; a hand
  placement, as ``--initial-transform`` gives it). Scored against the target vertebra's
  labels in physical space, beside two baselines on the same case and start: threshold
  (200 HU CT; 110 for the MRI, between the vertebrae's median 153 and their rim's 62) +
  iso-surface + skelmorph's surface ``register``, and threshold + iso-surface +
  similarity ICP. Settings were chosen on the pair ``L3 -> L2`` (the tuning case,
  reported but left out of the held-out means) and on the CT phantom; the other pairs
  are held out. (The CT vertebra label surfaces, L1-L5 with 123-141 mm bounding-box
  diagonals, fall under the long-bone schedule rule of
  :func:`skelmorph.segment.image_config`.)
* **cross_scan_ct** (issue 15's 1.5 mm case): template = one scan's vertebra label surface
  (TotalSegmentator's 3 mm example CT, or one of the two 1.5 mm crops below), target = a
  vertebra in *another* person's real CT at 1.5 mm voxels: TPTBox's test crop (L3) and
  TotalSegmentator's aorta-report test crop (T12), read from the repositories' git
  snapshots into the benchmark cache (:func:`fine_ct_data`; absent: one line says how to get
  them, and the case is skipped). Default settings, the given placement above, both
  baselines. These seven pairs were issue 15's development pairs (the Hounsfield edges,
  the carry check and the fill-in were built on them); **cross_scan_ct_held_out** (four
  other template vertebrae onto the same targets) was scored once after each of two
  changes and is now development too; **cross_scan_ct_held_out2** (the three remaining
  combinations, from another start error) is the held-out set of the two-way edges.

Run ``python benchmarks/bench_segment.py [--json OUT] [--cases a,b]``; ``run() -> dict``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from skelmorph.frames import with_positions

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SKELMORPH_SHARED", ROOT.parent / "shared")) / "data"
LOWERLIMB = SHARED / "lowerlimb"
OSIM = "automatic_{}.osim"


def _subject(name: str, bones):
    from skelmorph.cohort import select_bones
    from skelmorph.formats.opensim import load_osim

    return select_bones(load_osim(LOWERLIMB / OSIM.format(name), missing_geometry="skip"),
                        list(bones))


def _meshes(t):
    return [t.bone_mesh(b) for b in range(t.n_bones)]


def _rows(result, start_rows=None) -> list[dict]:
    out = []
    start = {r["bone"]: r["mean"] for r in (start_rows or [])}
    for r in result.metrics["bones"]:
        row = {k: (round(float(r[k]), 3) if isinstance(r[k], float) else r[k])
               for k in ("bone", "mean", "p95", "dice", "mislabelled")}
        if r["bone"] in start:
            row["start_mean"] = round(float(start[r["bone"]]), 3)
        out.append(row)
    return out


def _summary(result, case: dict) -> dict:
    from skelmorph.metrics import per_bone_surface_metrics

    hist = result.registration.history
    start_rows = per_bone_surface_metrics(result.start_positions, result.registration.source,
                                          result.truth_meshes)
    case.update({
        "bones": _rows(result, start_rows),
        "mean_distance_mm": round(result.metrics["mean_distance"], 3),
        "start_mean_distance_mm": round(float(np.mean([r["mean"] for r in start_rows])), 3),
        "mean_dice": round(result.metrics["mean_dice"], 3),
        "feature": result.metrics["feature"],
        "iterations": len(hist),
        "correspondences_ms_median": round(float(np.median(
            [h["correspondences_ms"] for h in hist])), 1),
        "deformation_ms_median": round(float(np.median(
            [h["deformation_ms"] for h in hist])), 1),
        "timings_s": {k: round(v, 2) for k, v in result.timings.items()},
    })
    return case


def _phantom_case(case, phantom, threshold, reference, target, bones, spacing,
                  n_vertices) -> dict:
    """Reference and target phantoms of two subjects' bones, then skelmorph.segment."""
    from skelmorph.datasets import decimate
    from skelmorph.segment import segment

    ref, tgt = _subject(reference, bones), _subject(target, bones)
    template = decimate(ref, n_vertices) if n_vertices < ref.n_vertices else ref
    t0 = time.perf_counter()
    ref_img, _ = phantom(_meshes(ref), spacing=spacing, seed=1)
    tgt_img, tgt_lab = phantom(_meshes(tgt), spacing=spacing, seed=2)
    phantom_s = time.perf_counter() - t0
    cfg = {"segment": {"start": "threshold", "start_threshold": threshold}}
    result = segment(template, ref_img, tgt_img, config=cfg, ground_truth=tgt_lab)
    return _summary(result, {
        "case": case, "reference": reference, "target": target,
        "spacing_mm": spacing if np.isscalar(spacing) else list(spacing),
        "n_vertices": template.n_vertices, "target_shape": list(tgt_img.shape),
        "phantoms_s": round(phantom_s, 1)})


def ct_lowerlimb(reference="ICL_MRI", target="LHDL_CT", bones=("tibia_r", "talus_r", "calcn_r"),
                 spacing=1.0, n_vertices=7200) -> dict:
    from skelmorph.simulate.phantom import ct_phantom

    return _phantom_case("ct_lowerlimb", ct_phantom, 200.0, reference, target, bones,
                         spacing, n_vertices)


def mri_lowerlimb(reference="ICL_MRI", target="LHDL_CT", bones=("talus_r", "calcn_r"),
                  spacing=(0.5, 0.5, 1.0), n_vertices=4000) -> dict:
    from skelmorph.simulate.phantom import mri_phantom

    return _phantom_case("mri_lowerlimb", mri_phantom, 525.0, reference, target, bones,
                         spacing, n_vertices)


VERTEBRAE = {26: "vertebrae_S1", 27: "vertebrae_L5", 28: "vertebrae_L4", 29: "vertebrae_L3",
             30: "vertebrae_L2", 31: "vertebrae_L1", 32: "vertebrae_T12", 33: "vertebrae_T11"}


def perturbed_vertebrae(labels, ids=VERTEBRAE, *, angle_deg=3.0, shift_mm=2.0,
                        global_shift=(3.0, -2.0, 4.0), seed=0):
    """(template with perturbed rest, unperturbed positions): label surfaces as bones,
    each moved rigidly (rotation ``angle_deg`` about a random axis through its centroid,
    translation of ``shift_mm`` in a random direction), then all shifted by ``global_shift``."""
    from skelmorph.formats.images import labels_to_meshes
    from skelmorph.geometry.rotations import rotvec_to_matrix
    from skelmorph.model import Template

    meshes = labels_to_meshes(labels, ids)
    truth = Template.from_bones([(n, v, f) for n, (v, f) in meshes.items()])
    rng = np.random.default_rng(seed)
    moved = truth.rest.copy()
    for b in range(truth.n_bones):
        idx = truth.vertex_bone == b
        c = moved[idx].mean(0)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = rotvec_to_matrix(np.radians(angle_deg) * axis)
        d = rng.normal(size=3)
        moved[idx] = (moved[idx] - c) @ R.T + c + shift_mm * d / np.linalg.norm(d)
    moved += np.asarray(global_shift)
    return with_positions(truth, moved), truth.rest


def real_ct_vertebrae(feature="moments") -> dict:
    from skelmorph.formats.images import load_image
    from skelmorph.segment import segment

    image = load_image(SHARED / "ct" / "example_ct.nii.gz")
    labels = load_image(SHARED / "ct" / "example_ct_totalseg.nii.gz")
    template, reference = perturbed_vertebrae(labels)
    cfg = {"segment": {"sigma0_mm": 3.0}}
    result = segment(template, image, image, reference_positions=reference, feature=feature,
                     config=cfg, ground_truth=labels, truth_ids=VERTEBRAE)
    return _summary(result, {"case": f"real_ct_vertebrae_{feature}",
                             "n_vertices": template.n_vertices,
                             "spacing_mm": image.spacing.tolist()})


CT_PAIRS = [("vertebrae_L3", "vertebrae_L2"),  # tuning pair (settings chosen on it)
            ("vertebrae_L2", "vertebrae_L1"), ("vertebrae_L4", "vertebrae_L3"),
            ("vertebrae_L5", "vertebrae_L4"), ("vertebrae_L1", "vertebrae_T12"),
            ("vertebrae_L1", "vertebrae_L2")]
START_ERROR_MM = np.array([2.0, -2.0, 1.0])


def _label_template(labels, label_id: int, name: str = "vertebra"):
    from skelmorph.formats.images import labels_to_meshes
    from skelmorph.model import Template

    v, f = labels_to_meshes(labels, {int(label_id): name})[name]
    return Template.from_bones([(name, v, f)])


def _crop_around(image, points, margin_mm: float):
    """The sub-volume of ``image`` over the box of ``points`` (LPS mm) + ``margin_mm``."""
    from skelmorph.formats.images import Volume

    idx = image.world_to_index(np.asarray(points, float))
    margin = margin_mm / image.spacing
    lo = np.clip(np.floor(idx.min(0) - margin).astype(int), 0, None)
    hi = np.minimum(np.ceil(idx.max(0) + margin).astype(int) + 1, image.shape)
    A = image.affine.copy()
    A[:3, 3] = image.index_to_world(lo.astype(float))
    return Volume(np.asarray(image.data)[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], A)


def baselines(template, target_image, level: float, T0: np.ndarray, truth_meshes) -> dict:
    """Threshold + iso-surface (a box 15 mm around the start) + (a) skelmorph's surface
    ``register`` from ``T0``, (b) similarity ICP from ``T0``: mean surface distance (mm)."""
    from skelmorph.geometry.closest import TriangleBVH
    from skelmorph.geometry.rigid import apply
    from skelmorph.metrics import per_bone_surface_metrics
    from skelmorph.registration import register
    from skelmorph.registration.align import similarity_icp
    from skelmorph.segment import isosurface

    box = _crop_around(target_image, apply(T0, template.rest), 15.0)
    iv, jf = isosurface(box, level)
    out = {}
    t0 = time.perf_counter()
    icp = similarity_icp(template.rest, template.faces, TriangleBVH(iv, jf), iv, T0,
                         iterations=40, scale=True)
    rows = per_bone_surface_metrics(apply(icp.matrix, template.rest), template, truth_meshes)
    out["threshold_icp_mm"] = round(float(np.mean([r["mean"] for r in rows])), 3)
    out["threshold_icp_s"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    try:
        reg = register(template, (iv, jf), None, initial_transform=T0)
        rows = per_bone_surface_metrics(reg.template.rest, template, truth_meshes)
        out["threshold_register_mm"] = round(float(np.mean([r["mean"] for r in rows])), 3)
    except Exception as exc:  # noqa: BLE001 - a baseline's failure is a result
        out["threshold_register_mm"] = f"failed: {str(exc).splitlines()[0][:80]}"
    out["threshold_register_s"] = round(time.perf_counter() - t0, 2)
    return out


def _cross_case(image, labels, ref_id: int, tgt_id: int, level: float, sigma0: float | None,
                feature: str, config: dict | None, target=None,
                start_error=START_ERROR_MM) -> dict:
    """Template = label ``ref_id``'s surface in (``image``, ``labels``); target = label
    ``tgt_id`` in ``target`` = (image, labels) (default: the same scan). ``sigma0`` None:
    the default (raised to the coarsest voxel of the two images). Start: the template's
    centroid on the target label's plus ``start_error`` (mm)."""
    from skelmorph.formats.images import labels_to_meshes
    from skelmorph.geometry.rigid import apply
    from skelmorph.metrics import per_bone_surface_metrics
    from skelmorph.segment import segment

    tgt_image, tgt_labels = (image, labels) if target is None else target
    template = _label_template(labels, ref_id)
    truth = labels_to_meshes(tgt_labels, {int(tgt_id): "vertebra"})
    T0 = np.eye(4)
    T0[:3, 3] = (truth["vertebra"][0].mean(0) - template.rest.mean(0)) + start_error
    cfg = {} if sigma0 is None else {"segment": {"sigma0_mm": sigma0}}
    for k, v in (config or {}).items():
        cfg.setdefault(k, {}).update(v)

    start_rows = per_bone_surface_metrics(apply(T0, template.rest), template, truth)
    t0 = time.perf_counter()
    res = segment(template, image, tgt_image, feature=feature, config=cfg,
                  ground_truth=tgt_labels, truth_ids={int(tgt_id): "vertebra"},
                  initial_transform=T0)
    out = {"start_mm": round(float(start_rows[0]["mean"]), 3),
           "result_mm": round(float(res.metrics["mean_distance"]), 3),
           "dice": round(float(res.metrics["mean_dice"]), 3),
           "verdict": res.metrics.get("verdict", "-"),
           "schedule": res.metrics["image_schedule"],
           "template_extent_mm": round(float(np.ptp(template.rest, axis=0).max()), 1),
           "result_extent_mm": round(float(np.ptp(res.template.rest, axis=0).max()), 1),
           "correspondences_ms_median": round(res.metrics["correspondences_ms_median"], 1),
           "features_s": round(res.timings.get("features_s", float("nan")), 2),
           "segment_s": round(time.perf_counter() - t0, 1),
           "voxel_mm": [round(float(image.spacing.max()), 2),
                        round(float(tgt_image.spacing.max()), 2)]}
    out.update(baselines(template, tgt_image, level, T0, truth))
    return out


def cross_vertebra_ct(feature: str = "moments", pairs=CT_PAIRS, config=None) -> dict:
    """Template = one vertebra's label surface, target = another vertebra (real CT)."""
    from skelmorph.formats.images import load_image

    image = load_image(SHARED / "ct" / "example_ct.nii.gz")
    labels = load_image(SHARED / "ct" / "example_ct_totalseg.nii.gz")
    ids = {v: k for k, v in VERTEBRAE.items()}
    rows = {}
    for a, b in pairs:
        rows[f"{a[10:]}->{b[10:]}"] = _cross_case(image, labels, ids[a], ids[b], 200.0, 3.0,
                                                  feature, config)
    return _cross_summary(f"cross_vertebra_ct_{feature}", rows)


def _cross_summary(name: str, rows: dict) -> dict:
    held = [r for k, r in rows.items() if k != "L3->L2"]
    out = {"case": name, "pairs": rows}
    if "L3->L2" in rows:
        out["tuning"] = "L3->L2"
    for key in ("start_mm", "result_mm", "threshold_icp_mm", "threshold_register_mm"):
        vals = [r[key] for r in held if isinstance(r[key], float)]
        out[f"held_out_mean_{key}"] = round(float(np.mean(vals)), 3) if vals else None
    out["held_out_worse_than_start"] = sum(r["result_mm"] > r["start_mm"] for r in held)
    return out


def mri_vertebrae_labels():
    """(MRI, label volume with ids 1, 2): TotalSegmentator's MRI and its merged vertebra
    label (19) split into connected pieces, largest first."""
    from scipy import ndimage

    from skelmorph.formats.images import load_image

    image = load_image(SHARED / "ct" / "example_mr_sm.nii.gz")
    seg = np.asarray(load_image(SHARED / "ct" / "example_seg_mr.nii.gz").data)
    lab, n = ndimage.label(seg == 19)
    order = np.argsort(-np.bincount(lab.ravel())[1:])[:2] + 1
    out = np.zeros(seg.shape, np.uint8)
    for i, c in enumerate(order):
        out[lab == c] = i + 1
    return image, image.like(out)


def cross_vertebra_mri(feature: str = "moments", config=None) -> dict:
    """Template = one MRI vertebra's label surface, target = its neighbour (both ways)."""
    image, labels = mri_vertebrae_labels()
    rows = {f"{a}->{b}": _cross_case(image, labels, a, b, 110.0, 3.0, feature, config)
            for a, b in ((1, 2), (2, 1))}
    return _cross_summary(f"cross_vertebra_mri_{feature}", rows)


# Real CT at 1.5 mm voxels with vertebra labels, from two public repositories' test files
# (read from their git snapshots, copied into the benchmark cache, never committed):
# * TPTBox (Apache-2.0): a 73 x 47 x 73 crop of a spine CT, vertebra mask (VerSe ids:
#   21 = L2, 22 = L3, 23 = L4; only L3 lies wholly inside the crop);
# * TotalSegmentator (Apache-2.0): the aorta report's 120 x 126 x 164 crop of another
#   CT and its T12 mask (TotalSegmentator's output; the crop cuts 53 of its voxels).
FINE_CT_FILES = {
    "tptbox_ct.nii.gz": ("Hendrik-code/TPTBox",
                         "TPTBox/tests/sample_ct/sub-ct_label-22_ct.nii.gz"),
    "tptbox_vert.nii.gz": ("Hendrik-code/TPTBox",
                           "TPTBox/tests/sample_ct/sub-ct_seg-vert_label-22_msk.nii.gz"),
    "aorta_ct.nii.gz": ("wasserth/TotalSegmentator",
                        "tests/reference_files/aorta_report/test_result/models/ct_cropped.nii.gz"),
    "aorta_T12.nii.gz": ("wasserth/TotalSegmentator",
                         "tests/reference_files/aorta_report/test_result/models/vertebrae_T12.nii.gz"),
}
MIRROR = Path(os.environ.get("SKELMORPH_MIRROR", ROOT.parent / ".mirror"))
FINE_CT_HOWTO = ("fine CT data absent: fetch the git snapshots github:Hendrik-code/TPTBox and "
                 "github:wasserth/TotalSegmentator into $SKELMORPH_MIRROR/<owner>+<name>/repo "
                 f"(now {MIRROR}), or copy {', '.join(FINE_CT_FILES)} (paths in "
                 "bench_segment.FINE_CT_FILES) into $SKELMORPH_CACHE/real_ct_fine; skipped")


def fine_ct_data(cache: Path | None = None) -> dict[str, Path] | None:
    """{cache name: path} of :data:`FINE_CT_FILES` in ``cache`` (default
    ``fsutil.cache_dir() / "real_ct_fine"``), copied there from the repositories' git
    snapshots under :data:`MIRROR` when missing; None (and one line on stderr saying how to
    get them) when a file can be found in neither."""
    import subprocess
    import tempfile

    from skelmorph.fsutil import cache_dir

    base = cache_dir() if cache is None else cache
    folder = (Path(tempfile.gettempdir()) / "skelmorph-real_ct_fine" if base is None
              else Path(base) / "real_ct_fine")
    out = {}
    for name, (repo, path) in FINE_CT_FILES.items():
        dst = folder / name
        if not dst.is_file():
            git_dir = MIRROR / repo.replace("/", "+") / "repo"
            got = subprocess.run(["git", "--git-dir", str(git_dir), "show", f"HEAD:{path}"],
                                 capture_output=True, check=False) if git_dir.is_dir() else None
            if got is None or got.returncode != 0 or not got.stdout:
                print(FINE_CT_HOWTO, file=sys.stderr)
                return None
            folder.mkdir(parents=True, exist_ok=True)
            tmp = dst.with_suffix(".part")
            tmp.write_bytes(got.stdout)
            tmp.replace(dst)
        out[name] = dst
    return out


def _scan(data: dict, image: str, labels: str):
    from skelmorph.formats.images import load_image

    return load_image(data[image]), load_image(data[labels])


# (template scan, its label id, target scan, its label id): scans "ts3" = TotalSegmentator's
# 3 mm example CT (S1..T11 = 26..33), "tpt" = TPTBox's 1.5 mm crop, "aor" = the aorta report's
# 1.5 mm crop. Issue 15's development pairs (the edges and the fill-in were built on them).
FINE_PAIRS = [("ts3", 29, "tpt", 22),   # L3 -> L3 (another person, 3 mm -> 1.5 mm)
              ("ts3", 30, "tpt", 22),   # L2 -> L3
              ("ts3", 28, "tpt", 22),   # L4 -> L3
              ("ts3", 32, "aor", 1),    # T12 -> T12
              ("ts3", 31, "aor", 1),    # L1 -> T12
              ("tpt", 22, "aor", 1),    # L3 -> T12 (1.5 mm -> 1.5 mm)
              ("aor", 1, "tpt", 22)]    # T12 -> L3 (1.5 mm -> 1.5 mm)
# Held out from issue 15's trace and fix (FINE_PAIRS were its development pairs): template
# vertebrae of ts3 not used above onto the same two targets, scored once after the code was
# final. (ts3's T11 is cut to 76 voxels by its scan, its T12 touches the scan's top.)
FINE_HELD_OUT = [("ts3", 27, "tpt", 22),   # L5 -> L3
                 ("ts3", 31, "tpt", 22),   # L1 -> L3
                 ("ts3", 30, "aor", 1),    # L2 -> T12
                 ("ts3", 29, "aor", 1)]    # L3 -> T12
# A second held-out set (issue 15's session 11, defined before its code changed and not
# looked at until that code was final; FINE_HELD_OUT, scored twice, became development):
# the template / target combinations of ts3 not used above, from another start error
# (drawn once: each centroid offset by START_ERROR_HELD_OUT2_MM instead of START_ERROR_MM).
FINE_HELD_OUT2 = [("ts3", 28, "aor", 1),    # L4 -> T12
                  ("ts3", 27, "aor", 1),    # L5 -> T12
                  ("ts3", 32, "tpt", 22)]   # T12 -> L3
START_ERROR_HELD_OUT2_MM = np.array([-1.5, 2.0, -2.0])
FINE_NAMES = {("ts3", 26): "S1", ("ts3", 27): "L5", ("ts3", 28): "L4", ("ts3", 29): "L3",
              ("ts3", 30): "L2", ("ts3", 31): "L1", ("ts3", 32): "T12", ("ts3", 33): "T11",
              ("tpt", 22): "L3", ("aor", 1): "T12"}


def cross_scan_ct(feature: str | None = None, pairs=FINE_PAIRS, config=None,
                  name: str = "cross_scan_ct", start_error=START_ERROR_MM) -> dict:
    """Template = one scan's vertebra label surface, target = a vertebra in *another*
    person's CT at 1.5 mm voxels; default settings (``feature`` None: ``"auto"``), started
    by the given placement of :func:`_cross_case`. :data:`FINE_PAIRS` were issue 15's
    development pairs; :func:`cross_scan_ct_held_out` scores :data:`FINE_HELD_OUT`."""
    from skelmorph.formats.images import load_image

    data = fine_ct_data()
    if data is None:
        return {"case": f"{name}_{feature}", "skipped": FINE_CT_HOWTO}
    scans = {"ts3": (load_image(SHARED / "ct" / "example_ct.nii.gz"),
                     load_image(SHARED / "ct" / "example_ct_totalseg.nii.gz")),
             "tpt": _scan(data, "tptbox_ct.nii.gz", "tptbox_vert.nii.gz"),
             "aor": _scan(data, "aorta_ct.nii.gz", "aorta_T12.nii.gz")}
    rows = {}
    for a, ia, b, ib in pairs:
        key = f"{a}:{FINE_NAMES[a, ia]}->{b}:{FINE_NAMES[b, ib]}"
        rows[key] = _cross_case(*scans[a], ia, ib, 200.0, None, feature, config,
                                target=scans[b], start_error=start_error)
    return _cross_summary(f"{name}_{feature}", rows)


def cross_scan_ct_held_out(feature: str | None = None) -> dict:
    """:func:`cross_scan_ct` on the held-out pairs :data:`FINE_HELD_OUT`."""
    return cross_scan_ct(feature, FINE_HELD_OUT, name="cross_scan_ct_held_out")


def cross_scan_ct_held_out2(feature: str | None = None) -> dict:
    """:func:`cross_scan_ct` on the second held-out set :data:`FINE_HELD_OUT2`, started
    :data:`START_ERROR_HELD_OUT2_MM` off."""
    return cross_scan_ct(feature, FINE_HELD_OUT2, name="cross_scan_ct_held_out2",
                         start_error=START_ERROR_HELD_OUT2_MM)


PAPER_MS = 350  # the paper's image correspondences per iteration (hand size, 2010 C code)


def speed(n_vertices: int = 7200, shape=(512, 512, 300)) -> dict:
    """Feature preparation for a ``shape`` CT (1 mm; CT phantoms of ICL_MRI's tibia, talus,
    calcaneus embedded in air) and image correspondences per iteration at ``n_vertices``,
    beside the paper's 350 ms. Reference = the phantom itself, template = its bones.
    Features exist only in the narrow band the search reads (bricks of 8^3 voxels, counted
    in ``feature_band``); wall and CPU seconds are both reported (the machine is shared:
    CPU / cores is what an idle machine would show)."""
    from skelmorph.datasets import decimate
    from skelmorph.formats.images import Volume
    from skelmorph.segment import segment
    from skelmorph.simulate.phantom import ct_phantom

    bones = ("tibia_r", "talus_r", "calcn_r")
    ref = _subject("ICL_MRI", bones)
    template = decimate(ref, n_vertices)
    small, _ = ct_phantom(_meshes(ref), spacing=1.0, seed=1)
    big = np.full(shape, -1000, np.int16)
    n = np.minimum(small.shape, shape)
    off = (np.array(shape) - n) // 2
    big[off[0]:off[0] + n[0], off[1]:off[1] + n[1], off[2]:off[2] + n[2]] = np.rint(
        np.asarray(small.data)[:n[0], :n[1], :n[2]]).astype(np.int16)
    A = small.affine.copy()
    A[:3, 3] = small.index_to_world(-off.astype(float))
    target = Volume(big, A)
    cfg = {"schedule": {"max_iterations": 5}}
    segment(template, small, target, config={"schedule": {"max_iterations": 1}})  # compile
    t0 = time.perf_counter()
    res = segment(template, small, target, config=cfg)
    corr = [h["correspondences_ms"] for h in res.registration.history]
    kernel = _kernel_times(template, target, res)
    return {"case": "speed", "target_shape": list(shape), "n_vertices": template.n_vertices,
            "kernels (wall and CPU, same run)": kernel,
            "feature_box_shape": res.metrics["feature_box_shape"],
            "features_s (reference + target)": round(res.timings["features_s"], 2),
            "features_cpu_s": round(res.timings["features_cpu_s"], 2),
            "feature_band": res.metrics["feature_band"],
            "correspondences_ms_median": round(res.metrics["correspondences_ms_median"], 1),
            "correspondences_ms_mean": round(float(np.mean(corr)), 1),
            "correspondences_ms_max": round(float(np.max(corr)), 1),
            "iterations": len(corr),
            "paper_ms": PAPER_MS, "total_s": round(time.perf_counter() - t0, 1)}


def _kernel_times(template, target, res, repeats: int = 7) -> dict:
    """The two stages alone on the 512 x 512 x 300 target, wall and CPU seconds (CPU /
    cores is what an idle machine's wall clock would show): the band of a 10 mm search
    from the template's start (fresh features), and one image-correspondence call of the
    registration (normals, search, 20 samples) at the result, median of ``repeats``."""
    from skelmorph.correspond.image import HistogramMomentFeatures, ImageCorrespondences
    from skelmorph.geometry.mesh import vertex_normals

    opts = res.options
    n0 = vertex_normals(res.start_positions, template.faces)
    warm = HistogramMomentFeatures(target, opts["sigma0_mm"], directional=True)
    warm.prepare(res.start_positions[:50], n0[:50], 1.0)  # compile for this array layout
    feats = HistogramMomentFeatures(target, opts["sigma0_mm"], directional=True)
    c0, w0 = time.process_time(), time.perf_counter()
    feats.prepare(res.start_positions, n0, float(opts["range_start_mm"]))
    prep = {"wall_s": round(time.perf_counter() - w0, 3),
            "cpu_s": round(time.process_time() - c0, 3),
            "bricks": feats.bricks.n_computed, "of": feats.bricks.n_bricks}
    ref = feats.reference(res.start_positions, n0)
    corr = ImageCorrespondences(feats, ref, template.faces,
                                range_fn=lambda p: float(opts["range_start_mm"]))
    x = res.template.rest
    corr(x)
    walls, cpus = [], []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        corr(x)
        walls.append(1e3 * (time.perf_counter() - w0))
        cpus.append(1e3 * (time.process_time() - c0))
    return {"feature_band_10mm": prep,
            "correspondences_ms": {"wall": round(float(np.median(walls)), 1),
                                   "cpu": round(float(np.median(cpus)), 1)},
            "cores": os.cpu_count(), "load_average": list(os.getloadavg())}


CASES = {"ct_lowerlimb": ct_lowerlimb, "mri_lowerlimb": mri_lowerlimb,
         "real_ct_vertebrae": real_ct_vertebrae, "cross_vertebra_ct": cross_vertebra_ct,
         "cross_vertebra_mri": cross_vertebra_mri, "cross_scan_ct": cross_scan_ct,
         "cross_scan_ct_held_out": cross_scan_ct_held_out,
         "cross_scan_ct_held_out2": cross_scan_ct_held_out2,
         "speed": speed}


def run(cases=tuple(CASES)) -> dict:
    """Run the chosen cases; ``{case name: summary dict}``."""
    out = {}
    for name in cases:
        t0 = time.perf_counter()
        out[name] = CASES[name]()
        out[name]["wall_s"] = round(time.perf_counter() - t0, 1)
        print(json.dumps(out[name]), file=sys.stderr, flush=True)
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--cases", default=",".join(CASES))
    args = parser.parse_args()
    res = run(tuple(c for c in args.cases.split(",") if c))
    text = json.dumps(res, indent=1)
    if args.json:
        args.json.write_text(text)
    print(text)
