"""One decision's action grid split over long-lived Ray workers (``fwm plan --grid-workers K``).

The flat grid ``0 .. G*G`` is cut into K near-equal consecutive candidate ranges; worker k
runs :func:`planning.search.decide` on range k (``candidates=(a, b)``) with its own copy of the
model (loaded once per worker, :func:`planning.evaluate.load_model`), and the driver reduces
the K decisions with :func:`planning.search.merge_decisions`, which gives exactly the
unsharded choice. The workers live in one :class:`cluster.driver.WorkerPool` for the whole run,
so a decision costs one round trip of the observation, not a worker start.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields, is_dataclass, replace
from typing import Any

import numpy as np
import torch

from cluster.driver import WorkerPool, WorkerSpec, plan_workers
from cluster.runtime import shutdown_ray
from planning.search import Decision, Goal, SearchConfig, decide, merge_decisions


def grid_ranges(points: int, shards: int) -> list[tuple[int, int]]:
    """``shards`` near-equal consecutive ranges covering ``0 .. points`` (none empty)."""
    edges = np.linspace(0, points, min(shards, points) + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def to_device(obj: Any, device: torch.device | str) -> Any:
    """Tensors of ``obj`` (a tensor, a dataclass of tensors, or anything else) on ``device``."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device)
    if is_dataclass(obj) and not isinstance(obj, type):
        return replace(obj, **{f.name: to_device(getattr(obj, f.name), device)
                               for f in fields(obj)})
    return obj


@dataclass(frozen=True)
class GridJob:
    """One worker's part of one decision."""

    spec: Any
    """:class:`planning.evaluate.ModelSpec` (device replaced by the worker's)."""
    obs: Any
    goal: Goal
    holding: torch.Tensor
    config: SearchConfig
    candidates: tuple[int, int]
    exclude: torch.Tensor | None = None


def decide_range(job: GridJob, worker: WorkerSpec) -> Decision:
    """Run on a worker: the decision over ``job.candidates`` (tensors back on the CPU)."""
    from planning.evaluate import load_model

    model = load_model(replace(job.spec, device=worker.device))
    dec = decide(model, job.obs, to_device(job.goal, model.device), job.holding, job.config,
                 candidates=job.candidates, exclude=job.exclude)
    return to_device(dec, "cpu")


class ShardedDecider:
    """A :data:`planning.closed_loop.Decider` whose every decision is split over a pool."""

    def __init__(self, pool: WorkerPool, spec: Any, shards: int) -> None:
        self.pool, self.spec, self.shards = pool, spec, shards

    def __call__(self, obs: Any, goal: Goal, holding: torch.Tensor, config: SearchConfig,
                 exclude: torch.Tensor | None = None) -> Decision:
        obs, goal, holding, exclude = (to_device(x, "cpu") for x in (obs, goal, holding, exclude))
        jobs = [GridJob(self.spec, obs, goal, holding, config, r, exclude)
                for r in grid_ranges(config.grid ** 2, self.shards)]
        return merge_decisions(self.pool.run(decide_range, jobs, show_progress=False))


@contextmanager
def grid_decider(cfg: Any, spec: Any) -> Iterator[tuple[ShardedDecider, WorkerSpec]]:
    """A :class:`ShardedDecider` on ``cfg.grid_workers`` Ray workers, and the worker spec the
    driver's own shards run with (``cfg.device``); the workers are stopped on exit."""
    device = "cpu" if cfg.device == "cpu" else "cuda"
    plan = plan_workers(cfg.grid_workers, device=device, gpu_per_worker=cfg.gpu_per_worker,
                        address=cfg.address)
    try:
        with WorkerPool(plan) as pool:
            threads = float(torch.get_num_threads())
            yield ShardedDecider(pool, spec, cfg.grid_workers), WorkerSpec(
                0, threads, 0.0 if cfg.device == "cpu" else 1.0, cfg.device)
    finally:
        if plan.embedded:
            shutdown_ray()


__all__ = ["GridJob", "ShardedDecider", "decide_range", "grid_decider", "grid_ranges",
           "to_device"]
