"""The embedded default job: MyoHand registered onto a synthetic, CT-like subject.

The subject is made from the real MyoHand meshes (:mod:`skelmorph.simulate`): another
pose within the joint limits, another morphology (non-uniform scaling and a smooth
deformation), all bones fused into one surface the way CT thresholding does
(voxelised, marching cubes, smoothing, decimation) and noise. The ground truth is
known, so the demo prints the true accuracy beside the timings, and writes pictures.
"""

from __future__ import annotations

import time
from pathlib import Path

#: Template resolution: the paper's hand had 7,218 vertices; MyoHand has 57k.
DEMO_VERTICES = 7200
#: Subject pose: this fraction of a random pose on the joint-limit surface.
DEMO_POSE_FRACTION = 0.3


def run_demo(output: str | Path = "skelmorph-demo", *, seed: int = 0, quiet: bool = False,
             progress=None):
    """Run the demo; returns (result, metrics). ``progress``: what the registration reports
    (see :func:`skelmorph.registration.register`; default: a bar unless ``quiet``)."""
    import numpy as np

    from . import datasets
    from .registration import register
    from .results.folder import print_summary, write_registration
    from .simulate import synthetic_subject
    from .simulate.subject import random_joint_rotvecs

    t0 = time.perf_counter()
    template = datasets.decimate(datasets.myohand(), DEMO_VERTICES)
    pose = DEMO_POSE_FRACTION * random_joint_rotvecs(template, np.random.default_rng(seed))
    subject = synthetic_subject(template, seed=seed, pose=pose)
    t1 = time.perf_counter()
    if not quiet:
        print(f"template: MyoHand, {template.n_bones} bones, {template.n_vertices} vertices, "
              f"{len(template.joints)} joints")
        print(f"subject:  fused surface of {len(subject.target_vertices)} vertices "
              f"(made in {t1 - t0:.1f} s, seed {seed})")
    target = (subject.target_vertices, subject.target_faces)
    result = register(template, target, progress=not quiet if progress is None else progress)
    metrics = write_registration(result, target, output, truth=subject)
    if not quiet:
        print_summary(result, metrics)
        print(f"wrote {output}/ (model/, meshes/, metrics.json, before_after.png, "
              "convergence.png)")
    return result, metrics
