"""OpenSim models with muscles (``.osim``, 4.x) as musculoskeletal templates.

:func:`read_osim_msk` reads an OpenSim model's bones (:func:`skelmorph.formats.opensim.load_osim`)
and everything attached to them into a :class:`~.data.MusculoskeletalModel` (mm, ground at
the default pose), remembering the XML element of each:

* points: ``PathPoint``, ``ConditionalPathPoint`` (its coordinate and range are kept: it is
  carried like a fixed point), ``Marker`` -- ``location`` in their ``socket_parent_frame``
  (a body);
* ``MovingPathPoint``: its ``x/y/z_location`` functions (SimmSpline,
  NaturalCubicSpline, GCVSpline, PiecewiseLinearFunction, Constant, or a
  MultiplierFunction of one) are sampled at the union ``q_k`` of the knots of those that
  follow one coordinate: the 3-D points ``p(q_k)`` (a component on another coordinate at
  that one's default) are carried together by one local affine of the bone at their
  centroid (:data:`.carry.AXIS_NEIGHBOURS` vertices: an affine keeps the curve smooth,
  where point-by-point fits off the bone bent ICL_MRI's quadriceps insertion by 15 mm
  between knots), and each component is re-set to the spline through the carried
  points' components in the subject body frame (a Constant among splines becomes a
  SimmSpline on their knots; alone, it is carried at the default pose);
* wrap objects (``WrapSphere`` r, ``WrapCylinder`` r and length along z, ``WrapEllipsoid``
  three radii, ``WrapTorus`` inner and outer radii in its xy plane) and ``ContactSphere``:
  frame (``translation`` / ``xyz_body_rotation``, body-fixed XYZ) and radii; the path wraps
  that name them are unchanged;
* joints: each joint's child frame at the default pose, ``J_c = G_child C`` (a joint anchor);
* bodies: frame ``G_b``, mass, centre of mass and inertia (about the centre of mass, in the
  body frame, ``Ixx Iyy Izz Ixy Ixz Iyz``) in world mm and kg mm^2.

:func:`carry_osim` carries them all with :func:`.carry.carry_model` and writes the result
into a copy of the source XML (nothing else is touched): a point's new ``location`` is
``G'_b^-1 p'``, where the body frame ``G'_b`` has the carried origin and turns with the
body's own bones (the polar rotation of their affine fit ``A``), so that a coordinate keeps
its meaning and the subject is written in the template's default pose, not in the scan's
(the registration poses the template as the subject lay). A joint's offset frames keep
their rotations in their bodies (the joint's axes turn with the parent's bones as a whole:
a local fit at the hip's spherical socket tilted ICL_MRI's hip frame 10 deg); the child
offset's origin is the carried anchor ``a'`` (:func:`.carry.carry_model`) in ``G'_c``, the
parent offset's ``G'_p^-1 (a' - R'_p s t(q0))``, where ``t(q0)`` is the joint's default
translation and its translation functions (the knee's roll-back) are scaled by the
parent's size ratio ``s = det(A_p)^(1/3)`` (a joint to ground: ``G'_p`` = ground).
With ``joints`` (``personalise``'s default, ``joint_centres="geometry"``) the knee's and
ankle's offset frames are instead moved to the subject's articular surfaces
(:mod:`.joint_geometry`: the condyles on the subject's femur from the template's knee kinematics,
:func:`osim_template_joints`) by :func:`placed_offsets`: both frames turn by the smallest
rotation taking the coordinate's axis to the fitted one (same sign), the child frame's
origin is the fitted centre on the child body and the parent's is put so that the joint's
default translation reaches it (the knee's roll-back splines kept, turned with the frame).
Meshes: each bone's registered vertices in its body frame (file units = mm / (1000 scale
factor)) in ``<stem>_Geometry/`` beside the written model; a mesh that was not registered
is carried point by point with its body's bones (or rigidly).

:func:`refit_osim_muscles` re-derives each muscle's optimal fibre length and tendon slack
length (Modenese et al., J Biomech 2016, :func:`.params.fit_fibre_and_slack`) from the
musculotendon lengths OpenSim computes on the template and the subject over poses sampled
in the coordinates' ranges where the template's tendon is taut (``l_mt > l_ts``), with the
template's pennation (constant thickness, ``l_f sin(alpha) = l_opt sin(alpha_0)``, rigid
tendon); path springs' and ligaments'
``resting_length`` scale with their mean path length. :func:`check_osim` loads a model
in OpenSim, ``initSystem()``s it and sweeps coordinates for lengths, moment arms and the
wrapping muscles' points' clearance to their wraps (:func:`points_entering_wraps`);
:func:`fit_wraps` re-fits the wraps whose muscles' carried points enter them. Poses are set
by :func:`set_pose` (coordinate couplers evaluated, not assembled).
"""

from __future__ import annotations

import copy
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..model import Template, TemplateError
from .data import Attachment, BodyState, MusculoskeletalModel

__all__ = ["CLEARANCE_KEPT", "OsimMusculoskeletal", "carry_osim", "check_osim",
           "coordinate_couplers", "fit_wraps", "flexion_axis", "flexion_axis_world",
           "load_opensim", "muscle_lengths", "osim_joint_of", "osim_template_joints",
           "placed_offsets", "points_entering_wraps", "read_osim_msk",
           "reconnect_conditional_points", "refit_osim_muscles", "set_pose",
           "template_poses", "wrap_clearance", "wrap_points", "write_osim_msk"]

#: elements with a ``location`` (m) in their ``socket_parent_frame``
POINT_TAGS = ("PathPoint", "ConditionalPathPoint", "Marker")
#: geometry tag -> (kind for :func:`.carry.scaled_size`, translation tag, rotation tag,
#: socket tag, size tags)
GEOM_TAGS = {
    "WrapSphere": ("sphere", "translation", "xyz_body_rotation", None, ("radius",)),
    "WrapCylinder": ("cylinder", "translation", "xyz_body_rotation", None, ("radius", "length")),
    "WrapEllipsoid": ("ellipsoid", "translation", "xyz_body_rotation", None, ("dimensions",)),
    "WrapTorus": ("torus", "translation", "xyz_body_rotation", None,
                  ("inner_radius", "outer_radius")),
    "ContactSphere": ("sphere", "location", "orientation", "socket_frame", ("radius",)),
}
#: a wrapping muscle's path point keeps at least this fraction of its template clearance
#: to the wrap object (scaled by the wrap's size) over the sampled poses (:func:`fit_wraps`;
#: 0.25 gave the same checks on ICL_MRI and LHDL_CT with smaller changes -- 8-11 wraps
#: re-fitted, up to 8.1 mm, radii x0.79, against 9-13, 8.4 mm, x0.78 -- but left JIA_MRI's
#: psoas wrapping the long way at one hip-flexion angle: a 219 mm second difference)
CLEARANCE_KEPT = 0.5
#: ... of a clearance counted as at most this many radii: a distant point (the adductor
#: magnus's ischial origin, 84-186 mm off the axis of its wrap on the femoral condyles)
#: need not keep a fraction of that (with CLEARANCE_KEPT 0.5, 1 radius gave the same
#: checks on ICL_MRI and LHDL_CT, but 12-15 wraps re-fitted, up to 8.6 mm and radii x0.68;
#: 0.25 radius: 9-13, 8.4 mm, x0.78)
CLEARANCE_CAP = 0.25
#: fewest sampled poses with a taut tendon for a muscle's fit (else its lengths scale)
MIN_FIT_POSES = 10
_SPLINES = ("SimmSpline", "NaturalCubicSpline", "GCVSpline", "PiecewiseLinearFunction")
_MUSCLE_PARAMS = ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length",
                  "pennation_angle_at_optimal")


@dataclass
class OsimMusculoskeletal:
    """An OpenSim model with muscles: its XML (``root``, the ``<OpenSimDocument>``), its
    bones as a template (mm), what is attached to them (``model``) and the XML elements
    behind each attachment (``refs[k]`` for ``model.attachments[k]``: ``(kind, element)``),
    the moving points' knots (``moving``: ``(element, component, function element,
    attachment indices, knots)``) and every mesh's world vertices (``meshes``: bone ->
    ``(vertices (n, 3) mm, faces)``)."""

    path: Path
    root: ET.Element
    template: Template
    model: MusculoskeletalModel
    refs: list[tuple[str, ET.Element]]
    moving: list[tuple[ET.Element, int, ET.Element, list[int], np.ndarray]]
    meshes: dict[str, tuple[np.ndarray, np.ndarray]]
    scale: dict[str, float] = field(default_factory=dict)

    def copy(self) -> OsimMusculoskeletal:
        """A deep copy (a new XML tree, its references re-pointed into it)."""
        root = copy.deepcopy(self.root)
        where = {id(e): k for k, e in enumerate(self.root.iter())}
        new = list(root.iter())

        def f(e):
            return None if e is None else new[where[id(e)]]

        return OsimMusculoskeletal(
            self.path, root, self.template.copy(), copy.deepcopy(self.model),
            [(k, f(e)) for k, e in self.refs],
            [(f(e), c, f(fe), list(idx), k.copy()) for e, c, fe, idx, k in self.moving],
            {b: (v.copy(), fc) for b, (v, fc) in self.meshes.items()}, dict(self.scale))


