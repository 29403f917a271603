"""Carry what is attached to a bone (points, frames, radii, mass) with the bone's deformation.

A bone deformed from template positions ``X`` (n, 3) to subject positions ``Y`` (n, 3), mm,
is described near a point ``p`` by a **local affine fit** of its ``k`` nearest vertices:

    w_j = exp(-(d_j / h)^2),  h = mean_j d_j          (d_j: distance of vertex j to p)
    c_x = sum w_j x_j / W,  c_y = sum w_j y_j / W
    C_xx = sum w_j (x_j - c_x)(x_j - c_x)^T,  C_yx = sum w_j (y_j - c_y)(x_j - c_x)^T
    A = (C_yx + S Λ)(C_xx + Λ)^-1,   Λ = V diag(max(0, tau e_mean - e_i)) V^T

with ``C_xx = V diag(e) V^T`` and ``S = s R`` the weighted similarity (Procrustes) fit of
the same vertices: along directions where the neighbourhood is flat (``e_i < tau e_mean``,
a patch of surface seen along its normal) the affine falls back to the similarity instead of
to the identity; elsewhere ``Λ = 0`` and the fit is the plain weighted affine. The point
moves to ``p' = c_y + A (p - c_x)``: exact for any affine deformation, a point on the
surface stays on it to the fit's accuracy, and a point off it keeps its offset in the
bone's local deformation; a site where the surface is finer than the fit's neighbourhood
follows the surface instead (:func:`carry_sites`: on a coarse mesh the fit alone misses it).
:func:`carry_model` first smooths each vertex's slide along the registered surface out
(:func:`slide_free_targets`), which the fit would amplify at a point off the vertices. A
frame follows the rotation of the polar decomposition
``A = R P`` and a radius along a frame axis ``e`` is scaled by ``|A e|``. Everything is
vectorised over the points (no Python loop over them).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.mesh import winding_numbers
from ..geometry.polar import polar_rotations
from ..geometry.rigid import affine_fit
from .data import MusculoskeletalModel

__all__ = ["body_affine", "carry_frames", "carry_model", "carry_points", "carry_sites",
           "local_affines",
           "mesh_volume", "pivot_body", "scaled_size", "slide_free_targets", "winding_number"]

#: Neighbours of each local fit (capped at the bone's vertex count).
NEIGHBOURS = 16
#: Neighbours of the fit that turns a joint's axes (a wider patch of the joint's surfaces).
AXIS_NEIGHBOURS = 48
#: Slide-free targets (:func:`slide_free_targets`): neighbours of each vertex's quadratic fit,
#: the most its Gaussian width may reach (mm), and how many passes.
SLIDE_NEIGHBOURS = 96
SLIDE_WIDTH_MM = 45.0
SLIDE_PASSES = 3
#: ... and the most it moves a vertex in all (mm): a registration's slide is sub-mm (the
#: known truth's 0.7 mm rms); a larger disagreement with the quadratic is the subject's
#: shape (on the real subjects' registrations the uncapped step is 1-3 mm mean, up to 10).
SLIDE_CAP_MM = 1.5
#: Ridges of that fit, relative to ``tr(G) / 10``: its linear and its quadratic terms.
SLIDE_RIDGE = (1e-6, 1e-3)
#: ``tau``: a direction whose spread is below ``tau`` x the mean spread of the neighbours
#: falls back to the similarity.
FLAT = 0.05


def _similarity(Cyx: np.ndarray, Cxx: np.ndarray) -> np.ndarray:
    """Weighted similarity ``s R`` from the cross-covariance ``C_yx`` (m, 3, 3) and ``C_xx``:
    ``R`` = rotation of the polar decomposition of ``C_yx``, ``s = tr(R^T C_yx) / tr(C_xx)``."""
    R = polar_rotations(Cyx)
    s = np.einsum("nji,nji->n", R, Cyx) / np.maximum(np.trace(Cxx, axis1=1, axis2=2), 1e-300)
    return s[:, None, None] * R


def local_affines(source: np.ndarray, target: np.ndarray, points: np.ndarray,
                  k: int = NEIGHBOURS) -> tuple[np.ndarray, np.ndarray]:
    """The local affine deformation at each point: ``(A (m, 3, 3), t (m, 3))`` with
    ``p' = A p + t`` (mm), from the ``k`` nearest ``source`` vertices moved to ``target``
    (see the module docstring for the weights and the similarity fall-back)."""
    X = np.asarray(source, dtype=float).reshape(-1, 3)
    Y = np.asarray(target, dtype=float).reshape(-1, 3)
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(P) == 0:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    k = int(min(k, len(X)))
    d, idx = cKDTree(X).query(P, k=k)
    d, idx = d.reshape(len(P), k), idx.reshape(len(P), k)
    h = np.maximum(d.mean(axis=1, keepdims=True), 1e-9)
    w = np.exp(-(d / h) ** 2)
    w /= w.sum(axis=1, keepdims=True)
    xs, ys = X[idx], Y[idx]
    cx = np.einsum("nk,nkj->nj", w, xs)
    cy = np.einsum("nk,nkj->nj", w, ys)
    dx, dy = xs - cx[:, None], ys - cy[:, None]
    Cxx = np.einsum("nk,nki,nkj->nij", w, dx, dx)
    Cyx = np.einsum("nk,nki,nkj->nij", w, dy, dx)
    e, V = np.linalg.eigh(Cxx)
    lam = np.maximum(0.0, FLAT * e.mean(axis=1, keepdims=True) - e)
    Lam = np.einsum("nik,nk,njk->nij", V, lam, V)
    S = _similarity(Cyx, Cxx)
    lhs = Cxx + Lam
    rhs = Cyx + S @ Lam
    # A lhs = rhs  <=>  lhs^T A^T = rhs^T (lhs symmetric)
    A = np.transpose(np.linalg.solve(lhs, np.transpose(rhs, (0, 2, 1))), (0, 2, 1))
    t = cy - np.einsum("nij,nj->ni", A, cx)
    return A, t


def body_affine(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The least-squares affine ``(A (3, 3), t (3,))`` of a whole bone, ``y ~ A x + t`` over
    all its vertices (uniform weights; :func:`skelmorph.geometry.rigid.affine_fit`)."""
    X = np.asarray(source, dtype=float).reshape(-1, 3)
    c = X.mean(axis=0)  # fitted about the centroid: well conditioned far from the origin
    T = affine_fit(X - c, np.asarray(target, dtype=float).reshape(-1, 3) - c, np.ones(len(X)))
    return T[:3, :3], T[:3, 3] + c - T[:3, :3] @ c


