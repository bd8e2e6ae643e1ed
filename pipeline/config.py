"""The config of ``fwm pipeline``: versioned presets, overrides, and every step's resolved config.

A *preset* is a TOML file shipped in ``pipeline/presets/`` (or any ``.toml`` path) with a
``version`` (bumped whenever its settings change), a ``description`` and one table per
section of :data:`SECTIONS`: ``[run]`` (:class:`RunSettings`: environment, seed, and the
device, workers and Ray address every stage uses unless its own table sets them),
``[collect]`` (:class:`dataset.jobs.CollectConfig`: the training transitions), ``[train]``
(:class:`training.train.TrainConfig`, with ``[train.model]`` for
:class:`training.model.ModelConfig` overrides), ``[evaluate]`` (:class:`EvalSetsConfig`: the
evaluation episodes and ranking sets, and the evaluation), ``[delta]``
(:class:`planning.delta.DeltaConfig`: the δ grid search before planning), ``[plan]``
(:class:`planning.evaluate.PlanConfig`) and ``[report]`` (:class:`ReportSettings`).

Overrides ``section.key=value`` (value in TOML syntax; a bare word is a string, ``a,b`` a list of
such values, ``none`` clears an optional setting; ``train.model.latent_dim=16`` sets a model
field) are checked against the section's dataclass like the preset's own values: an unknown
section or key, a key the pipeline sets itself (:data:`WIRED`) or a value of the wrong type is a
:class:`sim.config.ConfigError` naming it. :func:`resolve` turns the merged settings into one
config per step (:func:`step_configs`), validated by each library before anything runs.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from dataset.jobs import CollectConfig
from dataset.jobs import validate as validate_collect
from planning.delta import DeltaConfig
from planning.delta import validate as validate_delta
from planning.evaluate import PlanConfig
from planning.evaluate import validate as validate_plan
from sim.config import ConfigError, check_choice, check_min, option, require
from sim.tasks import ENVS, SPLITS
from training.evaluate import EvaluateConfig
from training.model import ModelConfig
from training.train import TrainConfig
from training.train import validate as validate_train

PRESET_DIR = Path(__file__).parent / "presets"
"""Where the shipped presets live (package data)."""
DATA, MODEL, DELTA, PLAN, REPORT = "data", "model", "delta", "plan", "report"
"""Sub-directories of a pipeline run: datasets, the training run, the δ search, the plan run,
the report."""


@dataclass
class RunSettings:
    """``[run]``: what every stage shares, and the defaults of how they run."""

    env: str = option("cubes", choices=ENVS, help="environment of every stage")
    seed: int = option(0, help="seed of the run: the training data, the model and planning use "
                       "it, the evaluation sets seed+1 ... seed+4")
    device: str = option("cpu", help="device of every stage unless its table sets one")
    workers: int = option(1, help="Ray workers of every stage unless its table sets them (1: "
                          "in this process)")
    address: str | None = option(None, help="Ray cluster to join (auto, host:port); none: "
                                 "RAY_ADDRESS, else an embedded Ray when workers > 1")


@dataclass
class EvalSetsConfig:
    """``[evaluate]``: the evaluation episodes and action-ranking sets (``fwm collect
    --policy optimal --episodes`` / ``--ranking``) of every split, and ``fwm evaluate``."""

    splits: tuple[str, ...] = option(SPLITS, help="task splits to evaluate on")
    episodes: int = option(100, help="goal-reaching optimal episodes per split (position RMSE)")
    examples: int = option(100, help="action-ranking examples per split (Hits@1); 0: none")
    worlds: int = option(16, help="worlds per collection worker")
    workers: int | None = option(None, help="collection workers (default: run.workers)")
    device: str | None = option(None, help="device (default: run.device)")
    chunk: int = option(256, help="states per forward pass of the evaluation")
    ranking: dict[str, Any] = option(
        help="settings of the ranking sets' collection ([evaluate.ranking]: eps, candidates, "
        "max_resample, worlds, ... of dataset.jobs.CollectConfig)", default_factory=dict)


@dataclass
class ReportSettings:
    """``[report]``: how much of the run the HTML report shows."""

    views: int = option(2, help="frames of the training data in the camera-view grid")
    positions: int = option(4, help="frames per split in the decoded-vs-true positions figure")
    out: str = option("", help="report directory (set by the pipeline)", cli=False)


SECTIONS: dict[str, type] = {"run": RunSettings, "collect": CollectConfig, "train": TrainConfig,
                             "evaluate": EvalSetsConfig, "delta": DeltaConfig,
                             "plan": PlanConfig, "report": ReportSettings}
"""Preset tables and the dataclass each one's keys are checked against."""
WIRED: dict[str, tuple[str, ...]] = {
    "collect": ("env", "split", "kind", "episodes", "examples", "out", "resume", "overwrite"),
    "train": ("data", "out", "resume", "overwrite", "progress"),
    "delta": ("out",),
    "plan": ("model", "env", "out", "resume", "overwrite", "progress"),
    "report": ("out",),
}
"""Keys the pipeline sets itself (paths, the environment, resume/overwrite): not settable."""
RUN_DEFAULTS = ("device", "workers", "address", "seed")
"""``[run]`` keys that fill a stage's field of the same name when its table leaves it out."""
TOP_LEVEL = ("version", "description")
RANKING_WIRED = ("env", "split", "kind", "policy", "transitions", "episodes", "examples", "seed",
                 "out", "resume", "overwrite", "address")
