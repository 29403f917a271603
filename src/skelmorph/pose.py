"""Joint limits, the constrained skeleton pose and forward kinematics (method.md 4-5, paper 3.5).

Joint limits
------------
A joint ``J = pT^-1 cT = {t, R(r)}`` (parent frame to child frame; shift ``t`` in mm and
rotation vector ``r = theta u`` in rad, both in the parent joint frame) is valid when

* **angles**: ``f(r) = (r_x/a)^2 + (r_y/b)^2 + (r_z/c)^2 <= 1`` where ``(a, b, c)`` are the
  maxima of the octant containing ``r`` (``a = a+`` if ``r_x >= 0`` else ``a-``; same for
  ``b``, ``c``). The eight ellipsoid octants make one smooth (C1) surface through the six
  points ``(+a+, 0, 0), (-a-, 0, 0), ...``; ``f`` is a sum of convex one-dimensional
  pieces, so the valid set is **convex**. Either of the two rotation vectors of the
  rotation, ``r = theta u`` or ``r' = -(2 pi - theta) u``, may lie in it.
* **shift**: ``|t| <= t_max`` (a sphere).

Maxima below ``ANGLE_FLOOR`` (1e-9 rad, e.g. exactly 0 for a hinge's locked axes) are
treated as 0: the projection forces that coordinate to 0, and ``f`` uses the floor as
the semi-axis (so rounding noise of ~1e-15 rad counts as valid).

Projection
----------
Outside points are projected on the valid set by Euclidean distance in rotation-vector
space (as the paper, after Hartley). Convexity makes the closest point unique; it keeps
the signs of ``r`` (it lies in the closed octant of ``r``), so it is the closest point of
one ordinary ellipsoid with semi-axes ``e_k`` picked by the signs of ``r``. The KKT
conditions give ``x_k = e_k^2 y_k / (s + e_k^2)`` with the multiplier ``s > 0`` the root of
``F(s) = sum_k (e_k y_k / (s + e_k^2))^2 - 1``, convex and decreasing on ``s >= 0``; Newton
from the lower bound ``max(0, max_k e_k |y_k| - e_k^2)`` increases monotonically to the root,
safeguarded by bisection inside ``[lo, e_max |y|]``. Coordinates with a zero maximum or a
zero component are 0 in the result (they drop out of ``F``).

Of the two projections (of ``r`` and of ``r'``), :func:`project_rotation` keeps the one whose
rotation is nearer the original rotation by the **geodesic distance on SO(3)**, the angle
of ``R(p)^T R(r)`` (the smaller rotation change; ties keep ``r``'s).

Constrained pose (method.md section 5)
--------------------------------------
Everything after the per-vertex moments works on per-bone sufficient statistics (mass,
centroids of ``xr`` and ``y``, centred cross-covariance ``sum m (y - ybar)(xr - xbar)^T`` and
``sum m (xr - xbar)(xr - xbar)^T``): the squared error ``sum m |R xr + t - y|^2`` of any rigid
transform of a bone and every optimal transform below are closed-form functions of them,
so no step touches a vertex. Per-bone fits first; then sweeps over ``template.joints`` in
order; each invalid joint is corrected by

a. translation: ``d = ct - pt``; if ``|d| > t_max`` the parent side moves by
   ``M_c/(M_p+M_c) (1 - t_max/|d|) d`` and the child side by ``-M_p/(M_p+M_c) (1 - t_max/|d|) d``;
b. rotation: each side takes its optimal rotation about its joint centre (``pt`` for the
   parent, ``ct`` for the child: the shift's length is kept); if the joint's rotation is
   still outside the limits it is replaced by its projection and the **lighter side**
   (the child's on ties) is re-placed, turned about its own joint centre so that the joint
   takes the projected rotation (the lighter side's targets cost least);
c. global: the optimal rigid transform of both sides as one body (the joint stays).

Choices beyond the paper, each because the literal scheme did not converge here:

* **Rigid groups.** Within a sweep, the bones joined by the joints already visited form
  rigid groups ("sides"); steps a-c move whole groups, so a later correction never undoes
  an earlier one. On a tree one sweep makes every joint valid. With the paper's pairwise
  moves, a pair's global fit re-breaks the neighbouring joints and, on the MyoHand with
  fingers bent past their limits, 100 sweeps still left 10-degree violations. A joint whose
  two bones are already in one group closes a cycle; it moves its two bones alone.
* **Minimal change after the first sweep.** The first ``target_sweeps`` sweeps (default
  1) minimise the error to the targets, as the paper; later sweeps replace the targets by
  the bones' positions just before each correction, so each correction is the smallest
  (mass-weighted) change that makes its joint valid, i.e. alternating projections onto
  the joints' constraint sets. With the targets in every sweep the corrections of a cycle
  undo one another forever.
* **Margin.** Corrections aim ``margin`` (default 1e-3, relative) inside the limits
  (``t_max (1 - margin)``, maxima ``(1 - margin) a``) so that the small moves of
  neighbouring corrections do not re-violate a joint; validity is tested against the
  limits themselves (plus ``tol``).

Cycles converge at a linear rate; a nearly jammed cycle (limits that leave it almost no
freedom) may need more than ``max_sweeps``: :attr:`PoseResult.valid` says which joints
are still outside.

Forward kinematics
------------------
Cycles are broken by a breadth-first spanning tree from a root bone; each tree joint is set
to ``J_new = J_rest . {shift, R(r)}`` (``J_rest`` = the joint at the rest frames, the given
rotation and shift applied in the child side of the rest joint), and off-tree joints are
ignored (:func:`spanning_tree` says which).
"""

from __future__ import annotations

import tomllib
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import njit

from .geometry.polar import polar_rotation_3x3
from .geometry.rigid import invert
from .geometry.rotations import (
    equivalent_rotvec,
    matrix_to_rotvec,
    polar_rotation,
    rigid_matrix,
    rotvec_to_matrix,
)
from .model import JointLimits, Template, TemplateError

__all__ = [
    "ANGLE_FLOOR",
    "BoneMoments",
    "JointArrays",
    "PoseResult",
    "SpanningForest",
    "apply_limit_overrides",
    "bone_moments",
    "bone_transforms_from_targets",
    "closest_point_on_limits",
    "closest_point_on_limits_reference",
    "constrain_pose",
    "describe_limits",
    "forward_kinematics",
    "frames_pose",
    "joint_angles",
    "joint_arrays",
    "joint_state",
    "joints_within_limits",
    "limit_value",
    "load_limit_overrides",
    "posed_positions",
    "posed_template",
    "project_joint_frames",
    "project_rotation",
    "project_rotations",
    "project_shift",
    "representative_rotvecs",
    "central_root",
    "rigid_groups",
    "spanning_forest",
    "spanning_tree",
    "active_axes",
    "ACTIVE_AXIS_RAD",
]

ANGLE_FLOOR = 1e-9  # rad: maxima below this are treated as 0 (locked axis)
_VALID_EPS = 1e-12  # project_rotation returns its input when f(r) <= 1 + this


# ============================================================================ numba kernels
@njit(cache=True)
def _limit_value_nb(v, ang):
    s = 0.0
    for k in range(3):
        e = ang[k, 0] if v[k] >= 0.0 else ang[k, 1]
        if e < ANGLE_FLOOR:
            e = ANGLE_FLOOR
        q = v[k] / e
        s += q * q
    return s


