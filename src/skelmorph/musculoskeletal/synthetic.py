"""A synthetic subject with a known truth for what is attached to the bones.

Every body's bones are scaled about their centroid by ``S_b = Q diag(s) Q^T`` (``s`` drawn in
``scale_range``, ``Q`` a random rotation), then the whole limb is warped by the smooth
field ``w(x) = x + a sin(K x + phi)`` (per axis ``i``: ``w_i = x_i + a sin(k_i . x + phi_i)``,
``|k_i| = 2 pi / wavelength``). A point attached to body ``b`` truly moves to
``w(c_b + S_b (x - c_b))``; a frame there follows the polar rotation of the Jacobian
``J = (I + a cos(K y + phi) K) S_b`` and its radii scale by ``|J e|``.

With ``slide_mm > 0`` each vertex is then slid along its bone's deformed surface by
``r - (r . n) n``, ``r ~ N(0, slide_mm^2 I)`` (``n`` the unit vertex normal there): the
surface stays about where the truth puts it (up to the mesh's facets), what changes is
which vertex lands where -- the freedom a real registration leaves its vertices along the
surface, which the truth of the attached points does not share.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.polar import polar_rotations
from ..model import Template
from .data import MusculoskeletalModel

__all__ = ["KnownDeformation", "carry_errors", "known_deformation", "osim_path_point_errors",
           "pivot_body_of"]


@dataclass
class KnownDeformation:
    """Per-body scalings ``(centre (3,), S (3, 3))`` and the warp ``(a mm, K (3, 3), phi (3,))``."""

    scalings: dict[str, tuple[np.ndarray, np.ndarray]]
    amplitude: float
    K: np.ndarray
    phase: np.ndarray

    def _scaled(self, body: str, points: np.ndarray) -> np.ndarray:
        c, S = self.scalings[body]
        return c + (np.asarray(points, dtype=float).reshape(-1, 3) - c) @ S.T

    def points(self, body: str, points: np.ndarray) -> np.ndarray:
        """Where points (n, 3) mm attached to ``body`` truly go."""
        y = self._scaled(body, points)
        return y + self.amplitude * np.sin(y @ self.K.T + self.phase)

    def jacobian(self, body: str, points: np.ndarray) -> np.ndarray:
        """The deformation's Jacobian (n, 3, 3) at points attached to ``body``."""
        y = self._scaled(body, points)
        c = self.amplitude * np.cos(y @ self.K.T + self.phase)  # (n, 3)
        return (np.eye(3) + c[:, :, None] * self.K[None]) @ self.scalings[body][1]

    def frames(self, body: str, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True frames (n, 4, 4) and axis stretches (n, 3) of frames attached to ``body``."""
        F = np.asarray(frames, dtype=float).reshape(-1, 4, 4)
        J = self.jacobian(body, F[:, :3, 3])
        out = F.copy()
        out[:, :3, 3] = self.points(body, F[:, :3, 3])
        out[:, :3, :3] = polar_rotations(J) @ F[:, :3, :3]
        return out, np.linalg.norm(J @ F[:, :3, :3], axis=1)


def known_deformation(template: Template, model: MusculoskeletalModel, seed: int = 0,
                      scale_range: tuple[float, float] = (0.9, 1.15),
                      amplitude_mm: float = 3.0, wavelength_mm: float = 400.0,
                      slide_mm: float = 0.0) -> tuple[np.ndarray, KnownDeformation]:
    """The template's vertices moved by a known deformation (module docstring), and the
    deformation. Bodies of ``model`` without template bones get the identity scaling.
    ``slide_mm``: rms (per axis, before the projection) of each vertex's slide along the
    deformed surface (module docstring; drawn after the deformation, from the same seed)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    scalings = {}
    body_of = template.metadata["bone_body"]
    for name in model.bodies:
        own = [template.bone_vertices(b) for b in template.bone_names if body_of[b] == name]
        if not own:
            scalings[name] = (np.zeros(3), np.eye(3))
            continue
        Q = Rotation.random(random_state=rng).as_matrix()
        s = rng.uniform(*scale_range, 3)
        scalings[name] = (template.rest[np.concatenate(own)].mean(axis=0), Q @ np.diag(s) @ Q.T)
    dirs = Rotation.random(random_state=rng).as_matrix()
    K = dirs * (2.0 * np.pi / wavelength_mm)
    deformation = KnownDeformation(scalings, float(amplitude_mm), K, rng.uniform(0, 2 * np.pi, 3))
    positions = template.rest.copy()
    for b in template.bone_names:
        vid = template.bone_vertices(b)
        positions[vid] = deformation.points(body_of[b], template.rest[vid])
    if slide_mm > 0:
        from ..geometry.mesh import vertex_normals

        for b in template.bone_names:
            vid = template.bone_vertices(b)
            n = vertex_normals(positions[vid], template.bone_mesh(b)[1])
            r = rng.normal(0.0, slide_mm, (len(vid), 3))
            positions[vid] += r - np.einsum("ij,ij->i", r, n)[:, None] * n
    return positions, deformation


def pivot_body_of(template: Template, model: MusculoskeletalModel, att) -> str:
    """Of a joint's body and its parent, the one that carries its pivot
    (:func:`.carry.pivot_body`, the carry's rule)."""
    from .carry import pivot_body

    candidates = {}
    for body in (att.body, model.bodies[att.body].parent):
        bones = [b for b in model.bodies[body].bones if b in template.bone_names] if body else []
        if bones:
            meshes = [template.bone_mesh(b) for b in bones]
            off = np.cumsum([0] + [len(v) for v, _ in meshes])
            candidates[body] = (np.concatenate([v for v, _ in meshes]),
                                [f + o for (_, f), o in zip(meshes, off[:-1], strict=True)])
    return pivot_body(candidates, att.frame[:3, 3])


def carry_errors(template: Template, model: MusculoskeletalModel,
                 carried: MusculoskeletalModel, truth: KnownDeformation,
                 near_mm: float = 10.0) -> dict[str, np.ndarray]:
    """What :func:`.carry.carry_model` carried against the known truth, on the bodies with
    bones: ``site_near`` / ``site_far`` (mm; sites nearer / farther than ``near_mm`` from
    their body's bones), ``geom_centre`` (mm), ``geom_axis_deg``, ``geom_radius_rel`` (the
    largest relative radius error), ``joint_anchor`` (mm; per-bone scaling pulls a joint's
    two bones apart, so a pivot's truth is that of the bone that carries it)."""
    from scipy.spatial import cKDTree

    from .carry import scaled_size

    err: dict[str, list[float]] = {k: [] for k in ("site_near", "site_far", "geom_centre",
                                                   "geom_axis_deg", "geom_radius_rel",
                                                   "joint_anchor")}
    for a0, a1 in zip(model.attachments, carried.attachments, strict=True):
        bones = [b for b in model.bodies[a0.body].bones if b in template.bone_names]
        if not bones:
            continue
        p0, p1 = a0.frame[:3, 3], a1.frame[:3, 3]
        if a0.kind == "geom":
            F, stretch = truth.frames(a0.body, a0.frame[None])
            err["geom_centre"].append(float(np.linalg.norm(F[0, :3, 3] - p1)))
            c = (np.trace(F[0, :3, :3].T @ a1.frame[:3, :3]) - 1.0) / 2.0
            err["geom_axis_deg"].append(float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))))
            true_size = scaled_size(a0.geom_type, a0.size, stretch[0])
            k = {"sphere": 1, "capsule": 2, "cylinder": 2}.get(a0.geom_type, 3)
            err["geom_radius_rel"].append(float(np.abs(a1.size[:k] / true_size[:k] - 1).max()))
        elif a0.kind == "joint":
            body = pivot_body_of(template, model, a0)
            err["joint_anchor"].append(float(np.linalg.norm(truth.points(body, p0)[0] - p1)))
        else:
            X = np.concatenate([template.rest[template.bone_vertices(b)] for b in bones])
            d = cKDTree(X).query(p0)[0]
            e = float(np.linalg.norm(truth.points(a0.body, p0)[0] - p1))
            err["site_near" if d < near_mm else "site_far"].append(e)
    return {k: np.asarray(v) for k, v in err.items()}


