"""Knee and ankle joint centres and axes from the subject's articular surfaces.

MyoLeg's (gait2392's) pivots carried with the registration keep the template's own joint
definitions (the ankle pivot inside the talus, the knee pivot in the femoral condyles).
The geometric definitions of the literature (GIBOC / STAPLE: Renault et al. 2018,
Modenese & Renault 2021, J Biomech) fit analytical shapes to the articular surfaces:

* **knee** (femur side): a cylinder fitted to the femoral condyles' tibial articular
  surface; centre on its axis midway between the condyles, hinge axis its axis;
* **ankle** (talus side): a cylinder fitted to the talar trochlea (the dome under the
  tibial plafond); centre on its axis at the middle of the trochlea.

The surfaces are the **subject's own** (the dense target mesh; the registered template
when none is given), found through the registration's vertex correspondence
(:func:`geometric_joints`): each target vertex takes the bone of the registered
template's nearest face. The condyles are found **on the subject's femur by its
geometry** (:func:`condyle_surface`): the template gives only its knee's kinematics (the
directions its tibia takes over flexion, :func:`tibia_directions`), not vertices, so a
coarse template (gait2392's, Rajagopal's) finds the same surface as a dense one. The
trochlea is where the subject's talus faces its tibia (normals towards the tibia -- the
tibia bone alone, not a fibula on the same body -- and along its long axis, on the
target component the tibial plafond faces, gap within :data:`GAP_FACTOR` x the median:
the plafond's cover; MyoLeg's 99-vertex talus is too coarse to carry it). No vertex
ids by hand; nothing is fitted to the expert frames. Fits (mm):

* sphere: algebraic ``|x|^2 = 2 c.x + k`` least squares, then the geometric residuals
  ``|x - c| - r`` by Levenberg-Marquardt (``scipy.optimize.least_squares``);
* cylinder: residuals ``|(x - p) x a| - r`` over axis ``a`` (two components about the
  initial axis), a point ``p`` on it (two coordinates in the plane normal to the initial
  axis) and ``r``; initial ``p, r`` a circle fit of the points projected along the initial
  axis (the template's hinge axis turned with the bone); refitted without the points
  beyond :data:`TRIM_K` x RMS (:func:`trimmed_cylinder`).

:func:`place_joints` writes the centres and axes into the subject's MJCF (joint ``pos`` and
``axis`` in the child body's frame); muscles are untouched (carried by the bones).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from ..geometry.mesh import vertex_normals
from ..model import Template, TemplateError
from .data import MusculoskeletalModel

__all__ = ["CONDYLE_DEPTH_MM", "CONDYLE_REACH_MM", "GAP_FACTOR", "JOINTS",
           "TROCHLEA_REACH_MM", "Cylinder", "GeometricJoint", "TemplateJoints", "bones_on",
           "condyle_surface", "convex_hull_depth", "fit_circle", "fit_cylinder", "fit_sphere",
           "flexion_angles", "geometric_joints", "geometric_placement", "orthonormal",
           "place_joints", "template_joints", "tibia_directions", "trimmed_cylinder"]

@dataclass
class Cylinder:
    """A fitted cylinder: ``point`` (3,) mm on its axis, unit ``axis`` (3,), ``radius`` mm,
    ``rms`` mm of the residuals ``|(x - p) x a| - r``."""

    point: np.ndarray
    axis: np.ndarray
    radius: float
    rms: float

    def nearest_on_axis(self, x: np.ndarray) -> np.ndarray:
        """The point of the axis nearest ``x`` (3,): ``p + ((x - p).a) a``."""
        return self.point + float((np.asarray(x) - self.point) @ self.axis) * self.axis


def orthonormal(axis: np.ndarray) -> np.ndarray:
    """Two unit vectors (2, 3) completing ``axis`` to an orthonormal basis."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    e = np.eye(3)[int(np.argmin(np.abs(a)))]
    u = np.cross(a, e)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(a, u)])


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares sphere ``(centre (3,) mm, radius mm, rms mm)`` of points (n >= 4, 3)."""
    X = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(X) < 4:
        raise TemplateError("a sphere fit needs at least 4 points")
    m = X.mean(axis=0)
    Z = X - m
    c0, r0 = _algebraic_sphere(Z)

    def res(p):
        return np.linalg.norm(Z - p[:3], axis=1) - p[3]

    p = least_squares(res, np.r_[c0, r0], method="lm").x
    return p[:3] + m, float(abs(p[3])), float(np.sqrt(np.mean(res(p) ** 2)))


def _algebraic_sphere(Z: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) sphere of points ``Z`` (n, d) in any dimension d: ``|z|^2 =
    2 c.z + (r^2 - |c|^2)`` solved by linear least squares; ``(centre (d,), radius)``."""
    sol = np.linalg.lstsq(np.c_[2.0 * Z, np.ones(len(Z))], (Z ** 2).sum(axis=1), rcond=None)[0]
    c = sol[:-1]
    return c, float(np.sqrt(max(sol[-1] + c @ c, 1e-12)))


