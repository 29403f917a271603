"""What one level of the schedule is: the state it works on and the interface it implements.

A level (one ``[[levels]]`` table of the configuration) is a model of how the template may
move — the whole skeleton as one body, the articulated skeleton, its proportions under
the pose, clusters of vertices... The driver (:func:`skelmorph.registration.register`)
runs every level the same way::

    level.build(state)                       # once; False: the level does not apply
    repeat:  goals = x + correspondences(x)  # (regularised by a shape model if given)
             x = level.fit(state, goals, valid)
    level.finish(state)                      # plasticity xr <- xr + p (x - xr), frames follow
    constrained pose                          # when the level declares it (and schedule.pose)

A level kind is one subclass of :class:`Level`, registered in
:data:`skelmorph.registration.levels.LEVELS`; its class attributes declare its
configuration keys, whether the constrained pose follows it and whether a shape model
regularises its goals.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ..deform import apply_plasticity
from ..frames import with_positions
from ..model import Template


@dataclass
class RegistrationState:
    """What the levels read and change during a registration (lengths mm).

    Attributes
    ----------
    template : the input template (never changed).
    aligned : the template similarity-aligned by the start, at rest (proportions levels
        reshape this one).
    work : the current reference template: rest positions ``xr``, frames carried with it.
    x : (N, 3) current positions.
    xr : (N, 3) reference (rest) positions, updated by plasticity after each level.
    masses : (N,) vertex masses (area-weighted, of the aligned template).
    bone_scale_mm : the template's bone scale (``*_relative`` lengths are fractions of it).
    config : the configuration (:func:`skelmorph.registration.load_config`).
    searcher : builds (once) the joint search on the target surface; None without one.
    bone_target_parts : positions (N, 3) -> (B,) the connected part of the target surface
        holding most of each bone's closest target points
        (:meth:`~skelmorph.correspond.surface.SurfaceCorrespondences.bone_target_parts`);
        None without a target surface.
    pose_result : the last constrained pose (:class:`skelmorph.pose.PoseResult`).
    reseeded : the bones re-seeded after the levels (:mod:`.reseed`), named to the verdict.
    """

    template: Template
    aligned: Template
    work: Template
    x: np.ndarray
    xr: np.ndarray
    masses: np.ndarray
    bone_scale_mm: float
    config: dict
    searcher: Callable[[], Any] | None = None
    pose_result: Any = None
    bone_target_parts: Callable[[np.ndarray], np.ndarray] | None = None
    reseeded: tuple[str, ...] = ()

    @property
    def schedule(self) -> dict:
        """The configuration's ``[schedule]`` table."""
        return self.config["schedule"]

    @property
    def locality(self) -> float:
        """``schedule.frame_locality``: the width of the fit that carries the frames."""
        return float(self.schedule["frame_locality"])

    @property
    def pose_on(self) -> bool:
        """Whether the constrained pose (joint limits) is on (``schedule.pose``)."""
        return bool(self.schedule["pose"]) and bool(self.work.joints)

    def take_rest(self, rate: float) -> None:
        """Plasticity ``xr <- xr + rate (x - xr)``; the work template's frames follow."""
        self.xr = apply_plasticity(self.xr, self.x, rate)
        self.work = with_positions(self.work, self.xr, locality=self.locality)


class Level:
    """One level kind of the schedule (see the module docstring).

    Class attributes a kind declares:

    ``kind`` : its name in ``[[levels]]``.
    ``options`` : its own configuration keys and their defaults (a default's type is the
        key's type; ``None``: a required number).
    ``constrained_pose`` : the constrained pose (:func:`skelmorph.pose.constrain_positions`)
        follows the level when ``schedule.pose`` is on; a level may set ``pose`` itself.
    ``shape_model`` : a shape model given to ``register`` regularises its goals.
    ``needs_joints`` : skipped on templates without joints.
    ``timing_key`` : the history row's name of its fit time (ms).
    """

    kind: ClassVar[str] = ""
    options: ClassVar[dict[str, Any]] = {}
    constrained_pose: ClassVar[bool] = False
    shape_model: ClassVar[bool] = True
    needs_joints: ClassVar[bool] = False
    timing_key: ClassVar[str] = "deformation_ms"

    #: keys every level may set, with their types: kappa, blend and exclusive (the surface
    #: correspondences of this level; default ``[correspondences]``), max_iterations
    #: (default ``[schedule]``), pose (the constrained pose after it; default the kind's).
    COMMON: ClassVar[dict[str, type]] = {"kappa": float, "blend": float, "exclusive": bool,
                                         "max_iterations": int, "pose": bool}

    def __init__(self, spec: dict) -> None:
        self.spec = spec

    @classmethod
    def check(cls, spec: dict) -> None:
        """Raise a one-line :class:`TemplateError` for a bad value of one of its keys."""

    def pose_follows(self) -> bool:
        """Whether the constrained pose follows this level (its ``pose`` key, else the
        kind's declaration)."""
        return bool(self.spec.get("pose", self.constrained_pose))

    def iterations(self, state: RegistrationState) -> int:
        """At most this many iterations (its ``max_iterations``, else the schedule's)."""
        return int(self.spec.get("max_iterations", state.schedule["max_iterations"]))

    def plasticity(self, state: RegistrationState) -> float:
        """The plasticity rate at its end (``schedule.plasticity``)."""
        return float(state.schedule["plasticity"])

    def build(self, state: RegistrationState) -> bool:
        """Prepare the level on the current state; False when it does not apply."""
        return not (self.needs_joints and not state.work.joints)

    def fit(self, state: RegistrationState, goals: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """New positions (N, 3) mm: the level's model fitted to ``goals`` (N, 3), with
        ``valid`` (N,) the correspondences kept."""
        raise NotImplementedError

    def row(self) -> dict:
        """Extra entries of this iteration's history row."""
        return {}

    def finish(self, state: RegistrationState) -> None:
        """End of level: plasticity (:meth:`plasticity`), the frames follow the rest."""
        state.take_rest(self.plasticity(state))