# ----------------------------------------------------------------------------- XML
def _parse(path: Path) -> ET.Element:
    try:
        return ET.parse(path, parser=ET.XMLParser(
            target=ET.TreeBuilder(insert_comments=True))).getroot()
    except ET.ParseError as exc:
        raise TemplateError(f"{path.name}: not an OpenSim file (XML error: {exc})") from None


def _floats(el: ET.Element, tag: str) -> np.ndarray:
    node = el.find(tag)
    if node is None or not (node.text or "").split():
        raise TemplateError(f"<{el.tag} name={el.get('name')!r}> has no <{tag}>")
    try:
        return np.array([float(x) for x in node.text.split()])
    except ValueError:
        raise TemplateError(f"<{el.tag} name={el.get('name')!r}>: <{tag}> is not numbers"
                            ) from None


def _set(el: ET.Element, tag: str, values) -> None:
    node = el.find(tag)
    if node is None:
        node = ET.SubElement(el, tag)
    node.text = " ".join(repr(float(x)) for x in np.atleast_1d(np.asarray(values, float)))


def _socket_body(ref: str, bodies: set[str], ground: str, what: str) -> str:
    """The body (or ground) a socket path names: ``/bodyset/femur_r``, ``../femur_r``..."""
    name = ref.strip().rstrip("/").rsplit("/", 1)[-1]
    if name in bodies or name == ground:
        return name
    raise TemplateError(f"{what}: attached to {ref!r}, not a body (points on offset frames: "
                        "not supported)")


def _T(rot_xyz, translation_mm) -> np.ndarray:
    from ..formats.opensim import rotation_xyz

    T = np.eye(4)
    T[:3, :3] = rotation_xyz(rot_xyz)
    T[:3, 3] = translation_mm
    return T


def _function_element(parent: ET.Element) -> ET.Element | None:
    """The function of a ``TransformAxis`` or ``x_location``: ``<X name="function">``,
    ``<function><X/></function>`` or the one child."""
    for k in parent:
        if k.tag == "function" and len(k):
            return k[0]
        if k.get("name") == "function" or (k.tag in _SPLINES + ("Constant",
                                                                "MultiplierFunction",
                                                                "LinearFunction",
                                                                "PolynomialFunction")):
            return k
    return None


def _scale_function(fn: ET.Element, s: float) -> None:
    """Multiply an OpenSim function element's values by ``s`` (in place)."""
    if fn.tag in _SPLINES:
        _set(fn, "y", s * _floats(fn, "y"))
    elif fn.tag == "Constant":
        _set(fn, "value", s * _floats(fn, "value"))
    elif fn.tag in ("LinearFunction", "PolynomialFunction"):
        _set(fn, "coefficients", s * _floats(fn, "coefficients"))
    elif fn.tag == "MultiplierFunction":
        _set(fn, "scale", s * _floats(fn, "scale"))
    else:
        raise TemplateError(f"cannot scale an OpenSim <{fn.tag}> function")


# ----------------------------------------------------------------------------- reading
def _osim_function(fe: ET.Element):
    """OpenSim's own SimmSpline / NaturalCubicSpline / PiecewiseLinearFunction of ``fe``
    (their end conditions differ from scipy's), or None (other types, or no opensim)."""
    try:
        import opensim
    except ImportError:
        return None
    cls = {"SimmSpline": "SimmSpline", "NaturalCubicSpline": "NaturalCubicSpline",
           "PiecewiseLinearFunction": "PiecewiseLinearFunction"}.get(fe.tag)
    if cls is None:
        return None
    f = getattr(opensim, cls)()
    for x, y in zip(_floats(fe, "x"), _floats(fe, "y"), strict=True):
        f.addPoint(float(x), float(y))
    return f


def _function_value(fn: dict, q: float) -> float:
    """A location function's value at ``q``: OpenSim's evaluation where there is one."""
    from ..formats.opensim import eval_function

    if fn.get("osim") is not None:
        import opensim

        return float(fn["osim"].calcValue(opensim.Vector(1, float(q))))
    return eval_function(fn, q)


def _bodies_in_order(om: dict) -> list[tuple[str, str]]:
    """(body, parent) from ground down the joint tree (parents first)."""
    ground = om["ground"]
    joints = [om["joints"][n] for n in om["joint_order"]]
    out, seen = [], {ground}
    frontier = [ground]
    while frontier:
        nxt = []
        for p in frontier:
            for j in joints:
                if j["parent_body"] == p and j["child_body"] not in seen:
                    seen.add(j["child_body"])
                    out.append((j["child_body"], p))
                    nxt.append(j["child_body"])
        frontier = nxt
    return out


def read_osim_msk(path, *, geometry_dir=None) -> OsimMusculoskeletal:
    """Read an OpenSim 4 model with muscles (module docstring). ``geometry_dir``: where its
    ``.vtp`` meshes are when not beside it (default: also ``<model folder>/Geometry`` and
    ``../../Geometry``, the opensim-models layout)."""
    import warnings

    from ..formats.opensim import load_osim, parse_function

    path = Path(path)
    if not path.is_file():
        raise TemplateError(f"OpenSim model not found: {path}")
    if geometry_dir is None and (path.parent.parent.parent / "Geometry").is_dir():
        geometry_dir = path.parent.parent.parent / "Geometry"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # axis misalignment notes: not about the muscles
        t = load_osim(path, geometry_dir=geometry_dir, missing_geometry="skip")
    root = _parse(path)
    if int(root.get("Version", "0")) < 30500:
        raise TemplateError(f"{path.name}: an OpenSim 3.x model; open and save it in OpenSim 4 "
                            "first (muscle paths are read from the 4.x format)")
    xm = root.find("Model")
    om = t.metadata["opensim"]
    ground, to_mm = om["ground"], float(t.metadata["length_scale"])
    t.metadata["bone_body"] = {b: om["geometry"][b]["body"] for b in t.bone_names}
    pose = {b: np.asarray(v["pose"]) for b, v in om["bodies"].items()}
    pose[ground] = np.eye(4)
    names = set(om["bodies"])
    body_el = {b.get("name"): b for b in xm.find("BodySet").iter("Body")}
    bodies: dict[str, BodyState] = {}
    for name, parent in _bodies_in_order(om):
        el = body_el[name]
        G = pose[name]
        R = G[:3, :3]
        m = float(_floats(el, "mass")[0]) if el.find("mass") is not None else 0.0
        c = _floats(el, "mass_center") * to_mm if el.find("mass_center") is not None else \
            np.zeros(3)
        i6 = _floats(el, "inertia") if el.find("inertia") is not None else np.zeros(6)
        I = np.array([[i6[0], i6[3], i6[4]], [i6[3], i6[1], i6[5]], [i6[4], i6[5], i6[2]]])
        bodies[name] = BodyState(name, None if parent == ground else parent, G.copy(),
                                 list(om["bodies"][name]["bones"]), m, G[:3, :3] @ c + G[:3, 3],
                                 R @ I @ R.T * to_mm ** 2)
    atts: list[Attachment] = []
    refs: list[tuple[str, ET.Element]] = []
    moving: list = []

    def add(body, kind, name, F, size=None, geom_type=None, ref=None):
        atts.append(Attachment(body, kind, len(atts), name or "", F,
                               np.zeros(3) if size is None else size, geom_type))
        refs.append(ref)

    # joints first: carry_model takes each body's first joint anchor as its pivot
    for jname in om["joint_order"]:
        j = om["joints"][jname]
        if j["child_body"] in bodies:
            add(j["child_body"], "joint", jname,
                pose[j["child_body"]] @ np.asarray(j["child_offset"]), ref=("joint", None))
    defaults = {c: v["default"] for j in om["joints"].values() for c, v in
                j["coordinates"].items()}
    for el in xm.iter():
        if el.tag in POINT_TAGS and el.find("location") is not None:
            b = _socket_body(el.findtext("socket_parent_frame", ""), names, ground,
                             f"{el.tag} {el.get('name')!r}")
            if b == ground:
                continue
            add(b, "site", el.get("name"), pose[b] @ _T([0, 0, 0], _floats(el, "location") * to_mm),
                ref=("point", el))
        elif el.tag == "MovingPathPoint":
            b = _socket_body(el.findtext("socket_parent_frame", ""), names, ground,
                             f"MovingPathPoint {el.get('name')!r}")
            if b == ground:
                continue
            comps = []
            for axis in "xyz":
                holder = el.find(f"{axis}_location")
                fe = _function_element(holder) if holder is not None else None
                if fe is None:
                    raise TemplateError(f"MovingPathPoint {el.get('name')!r} has no "
                                        f"{axis}_location function")
                coord = el.findtext(f"socket_{axis}_coordinate", "").rsplit("/", 1)[-1]
                fn = parse_function(fe)
                comps.append((fe, {**fn, "osim": _osim_function(fe)}, coord))
            # knots: per coordinate, the union of its spline components' knots (a 2-knot
            # z beside 17-knot x and y gets all 17: the carried curve bends in z too)
            union: dict[str, set[float]] = {}
            for _, fn, coord in comps:
                inner = fn["function"] if fn["type"] == "Multiplier" else fn
                if inner["type"] in ("Spline", "PiecewiseLinear"):
                    union.setdefault(coord, set()).update(inner["x"])
                elif inner["type"] != "Constant":
                    raise TemplateError(f"MovingPathPoint {el.get('name')!r}: a location "
                                        f"function of type {inner['type']} is not supported "
                                        "(splines, piecewise linear, Constant)")
            for c, (fe, _, coord) in enumerate(comps):
                knots = np.array(sorted(union.get(coord, {defaults.get(coord, 0.0)})))
                idx = []
                for q in knots:
                    p = [_function_value(f2, q if c2 == coord else defaults.get(c2, 0.0))
                         for (_, f2, c2) in comps]
                    idx.append(len(atts))
                    add(b, "site", "", pose[b] @ _T([0, 0, 0], np.asarray(p) * to_mm),
                        ref=("knot", el))
                moving.append((el, c, fe, idx, knots))
        elif el.tag in GEOM_TAGS:
            kind, ttag, rtag, stag, sizes = GEOM_TAGS[el.tag]
            if stag is not None:
                b = _socket_body(el.findtext(stag, ""), names, ground, f"{el.tag}")
            else:  # a wrap object: in its body's (or ground's) WrapObjectSet
                b = next((n for n, be in body_el.items() if any(x is el for x in be.iter())),
                         ground)
            if b == ground:
                continue
            size = np.concatenate([_floats(el, s) * to_mm for s in sizes])
            F = pose[b] @ _T(_floats(el, rtag) if el.find(rtag) is not None else np.zeros(3),
                             _floats(el, ttag) * to_mm if el.find(ttag) is not None
                             else np.zeros(3))
            add(b, "geom", el.get("name"), F, size, kind, ref=("geom", el))
    model = MusculoskeletalModel(bodies, atts, [], [], [], np.zeros(0),
                                 {"source": str(path), "format": "opensim"})
    meshes = {b: t.bone_mesh(b) for b in t.bone_names}
    return OsimMusculoskeletal(path, root, t, model, refs, moving, meshes)


