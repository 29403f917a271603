"""Real skeleton models shipped by installed packages, as templates (mm).

* :func:`myohand` -- the MyoHand right forearm and hand (``myo-sim==0.2.4``): 29 bones,
  23 limited hinges.
* :func:`myoleg` -- the MyoLeg right lower limb (``myo-sim==0.2.4``, ``myolegs``): pelvis
  (both halves), femur, tibia, patella, talus, foot; its muscles stay in the source model
  (:func:`myoleg_spec`, :mod:`skelmorph.musculoskeletal`).
* :func:`dog` -- the dm_control dog (``dm_control/suite/dog.xml``): 160 bones, with its
  skin as a :class:`~skelmorph.model.Surface`.

Both are built once per process and cached; every call returns a fresh copy.

* :func:`lowerlimb` -- one of the four people of the lower-limb data set (OpenSim models
  made by STAPLE from CT / MRI: ``automatic_<subject>.osim`` and the experts'
  ``manual_<subject>.osim``), read from its folder (e.g. ``../shared/data/lowerlimb``).
* :func:`opensim_model` -- OpenSim's gait2392 / Rajagopal 2016 models with muscles, from a
  local copy of ``opensim-org/opensim-models`` (never shipped: fetched by the user).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .fsutil import disk_cached
from .model import Surface, Template, TemplateError

__all__ = ["LOWERLIMB_SUBJECTS", "MYOLEG_BONES", "OPENSIM_MODELS", "dog", "dog_model_path",
           "lowerlimb", "myohand", "myohand_keyframes", "myohand_model", "myoleg", "myoleg_spec",
           "opensim_model", "opensim_models_folder", "quiet_mujoco"]

MYOHAND_HINT = (
    "MyoHand needs myo-sim: pip install 'skelmorph[models]' (myo-sim==0.2.4, mujoco>=3.4,<4)"
)
DOG_HINT = "the dog needs dm_control: pip install 'skelmorph[models]' (dm-control>=1.0.20)"


#: The four subjects of the lower-limb data set.
LOWERLIMB_SUBJECTS = ("ICL_MRI", "JIA_MRI", "LHDL_CT", "TLEM2_CT")


# ------------------------------------------------------------------------------ disk cache
def cached_template(name: str, build) -> Template:
    """``build()``'s template, from the disk cache (:func:`skelmorph.fsutil.disk_cached`:
    a native model folder ``templates/<name>-<code key>``) when there, else built and
    written there. The native format round-trips vertices, faces, frames, joints, limits
    and metadata exactly (``tests/test_datasets.py``)."""
    from .formats.native import load_native, save_native

    t = disk_cached(f"templates/{name}", lambda: build().validate(),
                    save_native, load_native)
    return t.copy()


def _vertex_count(vertices) -> int:
    try:
        n = int(vertices)
    except (TypeError, ValueError):
        n = 0
    if n < 1 or n != vertices:
        raise TemplateError(f"vertices must be a positive vertex count (got {vertices!r})")
    return n


# ------------------------------------------------------------------------------ MyoHand
@contextlib.contextmanager
def quiet_mujoco():
    """Silence myo-sim's harmless MuJoCo warning ("Attaching a spec with an empty prefix
    ...") while building or compiling, so that MuJoCo does not append it to
    MUJOCO_LOG.TXT in the working directory."""
    import mujoco

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: None)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _myo_spec(name: str, compiled: bool = False):
    """A fresh ``mujoco.MjSpec`` of one composed myo-sim model (``build_spec(name)``), or
    its compiled ``MjModel``."""
    try:
        from myo_sim.build.compose import build_spec
    except ImportError:
        raise TemplateError(MYOHAND_HINT) from None
    with quiet_mujoco():
        try:
            spec = build_spec(name)
            model = spec.compile()  # fails here, not later, on a broken install
        except Exception as exc:  # noqa: BLE001 - report any build failure in one line
            msg = " ".join(str(exc).split())
            raise TemplateError(
                f"cannot build myo-sim's {name!r} ({msg}); {MYOHAND_HINT}") from None
    return model if compiled else spec


def myohand_model():
    """The compiled MyoHand ``mujoco.MjModel`` (whole ``myohand_r`` spec: torso to fingers)."""
    return _myo_spec("myohand_r", compiled=True)


@functools.lru_cache(maxsize=1)
def _myohand() -> Template:
    from .formats.mjcf import load_mjcf

    t = load_mjcf(myohand_model(), roots=["ulna_r"])
    t.metadata["source"] = "myo_sim.build.compose.build_spec('myohand_r') (myo-sim 0.2.4)"
    t.metadata["name"] = "myohand_r"
    return t.validate()


def myohand(vertices: int | None = None) -> Template:
    """The MyoHand forearm and hand: 29 bones (radius, ulna, 8 carpals, 5 metacarpals,
    14 phalanges), 23 limited hinge DoFs, in mm at the model's reference pose.

    Built from ``myo_sim.build.compose.build_spec('myohand_r')`` with the subtree of
    ``ulna_r`` kept (see :func:`skelmorph.formats.mjcf.load_mjcf`). ``vertices``: decimated
    to about that many vertices (:func:`decimate`; ``None``: all 57k), and then cached on
    disk (:func:`cached_template`: building and decimating take ~2 s, reading the cache
    0.05 s). Cached in the process too; returns a copy.
    """
    if vertices is None:
        return _myohand().copy()
    n = _vertex_count(vertices)
    return cached_template(f"myohand-{n}", lambda: decimate(_myohand(), n))


def myohand_keyframes() -> dict[str, list[float]]:
    """Keyframes (name -> qpos) of the MyoHand model; myo-sim 0.2.4 ships none (empty dict)."""
    return dict(_myohand().metadata["keyframes"])


# ------------------------------------------------------------------------------ MyoLeg
#: MyoLeg's right-leg bones (mesh names) that :func:`myoleg` keeps: those the lower-limb
#: subjects have (pelvis = both halves; the fibula and toes are carried, not registered).
MYOLEG_BONES = ("r_pelvis", "l_pelvis", "r_femur", "r_tibia", "r_patella", "r_talus",
                "r_foot")


def myoleg_spec():
    """A fresh, editable ``mujoco.MjSpec`` of MyoLeg (myo-sim 0.2.4 ``build_spec('myolegs')``:
    torso, both legs, 80 muscles on spatial tendons with wrapping geoms), lengths in metres."""
    return _myo_spec("myolegs")


@functools.lru_cache(maxsize=1)
def _myoleg() -> Template:
    from .formats.mjcf import load_mjcf
    from .musculoskeletal.mjcf_model import reference_qpos

    model = _myo_spec("myolegs", compiled=True)
    t = load_mjcf(model, roots=["pelvis"], qpos=reference_qpos(model)).select_bones(MYOLEG_BONES)
    t.metadata["source"] = "myo_sim.build.compose.build_spec('myolegs') (myo-sim 0.2.4)"
    t.metadata["name"] = "myoleg"
    t.metadata["builtin"] = "myoleg"
    return t.validate()


def myoleg() -> Template:
    """The MyoLeg right lower limb as a template (mm, MuJoCo world frame z up) at its reference
    pose (``qpos0`` with the knee's and patella's coupled joints set by their equality
    constraints, :func:`skelmorph.musculoskeletal.mjcf_model.reference_qpos`):
    bones :data:`MYOLEG_BONES` (7 meshes, 2,057 vertices), joints hip (3 DoFs), knee,
    ankle, subtalar, patella. ``metadata["builtin"] = "myoleg"`` tells
    :mod:`skelmorph.musculoskeletal` to take its muscles from :func:`myoleg_spec`.
    Cached; returns a copy."""
    return _myoleg().copy()


# ------------------------------------------------------------------------------ dog
def dog_model_path() -> Path:
    """Path of dm_control's ``suite/dog.xml``."""
    try:
        import importlib.resources as resources

        root = resources.files("dm_control") / "suite" / "dog.xml"
        path = Path(str(root))
    except (ImportError, ModuleNotFoundError):
        raise TemplateError(DOG_HINT) from None
    if not path.is_file():
        raise TemplateError(f"dm_control has no suite/dog.xml at {path}; {DOG_HINT}")
    return path


