"""Closest-point benchmark: skelmorph's TriangleBVH vs trimesh.proximity and cKDTree.

Three cases from ``shared/design/landscape.md`` ("Building blocks"), on real skeletons placed
by their compiled MuJoCo models (MyoHand from ``myo_sim``, the dog from ``dm_control`` as the
rat-size case), merged and decimated to size:

* hand forward:  7.2k template points -> target of ~20k vertices / ~40k faces
* rat forward:   34.5k template points -> ~100k faces
* hand backward: 20k target points -> template of ~14.4k faces that deforms every
  iteration (refit, then query)

The template points are the template's own vertices after a small rotation, scaling and
smooth bend plus noise (as during registration: near the surface, not on it). Hints are
the previous answer's faces for slightly moved points (registration iteration coherence).

Run ``python benchmarks/bench_closest.py`` for a table of median milliseconds; import
:func:`run` for the numbers. Wall-clock medians: on a shared 2-core machine the parallel
numbers suffer most from other load, so ``bvh_1thread`` is printed too.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

HAND_BONES = [
    "1mc", "2mc", "3mc", "4mc", "5mc", "2proxph", "3proxph", "4proxph", "5proxph",
    "2midph", "3midph", "4midph", "5midph", "2distph", "3distph", "4distph", "5distph",
    "thumbprox", "thumbdist", "capitate", "hamate", "lunate", "pisiform", "scaphoid",
    "trapezium", "trapezoid", "triquetrum",
]  # fmt: skip


def _placed_meshes(model, keep) -> tuple[np.ndarray, np.ndarray]:
    """World-placed mesh geoms of a compiled MuJoCo model (metres -> mm), merged.

    ``keep(mesh_name) -> bool`` selects the meshes.
    """
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    verts, faces, off = [], [], 0
    for g in range(model.ngeom):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mid = model.geom_dataid[g]
        if not keep(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_MESH, mid)):
            continue
        va, vn = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        fa, fn = model.mesh_faceadr[mid], model.mesh_facenum[mid]
        local = model.mesh_vert[va : va + vn].astype(np.float64)
        R = data.geom_xmat[g].reshape(3, 3)
        verts.append(1000.0 * (local @ R.T + data.geom_xpos[g]))
        faces.append(model.mesh_face[fa : fa + fn].astype(np.int64) + off)
        off += vn
    return np.concatenate(verts), np.concatenate(faces)


def hand_bones() -> tuple[np.ndarray, np.ndarray]:
    """MyoHand's 27 carpal, metacarpal and phalanx bones, placed, in mm (~120k faces)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # MjSpec prefix / no-display notices
        from myo_sim.build.compose import build_spec

        model = build_spec("myohand_r").compile()
    return _placed_meshes(model, lambda name: name.removesuffix("_r") in HAND_BONES)


def dog_skeleton() -> tuple[np.ndarray, np.ndarray]:
    """dm_control's dog: 160 placed bones (no eyes), in mm (~300k faces)."""
    import importlib.util
    import warnings

    import mujoco

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no-display notices
        spec = importlib.util.find_spec("dm_control.suite")
    if spec is None or spec.origin is None:
        raise RuntimeError("dm_control is not installed: pip install dm-control")
    xml = Path(spec.origin).parent / "dog.xml"
    model = mujoco.MjModel.from_xml_path(str(xml))
    return _placed_meshes(model, lambda name: not name.startswith("eye_"))


