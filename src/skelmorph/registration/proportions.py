"""Level ``proportions``: the subject's proportions under the current pose.

The level and its model (:class:`Proportions`): one affine of the template's rest shape,
fitted point-to-plane to the goals un-posed by the current pose (free rigid groups, or
the joints held together).
"""

from __future__ import annotations

import numpy as np

from ..frames import FRAME_LOCALITY, with_positions
from ..geometry.mesh import face_and_vertex_normals
from ..geometry.rigid import (
    affine_fit_to_planes,
    apply,
    apply_per_label,
    group_poses_and_affine,
    per_label_kabsch,
)
from ..limits import active_axes
from ..model import Template, TemplateError
from ..skeleton import central_root, forward_kinematics, joint_angles, rigid_groups
from .articulation import Articulation
from .level import Level, RegistrationState


class Proportions:
    """Level ``proportions``: the subject's proportions under the current pose (mm).

    ``x = T_b (A rest)``: one affine ``A`` of the similarity-aligned template's rest shape
    (``aligned``), posed per bone by ``T_b``. Each iteration un-poses the goals and normals
    with the current ``T_b`` and fits ``A`` point-to-plane
    (:func:`skelmorph.geometry.rigid.affine_fit_to_planes`: surfaces may slide along
    themselves), then refits the poses to the goals:

    * ``poses = "groups"``: each group of rigidly joined bones
      (:func:`skelmorph.skeleton.rigid_groups`) takes its own rigid fit (Kabsch); groups may
      drift apart at their joints, so a rough pose can still settle;
    * ``poses = "joints"``: the reshaped skeleton is posed by forward kinematics from the
      current joint rotations (the joints held together) and fitted by
      :class:`Articulation` rooted at the central rigid group
      (:func:`skelmorph.skeleton.central_root`); each rigid group stays one body (weld
      axes held at 0), moving axes are free (the pose step and the final frames keep
      the limits): a fused, curled finger cannot slide along itself into its
      metacarpal. Its frames are carried as everywhere else (local similarity fits,
      ``locality``; each joint's two frames together), so a subject that is exactly
      this model is a fixed point (``tests/test_register.py``).
    """

    def __init__(self, aligned: Template, x: np.ndarray, masses: np.ndarray,
                 poses: str = "groups", locality: float = FRAME_LOCALITY) -> None:
        self.aligned = aligned
        self.locality = locality
        self.masses = masses
        self.jointed = poses == "joints"
        self.bone_group = rigid_groups(aligned)
        self.label = self.bone_group[aligned.vertex_bone]
        self.n_groups = int(self.bone_group.max()) + 1
        P, A = group_poses_and_affine(aligned.rest, x, masses, self.label, self.n_groups)
        self.T = P[self.bone_group]  # (B, 4, 4): aligned rest shaped by A -> positions
        if self.jointed:
            self.artic = Articulation(self._shaped(A),
                                      root=central_root(aligned))
            # each rigid group one body (weld axes 0), moving axes free
            self.limits = np.repeat(np.where(active_axes(aligned), np.pi, 0.0)[:, :, None],
                                    2, axis=2)
            self.rotvecs = joint_angles(self.artic.template, self.T)[0]

    def _shaped(self, A: np.ndarray) -> Template:
        """The template reshaped by ``A``, its frames carried with each joint's two frames
        together (joints at rest), as frames are carried everywhere else."""
        return with_positions(self.aligned, apply(A, self.aligned.rest),
                              locality=self.locality, joints_together=True)

    def fit(self, x: np.ndarray, goals: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """One iteration; the new positions (N, 3)."""
        vb = self.aligned.vertex_bone
        R, t = self.T[vb, :3, :3], self.T[vb, :3, 3]
        normals = face_and_vertex_normals(x, self.aligned.faces)[1]
        A = affine_fit_to_planes(self.aligned.rest, np.einsum("nji,nj->ni", R, goals - t),
                                 np.einsum("nji,nj->ni", R, normals), weights)
        w = weights + 1e-9 * self.masses
        if self.jointed:
            # The new shape moves the joint centres, so the poses rebuilt from the joint
            # rotations may fit worse than the old shape refitted: keep whichever of the
            # two fits the goals better (point-to-plane, sum w ((x - g).n)^2, as A is).
            best = None
            for artic in (self.artic.reshaped(self._shaped(A)), self.artic):
                T = forward_kinematics(artic.template, self.rotvecs, root=artic.root,
                                            root_transform=self.T[artic.root])
                T = artic.fit(T, goals, w, limits=self.limits)
                new = apply_per_label(T, vb, artic.template.rest)
                energy = float(w @ np.einsum("ij,ij->i", new - goals, normals) ** 2)
                if best is None or energy < best[0]:
                    best = (energy, artic, T, new)
            _, self.artic, self.T, new = best
            self.rotvecs = joint_angles(self.artic.template, self.T)[0]
            return new
        shaped = apply(A, self.aligned.rest)
        P = per_label_kabsch(shaped, goals, w, self.label, self.n_groups)
        self.T = P[self.bone_group]
        return apply_per_label(P, self.label, shaped)


class ProportionsLevel(Level):
    """``kind = "proportions"``: one :class:`Proportions` iteration per iteration, from the
    similarity-aligned template's rest shape and the current positions; ``poses`` is
    ``"groups"`` (free rigid groups) or ``"joints"`` (joints held together)."""

    kind = "proportions"
    options = {"poses": "groups"}
    needs_joints = True

    @classmethod
    def check(cls, spec: dict) -> None:
        if spec.get("poses", "groups") not in ("groups", "joints"):
            raise TemplateError("a 'proportions' level's poses must be 'groups' or 'joints'")

    def build(self, state: RegistrationState) -> bool:
        if not super().build(state):
            return False
        self.model = Proportions(state.aligned, state.x, state.masses,
                                 self.spec.get("poses", "groups"), locality=state.locality)
        return True

    def fit(self, state: RegistrationState, goals: np.ndarray, valid: np.ndarray) -> np.ndarray:
        return self.model.fit(state.x, goals, state.masses * valid)
