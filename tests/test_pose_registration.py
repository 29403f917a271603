"""Issue 4: MyoHand registered onto subjects posed near and beyond the joint limits.

Small, fast versions (2,500-vertex template, 1 mm voxels, the short schedule of the
``fast_schedule`` fixture; the full table is benchmarks/bench_posed.py). The targets of
issue 4: every joint of the returned model within its limits and the welds held, no bone
taken by its neighbour (worst mislabelled share < 20 %, worst bone surface distance
< 1.5 mm) and a joint-angle error median <= 2 deg over the moving joints, against the
truth projected into the limits (for ``beyond`` the truth lies outside them).
Measured: ``near`` 7 % mislabelled, worst bone 0.33 mm, 0.95 deg; ``beyond`` 16 %,
0.39 mm, 0.05 deg (its joints end on their limits, where the projected truth lies).
Before the jointed proportions level (``poses = "joints"``) the curled middle finger of
``near`` slid 3-4 mm into its metacarpal (23 % mislabelled).
"""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.metrics import joint_angle_summary, per_bone_surface_metrics
from skelmorph.pose import joints_within_limits
from skelmorph.registration import register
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


@pytest.mark.parametrize("mode", ["near", "beyond"])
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
