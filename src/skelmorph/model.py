"""The skeleton template: plain data, validation, no algorithms.

Everything is in **millimetres** and in one common (world) frame. A template holds
all bones in one vertex array (``rest`` = reference positions ``xr``, ``current`` =
current positions ``x``), one triangle array, a per-vertex bone label and lumped
mass, named frames rigidly attached to bones, and joints (a parent bone, a child
bone and a frame on each) with their limits. Joints may form cycles.

Conventions
-----------
* A frame is a 4x4 homogeneous matrix ``T`` whose rotation columns are the
  frame's x, y, z axes expressed in world coordinates and whose last column is
  its origin (mm): ``p_world = T @ [p_local, 1]``.
* A joint's transform is ``J = pT^-1 cT`` (parent frame to child frame), written
  as a shift ``t`` (mm, in the parent frame) and a rotation vector ``r = theta*u``
  (rad, in the parent frame).
* Limits: six maximal angles in radians, ``angles[axis] = (max_positive,
  max_negative)`` with both entries >= 0, and a maximal shift in mm.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

UNITS = "mm"
FORMAT_VERSION = 1


#: A model's world up axis by its ``metadata["up_axis"]`` (set by the loaders).
UP_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def up_vector(template: Template) -> np.ndarray | None:
    """The world's up direction (3,) of a model: ``metadata["up_axis"]`` ('y' for OpenSim,
    'z' for MuJoCo, set by the loaders; else told by ``source_format``/``format``), None
    when nothing says (meshes)."""
    meta = template.metadata if isinstance(template.metadata, dict) else {}
    axis = meta.get("up_axis") or {"mjcf": "z", "opensim": "y"}.get(
        meta.get("source_format") or meta.get("format"))
    return np.array(UP_AXES[axis]) if axis in UP_AXES else None


class TemplateError(ValueError):
    """A template (or an input that should become one) is invalid.

    The message is one line that says what is wrong and how to fix it.
    """


@dataclass
class JointLimits:
    """Six maximal angles (rad) and a maximal shift (mm) of a joint.

    ``angles[k] = (a_k+, a_k-)``: the joint's rotation vector component about
    frame axis ``k`` may reach ``+a_k+`` and ``-a_k-``. Both are >= 0; a hinge
    about x has ``angles[1] = angles[2] = (small, small)``.
    """

    angles: np.ndarray = field(default_factory=lambda: np.full((3, 2), np.pi))
    shift: float = np.inf

    def __post_init__(self) -> None:
        self.angles = np.asarray(self.angles, dtype=float).reshape(3, 2)
        self.shift = float(self.shift)

    def validate(self, joint: str) -> None:
        if not np.all(np.isfinite(self.angles)):
            raise TemplateError(f"joint {joint!r}: limit angles must be finite (rad)")
        if np.any(self.angles < 0) or np.any(self.angles > np.pi + 1e-9):
            raise TemplateError(
                f"joint {joint!r}: limit angles must lie in [0, pi] rad "
                f"(got {np.degrees(self.angles).round(2).tolist()} deg); "
                "give each side's maximum as a non-negative magnitude"
            )
        if not (self.shift >= 0):
            raise TemplateError(f"joint {joint!r}: maximal shift must be >= 0 mm")

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, JointLimits)
            and np.array_equal(self.angles, other.angles)
            and self.shift == other.shift
        )

    @property
    def degrees(self) -> np.ndarray:
        """The six maxima in degrees, shape (3, 2)."""
        return np.degrees(self.angles)


@dataclass
class Frame:
    """A named coordinate system rigidly attached to one bone (4x4, mm)."""

    name: str
    bone: str
    matrix: np.ndarray
    kind: str = "joint"  # "joint", "anatomical" or "landmark"

    def __post_init__(self) -> None:
        self.matrix = np.asarray(self.matrix, dtype=float).reshape(4, 4)

    @property
    def origin(self) -> np.ndarray:
        return self.matrix[:3, 3]

    @property
    def rotation(self) -> np.ndarray:
        return self.matrix[:3, :3]

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Frame)
            and (self.name, self.bone, self.kind) == (other.name, other.bone, other.kind)
            and np.array_equal(self.matrix, other.matrix)
        )


@dataclass
class Joint:
    """A joint between ``parent`` and ``child`` bones through two named frames."""

    name: str
    parent: str
    child: str
    parent_frame: str
    child_frame: str
    limits: JointLimits = field(default_factory=JointLimits)
    # Names of the source model's degrees of freedom, by frame axis (None: not a DoF).
    dofs: list[str | None] = field(default_factory=lambda: [None, None, None])


@dataclass
class Surface:
    """A non-bone surface carried by the template (skin, muscle), in mm."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=float).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)


