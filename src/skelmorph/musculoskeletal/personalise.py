"""A subject-specific musculoskeletal model in one call: :func:`personalise`.

1. The template's bones (a MuJoCo model with muscles: ``"myoleg"`` or an MJCF ``.xml``)
   are registered onto the subject's bone surfaces (:func:`skelmorph.registration.register`,
   the schedule chosen from the template unless given).
2. The registered bones are brought back into the template's world by the rigid fit of
   the root bone (the one nearest the model's root body): the subject model stands where
   the template stood (same floor, same up), its own shape and proportions.
3. Everything attached to the bones is carried (:func:`.carry.carry_model`), written into
   a copy of the source model (:func:`.mjcf_model.patch_mjcf`), the muscles' length ranges
   re-derived (:func:`.mjcf_model.refit_muscles`, Modenese et al. 2016) and the result
   checked in MuJoCo (:func:`.mjcf_model.check_mjcf`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..model import Template, TemplateError
from .data import MusculoskeletalModel
from .osim_template import OsimMusculoskeletal

__all__ = ["LABEL_MAP_SUFFIXES", "OsimPersonaliseResult", "PersonaliseResult",
           "carry_registered", "carry_registered_osim", "load_bones", "load_msk_template",
           "personalise", "swept_coordinates"]

#: Files read as a label map (a segmented CT / MRI: one integer label per bone).
LABEL_MAP_SUFFIXES = (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd")


@dataclass
class PersonaliseResult:
    """What :func:`personalise` returns (lengths mm).

    spec : the subject's ``mujoco.MjSpec`` (write it with :meth:`save`).
    model : the compiled subject ``mujoco.MjModel``.
    template_model, subject_model : what is attached to the bones, before and after.
    registration : the registration result (``None`` when positions were given).
    muscles : per muscle, :func:`.mjcf_model.refit_muscles`'s numbers.
    check : :func:`.mjcf_model.check_mjcf` on the subject model.
    alignment : 4x4 rigid transform from the registration's frame (the subject's scan) to
        the template's world.
    """

    spec: Any
    model: Any
    template_model: MusculoskeletalModel
    subject_model: MusculoskeletalModel
    registration: Any
    muscles: dict
    check: dict
    alignment: np.ndarray
    timings: dict = field(default_factory=dict)

    def changed_muscles(self, n: int = 5) -> list[tuple[str, float, float]]:
        """The ``n`` muscles whose mean musculotendon length over the sampled range of
        motion changed most: ``(name, relative length change, relative L0 change)``."""
        rows = [(k, v["length_subject_mm"] / v["length_template_mm"] - 1.0,
                 v["L0_subject_mm"] / v["L0_template_mm"] - 1.0) for k, v in self.muscles.items()]
        return sorted(rows, key=lambda r: -abs(r[1]))[:n]

    def save(self, path: str | Path) -> Path:
        """Write the subject model: MJCF (``.xml``; whole model, bone meshes inline) or
        OpenSim (``.osim``: the right leg from the pelvis, meshes in ``<stem>_Geometry/``;
        :func:`.opensim_model.mjcf_to_osim`)."""
        from .mjcf_model import save_spec

        path = Path(path)
        suffix = path.suffix.lower()
        if suffix == ".osim":
            from .opensim_model import mjcf_to_osim

            return mjcf_to_osim(self.model, path)
        if suffix != ".xml":
            raise TemplateError(f"{path}: write the subject model as MJCF (.xml) or OpenSim "
                                "(.osim)")
        return save_spec(self.spec, path)


def load_msk_template(source: str | Path) -> tuple[Template, Any]:
    """The template's bones and its source: ``"myoleg"`` (the built-in,
    :func:`skelmorph.datasets.myoleg`) or an MJCF ``.xml`` with muscles (every mesh geom a
    bone, posed at :func:`.mjcf_model.reference_qpos`) with its ``MjSpec``; an OpenSim
    ``.osim`` with muscles, or the name of one in :data:`skelmorph.datasets.OPENSIM_MODELS`
    (``"gait2392"``), with its :class:`.osim_template.OsimMusculoskeletal`."""
    from .. import datasets

    if str(source) == "myoleg":
        return datasets.myoleg(), datasets.myoleg_spec()
    if str(source) in datasets.OPENSIM_MODELS:
        source = datasets.opensim_model(str(source))
    path = Path(source)
    if path.suffix.lower() == ".osim":
        from .osim_template import read_osim_msk

        src = read_osim_msk(path)
        return src.template.validate(), src
    if path.suffix.lower() != ".xml":
        raise TemplateError(f"{source}: a musculoskeletal template is 'myoleg', "
                            f"{', '.join(map(repr, datasets.OPENSIM_MODELS))}, a MuJoCo MJCF "
                            ".xml or an OpenSim .osim with muscles")
    if not path.is_file():
        raise TemplateError(f"{source} does not exist")
    import mujoco

    from ..formats.mjcf import load_mjcf
    from .mjcf_model import compile_spec, reference_qpos

    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except ValueError as exc:
        raise TemplateError(f"MuJoCo cannot read {source}: {' '.join(str(exc).split())}"
                            ) from None
    m = compile_spec(spec)
    return load_mjcf(m, qpos=reference_qpos(m)).validate(), spec


def load_bones(path: str | Path, length_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A subject's bone surfaces as one merged mesh ``(vertices (M, 3) mm, faces)``: a label
    map (:data:`LABEL_MAP_SUFFIXES`: every non-zero label's marching-cubes surface, LPS mm,
    :func:`skelmorph.formats.images.labels_to_meshes`), a mesh file (its units times
    ``length_scale``), a folder of meshes or a model (:func:`skelmorph.formats.load_target`)."""
    from .. import formats

    if str(path).lower().endswith(LABEL_MAP_SUFFIXES):
        from ..formats.images import labels_to_meshes, load_image

        meshes = list(labels_to_meshes(load_image(path)).values())
        offsets = np.cumsum([0] + [len(v) for v, _ in meshes])
        return (np.concatenate([v for v, _ in meshes]),
                np.concatenate([f + o for (_, f), o in zip(meshes, offsets[:-1], strict=True)]))
    return formats.load_target(path, length_scale=length_scale)