@njit(cache=True)
def _closest_point_nb(v, ang):
    """Euclidean closest point of the eight-octant limit set to ``v`` (``v`` if inside)."""
    x = v.copy()
    if _limit_value_nb(v, ang) <= 1.0 + _VALID_EPS:
        return x
    e = np.zeros(3)
    y = np.zeros(3)
    sgn = np.ones(3)
    active = np.zeros(3, dtype=np.bool_)
    f0 = -1.0
    emax = 0.0
    ynorm2 = 0.0
    for k in range(3):
        if v[k] < 0.0:
            sgn[k] = -1.0
        ek = ang[k, 0] if v[k] >= 0.0 else ang[k, 1]
        yk = abs(v[k])
        if ek < ANGLE_FLOOR or yk == 0.0:
            x[k] = 0.0
            continue
        active[k] = True
        e[k] = ek
        y[k] = yk
        f0 += (yk / ek) ** 2
        emax = max(emax, ek)
        ynorm2 += yk * yk
    if f0 <= 0.0:  # the active coordinates are already inside: the rest are clamped to 0
        return x
    lo = 0.0
    for k in range(3):
        if active[k]:
            lo = max(lo, e[k] * y[k] - e[k] * e[k])
    hi = emax * np.sqrt(ynorm2)
    if hi < lo:
        hi = lo
    s = lo
    for _ in range(200):
        F = -1.0
        dF = 0.0
        for k in range(3):
            if active[k]:
                den = s + e[k] * e[k]
                q = e[k] * y[k] / den
                F += q * q
                dF -= 2.0 * q * q / den
        if F > 0.0:
            lo = s
        elif F < 0.0:
            hi = s
        else:
            break
        if dF < 0.0:
            sn = s - F / dF
        else:
            sn = 0.5 * (lo + hi)
        if not (sn > lo and sn < hi):
            sn = 0.5 * (lo + hi)
        if abs(sn - s) <= 1e-16 * sn or hi - lo <= 1e-16 * hi:
            s = sn
            break
        s = sn
    for k in range(3):
        if active[k]:
            e2 = e[k] * e[k]
            x[k] = sgn[k] * e2 * y[k] / (s + e2)
    val = _limit_value_nb(x, ang)
    if val > 1.0:  # rounding: pull onto the surface along the ray (a ~1e-16 relative change)
        sc = 1.0 / np.sqrt(val)
        for k in range(3):
            x[k] *= sc
    return x


@njit(cache=True)
def _equivalent_nb(r):
    th = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    out = r.copy()
    if th > 0.0:
        sc = -(2.0 * np.pi - th) / th
        for k in range(3):
            out[k] = sc * r[k]
    return out


@njit(cache=True)
def _quat_nb(r):
    th = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    q = np.empty(4)
    q[0] = np.cos(0.5 * th)
    k = 0.5 - th * th / 48.0 if th < 1e-6 else np.sin(0.5 * th) / th
    for i in range(3):
        q[i + 1] = k * r[i]
    return q


@njit(cache=True)
def _geodesic_nb(a, b):
    """Angle of ``R(a)^T R(b)`` (rad), from quaternions."""
    qa = _quat_nb(a)
    qb = _quat_nb(b)
    w = qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3]
    # vector part of conj(qa) * qb
    vx = qa[0] * qb[1] - qb[0] * qa[1] - (qa[2] * qb[3] - qa[3] * qb[2])
    vy = qa[0] * qb[2] - qb[0] * qa[2] - (qa[3] * qb[1] - qa[1] * qb[3])
    vz = qa[0] * qb[3] - qb[0] * qa[3] - (qa[1] * qb[2] - qa[2] * qb[1])
    return 2.0 * np.arctan2(np.sqrt(vx * vx + vy * vy + vz * vz), abs(w))


@njit(cache=True)
def _project_rotation_nb(r, ang):
    if _limit_value_nb(r, ang) <= 1.0 + _VALID_EPS:
        return r.copy()
    r2 = _equivalent_nb(r)
    if _limit_value_nb(r2, ang) <= 1.0 + _VALID_EPS:
        return r2
    p1 = _closest_point_nb(r, ang)
    p2 = _closest_point_nb(r2, ang)
    if _geodesic_nb(p1, r) <= _geodesic_nb(p2, r):
        return p1
    return p2


@njit(cache=True)
def _rotvec_to_mat_nb(r):
    th = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    if th < 1e-6:
        a = 1.0 - th * th / 6.0
        b = 0.5 - th * th / 24.0
    else:
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / (th * th)
    c = 1.0 - b * th * th
    R = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            R[i, j] = b * r[i] * r[j]
        R[i, i] += c
    R[0, 1] -= a * r[2]
    R[1, 0] += a * r[2]
    R[0, 2] += a * r[1]
    R[2, 0] -= a * r[1]
    R[1, 2] -= a * r[0]
    R[2, 1] += a * r[0]
    return R


@njit(cache=True)
def _mat_to_rotvec_nb(R):
    """Principal rotation vector (|r| <= pi) of a rotation matrix (Shepperd's quaternion)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    q = np.empty(4)
    if tr >= R[0, 0] and tr >= R[1, 1] and tr >= R[2, 2]:
        s = 2.0 * np.sqrt(max(tr + 1.0, 0.0))
        q[0] = 0.25 * s
        q[1] = (R[2, 1] - R[1, 2]) / s
        q[2] = (R[0, 2] - R[2, 0]) / s
        q[3] = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] >= R[1, 1] and R[0, 0] >= R[2, 2]:
        s = 2.0 * np.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        q[0] = (R[2, 1] - R[1, 2]) / s
        q[1] = 0.25 * s
        q[2] = (R[0, 1] + R[1, 0]) / s
        q[3] = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] >= R[2, 2]:
        s = 2.0 * np.sqrt(max(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 0.0))
        q[0] = (R[0, 2] - R[2, 0]) / s
        q[1] = (R[0, 1] + R[1, 0]) / s
        q[2] = 0.25 * s
        q[3] = (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(max(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 0.0))
        q[0] = (R[1, 0] - R[0, 1]) / s
        q[1] = (R[0, 2] + R[2, 0]) / s
        q[2] = (R[1, 2] + R[2, 1]) / s
        q[3] = 0.25 * s
    if q[0] < 0.0:
        for i in range(4):
            q[i] = -q[i]
    vn = np.sqrt(q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    out = np.zeros(3)
    if vn > 0.0:
        th = 2.0 * np.arctan2(vn, q[0])
        for i in range(3):
            out[i] = th / vn * q[i + 1]
    return out


@njit(cache=True)
def _polar_nb(H):
    """Rotation factor of the polar decomposition of ``H`` (det +1): geometry.polar."""
    out = np.empty((3, 3))
    polar_rotation_3x3(np.ascontiguousarray(H), out)
    return out


@njit(cache=True)
def articulated_sweep_nb(T, W, Sr, Sg, C, fixed, moving, is_child, joint, sb_flat, sb_start,
                         Ff, Fm, limits, project):
    """One sweep of :class:`skelmorph.register.Articulation` down the tree, in place on
    the bone transforms ``T`` (B, 4, 4), from per-bone moments of the rest positions ``r``
    and goals ``g``: ``W = sum w``, ``Sr = sum w r``, ``Sg = sum w g``, ``C = sum w g r^T``.

    Step ``s`` turns the bones ``sb_flat[sb_start[s]:sb_start[s + 1]]`` about the centre
    ``c`` of the fixed bone's frame ``T[fixed] Ff`` by the polar rotation of
    ``H = sum w (g - c)(x - c)^T`` (``x = T_b r``), projected into ``limits[joint]``
    when ``project``. Lengths mm, angles rad.
    """
    for s in range(len(fixed)):
        P = T[fixed[s]] @ Ff[s]
        c = P[:3, 3].copy()
        Sx = np.zeros(3)
        Cgx = np.zeros((3, 3))
        Sgs = np.zeros(3)
        Ws = 0.0
        for k in range(sb_start[s], sb_start[s + 1]):
            b = sb_flat[k]
            R = np.ascontiguousarray(T[b, :3, :3])
            t = T[b, :3, 3].copy()
            Sx += R @ Sr[b] + W[b] * t
            Cgx += C[b] @ R.T + np.outer(Sg[b], t)
            Sgs += Sg[b]
            Ws += W[b]
        H = Cgx - np.outer(Sgs, c) - np.outer(c, Sx) + Ws * np.outer(c, c)
        D = np.eye(4)
        Rj = _polar_nb(H)
        D[:3, :3] = Rj
        D[:3, 3] = c - Rj @ c
        if project:
            M = T[moving[s]] @ Fm[s]
            Q = D @ M
            J = np.linalg.inv(P) @ Q if is_child[s] else np.linalg.inv(Q) @ P
            r = _mat_to_rotvec_nb(J[:3, :3])
            rp = _project_rotation_nb(r, limits[joint[s]])
            if np.max(np.abs(rp - r)) > 1e-9:
                Jp = J.copy()
                Jp[:3, :3] = _rotvec_to_mat_nb(rp)
                Qp = P @ Jp if is_child[s] else P @ np.linalg.inv(Jp)
                D = Qp @ np.linalg.inv(M)
        for k in range(sb_start[s], sb_start[s + 1]):
            b = sb_flat[k]
            T[b] = D @ T[b]


@njit(cache=True)
def _joint_state_nb(T, p, c, Fp, Fc):
    """World joint frames ``P = T_p Fp``, ``Q = T_c Fc`` and ``J``'s rotation ``pR^T cR``."""
    P = T[p] @ Fp
    Q = T[c] @ Fc
    Rj = np.ascontiguousarray(P[:3, :3]).T @ np.ascontiguousarray(Q[:3, :3])
    return P, Q, Rj


