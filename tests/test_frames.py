"""Vectorised frame carrying (all local fits at once) vs the per-frame Kabsch loop."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.frames import _reference_carry_frames, carry_frames
from skelmorph.geometry.rotations import rotvec_to_matrix


@pytest.fixture(scope="module", params=["hand", "dog"])
def template(request):
    if request.param == "hand":
        return datasets.decimate(datasets.myohand(), 3000)
    return datasets.dog(target_vertices=8000)


def _new_rest(t, seed=0):
    """A smooth non-rigid change of shape plus noise (every bone changes size and shape)."""
    rng = np.random.default_rng(seed)
    x = t.rest
    return 1.08 * x + 0.4 * np.sin(x / 15.0) * x.std() / 30.0 + rng.normal(0, 0.02, x.shape)


@pytest.mark.parametrize("joints_together", [False, True])
@pytest.mark.parametrize("locality", [0.35, 0.1, np.inf])
def test_matches_per_frame_loop(template, locality, joints_together):
    new = _new_rest(template)
    fast = carry_frames(template, new, locality=locality, joints_together=joints_together)
    ref = _reference_carry_frames(template, new, locality=locality,
                                  joints_together=joints_together)
    assert list(fast) == list(ref)  # same frames, same order
    assert len(fast) == len(template.frames)
    for name, M in ref.items():
        np.testing.assert_allclose(fast[name], M, rtol=0, atol=1e-9, err_msg=name)
        assert np.allclose(fast[name][:3, :3].T @ fast[name][:3, :3], np.eye(3), atol=1e-12)
    moved = max(np.abs(M - template.frames[n].matrix).max() for n, M in ref.items())
    assert moved > 1.0  # the frames really moved (mm)


def test_similarity_reproduced_exactly(template):
    """A pure similarity x -> s R x + t carries every frame to s R o + t, axes R."""
    R = rotvec_to_matrix(np.array([0.3, -0.2, 0.5]))
    s, t = 1.15, np.array([10.0, -4.0, 2.5])
    new = s * template.rest @ R.T + t
    for jt in (False, True):
        out = carry_frames(template, new, joints_together=jt)
        for name, f in template.frames.items():
            np.testing.assert_allclose(out[name][:3, 3], s * R @ f.origin + t, atol=1e-8)
            np.testing.assert_allclose(out[name][:3, :3], R @ f.rotation, atol=1e-10)


def test_joints_together_keeps_coinciding_frames_together(template):
    new = _new_rest(template, seed=1)
    out = carry_frames(template, new, joints_together=True)
    n_together = 0
    for j in template.joints:
        fp, fc = template.frames[j.parent_frame], template.frames[j.child_frame]
        if np.allclose(fp.matrix, fc.matrix, atol=1e-9):
            np.testing.assert_array_equal(out[j.parent_frame], out[j.child_frame])
            n_together += 1
    assert n_together > 0