def _root_bone(template: Template, model: MusculoskeletalModel) -> str:
    """The template bone on the body nearest the model's root (fewest ancestors)."""
    def depth(body: str) -> int:
        k = 0
        while model.bodies[body].parent is not None:
            body, k = model.bodies[body].parent, k + 1
        return k

    bone_body = template.metadata["bone_body"]
    return min(template.bone_names, key=lambda b: (depth(bone_body[b]),
                                                   template.bone_names.index(b)))


def carry_registered(template: Template, spec, positions: np.ndarray, *,
                     align: bool = True, poses: int = 300, seed: int = 0,
                     joint_centres: str = "geometry", target=None) -> PersonaliseResult:
    """The subject model from the template's bones moved to ``positions`` (N, 3) mm (the
    registered template's vertices, same order): steps 2 and 3 of the module docstring.
    ``align=False`` takes ``positions`` as already in the template's world.
    ``joint_centres``: ``"geometry"`` (default) re-derives the knee and ankle pivots and
    hinge axes from the subject's articular surfaces (:mod:`.joint_geometry`: cylinders on
    the femoral condyles and the talar trochlea; ``target``, the subject's bone surfaces
    ``(vertices, faces)`` in the frame of ``positions``, or else the registered template);
    ``"carried"`` keeps the template's pivots carried with the bones."""
    if joint_centres not in ("geometry", "carried"):
        raise TemplateError(f"joint_centres must be 'geometry' or 'carried', not "
                            f"{joint_centres!r}")
    from ..geometry.rigid import apply, kabsch
    from .carry import carry_model
    from .mjcf_model import check_mjcf, compile_spec, patch_mjcf, read_mjcf_model, refit_muscles

    t0 = time.perf_counter()
    Y = np.asarray(positions, dtype=float).reshape(-1, 3)
    if Y.shape != template.rest.shape or not np.all(np.isfinite(Y)):
        raise TemplateError(f"positions must be {template.n_vertices} finite points (mm)")
    bone_body = {b: template.metadata["bone_body"][b] for b in template.bone_names}
    msk = read_mjcf_model(spec, bone_body)
    missing = sorted(set(bone_body.values()) - set(msk.bodies))
    if missing:
        raise TemplateError(f"the model has no bodies {', '.join(missing)} for the template's "
                            "bones: give the template's own source model")
    T = np.eye(4)
    if align:
        root = template.bone_vertices(_root_bone(template, msk))
        T = kabsch(Y[root], template.rest[root])
        Y = apply(T, Y)
    bones = {}
    meshes = {}
    mesh_names = {x.name for x in spec.meshes}
    for b in template.bone_names:
        vid = template.bone_vertices(b)
        _, faces = template.bone_mesh(b)
        bones[b] = (template.rest[vid], Y[vid], faces)
        if b in mesh_names:
            meshes[b] = (bone_body[b], Y[vid])
    subject = carry_model(msk, bones)
    t1 = time.perf_counter()
    out = patch_mjcf(spec, msk, subject, meshes)
    if joint_centres == "geometry":  # issue 17: knee / ankle from the articular surfaces
        subject = _geometric_joints(template, spec, out, msk, subject, Y, target, T)
    t2 = time.perf_counter()
    muscles = refit_muscles(out, compile_spec(spec), poses=poses, seed=seed)
    model = compile_spec(out)
    t3 = time.perf_counter()
    check = check_mjcf(model)
    t4 = time.perf_counter()
    return PersonaliseResult(out, model, msk, subject, None, muscles, check, T,
                             {"carry_s": t1 - t0, "patch_s": t2 - t1, "muscles_s": t3 - t2,
                              "check_s": t4 - t3})


