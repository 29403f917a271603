"""Shared test helpers, also used by the benchmarks (one copy of each, here).

* the real-data folders (``../shared/data``, or ``$SKELMORPH_SHARED/data``);
* the lower-limb evaluation protocol of ``benchmarks/lowerlimb.py`` (evaluation.md):
  subjects with their expert frames mapped into the scanner frame, template and target of
  a pair, surface and frame errors (:func:`evaluate`), and the peer methods (:data:`PEERS`);
* the synthetic shape-model cohorts of ``benchmarks/bench_cohort.py``
  (:func:`generating_modes`, :func:`mode_subjects`);
* decimated, joined bone meshes and their masses for the shape-matching tests and
  ``benchmarks/bench_deform.py`` (:func:`join_decimated`, :func:`masses_of`).

Tests import it as ``helpers`` (``tests/`` is on ``sys.path`` under pytest); the benchmarks
put ``tests/`` on ``sys.path`` first.
"""

from __future__ import annotations

import functools
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skelmorph.datasets import decimate, lowerlimb
from skelmorph.frames import carry_frames, with_positions
from skelmorph.geometry.closest import TriangleBVH
from skelmorph.geometry.rigid import apply, kabsch
from skelmorph.metrics import axis_angle_error, per_bone_surface_metrics, summarise
from skelmorph.model import Frame, Template, TemplateError

ROOT = Path(__file__).resolve().parents[1]
#: ``../shared/data`` beside the project (``$SKELMORPH_SHARED/data`` when set).
SHARED = Path(os.environ.get("SKELMORPH_SHARED", ROOT.parent / "shared")) / "data"
LOWERLIMB_DATA = SHARED / "lowerlimb"


# ============================================================================ lower limb
#: The lower-limb bones evaluated (``pelvis`` is the ``pelvis_no_sacrum`` mesh; TLEM2_CT
#: has none).
BONES = ("pelvis", "femur_r", "tibia_r", "patella_r", "talus_r", "calcn_r")
#: evaluated joint -> (frame name, whether its z axis is scored)
JOINT_FRAMES = {"hip": ("hip_r_child", False), "knee": ("knee_r_parent", True),
                "ankle": ("ankle_r_child", True)}
TEMPLATE_VERTICES = 8000
#: Gaussian width of the local similarity fit that carries a frame (fraction of the bone's
#: diagonal, :func:`skelmorph.frames.carry_frames`), the same for every method. The library
#: default 0.35 (sigma ~160 mm on a femur) lets the shaft decide where the femoral head
#: centre goes; 0.1 keeps the fit near the joint. Both are reported.
FRAME_LOCALITY = 0.1

#: The schedule used here (merged onto the defaults), and why:
#: * ``pose = false``: the template's joints come from OpenSim models (knee and ankle
#:   hinges with zero shift, the patella *welded* to the tibia); they hold A's scanned pose,
#:   not B's, and the constrained pose then pulls the bones off the target (ICL_MRI ->
#:   LHDL_CT: mean 0.53 -> 3.8 mm, patella 12 mm, talus 36 % mislabelled).
#: * finer cluster levels (0.3 ... 0.02 of the bone scale, i.e. ~50 -> ~3.4 mm): the default
#:   stops at 0.2 (~34 mm clusters), too stiff for subject-specific bone shape (ICL_MRI ->
#:   LHDL_CT: 1.49 mm with the default levels, 0.53 down to 0.04, 0.28 down to 0.02).
CONFIG = "lowerlimb"  # the shipped preset skelmorph/data/presets/lowerlimb.toml


@dataclass
class Subject:
    """One subject: bones (scanner frame, mm), expert and STAPLE frames (4x4, mm)."""

    name: str
    bones: dict[str, tuple[np.ndarray, np.ndarray]]
    expert: dict[str, Frame]
    staple: dict[str, Frame]
    joints: list
    manual_to_scan_residual: dict[str, float]


