"""Factored world model (FWM): per-object encoder, residual GNN transition, heads.

Shapes (``*lead`` is empty for a standalone model and ``(M,)`` inside
:class:`training.ensemble.VectorizedEnsemble`):

- object images ``(*lead, B, K, C, 18, 18)``, C = 14 by default (two views of
  3 RGB + 4 coordinate-grid channels each, see :data:`RGB_CHANNELS`);
- actions ``(*lead, B, 3)`` = ``(x, y, is_place)`` with x, y already normalised by the caller;
- latents ``(*lead, B, K, D)``.

The module code is written once against a small *layer backend* (:class:`Layers`): a
standalone model uses plain ``torch.nn`` layers, the vectorised ensemble swaps in layers with a
leading member dimension (batched matmuls, grouped convolutions, per-member norms). All tensor
code below therefore indexes dimensions from the end.

Choices where the paper (Section 3, Appendix B) is silent or ambiguous:

- latent size ``D = 32`` (``ModelConfig.latent_dim``): the paper only says the latent is
  "low-dimensional"; 32 per object comfortably holds position (x, y, z), in-hand state and
  identity/shape while keeping the K×K edge tensors small for planning over 10k actions.
- encoder: the appendix lists Conv-BN-ReLU, Conv-BN-ReLU, Conv (no BN/ReLU after the third
  convolution); ``conv3_bn_relu=True`` adds them. On 18×18 inputs the three stride-2 convolutions
  give 8×8, 3×3 and 1×1 maps, so the global average pooling is over a single pixel.
- the residual stack: ``y_0 = z``, ``y_{l} = y_{l-1} + GNN_l(y_{l-1}, a)`` and the prediction is
  ``ẑ = y_L`` (i.e. ``g_θ(z, a) = y_L − z``). Read literally, the paper's equations would give
  ``ẑ = z + y_L = 2z + …``, which we take to be a typo.
- edge embeddings have the hidden size (512). Because the edge MLP's output layer is linear,
  ``Σ_{j≠i} e_ji = W2 Σ_{j≠i} h_ji + (K−1) b2`` is computed on the summed hidden activations
  (exactly the same function, K times fewer FLOPs in the output layer).
- No RGB / No Coordinates *drop* the corresponding input channels (the first convolution then
  has 8 resp. 6 input channels); the AE decoder reconstructs the kept channels only.
- No Factorization: the K object images are concatenated channel-wise into one image encoded
  by the same CNN/MLP into one ``K·D`` vector (reshaped to ``(K, D)`` so that losses and heads
  share code); the transition is a residual stack of ``num_layers`` MLPs on ``[y, a]``. This
  variant depends on ``num_objects``.
- FWM-AE decoder (per object latent): MLP(D→512→512→16·8·8) → ConvTranspose(5×5, 64, stride 2)
  → BN → ReLU → Conv(3×3, 32, stride 1) → BN → ReLU → Conv(3×3, C, stride 1) → 18×18.
  The appendix gives stride 2 for the middle convolution, which cannot produce an 18×18
  output from a small seed map; we use stride 1.
- convolutions followed by BatchNorm have no bias (BN cancels it exactly).
- heads: in-hand classifier MLP(D→256→1) (logit), position decoder MLP(D→256→256→3); both use
  LayerNorm+ReLU between layers like all other MLPs. They are meant to be trained on detached
  latents (the paper trains the position decoder on a frozen model).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dataset.format import RGB_CHANNELS
from sim.config import option
from training.loss import MARGIN, SIGMA

# Channel layout of a 14-channel object image: per view [R, G, B, x→, y↓, x←, y↑].
COORD_CHANNELS: tuple[int, ...] = (3, 4, 5, 6, 10, 11, 12, 13)


@dataclass
class ModelConfig:
    """Architecture, ablation switches and loss hyper-parameters of one FWM."""

    latent_dim: int = option(32, help="latent size per object")
    hidden_dim: int = option(512, help="MLP / GNN hidden size (paper: 512)")
    num_layers: int = 3  # GNN layers in the residual stack ("1 GNN Layer" ablation: 1)
    action_dim: int = 3  # (x, y, is_place)
    in_channels: int = 14
    image_size: int = 18
    conv_channels: tuple[int, int, int] = (32, 64, 64)
    conv3_bn_relu: bool = False  # appendix: no BN/ReLU after the third convolution
    head_hidden: int = 256  # in-hand classifier / position decoder hidden size
    # ablations
    edge_actions: bool = True  # False: "No Edge Actions"
    use_rgb: bool = True  # False: "No RGB" (coordinate grids only)
    use_coords: bool = True  # False: "No Coordinates" (RGB only)
    rgb_channels: tuple[int, ...] = RGB_CHANNELS
    factored: bool = True  # False: "No Factorization" (monolithic latent + MLP transition)
    num_objects: int | None = None  # required when factored=False
    loss: str = "contrastive"  # or "ae" (FWM-AE, Embed-to-Control style loss)
    # contrastive loss (the paper leaves both unstated; σ is C-SWM's). Under Adam they are one
    # knob: the loss is 1/(2σ²)·[d⁺ + max(0, 2σ²γ − d⁻)], and Adam ignores the 1/(2σ²) scale
    margin: float = option(MARGIN, help="hinge margin γ of the contrastive loss (C-SWM: 1; "
                           "σ fixed, so the margin on squared latent distances is 2σ²γ)")
    sigma: float = SIGMA  # σ
    # AE loss weights: reconstruction of s^t, of s^{t+1} from ẑ, latent L2 ||ẑ − z'||²
    ae_recon_weight: float = 1.0
    ae_pred_recon_weight: float = 1.0
    ae_latent_weight: float = 1.0

    def __post_init__(self) -> None:
        if not (self.use_rgb or self.use_coords):
            raise ValueError("at least one of use_rgb / use_coords must be on")
        if self.loss not in ("contrastive", "ae"):
            raise ValueError(f"loss must be 'contrastive' or 'ae', got {self.loss!r}")
        if not self.factored and not self.num_objects:
            raise ValueError("factored=False (No Factorization) needs num_objects")
        if self.num_layers < 1:
            raise ValueError("num_layers must be >= 1")
        self.conv_channels = tuple(self.conv_channels)
        self.rgb_channels = tuple(self.rgb_channels)

    def channels(self) -> tuple[int, ...]:
        """Input channels the encoder keeps (ablations drop the others)."""
        rgb = set(self.rgb_channels)
        return tuple(
            c
            for c in range(self.in_channels)
            if (c in rgb and self.use_rgb) or (c not in rgb and self.use_coords)
        )

    def replace(self, **kwargs) -> ModelConfig:
        return dataclasses.replace(self, **kwargs)


def default_config(**overrides) -> ModelConfig:
    """The paper's FWM (contrastive, 3 GNN layers, all inputs), with optional overrides."""
    return ModelConfig(**overrides)


