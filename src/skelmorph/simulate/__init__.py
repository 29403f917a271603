"""Synthetic subjects (and, elsewhere in this package, image phantoms) made from real meshes.

:func:`synthetic_subject` morphs, poses and "images" a template into a target surface
with exact ground truth; :func:`fuse_surfaces` fuses bone surfaces the way CT
thresholding does.
"""

from . import subject
from .subject import *  # noqa: F403  (the public names of subject.py, listed once there)

__all__ = list(subject.__all__)