def _resize(vertices, faces, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Decimate (fast_simplification) or subdivide (trimesh) to about ``n_faces``."""
    import fast_simplification
    import trimesh

    v, f = vertices, faces
    while len(f) < n_faces:
        v, f = trimesh.remesh.subdivide(v, f)
    if len(f) > n_faces:
        v, f = fast_simplification.simplify(v, f, target_count=n_faces)
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


def _perturb(points: np.ndarray, amount: float, seed: int) -> np.ndarray:
    """A registration-like misfit: small rotation, 3% scale, smooth bend, noise (mm)."""
    rng = np.random.default_rng(seed)
    c = points.mean(0)
    ang = np.radians(3.0)
    R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    p = (points - c) @ R.T * 1.03 + c
    size = np.ptp(points, axis=0).max()
    p = p + amount * np.sin(2 * np.pi * points[:, [1, 2, 0]] / size)
    return p + rng.normal(scale=0.2 * amount, size=p.shape)


def make_cases(seed: int = 0) -> dict:
    """Build the three benchmark cases (vertices, faces, points): MyoHand and the dog."""
    hand_v, hand_f = hand_bones()
    body_v, body_f = dog_skeleton()
    hand_target = _resize(hand_v, hand_f, 40_000)
    hand_template = _resize(hand_v, hand_f, 14_400)
    rat_target = _resize(body_v, body_f, 100_000)
    rat_template = _resize(body_v, body_f, 69_000)
    return {
        "hand_forward": dict(
            vertices=hand_target[0], faces=hand_target[1],
            points=_perturb(hand_template[0], 0.5, seed), deforming=False,
        ),
        "rat_forward": dict(
            vertices=rat_target[0], faces=rat_target[1],
            points=_perturb(rat_template[0], 2.0, seed), deforming=False,
        ),
        "hand_backward": dict(
            vertices=hand_template[0], faces=hand_template[1],
            points=hand_target[0], deforming=True,
        ),
    }  # fmt: skip


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def _bench_case(c: dict, repeats: int, slow_repeats: int, with_trimesh: bool) -> dict:
    import numba
    from scipy.spatial import cKDTree

    from skelmorph.geometry.closest import TriangleBVH

    V, F, P = c["vertices"], c["faces"], c["points"]
    rng = np.random.default_rng(1)
    P_next = P + rng.normal(scale=0.05, size=P.shape)  # the next iteration's points
    res: dict = {"n_points": len(P), "n_faces": len(F), "n_vertices": len(V)}
    res["bvh_build"] = _median_ms(lambda: TriangleBVH(V, F), repeats)
    bvh = TriangleBVH(V, F)
    deforming = c["deforming"]
    V_q = V
    if deforming:
        size = np.ptp(V, axis=0).max()
        V_q = V + 0.5 * np.sin(2 * np.pi * V[:, [2, 0, 1]] / size)
        res["bvh_refit"] = _median_ms(lambda: bvh.refit(V_q), repeats)
        bvh.refit(V)
    hints = bvh.query(P).face  # last iteration's answer

    def q_plain():
        if deforming:
            bvh.refit(V_q)
        return bvh.query(P_next)

    def q_hint():
        if deforming:
            bvh.refit(V_q)
        return bvh.query(P_next, hint_faces=hints)

    res["bvh"] = _median_ms(q_plain, repeats)
    res["bvh_hint"] = _median_ms(q_hint, repeats)
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        res["bvh_1thread"] = _median_ms(q_plain, repeats)
    finally:
        numba.set_num_threads(threads)
    res["threads"] = threads
    if deforming:
        res["ckdtree_vertices"] = _median_ms(lambda: cKDTree(V_q).query(P_next), repeats)
    else:
        tree = cKDTree(V_q)
        res["ckdtree_vertices"] = _median_ms(lambda: tree.query(P_next), repeats)
    if with_trimesh:
        import trimesh

        mesh = trimesh.Trimesh(V_q, F, process=False)
        if not deforming:
            trimesh.proximity.closest_point(mesh, P_next[:10])  # builds the rtree once

        def tm():
            m = trimesh.Trimesh(V_q, F, process=False) if deforming else mesh
            return trimesh.proximity.closest_point(m, P_next)

        res["trimesh"] = _median_ms(tm, slow_repeats)
    return res


def run(repeats: int = 5, slow_repeats: int = 2, with_trimesh: bool = True) -> dict:
    """Median milliseconds per method and case (wall clock, numba's default threads).

    Returns ``{case: {"n_points", "n_faces", "n_vertices", method: ms, ...}}`` with methods
    ``bvh_build``, ``bvh_refit`` (deforming case), ``bvh`` (query; for the deforming case
    refit + query), ``bvh_hint`` (same with last iteration's faces as hints), ``bvh_1thread``
    (``bvh`` on one numba thread; ``threads`` says how many the others used),
    ``ckdtree_vertices`` (inexact; the deforming case includes the rebuild) and ``trimesh``
    (rtree; rebuilt for the deforming case), the last timed ``slow_repeats`` times.
    """
    from skelmorph.geometry.closest import TriangleBVH

    cases = make_cases()
    # warm the numba caches / compilation outside the timings
    c0 = cases["hand_backward"]
    TriangleBVH(c0["vertices"], c0["faces"]).query(
        c0["points"][:10], hint_faces=np.zeros(10, dtype=np.int64)
    )
    return {name: _bench_case(c, repeats, slow_repeats, with_trimesh) for name, c in cases.items()}


def _print_table(results: dict) -> None:
    cols = ["bvh_build", "bvh_refit", "bvh", "bvh_hint", "bvh_1thread", "ckdtree_vertices"]
    cols.append("trimesh")
    print(f"{'case':14s} {'points':>7s} {'faces':>7s} " + " ".join(f"{c:>16s}" for c in cols))
    for name, r in results.items():
        vals = " ".join(f"{r[c]:16.2f}" if c in r else f"{'-':>16s}" for c in cols)
        print(f"{name:14s} {r['n_points']:7d} {r['n_faces']:7d} {vals}")
    print("median ms; 'bvh' for hand_backward includes the refit; cKDTree is to vertices only")


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-trimesh", action="store_true")
    a = ap.parse_args()
    _print_table(run(repeats=a.repeats, with_trimesh=not a.no_trimesh))
