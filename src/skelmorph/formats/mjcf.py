"""MuJoCo MJCF models: read a model's bone meshes and joints into a Template, write one back.

Reading (:func:`load_mjcf`)
---------------------------
The model is compiled with the ``mujoco`` package and posed at its reference
configuration ``qpos0`` (``mj_kinematics``). Every geom of type *mesh* is a bone; its
world vertices are ``p = geom_xpos + geom_xmat @ v`` for the compiled (scaled,
re-centred) ``mesh_vert`` ``v``, times ``length_scale`` (metres -> mm). Bodies
without a mesh are not bones: their joints and transforms compose through to the
next body down that has one.

Joints. Each bone's *main* body bone gets a joint to the main bone of its nearest
ancestor body that has a mesh. The MuJoCo joints met on the way (on the bodies
strictly below the parent bone's body, down to and including the child's body) form
that joint's degrees of freedom:

* frame origin: the first hinge's (or ball's) anchor ``xanchor``; with no hinge the
  child body's origin ``xpos``;
* frame axes: x = first hinge axis, y = second hinge axis made orthogonal to x
  (Gram-Schmidt), z = x cross y. With one hinge, y is the child body axis least
  aligned with x, made orthogonal (ties prefer body y, then z, then x), so a hinge
  along a body axis gets the body frame. With no hinge (a weld) or a ball, the frame
  axes are the child body's axes. A third hinge (or more) is put on the frame axis it
  is most aligned with;
* limits: a hinge ``[lo, hi]`` (rad) gives ``angles[axis] = (max(hi, 0), max(-lo, 0))``
  about its frame axis -- a range that excludes 0 (e.g. ``[0.2, 1.0]``) is widened to
  reach 0, since the reference pose must be admissible; magnitudes are clipped to pi.
  An unlimited hinge gets ``(pi, pi)``. A ball with range ``[0, r]`` gives ``(r, r)`` on
  all three axes (``(pi, pi)`` unlimited). Axes that are no DoF get ``weld_limit_deg``;
  the shift limit is ``weld_shift_mm``;
* slide joints: not rotations; a limited slide raises the shift limit to
  ``max(|lo|, |hi|) * length_scale`` mm, an unlimited one to infinity. They are listed
  in ``metadata['mujoco_joints']`` (type ``'slide'``) and ``metadata['qpos_map']`` with
  axis ``None``;
* free joints: on the root of a kept subtree they are ignored (the root bone has no
  parent joint). A free joint below another bone gives limits ``pi`` on all axes and
  shift ``inf``.

Several mesh geoms on one body: each is a bone; the largest (surface area) is the
body's main bone and carries the body's joint, the others are joined to it by weld
joints (frame = the geom's own frame) with the small default limits.

Names: a bone is named after its mesh, or after its geom when the mesh is used by
several geoms, with ``_2, _3, ...`` appended on a clash. The joint whose child is bone
``b`` is named ``b``; its frames are ``'b:parent'`` (on the parent bone) and
``'b:child'`` (on ``b``), equal at the reference pose.

Metadata: ``source``, ``length_scale``, ``mesh_files`` (bone -> mesh file or None),
``bone_body`` (bone -> MuJoCo body), ``mujoco_joints`` (list of dicts: name, type,
qposadr, joint, axis, axis_in_frame, range, limited), ``qpos_map`` (MuJoCo joint ->
``(template joint, frame axis)``), ``qpos0`` and ``keyframes`` (name -> qpos list).

Writing (:func:`save_mjcf`)
---------------------------
Bodies form a spanning forest of the joint graph: joints are taken in template order,
each one that joins two separate groups of bones; the others close cycles and are
written as ``<equality><connect>`` at the joint's parent-frame origin, and listed in an
XML comment. Each tree is rooted at a bone that is no tree joint's child (the one
reaching most bones); a root body is fixed in the world at its bone's centroid with
world axes. Every other body sits at its joint's child frame; DoF axes (``Joint.dofs``
not None) become hinges along the body's own axes, x first, named after the DoF,
``limited="true"``, ``range="-a- a+"`` (a zero-width range is written as ``[0, 1e-12]``
since MuJoCo needs lo < hi); joints without DoFs are welds (no MuJoCo joint). A tree
edge that runs from a joint's child to its parent gets negated hinge axes so that qpos
keeps the template's sign. Meshes are written in their body's frame, in model units
(metres), as MuJoCo ``.msh`` binary files in ``<stem>_meshes/`` (float32 vertices, vertex
and face order kept, duplicates and unused vertices kept). Frames that no tree joint
uses (landmarks, anatomical frames, frames of cycle joints) become ``<site>`` elements.

MJCF cannot say everything a template holds (shift limits, limits of non-DoF axes,
joint and frame names, cycle joints, bone order), so ``save_mjcf`` also records them as
JSON in ``<custom><text name="skelmorph">``: every tree joint (name, direction, bones,
frames in their bones' body frames, dofs, limits) and every site's frame. :func:`load_mjcf`
uses that record only where it still matches the model (same bones; one hinge per
recorded DoF, along that axis of the body frame; DoF limits only to absorb the rounding
of the written range, < 1e-6 rad; a site only where it did not move), so an edited XML
wins over a stale record. A joint written from its child to its parent comes back in
its own direction; its MuJoCo hinges then move the parent bone, which a template motion
cannot say (:func:`~skelmorph.formats.motion.motion_from_qpos` lists them as ignored).
With it, ``load_mjcf(save_mjcf(t))`` gives back ``t``'s bones
(names, order, faces; vertices to float32 precision in body coordinates, ~1e-5 mm),
frames (to ~1e-12 mm) and joints. Without it (the record deleted), a template read from
MJCF still comes back with the same frames and DoF limits; joints whose DoFs are not on
frame axes x, (x, y) or (x, y, z) come back with permuted frame axes, and a ball joint
comes back as three hinges.
"""

