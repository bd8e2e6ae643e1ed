"""The steps of ``fwm pipeline`` and the rule for skipping, resuming or rerunning each one.

Steps, in run order (stage in brackets), each calling its library:
``collect`` (collect: :func:`dataset.collect.run_collection`, training transitions) →
``train`` (train: :func:`training.train.train`) → ``eval_<split>`` / ``ranking_<split>``
(evaluate: optimal evaluation episodes and action-ranking sets, again ``run_collection``) →
``evaluate`` (evaluate: :func:`training.evaluate.evaluate_run`) → ``plan`` (plan:
:func:`planning.evaluate.run_plan`) → ``report`` (report: :func:`pipeline.report.write_report`).

A step's **key** hashes its config (without the settings that say how it runs, the library's
own resume-free keys) and the keys of its inputs: what it makes. ``RUN/status.json`` records,
per step, its key, its inputs' keys when it last ran, and whether it finished. A step is

* **run** afresh (the library's ``overwrite``) when an input runs now, or its inputs' keys are
  not those it last ran with (a step with inputs and no record runs: what it read is unknown);
* else **skipped** when its outputs are complete and match its config by the library's own
  rule (:func:`sim.config.resume_mismatch` against the artefact's ``config.json``, the
  dataset manifest, the checkpoints' epochs);
* **resumed** (the library's ``resume``) when they match but are incomplete: an interrupted
  run, or a training run given more epochs (``fwm train --resume`` continues it exactly);
* **run** afresh otherwise (a changed setting).

Before a step runs, the records of every step downstream of it are dropped, so an interrupted
invocation cannot leave an output made from stale inputs marked as current.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from dataset.fileio import atomic_write_text
from dataset.format import RESUME_FREE_CONFIG_KEYS, DatasetError, open_dataset
from sim.config import ConfigError, require, resume_mismatch

COMPLETE, PARTIAL, MISSING = "complete", "partial", "missing"
"""What a step's outputs are: complete and matching, matching but incomplete, or neither."""
SKIP, RESUME, RUN = "skip", "resume", "run"
STATUS_FILE, CONFIG_FILE = "status.json", "pipeline.json"
PATHS = ("out", "data", "run", "model")
"""Config keys holding the run directory's paths: a moved run's finished outputs still count."""