def _target_in_world(target, T: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The subject's surfaces ``(vertices, faces)`` (or a trimesh-like object) moved by ``T``
    into the template's world; None when none is given (the registered template's own)."""
    from ..geometry.rigid import apply

    if hasattr(target, "vertices") and hasattr(target, "faces"):  # a trimesh, a subject
        target = (target.vertices, target.faces)
    if isinstance(target, tuple) and len(target) == 2:  # (vertices, faces) mm
        return apply(T, np.asarray(target[0], dtype=float)), np.asarray(target[1])
    return None


def _geometric_joints(template: Template, spec, out, msk: MusculoskeletalModel,
                      subject: MusculoskeletalModel, Y: np.ndarray, target, T: np.ndarray
                      ) -> MusculoskeletalModel:
    """:func:`.joint_geometry.geometric_placement` with ``target`` moved by ``T`` into the
    template's world (where ``Y`` is)."""
    from .joint_geometry import geometric_placement
    from .mjcf_model import compile_spec

    return geometric_placement(template, compile_spec(spec), out, msk, subject, Y,
                               _target_in_world(target, T))[0]


class OsimPersonaliseResult(PersonaliseResult):
    """What :func:`personalise` returns for an OpenSim template: as :class:`PersonaliseResult`,
    with ``spec`` = ``subject`` the subject model (:class:`.osim_template.OsimMusculoskeletal`:
    XML, meshes), ``model`` None, ``muscles`` per muscle (and path spring, ligament)
    :func:`.osim_template.refit_osim_muscles`, and ``check`` the subject in OpenSim:
    ``initSystem()`` and per swept coordinate the largest second difference of the muscle
    lengths (mm), the template's beside it.
    """

    @property
    def subject(self):
        return self.spec

    def save(self, path: str | Path) -> Path:
        """Write the subject ``.osim`` (meshes in ``<stem>_Geometry/``)."""
        from .osim_template import write_osim_msk

        path = Path(path)
        if path.suffix.lower() != ".osim":
            raise TemplateError(f"{path}: an OpenSim template's subject is written as .osim")
        return write_osim_msk(self.subject, path)


