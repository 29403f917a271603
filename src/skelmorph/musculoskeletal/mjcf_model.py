"""MuJoCo musculoskeletal models: read what is attached to the bones, patch it for a subject.

The source model (an ``mujoco.MjSpec``) is kept whole and only its numbers are patched,
so every tendon, actuator, contact, sensor, keyframe-free default and class survives:

* read (:func:`read_mjcf_model`): the model compiled and posed at its **reference pose**
  :func:`reference_qpos` (``qpos0`` with every joint coupled by a joint equality set by
  its polynomial -- ``qpos0`` alone leaves MyoLeg's patella 5 cm inside the femur); per
  body its world frame, mass, centre of mass and inertia; per site, primitive geom (wrap
  objects, contacts) and joint its world frame (joints: anchor and body axes) and sizes,
  in mm; joint couplings; tendons' paths; muscle actuators' length ranges.
* patch (:func:`patch_mjcf`): each changed element written back in its (new) body frame:
  site ``pos``/``quat``, geom ``pos``/``quat``/``size`` (``fromto`` cleared), joint
  ``pos``, body ``pos``/``quat`` and explicit ``mass``/``ipos``/``iquat``/``inertia``
  (principal axes), coupling polynomials of translations, bone meshes as inline vertices
  in their geom frame.
  A body's ``pos``/``quat`` is the frame at ``qpos0``; the reference pose moves coupled
  bodies (the patella) by their joints' motion ``J`` (in the body frame, independent of
  ``pos``/``quat``), so the local frame written is ``L = P'^-1 B' J'^-1`` with ``J'``
  measured on the patched joints (one extra compile).
* muscles (:func:`refit_muscles`): each muscle's ``lengthrange`` re-derived by the method
  of Modenese et al. 2016 (:mod:`.params`) over sampled joint ranges of motion.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from ..model import TemplateError
from .data import Attachment, BodyState, Coupling, Muscle, MusculoskeletalModel, Tendon
from .params import fit_fibre_and_slack, mujoco_normalised_length

__all__ = ["GEOM_KINDS", "actuator_lengths", "apply_couplings", "check_mjcf", "compile_spec",
           "muscle_ids", "patch_mjcf", "read_mjcf_model", "reference_qpos", "refit_muscles",
           "sample_poses", "save_spec"]

#: MuJoCo primitive geom types carried as wrap objects / contact geometry.
GEOM_KINDS = {2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box"}
MM = 1000.0  # MuJoCo models are in metres
#: Largest RMS residual (normalised fibre length) of a muscle's Modenese fit that is kept.
MAX_FIT_RMS = 0.1


def _mujoco():
    import mujoco

    return mujoco


def compile_spec(spec):
    """Compile an ``MjSpec`` (MuJoCo's warnings silenced); one-line error if it fails."""
    mujoco = _mujoco()
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: None)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return spec.compile()
    except ValueError as exc:
        raise TemplateError(f"MuJoCo cannot compile the model: {' '.join(str(exc).split())}"
                            ) from None
    finally:
        mujoco.set_mju_user_warning(previous)


def _couplings(m) -> list[tuple[int, int, int, np.ndarray]]:
    """Active joint equalities ``(eq id, joint, driver joint or -1, coefficients (5,))``."""
    mujoco = _mujoco()
    out = []
    for e in range(m.neq):
        if m.eq_type[e] != int(mujoco.mjtEq.mjEQ_JOINT) or not m.eq_active0[e]:
            continue
        out.append((e, int(m.eq_obj1id[e]), int(m.eq_obj2id[e]),
                    np.array(m.eq_data[e][:5], dtype=float)))
    return out


def apply_couplings(m, qpos: np.ndarray) -> np.ndarray:
    """``qpos`` (S, nq) with each coupled joint set from its driver:
    ``q1 = q1_0 + sum_i c_i (q2 - q2_0)^i`` (MuJoCo's joint equality)."""
    q = np.array(qpos, dtype=float, copy=True)
    for _, j1, j2, c in _couplings(m):
        a1 = m.jnt_qposadr[j1]
        x = 0.0 if j2 < 0 else q[:, m.jnt_qposadr[j2]] - m.qpos0[m.jnt_qposadr[j2]]
        q[:, a1] = m.qpos0[a1] + c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * c[4])))
    return q


def reference_qpos(m) -> np.ndarray:
    """``qpos0`` with the coupled joints set by their equality polynomials (nq,)."""
    return apply_couplings(m, np.asarray(m.qpos0, dtype=float)[None])[0]


