"""The Ray runtime shared by collection, training and evaluation: start or join a cluster, plan
one worker per GPU (or CPU process), and run many jobs on those workers with retries.

* :func:`init_ray` joins the cluster at ``RayConfig.address`` (else ``RAY_ADDRESS``), or starts
  an embedded single-node Ray. The embedded cluster keeps Ray's token authentication on
  (``RAY_AUTH_MODE=token``; Ray writes a token to ``~/.ray/auth_token`` on first use), binds
  the dashboard (off by default) to 127.0.0.1 only, sends no usage statistics and keeps worker
  output out of the driver's terminal.
* :func:`plan_workers` turns the cluster's resources into :class:`WorkerSpec` s: one worker per
  GPU (or ``gpu_per_worker`` GPUs each), else one CPU process per CPU core.
* :func:`run_tasks` runs ``fn(payload, spec)`` for every payload on long-lived Ray actors (one
  per spec, so a worker keeps its simulator or model between jobs), re-runs a job whose worker
  died on a fresh actor, shows a tqdm bar as results arrive, and kills every actor on Ctrl-C.
  ``inline=True`` runs the same jobs in this process without Ray (one worker, no start-up cost).

Inside a Ray worker with a GPU, Ray sets ``CUDA_VISIBLE_DEVICES`` to its GPU, so the device is
``cuda`` (``cuda:0`` in that process).
"""

from __future__ import annotations

import os
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from tqdm import tqdm

LOCALHOST = "127.0.0.1"


@dataclass
class RayConfig:
    """Which Ray cluster to use and how to start an embedded one."""

    address: str | None = None
    """Cluster to join (``ray://…`` or ``host:port``); None: ``RAY_ADDRESS`` if set, else start
    an embedded single-node Ray."""
    num_cpus: int | None = None
    """CPUs of the embedded cluster (None: all); must be None when joining a cluster."""
    num_gpus: int | None = None
    """GPUs of the embedded cluster (None: all visible); must be None when joining."""
    dashboard: bool = False
    """Start the dashboard of the embedded cluster (bound to 127.0.0.1, token required)."""
    namespace: str = "fwm"


def default_config() -> RayConfig:
    """Embedded Ray (or ``RAY_ADDRESS``) with all local CPUs and GPUs, no dashboard."""
    return RayConfig()


@dataclass(frozen=True)
class WorkerSpec:
    """The resources of one worker: what its Ray actor reserves and the torch/Warp device."""

    index: int
    num_cpus: float
    num_gpus: float
    device: str
    """``cpu`` or ``cuda`` (the worker's GPU, ``cuda:0`` inside its process)."""


def resolve_address(cfg: RayConfig) -> str | None:
    """The cluster address ``cfg`` joins, or None for an embedded cluster."""
    return cfg.address or os.environ.get("RAY_ADDRESS") or None


def init_ray(cfg: RayConfig) -> dict:
    """Connect to (or start) Ray once per process and describe the cluster.

    Returns ``address`` (None when embedded), ``embedded`` (None if Ray was already started by
    other code), ``dashboard_url`` (None without dashboard), ``nodes`` and ``resources``
    (``CPU`` / ``GPU`` totals). Calling it again returns the same description without
    reconnecting.
    """
    import ray

    address = resolve_address(cfg)
    if not ray.is_initialized():
        common = dict(namespace=cfg.namespace, log_to_driver=False, logging_level="warning",
                      ignore_reinit_error=True)
        os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
        if address is None:
            _enable_token_auth()
            ctx = ray.init(num_cpus=cfg.num_cpus, num_gpus=cfg.num_gpus,
                           include_dashboard=cfg.dashboard, dashboard_host=LOCALHOST, **common)
        else:
            if cfg.num_cpus is not None or cfg.num_gpus is not None:
                raise ValueError("num_cpus/num_gpus only size an embedded Ray; a joined cluster "
                                 f"({address}) brings its own resources")
            ctx = ray.init(address=address, **common)
        _INFO.update(address=address, embedded=address is None,
                     dashboard_url=ctx.dashboard_url or None)
    elif not _INFO:  # connected by other code: how is unknown
        _INFO.update(address=address, embedded=None, dashboard_url=None)
    resources = ray.cluster_resources()
    return dict(_INFO, nodes=sum(1 for n in ray.nodes() if n.get("Alive")),
                resources={"CPU": float(resources.get("CPU", 0.0)),
                           "GPU": float(resources.get("GPU", 0.0))})


_INFO: dict = {}
"""What :func:`init_ray` connected to (address, embedded, dashboard_url)."""