def fit_circle(points2d: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) circle ``(centre (2,), radius)`` of points (n >= 3, 2)."""
    P = np.asarray(points2d, dtype=float).reshape(-1, 2)
    m = P.mean(axis=0)
    c, r = _algebraic_sphere(P - m)
    return c + m, r


def _axis_from_normals(normals: np.ndarray) -> np.ndarray:
    """The direction least seen by the normals: smallest eigenvector of ``N^T N``."""
    N = np.asarray(normals, dtype=float).reshape(-1, 3)
    return np.linalg.eigh(N.T @ N)[1][:, 0]


def fit_cylinder(points: np.ndarray, axis0: np.ndarray | None = None,
                 normals: np.ndarray | None = None) -> Cylinder:
    """Least-squares cylinder of points (n >= 5, 3) mm (module docstring), started from
    ``axis0`` or, without it, from the direction least seen by the points' ``normals``
    (n, 3): the smallest eigenvector of ``sum n n^T`` (a cylinder's normals are all
    perpendicular to its axis). The returned axis keeps the starting axis's sign."""
    X = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(X) < 5:
        raise TemplateError("a cylinder fit needs at least 5 points")
    if axis0 is None:
        if normals is None:
            raise TemplateError("a cylinder fit needs an initial axis or the normals")
        axis0 = _axis_from_normals(normals)
    a0 = np.asarray(axis0, dtype=float) / np.linalg.norm(axis0)
    m = X.mean(axis=0)
    Z = X - m
    B = orthonormal(a0)  # (2, 3): the plane normal to a0
    c2, r0 = fit_circle(Z @ B.T)

    def unpack(p):
        a = a0 + p[0] * B[0] + p[1] * B[1]
        a = a / np.linalg.norm(a)
        return a, p[2] * B[0] + p[3] * B[1], p[4]

    def res(p):
        a, q, r = unpack(p)
        return np.linalg.norm(np.cross(Z - q, a), axis=1) - r

    p = least_squares(res, np.r_[0.0, 0.0, c2, r0], method="lm").x
    a, q, r = unpack(p)
    if a @ a0 < 0:
        a = -a
    return Cylinder(q + m, a, float(abs(r)), float(np.sqrt(np.mean(res(p) ** 2))))


