"""Losses of FWM training (Section 3.2 of the paper) and of the FWM-AE baseline.

All functions take latents ``(*lead, B, K, D)`` and return losses of shape ``*lead`` (a scalar
for a standalone model, ``(M,)`` per ensemble member), so that an ensemble's members stay
independent: ``loss.sum().backward()`` gives every member the gradient of its own loss.

Contrastive loss (paper eq. 4, following C-SWM, Kipf et al. 2020)::

    H(u, v) = 1/(2 K σ²) Σ_i ||u_i − v_i||²          (mean over the K objects)
    L       = H(ẑ^{t+1}, z^{t+1}) + max(0, γ − H(z^t, z̄))

with the negative ``z̄`` obtained by permuting the batch of encoded current states. The paper
does not state γ and σ; σ = 0.5 is C-SWM's (whose loss the paper takes), γ = 16 replaces
C-SWM's 1 (:data:`MARGIN`). ``negative_anchor="next"`` compares the negative with ``z^{t+1}``
instead, and ``object_reduction="sum"`` drops the 1/K.
"""

from __future__ import annotations

import torch

CSWM_MARGIN = 1.0  # γ of C-SWM, whose loss the paper takes; the paper gives no value
SIGMA = 0.5  # σ (energy scale), C-SWM default; the paper gives no value
MARGIN = 16.0
"""Default γ: on the CPU the model starts to rank after 7 epochs instead of C-SWM's 24–27, with a
lower RMSE at equal steps (``benchmarks/RESULTS.md``, "the hinge margin γ")."""


def hinge_scale(margin: float, sigma: float) -> float:
    """2σ²γ, the squared latent distance beyond which the hinge stops pushing negatives apart,
    relative to its value at C-SWM's (γ, σ). The loss at (γ, σ) is, up to the network's biases,
    the loss at C-SWM's values of latents √(this) times larger, so squared-distance thresholds
    tuned at C-SWM's values (the planner's δ) apply to latents divided by √(this)."""
    return margin * sigma**2 / (CSWM_MARGIN * SIGMA**2)


def random_batch_perm(
    lead: tuple[int, ...] | torch.Size,
    batch: int,
    device: torch.device | str | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Independent random permutations of ``range(batch)``, shape ``(*lead, batch)``."""
    n = 1
    for s in lead:
        n *= s
    perms = [torch.randperm(batch, generator=generator) for _ in range(n)]
    return torch.stack(perms).reshape(*lead, batch).to(device)


def permute_batch(z: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """``z[..., perm[...], :, :]``: ``z (*lead, B, K, D)``, ``perm (*lead, B)`` or ``(B,)``."""
    return torch.take_along_dim(z, perm[..., None, None], dim=-3)


def energy(
    u: torch.Tensor, v: torch.Tensor, sigma: float = SIGMA, object_reduction: str = "mean"
) -> torch.Tensor:
    """``1/(2σ²) · reduce_i ||u_i − v_i||²``: ``(*lead, B, K, D)`` → ``(*lead, B)``."""
    d = (u - v).pow(2).sum(-1)
    d = d.mean(-1) if object_reduction == "mean" else d.sum(-1)
    return d / (2.0 * sigma**2)


def contrastive_loss(
    z: torch.Tensor,
    z_next: torch.Tensor,
    z_pred: torch.Tensor,
    perm: torch.Tensor,
    margin: float = MARGIN,
    sigma: float = SIGMA,
    negative_anchor: str = "current",
    object_reduction: str = "mean",
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The paper's hinge loss, averaged over the batch. Returns ``(loss, terms)``."""
    z_neg = permute_batch(z, perm)
    anchor = z if negative_anchor == "current" else z_next
    pos = energy(z_pred, z_next, sigma, object_reduction).mean(-1)
    neg_energy = energy(anchor, z_neg, sigma, object_reduction)
    neg = torch.clamp(margin - neg_energy, min=0.0).mean(-1)
    return pos + neg, {"positive": pos.detach(), "negative": neg.detach()}


def ae_loss(
    recon_cur: torch.Tensor,
    obs: torch.Tensor,
    recon_pred: torch.Tensor,
    next_obs: torch.Tensor,
    z_pred: torch.Tensor,
    z_next: torch.Tensor,
    recon_weight: float = 1.0,
    pred_recon_weight: float = 1.0,
    latent_weight: float = 1.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Deterministic Embed-to-Control loss of FWM-AE.

    ``recon_weight · MSE(dec(z^t), s^t) + pred_recon_weight · MSE(dec(ẑ^{t+1}), s^{t+1})
    + latent_weight · mean_{B,K} ||ẑ^{t+1} − z^{t+1}||²``. Images ``(*lead, B, K, C, H, W)``
    (pixel MSE averaged over B, K, C, H, W), latents ``(*lead, B, K, D)``. E2C's KL terms are
    left out (the encoder is deterministic).
    """
    rec = (recon_cur - obs).pow(2).flatten(-5).mean(-1)
    rec_pred = (recon_pred - next_obs).pow(2).flatten(-5).mean(-1)
    lat = (z_pred - z_next).pow(2).sum(-1).flatten(-2).mean(-1)
    loss = recon_weight * rec + pred_recon_weight * rec_pred + latent_weight * lat
    return loss, {
        "recon": rec.detach(),
        "pred_recon": rec_pred.detach(),
        "latent": lat.detach(),
    }


def in_hand_loss(logits: torch.Tensor, in_hand: torch.Tensor) -> torch.Tensor:
    """BCE of the in-hand classifier, ``(*lead, B, K)`` logits/labels → ``*lead``."""
    bce = torch.nn.functional.binary_cross_entropy_with_logits(
        logits, in_hand.to(logits.dtype), reduction="none"
    )
    return bce.flatten(-2).mean(-1)


def position_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MSE of the position decoder, ``(*lead, B, K, 3)`` → ``*lead``."""
    return (pred - target).pow(2).flatten(-3).mean(-1)
