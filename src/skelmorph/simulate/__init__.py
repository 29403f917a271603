"""Synthetic subjects (and, elsewhere in this package, image phantoms) made from real meshes.

:func:`synthetic_subject` morphs, poses and "images" a template into a target surface
with exact ground truth; :func:`fuse_surfaces` fuses bone surfaces the way CT
thresholding does.
"""

from .subject import (
    SyntheticSubject,
    decimate_closed,
    fuse_surfaces,
    make_manifold,
    random_joint_rotvecs,
    smooth_field,
    synthetic_subject,
    taubin_smooth,
    voxelize,
)

__all__ = [
    "SyntheticSubject",
    "decimate_closed",
    "fuse_surfaces",
    "make_manifold",
    "random_joint_rotvecs",
    "smooth_field",
    "synthetic_subject",
    "taubin_smooth",
    "voxelize",
]