#: Snap a subject (target) vertex to the registered template's surface within this (mm),
#: with normals agreeing (cosine >= :data:`FACING_COS`), to know its bone.
SNAP_MM = 3.0
#: Normals "agree" / "face" within 60 deg (STAPLE's talus: trochlea normals within 60 deg
#: of the tibia's axis).
FACING_COS = 0.5
#: Knee, subject side: a femur vertex is on the condyles' articular surface only when it
#: lies within this depth (mm, on a femur of the template's size: scaled with the femur)
#: of the femur's convex hull (:func:`condyle_surface`; the intercondylar notch and the
#: popliteal surface lie deeper). Chosen looking at all four lower-limb subjects (1, 2,
#: 3 mm tried; 2 and 3 within 0.6 mm of each other).
CONDYLE_DEPTH_MM = 2.0
#: Knee, subject side: the condyles are looked for within this distance (mm, scaled with
#: the femur) of the knee pivot (first pass: the template's carried with the distal femur;
#: second: the first fit's centre); it keeps the femoral head, also on the hull, out.
CONDYLE_REACH_MM = 60.0
#: Ankle, subject side: a talus vertex facing the tibia is on the trochlea when its gap to
#: the tibia is at most this times the median gap of the facing vertices (the subject's own
#: joint space: ~3 mm on CT, ~5 mm on MRI). Chosen on LHDL_CT and ICL_MRI.
GAP_FACTOR = 1.5
#: Ankle, subject side: the trochlea is looked for within this distance (mm) of the
#: template's ankle pivot carried rigidly with the tibia's vertices within this distance
#: of it (the distal tibia registers reliably, a small talus not always; the whole tibia's
#: rigid fit put the pivot 20-24 mm off on JIA_MRI and TLEM2_CT). Chosen on LHDL_CT and
#: ICL_MRI.
TROCHLEA_REACH_MM = 40.0
#: A target component is all one bone when this share of its snapped vertices is.
COMPONENT_SHARE = 0.9
#: Robust refit: points beyond TRIM_K x the RMS residual dropped, TRIM_PASSES times.
TRIM_K = 2.5
TRIM_PASSES = 3
#: joint label -> (body whose surface is fitted, the neighbouring body, the joint moved)
JOINTS = {"knee": ("femur_r", "tibia_r", "knee_angle_r"),
          "ankle": ("talus_r", "tibia_r", "ankle_angle_r")}


@dataclass
class GeometricJoint:
    """A joint re-derived from its articular surface: centre (3,) mm, unit axis (3,), the
    cylinder fit and the surface's points (k, 3) mm."""

    centre: np.ndarray
    axis: np.ndarray
    fit: Cylinder
    points: np.ndarray


@dataclass
class TemplateJoints:
    """What the template tells once (mm, world, reference pose): per label of
    :data:`JOINTS` the bones of the fitted and the neighbouring body, the joint's anchor and
    hinge axis; ``tibia`` (S, 3): the unit directions its tibia's long axis takes, seen
    from the femur at its reference pose, as the knee flexes from extension to full flexion
    (:func:`flexion_angles`)
    (:func:`tibia_directions`)."""

    bones: dict[str, tuple[list[str], list[str]]]
    anchors: dict[str, np.ndarray]
    axes: dict[str, np.ndarray]
    tibia: np.ndarray


def bones_on(template: Template, body: str) -> list[str]:
    """The template's bones on ``body``, in its bone order."""
    return [b for b in template.bone_names if template.metadata["bone_body"].get(b) == body]


def template_joints(template: Template, m, model: MusculoskeletalModel,
                    angles: int = 13) -> TemplateJoints | None:
    """:class:`TemplateJoints` of a template and its compiled MuJoCo model ``m`` (the
    knee's flexion sampled at ``angles`` values from extension to full flexion,
    :func:`flexion_angles`); None when the template
    lacks a knee or ankle of :data:`JOINTS` (or their bones)."""
    import mujoco

    from .mjcf_model import reference_qpos

    anchors = {a.name: a.frame[:3, 3] for a in model.attachments if a.kind == "joint"}
    bones, out_anchor, axes = {}, {}, {}
    d = mujoco.MjData(m)
    d.qpos[:] = reference_qpos(m)
    mujoco.mj_kinematics(m, d)
    for label, (body, other, joint) in JOINTS.items():
        own, nb = bones_on(template, body), bones_on(template, other)
        if not own or not nb or joint not in anchors or mujoco.mj_name2id(
                m, mujoco.mjtObj.mjOBJ_JOINT, joint) < 0:
            return None
        bones[label] = (own, nb)
        out_anchor[label] = anchors[joint].copy()
        axes[label] = np.array(d.xaxis[m.joint(joint).id])
    fem, tib = bones["knee"][0][0], bones["knee"][1][0]
    k = m.joint(JOINTS["knee"][2]).id
    q0 = reference_qpos(m)[m.jnt_qposadr[k]]
    W = _mujoco_frames(m, template, fem, tib, JOINTS["knee"][2],
                       flexion_angles(*m.jnt_range[k], q0, angles))
    return TemplateJoints(bones, out_anchor, axes,
                          tibia_directions(W, out_anchor["ankle"] - out_anchor["knee"]))


