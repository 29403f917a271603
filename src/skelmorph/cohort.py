"""Register one template to many subjects in parallel (Dask), and build a shape model.

::

    OUT/
      template/          the template every subject was registered from (native format)
      <subject>/         one folder per subject, written by
                         :func:`skelmorph.results.write_registration` (model/, meshes/,
                         metrics.json, history.json, pictures), or holding only
                         ``error.txt`` (the error and its traceback) when it failed
      summary.csv        one row per subject: status, time, distances, joints valid
      summary.json       the same rows (per-bone distances as a mapping)

* **Parallel**: :func:`register_cohort` runs one task per subject on ``dask.distributed``:
  a ``LocalCluster`` of processes (one thread each, ``n_workers <= cores``) by default,
  or an existing cluster (``scheduler="tcp://host:8786"``; its workers must import
  skelmorph and see ``OUT`` and the target files at the same paths).
  ``scheduler="inline"`` runs the subjects one after the other in this process.
* **Resumable**: a subject whose folder already holds ``metrics.json`` (written last and
  atomically, so a complete result) made under the same configuration (its
  ``config_sha256``, :func:`skelmorph.registration.config_hash`) is not redone; one made
  under another configuration (or before fingerprints were kept) is redone; a failed one
  (``error.txt`` only) is retried.
* **Robust**: one failing subject (unreadable mesh, NaN coordinates, a crash of its
  worker) is reported in the summary and in ``<subject>/error.txt``; the others go on.

:func:`build_from_cohort` loads the registered instances (``<subject>/model``) and builds
a :class:`skelmorph.statistics.ShapeModel`. The ``cohort`` and ``ssm build | show |
sample`` subcommands are in :mod:`skelmorph.cli.cohort`.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .frames import FRAME_LOCALITY, with_positions
from .fsutil import to_jsonable, write_text_atomic
from .model import Template, TemplateError
from .statistics import principal_angles, without_bone_motion  # re-exported (moved there)

__all__ = [
    "CohortResult",
    "build_from_cohort",
    "cohort_instances",
    "register_cohort",
    "sample_shapes",
    "principal_angles",
    "select_bones",
    "without_bone_motion",
]

TEMPLATE_DIR = "template"
SUMMARY_CSV = "summary.csv"
SUMMARY_JSON = "summary.json"
ERROR_FILE = "error.txt"
_RESERVED = {TEMPLATE_DIR, SUMMARY_CSV, SUMMARY_JSON}
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


# ---------------------------------------------------------------------------- helpers
def select_bones(template: Template, bones: Sequence[str]) -> Template:
    """``template.select_bones(bones)`` (:meth:`skelmorph.model.Template.select_bones`)."""
    return template.select_bones(bones)


def _subject_names(targets) -> list[tuple[str, Any]]:
    """``[(folder name, target)]``: file stems, ``subject_000``... for arrays; unique."""
    if isinstance(targets, Mapping):
        items = [(str(k), v) for k, v in targets.items()]
    else:
        items = []
        for i, t in enumerate(targets):
            if isinstance(t, (str, Path)):
                p = Path(t)
                name = p.name if p.is_dir() else p.stem
            else:
                name = f"subject_{i:03d}"
            items.append((name, t))
    out, taken = [], set(_RESERVED)
    for name, t in items:
        base = _SAFE.sub("_", name).strip("._") or "subject"
        cand, k = base, 2
        while cand in taken:
            cand, k = f"{base}_{k}", k + 1
        taken.add(cand)
        out.append((cand, t))
    return out


def _target_spec(target):
    """What travels to a worker: a path (read there) or a (V, F) pair."""
    if isinstance(target, (str, Path)):
        return str(target)
    if hasattr(target, "target_vertices"):
        return (np.asarray(target.target_vertices, float), np.asarray(target.target_faces))
    if hasattr(target, "vertices") and hasattr(target, "faces"):
        return (np.asarray(target.vertices, float), np.asarray(target.faces))
    if isinstance(target, (tuple, list)) and len(target) == 2:
        return (np.asarray(target[0], dtype=float), np.asarray(target[1]))
    raise TemplateError(
        f"cohort target of type {type(target).__name__} not understood: give a mesh or model "
        "path, or a (vertices (M,3), faces (K,3)) pair"
    )


def _load_target(spec) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(spec, str):
        from .formats import load_target

        v, f = load_target(spec)
    else:
        v, f = spec
    v = np.asarray(v, dtype=float)
    f = np.asarray(f)
    if v.ndim != 2 or v.shape[-1] != 3 or f.ndim != 2 or f.shape[-1] != 3:
        raise TemplateError(
            f"target arrays have shapes {v.shape} and {f.shape}: give vertices (M, 3) and "
            "triangles (K, 3)"
        )
    return v, f.astype(np.int64)


def _row_from_metrics(name: str, status: str, metrics: dict, wall_s: float | None) -> dict:
    truth = metrics.get("truth") or {}
    return {
        "subject": name,
        "status": status,
        "time_s": (metrics.get("timings") or {}).get("total_s"),
        "wall_s": wall_s,
        "to_target_mean_mm": metrics.get("to_target_mean_mm"),
        "to_target_p95_mm": metrics.get("to_target_p95_mm"),
        "target_to_result_mean_mm": metrics.get("target_to_result_mean_mm"),
        "joints_within_limits": metrics.get("joints_within_limits"),
        "iterations": metrics.get("iterations"),
        "truth_vertex_error_mean_mm": truth.get("vertex_error_mean_mm"),
        "bones": {b["bone"]: b["mean_mm"] for b in metrics.get("bones", [])},
        "error": "",
    }


def _failed_row(name: str, error: str, wall_s: float | None) -> dict:
    return {
        "subject": name, "status": "failed", "time_s": None, "wall_s": wall_s,
        "to_target_mean_mm": None, "to_target_p95_mm": None,
        "target_to_result_mean_mm": None, "joints_within_limits": None, "iterations": None,
        "truth_vertex_error_mean_mm": None, "bones": {}, "error": error,
    }


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".strip()


def _write_error(folder: Path, exc_text: str, tb: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    write_text_atomic(folder / ERROR_FILE, exc_text + "\n\n" + tb)


def _register_subject(template: Template, spec, folder: str, config: dict, truth=None,
                      name: str = "") -> dict:
    """One subject on a worker: register, write its folder; never raises (returns a row)."""
    t0 = time.perf_counter()
    out = Path(folder)
    try:
        from .registration import register
        from .results import write_registration

        (out / ERROR_FILE).unlink(missing_ok=True)  # a retry of a failed subject
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        target = _load_target(spec)
        result = register(template, target, config, progress=False)
        metrics = write_registration(result, target, out, truth=truth)
        return _row_from_metrics(name, "done", metrics, time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001 - any failure of one subject is reported
        msg = _one_line(exc)
        try:
            _write_error(out, msg, traceback.format_exc())
        except OSError:
            pass
        return _failed_row(name, msg, time.perf_counter() - t0)


# ---------------------------------------------------------------------------- result
@dataclass
class CohortResult:
    """What :func:`register_cohort` returns.

    Attributes
    ----------
    out_dir : the cohort folder (see the module docstring).
    rows : one dict per subject, in the order given: ``subject``, ``status`` ("done":
        registered now, "resumed": a complete result was already there, "failed"),
        ``time_s`` (registration time, s), ``wall_s`` (task wall time this run, s; None
        when resumed), ``to_target_mean_mm``, ``to_target_p95_mm``,
        ``target_to_result_mean_mm``, ``joints_within_limits``, ``iterations``,
        ``truth_vertex_error_mean_mm`` (when truths were given), ``bones``
        (``{bone: mean distance to the target, mm}``), ``error`` (one line).
    wall_s : wall time of the whole call (s).
    """

    out_dir: Path
    rows: list[dict] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def succeeded(self) -> list[str]:
        return [r["subject"] for r in self.rows if r["status"] in ("done", "resumed")]

    @property
    def failed(self) -> list[str]:
        return [r["subject"] for r in self.rows if r["status"] == "failed"]

    @property
    def instance_dirs(self) -> list[Path]:
        """The registered subjects' ``model`` folders (native templates)."""
        return [self.out_dir / s / "model" for s in self.succeeded]

    def table(self) -> str:
        """A plain-text summary table."""
        from .results import format_table

        def f(x, fmt="{:.3f}"):
            return "-" if x is None else fmt.format(x)

        rows = [[r["subject"], r["status"], f(r["time_s"], "{:.1f}"),
                 f(r["to_target_mean_mm"]), f(r["to_target_p95_mm"]),
                 "-" if r["joints_within_limits"] is None else str(r["joints_within_limits"]),
                 r["error"][:60]] for r in self.rows]
        return format_table(rows, ["subject", "status", "time s", "mean mm", "p95 mm",
                                 "joints ok", "error"])


