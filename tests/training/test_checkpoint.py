"""Checkpoint files: round trip with weights_only, atomic replacement, clear errors."""

import pickle

import pytest
import torch

from training.checkpoint import (
    FORMAT,
    CheckpointError,
    canonical,
    load_checkpoint,
    save_checkpoint,
)
from training.ensemble import VectorizedEnsemble
from training.optim import make_optimizer

IDENTITY = {"model_config": {"latent_dim": 8, "conv_channels": (32, 64, 64)}, "lr": 5e-5,
            "seeds": [0, 1]}


def _state(small_config):
    ens = VectorizedEnsemble(small_config, [0, 1])
    opt = make_optimizer(ens)
    for p in ens.parameters():
        p.grad = torch.ones_like(p)
    opt.step()
    import json

    return ens, opt, {"identity": json.dumps(canonical(IDENTITY), sort_keys=True), "epoch": 3,
                      "model": ens.state_dict(), "optimizer": opt.state_dict(),
                      "history": [{"epoch": 3, "eval": [{"loss": 0.5}]}]}


def test_round_trip_loads_with_weights_only(tmp_path, small_config):
    ens, opt, state = _state(small_config)
    path = tmp_path / "ckpt" / "group_000.pt"
    save_checkpoint(path, state)
    assert [p.name for p in path.parent.iterdir()] == ["group_000.pt"]  # no temp file left
    got = load_checkpoint(path, identity=IDENTITY)
    assert got["format"] == FORMAT and got["epoch"] == 3
    assert got["history"][0]["eval"][0]["loss"] == 0.5
    fresh = VectorizedEnsemble(small_config, [5, 6])
    fresh.load_state_dict(got["model"])
    for name, value in ens.state_dict().items():
        assert torch.equal(fresh.state_dict()[name], value), name
    opt2 = make_optimizer(fresh)
    opt2.load_state_dict(got["optimizer"])
    assert opt2.state_dict()["state"][0]["step"] == opt.state_dict()["state"][0]["step"]
    # weights_only is really used: the file holds no pickled code
    torch.load(path, weights_only=True)


def test_save_replaces_atomically(tmp_path, small_config):
    _, _, state = _state(small_config)
    path = tmp_path / "c.pt"
    save_checkpoint(path, {**state, "epoch": 1})
    save_checkpoint(path, {**state, "epoch": 2})
    assert load_checkpoint(path)["epoch"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]


def test_truncated_file_names_the_problem(tmp_path, small_config):
    _, _, state = _state(small_config)
    path = tmp_path / "c.pt"
    save_checkpoint(path, state)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(path)
    path.write_bytes(b"")
    with pytest.raises(CheckpointError, match=str(path)):
        load_checkpoint(path)


def test_foreign_missing_and_pickled_files(tmp_path):
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="not an fwm ensemble checkpoint"):
        load_checkpoint(other)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    evil = tmp_path / "evil.pt"
    evil.write_bytes(pickle.dumps(CheckpointError("x"), protocol=2))  # any class is refused
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(evil)
    old = tmp_path / "old.pt"
    torch.save({"format": FORMAT, "version": 0}, old)
    with pytest.raises(CheckpointError, match="version 0"):
        load_checkpoint(old)


def test_another_configuration_is_refused_by_name(tmp_path, small_config):
    _, _, state = _state(small_config)
    path = tmp_path / "c.pt"
    save_checkpoint(path, state)
    with pytest.raises(CheckpointError, match=r"another configuration \(lr: checkpoint 5e-05 "
                                              r"vs now 0\.001\)"):
        load_checkpoint(path, identity={**IDENTITY, "lr": 1e-3})
    with pytest.raises(CheckpointError, match="model_config"):
        load_checkpoint(path, identity={**IDENTITY, "model_config": {"latent_dim": 16}})
