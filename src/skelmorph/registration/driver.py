"""The registration driver: coarse to fine over the levels of the schedule.

``register(template, target)`` warps a template onto a target surface (method.md 7):

1. the start (:mod:`.start`): a similarity of the whole skeleton, by default followed by
   the joint search within the limits, so a subject in another pose starts posed;
2. the levels, coarse to fine (``[[levels]]``; kinds in :mod:`.levels`). At each level::

       v = correspondences(x)               (skelmorph.correspond; per-level kappa, blend)
       x = level.fit(x + v)                 (the level's model)

   until the mean displacement ``mean |x_new - x|`` falls below ``schedule.tolerance``
   (mm); then plasticity ``xr <- xr + p (x - xr)`` (frames follow ``xr``) and, after the
   levels that declare it, the constrained pose (:func:`skelmorph.pose.constrain_positions`);
   after them (and the re-seeding), with ``schedule.contact_refine``, the vertices at a
   contact of two bones the target shows as two parts whose closest target point their
   bone does not claim are put on their own bone's territory
   (:meth:`skelmorph.correspond.surface.SurfaceCorrespondences.contact_refined`);
3. the result: the template at ``x``, its frames carried with the bones un-posed first
   (joint states are pose, not shape: :func:`skelmorph.frames.with_positions`
   ``posed=True``), each joint's child frame then put within the limits
   (:func:`skelmorph.pose.place_frames_within_limits`); the vertices keep the fit;
4. its verdict, without ground truth (:mod:`skelmorph.verdict`): per bone ok / suspect /
   failed with the reasons, failed when the result is farther from the target than the
   start.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..correspond.surface import CorrespondenceOptions
from ..frames import with_positions
from ..geometry.rigid import per_label_kabsch
from ..mirror import lateral_axis, mirrored, reflection
from ..model import Template, TemplateError
from ..pose import constrain_positions, place_frames_within_limits
from ..statistics import regularised_goals
from ..verdict import assess, match_tolerance, other_bone_contact
from .config import automatic_schedule, load_config
from .level import Level, RegistrationState
from .levels import LEVELS
from .pose_search import PoseSearch, PoseSearchOptions
from .reseed import reseed_captured
from .result import RegistrationResult
from .start import initial_placement, starting_state
from .target import Target, bone_scale, surface_target


def register(
    template: Template,
    target: tuple[np.ndarray, np.ndarray] | Any = None,
    config: str | Path | dict | None = None,
    *,
    correspondences: Callable | None = None,
    target_labels: np.ndarray | None = None,
    initial_transform: np.ndarray | None = None,
    shape_model: Any = None,
    progress: bool | Callable[[dict], None] = False,
) -> RegistrationResult:
    """Warp ``template`` onto a target and return a :class:`RegistrationResult`.

    Parameters
    ----------
    template : the generic skeleton (mm), validated first.
    target : ``(vertices (M,3) mm, faces (K,3))`` or any object with ``vertices`` and
        ``faces`` attributes (trimesh.Trimesh, a synthetic subject). May be None when
        ``correspondences`` is given.
    config : a TOML path, preset name or dict over the defaults (``skelmorph config``);
        None: chosen from the template (:func:`skelmorph.registration.config.automatic_schedule`:
        the long-bone preset for lower limbs, the defaults for hands and the dog), named in
        ``result.schedule``.
    correspondences : instead of a surface, any callable ``(positions (N,3), progress
        in [0, 1]) -> matches`` with ``displacement (N,3)``, ``valid (N,)`` and
        ``residual`` (mm), e.g. image correspondences along normals
        (:mod:`skelmorph.correspond.image`). The start is then ``identity`` (physical
        coordinates) unless ``initial_transform`` is given; ``search`` levels are skipped.
    target_labels : optional (M,) template bone index per target vertex (-1 = unknown).
    initial_transform : optional 4x4 similarity to use instead of the automatic start.
    shape_model : a :class:`skelmorph.statistics.ShapeModel` of this template: its
        projection regularises the goals (configuration section ``[statistics]``).
    progress : True for a progress bar, or a callable receiving each history row.
    """
    t_start = time.perf_counter()
    template.validate()
    schedule = "given"
    if config is None:
        schedule, why = automatic_schedule(template)
        config = None if schedule == "default" else schedule
        schedule = f"{schedule} (automatic: {why})"
    cfg = load_config(config)
    target_input = target
    target = _target(template, target, correspondences, target_labels, cfg)
    if correspondences is not None and initial_transform is None:
        cfg["initial"]["method"] = "identity"
    level_options = target.correspondences.options if correspondences is None else None
    scale_mm = bone_scale(template)
    searcher = _searcher(template, target, scale_mm, cfg) if target.has_surface else None

    t0 = time.perf_counter()
    start = initial_placement(template, target, cfg["initial"], searcher, initial_transform)
    mirror = None
    if start.mirrored and cfg["initial"]["mirror"] == "auto":  # the other side: mirror it
        template, mirror = mirrored(template), reflection(lateral_axis(template),
                                                            template.rest.mean(axis=0))
        target = _target(template, target_input, correspondences, target_labels, cfg)
        searcher = _searcher(template, target, scale_mm, cfg)
        start = dataclasses.replace(
            initial_placement(template, target, {**cfg["initial"], "mirror": "refuse"},
                              searcher), mirrored=(
                f"{start.mirrored}: registered the template mirrored (skelmorph.mirror; "
                "initial.mirror = 'refuse' fails instead)"))
    t_init = time.perf_counter() - t0
    state = starting_state(template, start, cfg, scale_mm, searcher)
    if target.has_surface:
        state.bone_target_parts = target.correspondences.bone_target_parts
    start_positions = state.x.copy()

    t_levels = time.perf_counter()
    history: list[dict] = []
    report = _progress_reporter(progress, cfg)
    run = functools.partial(_run_level, state=state, target=target, history=history,
                            report=report, level_options=level_options,
                            shape_model=shape_model, n_levels=len(cfg["levels"]))
    for li, spec in enumerate(cfg["levels"]):
        run(LEVELS[spec["kind"]](spec), li)
    verdict = _reseed(state, target, start_positions, run, history) \
        if target.has_surface else None
    if target.has_surface and state.schedule["contact_refine"] and _contact_refine(
            state, target, history):
        verdict = None  # made anew on the refined positions
    report(None)

    result = _result(state, start, start_positions, target, history, t_start, t_init,
                     t_levels, verdict, refuse_mirrored=mirror is None)
    result.schedule, result.mirror = schedule, mirror
    return result


def _run_level(level: Level, li: int, *, state: RegistrationState, target: Target,
               history: list[dict], report: Callable, level_options: Any, shape_model: Any,
               n_levels: int) -> None:
    """One level: build; iterate (correspondences, goals, fit, row) to convergence; finish
    (plasticity, frames follow); then the constrained pose when the level declares it."""
    _level_correspondences(target.correspondences, level_options, level)
    t_build = time.perf_counter()
    if not level.build(state):
        return
    build_ms = 1e3 * (time.perf_counter() - t_build)
    n_it = level.iterations(state)
    for it in range(n_it):
        row = _iterate(state, level, target.correspondences, shape_model,
                       progress=(li + it / n_it) / n_levels)
        row.update(level=li, kind=level.kind, iteration=it)
        if it == 0:
            row["cluster_build_ms"] = build_ms
        history.append(row)
        report(row)
        if row["mean_displacement"] < state.schedule["tolerance"]:
            break
    level.finish(state)
    if state.pose_on and level.pose_follows():
        tp = time.perf_counter()
        state.x, state.pose_result = constrain_positions(state.work, state.x, state.masses)
        state.take_rest(level.plasticity(state))
        history[-1]["pose_ms"] = 1e3 * (time.perf_counter() - tp)
        history[-1]["joints_valid"] = bool(np.all(state.pose_result.valid))


def _reseed(state: RegistrationState, target: Target, start_positions: np.ndarray,
            run: Callable, history: list[dict]):
    """The verdict of the levels' result; with ``schedule.reseed``, the bones it finds not
    in their place or not their shape re-seeded (:func:`.reseed.reseed_captured`), each
    hypothesis refitted by the last ``schedule.reseed_levels`` levels and kept only when
    their verdict improves (the kept rows marked ``reseeded``). Returns the verdict."""
    def verdict_of(x: np.ndarray, reseeded: tuple[str, ...] = ()):
        return assess(state.template, x, target.vertices, target.faces,
                      start_positions=start_positions,
                      target_bvh=target.correspondences.target_bvh, reseeded=reseeded)

    verdict = verdict_of(state.x)
    if not state.schedule["reseed"]:
        return verdict
    levels = state.config["levels"]
    last = range(max(len(levels) - int(state.schedule["reseed_levels"]), 0), len(levels))

    def refit(positions: np.ndarray, group: tuple[str, ...]):
        saved = (state.x, state.xr, state.work, state.aligned, state.pose_result, len(history))
        state.x = positions
        state.take_rest(1.0)
        for li in last:
            run(LEVELS[levels[li]["kind"]](levels[li]), li)
        done = (state.x, state.xr, state.work, state.aligned, state.pose_result,
                history[saved[-1]:])
        state.x, state.xr, state.work, state.aligned, state.pose_result = saved[:5]
        del history[saved[-1]:]

        def commit() -> None:
            state.x, state.xr, state.work, state.aligned, state.pose_result, rows = done
            for row in rows:
                row["reseeded"] = True
            history.extend(rows)

        return done[0], verdict_of(done[0], group), commit

    _, verdict, moved = reseed_captured(
        state.template, state.x, target.vertices, target.faces, verdict, refit=refit,
        target_bvh=target.correspondences.target_bvh)
    for row in history:
        if row.get("reseeded") is True:
            row["reseeded"] = moved
    state.reseeded = tuple(moved)
    return verdict


def _contact_refine(state: RegistrationState, target: Target, history: list[dict]) -> bool:
    """``schedule.contact_refine``: the vertices within the match tolerance ``tol``
    (:func:`skelmorph.verdict.match_tolerance`) of another bone that lies on another
    target part than theirs (``bone_target_parts``: on one fused part no territory is
    seen) whose closest target point their bone does not claim put on their own bone's
    territory, each moved at most ``tol``
    (:meth:`~skelmorph.correspond.surface.SurfaceCorrespondences.contact_refined`);
    True when any moved (counted in the last history row, ``contact_refined``)."""
    tol = match_tolerance(target.vertices, target.faces)
    dist, _, other = other_bone_contact(state.template, state.x, tol)
    part = target.correspondences.bone_target_parts(state.x)
    # where the target joins the two bones into one part, no territory of theirs is seen
    near = (dist <= tol) & (part[state.template.vertex_bone] != part[other])
    state.x, moved = target.correspondences.contact_refined(state.x, near, tol)
    if history:
        history[-1]["contact_refined"] = int(moved.sum())
    return bool(moved.any())


def _result(state: RegistrationState, start: Any, start_positions: np.ndarray, target: Target,
            history: list[dict], t_start: float, t_init: float, t_levels: float,
            verdict: Any = None, refuse_mirrored: bool = True) -> RegistrationResult:
    """The registered template (frames carried un-posed, then within the limits) and its
    verdict (:func:`skelmorph.verdict.assess`, on a target surface): failed when the start
    found the target mirrored and ``refuse_mirrored``, else noting the mirror."""
    template, x = state.template, state.x
    t_final = time.perf_counter()
    result_template = with_positions(template, x, posed=True, locality=state.locality)
    pose_result = state.pose_result
    if state.pose_on:
        pose_result = place_frames_within_limits(result_template, x, state.masses)
    t_final = time.perf_counter() - t_final
    result_template.metadata = dict(template.metadata)
    result_template.metadata["registration"] = {"target": target.report}
    bone_T = per_label_kabsch(template.rest, x, template.vertex_masses(),
                              template.vertex_bone, template.n_bones)
    t_verdict = time.perf_counter()
    if target.has_surface and verdict is None:
        verdict = assess(template, x, target.vertices, target.faces,
                         start_positions=start_positions,
                         target_bvh=target.correspondences.target_bvh,
                         reseeded=state.reseeded)
    if verdict is not None and start.mirrored and refuse_mirrored:
        verdict.reasons.append(f"{start.mirrored}: register a template of the same side "
                               "(initial.mirror = 'auto' mirrors it)")
        verdict.status = "failed"
    elif verdict is not None and start.mirrored:
        verdict.notes.append(start.mirrored)
    t_verdict = time.perf_counter() - t_verdict
    timings = {
        "initial_alignment_s": t_init,
        "levels_s": time.perf_counter() - t_levels - t_final - t_verdict,
        "final_pose_s": t_final,
        "verdict_s": t_verdict,
        "total_s": time.perf_counter() - t_start,
    }
    return RegistrationResult(
        template=result_template, source=template, bone_transforms=bone_T,
        initial_transform=start.matrix, history=history, pose=pose_result,
        config=state.config, timings=timings, verdict=verdict,
    )


def _iterate(state: RegistrationState, level: Level, correspondences: Callable,
             shape_model: Any, progress: float) -> dict:
    """One iteration: correspondences, goals (regularised), the level's fit; its row."""
    tc = time.perf_counter()
    m = correspondences(state.x, progress)
    tc = time.perf_counter() - tc
    goals = state.x + m.displacement
    ts = time.perf_counter()
    if shape_model is not None and level.shape_model:
        goals = regularised_goals(shape_model, goals, **state.config["statistics"])
    ts = time.perf_counter() - ts
    td = time.perf_counter()
    new_x = level.fit(state, goals, m.valid)
    td = time.perf_counter() - td
    disp = float(np.linalg.norm(new_x - state.x, axis=1).mean())
    state.x = new_x
    return {"correspondences_ms": 1e3 * tc, level.timing_key: 1e3 * td,
            "statistics_ms": 1e3 * ts, "mean_displacement": disp,
            "residual": float(m.residual), "valid_share": float(m.valid.mean()),
            **level.row()}


