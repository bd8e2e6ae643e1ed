"""Training gives the same numbers as before the package refactor: the float64 run recorded in
tests/fixtures/pre_refactor.json, trained again on the same dataset (the session's
``train_set``, collected anew with the recorded command), ends with every model tensor's
fingerprint and the whole held-out history as recorded, up to float64 rounding. Rounding, not
bits: the same code rounds differently on CPUs with other vector units (the history recorded
on an AVX-512 machine agrees with a 2-core AVX2 machine's to 5e-16, its bits do not)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import torch

from fwm.cli import main
from training.checkpoint import group_checkpoint_path, load_checkpoint

TRAIN_ARGS = ("--ensemble", "2", "--epochs", "1", "--batch-size", "16", "--latent-dim", "8",
              "--hidden-dim", "32", "--heads-epochs", "1", "--dtype", "float64", "--seed", "2",
              "--margin", "1")
"""The recorded ``fwm train`` options (then with ``--inline``, now implied by one worker; the
margin was then C-SWM's 1, not yet an option)."""
RECORDED_THREADS = 2
"""torch threads of the recording (a 2-core machine); reductions depend on the thread count."""
REL = 1e-9
"""Relative tolerance (also the absolute one, for sums near 0): float64 rounding differs by
~1e-15 between CPUs; any change to what training computes moves these numbers by far more."""


def fingerprint(t: torch.Tensor) -> list[float]:
    """``[Σx, Σ|x|, Σ x·sin(0.7 i + 0.3)]`` of a tensor in float64: three numbers that a change
    of its values moves (a swap too: the weights differ per position), and that rounding moves
    only by rounding."""
    x = t.detach().to(torch.float64).flatten()
    w = torch.sin(torch.arange(x.numel(), dtype=torch.float64) * 0.7 + 0.3)
    return [x.sum().item(), x.abs().sum().item(), (x * w).sum().item()]


def _leaves(tree: Any, path: str = "") -> Iterator[tuple[str, Any]]:
    """``(path, value)`` of every leaf of nested dicts and lists."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _leaves(v, f"{path}.{k}")
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _leaves(v, f"{path}[{i}]")
    else:
        yield path, tree


def test_float64_training_equals_the_pre_refactor_run(pre_refactor, train_set, tmp_path):
    recorded = pre_refactor
    assert any(c.startswith("fwm train") and "--ensemble 2" in c for c in recorded["commands"])
    run = tmp_path / "run"
    torch.set_num_threads(RECORDED_THREADS)
    assert main(["train", "--data", str(train_set), *TRAIN_ARGS,
                 "--out", str(run)]) == 0
    state = load_checkpoint(group_checkpoint_path(run, 0))
    got = {name: fingerprint(t) for name, t in state["model"].items()}
    assert set(got) == set(recorded["model"])
    differ = sorted(k for k in got
                    if got[k] != pytest.approx(recorded["model"][k], rel=REL, abs=REL))
    assert not differ, f"{len(differ)} tensors differ, e.g. {differ[:3]}"
    history, want = dict(_leaves(state["history"])), dict(_leaves(recorded["history"]))
    assert history.keys() == want.keys()
    assert history == pytest.approx(want, rel=REL)


def test_fingerprint_tells_a_changed_tensor_from_a_rounded_one():
    t = torch.linspace(-1, 1, 1000, dtype=torch.float64)
    assert fingerprint(t * (1 + 1e-15)) == pytest.approx(fingerprint(t), rel=REL, abs=REL)
    moved = t.clone()
    moved[500] += 1e-6
    assert fingerprint(moved) != pytest.approx(fingerprint(t), rel=REL, abs=REL)
    swapped = t.clone()
    swapped[[3, 4]] = swapped[[4, 3]]
    assert fingerprint(swapped) != pytest.approx(fingerprint(t), rel=REL, abs=REL)
