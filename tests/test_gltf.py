"""glTF 2.0 export: read back by independent readers (pygltflib, trimesh, Khronos validator)."""

from __future__ import annotations

import functools
import json
import shutil
import subprocess

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skelmorph import datasets
from skelmorph.formats import motion as mo
from skelmorph.formats.gltf import load_gltf_animation, node_frames, save_gltf
from skelmorph.formats.motion import play_motion
from skelmorph.model import Surface, TemplateError
from skelmorph.simulate import synthetic_subject


@functools.lru_cache(maxsize=1)
def _subject_with_skin():
    """A registered-like hand (morphed template) with a convex-hull 'skin'."""
    import trimesh

    t = datasets.decimate(datasets.myohand(), 3000)
    s = synthetic_subject(t, seed=7, pose=np.zeros((len(t.joints), 3)), fuse=False,
                          noise_mm=0.0).truth
    hull = trimesh.Trimesh(s.rest, s.faces).convex_hull
    s.surfaces = [Surface("skin", np.asarray(hull.vertices), np.asarray(hull.faces))]
    return t, s


def _accessor(gltf, blob, index):
    """Decode one accessor with pygltflib's objects (independent of skelmorph's reader)."""
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    n = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    dtype = {5126: "<f4", 5125: "<u4", 5123: "<u2"}[acc.componentType]
    a = np.frombuffer(blob, dtype=dtype, count=acc.count * n,
                      offset=(view.byteOffset or 0) + (acc.byteOffset or 0))
    return a.reshape(acc.count, n) if n > 1 else a


def _local(node, translation=None, rotation=None):
    M = np.eye(4)
    M[:3, :3] = Rotation.from_quat(rotation if rotation is not None else node.rotation
                                   ).as_matrix()
    M[:3, 3] = translation if translation is not None else node.translation
    return M


def test_gltf_round_trip_with_pygltflib_and_trimesh(tmp_path):
    pygltflib = pytest.importorskip("pygltflib")
    import trimesh

    t, subject = _subject_with_skin()
    motion = mo.myohand_fist_motion(t, n_frames=10)
    T = play_motion(subject, motion)
    path = save_gltf(subject, tmp_path / "hand.glb", motion=motion)

    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()
    assert g.asset.version == "2.0"
    bone_nodes = {n.name: i for i, n in enumerate(g.nodes) if n.mesh is not None and n.skin is None}
    assert sorted(bone_nodes) == sorted(subject.bone_names)
    assert len(g.skins) == 1 and len(g.skins[0].joints) == subject.n_bones
    parent = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}
    # the hierarchy is the spanning tree of the joints
    tree_parent, _, _ = node_frames(subject)
    for b, name in enumerate(subject.bone_names):
        p = parent[bone_nodes[name]]
        want = tree_parent[b]
        assert (g.nodes[p].name == "skelmorph_world") if want < 0 else \
            (g.nodes[p].name == subject.bone_names[want])
    # per-frame node transforms, composed here from the TRS channels
    anim = g.animations[0]
    times = _accessor(g, blob, anim.samplers[0].input)
    assert np.allclose(times, motion.times, atol=1e-6)
    tracks = {}
    for ch in anim.channels:
        output = anim.samplers[ch.sampler].output
        tracks[ch.target.node, ch.target.path] = _accessor(g, blob, output)
    U = _local(g.nodes[0], translation=[0, 0, 0])

    def world(i, f=None):
        n = g.nodes[i]
        if f is None or (i, "rotation") not in tracks:
            M = _local(n, translation=n.translation or [0, 0, 0],
                       rotation=n.rotation or [0, 0, 0, 1])
        else:
            M = _local(n, tracks[i, "translation"][f], tracks[i, "rotation"][f])
        return M if i not in parent else world(parent[i], f) @ M

    for b, name in enumerate(subject.bone_names):
        i = bone_nodes[name]
        W0 = world(i)
        for f in range(motion.n_frames):
            Tg = np.linalg.inv(U) @ world(i, f) @ np.linalg.inv(W0) @ U
            assert np.abs(Tg[:3, :3] - T[f, b, :3, :3]).max() < 1e-5
            assert np.abs(Tg[:3, 3] - T[f, b, :3, 3] / 1000.0).max() < 1e-5  # metres
        # the bone's mesh, in the world at rest (float32 precision)
        prim = g.meshes[g.nodes[i].mesh].primitives[0]
        v = _accessor(g, blob, prim.attributes.POSITION).astype(float)
        faces = _accessor(g, blob, prim.indices).reshape(-1, 3)
        rest_v, rest_f = subject.bone_mesh(b)
        got = (v @ W0[:3, :3].T + W0[:3, 3]) @ U[:3, :3]  # glTF world -> template world
        assert np.array_equal(faces, rest_f)
        assert np.abs(got * 1000.0 - rest_v).max() < 1e-3
    # skelmorph's own reader agrees
    back = load_gltf_animation(path)
    assert back.bone_names == subject.bone_names
    assert np.abs(back.bone_transforms[..., :3, :3] - T[..., :3, :3]).max() < 1e-5
    assert np.abs(back.bone_transforms[..., :3, 3] - T[..., :3, 3]).max() < 1e-2  # mm
    assert np.abs(back.surfaces["skin"][0] - subject.surfaces[0].vertices).max() < 1e-3
    # trimesh, a third reader: the scene's meshes at rest
    scene = trimesh.load(str(path))
    assert len(scene.geometry) == subject.n_bones + 1
    for name in subject.bone_names[:5]:
        node = next(n for n in scene.graph.nodes_geometry
                    if scene.graph[n][1] is not None and n == name)
        M, geom = scene.graph[node]
        v = np.asarray(scene.geometry[geom].vertices) @ M[:3, :3].T + M[:3, 3]
        rest_v, _ = subject.bone_mesh(name)
        assert np.abs(v @ U[:3, :3] * 1000.0 - rest_v).max() < 1e-3


