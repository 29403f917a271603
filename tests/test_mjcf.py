"""MJCF import/export: a small synthetic model (every rule), MyoHand, round trips, errors."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from skelmorph import Frame, Joint, JointLimits, TemplateError  # noqa: E402
from skelmorph.formats.mjcf import load_mjcf, save_mjcf  # noqa: E402
from skelmorph.skeleton import count_cycles  # noqa: E402

SYNTHETIC = """<mujoco model="syn">
  <compiler angle="degree"/>
  <asset>
    <mesh name="cube" scale="2 2 2" vertex="-0.01 -0.01 -0.01  0.01 -0.01 -0.01  -0.01 0.01 -0.01
      0.01 0.01 -0.01  -0.01 -0.01 0.01  0.01 -0.01 0.01  -0.01 0.01 0.01  0.01 0.01 0.01"/>
    <mesh name="tet" vertex="0 0 0  0.02 0 0  0 0.02 0  0 0 0.02"/>
    <mesh name="eye_L" vertex="0 0 0  0.01 0 0  0 0.01 0  0 0 0.01"/>
  </asset>
  <worldbody>
    <body name="base" pos="0 0 1">
      <freejoint name="root"/>
      <geom name="base_geom" type="mesh" mesh="tet"/>
      <geom name="eye" type="mesh" mesh="eye_L"/>
      <body name="link" pos="0.1 0 0" euler="0 0 30">
        <joint name="h1" type="hinge" axis="0 0 1" range="-30 60" pos="0.01 0 0"/>
        <joint name="h2" type="hinge" axis="1 1 1" range="10 45"/>
        <geom name="a" type="mesh" mesh="cube"/>
        <geom name="b" type="mesh" mesh="cube" pos="0.05 0 0"/>
        <body name="massless" pos="0 0.1 0">
          <joint name="h3" axis="0 1 0" range="-10 10"/>
          <inertial pos="0 0 0" mass="0.01" diaginertia="1e-6 1e-6 1e-6"/>
          <body name="tip" pos="0 0.05 0">
            <joint name="s1" type="slide" axis="1 0 0" range="-0.002 0.003"/>
            <joint name="b1" type="ball" range="0 40"/>
            <geom name="tipgeom" type="mesh" mesh="tet"/>
          </body>
        </body>
        <body name="welded" pos="0 -0.1 0" euler="10 0 0">
          <geom name="w" type="mesh" mesh="tet"/>
        </body>
      </body>
    </body>
  </worldbody>
  <keyframe><key name="bent" qpos="0 0 1 1 0 0 0  0.3 0.2 0  0.001  1 0 0 0"/></keyframe>
