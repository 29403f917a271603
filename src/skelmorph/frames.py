"""Frame update (method.md section 4): frames follow their bone's deformation.

The paper moves each frame by the bone's optimal rigid transform. When a bone also
changes size (subjects differ by ~15 %), a rigid fit misplaces frames far from the
bone's centroid (a hip centre 200 mm from the femur's centroid moves ~30 mm wrong).
skelmorph therefore fits, per frame, a **local similarity** ``x -> s R x + t`` to the
bone's vertices, weighted by lumped mass times a Gaussian of the distance to the frame
origin (``sigma = locality * bone diagonal``): the origin goes to ``s R o + t``, the axes
rotate by ``R``. ``locality = inf`` gives the paper's rigid update (without scale).

With ``joints_together=True`` the two frames of a joint that coincide at rest (MJCF
joints, welds) are carried **together** by one local fit to the vertices of both bones,
so a change of *shape* alone does not open the joint (a shift or rotation the joint
limits would then undo). Use it for a pure change of shape (the synthetic subjects'
morphology); not when bones also moved relative to each other (a registration), where
each frame must follow its own bone. A pure similarity is reproduced exactly either way.
"""

from __future__ import annotations

import numpy as np

from .geometry.rigid import kabsch


def _local_fit(src, dst, m, origin, sigma):
    if np.isfinite(sigma) and sigma > 0:
        d2 = ((src - origin) ** 2).sum(axis=1)
        w = m * np.exp(-0.5 * d2 / sigma**2)
        if w.sum() > 1e-12 * m.sum():
            return kabsch(src, dst, w, scale=True)
        return kabsch(src, dst, m, scale=True)
    return kabsch(src, dst, m)


def _moved(S: np.ndarray, frame: np.ndarray) -> np.ndarray:
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    M = np.eye(4)
    M[:3, :3] = (S[:3, :3] / s) @ frame[:3, :3]
    M[:3, 3] = S[:3, :3] @ frame[:3, 3] + S[:3, 3]
    return M


def carry_frames(template, new_rest: np.ndarray, *, locality: float = 0.35,
                 joints_together: bool = False) -> dict:
    """New frame matrices (name -> 4x4) for ``template``'s frames after ``rest -> new_rest``."""
    masses = template.vertex_masses()
    vb = template.vertex_bone
    index = {n: b for b, n in enumerate(template.bone_names)}
    diag = np.zeros(template.n_bones)
    for b in range(template.n_bones):
        p = template.rest[vb == b]
        diag[b] = np.linalg.norm(np.ptp(p, axis=0)) if len(p) else 0.0
    out: dict[str, np.ndarray] = {}
    for j in template.joints if joints_together else ():
        fp, fc = template.frames[j.parent_frame], template.frames[j.child_frame]
        if j.parent_frame in out or j.child_frame in out:
            continue
        if not np.allclose(fp.matrix, fc.matrix, atol=1e-9):
            continue
        bones = [index[j.parent], index[j.child]]
        sel = np.isin(vb, bones)
        sigma = locality * diag[bones].min()
        S = _local_fit(template.rest[sel], new_rest[sel], masses[sel], fp.origin, sigma)
        out[j.parent_frame] = out[j.child_frame] = _moved(S, fp.matrix)
    for b, bone in enumerate(template.bone_names):
        frames = [f for f in template.frames_of(bone) if f.name not in out]
        if not frames:
            continue
        sel = vb == b
        src, dst, m = template.rest[sel], new_rest[sel], masses[sel]
        for f in frames:
            out[f.name] = _moved(_local_fit(src, dst, m, f.origin, locality * diag[b]),
                                 f.matrix)
    return {name: M.copy() for name, M in out.items()}
