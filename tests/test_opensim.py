"""OpenSim models: real lower-limb models against the ``opensim`` package, round trips, errors.

The references come from the ``opensim`` package (Simbody forward kinematics), not
from the loader. OpenSim upgrades 3.3 files by printing numbers with 6 significant
digits, so for the 3.3 models the joints' offset frames are set back to the file's
full-precision values (read here with a few lines of XML) before ``initSystem``.
"""

from __future__ import annotations

import json
import re
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from skelmorph.formats import meshes as M
from skelmorph.formats.opensim import body_poses, euler_xyz, load_osim, rotation_xyz, save_osim
from skelmorph.model import Frame, Joint, JointLimits, Template, TemplateError
from skelmorph.skeleton import count_cycles

osim = pytest.importorskip("opensim")
osim.Logger.setLevelString("error")
osim.Logger.removeFileSink()  # no opensim.log in the working folder

SUBJECTS = ["ICL_MRI", "JIA_MRI", "LHDL_CT", "TLEM2_CT"]
MODELS = [f"{kind}_{s}" for kind in ("automatic", "manual") for s in SUBJECTS]
SIX = ["pelvis", "femur_r", "tibia_r", "patella_r", "talus_r", "calcn_r"]
# bones whose mesh files exist (the manual models also carry the toes; the JIA and TLEM2
# manual pelvis files are absent, as is TLEM2's automatic pelvis)
EXPECTED_BONES = {
    "automatic_ICL_MRI": SIX, "automatic_JIA_MRI": SIX, "automatic_LHDL_CT": SIX,
    "automatic_TLEM2_CT": SIX[1:],
    "manual_ICL_MRI": SIX, "manual_JIA_MRI": SIX[1:] + ["toes_r"],
    "manual_LHDL_CT": SIX + ["toes_r"], "manual_TLEM2_CT": SIX[1:] + ["toes_r"],
}
_CACHE: dict[str, Template] = {}


def load(lowerlimb: Path, name: str) -> Template:
    """Each model once per session, unclean (vertices 1:1 with the files)."""
    if name not in _CACHE:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _CACHE[name] = load_osim(lowerlimb / f"{name}.osim", missing_geometry="skip",
                                     clean=False)
    return _CACHE[name]


def mat(t) -> np.ndarray:
    """SimTK Transform -> 4x4 with the translation in mm."""
    out = np.eye(4)
    out[:3, :3] = [[t.R().get(i, j) for j in range(3)] for i in range(3)]
    out[:3, 3] = [t.p().get(i) * 1000.0 for i in range(3)]
    return out


def joints_33(root: ET.Element):
    """(body element, its joint element) of each body of an OpenSim 3.3 file with a joint."""
    for body in root.iter("Body"):
        jw = body.find("Joint")
        if jw is not None and len(jw) > 0:
            yield body, jw[0]


def opensim_model(path: Path):
    """The model in the opensim package, 3.3 offsets restored to full precision."""
    model = osim.Model(str(path))
    root = ET.parse(path).getroot()
    if int(root.get("Version")) < 40000:
        for _, jel in joints_33(root):
            joint = model.getJointSet().get(jel.get("name"))
            wanted = {joint.getParentFrame().getName(): ("location_in_parent",
                                                         "orientation_in_parent"),
                      joint.getChildFrame().getName(): ("location", "orientation")}
            for k in range(joint.getPropertyByName("frames").size()):
                fr = joint.upd_frames(k)
                loc, ori = wanted[fr.getName()]
                fr.set_translation(osim.Vec3(*[float(x) for x in jel.find(loc).text.split()]))
                fr.set_orientation(osim.Vec3(*[float(x) for x in jel.find(ori).text.split()]))
    state = model.initSystem()
    return model, state