from __future__ import annotations

import json
import re
import struct
import warnings
from collections.abc import Sequence
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from ..fsutil import atomic_file
from ..model import Frame, Joint, JointLimits, Template, TemplateError

__all__ = ["load_mjcf", "save_mjcf"]

_AXIS_PREFERENCE = (1, 2, 0)
_STORE_TEXT = "skelmorph"


def _mujoco():
    try:
        import mujoco
    except ImportError:  # pragma: no cover - mujoco is a core dependency
        raise TemplateError("MJCF needs the mujoco package: pip install 'mujoco>=3.4,<4'") from None
    return mujoco


def _compile(source) -> tuple[object, str | None]:
    """An ``MjModel`` from a path or an ``MjModel`` (returned as is), and the source path."""
    mujoco = _mujoco()
    if isinstance(source, mujoco.MjModel):
        return source, None
    if isinstance(source, mujoco.MjSpec):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return source.compile(), None
        except ValueError as exc:
            msg = " ".join(str(exc).split())
            raise TemplateError(f"MuJoCo cannot compile the MjSpec: {msg}") from None
    path = Path(source)
    if not path.is_file():
        raise TemplateError(f"MJCF file not found: {str(path)!r}; give the path of a MuJoCo .xml")
    try:
        head = path.read_bytes()[:4096].decode("utf-8", errors="replace")
    except OSError as exc:
        raise TemplateError(f"cannot read {str(path)!r}: {exc}") from None
    if "<mujoco" not in head:
        raise TemplateError(
            f"{str(path)!r} is not an MJCF model (no <mujoco> element): give a MuJoCo .xml"
        )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as exc:
        msg = " ".join(str(exc).split())
        raise TemplateError(f"MuJoCo cannot compile {str(path)!r}: {msg}") from None
    return model, str(path.resolve())


def _mesh_path(m, i: int) -> str | None:
    """The file a compiled mesh was read from (None for inline meshes)."""
    adr = int(m.mesh_pathadr[i]) if hasattr(m, "mesh_pathadr") else -1
    if adr < 0:
        return None
    raw = bytes(m.paths[adr:])
    return raw.split(b"\0", 1)[0].decode("utf-8", errors="replace") or None


def _orthonormal_frame(x: np.ndarray, y_hint: np.ndarray | None, body_R: np.ndarray) -> np.ndarray:
    """Rotation with columns x, y, z: x given, y = hint (or a body axis) orthogonalised."""
    x = x / np.linalg.norm(x)
    candidates = []
    if y_hint is not None:
        candidates.append(y_hint)
    dots = np.abs(body_R.T @ x)
    order = sorted(_AXIS_PREFERENCE, key=lambda k: (round(dots[k], 9), _AXIS_PREFERENCE.index(k)))
    candidates += [body_R[:, k] for k in order]
    for c in candidates:
        y = c - (c @ x) * x
        n = np.linalg.norm(y)
        if n > 1e-6:
            y = y / n
            break
    z = np.cross(x, y)
    return np.column_stack([x, y, z])


def _limit_pair(lo: float, hi: float) -> tuple[float, float]:
    return (min(max(0.0, hi), np.pi), min(max(0.0, -lo), np.pi))


def _unique(name: str, used: set[str]) -> str:
    out, k = name, 2
    while out in used:
        out, k = f"{name}_{k}", k + 1
    used.add(out)
    return out


