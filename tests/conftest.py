"""Shared pytest setup: quiet Warp (kernel-load messages) for readable test output, and the small
datasets collected with the real simulator that several packages' tests read.

Collecting is the costliest thing the suite does on a CPU (minutes per dataset), so the datasets
are the ``fwm collect`` commands recorded in ``tests/fixtures/pre_refactor.json``, each run once
per session on first use: ``tests/dataset`` checks their shards byte for byte against the
recording, ``tests/training`` and ``tests/fwm`` train and evaluate on them. Tests must not write
into them.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING

PRE_REFACTOR = Path(__file__).parent / "fixtures" / "pre_refactor.json"
"""Shard hashes, float64 weights and the commands that made them, recorded before the refactor."""
RECORDED_ROOT = "/tmp/fx"
"""The output root of the recorded commands, replaced by a session directory here."""


SHARED = "recorded"
"""The ``xdist_group`` of every test reading the shared datasets."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Units of work for ``pytest -n 2 --dist loadgroup`` (pyproject.toml): each test file is one
    unit, so that its module fixtures are made once, except that every test reading the shared
    datasets joins the one unit :data:`SHARED`, whose worker collects them once. That unit, the
    longest, is handed out first."""
    for item in items:
        shared = "recorded_data" in item.fixturenames
        item.add_marker(pytest.mark.xdist_group(
            SHARED if shared else str(item.path.relative_to(config.rootpath))))
    items.sort(key=lambda item: "recorded_data" not in item.fixturenames)


@dataclass(frozen=True)
class CliResult:
    """What one ``fwm`` command left: its exit code and the text it wrote."""

    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def fwm(capsys) -> Callable[..., CliResult]:
    """``fwm(*args)``: run the ``fwm`` command line in this process (``fwm.cli.main``, what the
    console script calls) without paying an interpreter start-up and imports per call; its exit
    code (argparse's ``--help`` exit included) and its captured stdout and stderr. Tests of
    signals, killed processes and Ray workers start real processes instead."""
    from fwm.cli import main

    def run(*args: str | Path) -> CliResult:
        capsys.readouterr()
        try:
            code = main([str(a) for a in args])
        except SystemExit as exit_:
            code = exit_.code
        out, err = capsys.readouterr()
        return CliResult(code, out, err)

    return run


@pytest.fixture(scope="session")
def pre_refactor() -> dict:
    """The recording: ``commands`` (``fwm ...`` lines writing under :data:`RECORDED_ROOT`),
    ``shards`` (sha256 by path under that root), ``model`` (a fingerprint per tensor) and
    ``history`` of the float64 training run."""
    return json.loads(PRE_REFACTOR.read_text())


@pytest.fixture(scope="session")
def recorded_data(tmp_path_factory, pre_refactor) -> Callable[[str], Path]:
    """``recorded_data(name)``: the dataset of the recorded ``fwm collect ... --out
    /tmp/fx/<name>`` (``trans``, ``evalset`` or ``rank``), collected in this process on first
    use and kept for the session. The recording predates the plain-MuJoCo backend (the CPU's
    default now), so the commands run with ``--backend warp``: MJWarp on Warp's CPU device."""
    from fwm.cli import main

    root = tmp_path_factory.mktemp("recorded")
    collect = [c.split()[1:] for c in pre_refactor["commands"] if c.startswith("fwm collect")]
    argv = {Path(a[a.index("--out") + 1]).name: a for a in collect}
    done: dict[str, Path] = {}

    def get(name: str) -> Path:
        if name not in done:
            args = [a.replace(RECORDED_ROOT, str(root)) for a in argv[name]] + [
                "--backend", "warp"]
            assert main(args) == 0, f"fwm {' '.join(args)} failed"
            done[name] = root / name
        return done[name]

    return get


@pytest.fixture(scope="session")
def train_set(recorded_data) -> Path:
    """48 transitions (6 episodes, two shards) of the Cubes data policy on stack4."""
    return recorded_data("trans")


@pytest.fixture(scope="session")
def ranking_set(recorded_data) -> Path:
    """A Cubes zero-shot action-ranking set: 2 examples of the task ``wall`` (one whole optimal
    episode, every action of its 2 copies perturbed), at eps 0.03 and 0.06."""
    return recorded_data("rank")


@pytest.fixture(scope="session")
def eval_set(recorded_data) -> Path:
    """A Cubes zero-shot evaluation set: 2 goal-reaching optimal episodes of ``wall``."""
    return recorded_data("evalset")


@pytest.fixture
def fake_run() -> Callable[..., object]:
    """Writes a finished 3-member training run with random weights (small model), as
    ``training.train`` lays it out; ``make(path, env="cubes", nobj=3, epoch=1)`` returns the
    ensemble. ``epoch=0`` makes an unfinished run."""
    from dataclasses import asdict

    from training.checkpoint import group_checkpoint_path, save_checkpoint
    from training.ensemble import VectorizedEnsemble
    from training.model import default_config

    # C-SWM's margin: the planner sees these latents unscaled (EnsembleModel.latent_scale 1)
    small = default_config(latent_dim=8, hidden_dim=32, head_hidden=16, margin=1.0)

    def make(path: Path, env: str = "cubes", nobj: int = 3, epoch: int = 1) -> object:
        path.mkdir(parents=True, exist_ok=True)
        ens = VectorizedEnsemble(small, seeds=[0, 1, 2])
        config = {"model_config": asdict(small), "groups": [[0, 1, 2]],
                  "train": {"epochs": 1, "heads_epochs": 1},
                  "dataset": {"env": env, "nobj": nobj}}
        (path / "config.json").write_text(json.dumps(config))
        save_checkpoint(group_checkpoint_path(path, 0), {
            "identity": "{}", "epoch": epoch, "heads_epoch": epoch, "step": 0,
            "members": [0, 1, 2], "seeds": [0, 1, 2], "model": ens.state_dict()})
        return ens

    return make
