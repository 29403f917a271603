"""Motions of a template: joint rotations per frame, read from and written to outside formats.

A :class:`Motion` holds, per frame ``f`` and per template joint ``j`` (in the order of
``template.joints``), the rotation vector ``r[f, j]`` (rad) and optionally the shift
``t[f, j]`` (mm) that forward kinematics applies on top of the rest joint
(:func:`skelmorph.skeleton.forward_kinematics`: ``J = J_rest . [[R(r), t], [0, 1]]``, so both
are expressed in the joint's child frame at rest, which equals the parent frame when
``J_rest = I``), and optionally a world transform of the root bone per frame (rest ->
posed, mm). The same numbers animate any subject registered from the template, since a
registration carries the joint frames along (:func:`play_motion`).

Readers
-------
* :func:`motion_from_qpos` -- MuJoCo ``qpos`` rows of the model a template was read from
  (``template.metadata['mujoco_joints']``, written by :mod:`skelmorph.formats.mjcf`).
  The MuJoCo joints of one template joint compose by the product of exponentials
  (parent to child, each about its axis at ``qpos0``, written in the joint frame as
  ``axis_in_frame``): ``X = E_1 ... E_k`` with ``E = [[R(a, q - q0), p - R p], [0, 1]]``
  for a hinge through the anchor ``p`` (``anchor_in_frame`` when recorded, else the frame
  origin, which :func:`~skelmorph.formats.mjcf.load_mjcf` puts on the first hinge's
  anchor: exact for MyoHand, whose hinges of one joint share an anchor, not for the dog's
  scapulae; the hinges for which it was assumed are listed in
  ``metadata['anchors_assumed_at_frame_origin']``), ``E = [[I, a (q - q0) s], [0, 1]]``
  for a slide (``s`` = length scale, mm per
  model unit) and the quaternion's rotation for a ball; then ``r = log R_X``,
  ``t = t_X``. A free joint on the root gives the root transform
  ``P(q) P(q0)^-1`` (``P`` = position and quaternion of the body, mm).
  Exact for hinges, slides and balls on the child body.
* :func:`keyframe_motion` -- the MJCF keyframes (``metadata['keyframes']``) as frames.
* :func:`myohand_fist_motion` -- a real-model MyoHand motion (myo-sim 0.2.4 ships no
  keyframes): every MuJoCo DoF whose name contains ``flexion`` goes from the reference
  pose to ``fraction`` of its upper range limit (for MyoHand the flexing side of the
  fingers and wrist), along a smoothstep ``s = 3u^2 - 2u^3`` of ``u = f / (F - 1)``; the
  other DoFs stay at ``qpos0``; values are clipped into each range. Deterministic.
* :func:`read_mot` -- OpenSim ``.mot`` / ``.sto`` (header ``inDegrees=yes|no``, then
  ``endheader``, then a tab/space separated table with a ``time`` column). Columns are
  coordinate names of the model the template was read from (``metadata['opensim']``,
  written by :mod:`skelmorph.formats.opensim`; OpenSim 4 state paths such as
  ``/jointset/hip_r/hip_flexion_r/value`` are reduced to the coordinate name). Each
  template joint gets ``[[R, t]] = X(q_default)^-1 X(q)`` with ``X`` the OpenSim joint
  motion (rotational coordinates in degrees when ``inDegrees=yes``; translations in
  metres, converted to mm); coordinates that a file leaves out keep their defaults. A
  joint to ground (e.g. ``ground_pelvis``) gives the root transform. Files in
  skelmorph's joint-axis form (below, as :func:`write_mot` writes them) are read as such.
* :func:`read_joint_csv` -- skelmorph's joint-axis table.

Joint-axis tables (CSV and ``.mot`` written by skelmorph)
---------------------------------------------------------
Columns ``time`` (s), then per joint ``<joint>.x, <joint>.y, <joint>.z``: the components
of the rotation vector ``r`` in **degrees** (``r = theta u`` in the joint frame, as above),
optionally ``<joint>.tx, <joint>.ty, <joint>.tz``: the shift (mm), and optionally
``root.m00 ... root.m23``: the first three rows of the root transform (mm). A joint whose
columns are missing stays at rest; a column naming no joint is an error.

Writers
-------
:func:`write_joint_csv` and :func:`write_mot` (the same table with an OpenSim header,
``inDegrees=yes``: OpenSim's Storage reads it; its columns are skelmorph joint axes, not
model coordinates).

Back to MuJoCo
--------------
:func:`qpos_from_poses` finds the ``qpos`` of any compiled MJCF model (the original or
one written by :func:`~skelmorph.formats.mjcf.save_mjcf`) whose bodies best reproduce
given bone transforms: for each body with hinges, the body's rotation relative to its
parent body is matched by its hinge angles (Gauss-Newton on the rotation log, a few
iterations, batched over frames). The residual angle per body says what the model's
hinges cannot represent.
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..fsutil import write_text_atomic
from ..geometry.rotations import (
    matrix_to_quat,
    matrix_to_rotvec,
    rotvec_to_matrix,
)
from ..model import Template, TemplateError

__all__ = [
    "Motion",
    "keyframe_motion",
    "motion_from_qpos",
    "myohand_fist_motion",
    "myohand_fist_qpos",
    "play_motion",
    "qpos_from_poses",
    "read_joint_csv",
    "read_mot",
    "write_joint_csv",
    "write_mot",
]


# ============================================================================ the motion
@dataclass
class Motion:
    """Joint rotations (and shifts, root transforms) per frame of one template (rad, mm, s).

    Attributes
    ----------
    times : (F,) seconds, non-decreasing.
    joint_rotvecs : (F, J, 3) rotation vectors (rad), one row per joint of the template
        in ``template.joints`` order, relative to the rest joint (child side).
    shifts : (F, J, 3) mm, or None (no shifts).
    root_transforms : (F, 4, 4) world transform of the root bone (rest -> posed, mm), or
        None (the root stays).
    joint_names : the joint names the rows belong to (checked against a template).
    metadata : provenance (source file, fps, ...).
    """

    times: np.ndarray
    joint_rotvecs: np.ndarray
    shifts: np.ndarray | None = None
    root_transforms: np.ndarray | None = None
    joint_names: list[str] | None = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=float).ravel()
        r = np.asarray(self.joint_rotvecs, dtype=float)
        if r.ndim == 2 and r.shape[1] == 3:
            r = r[None]
        if r.ndim != 3 or r.shape[2] != 3:
            raise TemplateError(
                f"joint_rotvecs must have shape (frames, joints, 3), got {r.shape}")
        self.joint_rotvecs = r
        F, J = r.shape[:2]
        if len(self.times) != F:
            raise TemplateError(f"times has {len(self.times)} entries for {F} frames: "
                                "give one time per frame")
        if F and np.any(np.diff(self.times) < 0):
            raise TemplateError("motion times must be non-decreasing: sort the frames")
        if not np.all(np.isfinite(r)):
            raise TemplateError("joint rotations contain NaN/inf: check the motion file")
        if self.shifts is not None:
            self.shifts = np.asarray(self.shifts, dtype=float).reshape(F, J, 3)
        if self.root_transforms is not None:
            self.root_transforms = np.asarray(self.root_transforms, dtype=float).reshape(F, 4, 4)
        if self.joint_names is not None:
            self.joint_names = list(self.joint_names)
            if len(self.joint_names) != J:
                raise TemplateError(f"{len(self.joint_names)} joint names for {J} joints")

    @property
    def n_frames(self) -> int:
        return len(self.times)

    @property
    def n_joints(self) -> int:
        return self.joint_rotvecs.shape[1]

    def check(self, template: Template) -> Motion:
        """Raise a one-line :class:`TemplateError` when the motion does not fit ``template``."""
        names = [j.name for j in template.joints]
        if self.n_joints != len(names):
            raise TemplateError(
                f"the motion has {self.n_joints} joints, the template {len(names)}: "
                "read the motion with this template")
        if self.joint_names is not None and self.joint_names != names:
            bad = next(a for a, b in zip(self.joint_names, names, strict=True) if a != b)
            raise TemplateError(
                f"the motion's joint {bad!r} is not the template's joint at that place: "
                "read the motion with this template (or one registered from it)")
        return self

    def frame(self, f: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """(rotvecs (J,3), shifts (J,3) or None, root transform (4,4) or None) of frame f."""
        return (self.joint_rotvecs[f],
                None if self.shifts is None else self.shifts[f],
                None if self.root_transforms is None else self.root_transforms[f])


def _times(n: int, times, fps: float) -> np.ndarray:
    if times is not None:
        return np.asarray(times, dtype=float).ravel()
    if not fps > 0:
        raise TemplateError(f"fps must be > 0 (got {fps})")
    return np.arange(n) / float(fps)


# ============================================================================ playing
def play_motion(template: Template, motion: Motion, *, root: str | int | None = None
                ) -> np.ndarray:
    """Bone transforms (F, B, 4, 4), rest -> posed (mm), of ``motion`` on ``template``.

    Forward kinematics per frame (:func:`skelmorph.skeleton.forward_kinematics`) on the
    template's own frames; the motion's root transform (when it has one) moves the root
    bone (``motion.metadata['root_bone']`` when recorded, else ``root``, else the
    default root of the spanning tree).
    """
    from ..skeleton import forward_kinematics

    motion.check(template)
    if root is None and motion.root_transforms is not None:
        root = motion.metadata.get("root_bone")
    out = np.empty((motion.n_frames, template.n_bones, 4, 4))
    for f in range(motion.n_frames):
        r, t, G = motion.frame(f)
        out[f] = forward_kinematics(template, r, t, root=root, root_transform=G)
    return out


# ============================================================================ MuJoCo qpos
def _free_poses(q: np.ndarray, q0: np.ndarray, adr: int, scale: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """A free joint's poses (F, 4, 4) per frame and (4, 4) at ``q0``: position
    ``qpos[adr:adr+3] * scale`` (mm), quaternion ``qpos[adr+3:adr+7]`` (w, x, y, z)."""
    P = np.tile(np.eye(4), (len(q), 1, 1))
    P[:, :3, :3] = _quat_matrix(q[:, adr + 3:adr + 7])
    P[:, :3, 3] = q[:, adr:adr + 3] * scale
    P0 = np.eye(4)
    P0[:3, :3] = _quat_matrix(q0[adr + 3:adr + 7])
    P0[:3, 3] = q0[adr:adr + 3] * scale
    return P, P0


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) ``(w, x, y, z)`` (normalised)."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=float)
    flat = q.reshape(-1, 4)
    n = np.linalg.norm(flat, axis=1, keepdims=True)
    if np.any(n == 0):
        raise TemplateError("a quaternion in the motion is zero: check the qpos")
    R = Rotation.from_quat(flat[:, [1, 2, 3, 0]] / n).as_matrix()
    return R.reshape(q.shape[:-1] + (3, 3))


def _axis_rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations by ``angles`` (F,) about the unit ``axis`` (3,)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    return rotvec_to_matrix(np.asarray(angles, dtype=float)[:, None] * a[None, :])


def motion_from_qpos(template: Template, qpos, *, times=None, fps: float = 30.0,
                     source: str = "qpos") -> Motion:
    """A :class:`Motion` of ``template`` from MuJoCo ``qpos`` rows (F, nq) (module doc).

    ``template`` must carry ``metadata['mujoco_joints']`` and ``metadata['qpos0']``
    (:func:`skelmorph.formats.mjcf.load_mjcf`; a subject registered from it keeps them).
    Times default to ``f / fps``.
    """
    meta = template.metadata
    records = meta.get("mujoco_joints")
    q0 = meta.get("qpos0")
    if records is None or q0 is None:
        raise TemplateError("motion_from_qpos needs a template read from MJCF "
                            "(metadata 'mujoco_joints' and 'qpos0'); use load_mjcf")
    q0 = np.asarray(q0, dtype=float)
    q = np.asarray(qpos, dtype=float)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[1] != len(q0):
        raise TemplateError(f"qpos must have shape (frames, {len(q0)}) for this model, "
                            f"got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise TemplateError("qpos contains NaN/inf")
    F = len(q)
    scale = float(meta.get("length_scale", 1000.0))
    index = {j.name: k for k, j in enumerate(template.joints)}
    X = np.tile(np.eye(4), (len(template.joints), F, 1, 1))  # (J, F, 4, 4)
    root_T = None
    ignored: list[str] = []
    assumed: list[str] = []
    for rec in records:
        adr = int(rec["qposadr"])
        kind = rec["type"]
        jname = rec.get("joint")
        if jname is None:
            if kind == "free":
                P, P0 = _free_poses(q, q0, adr, scale)
                root_T = P @ np.linalg.inv(P0)
            else:
                ignored.append(rec["name"])
            continue
        if jname not in index:
            raise TemplateError(f"MuJoCo joint {rec['name']!r} maps to template joint "
                                f"{jname!r}, which the template does not have")
        E = np.tile(np.eye(4), (F, 1, 1))
        if kind == "hinge":
            a = np.asarray(rec["axis_in_frame"], dtype=float)
            R = _axis_rotations(a, q[:, adr] - q0[adr])
            if rec.get("anchor_in_frame") is None:
                assumed.append(rec["name"])
            p = np.asarray(rec.get("anchor_in_frame") or np.zeros(3), dtype=float)
            E[:, :3, :3] = R
            E[:, :3, 3] = p - R @ p
        elif kind == "slide":
            a = np.asarray(rec["axis_in_frame"], dtype=float)
            E[:, :3, 3] = (q[:, adr] - q0[adr])[:, None] * a[None] * scale
        elif kind == "ball":
            R0 = _quat_matrix(q0[adr:adr + 4])
            E[:, :3, :3] = R0.T @ _quat_matrix(q[:, adr:adr + 4])
        else:  # a free joint below another bone
            P, P0 = _free_poses(q, q0, adr, scale)
            E = np.linalg.inv(P0) @ P
        k = index[jname]
        X[k] = X[k] @ E
    rot = matrix_to_rotvec(X[:, :, :3, :3]).transpose(1, 0, 2)
    shifts = X[:, :, :3, 3].transpose(1, 0, 2)
    return Motion(times=_times(F, times, fps), joint_rotvecs=rot,
                  shifts=shifts if np.abs(shifts).max(initial=0) > 1e-12 else None,
                  root_transforms=root_T, joint_names=[j.name for j in template.joints],
                  metadata={"source": source, "fps": fps, "ignored_joints": ignored,
                            "anchors_assumed_at_frame_origin": assumed,
                            "root_bone": _root_bone(template)})


def _root_bone(template: Template) -> str:
    from ..skeleton import spanning_tree

    return template.bone_names[spanning_tree(template)[1]]


def keyframe_motion(template: Template, names: Sequence[str] | None = None, *,
                    fps: float = 1.0) -> Motion:
    """The model's MJCF keyframes (``metadata['keyframes']``), one frame each (module doc)."""
    keys = template.metadata.get("keyframes") or {}
    if not keys:
        raise TemplateError("the model has no keyframes (MyoHand in myo-sim 0.2.4 ships none): "
                            "use myohand_fist_motion or a qpos array")
    names = list(keys) if names is None else list(names)
    missing = [n for n in names if n not in keys]
    if missing:
        raise TemplateError(f"unknown keyframe {missing[0]!r}; the model has: {', '.join(keys)}")
    m = motion_from_qpos(template, np.array([keys[n] for n in names]), fps=fps,
                         source="keyframes")
    m.metadata["keyframes"] = names
    return m


