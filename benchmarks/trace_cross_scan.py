"""Trace of the cross-scan 1.5 mm CT error (issue 15): per pair, what the truth and the
scoring contribute, what a perfect registration could reach, what the image pipeline loses.

Per pair of ``bench_segment.FINE_PAIRS`` (or ``--pairs i,j``), all distances are symmetric
mean surface distances (mm, evaluation.md):

* ``hu_template`` / ``hu_truth``: the median intensity (HU) at each label surface in its
  own scan (a 3 mm scan's partial volume lowers it);
* ``edge_offset_*``: where each scan's label surface sits against its own image's bone
  edge: median over vertices of the offset (mm, + outward) of the steepest intensity
  descent along the outward normal within +-4 mm (two scans with different label
  conventions differ here);
* ``truth_cut_share``: the share of the truth surface on the crop's cut face (within one
  voxel of the image box where the label touches it);
* ``oracle_similarity``: the template's surface similarity-ICP'd onto the truth surface from
  the benchmark's start; ``oracle_register``: skelmorph's surface ``register`` onto the truth
  surface from that start (the best the non-rigid model reaches with perfect target points);
* ``image``: ``segment`` with default settings (the benchmark's row; ``--feature`` to
  force one) and ``calls``: at every image-correspondence call the goals' mean distance
  to the truth surface, from the current positions and from the oracle's
  (``oracle_goal``: what the features say where the answer is known), what the gate and
  the leash keep (``kept``, ``kept_goal``), and ``levels``: the same per level
  (:func:`per_level`: is the error the goals, the search or the deformation's), and
  ``one_sided`` (:func:`one_sided`: is it a template part beyond the truth or a truth part
  not reached).

Run ``python benchmarks/trace_cross_scan.py [--json OUT] [--pairs 0,3] [--no-image]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_segment as bs  # noqa: E402


def edge_offset(image, verts: np.ndarray, faces: np.ndarray, reach_mm: float = 4.0,
                step_mm: float = 0.25) -> float:
    """Median (mm, + outward) of the steepest intensity descent along each vertex's
    outward normal, within ``reach_mm``: where the label surface sits against the edge."""
    from scipy import ndimage

    from skelmorph.geometry.mesh import vertex_normals

    n = vertex_normals(verts, faces)
    t = np.arange(-reach_mm, reach_mm + 1e-9, step_mm)
    pts = verts[:, None, :] + t[None, :, None] * n[:, None, :]
    idx = image.world_to_index(pts.reshape(-1, 3)).T
    vals = ndimage.map_coordinates(np.asarray(image.data, np.float32), idx, order=1,
                                   mode="nearest").reshape(len(verts), len(t))
    grad = np.gradient(vals, step_mm, axis=1)
    return float(np.median(t[np.argmin(grad, axis=1)]))


def cut_face_share(labels, label_id: int, verts: np.ndarray) -> tuple[float, np.ndarray]:
    """(share, mask) of ``verts`` within one voxel of a face of the image box that the
    label touches (its crop's cut face)."""
    data = np.asarray(labels.data) == label_id
    idx = labels.world_to_index(verts)
    near = np.zeros(len(verts), bool)
    for ax in range(3):
        lo = np.take(data, 0, axis=ax).any()
        hi = np.take(data, data.shape[ax] - 1, axis=ax).any()
        if lo:
            near |= idx[:, ax] < 1.0
        if hi:
            near |= idx[:, ax] > data.shape[ax] - 2.0
    return float(near.mean()), near


def per_level(calls: list[dict]) -> list[dict]:
    """Per level of the schedule: iterations, search half-range, the distance to the truth
    at its first and last call (``at_x``), and the means over its calls of the goals'
    distance to the truth (``goal``: all found; ``kept_goal``: what the gate and leash
    keep), of the shares found / kept, and of the goals at the oracle (``oracle_goal``)."""
    out = []
    for level in sorted({c["level"] for c in calls if c.get("level") is not None}):
        rows = [c for c in calls if c.get("level") == level]
        mean = {k: round(float(np.mean([r[k] for r in rows if k in r])), 3)
                for k in ("goal", "kept_goal", "valid", "kept", "oracle_goal")}
        out.append({"level": level, "iterations": len(rows), "range_mm": rows[0]["range_mm"],
                    "at_x_first": rows[0]["at_x"], "at_x_last": rows[-1]["at_x"], **mean})
    return out


def one_sided(x: np.ndarray, faces: np.ndarray, tv: np.ndarray, tf: np.ndarray,
              far_mm: float = 4.0) -> dict:
    """Each side of the symmetric distance (mm, over vertices): ``result_to_truth`` (a
    template part beyond the truth: a longer process) and ``truth_to_result`` (a truth part
    the result does not reach), with the shares farther than ``far_mm``."""
    from skelmorph.geometry.closest import TriangleBVH

    a = TriangleBVH(tv, tf).query(x).distance
    b = TriangleBVH(x, faces).query(tv).distance
    return {"result_to_truth": round(float(a.mean()), 3),
            "result_far_share": round(float(np.mean(a > far_mm)), 3),
            "truth_to_result": round(float(b.mean()), 3),
            "truth_far_share": round(float(np.mean(b > far_mm)), 3)}


def trace_pair(scans: dict, a: str, ia: int, b: str, ib: int, image: bool = True,
               feature: str | None = None) -> dict:
    from skelmorph.formats.images import labels_to_meshes
    from skelmorph.geometry.closest import TriangleBVH
    from skelmorph.geometry.rigid import apply
    from skelmorph.metrics import symmetric_surface_distance
    from skelmorph.registration import register
    from skelmorph.registration.align import similarity_icp

    img_a, lab_a = scans[a]
    img_b, lab_b = scans[b]
    template = bs._label_template(lab_a, ia)
    tv, tf = labels_to_meshes(lab_b, {ib: "vertebra"})["vertebra"]
    av, af = labels_to_meshes(lab_a, {ia: "vertebra"})["vertebra"]

    def ssd(v, f, v2=tv, f2=tf):
        return round(symmetric_surface_distance(v, f, v2, f2)["mean"], 3)

    out: dict = {"voxels_mm": [float(img_a.spacing.max()), float(img_b.spacing.max())]}
    out["hu_template"] = round(float(np.median(img_a.sample(av))), 0)
    out["hu_truth"] = round(float(np.median(img_b.sample(tv))), 0)
    out["edge_offset_template_mm"] = round(edge_offset(img_a, av, af), 2)
    out["edge_offset_truth_mm"] = round(edge_offset(img_b, tv, tf), 2)
    share, _ = cut_face_share(lab_b, ib, tv)
    out["truth_cut_share"] = round(share, 3)

    T0 = np.eye(4)
    T0[:3, 3] = (tv.mean(0) - template.rest.mean(0)) + bs.START_ERROR_MM
    out["start"] = ssd(apply(T0, template.rest), template.faces)
    bvh = TriangleBVH(tv, tf)
    for name, scale in (("oracle_rigid", False), ("oracle_similarity", True)):
        al = similarity_icp(template.rest, template.faces, bvh, tv, T0, iterations=60,
                            scale=scale)
        out[name] = ssd(apply(al.matrix, template.rest), template.faces)
    reg = register(template, (tv, tf), None, initial_transform=T0)
    out["oracle_register"] = ssd(reg.template.rest, template.faces)
    if image:
        from skelmorph.correspond.image import ImageCorrespondences
        from skelmorph.segment import RobustCorrespondences, segment

        calls: list[dict] = []
        plain = ImageCorrespondences.__call__
        gated = RobustCorrespondences.__call__

        def recorded_gate(self, positions, progress=0.0):
            """What the gate and the leash keep of the last call's goals."""
            m = gated(self, positions, progress)
            calls[-1]["kept"] = round(float(m.valid.mean()), 3)
            calls[-1]["kept_goal"] = round(float(bvh.query(
                positions[m.valid] + m.displacement[m.valid]).distance.mean()), 3)
            return m

        def recorded(self, positions, progress=0.0):
            """The search's goals, scored against the truth surface, here and at the
            oracle's positions (the truth known: a diagnosis, never the method)."""
            m = plain(self, positions, progress)
            o = plain(self, reg.template.rest, progress)
            row = {"progress": round(float(progress), 3),
                   "level": (self.range_fn.level(progress) if self.range_fn is not None
                             else None),
                   "range_mm": round(self.range_at(progress), 2),
                   "at_x": round(float(bvh.query(positions).distance.mean()), 3),
                   "valid": round(float(m.valid.mean()), 3),
                   "goal": round(float(bvh.query(positions[m.valid]
                                                 + m.displacement[m.valid]).distance.mean()), 3),
                   "oracle_valid": round(float(o.valid.mean()), 3),
                   "oracle_goal": round(float(bvh.query(reg.template.rest[o.valid]
                                                        + o.displacement[o.valid])
                                              .distance.mean()), 3)}
            calls.append(row)
            return m

        ImageCorrespondences.__call__ = recorded
        RobustCorrespondences.__call__ = recorded_gate
        try:
            res = segment(template, img_a, img_b, initial_transform=T0, feature=feature,
                          ground_truth=lab_b, truth_ids={ib: "vertebra"})
        finally:
            ImageCorrespondences.__call__ = plain
            RobustCorrespondences.__call__ = gated
        out["calls"] = calls
        out["levels"] = per_level(calls)
        out["image"] = round(float(res.metrics["mean_distance"]), 3)
        out["one_sided"] = one_sided(res.template.rest, template.faces, tv, tf)
        out["image_verdict"] = res.metrics["verdict"]
        out["image_feature"] = res.metrics["feature"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--pairs", default="")
    parser.add_argument("--no-image", action="store_true")
    parser.add_argument("--feature", default=None, help="segment's feature (default: auto)")
    args = parser.parse_args()
    from skelmorph.formats.images import load_image

    data = bs.fine_ct_data()
    if data is None:
        sys.exit(bs.FINE_CT_HOWTO)
    scans = {"ts3": (load_image(bs.SHARED / "ct" / "example_ct.nii.gz"),
                     load_image(bs.SHARED / "ct" / "example_ct_totalseg.nii.gz")),
             "tpt": bs._scan(data, "tptbox_ct.nii.gz", "tptbox_vert.nii.gz"),
             "aor": bs._scan(data, "aorta_ct.nii.gz", "aorta_T12.nii.gz")}
    pick = [int(i) for i in args.pairs.split(",") if i] or range(len(bs.FINE_PAIRS))
    rows = {}
    for i in pick:
        a, ia, b, ib = bs.FINE_PAIRS[i]
        key = f"{a}:{bs.FINE_NAMES[a, ia]}->{b}:{bs.FINE_NAMES[b, ib]}"
        rows[key] = trace_pair(scans, a, ia, b, ib, image=not args.no_image,
                               feature=args.feature)
        brief = {k: v for k, v in rows[key].items() if k != "calls"}
        print(key, json.dumps(brief), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
