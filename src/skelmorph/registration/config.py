"""The registration's configuration: defaults, presets, and one validator for every key.

``load_config`` merges, in order, the shipped defaults (``data/default_config.toml``),
an optional ``base`` (a caller's own defaults, e.g. the image schedule of
:mod:`skelmorph.segment`) and the user's TOML file, preset name or dict. Every section,
every key — inside ``[[levels]]`` too — and every value's type is checked before any
work starts; a bad one is a one-line :class:`TemplateError` that names the key and what
it takes. A key's type is its default's type (a float key takes an integer, an integer
key an integral float). :func:`check_section` is the same check for another tool's own
section (``[segment]``).
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from ..model import TemplateError
from .levels import LEVELS

#: Keys that were renamed or moved: where they went.
MOVED_KEYS = {
    ("schedule", "pose_levels"): "the constrained pose now follows the level kinds that "
    "declare it (articulated, bones); set `pose = true` or `pose = false` on a [[levels]] "
    "table instead",
}

#: Allowed values of the string keys.
CHOICES = {
    ("initial", "method"): ("search", "inertia", "identity", "none"),
    ("initial", "mirror"): ("auto", "refuse"),
    ("schedule", "cluster_metric"): ("euclidean", "geodesic"),
    ("schedule", "shape_matching"): ("fast", "sparse"),
}


def default_config_path() -> Path:
    """The shipped defaults, ``skelmorph/data/default_config.toml``."""
    return Path(str(resources.files("skelmorph") / "data" / "default_config.toml"))


def presets() -> list[str]:
    """Names of the shipped schedule presets (``skelmorph/data/presets/*.toml``)."""
    return sorted(p.stem for p in (default_config_path().parent / "presets").glob("*.toml"))


#: A template whose median bone (bounding-box diagonal) is at least this long (mm) gets
#: the long-bone preset ``lowerlimb`` when no schedule is given (:func:`automatic_schedule`).
LONG_BONE_MM = 100.0


def automatic_schedule(template) -> tuple[str, str]:
    """The schedule for a template when none is given: ``(name, why)``.

    Long bones (median bone diagonal >= :data:`LONG_BONE_MM`: lower limbs, arms, whole
    bodies) get the preset ``lowerlimb``: finer clusters (down to 3 mm on a femur), the
    rigid start (their subjects stand in one scanned pose), no constrained pose (their
    OpenSim joints encode the template subject's scanned pose). Small bones (hands, feet,
    the dog) get the default: the joint search start, proportions, the constrained pose.
    Measured: ``benchmarks/lowerlimb.py`` (12 pairs, preset 0.29 mm vs default ~1.5 mm on
    the pair ICL_MRI -> LHDL_CT), ``benchmarks/bench_posed.py`` (the default on hands).
    """
    from .target import bone_scale

    scale = bone_scale(template)
    if scale >= LONG_BONE_MM:
        return "lowerlimb", f"long bones (median bone size {scale:.0f} mm >= {LONG_BONE_MM:.0f})"
    return "default", f"small bones (median bone size {scale:.0f} mm < {LONG_BONE_MM:.0f})"


def read_config(config: str | Path | Mapping | None) -> dict:
    """The user's configuration as a dict (a deep copy), unvalidated: from a TOML path, a
    preset name (:func:`presets`), a mapping, or None (empty)."""
    if config is None:
        return {}
    if isinstance(config, Mapping):
        return copy.deepcopy(dict(config))
    if not isinstance(config, (str, Path)):
        raise TemplateError(f"config must be a TOML path, a preset name or a dict, got "
                            f"{type(config).__name__}")
    path = Path(config)
    if not path.is_file() and str(config) in presets():
        path = default_config_path().parent / "presets" / f"{config}.toml"
    if not path.is_file():
        raise TemplateError(
            f"configuration file not found: {path} (presets: {', '.join(presets())})")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise TemplateError(f"configuration {path} is not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise TemplateError(f"configuration {path} is not a text (TOML) file") from None


def _type_name(default: Any) -> str:
    if isinstance(default, bool):
        return "true or false"
    if isinstance(default, int):
        return "an integer"
    if isinstance(default, float) or default is None:
        return "a number"
    if isinstance(default, str):
        return "a string"
    if isinstance(default, list):
        return "a list"
    return type(default).__name__


def check_value(value: Any, default: Any, where: str) -> Any:
    """``value`` checked against the type of ``default`` (and coerced: int -> float for a
    float key, an integral float -> int for an integer key); ``None`` default: a number
    or None."""
    ok = True
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float) or default is None:
        ok = (isinstance(value, (int, float)) and not isinstance(value, bool)) or (
            default is None and value is None)
        if ok and value is not None:
            value = float(value)
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, list):
        ok = isinstance(value, list)
        if ok and default:
            value = [check_value(v, default[0], f"{where}[{i}]") for i, v in enumerate(value)]
    if not ok:
        raise TemplateError(f"{where} must be {_type_name(default)}, got {value!r}")
    return value


def check_section(defaults: Mapping, values: Any, section: str) -> dict:
    """``defaults`` updated by ``values``, every key known and of its default's type."""
    if not isinstance(values, Mapping):
        raise TemplateError(f"[{section}] must be a table of keys, got {values!r}")
    out = dict(copy.deepcopy(defaults))
    for key, value in values.items():
        if key not in defaults:
            hint = MOVED_KEYS.get((section, key))
            raise TemplateError(
                f"unknown key {key!r} in [{section}]: "
                + (hint or f"known: {', '.join(defaults)}"))
        out[key] = check_value(value, defaults[key], f"{section}.{key}")
        choices = CHOICES.get((section, key))
        if choices and out[key] not in choices:
            raise TemplateError(f"{section}.{key} = {out[key]!r} unknown: use one of "
                                f"{', '.join(map(repr, choices))}")
    return out


def check_level(spec: Any, index: int) -> dict:
    """One ``[[levels]]`` table checked: a known kind, known keys of the right types."""
    where = f"levels[{index}]"
    if not isinstance(spec, Mapping):
        raise TemplateError(f"{where} must be a table with a kind, got {spec!r}")
    kind = spec.get("kind")
    if kind not in LEVELS:
        raise TemplateError(
            f"{where}: level kind {kind!r} unknown: use one of {', '.join(map(repr, LEVELS))}")
    cls = LEVELS[kind]
    types = {**{k: {float: 1.0, int: 1, bool: False}[t] for k, t in cls.COMMON.items()},
             **cls.options}
    out = {"kind": kind}
    for key, value in spec.items():
        if key == "kind":
            continue
        if key not in types:
            raise TemplateError(f"unknown key {key!r} in {where} (kind {kind!r}); known: "
                                f"{', '.join(['kind', *types])}")
        out[key] = check_value(value, types[key], f"{where}.{key}")
    for key, default in cls.options.items():
        if default is None and key not in out:
            raise TemplateError(f"{where} (kind {kind!r}) needs {key}")
    try:
        _check_common(out)
        cls.check(out)
    except TemplateError as exc:
        raise TemplateError(f"{where}: {exc}") from None
    return out


def _check_common(spec: dict) -> None:
    if "kappa" in spec and not spec["kappa"] > 0:
        raise TemplateError("a level's kappa must be > 0 (inf keeps every pair)")
    if "max_iterations" in spec and not spec["max_iterations"] >= 1:
        raise TemplateError("a level's max_iterations must be >= 1")
    if "blend" in spec and not 0.0 <= spec["blend"] <= 1.0:
        raise TemplateError("a level's blend must lie in [0, 1] (the weight of the "
                            "target->template pairs)")


def _check_ranges(cfg: dict) -> None:
    s, c = cfg["schedule"], cfg["correspondences"]
    rules = [
        (s["max_iterations"] >= 1, "schedule.max_iterations must be >= 1"),
        (s["tolerance"] >= 0, "schedule.tolerance must be >= 0 (mm)"),
        (s["reseed_levels"] >= 1, "schedule.reseed_levels must be >= 1"),
        (0.0 <= s["plasticity"] <= 1.0, "schedule.plasticity must lie in [0, 1]"),
        (s["frame_locality"] > 0, "schedule.frame_locality must be > 0 (a fraction of the "
                                  "bone diagonal; inf: one rigid fit of the whole bone)"),
        (c["kappa"] > 0, "correspondences.kappa must be > 0 (inf keeps every pair)"),
        (0.0 <= c["blend"] <= 1.0, "correspondences.blend must lie in [0, 1]"),
        (cfg["initial"]["icp_iterations"] >= 0, "initial.icp_iterations must be >= 0"),
    ]
    for ok, message in rules:
        if not ok:
            raise TemplateError(message)


def config_hash(cfg: Mapping) -> str:
    """A short fingerprint (16 hex digits of SHA-256) of a loaded configuration: equal
    exactly when every key and value is (key order ignored)."""
    import hashlib
    import json

    from ..fsutil import to_jsonable

    text = json.dumps(to_jsonable(dict(cfg)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def load_config(config: str | Path | Mapping | None = None, *,
                base: Mapping | None = None) -> dict[str, Any]:
    """The registration configuration as a dict, validated (module docstring).

    ``config``: a TOML path, a preset name (e.g. ``"lowerlimb"``), a dict or None;
    ``base``: defaults of the caller laid over the shipped ones first. Sections are
    merged key by key; a given ``levels`` list replaces the one before.
    """
    with open(default_config_path(), "rb") as fh:
        cfg = tomllib.load(fh)
    for layer in (read_config(base), read_config(config)):
        for section, values in layer.items():
            if section == "levels":
                if not isinstance(values, list) or not values:
                    raise TemplateError("levels must be a non-empty list of [[levels]] tables")
                cfg["levels"] = list(values)
            elif section in cfg:
                cfg[section] = check_section(cfg[section], values, section)
            else:
                raise TemplateError(f"unknown configuration section [{section}]; known: "
                                    f"{', '.join(cfg)}")
    cfg["levels"] = [check_level(level, i) for i, level in enumerate(cfg["levels"])]
    _check_ranges(cfg)
    return cfg