def myohand_fist_qpos(template: Template, n_frames: int = 24, fraction: float = 0.8
                      ) -> np.ndarray:
    """(F, nq) MyoHand qpos from the reference pose to a fist (module doc), deterministic."""
    if n_frames < 2:
        raise TemplateError(f"a motion needs at least 2 frames (got {n_frames})")
    if not 0.0 <= fraction <= 1.0:
        raise TemplateError(f"fraction must lie in [0, 1] (got {fraction})")
    records = template.metadata.get("mujoco_joints")
    if not records:
        raise TemplateError("myohand_fist_qpos needs the MyoHand template (datasets.myohand())")
    q0 = np.asarray(template.metadata["qpos0"], dtype=float)
    fist = q0.copy()
    moved = 0
    for rec in records:
        if rec["type"] == "hinge" and "flexion" in rec["name"]:
            lo, hi = rec["range"] if rec["limited"] else (-np.pi, np.pi)
            fist[rec["qposadr"]] = np.clip(fraction * hi, lo, hi)
            moved += 1
    if not moved:
        raise TemplateError("the model has no hinge named '*flexion*': it is not MyoHand")
    u = np.linspace(0.0, 1.0, int(n_frames))
    s = 3 * u**2 - 2 * u**3
    return q0[None] + s[:, None] * (fist - q0)[None]


