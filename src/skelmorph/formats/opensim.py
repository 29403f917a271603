"""OpenSim models (``.osim``, formats 3.3 and 4.x) to and from templates (millimetres).

Reading (:func:`load_osim`)
---------------------------
The XML is parsed with :mod:`xml.etree` (the ``opensim`` package is not needed).

* **World frame** = OpenSim ground at the model's *default pose*: each body's pose
  ``G_b`` (4x4) is found by forward kinematics from ground through the joint tree,
  ``G_child = G_parent @ P @ X(q_default) @ C^-1`` with ``P``/``C`` the joint's parent
  and child offset frames (4.x ``PhysicalOffsetFrame``; 3.3
  ``location_in_parent``/``orientation_in_parent`` and ``location``/``orientation``,
  body-fixed X-Y-Z angles) and ``X(q)`` the joint's motion: rotations
  ``R = R(a1, f1(q)) R(a2, f2(q)) R(a3, f3(q))`` about successive (body-fixed) axes,
  translation ``t = sum_k f_k(q) b_k`` in the parent frame (the CustomJoint
  SpatialTransform; other joint types are mapped onto the same form, see
  ``_JOINT_AXES``). Model lengths (metres) are multiplied by 1000.
* **Bones** = mesh geometry. A vertex ``v`` of a mesh file attached to body ``b``
  goes to ``G_b @ T_geom @ (s * 1000 * v)`` mm, ``s`` the mesh's ``scale_factors``
  (mesh units -> metres; 0.001 for mm meshes). Every mesh file is one bone. A body
  with several meshes (the lower-limb models' tibia carries the patella) gives one
  bone each: the mesh whose file stem equals the body name (else the first) is the
  body's *primary* bone and bears the body's joint frames; each other bone is
  named after its file stem and joined to the primary by a synthetic weld joint
  ``<primary>_<bone>_weld`` (limits 0, shift 0, ``metadata ... synthetic=True``).
  Non-mesh geometry (spheres, cylinders, ...) and ground's geometry are ignored.
  A bone whose size after scaling is implausible (< 1 mm or > 3 m) raises an error
  suggesting ``mesh_scale=`` (a mm mesh declared in metres, or the reverse).
* **Frames and joints**: each OpenSim joint gives frames ``<joint>_parent`` (on the
  parent body's primary bone) and ``<joint>_child`` (on the child's), world matrices
  at the default pose (when every joint's offset frames have names unique in the
  model, as :func:`save_osim` writes them, those names are kept instead), and a
  :class:`~skelmorph.model.Joint` when both bodies have a bone. A joint whose
  parent is ground or a body without geometry (the ground-pelvis joint) is no
  bone-bone joint: only its child frame is kept (and
  its parent frame when only the child lacks geometry); it is listed in
  ``metadata["opensim"]["frame_only_joints"]``.
* **Limits**: each rotational TransformAxis maps to the frame axis ``m`` along which
  its axis vector is largest (sign ``s``); an axis that is not aligned with a frame
  axis is mapped to that nearest one, and the angle between them is recorded as
  ``misalignment_deg`` (a warning is issued above 1 degree). The axis' angle range
  ``f([lo, hi])`` (``f`` its function; a Constant gives one value) gives
  ``angles[m] = (max(s*theta, 0), max(-s*theta, 0))`` over the range, clipped to pi
  (so +-pi, +-10 rad or unlimited -> pi). Rotation axes that no coordinate drives
  get limit 0 (plus any constant angle). Translational coordinates give the shift
  limit ``|(max|t_x|, max|t_y|, max|t_z|)|`` mm (the sphere around the range box);
  no translational coordinate -> shift 0. ``Joint.dofs[m]`` is the coordinate on
  frame axis ``m``.
* **Metadata** (``template.metadata["opensim"]``, JSON-serialisable): model name and
  version, per body its pose and bones, per joint the OpenSim type, parent/child
  bodies, offset frames (mm), the transform axes with coordinate names and functions,
  and every coordinate's default, range, motion type, ``locked`` and ``clamped``:
  enough for :func:`body_poses` to play back a motion (``.mot`` values).
* Missing geometry files: an error naming the file and the folders searched
  (``missing_geometry="warn"`` or ``"skip"`` loads the rest: the lower-limb manual
  models list soft-tissue meshes ``*_ST.vtp`` that were never shipped).

Writing (:func:`save_osim`)
---------------------------
An OpenSim 4 model: one body per bone, body frames coincide with ground at the
default pose (the bone's vertices are written in world mm with scale factors 0.001,
like the STAPLE models), geometry in ``<stem>_Geometry/<bone>.vtp`` (ASCII VTP, which
OpenSim 4 reads, or ``.obj``; one folder per model, so that two models written into one
folder keep their own meshes). The joints used are a spanning tree of the joint
graph (breadth first from the root); a joint that would close a cycle cannot be an
OpenSim joint (joints are taken in the template's order, each unless it closes a
cycle): it is left out of the OpenSim model with a warning, its two frames are kept
as ``PhysicalOffsetFrame`` components of their bodies (as are all frames that no
tree joint uses), and the joint itself (bones, frames, limits, dofs) and the kinds of
those frames are written as JSON in the model's ``<publications>`` text, which
:func:`load_osim` reads back: a template with cycles round-trips. Each tree joint is a
CustomJoint between its two frames: its rotation axes are the frame axes (order and
signs from the source model's metadata when present, else x, y, z), a coordinate on
every axis whose limits are not both 0, with range from the limits; the rest
rotation ``J = pT^-1 cT`` is written as default coordinate values (or constants)
so that the default pose is the template's. Translations: shift 0 -> constants;
otherwise three coordinates with range ``+-shift/sqrt(3)`` m (the box inside the
shift sphere; reading gives the sphere around it back: the same shift; an infinite
shift is written as an unclamped ``-inf inf`` range). A joint whose limits are all 0
(the synthetic welds) is a WeldJoint (OpenSim crashes on a CustomJoint without
coordinates). Offset frames are named after the template's frames. Each tree root
hangs from ground by a 6-coordinate CustomJoint: the source model's joint to ground
(names, axes, ranges, frame) when the template came from OpenSim, else
``ground_<bone>`` at the world origin. Bodies get mass 1 kg and the inertia of
their vertices (display and kinematics only). Writing goes to a temporary folder
next to ``path`` and is then renamed into place (geometry first, the .osim last).
"""

from __future__ import annotations

import json
import math
import re
import warnings
import xml.etree.ElementTree as ET
from collections import deque
from pathlib import Path

import numpy as np

from ..fsutil import atomic_file
from ..model import Frame, Joint, JointLimits, Template, TemplateError
from .meshes import MIN_BONE_EXTENT_MM, check_units, load_mesh, write_obj, write_vtp

__all__ = ["body_poses", "eval_function", "euler_xyz", "joint_motion", "load_osim",
           "parse_function", "rotation_xyz", "save_osim"]

MAX_BONE_EXTENT_MM = 3000.0
_MESH_TAGS = ("Mesh",)
_UNITS_TO_MM = {"meters": 1000.0, "meter": 1000.0, "m": 1000.0, "millimeters": 1.0,
                "millimeter": 1.0, "mm": 1.0, "centimeters": 10.0, "cm": 10.0}


# ----------------------------------------------------------------------------- rotations
def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about the unit vector ``axis`` by ``angle`` rad (Rodrigues)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def rotation_xyz(angles) -> np.ndarray:
    """``R = Rx(a) Ry(b) Rz(c)``: OpenSim's body-fixed X-Y-Z orientation (rad)."""
    a, b, c = (float(x) for x in angles)
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), \
        math.cos(c), math.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


def euler_xyz(R: np.ndarray) -> np.ndarray:
    """Body-fixed X-Y-Z angles ``(a, b, c)`` with ``rotation_xyz((a, b, c)) == R``.

    ``b = atan2(R02, sqrt(R00^2 + R01^2))``, ``a = atan2(-R12, R22)``,
    ``c = atan2(-R01, R00)``; at gimbal lock (``cos b ~ 0``) ``c = 0``.
    """
    R = np.asarray(R, dtype=float)
    cb = math.hypot(R[0, 0], R[0, 1])
    b = math.atan2(R[0, 2], cb)
    if cb > 1e-12:
        a = math.atan2(-R[1, 2], R[2, 2])
        c = math.atan2(-R[0, 1], R[0, 0])
    else:  # gimbal lock: only a + c (or a - c) is defined
        a = math.atan2(R[2, 1], R[1, 1])
        c = 0.0
    return np.array([a, b, c])