def _posed(m, qpos: np.ndarray):
    mujoco = _mujoco()
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    return d


def _frame(xmat, xpos) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(xmat, dtype=float).reshape(3, 3)
    T[:3, 3] = np.asarray(xpos, dtype=float) * MM
    return T


def _quat_to_R(q) -> np.ndarray:
    mujoco = _mujoco()
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=float))
    return R.reshape(3, 3)


def _R_to_quat(R) -> np.ndarray:
    mujoco = _mujoco()
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    return q


def _set_quat(elem, quat: np.ndarray) -> None:
    """Set an element's orientation as a quaternion (an ``euler`` / ``axisangle`` given in the
    source would otherwise win over ``quat``: MyoLeg's pelvis has one)."""
    elem.quat = quat
    elem.alt.type = _mujoco().mjtOrientation.mjORIENTATION_QUAT


def read_mjcf_model(spec, bone_body: dict[str, str] | None = None) -> MusculoskeletalModel:
    """What is attached to the bones of an MJCF model (see the module docstring), in mm at
    the reference pose. ``bone_body`` (template bone -> body) fills ``BodyState.bones``."""
    mujoco = _mujoco()
    m = compile_spec(spec)
    q = reference_qpos(m)
    d = _posed(m, q)
    bones_of: dict[str, list[str]] = {}
    for bone, body in (bone_body or {}).items():
        bones_of.setdefault(body, []).append(bone)
    bodies: dict[str, BodyState] = {}
    for b in range(1, m.nbody):
        name = m.body(b).name
        R = d.ximat[b].reshape(3, 3)
        inertia = R @ np.diag(m.body_inertia[b]) @ R.T * MM**2
        parent = int(m.body_parentid[b])
        bodies[name] = BodyState(name, m.body(parent).name if parent > 0 else None,
                                 _frame(d.xmat[b], d.xpos[b]), bones_of.get(name, []),
                                 float(m.body_mass[b]), d.xipos[b] * MM, inertia)
    attachments: list[Attachment] = []
    for b in range(1, m.nbody):
        body = m.body(b).name
        for i, s in enumerate(np.flatnonzero(m.site_bodyid == b)):
            attachments.append(Attachment(body, "site", i, m.site(s).name,
                                          _frame(d.site_xmat[s], d.site_xpos[s]),
                                          m.site_size[s] * MM))
        for i, g in enumerate(range(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b])):
            kind = GEOM_KINDS.get(int(m.geom_type[g]))
            if kind is not None:
                attachments.append(Attachment(body, "geom", i, m.geom(g).name,
                                              _frame(d.geom_xmat[g], d.geom_xpos[g]),
                                              m.geom_size[g] * MM, kind))
        for i, j in enumerate(range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])):
            T = _frame(d.xmat[b], d.xanchor[j])  # the anchor, with the body's axes
            attachments.append(Attachment(body, "joint", i, m.joint(j).name, T))
    couplings = [Coupling(m.equality(e).name, m.joint(j1).name,
                          m.joint(j2).name if j2 >= 0 else "",
                          c * (MM if m.jnt_type[j1] == int(mujoco.mjtJoint.mjJNT_SLIDE) else 1.0),
                          bool(m.jnt_type[j1] == int(mujoco.mjtJoint.mjJNT_SLIDE)))
                 for e, j1, j2, c in _couplings(m)]
    tendons = []
    for t in range(m.ntendon):
        path = []
        for w in range(m.tendon_adr[t], m.tendon_adr[t] + m.tendon_num[t]):
            kind, obj = int(m.wrap_type[w]), int(m.wrap_objid[w])
            if kind == int(mujoco.mjtWrap.mjWRAP_SITE):
                path.append(("site", m.site(obj).name))
            elif kind in (int(mujoco.mjtWrap.mjWRAP_SPHERE), int(mujoco.mjtWrap.mjWRAP_CYLINDER)):
                side = int(m.wrap_prm[w])
                path.append(("geom", m.geom(obj).name, m.site(side).name if side >= 0 else ""))
            elif kind == int(mujoco.mjtWrap.mjWRAP_PULLEY):
                path.append(("pulley", float(m.wrap_prm[w])))
        tendons.append(Tendon(m.tendon(t).name, path))
    muscles = [Muscle(m.actuator(a).name, m.tendon(int(m.actuator_trnid[a, 0])).name,
                      m.actuator_lengthrange[a] * MM, m.actuator_gainprm[a, :2].copy(),
                      float(m.actuator_gainprm[a, 2]))
               for a in muscle_ids(m)]
    return MusculoskeletalModel(bodies, attachments, couplings, tendons, muscles, q,
                                {"source_format": "mjcf", "length_scale": MM})


