"""An OpenSim model of a MuJoCo musculoskeletal model's subtree (bodies, joints, muscles).

:func:`mjcf_to_osim` builds, with the ``opensim`` Python API (4.x), from a compiled
``MjModel``:

* bodies: mass, centre of mass and inertia (principal axes rotated into the body frame),
  their bone meshes written as STL files in the body frame beside the model;
* joints: each body's MuJoCo joints (hinges and slides, at most three of each, the
  hinges sharing one pivot) become one ``CustomJoint``: parent frame ``L Trans(a)`` (the
  body's frame at ``qpos0`` in its parent, moved to the pivot ``a``), child frame
  ``Trans(a)``; rotations about the hinge axes in MuJoCo's order, translations along the
  slide axes. MuJoCo: ``X = P L Trans(s) Trans(a) R Trans(-a)``; OpenSim:
  ``X = P L Trans(a) [R, t] Trans(-a)`` -- equal with ``t = s``. A joint coupled to a
  driver in the same joint (the knee's translations and rotations) is a
  ``PolynomialFunction`` of the driver's coordinate; a body driven by another joint's
  coordinate (the patella) gets a proxy coordinate tied to it by a
  ``CoordinateCouplerConstraint``. The root body is welded to the ground at its pose;
* muscles: every muscle actuator whose tendon runs only on exported bodies becomes a
  ``Millard2012EquilibriumMuscle`` (maximal force, ``l_opt = L0``, ``l_ts = max(LT, 1 mm)``
  from MuJoCo's length range, no pennation) on the tendon's sites as path points; its
  wrapping geoms become ``WrapCylinder`` / ``WrapSphere`` (as MuJoCo wraps them: an
  ellipsoid geom wraps as a sphere of its first radius) on their bodies, applied to the
  path points around them, quadrant ``all`` (OpenSim takes the shorter way round).

MuJoCo picks the side of a wrap by its side site, OpenSim by the quadrant: with ``all`` the
two agree on MyoLeg at every sampled pose (40 of 40 muscle lengths within 1 %, the largest
difference ~0.2 %), while quadrants taken from the side sites' directions made 6 muscles
wrap the long way (iliacus 110 % too long). :func:`compare_lengths` measures it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..model import TemplateError

__all__ = ["compare_lengths", "compare_moment_arms", "mjcf_to_osim", "osim_lengths",
           "require_opensim"]


def _osim():
    try:
        import opensim
    except ImportError:
        raise TemplateError("OpenSim output needs the opensim package (4.x)") from None
    opensim.Logger.setLevelString("warn")  # not one [info] line per muscle
    opensim.Logger.removeFileSink()  # no opensim.log in the working directory
    return opensim


def require_opensim() -> None:
    """Raise :class:`TemplateError` (one line) when the ``opensim`` package is missing."""
    _osim()


def _R(q) -> np.ndarray:
    import mujoco

    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=float))
    return R.reshape(3, 3)


def _xyz_body_fixed(R: np.ndarray) -> np.ndarray:
    """Body-fixed X-Y-Z Euler angles (rad) of a rotation (OpenSim's frame orientation)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_euler("XYZ")


def _complete_axes(axes: list[np.ndarray]) -> list[np.ndarray]:
    """``axes`` (unit, independent) completed to three independent axes."""
    out = [np.asarray(a, dtype=float) / np.linalg.norm(a) for a in axes]
    for e in np.eye(3):
        if len(out) == 3:
            break
        M = np.array(out + [e])
        if np.linalg.matrix_rank(M, tol=1e-6) == len(out) + 1:
            out.append(e)
    return out


def _subtree(m, root: str) -> list[int]:
    r = m.body(root).id
    keep = [r]
    for b in range(r + 1, m.nbody):
        p = int(m.body_parentid[b])
        if p in keep:
            keep.append(b)
    return keep


def mjcf_to_osim(m, path, root: str = "pelvis", side: str | None = "_r") -> Path:
    """Write the OpenSim model of ``m``'s subtree at body ``root`` (``side``: keep only
    child bodies whose name ends with it, e.g. the right leg) to ``path`` (.osim), meshes
    in ``<stem>_Geometry/``. See the module docstring. Returns the path."""

    from ..formats.meshes import save_mesh
    osim = _osim()
    path = Path(path)
    if path.suffix.lower() != ".osim":
        raise TemplateError(f"{path}: an OpenSim model is written as .osim")
    from ..fsutil import atomic_file

    # while building, the meshes' relative paths do not resolve yet (OpenSim warns once
    # per mesh); the written model finds them beside itself
    osim.Logger.setLevelString("error")
    try:
        with atomic_file(path) as staged:
            _write_osim(osim, m, Path(staged), root, side, save_mesh)
    finally:
        osim.Logger.setLevelString("warn")
    return path


def _write_osim(osim, m, path: Path, root: str, side: str | None, save_mesh) -> None:
    """Build and print the model at ``path`` (a staged path: the geometry folder beside it
    moves with it)."""
    import mujoco

    geo = path.parent / f"{path.stem}_Geometry"
    geo.mkdir(parents=True, exist_ok=True)
    bodies = [b for b in _subtree(m, root)
              if b == m.body(root).id or side is None or m.body(b).name.endswith(side)]
    bodies = [b for b in bodies if b == bodies[0] or int(m.body_parentid[b]) in bodies]
    model = osim.Model()
    model.setName(f"{m.body(root).name}_from_mjcf")
    model.setGravity(osim.Vec3(*m.opt.gravity))
    ob: dict[int, object] = {}
    for b in bodies:
        R = _R(m.body_iquat[b])
        I = R @ np.diag(m.body_inertia[b]) @ R.T
        body = osim.Body(m.body(b).name, float(max(m.body_mass[b], 1e-6)),
                         osim.Vec3(*m.body_ipos[b]),
                         osim.Inertia(I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]))
        model.addBody(body)  # before its geometry: a mesh needs the body in a model
        for g in range(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b]):
            if m.geom_type[g] != int(mujoco.mjtGeom.mjGEOM_MESH):
                continue
            mid = m.geom_dataid[g]
            v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
            f = m.mesh_face[m.mesh_faceadr[mid]:m.mesh_faceadr[mid] + m.mesh_facenum[mid]]
            local = v @ _R(m.geom_quat[g]).T + m.geom_pos[g]
            name = f"{m.mesh(mid).name}.stl"
            save_mesh(geo / name, local, f)
            body.attachGeometry(osim.Mesh(f"{geo.name}/{name}"))
        ob[b] = body
    data = mujoco.MjData(m)
    data.qpos[:] = m.qpos0
    mujoco.mj_kinematics(m, data)
    couplings = {}
    for e in range(m.neq):
        if m.eq_type[e] == int(mujoco.mjtEq.mjEQ_JOINT) and m.eq_active0[e]:
            couplings[int(m.eq_obj1id[e])] = (int(m.eq_obj2id[e]), np.array(m.eq_data[e][:5]))
    proxies = []
    for b in bodies:
        name = m.body(b).name
        if b == bodies[0]:
            R = data.xmat[b].reshape(3, 3)
            model.addJoint(osim.WeldJoint(f"{name}_ground", model.getGround(),
                                          osim.Vec3(*data.xpos[b]),
                                          osim.Vec3(*_xyz_body_fixed(R)), ob[b],
                                          osim.Vec3(0, 0, 0), osim.Vec3(0, 0, 0)))
            continue
        _add_joint(osim, model, m, b, ob, couplings, proxies)
    for proxy, driver in proxies:
        cc = osim.CoordinateCouplerConstraint()
        cc.setName(f"{proxy}_coupler")
        names = osim.ArrayStr()
        names.append(driver)
        cc.setIndependentCoordinateNames(names)
        cc.setDependentCoordinateName(proxy)
        cc.setFunction(osim.LinearFunction(1.0, 0.0))
        model.addConstraint(cc)
    _add_muscles(osim, model, m, bodies, ob)
    model.finalizeConnections()
    model.printToXML(str(path))


