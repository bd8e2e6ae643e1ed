"""Decision latency of GNN-layer formulations, side by side in one run (issue 13's 50 ms goal).

Each variant replaces ``training.model.GNNLayer.forward`` with an algebraically equal
formulation (same weights), then times a compiled ``planning.search.decide`` of a
random-initialised ensemble for one world (10k candidates, K objects), and checks the
predictions and the choices of ``--worlds`` worlds against the first variant's:

- ``committed``: the layer as committed (``training.model.GNNLayer``: per-object projections
  with contiguous weight blocks, one sender's edges to all receivers at a time, the edge MLP's
  second layer folded into the node MLP's first; no ``(B, K, K, H)`` edge tensor);
- ``gram``: the eighth session's first form of it: the edge LayerNorm's statistics from a
  K x K Gram product of the projections, then one pointwise map over the K x K edges and the
  sum over senders (on an H200 inductor still wrote two edge-sized tensors);
- ``committed_cdt``, ``committed_autotune``, ``committed_cudagraphs``: the committed layer
  compiled with inductor's coordinate-descent tuning, matmul autotuning, or CUDA graphs;
- ``edges``: the layer before both, which builds the ``K × K × H`` edge activations,
  subtracts the self-edge off their diagonal and multiplies strided weight blocks (kept here
  as the reference).

    python benchmarks/gnn_variants.py --device cpu --members 2 --grid 20
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

from benchmarks.plan_throughput import DELTA, _decide_fn, _inputs, profile, timed
from dataset.format import normalize_action
from planning.models import EnsembleModel
from planning.search import SearchConfig, action_grid
from training import model as model_lib
from training.ensemble import VectorizedEnsemble
from training.model import default_config

COMMITTED = model_lib.GNNLayer.forward


def _strided_split(layer, parts: list[torch.Tensor], bias_scale: float = 1.0) -> torch.Tensor:
    """The previous ``VLinear.split``: per-member products with strided column blocks."""
    m, out, start = layer.members, None, 0
    for x in parts:
        f = x.shape[-1]
        w = layer.weight[:, :, start : start + f].transpose(1, 2)
        y = torch.bmm(x.reshape(m, -1, f), w).reshape(*x.shape[:-1], layer.out_features)
        out = y if out is None else out + y
        start += f
    return out + layer.shaped_bias(out.dim()) * bias_scale


def forward_edges(self, z, a):
    """The previous layer exactly: the edge tensor, its self-edge subtracted off the diagonal,
    strided weight blocks."""
    k = z.shape[-2]
    a_node = a.unsqueeze(-2)
    parts = [z.unsqueeze(-3), z.unsqueeze(-2)]
    if self.edge_actions:
        parts.append(a_node.unsqueeze(-2))
    hid = F.relu(self.edge_norm(_strided_split(self.edge_fc1, parts)))  # (*lead, B, K, K, H)
    hid_sum = hid.sum(dim=-2) - hid.diagonal(dim1=-3, dim2=-2).transpose(-1, -2)
    agg = _strided_split(self.edge_fc2, [hid_sum], bias_scale=float(k - 1))  # Σ_{j≠i} e_ji
    return self.node_fc2(F.relu(self.node_norm(_strided_split(self.node_fc1, [z, a_node, agg]))))


def forward_gram(self, z, a):
    """LayerNorm statistics from a Gram product, then the K x K edges in one pointwise map."""
    k = z.shape[-2]
    a_node = a.unsqueeze(-2)
    v, *target = self.edge_fc1.split_parts([z, z, a_node])
    u, out_dtype = sum(target) + self.edge_fc1.shaped_bias(z.dim()), v.dtype
    with torch.autocast(z.device.type, enabled=False):
        dtype = torch.promote_types(u.dtype, torch.float32)
        u, v = u.to(dtype), v.to(dtype)
        u, v = u - u.mean(-1, keepdim=True), v - v.mean(-1, keepdim=True)
        var = (u.square().mean(-1).unsqueeze(-1) + v.square().mean(-1).unsqueeze(-2)
               + torch.matmul(u, v.transpose(-1, -2)) * (2.0 / u.shape[-1]))
        scale = torch.rsqrt(var + self.edge_norm.eps).unsqueeze(-1)
    hid = F.relu(self.edge_norm.affine((u.unsqueeze(-2) + v.unsqueeze(-3)) * scale))
    edge_sum = (hid * _offdiag(k, z.device)).sum(-2).to(out_dtype)
    return self.node_fc2(self._node_hidden(z, a_node, edge_sum))


def _offdiag(k: int, device) -> torch.Tensor:
    return (~torch.eye(k, dtype=torch.bool, device=device))[:, :, None]


VARIANTS = {"committed": (COMMITTED, {}),
            "committed_cdt": (COMMITTED, {"coordinate_descent_tuning": True}),
            "committed_autotune": (COMMITTED, {"max_autotune": True}),
            "committed_cudagraphs": (COMMITTED, {"triton.cudagraphs": True}),
            "gram": (forward_gram, {}), "edges": (forward_edges, {})}
"""Name → (``GNNLayer.forward``, inductor options while it compiles): ``committed_cdt`` is the
committed layer with inductor's coordinate-descent tuning of each Triton kernel's block sizes
and warps, ``committed_autotune`` with inductor's matmul autotuning (Triton templates against
cuBLAS), ``committed_cudagraphs`` with the decision's kernels replayed as a CUDA graph (compile
settings, not formulations)."""


def run_variant(name: str, ens: VectorizedEnsemble, obs: torch.Tensor, goal_obs: torch.Tensor,
                z: torch.Tensor, acts: torch.Tensor, args: argparse.Namespace,
                device: torch.device) -> tuple[dict, torch.Tensor]:
    """Time one decision of world 0 per precision (compiled) and keep every world's choice;
    also returns the variant's float32 predictions for 1,000 candidates."""
    forward, options = VARIANTS[name]
    model_lib.GNNLayer.forward = forward
    torch._dynamo.reset()
    row = {"variant": name}
    with torch.no_grad():
        pred = ens.predict_next(z, acts[:1000]).float()
    cfg = SearchConfig(grid=args.grid, memory_budget=args.memory_budget)
    with torch._inductor.config.patch(options):  # compiles happen at the first calls
        _time_precisions(name, row, ens, obs, goal_obs, cfg, args, device)
    return row, pred


