"""``fwm plan``: closed-loop zero-shot planning with a trained ensemble or the oracle.

Every task's episodes are cut into *shards* of ``worlds`` episodes; a shard is one round of
:mod:`planning.closed_loop` (expert twin for the goal examples, then planning, all worlds in
lockstep). Shards are jobs of the one Ray driver (:func:`cluster.driver.run_jobs`): one per
worker (GPU, fraction of a GPU, or CPU), a worker failure re-runs the shard. Each finished
shard is written atomically (``shards/<task>/<i>.json`` + ``.npz``, :mod:`dataset.fileio`), so
Ctrl-C keeps finished shards and ``--resume`` skips them. With ``--grid-workers K`` the shards
run here and every decision's action grid is split over K long-lived Ray workers
(:mod:`planning.grid_workers`), reduced by :func:`planning.search.merge_decisions`.

Goal examples: the final observation of the optimal expert's run from the same initial
placement (see :mod:`planning.closed_loop`); worlds whose expert fails are reported as
``no_goal`` and not planned.

Heuristic: ``fwm`` = Algorithm 1 (``interchangeable``) in Cubes, Algorithm 2 (``sequential``,
the expert's placement order) in Shapes; ``l2`` = Algorithm 3. The ensemble's value is the
mean of the members' heuristics. δ: ``--delta``, else ``RUN/planning.json``'s (written by
``benchmarks/plan_delta_sweep.py --write``), else the paper's 0.175; the oracle's default is
its own :data:`planning.oracle.DELTA`.

Outputs (:mod:`planning.outputs`): ``config.json`` (resolved), ``summary.json``,
``episodes.jsonl``, ``episodes.gif``, ``final_states.png``, ``heatmap.png`` and with
``--save-states`` ``model.xml`` + ``states/<task>/episode_XXXXX.npz`` (qpos per physics step).
"""

from __future__ import annotations

import json
import math
import shutil
import time
import zlib
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from cluster.driver import WorkerSpec, check_device, plan_workers, run_jobs
from cluster.runtime import shutdown_ray
from dataset.fileio import atomic_write_bytes, atomic_write_text
from planning.closed_loop import MAX_ACTIONS, expert_goals, local_decider, plan_round
from planning.heuristics import MATCH_COSTS
from planning.models import PRECISIONS, EnsembleModel
from planning.oracle import DELTA as ORACLE_DELTA
from planning.oracle import LATENT_DIM, OracleModel
from planning.search import SearchConfig, pairs_per_chunk
from sim.blocks import WORKSPACE_X
from sim.config import (
    ConfigError,
    check_choices,
    check_min,
    describe_mismatch,
    option,
    require,
    resume_mismatch,
)
from sim.tasks import (
    ENVS,
    SPLITS,
    TASKS,
    Task,
    _assignments,
    _shapes_task,
    default_kinds,
    parse_structure,
    tasks_for,
)

PAPER_DELTA = 0.175
"""δ of the paper (grid search on stack4, in its latent scale)."""
PLANNING_FILE = "planning.json"
"""A run's planning settings (δ), next to its ``config.json``."""
HEURISTICS = ("fwm", "l2")
FREE = ("workers", "grid_workers", "gpu_per_worker", "address", "device", "resume", "overwrite",
        "progress", "out", "gifs")
"""Settings that may change on ``--resume`` (how the run runs, not what it makes)."""