@njit(cache=True)
def _rotation_value_nb(Rj, ang):
    r = _mat_to_rotvec_nb(Rj)
    v1 = _limit_value_nb(r, ang)
    v2 = _limit_value_nb(_equivalent_nb(r), ang)
    return r, min(v1, v2)


@njit(cache=True)
def _members_nb(label, value):
    n = 0
    for b in range(len(label)):
        if label[b] == value:
            n += 1
    out = np.empty(n, dtype=np.int64)
    n = 0
    for b in range(len(label)):
        if label[b] == value:
            out[n] = b
            n += 1
    return out


@njit(cache=True)
def _single_nb(b):
    out = np.empty(1, dtype=np.int64)
    out[0] = b
    return out


@njit(cache=True)
def _side_mass_nb(side, M):
    s = 0.0
    for b in side:
        s += M[b]
    return s


@njit(cache=True)
def _current_centroid_nb(T, b, Xc, out):
    """``out = zbar_b = R_b xbar_b + t_b``: where bone ``b``'s rest centroid is now."""
    for k in range(3):
        out[k] = (T[b, k, 0] * Xc[b, 0] + T[b, k, 1] * Xc[b, 1] + T[b, k, 2] * Xc[b, 2]
                  + T[b, k, 3])


@njit(cache=True)
def _apply_to_side_nb(T, side, G):
    """``T_b <- G T_b`` for each bone of ``side`` (``G`` a 4x4 rigid transform)."""
    tmp = np.empty((3, 4))
    for b in side:
        for i in range(3):
            for j in range(4):
                tmp[i, j] = G[i, 0] * T[b, 0, j] + G[i, 1] * T[b, 1, j] + G[i, 2] * T[b, 2, j]
            tmp[i, 3] += G[i, 3]
        for i in range(3):
            for j in range(4):
                T[b, i, j] = tmp[i, j]


@njit(cache=True)
def _turn_side_nb(T, side, W, centre):
    """Rotate each bone of ``side`` by ``W`` about the world point ``centre``."""
    G = np.eye(4)
    for i in range(3):
        G[i, :3] = W[i]
        G[i, 3] = centre[i] - (W[i, 0] * centre[0] + W[i, 1] * centre[1] + W[i, 2] * centre[2])
    _apply_to_side_nb(T, side, G)


@njit(cache=True)
def _accumulate_nb(H, T, b, Xc, Yc, Cc, M, ref_y, ref_z, zb):
    """``H += Cc_b R_b^T + M_b (ybar_b - ref_y)(zbar_b - ref_z)^T`` (``zb``: scratch (3,))."""
    _current_centroid_nb(T, b, Xc, zb)
    for i in range(3):
        dy = M[b] * (Yc[b, i] - ref_y[i])
        for j in range(3):
            H[i, j] += (Cc[b, i, 0] * T[b, j, 0] + Cc[b, i, 1] * T[b, j, 1]
                        + Cc[b, i, 2] * T[b, j, 2] + dy * (zb[j] - ref_z[j]))


@njit(cache=True)
def _rotate_side_nb(T, side, centre, M, Xc, Yc, Cc):
    """Optimal rotation of a rigid group of bones about the world point ``centre``.

    ``min_W sum m |W (z - centre) + centre - y|^2`` over the group's vertices (current
    positions ``z``): ``W = polar(H)``, ``H = sum_b [Cc_b R_b^T + M_b (ybar_b - centre)
    (zbar_b - centre)^T]``, since ``z - zbar_b = R_b (xr - xbar_b)``.
    """
    H = np.zeros((3, 3))
    zb = np.empty(3)
    for b in side:
        if M[b] > 0.0:
            _accumulate_nb(H, T, b, Xc, Yc, Cc, M, centre, centre, zb)
    if np.abs(H).max() == 0.0:
        return
    _turn_side_nb(T, side, _polar_nb(H), centre)


@njit(cache=True)
def _fit_group_nb(T, side, M, Xc, Yc, Cc):
    """Optimal rigid transform ``G`` of a group of bones as one body; ``T_b <- G T_b``.

    ``H = sum_b [Cc_b R_b^T + M_b (ybar_b - ybar)(zbar_b - zbar)^T]``, ``G = {polar(H),
    ybar - polar(H) zbar}`` (``ybar``, ``zbar``: the group's target and current centroids).
    """
    Mt = 0.0
    zbar = np.zeros(3)
    ybar = np.zeros(3)
    zb = np.empty(3)
    for b in side:
        Mt += M[b]
        _current_centroid_nb(T, b, Xc, zb)
        for k in range(3):
            zbar[k] += M[b] * zb[k]
            ybar[k] += M[b] * Yc[b, k]
    if Mt <= 0.0:
        return
    zbar /= Mt
    ybar /= Mt
    H = np.zeros((3, 3))
    for b in side:
        _accumulate_nb(H, T, b, Xc, Yc, Cc, M, ybar, zbar, zb)
    R = _polar_nb(H)
    G = np.eye(4)
    G[:3, :3] = R
    G[:3, 3] = ybar - R @ zbar
    _apply_to_side_nb(T, side, G)


@njit(cache=True)
def _correct_joint_nb(T, p, c, sp, sc, Fp, Fc, ang, tmax, M, Xc, Yc, Cc, margin):
    """Steps (a) translation, (b) rotations + projection, (c) global fit for one joint.

    ``sp`` and ``sc`` are the rigid groups moved with the parent and the child bone.
    """
    Mp = _side_mass_nb(sp, M)
    Mc = _side_mass_nb(sc, M)
    P, Q, Rj = _joint_state_nb(T, p, c, Fp, Fc)
    d = Q[:3, 3] - P[:3, 3]
    dn = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    # (a) translation, split by the masses
    if dn > tmax:
        k = 1.0 - (1.0 - margin) * tmax / dn
        mt = Mp + Mc
        wp = Mc / mt if mt > 0.0 else 0.5
        for b in sp:
            for i in range(3):
                T[b, i, 3] += wp * k * d[i]
        for b in sc:
            for i in range(3):
                T[b, i, 3] -= (1.0 - wp) * k * d[i]
    # (b) optimal rotation of each side about its joint centre, then the angular limit
    P, Q, Rj = _joint_state_nb(T, p, c, Fp, Fc)
    _rotate_side_nb(T, sp, P[:3, 3].copy(), M, Xc, Yc, Cc)
    _rotate_side_nb(T, sc, Q[:3, 3].copy(), M, Xc, Yc, Cc)
    P, Q, Rj = _joint_state_nb(T, p, c, Fp, Fc)
    r, val = _rotation_value_nb(Rj, ang)
    if val > (1.0 - margin) ** 2:
        Rs = _rotvec_to_mat_nb(_project_rotation_nb(r, ang * (1.0 - margin)))
        pR = np.ascontiguousarray(P[:3, :3])
        cR = np.ascontiguousarray(Q[:3, :3])
        # re-place the lighter side so that the joint takes the projection; W is made an
        # exact rotation (polar) so that rounding in pR, cR is not amplified sweep by sweep
        if Mc <= Mp:
            _turn_side_nb(T, sc, _polar_nb((pR @ Rs) @ cR.T), Q[:3, 3].copy())
        else:
            _turn_side_nb(T, sp, _polar_nb((cR @ Rs.T) @ pR.T), P[:3, 3].copy())
    # (c) both sides as one rigid body
    both = np.concatenate((sp, sc))
    _fit_group_nb(T, both, M, Xc, Yc, Cc)


@njit(cache=True)
def _anchor_nb(T, side, Xc, XXc, Ya, Ca):
    """Rows ``side`` of the target moments taken from the bones' *current* positions.

    ``ybar = R xbar + t`` and ``Cc = sum m (z - zbar)(xr - xbar)^T = R XXc``.
    """
    zb = np.empty(3)
    for b in side:
        _current_centroid_nb(T, b, Xc, zb)
        for i in range(3):
            Ya[b, i] = zb[i]
            for j in range(3):
                Ca[b, i, j] = (T[b, i, 0] * XXc[b, 0, j] + T[b, i, 1] * XXc[b, 1, j]
                               + T[b, i, 2] * XXc[b, 2, j])