@dataclass
class Step:
    """One step: its name, stage, config, the steps it reads and what it does."""

    name: str
    stage: str
    config: Any
    inputs: tuple[str, ...]
    free: tuple[str, ...]
    """Config keys that do not change what the step makes (left out of its key)."""
    state: Callable[[Any], str]
    """``state(config)``: :data:`COMPLETE`, :data:`PARTIAL` or :data:`MISSING`."""
    execute: Callable[[Any, bool, bool], bool]
    """``execute(config, resume, progress)``: True when finished, False when interrupted."""

    def key(self, input_keys: list[str]) -> str:
        """What the step makes, as a hash of its config and its inputs' keys."""
        conf = _without(asdict(self.config), self.free)
        blob = json.dumps({"config": conf, "inputs": input_keys}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _without(conf: dict, free: tuple[str, ...]) -> dict:
    """``conf`` without the keys of ``free``; ``a.b`` names key ``b`` of the table ``a``."""
    out = {}
    for k, v in conf.items():
        inner = tuple(f.removeprefix(f"{k}.") for f in free if f.startswith(f"{k}."))
        if k not in free:
            out[k] = _without(v, inner) if inner and isinstance(v, dict) else v
    return out


def compare(saved: dict, cfg: Any, free: tuple[str, ...]) -> tuple[bool, bool]:
    """Whether the config ``saved`` with an output matches ``cfg`` by the library's resume rule
    (``free`` may differ) but for the run directory's paths, and whether the paths match too
    (a library resumes only an output at its recorded place)."""
    given = asdict(cfg)
    settings = not resume_mismatch(saved, given, (*free, *PATHS))
    paths = not resume_mismatch(saved, given, [k for k in given if k not in PATHS])
    return settings, paths


def _partial(complete: bool, same_paths: bool) -> str:
    if complete:
        return COMPLETE
    return PARTIAL if same_paths else MISSING


# ------------------------------------------------------------------------------ datasets


def dataset_state(cfg: Any) -> str:
    """A collection's output: its config.json against ``cfg`` (the collection's resume rule),
    then every planned shard in the manifest."""
    from dataset.jobs import plan_shards

    saved = Path(cfg.out) / "config.json"
    if not saved.is_file():
        return MISSING
    settings, paths = compare(json.loads(saved.read_text()), cfg, RESUME_FREE_CONFIG_KEYS)
    if not settings:
        return MISSING
    try:
        ds = open_dataset(cfg.out, verify=False)
    except DatasetError:
        return MISSING
    return _partial(len(ds.shards) == len(plan_shards(cfg)), paths)


def run_dataset(cfg: Any, resume: bool, progress: bool) -> bool:
    from dataset.collect import run_collection

    summary = run_collection(replace(cfg, resume=resume, overwrite=not resume), progress)
    return not summary["interrupted"]


# ------------------------------------------------------------------------------ training


def train_state(cfg: Any) -> str:
    """A training run: its config.json against ``cfg`` (training's resume rule), the dataset it
    was trained on against the current one, then every group's epochs against ``cfg``'s."""
    from training.checkpoint import group_checkpoint_path, load_checkpoint
    from training.train import RESUME_FREE

    saved = Path(cfg.out) / "config.json"
    if not saved.is_file():
        return MISSING
    stored = json.loads(saved.read_text())
    if not compare(stored["train"], cfg, RESUME_FREE)[0]:
        return MISSING
    try:
        shards = [s["sha256"] for s in open_dataset(cfg.data, verify=False).manifest["shards"]]
    except DatasetError:
        return MISSING
    if stored["dataset"]["shards"] != shards:
        return MISSING
    done = []
    for g in range(len(stored["groups"])):
        path = group_checkpoint_path(cfg.out, g)
        try:
            state = load_checkpoint(path) if path.exists() else None
        except ConfigError:
            return MISSING
        if state is None:
            done.append(False)
            continue
        at = (state["epoch"], state["heads_epoch"])
        if at[0] > cfg.epochs or (at[0] == cfg.epochs and at[1] > cfg.heads_epochs):
            return MISSING
        done.append(at == (cfg.epochs, cfg.heads_epochs))
    return COMPLETE if all(done) else PARTIAL


def run_train(cfg: Any, resume: bool, progress: bool) -> bool:
    from training.train import train

    summary = train(replace(cfg, resume=resume, overwrite=not resume, progress=progress))
    return not summary["interrupted"]


EVALUATE_FREE = ("device", "out", "overwrite", "progress", "chunk")


def evaluate_state(cfg: Any) -> str:
    """``metrics.json`` made with ``cfg`` (it is written whole, so never partial)."""
    path = Path(cfg.out) if cfg.out else Path(cfg.run) / "metrics.json"
    if not path.is_file():
        return MISSING
    saved = json.loads(path.read_text()).get("config", {})
    return COMPLETE if compare(saved, cfg, EVALUATE_FREE)[0] else MISSING


def run_evaluate(cfg: Any, resume: bool, progress: bool) -> bool:
    from training.evaluate import evaluate_run

    evaluate_run(replace(cfg, overwrite=True, progress=progress))
    return True


# ------------------------------------------------------------------------------ planning


def plan_state(cfg: Any) -> str:
    """A plan run: its config.json against ``cfg`` (planning's resume rule), then its shards
    and summary."""
    from planning.evaluate import FREE, load_shard, resolve_tasks, shards

    out = Path(cfg.out)
    saved = out / "config.json"
    if not saved.is_file():
        return MISSING
    settings, paths = compare(json.loads(saved.read_text()), cfg, FREE)
    if not settings:
        return MISSING
    todo = shards(cfg, resolve_tasks(cfg.env, cfg.tasks))
    finished = all(load_shard(out, s) is not None for s in todo)
    summary = out / "summary.json"
    return _partial(finished and summary.is_file()
                    and not json.loads(summary.read_text())["interrupted"], paths)


def delta_state(cfg: Any) -> str:
    """A δ search (:class:`pipeline.config.DeltaStep`): its summary's settings against ``cfg``
    (the planner's by planning's resume rule), every δ done, and the best in the run's
    ``planning.json``."""
    from planning.delta import SEARCH_SETS, SUMMARY
    from planning.evaluate import FREE, run_delta

    path = Path(cfg.search.out) / SUMMARY
    if not path.is_file():
        return MISSING
    summary = json.loads(path.read_text())
    search, search_paths = compare(summary["config"]["search"], cfg.search, ())
    plan, plan_paths = compare(summary["config"]["plan"], cfg.plan, (*FREE, *SEARCH_SETS))
    if not (search and plan):
        return MISSING
    done = summary["best"] is not None and run_delta(cfg.plan.model) == summary["best"]
    return _partial(done, search_paths and plan_paths)


def run_delta_search(cfg: Any, resume: bool, progress: bool) -> bool:
    from planning.delta import search_delta

    summary = search_delta(replace(cfg.plan, progress=progress), cfg.search, write=True,
                           resume=resume)
    return not summary["interrupted"]


def run_plan(cfg: Any, resume: bool, progress: bool) -> bool:
    from planning.evaluate import run_plan as plan

    summary = plan(replace(cfg, resume=resume, overwrite=not resume, progress=progress))
    return not summary["interrupted"]


# ------------------------------------------------------------------------------ the steps


def build_steps(configs: dict[str, Any]) -> list[Step]:
    """The :class:`Step` of every config of :func:`pipeline.config.step_configs`."""
    from pipeline.report import report_state, run_report
    from planning.delta import SEARCH_SETS
    from planning.evaluate import FREE as PLAN_FREE
    from training.train import RESUME_FREE as TRAIN_FREE

    sets = tuple(n for n in configs if n.startswith(("eval_", "ranking_")))
    data_free = (*RESUME_FREE_CONFIG_KEYS, "out")
    train_free = (*(k for k in TRAIN_FREE if k not in ("epochs", "heads_epochs")), "data")
    steps = [Step("collect", "collect", configs["collect"], (), data_free, dataset_state,
                  run_dataset),
             Step("train", "train", configs["train"], ("collect",), train_free, train_state,
                  run_train)]
    steps += [Step(n, "evaluate", configs[n], (), data_free, dataset_state, run_dataset)
              for n in sets]
    steps.append(Step("evaluate", "evaluate", configs["evaluate"], ("train", *sets),
                      (*EVALUATE_FREE, "run", "data"), evaluate_state, run_evaluate))
    delta = ("delta",) if "delta" in configs else ()
    if delta:
        plan_free = (*PLAN_FREE, *SEARCH_SETS, "model")
        steps.append(Step("delta", "plan", configs["delta"], ("train",),
                          ("search.out", *(f"plan.{k}" for k in plan_free)), delta_state,
                          run_delta_search))
    steps += [Step("plan", "plan", configs["plan"], ("train", *delta), (*PLAN_FREE, "model"),
                   plan_state, run_plan),
              Step("report", "report", configs["report"],
                   ("collect", "train", *sets, "evaluate", *delta, "plan"), ("out",),
                   report_state,
                   run_report)]
    return steps


def step_keys(steps: list[Step]) -> dict[str, str]:
    """Every step's key (inputs first: ``steps`` is in run order)."""
    keys: dict[str, str] = {}
    for s in steps:
        keys[s.name] = s.key([keys[i] for i in s.inputs])
    return keys


def load_status(root: Path) -> dict[str, dict]:
    """``RUN/status.json``'s step records (empty for a new run)."""
    path = root / STATUS_FILE
    return json.loads(path.read_text())["steps"] if path.is_file() else {}


def save_status(root: Path, status: dict[str, dict]) -> None:
    atomic_write_text(root / STATUS_FILE, json.dumps({"steps": status}, indent=2))


def schedule(steps: list[Step], status: dict[str, dict]) -> dict[str, str]:
    """What each step would do now: :data:`SKIP`, :data:`RESUME` or :data:`RUN` (see the
    module docstring)."""
    keys = step_keys(steps)
    actions: dict[str, str] = {}
    for s in steps:
        ran_with = status.get(s.name, {}).get("inputs", None if s.inputs else [])
        if ran_with != [keys[i] for i in s.inputs] or any(actions[i] != SKIP
                                                          for i in s.inputs):
            actions[s.name] = RUN
        else:
            actions[s.name] = {COMPLETE: SKIP, PARTIAL: RESUME, MISSING: RUN}[s.state(s.config)]
    return actions


def downstream(steps: list[Step], name: str) -> set[str]:
    """Every step that reads ``name``'s outputs, directly or not."""
    out: set[str] = set()
    for s in steps:
        if name in s.inputs or out & set(s.inputs):
            out.add(s.name)
    return out


def check_run_dir(root: Path, preset: str) -> None:
    """Refuse a RUN made by another preset, or a non-empty directory that is no pipeline run
    (ConfigError; nothing is touched)."""
    saved = root / CONFIG_FILE
    if saved.is_file():
        made = json.loads(saved.read_text()).get("preset")
        require(made == preset, f"{str(root)!r} was made by preset {made!r}, not {preset!r}; "
                "choose another --out")
        return
    require(not root.exists() or (root.is_dir() and not any(root.iterdir())),
            f"{str(root)!r} exists and is not a fwm pipeline run (no {CONFIG_FILE}); choose "
            "another --out")


@dataclass
class PipelineResult:
    """What one invocation did: per step its action and wall seconds; interrupted or not."""

    actions: dict[str, str]
    seconds: dict[str, float] = field(default_factory=dict)
    interrupted: bool = False


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def run_steps(root: Path, resolved: dict, steps: list[Step], progress: bool = True,
              ) -> PipelineResult:
    """Write ``RUN/pipeline.json`` and run, resume or skip every step (see :func:`schedule`).

    Stops at the first interrupted step (``interrupted``; run again to resume). The caller
    has checked the run directory (:func:`check_run_dir`) and the configs.
    """
    from cluster.runtime import shutdown_ray

    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / CONFIG_FILE, json.dumps(resolved, indent=2))
    status = load_status(root)
    keys = step_keys(steps)
    actions = schedule(steps, status)
    result = PipelineResult(actions)
    for i, s in enumerate(steps, 1):
        action = actions[s.name]
        record = {"key": keys[s.name], "inputs": [keys[n] for n in s.inputs]}
        if action == SKIP:
            _say(f"[{i}/{len(steps)}] {s.name} ({s.stage}): skipped, outputs complete")
            status[s.name] = {**status.get(s.name, {}), **record, "done": True}
            continue
        _say(f"[{i}/{len(steps)}] {s.name} ({s.stage}): "
             + ("resuming" if action == RESUME else "running"))
        for name in downstream(steps, s.name):
            status.pop(name, None)
        status[s.name] = {**record, "done": False}
        save_status(root, status)
        start = time.perf_counter()
        try:
            finished = s.execute(s.config, action == RESUME, progress)
        finally:
            shutdown_ray()
        result.seconds[s.name] = time.perf_counter() - start
        status[s.name].update(done=finished, seconds=round(result.seconds[s.name], 1))
        save_status(root, status)
        if not finished:
            result.interrupted = True
            break
    save_status(root, status)
    return result


__all__ = ["COMPLETE", "MISSING", "PARTIAL", "RESUME", "RUN", "SKIP", "PipelineResult", "Step",
           "build_steps", "check_run_dir", "downstream", "load_status", "run_steps", "schedule",
           "step_keys"]