def _transform(rot_xyz, translation, to_mm: float = 1.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation_xyz(rot_xyz)
    T[:3, 3] = np.asarray(translation, dtype=float) * to_mm
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


# ----------------------------------------------------------------------------- XML helpers
def _vec(el: ET.Element | None, tag: str, n: int, default=None) -> np.ndarray | None:
    """Parse child ``tag`` of ``el`` as ``n`` floats (``default`` when absent)."""
    node = el.find(tag) if el is not None else None
    if node is None or node.text is None or not node.text.strip():
        return None if default is None else np.asarray(default, dtype=float)
    vals = node.text.split()
    try:
        arr = np.array([float(x) for x in vals])
    except ValueError:
        raise TemplateError(f"<{tag}> holds {node.text.strip()!r}: expected {n} numbers") from None
    if len(arr) != n:
        raise TemplateError(f"<{tag}> holds {len(arr)} numbers, expected {n}")
    return arr


def _text(el: ET.Element | None, tag: str, default: str = "") -> str:
    node = el.find(tag) if el is not None else None
    return node.text.strip() if node is not None and node.text else default


def _flag(el, tag: str, default: bool = False) -> bool:
    t = _text(el, tag).lower()
    return default if not t else t in ("true", "1")


# ----------------------------------------------------------------------------- functions
def _parse_function(el: ET.Element | None) -> dict | None:
    """An OpenSim function element as a plain dict (evaluated by :func:`_eval_function`)."""
    if el is None:
        return None
    tag = el.tag
    if tag == "function":  # 3.3 wrapper <function><LinearFunction>...
        kids = list(el)
        return _parse_function(kids[0]) if kids else None
    if tag == "Constant":
        return {"type": "Constant", "value": float(_text(el, "value", "0"))}
    if tag == "LinearFunction":
        c = _text(el, "coefficients", "1 0").split()
        return {"type": "Linear", "coefficients": [float(c[0]), float(c[1])]}
    if tag == "PolynomialFunction":
        return {"type": "Polynomial",
                "coefficients": [float(x) for x in _text(el, "coefficients", "0").split()]}
    if tag in ("PiecewiseLinearFunction", "SimmSpline", "NaturalCubicSpline",
               "PiecewiseConstantFunction", "GCVSpline"):
        x = [float(v) for v in _text(el, "x").split()]
        y = [float(v) for v in _text(el, "y").split()]
        if len(x) != len(y) or len(x) < 2:
            raise TemplateError(f"<{tag}>: x and y must hold the same number (>= 2) of values")
        kind = {"PiecewiseLinearFunction": "PiecewiseLinear",
                "PiecewiseConstantFunction": "PiecewiseConstant"}.get(tag, "Spline")
        return {"type": kind, "x": x, "y": y}
    if tag == "MultiplierFunction":
        inner = el.find("function")
        if inner is None:
            inner = next((k for k in el if k.tag != "scale"), None)
        return {"type": "Multiplier", "scale": float(_text(el, "scale", "1")),
                "function": _parse_function(inner)}
    raise TemplateError(f"unsupported OpenSim function type <{tag}>: use Constant, "
                        "LinearFunction, Polynomial, PiecewiseLinear, spline or Multiplier")


def _eval_function(fn: dict | None, x: float) -> float:
    """Evaluate a parsed function (``None`` = identity, OpenSim's default)."""
    if fn is None:
        return float(x)
    t = fn["type"]
    if t == "Constant":
        return fn["value"]
    if t == "Linear":
        return fn["coefficients"][0] * x + fn["coefficients"][1]
    if t == "Polynomial":
        return float(np.polyval(fn["coefficients"], x))
    if t == "PiecewiseLinear":
        return float(np.interp(x, fn["x"], fn["y"]))
    if t == "PiecewiseConstant":
        i = int(np.clip(np.searchsorted(fn["x"], x, side="right") - 1, 0, len(fn["x"]) - 1))
        return fn["y"][i]
    if t == "Spline":  # OpenSim's spline end conditions may differ slightly (documented)
        from scipy.interpolate import CubicSpline

        return float(CubicSpline(fn["x"], fn["y"], bc_type="natural")(x))
    if t == "Multiplier":
        return fn["scale"] * _eval_function(fn["function"], x)
    raise TemplateError(f"unknown function type {t!r}")


#: public names of the function reader and evaluator (the muscles' moving path points)
parse_function = _parse_function
eval_function = _eval_function


def _function_range(fn: dict | None, lo: float, hi: float) -> tuple[float, float]:
    """(min, max) of ``fn`` over ``[lo, hi]`` (exact for linear, sampled otherwise)."""
    if fn is None or fn["type"] in ("Constant", "Linear") or (
            fn["type"] == "Multiplier" and fn["function"] and
            fn["function"]["type"] in ("Constant", "Linear")):
        ends = [_eval_function(fn, lo), _eval_function(fn, hi)]
    else:
        lo_s, hi_s = max(lo, -1e3), min(hi, 1e3)
        ends = [_eval_function(fn, x) for x in np.linspace(lo_s, hi_s, 201)]
    return min(ends), max(ends)


# ----------------------------------------------------------------------------- joint types
_X, _Y, _Z = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]
# joint type -> list of (kind, axis, coordinate index); rotations are body-fixed in order
_JOINT_AXES: dict[str, list[tuple[str, list[float], int]]] = {
    "WeldJoint": [],
    "PinJoint": [("rotation", _Z, 0)],
    "SliderJoint": [("translation", _X, 0)],
    "UniversalJoint": [("rotation", _X, 0), ("rotation", _Y, 1)],
    "BallJoint": [("rotation", _X, 0), ("rotation", _Y, 1), ("rotation", _Z, 2)],
    "GimbalJoint": [("rotation", _X, 0), ("rotation", _Y, 1), ("rotation", _Z, 2)],
    "FreeJoint": [("rotation", _X, 0), ("rotation", _Y, 1), ("rotation", _Z, 2),
                  ("translation", _X, 3), ("translation", _Y, 4), ("translation", _Z, 5)],
    "PlanarJoint": [("rotation", _Z, 0), ("translation", _X, 1), ("translation", _Y, 2)],
}
SUPPORTED_JOINTS = ("CustomJoint", *_JOINT_AXES)


def _joint_axes(jel: ET.Element, jtype: str, coord_names: list[str], jname: str) -> list[dict]:
    """The joint's motion as a list of transform axes (dicts, JSON-serialisable)."""
    if jtype == "CustomJoint":
        st = jel.find("SpatialTransform")
        axes = []
        if st is None:
            return axes
        for ta in st.findall("TransformAxis"):
            name = ta.get("name", "")
            kind = "rotation" if name.startswith("rotation") else "translation"
            vec = _vec(ta, "axis", 3, [0, 0, 0])
            coords = _text(ta, "coordinates").split()
            fn_el = ta.find("function")
            if fn_el is None:
                fn_el = next((k for k in ta if k.get("name") == "function"), None)
            fn = _parse_function(fn_el)
            if not coords and fn is None:
                fn = {"type": "Constant", "value": 0.0}
            if len(coords) > 1:
                raise TemplateError(f"joint {jname!r}: transform axis {name!r} depends on "
                                    f"{len(coords)} coordinates; only one is supported")
            if coords and fn is not None and fn["type"] == "Constant":
                coords = []
            if np.linalg.norm(vec) == 0:
                if coords or (fn and fn.get("value", 0) != 0):
                    raise TemplateError(f"joint {jname!r}: transform axis {name!r} has a zero "
                                        "axis vector")
                continue
            axes.append({"name": name, "kind": kind, "axis": (vec / np.linalg.norm(vec)).tolist(),
                         "coordinate": coords[0] if coords else None, "function": fn})
        return axes
    if jtype not in _JOINT_AXES:
        raise TemplateError(f"joint {jname!r}: unsupported OpenSim joint type {jtype!r}; "
                            f"supported: {', '.join(SUPPORTED_JOINTS)}")
    spec = _JOINT_AXES[jtype]
    need = max((i for *_, i in spec), default=-1) + 1
    if len(coord_names) < need:
        raise TemplateError(f"joint {jname!r} ({jtype}) needs {need} coordinates, "
                            f"found {len(coord_names)}")
    return [{"name": f"{kind}{k}", "kind": kind, "axis": list(ax),
             "coordinate": coord_names[i], "function": None}
            for k, (kind, ax, i) in enumerate(spec)]


