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
each frame must follow its own bone — or use :func:`carry_frames_posed`, which un-poses
the bones first. A pure similarity is reproduced exactly either way.

:func:`carry_frames` fits all frames at once: every (fit, vertex) pair is one row, the
weighted moments of all fits come from ``np.bincount`` over the rows, and the rotations
from one batched SVD of the (K, 3, 3) cross-covariances (:func:`carry_frames_reference` is the
per-frame loop it is tested against).

:func:`with_positions` is the template with new positions and its frames carried (the
one place every caller gets a reshaped template from).
"""

from __future__ import annotations

import numpy as np

from .geometry.rigid import (
    affine_fit,
    affine_gauge,
    apply,
    apply_per_label,
    group_poses_and_affine,
    invert,
    kabsch,
    per_label_kabsch,
)
from .model import Template

#: Default width of the local fit that carries a frame: a fraction of its bone's
#: bounding-box diagonal (``[schedule] frame_locality`` of the registration; ``inf``: one
#: rigid fit of the whole bone, the paper's update).
FRAME_LOCALITY = 0.35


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


def carry_frames_posed(template, new_positions: np.ndarray, groups: np.ndarray, *,
                       locality: float = FRAME_LOCALITY, iterations: int = 100, tol: float = 1e-9,
                       masses: np.ndarray | None = None) -> dict:
    """New frame matrices (name -> 4x4) for ``new_positions`` that are ``template`` both
    reshaped *and posed* (a registration's result).

    Model: ``new = P_g (A rest + shape)`` per group ``g`` of rigidly joined bones
    (``groups``: (B,) group label per bone, :func:`skelmorph.skeleton.rigid_groups`), ``A``
    one affine of the whole skeleton. Alternating least squares until ``A`` changes by
    less than ``tol`` (or ``iterations``): ``P_g = Kabsch(A rest -> new)`` over each group,
    ``A = affine fit(rest -> P^-1 new)``; each step from per-group moments of
    ``[rest, 1]`` and ``new`` gathered once (O(groups) per step;
    ``carry_frames_posed_reference`` is the direct version;
    :func:`skelmorph.geometry.rigid.group_poses_and_affine`). The un-posed shape
    ``u = P^-1 new`` carries the frames with ``joints_together`` (:func:`carry_frames`: a
    joint's two frames by one fit across its two bones), then every frame follows its
    bone's ``P``. So the joint states are the pose alone: a joint between bones of one
    group stays at rest, and from exact positions of a subject whose shape change has no
    rigid part per bone, the true joint rotations come back.
    """
    masses = template.vertex_masses() if masses is None else np.asarray(masses, dtype=float)
    rest = np.asarray(template.rest, dtype=float)
    new = np.asarray(new_positions, dtype=float)
    groups = np.asarray(groups, dtype=np.int64)
    label = groups[np.asarray(template.vertex_bone, dtype=np.int64)]
    P, _ = group_poses_and_affine(rest, new, masses, label,
                                  int(groups.max()) + 1 if len(groups) else 0,
                                  iterations=iterations, tol=tol)
    return _reposed_frames(template, new, P, groups, label, locality, masses)


def _reposed_frames(template, new, P, groups, label, locality, masses) -> dict:
    unposed = apply_per_label(invert(P), label, new)
    out = carry_frames(template, unposed, locality=locality, joints_together=True,
                       masses=masses)
    index = {n: b for b, n in enumerate(template.bone_names)}
    return {name: P[groups[index[template.frames[name].bone]]] @ M for name, M in out.items()}


def carry_frames_posed_reference(template, new_positions, groups, *, locality=FRAME_LOCALITY,
                                  iterations=100, tol=1e-9) -> dict:
    """Slow, obviously correct reference of :func:`carry_frames_posed`: each step on all
    vertices (per-group Kabsch of ``A rest -> new``, affine fit of ``rest -> P^-1 new``)."""
    masses = template.vertex_masses()
    rest = np.asarray(template.rest, dtype=float)
    new = np.asarray(new_positions, dtype=float)
    groups = np.asarray(groups, dtype=np.int64)
    label = groups[template.vertex_bone]
    n = int(groups.max()) + 1
    centroid = (masses[:, None] * rest).sum(axis=0) / masses.sum()
    A = np.eye(4)
    for _ in range(max(int(iterations), 1)):
        P = per_label_kabsch(apply(A, rest), new, masses, label, n)
        A_new = affine_fit(rest, apply_per_label(invert(P), label, new), masses)
        if np.linalg.det(A_new[:3, :3]) <= 0:
            break
        A_new = np.vstack([affine_gauge(A_new[:3], centroid), [0.0, 0.0, 0.0, 1.0]])
        step = np.abs(A_new - A).max()
        A = A_new
        if step <= tol:
            break
    P = per_label_kabsch(apply(A, rest), new, masses, label, n)
    return _reposed_frames(template, new, P, groups, label, locality, masses)


def carry_frames_reference(template, new_rest: np.ndarray, *, locality: float = FRAME_LOCALITY,
                            joints_together: bool = False) -> dict:
    """Slow, obviously correct reference of :func:`carry_frames`: one weighted Kabsch
    (:func:`skelmorph.geometry.rigid.kabsch`) per frame, in a Python loop."""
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


def _concat_ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """``concatenate([arange(s, s + n) for s, n in zip(starts, lengths)])``, vectorised."""
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.cumsum(lengths) - lengths
    return np.repeat(starts - offsets, lengths) + np.arange(total)


def _batched_fits(src, dst, m, fit_of, n_fits, origin, sigma):
    """(K, 3, 3) linear parts ``s R`` and (K, 3) translations of all fits at once.

    Row ``p`` pairs vertex positions ``src[p] -> dst[p]`` (mass ``m[p]``) with fit
    ``fit_of[p]``. Fit ``k`` with ``sigma[k]`` finite and > 0 is a similarity weighted by
    ``m exp(-|src - origin_k|^2 / (2 sigma_k^2))`` (by ``m`` alone when those weights all
    vanish); otherwise a rigid fit weighted by ``m``. Per fit: ``W = sum w``, centroids
    ``s̄, d̄``, ``H = sum w (dst - d̄)(src - s̄)^T = U S V^T``, ``D = diag(1, 1, sign det(U
    V^T))``, ``R = U D V^T``, ``s = tr(S D) / sum w |src - s̄|^2``, ``t = d̄ - s R s̄``
    (:func:`skelmorph.geometry.rigid.kabsch`'s formulas). ``W <= 0``: the identity.
    """
    local = np.isfinite(sigma) & (sigma > 0)
    w = m.copy()
    rows_local = local[fit_of]
    if rows_local.any():
        sig = sigma[fit_of[rows_local]]
        d2 = ((src[rows_local] - origin[fit_of[rows_local]]) ** 2).sum(axis=1)
        w[rows_local] = m[rows_local] * np.exp(-0.5 * d2 / sig**2)
        wsum = np.bincount(fit_of, weights=w, minlength=n_fits)
        msum = np.bincount(fit_of, weights=m, minlength=n_fits)
        fallback = local & ~(wsum > 1e-12 * msum)
        back = fallback[fit_of]
        w[back] = m[back]
    W = np.bincount(fit_of, weights=w, minlength=n_fits)
    ok = W > 0
    safe = np.where(ok, W, 1.0)
    cs = np.stack([np.bincount(fit_of, weights=w * src[:, k], minlength=n_fits)
                   for k in range(3)], axis=1) / safe[:, None]
    cd = np.stack([np.bincount(fit_of, weights=w * dst[:, k], minlength=n_fits)
                   for k in range(3)], axis=1) / safe[:, None]
    a = src - cs[fit_of]
    b = dst - cd[fit_of]
    H = np.empty((n_fits, 3, 3))
    for i in range(3):
        wb = w * b[:, i]
        for j in range(3):
            H[:, i, j] = np.bincount(fit_of, weights=wb * a[:, j], minlength=n_fits)
    var = np.bincount(fit_of, weights=w * (a * a).sum(axis=1), minlength=n_fits)
    H[~ok] = np.eye(3)
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    D = np.ones((n_fits, 3))
    D[:, 2] = d
    R = (U * D[:, None, :]) @ Vt
    scale = np.ones(n_fits)
    use = local & (var > 0)
    scale[use] = (S[use] * D[use]).sum(axis=1) / var[use]
    A = scale[:, None, None] * R
    t = cd - np.einsum("kij,kj->ki", A, cs)
    A[~ok] = np.eye(3)
    t[~ok] = 0.0
    return A, t


def carry_frames(template, new_rest: np.ndarray, *, locality: float = FRAME_LOCALITY,
                 joints_together: bool = False, masses: np.ndarray | None = None) -> dict:
    """New frame matrices (name -> 4x4) for ``template``'s frames after ``rest -> new_rest``.

    Each frame (or, with ``joints_together``, each pair of coinciding joint frames) gets
    one local fit (see the module docstring); all fits are solved together, vectorised.
    A fit ``x -> A x + t`` moves the frame to origin ``A o + t`` and axes
    ``(A / det(A)^(1/3)) R_frame``. ``masses``: the template's lumped vertex masses, when
    the caller has them (else computed).
    """
    rest = np.asarray(template.rest, dtype=float)
    new_rest = np.asarray(new_rest, dtype=float)
    masses = template.vertex_masses() if masses is None else np.asarray(masses, dtype=float)
    vb = np.asarray(template.vertex_bone, dtype=np.int64)
    n_bones = template.n_bones
    index = {n: b for b, n in enumerate(template.bone_names)}
    # vertices grouped by bone (ascending index within a bone)
    by_bone = np.argsort(vb, kind="stable")
    n_of = np.bincount(vb, minlength=n_bones)
    start_of = np.cumsum(n_of) - n_of
    diag = np.zeros(n_bones)  # bounding-box diagonal per bone (mm), 0 when it is empty
    filled = np.flatnonzero(n_of > 0)
    if len(filled):
        grouped = rest[by_bone]
        ext = (np.maximum.reduceat(grouped, start_of[filled], axis=0)
               - np.minimum.reduceat(grouped, start_of[filled], axis=0))
        diag[filled] = np.linalg.norm(ext, axis=1)

    # The fits: (bone a, bone b or -1, origin, sigma, frame names carried by the fit),
    # in the reference's order (joint pairs first, then each bone's frames).
    fit_a: list[int] = []
    fit_b: list[int] = []
    fit_sigma: list[float] = []
    fit_matrix: list[np.ndarray] = []
    fit_names: list[tuple[str, ...]] = []
    taken: set[str] = set()
    frames = template.frames
    if joints_together and template.joints:
        P = np.stack([frames[j.parent_frame].matrix for j in template.joints])
        C = np.stack([frames[j.child_frame].matrix for j in template.joints])
        same = np.all(np.abs(P - C) <= 1e-9 + 1e-5 * np.abs(C), axis=(1, 2))  # np.allclose
        for j, coincide in zip(template.joints, same, strict=True):
            if j.parent_frame in taken or j.child_frame in taken or not coincide:
                continue
            pb, cb = index[j.parent], index[j.child]
            fit_a.append(pb)
            fit_b.append(cb if cb != pb else -1)
            fit_sigma.append(locality * min(diag[pb], diag[cb]))
            fit_matrix.append(frames[j.parent_frame].matrix)
            fit_names.append((j.parent_frame, j.child_frame))
            taken.update((j.parent_frame, j.child_frame))
    per_bone: dict[str, list] = {}
    for f in frames.values():
        per_bone.setdefault(f.bone, []).append(f)
    for bone in template.bone_names:
        for f in per_bone.get(bone, ()):
            if f.name in taken:
                continue
            b = index[bone]
            fit_a.append(b)
            fit_b.append(-1)
            fit_sigma.append(locality * diag[b])
            fit_matrix.append(f.matrix)
            fit_names.append((f.name,))
    if not fit_names:
        return {}
    n_fits = len(fit_names)
    a_bone = np.asarray(fit_a, dtype=np.int64)
    b_bone = np.asarray(fit_b, dtype=np.int64)
    F = np.stack(fit_matrix)

    # one row per (fit, vertex of its bones)
    rows_a = _concat_ranges(start_of[a_bone], n_of[a_bone])
    fit_rows_a = np.repeat(np.arange(n_fits), n_of[a_bone])
    has_b = b_bone >= 0
    bb = b_bone[has_b]
    rows_b = _concat_ranges(start_of[bb], n_of[bb])
    fit_rows_b = np.repeat(np.flatnonzero(has_b), n_of[bb])
    vid = by_bone[np.concatenate([rows_a, rows_b])]
    fit_of = np.concatenate([fit_rows_a, fit_rows_b])
    A, t = _batched_fits(rest[vid], new_rest[vid], masses[vid], fit_of, n_fits,
                         F[:, :3, 3], np.asarray(fit_sigma, dtype=float))

    s = np.cbrt(np.linalg.det(A))
    M = np.zeros((n_fits, 4, 4))
    M[:, :3, :3] = (A / s[:, None, None]) @ F[:, :3, :3]
    M[:, :3, 3] = np.einsum("kij,kj->ki", A, F[:, :3, 3]) + t
    M[:, 3, 3] = 1.0
    out: dict[str, np.ndarray] = {}
    for k, names in enumerate(fit_names):
        for name in names:
            out[name] = M[k].copy()
    return out


def with_positions(template: Template, positions: np.ndarray, *,
                   locality: float = FRAME_LOCALITY, joints_together: bool = False,
                   posed: bool = False) -> Template:
    """A copy of ``template`` whose rest positions are ``positions`` (N, 3) mm, its frames
    carried with the bones.

    Frames move by a local similarity fit to their bone's vertices (:func:`carry_frames`;
    ``locality = inf`` is the paper's rigid update of the whole bone; ``joints_together``
    carries each joint's two frames by one fit). ``posed=True``: ``positions`` is this
    template reshaped *and* posed; the bones are un-posed first, so the joint states are the
    pose alone (:func:`carry_frames_posed`, groups from
    :func:`skelmorph.skeleton.rigid_groups`).
    """
    out = template.with_rest(positions)
    if not out.frames:
        return out
    if posed:
        from .skeleton import rigid_groups

        moved = carry_frames_posed(template, out.rest, rigid_groups(template), locality=locality)
    else:
        moved = carry_frames(template, out.rest, locality=locality,
                             joints_together=joints_together)
    for name, matrix in moved.items():
        out.frames[name].matrix = matrix
    return out


def transformed(template: Template, A: np.ndarray, positions: np.ndarray) -> Template:
    """``template`` with rest ``positions`` (= ``A`` applied to its rest) and its frames moved
    by the one transform ``A`` (4x4, similarity or affine): origin ``o -> A o``, axes turned
    by the rotation factor of ``A``'s polar decomposition, so every joint keeps its state."""
    out = template.with_rest(positions)
    U, _, Vt = np.linalg.svd(A[:3, :3])
    R = U @ Vt
    for name, fr in template.frames.items():
        m = fr.matrix.copy()
        m[:3, :3] = R @ m[:3, :3]
        m[:3, 3] = A[:3, :3] @ m[:3, 3] + A[:3, 3]
        out.frames[name].matrix = m
    return out
