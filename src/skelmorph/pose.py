"""The constrained skeleton pose (method.md 5, paper 3.5): bones moved rigidly into the limits.

The limits themselves and their projection live in :mod:`skelmorph.limits`; the joint graph
and forward kinematics in :mod:`skelmorph.skeleton`.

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
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .geometry.rigid import apply_per_label, per_label_kabsch
from .geometry.rotations import (
    equivalent_rotvec_nb,
    matrix_to_rotvec_nb,
    polar_rotation,
    polar_rotation_nb,
    rigid_matrix,
    rotvec_to_matrix,
    rotvec_to_matrix_nb,
)
from .limits import (
    joint_arrays,
    limit_value_nb,
    project_rotation_nb,
    project_rotations,
    project_shift,
    representative_rotvecs,
)
from .model import Template, TemplateError
from .skeleton import joint_state, posed_positions


# ============================================================================ numba kernels
@njit(cache=True)
def _joint_state_nb(T, p, c, Fp, Fc):
    """World joint frames ``P = T_p Fp``, ``Q = T_c Fc`` and ``J``'s rotation ``pR^T cR``."""
    P = T[p] @ Fp
    Q = T[c] @ Fc
    Rj = np.ascontiguousarray(P[:3, :3]).T @ np.ascontiguousarray(Q[:3, :3])
    return P, Q, Rj


@njit(cache=True)
def _rotation_value_nb(Rj, ang):
    r = matrix_to_rotvec_nb(Rj)
    v1 = limit_value_nb(r, ang)
    v2 = limit_value_nb(equivalent_rotvec_nb(r), ang)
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
    _turn_side_nb(T, side, polar_rotation_nb(H), centre)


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
    R = polar_rotation_nb(H)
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
        Rs = rotvec_to_matrix_nb(project_rotation_nb(r, ang * (1.0 - margin)))
        pR = np.ascontiguousarray(P[:3, :3])
        cR = np.ascontiguousarray(Q[:3, :3])
        # re-place the lighter side so that the joint takes the projection; W is made an
        # exact rotation (polar) so that rounding in pR, cR is not amplified sweep by sweep
        if Mc <= Mp:
            _turn_side_nb(T, sc, polar_rotation_nb((pR @ Rs) @ cR.T), Q[:3, 3].copy())
        else:
            _turn_side_nb(T, sp, polar_rotation_nb((cR @ Rs.T) @ pR.T), P[:3, 3].copy())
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


# ============================================================================ inside a registration


def constrain_positions(template: Template, x: np.ndarray, masses: np.ndarray
                        ) -> tuple[np.ndarray, PoseResult]:
    """Constrained pose of the current positions ``x`` (N, 3) mm: (corrected x, PoseResult).

    Each bone's correction ``D_b = T_constrained T_fit^-1`` is applied to its current
    (deformed) vertices, so the elastic shape is kept and only the pose changes.
    """
    fit = per_label_kabsch(template.rest, x, masses, template.vertex_bone, template.n_bones)
    res = constrain_pose(template, x, masses=masses)
    D = res.bone_transforms @ np.linalg.inv(fit)
    return apply_per_label(D, template.vertex_bone, x), res


def place_frames_within_limits(result: Template, x: np.ndarray, masses: np.ndarray
                               ) -> PoseResult:
    """Move ``result``'s joint frames into the limits (in place); their PoseResult.

    Per joint (:func:`project_joint_frames`) when each frame serves one
    joint, else by the constrained pose of the bones' frames."""
    try:
        moved = project_joint_frames(result)
        sweeps = 0
    except TemplateError:  # frames shared by joints: move whole bones' frames
        res = constrain_pose(result, x, masses=masses)
        moved, sweeps = res.frames(result), res.sweeps
    for name, matrix in moved.items():
        result.frames[name].matrix = matrix
    out = frames_pose(result)
    out.sweeps = sweeps
    return out
