"""The native template format: exact round trips, atomic writes, clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from skelmorph import TemplateError, datasets, formats
from skelmorph.formats.native import load_native, save_native


@pytest.fixture(scope="module")
def hand():
    return datasets.decimate(datasets.myohand(), 3000)


def test_round_trip_exact(hand, tmp_path):
    t = hand.copy()
    t.current = t.rest + 0.25  # current differs: written too
    out = save_native(t, tmp_path / "hand.skm")
    back = load_native(out)
    assert back.bone_names == t.bone_names
    np.testing.assert_array_equal(back.rest, t.rest)
    np.testing.assert_array_equal(back.current, t.current)
    np.testing.assert_array_equal(back.faces, t.faces)
    np.testing.assert_array_equal(back.vertex_bone, t.vertex_bone)
    assert back.frames == t.frames
    assert [j.name for j in back.joints] == [j.name for j in t.joints]
    for a, b in zip(back.joints, t.joints, strict=True):
        assert a.limits == b.limits
        assert (a.parent, a.child, a.parent_frame, a.child_frame) == (
            b.parent, b.child, b.parent_frame, b.child_frame)
        assert a.dofs == b.dofs


def test_dispatch_and_human_edit(hand, tmp_path):
    out = formats.save(hand, tmp_path / "m")
    doc = json.loads((out / "skeleton.json").read_text())
    # A person edits a limit in degrees: the degrees win over the stale radians.
    doc["joints"][0]["limits"]["angles_deg"][0][0] = 33.0
    (out / "skeleton.json").write_text(json.dumps(doc))
    back = formats.load(out)
    assert back.joints[0].limits.angles[0, 0] == pytest.approx(np.radians(33.0))


def test_surfaces_round_trip(tmp_path):
    dog = datasets.dog(target_vertices=4000)
    back = load_native(save_native(dog, tmp_path / "dog"))
    assert [s.name for s in back.surfaces] == ["skin"]
    np.testing.assert_array_equal(back.surfaces[0].vertices, dog.surfaces[0].vertices)


def test_errors(hand, tmp_path):
    with pytest.raises(TemplateError, match="not a skelmorph model"):
        load_native(tmp_path)
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "skeleton.json").write_text("{not json")
    with pytest.raises(TemplateError, match="not valid JSON"):
        load_native(tmp_path / "x")
    # An invalid template is refused before anything is written.
    bad = hand.copy()
    bad.joints[0].parent = "no_such_bone"
    with pytest.raises(TemplateError, match="unknown bone"):
        save_native(bad, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
    leftovers = [p for p in tmp_path.iterdir() if p.name.startswith(".bad")]
    assert leftovers == []
    # A folder that is not a model is never overwritten.
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "precious.txt").write_text("data")
    with pytest.raises(TemplateError, match="not an earlier skelmorph output"):
        save_native(hand, tmp_path / "keep")
    assert (tmp_path / "keep" / "precious.txt").read_text() == "data"