@dataclass
class PlanConfig:
    """One ``fwm plan`` run."""

    model: str = option("oracle", help="a finished training run directory, or 'oracle'")
    env: str = option("cubes", choices=ENVS, help="environment")
    tasks: tuple[str, ...] = option(("train",), help="task names, Shapes structure strings "
                                    "(e.g. 2b1l2r), or the splits train / zero_shot / all")
    episodes: int = option(100, help="episodes per task")
    worlds: int = option(16, help="worlds per shard (simulated in lockstep)")
    members: tuple[int, ...] | None = option(None, help="one number M: the first M members; "
                                             "several: those member indices (default all)")
    heuristic: str = option("fwm", choices=HEURISTICS, help="fwm (Alg. 1 Cubes / Alg. 2 "
                            "Shapes) or l2 (Alg. 3)")
    grid: int = option(100, help="grid points per workspace axis")
    delta: float | None = option(None, help="goal threshold; default the run's planning.json, "
                                 f"else {PAPER_DELTA} (oracle: {ORACLE_DELTA})")
    match_cost: str = option("l2", choices=MATCH_COSTS, help="per-pair matching cost")
    memory_budget: int = option(2**30, help="bytes of working memory per chunk of candidates")
    precision: str = option("fp32", choices=PRECISIONS, help="arithmetic of the transitions")
    compile: bool = option(False, help="torch.compile the candidate transitions (fuses the "
                           "edge ops; the first decision compiles)")
    max_actions: int = option(MAX_ACTIONS, help="actions per episode")
    failed_pick_radius: float = option(0.0, help="after a pick that leaves the gripper empty, "
                                       "do not pick within this distance [m] of it again until "
                                       "a pick succeeds (0: off, the paper's planner)")
    device: str = option("cpu", help="cpu, cuda or cuda:N (cuda:N only with one worker)")
    workers: int = option(1, help="Ray workers; shards of episodes are spread over them")
    grid_workers: int = option(1, help="Ray workers that split every decision's action grid")
    gpu_per_worker: float | None = option(None, help="GPU fraction per worker (default: one "
                                          "GPU each, shared evenly when fewer GPUs)")
    address: str | None = option(None, help="Ray cluster address (default: embedded Ray)")
    seed: int = option(0, help="seed of placements and expert")
    out: str = option("runs/plan", help="output directory")
    save_states: bool = option(False, help="write model.xml and every episode's qpos (.npz)")
    gifs: int = option(4, help="episodes of the first shard animated in episodes.gif")
    resume: bool = option(False, help="continue the run in --out (skip finished shards)")
    overwrite: bool = option(False, help="allow a non-empty --out (its old results are removed)")
    progress: bool = option(True, help="tqdm progress bar", cli=False)


def default_config() -> PlanConfig:
    """100 oracle episodes of the Cubes training task on the CPU."""
    return PlanConfig()


# ---------------------------------------------------------------------------- resolution


def resolve_tasks(env: str, names: tuple[str, ...]) -> list[Task]:
    """The tasks of ``names``: registered tasks, splits (train / zero_shot / all) or, for
    Shapes, any grammar string the env's blocks can build. Raises ConfigError."""
    out: list[Task] = []
    for name in names:
        if name in SPLITS or name == "all":
            found = [t for s in SPLITS if name in (s, "all") for t in tasks_for(env, s)]
        elif name in TASKS[env]:
            found = [TASKS[env][name]]
        else:
            found = [_custom_structure(env, name)]
        out += [t for t in found if t.name not in {o.name for o in out}]
    require(bool(out), "no tasks given")
    return out


def _custom_structure(env: str, name: str) -> Task:
    """A Shapes grammar string outside the registry (a zero-shot task) the expert can build."""
    require(env == "shapes", f"unknown {env} task {name!r}; valid: {', '.join(TASKS[env])}, "
            "train, zero_shot, all")
    try:
        parse_structure(name)
    except ValueError as err:
        raise ConfigError(f"unknown shapes task {name!r}: {err}") from None
    task = _shapes_task(name, "zero_shot")
    kinds = tuple(int(k) for k in default_kinds(env))
    require(len(_assignments(task, kinds)) > 0, f"the expert cannot build {name!r}: it needs "
            f"more blocks of some kind than the shapes env has")
    return task


def search_heuristic(env: str, heuristic: str) -> str:
    """The :mod:`planning.heuristics` name of ``--heuristic`` in ``env``."""
    if heuristic == "l2":
        return "l2"
    return "interchangeable" if env == "cubes" else "sequential"


def run_delta(run: str | Path) -> float | None:
    """δ stored in ``RUN/planning.json`` (None when absent)."""
    path = Path(run) / PLANNING_FILE
    return float(json.loads(path.read_text())["delta"]) if path.is_file() else None