def load_mjcf(
    source,
    roots: Sequence[str] | None = None,
    *,
    skip_meshes: str | None = None,
    weld_limit_deg: float = 2.0,
    weld_shift_mm: float = 0.5,
    length_scale: float = 1000.0,
    qpos: Sequence[float] | None = None,
) -> Template:
    """Read a MuJoCo model's bones and joints as a :class:`Template` (mm, world frame at qpos0).

    Parameters
    ----------
    source : path of an MJCF ``.xml``, a compiled ``mujoco.MjModel`` or a ``mujoco.MjSpec``.
    roots : body names; keep only the bodies in their subtrees (default: all).
    skip_meshes : regular expression; mesh geoms whose mesh name matches it
        (``re.search``) are dropped.
    weld_limit_deg : limit (deg, both sides) of the axes that are no degree of freedom.
    weld_shift_mm : maximal joint shift (mm).
    length_scale : model units -> mm (1000 for metres).
    qpos : pose the model at this configuration instead of ``qpos0`` (``m.nq`` values;
        e.g. with coupled joints set by their equality constraints, which ``qpos0`` ignores).
        ``metadata["qpos0"]`` records the pose used.

    See the module docstring for the rules (joint frames, limits, names, metadata).
    """
    mujoco = _mujoco()
    if not 0.0 <= weld_limit_deg <= 180.0:
        raise TemplateError(f"weld_limit_deg must lie in [0, 180] deg (got {weld_limit_deg})")
    if not weld_shift_mm >= 0.0:
        raise TemplateError(f"weld_shift_mm must be >= 0 mm (got {weld_shift_mm})")
    if not length_scale > 0.0:
        raise TemplateError(f"length_scale must be > 0 (model units -> mm; got {length_scale})")
    model, path = _compile(source)
    m = model
    data = mujoco.MjData(m)
    if qpos is not None:
        qpos = np.asarray(qpos, dtype=float).ravel()
        if qpos.shape != (m.nq,) or not np.all(np.isfinite(qpos)):
            raise TemplateError(f"qpos must hold {m.nq} finite values (got {qpos.shape[0]})")
    data.qpos[:] = m.qpos0 if qpos is None else qpos
    mujoco.mj_kinematics(m, data)

    body_names = [m.body(b).name for b in range(m.nbody)]
    parent = np.asarray(m.body_parentid)
    keep = np.ones(m.nbody, dtype=bool)
    if roots is not None:
        roots = [roots] if isinstance(roots, str) else list(roots)
        root_ids = []
        for r in roots:
            if r not in body_names:
                valid = ", ".join(n for n in body_names if n)
                raise TemplateError(f"no body named {r!r} in the model; valid bodies: {valid}")
            root_ids.append(body_names.index(r))
        keep[:] = False
        keep[root_ids] = True
        for b in range(1, m.nbody):  # parents come before children in MuJoCo
            if keep[parent[b]]:
                keep[b] = True
    skip = re.compile(skip_meshes) if skip_meshes else None

    # ---- mesh geoms -> bones
    mesh_users = np.bincount(m.geom_dataid[m.geom_type == mujoco.mjtGeom.mjGEOM_MESH],
                             minlength=max(m.nmesh, 1))
    mesh_files = [_mesh_path(m, i) for i in range(m.nmesh)]
    used: set[str] = set()
    bones: list[tuple[str, np.ndarray, np.ndarray]] = []
    bone_geom: list[int] = []
    body_bones: dict[int, list[int]] = {}
    for g in range(m.ngeom):
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH or not keep[m.geom_bodyid[g]]:
            continue
        mid = int(m.geom_dataid[g])
        mesh_name = m.mesh(mid).name
        if skip is not None and skip.search(mesh_name):
            continue
        gname = m.geom(g).name
        base = mesh_name if (mesh_users[mid] == 1 or not gname) else gname
        name = _unique(base or f"mesh{mid}", used)
        va, nv = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
        fa, nf = m.mesh_faceadr[mid], m.mesh_facenum[mid]
        v = np.asarray(m.mesh_vert[va:va + nv], dtype=float)
        R = data.geom_xmat[g].reshape(3, 3)
        world = (v @ R.T + data.geom_xpos[g]) * length_scale
        faces = np.asarray(m.mesh_face[fa:fa + nf], dtype=np.int64)
        bone_geom.append(g)
        body_bones.setdefault(int(m.geom_bodyid[g]), []).append(len(bones))
        bones.append((name, world, faces))
    if not bones:
        what = "in the kept subtrees" if roots is not None else "in the model"
        raise TemplateError(
            f"no mesh geoms {what} ({path or 'MjModel'}): a template needs bone meshes"
        )

    def area(i: int) -> float:
        _, v, f = bones[i]
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())

    bones_by_id = list(bones)
    main_bone: dict[int, int] = {}
    for body, ids in body_bones.items():  # the largest; near ties (1e-6) go to the first
        areas = np.array([area(i) for i in ids])
        main_bone[body] = ids[int(np.flatnonzero(areas >= areas.max() * (1 - 1e-6))[0])]

    # ---- joints
    weld = np.radians(weld_limit_deg)
    frames: list[Frame] = []
    joints: list[Joint] = []
    mj_joints: list[dict] = []
    qpos_map: dict[str, tuple[str, int | None]] = {}
    jtype = mujoco.mjtJoint

    def add_joint(name: str, parent_bone: str, child_bone: str, T: np.ndarray,
                  limits: JointLimits, dofs: list) -> None:
        frames.append(Frame(f"{name}:parent", parent_bone, T.copy()))
        frames.append(Frame(f"{name}:child", child_bone, T.copy()))
        joints.append(Joint(name, parent_bone, child_bone, f"{name}:parent", f"{name}:child",
                            limits, dofs))

    for body in sorted(main_bone):
        child = main_bone[body]
        child_name = bones[child][0]
        # nearest ancestor body with a bone, and the bodies in between (child side last)
        chain = [body]
        anc = int(parent[body])
        while anc > 0 and keep[anc] and anc not in main_bone:
            chain.append(anc)
            anc = int(parent[anc])
        chain.reverse()
        has_parent = anc in main_bone and keep[anc]
        jids = [j for b in chain for j in range(m.body_jntadr[b],
                                                m.body_jntadr[b] + m.body_jntnum[b])]
        if not has_parent:
            # a root bone: its own (free) joints place it in the world; no template joint
            for j in jids:
                mj_joints.append(_joint_record(m, data, j, None, None, None))
            continue
        parent_name = bones[main_bone[anc]][0]
        hinges = [j for j in jids if m.jnt_type[j] == jtype.mjJNT_HINGE]
        balls = [j for j in jids if m.jnt_type[j] == jtype.mjJNT_BALL]
        body_R = data.xmat[body].reshape(3, 3)
        T = np.eye(4)
        if hinges:
            x = data.xaxis[hinges[0]]
            y = data.xaxis[hinges[1]] if len(hinges) > 1 else None
            T[:3, :3] = _orthonormal_frame(np.asarray(x), y, body_R)
            T[:3, 3] = data.xanchor[hinges[0]] * length_scale
        else:
            T[:3, :3] = body_R
            T[:3, 3] = (data.xanchor[balls[0]] if balls else data.xpos[body]) * length_scale
        angles = np.full((3, 2), weld)
        shift = float(weld_shift_mm)
        dofs: list[str | None] = [None, None, None]
        taken = np.zeros(3, dtype=bool)
        for j in jids:
            t = m.jnt_type[j]
            jname = m.joint(j).name
            lo, hi = (float(r) for r in m.jnt_range[j])
            limited = bool(m.jnt_limited[j])
            axis = None
            if t == jtype.mjJNT_HINGE:
                a_frame = T[:3, :3].T @ data.xaxis[j]
                k = hinges.index(j)
                if k < 2:
                    axis = k
                else:
                    free_axes = [i for i in range(3) if not taken[i]] or [0, 1, 2]
                    axis = max(free_axes, key=lambda i: abs(a_frame[i]))
                pair = _limit_pair(lo, hi) if limited else (np.pi, np.pi)
                if taken[axis]:  # two hinges on one frame axis: keep the wider range
                    pair = (max(pair[0], angles[axis, 0]), max(pair[1], angles[axis, 1]))
                angles[axis] = pair
                taken[axis] = True
                dofs[axis] = jname if dofs[axis] is None else f"{dofs[axis]}+{jname}"
                qpos_map[jname] = (child_name, axis)
            elif t == jtype.mjJNT_BALL:
                r = min(abs(hi), np.pi) if limited else np.pi
                for i in range(3):
                    if not taken[i]:
                        angles[i] = (r, r)
                        dofs[i] = jname
                        taken[i] = True
                qpos_map[jname] = (child_name, None)
            elif t == jtype.mjJNT_SLIDE:
                s = max(abs(lo), abs(hi)) * length_scale if limited else np.inf
                shift = max(shift, s)
                qpos_map[jname] = (child_name, None)
            else:  # free joint below another bone: unconstrained
                angles[:] = np.pi
                shift = np.inf
                qpos_map[jname] = (child_name, None)
            mj_joints.append(_joint_record(m, data, j, child_name, axis, T, length_scale))
        add_joint(child_name, parent_name, child_name, T,
                  JointLimits(angles=angles, shift=shift), dofs)

    # extra meshes of one body: welded to the body's main bone
    for body, ids in sorted(body_bones.items()):
        for i in ids:
            if i == main_bone[body]:
                continue
            g = bone_geom[i]
            T = np.eye(4)
            T[:3, :3] = data.geom_xmat[g].reshape(3, 3)
            T[:3, 3] = data.geom_xpos[g] * length_scale
            add_joint(bones[i][0], bones[main_bone[body]][0], bones[i][0], T,
                      JointLimits(angles=np.full((3, 2), weld), shift=weld_shift_mm),
                      [None, None, None])

    stored = _stored_info(m)
    order = stored.get("bones")
    if isinstance(order, list) and sorted(order) == sorted(b[0] for b in bones):
        pos = {n: i for i, n in enumerate(order)}
        perm = sorted(range(len(bones)), key=lambda i: pos[bones[i][0]])
        bones = [bones[i] for i in perm]
        bone_geom = [bone_geom[i] for i in perm]
    rank = {b[0]: i for i, b in enumerate(bones)}
    joints.sort(key=lambda jt: rank[jt.child])
    if stored:
        bone_of_body = {body: bones_by_id[i][0] for body, i in main_bone.items()}
        _apply_stored(stored, m, data, joints, frames, qpos_map, mj_joints, bone_of_body,
                      length_scale)

    keyframes = {}
    for k in range(m.nkey):
        kname = m.key(k).name or f"key{k}"
        keyframes[kname] = [float(q) for q in m.key_qpos[k]]
    metadata = {
        "source": path if path is not None else "MjModel",
        "source_format": "mjcf",
        "source_units": "m",
        "up_axis": "z",  # MuJoCo's world: z up
        "length_scale": float(length_scale),
        "roots": list(roots) if roots is not None else None,
        "mesh_files": {bones[i][0]: mesh_files[int(m.geom_dataid[bone_geom[i]])]
                       for i in range(len(bones))},
        "bone_body": {bones[i][0]: body_names[m.geom_bodyid[bone_geom[i]]]
                      for i in range(len(bones))},
        "mujoco_joints": mj_joints,
        "qpos_map": qpos_map,
        "qpos0": [float(q) for q in (m.qpos0 if qpos is None else qpos)],
        "keyframes": keyframes,
    }
    return Template.from_bones(bones, frames=frames, joints=joints, metadata=metadata)