def myohand_fist_motion(template: Template | None = None, n_frames: int = 24,
                        fps: float = 24.0, fraction: float = 0.8) -> Motion:
    """MyoHand closing into a fist within its joint limits (module doc), as a Motion."""
    if template is None:
        from ..datasets import myohand

        template = myohand()
    q = myohand_fist_qpos(template, n_frames, fraction)
    m = motion_from_qpos(template, q, fps=fps, source="myohand fist (skelmorph)")
    m.metadata["qpos"] = q.tolist()
    return m


# ============================================================================ OpenSim
def _read_table(path: Path) -> tuple[dict[str, str], list[str], np.ndarray]:
    """Header key=value pairs, column names and the numeric table of a .mot/.sto/.csv."""
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise TemplateError(f"cannot read {path}: {exc}") from None
    lines = text.splitlines()
    header: dict[str, str] = {}
    start = 0
    if any(ln.strip().lower() == "endheader" for ln in lines[:200]):
        for i, ln in enumerate(lines):
            s = ln.strip()
            if s.lower() == "endheader":
                start = i + 1
                break
            if "=" in s:
                k, v = s.split("=", 1)
                header[k.strip().lower()] = v.strip()
    body = [ln for ln in lines[start:] if ln.strip()]
    if not body:
        raise TemplateError(f"{path.name}: no column header and no data")
    delim = "," if "," in body[0] else None
    cols = [c.strip() for c in (body[0].split(",") if delim else body[0].split())]
    rows = []
    for n, ln in enumerate(body[1:], start=2):
        parts = ln.split(",") if delim else ln.split()
        if len(parts) != len(cols):
            raise TemplateError(f"{path.name}: data line {n} has {len(parts)} values for "
                                f"{len(cols)} columns")
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise TemplateError(f"{path.name}: data line {n} is not numeric") from None
    data = np.array(rows, dtype=float).reshape(-1, len(cols))
    return header, cols, data


