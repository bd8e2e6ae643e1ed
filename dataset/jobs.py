"""What a collection makes (``fwm collect``): its config, its validation and its shard jobs.

The work is cut into *shard jobs*. Shard ``i`` has its own seeds, derived from ``(seed, i)``,
and a fixed size (``shard_size``, the last one smaller so the total is exact), so its content
depends neither on which worker made it nor on how many workers there are; on the CPU it is
bit for bit reproducible. :func:`shard_runner` sets up a job's worlds as a
:class:`sim.runner.EpisodeRunner`; :mod:`dataset.transitions` and :mod:`dataset.ranking` fill
the shards, :mod:`dataset.collect` drives the jobs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass

import numpy as np
import warp as wp

from dataset.format import KINDS, frame_arrays
from sim.config import check_choice, check_choices, check_min, option, require
from sim.env import BatchedEnv
from sim.experts import POLICIES
from sim.observation import FactoredObserver
from sim.physics import BACKENDS
from sim.runner import EpisodeRunner, expert_policies, policy_groups
from sim.tasks import ENVS, SPLITS, Task, tasks_for

STAGES = ("physics", "render", "crops", "policy", "write")
PREVIEW_WORLDS = 8
"""Worlds whose full camera images are copied to the host for shard previews."""
SIZES = ("transitions", "episodes", "examples")


@dataclass
class CollectConfig:
    """One ``fwm collect`` run (see :mod:`dataset.collect`)."""

    env: str = option("cubes", help=f"environment: one of {', '.join(ENVS)}")
    split: str = option("train", help="task split", choices=SPLITS)
    policy: str = option("data", help=f"one of {', '.join(POLICIES)}: data (training sets), "
                         "optimal (evaluation sets: goal-reaching episodes only) or random; "
                         "ranking sets always use the optimal expert")
    kind: str = option("transitions", help="what to collect", choices=KINDS, cli=False)
    transitions: int | None = option(None, help="dataset size in transitions (exactly one of "
                                     "--transitions, --episodes, --examples)")
    episodes: int | None = option(None, help="dataset size in whole episodes (evaluation sets)")
    examples: int | None = option(None, help="number of ranking examples (--ranking)")
    shard_size: int | None = option(
        None, cli=False, help="transitions, episodes or examples per shard; None: "
        "max(5000, worlds x the longest episode) transitions, max(100, worlds) episodes, "
        "100 examples")
    tasks: tuple[str, ...] = option((), help="tasks of the split to use (default: all)")
    worlds: int = option(16, help="worlds per worker, simulated in lockstep")
    seed: int = option(0, help="seed of the run (each shard derives its own)")
    device: str = option("cpu", help="cpu, cuda or cuda:N")
    backend: str = option("auto", help="physics backend: warp (MJWarp), mujoco (plain MuJoCo "
                          "on threads, CPU only); auto is mujoco on the CPU, warp on CUDA",
                          choices=BACKENDS)
    timestep: float | None = option(None, help="physics step [s] (default: the scene's, 2 ms); "
                                    "each primitive phase keeps its duration, so 0.003 runs "
                                    "322 steps per primitive instead of 480")
    workers: int = option(1, help="parallel workers: 1 runs in this process (unless --address "
                          "is given), more use Ray")
    address: str | None = option(None, help="Ray cluster to join (default: RAY_ADDRESS, else "
                                 "an embedded Ray when --workers > 1)")
    gpu_per_worker: float | None = option(None, help="GPU fraction per Ray worker")
    threads: int | None = option(None, help="physics threads per worker (mujoco backend; "
                                 "default: its CPUs)")
    policy_threads: int = option(1, help="threads of the policy groups' actions and goal "
                                 "checks; numpy policies hold the GIL, so more threads are "
                                 "slower (measured: see the README)")
    colors: str = option("single", help="block colours", choices=("single", "distinct"))
    preview_frames: int = option(4, help="full side-camera images kept for the first frames "
                                 "of each transitions shard")
    eps: tuple[float, ...] = option((0.01, 0.02, 0.04, 0.08), help="ranking: perturbation "
                                    "bounds in metres; a shard's examples are spread evenly "
                                    "over them (one per correct sequence and eps)")
    candidates: int = option(11, help="ranking: action sequences per example, the correct one "
                             "first, then copies with every action perturbed (the paper: "
                             "1 + 10)")
    max_resample: int = option(20, help="ranking: rounds of re-drawing the copies that still "
                               "reached the goal (or went unstable), each round one batch of "
                               "worlds, before their example is replaced")
    out: str = option("runs/data", help="dataset directory")
    resume: bool = option(False, help="make only the missing shards", cli=False)
    overwrite: bool = option(False, help="replace an existing dataset", cli=False)

    @property
    def unit(self) -> str:
        """What the size counts: ``transitions``, ``episodes`` or ``examples``."""
        if self.kind == "ranking":
            return "examples"
        return "episodes" if self.episodes is not None else "transitions"

    @property
    def total(self) -> int:
        """The requested dataset size in :attr:`unit`."""
        return int(getattr(self, self.unit))


def default_config() -> CollectConfig:
    """1000 Cubes training transitions of the data policy in 16 CPU worlds."""
    return CollectConfig(transitions=1000)


def validate(cfg: CollectConfig) -> CollectConfig:
    """Check ``cfg`` and fill the automatic shard size; raises ConfigError naming the problem."""
    check_choice("env", cfg.env, ENVS)
    check_choice("policy", cfg.policy, POLICIES)
    check_choices(cfg)
    names = [t.name for t in tasks_for(cfg.env, cfg.split)]
    bad = [t for t in cfg.tasks if t not in names]
    require(not bad, f"{', '.join(bad)} not in the {cfg.env} {cfg.split} tasks "
            f"({', '.join(names)})")
    given = [k for k in SIZES if getattr(cfg, k) is not None]
    allowed = ("examples",) if cfg.kind == "ranking" else ("transitions", "episodes")
    require(len(given) == 1 and given[0] in allowed,
            f"a {cfg.kind} collection needs exactly one size: "
            + " or ".join(f"--{a}" for a in allowed)
            + ("" if cfg.kind == "ranking" else " (--examples sizes --ranking sets)"))
    require(not (cfg.kind == "transitions" and cfg.policy == "optimal" and cfg.episodes is None),
            "evaluation sets (policy optimal) keep only goal-reaching episodes; size them in "
            "--episodes")
    for name in ("worlds", "workers"):
        check_min(name, getattr(cfg, name), 1)
    check_min("candidates", cfg.candidates, 2)
    check_min(cfg.unit, cfg.total, 1)
    if cfg.shard_size is None:  # transitions: one longest episode per world, so that on a
        # GPU with thousands of worlds a shard is written while the next one is simulated
        longest = max(t.max_actions for t in selected_tasks(cfg))
        cfg.shard_size = {"transitions": max(5000, cfg.worlds * longest),
                          "episodes": max(100, cfg.worlds), "examples": 100}[cfg.unit]
    check_min("shard size", cfg.shard_size, 1)
    require(bool(cfg.eps) and all(e > 0 for e in cfg.eps),
            f"eps must be positive perturbation bounds, got {list(cfg.eps)}")
    if cfg.threads is not None:
        check_min("threads", cfg.threads, 1)
    check_min("policy threads", cfg.policy_threads, 1)
    check_min("max_resample", cfg.max_resample, 0)
    require(cfg.timestep is None or cfg.timestep > 0,
            f"timestep must be > 0 s, got {cfg.timestep}")
    check_min("preview_frames", cfg.preview_frames, 0)
    require(not (cfg.resume and cfg.overwrite), "resume and overwrite exclude each other")
    require(cfg.backend != "mujoco" or not cfg.device.startswith("cuda"),
            "the mujoco backend runs on the CPU; use --backend warp or auto with --device cuda")
    return cfg


def selected_tasks(cfg: CollectConfig) -> tuple[Task, ...]:
    """The tasks a collection uses, in registry order."""
    return tuple(t for t in tasks_for(cfg.env, cfg.split) if not cfg.tasks or t.name in cfg.tasks)


# --------------------------------------------------------------------------------- jobs
@dataclass(frozen=True)
class ShardJob:
    """One shard to make: its index, its size and the run's config (its seeds derive from the
    config's seed and the index)."""

    index: int
    target: int
    """Transitions, episodes or examples in this shard."""
    config: dict
    device: str | None = None
    """Device to simulate on; None: the worker's (``WorkerSpec.device``)."""