def carry_points(source: np.ndarray, target: np.ndarray, points: np.ndarray,
                 k: int = NEIGHBOURS) -> np.ndarray:
    """``points`` (m, 3) mm moved by the bone's local affine deformation at each of them."""
    A, t = local_affines(source, target, points, k)
    return np.einsum("nij,nj->ni", A, np.asarray(points, dtype=float).reshape(-1, 3)) + t


def carry_sites(source: np.ndarray, target: np.ndarray, faces: list[np.ndarray],
                points: np.ndarray, k: int = NEIGHBOURS) -> np.ndarray:
    """``points`` (m, 3) mm moved by the bone's local affine ``(A, t)`` or, where the bone's
    surface is finer than that fit's neighbourhood, by the surface. With ``c`` the closest
    point of the source surface (``faces``: one array per bone, indices into ``source``;
    barycentric ``b`` on its face ``f``) and ``y(c) = sum_i b_i target[f_i]`` where the
    registration puts it: ``p' = y(c) + A (p - c)`` when that face's longest edge is shorter
    than the distance to the farthest of the ``k`` neighbours of the fit, else
    ``p' = A p + t``. Both are exact under an affine; each errs as its own scale squared (a
    linear interpolation over the face, a linear fit over the neighbourhood), so the more
    local is taken: on Rajagopal's 132-vertex femur the 16 neighbours of the biceps femoris
    short head's origin reach 136 mm along the shaft, its face 93 mm (the fit alone missed
    the surface by 2 mm); gait2392's fibula has faces of ~100 mm beside 30-45 mm
    neighbourhoods. Then a point on the surface stays on the registered surface."""
    from ..geometry.closest import TriangleBVH

    X = np.asarray(source, dtype=float).reshape(-1, 3)
    Y = np.asarray(target, dtype=float).reshape(-1, 3)
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    A, t = local_affines(X, Y, P, k)
    F = np.concatenate([np.asarray(f).reshape(-1, 3) for f in faces])
    cp = TriangleBVH(X, F).query(P)
    tri = X[F[cp.face]]  # (m, 3, 3)
    edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    reach = cKDTree(X).query(P, k=int(min(k, len(X))))[0].reshape(len(P), -1).max(axis=1)
    on = np.einsum("nj,njk->nk", cp.barycentric, Y[F[cp.face]])
    surface = on + np.einsum("nij,nj->ni", A, P - cp.points)
    fitted = np.einsum("nij,nj->ni", A, P) + t
    return np.where((edge < reach)[:, None], surface, fitted)


