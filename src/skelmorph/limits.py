"""Joint limits: ellipsoidal angle limits, shift limits, their projection (method.md 5, paper 3.5).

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

Limit overrides (:func:`load_limit_overrides`) replace a template's limits from a TOML file.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import njit

from .geometry.rotations import equivalent_rotvec, equivalent_rotvec_nb, rotation_distance_nb
from .model import JointLimits, Template, TemplateError

ANGLE_FLOOR = 1e-9  # rad: maxima below this are treated as 0 (locked axis)
_VALID_EPS = 1e-12  # project_rotation returns its input when f(r) <= 1 + this


# ============================================================================ numba kernels
@njit(cache=True)
def limit_value_nb(v, ang):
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
    if limit_value_nb(v, ang) <= 1.0 + _VALID_EPS:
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
    val = limit_value_nb(x, ang)
    if val > 1.0:  # rounding: pull onto the surface along the ray (a ~1e-16 relative change)
        sc = 1.0 / np.sqrt(val)
        for k in range(3):
            x[k] *= sc
    return x


@njit(cache=True)
def project_rotation_nb(r, ang):
    if limit_value_nb(r, ang) <= 1.0 + _VALID_EPS:
        return r.copy()
    r2 = equivalent_rotvec_nb(r)
    if limit_value_nb(r2, ang) <= 1.0 + _VALID_EPS:
        return r2
    p1 = _closest_point_nb(r, ang)
    p2 = _closest_point_nb(r2, ang)
    if rotation_distance_nb(p1, r) <= rotation_distance_nb(p2, r):
        return p1
    return p2


@njit(cache=True)
def _project_rotations_nb(R, ang):
    out = np.empty_like(R)
    for j in range(len(R)):
        out[j] = project_rotation_nb(R[j], ang[j])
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


def _kernel_array(a: np.ndarray) -> np.ndarray:
    """``a`` as the kernels take it: float64, C-contiguous, writable (a copy when read-only),
    so each kernel is compiled for one array type only (read-only arrays are another)."""
    return np.require(a, dtype=np.float64, requirements=["C", "W"])


def as_vectors(r: np.ndarray, what: str = "rotation vector") -> np.ndarray:
    """``r`` as a float array of 3-vectors (..., 3); a one-line error if not, or not finite."""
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
    r = as_vectors(r)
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
    v = as_vectors(v)
    if v.ndim == 1:
        return _closest_point_nb(v.copy(), _kernel_array(_angles_array(angles)))
    V = np.ascontiguousarray(v.reshape(-1, 3))
    a = _kernel_array(_angles_array(angles, len(V)))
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
    r = as_vectors(r).reshape(3).copy()
    return project_rotation_nb(r, _kernel_array(_angles_array(angles)))


def project_rotations(R: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """:func:`project_rotation` of each row of ``R`` (J, 3) with its limits ``angles`` (J, 3, 2)."""
    R = np.ascontiguousarray(as_vectors(R).reshape(-1, 3))
    a = _kernel_array(_angles_array(angles, len(R)))
    return _project_rotations_nb(R, a)


def project_shift(t: np.ndarray, t_max: float) -> np.ndarray:
    """Closest point to the shift ``t`` (mm, (..., 3)) of the ball ``|t| <= t_max``."""
    t = as_vectors(t, "shift")
    if not t_max >= 0:
        raise TemplateError(f"maximal shift must be >= 0 mm, got {t_max}")
    n = np.linalg.norm(t, axis=-1, keepdims=True)
    if np.isinf(t_max):
        return t.copy()
    scale = np.where(n > t_max, t_max / np.where(n > 0, n, 1.0), 1.0)
    return t * scale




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