def resolved_delta(cfg: PlanConfig) -> float:
    """``--delta``, else the run's stored δ, else the paper's (oracle: its own)."""
    if cfg.delta is not None:
        return float(cfg.delta)
    if cfg.model == "oracle":
        return ORACLE_DELTA
    stored = run_delta(cfg.model)
    return PAPER_DELTA if stored is None else stored


def oracle_pick_radius(grid: int) -> float:
    """Half-width [m] of the region around a block's centre where the oracle's picks succeed:
    at least 5 mm, and wide enough to hold a grid point (0.6 grid steps)."""
    step = (WORKSPACE_X[1] - WORKSPACE_X[0]) / (grid - 1)
    return max(0.005, 0.6 * step)


@dataclass(frozen=True)
class ModelSpec:
    """Everything a worker needs to build the planning model (picklable)."""

    model: str
    env: str
    delta: float
    members: tuple[int, ...] | None
    device: str
    precision: str
    grid: int
    compile: bool

    @property
    def member_selection(self) -> int | tuple[int, ...] | None:
        """``--members`` as :func:`planning.models.select_members` takes it."""
        if self.members is None or len(self.members) > 1:
            return self.members
        return self.members[0]


def model_spec(cfg: PlanConfig, device: str | None = None) -> ModelSpec:
    """The :class:`ModelSpec` of ``cfg`` (on ``device``, default ``cfg.device``)."""
    return ModelSpec(cfg.model, cfg.env, resolved_delta(cfg), cfg.members,
                     device or cfg.device, cfg.precision, cfg.grid, cfg.compile)


@lru_cache(maxsize=4)
def load_model(spec: ModelSpec) -> Any:
    """The planning model of ``spec`` (cached per process: workers keep it between jobs)."""
    if spec.model == "oracle":
        members = spec.member_selection
        count = 1 if members is None else (members if isinstance(members, int) else len(members))
        return OracleModel(members=count, device=spec.device, delta=spec.delta,
                           pick_radius=oracle_pick_radius(spec.grid))
    return EnsembleModel.from_run(spec.model, spec.env, len(default_kinds(spec.env)), spec.delta,
                                  members=spec.member_selection, device=spec.device,
                                  precision=spec.precision, compile=spec.compile)


def search_config(cfg: PlanConfig) -> SearchConfig:
    """The per-decision search settings of ``cfg``."""
    return SearchConfig(grid=cfg.grid, heuristic=search_heuristic(cfg.env, cfg.heuristic),
                        match_cost=cfg.match_cost, memory_budget=cfg.memory_budget,
                        failed_pick_radius=cfg.failed_pick_radius)


def validate(cfg: PlanConfig) -> list[Task]:
    """Check ``cfg`` before anything is written; returns its tasks. Raises ConfigError."""
    check_choices(cfg)
    for name, value in (("--episodes", cfg.episodes), ("--worlds", cfg.worlds),
                        ("--workers", cfg.workers), ("--grid-workers", cfg.grid_workers),
                        ("--max-actions", cfg.max_actions)):
        check_min(name, value, 1)
    check_min("--gifs", cfg.gifs, 0)
    require(cfg.workers == 1 or cfg.grid_workers == 1, "--workers and --grid-workers cannot "
            "both exceed 1: shard the episodes or every decision's grid, not both")
    require(not (cfg.resume and cfg.overwrite), "--resume and --overwrite exclude each other")
    tasks = resolve_tasks(cfg.env, cfg.tasks)
    search = search_config(cfg)
    search.validate()
    if cfg.workers == 1 and cfg.grid_workers == 1:
        check_device(cfg.device)
    model = load_model(model_spec(cfg, device="cpu"))
    nobj = len(default_kinds(cfg.env))
    dim = LATENT_DIM if isinstance(model, OracleModel) else model.ensemble.config.latent_dim
    pairs_per_chunk(model, nobj, nobj, dim, cfg.memory_budget)
    _check_out(cfg)
    return tasks