def _write_summary(out_dir: Path, rows: list[dict]) -> None:
    bones: list[str] = []
    for r in rows:
        for b in r["bones"]:
            if b not in bones:
                bones.append(b)
    keys = [k for k in rows[0] if k != "bones"] if rows else []
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(keys + [f"{b}_mean_mm" for b in bones])
    for r in rows:
        w.writerow(["" if r[k] is None else r[k] for k in keys]
                   + ["" if r["bones"].get(b) is None else r["bones"][b] for b in bones])
    write_text_atomic(out_dir / SUMMARY_CSV, buf.getvalue())
    write_text_atomic(out_dir / SUMMARY_JSON, json.dumps(to_jsonable(rows), indent=1))


def _prepare_template_dir(template: Template, out_dir: Path) -> None:
    """Save the template once; refuse a folder made from a different template."""
    from .formats.native import is_native, load_native, save_native

    tdir = out_dir / TEMPLATE_DIR
    if is_native(tdir):
        old = load_native(tdir)
        if (old.n_vertices != template.n_vertices or old.bone_names != template.bone_names
                or not np.array_equal(old.faces, template.faces)
                or not np.allclose(old.rest, template.rest, atol=1e-6)):
            raise TemplateError(
                f"{out_dir} holds a cohort registered from another template "
                f"({old.n_vertices} vertices, bones {', '.join(old.bone_names[:4])}...): "
                "choose another output folder"
            )
        return
    save_native(template, tdir)