def swept_coordinates(src, bones: list[str]) -> list[str]:
    """The rotational coordinates of the joints into bodies with registered ``bones``
    (not the ground joint, nor a coordinate a ``CoordinateCouplerConstraint`` drives:
    Rajagopal's patella angle follows the knee's): what the OpenSim check sweeps."""
    om = src.template.metadata["opensim"]
    body_of = src.template.metadata["bone_body"]
    moved = {body_of[b] for b in bones}
    dependent = {e.findtext("dependent_coordinate_name", "").strip()
                 for e in src.root.iter("CoordinateCouplerConstraint")}
    out = []
    for name in om["joint_order"]:
        j = om["joints"][name]
        if j["child_body"] in moved and j["parent_body"] != om["ground"]:
            rot = {ax["coordinate"] for ax in j["axes"] if ax["kind"] == "rotation"}
            out += [c for c, v in j["coordinates"].items()
                    if c in rot and not v.get("locked", False) and c not in out]
    return [c for c in out if c not in dependent]


def carry_registered_osim(template: Template, src, positions: np.ndarray, *,
                          align: bool = True, poses: int = 300, seed: int = 0,
                          refit_wraps: bool = True, joint_centres: str = "geometry",
                          target=None) -> OsimPersonaliseResult:
    """:func:`carry_registered` for an OpenSim template ``src``
    (:class:`.osim_template.OsimMusculoskeletal`): the bones carried, the XML patched
    (:func:`.osim_template.carry_osim`), the muscles re-derived in OpenSim
    (:func:`.osim_template.refit_osim_muscles`) and the subject checked
    (:func:`.osim_template.check_osim` over :func:`swept_coordinates`; the points it finds
    inside a wrap object they lie outside of on the template:
    :func:`.osim_template.points_entering_wraps`). ``refit_wraps``: first re-fit the wraps
    whose muscles' carried points enter them (:func:`.osim_template.fit_wraps`); False
    keeps every wrap as carried with its bone.
    ``joint_centres="geometry"`` (default): the knee's and ankle's offset frames are moved to
    the centres and axes of the subject's articular surfaces (``target``, as for
    :func:`carry_registered`; :func:`.osim_template.osim_template_joints`,
    :func:`.joint_geometry.geometric_joints`, :func:`.osim_template.placed_offsets`; the
    fits are in ``check["geometric_joints"]``); ``"carried"``: the template's carried."""
    import tempfile
    import warnings

    from ..geometry.rigid import apply, kabsch
    from .joint_geometry import JOINTS, geometric_joints
    from .osim_template import (
        carry_osim,
        check_osim,
        fit_wraps,
        osim_template_joints,
        points_entering_wraps,
        reconnect_conditional_points,
        refit_osim_muscles,
        write_osim_msk,
    )

    if joint_centres not in ("geometry", "carried"):
        raise TemplateError(f"joint_centres must be 'geometry' or 'carried', not "
                            f"{joint_centres!r}")
    t0 = time.perf_counter()
    Y = np.asarray(positions, dtype=float).reshape(-1, 3)
    if Y.shape != template.rest.shape or not np.all(np.isfinite(Y)):
        raise TemplateError(f"positions must be {template.n_vertices} finite points (mm)")
    T = np.eye(4)
    if align:
        root = template.bone_vertices(_root_bone(template, src.model))
        T = kabsch(Y[root], template.rest[root])
        Y = apply(T, Y)
    bones = {b: (template.rest[template.bone_vertices(b)], Y[template.bone_vertices(b)],
                 template.bone_mesh(b)[1]) for b in template.bone_names}
    joints = {}
    if joint_centres == "geometry":  # issue 17: knee / ankle from the articular surfaces
        tj = osim_template_joints(src, template)
        if tj is not None:
            joints = geometric_joints(template, tj, Y, _target_in_world(target, T))
            missing = sorted(set(JOINTS) - set(joints))
            if missing:
                warnings.warn(f"no articular surface found for the {', '.join(missing)}: its "
                              "offset frames are carried", stacklevel=2)
    subject = carry_osim(src, bones, {k: (g.centre, g.axis) for k, g in joints.items()})
    t1 = time.perf_counter()
    coords = swept_coordinates(src, template.bone_names)
    with tempfile.TemporaryDirectory() as tmp:
        conditional = reconnect_conditional_points(
            subject, write_osim_msk(subject, Path(tmp) / "carried.osim"), src.path)
        wraps = fit_wraps(subject, src.path, write_osim_msk(subject, Path(tmp) / "wraps.osim"),
                          poses=poses, seed=seed) if refit_wraps else {}
        first = write_osim_msk(subject, Path(tmp) / "subject.osim")
        muscles = refit_osim_muscles(src.path, subject, first, poses=poses, seed=seed)
        t2 = time.perf_counter()
        final = write_osim_msk(subject, Path(tmp) / "final.osim")
        chk = check_osim(final, coords)
        ref = check_osim(src.path, coords)
    t3 = time.perf_counter()
    check = {"init_system": True, "coordinates": coords, "muscles": chk["muscles"],
             "finite": all(v["finite"] for v in chk["sweeps"].values()),
             "max_jump_mm": {c: chk["sweeps"][c]["max_jump_mm"] for c in coords},
             "template_max_jump_mm": {c: ref["sweeps"][c]["max_jump_mm"] for c in coords},
             "sweeps": chk["sweeps"], "template_sweeps": ref["sweeps"],
             "points_entering_wraps": points_entering_wraps(chk, ref), "wraps_refit": wraps,
             "conditional_points_moved": conditional, "geometric_joints": joints}
    return OsimPersonaliseResult(subject, None, src.model, subject.model, None, muscles, check, T,
                                 {"carry_s": t1 - t0, "muscles_s": t2 - t1, "check_s": t3 - t2})


