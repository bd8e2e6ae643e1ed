"""Training is bit-identical to before the package refactor: the float64 run recorded in
tests/fixtures/pre_refactor.json, trained again on the same dataset (the session's
``train_set``, collected anew with the recorded command), ends with every model tensor and the
whole held-out history as recorded."""

from __future__ import annotations

import hashlib

import torch

from fwm.cli import main
from training.checkpoint import group_checkpoint_path, load_checkpoint

TRAIN_ARGS = ("--ensemble", "2", "--epochs", "1", "--batch-size", "16", "--latent-dim", "8",
              "--hidden-dim", "32", "--heads-epochs", "1", "--dtype", "float64", "--seed", "2")
"""The recorded ``fwm train`` options (then with ``--inline``, now implied by one worker)."""
RECORDED_THREADS = 2
"""torch threads of the recording (a 2-core machine); reductions depend on the thread count."""


def _sha256(t: torch.Tensor) -> str:
    return hashlib.sha256(t.contiguous().numpy().tobytes()).hexdigest()


def test_float64_training_equals_the_pre_refactor_run(pre_refactor, train_set, tmp_path):
    recorded = pre_refactor
    assert any(c.startswith("fwm train") and "--ensemble 2" in c for c in recorded["commands"])
    run = tmp_path / "run"
    torch.set_num_threads(RECORDED_THREADS)
    assert main(["train", "--data", str(train_set), *TRAIN_ARGS,
                 "--out", str(run)]) == 0
    state = load_checkpoint(group_checkpoint_path(run, 0))
    got = {name: _sha256(t) for name, t in state["model"].items()}
    assert set(got) == set(recorded["model"])
    differ = sorted(k for k in got if got[k] != recorded["model"][k])
    assert not differ, f"{len(differ)} tensors differ, e.g. {differ[:3]}"
    assert state["history"] == recorded["history"]
