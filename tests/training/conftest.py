"""Training tests: small models, one intra-op thread (the CI box has 2 cores, often shared)."""

import pytest
import torch

from training.model import default_config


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
