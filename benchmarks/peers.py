"""Peers measured beside skelmorph on the same inputs, from the same start.

Each peer takes ``(template, target_vertices, target_faces, start)`` where ``start`` is
the 4x4 whole-skeleton similarity transform found by skelmorph's automatic initial
alignment (the same for every method, as in ../shared/design/landscape.md), and
returns registered template positions (N, 3) in mm.

* ``rigid_icp_skeleton`` — trimesh.registration.icp on the whole skeleton, with scale;
* ``rigid_icp_per_bone`` — the same start, then trimesh ICP of each bone on its own;
* ``nricp`` — trimesh.registration.nricp_amberg on the whole skeleton (one mesh), with
  degenerate faces removed first (it crashes on them) and a tuned step schedule.
"""

from __future__ import annotations

import numpy as np
import trimesh
from trimesh.registration import icp, nricp_amberg

from skelmorph.geometry.rigid import apply


def rigid_icp_skeleton(template, tv, tf, start, iterations=40):
    x = apply(start, template.rest)
    T, _, _ = icp(x, tv, max_iterations=iterations, reflection=False, scale=True)
    return apply(T, x)


def rigid_icp_per_bone(template, tv, tf, start, iterations=40):
    x = rigid_icp_skeleton(template, tv, tf, start, iterations)
    out = x.copy()
    for b in range(template.n_bones):
        vid = template.vertex_bone == b
        T, _, _ = icp(x[vid], tv, max_iterations=iterations, reflection=False, scale=False)
        out[vid] = apply(T, x[vid])
    return out


def nricp(template, tv, tf, start):
    x = rigid_icp_skeleton(template, tv, tf, start)
    area = template.face_areas(x)
    faces = template.faces[area > 1e-9]
    src = trimesh.Trimesh(x, faces, process=False)
    tgt = trimesh.Trimesh(tv, tf, process=False)
    diag = float(np.linalg.norm(np.ptp(tv, axis=0)))
    steps = [[0.02, 0, 0.5, 10], [0.007, 0, 0.5, 10], [0.002, 0, 0.0, 10]]
    try:
        out = nricp_amberg(src, tgt, steps=steps, distance_threshold=0.05 * diag)
    except Exception as exc:  # noqa: BLE001 - a peer failing is a result, not a crash
        print(f"  nricp failed: {exc}")
        return x
    return np.asarray(out)


PEERS = {
    "rigid ICP + scale (skeleton)": rigid_icp_skeleton,
    "per-bone rigid ICP": rigid_icp_per_bone,
    "trimesh nricp_amberg": nricp,
}
