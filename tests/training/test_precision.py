"""Training arithmetic modes (training/precision.py): bf16 autocast stays close to float32,
flags are restored, and bad settings are refused before any work; the compiled loss
(``TrainConfig.compile``) trains as the eager one."""

import dataclasses

import pytest
import torch

from dataset.format import TransitionBatch
from sim.config import ConfigError
from training.ensemble import VectorizedEnsemble
from training.model import default_config
from training.optim import make_optimizer
from training.precision import arithmetic
from training.train import TrainConfig, loss_function, train_step, validate


def _batch(members: int, b: int = 16, k: int = 3) -> TransitionBatch:
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(members, b + 1, k, 14, 18, 18, generator=g)
    act = torch.rand(members, b, 3, generator=g) * 2 - 1
    zeros = torch.zeros(members, b, k, 3)
    held = torch.zeros(members, b, k, dtype=torch.bool)
    return TransitionBatch(obs=obs[:, :-1], action=act, next_obs=obs[:, 1:], positions=zeros,
                           next_positions=zeros, in_hand=held, next_in_hand=held,
                           task=torch.zeros(members, b, dtype=torch.long),
                           frame=torch.zeros(members, b, dtype=torch.long))


def _losses(precision: str, steps: int = 3, compile: bool = False,
            ) -> tuple[list[torch.Tensor], VectorizedEnsemble]:
    torch.manual_seed(0)
    ens = VectorizedEnsemble(default_config(hidden_dim=64), seeds=[0, 1])
    opt = make_optimizer(ens)
    batch = _batch(2)
    perm = torch.stack([torch.randperm(16, generator=torch.Generator().manual_seed(s))
                        for s in (0, 1)])
    loss_fn = loss_function(ens, compile)
    return [train_step(ens, opt, batch, perm, precision, loss_fn)[0]
            for _ in range(steps)], ens


def test_bf16_autocast_trains_close_to_float32():
    ref, ref_ens = _losses("fp32")
    bf16, bf16_ens = _losses("bf16-autocast")
    for a, b in zip(ref, bf16, strict=True):
        assert b.dtype == torch.float32 and torch.isfinite(b).all()
        torch.testing.assert_close(b, a, rtol=0.05, atol=0.02)
    assert not torch.equal(ref[0], ref[-1])  # it trained
    w_ref, w_bf = ref_ens.state_dict(), bf16_ens.state_dict()
    assert all(w_bf[n].dtype == w_ref[n].dtype for n in w_ref)  # weights stay float32


def test_tf32_is_float32_on_the_cpu_and_flags_are_restored():
    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    ref, _ = _losses("fp32", steps=1)
    tf32, _ = _losses("tf32", steps=1)
    torch.testing.assert_close(tf32[0], ref[0], rtol=0, atol=0)
    assert (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32) == before
    with pytest.raises(ValueError, match="unknown precision"):
        with arithmetic("fp16", torch.device("cpu")):
            pass


def test_bad_precision_settings_are_refused():
    cfg = TrainConfig(data="somewhere")
    with pytest.raises(ConfigError, match="precision"):
        validate(dataclasses.replace(cfg, precision="fp16"))
    with pytest.raises(ConfigError, match="needs dtype float32"):
        validate(dataclasses.replace(cfg, precision="bf16-autocast", dtype="float64"))


def test_compiled_loss_trains_as_the_eager_one():
    ref, ref_ens = _losses("fp32")
    compiled, compiled_ens = _losses("fp32", compile=True)
    for a, b in zip(ref, compiled, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)
    w_ref, w_c = ref_ens.state_dict(), compiled_ens.state_dict()
    for name, w in w_ref.items():  # parameters and BatchNorm statistics alike
        torch.testing.assert_close(w_c[name], w, rtol=1e-3, atol=1e-5, msg=name)