def _apply_stored(stored: dict, m, data, joints: list[Joint], frames: list[Frame],
                  qpos_map: dict, mj_joints: list[dict], bone_of_body: dict[int, str],
                  length_scale: float) -> None:
    """Restore what :func:`save_mjcf` recorded: joint and frame names, DoF names, the limits
    MJCF cannot say (shift, non-DoF axes), extra frames (sites) and joints off the tree.

    Only entries that still match the model (same parent and child bones) are used.
    """
    mujoco = _mujoco()
    body_of_bone = {b: body for body, b in bone_of_body.items()}
    by_pair = {}
    for info in stored.get("joints", []):
        if isinstance(info, dict):
            rev = bool(info.get("reversed"))
            ends = (info.get("child"), info.get("parent")) if rev else (info.get("parent"),
                                                                         info.get("child"))
            by_pair[ends] = info
    for jt in joints:
        info = by_pair.get((jt.parent, jt.child))
        restored = None if info is None else _restored_joint(m, data, jt, info, mj_joints,
                                                             body_of_bone, length_scale)
        if restored is None:
            continue
        new, new_frames, hinge_axes = restored
        gone = {jt.parent_frame, jt.child_frame}
        frames[:] = [f for f in frames if f.name not in gone] + new_frames
        child_T = new_frames[1].matrix
        for k, rec in enumerate(mj_joints):
            if rec["joint"] != jt.name:
                continue
            axis = hinge_axes[rec["name"]]
            j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, rec["name"])
            # a tree edge written from the joint's child: MuJoCo moves the parent bone, which
            # a template motion cannot say (motion_from_qpos lists it as ignored)
            owner = None if info.get("reversed") else new.name
            mj_joints[k] = _joint_record(m, data, j, owner, axis, child_T, length_scale)
            qpos_map[rec["name"]] = (new.name, axis)
        jt.name, jt.parent, jt.child = new.name, new.parent, new.child
        jt.parent_frame, jt.child_frame = new.parent_frame, new.child_frame
        jt.limits, jt.dofs = new.limits, new.dofs
    # extra frames, written as sites
    kinds = stored.get("frames", {})
    taken = {f.name for f in frames}
    for i in range(m.nsite):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, i)
        body = int(m.site_bodyid[i])
        if name not in kinds or name in taken or body not in bone_of_body:
            continue
        T = np.eye(4)
        T[:3, :3] = data.site_xmat[i].reshape(3, 3)
        T[:3, 3] = data.site_xpos[i] * length_scale
        B = _body_world(data, body, length_scale)
        try:  # the recorded frame, unless the site was moved (MuJoCo rounds its quat, 1e-6)
            local = np.asarray(stored["sites_local"][name], dtype=float).reshape(4, 4)
            if np.abs(B @ local - T).max() < 1e-4:
                T = B @ local
        except (KeyError, TypeError, ValueError):
            pass
        frames.append(Frame(name, bone_of_body[body], T, kind=str(kinds[name])))
        taken.add(name)
    frame_bone = {f.name: f.bone for f in frames}
    bones = set(bone_of_body.values())
    for info in stored.get("other_joints", []):
        try:
            jt = Joint(str(info["name"]), str(info["parent"]), str(info["child"]),
                       str(info["parent_frame"]), str(info["child_frame"]),
                       JointLimits(angles=info["angles"], shift=float(info["shift"])),
                       list(info["dofs"]))
        except (KeyError, TypeError, ValueError):
            continue
        if (jt.parent in bones and jt.child in bones
                and frame_bone.get(jt.parent_frame) == jt.parent
                and frame_bone.get(jt.child_frame) == jt.child):
            joints.append(jt)
    order = stored.get("joint_order")
    if isinstance(order, list) and sorted(order) == sorted(j.name for j in joints):
        pos = {n: i for i, n in enumerate(order)}
        joints.sort(key=lambda jt: pos[jt.name])


