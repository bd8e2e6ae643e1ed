"""Exact minimum-cost assignment for many small problems at once (bitmask dynamic program).

The planner matches the K predicted objects of every (member, world, candidate) triple to the
goal objects: hundreds of thousands of K × K problems with K ≤ 8 per decision. An approximate
method (Sinkhorn, auction) flips near-ties and the heuristic's threshold δ turns flips into
jumps, so this solves each problem exactly, vectorised over the batch in torch (any device).

Dynamic program over subsets of columns: rows are assigned in order 0, 1, …, and
``dp[S]`` is the cheapest way to give rows ``0 … |S|−1`` the columns of the set ``S``:

    dp[∅] = 0,  dp[S] = min_{j ∈ S} dp[S \\ {j}] + cost[|S| − 1, j].

That is at most ``C·2^(C−1)`` additions per problem (1 024 for 8 × 8), run layer by layer over
``|S| = 1 … R`` with one gather, one add and one ``min`` per layer for the whole batch.
Ties break deterministically: among equal candidates ``min`` takes the first, and the
candidates are listed by descending column, so the row assigned last keeps the highest column
of its subset (all-equal costs give the identity), recursively; for a rectangular
problem with more columns than rows the lowest-numbered subset of equal cost wins. The result
depends only on the problem itself (not on the batch around it or on chunking).

Rectangular problems (R rows, C columns): with R ≤ C every row gets a distinct column; with
R > C the problem is solved transposed, so every column gets a distinct row, and the rows left
over get ``-1`` (unmatched, discarded by the heuristic as Algorithm 1 says).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import torch

MAX_SIZE = 8
"""Largest side handled (2^C subsets per problem; 8 covers both environments)."""


@dataclass(frozen=True)
class _Layer:
    """Subsets of one popcount r, their r predecessors ``S \\ {j}`` and the ``j`` (descending)."""

    masks: torch.Tensor  # (n_r,)
    prev: torch.Tensor  # (n_r, r) predecessor subsets
    cols: torch.Tensor  # (n_r, r) the column j removed


@cache
def _layers(cols: int, rows: int, device: torch.device) -> tuple[_Layer, ...]:
    """Subset layers 1 … rows over ``cols`` columns, on ``device`` (cached)."""
    by_count: list[list[int]] = [[] for _ in range(cols + 1)]
    for s in range(1 << cols):
        by_count[s.bit_count()].append(s)
    out = []
    for r in range(1, rows + 1):
        masks = by_count[r]
        members = [[j for j in reversed(range(cols)) if s >> j & 1] for s in masks]
        out.append(_Layer(
            masks=torch.tensor(masks, dtype=torch.long, device=device),
            prev=torch.tensor([[s ^ (1 << j) for j in js] for s, js in zip(masks, members,
                                                                           strict=True)],
                              dtype=torch.long, device=device),
            cols=torch.tensor(members, dtype=torch.long, device=device),
        ))
    return tuple(out)


def _check(cost: torch.Tensor) -> None:
    if cost.dim() < 2:
        raise ValueError(f"cost must be (..., R, C), got shape {tuple(cost.shape)}")
    if not cost.is_floating_point():
        raise ValueError(f"cost must be a floating-point tensor, got {cost.dtype}")
    r, c = cost.shape[-2:]
    if min(r, c) < 1 or max(r, c) > MAX_SIZE:
        raise ValueError(f"each side of a problem must be 1..{MAX_SIZE}, got {r} × {c}")


def _solve_wide(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``cost (B, R, C)`` with R ≤ C → ``(min cost (B,), column of each row (B, R))``."""
    b, rows, cols = cost.shape
    dev = cost.device
    dp = cost.new_full((b, 1 << cols), float("inf"))
    dp[:, 0] = 0.0
    choice = torch.zeros(b, 1 << cols, dtype=torch.uint8, device=dev)
    layers = _layers(cols, rows, dev)
    for r, layer in enumerate(layers):
        masks, prev, js = layer.masks, layer.prev, layer.cols
        cand = dp[:, prev] + cost[:, r, :][:, js]  # (B, n_r, r + 1)
        best, arg = cand.min(dim=-1)
        dp[:, masks] = best
        chosen = js.unsqueeze(0).expand(b, -1, -1).gather(2, arg.unsqueeze(-1)).squeeze(-1)
        choice[:, masks] = chosen.to(torch.uint8)
    final = layers[-1].masks
    total, which = dp[:, final].min(dim=-1)
    mask = final[which]
    assign = torch.empty(b, rows, dtype=torch.long, device=dev)
    rows_idx = torch.arange(b, device=dev)
    for r in range(rows - 1, -1, -1):
        j = choice[rows_idx, mask].long()
        assign[:, r] = j
        mask = mask ^ (1 << j)
    return total, assign


def min_cost_assignment(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact minimum-cost assignment of every problem in ``cost (..., R, C)``.

    Returns ``(total (...), assignment (..., R) long)``: ``assignment[..., i]`` is the column
    given to row i, or -1 when R > C and row i is left unmatched; ``total`` is the sum of the
    matched costs. Sides up to :data:`MAX_SIZE`; float costs of any dtype and device.
    """
    _check(cost)
    lead, (rows, cols) = cost.shape[:-2], cost.shape[-2:]
    flat = cost.reshape(-1, rows, cols)
    if rows <= cols:
        total, assign = _solve_wide(flat)
    else:
        total, col_rows = _solve_wide(flat.transpose(1, 2))
        assign = torch.full((flat.shape[0], rows), -1, dtype=torch.long, device=cost.device)
        assign.scatter_(1, col_rows, torch.arange(cols, device=cost.device).expand_as(col_rows))
    return total.reshape(lead), assign.reshape(*lead, rows)


def matched_costs(cost: torch.Tensor, assignment: torch.Tensor) -> tuple[torch.Tensor,
                                                                          torch.Tensor]:
    """Per-row cost of an assignment: ``(cost (..., R) with 0 where unmatched, matched mask)``."""
    matched = assignment >= 0
    picked = cost.gather(-1, assignment.clamp(min=0).unsqueeze(-1)).squeeze(-1)
    return torch.where(matched, picked, torch.zeros_like(picked)), matched
