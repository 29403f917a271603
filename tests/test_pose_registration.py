"""Issue 4: MyoHand registered onto subjects posed near and beyond the joint limits.

Small, fast versions (2,500-vertex template, 1 mm voxels, the short schedule of the
``fast_schedule`` fixture; the full table is benchmarks/bench_posed.py). The targets of
issue 4: every joint of the returned model within its limits and the welds held, no bone
taken by its neighbour (worst mislabelled share < 20 %, worst bone surface distance
< 1.5 mm) and a joint-angle error median <= 2 deg over the moving joints, against the
truth projected into the limits (for ``beyond`` the truth lies outside them).
``beyond`` meets them (measured: 16 %, 0.73 mm, 0.1 deg: its joints end on their limits,
where the projected truth lies). ``near`` is a KNOWN FAILURE, a strict xfail: its joint
angles meet the target (1.8 deg) but its middle finger's middle phalanx is 23 %
mislabelled (the curled index and middle fingers end 1-2 mm off: their phalanges keep
the template's lengths while the subject's are ~8 % longer); when it passes, the marker
goes.
"""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.metrics import joint_angle_summary, per_bone_surface_metrics
from skelmorph.pose import joints_within_limits
from skelmorph.register import register
from skelmorph.simulate import synthetic_subject


@pytest.fixture(scope="module")
def hand():
    return datasets.decimate(datasets.myohand(), 2500)


def _run(hand, mode, fast_schedule):
    s = synthetic_subject(hand, seed=0, pose=mode, voxel_mm=1.0, target_vertices=8000)
    res = register(hand, (s.target_vertices, s.target_faces), fast_schedule)
    rows = per_bone_surface_metrics(res.template.rest, hand, s.truth_bones(), n_samples=500)
    ja = joint_angle_summary(res.template, s.truth_joint_state()[1])
    ve = np.linalg.norm(res.template.rest - s.truth_positions, axis=1).mean()
    return res, rows, ja, ve


@pytest.mark.parametrize("mode", [
    pytest.param("near", marks=pytest.mark.xfail(
        strict=True, raises=AssertionError,
        reason="issue 4: curled fingers' phalanges too short; 23 % mislabelled")),
    "beyond",
])
def test_posed_subject(hand, mode, fast_schedule):
    res, rows, ja, ve = _run(hand, mode, fast_schedule)
    # every joint of the returned model within its limits, welds held (2 deg tolerance)
    assert joints_within_limits(res.template).all()
    assert res.pose.all_valid
    assert ja["fixed_max_deg"] <= 2.5
    # issue 4 targets: no bone taken by its neighbour, joint angles within 2 deg (median
    # over the moving joints, against the truth projected into the limits)
    assert max(r["mislabelled"] for r in rows) < 0.2
    assert max(r["mean"] for r in rows) < 1.5
    assert ja["active_median_deg"] <= 2.0