@njit(cache=True)
def _sweeps_nb(T, M, Xc, Yc, Cc, XXc, jp, jc, Fp, Fc, ang, tmax, tol, max_sweeps,
               target_sweeps, margin):
    """Sequential correction of invalid joints (in place on ``T``); returns the sweeps used.

    Within a sweep, the bones joined by joints already visited form rigid groups (union by
    relabelling) that move together; a joint inside one group (it closes a cycle) moves its
    two bones alone. The first ``target_sweeps`` sweeps minimise the error to the targets,
    later ones to the positions just before each correction (the minimal change).
    """
    nj = len(jp)
    B = len(M)
    sweeps = 0
    Ya = Yc.copy()
    Ca = Cc.copy()
    label = np.arange(B)
    for sweep in range(max_sweeps):
        for b in range(B):
            label[b] = b
        corrected = False
        for j in range(nj):
            p = jp[j]
            c = jc[j]
            same = label[p] == label[c]
            P, Q, Rj = _joint_state_nb(T, p, c, Fp[j], Fc[j])
            d = Q[:3, 3] - P[:3, 3]
            dn = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            r, val = _rotation_value_nb(Rj, ang[j])
            if not (dn <= tmax[j] + tol and val <= 1.0 + tol):
                corrected = True
                if same:
                    sp = _single_nb(p)
                    sc = _single_nb(c)
                else:
                    sp = _members_nb(label, label[p])
                    sc = _members_nb(label, label[c])
                if sweep < target_sweeps:
                    _correct_joint_nb(T, p, c, sp, sc, Fp[j], Fc[j], ang[j], tmax[j],
                                      M, Xc, Yc, Cc, margin)
                else:
                    _anchor_nb(T, sp, Xc, XXc, Ya, Ca)
                    _anchor_nb(T, sc, Xc, XXc, Ya, Ca)
                    _correct_joint_nb(T, p, c, sp, sc, Fp[j], Fc[j], ang[j], tmax[j],
                                      M, Xc, Ya, Ca, margin)
            if not same:
                old = label[c]
                new = label[p]
                for b in range(B):
                    if label[b] == old:
                        label[b] = new
        if not corrected:
            break
        sweeps += 1
    return sweeps


@njit(cache=True)
def _moments_nb(x, y, m, vb, B):
    """Per-bone mass, centroids and centred second moments in two passes over the vertices."""
    M = np.zeros(B)
    Xc = np.zeros((B, 3))
    Yc = np.zeros((B, 3))
    for i in range(len(m)):
        b = vb[i]
        M[b] += m[i]
        for k in range(3):
            Xc[b, k] += m[i] * x[i, k]
            Yc[b, k] += m[i] * y[i, k]
    for b in range(B):
        if M[b] > 0.0:
            for k in range(3):
                Xc[b, k] /= M[b]
                Yc[b, k] /= M[b]
    Cc = np.zeros((B, 3, 3))
    XXc = np.zeros((B, 3, 3))
    syy = np.zeros(B)
    dx = np.empty(3)
    dy = np.empty(3)
    for i in range(len(m)):
        b = vb[i]
        for k in range(3):
            dx[k] = x[i, k] - Xc[b, k]
            dy[k] = y[i, k] - Yc[b, k]
        for k in range(3):
            syy[b] += m[i] * dy[k] * dy[k]
            for l in range(3):
                Cc[b, k, l] += m[i] * dy[k] * dx[l]
                XXc[b, k, l] += m[i] * dx[k] * dx[l]
    return M, Xc, Yc, Cc, XXc, syy


@njit(cache=True)
def _pose_points_nb(x, vb, T):
    out = np.empty_like(x)
    for i in range(len(x)):
        b = vb[i]
        for k in range(3):
            out[i, k] = (T[b, k, 0] * x[i, 0] + T[b, k, 1] * x[i, 1] + T[b, k, 2] * x[i, 2]
                         + T[b, k, 3])
    return out


@njit(cache=True)
def _project_rotations_nb(R, ang):
    out = np.empty_like(R)
    for j in range(len(R)):
        out[j] = _project_rotation_nb(R[j], ang[j])
    return out


@njit(cache=True)
def _closest_points_nb(V, ang):
    out = np.empty_like(V)
    for j in range(len(V)):
        out[j] = _closest_point_nb(V[j], ang[j])
    return out


# ============================================================================ limits
def _angles_array(angles: np.ndarray | JointLimits, n: int | None = None) -> np.ndarray:
    if isinstance(angles, JointLimits):
        angles = angles.angles
    a = np.asarray(angles, dtype=float)
    if a.shape[-2:] != (3, 2):
        raise TemplateError(
            f"limit angles must have shape (3, 2) = [[a+, a-], [b+, b-], [c+, c-]] rad, "
            f"got {a.shape}"
        )
    if np.any(a < 0) or not np.all(np.isfinite(a)):
        raise TemplateError("limit angles must be finite magnitudes >= 0 (rad)")
    if n is not None:
        a = np.broadcast_to(a, (n, 3, 2))
    return a