def carry_frames(source: np.ndarray, target: np.ndarray, frames: np.ndarray,
                 k: int = NEIGHBOURS) -> tuple[np.ndarray, np.ndarray]:
    """Frames (m, 4, 4) mm carried by the local deformation at their origins: origin moved
    as a point, axes rotated by the polar rotation ``R`` of ``A``. Also returns each
    frame axis's stretch ``|A e_i|`` (m, 3), by which radii along that axis scale."""
    F = np.asarray(frames, dtype=float).reshape(-1, 4, 4)
    A, t = local_affines(source, target, F[:, :3, 3], k)
    out = F.copy()
    out[:, :3, 3] = np.einsum("nij,nj->ni", A, F[:, :3, 3]) + t
    out[:, :3, :3] = polar_rotations(A) @ F[:, :3, :3]
    stretch = np.linalg.norm(A @ F[:, :3, :3], axis=1)
    return out, stretch


def mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume (mm^3) by the divergence theorem about the vertex centroid
    ``|sum (a - c) . ((b - c) x (d - c))| / 6``; about the centroid, a mesh with small holes
    still gives a volume that changes as the bone does."""
    v = np.asarray(vertices, dtype=float)
    c = v.mean(axis=0)
    a, b, d = v[faces[:, 0]] - c, v[faces[:, 1]] - c, v[faces[:, 2]] - c
    return float(abs(np.einsum("ij,ij->i", a, np.cross(b, d)).sum()) / 6.0)


def scaled_size(kind: str | None, size: np.ndarray, stretch: np.ndarray) -> np.ndarray:
    """A geom's sizes (mm) scaled by its frame axes' stretches (see :func:`carry_frames`);
    also OpenSim's torus (inner, outer radius: by the mean stretch of its x and y axes)."""
    out = np.array(size, dtype=float, copy=True)
    if kind == "sphere":
        out[0] *= stretch.mean()
    elif kind in ("capsule", "cylinder"):
        out[0] *= 0.5 * (stretch[0] + stretch[1])
        out[1] *= stretch[2]
    elif kind in ("ellipsoid", "box"):
        out[:3] *= stretch
    elif kind == "torus":  # OpenSim's inner and outer radii, in the torus's xy plane
        out[:2] *= 0.5 * (stretch[0] + stretch[1])
    return out


def winding_number(vertices: np.ndarray, faces: np.ndarray, point: np.ndarray) -> float:
    """Generalised winding number of a triangle mesh about one ``point``
    (:func:`skelmorph.geometry.mesh.winding_numbers`): ~1 inside a closed mesh, ~0
    outside."""
    return float(winding_numbers(vertices, faces, np.asarray(point, dtype=float)[None])[0])


def pivot_body(candidates: dict[str, tuple[np.ndarray, list[np.ndarray]]],
               point: np.ndarray) -> str:
    """Which body carries a joint's pivot: of ``candidates`` (body -> (vertices (n, 3) mm,
    [faces of each bone])), the one whose bones enclose ``point`` (winding number > 1/2:
    the femoral head around the hip centre), else the one with the nearest vertex."""
    def key(b):
        v, faces = candidates[b]
        inside = max(winding_number(v, f, point) for f in faces)
        return (inside <= 0.5, float(np.min(np.sum((v - point) ** 2, axis=1))))

    return min(candidates, key=key)


