"""Transfer onto subjects (soft tissue, motions, pose tracking) and exports that real tools open."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from skelmorph import datasets
from skelmorph.formats import motion as mo
from skelmorph.formats.motion import play_motion
from skelmorph.frames import with_positions
from skelmorph.geometry.rigid import per_label_kabsch
from skelmorph.geometry.rotations import rotvec_to_matrix
from skelmorph.model import Surface, TemplateError
from skelmorph.registration import RegistrationResult
from skelmorph.simulate import synthetic_subject
from skelmorph.simulate.subject import random_joint_rotvecs
from skelmorph.skeleton import forward_kinematics, posed_positions
from skelmorph.transfer import (
    TransferInfo,
    joint_angles,
    track_poses,
    transfer_geometry,
    transfer_surfaces,
)


@functools.lru_cache(maxsize=2)
def _hand(n: int = 3000):
    return datasets.decimate(datasets.myohand(), n)


def _hand_with_skin():
    """The hand with a 'skin': its convex hull pushed out 4 mm along the normals."""
    import trimesh

    t = _hand().copy()
    hull = trimesh.Trimesh(t.rest, t.faces).convex_hull.subdivide()
    v = np.asarray(hull.vertices) + 4.0 * np.asarray(hull.vertex_normals)
    t.surfaces = [Surface("skin", v, np.asarray(hull.faces))]
    return t


def _subject(template, seed=1, pose=None):
    pose = np.zeros((len(template.joints), 3)) if pose is None else pose
    return synthetic_subject(template, seed=seed, pose=pose, fuse=False, noise_mm=0.0).truth


def _result(source, subject):
    T = per_label_kabsch(source.rest, subject.rest, source.vertex_masses(), source.vertex_bone,
                         source.n_bones)
    return RegistrationResult(template=subject, source=source, bone_transforms=T,
                              initial_transform=np.eye(4))


def _edge_strain(v0, v1, faces):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    l0 = np.linalg.norm(v0[e[:, 0]] - v0[e[:, 1]], axis=1)
    l1 = np.linalg.norm(v1[e[:, 0]] - v1[e[:, 1]], axis=1)
    return np.abs(np.log(l1 / l0))


# ---------------------------------------------------------------------- animation
def test_a_motion_animates_a_registered_subject_on_its_own_frames():
    t = _hand()
    subject = _subject(t, seed=4)
    m = mo.myohand_fist_motion(t, n_frames=6)
    T_template = play_motion(t, m)
    T_subject = play_motion(subject, m)
    for f in range(m.n_frames):
        assert np.allclose(T_subject[f], forward_kinematics(subject, m.joint_rotvecs[f]))
        r, s = joint_angles(subject, T_subject[f])  # the same joint angles come back
        assert np.allclose(r, m.joint_rotvecs[f], atol=1e-10)
        assert np.abs(s).max() < 1e-9
    # the subject's frames differ from the template's, so the transforms do too
    assert np.abs(T_subject[-1] - T_template[-1])[:, :3, 3].max() > 1.0


# ---------------------------------------------------------------------- soft tissue
def test_soft_tissue_follows_a_rigid_motion_exactly():
    t = _hand_with_skin()
    G = np.eye(4)
    G[:3, :3] = rotvec_to_matrix(np.array([0.3, -0.2, 0.5]))
    G[:3, 3] = [10.0, -25.0, 4.0]
    moved = with_positions(t, t.rest @ G[:3, :3].T + G[:3, 3])
    skin = t.surfaces[0].vertices
    expected = skin @ G[:3, :3].T + G[:3, 3]
    out = transfer_surfaces(t, moved, iterations=5)
    assert out[0].name == "skin" and np.array_equal(out[0].faces, t.surfaces[0].faces)
    assert np.abs(out[0].vertices - expected).max() < 1e-6
    via_result = transfer_geometry(_result(t, moved), ["skin"], iterations=5)
    assert np.abs(via_result[0].vertices - expected).max() < 1e-6
    with pytest.raises(TemplateError, match="unknown surface"):
        transfer_surfaces(t, moved, ["fur"])
    with pytest.raises(TemplateError, match="share the template's bones"):
        transfer_surfaces(t, _hand(7200))


def test_dog_skin_onto_a_posed_morphed_dog():
    t = datasets.dog(target_vertices=8000)
    rv = 0.5 * random_joint_rotvecs(t, np.random.default_rng(0), "within")
    subject = synthetic_subject(t, seed=2, pose=rv, fuse=False, noise_mm=0.0,
                                scale_range=(0.9, 1.1)).truth
    info = TransferInfo()
    out = transfer_surfaces(t, subject, iterations=15, bone_spacing_relative=0.5, info=info)
    skin0 = t.surfaces[0]
    new = out[0].vertices
    assert np.all(np.isfinite(new)) and new.shape == skin0.vertices.shape
    assert info.soft_vertices == len(skin0.vertices) and len(info.levels) == 2
    simple = _result(t, subject).map_points(skin0.vertices)
    ours = _edge_strain(skin0.vertices, new, skin0.faces)
    theirs = _edge_strain(skin0.vertices, simple, skin0.faces)
    # shape matching keeps the skin far less torn than the per-bone interpolation
    assert np.percentile(ours, 99) < 0.6 * np.percentile(theirs, 99)
    assert ours.max() < theirs.max()
    # the skin stays about as far from the bones as it was
    from scipy.spatial import cKDTree

    d0 = cKDTree(t.rest).query(skin0.vertices)[0]
    d1 = cKDTree(subject.rest).query(new)[0]
    assert np.median(np.abs(d1 - d0)) < 0.15 * np.median(d0)


# ---------------------------------------------------------------------- tracking
def test_track_poses_recovers_hand_joint_angles():
    t = _hand(7200)
    q = mo.myohand_fist_qpos(t, n_frames=31, fraction=0.6)
    truth = mo.motion_from_qpos(t, q[[3, 5, 7]]).joint_rotvecs
    targets = [(posed_positions(t, forward_kinematics(t, r)), t.faces) for r in truth]
    tr = track_poses(t, targets)
    assert tr.joint_rotvecs.shape == truth.shape and np.all(tr.joints_valid)
    assert np.all(tr.residual < 0.05)  # mm, the targets are the posed bones themselves
    # the joint angles (DoF axes) vs the truth
    dof = np.array([[d is not None for d in j.dofs] for j in t.joints])
    err = np.degrees(np.abs(tr.joint_rotvecs - truth))[:, dof]
    moved = np.degrees(np.abs(truth[-1]))[dof].max()
    assert moved > 5.0
    assert np.median(err) < 0.1
    assert np.percentile(err, 90) < 0.5
    assert err.max() < 2.0
    m = tr.motion(t)
    assert np.allclose(play_motion(t, m), tr.bone_transforms, atol=1e-6)


# ---------------------------------------------------------------------- exports
def test_mjcf_export_plays_a_transferred_motion(tmp_path):
    import mujoco

    from skelmorph.formats.mjcf import save_mjcf

    t = _hand()
    subject = _subject(t, seed=5)
    q = mo.myohand_fist_qpos(t, n_frames=8, fraction=0.9)
    m = mo.motion_from_qpos(t, q)
    T = play_motion(subject, m)
    model = mujoco.MjModel.from_xml_path(str(save_mjcf(subject, tmp_path / "subject.xml")))
    qpos, residual = mo.qpos_from_poses(model, subject, T)
    assert max(residual.values()) < 1e-9  # the fist moves flexion hinges only
    d = mujoco.MjData(model)
    names = [model.body(i).name for i in range(model.nbody)]
    ids = [names.index(b) for b in subject.bone_names]

    def poses():
        W = np.tile(np.eye(4), (len(ids), 1, 1))
        W[:, :3, :3] = np.asarray(d.xmat)[ids].reshape(-1, 3, 3)
        W[:, :3, 3] = np.asarray(d.xpos)[ids] * 1000.0
        return W

    mujoco.mj_forward(model, d)
    W0 = poses()
    for f in range(len(qpos)):
        d.qpos[:] = qpos[f]
        mujoco.mj_forward(model, d)
        mujoco.mj_step(model, d)  # it also steps
        assert np.all(np.isfinite(d.qpos))
        d.qpos[:] = qpos[f]
        mujoco.mj_forward(model, d)
        assert np.abs(poses() @ np.linalg.inv(W0) - T[f]).max() < 1e-6


@pytest.mark.filterwarnings("ignore:save_osim. joint 'tibia_r_patella_r_weld'")
def test_registered_lower_limb_exports_to_opensim_and_plays(tmp_path, lowerlimb):
    opensim = pytest.importorskip("opensim")
    from skelmorph.formats.opensim import load_osim, save_osim
    from skelmorph.registration import register

    t = datasets.decimate(load_osim(lowerlimb / "automatic_ICL_MRI.osim"), 2500)
    sub = synthetic_subject(t, seed=3, pose=np.zeros((len(t.joints), 3)), fuse=False,
                            noise_mm=0.05, scale_range=(0.95, 1.05))
    cfg = {"schedule": {"max_iterations": 8},
           "levels": [{"kind": "skeleton"}, {"kind": "bones"},
                      {"kind": "clusters", "cluster_size_relative": 0.4}]}
    result = register(t, (sub.target_vertices, sub.target_faces), cfg)
    assert result.history[-1]["residual"] < 2.0
    path = save_osim(result.template, tmp_path / "subject.osim")
    model = opensim.Model(str(path))
    state = model.initSystem()
    assert model.getBodySet().getSize() == t.n_bones
    # joint frames where the registration put them (m -> mm)
    js = model.getJointSet()
    for k in range(js.getSize()):
        j = js.get(k)
        name = j.getParentFrame().getName()
        if name in result.template.frames:
            p = j.getParentFrame().getTransformInGround(state).p()
            got = np.array([p.get(i) for i in range(3)]) * 1000.0
            assert np.abs(got - result.template.frames[name].origin).max() < 1e-6
    # a coordinate motion: skelmorph's kinematics = OpenSim's
    back = load_osim(path)
    mot = tmp_path / "flex.mot"
    cols = {"hip_flexion_r": 30.0, "knee_angle_r": -45.0, "ankle_angle_r": 10.0,
            "pelvis_tilt": 5.0}
    mot.write_text("flex\nversion=1\ninDegrees=yes\nendheader\n" +
                   "\t".join(["time", *cols]) + "\n" +
                   "\t".join(["0.0", *(str(v) for v in cols.values())]) + "\n")
    T = play_motion(back, mo.read_mot(mot, back))[0]
    cs = model.getCoordinateSet()
    for c, v in cols.items():
        cs.get(c).setValue(state, np.radians(v), False)
    model.realizePosition(state)
    bs = model.getBodySet()
    for k in range(bs.getSize()):
        b = bs.get(k)
        X = b.getTransformInGround(state)
        R = np.array([[X.R().get(i, j) for j in range(3)] for i in range(3)])
        p = np.array([X.p().get(i) for i in range(3)]) * 1000.0
        bone = back.bone_index(b.getName())
        assert np.abs(R - T[bone, :3, :3]).max() < 1e-8
        assert np.abs(p - T[bone, :3, 3]).max() < 1e-5


def test_cli_export_and_transfer(tmp_path):
    import argparse

    from skelmorph.cli.transfer import add_commands
    from skelmorph.formats.gltf import load_gltf_animation
    from skelmorph.formats.native import save_native

    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers(dest="command", required=True))
    t = _hand_with_skin()
    save_native(t, tmp_path / "hand")
    args = parser.parse_args(["export", str(tmp_path / "hand"), str(tmp_path / "hand.glb"),
                              "--motion", "fist"])
    assert args.func(args) == 0
    g = load_gltf_animation(tmp_path / "hand.glb")
    assert len(g.times) == 24 and g.bone_names == t.bone_names
    args = parser.parse_args(["export", str(tmp_path / "hand"), str(tmp_path / "hand.xml")])
    assert args.func(args) == 0 and (tmp_path / "hand.xml").is_file()
    args = parser.parse_args(["transfer", "motion", str(tmp_path / "hand"), "fist", "-o",
                              str(tmp_path / "fist.csv")])
    assert args.func(args) == 0
    assert mo.read_joint_csv(tmp_path / "fist.csv", t).n_frames == 24
    # geometry: a result folder with a model/ (here the template moved rigidly) and source/
    res = tmp_path / "result"
    moved = with_positions(t, t.rest + [5.0, 0.0, 0.0])
    moved.surfaces = []
    save_native(moved, res / "model")
    save_native(t, res / "source")
    args = parser.parse_args(["transfer", "geometry", str(res), "-o", str(tmp_path / "out")])
    assert args.func(args) == 0
    from skelmorph.formats.native import load_native

    out = load_native(tmp_path / "out")
    assert np.abs(out.surfaces[0].vertices - (t.surfaces[0].vertices + [5.0, 0, 0])).max() < 1e-6
    with pytest.raises(TemplateError, match="only with a .glb"):
        args = parser.parse_args(["export", str(tmp_path / "hand"), str(tmp_path / "x.osim"),
                                  "--motion", "fist"])
        args.func(args)
