"""Readers and writers, one module per outside format, and a dispatch by file name.

=================  =========================================  ==========================
what               path                                       module
=================  =========================================  ==========================
native template    a folder with ``skeleton.json``            :mod:`.native`
MuJoCo MJCF        ``*.xml`` / ``*.mjcf``                     :mod:`.mjcf`
OpenSim            ``*.osim`` (3.3 and 4.x)                   :mod:`.opensim`
bone meshes        a folder of STL/PLY/OBJ/OFF/VTP, one each  :mod:`.meshes`
labelled mesh      one ``*.vtp``/``*.ply`` with a bone label  :mod:`.meshes`
=================  =========================================  ==========================

Built-in names: ``myohand``, ``myoleg`` and ``dog`` load the real models that PyPI packages ship
(:mod:`skelmorph.datasets`).

:func:`load_target` reads a registration target: a mesh file, or any model with its bones
merged. :func:`load_mesh` / :func:`save_mesh` (from :mod:`.meshes`) read and write one
triangle mesh.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..model import Template, TemplateError
from . import meshes
from .meshes import load_mesh, save_mesh

__all__ = ["BUILTIN", "MESH_SUFFIXES", "load", "load_mesh", "load_target", "meshes", "save",
           "save_mesh"]

MESH_SUFFIXES = {".stl", ".ply", ".obj", ".off", ".vtp"}
BUILTIN = ("myohand", "myoleg", "dog")


def load(path: str | Path, **kwargs) -> Template:
    """Load a template from any supported path (see the module table), in mm."""
    from . import native

    if str(path) in BUILTIN:
        from .. import datasets

        return getattr(datasets, str(path))(**kwargs)
    p = Path(path)
    if not p.exists():
        raise TemplateError(
            f"{p} does not exist (give a model folder, .osim, MJCF .xml, a mesh, "
            f"or one of {', '.join(BUILTIN)})"
        )
    if native.is_native(p):
        return native.load_native(p)
    suffix = p.suffix.lower()
    if suffix in (".xml", ".mjcf"):
        from .mjcf import load_mjcf

        return load_mjcf(p, **kwargs)
    if suffix == ".osim":
        from .opensim import load_osim

        # Real .osim files often list geometry that was never shipped (soft tissue):
        # warn and go on, unless the caller asks for an error.
        kwargs.setdefault("missing_geometry", "warn")
        return load_osim(p, **kwargs)
    if p.is_dir():
        return meshes.load_bones(p, **kwargs)
    if suffix in MESH_SUFFIXES:
        try:
            return meshes.load_labelled_mesh(p, **kwargs)
        except TemplateError:
            return meshes.load_bones({p.stem: p}, **kwargs)
    raise TemplateError(
        f"cannot tell the format of {p}: use a model folder, .osim, .xml (MJCF) or a mesh"
    )


def save(template: Template, path: str | Path) -> Path:
    """Save a template; the format follows the path (a folder = native)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in (".xml", ".mjcf"):
        from .mjcf import save_mjcf

        return save_mjcf(template, p)
    if suffix == ".osim":
        from .opensim import save_osim

        return save_osim(template, p)
    if suffix in MESH_SUFFIXES:
        raise TemplateError(
            f"{p}: a single mesh file cannot hold a skeleton; give a folder (native format)"
        )
    if suffix:
        raise TemplateError(
            f"{p}: unknown model suffix {p.suffix!r}; write a folder (native, no suffix), "
            ".osim (OpenSim) or .xml (MJCF)"
        )
    from .native import save_native

    return save_native(template, p)


def load_target(path: str | Path, length_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A registration target surface ``(vertices (M, 3) mm, faces (K, 3))``: a mesh file
    (its units times ``length_scale`` give mm: 1000 for metres), or any model :func:`load`
    reads, its bones merged (unlabelled; models carry their own units)."""
    p = Path(path)
    if p.suffix.lower() in MESH_SUFFIXES and p.is_file():
        return load_mesh(p, length_scale=length_scale)
    if length_scale != 1.0:
        raise TemplateError(f"{p}: a length scale (units) applies to a mesh file; models "
                            "carry their own units")
    t = load(path)
    return t.rest, t.faces
