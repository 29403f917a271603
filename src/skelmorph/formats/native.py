"""skelmorph's own template format: a folder a person can read and edit without the library.

::

    MODEL/                      (any folder name; ``.skm`` suffix recommended)
      skeleton.json             the description below (UTF-8 JSON)
      bones/000_<name>.ply      one binary PLY (float64 vertices) per bone, rest positions, mm
      current/000_<name>.ply    only when current positions differ from rest
      surfaces/000_<name>.ply   soft tissues and other non-bone surfaces

``skeleton.json`` (format ``skelmorph-template``, version 1)::

    {"format": "skelmorph-template", "version": 1, "units": "mm",
     "bones":   [{"name": "femur_r", "mesh": "bones/000_femur_r.ply"}, ...],
     "frames":  [{"name": ..., "bone": ..., "kind": "joint",
                  "origin": [x, y, z], "axes": [[x axis], [y axis], [z axis]]}, ...],
     "joints":  [{"name": ..., "parent": ..., "child": ...,
                  "parent_frame": ..., "child_frame": ...,
                  "limits": {"angles_deg": [[a+, a-], [b+, b-], [c+, c-]],
                             "angles_rad": [...same in radians...], "shift_mm": 0.5},
                  "dofs": ["flexion", null, null]}, ...],
     "surfaces": [{"name": "skin", "mesh": "surfaces/000_skin.ply"}],
     "metadata": {...}}

Frame ``axes`` are the frame's x, y, z axes in world coordinates (the columns of the
rotation). Limits: ``angles_rad`` keeps round trips exact; when a person edits
``angles_deg`` so that the two disagree (by more than 1e-9 rad), the degrees win.
Numbers are written with 17 significant digits, so a save/load round trip is exact.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..fsutil import atomic_directory, to_jsonable
from ..model import FORMAT_VERSION, Frame, Joint, JointLimits, Surface, Template, TemplateError
from .meshes import load_mesh, save_mesh

FORMAT_NAME = "skelmorph-template"
DESCRIPTION = "skeleton.json"


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[:60] or "bone"


def is_native(path: str | Path) -> bool:
    p = Path(path)
    return (p.is_dir() and (p / DESCRIPTION).is_file()) or (p.name == DESCRIPTION and p.is_file())


def save_native(template: Template, path: str | Path) -> Path:
    """Write ``template`` as a native model folder (atomically: all or nothing)."""
    template.validate()
    with atomic_directory(path, marker=DESCRIPTION) as tmp:
        bones, surfaces = [], []
        write_current = not np.array_equal(template.current, template.rest)
        for b, name in enumerate(template.bone_names):
            rel = f"bones/{b:03d}_{_safe(name)}.ply"
            v, f = template.bone_mesh(b)
            save_mesh(tmp / rel, v, f)
            entry = {"name": name, "mesh": rel}
            if write_current:
                cur = f"current/{b:03d}_{_safe(name)}.ply"
                save_mesh(tmp / cur, template.current[template.bone_vertices(b)], f)
                entry["current_mesh"] = cur
            bones.append(entry)
        for i, s in enumerate(template.surfaces):
            rel = f"surfaces/{i:03d}_{_safe(s.name)}.ply"
            save_mesh(tmp / rel, s.vertices, s.faces)
            surfaces.append({"name": s.name, "mesh": rel})
        frames = [
            {"name": f.name, "bone": f.bone, "kind": f.kind,
             "origin": f.origin.tolist(), "axes": f.rotation.T.tolist()}
            for f in template.frames.values()
        ]
        joints = [
            {"name": j.name, "parent": j.parent, "child": j.child,
             "parent_frame": j.parent_frame, "child_frame": j.child_frame,
             "limits": {"angles_deg": j.limits.degrees.tolist(),
                        "angles_rad": j.limits.angles.tolist(),
                        "shift_mm": j.limits.shift if np.isfinite(j.limits.shift) else "inf"},
             "dofs": list(j.dofs)}
            for j in template.joints
        ]
        doc = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "units": template.units,
               "bones": bones, "frames": frames, "joints": joints, "surfaces": surfaces,
               "metadata": to_jsonable(template.metadata)}
        (tmp / DESCRIPTION).write_text(json.dumps(doc, indent=1), encoding="utf-8")
    return Path(path)


def _numbers(value, shape: tuple[int, ...], where: str, desc: Path) -> np.ndarray:
    """``value`` as a float array of ``shape``, or a one-line :class:`TemplateError`."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != shape:
        want = " x ".join(map(str, shape))
        raise TemplateError(f"{desc}: {where} must be {want} numbers, got {str(value)[:40]!r}")
    return arr