_AXIS_COL = re.compile(r"^(?P<joint>.+)\.(?P<axis>x|y|z|tx|ty|tz)$")
_ROOT_COL = re.compile(r"^root\.m(?P<i>[0-2])(?P<j>[0-3])$")


def _time_column(cols: list[str], data: np.ndarray, name: str) -> np.ndarray:
    lower = [c.lower() for c in cols]
    if "time" not in lower:
        raise TemplateError(f"{name}: no 'time' column (columns: {', '.join(cols[:6])}, ...)")
    return data[:, lower.index("time")]


def _joint_axis_motion(template: Template, cols: list[str], data: np.ndarray, name: str,
                       degrees: bool = True) -> Motion:
    times = _time_column(cols, data, name)
    index = {j.name: k for k, j in enumerate(template.joints)}
    F, J = len(data), len(template.joints)
    rot = np.zeros((F, J, 3))
    shift = np.zeros((F, J, 3))
    root = np.tile(np.eye(4), (F, 1, 1))
    has_shift = has_root = False
    for c, col in enumerate(cols):
        if col.lower() == "time":
            continue
        m = _ROOT_COL.match(col)
        if m:
            root[:, int(m["i"]), int(m["j"])] = data[:, c]
            has_root = True
            continue
        m = _AXIS_COL.match(col)
        if not m or m["joint"] not in index:
            raise TemplateError(f"{name}: column {col!r} names no joint axis of the template "
                                "(expected '<joint>.x|y|z' or '<joint>.tx|ty|tz')")
        k = index[m["joint"]]
        ax = m["axis"]
        if ax.startswith("t"):
            shift[:, k, "xyz".index(ax[1])] = data[:, c]
            has_shift = True
        else:
            v = data[:, c]
            rot[:, k, "xyz".index(ax)] = np.radians(v) if degrees else v
    return Motion(times=times, joint_rotvecs=rot, shifts=shift if has_shift else None,
                  root_transforms=root if has_root else None,
                  joint_names=list(index), metadata={"source": name, "form": "joint-axis"})