def dog(target_vertices: int | None = 35_000, skin: bool = True) -> Template:
    """The dm_control dog's skeleton in mm at its reference pose (``qpos0``).

    160 bones (all mesh geoms of ``dog.xml`` but the two eyes) and 159 joints (a tree:
    73 limited hinge DoFs; bodies with several meshes have the extras welded to the
    largest, see :func:`skelmorph.formats.mjcf.load_mjcf`). The root's free joint is
    ignored.

    Parameters
    ----------
    target_vertices : total vertex count to decimate to (about; quadric decimation per
        bone with ``fast_simplification``, budget proportional to each bone's vertex
        count, at least ``MIN_BONE_VERTICES`` per bone; a closed bone stays closed).
        ``None`` keeps the full resolution (151,726 vertices).
    skin : add the dog's skin (``dog_assets/SKINbody.stl``, a closed surface already in
        the model's world frame at the reference pose, metres -> mm) as
        ``Surface('skin', ...)``.

    Cached per ``(target_vertices, skin)``; returns a copy.
    """
    if target_vertices is not None and int(target_vertices) < 1:
        raise TemplateError(
            f"target_vertices must be a positive vertex count or None (got {target_vertices})"
        )
    t = _dog_bones(None if target_vertices is None else int(target_vertices)).copy()
    if skin:
        t.surfaces.append(copy.deepcopy(_dog_skin()))
    return t