def _body_world(data, body: int, length_scale: float) -> np.ndarray:
    """World pose (4x4, mm) of a MuJoCo body at the posed ``data``."""
    B = np.eye(4)
    B[:3, :3] = data.xmat[body].reshape(3, 3)
    B[:3, 3] = data.xpos[body] * length_scale
    return B


def _restored_joint(m, data, jt: Joint, info: dict, mj_joints: list[dict],
                    body_of_bone: dict[str, int], length_scale: float
                    ) -> tuple[Joint, list[Frame], dict[str, int]] | None:
    """The joint :func:`save_mjcf` recorded in ``info`` (name, direction, frames, dofs,
    limits), if the model still has it: the same bones, and one hinge per recorded DoF, in
    axis order, along that axis of the body's frame. Returns ``(joint, [parent frame,
    child frame], {hinge: frame axis})`` or None. DoF limits come from the model's ranges
    unless they differ from the record by rounding only (< 1e-6 rad)."""
    try:
        angles = np.asarray(info["angles"], dtype=float).reshape(3, 2)
        shift = float(info["shift"])
        dofs = [None if d is None else str(d) for d in info["dofs"]]
        name, parent, child = str(info["name"]), str(info["parent"]), str(info["child"])
        pf, cf = str(info["parent_frame"]), str(info["child_frame"])
        local = {n: np.asarray(info["frames_local"][n][1], dtype=float).reshape(4, 4)
                 for n in (pf, cf)}
        kinds = {n: str(info["frames_local"][n][0]) for n in (pf, cf)}
        reverse = bool(info.get("reversed"))
    except (KeyError, TypeError, ValueError, IndexError):
        return None
    if len(dofs) != 3 or parent not in body_of_bone or child not in body_of_bone:
        return None

    Tp = _body_world(data, body_of_bone[parent], length_scale) @ local[pf]
    Tc = _body_world(data, body_of_bone[child], length_scale) @ local[cf]
    body_frame = Tp if reverse else Tc  # the frame of the body that carries the hinges
    hinges = [r for r in mj_joints if r["joint"] == jt.name]
    dof_axes = [a for a in range(3) if dofs[a] is not None]
    if len(hinges) != len(dof_axes) or any(r["type"] != "hinge" for r in hinges):
        return None
    hinge_axes = {}
    for rec, axis in zip(hinges, dof_axes, strict=True):
        j = _mujoco().mj_name2id(m, _mujoco().mjtObj.mjOBJ_JOINT, rec["name"])
        if abs(float(np.asarray(data.xaxis[j]) @ body_frame[:3, axis])) < 1 - 1e-9:
            return None
        hinge_axes[rec["name"]] = axis
        lo, hi = rec["range"]
        pair = np.array(_limit_pair(lo, hi) if rec["limited"] else (np.pi, np.pi))
        if np.abs(pair - angles[axis]).max() > 1e-6:  # an edited range wins
            angles[axis] = pair
    joint = Joint(name, parent, child, pf, cf, JointLimits(angles, shift), dofs)
    return joint, [Frame(pf, parent, Tp, kinds[pf]), Frame(cf, child, Tc, kinds[cf])], hinge_axes