def load_native(path: str | Path) -> Template:
    """Read a native model folder (or its ``skeleton.json``)."""
    p = Path(path)
    desc = (p.parent if p.name == DESCRIPTION else p) / DESCRIPTION
    try:
        return _load_native(path)
    except KeyError as exc:
        raise TemplateError(f"{desc}: an entry lacks the key {exc.args[0]!r}") from None
    except (TypeError, AttributeError) as exc:
        raise TemplateError(f"{desc}: an entry has the wrong type ({exc})") from None


def _load_native(path: str | Path) -> Template:
    p = Path(path)
    folder = p.parent if p.name == DESCRIPTION else p
    desc = folder / DESCRIPTION
    if not desc.is_file():
        raise TemplateError(f"{folder} is not a skelmorph model: {DESCRIPTION} not found in it")
    try:
        doc = json.loads(desc.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise TemplateError(f"{desc} is not valid JSON: {exc}") from None
    if doc.get("format") != FORMAT_NAME:
        raise TemplateError(f"{desc} is not a {FORMAT_NAME} description")
    if int(doc.get("version", 0)) > FORMAT_VERSION:
        raise TemplateError(
            f"{desc} has format version {doc['version']}; this skelmorph reads up to "
            f"{FORMAT_VERSION}: upgrade skelmorph"
        )
    if doc.get("units", "mm") != "mm":
        raise TemplateError(f"{desc} declares units {doc.get('units')!r}; expected 'mm'")
    bones, currents = [], []
    for entry in doc["bones"]:
        v, f = load_mesh(folder / entry["mesh"], clean=False, check_units=False)
        bones.append((entry["name"], v, f))
        if "current_mesh" in entry:
            cur, _ = load_mesh(folder / entry["current_mesh"], clean=False, check_units=False)
            currents.append(cur)
    frames = []
    for fr in doc.get("frames", []):
        M = np.eye(4)
        where = f"frame {fr['name']!r}"
        M[:3, :3] = _numbers(fr["axes"], (3, 3), f"{where} axes", desc).T
        M[:3, 3] = _numbers(fr["origin"], (3,), f"{where} origin", desc)
        frames.append(Frame(fr["name"], fr["bone"], M, fr.get("kind", "joint")))
    joints = []
    for j in doc.get("joints", []):
        lim = j.get("limits", {})
        where = f"joint {j['name']!r} limits"
        deg = _numbers(lim.get("angles_deg", np.full((3, 2), 180.0)), (3, 2),
                       f"{where} angles_deg", desc)
        rad = _numbers(lim.get("angles_rad", np.radians(deg)), (3, 2), f"{where} angles_rad",
                       desc)
        if np.abs(np.radians(deg) - rad).max() > 1e-9:
            rad = np.radians(deg)  # a person edited the degrees
        shift = lim.get("shift_mm", "inf")
        try:
            shift = float(shift)
        except (TypeError, ValueError):
            raise TemplateError(f"{desc}: {where} shift_mm must be a number (mm) or \"inf\", "
                                f"got {shift!r}") from None
        joints.append(Joint(j["name"], j["parent"], j["child"], j["parent_frame"],
                            j["child_frame"], JointLimits(rad, float(shift)),
                            list(j.get("dofs", [None, None, None]))))
    surfaces = [Surface(s["name"], *load_mesh(folder / s["mesh"], clean=False, check_units=False))
                for s in doc.get("surfaces", [])]
    t = Template.from_bones(bones, frames, joints, surfaces=surfaces,
                            metadata=doc.get("metadata", {}), units=doc.get("units", "mm"))
    if currents:
        t.current = np.concatenate(currents)
    return t.validate()