def _add_joint(osim, model, m, b, ob, couplings, proxies) -> None:
    """One body's MuJoCo joints as one OpenSim CustomJoint (module docstring)."""
    import mujoco

    name = m.body(b).name
    p = int(m.body_parentid[b])
    jids = list(range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]))
    hinges = [j for j in jids if m.jnt_type[j] == int(mujoco.mjtJoint.mjJNT_HINGE)]
    slides = [j for j in jids if m.jnt_type[j] == int(mujoco.mjtJoint.mjJNT_SLIDE)]
    if len(hinges) > 3 or len(slides) > 3 or len(hinges) + len(slides) != len(jids):
        raise TemplateError(f"body {name!r}: only up to three hinges and three slides convert")
    if slides and hinges and max(jids.index(j) for j in slides) > min(jids.index(j)
                                                                    for j in hinges):
        raise TemplateError(f"body {name!r}: slides after hinges do not convert")
    a = m.jnt_pos[hinges[0]] if hinges else np.zeros(3)
    if any(np.abs(m.jnt_pos[j] - a).max() > 1e-9 for j in hinges):
        raise TemplateError(f"body {name!r}: hinges with different pivots do not convert")
    L = np.eye(4)
    L[:3, :3] = _R(m.body_quat[b])
    L[:3, 3] = m.body_pos[b]
    loc = L[:3, :3] @ a + L[:3, 3]
    st = osim.SpatialTransform()
    own = {j for j in jids}
    # coordinates: independent joints, and one proxy per outside driver
    coords: list[str] = []
    proxy_of: dict[int, str] = {}
    for j in jids:
        if j in couplings and couplings[j][0] in own:
            continue
        if j in couplings:
            drv = couplings[j][0]
            if drv not in proxy_of:
                proxy_of[drv] = f"{m.joint(drv).name}_{name}"
                coords.append(proxy_of[drv])
                proxies.append((proxy_of[drv], m.joint(drv).name))
            continue
        coords.append(m.joint(j).name)

    def function(j):
        if j in couplings:
            c = couplings[j][1]
            return osim.PolynomialFunction(osim.Vector([float(x) for x in c[::-1]]))
        return osim.LinearFunction(1.0, 0.0)

    def coordinate_of(j) -> str:
        if j in couplings:
            drv = couplings[j][0]
            return m.joint(drv).name if drv in own else proxy_of[drv]
        return m.joint(j).name

    for group, getter in ((hinges, "rotation"), (slides, "translation")):
        axes = _complete_axes([m.jnt_axis[j] for j in group])
        for k in range(3):
            ta = getattr(st, f"upd_{getter}{k + 1}")()
            ta.setAxis(osim.Vec3(*axes[k]))
            if k < len(group):
                names = osim.ArrayStr()
                names.append(coordinate_of(group[k]))
                ta.setCoordinateNames(names)
                ta.set_function(function(group[k]))
            else:
                ta.set_function(osim.Constant(0.0))
    joint = osim.CustomJoint(name, ob[p] if p in ob else model.getGround(), osim.Vec3(*loc),
                             osim.Vec3(*_xyz_body_fixed(L[:3, :3])), ob[b],
                             osim.Vec3(*a), osim.Vec3(0, 0, 0), st)
    model.addJoint(joint)
    for k in range(joint.numCoordinates()):
        c = joint.upd_coordinates(k)
        jn = c.getName()
        try:
            j = m.joint(jn).id
        except KeyError:
            j = m.joint(jn.rsplit(f"_{name}", 1)[0]).id
        lo, hi = m.jnt_range[j]
        c.setRangeMin(float(lo))
        c.setRangeMax(float(hi))
        c.setDefaultValue(float(m.qpos0[m.jnt_qposadr[j]]))


