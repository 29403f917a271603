"""What a personalised model is judged by: moment arms, joint centres, and the linearly
scaled model (OpenSim Scale tool style) to compare it with."""

from __future__ import annotations

import numpy as np

from ..geometry.rigid import apply, kabsch
from ..model import Template
from .data import MusculoskeletalModel

__all__ = ["bone_scale_factors", "joint_centres", "linearly_scaled_positions", "moment_arms"]


def moment_arms(m, joints: list[str], angles: np.ndarray, step: float = 1e-4) -> np.ndarray:
    """Moment arms (A, J, nu) in mm: ``r = -dl/dq`` of every actuator at each angle (rad) of
    each joint in ``joints`` (the others at the reference pose; coupled joints follow their
    drivers), by central differences of step ``step`` rad. Sign: positive when the muscle's
    shortening turns the joint positively."""
    from .mjcf_model import actuator_lengths, apply_couplings, reference_qpos

    q0 = reference_qpos(m)
    out = np.empty((len(angles), len(joints), m.nu))
    for k, name in enumerate(joints):
        adr = m.jnt_qposadr[m.joint(name).id]
        q = np.tile(q0, (2 * len(angles), 1))
        q[0::2, adr] = np.asarray(angles) + step
        q[1::2, adr] = np.asarray(angles) - step
        L = actuator_lengths(m, apply_couplings(m, q))
        out[:, k] = -(L[0::2] - L[1::2]) / (2 * step)
    return out


def bone_scale_factors(template: Template, positions: np.ndarray,
                       model: MusculoskeletalModel) -> dict[str, float]:
    """Per body with bones, the Scale-tool factor: the subject's bone length over the
    template's, the length being the extent along the template bones' principal axis
    (RMS spread, after a rigid fit of the subject bones onto the template's)."""
    out = {}
    for name, bs in model.bodies.items():
        own = [b for b in bs.bones if b in template.bone_names]
        if not own:
            continue
        vid = np.concatenate([template.bone_vertices(b) for b in own])
        X, Y = template.rest[vid], apply(kabsch(positions[vid], template.rest[vid]),
                                         positions[vid])
        Xc, Yc = X - X.mean(axis=0), Y - Y.mean(axis=0)
        u = np.linalg.eigh(Xc.T @ Xc)[1][:, -1]
        out[name] = float(np.sqrt(np.mean((Yc @ u) ** 2) / np.mean((Xc @ u) ** 2)))
    return out


def linearly_scaled_positions(template: Template, model: MusculoskeletalModel,
                              factors: dict[str, float]) -> np.ndarray:
    """The template's vertices of a linearly scaled model (OpenSim Scale tool style): each
    body's bones scaled by its factor about the body's origin, each body's origin placed
    at its parent's scaled offset, ``o'_b = o'_p + s_p (o_b - o_p)`` (mm, template world)."""
    origin = {}
    for name, bs in model.bodies.items():  # parents first
        o = bs.frame[:3, 3]
        p = bs.parent
        if p in origin:
            origin[name] = origin[p] + factors.get(p, 1.0) * (o - model.bodies[p].frame[:3, 3])
        else:
            origin[name] = o.copy()
    Y = template.rest.copy()
    body_of = template.metadata["bone_body"]
    for b in template.bone_names:
        vid = template.bone_vertices(b)
        body = body_of[b]
        o = model.bodies[body].frame[:3, 3]
        Y[vid] = origin[body] + factors.get(body, 1.0) * (template.rest[vid] - o)
    return Y


def joint_centres(model: MusculoskeletalModel, joints: dict[str, str]) -> dict[str, np.ndarray]:
    """World anchors (3,) mm of the named MuJoCo joints: ``{label: joint name}``."""
    anchors = {a.name: a.frame[:3, 3] for a in model.attachments if a.kind == "joint"}
    return {label: anchors[j].copy() for label, j in joints.items()}