def _stored_info(m) -> dict:
    """What :func:`save_mjcf` recorded in its custom text field (bone order, limits), or {}."""
    mujoco = _mujoco()
    for i in range(getattr(m, "ntext", 0)):
        if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_TEXT, i) != _STORE_TEXT:
            continue
        adr, size = int(m.text_adr[i]), int(m.text_size[i])
        raw = bytes(m.text_data[adr:adr + size]).split(b"\0", 1)[0]
        try:
            info = json.loads(raw.decode("utf-8"))
        except ValueError:
            return {}
        return info if isinstance(info, dict) else {}
    return {}


def _joint_record(m, data, j: int, joint: str | None, axis: int | None,
                  T: np.ndarray | None, length_scale: float = 1000.0) -> dict:
    """Metadata of one MuJoCo joint: how its qpos maps onto the template.

    ``anchor_in_frame`` is the joint's pivot in the template joint frame (mm): hinges of
    one body may pivot away from the frame origin (the dog's scapulae, 30-70 mm).
    """
    types = {0: "free", 1: "ball", 2: "slide", 3: "hinge"}
    world_axis = np.asarray(data.xaxis[j], dtype=float)
    return {
        "name": m.joint(j).name,
        "type": types[int(m.jnt_type[j])],
        "qposadr": int(m.jnt_qposadr[j]),
        "joint": joint,
        "axis": axis,
        "axis_in_frame": (None if T is None or int(m.jnt_type[j]) in (0, 1)
                          else (T[:3, :3].T @ world_axis).tolist()),
        "anchor_in_frame": (None if T is None else
                            (T[:3, :3].T @ (np.asarray(data.xanchor[j]) * length_scale
                                            - T[:3, 3])).tolist()),
        "range": [float(r) for r in m.jnt_range[j]],
        "limited": bool(m.jnt_limited[j]),
    }


