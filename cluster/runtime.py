"""Start, join and stop Ray for :mod:`cluster.driver` (which plans workers and runs jobs).

:func:`init_ray` joins the cluster at ``RayConfig.address`` (else ``RAY_ADDRESS``), or starts an
embedded single-node Ray. The embedded cluster keeps Ray's token authentication on
(``RAY_AUTH_MODE=token``; Ray writes a token to ``~/.ray/auth_token`` on first use), binds the
dashboard (off by default) to 127.0.0.1 only, sends no usage statistics and keeps worker output
out of the driver's terminal. :func:`shutdown_ray` disconnects.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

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
            # "local": a new cluster even where a `ray start` one is recorded in /tmp/ray
            ctx = ray.init(address="local", num_cpus=cfg.num_cpus, num_gpus=cfg.num_gpus,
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


__all__ = ["RayConfig", "default_config", "init_ray", "resolve_address", "shutdown_ray"]