def joint_motion(axes: list[dict], values: dict[str, float], to_mm: float) -> np.ndarray:
    """``X(q)``: successive body-fixed rotations, translation in the parent frame (mm)."""
    X = np.eye(4)
    R = np.eye(3)
    t = np.zeros(3)
    for ax in axes:
        q = values.get(ax["coordinate"], 0.0) if ax["coordinate"] else 0.0
        val = _eval_function(ax["function"], q)
        if ax["kind"] == "rotation":
            if val != 0.0:
                R = R @ _axis_rotation(ax["axis"], val)
        else:
            t = t + val * np.asarray(ax["axis"]) * to_mm
    X[:3, :3] = R
    X[:3, 3] = t
    return X


# ----------------------------------------------------------------------------- parsing
class _Body:
    def __init__(self, name: str):
        self.name = name
        self.meshes: list[dict] = []  # {"file", "scale", "T" (4x4 mm in body), "name"}
        self.frames: dict[str, tuple[str, np.ndarray]] = {}  # component frames


def _resolve(path: str, owner: str, known: dict[str, object]) -> str | None:
    """Resolve an OpenSim component path (absolute or relative to ``owner``)."""
    path = path.strip()
    if not path:
        return None
    full = path if path.startswith("/") else owner.rstrip("/") + "/" + path
    parts: list[str] = []
    for p in full.split("/"):
        if p in ("", "."):
            continue
        if p == "..":
            if parts:
                parts.pop()
        else:
            parts.append(p)
    cand = "/" + "/".join(parts)
    if cand in known:
        return cand
    # tolerant fallbacks: the path's tail (e.g. "bodyset/pelvis"), then the unique name
    tail = "/".join(p for p in path.split("/") if p not in ("", ".", ".."))
    hits = [k for k in known if k.endswith("/" + tail)]
    if len(hits) == 1:
        return hits[0]
    name = tail.split("/")[-1]
    hits = [k for k in known if k.split("/")[-1] == name]
    return hits[0] if len(hits) == 1 else None


def _parse_offset_frame(el: ET.Element, to_mm: float) -> tuple[str, np.ndarray]:
    T = _transform(_vec(el, "orientation", 3, [0, 0, 0]), _vec(el, "translation", 3, [0, 0, 0]),
                   to_mm)
    parent = _text(el, "socket_parent") or _text(el, "connector_parent_frame_name")
    return parent, T


def _parse_coordinates(container: ET.Element | None, jname: str) -> dict[str, dict]:
    coords: dict[str, dict] = {}
    if container is None:
        return coords
    for c in container.iter("Coordinate"):
        name = c.get("name")
        if not name:
            raise TemplateError(f"joint {jname!r}: a coordinate has no name")
        rng = _vec(c, "range", 2, [-10.0, 10.0])
        coords[name] = {
            "default": float(_text(c, "default_value", "0")),
            "range": [float(rng[0]), float(rng[1])],
            "motion_type": _text(c, "motion_type") or None,
            "locked": _flag(c, "locked"),
            "clamped": _flag(c, "clamped"),
        }
    return coords


def _geometry_4x(body_el: ET.Element, body: _Body, owner: str, to_mm: float,
                 ignored: list[str]) -> None:
    geo = body_el.find("attached_geometry")
    if geo is None:
        return
    for g in geo:
        if g.tag not in _MESH_TAGS:
            ignored.append(f"{body.name}: {g.tag} {g.get('name', '')}".strip())
            continue
        mesh_file = _text(g, "mesh_file")
        if not mesh_file:
            continue
        body.meshes.append({
            "file": mesh_file,
            "scale": _vec(g, "scale_factors", 3, [1, 1, 1]).tolist(),
            "socket": _text(g, "socket_frame", "..") or "..",
            "owner": owner + "/" + (g.get("name") or "mesh"),
            "name": g.get("name") or Path(mesh_file.replace("\\", "/")).stem,
        })


def _geometry_3x(body_el: ET.Element, body: _Body, to_mm: float) -> None:
    vis = body_el.find("VisibleObject")
    if vis is None:
        return
    vis_scale = _vec(vis, "scale_factors", 3, [1, 1, 1])
    vt = _vec(vis, "transform", 6, [0] * 6)
    T_vis = _transform(vt[:3], vt[3:], to_mm)
    found = False
    for dg in vis.iter("DisplayGeometry"):
        f = _text(dg, "geometry_file")
        if not f:
            continue
        found = True
        gt = _vec(dg, "transform", 6, [0] * 6)
        body.meshes.append({
            "file": f, "scale": (vis_scale * _vec(dg, "scale_factors", 3, [1, 1, 1])).tolist(),
            "T": T_vis @ _transform(gt[:3], gt[3:], to_mm), "name": Path(f.replace("\\", "/")).stem,
        })
    if not found:  # OpenSim 2.x: <geometry_files> a.vtp b.vtp </geometry_files>
        for f in _text(vis, "geometry_files").split():
            body.meshes.append({"file": f, "scale": vis_scale.tolist(), "T": T_vis,
                                "name": Path(f.replace("\\", "/")).stem})


