"""Every format pair on every real model: native, OpenSim ``.osim``, MuJoCo MJCF ``.xml``
and glTF ``.glb`` (written only) keep bone names and meshes, joint names, bones, frames,
dofs and limits.

Each real model (MyoHand, the dog, the eight lower-limb ``.osim`` files) goes through one
chain native -> .osim -> .xml -> .osim -> native -> .xml -> native (all six ordered pairs
of the three readable formats), compared with the source model after every step, and
every step's model is also written as ``.glb`` and read back.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from skelmorph import formats
from skelmorph.formats.gltf import load_gltf_animation, node_frames, save_gltf
from skelmorph.model import Template

SUBJECTS = ["ICL_MRI", "JIA_MRI", "LHDL_CT", "TLEM2_CT"]
LOWERLIMB = [f"{kind}_{s}" for kind in ("automatic", "manual") for s in SUBJECTS]
CHAIN = ["native", ".osim", ".xml", ".osim", "native", ".xml", "native"]
# MJCF stores vertices as float32 in body coordinates: ~1e-5 mm on a 400 mm bone
VERTEX_MM = 1e-3


def _load(source: str | Path) -> Template:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # lower-limb files list absent soft-tissue meshes
        return formats.load(source)


def assert_same_model(t: Template, t2: Template, step: str) -> None:
    """Names, meshes, frames, joints, dofs and limits of ``t2`` are those of ``t``."""
    assert t2.bone_names == t.bone_names, step
    np.testing.assert_array_equal(t2.faces, t.faces, err_msg=step)
    np.testing.assert_allclose(t2.rest, t.rest, atol=VERTEX_MM, err_msg=step)
    assert sorted(t2.frames) == sorted(t.frames), step
    for name, fr in t.frames.items():
        fr2 = t2.frames[name]
        assert (fr2.bone, fr2.kind) == (fr.bone, fr.kind), f"{step}: frame {name}"
        np.testing.assert_allclose(fr2.matrix, fr.matrix, atol=1e-6, err_msg=f"{step}: {name}")
    assert [j.name for j in t2.joints] == [j.name for j in t.joints], step
    for j in t.joints:
        j2 = t2.joint(j.name)
        assert (j2.parent, j2.child, j2.parent_frame, j2.child_frame) == \
            (j.parent, j.child, j.parent_frame, j.child_frame), f"{step}: joint {j.name}"
        assert j2.dofs == j.dofs, f"{step}: joint {j.name}"
        np.testing.assert_allclose(j2.limits.angles, j.limits.angles, atol=1e-9,
                                   err_msg=f"{step}: joint {j.name}")
        assert j2.limits.shift == pytest.approx(j.limits.shift, rel=1e-9, abs=1e-9), \
            f"{step}: joint {j.name}"


def assert_gltf(t: Template, path: Path) -> None:
    """The .glb holds every bone, its mesh in place, and the node frames of ``t``."""
    save_gltf(t, path)
    g = load_gltf_animation(path)
    assert g.bone_names == t.bone_names
    for b, name in enumerate(t.bone_names):
        v, f = t.bone_mesh(b)
        gv, gf = g.meshes[name]
        np.testing.assert_array_equal(gf, f)
        np.testing.assert_allclose(gv, v, atol=VERTEX_MM)  # float32 metres
    np.testing.assert_allclose(g.rest_frames, node_frames(t)[1], atol=VERTEX_MM)


def run_chain(source: Template, folder: Path) -> None:
    current = source
    done = []
    for k, fmt in enumerate(CHAIN):
        out = folder / (f"step{k}" if fmt == "native" else f"step{k}{fmt}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # cycle-closing joints: warned, and recorded
            formats.save(current, out)
        current = _load(out)
        done.append(fmt)
        assert_same_model(source, current, " -> ".join(["source", *done]))
        assert_gltf(current, folder / f"step{k}.glb")


@pytest.mark.parametrize("name", ["myohand", "dog"])
def test_mjcf_models_round_trip(name: str, tmp_path: Path):
    run_chain(_load(name), tmp_path)


@pytest.mark.parametrize("name", LOWERLIMB)
def test_lowerlimb_models_round_trip(lowerlimb: Path, name: str, tmp_path: Path):
    run_chain(_load(lowerlimb / f"{name}.osim"), tmp_path)


def test_osim_locked_axes_and_zero_shift_survive_mjcf(lowerlimb: Path, tmp_path: Path):
    # the case: .osim -> native -> .xml -> native kept knee_r, 0 deg and 0 mm
    t = _load(lowerlimb / "automatic_ICL_MRI.osim")
    knee = t.joint("knee_r")
    assert knee.limits.shift == 0.0 and np.count_nonzero(knee.limits.angles == 0) >= 4
    formats.save(t, tmp_path / "native")
    formats.save(_load(tmp_path / "native"), tmp_path / "m.xml")
    formats.save(_load(tmp_path / "m.xml"), tmp_path / "native2")
    back = _load(tmp_path / "native2").joint("knee_r")
    np.testing.assert_array_equal(back.limits.angles == 0, knee.limits.angles == 0)
    assert back.limits.shift == 0.0
