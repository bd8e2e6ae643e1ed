"""Data collection (``fwm collect``): training transitions, evaluation trajectories and the
paper's action-ranking sets, written as :mod:`dataset.format` shards, on one process or on Ray.

The work is cut into *shard jobs*. Shard ``i`` has its own seed, derived from ``(seed, i)``, and
a fixed size (``shard_size``, the last one smaller so the total is exact), so its content depends
neither on which worker made it nor on how many workers there are; on the CPU it is bit for bit
reproducible. A job runs ``worlds`` MJWarp worlds of :class:`sim.env.BatchedEnv` in lockstep and
observes them with :class:`sim.observation.FactoredObserver`:

* **transitions** (``kind="transitions"``): every world runs episodes of its task (tasks of the
  split assigned to worlds round robin, shifted by the shard index) with the policy (``data``,
  ``optimal`` or ``random``). Each frame is recorded — the observation before each action, the
  action, and the final frame — and finished worlds are reset with a mask. An episode ends at
  the goal, at the task's action limit or when its world becomes unstable. Dropped, never
  written, but counted: unstable episodes, training-split episodes that reached any zero-shot
  goal (the paper deletes these), and with ``policy="optimal"`` (evaluation sets) episodes that
  missed the goal. Sized in ``transitions`` (the episode that completes a shard is cut there and
  ends early) or in ``episodes`` (whole episodes only; evaluation sets use this).
* **ranking** (``kind="ranking"``, the paper's action-sequence ranking): from successful optimal
  episodes, the last ``ranking_steps`` actions and the state before them (hand empty) form a
  correct sequence; for every ``eps`` there are ``candidates - 1`` perturbed copies (each action
  moved by a vector of length ~U[0, eps] at a random angle). All sequences are re-simulated from
  the start state as parallel worlds (``BatchedEnv.reset(block_qpos=...)``): the correct one must
  reach the goal again (its final frame is the example's goal), each perturbed one must not
  and must stay stable (otherwise its noise is re-drawn, for up to ``max_resample`` rounds).

The driver writes shards through :class:`dataset.format.DatasetWriter` as jobs finish, so an
interrupted collection keeps every finished shard and ``resume`` runs only the missing ones.
"""

from __future__ import annotations

import json
import math
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import warp as wp

from cluster.driver import WorkerSpec, plan_workers, report_progress, run_jobs
from sim.blocks import WORKSPACE_X, WORKSPACE_Y
from dataset.format import (
    MANIFEST,
    DatasetError,
    DatasetWriter,
    concat_frames,
    frame_arrays,
)
from sim.env import BatchedEnv, EnvConfig
from sim.experts import POLICIES, make_policy
from dataset.fileio import atomic_write_text
from sim.observation import FactoredObserver, ObservationConfig
from sim.scene import SceneConfig
from sim.tasks import (
    ENVS,
    SPLITS,
    Task,
    default_kinds,
    goal_reached,
    tasks_for,
    zero_shot_reached,
)

KINDS = ("transitions", "ranking")
EPISODE_STRIDE = 1_000_000
"""Episode ids of shard i are i * EPISODE_STRIDE + 0, 1, ...: unique over the dataset."""
RUN_KEYS = ("workers", "address", "gpu_per_worker", "threads", "resume", "overwrite")
"""Config entries that change how a collection runs, not what it writes."""
STAGES = ("physics", "render", "crops", "policy", "write")
MAX_DRAWS = 16
"""Ranking: at most this many re-draws of one perturbed sequence per simulation round."""
POLICY_CHUNK = 64
"""Worlds per policy group (see ``_Worlds``): the unit of work of the policy threads."""
PREVIEW_WORLDS = 8
"""Worlds whose full camera images are copied to the host for shard previews."""
_WS_LO = np.array([WORKSPACE_X[0], WORKSPACE_Y[0]])
_WS_HI = np.array([WORKSPACE_X[1], WORKSPACE_Y[1]])