def _time_precisions(name: str, row: dict, ens: VectorizedEnsemble, obs: torch.Tensor,
                     goal_obs: torch.Tensor, cfg: SearchConfig, args: argparse.Namespace,
                     device: torch.device) -> None:
    """Into ``row``: per precision, the compiled decision's median ms and each world's choice."""
    for precision in args.precisions:
        model = EnsembleModel(ens, DELTA, precision=precision, compile=True)
        fn = _decide_fn(model, obs[:1], goal_obs[:1], cfg)
        row[f"{precision}+compile_ms"], _ = timed(fn, device, args.repeats)
        row[f"{precision}_index"] = [  # one world at a time: the timed shapes, no recompile
            int(_decide_fn(model, obs[w:w + 1], goal_obs[w:w + 1], cfg)().index[0])
            for w in range(obs.shape[0])]
        if args.profile and precision == args.precisions[-1]:
            profile(fn, device, args.profile, f"variant {name} {precision}+compile")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--members", type=int, default=20)
    p.add_argument("--objects", type=int, default=6)
    p.add_argument("--grid", type=int, default=100)
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--memory-budget", type=int, default=2**34)
    p.add_argument("--precisions", nargs="+", default=["tf32", "bf16"])
    p.add_argument("--variants", nargs="+", default=["committed", "gram", "edges"],
                   choices=list(VARIANTS))
    p.add_argument("--profile", type=Path)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    ens = VectorizedEnsemble(default_config(), seeds=list(range(args.members))).to(device).eval()
    obs, goal_obs = _inputs(args.objects, args.worlds, device, seed=1)
    z = ens.encode(obs[:1][None].expand(args.members, 1, *obs.shape[1:]))[:, 0]
    n = args.grid ** 2
    acts = normalize_action(torch.cat([action_grid(args.grid, device),
                                       torch.zeros(n, 1, device=device)], 1))
    rows, ref = [], None
    for name in args.variants:
        row, pred = run_variant(name, ens, obs, goal_obs, z, acts, args, device)
        ref = pred if ref is None else ref
        row["max_abs_diff_vs_first"] = float((pred - ref).abs().max())
        rows.append(row)
        same = " ".join(f"{pr} {_same(row, rows[0], pr)}" for pr in args.precisions)
        print(f"{name:8s} " + "  ".join(f"{k} {row[k]:.2f}" for k in row if k.endswith("_ms"))
              + f"  |Δẑ| {row['max_abs_diff_vs_first']:.2e}  same argmin {same}", flush=True)
        if args.out:
            _write(args, device, rows)
    model_lib.GNNLayer.forward = COMMITTED
    return 0


def _same(row: dict, first: dict, precision: str) -> str:
    """How many worlds' choices equal the first variant's, as ``n/total``."""
    a, b = row[precision + "_index"], first[precision + "_index"]
    return f"{sum(x == y for x, y in zip(a, b, strict=True))}/{len(a)}"


def _write(args: argparse.Namespace, device: torch.device, rows: list[dict]) -> None:
    """The rows so far (a call cut short keeps what it measured)."""
    args.out.write_text(json.dumps({"device": str(device), "gpu": (
        torch.cuda.get_device_name(device) if device.type == "cuda" else None),
        "args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
