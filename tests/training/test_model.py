"""Shapes, permutation equivariance, K-independence and learnability of the FWM."""

import pytest
import torch

from training.loss import MARGIN, SIGMA, contrastive_loss, energy, permute_batch
from training.model import FWM, build_model, default_config
from training.optim import LEARNING_RATE, make_optimizer


def test_default_config_matches_paper():
    cfg = default_config()
    assert (cfg.latent_dim, cfg.hidden_dim, cfg.num_layers) == (32, 512, 3)
    assert cfg.conv_channels == (32, 64, 64)
    assert cfg.edge_actions and cfg.factored and cfg.use_rgb and cfg.use_coords
    assert cfg.loss == "contrastive"
    assert (cfg.margin, cfg.sigma) == (MARGIN, SIGMA)
    assert LEARNING_RATE == 5e-5


def test_shapes_default_model(make_batch):
    model = build_model(default_config(), seed=0)
    obs, act, nxt = make_batch(b=2, k=3)
    z, z_pred = model(obs, act)
    assert z.shape == z_pred.shape == (2, 3, 32)
    assert model.in_hand_logits(z).shape == (2, 3)
    assert model.decode_position(z).shape == (2, 3, 3)
    loss, terms = model.loss(obs, act, nxt)
    assert loss.shape == () and set(terms) == {"positive", "negative"}
    loss.backward()


def test_seeded_build_is_deterministic_and_local():
    cfg = default_config(latent_dim=8, hidden_dim=32)
    state = torch.random.get_rng_state()
    a, b, c = build_model(cfg, 1), build_model(cfg, 1), build_model(cfg, 2)
    assert torch.equal(torch.random.get_rng_state(), state)
    for (n, pa), pb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(pa, pb), n
    params = zip(a.parameters(), c.parameters(), strict=True)
    assert any(not torch.equal(x, y) for x, y in params)


