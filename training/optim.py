"""Optimiser of FWM training: Adam with the paper's learning rate (Appendix B).

Adam's update is elementwise, so one Adam over a :class:`training.ensemble.VectorizedEnsemble`'s
stacked parameters (member dimension first) applies exactly the update M separate Adam
optimisers would apply to M standalone members, provided every member's loss only depends on
its own slice (``loss.sum().backward()`` of the per-member losses). Do not add global gradient
clipping or other cross-element operations without making them per member.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

LEARNING_RATE = 5e-5  # paper, Appendix B ("Adam with default parameters")


def make_optimizer(
    params: Iterable[torch.nn.Parameter] | torch.nn.Module, lr: float = LEARNING_RATE
) -> torch.optim.Adam:
    """Adam(lr, betas=(0.9, 0.999), eps=1e-8) — for a standalone model or a whole ensemble."""
    if isinstance(params, torch.nn.Module):
        params = params.parameters()
    return torch.optim.Adam(params, lr=lr)