TABLE_FIELDS: dict[tuple[str, str], tuple[type, tuple[str, ...]]] = {
    ("train", "model"): (ModelConfig, ()),
    ("evaluate", "ranking"): (CollectConfig, RANKING_WIRED),
}
"""Table-valued settings: the dataclass their keys are checked against, and its keys the
pipeline sets itself."""


@dataclass
class DeltaStep:
    """The ``delta`` step: ``[delta]``'s δ grid search with the plan step's planner
    (:func:`planning.delta.search_delta`)."""

    search: DeltaConfig
    plan: PlanConfig


@dataclass
class PipelineConfig:
    """A preset with its overrides applied: ``settings`` holds every table's given values."""

    preset: str
    version: int
    description: str
    settings: dict[str, dict[str, Any]]


# ------------------------------------------------------------------------------ values


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args:
        return next(a for a in args if a is not type(None)), True
    return tp, False


def coerce(tp: Any, value: Any, where: str) -> Any:
    """``value`` as the annotation ``tp`` wants it (lists → tuples, ints → floats, ``none`` →
    None where optional, ``a,b`` → a tuple); ConfigError naming ``where`` otherwise."""
    base, optional = _unwrap_optional(tp)
    if optional and (value is None or value in ("none", "null")):
        return None
    origin = typing.get_origin(base)
    if origin is tuple:
        item = typing.get_args(base)[0]
        if isinstance(value, str):
            value = [_value(v) for v in value.split(",") if v]
        items = value if isinstance(value, list | tuple) else [value]
        return tuple(coerce(item, v, where) for v in items)
    if base is dict or origin is dict:
        require(isinstance(value, dict), f"{where} must be a table, got {value!r}")
        return dict(value)
    if base is bool:
        require(isinstance(value, bool), f"{where} must be true or false, got {value!r}")
        return value
    if base is int:
        require(isinstance(value, int) and not isinstance(value, bool),
                f"{where} must be an integer, got {value!r}")
        return value
    if base is float:
        require(isinstance(value, int | float) and not isinstance(value, bool),
                f"{where} must be a number, got {value!r}")
        return float(value)
    if base is str:
        require(isinstance(value, str), f"{where} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported setting type {tp}")


def check_key(section: str, key: str) -> dataclasses.Field:
    """The field ``key`` of ``section``'s dataclass; ConfigError if unknown or wired."""
    require(section in SECTIONS, f"unknown section {section!r} in {section}.{key}; sections: "
            f"{', '.join(SECTIONS)}")
    fields = {f.name: f for f in dataclasses.fields(SECTIONS[section])}
    require(key in fields, f"unknown setting {section}.{key}; {section} settings: "
            f"{', '.join(sorted(k for k in fields if k not in WIRED.get(section, ())))}")
    require(key not in WIRED.get(section, ()), f"{section}.{key} is set by the pipeline")
    return fields[key]


