"""The vectorised ensemble equals M separately built and trained standalone members."""

import pytest
import torch

from training.ensemble import VectorizedEnsemble, member_batch_indices
from training.loss import random_batch_perm
from training.model import build_model
from training.optim import make_optimizer

SEEDS = [11, 22, 33]
TOL = {"rtol": 1e-4, "atol": 1e-5}  # float32
TOL64 = {"rtol": 1e-9, "atol": 1e-10}


def _configs(small):
    return {
        "fwm": small,
        "bn3": small.replace(conv3_bn_relu=True),
        "ae": small.replace(loss="ae"),
        "monolithic": small.replace(factored=False, num_objects=3),
    }


def _assert_state_equal(ens, members, **tol):
    for m, ref in enumerate(members):
        got = ens.member(m).state_dict()
        for name, value in ref.state_dict().items():
            torch.testing.assert_close(got[name], value, msg=f"member {m}: {name}", **tol)


def test_init_equals_standalone_seeded_members(small_config):
    ens = VectorizedEnsemble(small_config, SEEDS)
    members = [build_model(small_config, s) for s in SEEDS]
    _assert_state_equal(ens, members, rtol=0, atol=0)
    # members differ from each other
    w = ens.net.transition_model.gnns[0].edge_fc1.weight
    assert not torch.equal(w[0], w[1])


def test_from_members_roundtrip(small_config):
    members = [build_model(small_config, s) for s in SEEDS]
    ens = VectorizedEnsemble.from_members(members, seeds=SEEDS)
    _assert_state_equal(ens, members, rtol=0, atol=0)
    assert type(ens.member(0)) is type(members[0])


@pytest.mark.parametrize("name", ["fwm", "bn3", "ae", "monolithic"])
def test_vectorised_forward_and_loss_float32(small_config, name, make_batch):
    cfg = _configs(small_config)[name]
    ens = VectorizedEnsemble(cfg, SEEDS)
    members = [build_model(cfg, s) for s in SEEDS]
    obs, act, nxt = make_batch(b=4, k=3, lead=(len(SEEDS),), seed=2)
    perm = random_batch_perm((len(SEEDS),), 4, generator=torch.Generator().manual_seed(1))
    z, z_pred = ens(obs, act)
    loss, _ = ens.loss(obs, act, nxt, perm=perm)
    for i, mdl in enumerate(members):
        zi, zpi = mdl(obs[i], act[i])
        torch.testing.assert_close(z[i], zi, **TOL)
        torch.testing.assert_close(z_pred[i], zpi, **TOL)
        loss_i, _ = mdl.loss(obs[i], act[i], nxt[i], perm=perm[i])
        torch.testing.assert_close(loss[i], loss_i, **TOL)


@pytest.mark.parametrize("name", ["fwm", "bn3", "ae", "monolithic"])
def test_vectorised_training_equals_separate_members(small_config, name, make_batch):
    """Same seeds, same per-member batches and negatives, 3 Adam steps: same everything.

    Run in float64: Adam's first steps are ~lr·sign(g), so in float32 the rounding noise of
    gradients that are (near) zero in exact arithmetic flips whole ±lr updates; in float64 that
    noise is far below Adam's eps and the comparison is tight.
    """
    cfg = _configs(small_config)[name]
    m, b, k = len(SEEDS), 4, 3
    ens = VectorizedEnsemble(cfg, SEEDS).double()
    members = [build_model(cfg, s).double() for s in SEEDS]
    ens_opt = make_optimizer(ens, lr=1e-3)
    opts = [make_optimizer(mdl, lr=1e-3) for mdl in members]
    # each member its own (shuffled) batch and its own negatives
    data = [t.double() for t in make_batch(b=12, k=k, seed=5)]
    idx = member_batch_indices(12, b, SEEDS, epoch=0)
    assert idx.shape == (m, 3, b)
    gen = torch.Generator().manual_seed(0)
    for step in range(3):
        obs, act, nxt = (t[idx[:, step]] for t in data)  # (M, B, ...)
        perm = random_batch_perm((m,), b, generator=gen)
        if step == 0:  # forward
            z, z_pred = ens(obs, act)
            for i, mdl in enumerate(members):
                zi, zpi = mdl(obs[i], act[i])
                torch.testing.assert_close(z[i], zi, **TOL64)
                torch.testing.assert_close(z_pred[i], zpi, **TOL64)
        loss, terms = ens.loss(obs, act, nxt, perm=perm)
        assert loss.shape == (m,)
        ens_opt.zero_grad()
        loss.sum().backward()
        ens_opt.step()
        for i, (mdl, opt) in enumerate(zip(members, opts, strict=True)):
            li, ti = mdl.loss(obs[i], act[i], nxt[i], perm=perm[i])
            torch.testing.assert_close(loss[i], li.detach(), **TOL64)
            for key in ti:
                torch.testing.assert_close(terms[key][i], ti[key], **TOL64)
            opt.zero_grad()
            li.backward()
            opt.step()
    # weights, Adam-updated parameters and BatchNorm running statistics
    _assert_state_equal(ens, members, **TOL64)
    n_bn = int(members[0].encoder.cnn.bn1.num_batches_tracked)
    assert n_bn == 4  # the train-mode forward check + 3 steps
    assert int(ens.net.encoder.cnn.bn1.num_batches_tracked) == n_bn
    # and eval-mode outputs (running statistics in use)
    ens.eval()
    obs, act, _ = (t[idx[:, 0]] for t in data)
    z = ens.encode(obs)
    for i, mdl in enumerate(members):
        torch.testing.assert_close(z[i], mdl.eval().encode(obs[i]), **TOL64)


def test_member_batches_are_independent_and_reproducible():
    a = member_batch_indices(100, 10, [1, 2], epoch=0)
    assert a.shape == (2, 10, 10)
    assert torch.equal(a, member_batch_indices(100, 10, [1, 2], epoch=0))
    assert not torch.equal(a[0], a[1])
    assert not torch.equal(a, member_batch_indices(100, 10, [1, 2], epoch=1))
    for row in a:
        assert torch.equal(row.flatten().sort().values, torch.arange(100))
    assert member_batch_indices(25, 10, [1], drop_last=False).shape == (1, 3, 10)


def test_predict_next_10000_actions(small_config, make_batch):
    cfg = small_config
    ens = VectorizedEnsemble(cfg, [0, 1]).eval()
    obs, _, _ = make_batch(b=1, k=4)
    z = ens.encode(obs.expand(2, *obs.shape))[:, 0]  # (M, K, D)
    actions = torch.rand(10000, 3)
    out = ens.predict_next(z, actions)
    assert out.shape == (2, 10000, 4, cfg.latent_dim)
    assert torch.isfinite(out).all()
    # agrees with each member's own transition, and with a per-member (M, N, K, D) input
    member = ens.member(1)
    sel = torch.tensor([0, 1234, 9999])
    ref = member.transition(z[1].expand(3, -1, -1), actions[sel])
    torch.testing.assert_close(out[1, sel], ref, **TOL)
    out2 = ens.predict_next(z[:, None].expand(-1, 5, -1, -1), actions[:5])
    torch.testing.assert_close(out2, out[:, :5], **TOL)
    assert ens.in_hand_logits(out).shape == (2, 10000, 4)