# ====================================================================== writing
def _write_msh(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """MuJoCo's binary ``.msh``: int32 counts (nvert, nnormal, ntexcoord, nface), then data."""
    v = np.ascontiguousarray(vertices, dtype="<f4")
    f = np.ascontiguousarray(faces, dtype="<i4")
    with open(path, "wb") as fh:
        fh.write(struct.pack("<4i", len(v), 0, 0, len(f)))
        fh.write(v.tobytes())
        fh.write(f.tobytes())


def _spanning_tree(template: Template) -> tuple[list[int], list[tuple], list[int]]:
    """The joint graph's spanning forest (:func:`skelmorph.skeleton.spanning_forest`) as the
    body tree: the root bones, the tree edges ``(joint index, bone reached, reversed, bone
    reached from)`` in breadth-first order (reversed: reached from the joint's child), and
    the joints left off the tree (they close cycles)."""
    from ..skeleton import spanning_forest

    forest = spanning_forest(template)
    index = {n: i for i, n in enumerate(template.bone_names)}
    edges = []
    for k, from_parent in zip(forest.order, forest.parent_known, strict=True):
        p, c = index[template.joints[k].parent], index[template.joints[k].child]
        edges.append((k, c, False, p) if from_parent else (k, p, True, c))
    return forest.roots, edges, forest.off_tree


def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(values))


def _quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()  # x, y, z, w
    return np.array([q[3], q[0], q[1], q[2]])


def save_mjcf(template: Template, path) -> Path:
    """Write ``template`` as an MJCF model (metres) plus one ``.msh`` mesh per bone beside it.

    Returns the path of the XML. The model compiles with ``mujoco.MjModel.from_xml_path``;
    see the module docstring for how bodies, hinges and cycles are written.
    """
    path = Path(path)
    if path.suffix.lower() != ".xml":
        path = path.with_suffix(".xml")
    # the meshes folder and the XML are staged beside it, the XML moves in last
    with atomic_file(path) as staged:
        _write_mjcf(template, staged)
    return path


