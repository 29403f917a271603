"""Knee and ankle joints from the articular surfaces (skelmorph.musculoskeletal.joint_geometry):
the sphere and cylinder fits against exact shapes with noise and a slow reference, the
template's articular regions, and the identity case."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph.model import TemplateError
from skelmorph.musculoskeletal import joint_geometry as jg


def _cylinder_points(rng, centre, axis, radius, n=400, half_length=20.0, arc=(0.0, 2.0)):
    """Points on a cylinder patch: angles in ``arc`` (rad), heights in +-half_length."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    B = jg.orthonormal(axis)
    t = rng.uniform(*arc, n)
    h = rng.uniform(-half_length, half_length, n)
    radial = np.cos(t)[:, None] * B[0] + np.sin(t)[:, None] * B[1]
    return centre + h[:, None] * axis + radius * radial, radial


def test_sphere_fit_recovers_an_exact_sphere_with_noise():
    rng = np.random.default_rng(0)
    c, r = np.array([10.0, -40.0, 900.0]), 24.0
    d = rng.normal(size=(300, 3))
    d = d[d[:, 2] > 0]  # a hemisphere (a femoral head is not a whole sphere)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    X = c + r * d
    c0, r0, rms0 = jg.fit_sphere(X)
    assert np.abs(c0 - c).max() < 1e-8 and abs(r0 - r) < 1e-8 and rms0 < 1e-8
    c1, r1, rms1 = jg.fit_sphere(X + rng.normal(0.0, 0.2, X.shape))
    assert np.linalg.norm(c1 - c) < 0.15 and abs(r1 - r) < 0.1
    assert 0.1 < rms1 < 0.3
    with pytest.raises(TemplateError):
        jg.fit_sphere(X[:3])


def _slow_cylinder(X, axis0, step_deg=0.25, span_deg=6.0):
    """Slow obvious reference: every axis on a grid of directions within span_deg of
    axis0; for each, the algebraic circle of the projected points refined by minimising the
    radial residual's spread; the best axis by the residual's RMS."""
    best = None
    B = jg.orthonormal(axis0)
    for u in np.arange(-span_deg, span_deg + 1e-9, step_deg):
        for v in np.arange(-span_deg, span_deg + 1e-9, step_deg):
            a = axis0 + np.tan(np.radians(u)) * B[0] + np.tan(np.radians(v)) * B[1]
            a /= np.linalg.norm(a)
            P = jg.orthonormal(a)
            c2, _ = jg.fit_circle(X @ P.T)
            rho = np.linalg.norm(X @ P.T - c2, axis=1)
            rms = np.sqrt(np.mean((rho - rho.mean()) ** 2))
            if best is None or rms < best[0]:
                best = (rms, a, c2 @ P, rho.mean())
    return best


def test_cylinder_fit_recovers_an_exact_cylinder_from_a_patch_with_noise():
    rng = np.random.default_rng(1)
    c = np.array([-80.0, 55.0, 517.0])
    axis = np.array([0.98, -0.1, 0.17])
    axis /= np.linalg.norm(axis)
    X, radial = _cylinder_points(rng, c, axis, 22.0, arc=(-0.5, 2.2))  # a condyle-like arc
    exact = jg.fit_cylinder(X, normals=radial)
    assert np.degrees(np.arccos(abs(exact.axis @ axis))) < 1e-6
    assert np.linalg.norm(exact.nearest_on_axis(c) - c) < 1e-6
    assert abs(exact.radius - 22.0) < 1e-6 and exact.rms < 1e-6
    noisy = X + rng.normal(0.0, 0.3, X.shape)
    fit = jg.fit_cylinder(noisy, [1.0, 0.0, 0.0])  # started 11 deg off
    assert np.degrees(np.arccos(abs(fit.axis @ axis))) < 1.0
    assert np.linalg.norm(fit.nearest_on_axis(c) - c) < 0.5
    assert abs(fit.radius - 22.0) < 0.3 and fit.axis @ [1.0, 0, 0] > 0  # keeps the sign
    # the slow reference (grid of axes) finds the same axis to its grid step
    rms, a, _, r = _slow_cylinder(noisy, fit.axis)
    assert np.degrees(np.arccos(abs(a @ fit.axis))) <= 0.4
    assert rms >= fit.rms - 1e-9 and abs(r - fit.radius) < 0.3
    with pytest.raises(TemplateError):
        jg.fit_cylinder(X[:4], axis)
    with pytest.raises(TemplateError):
        jg.fit_cylinder(X)


def test_the_initial_axis_from_normals_is_the_axis_of_revolution():
    rng = np.random.default_rng(2)
    axis = np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0])
    X, radial = _cylinder_points(rng, np.zeros(3), axis, 15.0, arc=(0.0, 1.5))
    fit = jg.fit_cylinder(X, normals=radial + rng.normal(0.0, 0.05, radial.shape))
    assert np.degrees(np.arccos(abs(fit.axis @ axis))) < 1e-6