def flexion_angles(lo: float, hi: float, q0: float, n: int) -> np.ndarray:
    """``n`` knee angles (rad) from the reference pose's ``q0`` (full extension: a model's
    zero, clipped into its range ``[lo, hi]``) to the end of the range farther from it (full
    flexion), whatever the model's flexion sign. The tibia bears on the femoral condyles
    from extension into flexion; a range's few degrees past the reference on the other side
    (gait2392's 10 deg of hyperextension, -120..+10 deg) are a kinematic allowance that
    would add the anterior-distal condyles (the extension facet's flatter arc) to the
    surface the knee's cylinder is fitted to (:func:`condyle_surface`)."""
    q0 = float(np.clip(q0, lo, hi))
    end = lo if abs(lo - q0) >= abs(hi - q0) else hi
    return np.linspace(q0, end, n)


def tibia_directions(W: np.ndarray, down: np.ndarray) -> np.ndarray:
    """Unit directions (S, 3) of the tibia's long axis ``down`` (3,) (knee to ankle, world,
    reference pose) seen from the femur held at its reference pose, at each of the poses
    ``W`` (S + 1, 2, 4, 4): the world transforms (mm) of the femur's and the tibia's bodies,
    ``W[0]`` at the reference pose, ``W[1:]`` over the knee's flexion:
    ``R_f(0) R_f(q)^-1 R_t(q) R_t(0)^-1 down`` (the template's own kinematics, whatever its
    flexion sign or range)."""
    W = np.asarray(W, dtype=float)
    M = W[0, 0, :3, :3] @ np.linalg.inv(W[1:, 0, :3, :3]) @ W[1:, 1, :3, :3] @ np.linalg.inv(
        W[0, 1, :3, :3])
    d = M @ (np.asarray(down, dtype=float) / np.linalg.norm(down))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def convex_hull_depth(points: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Depth (mm, >= 0 up to rounding) of each ``query`` point (k, 3) inside the convex hull
    of ``points`` (n, 3): ``-max_f (n_f . x + d_f)`` over the hull's facet planes (outward
    unit normals ``n_f``); 0 on the hull."""
    from scipy.spatial import ConvexHull

    E = ConvexHull(np.asarray(points, dtype=float)).equations
    Q = np.asarray(query, dtype=float).reshape(-1, 3)
    out = np.empty(len(Q))
    for i in range(0, len(Q), 2048):  # (chunk, facets) at a time
        out[i:i + 2048] = -(Q[i:i + 2048] @ E[:, :3].T + E[:, 3]).max(axis=1)
    return out


def _angles_about(v: np.ndarray, axis: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Signed angles (rad, in (-pi, pi]) about unit ``axis`` from ``ref`` (3,) to each of
    ``v`` (k, 3), both projected onto the plane normal to ``axis``."""
    B = orthonormal(axis)
    p, r = np.asarray(v, dtype=float) @ B.T, B @ np.asarray(ref, dtype=float)
    return np.angle((p[:, 0] + 1j * p[:, 1]) * (r[0] - 1j * r[1]))


