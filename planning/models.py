"""What the planner needs from a world model, and the adapter for a trained ensemble.

:class:`PlanningModel` is the interface :mod:`planning.search` scores candidates with. Two
models implement it: :class:`EnsembleModel` (a trained :class:`VectorizedEnsemble` and its
in-hand heads) and :class:`planning.oracle.OracleModel` (ground-truth positions and the ideal
pick/place effect, to tell planner bugs from model errors).

Actions given to a model are ``(x, y, is_place)`` in metres (world frame); a learned model
normalises them the way training did (:func:`dataset.format.normalize_action`).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import torch

from dataset.format import normalize_action
from sim.config import ConfigError
from training.checkpoint import CheckpointError, load_ensemble
from training.ensemble import VectorizedEnsemble
from training.loss import hinge_scale
from training.precision import PRECISIONS as TRAIN_PRECISIONS
from training.precision import arithmetic

PRECISIONS = (*TRAIN_PRECISIONS, "bf16")
"""Arithmetic of the candidate transitions: training's modes (:mod:`training.precision`:
float32 as torch has it, TF32, bf16 autocast with LayerNorm in float32), or ``bf16``, a bf16 copy
of the transition weights (every op in bf16, half the memory traffic of the edge activations)."""


class PlanningModel(Protocol):
    """A world model as the planner sees it (latents ``(M, B, K, D)``, member dim first)."""

    members: int
    delta: float
    """Goal threshold δ of the heuristics, in this model's latent units."""
    device: torch.device

    def encode(self, obs: Any) -> torch.Tensor:
        """One observation per world → latents ``(M, W, K, D)``."""

    def predict_next(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``z (M, B, K, D)``, ``actions (B, 3)`` in metres → predicted ẑ ``(M, B, K, D)``."""

    def in_hand(self, z: torch.Tensor) -> torch.Tensor:
        """In-hand probability ``(M, *, K)`` of latents ``(M, *, K, D)``."""

    def bytes_per_prediction(self, num_objects: int) -> int:
        """Working memory of one (member, candidate) prediction, for chunking."""


def select_members(ensemble: VectorizedEnsemble,
                   members: int | Sequence[int] | None) -> VectorizedEnsemble:
    """The first ``members`` members, an explicit list of member indices, or all (None)."""
    total = ensemble.num_members
    if members is None:
        return ensemble
    idx = list(range(members)) if isinstance(members, int) else [int(m) for m in members]
    if not idx:
        raise ConfigError("select at least one ensemble member")
    if isinstance(members, int) and members > total:
        raise ConfigError(f"--members {members} exceeds the ensemble's {total} members")
    bad = [m for m in idx if not 0 <= m < total]
    if bad or len(set(idx)) != len(idx):
        raise ConfigError(f"member list {idx} must hold distinct indices in 0..{total - 1}")
    if idx == list(range(total)):
        return ensemble
    sub = VectorizedEnsemble.from_members([ensemble.member(m) for m in idx],
                                          seeds=[ensemble.seeds[m] for m in idx])
    return sub.to(next(ensemble.parameters()).device).eval()


class EnsembleModel:
    """A trained :class:`VectorizedEnsemble` (eval mode) behind :class:`PlanningModel`.

    ``obs`` for :meth:`encode` is the factored observation ``(W, K, 14, H, W)`` of W worlds;
    every member encodes it (each with its own BatchNorm statistics). ``precision`` (one of
    :data:`PRECISIONS`) applies to the candidate transitions only; heuristics run in float32.
    ``compile`` wraps the transition in :func:`torch.compile` (one graph per chunk shape; the
    planner pads chunks to one shape), which fuses the edge LayerNorm/ReLU/sum.

    Its latents are the ensemble's divided by ``√hinge_scale`` of the run's (γ, σ)
    (:func:`training.loss.hinge_scale`; exactly the ensemble's at C-SWM's values), so that δ and
    Algorithm 1's costs (δ < 1 < 2) keep their meaning for a model trained with another margin.
    """

    def __init__(self, ensemble: VectorizedEnsemble, delta: float,
                 members: int | Sequence[int] | None = None, precision: str = "fp32",
                 compile: bool = False):
        if precision not in PRECISIONS:
            raise ConfigError(f"unknown precision {precision!r}; choose one of "
                              f"{', '.join(PRECISIONS)}")
        self.ensemble = select_members(ensemble, members).eval()
        self.members = self.ensemble.num_members
        self.delta = float(delta)
        self.precision = precision
        self.device = next(self.ensemble.parameters()).device
        cfg = self.ensemble.config
        self.latent_scale = hinge_scale(cfg.margin, cfg.sigma) ** -0.5
        """Planning latents per ensemble latent: 1 at C-SWM's (γ, σ)."""
        net = self.ensemble.net.transition_model
        if precision == "bf16":
            net = copy.deepcopy(net).to(torch.bfloat16)
        self._transition = torch.compile(net, dynamic=False) if compile else net

    @classmethod
    def from_run(cls, run: str | Path, env: str, num_objects: int, delta: float,
                 members: int | Sequence[int] | None = None, device: str = "cpu",
                 precision: str = "fp32", compile: bool = False) -> EnsembleModel:
        """Load a finished training run for planning in ``env`` with ``num_objects`` objects.

        Raises :class:`ConfigError` (one line) for a missing or unfinished run, a run trained on
        another environment or object count, or a member selection the ensemble cannot give.
        """
        try:
            ensemble, config = load_ensemble(run, device=device, require_done=True)
        except CheckpointError as err:
            raise ConfigError(str(err)) from None
        data = config.get("dataset", {})
        if data.get("env") != env or data.get("nobj") != num_objects:
            raise ConfigError(f"run {str(run)!r} was trained on env {data.get('env')!r} with "
                              f"{data.get('nobj')} objects; planning needs {env!r} with "
                              f"{num_objects}")
        return cls(ensemble, delta, members=members, precision=precision, compile=compile)

    @torch.no_grad()
    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        obs = obs.to(self.device, torch.float32)
        z = self.ensemble.encode(obs.unsqueeze(0).expand(self.members, *obs.shape))
        return z * self.latent_scale

    @torch.no_grad()
    def predict_next(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        a = normalize_action(actions.to(z.dtype)).unsqueeze(0).expand(self.members, -1, -1)
        z = z / self.latent_scale
        if self.precision == "bf16":
            z_next = self._transition(z.to(torch.bfloat16), a.to(torch.bfloat16)).float()
        else:
            with arithmetic(self.precision, self.device):
                z_next = self._transition(z, a).float()
        return z_next * self.latent_scale

    @torch.no_grad()
    def in_hand(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.ensemble.in_hand_logits(z / self.latent_scale))

    def bytes_per_prediction(self, num_objects: int) -> int:
        cfg = self.ensemble.config
        elem = 2 if self.precision == "bf16" else 4
        k, h = num_objects, cfg.hidden_dim
        # Edge activations (K, K, H): the split-linear output, its LayerNorm and ReLU alive at
        # once, plus node-level (K, H) tensors and the latents.
        return elem * (3 * k * k * h + 6 * k * h + 4 * k * cfg.latent_dim)
