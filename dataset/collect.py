"""Data collection (``fwm collect``): training transitions, evaluation trajectories and the
paper's action-ranking sets, written as :mod:`dataset.format` shards, on one process or on Ray.

The config, its validation and the shard jobs are in :mod:`dataset.jobs`; a job runs
``worlds`` MJWarp worlds of :class:`sim.env.BatchedEnv` in lockstep through a
:class:`sim.runner.EpisodeRunner`, observed with :class:`sim.observation.FactoredObserver`, and
fills a transitions shard (:mod:`dataset.transitions`: episodes of the data, optimal or random
policy; training, evaluation sets) or a ranking shard (:mod:`dataset.ranking`). The driver
(:func:`run_collection`, through :mod:`cluster.driver`) writes shards through
:class:`dataset.format.DatasetWriter` as jobs finish, on a background thread
(:class:`ShardWriter`) so the next shard's simulation never waits on compression; an
interrupted collection keeps every finished shard and ``resume`` runs only the missing ones.
"""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch

from cluster.driver import WorkerPlan, WorkerSpec, plan_workers, run_jobs
from dataset.fileio import atomic_write_text
from dataset.format import RESUME_FREE_CONFIG_KEYS, DatasetWriter
from dataset.jobs import (
    STAGES,
    CollectConfig,
    ShardJob,
    StageTimer,
    plan_shards,
    selected_tasks,
    shard_runner,
    shard_seeds,
    validate,
)
from dataset.ranking import ranking_shard
from dataset.transitions import transition_shard
from sim.env import BatchedEnv, EnvConfig, Schedule
from sim.observation import FactoredObserver, ObservationConfig
from sim.scene import SceneConfig
from sim.tasks import default_kinds

JOB_TORCH_THREADS = 1
"""Torch threads while a shard job runs (its physics threads are ``--threads``): its
tensor work is many small ops (boxes, crops, IK). Measured inline on the 2-core machine, two
threads made the crops 3-6x slower while other jobs ran and saved nothing when idle (0.38 s
against 0.40 s per 200-transition shard). Shard bytes do not depend on it (tested)."""

WRITE_QUEUE = 2
"""Finished shards that may wait for the writer thread before the driver waits (memory bound)."""

_WORKER_STATE: dict[tuple, tuple[BatchedEnv, FactoredObserver]] = {}
"""Per-process simulator cache: a worker keeps its worlds (and compiled kernels) between jobs."""


def simulator(cfg: CollectConfig, device: str, threads: int | None = None,
              ) -> tuple[BatchedEnv, FactoredObserver]:
    """This process's worlds and observer for ``cfg`` on ``device`` (``threads``: physics
    threads of the mujoco backend), built once and reused."""
    key = (cfg.env, cfg.worlds, device, cfg.colors, cfg.backend, threads, cfg.timestep)
    if key not in _WORKER_STATE:
        _WORKER_STATE.clear()
        step = {} if cfg.timestep is None else dict(
            timestep=cfg.timestep, schedule=Schedule.at_timestep(cfg.timestep))
        env = BatchedEnv(EnvConfig(env=cfg.env, nworld=cfg.worlds, device=device,
                                   colors=cfg.colors, backend=cfg.backend, threads=threads,
                                   **step))
        _WORKER_STATE[key] = (env, FactoredObserver(env))
    return _WORKER_STATE[key]


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch threads, then restore the caller's count."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def collect_shard(job: ShardJob, spec: WorkerSpec) -> dict:
    """Make one shard (a Ray job or an inline call): its arrays and statistics.

    Returns ``index``, ``arrays`` (the shard's arrays in the dataset format), ``count`` (in the
    config's unit), ``stats`` (episodes kept and dropped, ...) and ``seconds`` per stage
    (:data:`STAGES`, plus ``other``: the job's remaining bookkeeping time). Runs on
    :data:`JOB_TORCH_THREADS` torch threads.
    """
    with torch_threads(JOB_TORCH_THREADS):
        return _collect_shard(job, spec)


def _collect_shard(job: ShardJob, spec: WorkerSpec) -> dict:
    cfg = CollectConfig(**{f.name: job.config[f.name] for f in fields(CollectConfig)})
    threads = cfg.threads or max(1, int(spec.num_cpus))
    env, observer = simulator(cfg, job.device or spec.device, threads)
    env_seed, policy_seed, noise_seed = shard_seeds(cfg.seed, job.index, 3)
    env.rng = np.random.default_rng(env_seed)
    timer = StageTimer(env.device)
    start = time.perf_counter()
    if cfg.kind == "ranking":
        runner = shard_runner(cfg, job, env, observer, timer, "optimal", policy_seed,
                              cfg.policy_threads)
        arrays, stats = ranking_shard(cfg, job, runner, noise_seed)
        count = len(arrays["eps"])
    else:
        runner = shard_runner(cfg, job, env, observer, timer, cfg.policy, policy_seed,
                              cfg.policy_threads)
        arrays, stats = transition_shard(cfg, job, runner)
        count = int(len(arrays["done"]) - arrays["done"].sum()) if cfg.unit == "transitions" \
            else int(arrays["done"].sum())
    seconds = dict(timer.seconds)
    seconds["other"] = time.perf_counter() - start - sum(seconds.values())
    return dict(index=job.index, arrays=arrays, count=count, stats=stats, seconds=seconds)


