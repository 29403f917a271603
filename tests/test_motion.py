"""Motions: MuJoCo qpos, keyframes, the MyoHand fist, OpenSim .mot, joint-axis tables."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.formats import motion as mo
from skelmorph.formats.motion import play_motion
from skelmorph.limits import limit_value
from skelmorph.model import TemplateError
from skelmorph.skeleton import forward_kinematics
from skelmorph.transfer import joint_angles


@functools.lru_cache(maxsize=1)
def _hand():
    return datasets.decimate(datasets.myohand(), 3000)


def _mujoco_bone_transforms(model, template, qpos_rows):
    """Per frame, each bone's body pose relative to qpos0 (mm), from MuJoCo itself."""
    import mujoco

    d = mujoco.MjData(model)
    names = [model.body(i).name for i in range(model.nbody)]
    bb = template.metadata["bone_body"]
    ids = [names.index(bb[b]) if b not in names else names.index(b) for b in template.bone_names]

    def poses(q):
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        W = np.tile(np.eye(4), (len(ids), 1, 1))
        W[:, :3, :3] = np.asarray(d.xmat)[ids].reshape(-1, 3, 3)
        W[:, :3, 3] = np.asarray(d.xpos)[ids] * 1000.0
        return W

    W0 = poses(model.qpos0)
    return np.stack([poses(q) @ np.linalg.inv(W0) for q in qpos_rows])


def test_motion_checks_its_shapes_and_template():
    with pytest.raises(TemplateError, match="times has"):
        mo.Motion(times=[0.0, 1.0], joint_rotvecs=np.zeros((3, 2, 3)))
    with pytest.raises(TemplateError, match="non-decreasing"):
        mo.Motion(times=[1.0, 0.0], joint_rotvecs=np.zeros((2, 2, 3)))
    with pytest.raises(TemplateError, match="NaN"):
        mo.Motion(times=[0.0], joint_rotvecs=np.full((1, 2, 3), np.nan))
    t = _hand()
    with pytest.raises(TemplateError, match="joints, the template"):
        play_motion(t, mo.Motion(times=[0.0], joint_rotvecs=np.zeros((1, 3, 3))))


def test_fist_is_deterministic_within_limits_and_matches_mujoco():
    t = _hand()
    q = mo.myohand_fist_qpos(t, n_frames=9, fraction=0.8)
    assert np.array_equal(q, mo.myohand_fist_qpos(t, n_frames=9, fraction=0.8))
    assert np.allclose(q[0], t.metadata["qpos0"])
    for rec in t.metadata["mujoco_joints"]:
        lo, hi = rec["range"]
        col = q[:, rec["qposadr"]]
        assert np.all(col >= lo - 1e-12) and np.all(col <= hi + 1e-12)
        if "flexion" in rec["name"]:
            assert col[-1] == pytest.approx(np.clip(0.8 * hi, lo, hi))
        else:
            assert np.all(col == col[0])
    m = mo.motion_from_qpos(t, q, fps=24)
    assert m.n_frames == 9 and m.times[1] == pytest.approx(1 / 24)
    # every joint rotation of the fist lies within the template's limits
    ang = np.stack([j.limits.angles for j in t.joints])
    for f in range(m.n_frames):
        assert np.all(limit_value(m.joint_rotvecs[f], ang) <= 1 + 1e-9)
    # forward kinematics of the motion = MuJoCo's own kinematics of the qpos (exact)
    T = play_motion(t, m)
    W = _mujoco_bone_transforms(datasets.myohand_model(), t, q)
    assert np.abs(T - W).max() < 1e-8


def test_qpos_from_poses_inverts_motion_from_qpos():
    t = _hand()
    q = mo.myohand_fist_qpos(t, n_frames=5)
    rng = np.random.default_rng(3)
    # abduction and deviation too: two hinges per joint, not orthogonal to the frame axes
    for rec in t.metadata["mujoco_joints"]:
        lo, hi = rec["range"]
        q[1:, rec["qposadr"]] = rng.uniform(0.5 * lo, 0.5 * hi, size=len(q) - 1)
    T = play_motion(t, mo.motion_from_qpos(t, q))
    back, residual = mo.qpos_from_poses(datasets.myohand_model(), t, T)
    assert np.abs(back - q).max() < 1e-9
    assert max(residual.values()) < 1e-9


def test_keyframes_of_a_saved_model(tmp_path):
    import mujoco

    from skelmorph.formats.mjcf import load_mjcf, save_mjcf

    t = _hand()
    with pytest.raises(TemplateError, match="no keyframes"):
        mo.keyframe_motion(t)
    xml = save_mjcf(t, tmp_path / "hand.xml")
    model = mujoco.MjModel.from_xml_path(str(xml))
    q = np.zeros((2, model.nq))
    q[1] = 0.5 * (model.jnt_range[:, 0] + model.jnt_range[:, 1])
    text = xml.read_text().replace(
        "</mujoco>", "<keyframe>" + "".join(
            f'<key name="k{i}" qpos="{" ".join(repr(float(x)) for x in row)}"/>'
            for i, row in enumerate(q)) + "</keyframe></mujoco>")
    xml.write_text(text)
    loaded = load_mjcf(xml)
    m = mo.keyframe_motion(loaded)
    assert m.metadata["keyframes"] == ["k0", "k1"] and m.n_frames == 2
    assert np.abs(m.joint_rotvecs[0]).max() < 1e-12
    W = _mujoco_bone_transforms(mujoco.MjModel.from_xml_path(str(xml)), loaded, q)
    assert np.abs(play_motion(loaded, m) - W).max() < 1e-8
    with pytest.raises(TemplateError, match="unknown keyframe"):
        mo.keyframe_motion(loaded, ["nope"])


