"""Frame update (method.md section 4): frames follow their bone's deformation.

The paper moves each frame by the bone's optimal rigid transform. When a bone also
changes size (subjects differ by ~15 %), a rigid fit misplaces frames far from the
bone's centroid (a hip centre 200 mm from the femur's centroid moves ~30 mm wrong).
skelmorph therefore fits, per frame, a **local similarity** ``x -> s R x + t`` to the
bone's vertices, weighted by lumped mass times a Gaussian of the distance to the frame
origin (``sigma = locality * bone diagonal``): the origin goes to ``s R o + t``, the axes
rotate by ``R``. ``locality = inf`` gives the paper's rigid update (without scale).
A pure similarity of the bone is reproduced exactly either way.
"""

from __future__ import annotations

import numpy as np

from .geometry.rigid import kabsch


def carry_frames(template, new_rest: np.ndarray, *, locality: float = 0.35) -> dict:
    """New frame matrices (name -> 4x4) for ``template``'s frames after ``rest -> new_rest``."""
    masses = template.vertex_masses()
    out = {}
    for b, bone in enumerate(template.bone_names):
        frames = template.frames_of(bone)
        if not frames:
            continue
        vid = template.vertex_bone == b
        src, dst, m = template.rest[vid], new_rest[vid], masses[vid]
        diag = float(np.linalg.norm(np.ptp(src, axis=0)))
        for f in frames:
            if np.isfinite(locality) and diag > 0:
                d2 = ((src - f.origin) ** 2).sum(axis=1)
                w = m * np.exp(-0.5 * d2 / (locality * diag) ** 2)
                if w.sum() <= 1e-12 * m.sum():
                    w = m
                S = kabsch(src, dst, w, scale=True)
            else:
                S = kabsch(src, dst, m)
            s = np.cbrt(np.linalg.det(S[:3, :3]))
            M = np.eye(4)
            M[:3, :3] = (S[:3, :3] / s) @ f.rotation
            M[:3, 3] = S[:3, :3] @ f.origin + S[:3, 3]
            out[f.name] = M
    return out
