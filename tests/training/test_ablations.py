"""Every ablation configuration builds, runs forward/backward, standalone and vectorised."""

import pytest
import torch

from training.ensemble import VectorizedEnsemble
from training.model import build_model

ABLATIONS = {
    "fwm": {},
    "no_edge_actions": {"edge_actions": False},
    "one_gnn_layer": {"num_layers": 1},
    "no_rgb": {"use_rgb": False},
    "no_coordinates": {"use_coords": False},
    "no_factorization": {"factored": False, "num_objects": 3},
    "fwm_ae": {"loss": "ae"},
    "fwm_ae_no_rgb": {"loss": "ae", "use_rgb": False},
}


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_ablation_forward_backward(small_config, name, make_batch):
    cfg = small_config.replace(**ABLATIONS[name])
    obs, act, nxt = make_batch(b=3, k=3)
    model = build_model(cfg, seed=0)
    z, z_pred = model(obs, act)
    assert z.shape == z_pred.shape == (3, 3, cfg.latent_dim)
    loss, _ = model.loss(obs, act, nxt)
    loss.backward()
    grads = [p.grad for p in model.encoder.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    if cfg.loss == "ae":
        assert model.decode_image(z).shape == (3, 3, len(cfg.channels()), 18, 18)
    ens = VectorizedEnsemble(cfg, [0, 1])
    obs2, act2, nxt2 = make_batch(b=3, k=3, lead=(2,))
    loss2, _ = ens.loss(obs2, act2, nxt2)
    assert loss2.shape == (2,)
    loss2.sum().backward()


def test_channel_selection(small_config, make_batch):
    assert len(small_config.channels()) == 14
    assert small_config.replace(use_rgb=False).channels() == (3, 4, 5, 6, 10, 11, 12, 13)
    assert small_config.replace(use_coords=False).channels() == (0, 1, 2, 7, 8, 9)
    with pytest.raises(ValueError):
        small_config.replace(use_rgb=False, use_coords=False)
    with pytest.raises(ValueError):
        small_config.replace(factored=False)
    # No RGB: the model ignores the RGB channels entirely
    model = build_model(small_config.replace(use_rgb=False), seed=0).eval()
    obs, act, _ = make_batch(b=2, k=3)
    obs2 = obs.clone()
    obs2[:, :, [0, 1, 2, 7, 8, 9]] = 0.0
    torch.testing.assert_close(model.encode(obs), model.encode(obs2))