def condyle_surface(V: np.ndarray, normals: np.ndarray, pivot: np.ndarray, axis: np.ndarray,
                    tibia: np.ndarray, scale: float = 1.0, passes: int = 2
                    ) -> GeometricJoint | None:
    """The knee from the femoral condyles found on the femur's own geometry (mm).

    V, normals : the subject's femur vertices (n, 3) and unit outward normals.
    pivot, axis : the template's knee pivot and hinge axis carried to the subject (a start).
    tibia : the tibia's directions over the knee's flexion, in the same frame
        (:func:`tibia_directions` turned with the femur).
    scale : the femur's size over the template's (scales the thresholds in mm).

    The tibial plateau is nearly a plane normal to the tibia's long axis ``d(q)``; as the
    knee flexes it rolls around the condyles, so the articular surface is where the distal
    femur meets its **supporting planes** in the directions ``d(q)``: vertices (1) within
    :data:`CONDYLE_DEPTH_MM` of the femur's convex hull (:func:`convex_hull_depth`; the
    intercondylar notch and the popliteal surface lie inside it; two convex condyles side
    by side are both on it), (2) whose normal, turned about the hinge axis, lies in the
    sector of angles the directions ``d(q)`` sweep over the template's range (the distal
    condyles at extension to the posterior ones at full flexion; the patellar groove faces
    the other way), (3) within 60 deg of the plane normal to the axis (not the epicondyles'
    sides, :data:`FACING_COS`) and (4) within :data:`CONDYLE_REACH_MM` of the pivot (not the
    femoral head). A trimmed cylinder (:func:`_centred`) through them gives the axis and the
    centre midway between the condyles; ``passes`` - 1 more selections start from the
    previous fit's centre and axis (a carried pivot 10-15 mm off changes the selection
    little after one). Nothing depends on the template's mesh density. None with fewer than
    10 vertices."""
    V = np.asarray(V, dtype=float).reshape(-1, 3)
    nv = np.asarray(normals, dtype=float).reshape(-1, 3)
    depth = np.full(len(V), np.inf)  # computed where first needed
    g = None
    c, a = np.asarray(pivot, dtype=float), np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    for _ in range(passes):
        # angles from the range's first direction (a knee's range is under 180 deg)
        sweep = _angles_about(tibia, a, tibia[0])
        turn = _angles_about(nv, a, tibia[0])
        cand = ((np.abs(nv @ a) <= FACING_COS) & (turn >= sweep.min()) & (turn <= sweep.max())
                & (np.linalg.norm(V - c, axis=1) <= CONDYLE_REACH_MM * scale))
        todo = cand & ~np.isfinite(depth)
        if todo.any():
            depth[todo] = convex_hull_depth(V, V[todo])
        sel = cand & (depth <= CONDYLE_DEPTH_MM * scale)
        if sel.sum() < 10:
            return g
        g = _centred(V[sel], a)
        c, a = g.centre, g.axis
    return g


def _rigid(template: Template, positions: np.ndarray, bones: list[str],
           centre: np.ndarray | None = None, radius: float = np.inf) -> np.ndarray:
    """The rigid fit (4, 4) of ``bones`` from the template to ``positions``; with
    ``centre`` (template rest, mm), of their vertices within ``radius`` (mm) of it only
    (all of them when fewer than 10 are). Local: a long bone's fit as a whole misplaces
    its ends by half the difference in length (gait2392's ankle pivot, carried with the
    whole tibia: 20-24 mm off)."""
    from ..geometry.rigid import kabsch

    vid = np.concatenate([template.bone_vertices(b) for b in bones])
    if centre is not None:
        near = vid[np.linalg.norm(template.rest[vid] - centre, axis=1) <= radius]
        vid = near if len(near) >= 10 else vid
    return kabsch(template.rest[vid], positions[vid])


def _rotation(template: Template, positions: np.ndarray, bones: list[str]) -> np.ndarray:
    """Rotation (3, 3) of the rigid fit of ``bones`` from the template to ``positions``."""
    return _rigid(template, positions, bones)[:3, :3]


def trimmed_cylinder(points: np.ndarray, axis0: np.ndarray, passes: int = TRIM_PASSES,
                     k: float = TRIM_K) -> tuple[Cylinder, np.ndarray]:
    """:func:`fit_cylinder` refitted ``passes`` times without the points whose residual
    exceeds ``k`` x the previous fit's RMS (the rim of a surface that is not part of the
    cylinder); returns the fit and the kept points' mask."""
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    keep = np.ones(len(P), dtype=bool)
    cyl = fit_cylinder(P, axis0)
    for _ in range(passes):
        r = np.abs(np.linalg.norm(np.cross(P - cyl.point, cyl.axis), axis=1) - cyl.radius)
        new = r <= k * cyl.rms
        if new.sum() < 10 or np.array_equal(new, keep):
            break
        keep = new
        cyl = fit_cylinder(P[keep], cyl.axis)
    return cyl, keep


def _centred(points: np.ndarray, axis0: np.ndarray) -> GeometricJoint:
    """The trimmed cylinder of a surface, centred on its axis midway along the kept points'
    extent: ``p + a (min h + max h) / 2`` with ``h = (x - p).a`` (midway between the
    condyles, the middle of the trochlea)."""
    cyl, keep = trimmed_cylinder(points, axis0)
    h = (points[keep] - cyl.point) @ cyl.axis
    return GeometricJoint(cyl.point + 0.5 * (h.min() + h.max()) * cyl.axis, cyl.axis, cyl,
                          points[keep])