# ----------------------------------------------------------------------------- carrying
def carry_osim(src: OsimMusculoskeletal, bones: dict[str, tuple[np.ndarray, np.ndarray,
                                                                np.ndarray]],
               joints: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
               ) -> OsimMusculoskeletal:
    """``src`` carried with its bones' deformation ``bones``: bone -> ``(template vertices,
    subject vertices, faces)`` (mm, the model's ground at the default pose); the other
    bones follow their bodies (module docstring). ``joints``: label of
    :data:`.joint_geometry.JOINTS` -> ``(centre (3,) mm, axis (3,))`` in that frame (the
    subject's articular surfaces, :func:`.joint_geometry.geometric_joints`): that joint's
    offset frames are moved there (:func:`placed_offsets`) instead of carried, before the
    moving points' curves are brought into their bodies through them. Returns a new model
    (XML patched)."""
    from ..formats.opensim import euler_xyz, joint_motion
    from ..geometry.polar import polar_rotations
    from .carry import body_affine, carry_model, carry_points
    from .joint_geometry import JOINTS

    out = src.copy()
    t, om = src.template, src.template.metadata["opensim"]
    to_mm, ground = float(t.metadata["length_scale"]), om["ground"]
    sub = carry_model(src.model, bones)
    out.model = sub
    B0 = {b: s.frame for b, s in src.model.bodies.items()}
    B1 = {b: s.frame for b, s in sub.bodies.items()}
    inv = np.linalg.inv
    # per body with registered bones: its whole-bone affine (size ratio, other meshes)
    fit = {}
    for name, bs in src.model.bodies.items():
        own = [b for b in bs.bones if b in bones]
        if own:
            X = np.concatenate([bones[b][0] for b in own])
            Y = np.concatenate([bones[b][1] for b in own])
            A = body_affine(X, Y)[0]
            fit[name] = (X, Y, float(np.cbrt(np.linalg.det(A))))
            # the body frame turns with its own bones (whole-bone polar rotation): the
            # coordinates keep their meaning, the subject stands in the template's pose
            sub.bodies[name].frame[:3, :3] = polar_rotations(A[None])[0] @ B0[name][:3, :3]
    out.scale = {b: v[2] for b, v in fit.items()}
    place = {}  # joint name -> (coordinate, centre, axis)
    for label, (c, axis) in (joints or {}).items():
        name = osim_joint_of(om, JOINTS[label][2])
        if name is not None:
            place[name] = (JOINTS[label][2], np.asarray(c, float), np.asarray(axis, float))
    # ... and its origin sits where its joint's child offset, scaled by the body's size,
    # puts it from the carried anchor (the tibia's origin at the knee's anchor): the local
    # fit of its own bones at an origin off them (in the femoral condyles) put ICL_MRI's
    # tibia origin 38 mm from the knee's anchor
    for a in sub.attachments:
        if a.kind == "joint" and a.body in fit and om["joints"][a.name]["child_body"] == a.body:
            C = np.asarray(om["joints"][a.name]["child_offset"])
            G = sub.bodies[a.body].frame
            G[:3, 3] = a.frame[:3, 3] - G[:3, :3] @ (fit[a.body][2] * C[:3, 3])
    # meshes
    for b, (v, f) in src.meshes.items():
        body = t.metadata["bone_body"][b]
        if b in bones:
            out.meshes[b] = (np.asarray(bones[b][1], dtype=float), f)
        elif body in fit:
            out.meshes[b] = (carry_points(fit[body][0], fit[body][1], v), f)
        else:  # rigid with its body
            out.meshes[b] = (_apply4(B1[body] @ inv(B0[body]), v), f)
    # bodies: mass properties
    xm = out.root.find("Model")
    body_el = {e.get("name"): e for e in xm.find("BodySet").iter("Body")}
    for name, bs in sub.bodies.items():
        el = body_el[name]
        R = bs.frame[:3, :3]
        if el.find("mass") is not None:
            _set(el, "mass", bs.mass)
        if el.find("mass_center") is not None:
            _set(el, "mass_center", (inv(bs.frame) @ np.r_[bs.com, 1.0])[:3] / to_mm)
        if el.find("inertia") is not None:
            I = R.T @ bs.inertia @ R / to_mm ** 2
            _set(el, "inertia", [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])
    # attachments
    offsets: dict[str, tuple[np.ndarray, np.ndarray, float]] = {}  # joint -> (P', C', s)
    for a, (kind, el) in zip(sub.attachments, out.refs, strict=True):
        local = inv(B1[a.body]) @ a.frame
        if kind == "point":
            _set(el, "location", local[:3, 3] / to_mm)
        elif kind == "geom":
            _write_geom(el, local, a.size, to_mm)
        elif kind == "joint":
            offsets[a.name] = _carry_joint(xm, om, a, sub, B1, out.scale, to_mm, joint_motion,
                                           euler_xyz, place.get(a.name))
    carried = _carry_curves(src, sub, out.moving, fit, offsets, B0, B1, to_mm, joint_motion)
    for el, c, fe, idx, knots in out.moving:
        if id(el) not in carried:  # rigid with its body: its functions stay as they are
            continue
        b = _socket_body(el.findtext("socket_parent_frame", ""), set(sub.bodies), ground, "")
        P = np.array([sub.attachments[i].frame[:3, 3] for i in idx])
        vals = ((P - B1[b][:3, 3]) @ B1[b][:3, :3])[:, c] / to_mm
        _set_curve(fe, knots, vals)
    return out


