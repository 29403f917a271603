"""Statistical shape model benchmark: PCA projection at the hand's size, model build time.

The paper (Table 1, C code, 2.4 GHz quad-core, 2010) reports 7 ms per PCA projection for
the hand (7,218 vertices, 27 bones). Here: the real MyoHand (29 bones) decimated to 7.2k
vertices, a cohort of 20 instances (the rest shape warped by per-bone random smooth
affine fields and three shared ones, then moved by a random rigid motion per bone), and

* ``build_ms``: :func:`skelmorph.statistics.build_shape_model` on the 20 instances
  (per-bone generalised Procrustes + PCA);
* ``project_ms`` (all 19 modes), ``project_3_modes_ms``, ``project_scale_aligned_ms``,
  ``project_scaling_model_ms``: one :func:`~skelmorph.statistics.project` of a posed,
  noisy instance (per-bone alignment, scores, clamp, rebuild, map back);
* ``project_reference_ms``: the slow per-bone loop it is tested against.

Run ``python benchmarks/bench_statistics.py`` for a table of median milliseconds; import
:func:`run` for the numbers.
"""

from __future__ import annotations

import time

import numpy as np


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up (numba compilation, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def _cohort(template, n: int, seed: int = 0) -> list[np.ndarray]:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    vb = template.vertex_bone
    centres = np.stack([template.rest[vb == b].mean(axis=0) for b in range(template.n_bones)])
    local = template.rest - centres[vb]
    shared = [rng.normal(scale=0.03, size=(template.n_bones, 3, 3)) for _ in range(3)]
    out = []
    for _ in range(n):
        A = np.eye(3) + sum(rng.normal() * s for s in shared)
        A = A + rng.normal(scale=0.005, size=(template.n_bones, 3, 3))
        shape = np.einsum("nij,nj->ni", A[vb], local)
        R = Rotation.from_rotvec(rng.normal(scale=0.3, size=(template.n_bones, 3))).as_matrix()
        t = centres + rng.uniform(-10, 10, size=(template.n_bones, 3))
        x = np.einsum("nij,nj->ni", R[vb], shape) + t[vb]
        out.append(x + rng.normal(scale=0.01, size=x.shape))
    return out


def run(repeats: int = 5, n_instances: int = 20, n_vertices: int = 7200) -> dict:
    """Median milliseconds: ``{"n_vertices", "n_bones", "n_instances", "n_modes",
    "build_ms", "project_ms", "project_3_modes_ms", "project_scale_aligned_ms",
    "project_scaling_model_ms", "project_reference_ms", "paper_project_ms"}``."""
    from skelmorph import datasets
    from skelmorph.statistics import (
        build_shape_model,
        project,
        project_reference,
        scaling_model,
    )

    template = datasets.decimate(datasets.myohand(), n_vertices)
    instances = _cohort(template, n_instances)
    model = build_shape_model(instances, template)
    scaled = build_shape_model(instances, template, scale=True)
    synthetic = scaling_model(template)
    rng = np.random.default_rng(1)
    P = instances[0] + rng.normal(scale=0.3, size=instances[0].shape)
    return {
        "n_vertices": template.n_vertices,
        "n_bones": template.n_bones,
        "n_instances": n_instances,
        "n_modes": model.n_modes,
        "build_ms": _median_ms(lambda: build_shape_model(instances, template), repeats),
        "project_ms": _median_ms(lambda: project(model, P), repeats * 20),
        "project_3_modes_ms": _median_ms(lambda: project(model, P, n_modes=3), repeats * 20),
        "project_scale_aligned_ms": _median_ms(lambda: project(scaled, P), repeats * 20),
        "project_scaling_model_ms": _median_ms(lambda: project(synthetic, P), repeats * 20),
        "project_reference_ms": _median_ms(lambda: project_reference(model, P), repeats),
        "paper_project_ms": 7.0,
    }


def _print_table(res: dict) -> None:
    print(
        f"shape model: MyoHand, {res['n_vertices']} vertices, {res['n_bones']} bones, "
        f"{res['n_instances']} instances, {res['n_modes']} modes (median ms)"
    )
    for key, value in res.items():
        if key.endswith("_ms"):
            print(f"  {key[:-3]:<28s} {value:9.3f}")


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    _print_table(run(repeats=a.repeats))
