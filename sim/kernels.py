"""Ahead-of-time compilation of the simulator's Warp kernels for a CUDA architecture.

MJWarp builds many of its kernels per model at run time, and a GPU process with an empty kernel
cache compiles them first (Cubes at 8,192 worlds on an H100: a start-up of 132 s, against 26 s
with a filled cache). Compilation
needs no GPU: :func:`build_kernels` runs every env through one primitive and one observation
on Warp's CPU device, which creates the modules a GPU run loads, and compiles each of them for
``arch`` into Warp's kernel cache (``WARP_CACHE_PATH``, else Warp's default folder). A GPU
process with the same Warp version, models and solver settings then loads them from the cache;
a module that differs on the GPU (code chosen per device) is compiled there as before. Build
on a login node, ship the folder with the job.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp
from tqdm import tqdm

from sim.config import check_min, option, require
from sim.env import BatchedEnv, EnvConfig
from sim.observation import FactoredObserver
from sim.tasks import ENVS


@dataclass
class KernelsConfig:
    """What ``fwm sim kernels`` compiles."""

    arch: int = option(90, help="CUDA compute capability x 10 (90: H100 / H200, 80: A100)")
    envs: tuple[str, ...] = option(tuple(ENVS), help="environments whose kernels to compile")

    def __post_init__(self) -> None:
        self.envs = tuple(self.envs)
        check_min("arch", self.arch, 50)
        require(bool(self.envs) and set(self.envs) <= set(ENVS),
                f"envs must be among {', '.join(ENVS)}, got {', '.join(self.envs) or 'none'}")


def create_modules(env: str) -> None:
    """Run ``env`` (2 worlds, Warp's CPU device) through one primitive with the arm at home and
    one observation, so that every Warp module its simulation and rendering use exists."""
    batched = BatchedEnv(EnvConfig(env=env, nworld=2, device="cpu", backend="warp"))
    observer = FactoredObserver(batched)
    batched.step(np.tile([[0.5, 0.0]], (2, 1)), active=np.zeros(2, bool))
    observer.observe()


def cached_binary(module: wp.Module, arch: int) -> Path:
    """Where Warp's kernel cache keeps ``module``'s CUDA binary for ``arch``."""
    wp.init()  # sets the cache folder (idempotent)
    name = module.get_module_identifier()
    return Path(wp.config.kernel_cache_dir) / name / f"{name}.sm{arch}.cubin"


def compile_modules(modules: Iterable[wp.Module], arch: int, progress: bool = False,
                    ) -> dict[str, list[str]]:
    """Compile ``modules`` for ``arch`` into the kernel cache; returns the names ``compiled``,
    those already ``cached`` (so an interrupted build resumes), and those ``skipped`` because
    they hold no kernel to compile (only functions or generic kernels)."""
    out: dict[str, list[str]] = {"compiled": [], "cached": [], "skipped": []}
    for module in tqdm(list(modules), desc=f"compile sm_{arch}", disable=not progress):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # generic kernels without overloads
            try:
                if cached_binary(module, arch).exists():
                    out["cached"].append(module.name)
                    continue
                wp.compile_aot_module(module, arch=arch)
            except RuntimeError as err:
                if "No compilable kernels" not in str(err):
                    raise
                out["skipped"].append(module.name)
                continue
        out["compiled"].append(module.name)
    return out


def build_kernels(cfg: KernelsConfig, progress: bool = False) -> dict:
    """Create every env's modules and compile all loaded Warp modules for ``cfg.arch`` (those
    not in the cache yet); returns a summary (counts, names skipped, the cache folder,
    seconds)."""
    t0 = time.perf_counter()
    for env in cfg.envs:
        create_modules(env)
    from warp._src.context import user_modules  # Warp keeps no public list of its modules

    names = compile_modules(user_modules.values(), cfg.arch, progress)
    return dict(arch=cfg.arch, envs=list(cfg.envs), compiled=len(names["compiled"]),
                cached=len(names["cached"]), skipped=names["skipped"],
                cache_dir=str(wp.config.kernel_cache_dir), seconds=time.perf_counter() - t0)


__all__ = ["KernelsConfig", "build_kernels", "cached_binary", "compile_modules", "create_modules"]
