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
moves to ``p' = c_y + A (p - c_x)``: exact for any affine deformation. It carries joint
anchors and body frames (:func:`carry_points`; the joint axes turn by a wider patch's fit).

What is attached off or on the surface -- sites (path points, markers) and geoms (wrap
objects, contacts) -- is carried by the body's :class:`SmoothField`: the polyharmonic
spline that interpolates the registered vertices, the smoothest field that moves them so.
A local affine is exact to first order only, so a point ``d`` mm off the bone misses by the
field's curvature over its lever arm, ``|D^2 y| d^2 / 2`` (1-2 mm at 50-60 mm under the
known-truth warp); the spline carries that curvature (it reproduces any cubic field) and is
exact at the vertices. A frame follows the rotation of the polar decomposition of the
field's Jacobian ``J = R P`` at its origin and a radius along a frame axis ``e`` is scaled
by ``|J e|``. Everything is vectorised over the points (no Python loop over them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.mesh import winding_numbers
from ..geometry.polar import polar_rotations
from ..geometry.rigid import affine_fit
from .data import MusculoskeletalModel

__all__ = ["SmoothField", "body_affine", "carry_frames", "carry_model", "carry_points",
           "local_affines",
           "mesh_volume", "pivot_body", "scaled_size", "winding_number"]

#: Neighbours of each local fit (capped at the bone's vertex count).
NEIGHBOURS = 16
#: Neighbours of the fit that turns a joint's axes (a wider patch of the joint's surfaces).
AXIS_NEIGHBOURS = 48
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


#: Most nodes of a body's :class:`SmoothField` (a finer body is thinned on a voxel grid).
FIELD_NODES = 2000
#: Fewer distinct vertices than this: the field is the body's least-squares affine (a
#: cubic's 20 coefficients need well more nodes than that).
FIELD_MIN_NODES = 40
_CUBIC = np.array([(a, b, c) for a in range(4) for b in range(4) for c in range(4)
                   if a + b + c <= 3])  # (20, 3) exponents of the monomials of degree <= 3


def _monomials(U: np.ndarray, E: np.ndarray) -> np.ndarray:
    """``u^e = u_x^e_x u_y^e_y u_z^e_z`` (m, len(E)) for points ``U`` (m, 3)."""
    return np.prod(U[:, None, :] ** E[None], axis=2)


def _thinned(X: np.ndarray, Y: np.ndarray, most: int) -> tuple[np.ndarray, np.ndarray]:
    """Distinct source positions (a duplicated vertex: its targets averaged), then, while
    more than ``most``, one vertex per cell of a voxel grid whose cell grows by 1.25."""
    Xu, inv = np.unique(X, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    count = np.bincount(inv, minlength=len(Xu)).astype(float)
    Yu = np.stack([np.bincount(inv, Y[:, i], minlength=len(Xu)) for i in range(3)], 1)
    Yu /= count[:, None]
    cell = float(np.ptp(Xu, axis=0).max()) / np.sqrt(most) if len(Xu) > most else 0.0
    while len(Xu) > most:
        keep = np.unique(np.floor(Xu / cell).astype(np.int64), axis=0, return_index=True)[1]
        if len(keep) <= most:
            Xu, Yu = Xu[keep], Yu[keep]
        cell *= 1.25
    return Xu, Yu


@dataclass(frozen=True)
class SmoothField:
    """The smoothest deformation of space that moves a bone's vertices as registered: a
    polyharmonic (Duchon) spline. In normalised coordinates ``u = (x - c) / L`` (``c`` the
    nodes' centroid, ``L`` their largest distance to it, mm)

        y(x) = sum_j w_j |u - u_j|^5 + sum_{|e| <= 3} a_e u^e,     sum_j w_j u_j^e = 0,

    interpolating ``y(x_j) = y_j`` at the nodes (the bone's distinct vertices, thinned to
    :data:`FIELD_NODES`): of all fields that do, the one of least ``int |D^4 y|^2`` over
    space (``r^(2k-3)`` with polynomials of degree ``< k`` is that minimiser in 3-D,
    ``k = 4``). It reproduces any cubic field exactly, and a point off the bone is carried
    with the deformation's curvature over its lever arm, not only its slope at the foot
    point (a local affine errs as ``|D^2 y| d^2 / 2`` at ``d`` mm off the surface: 1-2 mm
    at 50 mm under the known-truth warp). The Jacobian, analytic:
    ``J = (sum_j 5 w_j |u - u_j|^3 (u - u_j)^T + sum_e a_e grad u^e) / L``.
    Under :data:`FIELD_MIN_NODES` distinct vertices the field is the least-squares affine.
    """

    centre: np.ndarray  # (3,) mm
    scale: float  # L, mm
    nodes: np.ndarray  # (n, 3) normalised
    weights: np.ndarray  # (n, 3)
    exponents: np.ndarray  # (p, 3)
    coefficients: np.ndarray  # (p, 3)

    @classmethod
    def fit(cls, source: np.ndarray, target: np.ndarray,
            most: int = FIELD_NODES) -> SmoothField:
        """The spline through ``source`` (n, 3) mm -> ``target`` (n, 3) mm."""
        X, Y = _thinned(np.asarray(source, dtype=float).reshape(-1, 3),
                        np.asarray(target, dtype=float).reshape(-1, 3), most)
        c = X.mean(axis=0)
        L = max(float(np.linalg.norm(X - c, axis=1).max()), 1e-9)
        U = (X - c) / L
        if len(U) < FIELD_MIN_NODES:
            E = _CUBIC[_CUBIC.sum(axis=1) <= 1]
            a = np.linalg.lstsq(_monomials(U, E), Y, rcond=None)[0]
            return cls(c, L, np.zeros((0, 3)), np.zeros((0, 3)), E, a)
        Pm = _monomials(U, _CUBIC)
        n, p = Pm.shape
        M = np.zeros((n + p, n + p))
        M[:n, :n] = np.linalg.norm(U[:, None] - U[None], axis=2) ** 5
        M[:n, n:], M[n:, :n] = Pm, Pm.T
        # least squares (SVD): nodes on a quadric (an ellipsoid, a cylinder) leave a cubic
        # that vanishes on all of them; its coefficient is then set to zero
        sol = np.linalg.lstsq(M, np.vstack([Y, np.zeros((p, 3))]), rcond=None)[0]
        return cls(c, L, U, sol[:n], _CUBIC, sol[n:])

    def _normalised(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=float).reshape(-1, 3) - self.centre) / self.scale

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Where ``points`` (m, 3) mm go (mm)."""
        U = self._normalised(points)
        r = np.linalg.norm(U[:, None] - self.nodes[None], axis=2)
        return r ** 5 @ self.weights + _monomials(U, self.exponents) @ self.coefficients

    def jacobian(self, points: np.ndarray) -> np.ndarray:
        """``dy/dx`` (m, 3, 3) at ``points`` (m, 3) mm (dimensionless)."""
        U = self._normalised(points)
        D = U[:, None] - self.nodes[None]  # (m, n, 3)
        r = np.linalg.norm(D, axis=2)
        J = np.einsum("mn,mnk,ni->mik", 5.0 * r ** 3, D, self.weights)
        E = self.exponents
        for k in range(3):  # d u^e / d u_k = e_k u^(e - 1_k)
            lower = E - np.eye(3, dtype=E.dtype)[k]
            grad = E[:, k] * _monomials(U, np.maximum(lower, 0))  # (m, p)
            J[:, :, k] += grad @ self.coefficients
        return J / self.scale


def carry_frames(field: SmoothField, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frames (m, 4, 4) mm carried by a bone's :class:`SmoothField`: origin ``y(o)``, axes
    rotated by the polar rotation ``R`` of the Jacobian ``J = R P`` there. Also returns each
    frame axis's stretch ``|J e_i|`` (m, 3), by which radii along that axis scale (a wrap's
    centre, 20-60 mm off its bone, moves with the field's curvature, not its slope at the
    surface alone)."""
    F = np.asarray(frames, dtype=float).reshape(-1, 4, 4)
    J = field.jacobian(F[:, :3, 3])
    out = F.copy()
    out[:, :3, 3] = field(F[:, :3, 3])
    out[:, :3, :3] = polar_rotations(J) @ F[:, :3, :3]
    return out, np.linalg.norm(J @ F[:, :3, :3], axis=1)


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
    ``bones``) deforms by all their vertices together:

    * its frame: origin by the local affine there; axes -- and with them its joints' axes
      -- by the polar rotation of the *parent's* local affine at the body's joint pivot
      (:data:`AXIS_NEIGHBOURS` vertices: the femoral condyles set the knee's axis, the
      tibia's mortise the ankle's; the child's own whole-bone rotation turned LHDL_CT's
      knee axis 19 deg off the experts', this 4 deg), or for a root the polar rotation of
      the body's whole affine fit ``(A, t)`` (:func:`body_affine`);
    * sites: by the body's :class:`SmoothField` (exact at its vertices; off the bone with
      the field's curvature); joint anchors: by the local affine
      (:func:`carry_points`; by the bones of whichever of its two bodies encloses it --
      the femoral head around the hip centre -- else lies nearer: the knee's pivot sits in
      the femoral condyles, not on the tibia); geoms (wrap objects, contacts): frames and
      sizes by :func:`carry_frames` (the same field);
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
            Y = np.concatenate([bones[b][1] for b in own])
            A, t = body_affine(X, Y)
            vol0 = sum(mesh_volume(bones[b][0], bones[b][2]) for b in own)
            vol1 = sum(mesh_volume(bones[b][1], bones[b][2]) for b in own)
            # faces re-indexed into the body's concatenated vertices, one array per bone
            offsets = np.cumsum([0] + [len(bones[b][0]) for b in own])
            faces = [bones[b][2] + o for b, o in zip(own, offsets[:-1], strict=True)]
            fits[name] = (X, Y, A, t, vol1 / vol0 if vol0 > 0 else float(np.linalg.det(A)),
                          faces, SmoothField.fit(X, Y))
    rigid: dict[str, np.ndarray] = {}  # body -> world change of a body without bones
    rotation: dict[str, np.ndarray] = {}  # body -> rotation of its frame (and joint axes)
    pivots = {a.body: a.frame[:3, 3] for a in reversed(model.attachments)
              if a.kind == "joint"}  # each body's first joint's pivot
    for name, bs in model.bodies.items():
        new = out.bodies[name]
        if name in fits:
            X, Y, A, t, ratio, _, _ = fits[name]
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
            X, Y, A, _, _, _, _ = fits[parent]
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
    # sites and geoms: one batched evaluation of each body's field
    sites: dict[int, np.ndarray] = {}
    geoms: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for body in fits:
        field = fits[body][6]
        ks = [k for k, a in enumerate(model.attachments) if a.body == body and a.kind == "site"]
        if ks:
            P = np.array([model.attachments[k].frame[:3, 3] for k in ks])
            sites.update(zip(ks, field(P), strict=True))
        ks = [k for k, a in enumerate(model.attachments) if a.body == body and a.kind == "geom"]
        if ks:
            F, stretch = carry_frames(field, np.array([model.attachments[k].frame for k in ks]))
            geoms.update(zip(ks, zip(F, stretch, strict=True), strict=True))
    for k, a in enumerate(model.attachments):
        new = out.attachments[k]
        if a.body in fits:
            X, Y = fits[a.body][:2]
            if a.kind == "site":
                new.frame = a.frame.copy()
                new.frame[:3, 3] = sites[k]
                new.frame[:3, :3] = rotation[a.body] @ a.frame[:3, :3]
            elif a.kind == "geom":
                new.frame, stretch = geoms[k]
                new.size = scaled_size(a.geom_type, a.size, stretch)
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