def raw_offsets(path: Path) -> dict[str, dict[str, tuple[str, np.ndarray]]]:
    """Per joint: side -> (body, offset translation in mm) as written in the file."""
    root = ET.parse(path).getroot()
    out: dict[str, dict] = {}
    if int(root.get("Version")) < 40000:
        for body, jel in joints_33(root):
            def vec(tag, jel=jel):
                return np.array(jel.find(tag).text.split(), float) * 1000

            out[jel.get("name")] = {
                "parent": (jel.find("parent_body").text.strip(), vec("location_in_parent")),
                "child": (body.get("name"), vec("location")),
            }
        return out
    for jel in root.find("Model/JointSet/objects"):
        frames = {f.get("name"): f for f in jel.find("frames")}
        sides = {}
        for side in ("parent", "child"):
            fr = frames[jel.find(f"socket_{side}_frame").text.strip()]
            sides[side] = (fr.find("socket_parent").text.strip().split("/")[-1],
                           np.array(fr.find("translation").text.split(), float) * 1000)
        out[jel.get("name")] = sides
    return out


# ----------------------------------------------------------------------------- real models
@pytest.mark.parametrize("name", MODELS)
def test_real_model_against_opensim(lowerlimb: Path, name: str):
    path = lowerlimb / f"{name}.osim"
    t = load(lowerlimb, name)
    t.validate()
    assert t.bone_names == EXPECTED_BONES[name]
    if name.startswith("automatic"):  # the count: six bones (TLEM2_CT: five)
        assert t.n_bones == (5 if "TLEM2" in name else 6)
    model, state = opensim_model(path)
    meta = t.metadata["opensim"]
    ground_pose = {b.getName(): mat(b.getTransformInGround(state)) for b in model.getBodySet()}
    ground_pose[model.getGround().getName()] = np.eye(4)
    offsets = raw_offsets(path)
    n_checked = 0
    for joint in model.getJointSet():
        jn = joint.getName()
        for side, fr in (("parent", joint.getParentFrame()), ("child", joint.getChildFrame())):
            ref = mat(fr.getTransformInGround(state))
            # the file's offset translation composed through opensim's body pose
            body, offset = offsets[jn][side]
            from_file = ground_pose[body] @ np.append(offset, 1.0)
            np.testing.assert_allclose(ref[:3, 3], from_file[:3], atol=1e-6)
            fname = f"{jn}_{side}"
            if fname in t.frames:
                mine = t.frames[fname].matrix
                n_checked += 1
            else:  # the side on ground / on a body without geometry: in metadata only
                mine = np.asarray(meta["joints"][jn][f"{side}_world"])
            np.testing.assert_allclose(mine[:3, 3], ref[:3, 3], atol=1e-6, err_msg=fname)
            np.testing.assert_allclose(mine[:3, :3], ref[:3, :3], atol=1e-9, err_msg=fname)
    assert n_checked >= 2 * (t.n_bones - 2)
    json.dumps(t.metadata)  # plain data, storable by the native format
    # bone vertices: the raw mesh file x scale factors, placed by opensim's body pose
    for bone in t.bone_names:
        g = meta["geometry"][bone]
        raw = lowerlimb / g["file"].replace("\\", "/")
        if raw.suffix == ".vtp":
            import vtk
            from vtk.util.numpy_support import vtk_to_numpy

            r = vtk.vtkXMLPolyDataReader()
            r.SetFileName(str(raw))
            r.Update()
            pts = vtk_to_numpy(r.GetOutput().GetPoints().GetData()).astype(float)
        else:
            import trimesh

            pts = np.asarray(trimesh.load(raw, process=False, maintain_order=True).vertices)
        scale = np.array(re.findall(r"[-\d.e]+", str(g["scale"])), float)
        assert np.allclose(scale, 0.001)  # these models: mm meshes in a metre model
        T = ground_pose[g["body"]]
        expected = (pts * scale * 1000.0) @ T[:3, :3].T + T[:3, 3]
        np.testing.assert_allclose(t.bone_mesh(bone)[0], expected, atol=1e-6, err_msg=bone)