def test_gltf_passes_the_khronos_validator(tmp_path):
    node = shutil.which("node")
    npm = shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node/npm not installed (the Khronos glTF validator runs on node)")
    root = subprocess.run([npm, "root", "-g"], capture_output=True, text=True).stdout.strip()
    check = ("const v=require('gltf-validator');const fs=require('fs');"
             "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])))"
             ".then(r=>console.log(JSON.stringify(r.issues)))"
             ".catch(e=>{console.log('FAILED '+e);process.exit(3)})")
    probe = subprocess.run([node, "-e", "require.resolve('gltf-validator')"],
                           env={"NODE_PATH": root, "PATH": "/usr/bin:/bin"},
                           capture_output=True)
    if probe.returncode != 0:
        pytest.skip("npm package gltf-validator not installed: "
                    "npm install -g gltf-validator@2.0.0-dev.3.10")
    t, subject = _subject_with_skin()
    path = save_gltf(subject, tmp_path / "hand.glb", motion=mo.myohand_fist_motion(t, 5))
    out = subprocess.run([node, "-e", check, str(path)], env={"NODE_PATH": root,
                                                               "PATH": "/usr/bin:/bin"},
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    issues = json.loads(out.stdout)
    assert issues["numErrors"] == 0, issues["messages"][:5]
    assert issues["numWarnings"] == 0, issues["messages"][:5]


def test_gltf_without_motion_and_bad_input(tmp_path):
    t, subject = _subject_with_skin()
    path = save_gltf(subject, tmp_path / "still.glb", surfaces=False, up_axis="y")
    back = load_gltf_animation(path)
    assert len(back.times) == 0 and back.surfaces == {}
    for b, name in enumerate(subject.bone_names):
        assert np.abs(back.meshes[name][0] - subject.bone_mesh(b)[0]).max() < 1e-3
    with pytest.raises(TemplateError, match=".glb"):
        save_gltf(subject, tmp_path / "x.gltf")
    with pytest.raises(TemplateError, match="up_axis"):
        save_gltf(subject, tmp_path / "x.glb", up_axis="w")
    (tmp_path / "junk.glb").write_bytes(b"not a gltf file at all")
    with pytest.raises(TemplateError, match="not a glTF"):
        load_gltf_animation(tmp_path / "junk.glb")