@pytest.mark.parametrize("train", [False, True])
def test_encoder_permutation_equivariant(small_config, train, make_batch):
    model = build_model(small_config, seed=3).train(train)
    obs, _, _ = make_batch(b=3, k=5)
    perm = torch.tensor([3, 0, 4, 1, 2])
    z = model.encode(obs)
    z_perm = model.encode(obs[:, perm])
    torch.testing.assert_close(z_perm, z[:, perm], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("edge_actions", [True, False])
def test_gnn_permutation_equivariant(small_config, edge_actions):
    model = build_model(small_config.replace(edge_actions=edge_actions), seed=4)
    z = torch.randn(6, 5, small_config.latent_dim)
    a = torch.rand(6, 3)
    perm = torch.tensor([2, 4, 0, 1, 3])
    out = model.transition(z, a)
    out_perm = model.transition(z[:, perm], a)
    torch.testing.assert_close(out_perm, out[:, perm], rtol=1e-5, atol=1e-5)
    # ... and not trivially: the output depends on the other objects and on the action.
    z2 = z.clone()
    z2[:, 1:] += 1.0
    assert not torch.allclose(model.transition(z2, a)[:, 0], out[:, 0])
    assert not torch.allclose(model.transition(z, a + 0.5), out)


def test_gnn_matches_naive_edge_loop(small_config):
    """The fused implementation equals the textbook one: e_ji = h_e([z_j, z_i, a])."""
    model = build_model(small_config.replace(num_layers=1), seed=5)
    layer = model.transition_model.gnns[0]
    z, a = torch.randn(2, 4, 8), torch.rand(2, 3)

    def mlp(fc1, norm, fc2, x):
        return fc2(torch.relu(norm(fc1(x))))

    out = torch.zeros_like(z)
    for bi in range(2):
        for i in range(4):
            edge = (layer.edge_fc1, layer.edge_norm, layer.edge_fc2)
            agg = sum(
                mlp(*edge, torch.cat([z[bi, j], z[bi, i], a[bi]])) for j in range(4) if j != i
            )
            node_in = torch.cat([z[bi, i], a[bi], agg])
            out[bi, i] = z[bi, i] + mlp(layer.node_fc1, layer.node_norm, layer.node_fc2, node_in)
    torch.testing.assert_close(model.transition(z, a), out, rtol=1e-5, atol=1e-5)


def test_independent_of_number_of_objects(small_config, make_batch):
    model = build_model(small_config, seed=6).eval()
    obs8, act, _ = make_batch(b=2, k=8)
    z8, zp8 = model(obs8, act)
    z3, zp3 = model(obs8[:, :3], act)
    assert z8.shape == (2, 8, 8) and zp3.shape == (2, 3, 8)
    # per-object encoding does not depend on the other objects (eval-mode BatchNorm)
    torch.testing.assert_close(z3, z8[:, :3], rtol=1e-5, atol=1e-5)
    # a single object has no edges: its prediction is well defined too
    assert model.transition(z8[:, :1], act).shape == (2, 1, 8)
    loss, _ = model.train().loss(obs8, act, obs8)
    assert torch.isfinite(loss)


def test_contrastive_loss_definition():
    g = torch.Generator().manual_seed(0)
    z, zn, zp = (torch.randn(5, 3, 4, generator=g) for _ in range(3))
    perm = torch.tensor([1, 2, 3, 4, 0])
    loss, terms = contrastive_loss(z, zn, zp, perm, margin=2.0, sigma=0.5)
    pos = ((zp - zn) ** 2).sum(-1).mean(-1) / (2 * 0.25)
    neg = torch.clamp(2.0 - ((z - z[perm]) ** 2).sum(-1).mean(-1) / (2 * 0.25), min=0)
    torch.testing.assert_close(loss, pos.mean() + neg.mean())
    torch.testing.assert_close(terms["positive"], pos.mean())
    torch.testing.assert_close(permute_batch(z, perm), z[perm])
    torch.testing.assert_close(energy(z, zn, object_reduction="sum"), 3 * energy(z, zn))


def test_sigma_only_scales_the_loss_of_margin_2_sigma_squared_gamma():
    """What ``ModelConfig.margin``'s help says: (γ, σ) is the loss of margin 2σ²γ at 2σ² = 1
    scaled by 1/(2σ²), a scale Adam does not see; so γ alone is swept."""
    g = torch.Generator().manual_seed(1)
    z, zn, zp = (torch.randn(6, 4, 5, generator=g) for _ in range(3))
    perm = torch.tensor([3, 0, 5, 1, 2, 4])
    for gamma, sigma in [(1.0, 0.5), (16.0, 0.5), (4.0, 2.0)]:
        s2 = 2 * sigma**2
        loss, _ = contrastive_loss(z, zn, zp, perm, margin=gamma, sigma=sigma)
        unit, _ = contrastive_loss(z, zn, zp, perm, margin=s2 * gamma, sigma=0.5**0.5)
        torch.testing.assert_close(loss, unit / s2)


@pytest.mark.parametrize("loss", ["contrastive", "ae"])
def test_loss_decreases_on_learnable_problem(small_config, loss, make_batch):
    """Next state = deterministic function of (state, action): a pick moves nothing, a place
    flips every object image. The loss must drop clearly within 50 Adam steps (FWM-AE less:
    its pixel reconstruction of white-noise images has a high floor)."""
    torch.manual_seed(0)
    model = build_model(small_config.replace(loss=loss), seed=0)
    opt = make_optimizer(model, lr=1e-3)
    obs, act, _ = make_batch(b=16, k=3, seed=1)
    nxt = torch.where(act[:, 2, None, None, None, None] > 0.5, obs.flip(-1), obs)
    gen = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(50):
        value, _ = model.loss(obs, act, nxt, generator=gen)
        opt.zero_grad()
        value.backward()
        opt.step()
        losses.append(value.item())
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < (0.5 if loss == "contrastive" else 0.75) * first, (first, last)


def test_standalone_model_is_plain_torch(small_config):
    model = FWM(small_config)
    kinds = {type(m).__name__ for m in model.modules()}
    assert {"Conv2d", "BatchNorm2d", "LayerNorm", "Linear"} <= kinds