def test_real_joints_limits_metadata(lowerlimb: Path):
    t = load(lowerlimb, "manual_JIA_MRI")  # the only model with anatomical ranges
    knee = t.joint("knee_r")
    assert (knee.parent, knee.child) == ("femur_r", "tibia_r")
    assert knee.dofs == [None, None, "knee_angle_r"]
    # knee_angle_r in [-120, 10] deg about +z
    np.testing.assert_allclose(knee.limits.angles, [[0, 0], [0, 0], [0.174532925199433,
                                                                    2.0943951023932]])
    assert knee.limits.shift == 0.0
    ankle = t.joint("ankle_r")
    np.testing.assert_allclose(ankle.limits.angles[2], [0.523598775598299, 0.872664625997165])
    jm = t.metadata["opensim"]["joints"]["ankle_r"]
    assert jm["type"] == "CustomJoint"
    assert jm["coordinates"]["ankle_angle_r"]["default"] == pytest.approx(-0.07390547)
    # non-zero default: the child frame is the parent frame turned by -0.0739 rad about z
    J = np.linalg.inv(t.frames["ankle_r_parent"].matrix) @ t.frames["ankle_r_child"].matrix
    np.testing.assert_allclose(J[:3, :3], rotation_xyz([0, 0, -0.07390547]), atol=1e-12)
    np.testing.assert_allclose(J[:3, 3], 0, atol=1e-9)
    # pelvis geometry missing: hip and ground joints keep the femur-side frame only
    assert set(t.metadata["opensim"]["frame_only_joints"]) == {"ground_pelvis", "hip_r"}
    assert "hip_r_child" in t.frames and "hip_r_parent" not in t.frames
    assert t.frames["hip_r_child"].bone == "femur_r"
    # the patella shares the tibia's body: a synthetic, rigid weld joint
    weld = t.joint("tibia_r_patella_r_weld")
    assert (weld.parent, weld.child) == ("tibia_r", "patella_r")
    assert not np.any(weld.limits.angles) and weld.limits.shift == 0.0
    auto = load(lowerlimb, "automatic_ICL_MRI")
    hip = auto.joint("hip_r")
    # hip: flexion about z, adduction about x, rotation about y; +-10 rad default -> pi
    assert hip.dofs == ["hip_adduction_r", "hip_rotation_r", "hip_flexion_r"]
    np.testing.assert_array_equal(hip.limits.angles, np.pi)
    assert auto.frames["ground_pelvis_child"].bone == "pelvis"
    axes = auto.metadata["opensim"]["joints"]["knee_r"]["axes"]
    assert [a["coordinate"] for a in axes if a["kind"] == "rotation"] == ["knee_angle_r", None,
                                                                           None]


def test_clean_default_removes_zero_area_faces(lowerlimb: Path):
    t = load_osim(lowerlimb / "automatic_JIA_MRI.osim")
    raw = load(lowerlimb, "automatic_JIA_MRI")
    assert t.bone_names == raw.bone_names
    assert len(raw.faces) - len(t.faces) > 900  # femur and tibia: ~500 each
    rep = M.mesh_report(t.rest, t.faces)
    assert rep["degenerate_faces"] == 0
    assert M.mesh_report(*raw.bone_mesh("femur_r"))["degenerate_faces"] > 400


def test_body_poses_follow_opensim(lowerlimb: Path):
    path = lowerlimb / "automatic_ICL_MRI.osim"
    t = load(lowerlimb, "automatic_ICL_MRI")
    values = {"pelvis_tilt": 0.2, "pelvis_tx": 0.05, "hip_flexion_r": 0.7,
              "hip_adduction_r": -0.2, "hip_rotation_r": 0.3, "knee_angle_r": -1.1,
              "ankle_angle_r": 0.25, "subtalar_angle_r": -0.1}
    poses = body_poses(t.metadata, values)
    model = osim.Model(str(path))
    state = model.initSystem()
    for k, v in values.items():
        model.getCoordinateSet().get(k).setValue(state, v, False)
    model.realizePosition(state)
    for b in model.getBodySet():
        np.testing.assert_allclose(poses[b.getName()], mat(b.getTransformInGround(state)),
                                   atol=1e-9)
    with pytest.raises(TemplateError, match="unknown coordinates"):
        body_poses(t.metadata, {"elbow_flexion": 1.0})