</mujoco>
"""


@pytest.fixture(scope="module")
def synthetic_path(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("syn") / "syn.xml"
    p.write_text(SYNTHETIC)
    return p


@pytest.fixture(scope="module")
def synthetic(synthetic_path):
    return load_mjcf(synthetic_path)


@pytest.fixture(scope="module")
def hand_model():
    pytest.importorskip("myo_sim")
    from skelmorph.datasets import myohand_model

    return myohand_model()


@pytest.fixture(scope="module")
def hand():
    pytest.importorskip("myo_sim")
    from skelmorph.datasets import myohand

    return myohand()


def _posed(m):
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    mujoco.mj_kinematics(m, d)
    return d


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _frame(t, joint_name: str, side: str = "child") -> np.ndarray:
    j = t.joint(joint_name)
    return t.frames[j.child_frame if side == "child" else j.parent_frame].matrix


# ------------------------------------------------------------------ synthetic model
def test_synthetic_bones_names_scale(synthetic):
    t = synthetic.validate()
    # shared meshes are named after their geoms, single-use meshes after the mesh
    assert t.bone_names == ["base_geom", "eye_L", "a", "b", "tipgeom", "w"]
    assert t.units == "mm"
    # cube: edge 0.02 m, scale 2 -> 40 mm; pairwise distances do not depend on pose
    v, _ = t.bone_mesh("a")
    dist = np.linalg.norm(v[:, None] - v[None], axis=-1)
    assert np.isclose(dist.max(), 40 * np.sqrt(3), atol=1e-9)
    edges = np.sort(dist[dist > 1e-9])
    assert np.isclose(edges[0], 40.0, atol=1e-9)
    # the extra cube 'b' sits 50 mm along the link's x axis, link rotated 30 deg about z
    vb, _ = t.bone_mesh("b")
    shift = vb.mean(0) - v.mean(0)
    assert np.allclose(shift, 50 * _rot("z", 30) @ [1, 0, 0], atol=1e-6)


def test_synthetic_hinges_frames_limits(synthetic):
    t = synthetic
    j = t.joint("a")
    assert (j.parent, j.child) == ("base_geom", "a")  # the free joint of the root is ignored
    assert j.dofs == ["h1", "h2", None]
    T = _frame(t, "a")
    assert np.array_equal(T, _frame(t, "a", "parent"))
    Rl = _rot("z", 30)
    anchor = np.array([0.1, 0, 1]) + Rl @ [0.01, 0, 0]
    assert np.allclose(T[:3, 3], anchor * 1000, atol=1e-9)
    x = Rl @ [0, 0, 1]
    h2 = Rl @ (np.ones(3) / np.sqrt(3))
    y = h2 - (h2 @ x) * x
    y /= np.linalg.norm(y)
    assert np.allclose(T[:3, 0], x, atol=1e-12)
    assert np.allclose(T[:3, 1], y, atol=1e-12)
    assert np.allclose(T[:3, 2], np.cross(x, y), atol=1e-12)
    # h1 [-30, 60] deg; h2 [10, 45] excludes 0 -> widened to (45, 0); z is no DoF -> 2 deg
    assert np.allclose(j.limits.degrees, [[60, 30], [45, 0], [2, 2]], atol=1e-9)
    assert j.limits.shift == 0.5


def test_synthetic_composed_body_ball_slide(synthetic):
    t = synthetic
    j = t.joint("tipgeom")
    # 'massless' has no mesh: its hinge h3 composes into the joint a -> tipgeom
    assert (j.parent, j.child) == ("a", "tipgeom")
    assert j.dofs == ["h3", "b1", "b1"]
    assert np.allclose(j.limits.degrees, [[10, 10], [40, 40], [40, 40]], atol=1e-9)
    assert np.isclose(j.limits.shift, 3.0)  # the slide's max(|lo|, |hi|) in mm
    T = _frame(t, "tipgeom")
    Rl = _rot("z", 30)
    assert np.allclose(T[:3, 0], Rl @ [0, 1, 0], atol=1e-12)  # h3 axis
    assert np.allclose(T[:3, 3], (np.array([0.1, 0, 1]) + Rl @ [0, 0.1, 0]) * 1000, atol=1e-9)
    qmap = t.metadata["qpos_map"]
    assert qmap["h1"] == ("a", 0) and qmap["h2"] == ("a", 1) and qmap["h3"] == ("tipgeom", 0)
    assert qmap["b1"] == ("tipgeom", None) and qmap["s1"] == ("tipgeom", None)
    assert "root" not in qmap
    assert t.metadata["keyframes"]["bent"][7:9] == [0.3, 0.2]


def test_synthetic_welds(synthetic):
    t = synthetic
    for name, parent in (("b", "a"), ("w", "a"), ("eye_L", "base_geom")):
        j = t.joint(name)
        assert (j.parent, j.child) == (parent, name)
        assert j.dofs == [None, None, None]
        assert np.allclose(j.limits.degrees, 2.0) and j.limits.shift == 0.5
    # a body welded to its parent: the frame is the body frame
    T = _frame(t, "w")
    Rl = _rot("z", 30)
    assert np.allclose(T[:3, :3], Rl @ _rot("x", 10), atol=1e-12)
    assert np.allclose(T[:3, 3], (np.array([0.1, 0, 1]) + Rl @ [0, -0.1, 0]) * 1000, atol=1e-9)


def test_synthetic_roots_skip_and_options(synthetic_path):
    t = load_mjcf(synthetic_path, roots=["link"], skip_meshes="^eye")
    assert t.bone_names == ["a", "b", "tipgeom", "w"]
    assert {j.name for j in t.joints} == {"b", "tipgeom", "w"}  # 'a' is the root now
    t = load_mjcf(synthetic_path, skip_meshes="eye", weld_limit_deg=1.0, weld_shift_mm=0.2)
    assert "eye_L" not in t.bone_names
    assert np.allclose(t.joint("a").limits.degrees[2], 1.0)
    assert t.joint("a").limits.shift == 0.2
    t = load_mjcf(synthetic_path, length_scale=1.0)  # stay in metres (does not validate)
    extent = 0.04 * (np.cos(np.radians(30)) + np.sin(np.radians(30)))  # cube turned 30 deg
    assert np.isclose(np.ptp(t.bone_mesh("a")[0], axis=0).max(), extent, atol=1e-9)


def test_sources_agree(synthetic, synthetic_path):
    for source in (mujoco.MjSpec.from_string(SYNTHETIC), mujoco.MjModel.from_xml_string(SYNTHETIC)):
        t = load_mjcf(source)
        assert t.bone_names == synthetic.bone_names
        assert np.array_equal(t.rest, synthetic.rest)
        assert t.metadata["source"] == "MjModel"
    assert synthetic.metadata["source"] == str(synthetic_path.resolve())


def test_errors(tmp_path, synthetic_path):
    with pytest.raises(TemplateError, match="not found"):
        load_mjcf(tmp_path / "missing.xml")
    txt = tmp_path / "notes.xml"
    txt.write_text("<robot name='urdf'/>")
    with pytest.raises(TemplateError, match="not an MJCF"):
        load_mjcf(txt)
    bad = tmp_path / "bad.xml"
    bad.write_text('<mujoco><worldbody><geom type="mesh" mesh="zz"/></worldbody></mujoco>')
    with pytest.raises(TemplateError, match="cannot compile"):
        load_mjcf(bad)
    with pytest.raises(TemplateError, match=r"no body named 'nope'.*valid bodies: .*link"):
        load_mjcf(synthetic_path, roots=["nope"])
    empty = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><geom size=".1"/></body></worldbody></mujoco>')
    with pytest.raises(TemplateError, match="no mesh geoms"):
        load_mjcf(empty)
    with pytest.raises(TemplateError) as info:
        load_mjcf(synthetic_path, roots=["nope"])
    assert "\n" not in str(info.value)
    with pytest.raises(TemplateError, match="weld_limit_deg"):
        load_mjcf(synthetic_path, weld_limit_deg=-1)


# ------------------------------------------------------------------ MyoHand
CARPALS = {"lunate_r", "scaphoid_r", "pisiform_r", "triquetrum_r", "capitate_r",
           "trapezium_r", "trapezoid_r", "hamate_r"}
METACARPALS = {f"{k}mc_r" for k in range(1, 6)}
PHALANGES = {"thumbprox_r", "thumbdist_r"} | {
    f"{k}{p}ph_r" for k in range(2, 6) for p in ("prox", "mid", "dist")}


def test_myohand_bones(hand):
    assert hand.n_bones == 29
    assert set(hand.bone_names) == {"radius_r", "ulna_r"} | CARPALS | METACARPALS | PHALANGES
    assert len(CARPALS) == 8 and len(METACARPALS) == 5 and len(PHALANGES) == 14
    hand.validate()
    assert hand.units == "mm"
    assert 100 < np.ptp(hand.rest, axis=0).max() < 1000  # a forearm and hand in mm


def test_myohand_vertices_match_mujoco(hand, hand_model):
    m = hand_model
    d = _posed(m)
    ulna = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ulna_r")
    seen = set()
    for g in range(m.ngeom):
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        b = m.geom_bodyid[g]
        while b not in (0, ulna):
            b = m.body_parentid[b]
        if b != ulna:
            continue
        mid = m.geom_dataid[g]
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_MESH, mid)
        v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        f = m.mesh_face[m.mesh_faceadr[mid]:m.mesh_faceadr[mid] + m.mesh_facenum[mid]]
        world = (d.geom_xmat[g].reshape(3, 3) @ v.T.astype(float)).T + d.geom_xpos[g]
        tv, tf = hand.bone_mesh(name)
        np.testing.assert_allclose(tv, world * 1000.0, atol=1e-6, rtol=0)
        assert np.array_equal(tf, f)
        seen.add(name)
    assert seen == set(hand.bone_names)


def test_myohand_limits_match_mujoco(hand, hand_model):
    m = hand_model
    d = _posed(m)
    n_dof = 0
    names = set()
    for j in hand.joints:
        T = hand.frames[j.child_frame].matrix
        assert np.array_equal(T, hand.frames[j.parent_frame].matrix)
        for axis, dof in enumerate(j.dofs):
            if dof is None:
                assert np.allclose(j.limits.degrees[axis], 2.0)
                continue
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, dof)
            assert m.jnt_type[jid] == mujoco.mjtJoint.mjJNT_HINGE and m.jnt_limited[jid]
            lo, hi = m.jnt_range[jid]
            assert j.limits.angles[axis, 0] == max(hi, 0.0)
            assert j.limits.angles[axis, 1] == max(-lo, 0.0)
            if axis == 0:  # the frame's x axis is the first hinge, at its anchor
                assert np.allclose(T[:3, 0], d.xaxis[jid], atol=1e-12)
                assert np.allclose(T[:3, 3], d.xanchor[jid] * 1000, atol=1e-9)
            else:  # y: the second hinge made orthogonal to x
                assert T[:3, axis] @ d.xaxis[jid] > 0.5
            assert hand.metadata["qpos_map"][dof] == (j.name, axis)
            n_dof += 1
            names.add(dof)
    assert n_dof == 23
    hinges = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(m.njnt)
              if m.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE}
    assert names == hinges
    assert len(hand.joints) == 28  # a tree over 29 bones
    assert count_cycles(hand) == 0


# ------------------------------------------------------------------ round trips
def _assert_same(t, t2, dofs: bool = True):
    assert t2.bone_names == t.bone_names
    assert np.array_equal(t2.faces, t.faces)
    assert np.array_equal(t2.vertex_bone, t.vertex_bone)
    np.testing.assert_allclose(t2.rest, t.rest, atol=1e-4, rtol=0)
    assert [j.name for j in t2.joints] == [j.name for j in t.joints]
    assert set(t2.frames) == set(t.frames)
    for name, f in t.frames.items():
        assert t2.frames[name].bone == f.bone and t2.frames[name].kind == f.kind
        np.testing.assert_allclose(t2.frames[name].matrix, f.matrix, atol=1e-6, rtol=0)
    for j, j2 in zip(t.joints, t2.joints, strict=True):
        assert (j2.parent, j2.child, j2.parent_frame, j2.child_frame) == (
            j.parent, j.child, j.parent_frame, j.child_frame)
        np.testing.assert_allclose(j2.limits.angles, j.limits.angles, atol=1e-9, rtol=0)
        assert j2.limits.shift == j.limits.shift
        if dofs:
            assert j2.dofs == j.dofs


def _compiles_and_steps(path: Path):
    m = mujoco.MjModel.from_xml_path(str(path))
    d = mujoco.MjData(m)
    for _ in range(5):
        mujoco.mj_step(m, d)
    assert np.all(np.isfinite(d.qpos))
    return m


def test_myohand_round_trip(hand, tmp_path):
    path = save_mjcf(hand, tmp_path / "hand.xml")
    m = _compiles_and_steps(path)
    assert m.njnt == 23 and all(m.jnt_limited)
    msh = sorted(p.name for p in (tmp_path / "hand_meshes").iterdir())
    assert len(msh) == 29 and all(n.endswith(".msh") for n in msh)
    t2 = load_mjcf(path)
    _assert_same(hand, t2)
    t2.validate()
    # without skelmorph's stored record, the geometry alone gives the same frames and limits
    xml = path.read_text()
    plain = tmp_path / "plain.xml"
    plain.write_text(re.sub(r"<custom>.*?</custom>", "", xml, flags=re.S))
    t3 = load_mjcf(plain)
    assert set(t3.bone_names) == set(hand.bone_names)
    for j in hand.joints:
        j3 = t3.joint(j.name)
        assert j3.parent == j.parent and j3.dofs == j.dofs
        np.testing.assert_allclose(j3.limits.angles, j.limits.angles, atol=1e-9, rtol=0)
        np.testing.assert_allclose(t3.frames[j3.child_frame].matrix,
                                   hand.frames[j.child_frame].matrix, atol=1e-6, rtol=0)
    for name in hand.bone_names:
        np.testing.assert_allclose(t3.bone_mesh(name)[0], hand.bone_mesh(name)[0], atol=1e-4)


def test_synthetic_round_trip_with_cycle_and_landmark(synthetic, tmp_path):
    t = synthetic.copy()
    T = np.eye(4)
    T[:3, 3] = t.bone_mesh("w")[0].mean(0)
    t.frames["w_tip"] = Frame("w_tip", "w", T, kind="landmark")
    T2 = _frame(t, "tipgeom").copy()
    t.frames["loop:p"] = Frame("loop:p", "w", T2)
    t.frames["loop:c"] = Frame("loop:c", "tipgeom", T2)
    t.joints.append(Joint("loop", "w", "tipgeom", "loop:p", "loop:c",
                          JointLimits(np.full((3, 2), 0.3), 1.5), ["q", None, None]))
    t.validate()
    assert count_cycles(t) == 1
    path = save_mjcf(t, tmp_path / "syn_out")  # suffix added
    assert path.suffix == ".xml"
    m = _compiles_and_steps(path)
    assert m.neq == 1  # the cycle joint as a connect constraint
    assert "joints off the spanning tree" in path.read_text()
    t2 = load_mjcf(path)
    _assert_same(t, t2)
    assert count_cycles(t2) == 1


def test_dog_round_trip(tmp_path):
    pytest.importorskip("dm_control")
    from skelmorph.datasets import dog

    t = dog(skin=False)
    path = save_mjcf(t, tmp_path / "dog.xml")
    m = _compiles_and_steps(path)
    assert m.njnt == 73
    _assert_same(t, load_mjcf(path))
