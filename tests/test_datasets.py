"""The real models packages ship: MyoHand (myo-sim) and the dm_control dog."""

from __future__ import annotations

import sys

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from skelmorph import TemplateError, datasets  # noqa: E402
from skelmorph.skeleton import count_cycles  # noqa: E402


@pytest.fixture(scope="module")
def dog_model():
    pytest.importorskip("dm_control")
    return mujoco.MjModel.from_xml_path(str(datasets.dog_model_path()))


@pytest.fixture(scope="module")
def dog():
    pytest.importorskip("dm_control")
    return datasets.dog()


def _closed(faces: np.ndarray) -> bool:
    """Every undirected edge in exactly two triangles (edge keys counted with bincount)."""
    n = int(faces.max()) + 1
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
    return bool(np.all(counts == 2))


# ------------------------------------------------------------------ MyoHand
def test_myohand_cached_copies():
    pytest.importorskip("myo_sim")
    a = datasets.myohand()
    b = datasets.myohand()
    assert a is not b and a.rest is not b.rest
    a.rest[:] = 0.0
    a.joints[0].limits.angles[:] = 0.0
    c = datasets.myohand()
    assert np.array_equal(c.rest, b.rest) and c.joints[0].limits == b.joints[0].limits
    assert c.n_bones == 29
    assert sum(d is not None for j in c.joints for d in j.dofs) == 23
    assert datasets.myohand_keyframes() == {}  # myo-sim 0.2.4 ships no hand keyframes


def test_myohand_decimated_is_cached_exactly(monkeypatch):
    """``myohand(vertices)`` read back from the disk cache is the decimated template itself:
    vertices, faces, bones, frames, joints, limits and metadata; a cache hit builds nothing."""
    pytest.importorskip("myo_sim")
    from skelmorph.fsutil import to_jsonable

    fresh = datasets.decimate(datasets.myohand(), 1500)
    first = datasets.myohand(1500)
    monkeypatch.setattr(datasets, "decimate", lambda *a, **k: pytest.fail("rebuilt"))
    cached = datasets.myohand(1500)
    for t in (first, cached):
        np.testing.assert_array_equal(t.rest, fresh.rest)
        np.testing.assert_array_equal(t.faces, fresh.faces)
        np.testing.assert_array_equal(t.vertex_bone, fresh.vertex_bone)
        assert t.bone_names == fresh.bone_names and t.frames.keys() == fresh.frames.keys()
        for name, fr in fresh.frames.items():
            assert t.frames[name].bone == fr.bone and t.frames[name].kind == fr.kind
            np.testing.assert_array_equal(t.frames[name].origin, fr.origin)
            np.testing.assert_array_equal(t.frames[name].rotation, fr.rotation)
        for j, k in zip(t.joints, fresh.joints, strict=True):
            assert (j.name, j.parent, j.child, j.parent_frame, j.child_frame, tuple(j.dofs)) == (
                k.name, k.parent, k.child, k.parent_frame, k.child_frame, tuple(k.dofs))
            np.testing.assert_array_equal(j.limits.angles, k.limits.angles)
            assert j.limits.shift == k.limits.shift
        assert to_jsonable(t.metadata) == to_jsonable(fresh.metadata)
    with pytest.raises(TemplateError, match="positive vertex count"):
        datasets.myohand(0)


def test_myohand_missing_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "myo_sim.build.compose", None)
    with pytest.raises(TemplateError, match=r"pip install 'skelmorph\[models\]'.*myo-sim==0.2.4"):
        datasets.myohand_model()


# ------------------------------------------------------------------ dog
def test_dog_full_resolution(dog_model):
    m = dog_model
    t = datasets.dog(target_vertices=None, skin=False)
    meshes = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_MESH, m.geom_dataid[g]) for g in meshes]
    kept = [g for g, n in zip(meshes, names, strict=True) if not n.startswith("eye_")]
    assert len(meshes) == 162 and len(kept) == 160
    assert t.n_bones == 160 and "eye_L" not in t.bone_names
    assert t.n_vertices == sum(int(m.mesh_vertnum[m.geom_dataid[g]]) for g in kept)
    assert not t.surfaces
    # a tree over the bones: 159 joints carrying all 73 limited hinges
    assert len(t.joints) == 159 and count_cycles(t) == 0
    dofs = [d for j in t.joints for d in j.dofs if d is not None]
    hinges = [i for i in range(m.njnt) if m.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE]
    assert len(hinges) == 73 and all(m.jnt_limited[i] for i in hinges)
    assert sorted(dofs) == sorted(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i)
                                  for i in hinges)
    for j in t.joints:
        for axis, dof in enumerate(j.dofs):
            if dof is None:
                continue
            lo, hi = m.jnt_range[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, dof)]
            assert j.limits.angles[axis, 0] == min(max(hi, 0.0), np.pi)
            assert j.limits.angles[axis, 1] == min(max(-lo, 0.0), np.pi)
    assert t.metadata["keyframes"]  # dog.xml has one keyframe


def test_dog_decimated_with_skin(dog, dog_model):
    t = dog.validate()
    full = datasets.dog(target_vertices=None, skin=False)
    assert t.n_bones == 160 and t.bone_names == full.bone_names
    assert abs(t.n_vertices - 35_000) <= 3_500
    sizes = np.bincount(t.vertex_bone, minlength=t.n_bones)
    full_sizes = np.bincount(full.vertex_bone, minlength=full.n_bones)
    assert np.all(sizes >= np.minimum(full_sizes, 25))
    for b in range(t.n_bones):
        if _closed(full.bone_mesh(b)[1]):
            assert _closed(t.bone_mesh(b)[1]), t.bone_names[b]
    # joints and frames are those of the full model
    assert [j.name for j in t.joints] == [j.name for j in full.joints]
    for name, f in full.frames.items():
        assert np.array_equal(t.frames[name].matrix, f.matrix)
    # the decimated bones stay on the full ones: bounding boxes agree within a few mm
    assert np.abs(t.bounding_box() - full.bounding_box()).max() < 5.0
    # the skin, in mm, lines up with the posed bones
    (skin,) = t.surfaces
    assert skin.name == "skin" and len(skin.faces) > 10_000
    lo, hi = t.bounding_box()
    slo, shi = skin.vertices.min(0), skin.vertices.max(0)
    overlap = np.minimum(hi, shi) - np.maximum(lo, slo)
    assert np.all(overlap > 0.9 * (hi - lo))  # the skin wraps nearly all of the skeleton
    assert np.all(shi - slo < 1.3 * (hi - lo) + 50)  # and is not much larger
    assert np.all(slo <= lo + 20) and np.all(shi >= hi - 20)
    # it is the model's own skin at the reference pose (its bind pose): same surface points
    from scipy.spatial import cKDTree

    skin_vert = np.asarray(dog_model.skin_vert, dtype=float).reshape(-1, 3) * 1000.0
    dist, _ = cKDTree(skin_vert).query(skin.vertices)
    assert dist.max() < 0.01


def test_dog_target_and_errors():
    pytest.importorskip("dm_control")
    t = datasets.dog(target_vertices=20_000, skin=False)
    assert abs(t.n_vertices - 20_000) <= 2_000 and t.n_bones == 160
    with pytest.raises(TemplateError, match="target_vertices"):
        datasets.dog(target_vertices=0)