def _target(template: Template, target: Any, correspondences: Callable | None,
            target_labels: np.ndarray | None, cfg: dict) -> Target:
    """The target surface and its correspondences, or a caller's own correspondences."""
    if correspondences is not None:
        return Target(correspondences, report={"kind": "custom"})
    if target is None:
        raise TemplateError("register needs a target surface or a correspondences object")
    return surface_target(template, target, cfg["correspondences"], target_labels)


def _level_correspondences(corr: Any, base: CorrespondenceOptions | None, level: Level) -> None:
    """A level's own ``kappa``, ``blend`` and ``exclusive`` over ``base``, the
    ``[correspondences]`` of the surface correspondences built by :func:`register` (None: a
    caller's own, left as is)."""
    if base is not None:
        corr.options = dataclasses.replace(base, **{
            key: float(level.spec.get(key, getattr(base, key))) for key in ("kappa", "blend")},
            exclusive=bool(level.spec.get("exclusive", base.exclusive)))


def _searcher(template: Template, target: Target, scale_mm: float, cfg: dict
              ) -> Callable[[], PoseSearch]:
    """The joint search on the target surface, built on first use (start, search levels)."""
    cache: list[PoseSearch] = []

    def searcher() -> PoseSearch:
        if not cache:
            cache.append(PoseSearch(
                template, target.vertices, target.faces, scale_mm,
                target_bvh=target.correspondences.target_bvh,
                options=PoseSearchOptions(**cfg["pose_search"])))
        return cache[0]

    return searcher


def _progress_reporter(progress: bool | Callable, cfg: dict) -> Callable[[dict | None], None]:
    """A history-row sink: the caller's callable, a tqdm bar (total: the levels' maximal
    iterations), or nothing."""
    if callable(progress):
        return lambda row: row is not None and progress(row)
    if not progress:
        return lambda row: None
    from tqdm import tqdm

    total = sum(int(spec.get("max_iterations", cfg["schedule"]["max_iterations"]))
                for spec in cfg["levels"])
    bar = tqdm(total=total, unit="it", desc="registering", leave=False, disable=None)

    def report(row: dict | None) -> None:
        if row is None:
            bar.close()
            return
        bar.set_postfix(level=row["level"], disp=f"{row['mean_displacement']:.3f}",
                        res=f"{row['residual']:.3f}")
        bar.update(1)

    return report