def _check_out(cfg: PlanConfig) -> None:
    out = Path(cfg.out)
    if cfg.resume:
        saved = out / "config.json"
        require(saved.is_file(), f"--resume: {str(out)!r} holds no plan run (no config.json)")
        diff = resume_mismatch(json.loads(saved.read_text()), asdict(cfg), FREE)
        require(not diff, f"--resume with other settings than {str(out)!r}: "
                f"{describe_mismatch(diff)}")
        return
    require(cfg.overwrite or not out.exists() or (out.is_dir() and not any(out.iterdir())),
            f"output {str(out)!r} exists and is not empty; pass --resume, --overwrite or "
            "choose another --out")


# ---------------------------------------------------------------------------- shards


@dataclass(frozen=True)
class Shard:
    """One round of episodes of one task (a job)."""

    task: Task
    index: int
    episodes: int
    first_episode: int
    seed: int

    @property
    def name(self) -> str:
        return f"{self.task.name}/{self.index:04d}"


def shards(cfg: PlanConfig, tasks: list[Task]) -> list[Shard]:
    """Every task's episodes in shards of ``cfg.worlds`` (seeds fixed by task name and index,
    so a shard's episodes do not depend on the other tasks or on the worker count)."""
    out = []
    for task in tasks:
        for i in range(math.ceil(cfg.episodes / cfg.worlds)):
            n = min(cfg.worlds, cfg.episodes - i * cfg.worlds)
            seed = int(np.random.SeedSequence([cfg.seed, zlib.crc32(task.name.encode()), i])
                       .generate_state(1)[0])
            out.append(Shard(task, i, n, i * cfg.worlds, seed))
    return out


def shard_paths(out: Path, shard: Shard) -> tuple[Path, Path]:
    """The JSON record and the npz arrays of a finished shard."""
    base = out / "shards" / shard.task.name / f"{shard.index:04d}"
    return base.with_suffix(".json"), base.with_suffix(".npz")


@dataclass(frozen=True)
class ShardJob:
    """What a worker needs for one shard."""

    cfg: PlanConfig
    shard: Shard
    gif_worlds: tuple[int, ...]
    keep_heatmap: bool


def run_shard(job: ShardJob, spec: WorkerSpec, decider: Any = None) -> dict:
    """Plan one shard on a worker (or inline); returns records and arrays for the driver."""
    from planning.outputs import StateWriter, shard_envs

    cfg, shard = job.cfg, job.shard
    model = load_model(model_spec(cfg, spec.device))
    env, observer = shard_envs(cfg.env, min(cfg.worlds, cfg.episodes), spec.device)
    env.rng = np.random.default_rng(shard.seed)
    block_qpos = env.sample_placements(env.nworld)
    active = np.arange(env.nworld) < shard.episodes
    oracle = isinstance(model, OracleModel)
    goals = expert_goals(env, shard.task, block_qpos, active, shard.seed, observer, oracle)
    states = StateWriter(env, Path(cfg.out), shard) if cfg.save_states else None
    result = plan_round(env, shard.task, model, decider or local_decider(model),
                        search_config(cfg), block_qpos, goals, active, observer,
                        max_actions=cfg.max_actions, keep_heatmap=job.keep_heatmap, views=True,
                        gif_worlds=job.gif_worlds, hook=states.hook if states else None)
    for i, e in enumerate(result.episodes):
        e["episode"] = shard.first_episode + i
        e["expert_actions"] = int(goals.actions[i])
    return dict(shard=shard.name, episodes=result.episodes, latencies=result.latencies,
                worlds=shard.episodes, arrays=_arrays(result, shard))


def _arrays(result: Any, shard: Shard) -> dict[str, np.ndarray]:
    """The shard's pictures as arrays: final views, heat map, GIF frames and chosen actions."""
    arrays = {"final_views": result.final_views[: shard.episodes]}
    if result.heatmap is not None:
        arrays["heatmap"] = result.heatmap
    for w, frames in result.frames.items():
        arrays[f"frames_{w}"] = np.stack(frames)
        arrays[f"actions_{w}"] = np.asarray(result.frame_actions.get(w, np.zeros((0, 2))))
    return arrays


