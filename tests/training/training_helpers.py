"""Random batches for the training tests."""

import torch


def make_batch(b=4, k=3, lead=(), seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(*lead, b, k, 14, 18, 18, generator=g)
    act = torch.rand(*lead, b, 3, generator=g)
    act[..., 2] = (act[..., 2] > 0.5).float()
    next_obs = torch.randn(*lead, b, k, 14, 18, 18, generator=g)
    return obs, act, next_obs