def _add_muscles(osim, model, m, bodies, ob) -> None:
    """Muscles on the exported bodies (module docstring)."""
    import mujoco

    from .mjcf_model import muscle_ids

    keep = set(bodies)
    wraps: dict[int, object] = {}
    site, sphere, cylinder = (int(mujoco.mjtWrap.mjWRAP_SITE), int(mujoco.mjtWrap.mjWRAP_SPHERE),
                              int(mujoco.mjtWrap.mjWRAP_CYLINDER))
    for a in muscle_ids(m):
        t = int(m.actuator_trnid[a, 0])
        elems = [(int(m.wrap_type[w]), int(m.wrap_objid[w]), int(m.wrap_prm[w]))
                 for w in range(m.tendon_adr[t], m.tendon_adr[t] + m.tendon_num[t])]
        if any(k not in (site, sphere, cylinder) for k, _, _ in elems):
            continue
        if any((m.site_bodyid[o] if k == site else m.geom_bodyid[o]) not in keep
               for k, o, _ in elems):
            continue
        lr, r = m.actuator_lengthrange[a], m.actuator_gainprm[a, :2]
        L0 = (lr[1] - lr[0]) / (r[1] - r[0])
        LT = lr[0] - r[0] * L0
        name = m.actuator(a).name
        mus = osim.Millard2012EquilibriumMuscle(name, float(abs(m.actuator_gainprm[a, 2])),
                                                float(L0), float(max(LT, 1e-3)), 0.0)
        n_points = 0
        pending = []
        for k, o, prm in elems:
            if k == site:
                b = int(m.site_bodyid[o])
                mus.addNewPathPoint(f"{name}-P{n_points + 1}", ob[b], osim.Vec3(*m.site_pos[o]))
                n_points += 1
                continue
            if o not in wraps:
                wraps[o] = _wrap_object(osim, m, o, ob,
                                        "sphere" if k == sphere else "cylinder")
            pending.append((o, n_points, prm))  # wraps between point n_points and the next
        gp = mus.updGeometryPath()
        for o, before, _side in pending:
            gp.addPathWrap(wraps[o])
            pw = gp.updWrapSet().get(gp.getWrapSet().getSize() - 1)
            pw.set_range(0, int(before))
            pw.set_range(1, int(before + 1))
        model.addForce(mus)