# ----------------------------------------------------------------------------- round trips
def compare_templates(t: Template, t2: Template) -> None:
    assert t2.bone_names == t.bone_names
    np.testing.assert_allclose(t2.rest, t.rest, atol=1e-6)
    np.testing.assert_array_equal(t2.faces, t.faces)
    assert {j.name for j in t2.joints} == {j.name for j in t.joints}
    for j in t.joints:
        j2 = t2.joint(j.name)
        assert (j2.parent, j2.child) == (j.parent, j.child)
        for a, b in ((j.parent_frame, j2.parent_frame), (j.child_frame, j2.child_frame)):
            np.testing.assert_allclose(t2.frames[b].matrix, t.frames[a].matrix, atol=1e-6)
            np.testing.assert_allclose(t2.frames[b].rotation, t.frames[a].rotation, atol=1e-9)
        np.testing.assert_allclose(j2.limits.angles, j.limits.angles, atol=1e-9)
        assert j2.limits.shift == pytest.approx(j.limits.shift, abs=1e-9)
    for name, fr in t.frames.items():
        assert name in t2.frames and t2.frames[name].bone == fr.bone
        np.testing.assert_allclose(t2.frames[name].matrix, fr.matrix, atol=1e-6)


def check_in_opensim(path: Path, t: Template) -> None:
    """The written model loads, initialises, and places frames and meshes like the template."""
    model = osim.Model(str(path))
    state = model.initSystem()
    assert model.getNumBodies() == t.n_bones
    for joint in model.getJointSet():
        for fr in (joint.getParentFrame(), joint.getChildFrame()):
            if fr.getName() in t.frames:
                np.testing.assert_allclose(mat(fr.getTransformInGround(state)),
                                           t.frames[fr.getName()].matrix, atol=1e-6)
    for b, body in enumerate(model.getBodySet()):
        assert body.getName() == t.bone_names[b]
        np.testing.assert_allclose(mat(body.getTransformInGround(state)), np.eye(4), atol=1e-9)
        mesh = osim.Mesh.safeDownCast(body.get_attached_geometry(0))
        file = path.parent / mesh.get_mesh_file()
        pm = osim.PolygonalMesh()
        pm.loadFile(str(file))  # Simbody's reader, the one OpenSim displays with
        v, _f = t.bone_mesh(b)
        assert pm.getNumVertices() == len(v) and pm.getNumFaces() == len(_f)
        s = mesh.get_scale_factors()
        for i in (0, len(v) // 2, len(v) - 1):
            p = pm.getVertexPosition(i)
            got = np.array([p.get(k) * s.get(k) * 1000.0 for k in range(3)])
            np.testing.assert_allclose(got, v[i], atol=1e-9)


@pytest.mark.parametrize("name,fmt", [("automatic_ICL_MRI", "obj"), ("manual_ICL_MRI", "vtp")])
def test_real_round_trip(lowerlimb: Path, tmp_path: Path, name: str, fmt: str):
    t = load(lowerlimb, name)
    p = save_osim(t, tmp_path / "out" / "model.osim", geometry_format=fmt)
    assert sorted(x.name for x in (tmp_path / "out" / "model_Geometry").iterdir()) == \
        sorted(f"{b}.{fmt}" for b in t.bone_names)
    assert sorted(x.name for x in (tmp_path / "out").iterdir()) == ["model.osim",
                                                                   "model_Geometry"]
    t2 = load_osim(p, clean=False)
    compare_templates(t, t2)
    for j in t.joints:
        assert t2.joint(j.name).dofs == j.dofs
    check_in_opensim(p, t)


def synthetic_template() -> Template:
    """Three bones in a cycle with asymmetric limits, shifts and extra frames."""
    rng = np.random.default_rng(4)
    bones = []
    for k, name in enumerate(["a", "b", "c"]):
        cube_v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
        cube_f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                           [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        bones.append((name, cube_v * 30 + [100.0 * k, 0, 0] + rng.normal(size=(8, 3)), cube_f))

    def frame(name, bone, angles, origin, kind="joint"):
        T = np.eye(4)
        T[:3, :3] = rotation_xyz(angles)
        T[:3, 3] = origin
        return Frame(name, bone, T, kind)

    frames = [
        frame("ab_p", "a", [0.3, -0.2, 1.0], [50, 10, 0]),
        # the child frame turned by 0.1 rad about the parent's x, shifted 0.5 mm
        Frame("ab_c", "b", frame("x", "a", [0.3, -0.2, 1.0], [50, 10, 0]).matrix
              @ np.block([[rotation_xyz([0.1, 0, 0]), np.array([[0.5], [0], [0]])],
                          [np.zeros((1, 3)), np.ones((1, 1))]])),
        frame("bc_p", "b", [0, 0, 0], [150, 0, 0]),
        frame("bc_c", "c", [0, 0, 0], [150, 0, 0]),
        frame("ca_p", "c", [0, 1.2, 0], [120, 30, 0]),
        frame("ca_c", "a", [0, 1.2, 0], [120, 30, 0]),
        frame("a_axes", "a", [0.1, 0.2, 0.3], [10, 20, 30], "anatomical"),
    ]
    joints = [
        Joint("ab", "a", "b", "ab_p", "ab_c",
              JointLimits([[0.5, 0.2], [0.0, 0.0], [1.0, 2.5]], 2.0), ["flex", None, "twist"]),
        Joint("bc", "b", "c", "bc_p", "bc_c", JointLimits([[np.pi, np.pi], [0, 0], [0, 0]],
                                                          np.inf)),
        Joint("ca", "c", "a", "ca_p", "ca_c", JointLimits([[0.1, 0.1]] * 3, 0.0)),
    ]
    return Template.from_bones(bones, frames=frames, joints=joints).validate()


def test_synthetic_round_trip(tmp_path: Path):
    t = synthetic_template()
    with pytest.warns(UserWarning, match="close cycles.*ca"):
        p = save_osim(t, tmp_path / "syn.osim")
    # the cycle-closing joint is not an OpenSim joint but comes back from <publications>
    assert "ca" not in [j.getName() for j in osim.Model(str(p)).getJointSet()]
    t2 = load_osim(p)
    compare_templates(t, t2)
    assert t2.frames["a_axes"].kind == "anatomical"
    assert t2.frames["ca_c"].kind == "joint" and t2.frames["ca_c"].bone == "a"
    assert count_cycles(t2) == 1
    assert t2.joint("ab").dofs == ["flex", None, "twist"]
    assert t2.joint("bc").limits.shift == np.inf
    check_in_opensim(p, t)
    # the rest rotation of "ab" (0.1 rad about x) is the flex coordinate's default
    model = osim.Model(str(p))
    assert model.getCoordinateSet().get("flex").getDefaultValue() == pytest.approx(0.1)


def rename_frame(t: Template, old: str, new: str) -> None:
    """Rename frame ``old`` to ``new`` in ``t`` and in the joints that use it."""
    fr = t.frames.pop(old)
    fr.name = new
    t.frames[new] = fr
    for j in t.joints:
        j.parent_frame = new if j.parent_frame == old else j.parent_frame
        j.child_frame = new if j.child_frame == old else j.child_frame


def test_names_opensim_cannot_hold_round_trip(tmp_path: Path):
    # MJCF's frame names ('radius_r:parent'), a space, and a joint named like a bone
    t = synthetic_template()
    rename_frame(t, "ab_p", "b:parent")
    rename_frame(t, "ab_c", "b:child")
    rename_frame(t, "a_axes", "a axes")
    rename_frame(t, "ca_c", "ca:child")  # a frame of the cycle-closing joint
    t.joints[0].name = "b"
    t.validate()
    with pytest.warns(UserWarning, match="close cycles"):
        p = save_osim(t, tmp_path / "names.osim")
    names = {fr.get("name") for fr in ET.parse(p).iter("PhysicalOffsetFrame")}
    assert {"b_parent", "b_child", "a_axes", "ca_child"} <= names
    check_in_opensim(p, t2 := load_osim(p))
    compare_templates(t, t2)
    assert set(t2.frames) == set(t.frames)
    assert t2.joint("b").dofs == t.joint("b").dofs
    assert t2.frames["a axes"].kind == "anatomical"


def test_other_joint_types_against_opensim(tmp_path: Path):
    """A model built with the opensim API: Free, Pin, Ball, Universal, Slider, Weld, ..."""
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * 40
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    M.save_mesh(tmp_path / "box.obj", v, f)
    model = osim.Model()
    model.setName("joint_types")
    rng = np.random.default_rng(7)
    kinds = ["FreeJoint", "PinJoint", "BallJoint", "UniversalJoint", "SliderJoint",
             "WeldJoint", "GimbalJoint", "PlanarJoint"]
    parent = model.getGround()
    for k, kind in enumerate(kinds):
        body = osim.Body(f"b{k}", 1.0, osim.Vec3(0), osim.Inertia(0.01))
        mesh = osim.Mesh("box.obj")
        mesh.set_scale_factors(osim.Vec3(0.001))
        body.attachGeometry(mesh)
        model.addBody(body)
        vec = lambda s=0.1: osim.Vec3(*rng.normal(scale=s, size=3))  # noqa: E731
        joint = getattr(osim, kind)(f"j{k}", parent, vec(), vec(1), body, vec(), vec(1))
        model.addJoint(joint)
        for c in range(joint.numCoordinates()):
            coord = joint.upd_coordinates(c)
            coord.setDefaultValue(float(rng.uniform(-0.6, 0.6)))
        parent = body
    model.finalizeConnections()
    path = tmp_path / "types.osim"
    model.printToXML(str(path))
    ref = osim.Model(str(path))
    state = ref.initSystem()
    t = load_osim(path)
    assert t.bone_names == [f"b{k}" for k in range(len(kinds))]
    for joint in ref.getJointSet():
        for side, fr in (("parent", joint.getParentFrame()), ("child", joint.getChildFrame())):
            name = f"{joint.getName()}_{side}"
            mine = t.frames[name].matrix if name in t.frames else \
                np.asarray(t.metadata["opensim"]["joints"][joint.getName()][f"{side}_world"])
            np.testing.assert_allclose(mine, mat(fr.getTransformInGround(state)), atol=1e-9,
                                       err_msg=f"{joint.getConcreteClassName()} {name}")
    for b, body in enumerate(ref.getBodySet()):
        T = mat(body.getTransformInGround(state))
        np.testing.assert_allclose(t.bone_mesh(b)[0], v @ T[:3, :3].T + T[:3, 3], atol=1e-9)
    assert t.joint("j1").dofs == [None, None, "j1_coord_0"]  # pin: about z
    assert t.joint("j4").limits.shift > 0 and not np.any(t.joint("j4").limits.angles)


def test_euler_xyz_inverts_rotation_xyz():
    rng = np.random.default_rng(0)
    for angles in list(rng.uniform(-3, 3, size=(50, 3))) + [[0.3, np.pi / 2, 0.2],
                                                            [0.1, -np.pi / 2, 0]]:
        R = rotation_xyz(angles)
        np.testing.assert_allclose(rotation_xyz(euler_xyz(R)), R, atol=1e-12)


# ----------------------------------------------------------------------------- errors
def edited(lowerlimb: Path, tmp_path: Path, name: str, old: str, new: str) -> Path:
    """A copy of a real model (geometry found through geometry_dir) with one edit."""
    src = (lowerlimb / f"{name}.osim").read_text()
    assert old in src
    out = tmp_path / f"{name}.osim"
    out.write_text(src.replace(old, new, 1))
    return out


def test_errors(lowerlimb: Path, tmp_path: Path):
    gdir = lowerlimb / "automatic_ICL_MRI_Geometries"
    with pytest.raises(TemplateError, match="not found"):
        load_osim(tmp_path / "absent.osim")
    (tmp_path / "x.osim").write_text("<html><body/></html>")
    with pytest.raises(TemplateError, match="not an OpenSim file"):
        load_osim(tmp_path / "x.osim")
    (tmp_path / "y.osim").write_bytes(b"\x89PNG garbage")
    with pytest.raises(TemplateError, match="not an OpenSim file"):
        load_osim(tmp_path / "y.osim")
    # geometry beside the copy is missing: the message names the file and the folders
    p = edited(lowerlimb, tmp_path, "automatic_ICL_MRI", "<credits>", "<credits>")
    with pytest.raises(TemplateError, match=r"pelvis_no_sacrum\.obj.*looked in.*geometry_dir="):
        load_osim(p)
    assert load_osim(p, geometry_dir=gdir).n_bones == 6
    with pytest.warns(UserWarning, match="not found; skipped"):
        with pytest.raises(TemplateError, match="no bone geometry found"):
            load_osim(p, missing_geometry="warn")
    p = edited(lowerlimb, tmp_path, "automatic_ICL_MRI",
               "<socket_parent>/bodyset/femur_r</socket_parent>",
               "<socket_parent>/bodyset/thigh</socket_parent>")
    with pytest.raises(TemplateError, match="thigh.*not a body or frame"):
        load_osim(p, geometry_dir=gdir)
    p = edited(lowerlimb, tmp_path, "manual_ICL_MRI", "<parent_body>femur_r</parent_body>",
               "<parent_body>thigh</parent_body>")
    with pytest.raises(TemplateError, match="unknown parent body 'thigh'"):
        load_osim(p, geometry_dir=lowerlimb / "manual_ICL_MRI_Geometries")
    p = edited(lowerlimb, tmp_path, "automatic_ICL_MRI", '<CustomJoint name="knee_r">',
               '<EllipsoidJoint name="knee_r">')
    p.write_text(p.read_text().replace("</CustomJoint>\n\t\t\t\t<CustomJoint name=\"ankle_r\">",
                                       "</EllipsoidJoint>\n\t\t\t\t<CustomJoint name=\"ankle_r\">"))
    with pytest.raises(TemplateError, match="unsupported OpenSim joint type 'EllipsoidJoint'"):
        load_osim(p, geometry_dir=gdir)
    # a mm mesh declared as metres
    src = (lowerlimb / "automatic_ICL_MRI.osim").read_text()
    p = tmp_path / "scale.osim"
    p.write_text(src.replace("<scale_factors>0.001 0.001 0.001</scale_factors>",
                             "<scale_factors>1 1 1</scale_factors>", 1))
    with pytest.raises(TemplateError, match="mesh_scale=0.001"):
        load_osim(p, geometry_dir=gdir)
    assert load_osim(p, geometry_dir=gdir, mesh_scale=0.001).n_bones == 6


def test_save_errors_and_atomic(tmp_path: Path, monkeypatch):
    t = synthetic_template()
    t.joints = t.joints[:2]
    with pytest.raises(TemplateError, match="geometry_format"):
        save_osim(t, tmp_path / "m.osim", geometry_format="stl")
    with pytest.raises(TemplateError, match=r"must end in \.osim"):
        save_osim(t, tmp_path / "m.xml")
    bad = t.copy()
    bad.bone_names[0] = "bone a"
    with pytest.raises(TemplateError, match="cannot be an OpenSim"):
        save_osim(bad, tmp_path / "m.osim")

    from skelmorph.formats import opensim as O

    def broken(path, *a, **k):
        Path(path).write_text("half")
        raise OSError("disk full")

    monkeypatch.setattr(O, "write_vtp", broken)
    with pytest.raises(OSError):
        save_osim(t, tmp_path / "out" / "m.osim")
    assert list((tmp_path / "out").iterdir()) == []  # nothing half-written, no temp folder