def _write_geom(el: ET.Element, local: np.ndarray, size: np.ndarray, to_mm: float) -> None:
    """A wrap object's or contact's element set to the frame ``local`` (4x4, mm, in its
    body) and sizes ``size`` (mm, in the order of :data:`GEOM_TAGS`)."""
    from ..formats.opensim import euler_xyz

    _, ttag, rtag, _, sizes = GEOM_TAGS[el.tag]
    _set(el, ttag, local[:3, 3] / to_mm)
    _set(el, rtag, euler_xyz(local[:3, :3]))
    n = 0
    for tag in sizes:
        m = len(_floats(el, tag))
        _set(el, tag, np.asarray(size[n:n + m]) / to_mm)
        n += m


def _set_curve(fe: ET.Element, knots: np.ndarray, vals: np.ndarray) -> None:
    """A location function re-set to pass through ``(knots, vals)``: a spline's knots and
    values, a MultiplierFunction's inner ones (divided by its scale), a Constant's value
    (one knot) or, on several knots, a SimmSpline in its place."""
    if fe.tag == "MultiplierFunction":
        vals = vals / float(_floats(fe, "scale")[0])
        fe = _function_element(fe)
    if fe.tag == "Constant" and len(knots) > 1:
        attrib = dict(fe.attrib)
        fe.clear()
        fe.tag = "SimmSpline"
        fe.attrib.update(attrib)
    if fe.tag == "Constant":
        _set(fe, "value", vals)
    else:
        _set(fe, "x", knots)
        _set(fe, "y", vals)


def _apply4(T: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Points (n, 3) through a 4x4 transform."""
    return np.asarray(v, dtype=float) @ T[:3, :3].T + T[:3, 3]


def _offset_frame(xj: ET.Element, socket: str, body: str, ground: str,
                  create: bool = True) -> ET.Element | None:
    """The ``PhysicalOffsetFrame`` a joint's socket names (created on the body if the socket
    names the body itself; with ``create=False`` None then)."""
    ref = xj.findtext(socket, "").strip()
    frames = xj.find("frames")
    name = ref.rstrip("/").rsplit("/", 1)[-1]
    if frames is not None:
        for fr in frames.findall("PhysicalOffsetFrame"):
            if fr.get("name") == name:
                parent = fr.findtext("socket_parent", "").rstrip("/").rsplit("/", 1)[-1]
                if parent != body:
                    raise TemplateError(f"joint {xj.get('name')!r}: offset frame {name!r} on "
                                        f"{parent!r}, not on its body {body!r}: not supported")
                return fr
    if not create:
        return None
    if frames is None:
        frames = ET.SubElement(xj, "frames")
    fr = ET.SubElement(frames, "PhysicalOffsetFrame", name=f"{body}_offset_{socket[7:12]}")
    ET.SubElement(fr, "socket_parent").text = "/ground" if body == ground else f"/bodyset/{body}"
    xj.find(socket).text = fr.get("name")
    return fr


def _carry_joint(xm, om, a, sub, B1, scale, to_mm, joint_motion, euler_xyz, place=None
                 ) -> tuple[np.ndarray, np.ndarray, float]:
    """Write one joint's new offset frames (module docstring); returns ``(P', C', s)``.
    ``place``: ``(coordinate, centre (3,) mm, axis (3,))``, the joint moved there
    (:func:`placed_offsets`; ``a.frame`` updated)."""
    j = om["joints"][a.name]
    xj = next(e for e in xm.find("JointSet").find("objects") if e.get("name") == a.name)
    parent, child, ground = j["parent_body"], j["child_body"], om["ground"]
    s = scale.get(parent, 1.0) if parent != ground else 1.0
    defaults = {c: v["default"] for jj in om["joints"].values()
                for c, v in jj["coordinates"].items()}
    X = joint_motion(j["axes"], defaults, to_mm)
    X[:3, 3] *= s
    Bp = np.eye(4) if parent == ground else B1[parent]
    # both offsets turn with their bodies (their rotations stay); origins from the anchor
    P = np.asarray(j["parent_offset"]).copy()
    C = np.asarray(j["child_offset"]).copy()  # = s_c C: the child's origin was put so
    C[:3, 3] = (a.frame[:3, 3] - B1[child][:3, 3]) @ B1[child][:3, :3]
    Jp_rot = Bp[:3, :3] @ P[:3, :3]
    P[:3, 3] = (a.frame[:3, 3] - Jp_rot @ X[:3, 3] - Bp[:3, 3]) @ Bp[:3, :3]
    if place is not None:
        P, C, a.frame[:] = placed_offsets(j, place[0], Bp, B1[child], P, C, X, *place[1:])
    for socket, body, T in (("socket_parent_frame", parent, P), ("socket_child_frame", child, C)):
        fr = _offset_frame(xj, socket, body, ground)
        _set(fr, "translation", T[:3, 3] / to_mm)
        _set(fr, "orientation", euler_xyz(T[:3, :3]))
    if s != 1.0:
        st = xj.find("SpatialTransform")
        for ta in st.findall("TransformAxis") if st is not None else []:
            fe = _function_element(ta)
            if ta.get("name", "").startswith("translation") and fe is not None:
                _scale_function(fe, s)
    return P, C, s


def flexion_axis(j: dict, coordinate: str) -> np.ndarray:
    """A joint's axis of rotation for ``coordinate`` (unit, (3,)) in its parent offset frame
    at the default coordinates: of the joint's rotation axes on ``coordinate`` (``j``: a
    joint of :func:`skelmorph.formats.opensim.load_osim`'s metadata), the one whose
    function changes most over the coordinate's range (a walker knee's flexion, not its
    coupled adduction), turned by the rotations before it (body-fixed sequence)."""
    from ..formats.opensim import eval_function, joint_motion

    lo, hi = j["coordinates"][coordinate]["range"]
    rot = [k for k, ax in enumerate(j["axes"])
           if ax["kind"] == "rotation" and ax["coordinate"] == coordinate]
    if not rot:
        raise TemplateError(f"joint {coordinate!r}: no rotation on that coordinate")
    k = max(rot, key=lambda i: abs(eval_function(j["axes"][i]["function"], hi)
                                    - eval_function(j["axes"][i]["function"], lo)))
    defaults = {c: v["default"] for c, v in j["coordinates"].items()}
    before = [ax for ax in j["axes"][:k] if ax["kind"] == "rotation"]
    e = joint_motion(before, defaults, 1.0)[:3, :3] @ np.asarray(j["axes"][k]["axis"], float)
    return e / np.linalg.norm(e)


def osim_joint_of(om: dict, coordinate: str) -> str | None:
    """The name of the joint that owns ``coordinate`` (None: no such joint)."""
    return next((n for n in om["joint_order"] if coordinate in om["joints"][n]["coordinates"]),
                None)


def flexion_axis_world(m: OsimMusculoskeletal, joint: str, coordinate: str) -> np.ndarray:
    """The world axis (unit, (3,)) of ``coordinate``'s rotation (:func:`flexion_axis`) at the
    default pose, as ``m``'s XML writes the joint: parent body frame x parent offset frame's
    orientation x the axis."""
    from ..formats.opensim import rotation_xyz

    om = m.template.metadata["opensim"]
    j = om["joints"][joint]
    xj = next(e for e in m.root.find("Model").find("JointSet").find("objects")
              if e.get("name") == joint)
    parent = j["parent_body"]
    fr = _offset_frame(xj, "socket_parent_frame", parent, om["ground"], create=False)
    R = rotation_xyz(_floats(fr, "orientation")) if fr is not None and \
        fr.find("orientation") is not None else np.eye(3)
    Bp = np.eye(3) if parent == om["ground"] else m.model.bodies[parent].frame[:3, :3]
    return Bp @ R @ flexion_axis(j, coordinate)


def placed_offsets(j: dict, coordinate: str, Bp: np.ndarray, Bc: np.ndarray, P: np.ndarray,
                   C: np.ndarray, X: np.ndarray, centre: np.ndarray, axis: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A joint's carried offset frames ``P`` (in the parent body frame ``Bp``) and ``C`` (in
    the child's ``Bc``; 4x4 mm, the bodies as registered) moved so that the joint's centre
    is ``centre`` (mm, world) and its ``coordinate``'s axis (:func:`flexion_axis`) is
    ``axis``: ``(P'', C'', Bc C'')``.

    Both offset frames turn by the smallest world rotation ``R_f`` taking the parent frame's
    axis ``e_w = (Bp P)_R e`` to ``axis`` (signed like ``e_w``: the coordinate keeps its
    sign; the joint's other axes -- the knee's roll-back translations, a walker knee's
    coupled rotations -- turn with it; the two frames keep the relative rotation they had,
    so the default pose keeps its meaning). Origins: the child's at ``centre`` on the child
    body, ``C''_t = Bc^-1 centre``; the parent's where the joint's default translation
    ``t(q0)`` (``X``: the motion at the defaults, translations already scaled) puts the
    child frame at ``centre``, ``P''_t = Bp^-1 (centre - R_f (Bp P)_R t(q0))``. At the
    default pose the child then hangs from the centre on the parent's surface."""
    from ..geometry.rotations import rotvec_to_matrix

    Jp = Bp @ P
    e = Jp[:3, :3] @ flexion_axis(j, coordinate)
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    a = a if a @ e >= 0 else -a
    n = np.cross(e, a)
    k = np.linalg.norm(n)
    Rf = rotvec_to_matrix(np.arctan2(k, e @ a) * n / k) if k > 1e-12 else np.eye(3)
    c = np.asarray(centre, dtype=float)
    P2, C2 = np.eye(4), np.eye(4)
    P2[:3, :3] = Bp[:3, :3].T @ Rf @ Jp[:3, :3]
    P2[:3, 3] = Bp[:3, :3].T @ (c - Rf @ Jp[:3, :3] @ X[:3, 3] - Bp[:3, 3])
    C2[:3, :3] = Bc[:3, :3].T @ Rf @ Bc[:3, :3] @ C[:3, :3]
    C2[:3, 3] = Bc[:3, :3].T @ (c - Bc[:3, 3])
    return P2, C2, Bc @ C2


