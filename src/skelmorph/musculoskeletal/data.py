"""Plain data of a musculoskeletal model: what is attached to the bones (mm, world frame).

No algorithms. Everything is in **millimetres**, kilograms and seconds, in the model's world
frame at its **reference pose** (MuJoCo: ``qpos0`` with the coupled joints set by their
equality constraints). Elements are identified by their body and their index among that
body's elements of one kind, so nameless ones are kept too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Attachment", "BodyState", "Coupling", "Muscle", "MusculoskeletalModel", "Tendon"]


@dataclass
class BodyState:
    """A body (segment): its frame (4x4 mm world), its bones (template bone names), and its
    mass (kg), centre of mass (3,) mm and inertia (3, 3) kg mm^2 about it, in world axes."""

    name: str
    parent: str | None
    frame: np.ndarray
    bones: list[str] = field(default_factory=list)
    mass: float = 0.0
    com: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inertia: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))


@dataclass
class Attachment:
    """One element attached to a body: a site (path point, marker, wrap side site), a
    primitive geom (wrap object or contact: sphere, capsule, ellipsoid, cylinder, box) or a
    joint anchor. ``frame`` 4x4 mm world; ``size`` the geom's half-sizes / radii in mm along
    its frame axes as MuJoCo orders them (sphere: r; capsule/cylinder: r, half-length;
    ellipsoid/box: three)."""

    body: str
    kind: str  # "site", "geom" or "joint"
    index: int
    name: str
    frame: np.ndarray
    size: np.ndarray = field(default_factory=lambda: np.zeros(3))
    geom_type: str | None = None


@dataclass
class Coupling:
    """A joint coupled to another: ``q1 - q1_0 = sum_i c_i (q2 - q2_0)^i`` (i = 0..4); the
    coefficients are in mm (per rad^i) when ``q1`` is a slide, else rad."""

    name: str
    joint: str
    driver: str
    coefficients: np.ndarray
    translation: bool


@dataclass
class Tendon:
    """A spatial tendon: its path as ``("site", name)``, ``("geom", name, side site or "")``
    and ``("pulley", divisor)`` elements."""

    name: str
    path: list[tuple]


@dataclass
class Muscle:
    """A muscle actuator on a tendon: ``lengthrange`` (2,) mm is the actuator length that
    maps to the normalised fibre lengths ``operating`` (2,); ``force`` N (< 0: from scale)."""

    name: str
    tendon: str
    lengthrange: np.ndarray
    operating: np.ndarray
    force: float


@dataclass
class MusculoskeletalModel:
    """Bodies, attachments, couplings, tendons and muscles of one model (mm, world)."""

    bodies: dict[str, BodyState]
    attachments: list[Attachment]
    couplings: list[Coupling]
    tendons: list[Tendon]
    muscles: list[Muscle]
    reference_qpos: np.ndarray
    metadata: dict = field(default_factory=dict)

    def sites(self) -> dict[str, np.ndarray]:
        """Named sites -> world position (3,) mm."""
        return {a.name: a.frame[:3, 3] for a in self.attachments if a.kind == "site" and a.name}