def _wrap_object(osim, m, g: int, ob, kind: str):
    """An OpenSim wrap object of MuJoCo geom ``g`` on its body, of the kind MuJoCo wraps it
    as (``"sphere"``: radius ``size[0]``, MuJoCo's treatment of an ellipsoid too;
    ``"cylinder"``: radius and half-length)."""
    size = m.geom_size[g]
    if kind == "cylinder":
        w = osim.WrapCylinder()
        w.set_radius(float(size[0]))
        w.set_length(float(2 * size[1]))
    else:
        w = osim.WrapSphere()
        w.set_radius(float(size[0]))
    w.setName(m.geom(g).name or f"wrap{g}")
    w.set_quadrant("all")
    w.set_translation(osim.Vec3(*m.geom_pos[g]))
    w.set_xyz_body_rotation(osim.Vec3(*_xyz_body_fixed(_R(m.geom_quat[g]))))
    ob[int(m.geom_bodyid[g])].addWrapObject(w)
    return w


def osim_lengths(path, coordinates: list[dict[str, float]]) -> tuple[list[str], np.ndarray]:
    """Muscle lengths (S, M) in mm of the .osim at ``path`` at each coordinate set."""
    osim = _osim()
    model = osim.Model(str(path))
    state = model.initSystem()
    muscles = model.getMuscles()
    names = [muscles.get(i).getName() for i in range(muscles.getSize())]
    cs = model.getCoordinateSet()
    out = np.empty((len(coordinates), len(names)))
    for s, values in enumerate(coordinates):
        for k, v in values.items():
            if cs.contains(k):
                cs.get(k).setValue(state, float(v), False)
        model.realizePosition(state)
        out[s] = [muscles.get(i).getLength(state) * 1000.0 for i in range(len(names))]
    return names, out