def _vectors(r: np.ndarray, what: str = "rotation vector") -> np.ndarray:
    r = np.asarray(r, dtype=float)
    if r.shape[-1:] != (3,):
        raise TemplateError(f"a {what} must have 3 components (shape (..., 3)), got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise TemplateError(f"the {what} has non-finite entries")
    return r


def limit_value(r: np.ndarray, angles: np.ndarray | JointLimits) -> float | np.ndarray:
    """The limit function ``f(r) = (r_x/a)^2 + (r_y/b)^2 + (r_z/c)^2`` (dimensionless).

    ``(a, b, c)`` are the maxima of the octant of ``r``: ``angles[k, 0]`` (``a_k+``) where
    ``r_k >= 0``, ``angles[k, 1]`` (``a_k-``) where ``r_k < 0``; maxima below
    :data:`ANGLE_FLOOR` count as the floor. ``r`` (rad) is valid iff ``f(r) <= 1``.
    ``r`` shape (3,) gives a float; (..., 3) with ``angles`` (..., 3, 2) an array.
    """
    r = _vectors(r)
    a = _angles_array(angles)
    e = np.where(r >= 0, a[..., 0], a[..., 1])
    e = np.maximum(e, ANGLE_FLOOR)
    f = np.sum((r / e) ** 2, axis=-1)
    return float(f) if np.ndim(f) == 0 else f


def closest_point_on_limits(v: np.ndarray, angles: np.ndarray | JointLimits) -> np.ndarray:
    """Euclidean closest point to ``v`` (rad, (3,) or (n, 3)) of the limit set ``f <= 1``.

    ``v`` itself when inside (``f(v) <= 1 + 1e-12``). No equivalent-vector handling (see
    :func:`project_rotation`). Newton on the Lagrange multiplier, safeguarded by bisection
    (module docstring).
    """
    v = _vectors(v)
    if v.ndim == 1:
        return _closest_point_nb(v.copy(), np.ascontiguousarray(_angles_array(angles)))
    V = np.ascontiguousarray(v.reshape(-1, 3))
    a = np.ascontiguousarray(_angles_array(angles, len(V)))
    return _closest_points_nb(V, a).reshape(v.shape)


def closest_point_on_limits_reference(v: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Slow reference of :func:`closest_point_on_limits` for one point: plain bisection.

    The closest point keeps the signs of ``v`` (the valid set is convex and symmetric
    under no sign flip, but each coordinate's KKT condition ``x_k (1 + s / e_k^2) = v_k``
    fixes the sign), so with ``e`` picked by the signs of ``v`` it is
    ``x_k = e_k^2 v_k / (s + e_k^2)`` with ``sum (x_k / e_k)^2 = 1``; the sum decreases in
    ``s`` and 200 bisection steps on ``[0, 1e6]`` find it.
    """
    v = np.asarray(v, dtype=float).reshape(3)
    a = np.asarray(angles, dtype=float).reshape(3, 2)
    if limit_value(v, a) <= 1.0:
        return v.copy()
    e = np.where(v >= 0, a[:, 0], a[:, 1])
    zero = e < ANGLE_FLOOR
    e = np.where(zero, 1.0, e)

    def point(s: float) -> np.ndarray:
        return np.where(zero, 0.0, e * e * v / (s + e * e))

    def g(s: float) -> float:
        return float(np.sum(np.where(zero, 0.0, (point(s) / e) ** 2)))

    if g(0.0) <= 1.0:
        return point(0.0)
    lo, hi = 0.0, 1e6
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if g(mid) > 1.0:
            lo = mid
        else:
            hi = mid
    return point(hi)


def project_rotation(r: np.ndarray, angles: np.ndarray | JointLimits) -> np.ndarray:
    """The valid rotation vector nearest the rotation ``r`` (rad, shape (3,)).

    ``r`` unchanged when ``f(r) <= 1`` (to 1e-12); else its equivalent vector
    ``r' = -(2 pi - theta) u`` when that one is valid (the same rotation); else the
    Euclidean closest points ``p`` of the limit set to ``r`` and to ``r'`` are computed and
    the one with the smaller geodesic rotation change ``angle(R(p)^T R(r))`` is returned.
    """
    r = _vectors(r).reshape(3).copy()
    return _project_rotation_nb(r, np.ascontiguousarray(_angles_array(angles)))


def project_rotations(R: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """:func:`project_rotation` of each row of ``R`` (J, 3) with its limits ``angles`` (J, 3, 2)."""
    R = np.ascontiguousarray(_vectors(R).reshape(-1, 3))
    a = np.ascontiguousarray(_angles_array(angles, len(R)))
    return _project_rotations_nb(R, a)


def project_shift(t: np.ndarray, t_max: float) -> np.ndarray:
    """Closest point to the shift ``t`` (mm, (..., 3)) of the ball ``|t| <= t_max``."""
    t = _vectors(t, "shift")
    if not t_max >= 0:
        raise TemplateError(f"maximal shift must be >= 0 mm, got {t_max}")
    n = np.linalg.norm(t, axis=-1, keepdims=True)
    if np.isinf(t_max):
        return t.copy()
    scale = np.where(n > t_max, t_max / np.where(n > 0, n, 1.0), 1.0)
    return t * scale


# ============================================================================ bone fits
@dataclass
class BoneMoments:
    """Per-bone sufficient statistics of a weighted rigid fit ``xr -> y`` (mm, mm^2).

    Stored centred, which is the same information as the raw sums ``M = sum m``,
    ``sum m xr``, ``sum m y``, ``sum m y xr^T``, ``sum m xr xr^T`` but keeps full precision
    for small bones far from the origin:
    ``mass = M``; ``rest_centroid = xbar = sum m xr / M``; ``target_centroid = ybar``;
    ``cross = sum m (y - ybar)(xr - xbar)^T``; ``rest_cross = sum m (xr - xbar)(xr - xbar)^T``;
    ``sq_target = sum m |y - ybar|^2``. Sums are over the vertices of one bone.
    """

    mass: np.ndarray
    rest_centroid: np.ndarray
    target_centroid: np.ndarray
    cross: np.ndarray
    rest_cross: np.ndarray
    sq_target: np.ndarray

    @property
    def raw(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(M, sum m xr, sum m y, sum m y xr^T)``, the raw sums (for kabsch_from_moments)."""
        M = self.mass
        return (M, M[:, None] * self.rest_centroid, M[:, None] * self.target_centroid,
                self.cross + M[:, None, None] * self.target_centroid[:, :, None]
                * self.rest_centroid[:, None, :])

    def fit(self) -> np.ndarray:
        """Each bone's optimal rigid transform (B, 4, 4): ``R = polar(cross)``,
        ``t = ybar - R xbar`` (identity for bones of zero mass)."""
        R = polar_rotation(self.cross)
        R[self.mass <= 0] = np.eye(3)
        t = self.target_centroid - np.einsum("bij,bj->bi", R, self.rest_centroid)
        return rigid_matrix(R, t)

    def error(self, transforms: np.ndarray) -> np.ndarray:
        """``E_b = sum m |R_b xr + t_b - y|^2`` per bone (mass . mm^2), transforms (B, 4, 4).

        ``E = tr(rest_cross) + sq_target - 2 <R, cross> + M |R xbar + t - ybar|^2``.
        """
        R = transforms[:, :3, :3]
        t = transforms[:, :3, 3]
        off = np.einsum("bij,bj->bi", R, self.rest_centroid) + t - self.target_centroid
        E = (np.trace(self.rest_cross, axis1=1, axis2=2) + self.sq_target
             - 2.0 * np.sum(R * self.cross, axis=(1, 2)) + self.mass * np.sum(off * off, axis=1))
        return np.maximum(E, 0.0)

    def rms(self, transforms: np.ndarray) -> float:
        """Mass-weighted RMS distance (mm) of all bones' vertices to their targets."""
        total = float(self.mass.sum())
        return float(np.sqrt(self.error(transforms).sum() / total)) if total > 0 else 0.0


def _masses(template: Template, masses: np.ndarray | None) -> np.ndarray:
    if masses is None:
        return template.vertex_masses()
    m = np.asarray(masses, dtype=float).ravel()
    if m.shape != (template.n_vertices,):
        raise TemplateError(
            f"masses must give one value per template vertex ({template.n_vertices}), "
            f"got {m.shape[0]}"
        )
    if np.any(m < 0) or not np.all(np.isfinite(m)):
        raise TemplateError("vertex masses must be finite and >= 0")
    return m


def _targets(template: Template, targets: np.ndarray) -> np.ndarray:
    y = np.asarray(targets, dtype=float)
    if y.shape != (template.n_vertices, 3):
        raise TemplateError(
            f"targets must be one 3-D point per template vertex, shape "
            f"({template.n_vertices}, 3), got {y.shape}"
        )
    if not np.all(np.isfinite(y)):
        raise TemplateError("targets have non-finite (NaN/inf) coordinates: remove or fill them")
    return y


def bone_moments(template: Template, targets: np.ndarray,
                 masses: np.ndarray | None = None) -> BoneMoments:
    """Sufficient statistics of each bone's fit of ``template.rest`` to ``targets`` (N, 3).

    Two passes over the vertices (a numba loop); nothing later touches them.
    """
    y = np.ascontiguousarray(_targets(template, targets))
    m = np.ascontiguousarray(_masses(template, masses))
    M, Xc, Yc, Cc, XXc, syy = _moments_nb(np.ascontiguousarray(template.rest), y, m,
                                          template.vertex_bone, template.n_bones)
    return BoneMoments(mass=M, rest_centroid=Xc, target_centroid=Yc, cross=Cc, rest_cross=XXc,
                       sq_target=syy)


def bone_transforms_from_targets(template: Template, targets: np.ndarray,
                                 masses: np.ndarray | None = None) -> np.ndarray:
    """Per-bone optimal rigid transforms (B, 4, 4), rest -> posed, fitting ``targets`` (mm).

    Mass-weighted Horn/Kabsch from per-bone moments (no reflection); ``masses`` default to
    the template's lumped vertex areas.
    """
    return bone_moments(template, targets, masses).fit()


def _check_transforms(template: Template, T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (template.n_bones, 4, 4):
        raise TemplateError(
            f"bone transforms must have shape ({template.n_bones}, 4, 4), one per bone, "
            f"got {T.shape}"
        )
    return T


#: Without DoF names on any joint, an axis whose larger maximum is below this is fixed.
ACTIVE_AXIS_RAD = np.radians(5.0)


def active_axes(template: Template) -> np.ndarray:
    """(J, 3) bool: the rotation axes of each joint that move.

    When any joint of the template names a DoF (``joint.dofs``: MJCF hinges, OpenSim
    coordinates) an axis is active iff it carries a name and a positive maximum;
    otherwise iff its larger maximum exceeds :data:`ACTIVE_AXIS_RAD`.
    """
    out = np.zeros((len(template.joints), 3), dtype=bool)
    labelled = any(d is not None for j in template.joints for d in j.dofs)
    for j, joint in enumerate(template.joints):
        ang = joint.limits.angles
        if labelled:
            dofs = (list(joint.dofs) + [None] * 3)[:3]
            out[j] = [dofs[k] is not None and ang[k].max() > 0 for k in range(3)]
        else:
            out[j] = ang.max(axis=1) > ACTIVE_AXIS_RAD
    return out


def rigid_groups(template: Template) -> np.ndarray:
    """(B,) int group label of each bone: bones joined by joints without an active axis
    (:func:`active_axes`; welds, MyoHand's carpals) share a label, labels ``0..G-1``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    B = template.n_bones
    fixed = [(template.bone_index(j.parent), template.bone_index(j.child))
             for j, act in zip(template.joints, active_axes(template), strict=True)
             if not act.any()]
    ij = np.asarray(fixed, dtype=np.int64).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(ij)), (ij[:, 0], ij[:, 1])), shape=(B, B))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def central_root(template: Template) -> int:
    """The heaviest bone of the *central* rigid group (:func:`rigid_groups`): the group
    ``g`` minimising ``sum_b d(g, b)``, ``d`` the number of moving joints between group
    ``g`` and bone ``b`` (each bone counts once, a phalanx as much as a femur). MyoHand's
    palm (carpals and metacarpals), not its forearm: an articulated fit rooted there
    hangs the fewest joints between the root and the bones."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import shortest_path

    label = rigid_groups(template)
    G = int(label.max()) + 1
    mass = template.bone_masses()
    ij = np.asarray([(label[template.bone_index(j.parent)], label[template.bone_index(j.child)])
                     for j in template.joints], dtype=np.int64).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(ij)), (ij[:, 0], ij[:, 1])), shape=(G, G)).tocsr()
    graph.setdiag(0)
    hops = shortest_path(graph, directed=False, unweighted=True)  # (G, G), inf: unjoined
    bones_per_group = np.bincount(label, minlength=G)
    cost = np.where(np.isfinite(hops), hops, G) @ bones_per_group
    centre = int(np.argmin(cost))
    return int(np.argmax(np.where(label == centre, mass, -np.inf)))


