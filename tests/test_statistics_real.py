"""Shape-model studies on real data, small versions of ``benchmarks/bench_cohort.py``.

* the four real lower-limb subjects registered as a cohort on Dask, then leave-one-out
  reconstruction of each held-out subject (slow: real meshes);
* MyoHand's index finger deformed by three known modes and posed, registered as a
  cohort (2 Dask workers): the model's dominant mode is the dominant generating one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

# the studies' setup (bones, generating modes) is the benchmark's, shared in helpers
from helpers import LL_BONES, mode_subjects

from skelmorph.cohort import build_from_cohort, cohort_instances, register_cohort
from skelmorph.datasets import LOWERLIMB_SUBJECTS as LL_SUBJECTS
from skelmorph.datasets import lowerlimb as load_lowerlimb
from skelmorph.statistics import (
    build_shape_model,
    principal_angles,
    project,
    reconstruction_error,
    without_bone_motion,
)

distributed = pytest.importorskip("dask.distributed")

FINGER = ["2mc_r", "2proxph_r", "2midph_r", "2distph_r"]
QUICK = {
    "initial": {"icp_iterations": 8},
    "levels": [{"kind": "skeleton"}, {"kind": "bones"},
               {"kind": "clusters", "cluster_size_relative": 0.4}],
    "schedule": {"max_iterations": 12},
}


def _w_rms(model, a, b) -> float:
    return float(np.sqrt(np.sum(model.weights * np.sum((a - b) ** 2, axis=1))))


@pytest.mark.slow
def test_lower_limb_cohort_leave_one_out(lowerlimb: Path, cluster, tmp_path):
    from skelmorph import datasets

    template = datasets.decimate(load_lowerlimb("ICL_MRI", lowerlimb, LL_BONES), 1500)
    assert template.bone_names == LL_BONES and len(template.joints) == 4
    targets = {}
    for name in LL_SUBJECTS:
        # 19k-106k vertices: keep it quick
        t = datasets.decimate(load_lowerlimb(name, lowerlimb, LL_BONES), 12000)
        targets[name] = (t.rest, t.faces)  # the five bones merged, unlabelled
    res = register_cohort(template, targets, tmp_path / "ll", config=QUICK,
                          scheduler=cluster.scheduler_address, progress=False)
    assert res.failed == [], res.rows
    for r in res.rows:
        # real bones of four people with a short schedule: measured 0.3-3.3 mm
        assert r["to_target_mean_mm"] < 5.0, r
        assert r["joints_within_limits"] is True
    _, instances = cohort_instances(tmp_path / "ll")
    assert sorted(instances) == sorted(LL_SUBJECTS)
    for held, inst in instances.items():
        model = build_from_cohort(tmp_path / "ll", exclude=[held], include_template=True)
        assert model.n_training == 4 and model.n_modes == 3
        P = inst.rest
        err0 = reconstruction_error(model, P, 0)
        err_all = reconstruction_error(model, P, None)
        assert err0.shape == (5,) and np.all(np.isfinite(err_all))
        # the projection is W-optimal in the aligned space: more modes, never worse
        rms = [_w_rms(model, project(model, P, n_modes=k, clamp=np.inf), P)
               for k in range(model.n_modes + 1)]
        assert all(b <= a + 1e-9 for a, b in zip(rms, rms[1:], strict=False)), rms
        assert np.all(err_all < 15.0), (held, err_all)  # bone sizes 40-450 mm


def test_synthetic_finger_cohort_recovers_the_dominant_mode(cluster, tmp_path):
    pytest.importorskip("myo_sim")
    from skelmorph import datasets

    template = datasets.decimate(datasets.myohand(), 3000).select_bones(FINGER)
    # elongation, thickening, bumps (mm of observable, area-weighted RMS); elongation dominates
    subjects, _, fields = mode_subjects(template, 6, amplitudes=(1.5, 0.6, 0.4),
                                        pose_fraction=0.3, seed=1, fuse=False, noise_mm=0.05)
    res = register_cohort(template, {f"f{s}": x for s, x in enumerate(subjects)},
                          tmp_path / "finger", truths=subjects, config=QUICK,
                          scheduler=cluster.scheduler_address, progress=False)
    assert res.failed == []
    model = build_from_cohort(tmp_path / "finger")
    truth_model = build_shape_model([s.truth_positions for s in subjects], template)
    w = template.vertex_masses()
    rigid_free = without_bone_motion(fields, template.rest, template.vertex_bone, w)
    # sanity: perfect registrations span the generating modes (per-bone pose removed)
    assert np.all(principal_angles(truth_model.modes[:3], rigid_free, w) < 3.0)
    # The registered cohort's modes share a direction with the generating span
    # (measured 4-5 degrees; a random 3-mode span is ~85 degrees away) and contain the
    # dominant elongation mode (measured 8-19 degrees). The finer modes are below this
    # registration's errors (0.7-3 mm vertex error on these subjects), so not asserted.
    angles = principal_angles(model.modes[:3], rigid_free, w)
    print(f"principal angles {np.round(angles, 1)} deg; sigma {model.sigma[:3]} mm vs truth "
          f"{truth_model.sigma[:3]} mm")
    assert angles[0] < 20.0
    assert principal_angles(model.modes[:3], rigid_free[:1], w)[0] < 30.0
    random_span = np.random.default_rng(0).normal(size=(3, template.n_vertices, 3))
    assert principal_angles(random_span, rigid_free, w)[0] > 60.0
    assert model.sigma[0] > 0.3 * truth_model.sigma[0]  # measured 0.6