def _whole_components(bone: np.ndarray, faces: np.ndarray, n_bones: int) -> np.ndarray:
    """Per-vertex bone labels (-1: none) spread over each connected component of the
    target whose labelled vertices are at least :data:`COMPONENT_SHARE` one bone's (the
    target's bones are separate meshes; a locally loose fit leaves gaps in the snapping)."""
    from ..geometry.mesh import connected_components

    comp = connected_components(faces, len(bone))
    lab = bone >= 0
    counts = np.zeros((comp.max() + 1, n_bones))
    np.add.at(counts, (comp[lab], bone[lab]), 1.0)
    total = counts.sum(axis=1)
    best = counts.argmax(axis=1)
    whole = (total > 0) & (counts.max(axis=1) >= COMPONENT_SHARE * np.maximum(total, 1))
    out = bone.copy()
    spread = whole[comp]
    out[spread] = best[comp[spread]]
    return out


def geometric_joints(template: Template, tj: TemplateJoints, positions: np.ndarray,
                     target: tuple[np.ndarray, np.ndarray] | None = None
                     ) -> dict[str, GeometricJoint]:
    """The subject's knee and ankle from its articular surfaces (module docstring), mm.

    positions : the registered template's vertices (N, 3), in the frame of ``target``.
    target : the subject's bone surfaces ``(vertices, faces)`` (dense, merged); None: the
        registered template itself.

    Every target vertex is given the bone of the registered template's face nearest it
    (within :data:`SNAP_MM`, normals agreeing; without a target, each vertex its own), and
    a connected component of the target that is mostly one bone is all that bone.
    Knee: :func:`condyle_surface` on the femur's target vertices, started from the
    template's pivot carried rigidly with the distal femur (:func:`_rigid`, its vertices
    within :data:`CONDYLE_REACH_MM`) and its axis and tibia directions turned with the whole
    femur, the
    thresholds scaled by the femur's size (RMS spread of its registered vertices over the
    template's).
    Ankle: the target vertices off the tibia's body, within :data:`TROCHLEA_REACH_MM` of
    the template's ankle pivot carried rigidly with the distal tibia (:func:`_rigid`),
    facing the tibia bone (normal within 60 deg of the direction to its nearest point and
    of the tibia's long axis) on the connected component the plafond faces
    (:func:`_plafond_component`: the talus), gap at most :data:`GAP_FACTOR` x their
    median. Each surface gets a cylinder started from the template's
    hinge axis turned with the bone (signed like it)."""
    from ..geometry.closest import TriangleBVH
    from ..geometry.mesh import face_normals

    X = np.asarray(positions, dtype=float).reshape(-1, 3)
    V, F = (X, template.faces) if target is None else (np.asarray(target[0], dtype=float),
                                                       np.asarray(target[1]))
    faces = template.faces
    nv = vertex_normals(V, F)
    if target is None:  # the registered template itself: each vertex is its own
        bone = template.vertex_bone.copy()
    else:
        cp = TriangleBVH(X, faces).query(V, max_distance=SNAP_MM)
        ok = cp.face >= 0
        ok[ok] = (np.einsum("ij,ij->i", nv[ok], face_normals(X, faces)[cp.face[ok]])
                  >= FACING_COS)
        bone = np.full(len(V), -1)
        bone[ok] = template.vertex_bone[faces[cp.face[ok], 0]]
        bone = _whole_components(bone, F, len(template.bone_names))
    index = {b: i for i, b in enumerate(template.bone_names)}

    def on(bones: list[str]) -> np.ndarray:
        return np.isin(bone, [index[b] for b in bones])

    out = {}
    # knee: the condyles, on the femur's geometry, from the template's knee kinematics
    own, _ = tj.bones["knee"]
    fem = on(own)
    if fem.sum() >= 10:
        T = _rigid(template, X, own, tj.anchors["knee"], CONDYLE_REACH_MM)
        R = _rotation(template, X, own)
        vid = np.concatenate([template.bone_vertices(b) for b in own])
        size = float(np.sqrt(X[vid].var(axis=0).sum() / template.rest[vid].var(axis=0).sum()))
        g = condyle_surface(V[fem], nv[fem], T[:3, :3] @ tj.anchors["knee"] + T[:3, 3],
                            R @ tj.axes["knee"], tj.tibia @ R.T, size)
        if g is not None:
            out["knee"] = g
    # ankle: the trochlea, where the talus faces the tibial plafond: off the tibia, within
    # TROCHLEA_REACH_MM of the ankle pivot carried rigidly with the distal tibia, on the
    # target component the plafond faces (not by the talus's label: gait2392's 99-vertex
    # talus registered partly onto LHDL_CT's calcaneus; not the component nearest the
    # tibia: a fibula the template's tibia lacks, MyoLeg's on JIA_MRI)
    own, nb = tj.bones["ankle"]
    tibia = on(nb[:1])  # the body's first bone: gait2392's tibia_r body also has the fibula
    tf = F[tibia[F].all(axis=1)]
    if len(tf):
        from ..geometry.mesh import connected_components

        up = _rotation(template, X, nb) @ (tj.anchors["knee"] - tj.anchors["ankle"])
        up /= np.linalg.norm(up)
        T = _rigid(template, X, nb, tj.anchors["ankle"], TROCHLEA_REACH_MM)
        pivot = T[:3, :3] @ tj.anchors["ankle"] + T[:3, 3]
        cand = np.flatnonzero(~on(nb) & (np.linalg.norm(V - pivot, axis=1) <= TROCHLEA_REACH_MM))
        cand = cand[nv[cand] @ up >= FACING_COS]  # normals up, along the tibia's long axis
        c = TriangleBVH(V, tf).query(V[cand])
        to = (c.points - V[cand]) / np.maximum(c.distance, 1e-9)[:, None]
        facing = np.einsum("ij,ij->i", nv[cand], to) >= FACING_COS
        comp = connected_components(F, len(V))
        below = _plafond_component(V, F, tibia, ~on(nb), nv, comp, up, pivot)
        keep = facing & (comp[cand] == (-1 if below is None else below))
        if keep.sum() >= 10:
            gap = c.distance[keep]
            P = V[cand[keep][gap <= GAP_FACTOR * np.median(gap)]]
            a0 = _rotation(template, X, own) @ tj.axes["ankle"]
            if len(P) >= 10:
                out["ankle"] = _centred(P, a0)
    return out