def osim_template_joints(src: OsimMusculoskeletal, template: Template, angles: int = 13):
    """:class:`.joint_geometry.TemplateJoints` of an OpenSim template ``src`` (``template``:
    its bones as registered, e.g. a :meth:`~skelmorph.model.Template.select_bones` subset):
    per label of :data:`.joint_geometry.JOINTS` the bones, the joint's anchor and its world
    axis (:func:`flexion_axis_world`); the tibia's directions seen from the femur
    (:func:`.joint_geometry.tibia_directions`) as the knee flexes from extension to full
    flexion (``angles`` values, :func:`.joint_geometry.flexion_angles`; the parent held, the
    child at ``Bp P X(q) C^-1``, the model's own translation functions). None when the
    template lacks a knee or ankle (or their bones)."""
    from ..formats.opensim import joint_motion
    from .joint_geometry import (
        JOINTS,
        TemplateJoints,
        bones_on,
        flexion_angles,
        tibia_directions,
    )

    om = src.template.metadata["opensim"]
    to_mm = float(src.template.metadata["length_scale"])
    anchors = {a.name: a.frame[:3, 3] for a in src.model.attachments if a.kind == "joint"}
    bones, out_anchor, axes, names = {}, {}, {}, {}
    for label, (body, other, coord) in JOINTS.items():
        own, nb = bones_on(template, body), bones_on(template, other)
        name = osim_joint_of(om, coord)
        if not own or not nb or name is None or name not in anchors:
            return None
        bones[label], names[label] = (own, nb), name
        out_anchor[label] = anchors[name].copy()
        axes[label] = flexion_axis_world(src, name, coord)
    j = om["joints"][names["knee"]]
    coord = JOINTS["knee"][2]
    if {j["parent_body"], j["child_body"]} != {JOINTS["knee"][0], JOINTS["knee"][1]}:
        return None
    defaults = {c: v["default"] for jj in om["joints"].values() for c, v in
                jj["coordinates"].items()}
    Bp = src.model.bodies[j["parent_body"]].frame
    P, C = np.asarray(j["parent_offset"]), np.asarray(j["child_offset"])
    qs = np.r_[defaults[coord], flexion_angles(*j["coordinates"][coord]["range"],
                                               defaults[coord], angles)]
    child = np.array([Bp @ P @ joint_motion(j["axes"], {**defaults, coord: q}, to_mm)
                      @ np.linalg.inv(C) for q in qs])
    parent = np.repeat(Bp[None], len(qs), axis=0)
    femur_is_parent = j["parent_body"] == JOINTS["knee"][0]
    W = np.stack([parent, child] if femur_is_parent else [child, parent], axis=1)
    return TemplateJoints(bones, out_anchor, axes,
                          tibia_directions(W, out_anchor["ankle"] - out_anchor["knee"]))


def _carry_curves(src, sub, moving, fit, offsets, B0, B1, to_mm, joint_motion) -> set[int]:
    """The knots of each moving point's curve, carried together (in ``sub``, in place) by
    one local affine (:data:`.carry.AXIS_NEIGHBOURS` vertices at their centroid) of the
    bone they lie nearest over the joint's motion: its own body's, or -- posed at each
    knot's angle -- its joint parent's (the quadriceps' insertion on the tibia rides over
    the femoral condyles: carried by the femur, it stays on them). A knot carried by the
    parent is brought into the subject's body frame at that angle, through the subject
    joint's offsets ``(P', C')`` and scaled translation. Returns the ``id`` of each carried
    curve's element (the others, on bodies without bones, move rigidly with them)."""
    from scipy.spatial import cKDTree

    from .carry import AXIS_NEIGHBOURS, local_affines

    om = src.template.metadata["opensim"]
    defaults = {c: v["default"] for j in om["joints"].values() for c, v in
                j["coordinates"].items()}
    curves: dict[int, tuple[ET.Element, dict[int, float]]] = {}
    done: set[int] = set()
    for el, _, _, idx, knots in moving:
        curves.setdefault(id(el), (el, {}))[1].update(zip(idx, knots, strict=True))
    for el, knots in curves.values():
        idx = list(knots)
        body = src.model.attachments[idx[0]].body
        coord = el.findtext("socket_x_coordinate", "").rsplit("/", 1)[-1]
        joint = next((n for n in om["joint_order"] if om["joints"][n]["child_body"] == body
                      and coord in om["joints"][n]["coordinates"]), None)
        local = np.array([np.linalg.inv(B0[body]) @ src.model.attachments[i].frame[:, 3]
                          for i in idx])
        P0 = local[:, :3] @ B0[body][:3, :3].T + B0[body][:3, 3]  # default pose, world
        carrier, posed = body, P0
        if joint is not None and om["joints"][joint]["parent_body"] in fit:
            j = om["joints"][joint]
            parent = j["parent_body"]
            Pt, Ct = np.asarray(j["parent_offset"]), np.asarray(j["child_offset"])
            X = [joint_motion(j["axes"], {**defaults, coord: knots[i]}, to_mm) for i in idx]
            W = np.array([(B0[parent] @ Pt @ x @ np.linalg.inv(Ct) @ p)[:3]
                          for x, p in zip(X, local, strict=True)])
            near = {b: float(np.median(cKDTree(fit[b][0]).query(pts)[0]))
                    for b, pts in ((body, P0), (parent, W)) if b in fit}
            if min(near, key=near.get) == parent:
                carrier, posed = parent, W
        if carrier not in fit:
            continue
        done.add(id(el))
        A, t = local_affines(fit[carrier][0], fit[carrier][1], posed.mean(axis=0)[None],
                             AXIS_NEIGHBOURS)
        moved = posed @ A[0].T + t[0]
        if carrier != body:  # back into the subject body's frame at each knot's angle
            P1, C1, s = offsets[joint]
            for k, x in enumerate(X):
                x = x.copy()
                x[:3, 3] *= s
                G = B1[carrier] @ P1 @ x @ np.linalg.inv(C1)  # the body at that angle
                moved[k] = B1[body][:3, :3] @ (np.linalg.inv(G) @ np.r_[moved[k], 1.0])[:3] \
                    + B1[body][:3, 3]
        for i, p in zip(idx, moved, strict=True):
            sub.attachments[i].frame[:3, 3] = p
    return done


# ----------------------------------------------------------------------------- writing
def write_osim_msk(m: OsimMusculoskeletal, path) -> Path:
    """Write the model (its XML, every mesh in ``<stem>_Geometry/`` as ASCII VTP in its body
    frame, in the mesh's file units) to ``path`` (.osim). Returns the path."""
    from ..formats.meshes import write_vtp
    from ..fsutil import atomic_file

    path = Path(path)
    if path.suffix.lower() != ".osim":
        raise TemplateError(f"{path}: an OpenSim model is written as .osim")
    root = copy.deepcopy(m.root)
    om = m.template.metadata["opensim"]
    to_mm = float(m.template.metadata["length_scale"])
    frames = {b: s.frame for b, s in m.model.bodies.items()}
    geo_name = f"{path.stem}_Geometry"
    mesh_els = {}
    for b in root.find("Model").iter("Body"):
        for e in b.iter("Mesh"):
            mesh_els[(b.get("name"), e.get("name"))] = e
    with atomic_file(path) as staged:
        geo = Path(staged).parent / geo_name
        geo.mkdir(parents=True, exist_ok=True)
        for bone, (v, f) in m.meshes.items():
            g = om["geometry"][bone]
            T = np.linalg.inv(frames[g["body"]] @ np.asarray(g["in_body"]))
            local = _apply4(T, v) / (to_mm * np.asarray(g["scale"], dtype=float))
            name = f"{Path(g['file']).stem}.vtp"
            write_vtp(geo / name, local, f)
            el = mesh_els.get((g["body"], g["mesh"]))
            if el is not None:
                el.find("mesh_file").text = f"{geo_name}/{name}"
        tree = ET.ElementTree(root)
        ET.indent(tree, "\t")
        tree.write(staged, encoding="UTF-8", xml_declaration=True)
    return path


