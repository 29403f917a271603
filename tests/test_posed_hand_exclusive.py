"""Where a fused target closes a joint of a posed hand (issue 14): the exclusive target
points of the levels after the joint search (``exclusive = true`` on them in the default
schedule).

Draw 45 of ``benchmarks/robustness.py --only hand-posed`` (a development draw): the
trapezoid's vertices facing the second metacarpal hit target points the metacarpal claims;
rejected, nothing pulls them, and 4 of its 55 vertices (7.3 %) end nearer the true
metacarpal than their own true bone, 0.3-0.6 mm from their truth, with an ``ok`` verdict
(an unflagged failure). Matched instead to the closest point of the trapezoid's own
territory, they come back onto it and the run succeeds."""

from __future__ import annotations

import pytest

from skelmorph.metrics import per_bone_surface_metrics
from skelmorph.registration import load_config, register


@pytest.mark.slow
def test_posed_hand_trapezoid_leaves_its_neighbour(small_hand):
    from skelmorph.simulate import synthetic_subject

    s = synthetic_subject(small_hand, seed=145, pose="within", voxel_mm=1.0,
                          target_vertices=8000)
    target, truth = (s.target_vertices, s.target_faces), s.truth_bones()
    default = load_config({"schedule": {"max_iterations": 8}})
    kinds = [lv["kind"] for lv in default["levels"]]
    placed = max(i for i, kind in enumerate(kinds) if kind == "search")
    assert [lv.get("exclusive", False) for lv in default["levels"]] == [
        i > placed for i in range(len(kinds))]  # on once the joint search placed the bones
    off = load_config({"schedule": {"max_iterations": 8}})
    for level in off["levels"]:
        level["exclusive"] = False
    rows, verdicts = {}, {}
    for name, cfg in (("on", default), ("off", off)):
        res = register(small_hand, target, cfg)
        rows[name] = {r["bone"]: r for r in per_bone_surface_metrics(
            res.positions, small_hand, truth, n_samples=500)}
        verdicts[name] = res.verdict.status
    # without the exclusive points: the trapezoid on its neighbour, unflagged
    assert rows["off"]["trapezoid_r"]["mislabelled"] > 0.05
    assert verdicts["off"] == "ok"
    # with them: every bone <= 1 mm and <= 5 % mislabelled, and the verdict says ok
    assert rows["on"]["trapezoid_r"]["mislabelled"] < rows["off"]["trapezoid_r"]["mislabelled"]
    assert max(r["mislabelled"] for r in rows["on"].values()) <= 0.05
    assert max(r["mean"] for r in rows["on"].values()) <= 1.0
    assert verdicts["on"] == "ok"