def set_value(settings: dict[str, dict[str, Any]], path: str, value: Any) -> None:
    """Set ``section.key[.sub]`` in ``settings`` after checking key and type."""
    parts = path.split(".")
    require(len(parts) >= 2 and all(parts), f"setting {path!r} must be section.key")
    section, key, *sub = parts
    f = check_key(section, key)
    tp = typing.get_type_hints(SECTIONS[section])[f.name]
    table = settings.setdefault(section, {})
    if sub:
        inner, wired = TABLE_FIELDS.get((section, key), (None, ()))
        names = {f.name for f in dataclasses.fields(inner)} - set(wired) if inner else set()
        require(len(sub) != 1 or sub[0] not in wired, f"{path} is set by the pipeline")
        require(len(sub) == 1 and sub[0] in names, f"unknown setting {path}"
                + (f"; {section}.{key} settings: {', '.join(sorted(names))}" if names else ""))
        hint = typing.get_type_hints(inner)[sub[0]]
        table.setdefault(key, {})[sub[0]] = coerce(hint, value, path)
    else:
        table[key] = coerce(tp, value, path)


def parse_override(text: str) -> tuple[str, Any]:
    """``section.key=value`` → (path, value); the value in TOML syntax, else a plain string."""
    path, sep, raw = text.partition("=")
    require(bool(sep) and bool(path.strip()), f"override {text!r} must be section.key=value")
    return path.strip(), _value(raw)


def _value(raw: str) -> Any:
    """``raw`` as a TOML value, else the plain string (``0.02`` → 0.02, ``wall`` → 'wall')."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw.strip()


# ------------------------------------------------------------------------------ presets


def preset_names() -> list[str]:
    """The shipped presets."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def preset_path(name: str) -> Path:
    """The file of preset ``name`` (a shipped name or a ``.toml`` path); ConfigError if none."""
    if name.endswith(".toml") and Path(name).is_file():
        return Path(name)
    path = PRESET_DIR / f"{name}.toml"
    require(path.is_file() and "/" not in name, f"unknown preset {name!r}; choose one of "
            f"{', '.join(preset_names())} or a .toml file")
    return path


def load_preset(name: str, overrides: list[str] = ()) -> PipelineConfig:
    """Preset ``name`` with ``overrides`` (``section.key=value``) applied, every key and value
    checked. Raises ConfigError."""
    path = preset_path(name)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"preset {str(path)!r} is not valid TOML: {err}") from None
    version = data.pop("version", None)
    require(isinstance(version, int), f"preset {str(path)!r} needs an integer version")
    description = data.pop("description", "")
    settings: dict[str, dict[str, Any]] = {}
    for section, table in data.items():
        require(isinstance(table, dict), f"preset {path.name}: unknown top-level key "
                f"{section!r}; allowed: {', '.join((*TOP_LEVEL, *SECTIONS))}")
        for key, value in table.items():
            if isinstance(value, dict):
                for sub, v in value.items():
                    set_value(settings, f"{section}.{key}.{sub}", v)
            else:
                set_value(settings, f"{section}.{key}", value)
    for text in overrides:
        set_value(settings, *parse_override(text))
    return PipelineConfig(path.stem, version, str(description), settings)


# ------------------------------------------------------------------------------ resolution


def _section(cfg: PipelineConfig, name: str) -> Any:
    return SECTIONS[name](**cfg.settings.get(name, {}))


def _stage(cls: type, cfg: PipelineConfig, name: str, run: RunSettings, **wired: Any) -> Any:
    """The dataclass of stage ``name``: ``[run]`` defaults, then its table, then ``wired``."""
    given = cfg.settings.get(name, {})
    names = {f.name for f in dataclasses.fields(cls)}
    defaults = {k: getattr(run, k) for k in RUN_DEFAULTS if k in names and k not in given}
    return cls(**{**defaults, **given, **wired})


def eval_set_configs(cfg: EvalSetsConfig, run: RunSettings, root: Path,
                     ) -> dict[str, CollectConfig]:
    """The evaluation episodes (``eval_<split>``) and ranking sets (``ranking_<split>``)."""
    common = dict(env=run.env, policy="optimal", worlds=cfg.worlds,
                  workers=cfg.workers or run.workers, device=cfg.device or run.device,
                  address=run.address)
    out: dict[str, CollectConfig] = {}
    for i, split in enumerate(cfg.splits):
        out[f"eval_{split}"] = CollectConfig(
            split=split, episodes=cfg.episodes, seed=run.seed + 1 + i,
            out=str(root / DATA / f"eval_{split}"), **common)
    if cfg.examples:
        for i, split in enumerate(cfg.splits):
            out[f"ranking_{split}"] = CollectConfig(**{
                **common, **cfg.ranking, "split": split, "kind": "ranking",
                "examples": cfg.examples, "seed": run.seed + 3 + i,
                "out": str(root / DATA / f"ranking_{split}")})
    return out