# ----------------------------------------------------------------------------- OpenSim
def _osim():
    from .opensim_model import require_opensim

    require_opensim()
    import opensim

    return opensim


def load_opensim(path):
    """``(opensim module, Model, initialised State)`` of the model at ``path`` (OpenSim's
    warnings -- e.g. display meshes not found -- silenced; a one-line error when it cannot
    load)."""
    return _load(path)


def _load(path):
    osim = _osim()
    osim.Logger.setLevelString("error")  # missing display meshes of ground etc.
    try:
        model = osim.Model(str(path))
        state = model.initSystem()
    except RuntimeError as exc:
        raise TemplateError(f"OpenSim cannot load {Path(path).name}: "
                            f"{' '.join(str(exc).split())[:300]}") from None
    finally:
        osim.Logger.setLevelString("warn")
    return osim, model, state


def _sample_coordinates(model, state, n: int, seed: int) -> tuple[list[str], np.ndarray]:
    """``n`` poses drawn uniformly in the ranges of the unlocked rotational coordinates of
    joints between bodies (the ground joint's stay at their defaults)."""
    rng = np.random.default_rng(seed)
    names, lo, hi = [], [], []
    cs = model.getCoordinateSet()
    for i in range(cs.getSize()):
        c = cs.get(i)
        if c.getLocked(state) or c.getMotionType() != 1:  # 1: rotational
            continue
        if c.getJoint().getParentFrame().findBaseFrame().getName() == "ground":
            continue
        names.append(c.getName())
        lo.append(max(c.getRangeMin(), -np.pi))
        hi.append(min(c.getRangeMax(), np.pi))
    return names, rng.uniform(lo, hi, (n, len(names)))


def coordinate_couplers(osim, model) -> list | None:
    """The model's enforced constraints as coordinate couplers ``[(dependent coordinate,
    [independent coordinates], function, scale)]`` (``q_dep = scale f(q_ind)``: Rajagopal's
    patella angle follows the knee's), or ``None`` when one is of another kind (then
    :func:`set_pose` assembles)."""
    cs, coords = model.getConstraintSet(), model.getCoordinateSet()
    out = []
    for i in range(cs.getSize()):
        c = cs.get(i)
        if not c.get_isEnforced():
            continue
        cc = osim.CoordinateCouplerConstraint.safeDownCast(c)
        if cc is None:
            return None
        ind = cc.getIndependentCoordinateNames()
        out.append((coords.get(cc.getDependentCoordinateName()),
                    [coords.get(ind.get(k)) for k in range(ind.getSize())],
                    cc.getFunction(), osim.PropertyHelper.getValueDouble(
                        cc.getPropertyByName("scale_factor"))))
    return out


def set_pose(model, state, coords: list, values, couplers: list | None) -> None:
    """Set ``coords`` to ``values`` (rad, m) and realise the positions. The constraints are
    met by evaluating the ``couplers`` (:func:`coordinate_couplers`; each dependent set
    from its independents, in the order that resolves chains) instead of OpenSim's
    assembly, which cost 95 % of a Rajagopal pose (2.0 of 2.1 s CPU per 100 poses, lengths
    within 3e-5 mm of the assembled ones); ``couplers=None``: ``model.assemble``."""
    import opensim

    for c, q in zip(coords, np.atleast_1d(values), strict=True):
        c.setValue(state, float(q), False)
    if couplers is None:
        model.assemble(state)
    else:
        for _ in range(len(couplers)):  # a dependent may drive another coupler
            for dep, ind, fn, scale in couplers:
                x = opensim.Vector([float(c.getValue(state)) for c in ind])
                dep.setValue(state, scale * float(fn.calcValue(x)), False)
    model.realizePosition(state)


def template_poses(path, poses: int, seed: int) -> tuple[list[str], np.ndarray]:
    """:func:`_sample_coordinates` of the model at ``path``: the poses the muscle fit
    (:func:`refit_osim_muscles`) and the wrap fit (:func:`fit_wraps`) share."""
    _, model, state = _load(path)
    return _sample_coordinates(model, state, poses, seed)


def muscle_lengths(path, names: list[str], values: np.ndarray
                   ) -> tuple[list[str], np.ndarray, dict[str, np.ndarray]]:
    """OpenSim's path lengths (mm) of every muscle, path spring and ligament of the model at
    ``path`` at coordinate ``values`` (S, len(names)) rad (the others at their defaults):
    ``(force names, lengths (S, F), {muscle: (l_opt, l_ts, alpha_0, F_max)})`` (mm, rad, N)."""
    osim, model, state = _load(path)
    fs = model.getForceSet()
    paths, params = [], {}
    for i in range(fs.getSize()):
        f = fs.get(i)
        for cls in (osim.Muscle, osim.PathSpring, osim.Ligament):
            g = cls.safeDownCast(f)
            if g is not None:
                paths.append((f.getName(), g))
                if cls is osim.Muscle:
                    params[f.getName()] = np.array([1000 * g.getOptimalFiberLength(),
                                                    1000 * g.getTendonSlackLength(),
                                                    g.getPennationAngleAtOptimalFiberLength(),
                                                    g.getMaxIsometricForce()])
                break
    cs = model.getCoordinateSet()
    coords = [cs.get(n) for n in names]
    couplers = coordinate_couplers(osim, model)
    L = np.empty((len(values), len(paths)))
    for k, row in enumerate(np.atleast_2d(values)):
        set_pose(model, state, coords, row, couplers)
        L[k] = [1000.0 * g.getLength(state) for _, g in paths]
    return [n for n, _ in paths], L, params


def refit_osim_muscles(template_path, subject: OsimMusculoskeletal, subject_path, *,
                       poses: int = 300, seed: int = 0) -> dict[str, dict]:
    """Re-derive the subject's muscle parameters (module docstring) and write them into
    ``subject``'s XML (in place). ``subject_path``: the subject written with the template's
    parameters. Per muscle: template and subject mean lengths, ``l_opt`` and ``l_ts`` (mm),
    and ``scaled_instead`` (no fit: the template's fibre length does not change over the
    poses, or the fit gave a length <= 0 -- both lengths then scale by the length ratio)."""
    from .params import fit_fibre_and_slack

    names, Q = template_poses(template_path, poses, seed)
    fnames, LT, params = muscle_lengths(template_path, names, Q)
    fnames1, LS, _ = muscle_lengths(subject_path, names, Q)
    if fnames1 != fnames:
        raise TemplateError("the subject model's forces differ from the template's")
    out = {}
    forces = {e.get("name"): e for e in subject.root.find("Model").find("ForceSet").iter()
              if e.get("name") in set(fnames)}
    for k, name in enumerate(fnames):
        lt, ls = LT[:, k], LS[:, k]
        ratio = float(ls.mean() / lt.mean())
        el = forces.get(name)
        row = {"length_template_mm": float(lt.mean()), "length_subject_mm": float(ls.mean())}
        if name not in params:  # a path spring or ligament: resting length by the ratio
            if el is not None and el.find("resting_length") is not None:
                _set(el, "resting_length", ratio * _floats(el, "resting_length"))
            out[name] = row
            continue
        l_opt, l_ts, a0, _ = params[name]
        taut = lt > l_ts  # poses where the template's fibres have a length (rigid tendon)
        w = l_opt * np.sin(a0)
        lf = np.sqrt((lt[taut] - l_ts) ** 2 + w ** 2)
        n, cos = lf / l_opt, (lt[taut] - l_ts) / lf
        scaled = taut.sum() < MIN_FIT_POSES or np.ptp(n) < 1e-6
        if not scaled:
            lo, ts = (float(x[0]) for x in fit_fibre_and_slack(ls[taut, None], n[:, None],
                                                                cos[:, None]))
            scaled = lo <= 0 or ts <= 0
        if scaled:
            lo, ts = ratio * l_opt, ratio * l_ts
        if el is not None:
            _set(el, "optimal_fiber_length", lo / 1000.0)
            _set(el, "tendon_slack_length", ts / 1000.0)
        out[name] = {**row, "L0_template_mm": float(l_opt), "L0_subject_mm": lo,
                     "LT_template_mm": float(l_ts), "LT_subject_mm": ts,
                     "scaled_instead": bool(scaled)}
    return out


