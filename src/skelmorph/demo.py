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
    from .registration import register
    from .results.folder import print_summary, write_registration

    t0 = time.perf_counter()
    template, subject, cached = demo_inputs(seed)
    t1 = time.perf_counter()
    if not quiet:
        print(f"template: MyoHand, {template.n_bones} bones, {template.n_vertices} vertices, "
              f"{len(template.joints)} joints")
        made = ("read from the cache" if cached else "made") + f" in {t1 - t0:.1f} s"
        print(f"subject:  fused surface of {len(subject.target_vertices)} vertices "
              f"({made}, seed {seed})")
    target = (subject.target_vertices, subject.target_faces)
    result = register(template, target, progress=not quiet if progress is None else progress)
    metrics = write_registration(result, target, output, truth=subject)
    if not quiet:
        print_summary(result, metrics)
        print(f"wrote {output}/ (model/, meshes/, metrics.json, before_after.png, "
              "convergence.png)")
    return result, metrics


def demo_inputs(seed: int = 0):
    """The demo's template (MyoHand decimated to :data:`DEMO_VERTICES`) and synthetic
    subject for ``seed``, and whether the subject came from the disk cache.

    Both are deterministic functions of the seed and the code, so both are kept in the
    user's cache (:func:`skelmorph.fsutil.disk_cached`, keyed on the code): building them
    takes ~3.5 s on a 2-core machine (MyoHand 1.9 s, the subject 1.6 s), reading them
    0.1 s. The registration itself is never cached.
    """
    import numpy as np

    from . import datasets
    from .fsutil import disk_cached, read_pickle, write_pickle
    from .simulate import synthetic_subject
    from .simulate.subject import random_joint_rotvecs

    template = datasets.myohand(DEMO_VERTICES)
    built = []

    def build():
        pose = DEMO_POSE_FRACTION * random_joint_rotvecs(template, np.random.default_rng(seed))
        built.append(True)
        return synthetic_subject(template, seed=seed, pose=pose)

    subject = disk_cached(f"demo/subject-{DEMO_VERTICES}-seed{int(seed)}", build,
                          write_pickle, read_pickle, suffix=".pickle")
    return template, subject, not built