# ---------------------------------------------------------------------------- run
def _start_client(scheduler: str | None, n_workers: int | None, n_tasks: int):
    from dask.distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except OSError as exc:
            raise TemplateError(
                f"cannot connect to the Dask scheduler {scheduler!r} ({exc}): start it "
                "(`dask scheduler`) or leave --scheduler out for a local cluster"
            ) from None
    cores = os.cpu_count() or 1
    n = max(1, min(int(n_workers or cores), cores, n_tasks))
    cluster = LocalCluster(
        n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
        env={"NUMBA_NUM_THREADS": str(max(1, cores // n))},
    )
    return Client(cluster), cluster


def register_cohort(
    template: str | Path | Template,
    targets: Sequence[Any] | Mapping[str, Any],
    out_dir: str | Path,
    *,
    config: str | Path | dict | None = None,
    scheduler: str | None = None,
    n_workers: int | None = None,
    progress: bool = True,
    truths: Sequence[Any] | None = None,
    resume: bool = True,
    retry_failed: bool = True,
) -> CohortResult:
    """Register ``template`` to every target in parallel; write ``out_dir`` (module doc).

    Parameters
    ----------
    template : a Template or anything :func:`skelmorph.formats.load` reads (mm).
    targets : mesh or model paths (read on the workers with
        :func:`skelmorph.formats.load_target`: a model's bones are merged), ``(V, F)`` arrays,
        objects with ``target_vertices``/``target_faces`` (synthetic subjects), or a
        mapping ``{subject name: target}``. Subject folders are named after the file
        stems (``subject_000``... for arrays), made unique.
    out_dir : the cohort folder (created).
    config : registration schedule for every subject (path or dict, see
        :func:`skelmorph.registration.load_config`); checked here before anything runs.
    scheduler : None for a new ``LocalCluster`` (processes, one thread per worker,
        closed at the end); an address ``"tcp://host:port"`` to use a running cluster;
        ``"inline"`` to run in this process without Dask.
    n_workers : local cluster size (default and maximum: the number of cores; never more
        than the subjects to do).
    progress : a bar over the subjects as they complete (tqdm).
    truths : optional ground truth per target (objects with ``truth_positions``,
        e.g. :class:`skelmorph.simulate.SyntheticSubject`), for truth errors in metrics.
    resume : skip subjects whose folder has a complete result (``metrics.json``) made
        under the same configuration; results of another configuration are redone.
    retry_failed : run again the subjects that failed before (``error.txt`` only); with
        False they are reported as failed from their ``error.txt`` without running.

    Returns
    -------
    CohortResult
        One row per subject; ``summary.csv`` and ``summary.json`` hold the same.
    """
    from .formats import load as load_model
    from .registration import config_hash, load_config

    t_start = time.perf_counter()
    if not isinstance(template, Template):
        template = load_model(template)
    template.validate()
    cfg = load_config(config)
    cfg_hash = config_hash(cfg)
    subjects = _subject_names(targets)
    if not subjects:
        raise TemplateError("register_cohort got no targets: give at least one subject")
    if truths is not None and len(truths) != len(subjects):
        raise TemplateError(f"{len(truths)} truths for {len(subjects)} targets: give one each")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _prepare_template_dir(template, out_dir)

    rows: dict[str, dict] = {}
    todo = []
    for k, (name, target) in enumerate(subjects):
        folder = out_dir / name
        metrics_path = folder / "metrics.json"
        if resume and metrics_path.is_file():
            try:
                metrics = json.loads(metrics_path.read_text(encoding="utf-8"))
            except (json.JSONDecodeError, OSError):
                metrics = None  # unreadable: redo it
            if isinstance(metrics, dict) and metrics.get("config_sha256") == cfg_hash:
                rows[name] = _row_from_metrics(name, "resumed", metrics, None)
                continue
        if resume and not retry_failed and (folder / ERROR_FILE).is_file():
            first = (folder / ERROR_FILE).read_text(encoding="utf-8").splitlines()
            rows[name] = _failed_row(name, first[0] if first else "failed", None)
            continue
        if folder.is_dir() and not metrics_path.is_file():
            foreign = [p.name for p in folder.iterdir() if p.name != ERROR_FILE]
            if foreign:
                rows[name] = _failed_row(
                    name, f"{folder} exists and is not a skelmorph result (holds "
                    f"{foreign[0]!r}): move it away", None)
                continue
        try:
            spec = _target_spec(target)
        except TemplateError as exc:
            rows[name] = _failed_row(name, _one_line(exc), None)
            _write_error(folder, _one_line(exc), "")
            continue
        todo.append((name, spec, None if truths is None else truths[k]))

    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="subject", desc="cohort")

    def finished(row: dict) -> None:
        rows[row["subject"]] = row
        if bar is not None:
            if row["status"] == "failed":
                bar.write(f"{row['subject']}: failed: {row['error']}")
            bar.update(1)

    try:
        if todo and scheduler == "inline":
            for name, spec, truth in todo:
                finished(_register_subject(template, spec, str(out_dir / name), cfg, truth,
                                           name))
        elif todo:
            _run_dask(template, todo, out_dir, cfg, scheduler, n_workers, finished)
    finally:
        if bar is not None:
            bar.close()
        ordered = [rows[name] for name, _ in subjects if name in rows]
        _write_summary(out_dir, ordered)
    return CohortResult(out_dir=out_dir, rows=ordered, wall_s=time.perf_counter() - t_start)


def _run_dask(template, todo, out_dir: Path, cfg: dict, scheduler, n_workers, finished) -> None:
    from dask.distributed import as_completed

    client, cluster = _start_client(scheduler, n_workers, len(todo))
    try:
        [template_future] = client.scatter([template], broadcast=True)
        futures = {}
        for name, spec, truth in todo:
            if not isinstance(spec, str):  # arrays travel once, not inside the graph
                [spec] = client.scatter([spec])
            if truth is not None:
                [truth] = client.scatter([truth])
            fut = client.submit(
                _register_subject, template_future, spec, str(out_dir / name), cfg, truth,
                name, pure=False, key=f"skelmorph-register-{name}-{time.time_ns()}",
            )
            futures[fut] = name
        for fut in as_completed(list(futures)):
            name = futures[fut]
            try:
                row = fut.result()
            except Exception as exc:  # noqa: BLE001 - a worker died on this subject
                msg = _one_line(exc)
                _write_error(out_dir / name, msg, "".join(traceback.format_exception(exc)))
                row = _failed_row(name, msg, None)
            finished(row)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# ---------------------------------------------------------------------------- model
def cohort_instances(out_dir: str | Path, subjects: Sequence[str] | None = None,
                     exclude: Sequence[str] = ()) -> tuple[Template, dict[str, Template]]:
    """The cohort's template and its registered instances ``{subject: Template}``.

    Subjects are the folders with a complete result (``metrics.json`` and ``model/``),
    sorted by name, or ``subjects`` in that order; ``exclude`` drops some (leave-one-out).
    """
    from .formats.native import is_native, load_native

    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise TemplateError(f"cohort folder not found: {out_dir}")
    tdir = out_dir / TEMPLATE_DIR
    if not is_native(tdir):
        raise TemplateError(
            f"{out_dir} is not a cohort folder (no {TEMPLATE_DIR}/ model): make it with "
            "`skelmorph cohort` or register_cohort"
        )
    template = load_native(tdir)
    if subjects is None:
        subjects = sorted(p.name for p in out_dir.iterdir()
                          if p.is_dir() and (p / "metrics.json").is_file()
                          and is_native(p / "model"))
    instances = {}
    for s in subjects:
        if s in exclude:
            continue
        mdir = out_dir / s / "model"
        if not is_native(mdir):
            raise TemplateError(f"subject {s!r} has no registered model in {mdir}")
        inst = load_native(mdir)
        if (inst.n_vertices != template.n_vertices or inst.bone_names != template.bone_names
                or not np.array_equal(inst.faces, template.faces)):
            raise TemplateError(
                f"subject {s!r} is not a registration of the cohort's template "
                f"({inst.n_vertices} vs {template.n_vertices} vertices)"
            )
        instances[s] = inst
    return template, instances


def build_from_cohort(
    out_dir: str | Path,
    *,
    scale: bool = False,
    n_modes: int | None = None,
    subjects: Sequence[str] | None = None,
    exclude: Sequence[str] = (),
    include_template: bool = False,
):
    """A :class:`~skelmorph.statistics.ShapeModel` of the cohort's registered instances.

    The instances are the subjects' ``model/`` rest positions (mm), the gauge and the
    vertex masses come from ``out_dir/template``; ``include_template`` adds the
    template itself as one more training shape. ``scale`` and ``n_modes`` are passed to
    :func:`~skelmorph.statistics.build_shape_model`.
    """
    from .statistics import build_shape_model

    template, instances = cohort_instances(out_dir, subjects, exclude)
    shapes = [t.rest for t in instances.values()]
    if include_template:
        shapes.append(template.rest)
    return build_shape_model(shapes, template, scale=scale, n_modes=n_modes)


def sample_shapes(model, template: Template, coefficients: Sequence[Sequence[float]], *,
                  locality: float = FRAME_LOCALITY) -> list[Template]:
    """Templates of synthesised shapes ``mean + Σ c_k σ_k φ_k`` (coefficients in σ).

    Each shape is put in the template's rest pose with its joints connected
    (:func:`skelmorph.statistics.pose_like_template`), then the template's frames are
    carried onto it (:func:`skelmorph.frames.with_positions`, ``locality`` as the
    registration's ``schedule.frame_locality``).
    """
    from .statistics import ShapeModelError, pose_like_template, synthesise

    if template.n_vertices != model.n_vertices or template.bone_names != model.bone_names:
        raise ShapeModelError(
            f"template has {template.n_vertices} vertices and {template.n_bones} bones, the "
            f"model {model.n_vertices} and {model.n_bones}: give the template the model was "
            "built from"
        )
    shapes = [synthesise(model, c) for c in coefficients]
    posed = pose_like_template(model, template, shapes)
    out = []
    for c, p in zip(coefficients, posed, strict=True):
        t = with_positions(template, p, locality=locality)
        t.metadata = dict(template.metadata)
        t.metadata["shape_model_coefficients_sigma"] = [float(x) for x in c]
        out.append(t)
    return out