def _coordinate_name(col: str) -> str:
    """``/jointset/hip_r/hip_flexion_r/value`` -> ``hip_flexion_r``; other names unchanged."""
    if col.startswith("/"):
        parts = [p for p in col.split("/") if p]
        if len(parts) >= 2 and parts[-1] in ("value", "speed"):
            return parts[-2] if parts[-1] == "value" else ""
        return parts[-1] if parts else col
    return col


def read_mot(path, template: Template) -> Motion:
    """An OpenSim ``.mot``/``.sto`` motion of ``template`` (module doc)."""
    from .opensim import body_poses, joint_motion

    path = Path(path)
    if not path.is_file():
        raise TemplateError(f"motion file not found: {path}")
    header, cols, data = _read_table(path)
    degrees = header.get("indegrees", "no").lower() in ("yes", "true", "1")
    names = [c for c in cols if c.lower() != "time"]
    if names and all(_AXIS_COL.match(c) or _ROOT_COL.match(c) for c in names):
        return _joint_axis_motion(template, cols, data, path.name, degrees=degrees)
    om = template.metadata.get("opensim")
    if not om or "joints" not in om:
        raise TemplateError(f"{path.name}: coordinate columns need a template read from "
                            "OpenSim (load_osim); this template has no OpenSim metadata")
    times = _time_column(cols, data, path.name)
    to_mm = float(template.metadata.get("length_scale", 1000.0))
    coords = {}
    rotational = set()
    for j in om["joints"].values():
        for cname, c in j["coordinates"].items():
            coords[cname] = c
            if "rot" in str(c.get("motion_type") or "").lower():
                rotational.add(cname)
        for ax in j.get("axes", []):
            if ax.get("kind") == "rotation" and ax.get("coordinate"):
                rotational.add(ax["coordinate"])
    columns: dict[str, np.ndarray] = {}
    for c, col in enumerate(cols):
        if col.lower() == "time":
            continue
        cname = _coordinate_name(col)
        if not cname:
            continue  # a speed column
        if cname not in coords:
            continue  # muscle states, forces... not kinematics
        v = data[:, c].copy()
        if degrees and cname in rotational:
            v = np.radians(v)
        columns[cname] = v
    if not columns:
        raise TemplateError(f"{path.name}: no column is a coordinate of the model "
                            f"({', '.join(list(coords)[:6])}, ...)")
    F = len(data)
    defaults = {c: float(v["default"]) for c, v in coords.items()}
    index = {j.name: k for k, j in enumerate(template.joints)}
    rot = np.zeros((F, len(template.joints), 3))
    shift = np.zeros_like(rot)
    for jname, jm in om["joints"].items():
        if jname not in index or not jm.get("axes"):
            continue
        X0 = joint_motion(jm["axes"], defaults, to_mm)
        X0inv = np.linalg.inv(X0)
        k = index[jname]
        for f in range(F):
            vals = dict(defaults)
            vals.update({c: float(v[f]) for c, v in columns.items()})
            D = X0inv @ joint_motion(jm["axes"], vals, to_mm)
            rot[f, k] = matrix_to_rotvec(D[:3, :3])
            shift[f, k] = D[:3, 3]
    root_T = None
    frame_only = om.get("frame_only_joints", [])
    driven = [c for jn in frame_only for c in om["joints"][jn]["coordinates"] if c in columns]
    if driven:
        from ..skeleton import spanning_tree

        _, root_bone, _ = spanning_tree(template)
        bone = template.bone_names[root_bone]
        body = next((b for b, v in om["bodies"].items() if bone in v.get("bones", [])), None)
        if body is not None:
            P0 = body_poses(template.metadata)[body]
            root_T = np.empty((F, 4, 4))
            for f in range(F):
                P = body_poses(template.metadata, {c: float(v[f]) for c, v in columns.items()})
                root_T[f] = P[body] @ np.linalg.inv(P0)
    return Motion(times=times, joint_rotvecs=rot,
                  shifts=shift if np.abs(shift).max(initial=0) > 1e-12 else None,
                  root_transforms=root_T, joint_names=list(index),
                  metadata={"source": str(path), "in_degrees": degrees,
                            "coordinates": sorted(columns), "root_bone": _root_bone(template)})