def osim_path_point_errors(template_path, subject_path, frames: tuple[np.ndarray, np.ndarray],
                           truth: KnownDeformation, body: str, points: dict[str, int],
                           coordinate: str, angles: np.ndarray) -> np.ndarray:
    """Distances (mm) between where OpenSim puts path points of the subject model and their
    truth, over a coordinate's ``angles`` (rad): each point ``points[muscle]`` (index in the
    muscle's PathPointSet; -1: the last) is read in ``body``'s frame in both models, the
    template's carried by ``truth`` as attached to ``body`` (a moving point riding on the
    femur at every knee angle), the subject's put in the truth's world by the subject
    body's frame. ``frames``: ``body``'s frames (4x4 mm) in the template's and the truth's
    world."""
    from .osim_template import load_opensim

    rows = []
    for path in (template_path, subject_path):
        _, m, s = load_opensim(path)
        c = m.getCoordinateSet().get(coordinate)
        b = m.getBodySet().get(body)
        out = []
        for q in angles:
            c.setValue(s, float(q))
            m.realizePosition(s)
            X = b.getTransformInGround(s)
            R = np.array([[X.R().get(i, j) for j in range(3)] for i in range(3)])
            o = 1000.0 * np.array(X.p().to_numpy())
            for name, k in points.items():
                pps = m.getMuscles().get(name).getGeometryPath().getPathPointSet()
                p = pps.get(k % pps.getSize()).getLocationInGround(s)
                out.append(R.T @ (1000.0 * np.array(p.to_numpy()) - o))
        rows.append(np.array(out))
    (F0, F1) = frames
    true = truth.points(body, rows[0] @ F0[:3, :3].T + F0[:3, 3])
    return np.linalg.norm(true - (rows[1] @ F1[:3, :3].T + F1[:3, 3]), axis=1)