def _plafond_component(V: np.ndarray, F: np.ndarray, tibia: np.ndarray, off: np.ndarray,
                       normals: np.ndarray, comp: np.ndarray, up: np.ndarray,
                       pivot: np.ndarray) -> int | None:
    """The connected component of the target ``(V, F)`` (mm; ``comp`` per vertex) that the
    tibial plafond faces: the tibia's vertices (mask ``tibia``) within
    :data:`TROCHLEA_REACH_MM` of ``pivot`` whose normals point down the tibia's long axis
    (``n.up <= -FACING_COS``) each vote for the component of the nearest surface off the
    leg's bones (mask ``off``) when it lies below them (``(y - x).up <= -FACING_COS
    |y - x|``); the most voted, None without a vote. A fibula beside the tibia (sideways)
    gets no vote; the talus under the plafond gets most; the calcaneus below the talus is
    farther."""
    from ..geometry.closest import TriangleBVH

    near = np.linalg.norm(V - pivot, axis=1) <= TROCHLEA_REACH_MM
    plafond = np.flatnonzero(tibia & near & (normals @ up <= -FACING_COS))
    faces = F[(off & near)[F].all(axis=1)]
    if not len(plafond) or not len(faces):
        return None
    c = TriangleBVH(V, faces).query(V[plafond])
    d = c.points - V[plafond]
    below = d @ up <= -FACING_COS * np.linalg.norm(d, axis=1)
    if not below.any():
        return None
    return int(np.bincount(comp[faces[c.face[below], 0]]).argmax())