def _path_excess(model, state, pts, cond, i, coord, q, couplers) -> float:
    """``|a - p| + |p - b| - |a - b|`` (mm) of path point ``i`` between its neighbours
    active at ``coord = q`` (conditional points on that coordinate by their range; the
    constraints met by :func:`set_pose`'s ``couplers``)."""
    set_pose(model, state, [coord], [q], couplers)

    def active(k):
        c = cond[k]
        return c is None or c.getCoordinate().getName() != coord.getName() or \
            c.get_range(0) <= q <= c.get_range(1)

    a = next((k for k in range(i - 1, -1, -1) if active(k)), None)
    b = next((k for k in range(i + 1, len(pts)) if active(k)), None)
    if a is None or b is None:
        return np.inf
    P = [1000.0 * np.array(pts[k].getLocationInGround(state).to_numpy()) for k in (a, i, b)]
    return float(np.linalg.norm(P[0] - P[1]) + np.linalg.norm(P[1] - P[2])
                 - np.linalg.norm(P[0] - P[2]))


def _conditional_excess(path) -> dict[str, tuple[float, float]]:
    """Per ConditionalPathPoint of a model: the path's excess (mm, :func:`_path_excess`) at
    each end of its range."""
    osim, model, state = _load(path)
    couplers = coordinate_couplers(osim, model)
    out = {}
    for pts, cond, i, cp in _conditional_points(osim, model):
        coord = cp.getCoordinate()
        out[cp.getName()] = tuple(_path_excess(model, state, pts, cond, i, coord,
                                               cp.get_range(e), couplers) for e in (0, 1))
        coord.setValue(state, coord.getDefaultValue(), False)
    return out


def _conditional_points(osim, model):
    """Each muscle's ConditionalPathPoints: ``(path points, their conditional casts (None
    for the others), index, the point)``."""
    ms = model.getMuscles()
    for m in range(ms.getSize()):
        pps = ms.get(m).getGeometryPath().getPathPointSet()
        pts = [pps.get(i) for i in range(pps.getSize())]
        cond = [osim.ConditionalPathPoint.safeDownCast(p) for p in pts]
        for i, cp in enumerate(cond):
            if cp is not None:
                yield pts, cond, i, cp


def reconnect_conditional_points(subject: OsimMusculoskeletal, path, template_path, *,
                                 window: float = 0.5, steps: int = 101,
                                 tolerance: float = 0.1) -> dict[str, dict]:
    """Move each ``ConditionalPathPoint``'s range ends that lie inside its coordinate's
    range to where the path passes through the point (in place, in ``subject``'s XML).

    A conditional point is placed so that, at the ends of its range, the straight path
    between its neighbours runs through it: the path's length is continuous where the point
    switches on. Each bone carries its points separately, so on the subject the path
    misses it there (a jump of up to 7 mm in the quadriceps of ICL_MRI). For a range end
    ``q_b``, over ``q`` in ``q_b +- window`` (rad; ``steps`` values, in the coordinate's
    range) the excess ``e(q) = |a - p| + |p - b| - |a - b|`` (``a``, ``b`` the neighbouring
    points active at ``q``, ``p`` the point; mm, from OpenSim at ``path``) is computed and
    the end moved to its minimum when ``e(q_b)`` exceeds the template's there (at
    ``template_path``) by more than ``tolerance`` mm (the template's own small misses and
    jumps stay). Returns, per moved point, the old and new ends (rad) and the excesses
    there (mm)."""
    reference = _conditional_excess(template_path)
    osim, model, state = _load(path)
    couplers = coordinate_couplers(osim, model)
    els = {e.get("name"): e for e in subject.root.iter("ConditionalPathPoint")}
    out = {}
    for pts, cond, i, cp in _conditional_points(osim, model):
        if cp.getName() in els:
            coord = cp.getCoordinate()
            old = [cp.get_range(0), cp.get_range(1)]
            cmin, cmax = coord.getRangeMin(), coord.getRangeMax()
            ends = list(old)
            for e, qb in enumerate(old):
                if not cmin + 1e-6 < qb < cmax - 1e-6:
                    continue
                e0 = _path_excess(model, state, pts, cond, i, coord, qb, couplers)
                if not e0 > reference.get(cp.getName(), (0.0, 0.0))[e] + tolerance:
                    continue
                qs = np.linspace(max(qb - window, cmin), min(qb + window, cmax), steps)
                ex = np.array([_path_excess(model, state, pts, cond, i, coord, q, couplers)
                               for q in qs])
                k = int(np.argmin(ex))
                if ex[k] < e0:
                    ends[e] = float(qs[k])
                    out[cp.getName()] = {"range": old, "new": list(ends), "excess_mm": e0,
                                         "new_excess_mm": float(ex[k])}
            if ends != old and ends[0] < ends[1]:
                _set(els[cp.getName()], "range", ends)
            coord.setValue(state, coord.getDefaultValue(), False)
    return out


def wrap_clearance(kind: str, size: np.ndarray, local: np.ndarray) -> np.ndarray:
    """How far points ``local`` (..., 3) mm, in a wrap object's frame, lie outside its
    surface (mm; < 0 inside): a cylinder (radius first) ``|(x, y)| - r`` (OpenSim finds a
    path end inside the radius of the infinite cylinder and then does not wrap); a sphere
    ``|p| - r``; an ellipsoid (radii ``d``) ``(|p / d| - 1) min(d)``; NaN for a torus."""
    p = np.asarray(local, dtype=float)
    if kind == "cylinder":
        return np.hypot(p[..., 0], p[..., 1]) - size[0]
    if kind == "sphere":
        return np.linalg.norm(p, axis=-1) - size[0]
    if kind == "ellipsoid":
        return (np.linalg.norm(p / size[:3], axis=-1) - 1.0) * float(np.min(size[:3]))
    return np.full(p.shape[:-1], np.nan)


_WRAP_KINDS = {"WrapCylinder": "cylinder", "WrapSphere": "sphere", "WrapEllipsoid": "ellipsoid"}


def _wrap_pairs(osim, model) -> list[tuple]:
    """Each (wrap object, path point) of the muscles whose paths wrap over it:
    ``(wrap name, its frame, muscle, point, kind, size (mm), wrap-in-frame 4x4 (mm))``."""
    from ..formats.opensim import rotation_xyz

    out = []
    ms = model.getMuscles()
    for m in range(ms.getSize()):
        gp = ms.get(m).getGeometryPath()
        pps, ws = gp.getPathPointSet(), gp.getWrapSet()
        for j in range(ws.getSize()):
            wo = ws.get(j).getWrapObject()
            kind = _WRAP_KINDS.get(wo.getConcreteClassName())
            if kind is None:
                continue
            w = getattr(osim, wo.getConcreteClassName()).safeDownCast(wo)
            size = ([w.get_radius(), w.get_length()] if kind == "cylinder" else
                    [w.get_radius()] if kind == "sphere" else
                    list(w.get_dimensions().to_numpy()))
            T = np.eye(4)
            T[:3, :3] = rotation_xyz(wo.get_xyz_body_rotation().to_numpy())
            T[:3, 3] = 1000.0 * np.asarray(wo.get_translation().to_numpy())
            for i in range(pps.getSize()):
                out.append((wo.getName(), wo.getFrame(), ms.get(m).getName(), pps.get(i), kind,
                            1000.0 * np.asarray(size, dtype=float), T))
    return out


def _wrap_local(state, pairs: list[tuple]) -> np.ndarray:
    """The pairs' points (K, 3) mm in their wrap objects' frames at ``state`` (realised
    positions; NaN where a conditional point is off)."""
    out = np.full((len(pairs), 3), np.nan)
    for k, (_, frame, _, pp, _, _, T) in enumerate(pairs):
        if pp.isActive(state):
            x = pp.getParentFrame().findStationLocationInAnotherFrame(
                state, pp.getLocation(state), frame)
            out[k] = (1000.0 * np.asarray(x.to_numpy()) - T[:3, 3]) @ T[:3, :3]
    return out


def wrap_points(path, names: list[str], values: np.ndarray) -> tuple[list[tuple], np.ndarray]:
    """Each wrap object's muscles' path points in its frame at coordinate ``values``
    (S, len(names)) (the model at ``path``; others at their defaults): ``(keys (wrap,
    frame, muscle, point, kind, size mm), points (S, K, 3) mm)``."""
    osim, model, state = _load(path)
    pairs = _wrap_pairs(osim, model)
    cs = model.getCoordinateSet()
    coords = [cs.get(n) for n in names]
    couplers = coordinate_couplers(osim, model)
    P = np.empty((len(values), len(pairs), 3))
    for k, row in enumerate(np.atleast_2d(values)):
        set_pose(model, state, coords, row, couplers)
        P[k] = _wrap_local(state, pairs)
    keys = [(w, f.getName(), m, pp.getName(), kind, size) for w, f, m, pp, kind, size, _ in pairs]
    return keys, P


