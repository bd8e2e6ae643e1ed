"""Ahead-of-time kernel compilation (sim/kernels.py): a CUDA binary without a GPU."""

from __future__ import annotations

from pathlib import Path

import pytest
import warp as wp

from sim.config import ConfigError
from sim.kernels import KernelsConfig, compile_modules


def test_a_module_compiles_for_sm90_into_the_kernel_cache() -> None:
    import sim.physics  # noqa: F401  (registers the module's kernels)

    module = wp.get_module("sim.physics")
    compiled, skipped = compile_modules([module, wp.get_module("warp.math")], arch=90)
    assert compiled == ["sim.physics"] and skipped == ["warp.math"]
    name = module.get_module_identifier()
    cubin = Path(wp.config.kernel_cache_dir) / name / f"{name}.sm90.cubin"
    assert cubin.stat().st_size > 0


@pytest.mark.parametrize("kwargs, needle", [({"arch": 3}, "arch must be >= 50"),
                                            ({"envs": ("cube",)}, "envs must be among"),
                                            ({"envs": ()}, "got none")])
def test_bad_settings_are_one_line_errors(kwargs: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        KernelsConfig(**kwargs)