def carry_model(model: MusculoskeletalModel, bones: dict[str, tuple[np.ndarray, np.ndarray,
                                                                      np.ndarray]]
                ) -> MusculoskeletalModel:
    """``model`` (mm, world) carried with its bones' deformation.

    ``bones``: bone name -> ``(template vertices (n, 3), subject vertices (n, 3), faces)``,
    both in the model's world frame (mm). A body with bones (``BodyState.bones`` among
    ``bones``) deforms by all their vertices together, each vertex's slide along the
    registered surface smoothed out first (:func:`slide_free_targets`):

    * its frame: origin by the local affine there; axes -- and with them its joints' axes
      -- by the polar rotation of the *parent's* local affine at the body's joint pivot
      (:data:`AXIS_NEIGHBOURS` vertices: the femoral condyles set the knee's axis, the
      tibia's mortise the ankle's; the child's own whole-bone rotation turned LHDL_CT's
      knee axis 19 deg off the experts', this 4 deg), or for a root the polar rotation of
      the body's whole affine fit ``(A, t)`` (:func:`body_affine`);
    * sites: by the local affine or, where the surface is finer, by the surface
      (:func:`carry_sites`); joint anchors: by the local affine
      (:func:`carry_points`; by the bones of whichever of its two bodies encloses it --
      the femoral head around the hip centre -- else lies nearer: the knee's pivot sits in
      the femoral condyles, not on the tibia); geoms (wrap objects, contacts): frames and
      sizes by :func:`carry_frames`;
    * mass ``m' = m V' / V`` (volumes of its closed bone meshes: the template's density);
      centre of mass ``A c + t``; second moment ``C' = (m'/m) A C A^T`` with
      ``C = tr(I)/2 E - I``, so ``I' = tr(C') E - C'`` (kg mm^2).

    A body without bones moves rigidly: with its parent's change, except that its origin
    follows the parent's local affine when the parent has bones (MyoLeg's toes at the
    foot). Couplings of translations scale by the parent's size ratio ``det(A)^(1/3)``.
    Tendons and muscles are copied (:func:`skelmorph.musculoskeletal.mjcf_model.refit_muscles`
    re-derives the muscles).
    """
    import copy

    out = copy.deepcopy(model)
    fits: dict[str, tuple] = {}
    for name, bs in model.bodies.items():
        own = [b for b in bs.bones if b in bones]
        if own:
            X = np.concatenate([bones[b][0] for b in own])
            # faces re-indexed into the body's concatenated vertices, one array per bone
            offsets = np.cumsum([0] + [len(bones[b][0]) for b in own])
            faces = [bones[b][2] + o for b, o in zip(own, offsets[:-1], strict=True)]
            Y = slide_free_targets(X, np.concatenate([bones[b][1] for b in own]), faces)
            A, t = body_affine(X, Y)
            vol0 = sum(mesh_volume(bones[b][0], bones[b][2]) for b in own)
            vol1 = sum(mesh_volume(bones[b][1], bones[b][2]) for b in own)
            fits[name] = (X, Y, A, t, vol1 / vol0 if vol0 > 0 else float(np.linalg.det(A)),
                          faces)
    rigid: dict[str, np.ndarray] = {}  # body -> world change of a body without bones
    rotation: dict[str, np.ndarray] = {}  # body -> rotation of its frame (and joint axes)
    pivots = {a.body: a.frame[:3, 3] for a in reversed(model.attachments)
              if a.kind == "joint"}  # each body's first joint's pivot
    for name, bs in model.bodies.items():
        new = out.bodies[name]
        if name in fits:
            X, Y, A, t, ratio, _ = fits[name]
            R = polar_rotations(A[None])[0]
            pivot = pivots.get(name)
            if pivot is not None and bs.parent in fits:  # the parent's surfaces set the axes
                Ap, _ = local_affines(fits[bs.parent][0], fits[bs.parent][1], pivot[None],
                                      AXIS_NEIGHBOURS)
                R = polar_rotations(Ap)[0]
            rotation[name] = R
            new.frame = bs.frame.copy()
            new.frame[:3, 3] = carry_points(X, Y, bs.frame[:3, 3])[0]
            new.frame[:3, :3] = R @ bs.frame[:3, :3]
            if bs.mass > 0:
                C = 0.5 * np.trace(bs.inertia) * np.eye(3) - bs.inertia
                C1 = ratio * A @ C @ A.T
                new.mass = bs.mass * ratio
                new.com = A @ bs.com + t
                new.inertia = np.trace(C1) * np.eye(3) - C1
            continue
        parent = bs.parent
        if parent in fits:
            X, Y, A, _, _, _ = fits[parent]
            F = bs.frame.copy()
            F[:3, 3] = carry_points(X, Y, bs.frame[:3, 3])[0]
            F[:3, :3] = polar_rotations(A[None])[0] @ bs.frame[:3, :3]
        elif parent in rigid:
            F = rigid[parent] @ bs.frame
        else:
            continue
        rigid[name] = F @ np.linalg.inv(bs.frame)
        new.frame = F
        G = rigid[name]
        new.com = G[:3, :3] @ bs.com + G[:3, 3]
        new.inertia = G[:3, :3] @ bs.inertia @ G[:3, :3].T
    # sites: one batched local fit per body (the same per-point fits, fewer calls)
    sites: dict[int, np.ndarray] = {}
    for body in fits:
        ks = [k for k, a in enumerate(model.attachments) if a.body == body and a.kind == "site"]
        if ks:
            P = carry_sites(fits[body][0], fits[body][1], fits[body][5],
                            np.array([model.attachments[k].frame[:3, 3] for k in ks]))
            sites.update(zip(ks, P, strict=True))
    for k, a in enumerate(model.attachments):
        new = out.attachments[k]
        if a.body in fits:
            X, Y, A, _, _, _ = fits[a.body]
            if a.kind == "site":
                new.frame = a.frame.copy()
                new.frame[:3, 3] = sites[k]
                new.frame[:3, :3] = rotation[a.body] @ a.frame[:3, :3]
            elif a.kind == "geom":
                F, stretch = carry_frames(X, Y, a.frame[None])
                new.frame = F[0]
                new.size = scaled_size(a.geom_type, a.size, stretch[0])
            else:
                if a.kind == "joint":  # the bone around the pivot, else the nearer, carries it
                    pair = [a.body, model.bodies[a.body].parent]
                    b = pivot_body({b: (fits[b][0], fits[b][5]) for b in pair if b in fits},
                                   a.frame[:3, 3])
                    X, Y = fits[b][0], fits[b][1]
                new.frame = a.frame.copy()
                new.frame[:3, 3] = carry_points(X, Y, a.frame[:3, 3])[0]
                new.frame[:3, :3] = rotation[a.body] @ a.frame[:3, :3]
        elif a.body in rigid:
            new.frame = rigid[a.body] @ a.frame
    joint_body = {a.name: a.body for a in model.attachments if a.kind == "joint"}
    for c in out.couplings:
        body = joint_body.get(c.joint)
        parent = model.bodies[body].parent if body in model.bodies else None
        src = parent if parent in fits else (body if body in fits else None)
        if c.translation and src is not None:
            c.coefficients = c.coefficients * float(np.cbrt(np.linalg.det(fits[src][2])))
    return out