def place_joints(spec, model: MusculoskeletalModel,
                 joints: dict[str, GeometricJoint]) -> MusculoskeletalModel:
    """Move each fitted joint (:data:`JOINTS`) of the subject ``spec`` (an ``MjSpec``
    already patched from ``model``, :func:`.mjcf_model.patch_mjcf`) to its geometric centre,
    with the hinges of its body that share its anchor (the knee's coupled rotations), and
    turn its hinge axis to the fitted one, signed like the carried axis (flexion keeps its
    sign). MJCF joint ``pos`` and ``axis`` are in the child body's frame (``model``'s body
    frames, mm). Muscles are untouched (carried by the bones). Returns a copy of ``model``
    with the new anchors."""
    import copy

    import mujoco

    from .mjcf_model import MM

    out = copy.deepcopy(model)
    for label, g in joints.items():
        name = JOINTS[label][2]
        primary = next(a for a in out.attachments if a.kind == "joint" and a.name == name)
        body = primary.body  # the child body (the tibia for the knee)
        F = out.bodies[body].frame
        anchor = primary.frame[:3, 3].copy()
        sb = spec.body(body)
        for a in out.attachments:
            elem = sb.joints[a.index] if a.kind == "joint" and a.body == body else None
            if (elem is None or elem.type != mujoco.mjtJoint.mjJNT_HINGE
                    or np.linalg.norm(a.frame[:3, 3] - anchor) > 1e-6):
                continue
            elem.pos = np.linalg.solve(F, np.r_[g.centre, 1.0])[:3] / MM
            a.frame[:3, 3] = g.centre
            if a is primary:
                carried = F[:3, :3] @ np.asarray(elem.axis, dtype=float)
                axis = g.axis if g.axis @ carried >= 0 else -g.axis
                elem.axis = F[:3, :3].T @ axis
    return out


def geometric_placement(template: Template, m, spec, model: MusculoskeletalModel,
                        subject: MusculoskeletalModel, positions: np.ndarray,
                        target: tuple[np.ndarray, np.ndarray] | None
                        ) -> tuple[MusculoskeletalModel, dict[str, GeometricJoint]]:
    """The subject's knee and ankle from its articular surfaces, written into ``spec``:
    :func:`template_joints` of the template (``m``: its compiled MuJoCo model, ``model``
    read from it), :func:`geometric_joints` on ``positions`` (registered template, mm, the
    template's world) and ``target`` (the subject's surfaces, same frame), then
    :func:`place_joints` on ``subject``. A joint whose surface cannot be found keeps its
    carried pivot (a warning says so)."""
    import warnings

    tj = template_joints(template, m, model)
    if tj is None:
        return subject, {}
    joints = geometric_joints(template, tj, positions, target)
    missing = sorted(set(JOINTS) - set(joints))
    if missing:
        warnings.warn(f"no articular surface found for the {', '.join(missing)}: its pivot "
                      "is carried", stacklevel=2)
    return place_joints(spec, subject, joints), joints


def _mujoco_frames(m, template: Template, bone: str, other: str, joint: str,
                   angles: np.ndarray) -> np.ndarray:
    """World transforms (S + 1, 2, 4, 4) mm of ``bone``'s and ``other``'s bodies in the MuJoCo
    model ``m`` at its reference pose, then with ``joint`` at each of ``angles`` (coupled
    joints follow)."""
    import mujoco

    from .mjcf_model import apply_couplings, reference_qpos

    body = template.metadata["bone_body"]
    bb, ob = m.body(body[bone]).id, m.body(body[other]).id
    scale = float(template.metadata.get("length_scale", 1000.0))
    q0 = reference_qpos(m)
    qs = np.repeat(q0[None], len(angles), axis=0)
    qs[:, m.jnt_qposadr[m.joint(joint).id]] = angles
    qs = apply_couplings(m, np.vstack([q0[None], qs]))
    d = mujoco.MjData(m)
    W = np.zeros((len(qs), 2, 4, 4))
    W[:, :, 3, 3] = 1.0
    for i, q in enumerate(qs):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        for k, b in enumerate((bb, ob)):
            W[i, k, :3, :3] = d.xmat[b].reshape(3, 3)
            W[i, k, :3, 3] = d.xpos[b] * scale
    return W
