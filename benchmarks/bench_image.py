"""Image correspondences: feature precomputation and one search per registration iteration.

Setting: a 1 mm CT phantom of a real lower-limb bone set (ICL_MRI tibia, talus, calcaneus;
STAPLE data in ``../shared/data/lowerlimb``) and a search for 7,218 vertices (the paper's
hand template) x 20 samples along their normals, like one registration iteration
(paper, Table 1: 350 ms per iteration for image correspondences, C code, 2010).

Run: ``python benchmarks/bench_image.py [repeats]``; ``run(repeats) -> dict`` of timings.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SKELMORPH_SHARED", ROOT.parent / "shared")) / "data"
BONES = ("tibia_r", "talus_r", "calcn_r")
N_VERTICES = 7218


def _load_bones():
    import trimesh

    folder = SHARED / "lowerlimb" / "automatic_ICL_MRI_Geometries"
    meshes = [trimesh.load(folder / f"{name}.obj", process=False) for name in BONES]
    return [(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)) for m in meshes], \
        np.concatenate([m.vertex_normals for m in meshes])


def _ms(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times)), out


def run(repeats: int = 5) -> dict:
    """Median timings (ms) of phantom, feature precomputation and one search."""
    from skelmorph.correspond.image import HistogramMomentFeatures, IntensityProfileFeatures
    from skelmorph.simulate.phantom import ct_phantom

    bones, normals = _load_bones()
    result: dict = {"bones": list(BONES), "spacing_mm": 1.0, "repeats": repeats}
    t0 = time.perf_counter()
    image, _ = ct_phantom(bones, spacing=1.0)
    result["phantom_ms"] = 1e3 * (time.perf_counter() - t0)
    result["phantom_shape"] = list(image.shape)
    result["phantom_voxels"] = int(np.prod(image.shape))

    # precomputation is done once per image: time it twice at most (it is the heavy part)
    pre = max(1, min(repeats, 2))
    result["moments_fft_ms"], moments = _ms(lambda: HistogramMomentFeatures(image, 1.0), pre)
    result["moments_gaussian_ms"], _ = _ms(
        lambda: HistogramMomentFeatures(image, 1.0, method="gaussian"), pre)
    result["profiles_setup_ms"], profiles = _ms(lambda: IntensityProfileFeatures(image), pre)

    surface = np.concatenate([v for v, _ in bones])
    pick = np.random.default_rng(0).choice(len(surface), N_VERTICES, replace=False)
    surface, normals = surface[pick], normals[pick]
    sign = np.where(np.random.default_rng(1).random(N_VERTICES) < 0.5, -1.0, 1.0)
    start = surface + 3.0 * sign[:, None] * normals
    result["n_vertices"], result["n_samples"] = N_VERTICES, 20
    for name, feats in (("moments", moments), ("profiles", profiles)):
        ref = feats.reference(surface, normals)
        feats.search(start, normals, ref, range_mm=20.0)  # compile / warm up
        for range_mm in (20.0, 5.0):
            ms, m = _ms(lambda f=feats, r=ref, rr=range_mm: f.search(
                start, normals, r, range_mm=rr, n_samples=20), repeats)
            residual = np.linalg.norm(start + m.displacement - surface, axis=1)[m.valid]
            key = f"{name}_search_{int(range_mm)}mm"
            result[key + "_ms"] = ms
            result[key + "_valid"] = float(m.valid.mean())
            result[key + "_median_residual_mm"] = float(np.median(residual))
    return result


if __name__ == "__main__":
    reps = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    print(json.dumps(run(reps), indent=1))