def _manual_to_scan(auto_v: np.ndarray, man_v: np.ndarray, man_f: np.ndarray,
                    iterations: int = 40) -> tuple[np.ndarray, float]:
    """Rigid T (4x4) with ``T @ manual ~ automatic``, and the mean residual (mm).

    Point-to-surface ICP of the automatic vertices onto the manual mesh, started from the
    centroid offset (the two differ by 1-3 degrees only).
    """
    bvh = TriangleBVH(man_v, man_f)
    T = np.eye(4)  # automatic -> manual
    T[:3, 3] = man_v.mean(0) - auto_v.mean(0)
    full = auto_v
    auto_v = auto_v[np.random.default_rng(0).permutation(len(auto_v))[:3000]]
    for _ in range(iterations):
        q = bvh.query(apply(T, auto_v))
        step = kabsch(apply(T, auto_v), q.points)
        T = step @ T
    res = float(bvh.query(apply(T, full)).distance.mean())
    return np.linalg.inv(T), res


def _joint_axis_is_z(model: Template, joint: str) -> bool:
    axes = model.metadata["opensim"]["joints"][joint]["axes"]
    free = [a for a in axes if a["kind"] == "rotation" and a["coordinate"]]
    return len(free) == 1 and free[0]["frame_axis"] == 2 and free[0]["misalignment_deg"] < 1e-6


@functools.lru_cache(maxsize=8)
def load_subject(name: str, root: str = str(LOWERLIMB_DATA)) -> Subject:
    """Load subject ``name``: STAPLE bones, expert frames mapped to the scanner frame."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        auto = lowerlimb(name, root)
        manual = lowerlimb(name, root, model="manual")
    for joint in ("knee_r", "ankle_r"):
        for model in (auto, manual):
            if not _joint_axis_is_z(model, joint):
                raise TemplateError(f"{name}: the {joint} axis is not the frame's z axis")
    bones = {b: auto.bone_mesh(b) for b in BONES if b in auto.bone_names}
    expert, residual = {}, {}
    for b in bones:
        if b not in manual.bone_names:
            continue
        T, res = _manual_to_scan(bones[b][0], *manual.bone_mesh(b))
        residual[b] = res
        for fr in manual.frames_of(b):
            expert[fr.name] = Frame(fr.name, b, T @ fr.matrix, fr.kind)
    staple = {n: f for n, f in auto.frames.items() if f.bone in bones}
    joints = [j for j in auto.joints if j.parent in bones and j.child in bones]
    return Subject(name, bones, expert, staple, joints, residual)


def pair_bones(a: str, b: str, root: str = str(LOWERLIMB_DATA)) -> list[str]:
    sa, sb = load_subject(a, root), load_subject(b, root)
    return [n for n in BONES if n in sa.bones and n in sb.bones]


@functools.lru_cache(maxsize=8)
def make_template(a: str, bones: tuple[str, ...], n_vertices: int = TEMPLATE_VERTICES,
                  root: str = str(LOWERLIMB_DATA)) -> Template:
    """A's bones (decimated to ~``n_vertices``) with A's expert frames and joints."""
    s = load_subject(a, root)
    frames = [f for f in s.expert.values() if f.bone in bones]
    joints = [j for j in s.joints if j.parent in bones and j.child in bones]
    names = {f.name for f in frames}
    joints = [j for j in joints if j.parent_frame in names and j.child_frame in names]
    full = Template.from_bones([(n, *s.bones[n]) for n in bones], frames=frames, joints=joints)
    full.validate()
    return decimate(full, n_vertices)


def make_target(b: str, bones: tuple[str, ...], root: str = str(LOWERLIMB_DATA)
                ) -> tuple[np.ndarray, np.ndarray]:
    """B's bones as one unlabelled mesh (vertices, faces)."""
    s = load_subject(b, root)
    verts, faces, off = [], [], 0
    for n in bones:
        v, f = s.bones[n]
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces)


