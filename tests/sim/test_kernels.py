"""Ahead-of-time kernel compilation (sim/kernels.py): a CUDA binary without a GPU."""

from __future__ import annotations

import pytest
import warp as wp

from sim.config import ConfigError
from sim.kernels import KernelsConfig, cached_binary, compile_modules


def test_a_module_compiles_for_sm90_into_the_kernel_cache_once() -> None:
    import sim.physics  # noqa: F401  (registers the module's kernels)

    module = wp.get_module("sim.physics")
    cubin = cached_binary(module, 90)
    cubin.unlink(missing_ok=True)
    got = compile_modules([module, wp.get_module("warp.math")], arch=90)
    assert got == {"compiled": ["sim.physics"], "cached": [], "skipped": ["warp.math"]}
    assert cubin.stat().st_size > 0
    assert cubin.parent.name == module.get_module_identifier()
    again = compile_modules([module], arch=90)  # an interrupted build resumes
    assert again == {"compiled": [], "cached": ["sim.physics"], "skipped": []}


@pytest.mark.parametrize("kwargs, needle", [({"arch": 3}, "arch must be >= 50"),
                                            ({"envs": ("cube",)}, "envs must be among"),
                                            ({"envs": ()}, "got none")])
def test_bad_settings_are_one_line_errors(kwargs: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        KernelsConfig(**kwargs)
