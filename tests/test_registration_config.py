"""The one configuration validator (skelmorph.registration.config): every section, key and
type checked before any work starts, inside [[levels]] and for the image schedule too."""

from __future__ import annotations

import numpy as np
import pytest

from skelmorph.frames import FRAME_LOCALITY
from skelmorph.model import TemplateError
from skelmorph.registration import load_config, presets, register
from skelmorph.registration.levels import LEVELS
from skelmorph.segment import image_config


def _error(config, **kwargs) -> str:
    with pytest.raises(TemplateError) as exc:
        load_config(config, **kwargs)
    message = str(exc.value)
    assert "\n" not in message
    return message


def test_defaults_and_presets_load():
    cfg = load_config()
    assert [lv["kind"] for lv in cfg["levels"]][0] == "skeleton"
    # the TOML default and the library's one default agree
    assert cfg["schedule"]["frame_locality"] == FRAME_LOCALITY
    for name in presets():
        assert load_config(name)["levels"]


@pytest.mark.parametrize("config, words", [
    ({"schedule": {"tolerance": "abc"}}, ["schedule.tolerance", "number"]),
    ({"schedule": {"max_iterations": -3}}, ["max_iterations", ">= 1"]),
    ({"schedule": {"max_iterations": 2.5}}, ["schedule.max_iterations", "integer"]),
    ({"schedule": {"pose": "yes"}}, ["schedule.pose", "true or false"]),
    ({"schedule": {"pose_levels": ["bones"]}}, ["pose_levels", "pose = true"]),
    ({"schedule": {"cluster_metric": "manhattan"}}, ["cluster_metric", "geodesic"]),
    ({"initial": {"method": "magic"}}, ["initial.method", "inertia"]),
    ({"correspondences": {"kappa": 0}}, ["correspondences.kappa"]),
    ({"schedule": 3}, ["[schedule]", "table"]),
    ({"levels": []}, ["levels", "non-empty"]),
    ({"levels": [{"kind": "clusters"}]}, ["levels[0]", "cluster_size_relative"]),
    ({"levels": [{"kind": "clusters", "cluster_size_relative": "big"}]},
     ["levels[0].cluster_size_relative", "number"]),
    ({"levels": [{"kind": "skeleton"}, {"kind": "bones", "clusters": 3}]},
     ["levels[1]", "'clusters'", "known"]),
    ({"levels": [{"kind": "articulated", "poses": "joints"}]}, ["levels[0]", "'poses'"]),
    ({"levels": [{"kind": "bones", "pose": 1}]}, ["levels[0].pose", "true or false"]),
    ({"levels": [{"kind": "bones", "exclusive": "yes"}]},
     ["levels[0].exclusive", "true or false"]),
    ({"levels": [{"kind": "skeleton", "transform": "rigid"}]}, ["transform", "affine"]),
    ({"levels": ["skeleton"]}, ["levels[0]", "table"]),
])
def test_bad_values_are_one_line_errors(config, words):
    message = _error(config)
    for word in words:
        assert word in message, (word, message)


def test_types_are_coerced_where_unambiguous():
    cfg = load_config({"schedule": {"tolerance": 1, "max_iterations": 4.0},
                       "levels": [{"kind": "clusters", "cluster_size_relative": 1}]})
    assert isinstance(cfg["schedule"]["tolerance"], float)
    assert cfg["schedule"]["max_iterations"] == 4 and isinstance(
        cfg["schedule"]["max_iterations"], int)
    assert cfg["levels"][0]["cluster_size_relative"] == 1.0


def test_every_level_kind_declares_its_keys():
    for kind, cls in LEVELS.items():
        assert cls.kind == kind
        spec = {"kind": kind, **{k: (0.5 if v is None else v) for k, v in cls.options.items()}}
        assert load_config({"levels": [spec]})["levels"][0]["kind"] == kind


def test_a_bad_config_fails_before_any_work():
    """register checks the configuration before it reads the target: a bad key with an
    absurd target still reports the key."""
    from skelmorph import datasets

    hand = datasets.decimate(datasets.myohand(), 600)
    with pytest.raises(TemplateError) as exc:
        register(hand, (np.zeros((0, 3)), np.zeros((0, 3), int)),
                 {"levels": [{"kind": "bones", "max_iteration": 3}]})
    assert "max_iteration" in str(exc.value)


def test_image_config_uses_the_same_validator():
    cfg, seg = image_config({"segment": {"n_samples": 12}, "schedule": {"tolerance": 0.1}})
    assert seg["n_samples"] == 12 and cfg["schedule"]["tolerance"] == 0.1
    assert cfg["schedule"]["max_iterations"] == 30  # the image schedule's own default
    for config, word in (({"segment": {"n_samples": "many"}}, "segment.n_samples"),
                         ({"segment": {"smaples": 3}}, "smaples"),
                         ({"levels": [{"kind": "bones", "kapa": 2}]}, "kapa"),
                         ({"schedule": {"plasticity": 2.0}}, "plasticity")):
        with pytest.raises(TemplateError) as exc:
            image_config(config)
        assert word in str(exc.value)


def test_the_schedule_is_chosen_from_the_template(lowerlimb):
    """Without a configuration: the long-bone preset for a real lower limb, the defaults
    for MyoHand."""
    from skelmorph import datasets
    from skelmorph.registration.config import automatic_schedule

    leg = datasets.lowerlimb("LHDL_CT", lowerlimb, ["femur_r", "tibia_r", "patella_r"])
    assert automatic_schedule(leg)[0] == "lowerlimb"
    assert automatic_schedule(datasets.decimate(datasets.myohand(), 600))[0] == "default"