def _enable_token_auth() -> None:
    """Run the embedded cluster with token authentication, whatever ``RAY_AUTH_MODE`` said.

    Ray reads the mode into its cached config at import, so the config is re-read after the
    environment changes (what ``ray.init`` does itself when it turns token auth on by default).
    """
    from ray._raylet import Config

    os.environ["RAY_AUTH_MODE"] = "token"
    Config.initialize("")


def shutdown_ray() -> None:
    """Disconnect from Ray (and stop the embedded cluster); a no-op when not connected (Ray is
    not even imported then, so Ray-free inline runs work where Ray is not installed)."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()
    _INFO.clear()


def local_resources() -> dict[str, float]:
    """CPU cores and CUDA GPUs of this machine, the resources of an embedded cluster."""
    import torch

    return {"CPU": float(os.cpu_count() or 1),
            "GPU": float(torch.cuda.device_count() if torch.cuda.is_available() else 0)}


def plan_workers(num_workers: int | None, gpu_per_worker: float | None = None,
                 device: str | None = None,
                 resources: dict[str, float] | None = None) -> list[WorkerSpec]:
    """Workers that fit the cluster: one per GPU when there are GPUs, else one per CPU.

    ``num_workers`` None takes as many as fit. ``gpu_per_worker`` (e.g. 0.5) shares GPUs between
    workers; ``device`` ``cpu`` plans CPU workers even on a GPU cluster and ``cuda`` requires
    GPUs (None: GPUs if any). ``resources`` (``CPU``/``GPU`` totals) defaults to the connected
    Ray cluster's, or this machine's when Ray is not running. A CPU worker reserves 1 CPU; GPU
    workers share the CPUs evenly (at least 1 each), for their host-side work.
    Raises ValueError when the request does not fit.
    """
    if resources is None:
        ray = sys.modules.get("ray")
        resources = ray.cluster_resources() if ray is not None and ray.is_initialized() \
            else local_resources()
    cpus, gpus = float(resources.get("CPU", 0.0)), float(resources.get("GPU", 0.0))
    if num_workers is not None and num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    if device not in (None, "cpu", "cuda"):
        raise ValueError(f"device must be cpu or cuda, got {device!r}")
    if device == "cuda" and gpus <= 0:
        raise ValueError("device cuda requested but the cluster has no GPU")
    use_gpu = device == "cuda" or (device is None and gpus > 0)
    if use_gpu:
        if gpu_per_worker is None:
            per = 1.0 if num_workers is None or num_workers <= gpus else None
            if per is None:
                raise ValueError(f"{num_workers} workers but only {gpus:g} GPUs; pass a "
                                 "gpu_per_worker fraction to share GPUs")
        else:
            per = float(gpu_per_worker)
            if not 0.0 < per <= max(gpus, 1.0):
                raise ValueError(f"gpu_per_worker must be in (0, {max(gpus, 1.0):g}], got {per}")
        fit = int(gpus / per + 1e-9)
        n = fit if num_workers is None else num_workers
        if n > fit or n < 1:
            raise ValueError(f"{n} workers with {per:g} GPU each need {n * per:g} GPUs; the "
                             f"cluster has {gpus:g}")
        share = max(1.0, float(int(cpus // n)))
        return [WorkerSpec(i, share, per, "cuda") for i in range(n)]
    fit = int(cpus)
    n = fit if num_workers is None else num_workers
    if n > fit or n < 1:
        raise ValueError(f"{n} CPU workers need {n} CPUs; the cluster has {cpus:g}")
    return [WorkerSpec(i, 1.0, 0.0, "cpu") for i in range(n)]


def _worker_setup(spec: WorkerSpec) -> None:
    """Per-process settings of a worker: torch threads match the CPUs it reserved."""
    import torch

    torch.set_num_threads(max(1, int(spec.num_cpus)))


class _Worker:
    """Ray actor body: runs jobs for one :class:`WorkerSpec`, keeping process state between
    jobs (compiled kernels, module-level caches such as a simulator)."""

    def __init__(self, spec: WorkerSpec) -> None:
        self.spec = spec
        _worker_setup(spec)

    def run(self, fn: Callable[[Any, WorkerSpec], Any], payload: Any) -> Any:
        return fn(payload, self.spec)


_DIED = ("RayActorError", "WorkerCrashedError", "ObjectLostError", "OwnerDiedError",
         "NodeDiedError", "LocalRayletDiedError", "OutOfMemoryError")
"""Ray errors meaning the worker (not the job's code) failed: the job is re-run."""


def run_tasks(fn: Callable[[Any, WorkerSpec], Any], payloads: Sequence, specs: list[WorkerSpec],
              max_retries: int = 2, desc: str = "", *,
              on_result: Callable[[int, Any], Any] | None = None,
              progress: Callable[[Any], float] | None = None, total: float | None = None,
              unit: str = "job", show_progress: bool = True, inline: bool = False) -> list:
    """Run ``fn(payload, spec)`` for every payload on the workers ``specs``; results in payload
    order.

    Each spec becomes one Ray actor reserving its CPUs/GPUs; jobs go to whichever worker is
    free. A job whose worker died (crash, OOM kill, lost node) is re-run on a fresh actor up to
    ``max_retries`` times; an exception raised by ``fn`` itself propagates. ``on_result(i,
    result)`` runs in this process as each result arrives and its return value is kept instead
    of the result (e.g. write a shard and keep its manifest entry). The tqdm bar advances by
    ``progress(result)`` (default 1 per job) towards ``total``, in ``unit`` per second. Ctrl-C
    (or any error) kills all actors before re-raising. ``inline`` runs the jobs one after the
    other in this process with ``specs[0]``, without Ray; such a job may advance the bar as it
    goes with :func:`report_progress`.
    """
    if not specs:
        raise ValueError("run_tasks needs at least one WorkerSpec")
    results: list = [None] * len(payloads)
    step = progress or (lambda _result: 1.0)
    bar = tqdm(total=total if total is not None else (None if progress else len(payloads)),
               desc=desc or None, unit=unit, disable=not show_progress, dynamic_ncols=True)

    reported = [0.0]

    def finish(i: int, result: Any) -> None:
        bar.update(step(result) - reported[0])
        reported[0] = 0.0
        results[i] = on_result(i, result) if on_result else result

    def report(amount: float) -> None:
        bar.update(amount)
        reported[0] += amount

    global _REPORT
    try:
        if inline:
            _worker_setup(specs[0])
            _REPORT = report
            for i, payload in enumerate(payloads):
                finish(i, fn(payload, specs[0]))
        elif payloads:
            _run_on_actors(fn, payloads, specs, max_retries, finish)
    finally:
        _REPORT = None
        bar.close()
    return results


_REPORT: Callable[[float], None] | None = None
"""Progress hook of the inline :func:`run_tasks` call in progress, if any."""


def report_progress(amount: float) -> None:
    """Advance the progress bar from inside a running job by ``amount`` (of the job's final
    ``progress(result)``). Effective for inline jobs; in a Ray worker a no-op (the bar advances
    when the result arrives)."""
    if _REPORT is not None:
        _REPORT(amount)


def _run_on_actors(fn: Callable, payloads: Sequence, specs: list[WorkerSpec], max_retries: int,
                   finish: Callable[[int, Any], None]) -> None:
    import ray
    import ray.exceptions as rex

    died = tuple(getattr(rex, name) for name in _DIED if hasattr(rex, name))
    actor_cls = ray.remote(_Worker)

    def start(spec: WorkerSpec):
        return actor_cls.options(num_cpus=spec.num_cpus, num_gpus=spec.num_gpus,
                                 max_restarts=0, max_task_retries=0).remote(spec)

    fn_ref = ray.put(fn)
    actors = [start(s) for s in specs[: len(payloads)]]
    idle = deque(range(len(actors)))
    todo = deque(range(len(payloads)))
    attempts = [0] * len(payloads)
    inflight: dict = {}
    try:
        while todo or inflight:
            while todo and idle:
                slot, i = idle.popleft(), todo.popleft()
                inflight[actors[slot].run.remote(fn_ref, payloads[i])] = (i, slot)
            ready, _ = ray.wait(list(inflight), num_returns=1)
            for ref in ready:
                i, slot = inflight.pop(ref)
                try:
                    result = ray.get(ref)
                except died as err:
                    attempts[i] += 1
                    if attempts[i] > max_retries:
                        raise RuntimeError(f"job {i} failed: its worker died {attempts[i]} "
                                           f"times (last: {type(err).__name__})") from err
                    ray.kill(actors[slot])
                    time.sleep(0.5 * attempts[i])
                    actors[slot] = start(specs[slot])
                    todo.appendleft(i)
                else:
                    finish(i, result)
                idle.append(slot)
    finally:
        for actor in actors:
            ray.kill(actor)


__all__ = ["RayConfig", "WorkerSpec", "default_config", "init_ray", "local_resources",
           "plan_workers", "report_progress", "resolve_address", "run_tasks", "shutdown_ray"]