def _coordinate_sets(m, path, poses: np.ndarray) -> list[dict[str, float]]:
    """The .osim's coordinate values at MuJoCo poses (S, nq): a coordinate named after a
    MuJoCo joint takes its qpos; a proxy ``<driver>_<body>`` its driver's."""
    osim = _osim()
    model = osim.Model(str(path))
    joints = {m.joint(j).name for j in range(m.njnt)}
    names_c = [model.getCoordinateSet().get(i).getName()
               for i in range(model.getCoordinateSet().getSize())]
    source = {}
    for c in names_c:
        base = c
        while base and base not in joints:
            base = base.rsplit("_", 1)[0] if "_" in base else ""
        source[c] = m.jnt_qposadr[m.joint(base).id]
    return [{c: float(q[a]) for c, a in source.items()} for q in poses]


def compare_lengths(m, path, poses: np.ndarray) -> dict:
    """MuJoCo actuator lengths vs the .osim's muscle lengths (mm) at the same ``poses``
    (S, nq; coupled joints set): per muscle the largest relative difference, and how many
    agree within 1 %. Proxy coordinates (``<driver>_<body>``) take their driver's value."""
    from .mjcf_model import actuator_lengths

    sets = _coordinate_sets(m, path, poses)
    names, lo = osim_lengths(path, sets)
    lm = actuator_lengths(m, poses)[:, [m.actuator(n).id for n in names]]
    rel = np.abs(lo - lm) / lm
    worst = rel.max(axis=0)
    return {"muscles": names, "max_relative": worst.tolist(),
            "within_1pct": int(np.sum(worst <= 0.01)), "n": len(names),
            "median_relative": float(np.median(rel))}


def compare_moment_arms(m, path, joints: list[str], n_angles: int = 7,
                        min_mm: float = 5.0) -> dict:
    """Moment arms (mm) of the .osim's muscles about ``joints`` (OpenSim's
    ``computeMomentArm``, over ``n_angles`` angles across each joint's range, the other
    coordinates at the reference pose, coupled ones with their drivers) against MuJoCo's
    (:func:`.analysis.moment_arms`): per joint the largest absolute difference and the
    median relative difference over the muscles whose moment arm reaches ``min_mm``."""
    from .analysis import moment_arms
    from .mjcf_model import apply_couplings, reference_qpos

    osim = _osim()
    model = osim.Model(str(path))
    state = model.initSystem()
    muscles = model.getMuscles()
    names = [muscles.get(i).getName() for i in range(muscles.getSize())]
    ids = [m.actuator(n).id for n in names]
    cs = model.getCoordinateSet()
    out = {}
    for joint in joints:
        angles = np.linspace(*m.jnt_range[m.joint(joint).id], n_angles + 2)[1:-1]
        q = np.tile(reference_qpos(m), (n_angles, 1))
        q[:, m.jnt_qposadr[m.joint(joint).id]] = angles
        sets = _coordinate_sets(m, path, apply_couplings(m, q))
        r_o = np.empty((n_angles, len(names)))
        for s, values in enumerate(sets):
            for k, v in values.items():
                cs.get(k).setValue(state, v, False)
            model.realizePosition(state)
            coord = cs.get(joint)
            r_o[s] = [muscles.get(i).computeMomentArm(state, coord) * 1000.0
                      for i in range(len(names))]
        r_m = moment_arms(m, [joint], angles)[:, 0][:, ids]
        big = np.abs(r_m).max(axis=0) >= min_mm
        d = np.abs(r_o - r_m)[:, big]
        rel = d / np.maximum(np.abs(r_m[:, big]), min_mm)
        out[joint] = {"muscles": [n for n, b in zip(names, big, strict=True) if b],
                      "max_abs_mm": float(d.max()) if d.size else 0.0,
                      "median_rel": float(np.median(rel)) if rel.size else 0.0}
    return out