# ============================================================================ tables
def read_joint_csv(path, template: Template) -> Motion:
    """A joint-axis CSV (module doc: ``time, <joint>.x, .y, .z`` in degrees) of ``template``."""
    path = Path(path)
    if not path.is_file():
        raise TemplateError(f"motion file not found: {path}")
    _, cols, data = _read_table(path)
    return _joint_axis_motion(template, cols, data, path.name, degrees=True)


def _joint_axis_table(motion: Motion, template: Template) -> tuple[list[str], np.ndarray]:
    motion.check(template)
    cols = ["time"]
    parts = [motion.times[:, None]]
    for k, j in enumerate(template.joints):
        cols += [f"{j.name}.x", f"{j.name}.y", f"{j.name}.z"]
        parts.append(np.degrees(motion.joint_rotvecs[:, k]))
    if motion.shifts is not None:
        for k, j in enumerate(template.joints):
            cols += [f"{j.name}.tx", f"{j.name}.ty", f"{j.name}.tz"]
            parts.append(motion.shifts[:, k])
    if motion.root_transforms is not None:
        cols += [f"root.m{i}{j}" for i in range(3) for j in range(4)]
        parts.append(motion.root_transforms[:, :3, :].reshape(motion.n_frames, 12))
    return cols, np.concatenate(parts, axis=1)