class JointArrays(NamedTuple):
    """The joints of a template as arrays, one row per joint in template order (mm, rad)."""

    parent: np.ndarray  #: (J,) int64 parent bone indices
    child: np.ndarray  #: (J,) int64 child bone indices
    parent_frames: np.ndarray  #: (J, 4, 4) rest parent frames ``pT_rest``
    child_frames: np.ndarray  #: (J, 4, 4) rest child frames ``cT_rest``
    angles: np.ndarray  #: (J, 3, 2) angle maxima (rad), as :attr:`JointLimits.angles`
    shift_max: np.ndarray  #: (J,) maximal shifts ``t_max`` (mm)


def joint_arrays(template: Template) -> JointArrays:
    """Per joint: parent/child bone indices, rest frames (J, 4, 4), angles (J, 3, 2), t_max.

    A :class:`JointArrays` (a named tuple: ``jp, jc, Fp, Fc, ang, tmax = joint_arrays(t)``
    works). Raises :class:`TemplateError` when a joint names an unknown bone or frame.
    """
    nj = len(template.joints)
    jp = np.empty(nj, dtype=np.int64)
    jc = np.empty(nj, dtype=np.int64)
    Fp = np.empty((nj, 4, 4))
    Fc = np.empty((nj, 4, 4))
    ang = np.empty((nj, 3, 2))
    tmax = np.empty(nj)
    index = {name: b for b, name in enumerate(template.bone_names)}
    for j, joint in enumerate(template.joints):
        try:
            jp[j] = index[joint.parent]
            jc[j] = index[joint.child]
            Fp[j] = template.frames[joint.parent_frame].matrix
            Fc[j] = template.frames[joint.child_frame].matrix
        except KeyError as err:
            raise TemplateError(
                f"joint {joint.name!r} names an unknown bone or frame {err}: run "
                "template.validate() for details"
            ) from None
        ang[j] = joint.limits.angles
        tmax[j] = joint.limits.shift
    return JointArrays(jp, jc, Fp, Fc, ang, tmax)


