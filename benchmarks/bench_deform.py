"""Shape-matching step timings: ``'fast'`` (fast summation) vs ``'direct'`` vs ``'sparse'``.

Real bone meshes resampled to the paper's sizes (Table 1):

* hand: MyoHand's 29 forearm and hand bone STLs (myo-sim), decimated to ~7.2k vertices;
* rat-size: the dm_control dog's 171 bone STLs, decimated to ~35k vertices;

with Euclidean clusters sized for ~30 and ~300 members on average. Goals are each bone's
rest moved by a random rigid motion plus 0.3 mm noise. Prints the median (and best) ms
per ``ShapeMatcher.match`` call, cluster and plan build times and the share of summed
terms that fast summation saves. Run: ``python benchmarks/bench_deform.py``.
The machine is shared: timings swing ±30% or more between runs.
"""

from __future__ import annotations

import glob
import os
import sys
import time
from pathlib import Path

import numpy as np

from skelmorph.deform import ShapeMatcher, build_clusters, summation_plan

# decimate-and-join and the lumped masses are shared with tests/test_deform.py
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import join_decimated, masses_of  # noqa: E402

HAND_BONES = [
    "radius",
    "ulna",
    "scaphoid",
    "lunate",
    "triquetrum",
    "pisiform",
    "trapezium",
    "trapezoid",
    "capitate",
    "hamate",
    "1mc",
    "2mc",
    "3mc",
    "4mc",
    "5mc",
    "thumbprox",
    "thumbdist",
    "2proxph",
    "2midph",
    "2distph",
    "3proxph",
    "3midph",
    "3distph",
    "4proxph",
    "4midph",
    "4distph",
    "5proxph",
    "5midph",
    "5distph",
]


def _decimated(files: list[str], target: int, scale: float):
    """Concatenate meshes decimated to ~``target`` vertices in all: (V mm, F, labels)."""
    import trimesh

    meshes = [trimesh.load(f, force="mesh") for f in files]
    total = sum(len(m.vertices) for m in meshes)
    return join_decimated(meshes, min(1.0, target / total), scale)


def hand_mesh(target: int = 7218):
    import myo_sim

    root = os.path.join(os.path.dirname(myo_sim.__file__), "models", "meshes")
    return _decimated([os.path.join(root, f"{n}.stl") for n in HAND_BONES], target, 1000.0)


def dog_mesh(target: int = 34817):
    import dm_control

    root = os.path.join(os.path.dirname(dm_control.__file__), "suite", "dog_assets")
    files = sorted(
        f for f in glob.glob(os.path.join(root, "BONE*.stl")) if "eye" not in os.path.basename(f)
    )
    return _decimated(files, target, 1000.0)


def size_for_members(V: np.ndarray, L: np.ndarray, members: float, sample: int = 3000) -> float:
    """Cluster size (mm) whose Euclidean clusters hold ~``members`` vertices on average."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    q = rng.choice(len(V), size=min(sample, len(V)), replace=False)
    trees = {b: cKDTree(V[L == b]) for b in np.unique(L)}

    def mean_members(S: float) -> float:
        return float(np.mean([len(trees[L[i]].query_ball_point(V[i], S)) for i in q]))

    lo, hi = 1e-3, float(np.ptp(V, axis=0).max())
    for _ in range(40):
        mid = np.sqrt(lo * hi)
        if mean_members(mid) < members:
            lo = mid
        else:
            hi = mid
    return float(np.sqrt(lo * hi))


def rigid_goals(V: np.ndarray, L: np.ndarray, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = V.copy()
    for b in np.unique(L):
        sel = L == b
        w = rng.normal(size=3) * 0.1
        th = np.linalg.norm(w)
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / max(th, 1e-12)
        R = np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k
        c = V[sel].mean(0)
        g[sel] = (V[sel] - c) @ R.T + c + rng.normal(size=3)
    return g + rng.normal(scale=0.3, size=V.shape)


def _time(fn, repeats: int) -> tuple[float, float, float]:
    """Median and best wall ms, and best CPU ms (all threads; robust to a busy machine)."""
    fn()  # warm (compilation, caches)
    ts, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return 1e3 * float(np.median(ts)), 1e3 * float(np.min(ts)), 1e3 * float(np.min(cpu))


def run(repeats: int = 5, methods: tuple[str, ...] = ("fast", "direct", "sparse")) -> dict:
    """Timings per case: ``{case: {...}}`` with ms medians / minima and plan statistics."""
    results: dict = {}
    for model, maker in (("hand", hand_mesh), ("rat-size", dog_mesh)):
        V, F, L = maker()
        m = masses_of(V, F)
        g = rigid_goals(V, L)
        for members in (30, 300):
            S = size_for_members(V, L, members)
            t = time.perf_counter()
            cl = build_clusters(V, L, S)
            t_cl = time.perf_counter() - t
            t = time.perf_counter()
            plan = summation_plan(cl, V)
            t_plan = time.perf_counter() - t
            row = {
                "vertices": len(V),
                "bones": int(len(np.unique(L))),
                "size_mm": S,
                "mean_members": float(cl.counts.mean()),
                "clusters_s": t_cl,
                "plan_s": t_plan,
                "terms_saved": plan.terms_saved,
                "trees": plan.n_trees,
            }
            for meth in methods:
                sm = ShapeMatcher(V, m, cl, method=meth, plan=plan)
                med, best, cpu = _time(lambda sm=sm, g=g: sm.match(g), repeats)
                row[f"{meth}_ms"] = med
                row[f"{meth}_best_ms"] = best
                row[f"{meth}_cpu_ms"] = cpu
            results[f"{model} ~{members}"] = row
    return results


def main() -> None:
    import numba

    res = run(repeats=15)
    print(f"shape matching per match() call, numba threads = {numba.get_num_threads()}")
    print(
        f"{'case':<15}{'N':>7}{'S mm':>7}{'|ζ|':>6}{'clust s':>8}{'plan s':>7}{'saved':>6}"
        f"{'fast ms':>20}{'direct ms':>20}{'sparse ms':>20}"
    )
    for case, r in res.items():
        cells = "".join(
            f"{r[k + '_ms']:>7.1f} ({r[k + '_best_ms']:.1f}, {r[k + '_cpu_ms']:.1f})".rjust(20)
            if k + "_ms" in r
            else f"{'-':>20}"
            for k in ("fast", "direct", "sparse")
        )
        print(
            f"{case:<15}{r['vertices']:>7}{r['size_mm']:>7.2f}{r['mean_members']:>6.0f}"
            f"{r['clusters_s']:>8.2f}{r['plan_s']:>7.2f}{100 * r['terms_saved']:>5.0f}%{cells}"
        )
    print("ms: median wall (best wall, best CPU time of all threads) of 15 calls")


if __name__ == "__main__":
    main()