def write_joint_csv(path, motion: Motion, template: Template) -> Path:
    """Write ``motion`` as a joint-axis CSV (degrees; module doc); returns the path."""
    path = Path(path)
    cols, table = _joint_axis_table(motion, template)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for row in table:
        w.writerow([repr(float(v)) for v in row])
    return write_text_atomic(path, buf.getvalue())


def write_mot(path, motion: Motion, template: Template, *, name: str | None = None) -> Path:
    """Write ``motion`` as an OpenSim-style ``.mot`` in joint-axis form (degrees, module doc)."""
    path = Path(path)
    cols, table = _joint_axis_table(motion, template)
    lines = [name or path.stem, "version=1", f"nRows={len(table)}", f"nColumns={len(cols)}",
             "inDegrees=yes", "# skelmorph joint-axis motion: <joint>.x|y|z = rotation vector "
             "(deg), <joint>.t* = shift (mm)", "endheader", "\t".join(cols)]
    lines += ["\t".join(repr(float(v)) for v in row) for row in table]
    return write_text_atomic(path, "\n".join(lines) + "\n")


# ============================================================================ back to qpos
def _solve_hinges(axes: np.ndarray, target: np.ndarray, init: np.ndarray | None = None,
                  iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Angles (F, k) with ``R(a_1, q_1) ... R(a_k, q_k) ~ target`` (F, 3, 3); residual (F,) rad.

    Gauss-Newton on ``e = log(R(q)^T target)`` (body-frame error); the Jacobian column of
    hinge ``i`` is ``(R_{i+1} ... R_k)^T a_i``. Batched over frames.
    """
    F, k = len(target), len(axes)
    q = np.zeros((F, k)) if init is None else np.array(init, dtype=float)
    for _ in range(iterations):
        Rs = [_axis_rotations(axes[i], q[:, i]) for i in range(k)]
        tail = np.tile(np.eye(3), (F, 1, 1))
        cols = [None] * k
        for i in range(k - 1, -1, -1):
            cols[i] = np.einsum("fji,j->fi", tail, axes[i])  # tail^T a_i
            tail = Rs[i] @ tail
        Rq = tail
        e = matrix_to_rotvec(np.swapaxes(Rq, 1, 2) @ target)
        Jac = np.stack(cols, axis=2)  # (F, 3, k)
        dq = np.linalg.lstsq(Jac.reshape(-1, k), e.reshape(-1), rcond=None)[0] if F == 1 else \
            np.einsum("fij,fj->fi", np.linalg.pinv(Jac), e)
        q = q + dq.reshape(F, k)
        if np.abs(dq).max(initial=0) < 1e-13:
            break
    Rq = np.tile(np.eye(3), (F, 1, 1))
    for i in range(k):
        Rq = Rq @ _axis_rotations(axes[i], q[:, i])
    res = np.linalg.norm(matrix_to_rotvec(np.swapaxes(Rq, 1, 2) @ target), axis=1)
    return q, res


def qpos_from_poses(model, template: Template, bone_transforms: np.ndarray,
                    *, length_scale: float = 1000.0) -> tuple[np.ndarray, dict[str, float]]:
    """``qpos`` (F, nq) of a compiled MJCF ``model`` reproducing bone transforms (F, B, 4, 4).

    Bodies are matched to bones by name (a model written by ``save_mjcf``), else through
    ``template.metadata['bone_body']`` (a model the template was read from). Each body's
    desired world pose is ``T_b W_b(qpos0)``; its hinges are solved to match its rotation
    relative to its parent body (module doc). Root free joints take the root body's pose.
    Returns qpos and, per body with hinges, the largest residual angle (rad) over frames.
    """
    import mujoco

    T = np.asarray(bone_transforms, dtype=float)
    if T.ndim == 3:
        T = T[None]
    if T.shape[1:] != (template.n_bones, 4, 4):
        raise TemplateError(f"bone transforms must have shape (frames, {template.n_bones}, 4, "
                            f"4), got {T.shape}")
    F = len(T)
    m = model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    mujoco.mj_kinematics(m, d)
    W0 = np.tile(np.eye(4), (m.nbody, 1, 1))
    W0[:, :3, :3] = np.asarray(d.xmat).reshape(-1, 3, 3)
    W0[:, :3, 3] = np.asarray(d.xpos) * length_scale
    body_of = {}
    names = [m.body(b).name for b in range(m.nbody)]
    meta_bb = template.metadata.get("bone_body", {})
    for b, bone in enumerate(template.bone_names):
        if bone in names:
            body_of.setdefault(names.index(bone), b)
        elif meta_bb.get(bone) in names:
            body_of.setdefault(names.index(meta_bb[bone]), b)
    W = np.tile(W0[None], (F, 1, 1, 1))
    for body, b in body_of.items():
        W[:, body] = T[:, b] @ W0[body]
    qpos = np.tile(np.asarray(m.qpos0, dtype=float), (F, 1))
    residual: dict[str, float] = {}
    for body in range(1, m.nbody):
        adr, num = int(m.body_jntadr[body]), int(m.body_jntnum[body])
        if num == 0:
            continue
        types = [int(m.jnt_type[j]) for j in range(adr, adr + num)]
        if types == [int(mujoco.mjtJoint.mjJNT_FREE)]:
            qa = int(m.jnt_qposadr[adr])
            qpos[:, qa:qa + 3] = W[:, body, :3, 3] / length_scale
            qpos[:, qa + 3:qa + 7] = matrix_to_quat(W[:, body, :3, :3])
            continue
        if any(t != int(mujoco.mjtJoint.mjJNT_HINGE) for t in types):
            raise TemplateError(f"body {names[body]!r}: only hinge joints (and a root free "
                                "joint) can be solved from bone poses")
        if body not in body_of:
            raise TemplateError(f"body {names[body]!r} has hinges but no bone of the template")
        p = int(m.body_parentid[body])
        L = np.linalg.inv(W[:, p]) @ W[:, body]
        L0 = np.linalg.inv(W0[p]) @ W0[body]
        target = np.swapaxes(L0[:3, :3], 0, 1)[None] @ L[:, :3, :3]
        axes = np.asarray(m.jnt_axis[adr:adr + num], dtype=float)
        q, res = _solve_hinges(axes, target)
        qa = np.asarray(m.jnt_qposadr[adr:adr + num])
        qpos[:, qa] = np.asarray(m.qpos0)[qa] + q
        residual[names[body]] = float(res.max(initial=0))
    return qpos, residual
