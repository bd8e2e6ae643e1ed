"""Shared pytest setup: quiet Warp (kernel-load messages) for readable test output; the dataset
of the pre-refactor fixture (tests/fixtures/pre_refactor.json), made once per session."""

import subprocess
import sys
from pathlib import Path

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING

PRE_REFACTOR_COLLECT = ("--env", "cubes", "--split", "train", "--policy", "data",
                        "--transitions", "48", "--worlds", "4", "--seed", "3",
                        "--shard-transitions", "24")
"""The ``fwm collect`` options of the fixture's training set (48 transitions, two shards)."""


@pytest.fixture(scope="session")
def pre_refactor_transitions(tmp_path_factory) -> Path:
    """The training set the pre-refactor fixture recorded, collected anew with ``fwm collect``
    (~2-3 min on a CPU); the fixture's shard hashes and trained weights come from it."""
    out = tmp_path_factory.mktemp("pre_refactor") / "trans"
    proc = subprocess.run([sys.executable, "-m", "fwm", "collect", *PRE_REFACTOR_COLLECT,
                           "--out", str(out)], capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out