def _quadratic_basis(z: np.ndarray) -> np.ndarray:
    """Monomials ``[1, z_1, z_2, z_3, z_1^2, z_1 z_2, z_1 z_3, z_2^2, z_2 z_3, z_3^2]`` of
    ``z`` (..., 3) -> (..., 10)."""
    iu = np.triu_indices(3)
    return np.concatenate([np.ones(z.shape[:-1] + (1,)), z, z[..., iu[0]] * z[..., iu[1]]],
                          axis=-1)


def slide_free_targets(source: np.ndarray, target: np.ndarray, faces: list[np.ndarray],
                       k: int = SLIDE_NEIGHBOURS, width_mm: float = SLIDE_WIDTH_MM,
                       passes: int = SLIDE_PASSES, cap_mm: float = SLIDE_CAP_MM
                       ) -> np.ndarray:
    """``target`` (n, 3) mm with each vertex's slide along the registered surface smoothed
    out: the same surface, with the correspondence a smooth deformation would give.

    A registration fixes where the surface goes (a vertex's displacement ``u = y - x`` along
    the normal) but leaves each vertex free to slide along it; a local affine fit of 16
    neighbours amplifies that tangential noise at a point off them (``A``'s error times the
    lever arm). Each pass fits, about every vertex ``x_j``, a weighted quadratic of the
    displacement from the bone's own affine ``r = y - (B x + b)`` (:func:`body_affine`,
    fitted once) over its ``k`` nearest ``source`` vertices ``x_i``:

        z_i = (x_i - x_j) / h_j,   h_j = min(mean_i |x_i - x_j|, width_mm),
        w_i = exp(-|x_i - x_j|^2 / h_j^2),
        c_j = argmin_c  sum_i w_i |r_i - c^T m(z_i)|^2 + c^T D c,

    ``m`` the 10 monomials of degree <= 2 (:func:`_quadratic_basis`), ``D`` a ridge on the
    linear and quadratic terms (:data:`SLIDE_RIDGE` x ``tr(G) / 10``, ``G`` the weighted
    Gram matrix), and moves the vertex in its tangent plane only, to the fit's value there:

        y_j <- y_j + P_j (B x_j + b + c_j[0] - y_j),   P_j = I - n_j n_j^T

    (``n_j``: the unit normal of the registered surface at ``y_j``, computed once). An
    affine deformation (a rigid motion included) is an exact fixed point, any quadratic
    one a fixed point up to the ridge, so exact correspondences stay (to the fit's
    third-order residual); a vertex's normal displacement is kept, so the surface stays
    (up to ``kappa delta^2 / 2`` for a slide ``delta`` across curvature ``kappa``). The
    width's cap leaves a coarse mesh's far-apart vertices (Rajagopal's femoral shaft: 16
    neighbours over 130 mm) nearly as registered: a quadratic over that reach misses the
    deformation's curvature. After each pass a vertex's total step ``y_j - y_j(0)`` is
    shortened to at most ``cap_mm`` (:data:`SLIDE_CAP_MM`): uncapped, the real subjects'
    rougher registrations moved sites up to 21 mm and let one muscle point into a wrap
    (JIA_MRI, Rajagopal's).
    ``faces``: one array per bone, indices into ``source``. Vectorised over the vertices
    (one batched 10 x 10 solve: each pass applies the same linear smoother)."""
    from ..geometry.mesh import vertex_normals

    X = np.asarray(source, dtype=float).reshape(-1, 3)
    Y = np.array(target, dtype=float).reshape(-1, 3)
    if len(X) < 2 or passes < 1:
        return Y
    F = np.concatenate([np.asarray(f).reshape(-1, 3) for f in faces])
    n = vertex_normals(Y, F)
    P = np.eye(3) - n[:, :, None] * n[:, None, :]
    P[np.linalg.norm(n, axis=1) == 0] = 0.0  # no surface there: the vertex stays
    k = int(min(k, len(X)))
    d, idx = cKDTree(X).query(X, k=k)
    d, idx = d.reshape(len(X), k), idx.reshape(len(X), k)
    h = np.minimum(np.maximum(d.mean(axis=1, keepdims=True), 1e-9), width_mm)
    w = np.exp(-(d / h) ** 2)
    M = _quadratic_basis((X[idx] - X[:, None]) / h[:, :, None])  # (n, k, 10)
    G = np.einsum("nk,nka,nkb->nab", w, M, M)
    ridge = np.r_[0.0, np.full(3, SLIDE_RIDGE[0]), np.full(6, SLIDE_RIDGE[1])]
    G += np.trace(G, axis1=1, axis2=2)[:, None, None] / 10 * np.diag(ridge)
    # the fit's value at z = 0 is its constant term: row 0 of G^-1 applied to M^T W r
    row = np.linalg.solve(G, np.broadcast_to(np.eye(10)[0], (len(X), 10))[..., None])[..., 0]
    hat = np.einsum("na,nka,nk->nk", row, M, w)  # (n, k): c_j[0] = sum_i hat_ji r_i
    Ab, tb = body_affine(X, Y)
    base = X @ Ab.T + tb  # the bone's own affine: what the ridge leaves the fit to
    Y0 = Y.copy()
    for _ in range(int(passes)):
        fit = base + np.einsum("nk,nkj->nj", hat, Y[idx] - base[idx])
        Y = Y + np.einsum("nij,nj->ni", P, fit - Y)
        step = Y - Y0  # in the tangent plane: shortened to cap_mm, it stays there
        Y = Y0 + step * np.minimum(1.0, cap_mm / np.maximum(
            np.linalg.norm(step, axis=1, keepdims=True), 1e-300))
    return Y
