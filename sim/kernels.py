"""Ahead-of-time compilation of the simulator's Warp kernels for a CUDA architecture.

MJWarp builds many of its kernels per model at run time, and a GPU process with an empty kernel
cache spends minutes compiling them (132 s for Cubes at 8,192 worlds on an H100). Compilation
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


def compile_modules(modules: Iterable[wp.Module], arch: int, progress: bool = False,
                    ) -> tuple[list[str], list[str]]:
    """Compile ``modules`` for ``arch`` into the kernel cache: the names compiled, and those
    skipped because they hold no kernel to compile (only functions or generic kernels)."""
    compiled, skipped = [], []
    for module in tqdm(list(modules), desc=f"compile sm_{arch}", disable=not progress):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # generic kernels without overloads
                wp.compile_aot_module(module, arch=arch)
            compiled.append(module.name)
        except RuntimeError as err:
            if "No compilable kernels" not in str(err):
                raise
            skipped.append(module.name)
    return compiled, skipped


def build_kernels(cfg: KernelsConfig, progress: bool = False) -> dict:
    """Create every env's modules and compile all loaded Warp modules for ``cfg.arch``;
    returns a summary (counts, names skipped, the cache folder, seconds)."""
    t0 = time.perf_counter()
    for env in cfg.envs:
        create_modules(env)
    from warp._src.context import user_modules  # Warp keeps no public list of its modules

    compiled, skipped = compile_modules(user_modules.values(), cfg.arch, progress)
    return dict(arch=cfg.arch, envs=list(cfg.envs), compiled=len(compiled), skipped=skipped,
                cache_dir=str(wp.config.kernel_cache_dir), seconds=time.perf_counter() - t0)


__all__ = ["KernelsConfig", "build_kernels", "compile_modules", "create_modules"]