def _parse_model(path: Path) -> dict:
    """Parse an .osim file into bodies, joints and coordinates (lengths in mm)."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise TemplateError(f"{path.name}: not an OpenSim file (XML error: {exc})") from None
    except OSError as exc:
        raise TemplateError(f"{path.name}: cannot read ({exc.strerror})") from None
    model = root.find("Model") if root.tag == "OpenSimDocument" else None
    if model is None:
        raise TemplateError(f"{path.name}: not an OpenSim file (no <OpenSimDocument><Model>)")
    try:
        version = int(root.get("Version", "0"))
    except ValueError:
        version = 0
    units = _text(model, "length_units", "meters").lower()
    if units not in _UNITS_TO_MM:
        raise TemplateError(f"{path.name}: unknown length_units {units!r}; expected meters")
    to_mm = _UNITS_TO_MM[units]
    bodies: dict[str, _Body] = {}
    joints: list[dict] = []
    ignored: list[str] = []
    bodyset = model.find("BodySet")
    if bodyset is None:
        raise TemplateError(f"{path.name}: the model has no <BodySet>")
    ground = "ground"
    known: dict[str, object] = {}
    ground_el = model.find("Ground")
    if ground_el is not None:
        ground = ground_el.get("name", "ground")
        known["/" + ground] = ("body", ground)
    is_4 = version >= 30500 or ground_el is not None
    offset_frames: dict[str, tuple[str, np.ndarray, str]] = {}  # path -> (socket, T, owner)

    def collect_frames(container: ET.Element | None, owner: str) -> None:
        if container is None:
            return
        for fr in container:
            if fr.tag != "PhysicalOffsetFrame":
                continue
            p = owner + "/" + fr.get("name", "")
            sock, T = _parse_offset_frame(fr, to_mm)
            offset_frames[p] = (sock, T, p)
            known[p] = ("frame", p)
            collect_frames(fr.find("components"), p)

    for b in bodyset.iter("Body"):
        name = b.get("name")
        if not name:
            raise TemplateError(f"{path.name}: a <Body> has no name")
        if not is_4 and name == ground:  # 3.3: ground is an ordinary Body
            known["/" + ground] = ("body", ground)
            continue
        if name in bodies:
            raise TemplateError(f"{path.name}: body name {name!r} is used twice")
        body = _Body(name)
        bodies[name] = body
        owner = f"/bodyset/{name}"
        known[owner] = ("body", name)
        if is_4:
            _geometry_4x(b, body, owner, to_mm, ignored)
            collect_frames(b.find("components"), owner)
        else:
            _geometry_3x(b, body, to_mm)
            jwrap = b.find("Joint")
            jel = next(iter(jwrap), None) if jwrap is not None else None
            if jel is not None:
                jname = jel.get("name") or f"{name}_joint"
                coords = _parse_coordinates(jel.find("CoordinateSet"), jname)
                if _flag(jel, "reverse"):
                    raise TemplateError(f"joint {jname!r}: reversed joints "
                                        "(<reverse>true</reverse>) are not supported")
                joints.append({
                    "name": jname, "type": jel.tag, "el": jel, "coords": coords,
                    "parent": _text(jel, "parent_body"), "child": name,
                    "P": _transform(_vec(jel, "orientation_in_parent", 3, [0, 0, 0]),
                                    _vec(jel, "location_in_parent", 3, [0, 0, 0]), to_mm),
                    "C": _transform(_vec(jel, "orientation", 3, [0, 0, 0]),
                                    _vec(jel, "location", 3, [0, 0, 0]), to_mm),
                })
    collect_frames(model.find("components"), "")
    if is_4:
        jointset = model.find("JointSet")
        jel_list = list(jointset.find("objects")) if jointset is not None and \
            jointset.find("objects") is not None else []
        for jel in jel_list:
            collect_frames(jel.find("frames"), f"/jointset/{jel.get('name', '')}")
        for jel in jel_list:
            jname = jel.get("name") or "joint"
            owner = f"/jointset/{jname}"
            coords = _parse_coordinates(jel.find("coordinates"), jname)
            ends, fnames = [], []
            for sock in ("socket_parent_frame", "socket_child_frame"):
                ref = _text(jel, sock) or _text(jel, sock.replace("socket", "connector")
                                                + "_name")
                ends.append(_frame_chain(ref, owner, known, offset_frames, jname, path))
                key = _resolve(ref, owner, known)
                fnames.append(key.rsplit("/", 1)[1] if key and known[key][0] == "frame"
                              else None)
            (pb, P), (cb, C) = ends
            joints.append({"name": jname, "type": jel.tag, "el": jel, "coords": coords,
                           "parent": pb, "child": cb, "P": P, "C": C,
                           "frame_names": fnames})
        # mesh sockets: attach to a body, maybe through offset frames
        for body in bodies.values():
            for m in body.meshes:
                if "T" in m:
                    continue
                b, T = _frame_chain(m["socket"], m["owner"], known,
                                    offset_frames, body.name, path, what="geometry")
                if b != body.name:
                    raise TemplateError(f"{path.name}: geometry {m['name']!r} of body "
                                        f"{body.name!r} is attached to another body ({b!r})")
                m["T"] = T
        # frames that are components of bodies (written by save_osim)
        for p in offset_frames:
            if p.startswith("/bodyset/"):
                b, T = _frame_chain(p, "", known, offset_frames, p, path)
                bodies[b].frames[p.rsplit("/", 1)[1]] = (b, T)
    for j in joints:
        for end in ("parent", "child"):
            if j[end] != ground and j[end] not in bodies:
                raise TemplateError(
                    f"{path.name}: joint {j['name']!r} names unknown {end} body {j[end]!r}; "
                    f"bodies are: {', '.join(bodies) or 'none'}"
                )
        j["axes"] = _joint_axes(j["el"], j["type"], list(j["coords"]), j["name"])
        for ax in j["axes"]:
            if ax["coordinate"] and ax["coordinate"] not in j["coords"]:
                raise TemplateError(f"joint {j['name']!r}: transform axis {ax['name']!r} uses "
                                    f"coordinate {ax['coordinate']!r}, which the joint lacks")
    return {"name": model.get("name", path.stem), "version": version, "to_mm": to_mm,
            "ground": ground, "bodies": bodies, "joints": joints, "ignored": ignored,
            "extra": _skelmorph_extra(_text(model, "publications"))}


_EXTRA_PREFIX = "skelmorph extra:"


def _skelmorph_extra(text: str) -> dict:
    """What save_osim keeps in <publications>: frame kinds and cycle-closing joints."""
    if not text.startswith(_EXTRA_PREFIX):
        return {}
    try:
        return json.loads(text[len(_EXTRA_PREFIX):])
    except ValueError:
        return {}


def _restore_names(extra: dict, frames: list[Frame], joints: list[Joint],
                   joints_meta: dict[str, dict], joint_order: list[str]) -> None:
    """Undo what :func:`save_osim` had to change (in place): frame names OpenSim cannot hold,
    the frames it added (each root's frame on its joint to ground), and each tree joint's
    name, direction, dofs and the limits the file cannot say (axes
    without a coordinate, the shift). A record entry is used only where the joint still
    joins the same bones through the same frames; limits of axes that have a coordinate
    come from the file unless they differ from the record by rounding only (< 1e-6)."""
    added = set(extra.get("added_frames") or [])
    frames[:] = [f for f in frames if f.name not in added]
    for jm in joints_meta.values():
        for key in ("parent_frame", "child_frame"):
            if jm[key] in added:
                jm[key] = None
    names = {f.name for f in frames}
    frame_map = {o: n for o, n in (extra.get("frame_names") or {}).items()
                 if isinstance(o, str) and isinstance(n, str) and o in names and n not in names}
    for f in frames:
        f.name = frame_map.get(f.name, f.name)
    for j in joints:
        j.parent_frame = frame_map.get(j.parent_frame, j.parent_frame)
        j.child_frame = frame_map.get(j.child_frame, j.child_frame)
    for jm in joints_meta.values():
        for key in ("parent_frame", "child_frame"):
            jm[key] = frame_map.get(jm[key], jm[key])
    records = extra.get("tree_joints") or {}
    for j in joints:
        rec = records.get(j.name)
        try:
            reverse = bool(rec["reversed"])
            parent, child = str(rec["parent"]), str(rec["child"])
            pf, cf = str(rec["parent_frame"]), str(rec["child_frame"])
            angles = np.asarray(rec["angles"], dtype=float).reshape(3, 2)
            shift, dofs, name = float(rec["shift"]), list(rec["dofs"]), str(rec["name"])
        except (KeyError, TypeError, ValueError):
            continue
        ends = ((child, parent, cf, pf) if reverse else (parent, child, pf, cf))
        if (j.parent, j.child, j.parent_frame, j.child_frame) != ends:
            continue
        file_angles = j.limits.angles[:, ::-1] if reverse else j.limits.angles
        for axis in range(3):  # an axis with a coordinate: the file wins over the record
            if j.dofs[axis] is not None and np.abs(file_angles[axis] - angles[axis]).max() > 1e-6:
                angles[axis] = file_angles[axis]
        if j.limits.shift > 0 and not np.isclose(j.limits.shift, shift, rtol=1e-6, atol=1e-9):
            shift = j.limits.shift
        if name != j.name and name not in joints_meta:
            joints_meta[name] = joints_meta.pop(j.name)
            joint_order[joint_order.index(j.name)] = name
        j.name, j.parent, j.child, j.parent_frame, j.child_frame = name, parent, child, pf, cf
        j.limits = JointLimits(angles, shift)
        j.dofs = dofs


def _frame_chain(ref: str, owner: str, known: dict, offset_frames: dict, what_name: str,
                 path: Path, what: str = "joint") -> tuple[str, np.ndarray]:
    """Follow offset frames from ``ref`` to a body: (body name, transform in body, mm)."""
    T = np.eye(4)
    cur, cur_owner = ref, owner
    for _ in range(64):
        key = _resolve(cur, cur_owner, known)
        if key is None:
            raise TemplateError(f"{path.name}: {what} {what_name!r} refers to frame {cur!r}, "
                                "which is not a body or frame of the model")
        kind, val = known[key]
        if kind == "body":
            return val, T
        sock, Tf, fowner = offset_frames[key]
        T = Tf @ T
        cur, cur_owner = sock, fowner
    raise TemplateError(f"{path.name}: frame chain of {what} {what_name!r} is too deep (cycle?)")


# ----------------------------------------------------------------------------- geometry files
def _find_geometry(file: str, model_dir: Path, geometry_dir: Path | None) -> tuple[Path | None,
                                                                                 list[Path]]:
    rel = Path(file.replace("\\", "/"))
    base = Path(rel.name)
    dirs: list[Path] = []
    if geometry_dir is not None:
        dirs.append(Path(geometry_dir))
    dirs += [model_dir, model_dir / "Geometry"]
    candidates: list[Path] = []
    if rel.is_absolute():
        candidates.append(rel)
    for d in dirs:
        candidates += [d / rel, d / base]
    for c in candidates:
        if c.is_file():
            return c, dirs
    return None, dirs


# ----------------------------------------------------------------------------- limits
def _limits_and_axes(axes: list[dict], coords: dict[str, dict], jname: str, to_mm: float):
    """JointLimits, per-frame-axis DoF names and axis info (see module doc)."""
    pos = np.zeros(3)
    neg = np.zeros(3)
    dofs: list[str | None] = [None, None, None]
    trans_max = np.zeros(3)
    info = []
    for ax in axes:
        vec = np.asarray(ax["axis"])
        m = int(np.argmax(np.abs(vec)))
        s = 1.0 if vec[m] > 0 else -1.0
        mis = math.degrees(math.acos(min(1.0, abs(vec[m]))))
        c = ax["coordinate"]
        if c:
            lo, hi = coords[c]["range"]
            if lo > hi:
                raise TemplateError(f"joint {jname!r}: coordinate {c!r} has range "
                                    f"[{lo}, {hi}] with min > max: swap them")
            vmin, vmax = _function_range(ax["function"], lo, hi)
        else:
            vmin = vmax = _eval_function(ax["function"], 0.0)
        entry = dict(ax, frame_axis=m, sign=s, misalignment_deg=mis)
        info.append(entry)
        if ax["kind"] == "rotation":
            if mis > 1.0:
                warnings.warn(f"joint {jname!r}: rotation axis {ax['name']} is {mis:.1f} deg off "
                              f"frame axis {'xyz'[m]}; its limits are put on that axis",
                              stacklevel=4)
            comp = sorted((s * vmin, s * vmax))
            pos[m] = max(pos[m], comp[1], 0.0)
            neg[m] = max(neg[m], -comp[0], 0.0)
            if c and dofs[m] is None:
                dofs[m] = c
        else:
            reach = max(abs(vmin), abs(vmax)) * to_mm  # may be inf (unlimited)
            on = vec != 0
            trans_max[on] = np.maximum(trans_max[on], reach * np.abs(vec[on]))
    angles = np.minimum(np.stack([pos, neg], axis=1), np.pi)
    shift = float(np.linalg.norm(trans_max))
    return JointLimits(angles=angles, shift=shift), dofs, info


# ----------------------------------------------------------------------------- load
def load_osim(path, *, geometry_dir=None, missing_geometry: str = "error",
              mesh_scale: float | None = None, clean: bool | None = None) -> Template:
    """Read an OpenSim model (3.3 or 4.x) as a template in mm (see module doc).

    Parameters
    ----------
    path : the ``.osim`` file.
    geometry_dir : folder searched first for the mesh files (then the model's folder,
        the path as written, and ``<model folder>/Geometry``).
    missing_geometry : ``"error"`` (default), ``"warn"`` or ``"skip"`` for mesh files
        that are not found.
    mesh_scale : replaces every mesh's ``scale_factors`` (mesh units -> model units),
        e.g. ``0.001`` for mm meshes declared with scale 1.
    clean : clean each mesh (degenerate/repeated faces, unused vertices; see meshes);
        default: clean, except a model written by :func:`save_osim` (its meshes are a
        template's and come back face for face).
    """
    path = Path(path)
    if not path.is_file():
        raise TemplateError(f"OpenSim model not found: {path}")
    if missing_geometry not in ("error", "warn", "skip"):
        raise TemplateError("missing_geometry must be 'error', 'warn' or 'skip'")
    model = _parse_model(path)
    if clean is None:
        clean = not model["extra"]
    to_mm, ground = model["to_mm"], model["ground"]
    bodies: dict[str, _Body] = model["bodies"]
    joints: list[dict] = model["joints"]

    # --- forward kinematics from ground at the default coordinate values
    by_parent: dict[str, list[dict]] = {}
    seen_child: dict[str, str] = {}
    for j in joints:
        if j["child"] in seen_child:
            raise TemplateError(f"{path.name}: body {j['child']!r} is the child of two joints "
                                f"({seen_child[j['child']]!r}, {j['name']!r})")
        if j["child"] == ground:
            raise TemplateError(f"{path.name}: joint {j['name']!r} has ground as its child")
        seen_child[j["child"]] = j["name"]
        by_parent.setdefault(j["parent"], []).append(j)
    defaults = {c: v["default"] for j in joints for c, v in j["coords"].items()}
    pose: dict[str, np.ndarray] = {ground: np.eye(4)}
    queue = deque([ground])
    while queue:
        b = queue.popleft()
        for j in by_parent.get(b, []):
            X = joint_motion(j["axes"], defaults, to_mm)
            j["X"] = X
            pose[j["child"]] = pose[b] @ j["P"] @ X @ _inv(j["C"])
            queue.append(j["child"])
    unreached = [b for b in bodies if b not in pose]
    if unreached:
        raise TemplateError(f"{path.name}: bodies not connected to ground by joints: "
                            f"{', '.join(unreached)}")

    # --- bones from mesh files
    bones: list[tuple[str, np.ndarray, np.ndarray]] = []
    primary: dict[str, str] = {}
    extra: dict[str, list[str]] = {}
    missing: list[str] = []
    geometry_meta: dict[str, dict] = {}
    used_names: set[str] = set()
    for body in bodies.values():
        found = []
        for m in body.meshes:
            file, dirs = _find_geometry(m["file"], path.parent, geometry_dir)
            if file is None:
                if missing_geometry == "error":
                    raise TemplateError(
                        f"{path.name}: geometry file {m['file']!r} of body {body.name!r} not "
                        f"found (looked in: {', '.join(str(d) for d in dirs)}); pass "
                        "geometry_dir= to the folder that holds it, or missing_geometry='warn'"
                    )
                if missing_geometry == "warn":
                    warnings.warn(f"{path.name}: geometry file {m['file']!r} of body "
                                  f"{body.name!r} not found; skipped", stacklevel=2)
                missing.append(m["file"])
                continue
            found.append((m, file))
        if not found:
            continue
        stems = [Path(f.name).stem for _, f in found]
        main = stems.index(body.name) if body.name in stems else 0
        order = [main] + [k for k in range(len(found)) if k != main]
        for rank, k in enumerate(order):
            m, file = found[k]
            name = body.name if rank == 0 else stems[k]
            if name in used_names or (rank > 0 and name in bodies):
                name = f"{body.name}_{m['name']}"
            if name in used_names:
                raise TemplateError(f"{path.name}: two meshes would both be bone {name!r}: "
                                    "rename the mesh files")
            used_names.add(name)
            scale = np.full(3, float(mesh_scale)) if mesh_scale is not None else \
                np.asarray(m["scale"], dtype=float)
            try:
                v, f = load_mesh(file, clean=clean, check_units=False)
            except TemplateError as exc:
                raise TemplateError(f"{path.name}: body {body.name!r}: {exc}") from None
            factor = scale * to_mm  # mesh units -> mm, per axis
            T = pose[body.name] @ m["T"]
            v = (v * factor) @ T[:3, :3].T + T[:3, 3]
            extent = float(np.ptp(v, axis=0).max())
            if extent < MIN_BONE_EXTENT_MM or extent > MAX_BONE_EXTENT_MM:
                hint = ("its mesh looks like metres scaled as mm; pass mesh_scale=1"
                        if extent < MIN_BONE_EXTENT_MM else
                        "its mesh looks like mm declared in metres; pass mesh_scale=0.001")
                raise TemplateError(f"{path.name}: bone {name!r} spans {extent:.3g} mm after "
                                    f"scale_factors {scale.tolist()}: {hint}")
            bones.append((name, v, f))
            geometry_meta[name] = {"body": body.name, "file": m["file"], "path": str(file),
                                   "scale": scale.tolist(), "mesh": m["name"],
                                   "in_body": m["T"].tolist()}
            if rank == 0:
                primary[body.name] = name
            else:
                extra.setdefault(body.name, []).append(name)
    if not bones:
        raise TemplateError(f"{path.name}: no bone geometry found ({len(missing)} mesh files "
                            "missing); pass geometry_dir= to the folder of the mesh files")

    # --- frames, joints, limits
    frames: list[Frame] = []
    tjoints: list[Joint] = []
    joints_meta: dict[str, dict] = {}
    frame_only: list[str] = []
    # frame names: the file's offset-frame names when they are unique in the model
    # (as save_osim writes them), else <joint>_parent / <joint>_child
    file_names = [n for j in joints for n in j.get("frame_names", [None, None])]
    component_names = {n for b in bodies.values() for n in b.frames}
    use_file_names = bool(file_names) and None not in file_names and \
        len(set(file_names)) == len(file_names) and not set(file_names) & component_names
    for j in joints:
        name = j["name"]
        Fp = pose[j["parent"]] @ j["P"]
        Fc = pose[j["child"]] @ j["C"]
        pbone, cbone = primary.get(j["parent"]), primary.get(j["child"])
        limits, dofs, axes_info = _limits_and_axes(j["axes"], j["coords"], name, to_mm)
        pf, cf = j["frame_names"] if use_file_names else (f"{name}_parent", f"{name}_child")
        if pbone:
            frames.append(Frame(pf, pbone, Fp, "joint"))
        if cbone:
            frames.append(Frame(cf, cbone, Fc, "joint"))
        if pbone and cbone:
            tjoints.append(Joint(name, pbone, cbone, pf, cf, limits, dofs))
        else:
            frame_only.append(name)
        joints_meta[name] = {
            "type": j["type"], "parent_body": j["parent"], "child_body": j["child"],
            "parent_frame": pf if pbone else None, "child_frame": cf if cbone else None,
            "parent_world": Fp.tolist(), "child_world": Fc.tolist(),
            "parent_offset": j["P"].tolist(), "child_offset": j["C"].tolist(),
            "axes": axes_info, "coordinates": j["coords"], "dofs": dofs,
            "template_joint": bool(pbone and cbone), "synthetic": False,
        }
    for body, names in extra.items():
        G = pose[body]
        for bname in names:
            wname = f"{primary[body]}_{bname}_weld"
            frames.append(Frame(f"{wname}_parent", primary[body], G, "joint"))
            frames.append(Frame(f"{wname}_child", bname, G, "joint"))
            tjoints.append(Joint(wname, primary[body], bname, f"{wname}_parent",
                                 f"{wname}_child", JointLimits(np.zeros((3, 2)), 0.0)))
            joints_meta[wname] = {"type": "WeldJoint", "parent_body": body, "child_body": body,
                                  "parent_frame": f"{wname}_parent",
                                  "child_frame": f"{wname}_child", "axes": [],
                                  "coordinates": {}, "dofs": [None, None, None],
                                  "template_joint": True, "synthetic": True}
    # frames stored as body components (save_osim writes the frames no tree joint uses)
    names_taken = {f.name for f in frames}
    for body in bodies.values():
        if body.name not in primary:
            continue
        for fname, (_b, T) in body.frames.items():
            if fname in names_taken:
                continue
            kind = model["extra"].get("frame_kinds", {}).get(fname) or (
                "joint" if re.search(r"_(parent|child)$", fname) else "anatomical")
            frames.append(Frame(fname, primary[body.name], pose[body.name] @ T, kind))
    joint_order = [j["name"] for j in joints]
    _restore_names(model["extra"], frames, tjoints, joints_meta, joint_order)
    meta = {
        "source": str(path),
        "format": "opensim",
        "up_axis": "y",  # OpenSim's ground: y up
        "length_scale": to_mm,
        "opensim": {
            "model": model["name"], "version": model["version"], "ground": ground,
            "bodies": {b: {"pose": pose[b].tolist(), "primary_bone": primary.get(b),
                           "bones": ([primary[b]] if b in primary else []) + extra.get(b, [])}
                       for b in bodies},
            "geometry": geometry_meta, "joints": joints_meta,
            "joint_order": joint_order,
            "frame_only_joints": frame_only, "missing_geometry": missing,
            "ignored_geometry": model["ignored"],
        },
    }
    # joints that closed cycles when written by save_osim
    frame_names = {f.name for f in frames}
    for ej in model["extra"].get("joints", []):
        if ej["parent_frame"] in frame_names and ej["child_frame"] in frame_names and \
                ej["name"] not in {j.name for j in tjoints}:
            tjoints.append(Joint(ej["name"], ej["parent"], ej["child"], ej["parent_frame"],
                                 ej["child_frame"],
                                 JointLimits(np.asarray(ej["angles"], dtype=float),
                                             float(ej["shift"])), list(ej["dofs"])))
    order = model["extra"].get("joint_order")
    if isinstance(order, list) and sorted(map(str, order)) == sorted(j.name for j in tjoints):
        rank = {str(n): k for k, n in enumerate(order)}
        tjoints.sort(key=lambda jt: rank[jt.name])
    t = Template.from_bones(bones, frames=frames, joints=tjoints, metadata=meta)
    check_units(t.rest, f"{path.name} (whole skeleton)")
    return t


def body_poses(metadata: dict, values: dict[str, float] | None = None) -> dict[str, np.ndarray]:
    """World poses (4x4, mm) of the bodies of a loaded model at coordinate ``values``.

    ``metadata`` is ``template.metadata`` from :func:`load_osim`; coordinates absent
    from ``values`` (rad or m, as in a ``.mot`` file in radians) keep their defaults.
    ``bone_pose @ inv(default_pose)`` moves that body's bones from the template.
    """
    om = metadata.get("opensim") if "opensim" in metadata else metadata
    if not om or "joints" not in om:
        raise TemplateError("body_poses needs the metadata of a template read by load_osim")
    to_mm = float(metadata.get("length_scale", 1000.0))
    vals = {c: v["default"] for j in om["joints"].values() for c, v in j["coordinates"].items()}
    if values:
        unknown = [k for k in values if k not in vals]
        if unknown:
            raise TemplateError(f"unknown coordinates: {', '.join(unknown[:5])}")
        vals.update({k: float(v) for k, v in values.items()})
    ground = om["ground"]
    pose = {ground: np.eye(4)}
    real = [om["joints"][n] for n in om["joint_order"]]
    queue = deque([ground])
    while queue:
        b = queue.popleft()
        for j in real:
            if j["parent_body"] == b and j["child_body"] not in pose:
                X = joint_motion(j["axes"], vals, to_mm)
                pose[j["child_body"]] = (pose[b] @ np.asarray(j["parent_offset"]) @ X
                                         @ _inv(np.asarray(j["child_offset"])))
                queue.append(j["child_body"])
    pose.pop(ground)
    return pose


# ----------------------------------------------------------------------------- save
def _fmt(x: float) -> str:
    return repr(float(x)) if np.isfinite(x) else ("inf" if x > 0 else "-inf")


def _fmtv(v) -> str:
    return " ".join(_fmt(x) for x in np.asarray(v, dtype=float).ravel())


def _sub(parent: ET.Element, tag: str, text: str | None = None, **attrib) -> ET.Element:
    el = ET.SubElement(parent, tag, attrib)
    if text is not None:
        el.text = text
    return el


def _offset_frame(parent: ET.Element, name: str, socket_parent: str, T_m: np.ndarray) -> None:
    fr = _sub(parent, "PhysicalOffsetFrame", name=name)
    _sub(fr, "socket_parent", socket_parent)
    _sub(fr, "translation", _fmtv(T_m[:3, 3]))
    _sub(fr, "orientation", _fmtv(euler_xyz(T_m[:3, :3])))


def _euler_sequence(R: np.ndarray, axes: list[np.ndarray]) -> np.ndarray:
    """Angles ``th`` with ``R = R(a1, th1) R(a2, th2) R(a3, th3)`` for signed frame axes."""
    Q = np.column_stack(axes)
    d = float(np.round(np.linalg.det(Q)))
    ang = euler_xyz(Q.T @ R @ Q)
    return d * ang


def _coordinate(parent: ET.Element, name: str, default: float, lo: float, hi: float,
                clamped: bool) -> None:
    c = _sub(parent, "Coordinate", name=name)
    _sub(c, "default_value", _fmt(default))
    _sub(c, "range", f"{_fmt(lo)} {_fmt(hi)}")
    _sub(c, "clamped", "true" if clamped else "false")


def _transform_axis(st: ET.Element, name: str, coord: str | None, axis, value: float) -> None:
    ta = _sub(st, "TransformAxis", name=name)
    _sub(ta, "coordinates", coord or "")
    _sub(ta, "axis", _fmtv(axis))
    if coord:
        lf = _sub(ta, "LinearFunction", name="function")
        _sub(lf, "coefficients", "1 0")
    else:
        cf = _sub(ta, "Constant", name="function")
        _sub(cf, "value", _fmt(value))


def _unique(name: str, taken: set[str]) -> str:
    out, k = name, 1
    while out in taken:
        k += 1
        out = f"{name}_{k}"
    taken.add(out)
    return out


def _spanning_tree(t: Template) -> tuple[list[tuple[Joint, bool]], list[Joint], list[str]]:
    """The joint graph's spanning forest (:func:`skelmorph.skeleton.spanning_forest`) as
    OpenSim's joint tree: (tree joints in breadth-first order with a 'reversed' flag —
    reached from its child —, the joints off the tree, the root bones)."""
    from ..skeleton import spanning_forest

    forest = spanning_forest(t)
    tree = [(t.joints[k], not from_parent)
            for k, from_parent in zip(forest.order, forest.parent_known, strict=True)]
    return tree, [t.joints[k] for k in forest.off_tree], [t.bone_names[r] for r in forest.roots]


def _rotation_axes_from_meta(jm: dict | None) -> tuple[list[int], list[float], list[str | None]]:
    """Rotation frame axes, signs and coordinate names of the source joint, if usable."""
    if jm:
        rot = [a for a in jm.get("axes", []) if a["kind"] == "rotation"]
        axes = [a["frame_axis"] for a in rot]
        if len(rot) == 3 and sorted(axes) == [0, 1, 2] and \
                all(a["misalignment_deg"] < 1e-9 for a in rot):
            return axes, [a["sign"] for a in rot], [a["coordinate"] for a in rot]
    return [0, 1, 2], [1.0, 1.0, 1.0], [None, None, None]


def _joint_record(j: Joint) -> dict:
    """A template joint as JSON (for ``<publications>``; an infinite shift as "inf")."""
    return {"name": j.name, "parent": j.parent, "child": j.child,
            "parent_frame": j.parent_frame, "child_frame": j.child_frame,
            "angles": j.limits.angles.tolist(),
            "shift": j.limits.shift if np.isfinite(j.limits.shift) else "inf",
            "dofs": list(j.dofs)}


def _inertia(v_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and inertia (about it) of unit mass spread on the vertices (m, kg m^2)."""
    c = v_m.mean(axis=0)
    d = v_m - c
    C = d.T @ d / len(d)
    Iten = np.trace(C) * np.eye(3) - C + 1e-9 * np.eye(3)
    return c, np.array([Iten[0, 0], Iten[1, 1], Iten[2, 2], Iten[0, 1], Iten[0, 2], Iten[1, 2]])


_OSIM_NAME = re.compile(r"[A-Za-z0-9_.\-]+")


def _osim_names(names: list[str], taken: set[str]) -> dict[str, str]:
    """A valid OpenSim name for each of ``names`` (itself when valid, else its other
    characters as '_'), unique against ``taken`` and one another."""
    out: dict[str, str] = {}
    used = set(taken) | {n for n in names if _OSIM_NAME.fullmatch(n)}
    for n in names:
        if _OSIM_NAME.fullmatch(n) and n not in taken:
            out[n] = n
        else:
            out[n] = _unique(re.sub(r"[^A-Za-z0-9_.\-]", "_", n) or "frame", used)
    return out


def save_osim(template: Template, path, *, geometry_format: str = "vtp",
              positions: np.ndarray | None = None, model_name: str | None = None,
              geometry_folder: str | None = None) -> Path:
    """Write ``template`` as an OpenSim 4 model (see module doc); returns ``path``.

    ``positions`` (default ``template.rest``, mm) are the bone vertices written; the
    frames are the template's. Geometry goes to ``<folder of path>/<geometry_folder>``
    (default ``<stem>_Geometry``, the model's own).
    """
    path = Path(path)
    geometry_folder = geometry_folder or f"{path.stem}_Geometry"
    fmt = geometry_format.lower().lstrip(".")
    if fmt not in ("vtp", "obj"):
        raise TemplateError(f"geometry_format must be 'vtp' or 'obj' (got {geometry_format!r})")
    if path.suffix.lower() != ".osim":
        raise TemplateError(f"{path.name}: an OpenSim model file must end in .osim")
    t = template
    for name in t.bone_names:
        if not re.fullmatch(r"[A-Za-z0-9_.\-]+", name):
            raise TemplateError(f"bone name {name!r} cannot be an OpenSim body/file name: use "
                                "letters, digits, '_', '-', '.'")
    t.validate()
    # OpenSim names are letters, digits, '_', '-', '.': other frame and joint names (MJCF's
    # 'radius_r:parent') are written with '_' and recorded, so load_osim restores them
    osim_frame = _osim_names(list(t.frames), set(t.bone_names) | {"ground"})
    pos = t.rest if positions is None else np.asarray(positions, dtype=float).reshape(-1, 3)
    if pos.shape != t.rest.shape:
        raise TemplateError(f"positions must have shape {t.rest.shape}, got {pos.shape}")
    src = t.metadata.get("opensim", {}) if isinstance(t.metadata, dict) else {}
    src_joints = src.get("joints", {})
    tree, off_tree, roots = _spanning_tree(t)
    if off_tree:
        warnings.warn(f"save_osim: {len(off_tree)} joints close cycles and are not written as "
                      f"OpenSim joints (their frames are kept): "
                      f"{', '.join(j.name for j in off_tree)}", stacklevel=2)
    m2 = 1e-3  # mm -> m

    def to_m(T: np.ndarray) -> np.ndarray:
        out = T.copy()
        out[:3, 3] *= m2
        return out

    doc = ET.Element("OpenSimDocument", Version="40000")
    model = _sub(doc, "Model", name=model_name or src.get("model") or path.stem)
    _sub(model, "credits", "written by skelmorph")
    publications = _sub(model, "publications")
    _sub(model, "length_units", "meters")
    _sub(model, "force_units", "N")
    _sub(model, "gravity", "0 -9.8066499999999994 0")
    _sub(model, "Ground", name="ground")
    bodyset = _sub(model, "BodySet", name="bodyset")
    bobjs = _sub(bodyset, "objects")
    frames_used: set[str] = set()
    for j, _rev in tree:
        frames_used.update((j.parent_frame, j.child_frame))
    root_joints: dict[str, tuple[str, dict | None]] = {}
    for r in roots:
        # the source's joint to ground (else one to a body without bone) whose child frame
        # is on this root becomes the root's joint to ground
        cands = [(jm.get("parent_body") != src.get("ground"), jn, jm)
                 for jn, jm in src_joints.items()
                 if not jm.get("template_joint") and jm.get("child_frame") in t.frames
                 and t.frames[jm["child_frame"]].bone == r and jm["child_frame"] not in frames_used
                 and not any(j.name == jn for j in t.joints)]
        if cands:
            _, jn, jm = min(cands, key=lambda c: c[0])
            root_joints[r] = (jn, jm)
            frames_used.add(jm["child_frame"])
    # frame kinds and cycle-closing joints, for load_osim (OpenSim has no place for them)
    extra = {
        "frame_kinds": {osim_frame[f.name]: f.kind for f in t.frames.values()
                        if f.name not in frames_used},
        "joints": [_joint_record(j) for j in off_tree],
        # OpenSim name -> the template's: frames renamed, and every tree joint as it was
        # (name, bones, frames, limits, dofs; reversed: written from its child to its parent)
        "frame_names": {},
        "tree_joints": {},
        "added_frames": [],
        "joint_order": [j.name for j in t.joints],  # the template's order, restored on load
    }
    geometry: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for b, name in enumerate(t.bone_names):
        v, f = t.bone_mesh(b, pos)
        geometry[name] = (v, f)
        body = _sub(bobjs, "Body", name=name)
        ag = _sub(body, "attached_geometry")
        mesh = _sub(ag, "Mesh", name=f"{name}_geom")
        _sub(mesh, "socket_frame", "..")
        _sub(mesh, "scale_factors", "0.001 0.001 0.001")
        _sub(mesh, "mesh_file", f"{geometry_folder}/{name}.{fmt}")
        c, inertia = _inertia(v * m2)
        _sub(body, "mass", "1")
        _sub(body, "mass_center", _fmtv(c))
        _sub(body, "inertia", _fmtv(inertia))
        comps = [fr for fr in t.frames_of(name) if fr.name not in frames_used]
        if comps:
            ce = _sub(body, "components")
            for fr in comps:
                _offset_frame(ce, osim_frame[fr.name], "..", to_m(fr.matrix))
                if osim_frame[fr.name] != fr.name:
                    extra["frame_names"][osim_frame[fr.name]] = fr.name
    jointset = _sub(model, "JointSet", name="jointset")
    jobjs = _sub(jointset, "objects")
    taken = set(t.bone_names) | {"ground"} | {osim_frame[f] for f in t.frames
                                              if f not in frames_used}
    coord_names: set[str] = set()

    def coord_name(wanted: str | None, fallback: str) -> str:
        if wanted:
            wanted = re.sub(r"[^A-Za-z0-9_.\-]", "_", wanted)
        return _unique(wanted if wanted and wanted not in coord_names else fallback, coord_names)

    for r in roots:
        jn, jm = root_joints.get(r, (f"ground_{r}", None))
        jn = _unique(jn, taken)
        cj = _sub(jobjs, "CustomJoint", name=jn)
        g_off = _unique(f"{jn}_ground", taken)
        r_off = _unique(osim_frame[jm["child_frame"]] if jm else f"{jn}_child", taken)
        if jm and r_off != jm["child_frame"]:
            extra["frame_names"][r_off] = jm["child_frame"]
        elif not jm:  # a frame of skelmorph's own, not the template's
            extra["added_frames"].append(r_off)
        _sub(cj, "socket_parent_frame", g_off)
        _sub(cj, "socket_child_frame", r_off)
        coords = _sub(cj, "coordinates")
        Tw = to_m(t.frames[jm["child_frame"]].matrix) if jm else np.eye(4)
        rot_axes, signs, names = _rotation_axes_from_meta(jm)
        tnames = [None, None, None]
        ranges: dict[str, list[float]] = {}
        if jm:
            for a in jm["axes"]:
                if a["coordinate"]:
                    ranges[a["coordinate"]] = jm["coordinates"][a["coordinate"]]["range"]
            tr = [a for a in jm["axes"] if a["kind"] == "translation"]
            if len(tr) == 3 and sorted(a["frame_axis"] for a in tr) == [0, 1, 2]:
                for a in tr:
                    tnames[a["frame_axis"]] = a["coordinate"]
        st_items = []
        for k in range(3):
            cn = coord_name(names[k], f"{jn}_r{'xyz'[rot_axes[k]]}")
            lo, hi = ranges.get(names[k], [-np.pi, np.pi]) if names[k] else [-np.pi, np.pi]
            _coordinate(coords, cn, 0.0, lo, hi, False)
            ax = np.zeros(3)
            ax[rot_axes[k]] = signs[k]
            st_items.append((f"rotation{k + 1}", cn, ax, 0.0))
        for k in range(3):
            cn = coord_name(tnames[k], f"{jn}_t{'xyz'[k]}")
            lo, hi = ranges.get(tnames[k], [-10.0, 10.0]) if tnames[k] else [-10.0, 10.0]
            _coordinate(coords, cn, 0.0, lo, hi, False)
            ax = np.zeros(3)
            ax[k] = 1.0
            st_items.append((f"translation{k + 1}", cn, ax, 0.0))
        frs = _sub(cj, "frames")
        _offset_frame(frs, g_off, "/ground", Tw)
        _offset_frame(frs, r_off, f"/bodyset/{r}", Tw)
        st = _sub(cj, "SpatialTransform")
        for item in st_items:
            _transform_axis(st, *item)

    for j, reverse in tree:
        # OpenSim joints go from the tree parent to the tree child
        pb, cb = (j.child, j.parent) if reverse else (j.parent, j.child)
        pfn, cfn = (j.child_frame, j.parent_frame) if reverse else (j.parent_frame, j.child_frame)
        pT, cT = t.frames[pfn].matrix, t.frames[cfn].matrix
        jm = src_joints.get(j.name)
        jn = _unique(re.sub(r"[^A-Za-z0-9_.\-]", "_", j.name), taken)
        extra["tree_joints"][jn] = dict(_joint_record(j), reversed=bool(reverse))
        J = _inv(pT) @ cT  # mm
        lim = j.limits
        if reverse:  # the inverse joint: limits swap their signs (r -> -r)
            lim = JointLimits(lim.angles[:, ::-1], lim.shift)
        p_off, c_off = _unique(osim_frame[pfn], taken), _unique(osim_frame[cfn], taken)
        extra["frame_names"].update({o: n for o, n in ((p_off, pfn), (c_off, cfn)) if o != n})
        if not np.any(lim.angles > 0) and lim.shift == 0:
            # no degree of freedom: a WeldJoint (a CustomJoint without coordinates
            # crashes OpenSim); its frames must coincide
            if np.abs(J - np.eye(4)).max() > 1e-9:
                warnings.warn(f"save_osim: joint {j.name!r} has zero limits but its frames "
                              "differ at rest; written as a weld at the parent frame",
                              stacklevel=2)
                cT = pT
            wj = _sub(jobjs, "WeldJoint", name=jn)
            _sub(wj, "socket_parent_frame", p_off)
            _sub(wj, "socket_child_frame", c_off)
            frs = _sub(wj, "frames")
            _offset_frame(frs, p_off, f"/bodyset/{pb}", to_m(pT))
            _offset_frame(frs, c_off, f"/bodyset/{cb}", to_m(cT))
            continue
        cj = _sub(jobjs, "CustomJoint", name=jn)
        _sub(cj, "socket_parent_frame", p_off)
        _sub(cj, "socket_child_frame", c_off)
        coords = _sub(cj, "coordinates")
        rot_axes, signs, names = _rotation_axes_from_meta(jm)
        axes_vec = []
        for k in range(3):
            a = np.zeros(3)
            a[rot_axes[k]] = signs[k]
            axes_vec.append(a)
        rest_angles = _euler_sequence(J[:3, :3], axes_vec)
        rest_angles[np.abs(rest_angles) < 1e-12] = 0.0  # round-off of an identity rotation
        st_items = []
        for k in range(3):
            m, s = rot_axes[k], signs[k]
            pmax, nmax = lim.angles[m]
            want = names[k] or (j.dofs[m] if j.dofs and j.dofs[m] else None)
            if pmax + nmax > 0:
                cn = coord_name(want, f"{jn}_r{'xyz'[m]}")
                lo, hi = sorted((s * -nmax, s * pmax))
                _coordinate(coords, cn, rest_angles[k], lo, hi, True)
                st_items.append((f"rotation{k + 1}", cn, axes_vec[k], 0.0))
            else:
                st_items.append((f"rotation{k + 1}", None, axes_vec[k], rest_angles[k]))
        t_rest = J[:3, 3] * m2
        t_rest[np.abs(t_rest) < 1e-12] = 0.0  # below 1e-9 mm: round-off
        tnames = [None, None, None]
        if jm:
            for a in jm.get("axes", []):
                if a["kind"] == "translation" and a["coordinate"]:
                    tnames[a["frame_axis"]] = a["coordinate"]
        for k in range(3):
            ax = np.zeros(3)
            ax[k] = 1.0
            if lim.shift > 0:
                half = lim.shift * m2 / math.sqrt(3.0)
                cn = coord_name(tnames[k], f"{jn}_t{'xyz'[k]}")
                _coordinate(coords, cn, t_rest[k], min(-half, t_rest[k]), max(half, t_rest[k]),
                            bool(np.isfinite(half)))
                st_items.append((f"translation{k + 1}", cn, ax, 0.0))
            else:
                st_items.append((f"translation{k + 1}", None, ax, t_rest[k]))
        frs = _sub(cj, "frames")
        _offset_frame(frs, p_off, f"/bodyset/{pb}", to_m(pT))
        _offset_frame(frs, c_off, f"/bodyset/{cb}", to_m(cT))
        st = _sub(cj, "SpatialTransform")
        for item in st_items:
            _transform_axis(st, *item)
    publications.text = _EXTRA_PREFIX + json.dumps(extra)
    ET.indent(doc, space="\t")
    xml_bytes = b'<?xml version="1.0" encoding="UTF-8" ?>\n' + ET.tostring(doc, encoding="utf-8")

    # --- the geometry files and the .osim are staged beside it, the .osim moves in last
    with atomic_file(path) as staged:
        gdir = staged.parent / geometry_folder
        gdir.mkdir(parents=True)
        writer = write_vtp if fmt == "vtp" else write_obj
        for name, (v, f) in geometry.items():
            writer(gdir / f"{name}.{fmt}", v, f)
        staged.write_bytes(xml_bytes)
    return path

