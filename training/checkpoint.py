"""Training checkpoints: atomic writes, safe loading, identity checks, whole-ensemble loading.

A run directory ``RUN/`` holds one checkpoint per worker group, ``RUN/checkpoints/group_GGG.pt``,
written after every epoch. Each is a ``torch.save`` d dict of tensors and plain values only, so
it loads with ``torch.load(..., weights_only=True)``:

- ``format`` (:data:`FORMAT`), ``version`` (:data:`VERSION`);
- ``identity``: a JSON string of everything that must not change when a run is resumed (model
  config, member seeds, batch size, learning rates, dataset, dtype); :func:`load_checkpoint`
  compares it with the caller's and names the keys that differ;
- ``epoch`` (completed training epochs), ``heads_epoch`` (completed epochs of the frozen-model
  heads phase), ``step`` (optimiser steps so far), ``members`` (global member indices),
  ``seeds``;
- ``model`` (the group's :class:`training.ensemble.VectorizedEnsemble` state dict), ``optimizer``
  and ``heads_optimizer`` (Adam state dicts), ``history`` (per-epoch numbers, a list of dicts).

Writes go through :func:`dataset.fileio.atomic_open` (temporary file, fsync, ``os.replace``; a
Ctrl-C waits until the file is in place), so a crash leaves either the old or the new
checkpoint, never a torn one. A file that is truncated or corrupt anyway gives
:class:`CheckpointError` naming it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from dataset.fileio import atomic_open
from sim.config import ConfigError
from training.ensemble import VectorizedEnsemble
from training.model import ModelConfig

FORMAT = "fwm-ensemble-checkpoint"
VERSION = 1


class CheckpointError(ConfigError):
    """A checkpoint that cannot be used: truncated, corrupt, foreign or from another config
    (a :class:`sim.config.ConfigError`: the CLI prints it as one line, exit 2)."""


def group_checkpoint_path(run: str | Path, group: int) -> Path:
    """Where worker group ``group`` of run ``run`` keeps its checkpoint."""
    return Path(run) / "checkpoints" / f"group_{group:03d}.pt"


def canonical(value: Any) -> Any:
    """``value`` as JSON would give it back (tuples → lists), for stable comparisons."""
    return json.loads(json.dumps(value, sort_keys=True))


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> None:
    """Atomically write ``state`` (plus ``format``/``version``) to ``path``."""
    with atomic_open(path, "wb") as fh:
        torch.save({"format": FORMAT, "version": VERSION, **state}, fh)


def load_checkpoint(path: str | Path, identity: dict[str, Any] | None = None,
                    map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True``; check its format and, if given, identity.

    Raises :class:`CheckpointError` for a missing, truncated, corrupt or foreign file, or when
    the stored identity differs from ``identity`` (the message lists the differing keys).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises RuntimeError, EOFError, UnpicklingError, ...
        first = (str(err).splitlines() or [""])[0][:200]
        raise CheckpointError(f"checkpoint {str(path)!r} is truncated or corrupt "
                              f"({type(err).__name__}: {first})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{str(path)!r} is not an fwm ensemble checkpoint")
    if state.get("version") != VERSION:
        raise CheckpointError(f"checkpoint {str(path)!r} has version {state.get('version')}, "
                              f"this fwm reads version {VERSION}")
    if identity is not None:
        stored = json.loads(state["identity"])
        wanted = canonical(identity)
        diff = sorted(k for k in set(stored) | set(wanted) if stored.get(k) != wanted.get(k))
        if diff:
            details = "; ".join(f"{k}: checkpoint {stored.get(k)!r} vs now {wanted.get(k)!r}"
                                for k in diff)
            raise CheckpointError(f"checkpoint {str(path)!r} was written by another "
                                  f"configuration ({details[:600]})")
    return state


def model_config_from_dict(d: dict[str, Any]) -> ModelConfig:
    """Inverse of ``dataclasses.asdict(ModelConfig)`` (after a JSON round trip)."""
    return ModelConfig(**d)


def load_ensemble(run: str | Path, device: str | torch.device = "cpu",
                  require_done: bool = True) -> tuple[VectorizedEnsemble, dict[str, Any]]:
    """All members of a training run as one :class:`VectorizedEnsemble` in eval mode.

    Reads ``RUN/config.json`` (written by :func:`training.train.train`) and every group's
    checkpoint. With ``require_done`` (default) every group must have finished training and
    the heads phase. Returns the ensemble (members in global order) and the run config dict.
    """
    run = Path(run)
    cfg_path = run / "config.json"
    if not cfg_path.is_file():
        raise CheckpointError(f"{str(run)!r} is not a training run (no config.json)")
    config = json.loads(cfg_path.read_text())
    model_cfg = model_config_from_dict(config["model_config"])
    members = []
    seeds: list[int] = []
    for g, group in enumerate(config["groups"]):
        state = load_checkpoint(group_checkpoint_path(run, g), map_location=device)
        if state["members"] != group:
            raise CheckpointError(f"group {g} checkpoint holds members {state['members']}, "
                                  f"config.json says {group}")
        if require_done and (state["epoch"] < config["train"]["epochs"]
                             or state["heads_epoch"] < config["train"]["heads_epochs"]):
            raise CheckpointError(
                f"run {str(run)!r} is unfinished: group {g} at epoch {state['epoch']}/"
                f"{config['train']['epochs']}, heads epoch {state['heads_epoch']}/"
                f"{config['train']['heads_epochs']}; continue it with fwm train --resume")
        with torch.random.fork_rng(devices=[]):
            ens = VectorizedEnsemble(model_cfg, state["seeds"])
        ens.load_state_dict(state["model"])
        members += ens.members()
        seeds += state["seeds"]
    ensemble = VectorizedEnsemble.from_members(members, seeds=seeds).to(device).eval()
    return ensemble, config