class ShardWriter:
    """Runs ``write(result)`` for finished shards on one background thread, in arrival order.

    :meth:`submit` returns at once unless :data:`WRITE_QUEUE` shards already wait (then it
    waits for one to be written); an error of an earlier write is raised by the next
    :meth:`submit` or by :meth:`close`, which waits for every submitted shard (also after
    Ctrl-C, so each finished shard is kept).
    """

    def __init__(self, write: Callable[[dict], object]) -> None:
        self._write = write
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="fwm-shard-writer")
        self._slots = threading.BoundedSemaphore(WRITE_QUEUE)
        self._futures: list[Future] = []

    def submit(self, result: dict) -> None:
        """Queue one finished shard's result for writing."""
        self._raise_failed()
        self._slots.acquire()
        future = self._pool.submit(self._write, result)
        future.add_done_callback(lambda _f: self._slots.release())
        self._futures.append(future)

    def close(self) -> None:
        """Wait for every queued shard; raise the first write error, if any."""
        self._pool.shutdown(wait=True)
        self._raise_failed()

    def _raise_failed(self) -> None:
        done = [f for f in self._futures if f.done()]
        failed = [f for f in done if f.exception() is not None]
        self._futures = [f for f in self._futures if f not in done or f in failed]
        if failed:
            raise failed[0].exception()


def dataset_meta(cfg: CollectConfig) -> dict:
    """The dataset meta of a collection (manifest fields and the resolved config)."""
    obs = ObservationConfig()
    return dict(kind=cfg.kind, env=cfg.env, split=cfg.split,
                tasks=[t.name for t in selected_tasks(cfg)],
                nobj=len(default_kinds(cfg.env)), image_size=SceneConfig().image_size,
                crop_size=obs.crop_size, obs=asdict(obs), config=asdict(cfg))


def _summary(cfg: CollectConfig, meta: dict, manifest: dict, written: list[dict],
             totals: dict, write_s: float, wall: float, plan: WorkerPlan, skipped: int,
             interrupted: bool) -> dict:
    """What a collection reports (``summary.json``)."""
    seconds = {s: totals.get(f"seconds_{s}", 0.0) for s in (*STAGES, "other")}
    seconds["write"] = write_s
    nbytes = sum(s["bytes"] for s in manifest["shards"])

    def rate(n: float) -> float:
        return n / wall if wall > 0 else 0.0

    return dict(
        env=cfg.env, split=cfg.split, kind=cfg.kind, policy=cfg.policy, unit=cfg.unit,
        requested=cfg.total, counts=manifest["counts"],
        shards=dict(total=len(plan_shards(cfg)), done=len(manifest["shards"]),
                    this_run=len(written), skipped=skipped),
        bytes=nbytes, bytes_per_transition=nbytes / max(manifest["counts"]["transitions"], 1),
        wall_time_s=wall,
        rate_per_s=rate(sum(e[cfg.unit] for e in written)),
        transitions_per_s=rate(sum(e["transitions"] for e in written)),
        camera_frames_per_s=rate(totals.get("camera_frames", 0.0)),
        stage_seconds=seconds,
        bottleneck=max(seconds, key=seconds.get) if written else None,
        stats={k: int(v) for k, v in totals.items() if not k.startswith("seconds_")},
        unstable_episodes=int(totals.get("dropped_unstable", 0)),
        run=dict({k: meta["config"][k] for k in RESUME_FREE_CONFIG_KEYS}, inline=plan.inline,
                 workers=len(plan.workers), devices=[s.device for s in plan.workers],
                 cluster=plan.cluster),
        interrupted=interrupted,
    )


def run_collection(cfg: CollectConfig, progress: bool = True) -> dict:
    """Collect the dataset ``cfg`` describes into ``cfg.out``; returns (and writes) the summary.

    Finished shards are written as they arrive; Ctrl-C stops the run with every finished shard
    kept (``summary["interrupted"]``) and ``resume=True`` later makes only the missing ones.
    Raises :class:`sim.config.ConfigError` (bad settings, workers that do not fit the
    cluster, a cluster that cannot be reached) or :class:`dataset.format.DatasetError` (an
    output it may not touch) before any work. Stage seconds are summed over workers
    (worker-seconds); ``bottleneck`` names the largest.
    """
    validate(cfg)
    meta = dataset_meta(cfg)
    writer = DatasetWriter(cfg.out, meta, overwrite=cfg.overwrite, resume=cfg.resume)
    done = writer.completed_shards()
    jobs = [j for j in plan_shards(cfg) if j.index not in done]
    plan = plan_workers(cfg.workers, device=cfg.device, gpu_per_worker=cfg.gpu_per_worker,
                        jobs=len(jobs), address=cfg.address)
    totals: dict = defaultdict(float)
    write_s = [0.0]
    written: list[dict] = []

    def write(result: dict) -> None:  # on the writer thread, one shard at a time
        t0 = time.perf_counter()
        entry = writer.write_shard(result["index"], result["arrays"])
        write_s[0] += time.perf_counter() - t0
        for k, v in result["stats"].items():
            totals[k] += v
        for k, v in result["seconds"].items():
            totals[f"seconds_{k}"] += v
        written.append(dict(entry, stats=result["stats"], seconds=result["seconds"]))

    background = ShardWriter(write)
    start = time.perf_counter()
    interrupted = False
    try:
        run_jobs(collect_shard, jobs, plan, desc=f"collect {cfg.env}/{cfg.split}",
                 on_result=lambda _i, result: background.submit(result),
                 progress=lambda r: r["count"], total=sum(j.target for j in jobs),
                 progress_unit=cfg.unit[:-1], show_progress=progress)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        background.close()
    wall = time.perf_counter() - start
    summary = _summary(cfg, meta, writer.manifest, written, totals, write_s[0], wall, plan,
                       skipped=len(done), interrupted=interrupted)
    atomic_write_text(Path(cfg.out) / "summary.json", json.dumps(summary, indent=2))
    return summary


__all__ = ["WRITE_QUEUE", "CollectConfig", "ShardWriter", "collect_shard", "dataset_meta",
           "run_collection", "simulator"]