MIN_BONE_VERTICES = 30


@functools.lru_cache(maxsize=1)
def _dog_full() -> Template:
    from .formats.mjcf import load_mjcf

    t = load_mjcf(dog_model_path(), skip_meshes=r"(?i)^eye_")
    t.metadata["name"] = "dog"
    t.metadata["source"] = str(dog_model_path())
    return t


def _is_closed(faces: np.ndarray) -> bool:
    """Every undirected edge is shared by exactly two triangles."""
    if len(faces) == 0:
        return False
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    key = np.sort(e[:, 0] * (int(faces.max()) + 1) + e[:, 1])
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1], True])
    return bool(np.all(np.diff(starts) == 2))


def _decimate_bone(v: np.ndarray, f: np.ndarray, n_target: int,
                   closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation of one bone to about ``n_target`` vertices (closed stays closed)."""
    import fast_simplification

    if n_target >= len(v):
        return v, f
    face_target = int(round(len(f) * n_target / len(v)))
    fallback = None
    for _ in range(4):
        if face_target >= len(f):
            return v, f
        v2, f2 = fast_simplification.simplify(v, f.astype(np.int32), target_count=face_target)
        f2 = np.asarray(f2, dtype=np.int64)
        used = np.unique(f2)
        if len(used) < len(v2):  # drop vertices no triangle uses
            remap = np.full(len(v2), -1, dtype=np.int64)
            remap[used] = np.arange(len(used))
            v2, f2 = v2[used], remap[f2]
        if len(f2) and (not closed or _is_closed(f2)):
            return np.asarray(v2, dtype=float), f2
        if len(f2):
            fallback = (np.asarray(v2, dtype=float), f2)
        face_target = int(face_target * 1.5) + 4  # gentler decimation keeps it closed
    # Could not stay closed: keep the (slightly open) decimated bone rather than the
    # full-resolution one, so the vertex budget holds.
    return fallback if fallback is not None else (v, f)


def decimate(template: Template, target_vertices: int,
             min_bone_vertices: int = MIN_BONE_VERTICES) -> Template:
    """A copy of ``template`` with every bone decimated, about ``target_vertices`` in total.

    Bone ``b`` with ``V_b`` vertices gets ``max(min_bone_vertices, s * V_b)`` vertices, the
    scale ``s`` chosen so the budgets add up to ``target_vertices``; one correction pass
    rescales when the result misses the target by more than 3 %. Frames, joints, surfaces
    and metadata are kept (frames are in world coordinates, so they stay valid).
    """
    sizes = np.bincount(template.vertex_bone, minlength=template.n_bones).astype(float)
    meshes = [template.bone_mesh(b) for b in range(template.n_bones)]
    closed = [_is_closed(f) for _, f in meshes]

    def budgets(target: float) -> np.ndarray:
        lo, hi = 0.0, 1.0
        for _ in range(60):  # bisection on the scale s
            s = 0.5 * (lo + hi)
            total = np.minimum(sizes, np.maximum(min_bone_vertices, s * sizes)).sum()
            lo, hi = (s, hi) if total < target else (lo, s)
        return np.minimum(sizes, np.maximum(min_bone_vertices, hi * sizes)).round().astype(int)

    target = float(target_vertices)
    out: list = [None] * len(meshes)
    done: dict[tuple[int, int], tuple] = {}
    for _ in range(4):
        n = budgets(target)
        for b, ((v, f), k) in enumerate(zip(meshes, n, strict=True)):
            if (b, int(k)) not in done:
                done[b, int(k)] = _decimate_bone(v, f, int(k), closed[b])
            out[b] = done[b, int(k)]
        got = sum(len(v) for v, _ in out)
        if abs(got - target_vertices) <= 0.03 * target_vertices:
            break
        target *= target_vertices / max(got, 1)
    bones = [(name, v, f) for name, (v, f) in zip(template.bone_names, out, strict=True)]
    t = Template.from_bones(bones, frames=[fr for fr in template.copy().frames.values()],
                            joints=template.copy().joints, surfaces=list(template.surfaces),
                            metadata=dict(template.metadata))
    t.metadata["decimated_to"] = int(target_vertices)
    return t


@functools.lru_cache(maxsize=4)
def _dog_bones(target_vertices: int | None) -> Template:
    t = _dog_full() if target_vertices is None else decimate(_dog_full(), target_vertices)
    return t.validate()


@functools.lru_cache(maxsize=1)
def _dog_skin(length_scale: float = 1000.0) -> Surface:
    import trimesh

    path = dog_model_path().parent / "dog_assets" / "SKINbody.stl"
    if not path.is_file():
        raise TemplateError(f"the dog's skin mesh is missing: {path}; reinstall dm_control")
    mesh = trimesh.load(str(path), force="mesh", process=True)
    return Surface("skin", np.asarray(mesh.vertices) * length_scale, np.asarray(mesh.faces))


# ------------------------------------------------------------------------------ lower limb
def lowerlimb(subject: str, folder: str | Path, bones: Sequence[str] | None = None, *,
              model: str = "automatic") -> Template:
    """One subject of the lower-limb data set as a template (mm), its bones in the scanner
    frame, with the model's frames and joints.

    ``folder`` holds ``<model>_<subject>.osim`` and its geometry; ``model`` is
    ``"automatic"`` (STAPLE's meshes and frames) or ``"manual"`` (the experts' frames);
    geometry the model lists but the data set does not ship (soft tissue) is skipped.
    ``bones`` keeps only those bones, in that order (:meth:`Template.select_bones`).
    """
    from .formats.opensim import load_osim

    if subject not in LOWERLIMB_SUBJECTS:
        raise TemplateError(f"unknown lower-limb subject {subject!r}: one of "
                            f"{', '.join(LOWERLIMB_SUBJECTS)}")
    t = load_osim(Path(folder) / f"{model}_{subject}.osim", missing_geometry="skip")
    return t if bones is None else t.select_bones(list(bones))


# ------------------------------------------------------------------------------ OpenSim models
#: OpenSim models with muscles, by name: their path in ``opensim-org/opensim-models``
#: (gait2392: Delp et al. 1990 / Anderson & Pandy, CC BY 3.0 per its <credits>; Rajagopal
#: et al. 2016). Their meshes are in the repository's ``Geometry/``.
OPENSIM_MODELS = {
    "gait2392": "Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim",
    "gait2392_millard": "Models/Gait2392_Simbody/gait2392_millard2012muscle.osim",
    "rajagopal2016": "Models/Rajagopal/Rajagopal2016.osim",
}
#: environment variable naming a local copy of opensim-models (else the cache folder)
OPENSIM_MODELS_ENV = "SKELMORPH_OPENSIM_MODELS"


def opensim_models_folder() -> Path:
    """Where the local copy of ``opensim-org/opensim-models`` is looked for:
    ``$SKELMORPH_OPENSIM_MODELS``, else ``~/.cache/skelmorph/opensim-models``."""
    import os

    env = os.environ.get(OPENSIM_MODELS_ENV)
    return Path(env) if env else Path.home() / ".cache" / "skelmorph" / "opensim-models"


def opensim_model(name: str) -> Path:
    """Path of an OpenSim model with muscles (:data:`OPENSIM_MODELS`) in the local copy of
    opensim-models (:func:`opensim_models_folder`); a one-line error saying how to get it
    when absent (the models are not redistributed with skelmorph)."""
    if name not in OPENSIM_MODELS:
        raise TemplateError(f"unknown OpenSim model {name!r}: one of {', '.join(OPENSIM_MODELS)}")
    root = opensim_models_folder()
    path = root / OPENSIM_MODELS[name]
    if not path.is_file() or not (root / "Geometry").is_dir():
        raise TemplateError(
            f"OpenSim model {name!r} not found at {path}: get it with `git clone --depth 1 "
            f"https://github.com/opensim-org/opensim-models {root}` (or set "
            f"{OPENSIM_MODELS_ENV} to a copy; its Geometry/ folder is needed too)")
    return path
