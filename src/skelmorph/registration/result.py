"""What a registration returns: :class:`RegistrationResult`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ..model import Template


@dataclass
class RegistrationResult:
    """What :func:`register` returns.

    Attributes
    ----------
    template : the subject-specific template (rest = registered positions, frames moved).
    source : the template registered: the input (unchanged), or its mirror when the target
        was the other side (``mirror``).
    bone_transforms : (B, 4, 4) each bone's optimal rigid (similarity for the initial
        alignment included) transform from the source's rest to the result.
    initial_transform : (4, 4) the initial whole-skeleton similarity transform (with the
        joint search start: the root bone's, the other bones posed from it).
    history : one dict per iteration: level, iteration, times (ms) of each step,
        mean displacement (mm), residual (mean template -> target distance, mm).
    pose : the last constrained-pose result (joint angles, shifts, validity).
    config : the configuration used.
    timings : seconds of each stage.
    verdict : how far the result can be trusted, without ground truth
        (:class:`skelmorph.verdict.Verdict`; None with custom correspondences).
    schedule : which schedule ran: ``"given"`` or the automatic choice and why.
    mirror : (4, 4) the reflection that made ``source`` from the input template when the
        start found the target mirrored (``[initial] mirror = "auto"``), else None.
    """

    template: Template
    source: Template
    bone_transforms: np.ndarray
    initial_transform: np.ndarray
    history: list[dict] = field(default_factory=list)
    pose: Any = None
    config: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    verdict: Any = None
    schedule: str = "given"
    mirror: np.ndarray | None = None

    @property
    def positions(self) -> np.ndarray:
        return self.template.rest

    @property
    def mirrored(self) -> bool:
        """Whether the template was registered mirrored (the target is the other side)."""
        return self.mirror is not None

    def map_points(self, points: np.ndarray, *, k: int = 8) -> np.ndarray:
        """Carry other points (landmarks, soft tissue; mm, in the input template's frame)
        through the fitted deformation (reflected first when ``mirrored``).

        Each point moves by the rigid transform of the bone of its nearest template
        vertex, plus the inverse-distance-weighted non-rigid residual
        ``x_i - T_b(i) xr_i`` of its ``k`` nearest template vertices.
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        if self.mirror is not None:
            pts = pts @ self.mirror[:3, :3].T + self.mirror[:3, 3]
        src = self.source.rest
        tree = cKDTree(src)
        k = min(k, len(src))
        d, idx = tree.query(pts, k=k)
        d, idx = d.reshape(len(pts), k), idx.reshape(len(pts), k)
        vb = self.source.vertex_bone
        T = self.bone_transforms
        rigid_v = np.einsum("nij,nj->ni", T[vb, :3, :3], src) + T[vb, :3, 3]
        residual = self.positions - rigid_v
        w = 1.0 / np.maximum(d, 1e-9) ** 2
        w /= w.sum(axis=1, keepdims=True)
        bone = vb[idx[:, 0]]
        moved = np.einsum("nij,nj->ni", T[bone, :3, :3], pts) + T[bone, :3, 3]
        return moved + np.einsum("nk,nkj->nj", w, residual[idx])

    def summary(self) -> dict:
        h = self.history
        return {
            "iterations": len(h),
            "levels": len({r["level"] for r in h}),
            "final_residual_mm": h[-1]["residual"] if h else None,
            "joints_valid": None if self.pose is None else bool(np.all(self.pose.valid)),
            "verdict": None if self.verdict is None else self.verdict.status,
            "schedule": self.schedule,
            "mirrored": self.mirrored,
            **self.timings,
        }