def joint_state(template: Template, bone_transforms: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Shifts (J, 3) (mm) and principal rotation vectors (J, 3) (rad, ``|r| <= pi``).

    Each joint's ``J = pT^-1 cT`` with the frames moved by their bones' transforms,
    ``pT = T_p . pT_rest``; the shift is ``pR^T (ct - pt)`` in the parent frame.
    """
    T = _check_transforms(template, bone_transforms)
    if not template.joints:
        return np.zeros((0, 3)), np.zeros((0, 3))
    jp, jc, Fp, Fc, _, _ = joint_arrays(template)
    P = T[jp] @ Fp
    Q = T[jc] @ Fc
    Jm = invert(P) @ Q
    return Jm[:, :3, 3].copy(), matrix_to_rotvec(Jm[:, :3, :3])


def joint_angles(template: Template, bone_transforms: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vectors (J, 3) rad and shifts (J, 3) mm of posed bones, in FK's convention.

    The inverse of :func:`forward_kinematics`: ``[R(r), t] = J_rest^-1 J`` with
    ``J = pT^-1 cT`` from the frames moved by the bones' transforms and
    ``J_rest = pT_rest^-1 cT_rest``, so ``forward_kinematics(template, r, t)`` gives the
    pose back (up to the root's transform and joints off the spanning tree). Unlike
    :func:`joint_state` (``J`` itself), the rotation is relative to the rest joint.
    """
    T = np.asarray(bone_transforms, dtype=float)
    if not template.joints:
        return np.zeros((0, 3)), np.zeros((0, 3))
    jp, jc, Fp, Fc, _, _ = joint_arrays(template)
    J_rest = invert(Fp) @ Fc
    J = invert(T[jp] @ Fp) @ (T[jc] @ Fc)
    D = invert(J_rest) @ J
    return matrix_to_rotvec(D[:, :3, :3]), D[:, :3, 3].copy()


def representative_rotvecs(rotvecs: np.ndarray, ang: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Per joint, the rotation vector (of ``r``, ``r'``) with the smaller limit value.

    ``rotvecs`` (J, 3) rad and ``ang`` (J, 3, 2) the joints' angle maxima. Of the two
    vectors of each rotation, ``r = theta u`` and ``r' = -(2 pi - theta) u``
    (:func:`skelmorph.geometry.rotations.equivalent_rotvec`), keeps the one with the
    smaller ``f`` (:func:`limit_value`; ``r`` on ties), so a valid joint shows its valid
    vector. Returns ``(rotvecs (J, 3), f (J,))``.
    """
    alt = equivalent_rotvec(rotvecs)
    f1 = limit_value(rotvecs, ang)
    f2 = limit_value(alt, ang)
    use_alt = f2 < f1
    return np.where(use_alt[:, None], alt, rotvecs), np.where(use_alt, f2, f1)


# ============================================================================ constrained pose
@dataclass
class PoseResult:
    """Outcome of :func:`constrain_pose` (mm, rad).

    Attributes
    ----------
    positions : (N, 3)
        ``template.rest`` posed by the final bone transforms.
    bone_transforms : (B, 4, 4)
        Rest -> posed, after the constraints.
    rotvecs, shifts : (J, 3)
        Final joint rotation vectors (the one of ``r``, ``r'`` with the smaller limit
        value, so a valid joint shows its valid vector) and shifts (parent frame, mm).
    valid : (J,) bool
        Angle and shift within limits (to ``tol``).
    sweeps : int
        Sweeps that corrected at least one joint (0: the fits were already valid).
    limit_values : (J,)
        ``f(r)`` of ``rotvecs`` (<= 1 is valid).
    initial_transforms : (B, 4, 4)
        The unconstrained per-bone rigid fits.
    rms_initial, rms : float
        Mass-weighted RMS distance (mm) to the targets before and after the constraints.
    joint_names : list of str
    """

    positions: np.ndarray
    bone_transforms: np.ndarray
    rotvecs: np.ndarray
    shifts: np.ndarray
    valid: np.ndarray
    sweeps: int
    limit_values: np.ndarray
    initial_transforms: np.ndarray | None = None
    rms_initial: float = float("nan")
    rms: float = float("nan")
    joint_names: list[str] = field(default_factory=list)

    @property
    def angles_deg(self) -> np.ndarray:
        """Joint rotation vectors in degrees, (J, 3)."""
        return np.degrees(self.rotvecs)

    @property
    def all_valid(self) -> bool:
        return bool(np.all(self.valid))

    def frames(self, template: Template) -> dict[str, np.ndarray]:
        """Every frame of ``template`` moved by its bone's final transform (4x4, mm)."""
        index = {name: b for b, name in enumerate(template.bone_names)}
        return {name: self.bone_transforms[index[f.bone]] @ f.matrix
                for name, f in template.frames.items()}


def _validity(template: Template, T: np.ndarray, ang: np.ndarray, tmax: np.ndarray, tol: float):
    shifts, rotvecs = joint_state(template, T)
    rotvecs, values = representative_rotvecs(rotvecs, ang)
    valid = (values <= 1.0 + tol) & (np.linalg.norm(shifts, axis=1) <= tmax + tol)
    return shifts, rotvecs, values, valid


def frames_pose(template: Template, tol: float = 1e-6) -> PoseResult:
    """The joint states of ``template``'s frames as they stand (``J = pT^-1 cT``; bones
    where they are: identity transforms, ``positions = rest``) with their validity:
    rotation ``f(r) <= 1 + tol`` (``r`` or ``r'``), shift ``<= t_max + tol`` (mm)."""
    identity = np.tile(np.eye(4), (template.n_bones, 1, 1))
    arr = joint_arrays(template)
    shifts, rotvecs, values, valid = _validity(template, identity, arr.angles,
                                               arr.shift_max, tol)
    return PoseResult(positions=template.rest.copy(), bone_transforms=identity,
                      rotvecs=rotvecs, shifts=shifts, valid=valid, sweeps=0,
                      limit_values=values, joint_names=[j.name for j in template.joints])


def joints_within_limits(template: Template, tol: float = 1e-6) -> np.ndarray:
    """(J,) bool: each joint of ``template``'s frames as they stand within its limits
    (:func:`frames_pose`) — e.g. a registration's returned model."""
    return frames_pose(template, tol).valid


def project_joint_frames(template: Template) -> dict[str, np.ndarray]:
    """Child frames (name -> 4x4) that put every joint of ``template``'s frames as they stand
    at its projection into the limits: ``cT' = pT [R(proj r), proj t]``
    (:func:`project_rotation`, :func:`project_shift`); valid joints keep their frames.

    Exact and local when each frame serves one joint (MJCF, OpenSim and native MyoHand /
    dog models: a parent and a child frame per joint): moving a child frame changes no
    other joint and no bone. Raises :class:`TemplateError` when a frame serves several.
    """
    names = [j.child_frame for j in template.joints] + [j.parent_frame
                                                        for j in template.joints]
    if len(set(names)) < len(names):
        raise TemplateError("project_joint_frames: a frame serves several joints; use "
                            "constrain_pose to place the bones within the limits instead")
    if not template.joints:
        return {}
    arr = joint_arrays(template)
    shifts, rotvecs = joint_state(template, np.tile(np.eye(4), (template.n_bones, 1, 1)))
    r = project_rotations(rotvecs, arr.angles)
    t = np.stack([project_shift(s, m) for s, m in zip(shifts, arr.shift_max, strict=True)])
    J = rigid_matrix(rotvec_to_matrix(r), t)
    out = arr.parent_frames @ J
    return {j.child_frame: out[k] for k, j in enumerate(template.joints)}


def constrain_pose(template: Template, targets: np.ndarray, *, masses: np.ndarray | None = None,
                   max_sweeps: int = 20, tol: float = 1e-6,
                   target_sweeps: int = 1, margin: float = 1e-3) -> PoseResult:
    """Per-bone rigid transforms that fit ``targets`` (N, 3) within the joint limits (mm).

    Method.md section 5 with the choices of the module docstring: per-bone mass-weighted
    rigid fits, then sweeps over the joints in order correcting each invalid one by
    (a) the mass-split translation, (b) optimal rotations about the joint centres and
    projection of the joint rotation (the lighter side re-placed), (c) the optimal rigid
    transform of both sides as one body; until every joint is valid or ``max_sweeps``.

    Parameters
    ----------
    template : the skeleton; its joints' frames are at rest.
    targets : (N, 3) goal positions of ``template.rest`` (mm).
    masses : (N,) vertex weights (default: lumped areas, :meth:`Template.vertex_masses`).
    max_sweeps : at most this many sweeps over the joints.
    tol : a joint is valid when ``f(r) <= 1 + tol`` (for ``r`` or ``r'``) and
        ``|t| <= t_max + tol`` (mm).
    target_sweeps : sweeps that minimise the error to the targets; later ones make minimal
        changes (alternating projections).
    margin : corrections aim this far (relative) inside the limits.
    """
    if max_sweeps < 0:
        raise TemplateError(f"max_sweeps must be >= 0, got {max_sweeps}")
    if not tol >= 0:
        raise TemplateError(f"tol must be >= 0, got {tol}")
    if not 0 <= margin < 1:
        raise TemplateError(f"margin must lie in [0, 1), got {margin}")
    mo = bone_moments(template, targets, masses)
    T0 = mo.fit()
    T = np.ascontiguousarray(T0.copy())
    names = [j.name for j in template.joints]
    sweeps = 0
    if template.joints:
        jp, jc, Fp, Fc, ang, tmax = joint_arrays(template)
        sweeps = int(_sweeps_nb(T, mo.mass, mo.rest_centroid, mo.target_centroid, mo.cross,
                                mo.rest_cross, jp, jc, Fp, Fc, ang, tmax,
                                float(tol), int(max_sweeps), int(target_sweeps),
                                float(margin)))
        shifts, rotvecs, values, valid = _validity(template, T, ang, tmax, tol)
    else:
        shifts = rotvecs = np.zeros((0, 3))
        values = np.zeros(0)
        valid = np.zeros(0, dtype=bool)
    return PoseResult(
        positions=posed_positions(template, T), bone_transforms=T, rotvecs=rotvecs,
        shifts=shifts, valid=valid, sweeps=sweeps, limit_values=values,
        initial_transforms=T0, rms_initial=mo.rms(T0), rms=mo.rms(T), joint_names=names)


# ============================================================================ kinematics
def posed_positions(template: Template, bone_transforms: np.ndarray) -> np.ndarray:
    """``template.rest`` moved bone by bone: ``x_i = R_b(i) xr_i + t_b(i)`` (N, 3), mm."""
    T = np.ascontiguousarray(_check_transforms(template, bone_transforms))
    return _pose_points_nb(np.ascontiguousarray(template.rest), template.vertex_bone, T)


def posed_template(template: Template, bone_transforms: np.ndarray) -> Template:
    """A copy whose rest (and current) positions are posed and whose frames moved with them.

    Frames follow their bone's transform exactly; non-bone ``surfaces`` are left as they are.
    """
    T = _check_transforms(template, bone_transforms)
    out = template.copy()
    out.rest = posed_positions(template, T)
    out.current = out.rest.copy()
    index = {name: b for b, name in enumerate(template.bone_names)}
    for f in out.frames.values():
        f.matrix = T[index[f.bone]] @ f.matrix
    return out


def _default_root(template: Template) -> int:
    children = {j.child for j in template.joints}
    candidates = [b for b, name in enumerate(template.bone_names) if name not in children]
    if not candidates:
        return 0
    mass = template.bone_masses()
    return max(candidates, key=lambda b: mass[b])


class SpanningForest(NamedTuple):
    """The breadth-first spanning forest of the joint graph (:func:`spanning_forest`)."""

    order: list[int]  #: tree joint indices, in the order forward kinematics visits them
    parent_known: list[bool]  #: per ``order`` entry: reached from its parent bone
    root: int  #: the root bone index of the first tree
    off_tree: list[int]  #: joints that close cycles (sorted)
    roots: list[int]  #: the root bone of each tree, ``roots[0] == root``


def spanning_forest(template: Template, root: str | int | None = None) -> SpanningForest:
    """Breadth-first spanning forest of the joint graph, as forward kinematics walks it.

    From ``root`` (a bone name or index; default the heaviest bone that is never a
    joint's child, else bone 0) joints are taken breadth first, each bone's joints in
    template order; a joint whose other bone is already reached closes a cycle
    (``off_tree``). Bones not connected to the root get their own trees, heaviest
    unreached bone first. ``parent_known[k]`` says whether joint ``order[k]`` was
    reached from its parent bone (else from its child: forward kinematics then inverts).
    """
    B = template.n_bones
    if root is None:
        r0 = _default_root(template)
    elif isinstance(root, str):
        r0 = template.bone_index(root)
    else:
        r0 = int(root)
        if not 0 <= r0 < B:
            raise TemplateError(f"root bone index {r0} is outside 0..{B - 1}")
    index = {name: b for b, name in enumerate(template.bone_names)}
    adj: list[list[tuple[int, int]]] = [[] for _ in range(B)]
    for j, joint in enumerate(template.joints):
        p, c = index[joint.parent], index[joint.child]
        adj[p].append((j, c))
        adj[c].append((j, p))
    visited = np.zeros(B, dtype=bool)
    used = np.zeros(len(template.joints), dtype=bool)
    order: list[int] = []
    parent_known: list[bool] = []
    off: list[int] = []
    roots: list[int] = []
    mass = None
    start = r0
    while True:
        roots.append(start)
        visited[start] = True
        queue = deque([start])
        while queue:
            b = queue.popleft()
            for j, other in adj[b]:
                if used[j]:
                    continue
                used[j] = True
                if visited[other]:
                    off.append(j)
                    continue
                visited[other] = True
                order.append(j)
                parent_known.append(index[template.joints[j].parent] == b)
                queue.append(other)
        if visited.all():
            break
        if mass is None:
            mass = template.bone_masses()
        rest = np.flatnonzero(~visited)
        start = int(rest[np.argmax(mass[rest])])
    return SpanningForest(order, parent_known, r0, sorted(off), roots)


def spanning_tree(template: Template, root: str | int | None = None
                  ) -> tuple[list[int], int, list[int]]:
    """Breadth-first spanning tree of the joint graph.

    Returns ``(order, root, off_tree)``: tree joint indices in the order forward kinematics
    visits them, the root bone index (default: the heaviest bone that is never a joint's
    child, else bone 0) and the joints that close cycles (ignored by forward kinematics).
    Bones not connected to the root get their own trees (their joints follow in ``order``).
    :func:`spanning_forest` gives the whole forest (directions, the roots of every tree).
    """
    order, _, r0, off, _ = spanning_forest(template, root)
    return order, r0, off


def _per_joint(template: Template, values, what: str) -> np.ndarray:
    nj = len(template.joints)
    out = np.zeros((nj, 3))
    if values is None:
        return out
    if isinstance(values, Mapping):
        index = {j.name: k for k, j in enumerate(template.joints)}
        for name, v in values.items():
            if name not in index:
                raise TemplateError(
                    f"unknown joint {name!r} in {what}; the template's joints are: "
                    f"{', '.join(index)}"
                )
            out[index[name]] = _vectors(np.asarray(v, dtype=float).reshape(3), what)
        return out
    arr = _vectors(np.asarray(values, dtype=float), what)
    if arr.shape != (nj, 3):
        raise TemplateError(f"{what} must have shape ({nj}, 3), one row per joint, got {arr.shape}")
    return arr.copy()


def forward_kinematics(template: Template, rotvecs, shifts=None, *,
                       root: str | int | None = None,
                       root_transform: np.ndarray | None = None) -> np.ndarray:
    """Bone transforms (B, 4, 4), rest -> posed, from joint rotations set relative to rest.

    ``rotvecs``: (J, 3) rad, or a mapping joint name -> (3,) (missing joints stay at rest);
    ``shifts`` likewise in mm (default 0). Each tree joint becomes
    ``J_new = J_rest . [[R(r), t], [0, 1]]`` with ``J_rest = pT_rest^-1 cT_rest``; going
    from the root (transform ``root_transform``, default identity) to the leaves, a child
    gets ``T_c = T_p pT_rest J_new cT_rest^-1`` (a parent reached from its child the inverse
    relation). Off-tree joints (cycles) are ignored; :func:`spanning_tree` lists them.
    With all rotations and shifts 0 every transform is the identity.
    """
    r = _per_joint(template, rotvecs, "rotation vectors")
    t = _per_joint(template, shifts, "shifts")
    order, parent_known, _, _, roots = spanning_forest(template, root)
    T = np.tile(np.eye(4), (template.n_bones, 1, 1))
    if root_transform is not None:
        G = np.asarray(root_transform, dtype=float)
        if G.shape != (4, 4):
            raise TemplateError(f"root_transform must be a 4x4 matrix, got {G.shape}")
        T[roots[0]] = G
    if not template.joints:
        return T
    jp, jc, Fp, Fc, _, _ = joint_arrays(template)
    J_rest = invert(Fp) @ Fc
    J_new = J_rest @ rigid_matrix(rotvec_to_matrix(r), t)
    Fp_inv = invert(Fp)
    Fc_inv = invert(Fc)
    for j, pk in zip(order, parent_known, strict=True):
        if pk:
            T[jc[j]] = T[jp[j]] @ Fp[j] @ J_new[j] @ Fc_inv[j]
        else:
            T[jp[j]] = T[jc[j]] @ Fc[j] @ invert(J_new[j]) @ Fp_inv[j]
    return T


# ============================================================================ limit overrides
def load_limit_overrides(path: str | Path) -> dict[str, JointLimits]:
    """Joint limits from a TOML file, one table per joint (degrees, mm)::

        [wrist]
        angles_deg = [[70, 80], [20, 30], [2, 2]]   # [[a+, a-], [b+, b-], [c+, c-]]
        shift_mm = 1.0

    Either key may be left out: its entries are NaN in the returned :class:`JointLimits`,
    meaning "keep the template's value" for :func:`apply_limit_overrides`.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise TemplateError(f"limit override file not found: {path}") from None
    except tomllib.TOMLDecodeError as err:
        raise TemplateError(f"{path}: not valid TOML ({err})") from None
    out: dict[str, JointLimits] = {}
    for name, table in data.items():
        if not isinstance(table, dict):
            raise TemplateError(
                f"{path}: {name!r} must be a table [{name}] with angles_deg and/or shift_mm"
            )
        unknown = set(table) - {"angles_deg", "shift_mm"}
        if unknown:
            raise TemplateError(
                f"{path}: joint {name!r} has unknown keys {sorted(unknown)}; "
                "use angles_deg = [[a+, a-], [b+, b-], [c+, c-]] and shift_mm"
            )
        angles = np.full((3, 2), np.nan)
        if "angles_deg" in table:
            try:
                a = np.asarray(table["angles_deg"], dtype=float)
            except (TypeError, ValueError):
                a = np.zeros(0)
            if a.shape != (3, 2) or np.any(a < 0) or np.any(a > 180) or not np.all(
                    np.isfinite(a)):
                raise TemplateError(
                    f"{path}: joint {name!r}: angles_deg must be [[a+, a-], [b+, b-], "
                    "[c+, c-]], six magnitudes in [0, 180] degrees"
                )
            angles = np.radians(a)
        shift = np.nan
        if "shift_mm" in table:
            s = table["shift_mm"]
            if isinstance(s, bool) or not isinstance(s, int | float) or not s >= 0:
                raise TemplateError(f"{path}: joint {name!r}: shift_mm must be a number >= 0")
            shift = float(s)
        out[name] = JointLimits(angles=angles, shift=shift)
    return out


def apply_limit_overrides(template: Template, overrides: Mapping[str, JointLimits]) -> Template:
    """A copy of ``template`` with the given joints' limits replaced (NaN entries kept)."""
    out = template.copy()
    by_name = {j.name: j for j in out.joints}
    for name, lim in overrides.items():
        if name not in by_name:
            raise TemplateError(
                f"limit override for unknown joint {name!r}; the template's joints are: "
                f"{', '.join(by_name)}"
            )
        joint = by_name[name]
        angles = np.asarray(lim.angles, dtype=float).reshape(3, 2)
        angles = np.where(np.isnan(angles), joint.limits.angles, angles)
        shift = joint.limits.shift if np.isnan(lim.shift) else float(lim.shift)
        new = JointLimits(angles=angles, shift=shift)
        new.validate(name)
        joint.limits = new
    return out


def describe_limits(template: Template) -> list[dict]:
    """One dict per joint (degrees, mm) for reports and the command line."""
    rows = []
    for j in template.joints:
        deg = np.degrees(j.limits.angles)
        rows.append({
            "joint": j.name,
            "parent": j.parent,
            "child": j.child,
            "angles_deg": deg.round(6).tolist(),
            "shift_mm": float(j.limits.shift),
            "dofs": list(j.dofs),
            "locked_axes": [k for k in range(3) if np.all(j.limits.angles[k] < np.radians(1e-3))],
        })
    return rows