def muscle_ids(m) -> list[int]:
    """Actuator ids of the muscles (muscle gain on a tendon)."""
    mujoco = _mujoco()
    return [a for a in range(m.nu) if m.actuator_gaintype[a] == int(mujoco.mjtGain.mjGAIN_MUSCLE)
            and m.actuator_trntype[a] == int(mujoco.mjtTrn.mjTRN_TENDON)]


def _changed(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    return bool(np.abs(np.asarray(a) - np.asarray(b)).max() > tol)


def patch_mjcf(spec, template: MusculoskeletalModel, subject: MusculoskeletalModel,
               meshes: dict[str, tuple[str, np.ndarray]] | None = None):
    """A copy of ``spec`` with every element of ``subject`` that differs from ``template``
    (the same model read by :func:`read_mjcf_model`, carried) written back, and the bone
    ``meshes`` (mesh name -> (body, world vertices (n, 3) mm)) replaced. Muscles: see
    :func:`refit_muscles`."""
    out = spec.copy()
    old_att = {(a.body, a.kind, a.index): a for a in template.attachments}
    frames = {n: b.frame for n, b in subject.bodies.items()}

    def local(body: str, T: np.ndarray) -> np.ndarray:
        return np.linalg.solve(frames[body], T)

    def spec_body(name: str):
        sb = out.body(name)
        if sb is None:
            raise TemplateError(f"the model has no body {name!r}")
        return sb

    for a in subject.attachments:
        old = old_att[(a.body, a.kind, a.index)]
        if not (_changed(a.frame, old.frame) or _changed(a.size, old.size)
                or _changed(frames[a.body], template.bodies[a.body].frame)):
            continue
        sb = spec_body(a.body)
        elem = {"site": sb.sites, "geom": sb.geoms, "joint": sb.joints}[a.kind][a.index]
        if elem.name != a.name or getattr(elem, "frame", None) is not None:
            raise TemplateError(f"cannot patch {a.kind} {a.name!r} of body {a.body!r}: the "
                                "model's elements differ from the ones read")
        L = local(a.body, a.frame)
        elem.pos = L[:3, 3] / MM
        if a.kind == "joint":
            continue
        _set_quat(elem, _R_to_quat(L[:3, :3]))
        if a.kind == "geom":
            elem.fromto = np.array([np.nan, 0, 0, 0, 0, 0])
            size = np.zeros(3)
            size[:len(a.size)] = a.size[:3] / MM
            elem.size = size
    for bs in subject.bodies.values():
        old = template.bodies[bs.name]
        if not (_changed(bs.mass, old.mass) or _changed(bs.com, old.com)
                or _changed(bs.inertia, old.inertia) or _changed(bs.frame, old.frame)):
            continue
        sb = spec_body(bs.name)
        R = bs.frame[:3, :3]
        sb.mass = bs.mass
        sb.ipos = R.T @ (bs.com - bs.frame[:3, 3]) / MM
        I = R.T @ bs.inertia @ R / MM**2
        evals, evecs = np.linalg.eigh(0.5 * (I + I.T))  # principal axes, right-handed
        if np.linalg.det(evecs) < 0:
            evecs[:, 2] *= -1.0
        sb.inertia = evals
        sb.iquat = _R_to_quat(evecs)
        sb.ialt.type = _mujoco().mjtOrientation.mjORIENTATION_QUAT
        sb.explicitinertial = True
    by_name = {c.name: c for c in template.couplings}
    for c in subject.couplings:
        if _changed(c.coefficients, by_name[c.name].coefficients):
            eq = out.equality(c.name)
            data = np.array(eq.data, dtype=float)
            data[:5] = c.coefficients / (MM if c.translation else 1.0)
            eq.data = data
    compiled = compile_spec(spec) if meshes else None
    for mesh_name, (body, world) in (meshes or {}).items():
        _patch_mesh(out, compiled, spec_body(body), mesh_name, frames[body], world)
    _patch_body_frames(out, template, subject)
    return out


def _patch_mesh(spec, m, sb, mesh_name: str, body_frame: np.ndarray,
                world: np.ndarray) -> None:
    """Replace a bone mesh's vertices (world mm, the compiled mesh's vertex and face order)
    by inline vertices in its geom's frame; the faces are the compiled mesh's (``m``)."""
    geom = next((g for g in sb.geoms if g.meshname == mesh_name), None)
    mesh = next((x for x in spec.meshes if x.name == mesh_name), None)
    if geom is None or mesh is None:
        raise TemplateError(f"body {sb.name!r} has no mesh geom {mesh_name!r}")
    mid = m.mesh(mesh_name).id
    fa, nf = m.mesh_faceadr[mid], m.mesh_facenum[mid]
    faces = np.asarray(m.mesh_face[fa:fa + nf], dtype=np.int64)
    G = np.eye(4)
    G[:3, :3] = _quat_to_R(geom.quat)
    G[:3, 3] = np.asarray(geom.pos) * MM
    W = body_frame @ G
    v = (np.asarray(world, dtype=float) - W[:3, 3]) @ W[:3, :3] / MM
    mesh.file = ""
    mesh.scale = np.ones(3)
    mesh.refpos = np.zeros(3)
    mesh.refquat = np.array([1.0, 0, 0, 0])
    mesh.uservert = v.ravel().tolist()
    mesh.userface = faces.ravel().tolist()


def _patch_body_frames(spec, template: MusculoskeletalModel,
                       subject: MusculoskeletalModel) -> None:
    """Body ``pos``/``quat`` so that each changed body sits at its new frame at the reference
    pose: ``L = P'^-1 B' J^-1`` with ``J`` the body's joint motion at the reference pose,
    measured on the patched joints (see the module docstring)."""
    changed = [n for n, b in subject.bodies.items()
               if _changed(b.frame, template.bodies[n].frame)]
    if not changed:
        return
    m = compile_spec(spec)
    d = _posed(m, reference_qpos(m))
    for name in changed:  # parents first: the order MuJoCo numbers bodies in
        bs = subject.bodies[name]
        sb = spec.body(name)
        if getattr(sb, "frame", None) is not None:
            raise TemplateError(f"body {name!r} sits in a <frame>: not supported")
        b = m.body(name).id
        p = int(m.body_parentid[b])
        L0 = np.eye(4)
        L0[:3, :3] = _quat_to_R(m.body_quat[b])
        L0[:3, 3] = m.body_pos[b] * MM
        P_now = _frame(d.xmat[p], d.xpos[p])
        J = np.linalg.solve(P_now @ L0, _frame(d.xmat[b], d.xpos[b]))
        pname = m.body(p).name
        P_new = subject.bodies[pname].frame if pname in subject.bodies else P_now
        L = np.linalg.solve(P_new, bs.frame) @ np.linalg.inv(J)
        sb.pos = L[:3, 3] / MM
        _set_quat(sb, _R_to_quat(L[:3, :3]))


# ------------------------------------------------------------------------------ muscles
def sample_poses(m, n: int = 300, seed: int = 0) -> np.ndarray:
    """``n`` poses (n, nq): every limited hinge or slide that no joint equality drives drawn
    uniformly in its range (the reference pose first), coupled joints from their drivers,
    other joints at ``qpos0``."""
    mujoco = _mujoco()
    rng = np.random.default_rng(seed)
    q = np.tile(reference_qpos(m), (n, 1))
    driven = {j1 for _, j1, _, _ in _couplings(m)}
    moving = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    for j in range(m.njnt):
        if j in driven or not m.jnt_limited[j] or int(m.jnt_type[j]) not in moving:
            continue
        lo, hi = m.jnt_range[j]
        q[1:, m.jnt_qposadr[j]] = rng.uniform(lo, hi, n - 1)
    return apply_couplings(m, q)


def actuator_lengths(m, qpos: np.ndarray) -> np.ndarray:
    """Actuator (muscle-tendon) lengths (S, nu) in mm at each pose ``qpos`` (S, nq)."""
    mujoco = _mujoco()
    d = mujoco.MjData(m)
    out = np.empty((len(qpos), m.nu))
    for s, q in enumerate(np.asarray(qpos, dtype=float)):  # one MuJoCo call per pose
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_tendon(m, d)
        mujoco.mj_transmission(m, d)
        out[s] = d.actuator_length
    return out * MM


def refit_muscles(spec_subject, m_template, poses: int = 300, seed: int = 0) -> dict:
    """Re-derive each muscle's ``lengthrange`` on the subject (in place on
    ``spec_subject``) so that its normalised fibre length over the sampled range of motion
    matches the template's (Modenese et al. 2016, :func:`.params.fit_fibre_and_slack`;
    MuJoCo: ``l = LT + L0 n``). The same independent joint values are used on both models
    (coupled joints from each model's own couplings). Returns per muscle name the template
    and subject ``L0``, ``LT`` (mm), mean lengths (mm) and the fit's RMS residual in ``n``.
    A muscle the fit cannot match (``L0'/L0`` outside (0.5, 2) or RMS residual >=
    :data:`MAX_FIT_RMS`: its subject path does not follow the template's, e.g. a wrap that
    jumps) is scaled linearly instead (``L0``, ``LT`` times the ratio of mean lengths) and
    flagged ``scaled_instead``."""
    m_subject = compile_spec(spec_subject)
    ids = muscle_ids(m_template)
    if [m_template.actuator(a).name for a in ids] != [m_subject.actuator(a).name
                                                      for a in muscle_ids(m_subject)]:
        raise TemplateError("the subject model's muscles differ from the template's")
    qT = sample_poses(m_template, poses, seed)
    qS = apply_couplings(m_subject, qT)  # the same independent joints, own couplings
    lT = actuator_lengths(m_template, qT)[:, ids]
    lS = actuator_lengths(m_subject, qS)[:, ids]
    lr = m_template.actuator_lengthrange[ids] * MM
    r = m_template.actuator_gainprm[ids, :2]
    n = mujoco_normalised_length(lT, lr, r)
    L0, LT = fit_fibre_and_slack(lS, n)
    L0_T = (lr[:, 1] - lr[:, 0]) / (r[:, 1] - r[:, 0])
    LT_T = lr[:, 0] - r[:, 0] * L0_T
    new_lr = LT[:, None] + L0[:, None] * r
    residual = np.sqrt(np.mean((mujoco_normalised_length(lS, new_lr, r) - n) ** 2, axis=0))
    # no fit (a path that jumps: a wrap lost, a muscle through a bone): linear scaling
    ratio = L0 / L0_T
    bad = ~((ratio > 0.5) & (ratio < 2.0) & (residual < MAX_FIT_RMS))
    scale = lS.mean(axis=0) / lT.mean(axis=0)
    L0 = np.where(bad, L0_T * scale, L0)
    LT = np.where(bad, LT_T * scale, LT)
    new_lr = LT[:, None] + L0[:, None] * r
    report = {}
    for k, a in enumerate(ids):
        name = m_template.actuator(a).name
        spec_subject.actuator(name).lengthrange = new_lr[k] / MM
        report[name] = {"L0_template_mm": float(L0_T[k]), "L0_subject_mm": float(L0[k]),
                        "LT_template_mm": float(lr[k, 0] - r[k, 0] * L0_T[k]),
                        "LT_subject_mm": float(LT[k]),
                        "length_template_mm": float(lT[:, k].mean()),
                        "length_subject_mm": float(lS[:, k].mean()),
                        "fit_rms_normalised": float(residual[k]),
                        "scaled_instead": bool(bad[k])}
    return report


# ------------------------------------------------------------------------------ checks
def check_mjcf(m, steps: int = 500, activation: float = 0.5) -> dict:
    """Load check in MuJoCo: from the reference pose, ``steps`` ``mj_step`` under the
    model's gravity with every muscle at ``activation``; reports whether the state stayed
    finite and the tendon lengths (mm) at the reference pose."""
    mujoco = _mujoco()
    d = mujoco.MjData(m)
    d.qpos[:] = reference_qpos(m)
    mujoco.mj_forward(m, d)
    tendon0 = d.ten_length * MM
    d.ctrl[:] = activation
    finite = True
    for _ in range(steps):
        mujoco.mj_step(m, d)
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            finite = False
            break
    return {"steps": steps, "finite": finite, "gravity": m.opt.gravity.tolist(),
            "activation": activation, "tendon_length_mm": tendon0,
            "tendon_min_mm": float(tendon0.min()) if len(tendon0) else None}


def save_spec(spec, path) -> Path:
    """Write an ``MjSpec`` as MJCF XML (``MjSpec.to_xml``; a nested unnamed default class,
    which myo-sim's composition leaves and MuJoCo's parser refuses, is given a name)."""
    from ..fsutil import atomic_file

    path = Path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # myo-sim's "empty prefix" notice
        xml = spec.to_xml()
    count = iter(range(1, 1 << 30))
    xml = re.sub(r"^( {3,})<default>$",
                 lambda mt: f'{mt.group(1)}<default class="skelmorph_unnamed_{next(count)}">',
                 xml, flags=re.M)
    with atomic_file(path) as staged:
        Path(staged).write_text(xml)
    return path