def plan_shards(cfg: CollectConfig) -> list[ShardJob]:
    """Every shard of the dataset: ``shard_size`` each, the last one the remainder."""
    n = math.ceil(cfg.total / cfg.shard_size)
    conf = asdict(cfg)
    return [ShardJob(i, min(cfg.shard_size, cfg.total - i * cfg.shard_size), conf)
            for i in range(n)]


def shard_seeds(seed: int, index: int, n: int) -> list[int]:
    """``n`` independent integer seeds of shard ``index`` of a run with ``seed``."""
    return [int(s) for s in np.random.SeedSequence([seed, index]).generate_state(n)]


class StageTimer:
    """Wall time per stage; on a GPU each stage waits for its device work to finish."""

    def __init__(self, device: wp.context.Device | None = None) -> None:
        self.device = device
        self.seconds: dict[str, float] = dict.fromkeys(STAGES, 0.0)

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            if self.device is not None:
                wp.synchronize_device(self.device)
            self.seconds[stage] += time.perf_counter() - start


def shard_runner(cfg: CollectConfig, job: ShardJob, env: BatchedEnv, observer: FactoredObserver,
                 timer: StageTimer, policy: str, seed: int, threads: int) -> EpisodeRunner:
    """The worlds of shard ``job``, freshly reset: the split's tasks assigned round robin
    (shifted by the shard index), one ``policy`` per policy group, group g drawing from the
    g-th of ``shard_seeds(seed, job.index, groups)``."""
    tasks = selected_tasks(cfg)
    w = env.nworld
    task_of = (np.arange(w) + job.index * w) % len(tasks)
    groups = policy_groups(task_of, len(tasks))
    rngs = [np.random.default_rng(s) for s in shard_seeds(seed, job.index, len(groups))]
    runner = EpisodeRunner(env, tasks, expert_policies(policy, env, tasks, groups, rngs),
                           task_of=task_of, groups=groups, observer=observer, threads=threads,
                           timer=timer)
    runner.reset()
    return runner


def frames(runner: EpisodeRunner, preview: bool) -> dict[str, np.ndarray]:
    """The frame arrays (:func:`dataset.format.frame_arrays`) of every world at the runner's
    current state, with the first worlds' camera images if ``preview``."""
    rgb, _ = runner.render()
    state = runner.observation()
    with runner.timer("crops"):
        pos, _ = runner.env.object_poses()
        return frame_arrays(state, rgb[:PREVIEW_WORLDS] if preview else None, pos)


__all__ = ["PREVIEW_WORLDS", "STAGES", "CollectConfig", "ShardJob", "StageTimer",
           "default_config", "frames", "plan_shards", "selected_tasks", "shard_runner",
           "shard_seeds", "validate"]