LIMB = ("pelvis", "femur_r", "tibia_r", "patella_r", "talus_r", "calcn_r")


def stretched_limb(n_vertices: int = 3000) -> tuple[Template, np.ndarray]:
    """LHDL_CT's bones (``n_vertices``) and the same bones in other proportions and
    posture: ``rest`` stretched by ``Q diag(1.15, 0.85, 1.15) Q^T`` (a subject 15 % longer
    along two axes, shorter along the third), then each bone turned 6 deg about its
    centroid (the truth positions; a target is their surface)."""
    from scipy.spatial.transform import Rotation

    template = make_template("LHDL_CT", LIMB, n_vertices=n_vertices)
    Q = Rotation.random(random_state=6).as_matrix()
    x = template.rest @ (Q @ np.diag([1.15, 0.85, 1.15]) @ Q.T).T
    rng = np.random.default_rng(3)
    for b in range(template.n_bones):
        sel = template.vertex_bone == b
        c = x[sel].mean(axis=0)
        axis = rng.normal(size=3)
        R = Rotation.from_rotvec(np.radians(6.0) * axis / np.linalg.norm(axis)).as_matrix()
        x[sel] = (x[sel] - c) @ R.T + c
    return template, x


def frame_table(frames: dict, reference: dict) -> dict:
    """Errors of the evaluated joint frames: ``{joint}_mm`` and ``{joint}_deg`` (z axis)."""
    out = {}
    for joint, (name, with_axis) in JOINT_FRAMES.items():
        if name not in frames or name not in reference:
            continue
        F = np.asarray(frames[name].matrix if isinstance(frames[name], Frame) else frames[name])
        G = reference[name].matrix
        out[f"{joint}_mm"] = float(np.linalg.norm(F[:3, 3] - G[:3, 3]))
        if with_axis:
            out[f"{joint}_deg"] = float(axis_angle_error(F[:3, 2], G[:3, 2]))
    return out


def evaluate(positions: np.ndarray, template: Template, truth: dict, expert: dict) -> dict:
    """Per-bone surface metrics, their pair summary and the carried frames' errors.

    Frames are carried from ``template`` to ``positions`` by
    :func:`skelmorph.frames.carry_frames` with ``FRAME_LOCALITY`` (``frames``) and with the
    library default 0.35 (``frames_default_locality``); skelmorph's row adds the frames
    its result returns (``frames_returned``: carried with the bones un-posed first,
    :func:`skelmorph.frames.with_positions` ``posed=True``).
    """
    rows = per_bone_surface_metrics(positions, template, truth)
    return {"bones": rows, "summary": summarise(rows),
            "frames": frame_table(carry_frames(template, positions, locality=FRAME_LOCALITY),
                                  expert),
            "frames_default_locality": frame_table(carry_frames(template, positions), expert)}


# ============================================================================ peers
# Peers measured beside skelmorph on the same inputs, from the same start. Each takes
# ``(template, target_vertices, target_faces, start)`` where ``start`` is the 4x4
# whole-skeleton similarity transform found by skelmorph's automatic initial alignment
# (the same for every method, as in ../shared/design/landscape.md), and returns registered
# template positions (N, 3) in mm:
# * ``rigid_icp_skeleton``: trimesh.registration.icp on the whole skeleton, with scale;
# * ``rigid_icp_per_bone``: the same start, then trimesh ICP of each bone on its own;
# * ``nricp``: trimesh.registration.nricp_amberg on the whole skeleton (one mesh), with
#   degenerate faces removed first (it crashes on them) and a tuned step schedule.


def rigid_icp_skeleton(template, tv, tf, start, iterations=40):
    from trimesh.registration import icp

    x = apply(start, template.rest)
    T, _, _ = icp(x, tv, max_iterations=iterations, reflection=False, scale=True)
    return apply(T, x)