@dataclass
class Template:
    """Bones of a skeleton in one vertex array, with frames and joints (mm).

    Attributes
    ----------
    rest : (N, 3) float64
        Reference positions ``xr`` (mm).
    current : (N, 3) float64
        Current positions ``x`` (mm); equal to ``rest`` unless deformed.
    faces : (F, 3) int64
        Triangles indexing the vertex array; a triangle never spans two bones.
    bone_names : list of str
        One name per bone; ``vertex_bone`` indexes this list.
    vertex_bone : (N,) int64
        Bone label of each vertex.
    frames : dict name -> Frame
        Frames at the reference configuration.
    joints : list of Joint
    surfaces : list of Surface
        Soft tissues and other non-bone surfaces.
    metadata : dict
        Free-form provenance (source file, units of the source, ...).
    """

    rest: np.ndarray
    faces: np.ndarray
    vertex_bone: np.ndarray
    bone_names: list[str]
    frames: dict[str, Frame] = field(default_factory=dict)
    joints: list[Joint] = field(default_factory=list)
    surfaces: list[Surface] = field(default_factory=list)
    current: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)
    units: str = UNITS

    def __post_init__(self) -> None:
        self.rest = np.ascontiguousarray(self.rest, dtype=float).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        self.vertex_bone = np.ascontiguousarray(self.vertex_bone, dtype=np.int64).ravel()
        self.bone_names = list(self.bone_names)
        if self.current is None:
            self.current = self.rest.copy()
        else:
            self.current = np.ascontiguousarray(self.current, dtype=float).reshape(-1, 3)

    # ------------------------------------------------------------------ building
    @classmethod
    def from_bones(
        cls,
        bones: Iterable[tuple[str, np.ndarray, np.ndarray]],
        frames: Iterable[Frame] = (),
        joints: Iterable[Joint] = (),
        **kwargs,
    ) -> Template:
        """Join per-bone meshes ``(name, vertices (n,3) mm, faces (m,3))``."""
        names, verts, faces, labels = [], [], [], []
        offset = 0
        for b, (name, v, f) in enumerate(bones):
            v = np.asarray(v, dtype=float).reshape(-1, 3)
            f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
            names.append(name)
            verts.append(v)
            faces.append(f + offset)
            labels.append(np.full(len(v), b, dtype=np.int64))
            offset += len(v)
        if not names:
            raise TemplateError("a template needs at least one bone mesh")
        t = cls(
            rest=np.concatenate(verts),
            faces=np.concatenate(faces),
            vertex_bone=np.concatenate(labels),
            bone_names=names,
            frames={fr.name: fr for fr in frames},
            joints=list(joints),
            **kwargs,
        )
        return t

    def copy(self) -> Template:
        return copy.deepcopy(self)

    # ------------------------------------------------------------------ queries
    @property
    def n_vertices(self) -> int:
        return len(self.rest)

    @property
    def n_bones(self) -> int:
        return len(self.bone_names)

    def bone_index(self, name: str) -> int:
        try:
            return self.bone_names.index(name)
        except ValueError:
            raise TemplateError(
                f"unknown bone {name!r}; the template's bones are: {', '.join(self.bone_names)}"
            ) from None

    def bone_vertices(self, bone: str | int) -> np.ndarray:
        """Indices of the vertices of one bone."""
        b = self.bone_index(bone) if isinstance(bone, str) else int(bone)
        return np.flatnonzero(self.vertex_bone == b)

    def bone_faces(self, bone: str | int) -> np.ndarray:
        """Indices of the faces of one bone."""
        b = self.bone_index(bone) if isinstance(bone, str) else int(bone)
        return np.flatnonzero(self.vertex_bone[self.faces[:, 0]] == b)

    def bone_mesh(self, bone: str | int, positions: np.ndarray | None = None):
        """One bone as ``(vertices (n,3), faces (m,3))`` with local indices."""
        vid = self.bone_vertices(bone)
        fid = self.bone_faces(bone)
        remap = np.full(self.n_vertices, -1, dtype=np.int64)
        remap[vid] = np.arange(len(vid))
        pos = self.rest if positions is None else positions
        return pos[vid].copy(), remap[self.faces[fid]]

    def face_areas(self, positions: np.ndarray | None = None) -> np.ndarray:
        """Triangle areas (mm^2)."""
        p = self.rest if positions is None else positions
        a, b, c = p[self.faces[:, 0]], p[self.faces[:, 1]], p[self.faces[:, 2]]
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def vertex_masses(self, positions: np.ndarray | None = None) -> np.ndarray:
        """Lumped mass ``m_i``: one third of the area of each adjacent triangle (mm^2).

        Isolated vertices get the smallest positive mass so that no weight is 0.
        """
        area = self.face_areas(positions)
        m = np.bincount(self.faces.ravel(), weights=np.repeat(area / 3.0, 3),
                        minlength=self.n_vertices)
        pos = m[m > 0]
        m[m <= 0] = pos.min() * 1e-3 if len(pos) else 1.0
        return m

    def bone_masses(self, masses: np.ndarray | None = None) -> np.ndarray:
        """``M_b = sum of m_i over the bone``, shape (B,)."""
        m = self.vertex_masses() if masses is None else masses
        return np.bincount(self.vertex_bone, weights=m, minlength=self.n_bones)

    def frames_of(self, bone: str) -> list[Frame]:
        return [f for f in self.frames.values() if f.bone == bone]

    def joint(self, name: str) -> Joint:
        for j in self.joints:
            if j.name == name:
                return j
        raise TemplateError(
            f"unknown joint {name!r}; the template's joints are: "
            f"{', '.join(j.name for j in self.joints)}"
        )

    def bounding_box(self, positions: np.ndarray | None = None) -> np.ndarray:
        p = self.rest if positions is None else positions
        return np.stack([p.min(axis=0), p.max(axis=0)])

    # ------------------------------------------------------------------ changes
    def with_rest(self, rest: np.ndarray) -> Template:
        """A copy whose rest (and current) positions are ``rest`` (N, 3) mm; frames unchanged.

        To carry the frames with the bones, use :func:`skelmorph.frames.with_positions`."""
        out = self.copy()
        out.rest = np.ascontiguousarray(rest, dtype=float).reshape(-1, 3)
        out.current = out.rest.copy()
        return out

    def select_bones(self, names: Iterable[str]) -> Template:
        """A copy with only the bones ``names`` (in that order), their frames and the joints
        between two kept bones; ``surfaces`` are kept and ``metadata["bones_selected"]``
        records the names. Unknown names raise :class:`TemplateError`. Current positions
        are not kept (the copy's ``current`` is its ``rest``)."""
        names = list(names)
        idx = [self.bone_index(b) for b in names]
        meshes = [(self.bone_names[b],) + self.bone_mesh(b) for b in idx]
        kept = set(names)
        frames = copy.deepcopy([f for f in self.frames.values() if f.bone in kept])
        joints = copy.deepcopy([j for j in self.joints if j.parent in kept and j.child in kept])
        t = Template.from_bones(meshes, frames, joints, metadata=dict(self.metadata))
        t.surfaces = list(self.surfaces)
        t.metadata["bones_selected"] = names
        return t

    # ------------------------------------------------------------------ checks
    def validate(self) -> Template:
        """Check the template; raise :class:`TemplateError` with a one-line fix."""
        if self.units != UNITS:
            raise TemplateError(
                f"template units are {self.units!r}; skelmorph works in millimetres: "
                "convert on load (e.g. metres x 1000)"
            )
        n = self.n_vertices
        if n == 0 or len(self.faces) == 0:
            raise TemplateError(
                "the template has no vertices or no triangles: check the input mesh"
            )
        if not np.all(np.isfinite(self.rest)) or not np.all(np.isfinite(self.current)):
            bad = int(np.sum(~np.isfinite(self.rest).all(axis=1)))
            raise TemplateError(
                f"{bad} vertices have non-finite (NaN/inf) coordinates: repair or remove them"
            )
        if self.current.shape != self.rest.shape:
            raise TemplateError("current and rest positions differ in shape")
        if self.faces.min() < 0 or self.faces.max() >= n:
            raise TemplateError("a triangle indexes a vertex that does not exist")
        if len(self.vertex_bone) != n:
            raise TemplateError("vertex_bone must give one bone label per vertex")
        if self.vertex_bone.min() < 0 or self.vertex_bone.max() >= self.n_bones:
            raise TemplateError("a vertex carries a bone label outside bone_names")
        if len(set(self.bone_names)) != len(self.bone_names):
            raise TemplateError("bone names must be unique")
        fb = self.vertex_bone[self.faces]
        if np.any(fb[:, 0] != fb[:, 1]) or np.any(fb[:, 0] != fb[:, 2]):
            raise TemplateError("a triangle spans two bones: every bone must be its own mesh")
        counts = np.bincount(self.vertex_bone[self.faces[:, 0]], minlength=self.n_bones)
        for b in np.flatnonzero(counts == 0):
            raise TemplateError(f"bone {self.bone_names[b]!r} has no triangles: give it a mesh")
        area = self.face_areas()
        per_bone = np.bincount(self.vertex_bone[self.faces[:, 0]], weights=area,
                               minlength=self.n_bones)
        for b in np.flatnonzero(per_bone <= 0):
            raise TemplateError(
                f"bone {self.bone_names[b]!r} is degenerate (zero area): check its mesh"
            )
        extent = float(np.ptp(self.rest, axis=0).max())
        if extent < 1.0:
            raise TemplateError(
                f"the template spans only {extent:.3g} mm: it looks like metres; "
                "scale it by 1000 (skelmorph works in millimetres)"
            )
        for f in self.frames.values():
            if f.bone not in self.bone_names:
                raise TemplateError(f"frame {f.name!r} is attached to unknown bone {f.bone!r}")
            if not np.all(np.isfinite(f.matrix)):
                raise TemplateError(f"frame {f.name!r} has non-finite entries")
            R = f.rotation
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                raise TemplateError(f"frame {f.name!r} is not a rotation (orthonormal, det +1)")
        names = set()
        for j in self.joints:
            if j.name in names:
                raise TemplateError(f"joint name {j.name!r} is used twice")
            names.add(j.name)
            for bone in (j.parent, j.child):
                if bone not in self.bone_names:
                    raise TemplateError(
                        f"joint {j.name!r} names unknown bone {bone!r}; "
                        f"the template's bones are: {', '.join(self.bone_names)}"
                    )
            if j.parent == j.child:
                raise TemplateError(f"joint {j.name!r} joins bone {j.parent!r} to itself")
            for fname, bone in ((j.parent_frame, j.parent), (j.child_frame, j.child)):
                if fname not in self.frames:
                    raise TemplateError(f"joint {j.name!r} names unknown frame {fname!r}")
                if self.frames[fname].bone != bone:
                    raise TemplateError(
                        f"joint {j.name!r}: frame {fname!r} is on bone "
                        f"{self.frames[fname].bone!r}, not on {bone!r}"
                    )
            j.limits.validate(j.name)
        return self