@dataclass
class CollectConfig:
    """One ``fwm collect`` run (see the module docstring)."""

    env: str = "cubes"
    split: str = "train"
    policy: str = "data"
    """``data`` (training sets), ``optimal`` (evaluation sets: goal-reaching episodes only) or
    ``random``; ranking sets always use the optimal expert."""
    kind: str = "transitions"
    transitions: int | None = None
    """Dataset size in transitions (exactly one of transitions / episodes / examples)."""
    episodes: int | None = None
    """Dataset size in whole episodes (evaluation sets)."""
    examples: int | None = None
    """Number of ranking examples (``kind="ranking"``)."""
    shard_size: int | None = None
    """Transitions, episodes or examples per shard; None: max(5000, 50 × worlds) transitions,
    max(100, worlds) episodes, 100 examples. A job's last in-flight episodes are discarded, so
    shards much larger than ``worlds`` waste little."""
    tasks: tuple[str, ...] = ()
    """Tasks of the split to use (empty: all of them)."""
    worlds: int = 16
    seed: int = 0
    device: str = "cpu"
    workers: int = 1
    """Parallel workers: 1 runs in this process (unless ``address`` is given), more use Ray."""
    address: str | None = None
    """Ray cluster to join (None: ``RAY_ADDRESS``, else an embedded Ray when workers > 1)."""
    gpu_per_worker: float | None = None
    threads: int | None = None
    """Policy threads per worker (None: the CPUs the worker has)."""
    colors: str = "single"
    preview_frames: int = 4
    """Full side-camera images kept for the first frames of each transitions shard."""
    eps: tuple[float, ...] = (0.01, 0.02, 0.04, 0.08)
    """Ranking: perturbation bounds [m], one example per correct sequence and eps."""
    candidates: int = 11
    """Ranking: action sequences per example, the correct one first (the paper: 1 + 10)."""
    ranking_steps: int = 4
    """Ranking: actions per sequence (the last ones of a successful optimal episode)."""
    max_resample: int = 20
    """Ranking: rounds of re-drawing a perturbed sequence that still reached the goal (or went
    unstable) before its example is dropped; a round draws several when worlds are free."""
    out: str = "data/collect"
    resume: bool = False
    overwrite: bool = False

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
    """Check ``cfg`` and fill the automatic shard size; raises ValueError naming the problem."""
    if cfg.env not in ENVS:
        raise ValueError(f"unknown env {cfg.env!r}; choose one of {', '.join(ENVS)}")
    if cfg.split not in SPLITS:
        raise ValueError(f"unknown split {cfg.split!r}; choose one of {', '.join(SPLITS)}")
    if cfg.kind not in KINDS:
        raise ValueError(f"unknown kind {cfg.kind!r}; choose one of {', '.join(KINDS)}")
    if cfg.policy not in POLICIES:
        raise ValueError(f"unknown policy {cfg.policy!r}; choose one of {', '.join(POLICIES)}")
    names = [t.name for t in tasks_for(cfg.env, cfg.split)]
    bad = [t for t in cfg.tasks if t not in names]
    if bad:
        raise ValueError(f"{', '.join(bad)} not in the {cfg.env} {cfg.split} tasks "
                         f"({', '.join(names)})")
    sizes = {k: getattr(cfg, k) for k in ("transitions", "episodes", "examples")
             if getattr(cfg, k) is not None}
    allowed = ("examples",) if cfg.kind == "ranking" else ("transitions", "episodes")
    if len(sizes) != 1 or next(iter(sizes)) not in allowed:
        raise ValueError(f"a {cfg.kind} collection needs exactly one size: "
                         + " or ".join(f"--{a}" for a in allowed))
    if cfg.kind == "transitions" and cfg.policy == "optimal" and cfg.episodes is None:
        raise ValueError("evaluation sets (policy optimal) keep only goal-reaching episodes; "
                         "size them in --episodes")
    for name in ("worlds", "workers", "candidates", "ranking_steps"):
        if getattr(cfg, name) < (2 if name == "candidates" else 1):
            raise ValueError(f"{name} must be >= {2 if name == 'candidates' else 1}, "
                             f"got {getattr(cfg, name)}")
    if cfg.total < 1:
        raise ValueError(f"{cfg.unit} must be >= 1, got {cfg.total}")
    if cfg.shard_size is None:
        cfg.shard_size = {"transitions": max(5000, 50 * cfg.worlds),
                          "episodes": max(100, cfg.worlds), "examples": 100}[cfg.unit]
    if cfg.shard_size < 1:
        raise ValueError(f"shard size must be >= 1, got {cfg.shard_size}")
    if not cfg.eps or any(e <= 0 for e in cfg.eps):
        raise ValueError(f"eps must be positive perturbation bounds, got {list(cfg.eps)}")
    if cfg.threads is not None and cfg.threads < 1:
        raise ValueError(f"threads must be >= 1, got {cfg.threads}")
    if cfg.max_resample < 0 or cfg.preview_frames < 0:
        raise ValueError("max_resample and preview_frames must be >= 0")
    if cfg.colors not in ("single", "distinct"):
        raise ValueError(f"unknown colors {cfg.colors!r}; choose single or distinct")
    if cfg.resume and cfg.overwrite:
        raise ValueError("resume and overwrite exclude each other")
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
    def __call__(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            if self.device is not None:
                wp.synchronize_device(self.device)
            self.seconds[stage] += time.perf_counter() - start


_WORKER_STATE: dict[tuple, tuple[BatchedEnv, FactoredObserver]] = {}
"""Per-process simulator cache: a worker keeps its worlds (and compiled kernels) between jobs."""


def simulator(cfg: CollectConfig, device: str) -> tuple[BatchedEnv, FactoredObserver]:
    """This process's worlds and observer for ``cfg`` on ``device``, built once and reused."""
    key = (cfg.env, cfg.worlds, device, cfg.colors)
    if key not in _WORKER_STATE:
        _WORKER_STATE.clear()
        env = BatchedEnv(EnvConfig(env=cfg.env, nworld=cfg.worlds, device=device,
                                   colors=cfg.colors))
        _WORKER_STATE[key] = (env, FactoredObserver(env))
    return _WORKER_STATE[key]


def collect_shard(job: ShardJob, spec: WorkerSpec) -> dict:
    """Make one shard (a Ray job or an inline call): its arrays and statistics.

    Returns ``index``, ``arrays`` (the shard's arrays in the dataset format), ``count`` (in the
    config's unit), ``stats`` (episodes kept and dropped, ...) and ``seconds`` per stage
    (:data:`STAGES`, plus ``other``: the job's remaining bookkeeping time).
    """
    cfg = CollectConfig(**{f.name: job.config[f.name] for f in fields(CollectConfig)})
    env, observer = simulator(cfg, job.device or spec.device)
    env_seed, policy_seed, noise_seed = shard_seeds(cfg.seed, job.index, 3)
    env.rng = np.random.default_rng(env_seed)
    timer = StageTimer(env.device)
    threads = cfg.threads or max(1, int(spec.num_cpus))
    start = time.perf_counter()
    if cfg.kind == "ranking":
        arrays, stats = _ranking_shard(cfg, job, env, observer, timer, policy_seed, noise_seed,
                                       threads)
        count = len(arrays["eps"])
    else:
        arrays, stats = _transition_shard(cfg, job, env, observer, timer, policy_seed,
                                          threads)
        count = int(len(arrays["done"]) - arrays["done"].sum()) if cfg.unit == "transitions" \
            else int(arrays["done"].sum())
    seconds = dict(timer.seconds)
    seconds["other"] = time.perf_counter() - start - sum(seconds.values())
    return dict(index=job.index, arrays=arrays, count=count, stats=stats, seconds=seconds)


# ------------------------------------------------------------------------- episodes
class _Worlds:
    """The per-world bookkeeping of a batch running episodes of assigned tasks.

    Worlds are split into *groups* of at most :data:`POLICY_CHUNK` worlds of one task, each with
    its own policy and random stream; the groups' policies and goal checks run on ``threads``
    threads (numpy releases the GIL in its array loops). The groups depend only on the number of
    worlds, so the data do not depend on the thread count.
    """

    def __init__(self, cfg: CollectConfig, env: BatchedEnv, observer: FactoredObserver,
                 timer: StageTimer, shard: int, policy: str, seed: int, threads: int) -> None:
        self.cfg, self.env, self.observer, self.timer = cfg, env, observer, timer
        self.tasks = selected_tasks(cfg)
        w = env.nworld
        self.task_of = (np.arange(w) + shard * w) % len(self.tasks)
        self.groups = [(t, chunk) for t in range(len(self.tasks))
                       for chunk in np.array_split(np.flatnonzero(self.task_of == t), math.ceil(
                           (self.task_of == t).sum() / POLICY_CHUNK)) if len(chunk)]
        rngs = [np.random.default_rng(s) for s in shard_seeds(seed, shard, len(self.groups))]
        self.policies = [make_policy(policy, self.tasks[t], env.kinds, len(idx), rng,
                                     device=env.torch_device)
                         for (t, idx), rng in zip(self.groups, rngs, strict=True)]
        self.pool = _thread_pool(threads) if threads > 1 and len(self.groups) > 1 else None
        self.max_actions = np.array([self.tasks[t].max_actions for t in self.task_of])
        self.zero_shot = np.zeros(w, bool)
        self.camera_frames = 0
        """Camera images rendered so far (worlds x cameras per render)."""
        adr = env.index.obj_qpos[:, None] + np.arange(7)[None]
        self._qpos_cols = adr.reshape(-1)
        with timer("physics"):
            env.reset()
        for p in self.policies:
            p.reset()

    def _map(self, fn, items: list) -> list:
        return list(self.pool.map(fn, items)) if self.pool else [fn(i) for i in items]

    def block_qpos(self) -> np.ndarray:
        """Free-joint qpos of every block, (nworld, nobj, 7)."""
        return self.env.world_qpos()[:, self._qpos_cols].reshape(self.env.nworld, -1, 7)

    def goals(self, pos: np.ndarray, quat: np.ndarray, zero_shot: bool = False,
              ) -> tuple[np.ndarray, np.ndarray]:
        """(nworld,) bool each: the world's own task goal is reached; and (if ``zero_shot``)
        some zero-shot goal of the env is."""
        kinds, held = self.env.kinds, self.env.held

        def check(group: tuple[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
            t, idx = group
            args = (kinds, pos[idx], quat[idx], held[idx])
            return (goal_reached(self.tasks[t], *args),
                    zero_shot_reached(self.cfg.env, *args) if zero_shot else None)

        goal, zs = np.zeros(self.env.nworld, bool), np.zeros(self.env.nworld, bool)
        for (_, idx), (g, z) in zip(self.groups, self._map(check, self.groups), strict=True):
            goal[idx] = g
            if z is not None:
                zs[idx] = z
        return goal, zs

    def observe(self, preview: bool) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The frame arrays of every world (with ``preview`` images if asked) and goal flags."""
        with self.timer("render"):
            rgb, seg = self.observer.render()
        self.camera_frames += rgb.shape[0] * rgb.shape[1]
        with self.timer("crops"):
            state = self.observer.observe_frames(rgb, seg)
            pos, quat = self.env.object_poses()
            frames = frame_arrays(state, rgb[:PREVIEW_WORLDS] if preview else None, pos)
        with self.timer("policy"):
            goal, zero_shot = self.goals(pos, quat, zero_shot=self.cfg.split == "train")
            self.zero_shot |= zero_shot
        return frames, goal

    def act(self) -> np.ndarray:
        """One (x, y) per world from each world's task policy."""
        with self.timer("policy"):
            pos, quat = self.env.object_poses()
            held = self.env.held

            def act(i: int) -> np.ndarray:
                idx = self.groups[i][1]
                return self.policies[i].act(pos[idx], quat[idx], held[idx])

            xy = np.empty((self.env.nworld, 2))
            for (_, idx), a in zip(self.groups, self._map(act, range(len(self.groups))),
                                   strict=True):
                xy[idx] = a
        return xy

    def reset(self, mask: np.ndarray, block_qpos: np.ndarray | None = None) -> None:
        """Reset the worlds in ``mask`` (new placements, or ``block_qpos``) and their policies."""
        with self.timer("physics"):
            self.env.reset(mask, block_qpos)
        for (_, idx), policy in zip(self.groups, self.policies, strict=True):
            policy.reset(mask[idx])
        self.zero_shot[mask] = False


_POOLS: dict[int, ThreadPoolExecutor] = {}


def _thread_pool(threads: int) -> ThreadPoolExecutor:
    """This process's pool of ``threads`` policy threads (made once)."""
    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="fwm-policy")
    return _POOLS[threads]


def _frame_slice(frames: dict[str, np.ndarray], w: int) -> dict[str, np.ndarray]:
    """World ``w``'s frame (``preview`` exists only for the first :data:`PREVIEW_WORLDS`)."""
    return {k: v[w:w + 1] for k, v in frames.items() if len(v) > w}


class _EpisodeBuffer:
    """The frames of every world's running episode, in preallocated (nworld, frames, ...)
    arrays: recording a step is one vectorised copy per array, not a loop over worlds."""

    def __init__(self, nworld: int, max_frames: int) -> None:
        self.nworld, self.max_frames = nworld, max_frames
        self.length = np.zeros(nworld, np.int64)
        self.arrays: dict[str, np.ndarray] = {}
        self.goal = np.zeros((nworld, max_frames), bool)
        self.action = np.full((nworld, max_frames, 3), np.nan, np.float32)
        self.preview_ok = np.zeros(nworld, bool)
        """The running episode has a preview image for every frame so far."""

    def record(self, frames: dict[str, np.ndarray], goal: np.ndarray, which: np.ndarray) -> None:
        """Append the frames of the worlds in mask ``which``."""
        idx = np.flatnonzero(which)
        t = self.length[idx]
        for k, v in frames.items():
            rows = idx[idx < len(v)]
            if k not in self.arrays:
                self.arrays[k] = np.zeros((len(v), self.max_frames) + v.shape[1:], v.dtype)
            self.arrays[k][rows, self.length[rows]] = v[rows]
        has = np.zeros(self.nworld, bool)
        if "preview" in frames:
            has[: len(frames["preview"])] = True
        self.preview_ok[idx] = np.where(t == 0, has[idx], self.preview_ok[idx] & has[idx])
        self.goal[idx, t] = goal[idx]
        self.length[idx] += 1

    def set_action(self, action: np.ndarray) -> None:
        """The action (nworld, 3) each world takes from its latest frame."""
        self.action[np.arange(self.nworld), self.length - 1] = action

    def episode(self, w: int, task: int, episode: int, transitions: int | None = None,
                ) -> dict[str, np.ndarray]:
        """World ``w``'s episode in the dataset format, cut after ``transitions`` if given."""
        n = int(self.length[w]) if transitions is None else transitions + 1
        out = {k: v[w, :n].copy() for k, v in self.arrays.items()
               if k != "preview" or (w < len(v) and self.preview_ok[w])}
        action = self.action[w, :n].copy()
        action[-1] = np.nan
        out.update(action=action, episode=np.full(n, episode, np.int64),
                   step=np.arange(n, dtype=np.int32), task=np.full(n, task, np.int16),
                   done=np.arange(n) == n - 1, goal=self.goal[w, :n].copy())
        return out

    def clear(self, mask: np.ndarray) -> None:
        """Start new episodes in the worlds of ``mask``."""
        self.length[mask] = 0
        self.action[mask] = np.nan


def _transition_shard(cfg: CollectConfig, job: ShardJob, env: BatchedEnv,
                      observer: FactoredObserver, timer: StageTimer, seed: int, threads: int,
                      ) -> tuple[dict[str, np.ndarray], dict]:
    worlds = _Worlds(cfg, env, observer, timer, job.index, cfg.policy, seed, threads)
    nworld = env.nworld
    buf = _EpisodeBuffer(nworld, int(worlds.max_actions.max()) + 1)
    stats = defaultdict(int)
    kept: list[dict] = []
    have = 0
    by_transitions = cfg.unit == "transitions"
    max_episodes = 50 * job.target + 20 * nworld
    new, goal = worlds.observe(preview=cfg.preview_frames > 0)
    buf.record(new, goal, np.ones(nworld, bool))
    while True:
        xy = worlds.act()
        buf.set_action(np.c_[xy, env.held.any(axis=1)])
        with timer("physics"):
            result = env.step(xy)
        stats["primitives"] += nworld
        new, goal = worlds.observe(preview=cfg.preview_frames > 0 and not kept)
        buf.record(new, goal, np.ones(nworld, bool))
        success = goal & ~result.unstable
        done = success | result.unstable | (env.episode_steps >= worlds.max_actions)
        finished = np.flatnonzero(done)
        for j, w in enumerate(finished):
            stats["episodes_attempted"] += 1
            if result.unstable[w]:
                stats["dropped_unstable"] += 1
            elif cfg.split == "train" and worlds.zero_shot[w]:
                stats["dropped_zero_shot_goal"] += 1
            elif cfg.policy == "optimal" and not success[w]:
                stats["dropped_goal_missed"] += 1
            else:
                size = int(buf.length[w]) - 1 if by_transitions else 1
                cut = None
                if by_transitions and have + size > job.target:
                    cut = size = job.target - have
                    stats["truncated_episodes"] += 1
                kept.append(buf.episode(w, int(worlds.task_of[w]),
                                        job.index * EPISODE_STRIDE + len(kept), cut))
                have += size
                report_progress(size)
                stats["episodes_success"] += int(success[w])
                if have >= job.target:
                    unused = np.r_[np.flatnonzero(~done), finished[j + 1:]]
                    stats["discarded_transitions"] += int((buf.length[unused] - 1).sum())
                    # The preview (if any episode has one) comes from the shard's first episode.
                    kept.sort(key=lambda e: "preview" not in e)
                    stats["camera_frames"] = worlds.camera_frames
                    return concat_frames(kept, cfg.preview_frames), dict(stats)
        if stats["episodes_attempted"] > max_episodes:
            raise RuntimeError(f"shard {job.index}: {stats['episodes_attempted']} episodes gave "
                               f"only {have} of {job.target} {cfg.unit} ({dict(stats)})")
        if done.any():
            buf.clear(done)
            worlds.reset(done)
            new, goal = worlds.observe(preview=cfg.preview_frames > 0 and not kept)
            buf.record(new, goal, done)


# -------------------------------------------------------------------------- ranking
@dataclass
class _Base:
    """A correct action sequence: its task, start state and actions."""

    task: int
    start_qpos: np.ndarray
    """(nobj, 7) block poses before the first action (hand empty, arm home)."""
    xy: np.ndarray
    """(T, 2) actions."""


def _base_sequences(cfg: CollectConfig, worlds: _Worlds, need: int, stats: dict,
                    task_index: dict[str, int]) -> list[_Base]:
    """At least ``need`` correct sequences from successful optimal episodes."""
    env, steps = worlds.env, cfg.ranking_steps
    nworld = env.nworld
    worlds.reset(np.ones(nworld, bool))
    qpos: list[list[np.ndarray]] = [[q] for q in worlds.block_qpos()]
    held: list[list[bool]] = [[False] for _ in range(nworld)]
    xys: list[list[np.ndarray]] = [[] for _ in range(nworld)]
    out: list[_Base] = []
    tries: dict[str, int] = defaultdict(int)
    usable: set[str] = set()
    while len(out) < need:
        xy = worlds.act()
        with worlds.timer("physics"):
            result = env.step(xy)
        stats["primitives"] += nworld
        with worlds.timer("policy"):
            pos, quat = env.object_poses()
            success = worlds.goals(pos, quat)[0] & ~result.unstable
            block = worlds.block_qpos()
        done = success | result.unstable | (env.episode_steps >= worlds.max_actions)
        for w in range(nworld):
            xys[w].append(xy[w])
            qpos[w].append(block[w])
            held[w].append(bool(env.held[w].any()))
        for w in np.flatnonzero(done):
            name = worlds.tasks[worlds.task_of[w]].name
            tries[name] += 1
            n = len(xys[w])
            if not success[w]:
                stats["base_failed"] += 1
            elif n < steps or held[w][n - steps]:
                stats["base_unusable"] += 1
            else:
                out.append(_Base(task_index[name], qpos[w][n - steps],
                                 np.array(xys[w][n - steps:])))
                usable.add(name)
            if tries[name] >= 50 and name not in usable:
                raise RuntimeError(f"task {name}: no successful optimal episode with >= {steps} "
                                   "actions and an empty hand before them in 50 tries; lower "
                                   "--ranking-steps or leave the task out with --tasks")
        if done.any():
            worlds.reset(done)
            fresh = worlds.block_qpos()
            for w in np.flatnonzero(done):
                qpos[w], held[w], xys[w] = [fresh[w]], [False], []
    return out


def _perturb(xy: np.ndarray, eps: float, rng: np.random.Generator) -> np.ndarray:
    """Move each action by a vector of length ~U[0, eps] at an angle ~U[0, 2π), in the
    workspace."""
    r = rng.uniform(0.0, eps, len(xy))
    theta = rng.uniform(0.0, 2 * np.pi, len(xy))
    return np.clip(xy + np.c_[r * np.cos(theta), r * np.sin(theta)], _WS_LO, _WS_HI)


def _simulate(worlds: _Worlds, sims: list[tuple[int, np.ndarray, np.ndarray]],
              render: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, list, list]:
    """Run action sequences from start states as parallel worlds, ``nworld`` at a time.

    ``sims``: (task index into ``worlds.tasks``, start block qpos (nobj, 7), actions (T, 2)).
    Returns per sim: goal reached (bool), unstable (bool), is_place per step (T,), and (with
    ``render``) the start and final frames as dicts of one-frame arrays.
    """
    env, nworld = worlds.env, worlds.env.nworld
    goal, unstable, place, starts, finals = [], [], [], [], []
    for lo in range(0, len(sims), nworld):
        chunk = sims[lo: lo + nworld]
        pad = chunk + [chunk[0]] * (nworld - len(chunk))
        worlds.reset(np.ones(nworld, bool), np.stack([s[1] for s in pad]))
        if render:
            frames, _ = worlds.observe(preview=False)
            starts += [_frame_slice(frames, w) for w in range(len(chunk))]
        bad = np.zeros(nworld, bool)
        is_place = []
        for t in range(len(pad[0][2])):
            is_place.append(env.held.any(axis=1))
            with worlds.timer("physics"):
                result = env.step(np.stack([s[2][t] for s in pad]))
            bad |= result.unstable
        if render:
            frames, _ = worlds.observe(preview=False)
            finals += [_frame_slice(frames, w) for w in range(len(chunk))]
        with worlds.timer("policy"):
            pos, quat = env.object_poses()
            task = np.array([s[0] for s in pad])
            reached = np.zeros(nworld, bool)
            for t in np.unique(task):
                idx = np.flatnonzero(task == t)
                reached[idx] = goal_reached(worlds.tasks[t], env.kinds, pos[idx], quat[idx],
                                            env.held[idx])
        goal += list(reached[: len(chunk)])
        unstable += list(bad[: len(chunk)])
        place += list(np.stack(is_place, axis=1)[: len(chunk)])
    return np.array(goal, bool), np.array(unstable, bool), np.array(place), starts, finals


def _ranking_shard(cfg: CollectConfig, job: ShardJob, env: BatchedEnv,
                   observer: FactoredObserver, timer: StageTimer, policy_seed: int,
                   noise_seed: int, threads: int) -> tuple[dict[str, np.ndarray], dict]:
    worlds = _Worlds(cfg, env, observer, timer, job.index, "optimal", policy_seed, threads)
    task_index = {t.name: i for i, t in enumerate(worlds.tasks)}
    rng = np.random.default_rng(noise_seed)
    stats: dict = defaultdict(int)
    nper = len(cfg.eps)
    examples: list[dict] = []
    while len(examples) < job.target:
        bases = _base_sequences(cfg, worlds, math.ceil((job.target - len(examples)) / nper),
                                stats, task_index)
        # The correct sequences, re-simulated from their start states.
        ok, bad, place, starts, finals = _simulate(
            worlds, [(b.task, b.start_qpos, b.xy) for b in bases], render=True)
        good = ok & ~bad
        stats["correct_not_reproduced"] += int((~good).sum())
        # Perturbed candidates of every (base, eps c), re-drawn until they miss the goal; a
        # re-draw round fills idle worlds with several draws per candidate still pending.
        pending = [(b, e, c) for b in np.flatnonzero(good) for e in range(nper)
                   for c in range(1, cfg.candidates)]
        cand: dict = {}
        cand_place: dict = {}
        for rnd in range(cfg.max_resample + 1):
            if not pending:
                break
            reps = 1 if rnd == 0 else max(1, min(MAX_DRAWS, env.nworld // len(pending)))
            draws = [(key, _perturb(bases[key[0]].xy, cfg.eps[key[1]], rng))
                     for key in pending for _ in range(reps)]
            hit, unst, pl, _, _ = _simulate(
                worlds, [(bases[k[0]].task, bases[k[0]].start_qpos, xy) for k, xy in draws],
                render=False)
            for (key, xy), h, u, p in zip(draws, hit, unst, pl, strict=True):
                if key in cand_place:
                    continue
                if h or u:
                    stats["rejected_perturbations"] += 1
                else:
                    cand[key], cand_place[key] = xy, p
            pending = [k for k in pending if k not in cand_place]
        failed = {(b, e) for b, e, _ in pending}
        stats["dropped_unverified"] += len(failed)
        for b in np.flatnonzero(good):
            for e in range(nper):
                if (b, e) in failed or len(examples) >= job.target:
                    continue
                seqs = [np.c_[bases[b].xy, place[b]]] + [
                    np.c_[cand[(b, e, c)], cand_place[(b, e, c)]]
                    for c in range(1, cfg.candidates)]
                ex = {f"start_{k}": v for k, v in starts[b].items()}
                ex.update({f"goal_{k}": v for k, v in finals[b].items()})
                ex.update(actions=np.stack(seqs).astype(np.float32)[None],
                          eps=np.array([cfg.eps[e]], np.float32),
                          task=np.array([bases[b].task], np.int16))
                examples.append(ex)
                report_progress(1)
    stats["camera_frames"] = worlds.camera_frames
    arrays = {k: np.concatenate([ex[k] for ex in examples]) for k in examples[0]}
    return arrays, dict(stats)


# ---------------------------------------------------------------------------- driver
def dataset_meta(cfg: CollectConfig) -> dict:
    """The dataset meta of a collection (manifest fields and the resolved config)."""
    obs = ObservationConfig()
    return dict(kind=cfg.kind, env=cfg.env, split=cfg.split,
                tasks=[t.name for t in selected_tasks(cfg)],
                nobj=len(default_kinds(cfg.env)), image_size=SceneConfig().image_size,
                crop_size=obs.crop_size, obs=asdict(obs), config=asdict(cfg))


def _meta_for_resume(cfg: CollectConfig, meta: dict) -> tuple[dict, dict]:
    """On resume, keep the dataset's recorded run settings (workers, address, ...): they do not
    change what is written. Returns the meta to open the writer with and this run's settings."""
    now = {k: meta["config"][k] for k in RUN_KEYS}
    manifest = Path(cfg.out) / MANIFEST
    if cfg.resume and manifest.is_file():
        old = json.loads(manifest.read_text()).get("config", {})
        meta = dict(meta, config={**meta["config"], **{k: old[k] for k in RUN_KEYS if k in old}})
    return meta, now


class CollectError(ValueError):
    """A collection that cannot start: bad settings, an output it may not touch, workers that
    do not fit the cluster, or a cluster that cannot be reached (the message says which)."""


def run_collection(cfg: CollectConfig, progress: bool = True) -> dict:
    """Collect the dataset ``cfg`` describes into ``cfg.out``; returns (and writes) the summary.

    Finished shards are written as they arrive; Ctrl-C stops the run with every finished shard
    kept (``summary["interrupted"]``) and ``resume=True`` later makes only the missing ones.
    Raises :class:`CollectError` before any work if the run cannot start. Stage seconds are
    summed over workers (worker-seconds); ``bottleneck`` names the largest.
    """
    try:
        validate(cfg)
        meta, run_settings = _meta_for_resume(cfg, dataset_meta(cfg))
        writer = DatasetWriter(cfg.out, meta, overwrite=cfg.overwrite, resume=cfg.resume)
    except (ValueError, DatasetError) as err:
        raise CollectError(str(err)) from None
    done = writer.completed_shards()
    jobs = [j for j in plan_shards(cfg) if j.index not in done]
    try:
        plan = plan_workers(cfg.workers, device=cfg.device, gpu_per_worker=cfg.gpu_per_worker,
                            jobs=len(jobs), address=cfg.address)
    except ValueError as err:
        raise CollectError(str(err)) from None
    inline, specs, cluster = plan.inline, plan.workers, plan.cluster
    totals: dict = defaultdict(float)
    write_s = [0.0]
    written: list[dict] = []

    def write(_i: int, result: dict) -> dict:
        t0 = time.perf_counter()
        entry = writer.write_shard(result["index"], result["arrays"])
        write_s[0] += time.perf_counter() - t0
        for k, v in result["stats"].items():
            totals[k] += v
        for k, v in result["seconds"].items():
            totals[f"seconds_{k}"] += v
        written.append(dict(entry, stats=result["stats"], seconds=result["seconds"]))
        return written[-1]

    start = time.perf_counter()
    interrupted = False
    try:
        run_jobs(collect_shard, jobs, plan, desc=f"collect {cfg.env}/{cfg.split}",
                 on_result=write, progress=lambda r: r["count"],
                 total=sum(j.target for j in jobs), progress_unit=cfg.unit[:-1],
                 show_progress=progress)
    except KeyboardInterrupt:
        interrupted = True
    wall = time.perf_counter() - start
    manifest = writer.manifest
    seconds = {s: totals.get(f"seconds_{s}", 0.0) for s in (*STAGES, "other")}
    seconds["write"] = write_s[0]
    summary = dict(
        env=cfg.env, split=cfg.split, kind=cfg.kind, policy=cfg.policy, unit=cfg.unit,
        requested=cfg.total, counts=manifest["counts"],
        shards=dict(total=len(plan_shards(cfg)), done=len(manifest["shards"]),
                    this_run=len(written), skipped=len(done)),
        bytes=sum(s["bytes"] for s in manifest["shards"]),
        bytes_per_transition=(sum(s["bytes"] for s in manifest["shards"])
                              / max(manifest["counts"]["transitions"], 1)),
        wall_time_s=wall,
        rate_per_s=sum(e[cfg.unit] for e in written) / wall if wall > 0 else 0.0,
        transitions_per_s=sum(e["transitions"] for e in written) / wall if wall > 0 else 0.0,
        camera_frames_per_s=totals.get("camera_frames", 0.0) / wall if wall > 0 else 0.0,
        stage_seconds=seconds,
        bottleneck=max(seconds, key=seconds.get) if written else None,
        stats={k: int(v) for k, v in totals.items() if not k.startswith("seconds_")},
        unstable_episodes=int(totals.get("dropped_unstable", 0)),
        run=dict(run_settings, inline=inline, workers=len(specs),
                 devices=[s.device for s in specs], cluster=cluster),
        interrupted=interrupted,
    )
    atomic_write_text(Path(cfg.out) / "summary.json", json.dumps(summary, indent=2))
    return summary


__all__ = ["CollectConfig", "CollectError", "KINDS", "STAGES", "ShardJob", "collect_shard",
           "dataset_meta", "default_config", "plan_shards", "run_collection", "shard_seeds",
           "simulator", "validate"]
