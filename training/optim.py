"""Optimiser of FWM training: Adam with the paper's learning rate (Appendix B).

Adam's update is elementwise, so one Adam over a :class:`training.ensemble.VectorizedEnsemble`'s
stacked parameters (member dimension first) applies exactly the update M separate Adam
optimisers would apply to M standalone members, provided every member's loss only depends on
its own slice (``loss.sum().backward()`` of the per-member losses). Do not add global gradient
clipping or other cross-element operations without making them per member.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch

LEARNING_RATE = 5e-5  # paper, Appendix B ("Adam with default parameters")
LR_SCHEDULES = ("constant", "cosine")
"""Learning-rate schedules of the contrastive phase: the paper's constant rate, or a cosine
decay to 0 over the run's contrastive steps (both after an optional linear warm-up)."""


def make_optimizer(
    params: Iterable[torch.nn.Parameter] | torch.nn.Module, lr: float = LEARNING_RATE
) -> torch.optim.Adam:
    """Adam(lr, betas=(0.9, 0.999), eps=1e-8) — for a standalone model or a whole ensemble."""
    if isinstance(params, torch.nn.Module):
        params = params.parameters()
    return torch.optim.Adam(params, lr=lr)


def scheduled_lr(lr: float, schedule: str, step: int, total: int, warmup: int = 0) -> float:
    """The learning rate of contrastive step ``step`` (0-based) of ``total``.

    A linear warm-up to ``lr`` over the first ``warmup`` steps; then ``"constant"`` keeps
    ``lr`` and ``"cosine"`` decays it along half a cosine, reaching 0 at step ``total``.
    """
    if schedule not in LR_SCHEDULES:
        raise ValueError(f"unknown learning-rate schedule {schedule!r}")
    if step < warmup:
        return lr * (step + 1) / warmup
    if schedule == "constant":
        return lr
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return lr * 0.5 * (1.0 + math.cos(math.pi * progress))
