"""A template of the other side: the whole model reflected through a plane (mm).

A left limb's scan and a right limb's template (or the reverse) differ by a reflection,
which no rotation undoes. :func:`mirrored` reflects everything the template carries
through the plane through its centroid normal to ``normal`` (``p' = S (p - c) + c``,
``S = I - 2 n n^T``) and keeps it a valid, right-handed model:

* vertices (bones and surfaces) reflected, triangle winding reversed (outward normals
  stay outward);
* every frame ``T = [R | o]`` becomes ``[S R F_k | S (o - c) + c]``, where ``F_k``
  flips the frame's local axis ``k`` (the one most aligned with ``n``; both frames of a
  joint flip the same axis), so its rotation stays proper;
* a joint's relative rotation becomes ``F_k R_rel F_k``: its rotation vector keeps its
  component about axis ``k`` and negates the other two. Its limits follow: about ``k``
  unchanged, about the other axes the positive and negative maxima swap. The maximal
  shift (a length) is unchanged.

Bone, frame and joint names are kept (a right femur's template mirrored is still called
``femur_r``: the names are the template's, whose side the metadata records). The
normal is the model's lateral axis: OpenSim's ``z`` (y-up models), MuJoCo's ``y``
(z-up models), the scanner's ``x`` (left-right in RAS and LPS) for everything else
(:func:`lateral_axis`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .model import Frame, JointLimits, Surface, Template, up_vector

#: World lateral axis by the world's up axis (OpenSim y-up: z; MuJoCo z-up: y).
LATERAL_BY_UP = {1: np.array([0.0, 0.0, 1.0]), 2: np.array([0.0, 1.0, 0.0])}


def lateral_axis(template: Template) -> np.ndarray:
    """The world direction (3,) across the body's midline: z for y-up models (OpenSim),
    y for z-up models (MuJoCo), x otherwise (scanner frames: RAS/LPS x is left-right)."""
    up = up_vector(template)
    if up is not None and int(np.argmax(np.abs(up))) in LATERAL_BY_UP:
        return LATERAL_BY_UP[int(np.argmax(np.abs(up)))].copy()
    return np.array([1.0, 0.0, 0.0])


def reflection(normal: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The 4x4 reflection through the plane through ``point`` (mm) normal to ``normal``."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    S = np.eye(4)
    S[:3, :3] -= 2.0 * np.outer(n, n)
    S[:3, 3] = 2.0 * (n @ np.asarray(point, dtype=float)) * n
    return S


def mirrored(template: Template, normal: np.ndarray | None = None) -> Template:
    """``template`` reflected through the plane through its vertex centroid normal to
    ``normal`` (default :func:`lateral_axis`); see the module docstring."""
    n = lateral_axis(template) if normal is None else np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    S = reflection(n, template.rest.mean(axis=0))

    def points(p: np.ndarray) -> np.ndarray:
        return p @ S[:3, :3].T + S[:3, 3]

    flipped_axis = _flipped_axes(template, n)

    def frame(f: Frame) -> Frame:
        F = np.eye(4)
        F[flipped_axis[f.name], flipped_axis[f.name]] = -1.0
        return dataclasses.replace(f, matrix=S @ f.matrix @ F)

    joints = []
    for j in template.joints:
        k = flipped_axis[j.parent_frame]
        angles = j.limits.angles.copy()
        others = [a for a in range(3) if a != k]
        angles[others] = angles[others][:, ::-1]
        joints.append(dataclasses.replace(j, limits=JointLimits(angles, j.limits.shift),
                                          dofs=list(j.dofs)))
    metadata = dict(template.metadata)
    metadata["mirrored"] = not metadata.get("mirrored", False)  # twice: the original side
    return dataclasses.replace(
        template, rest=points(template.rest), current=points(template.current),
        faces=template.faces[:, ::-1].copy(),
        frames={name: frame(f) for name, f in template.frames.items()}, joints=joints,
        surfaces=[Surface(s.name, points(s.vertices), s.faces[:, ::-1].copy())
                  for s in template.surfaces],
        metadata=metadata)


def _flipped_axes(template: Template, normal: np.ndarray) -> dict[str, int]:
    """Per frame, the local axis to flip: the one most aligned with ``normal``, the
    parent frame's for both frames of a joint."""
    axis = {name: int(np.argmax(np.abs(f.rotation.T @ normal)))
            for name, f in template.frames.items()}
    for j in template.joints:
        axis[j.child_frame] = axis[j.parent_frame]
    return axis


__all__ = ["lateral_axis", "mirrored", "reflection"]
