"""glTF 2.0 binary (``.glb``) export of a template and its motion, and a reader for checks.

Written with the standard library (``json`` + ``struct``) and numpy: the format is a JSON
document and one binary buffer in a two-chunk container, so no dependency is needed (the
tests read the files back with the independent ``pygltflib`` and ``trimesh`` readers).
trimesh's own exporter was not used because it writes neither node animations nor skins.

Layout
------
* Units: metres (glTF's), converted from the template's mm; glTF's up axis is +Y, so a
  top node ``skelmorph_world`` rotates the template's world into it (``up_axis='z'``: a
  -90 degree turn about x, the default for models read from MJCF; ``'y'``: none, the
  default otherwise).
* One node per bone, nested along a breadth-first spanning tree of the joint graph
  (cycles broken, as for forward kinematics, :func:`skelmorph.skeleton.spanning_tree`). Bone
  ``b``'s node frame ``N_b`` (world, at rest) is its tree joint's frame on ``b`` (the
  child frame; the parent frame when the tree runs from a joint's child to its parent),
  or, for a root, the bone's centroid with world axes. A node's local transform is
  ``N_parent^-1 N_b`` and its mesh (one primitive: POSITION, NORMAL, indices) is written
  in the node frame.
* Motion: one animation; per bone node a ``translation`` and a ``rotation`` channel
  (LINEAR, quaternions ``x, y, z, w`` kept on one hemisphere from frame to frame) with the
  posed local transform ``(T_p N_p)^-1 (T_b N_b)``, ``T`` = the bone transforms of
  :func:`skelmorph.formats.motion.play_motion` (rest -> posed). Key times are the motion's
  times (must increase strictly), or ``f / fps``.
* Surfaces (skin, muscles): each a skinned mesh (``JOINTS_0``/``WEIGHTS_0``) bound with
  weight 1 to the bone of each vertex's nearest bone vertex, so it follows the bones in
  a viewer (rigidly per bone: a preview, not the soft-tissue transfer).
* ``asset.extras.skelmorph`` records the bone names, the root node and the up axis;
  each bone node has ``extras.skelmorph_bone``.

:func:`load_gltf_animation` reads such a file back (meshes in mm in the template's world,
rest node frames, and the bone transforms per key time) for round-trip checks.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..fsutil import atomic_file
from ..geometry.rigid import invert
from ..geometry.rotations import matrix_to_quat
from ..model import Template, TemplateError

__all__ = ["GltfContents", "load_gltf_animation", "node_frames", "save_gltf"]

_MAGIC = 0x46546C67  # b"glTF"
_JSON = 0x4E4F534A
_BIN = 0x004E4942
_FLOAT, _UINT, _USHORT = 5126, 5125, 5123
_ARRAY, _ELEMENT = 34962, 34963
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_DTYPE = {_FLOAT: "<f4", _UINT: "<u4", _USHORT: "<u2", 5121: "u1"}
MM_PER_M = 1000.0


def _up_rotation(up_axis: str) -> np.ndarray:
    if up_axis == "y":
        return np.eye(4)
    if up_axis == "z":  # world z -> glTF y, world y -> glTF -z
        U = np.eye(4)
        U[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
        return U
    raise TemplateError(f"up_axis must be 'y' or 'z' (got {up_axis!r})")


def node_frames(template: Template, root: str | int | None = None
                ) -> tuple[list[int], np.ndarray, list[int]]:
    """The node tree: (parent bone per bone, -1 for roots), node frames N (B, 4, 4) mm,
    and the bones in a parents-first order."""
    from ..skeleton import spanning_forest

    order, parent_known, _, _, roots = spanning_forest(template, root)
    B = template.n_bones
    parent = [-1] * B
    N = np.tile(np.eye(4), (B, 1, 1))
    index = {n: b for b, n in enumerate(template.bone_names)}
    for r in roots:
        N[r, :3, 3] = template.rest[template.vertex_bone == r].mean(axis=0)
    for j, pk in zip(order, parent_known, strict=True):
        joint = template.joints[j]
        p, c = index[joint.parent], index[joint.child]
        if pk:
            parent[c] = p
            N[c] = template.frames[joint.child_frame].matrix
        else:
            parent[p] = c
            N[p] = template.frames[joint.parent_frame].matrix
    seen = set()
    ordered = []
    # parents first: a BFS from the roots along the tree
    children: list[list[int]] = [[] for _ in range(B)]
    for b in range(B):
        if parent[b] >= 0:
            children[parent[b]].append(b)
    todo = list(roots)
    while todo:
        b = todo.pop(0)
        if b in seen:
            continue
        seen.add(b)
        ordered.append(b)
        todo.extend(children[b])
    return parent, N, ordered


def _xyzw(R: np.ndarray) -> np.ndarray:
    q = matrix_to_quat(R)  # (w, x, y, z), w >= 0
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


class _Writer:
    def __init__(self) -> None:
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, kind: str, ctype: int, target: int | None = None,
            minmax: bool = False, normalized: bool = False) -> int:
        a = np.ascontiguousarray(array, dtype=_DTYPE[ctype])
        while len(self.blob) % 4:
            self.blob.append(0)
        view = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": a.nbytes}
        if target is not None:
            view["target"] = target
        self.blob.extend(a.tobytes())
        self.views.append(view)
        n = _NCOMP[kind]
        acc = {"bufferView": len(self.views) - 1, "componentType": ctype,
               "count": int(a.size // n), "type": kind}
        if normalized:
            acc["normalized"] = True
        if minmax:
            flat = a.reshape(-1, n).astype(float)
            acc["min"] = flat.min(axis=0).tolist()
            acc["max"] = flat.max(axis=0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.where(length > 0, length, 1.0), np.array([0.0, 0.0, 1.0]))
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def save_gltf(template: Template, path, *, motion=None, fps: float = 30.0,
              up_axis: str | None = None, surfaces: bool = True,
              root: str | int | None = None) -> Path:
    """Write ``template`` (and ``motion``, a :class:`~skelmorph.formats.motion.Motion`) as
    a glTF 2.0 binary ``.glb`` (module doc); returns the path."""
    from .motion import play_motion

    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise TemplateError(f"{path.name}: a glTF binary file must end in .glb")
    template.validate()
    if up_axis is None:
        up_axis = "z" if template.metadata.get("up_axis", template.metadata.get(
            "source_format")) in ("z", "mjcf") else "y"
    U = _up_rotation(up_axis)
    parent, N, ordered = node_frames(template, root)
    B = template.n_bones
    Nm = N.copy()
    Nm[:, :3, 3] /= MM_PER_M
    w = _Writer()
    bone_colour = [0.89, 0.85, 0.74, 1.0]
    materials = [{"name": "bone", "pbrMetallicRoughness": {
        "baseColorFactor": bone_colour, "metallicFactor": 0.0, "roughnessFactor": 0.8}}]
    if surfaces and template.surfaces:
        materials.append({"name": "soft_tissue", "alphaMode": "BLEND", "doubleSided": True,
                          "pbrMetallicRoughness": {
                              "baseColorFactor": [0.85, 0.55, 0.5, 0.35],
                              "metallicFactor": 0.0, "roughnessFactor": 0.9}})
    meshes, nodes = [], []
    node_of = {b: b + 1 for b in range(B)}  # node 0 is the world node
    for b in range(B):
        v, f = template.bone_mesh(b)
        local = (v / MM_PER_M - Nm[b, :3, 3]) @ Nm[b, :3, :3]
        pos = w.add(local, "VEC3", _FLOAT, _ARRAY, minmax=True)
        nrm = w.add(_normals(local, f), "VEC3", _FLOAT, _ARRAY)
        idx = w.add(f.ravel(), "SCALAR", _UINT, _ELEMENT)
        meshes.append({"name": template.bone_names[b], "primitives": [{
            "attributes": {"POSITION": pos, "NORMAL": nrm}, "indices": idx,
            "material": 0, "mode": 4}]})
    rest_local = np.empty((B, 4, 4))
    for b in range(B):
        p = parent[b]
        rest_local[b] = Nm[b] if p < 0 else invert(Nm[p]) @ Nm[b]
    children: list[list[int]] = [[] for _ in range(B)]
    for b in ordered:
        if parent[b] >= 0:
            children[parent[b]].append(b)
    roots = [b for b in ordered if parent[b] < 0]
    world = {"name": "skelmorph_world", "rotation": _xyzw(U[:3, :3]).tolist(),
             "children": [node_of[r] for r in roots]}
    nodes.append(world)
    for b in range(B):
        node = {"name": template.bone_names[b], "mesh": b,
                "translation": rest_local[b, :3, 3].tolist(),
                "rotation": _xyzw(rest_local[b, :3, :3]).tolist(),
                "extras": {"skelmorph_bone": template.bone_names[b]}}
        if children[b]:
            node["children"] = [node_of[c] for c in children[b]]
        nodes.append(node)
    scene_nodes = [0]
    skins = []
    if surfaces and template.surfaces:
        from scipy.spatial import cKDTree

        tree = cKDTree(template.rest)
        G_rest = np.einsum("ij,bjk->bik", U, Nm)  # glTF world of each bone node at rest
        ibm = np.einsum("bij,jk->bik", invert(G_rest), U)  # mesh space = template world (m)
        ibm_acc = w.add(np.transpose(ibm, (0, 2, 1)).reshape(-1), "MAT4", _FLOAT)
        skins.append({"name": "bones", "joints": [node_of[b] for b in range(B)],
                      "inverseBindMatrices": ibm_acc, "skeleton": 0})
        for s in template.surfaces:
            v = s.vertices / MM_PER_M
            _, nearest = tree.query(s.vertices)
            joints = template.vertex_bone[nearest]
            jnt = np.zeros((len(v), 4), dtype=np.uint16)
            jnt[:, 0] = joints
            wt = np.zeros((len(v), 4))
            wt[:, 0] = 1.0
            pos = w.add(v, "VEC3", _FLOAT, _ARRAY, minmax=True)
            nrm = w.add(_normals(v, s.faces), "VEC3", _FLOAT, _ARRAY)
            ja = w.add(jnt, "VEC4", _USHORT, _ARRAY)
            wa = w.add(wt, "VEC4", _FLOAT, _ARRAY)
            idx = w.add(s.faces.ravel(), "SCALAR", _UINT, _ELEMENT)
            meshes.append({"name": s.name, "primitives": [{
                "attributes": {"POSITION": pos, "NORMAL": nrm, "JOINTS_0": ja, "WEIGHTS_0": wa},
                "indices": idx, "material": 1, "mode": 4}]})
            nodes.append({"name": f"surface:{s.name}", "mesh": len(meshes) - 1, "skin": 0})
            scene_nodes.append(len(nodes) - 1)
    animations = []
    if motion is not None:
        T = play_motion(template, motion)
        F = len(T)
        times = np.asarray(motion.times, dtype=float)
        if F > 1 and np.any(np.diff(times) <= 0):
            times = np.arange(F) / float(fps)
        if F > 1 and np.any(np.diff(times.astype(np.float32)) <= 0):
            raise TemplateError("motion key times collide in float32: give increasing times")
        W = T @ N[None]  # (F, B, 4, 4) posed node frames, mm
        W[..., :3, 3] /= MM_PER_M
        par = np.array(parent)
        Lp = np.where((par >= 0)[None, :, None, None],
                      invert(W[:, np.maximum(par, 0)]) @ W, W)
        q = _xyzw(Lp[..., :3, :3])  # (F, B, 4)
        for f in range(1, F):  # one hemisphere from frame to frame
            flip = (q[f] * q[f - 1]).sum(axis=1) < 0
            q[f, flip] *= -1.0
        t_acc = w.add(times, "SCALAR", _FLOAT, minmax=True)
        samplers, channels = [], []
        for b in range(B):
            tr = w.add(Lp[:, b, :3, 3], "VEC3", _FLOAT)
            ro = w.add(q[:, b], "VEC4", _FLOAT)
            for path_name, acc in (("translation", tr), ("rotation", ro)):
                samplers.append({"input": t_acc, "output": acc, "interpolation": "LINEAR"})
                channels.append({"sampler": len(samplers) - 1,
                                 "target": {"node": node_of[b], "path": path_name}})
        animations.append({"name": str(motion.metadata.get("source", "motion")),
                           "samplers": samplers, "channels": channels})
    doc = {
        "asset": {"version": "2.0", "generator": "skelmorph",
                  "extras": {"skelmorph": {"bones": list(template.bone_names),
                                           "world_node": 0, "up_axis": up_axis,
                                           "units": "m"}}},
        "scene": 0,
        "scenes": [{"name": str(template.metadata.get("name", path.stem)),
                    "nodes": scene_nodes}],
        "nodes": nodes, "meshes": meshes, "materials": materials,
        "accessors": w.accessors, "bufferViews": w.views,
        "buffers": [{"byteLength": len(w.blob)}],
    }
    if skins:
        doc["skins"] = skins
    if animations:
        doc["animations"] = animations
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    blob = bytes(w.blob) + b"\0" * (-len(w.blob) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    with atomic_file(path) as staged, open(staged, "wb") as fh:
        fh.write(struct.pack("<III", _MAGIC, 2, total))
        fh.write(struct.pack("<II", len(js), _JSON))
        fh.write(js)
        fh.write(struct.pack("<II", len(blob), _BIN))
        fh.write(blob)
    return path


# ============================================================================ reading
@dataclass
class GltfContents:
    """A skelmorph ``.glb`` read back (mm, in the template's world frame).

    Attributes
    ----------
    bone_names : list of str
    meshes : bone name -> (vertices (n, 3) mm in the world at rest, faces (m, 3))
    rest_frames : (B, 4, 4) node frames ``N_b`` at rest (mm)
    times : (F,) key times (s); empty without animation
    bone_transforms : (F, B, 4, 4) rest -> posed per key time (mm)
    surfaces : surface name -> (vertices (n, 3) mm, faces (m, 3))
    """

    bone_names: list[str]
    meshes: dict[str, tuple[np.ndarray, np.ndarray]]
    rest_frames: np.ndarray
    times: np.ndarray
    bone_transforms: np.ndarray
    surfaces: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


def _read_glb(path: Path) -> tuple[dict, bytes]:
    data = path.read_bytes()
    if len(data) < 20:
        raise TemplateError(f"{path.name} is too short to be a .glb file")
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != _MAGIC or version != 2:
        raise TemplateError(f"{path.name} is not a glTF 2.0 binary (.glb) file")
    off = 12
    doc, blob = None, b""
    while off + 8 <= min(total, len(data)):
        n, kind = struct.unpack_from("<II", data, off)
        chunk = data[off + 8:off + 8 + n]
        if kind == _JSON:
            doc = json.loads(chunk.decode("utf-8"))
        elif kind == _BIN:
            blob = chunk
        off += 8 + n
    if doc is None:
        raise TemplateError(f"{path.name}: no JSON chunk")
    return doc, blob


def _accessor(doc: dict, blob: bytes, i: int) -> np.ndarray:
    acc = doc["accessors"][i]
    view = doc["bufferViews"][acc["bufferView"]]
    n = _NCOMP[acc["type"]]
    dt = np.dtype(_DTYPE[acc["componentType"]])
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    a = np.frombuffer(blob, dtype=dt, count=acc["count"] * n, offset=start)
    return a.reshape(acc["count"], n) if n > 1 else a


def _trs(node: dict) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=float).reshape(4, 4).T
    M = np.eye(4)
    if "rotation" in node:
        M[:3, :3] = Rotation.from_quat(node["rotation"]).as_matrix()
    if "translation" in node:
        M[:3, 3] = node["translation"]
    return M


def load_gltf_animation(path) -> GltfContents:
    """Read a ``.glb`` written by :func:`save_gltf` (module doc), in mm."""
    from scipy.spatial.transform import Rotation

    path = Path(path)
    if not path.is_file():
        raise TemplateError(f"glTF file not found: {path}")
    doc, blob = _read_glb(path)
    info = doc.get("asset", {}).get("extras", {}).get("skelmorph")
    if not info:
        raise TemplateError(f"{path.name} was not written by skelmorph (no asset.extras)")
    names = list(info["bones"])
    nodes = doc["nodes"]
    world = int(info["world_node"])
    U = _trs(nodes[world])
    node_of = {nd["extras"]["skelmorph_bone"]: i for i, nd in enumerate(nodes)
               if "skelmorph_bone" in nd.get("extras", {})}
    parent = {}
    for i, nd in enumerate(nodes):
        for c in nd.get("children", []):
            parent[c] = i
    local_rest = {i: _trs(nd) for i, nd in enumerate(nodes)}

    def global_matrix(i: int, local: dict) -> np.ndarray:
        M = local[i]
        while i in parent:
            i = parent[i]
            M = local[i] @ M
        return M

    Uinv = np.linalg.inv(U)
    B = len(names)
    rest = np.empty((B, 4, 4))
    meshes = {}
    for b, name in enumerate(names):
        i = node_of[name]
        G = Uinv @ global_matrix(i, local_rest)
        rest[b] = G
        prim = doc["meshes"][nodes[i]["mesh"]]["primitives"][0]
        v = _accessor(doc, blob, prim["attributes"]["POSITION"]).astype(float)
        f = _accessor(doc, blob, prim["indices"]).astype(np.int64).reshape(-1, 3)
        meshes[name] = ((v @ G[:3, :3].T + G[:3, 3]) * MM_PER_M, f)
    surfaces = {}
    for nd in nodes:
        if "skin" in nd and "mesh" in nd:
            prim = doc["meshes"][nd["mesh"]]["primitives"][0]
            v = _accessor(doc, blob, prim["attributes"]["POSITION"]).astype(float)
            f = _accessor(doc, blob, prim["indices"]).astype(np.int64).reshape(-1, 3)
            surfaces[nd["name"].split(":", 1)[-1]] = (v * MM_PER_M, f)
    times = np.zeros(0)
    transforms = np.zeros((0, B, 4, 4))
    if doc.get("animations"):
        anim = doc["animations"][0]
        samplers = anim["samplers"]
        times = _accessor(doc, blob, samplers[0]["input"]).astype(float)
        F = len(times)
        tracks: dict[tuple[int, str], np.ndarray] = {}
        for ch in anim["channels"]:
            s = samplers[ch["sampler"]]
            tracks[ch["target"]["node"], ch["target"]["path"]] = _accessor(
                doc, blob, s["output"]).astype(float)
        transforms = np.empty((F, B, 4, 4))
        for f in range(F):
            local = dict(local_rest)
            for (i, what), values in tracks.items():
                M = local[i].copy()
                if what == "translation":
                    M[:3, 3] = values[f]
                elif what == "rotation":
                    M[:3, :3] = Rotation.from_quat(values[f]).as_matrix()
                local[i] = M
            for b, name in enumerate(names):
                G = Uinv @ global_matrix(node_of[name], local)
                transforms[f, b] = G @ np.linalg.inv(rest[b])
        transforms[..., :3, 3] *= MM_PER_M
    rest_mm = rest.copy()
    rest_mm[:, :3, 3] *= MM_PER_M
    return GltfContents(bone_names=names, meshes=meshes, rest_frames=rest_mm, times=times,
                        bone_transforms=transforms, surfaces=surfaces)