def _write_mjcf(template: Template, path: Path) -> None:
    """Write the MJCF XML at ``path`` and its meshes in ``<stem>_meshes/`` beside it (in
    place: :func:`save_mjcf` calls it on a staged path)."""
    mesh_dir = path.parent / f"{path.stem}_meshes"
    mesh_dir.mkdir(exist_ok=True)
    scale = float(template.metadata.get("length_scale", 1000.0)) if template.metadata.get(
        "source_format") == "mjcf" else 1000.0
    nb = template.n_bones
    roots, edges, others = _spanning_tree(template)

    # body frame (world, mm) of each bone: the child frame of its tree joint, or a
    # frame at the bone's centroid with world axes for a root.
    body_T = [None] * nb
    for r in roots:
        T = np.eye(4)
        v, _ = template.bone_mesh(r)
        T[:3, 3] = v.mean(axis=0)
        body_T[r] = T
    tree_parent = [-1] * nb
    tree_joint = [-1] * nb
    tree_rev = [False] * nb
    children: list[list[int]] = [[] for _ in range(nb)]
    for k, c, rev, p in edges:
        j = template.joints[k]
        fname = j.parent_frame if rev else j.child_frame
        body_T[c] = template.frames[fname].matrix.copy()
        tree_parent[c], tree_joint[c], tree_rev[c] = p, k, rev
        children[p].append(c)

    names = template.bone_names
    safe = [re.sub(r"[^A-Za-z0-9_.\-]", "_", n) for n in names]
    used: set[str] = set()
    files = [_unique(s, used) + ".msh" for s in safe]

    lines = [
        "<!-- written by skelmorph.formats.mjcf.save_mjcf: lengths in metres -->",
        f'<mujoco model={quoteattr(str(template.metadata.get("name", path.stem)))}>',
        f'  <compiler angle="radian" meshdir={quoteattr(mesh_dir.name)} autolimits="true"/>',
        '  <option gravity="0 0 0"/>',
        '  <default><geom type="mesh" contype="0" conaffinity="0"/>'
        '<mesh inertia="shell"/></default>',
        "  <asset>",
    ]
    for b in range(nb):
        v, f = template.bone_mesh(b)
        T = body_T[b]
        local = (v - T[:3, 3]) @ T[:3, :3] / scale
        _write_msh(mesh_dir / files[b], local, f)
        lines.append(f"    <mesh name={quoteattr(names[b])} file={quoteattr(files[b])}/>")
    lines.append("  </asset>")
    lines.append("  <worldbody>")

    used_joint_names: set[str] = set()
    # frames that the tree joints do not account for are written as sites
    tree_frames = set()
    for k, _, rev, _ in edges:
        if not rev:
            tree_frames.update((template.joints[k].parent_frame, template.joints[k].child_frame))
    site_frames = [f for f in template.frames.values() if f.name not in tree_frames]
    sites_of: list[list[Frame]] = [[] for _ in range(nb)]
    for f in site_frames:
        sites_of[names.index(f.bone)].append(f)

    def write_body(b: int, depth: int) -> None:
        ind = "  " * depth
        p = tree_parent[b]
        T = body_T[b] if p < 0 else np.linalg.solve(body_T[p], body_T[b])
        pos = T[:3, 3] / scale
        quat = _quat(T[:3, :3])
        lines.append(f"{ind}<body name={quoteattr(names[b])} pos=\"{_fmt(pos)}\" "
                     f"quat=\"{_fmt(quat)}\">")
        if p >= 0:
            j = template.joints[tree_joint[b]]
            sign = -1.0 if tree_rev[b] else 1.0
            for axis in range(3):
                if j.dofs[axis] is None:
                    continue
                a = np.zeros(3)
                a[axis] = sign
                pos_lim, neg_lim = (float(x) for x in j.limits.angles[axis])
                if pos_lim + neg_lim <= 0.0:  # MuJoCo needs lo < hi; the stored value is exact
                    pos_lim = 1e-12
                jn = j.dofs[axis]
                if jn in used_joint_names:
                    jn = _unique(f"{jn}:{'xyz'[axis]}", used_joint_names)
                used_joint_names.add(jn)
                lines.append(f"{ind}  <joint name={quoteattr(jn)} type=\"hinge\" "
                             f"axis=\"{_fmt(a)}\" limited=\"true\" "
                             f"range=\"{_fmt([-neg_lim, pos_lim])}\"/>")
        lines.append(f"{ind}  <geom name={quoteattr(names[b])} mesh={quoteattr(names[b])}/>")
        for f in sites_of[b]:
            S = np.linalg.solve(body_T[b], f.matrix)
            lines.append(f"{ind}  <site name={quoteattr(f.name)} pos=\"{_fmt(S[:3, 3] / scale)}\" "
                         f"quat=\"{_fmt(_quat(S[:3, :3]))}\"/>")
        for c in children[b]:
            write_body(c, depth + 1)
        lines.append(f"{ind}</body>")

    for r in roots:
        write_body(r, 2)
    lines.append("  </worldbody>")
    def joint_info(j: Joint) -> dict:
        return {"name": j.name, "parent": j.parent, "child": j.child,
                "parent_frame": j.parent_frame, "child_frame": j.child_frame,
                "angles": j.limits.angles.tolist(), "shift": j.limits.shift,
                "dofs": list(j.dofs)}

    def tree_joint_info(k: int, rev: bool) -> dict:
        """A tree joint with its direction and its frames in their bones' body frames."""
        j = template.joints[k]
        local = {f: [template.frames[f].kind,
                     np.linalg.solve(body_T[names.index(template.frames[f].bone)],
                                     template.frames[f].matrix).tolist()]
                 for f in (j.parent_frame, j.child_frame)}
        return dict(joint_info(j), reversed=rev, frames_local=local)

    info = {
        "skelmorph": 1,
        "bones": names,
        "joints": [tree_joint_info(k, rev) for k, _, rev, _ in edges],
        "other_joints": [joint_info(template.joints[k]) for k in others],
        "frames": {f.name: f.kind for f in site_frames},
        "sites_local": {f.name: np.linalg.solve(body_T[names.index(f.bone)], f.matrix).tolist()
                        for f in site_frames},
        "joint_order": [j.name for j in template.joints],
    }
    text = json.dumps(info, separators=(",", ":"))
    lines.append(f"  <custom><text name={quoteattr(_STORE_TEXT)} data={quoteattr(text)}/></custom>")
    if others:
        lines.append("  <!-- joints off the spanning tree (cycles), written as connect "
                     "constraints at the joint origin:")
        for k in others:
            j = template.joints[k]
            lines.append(f"       {j.name}: {j.parent} -> {j.child}")
        lines.append("  -->")
        lines.append("  <equality>")
        for k in others:
            j = template.joints[k]
            pb = names.index(j.parent)
            anchor = np.linalg.solve(body_T[pb], np.r_[template.frames[j.parent_frame].origin, 1])
            lines.append(f"    <connect name={quoteattr(j.name)} body1={quoteattr(j.parent)} "
                         f"body2={quoteattr(j.child)} anchor=\"{_fmt(anchor[:3] / scale)}\"/>")
        lines.append("  </equality>")
    lines.append("</mujoco>")
    path.write_text("\n".join(lines) + "\n")