def save_shard(out: Path, shard: Shard, result: dict) -> dict:
    """Write a finished shard atomically (arrays first, then the record that marks it done);
    returns the record without its arrays."""
    import io

    record_path, arrays_path = shard_paths(out, shard)
    buf = io.BytesIO()
    np.savez_compressed(buf, **result.pop("arrays"))
    atomic_write_bytes(arrays_path, buf.getvalue())
    atomic_write_text(record_path, json.dumps(result))
    return result


def load_shard(out: Path, shard: Shard) -> dict | None:
    """A finished shard's record (None when not finished)."""
    path = shard_paths(out, shard)[0]
    return json.loads(path.read_text()) if path.is_file() else None


# ---------------------------------------------------------------------------- the run


def run_plan(cfg: PlanConfig) -> dict:
    """Run ``cfg`` (validated first: nothing is written for bad input); returns the summary."""
    from planning.grid_workers import grid_decider
    from planning.outputs import write_outputs
    from planning.summary import summarize

    tasks = validate(cfg)
    out = Path(cfg.out)
    if cfg.overwrite:
        for sub in ("shards", "states"):
            shutil.rmtree(out / sub, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.json", json.dumps(asdict(cfg), indent=2))
    jobs = shards(cfg, tasks)
    done = {s.name: r for s in jobs if (r := load_shard(out, s)) is not None}
    todo = [ShardJob(cfg, s, tuple(range(min(cfg.gifs, s.episodes))) if i == 0 else (),
                     keep_heatmap=s.index == 0)
            for i, s in enumerate(jobs) if s.name not in done]
    interrupted = False
    start = time.perf_counter()
    try:
        if cfg.grid_workers > 1:
            with grid_decider(cfg, model_spec(cfg)) as (decider, spec):
                _run_jobs_here(cfg, out, todo, done, decider, spec)
        else:
            _run_jobs(cfg, out, todo, done)
    except KeyboardInterrupt:
        interrupted = True
    records = [done[s.name] for s in jobs if s.name in done]
    summary = summarize(cfg, tasks, records, resolved_delta(cfg), interrupted)
    summary["member_count"] = load_model(model_spec(cfg, device="cpu")).members
    summary["wall_s"] = time.perf_counter() - start  # this invocation (a resume: its part)
    write_outputs(cfg, out, tasks, jobs, records, summary)
    return summary


def _run_jobs(cfg: PlanConfig, out: Path, todo: list[ShardJob], done: dict) -> None:
    """Shards as jobs of the Ray driver (inline for one worker)."""
    plan = plan_workers(cfg.workers, device=cfg.device, gpu_per_worker=cfg.gpu_per_worker,
                        jobs=max(len(todo), 1), address=cfg.address)

    def finished(i: int, result: dict) -> dict:
        done[todo[i].shard.name] = save_shard(out, todo[i].shard, result)
        return done[todo[i].shard.name]

    try:
        run_jobs(run_shard, todo, plan, on_result=finished, progress=lambda r: r["worlds"],
                 total=sum(j.shard.episodes for j in todo), progress_unit="episode",
                 desc=f"plan {cfg.env}", show_progress=cfg.progress)
    finally:
        if plan.embedded:
            shutdown_ray()


def _run_jobs_here(cfg: PlanConfig, out: Path, todo: list[ShardJob], done: dict, decider: Any,
                   spec: WorkerSpec) -> None:
    """Shards one after the other in this process, decisions split over the grid workers."""
    from tqdm import tqdm

    with tqdm(total=sum(j.shard.episodes for j in todo), unit="episode",
              desc=f"plan {cfg.env}", disable=not cfg.progress) as bar:
        for job in todo:
            result = run_shard(replace(job, cfg=cfg), spec, decider)
            done[job.shard.name] = save_shard(out, job.shard, result)
            bar.update(job.shard.episodes)


__all__ = ["HEURISTICS", "PAPER_DELTA", "PLANNING_FILE", "ModelSpec", "PlanConfig", "Shard",
           "default_config", "load_model", "model_spec", "oracle_pick_radius",
           "resolve_tasks", "resolved_delta", "run_delta", "run_plan", "run_shard",
           "search_config", "search_heuristic", "shards", "validate"]