def test_joint_axis_csv_and_mot_round_trip(tmp_path):
    t = _hand()
    m = mo.myohand_fist_motion(t, n_frames=4)
    m.shifts = np.random.default_rng(0).normal(0, 0.1, m.joint_rotvecs.shape)
    m.root_transforms = np.tile(np.eye(4), (4, 1, 1))
    m.root_transforms[:, :3, 3] = [[0, 0, k] for k in range(4)]
    for path, reader in ((tmp_path / "m.csv", mo.read_joint_csv), (tmp_path / "m.mot", None)):
        (mo.write_joint_csv if path.suffix == ".csv" else mo.write_mot)(path, m, t)
        back = reader(path, t) if reader else mo.read_mot(path, t)
        assert np.allclose(back.joint_rotvecs, m.joint_rotvecs, atol=1e-12)
        assert np.allclose(back.shifts, m.shifts, atol=1e-12)
        assert np.allclose(back.root_transforms, m.root_transforms, atol=1e-12)
        assert np.allclose(back.times, m.times)
    bad = tmp_path / "bad.csv"
    bad.write_text("time,nosuchjoint.x\n0,1\n")
    with pytest.raises(TemplateError, match="names no joint axis"):
        mo.read_joint_csv(bad, t)


def test_read_mot_coordinates_of_an_opensim_model(tmp_path, lowerlimb):
    from skelmorph.formats.opensim import body_poses, load_osim

    t = load_osim(lowerlimb / "automatic_ICL_MRI.osim")
    times = np.linspace(0, 1, 5)
    cols = {"hip_flexion_r": np.linspace(0, 40, 5), "hip_adduction_r": np.linspace(0, -8, 5),
            "hip_rotation_r": np.linspace(0, 12, 5), "knee_angle_r": np.linspace(0, -60, 5),
            "ankle_angle_r": np.linspace(0, 15, 5), "pelvis_tilt": np.linspace(0, 10, 5),
            "pelvis_tx": np.linspace(0, 0.2, 5)}
    lines = ["test", "version=1", f"nRows={len(times)}", f"nColumns={len(cols) + 1}",
             "inDegrees=yes", "endheader", "\t".join(["time", *cols])]
    lines += ["\t".join(str(v) for v in [times[i], *(c[i] for c in cols.values())])
              for i in range(len(times))]
    path = tmp_path / "walk.mot"
    path.write_text("\n".join(lines) + "\n")
    m = mo.read_mot(path, t)
    assert m.metadata["in_degrees"] and m.root_transforms is not None
    T = play_motion(t, m)
    # the same coordinates through the OpenSim joint chain of formats.opensim
    om = t.metadata["opensim"]
    rot = {"hip_flexion_r", "hip_adduction_r", "hip_rotation_r", "knee_angle_r",
           "ankle_angle_r", "pelvis_tilt"}
    P0 = body_poses(t.metadata)
    for f in range(len(times)):
        vals = {c: (np.radians(v[f]) if c in rot else v[f]) for c, v in cols.items()}
        P = body_poses(t.metadata, vals)
        for b, bone in enumerate(t.bone_names):
            body = next(k for k, v in om["bodies"].items() if bone in v["bones"])
            assert np.abs(P[body] @ np.linalg.inv(P0[body]) - T[f, b]).max() < 1e-8
    # joint_angles inverts the forward kinematics
    r, s = joint_angles(t, T[3])
    assert np.allclose(r, m.joint_rotvecs[3], atol=1e-10)
    assert np.allclose(forward_kinematics(t, r, s, root_transform=T[3, 0])[1:], T[3, 1:],
                       atol=1e-8)


def test_hinge_anchors_off_the_frame_origin_dog():
    """The dog's scapula hinges turn about anchors away from the joint frame's origin:
    ``load_mjcf`` records ``anchor_in_frame`` (checked here against MuJoCo's own anchors),
    so no anchor is assumed and the product of exponentials is exact, root free joint
    included."""
    import mujoco

    t = datasets.dog(target_vertices=8000, skin=False)
    model = mujoco.MjModel.from_xml_path(str(datasets.dog_model_path()))
    d = mujoco.MjData(model)
    d.qpos[:] = model.qpos0
    mujoco.mj_kinematics(model, d)
    rng = np.random.default_rng(0)
    q = np.tile(model.qpos0, (3, 1))
    for j in range(model.njnt):
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            lo, hi = model.jnt_range[j]
            q[1:, model.jnt_qposadr[j]] = rng.uniform(0.5 * lo, 0.5 * hi, 2)
    q[2, :3] += [0.1, 0.2, 0.05]
    loaded = mo.motion_from_qpos(t, q)
    assert loaded.metadata["anchors_assumed_at_frame_origin"] == []
    off_origin = []
    for rec in t.metadata["mujoco_joints"]:
        if rec["joint"] is not None and rec["type"] == "hinge":
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, rec["name"])
            F = t.frames[t.joint(rec["joint"]).parent_frame].matrix
            expected = F[:3, :3].T @ (d.xanchor[j] * 1000 - F[:3, 3])
            np.testing.assert_allclose(rec["anchor_in_frame"], expected, atol=1e-6)
            if np.linalg.norm(expected) > 10:
                off_origin.append(rec["name"])
    assert any("scapula" in n for n in off_origin)
    m = mo.motion_from_qpos(t, q)
    assert m.metadata["anchors_assumed_at_frame_origin"] == [] and m.shifts is not None
    W = _mujoco_bone_transforms(model, t, q)
    assert np.abs(play_motion(t, m) - W).max() < 1e-8