# --------------------------------------------------------------------------- layer backend


class SplitLinear:
    """Products of a linear layer with blocks of its weight's columns: a mixin of the layer
    backends' linear layers (they give ``project``, ``shaped_bias``, ``weight``)."""

    weight: torch.Tensor
    in_features: int

    def project(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """``x @ weight.T`` for ``weight`` shaped like (a column block of) this layer's."""
        raise NotImplementedError

    def shaped_bias(self, dims: int, bias: torch.Tensor | None = None) -> torch.Tensor:
        """The bias (or a tensor shaped like it), broadcastable to ``dims``-dim outputs."""
        raise NotImplementedError

    def split(self, parts: list[torch.Tensor], bias_scale: float = 1.0) -> torch.Tensor:
        """``W @ concat(parts) + bias_scale·b`` without materialising the concatenation.

        Parts may have different (broadcastable) shapes before the feature dimension.
        """
        out = None
        for y in self.split_parts(parts):
            out = y if out is None else out + y
        return out + self.shaped_bias(out.dim()) * bias_scale

    def split_parts(self, parts: list[torch.Tensor]) -> list[torch.Tensor]:
        """Each part times its block of the weight's columns (no bias), in order."""
        out, start = [], 0
        for x in parts:
            f = x.shape[-1]
            out.append(self.project(x, self.columns(start, start + f)))
            start += f
        assert start == self.in_features, (start, self.in_features)
        return out

    def columns(self, start: int, stop: int) -> torch.Tensor:
        """Columns ``start:stop`` of the weight, copied contiguous: a strided block (row stride
        ``in_features``, often odd) keeps cuBLAS off its fast tensor-core kernels."""
        return self.weight[..., start:stop].contiguous()


class Linear(SplitLinear, nn.Linear):
    """``nn.Linear`` (same init) with :class:`SplitLinear`'s products."""

    def project(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        return F.linear(x, weight)

    def shaped_bias(self, dims: int, bias: torch.Tensor | None = None) -> torch.Tensor:
        return self.bias if bias is None else bias


class LayerNorm(nn.LayerNorm):
    """``nn.LayerNorm`` plus its affine map alone, for inputs normalised elsewhere."""

    def affine(self, y: torch.Tensor) -> torch.Tensor:
        """``γ ⊙ y + β`` over the last dim."""
        return torch.addcmul(self.bias, y, self.weight)


class Layers:
    """Standalone layer backend: plain torch layers, conv layout ``(N, C, H, W)``."""

    members: int | None = None

    def linear(self, i: int, o: int) -> nn.Module:
        return Linear(i, o)

    def layer_norm(self, f: int) -> nn.Module:
        return LayerNorm(f)

    def conv2d(
        self, i: int, o: int, k: int, stride: int, padding: int, bias: bool = True
    ) -> nn.Module:
        return nn.Conv2d(i, o, k, stride=stride, padding=padding, bias=bias)

    def conv_transpose2d(
        self,
        i: int,
        o: int,
        k: int,
        stride: int,
        padding: int,
        output_padding: int,
        bias: bool = True,
    ) -> nn.Module:
        return nn.ConvTranspose2d(
            i, o, k, stride=stride, padding=padding, output_padding=output_padding, bias=bias
        )

    def batch_norm2d(self, c: int) -> nn.Module:
        return nn.BatchNorm2d(c)

    def to_conv(self, x: torch.Tensor) -> torch.Tensor:
        """``(*lead, N, C, H, W)`` → the layout the conv layers take."""
        return x

    def from_conv(self, x: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`to_conv` (also for ``(N, C)`` after pooling)."""
        return x


# --------------------------------------------------------------------------- building blocks


class MLP(nn.Module):
    """Linear layers with LayerNorm + ReLU between them (none after the last)."""

    def __init__(self, layers: Layers, dims: list[int]):
        super().__init__()
        self.fcs = nn.ModuleList(
            layers.linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True)
        )
        self.norms = nn.ModuleList(layers.layer_norm(d) for d in dims[1:-1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, fc in enumerate(self.fcs):
            x = fc(x)
            if i < len(self.norms):
                x = F.relu(self.norms[i](x))
        return x


class ConvNet(nn.Module):
    """3 × Conv(5×5, stride 2, padding 1) with BN/ReLU, then global average pooling.

    ``(*lead, N, C, H, W)`` → ``(*lead, N, C_out)``.
    """

    def __init__(self, layers: Layers, in_ch: int, chans: tuple[int, int, int], bn3: bool):
        super().__init__()
        self._layers = layers
        c1, c2, c3 = chans
        # Convolutions followed by BatchNorm have no bias (BN cancels it; its gradient is pure
        # rounding noise, which Adam would amplify to ±lr steps).
        self.conv1 = layers.conv2d(in_ch, c1, 5, 2, 1, bias=False)
        self.bn1 = layers.batch_norm2d(c1)
        self.conv2 = layers.conv2d(c1, c2, 5, 2, 1, bias=False)
        self.bn2 = layers.batch_norm2d(c2)
        self.conv3 = layers.conv2d(c2, c3, 5, 2, 1, bias=not bn3)
        self.bn3 = layers.batch_norm2d(c3) if bn3 else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self._layers.to_conv(x)
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        x = self.conv3(x)
        if self.bn3 is not None:
            x = F.relu(self.bn3(x))
        return self._layers.from_conv(x.mean(dim=(-2, -1)))


class ObjectEncoder(nn.Module):
    """f_φ, shared across objects: ``(*lead, B, K, C, H, W)`` → ``(*lead, B, K, D)``."""

    def __init__(self, layers: Layers, cfg: ModelConfig, in_ch: int):
        super().__init__()
        self.cnn = ConvNet(layers, in_ch, cfg.conv_channels, cfg.conv3_bn_relu)
        h = cfg.hidden_dim
        self.mlp = MLP(layers, [cfg.conv_channels[-1], h, h, cfg.latent_dim])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        b, k = obs.shape[-5], obs.shape[-4]
        feats = self.cnn(obs.flatten(-5, -4))  # (*lead, B*K, C3): BN over all objects
        return self.mlp(feats.unflatten(-2, (b, k)))


class MonolithicEncoder(nn.Module):
    """No Factorization: all object images stacked channel-wise → one ``K·D`` latent."""

    def __init__(self, layers: Layers, cfg: ModelConfig, in_ch: int):
        super().__init__()
        k = cfg.num_objects
        self.num_objects = k
        self.cnn = ConvNet(layers, k * in_ch, cfg.conv_channels, cfg.conv3_bn_relu)
        h = cfg.hidden_dim
        self.mlp = MLP(layers, [cfg.conv_channels[-1], h, h, k * cfg.latent_dim])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        k = obs.shape[-4]
        if k != self.num_objects:
            raise ValueError(f"monolithic model built for {self.num_objects} objects, got {k}")
        z = self.mlp(self.cnn(obs.flatten(-4, -3)))  # (*lead, B, K*D)
        return z.unflatten(-1, (k, -1))


class GNNLayer(nn.Module):
    """One action-conditioned GNN layer on a fully connected graph without self-edges.

    ``e_ji = h_e(z_j, z_i, a)`` (a only with ``edge_actions``),
    ``out_i = h_n(z_i, a, Σ_{j≠i} e_ji)``; both MLPs have one hidden layer with LN + ReLU.

    Computed without the ``(B, K, K, H)`` edge activations: the edge MLP's first layer is a
    source part ``v_j`` plus a target part ``u_i`` (per object), each sender's edges to all
    receivers are normalised, activated and added up in turn (K node-sized steps, which
    inductor fuses into one kernel per layer on the CPU), the sum over senders is taken
    before the edge MLP's second layer, and that layer is folded into the node MLP's first
    (one H x H product per object).
    """

    def __init__(self, layers: Layers, d: int, a: int, h: int, edge_actions: bool):
        super().__init__()
        self.edge_actions = edge_actions
        self.edge_fc1 = layers.linear(2 * d + (a if edge_actions else 0), h)
        self.edge_norm = layers.layer_norm(h)
        self.edge_fc2 = layers.linear(h, h)
        self.node_fc1 = layers.linear(d + a + h, h)
        self.node_norm = layers.layer_norm(h)
        self.node_fc2 = layers.linear(h, d)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        a_node = a.unsqueeze(-2)  # (*lead, B, 1, A)
        return self.node_fc2(self._node_hidden(z, a_node, self._edge_sum(z, a_node)))

    def _edge_sum(self, z: torch.Tensor, a_node: torch.Tensor) -> torch.Tensor:
        """``Σ_{j≠i} ReLU(LN(W_e1 [z_j, z_i, a] + b))`` per receiver i: ``(*lead, B, K, H)``.

        One sender j at a time over all receivers i: the pre-activation ``u_i + v_j``, centred
        as ``(u_i − ū_i) + (v_j − v̄_j)``, is normalised by its own variance (exactly the edge
        LayerNorm, in float32 at least); the self-edge i = j is zeroed.
        """
        k = z.shape[-2]
        parts = [z, z, a_node] if self.edge_actions else [z, z]
        v, *target = self.edge_fc1.split_parts(parts)
        u, out_dtype = sum(target) + self.edge_fc1.shaped_bias(z.dim()), v.dtype
        dtype = torch.promote_types(out_dtype, torch.float32)
        u, v = u.to(dtype), v.to(dtype)
        u, v = u - u.mean(-1, keepdim=True), v - v.mean(-1, keepdim=True)
        others = ~torch.eye(k, dtype=torch.bool, device=z.device).unsqueeze(-1)  # (K, K, 1)
        total = torch.zeros_like(u)
        for j in range(k):
            x = u + v[..., j : j + 1, :]  # edges j → i for every receiver i
            x = x * torch.rsqrt(x.square().mean(-1, keepdim=True) + self.edge_norm.eps)
            total = total + F.relu(self.edge_norm.affine(x)) * others[j]
        return total.to(out_dtype)

    def _node_hidden(self, z: torch.Tensor, a_node: torch.Tensor,
                     edge_sum: torch.Tensor) -> torch.Tensor:
        """``ReLU(LN(W_n [z_i, a, W_e2 edge_sum_i + (K-1) b_e2] + b_n))``, ``W_g W_e2`` folded."""
        k, d, n = z.shape[-2], z.shape[-1], a_node.shape[-1]
        fc = self.node_fc1
        w_agg = fc.columns(d + n, fc.in_features)
        folded = torch.matmul(w_agg, self.edge_fc2.weight)
        bias = fc.bias + (k - 1) * torch.matmul(w_agg, self.edge_fc2.bias.unsqueeze(-1)).squeeze(-1)
        pre = (fc.project(z, fc.columns(0, d)) + fc.project(a_node, fc.columns(d, d + n))
               + fc.project(edge_sum, folded))
        return F.relu(self.node_norm(pre + fc.shaped_bias(pre.dim(), bias)))


class GNNTransition(nn.Module):
    """Residual stack: ``y_l = y_{l-1} + GNN_l(y_{l-1}, a)``, ``ẑ = y_L`` (y_0 = z)."""

    def __init__(self, layers: Layers, cfg: ModelConfig):
        super().__init__()
        self.gnns = nn.ModuleList(
            GNNLayer(layers, cfg.latent_dim, cfg.action_dim, cfg.hidden_dim, cfg.edge_actions)
            for _ in range(cfg.num_layers)
        )

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        y = z
        for gnn in self.gnns:
            y = y + gnn(y, a)
        return y


class MLPTransition(nn.Module):
    """No Factorization: residual stack of one-hidden-layer MLPs on ``[vec(y), a]``."""

    def __init__(self, layers: Layers, cfg: ModelConfig):
        super().__init__()
        n = cfg.num_objects * cfg.latent_dim
        self.blocks = nn.ModuleList(
            MLP(layers, [n + cfg.action_dim, cfg.hidden_dim, n]) for _ in range(cfg.num_layers)
        )

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        y = z.flatten(-2)
        for block in self.blocks:
            hid = F.relu(block.norms[0](block.fcs[0].split([y, a])))
            y = y + block.fcs[1](hid)
        return y.unflatten(-1, z.shape[-2:])


class ImageDecoder(nn.Module):
    """FWM-AE decoder, per object: ``(*lead, B, K, D)`` → ``(*lead, B, K, C, 18, 18)``."""

    SEED_CH, SEED_HW = 16, 8

    def __init__(self, layers: Layers, cfg: ModelConfig, out_ch: int):
        super().__init__()
        if cfg.image_size != 18:
            raise ValueError("the FWM-AE decoder is laid out for 18×18 images")
        self._layers = layers
        h = cfg.hidden_dim
        self.mlp = MLP(layers, [cfg.latent_dim, h, h, self.SEED_CH * self.SEED_HW**2])
        self.deconv1 = layers.conv_transpose2d(self.SEED_CH, 64, 5, 2, 1, 1, bias=False)  # 8→18
        self.bn1 = layers.batch_norm2d(64)
        self.conv2 = layers.conv2d(64, 32, 3, 1, 1, bias=False)
        self.bn2 = layers.batch_norm2d(32)
        self.conv3 = layers.conv2d(32, out_ch, 3, 1, 1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        b, k = z.shape[-3], z.shape[-2]
        x = self.mlp(z.flatten(-3, -2))  # (*lead, N, S*S*C)
        x = x.unflatten(-1, (self.SEED_CH, self.SEED_HW, self.SEED_HW))
        x = self._layers.to_conv(x)
        x = F.relu(self.bn1(self.deconv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        x = self._layers.from_conv(self.conv3(x))  # (*lead, N, C, 18, 18)
        return x.unflatten(-4, (b, k))


# --------------------------------------------------------------------------- the model


class FWM(nn.Module):
    """Factored world model: encoder f_φ, transition g_θ, in-hand classifier j_ψ, heads."""

    def __init__(self, config: ModelConfig | None = None, layers: Layers | None = None):
        super().__init__()
        self.config = cfg = config if config is not None else default_config()
        layers = layers if layers is not None else Layers()
        self._layers = layers
        keep = cfg.channels()
        self.register_buffer("channel_index", torch.tensor(keep, dtype=torch.long), False)
        self._all_channels = len(keep) == cfg.in_channels
        in_ch = len(keep)
        if cfg.factored:
            self.encoder = ObjectEncoder(layers, cfg, in_ch)
            self.transition_model = GNNTransition(layers, cfg)
        else:
            self.encoder = MonolithicEncoder(layers, cfg, in_ch)
            self.transition_model = MLPTransition(layers, cfg)
        self.in_hand = MLP(layers, [cfg.latent_dim, cfg.head_hidden, 1])
        self.position_decoder = MLP(layers, [cfg.latent_dim, cfg.head_hidden, cfg.head_hidden, 3])
        self.decoder = ImageDecoder(layers, cfg, in_ch) if cfg.loss == "ae" else None

    def select_channels(self, obs: torch.Tensor) -> torch.Tensor:
        """Keep the input channels of this configuration (No RGB / No Coordinates)."""
        return obs if self._all_channels else obs.index_select(-3, self.channel_index)

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """``(*lead, B, K, 14, H, W)`` → ``(*lead, B, K, D)``."""
        return self.encoder(self.select_channels(obs))

    def transition(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted next latent ``ẑ = z + g_θ(z, a)``.

        ``z (*lead, B, K, D)``, ``a (*lead, B, 3)`` → ``(*lead, B, K, D)``.
        """
        return self.transition_model(z, action)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns ``(z, ẑ)``."""
        z = self.encode(obs)
        return z, self.transition(z, action)

    def in_hand_logits(self, z: torch.Tensor) -> torch.Tensor:
        """j_ψ: ``(*lead, B, K, D)`` → logits ``(*lead, B, K)`` (object in hand)."""
        return self.in_hand(z).squeeze(-1)

    def decode_position(self, z: torch.Tensor) -> torch.Tensor:
        """``(*lead, B, K, D)`` → ``(x, y, z)`` ``(*lead, B, K, 3)``."""
        return self.position_decoder(z)

    def decode_image(self, z: torch.Tensor) -> torch.Tensor:
        if self.decoder is None:
            raise RuntimeError("only the FWM-AE (loss='ae') model has an image decoder")
        return self.decoder(z)

    def loss(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        perm: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training loss of one batch of transitions ``(s, a, s')``.

        ``perm`` (``(*lead, B)``) permutes the batch to draw the contrastive negatives; random
        (from ``generator``) when omitted. ``s`` and ``s'`` go through the encoder in ONE pass
        (BatchNorm statistics over both). Returns the loss (``*lead`` shaped, i.e. a scalar
        for a standalone model) and a dict of its terms.
        """
        from training.loss import ae_loss, contrastive_loss, random_batch_perm

        cfg = self.config
        b = obs.shape[-5]
        z_both = self.encode(torch.cat([obs, next_obs], dim=-5))
        z, z_next = z_both.split([b, b], dim=-3)
        z_pred = self.transition(z, action)
        if cfg.loss == "contrastive":
            if perm is None:
                perm = random_batch_perm(obs.shape[:-5], b, obs.device, generator)
            return contrastive_loss(z, z_next, z_pred, perm, margin=cfg.margin, sigma=cfg.sigma)
        recon = self.decode_image(torch.cat([z, z_pred], dim=-3))
        recon_cur, recon_pred = recon.split([b, b], dim=-5)
        return ae_loss(
            recon_cur,
            self.select_channels(obs),
            recon_pred,
            self.select_channels(next_obs),
            z_pred,
            z_next,
            recon_weight=cfg.ae_recon_weight,
            pred_recon_weight=cfg.ae_pred_recon_weight,
            latent_weight=cfg.ae_latent_weight,
        )


def build_model(config: ModelConfig | None = None, seed: int = 0) -> FWM:
    """A standalone FWM initialised from ``torch.manual_seed(seed)`` (global RNG untouched)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return FWM(config)
