"""Training tests: small models, random batches, one intra-op thread (the CI box has 2 cores,
often shared)."""

from collections.abc import Callable

import pytest
import torch

from training.model import default_config

Batch = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


@pytest.fixture(autouse=True)
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture
def small_config():
    """The paper's architecture with small widths, fast on a CPU."""
    return default_config(latent_dim=8, hidden_dim=32, head_hidden=16)


@pytest.fixture
def make_batch() -> Callable[..., Batch]:
    """``make_batch(b, k, lead, seed)``: seeded random (obs, action, next obs) of ``b``
    transitions of ``k`` objects (14-channel 18x18 crops) under ``lead`` batch dimensions; the
    actions' third entry (pick 0 / place 1) is binary."""

    def make(b: int = 4, k: int = 3, lead: tuple[int, ...] = (), seed: int = 0) -> Batch:
        g = torch.Generator().manual_seed(seed)
        obs = torch.randn(*lead, b, k, 14, 18, 18, generator=g)
        act = torch.rand(*lead, b, 3, generator=g)
        act[..., 2] = (act[..., 2] > 0.5).float()
        next_obs = torch.randn(*lead, b, k, 14, 18, 18, generator=g)
        return obs, act, next_obs

    return make