def rigid_icp_per_bone(template, tv, tf, start, iterations=40):
    from trimesh.registration import icp

    x = rigid_icp_skeleton(template, tv, tf, start, iterations)
    out = x.copy()
    for b in range(template.n_bones):
        vid = template.vertex_bone == b
        T, _, _ = icp(x[vid], tv, max_iterations=iterations, reflection=False, scale=False)
        out[vid] = apply(T, x[vid])
    return out


def nricp(template, tv, tf, start):
    import trimesh
    from trimesh.registration import nricp_amberg

    x = rigid_icp_skeleton(template, tv, tf, start)
    area = template.face_areas(x)
    faces = template.faces[area > 1e-9]
    src = trimesh.Trimesh(x, faces, process=False)
    tgt = trimesh.Trimesh(tv, tf, process=False)
    diag = float(np.linalg.norm(np.ptp(tv, axis=0)))
    steps = [[0.02, 0, 0.5, 10], [0.007, 0, 0.5, 10], [0.002, 0, 0.0, 10]]
    try:
        out = nricp_amberg(src, tgt, steps=steps, distance_threshold=0.05 * diag)
    except Exception as exc:  # noqa: BLE001 - a peer failing is a result, not a crash
        print(f"  nricp failed: {exc}")
        return x
    return np.asarray(out)


PEERS = {
    "rigid ICP + scale (skeleton)": rigid_icp_skeleton,
    "per-bone rigid ICP": rigid_icp_per_bone,
    "trimesh nricp_amberg": nricp,
}


# ============================================================================ cohorts
#: The five bones every lower-limb subject has (TLEM2_CT has no pelvis).
LL_BONES = ["femur_r", "tibia_r", "patella_r", "talus_r", "calcn_r"]
MODE_NAMES = ["elongation", "thickening", "bumps"]


def generating_modes(template, *, seed: int = 0) -> np.ndarray:
    """Three displacement fields (3, N, 3) acting on the template's rest shape.

    0. elongation: each bone stretched along its longest principal axis about its
       centroid, ``((x - c)·a) a``;
    1. thickening: the same across the other two axes, ``(x - c) - ((x - c)·a) a``;
    2. a smooth non-affine field: on every bone two Gaussian bumps (random vertex,
       random direction, width 0.4 x the bone's size), so that per-bone alignment does
       not remove it.

    Each is scaled so that its part left by per-bone rigid alignment
    (:func:`skelmorph.statistics.without_bone_motion`) has unit area-weighted RMS: a
    coefficient is the observable shape change in mm.
    """
    from skelmorph.simulate.subject import smooth_field

    x, vb = template.rest, template.vertex_bone
    along, across = np.zeros_like(x), np.zeros_like(x)
    for b in range(template.n_bones):
        idx = vb == b
        r = x[idx] - x[idx].mean(axis=0)
        a = np.linalg.svd(r, full_matrices=False)[2][0]
        along[idx] = (r @ a)[:, None] * a
        across[idx] = r - along[idx]
    rng = np.random.default_rng(seed)
    smooth = np.zeros_like(x)
    for b in range(template.n_bones):
        idx = np.flatnonzero(vb == b)
        pick = rng.choice(idx, 2)
        disp = rng.normal(size=(2, 3))
        disp /= np.linalg.norm(disp, axis=1, keepdims=True)
        width = 0.4 * float(np.ptp(x[idx], axis=0).max())
        smooth[idx] = smooth_field(x[idx], x[pick], np.full(2, width), disp)
    from skelmorph.statistics import without_bone_motion

    fields = np.stack([along, across, smooth])
    w = template.vertex_masses()
    w /= w.sum()
    seen = without_bone_motion(fields, x, vb, w)  # what per-bone alignment keeps
    return fields / np.sqrt(np.einsum("n,knj,knj->k", w, seen, seen))[:, None, None]


