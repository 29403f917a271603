"""Real data: one lower-limb subject registered onto another (evaluation.md), vs peers.

LHDL_CT (template, ~3,000 vertices after decimation, with its expert joint frames) onto
ICL_MRI (the target: its six bones merged into one unlabelled mesh, ~19k vertices, the
smallest of the four subjects), with the schedule of ``benchmarks/lowerlimb.py``
(``helpers.CONFIG``: no constrained pose with the OpenSim joints, cluster levels down to 0.02 of
the bone scale) shortened to 20 iterations per level to stay fast. The peers start from
skelmorph's automatic initial alignment.

Thresholds were set from measured values with a modest margin (not tuned to pass),
measured with exactly this setup: skelmorph mean 0.40 mm (bones 0.23-0.57), worst p95
1.8 mm, worst mislabelled 0.9 %, carried hip centre 0.89 mm, knee axis 0.07 deg; peers:
nricp 1.06 mm / 9.1 %, per-bone ICP 2.73 mm / 19 %, skeleton ICP 5.13 mm / 33 %.
Registration ~19 s of CPU; the whole file ~45 s of CPU (loading the manual models and
nricp included).
"""

from __future__ import annotations

import helpers
import numpy as np
import pytest
from helpers import PEERS

from skelmorph.registration import load_config, register

TEMPLATE, TARGET = "LHDL_CT", "ICL_MRI"
N_VERTICES = 3000


@pytest.fixture(scope="module")
def pair(lowerlimb):
    root = str(lowerlimb)
    bones = tuple(helpers.pair_bones(TEMPLATE, TARGET, root))
    template = helpers.make_template(TEMPLATE, bones, N_VERTICES, root)
    tv, tf = helpers.make_target(TARGET, bones, root)
    sb = helpers.load_subject(TARGET, root)
    truth = {n: sb.bones[n] for n in bones}
    config = load_config(helpers.CONFIG)
    config["schedule"]["max_iterations"] = 20
    res = register(template, (tv, tf), config)
    results = {"skelmorph": helpers.evaluate(res.positions, template, truth, sb.expert)}
    for name, fn in PEERS.items():
        x = fn(template, tv, tf, res.initial_transform)
        results[name] = helpers.evaluate(x, template, truth, sb.expert)
    return {"bones": bones, "results": results, "res": res, "subject": sb}


def test_expert_frames_mapped_onto_the_scanned_bones(pair):
    """The expert (manual-model) bones coincide with the scanned ones after mapping, and
    STAPLE's automatic frames lie near the expert ones (hip < 1 mm, axes < 1.5 deg)."""
    sb = pair["subject"]
    assert max(sb.manual_to_scan_residual.values()) < 0.05
    st = helpers.frame_table(sb.staple, sb.expert)
    assert st["hip_mm"] < 1.0 and st["knee_deg"] < 1.5 and st["ankle_deg"] < 1.5


def test_beats_every_peer_on_surface_and_labels(pair):
    r = pair["results"]
    sm = r["skelmorph"]["summary"]
    for name in PEERS:
        peer = r[name]["summary"]
        assert sm["mean"] < peer["mean"], name
        assert sm["mislabelled_worst"] < peer["mislabelled_worst"], name


def test_absolute_accuracy(pair):
    sm = pair["results"]["skelmorph"]
    s = sm["summary"]
    assert s["mean"] < 0.55  # measured 0.40 mm
    assert s["mislabelled_worst"] < 0.02  # measured 0.9 %
    assert s["p95_worst"] < 2.5  # measured 1.8 mm
    assert all(row["mean"] < 0.8 for row in sm["bones"])  # measured <= 0.57 mm


def test_carried_hip_centre(pair):
    fr = pair["results"]["skelmorph"]["frames"]
    assert fr["hip_mm"] < 1.5  # measured 0.89 mm
    assert np.isfinite(fr["knee_deg"]) and fr["knee_deg"] < 1.0  # measured 0.07 deg
