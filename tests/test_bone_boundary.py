"""Bone identity where two bones touch in a fused target (issue 14): a talus whose
template has a process the target's talus lacks, pointing into the calcaneus below.

Without exclusive target points that process has no pull back (its closest target points
belong to the calcaneus and are rejected) and stays on the calcaneus; with them it is
pulled into the talus's own territory."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph.metrics import mislabelled_share, per_bone_surface_metrics
from skelmorph.model import Template
from skelmorph.registration import register


def _ellipsoid(radii, centre):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3)
    return m.vertices * np.asarray(radii) + np.asarray(centre), np.asarray(m.faces)


@pytest.fixture(scope="module")
def foot():
    """Target: a talus 2 mm above a calcaneus (mm); template: the same two bones, its
    talus with an 8 mm process down into the calcaneus (Gaussian, 10 mm wide)."""
    calcn = _ellipsoid((40.0, 20.0, 15.0), (0.0, 0.0, 0.0))
    talus = _ellipsoid((25.0, 18.0, 14.0), (10.0, 0.0, 31.0))
    v = talus[0].copy()
    d = np.linalg.norm(v[:, :2] - (22.0, 0.0), axis=1)
    v[:, 2] -= 8.0 * np.exp(-((d / 10.0) ** 2)) * (v[:, 2] < 31.0)
    template = Template.from_bones([("talus", v, talus[1]), ("calcn", *calcn)])
    tv = np.concatenate([talus[0], calcn[0]])
    tf = np.concatenate([talus[1], calcn[1] + len(talus[0])])
    return template, (tv, tf), {"talus": talus, "calcn": calcn}


def _run(foot, exclusive: bool):
    template, target, truth = foot
    cfg = {"initial": {"method": "identity"},
           "schedule": {"pose": False, "max_iterations": 10},
           "correspondences": {"exclusive": exclusive},
           "levels": [{"kind": "bones"},
                      {"kind": "clusters", "cluster_size_relative": 0.3},
                      {"kind": "clusters", "cluster_size_relative": 0.1}]}
    r = register(template, target, cfg, initial_transform=np.eye(4))
    rows = {row["bone"]: row for row in per_bone_surface_metrics(r.positions, template, truth)}
    return mislabelled_share(r.positions, template, truth), rows, r


def test_talus_process_leaves_the_calcaneus(foot):
    start = mislabelled_share(foot[0].rest, foot[0], foot[2])["talus"]
    share, rows, result = _run(foot, exclusive=True)
    assert start > 0.03  # the process starts on the calcaneus
    assert share["talus"] == 0.0 and share["calcn"] == 0.0
    assert rows["talus"]["mean"] < 0.2 and rows["calcn"]["mean"] < 0.05
    assert result.verdict.status == "ok"
    # the rule is what keeps the identity: rejecting those pairs only leaves it there
    old, old_rows, _ = _run(foot, exclusive=False)
    assert old["talus"] > 0.02 and old_rows["talus"]["mean"] > 1.5 * rows["talus"]["mean"]