def mode_subjects(template, n: int, *, amplitudes=(1.0, 0.7, 0.5), pose_fraction=0.3,
                  seed: int = 1, **subject_kw):
    """``n`` synthetic subjects ``rest + Σ c_k g_k`` (``c_k ~ N(0, amplitude_k²)``, mm), posed
    at ``pose_fraction`` of random within-limit joint rotations, imaged by
    :func:`~skelmorph.simulate.synthetic_subject` (no extra random morphology).
    Returns (subjects, coefficients (n, 3), fields (3, N, 3))."""
    from skelmorph.simulate import synthetic_subject
    from skelmorph.simulate.subject import random_joint_rotvecs

    fields = generating_modes(template)
    rng = np.random.default_rng(seed)
    coeffs = rng.normal(size=(n, len(fields))) * np.asarray(amplitudes)
    subjects = []
    for s, c in enumerate(coeffs):
        shaped = with_positions(template, template.rest + np.tensordot(c, fields, 1))
        rotvecs = pose_fraction * random_joint_rotvecs(template, rng, "within")
        subjects.append(synthetic_subject(shaped, seed=100 + s, pose=rotvecs,
                                          scale_range=(1.0, 1.0), smooth_amplitude_mm=0.0,
                                          **subject_kw))
    return subjects, coeffs, fields


# ============================================================================ meshes


def join_decimated(meshes, keep: float, scale: float, min_vertices: int = 40):
    """Concatenate trimesh ``meshes``, each decimated to ``keep`` of its vertices (at least
    ``min_vertices``; fast-simplification) and scaled by ``scale`` (to mm).

    Returns ``(V (N, 3) mm, F (M, 3), labels (N,))``, one label per mesh. Used by
    ``tests/test_deform.py`` and ``benchmarks/bench_deform.py``.
    """
    import fast_simplification
    import trimesh

    V, F, L = [], [], []
    off = 0
    for b, m in enumerate(meshes):
        v, f = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces)
        want = max(int(round(len(v) * keep)), min_vertices)
        if want < len(v):
            v, f = fast_simplification.simplify(v, f, target_reduction=1.0 - want / len(v))
        mm = trimesh.Trimesh(v * scale, f, process=True)
        V.append(np.asarray(mm.vertices))
        F.append(np.asarray(mm.faces) + off)
        L.append(np.full(len(mm.vertices), b))
        off += len(mm.vertices)
    return np.concatenate(V), np.concatenate(F), np.concatenate(L)


def masses_of(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Lumped vertex masses (mm^2): a third of each adjacent triangle's area (as
    :meth:`skelmorph.model.Template.vertex_masses`)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    m = np.bincount(F.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(V))
    m[m <= 0] = m[m > 0].min() * 1e-3
    return m


def fast_personalise_config(folder: Path) -> Path:
    """The lowerlimb preset, shortened (8 iterations a level, three cluster levels), as a
    TOML in ``folder``: the ``skelmorph personalise`` tests' schedule."""
    cfg = Path(folder) / "fast.toml"
    cfg.write_text('[initial]\nmethod = "inertia"\n[schedule]\npose = false\n'
                   'frame_locality = 0.1\nmax_iterations = 8\n'
                   '[[levels]]\nkind = "skeleton"\n[[levels]]\nkind = "bones"\n'
                   + "".join(f'[[levels]]\nkind = "clusters"\ncluster_size_relative = {c}\n'
                             for c in (0.3, 0.1, 0.04)))
    return cfg


def opensim_model_or_skip(name: str) -> Path:
    """The path of OpenSim's model ``name`` (:func:`skelmorph.datasets.opensim_model`), or
    the test skips (fails with ``SKELMORPH_REQUIRE_OPENSIM_MODELS=1``) when it is not at hand."""
    import pytest

    from skelmorph import datasets

    try:
        return datasets.opensim_model(name)
    except TemplateError as exc:
        if os.environ.get("SKELMORPH_REQUIRE_OPENSIM_MODELS") == "1":
            pytest.fail(str(exc))
        pytest.skip(str(exc))
