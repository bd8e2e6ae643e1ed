"""An ensemble of M FWMs trained as ONE vectorised model on one device.

Every parameter and buffer carries the member dimension: linear layers are batched matmuls
(weights ``(M, out, in)``), convolutions are grouped convolutions (``groups=M``) on images laid
out as ``(N, M·C, H, W)``, BatchNorm is one ``BatchNorm2d(M·C)`` (so statistics, running
averages and affine parameters are per member and per channel), LayerNorm has per-member affine
parameters. The module code is the standalone :class:`training.model.FWM` itself, built on the
vectorised layer backend :class:`VLayers`, so both compute the same function.

- ``VectorizedEnsemble(config, seeds)`` builds member m as ``build_model(config, seeds[m])``
  and stacks its weights, so member m starts exactly as that standalone model.
- ``VectorizedEnsemble.from_members(models)`` stacks existing models; ``.member(m)`` copies
  member m back out into a standalone :class:`FWM`.
- Inputs carry the member dimension first: images ``(M, B, K, 14, H, W)``, actions ``(M, B, 3)``;
  each member gets its own batch (:func:`member_batch_indices` shuffles independently per member).
- Training: ``loss, terms = ens.loss(obs, act, next_obs)`` gives ``(M,)`` losses;
  ``loss.sum().backward()`` and one Adam (:func:`training.optim.make_optimizer`) over all
  parameters equal M separate Adam optimisers (Adam is elementwise). Anything that couples
  elements across a tensor (global grad-norm clipping, LARS, …) would couple members.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from training.model import FWM, Layers, ModelConfig, SplitLinear, build_model


def _stack(tensors: Sequence[torch.Tensor]) -> torch.Tensor:
    return torch.stack([t.detach() for t in tensors])


class _StackedWeightBias:
    """Copies member m's ``weight``/``bias`` (stacked along dim 0) from or to a standalone layer."""

    weight: nn.Parameter
    bias: nn.Parameter

    def load_member(self, m: int, mod: nn.Module) -> None:
        self.weight.data[m].copy_(mod.weight.data)
        self.bias.data[m].copy_(mod.bias.data)

    def export_member(self, m: int, mod: nn.Module) -> None:
        mod.weight.data.copy_(self.weight.data[m])
        mod.bias.data.copy_(self.bias.data[m])