def personalise(template: str | Path, target, *, config=None, bones=None, progress=False,
                poses: int = 300, joint_centres: str = "geometry") -> PersonaliseResult:
    """Register a musculoskeletal template onto a subject's bone surfaces and carry its
    muscles, wrapping, joints and mass properties (module docstring).

    template : ``"myoleg"``, an MJCF ``.xml`` or an OpenSim ``.osim`` with muscles (or
        ``"gait2392"``, ``"rajagopal2016"``: :func:`skelmorph.datasets.opensim_model`).
    target : the subject's bones ``(vertices (M, 3) mm, faces (K, 3))``, merged.
    config : registration schedule (``skelmorph config``); None: chosen from the template.
    bones : register only these template bones (the others are dropped: their bodies
        move rigidly with their parents).
    poses : poses sampled over the range of motion for the muscle parameters.
    joint_centres : ``"geometry"`` (knee and ankle from the subject's articular surfaces)
        or ``"carried"`` (the template's pivots): :func:`carry_registered`,
        :func:`carry_registered_osim`.
    """
    from ..registration import register

    tmpl, spec = load_msk_template(template)
    if bones:
        tmpl = tmpl.select_bones(list(bones))
    t0 = time.perf_counter()
    reg = register(tmpl, target, config, progress=progress)
    t1 = time.perf_counter()
    if isinstance(spec, OsimMusculoskeletal):
        out = carry_registered_osim(tmpl, spec, reg.template.rest, poses=poses,
                                    joint_centres=joint_centres, target=target)
    else:
        out = carry_registered(tmpl, spec, reg.template.rest, poses=poses,
                               joint_centres=joint_centres, target=target)
    out.registration = reg
    out.timings = {"registration_s": t1 - t0, **out.timings}
    return out