def step_configs(cfg: PipelineConfig, root: str | Path) -> dict[str, Any]:
    """Every step's config in run order (collect, train, evaluation sets, evaluate, the δ
    search when ``[delta]`` names δ values and ``plan.delta`` is unset, plan, report), with the
    paths of the run directory ``root`` wired in. Not validated."""
    root = Path(root)
    run = _section(cfg, "run")
    ev = _section(cfg, "evaluate")
    data, model = str(root / DATA / "train"), str(root / MODEL)
    steps: dict[str, Any] = {
        "collect": _stage(CollectConfig, cfg, "collect", run, env=run.env, split="train",
                          out=data),
        "train": _stage(TrainConfig, cfg, "train", run, data=data, out=model),
    }
    sets = eval_set_configs(ev, run, root)
    steps.update(sets)
    steps["evaluate"] = EvaluateConfig(run=model, data=tuple(c.out for c in sets.values()),
                                       device=ev.device or run.device, chunk=ev.chunk)
    plan = _stage(PlanConfig, cfg, "plan", run, model=model, env=run.env, out=str(root / PLAN))
    search = replace(_section(cfg, "delta"), out=str(root / DELTA))
    if search.deltas and plan.delta is None:  # an explicit plan.delta needs no search
        steps["delta"] = DeltaStep(search, plan)
    steps["plan"] = plan
    steps["report"] = replace(_section(cfg, "report"), out=str(root / REPORT))
    return steps


def _check(name: str, fn: Any, *args: Any) -> None:
    """Run a library's validation, its error prefixed with the step's name."""
    try:
        fn(*args)
    except ConfigError as err:
        raise ConfigError(f"{name}: {err}") from None


def validate(cfg: PipelineConfig, steps: dict[str, Any]) -> None:
    """Check every step with its library's validation (before anything is written); the plan
    is checked with the oracle in place of the model it will plan with. Fills in what the
    libraries resolve (the collections' shard sizes)."""
    run = _section(cfg, "run")
    check_choice("run.env", run.env, ENVS)
    check_min("run.workers", run.workers, 1)
    ev = _section(cfg, "evaluate")
    require(bool(ev.splits) and all(s in SPLITS for s in ev.splits),
            f"evaluate.splits must be among {', '.join(SPLITS)}, got {list(ev.splits)}")
    check_min("evaluate.episodes", ev.episodes, 1)
    check_min("evaluate.examples", ev.examples, 0)
    check_min("evaluate.chunk", ev.chunk, 1)
    rep = steps["report"]
    check_min("report.views", rep.views, 1)
    check_min("report.positions", rep.positions, 1)
    for name, step in steps.items():
        if isinstance(step, CollectConfig):
            _check(name, validate_collect, step)  # fills in the automatic shard size
    _check("train", validate_train, steps["train"])
    if "delta" in steps:
        _check("delta", validate_delta, steps["delta"].search, run.env)
    _check("plan", validate_plan, replace(steps["plan"], model="oracle", resume=False,
                                          overwrite=True))


def resolve(cfg: PipelineConfig, root: str | Path) -> dict[str, Any]:
    """:func:`step_configs`, validated."""
    steps = step_configs(cfg, root)
    validate(cfg, steps)
    return steps


def resolved_json(cfg: PipelineConfig, root: str | Path, steps: dict[str, Any]) -> dict:
    """What ``RUN/pipeline.json`` holds and ``--print-config`` prints."""
    return {"preset": cfg.preset, "version": cfg.version, "description": cfg.description,
            "out": str(root), "settings": cfg.settings,
            "steps": {name: asdict(step) for name, step in steps.items()}}


__all__ = ["DATA", "DELTA", "MODEL", "PLAN", "PRESET_DIR", "REPORT", "SECTIONS", "WIRED",
           "DeltaStep", "EvalSetsConfig", "PipelineConfig", "ReportSettings", "RunSettings",
           "check_key", "coerce", "eval_set_configs", "load_preset", "parse_override",
           "preset_names", "preset_path", "resolve", "resolved_json", "set_value", "step_configs",
           "validate"]