class VLinear(_StackedWeightBias, SplitLinear, nn.Module):
    """M independent linear layers: ``(M, *, in)`` → ``(M, *, out)`` via ``baddbmm``."""

    def __init__(self, members: int, i: int, o: int):
        super().__init__()
        self.members, self.in_features, self.out_features = members, i, o
        self.weight = nn.Parameter(torch.empty(members, o, i))
        self.bias = nn.Parameter(torch.empty(members, o))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m = self.members
        y = torch.baddbmm(
            self.bias.unsqueeze(1), x.reshape(m, -1, x.shape[-1]), self.weight.transpose(1, 2)
        )
        return y.reshape(*x.shape[:-1], self.out_features)

    def project(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """Per member ``x[m] @ weight[m].T`` (``weight (M, o, f)``)."""
        y = torch.bmm(x.reshape(self.members, -1, x.shape[-1]), weight.transpose(1, 2))
        return y.reshape(*x.shape[:-1], weight.shape[1])

    def shaped_bias(self, dims: int, bias: torch.Tensor | None = None) -> torch.Tensor:
        b = self.bias if bias is None else bias
        return b.reshape(self.members, *([1] * (dims - 2)), b.shape[-1])


class VLayerNorm(_StackedWeightBias, nn.Module):
    """LayerNorm over the last dim with per-member affine parameters, input ``(M, *, F)``."""

    def __init__(self, members: int, f: int, eps: float = 1e-5):
        super().__init__()
        self.members, self.f, self.eps = members, f, eps
        self.weight = nn.Parameter(torch.ones(members, f))
        self.bias = nn.Parameter(torch.zeros(members, f))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.affine(F.layer_norm(x, (self.f,), eps=self.eps))

    def affine(self, y: torch.Tensor) -> torch.Tensor:
        """Per member ``γ ⊙ y + β`` over the last dim of ``y (M, *, F)``."""
        shape = (self.members, *([1] * (y.dim() - 2)), self.f)
        return torch.addcmul(self.bias.reshape(shape), y, self.weight.reshape(shape))

    def load_member(self, m: int, mod: nn.LayerNorm) -> None:
        assert mod.eps == self.eps
        super().load_member(m, mod)


class VConv2d(nn.Conv2d):
    """M convolutions as one grouped convolution on ``(N, M·C_in, H, W)``."""

    def __init__(
        self, members: int, i: int, o: int, k: int, stride: int, padding: int, bias: bool = True
    ):
        super().__init__(
            members * i, members * o, k, stride=stride, padding=padding, groups=members, bias=bias
        )
        self.members, self.out_per_member = members, o

    def load_member(self, m: int, mod: nn.Conv2d) -> None:
        o = self.out_per_member
        self.weight.data[m * o : (m + 1) * o].copy_(mod.weight.data)
        if self.bias is not None:
            self.bias.data[m * o : (m + 1) * o].copy_(mod.bias.data)

    def export_member(self, m: int, mod: nn.Conv2d) -> None:
        o = self.out_per_member
        mod.weight.data.copy_(self.weight.data[m * o : (m + 1) * o])
        if self.bias is not None:
            mod.bias.data.copy_(self.bias.data[m * o : (m + 1) * o])


class VConvTranspose2d(nn.ConvTranspose2d):
    """M transposed convolutions as one grouped transposed convolution."""

    def __init__(
        self,
        members: int,
        i: int,
        o: int,
        k: int,
        stride: int,
        padding: int,
        output_padding: int,
        bias: bool = True,
    ):
        super().__init__(
            members * i,
            members * o,
            k,
            stride=stride,
            padding=padding,
            output_padding=output_padding,
            groups=members,
            bias=bias,
        )
        self.members, self.in_per_member, self.out_per_member = members, i, o

    def load_member(self, m: int, mod: nn.ConvTranspose2d) -> None:
        i, o = self.in_per_member, self.out_per_member
        self.weight.data[m * i : (m + 1) * i].copy_(mod.weight.data)  # (in, out/groups, k, k)
        if self.bias is not None:
            self.bias.data[m * o : (m + 1) * o].copy_(mod.bias.data)

    def export_member(self, m: int, mod: nn.ConvTranspose2d) -> None:
        i, o = self.in_per_member, self.out_per_member
        mod.weight.data.copy_(self.weight.data[m * i : (m + 1) * i])
        if self.bias is not None:
            mod.bias.data.copy_(self.bias.data[m * o : (m + 1) * o])


class VBatchNorm2d(nn.BatchNorm2d):
    """Per-member BatchNorm: ``BatchNorm2d(M·C)`` on the grouped layout ``(N, M·C, H, W)``."""

    def __init__(self, members: int, c: int):
        super().__init__(members * c)
        self.members, self.c = members, c

    def _slices(self, m: int, mod: nn.BatchNorm2d):
        s = slice(m * self.c, (m + 1) * self.c)
        return [
            (self.weight, mod.weight, s),
            (self.bias, mod.bias, s),
            (self.running_mean, mod.running_mean, s),
            (self.running_var, mod.running_var, s),
        ]

    def load_member(self, m: int, mod: nn.BatchNorm2d) -> None:
        assert (mod.eps, mod.momentum) == (self.eps, self.momentum)
        for mine, theirs, s in self._slices(m, mod):
            mine.data[s].copy_(theirs.data)
        self.num_batches_tracked.copy_(mod.num_batches_tracked)

    def export_member(self, m: int, mod: nn.BatchNorm2d) -> None:
        for mine, theirs, s in self._slices(m, mod):
            theirs.data.copy_(mine.data[s])
        mod.num_batches_tracked.copy_(self.num_batches_tracked)


_VLEAVES = (VLinear, VLayerNorm, VConv2d, VConvTranspose2d, VBatchNorm2d)


class VLayers(Layers):
    """Vectorised layer backend: leading member dim, conv layout ``(N, M·C, H, W)``."""

    def __init__(self, members: int):
        self.members = members

    def linear(self, i: int, o: int) -> nn.Module:
        return VLinear(self.members, i, o)

    def layer_norm(self, f: int) -> nn.Module:
        return VLayerNorm(self.members, f)

    def conv2d(
        self, i: int, o: int, k: int, stride: int, padding: int, bias: bool = True
    ) -> nn.Module:
        return VConv2d(self.members, i, o, k, stride, padding, bias)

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
        return VConvTranspose2d(self.members, i, o, k, stride, padding, output_padding, bias)

    def batch_norm2d(self, c: int) -> nn.Module:
        return VBatchNorm2d(self.members, c)

    def to_conv(self, x: torch.Tensor) -> torch.Tensor:
        # (M, N, C, H, W) -> (N, M*C, H, W)
        return x.movedim(0, 1).flatten(1, 2)

    def from_conv(self, x: torch.Tensor) -> torch.Tensor:
        # (N, M*C, ...) -> (M, N, C, ...)
        return x.unflatten(1, (self.members, -1)).movedim(1, 0)


class VectorizedEnsemble(nn.Module):
    """M FWMs with stacked parameters, trained and evaluated in single calls."""

    EDGE_BUDGET = 2**27  # elements of edge activations per predict_next chunk

    def __init__(
        self,
        config: ModelConfig | None,
        seeds: Sequence[int],
        _members: Sequence[FWM] | None = None,
    ):
        super().__init__()
        members = (
            list(_members) if _members is not None else [build_model(config, s) for s in seeds]
        )
        if not members:
            raise ValueError("an ensemble needs at least one member")
        self.config: ModelConfig = members[0].config
        self.seeds = list(seeds)
        self.num_members = len(members)
        with torch.random.fork_rng(devices=[]):  # V-layer init is overwritten below
            self.net = FWM(self.config, VLayers(self.num_members))
        self.net.to(members[0].channel_index.device)
        for m, model in enumerate(members):
            self._transfer(m, model, load=True)
        self.train(members[0].training)

    @classmethod
    def from_members(
        cls, models: Sequence[FWM], seeds: Sequence[int] | None = None
    ) -> VectorizedEnsemble:
        cfgs = {repr(mdl.config) for mdl in models}
        if len(cfgs) != 1:
            raise ValueError("all members must share one ModelConfig")
        seeds = list(seeds) if seeds is not None else [-1] * len(models)
        return cls(models[0].config, seeds, _members=models)

    def _transfer(self, m: int, model: FWM, load: bool) -> None:
        own = dict(model.named_modules())
        for name, vmod in self.net.named_modules():
            if isinstance(vmod, _VLEAVES):
                target = own[name]
                if load:
                    vmod.load_member(m, target)
                else:
                    vmod.export_member(m, target)

    def member(self, m: int) -> FWM:
        """A standalone copy of member m (weights, BatchNorm statistics, train/eval mode)."""
        with torch.random.fork_rng(devices=[]):
            model = FWM(copy.deepcopy(self.config))
        device = self.net.channel_index.device
        model.to(device=device, dtype=next(self.net.parameters()).dtype)
        with torch.no_grad():
            self._transfer(m, model, load=False)
        return model.train(self.training)

    def members(self) -> list[FWM]:
        return [self.member(m) for m in range(self.num_members)]

    # ---- the FWM interface with a leading member dim --------------------------------------

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """``(M, B, K, 14, H, W)`` → ``(M, B, K, D)``."""
        return self.net.encode(obs)

    def transition(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``(M, B, K, D)``, ``(M, B, 3)`` → ``ẑ (M, B, K, D)``."""
        return self.net.transition(z, action)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(M, B, K, 14, H, W)``, ``(M, B, 3)`` → ``(z, ẑ)``, each ``(M, B, K, D)``."""
        return self.net(obs, action)

    def loss(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        perm: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Per-member losses ``(M,)`` (``perm``: ``(M, B)`` negatives' permutations)."""
        return self.net.loss(obs, action, next_obs, perm=perm, generator=generator)

    def in_hand_logits(self, z: torch.Tensor) -> torch.Tensor:
        """``(M, *, K, D)`` → ``(M, *, K)``."""
        return self.net.in_hand_logits(z)

    def decode_position(self, z: torch.Tensor) -> torch.Tensor:
        return self.net.decode_position(z)

    def decode_image(self, z: torch.Tensor) -> torch.Tensor:
        return self.net.decode_image(z)

    @torch.no_grad()
    def predict_next(
        self, z: torch.Tensor, actions: torch.Tensor, chunk_size: int | None = None
    ) -> torch.Tensor:
        """Predicted next latents of many candidate actions: the planning interface.

        ``z``: ``(M, K, D)`` (one state per member, e.g. ``encode(obs[None].expand(M, …))[:, 0]``)
        or ``(M, N, K, D)``; ``actions``: ``(N, 3)`` (shared) or ``(M, N, 3)``.
        Returns ``(M, N, K, D)``. The N actions go through in chunks of ``chunk_size``
        (default: as many as keep the ``(M, n, K, K, H)`` edge activations under
        ``EDGE_BUDGET`` elements, 2^27 = 512 MiB of float32).
        """
        m = self.num_members
        if actions.dim() == 2:
            actions = actions.unsqueeze(0).expand(m, -1, -1)
        n = actions.shape[1]
        if z.dim() == 3:
            z = z.unsqueeze(1).expand(-1, n, -1, -1)
        if z.shape[:2] != (m, n):
            raise ValueError(f"z {tuple(z.shape)} does not match actions {tuple(actions.shape)}")
        if chunk_size is None:
            k, h = z.shape[2], self.config.hidden_dim
            chunk_size = max(1, self.EDGE_BUDGET // (m * k * k * h))
        outs = [
            self.net.transition(z[:, s : s + chunk_size], actions[:, s : s + chunk_size])
            for s in range(0, n, chunk_size)
        ]
        return torch.cat(outs, dim=1)


def member_batch_indices(
    num_samples: int,
    batch_size: int,
    seeds: Sequence[int],
    epoch: int = 0,
    drop_last: bool = True,
) -> torch.Tensor:
    """Independent shuffles per member: ``(M, num_batches, batch_size)`` dataset indices.

    Member m's order comes from a generator seeded with ``(seeds[m], epoch)``; index a
    dataset tensor ``data (num_samples, ...)`` with ``idx[:, b]`` to get ``(M, B, ...)``.
    """
    if drop_last:
        nb = num_samples // batch_size
    else:
        nb = -(-num_samples // batch_size)
    if nb == 0:
        raise ValueError("fewer samples than one batch")
    rows = []
    for s in seeds:
        g = torch.Generator().manual_seed(int(s) * 1_000_003 + int(epoch))
        p = torch.randperm(num_samples, generator=g)
        if not drop_last and nb * batch_size > num_samples:  # pad the last batch by wrapping
            p = torch.cat([p, p[: nb * batch_size - num_samples]])
        rows.append(p[: nb * batch_size].reshape(nb, batch_size))
    return torch.stack(rows)