def fit_wraps(subject: OsimMusculoskeletal, template_path, subject_path, *,
              poses: int = 300, seed: int = 0) -> dict[str, dict]:
    """Re-fit each wrap object that the carried path points of its muscles enter (in place,
    in ``subject``'s model and XML; ``subject_path``: ``subject`` as written).

    A wrap object is carried by the local fit of its own bone, its muscles' points on the
    other bodies by theirs: over the range of motion a femoral point can end inside a
    cylinder carried with the pelvis (ICL_MRI's iliacus at 30 deg of hip adduction, 6 mm
    inside, 6.5 mm outside on the template), where OpenSim's path jumps. Over the poses of
    :func:`template_poses`, every point ``i`` at pose ``j`` outside the template's wrap
    (clearance ``c_ij > 0``, :func:`wrap_clearance`) must keep at least
    :data:`CLEARANCE_KEPT` of it, scaled by the wrap's size ratio ``s`` and counted as at
    most :data:`CLEARANCE_CAP` radii ``r``:
    ``c'_ij(d, k) >= CLEARANCE_KEPT min(s c_ij, CLEARANCE_CAP r)``, where the wrap is
    moved by ``d`` (mm, in its frame; a cylinder's across its axis) and its radii scaled by
    ``k``. Where the carried wrap (``d = 0, k = 1``) breaks this, the smallest change
    ``min |d|^2 / r^2 + (k - 1)^2`` (``0.5 <= k <= 1``, SLSQP) that meets it is taken.
    Returns per re-fitted wrap: ``shift_mm`` ``|d|``, ``radius_scale`` ``k``, the worst
    margin ``min(c' - CLEARANCE_KEPT s c)`` before and after (mm) and the samples (point,
    pose) it was taken over."""
    from scipy.optimize import minimize

    names, Q = template_poses(template_path, poses, seed)
    keysT, PT = wrap_points(template_path, names, Q)
    keysS, PS = wrap_points(subject_path, names, Q)
    if [k[:4] for k in keysT] != [k[:4] for k in keysS]:
        raise TemplateError("the subject model's wrapping muscles differ from the template's")
    to_mm = float(subject.template.metadata["length_scale"])
    where = {(a.name, a.body): k for k, a in enumerate(subject.model.attachments)
             if a.kind == "geom"}
    groups: dict[tuple[str, str], list[int]] = {}
    for i, key in enumerate(keysS):
        groups.setdefault(key[:2], []).append(i)
    out = {}
    for (wrap, body), idx in groups.items():
        kind, sizeT, sizeS = keysS[idx[0]][4], keysT[idx[0]][5], keysS[idx[0]][5]
        k_att = where.get((wrap, body))
        if k_att is None:  # on ground, or not carried
            continue
        cT = wrap_clearance(kind, sizeT, PT[:, idx])
        P = PS[:, idx]
        ok = np.isfinite(cT) & (cT > 0) & np.all(np.isfinite(P), axis=-1)
        need = CLEARANCE_KEPT * np.minimum(float(sizeS[0] / sizeT[0]) * cT[ok],
                                           CLEARANCE_CAP * float(sizeS[0]))
        P = P[ok]
        scaled = np.arange(3 if kind == "ellipsoid" else 1)  # the radii k scales

        def margin(x, P=P, need=need, kind=kind, sizeS=sizeS, scaled=scaled):
            size = sizeS.copy()
            size[scaled] *= x[3]
            return wrap_clearance(kind, size, P - x[:3]) - need

        x0 = np.array([0.0, 0.0, 0.0, 1.0])
        before = float(margin(x0).min()) if len(P) else np.inf
        if before >= 0:
            continue
        r = float(sizeS[0])
        bounds = [(-r, r), (-r, r), (0.0, 0.0) if kind == "cylinder" else (-r, r), (0.5, 1.0)]
        fit = minimize(lambda x, r=r: (x[:3] @ x[:3]) / r ** 2 + (x[3] - 1.0) ** 2, x0,
                       method="SLSQP", bounds=bounds,
                       constraints=[{"type": "ineq", "fun": margin}],
                       options={"maxiter": 200, "ftol": 1e-10})
        x = fit.x
        a = subject.model.attachments[k_att]
        a.frame = a.frame.copy()
        a.frame[:3, 3] = a.frame[:3, :3] @ x[:3] + a.frame[:3, 3]
        a.size = a.size.copy()
        a.size[scaled] *= x[3]
        local = np.linalg.inv(subject.model.bodies[body].frame) @ a.frame
        _write_geom(subject.refs[k_att][1], local, a.size, to_mm)
        out[wrap] = {"body": body, "shift_mm": float(np.linalg.norm(x[:3])),
                     "radius_scale": float(x[3]), "margin_before_mm": before,
                     "margin_after_mm": float(margin(x).min()), "samples": int(len(P))}
    return out


def check_osim(path, coordinates: list[str], steps: int = 61, arm_every: int = 5) -> dict:
    """Load ``path`` in OpenSim, ``initSystem()``, and sweep each coordinate over its range
    (``steps`` values, the others at their defaults; constraints by :func:`set_pose`): per
    coordinate the muscles' lengths (steps, M) mm, OpenSim's moment arms
    (``computeMomentArm``, mm) at every ``arm_every``-th angle, ``max_jump_mm``: the
    largest ``|l_k+1 - 2 l_k + l_k-1|`` (a discontinuity shows as a second difference far
    above a smooth path's curvature), and ``wrap_clearance_mm`` (steps, K): how far each
    wrapping muscle's path points lie outside the wrap objects it uses
    (:func:`wrap_clearance`; ``wrap_pairs``: (wrap, muscle, point) of each column)."""
    osim, model, state = _load(path)
    ms = model.getMuscles()
    cs = model.getCoordinateSet()
    muscles = [ms.get(i) for i in range(ms.getSize())]
    couplers = coordinate_couplers(osim, model)
    pairs = _wrap_pairs(osim, model)
    out = {"muscles": [m.getName() for m in muscles], "sweeps": {},
           "wrap_pairs": [(w, m, pp.getName()) for w, _, m, pp, *_ in pairs]}
    for name in coordinates:
        c = cs.get(name)
        qs = np.linspace(c.getRangeMin(), c.getRangeMax(), steps)
        L = np.empty((steps, len(muscles)))
        W = np.empty((steps, len(pairs)))
        arms = []
        for k, q in enumerate(qs):
            set_pose(model, state, [c], [q], couplers)
            L[k] = [1000.0 * m.getLength(state) for m in muscles]
            local = _wrap_local(state, pairs)
            W[k] = [wrap_clearance(p[4], p[5], x) for p, x in zip(pairs, local, strict=True)]
            if k % arm_every == 0:
                arms.append([1000.0 * m.computeMomentArm(state, c) for m in muscles])
        set_pose(model, state, [c], [c.getDefaultValue()], couplers)
        R = np.array(arms)
        d2 = np.abs(np.diff(L, 2, axis=0))
        out["sweeps"][name] = {"angles": qs, "lengths_mm": L, "arm_angles": qs[::arm_every],
                               "moment_arms_mm": R, "wrap_clearance_mm": W,
                               "max_jump_mm": float(d2.max()) if d2.size else 0.0,
                               "jump_muscle": out["muscles"][int(np.argmax(d2.max(axis=0)))]
                               if d2.size else "",
                               "finite": bool(np.all(np.isfinite(L)) and np.all(np.isfinite(R)))}
    return out


def points_entering_wraps(check: dict, template_check: dict) -> list[dict]:
    """The path points that the subject's sweeps (:func:`check_osim`) put inside a wrap
    object they lie outside of in the template's at the same angle: per (coordinate, wrap,
    muscle, point), the deepest such sample -- angle (rad), the subject's and the
    template's clearance there (mm) -- deepest first."""
    out = []
    pairs = check["wrap_pairs"]
    for c, sw in check["sweeps"].items():
        W, WT = sw["wrap_clearance_mm"], template_check["sweeps"][c]["wrap_clearance_mm"]
        entered = (W <= 0) & (WT > 0)
        for k in np.flatnonzero(entered.any(axis=0)):
            i = int(np.nanargmin(np.where(entered[:, k], W[:, k], np.inf)))
            out.append({"coordinate": c, "wrap": pairs[k][0], "muscle": pairs[k][1],
                        "point": pairs[k][2], "angle": float(sw["angles"][i]),
                        "clearance_mm": float(W[i, k]), "template_clearance_mm": float(WT[i, k])})
    return sorted(out, key=lambda r: r["clearance_mm"])
