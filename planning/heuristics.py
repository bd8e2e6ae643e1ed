"""The paper's planning heuristics (Algorithms 1–3), batched over any leading dims.

Every function takes predicted latents ``z_pred (..., K, D)`` (the transition's ẑ for one
candidate action, per member), goal latents ``goal (..., G, D)`` broadcastable against them,
and returns the heuristic distance ``(...)``: lower is closer to the goal. ``in_hand`` is the
in-hand classifier's probability ``(..., K)`` for the predicted objects; ``j_ψ(ẑ_k) = 1``
means probability > :data:`IN_HAND_THRESHOLD`. Distances are squared L2 in latent space.

- :func:`interchangeable` (Algorithm 1, Cubes): match predicted to goal objects (exact
  minimum-cost assignment on the squared distances; unmatched objects are discarded), then per
  matched pair add d if d < δ, else 1 if the object is in hand, else 2.
- :func:`sequential` (Algorithm 2, Shapes): no matching; object k is compared with goal object
  k, in the demonstration's placement order, with the flag rule: an in-hand object costs 1
  while every earlier object of the sequence is within δ of its goal (flag still set), 3 after
  that ("wrong object picked"); an object that is neither close nor in hand costs 2; both
  clear the flag.
- :func:`l2` (Algorithm 3, FWM-L²): match as in Algorithm 1 and sum the matched d.
"""

from __future__ import annotations

import torch

from planning.matching import matched_costs, min_cost_assignment

IN_HAND_THRESHOLD = 0.5
"""``j_ψ(ẑ) = 1`` when the in-hand probability exceeds this."""

HEURISTICS = ("interchangeable", "sequential", "l2")
"""Names accepted by :func:`heuristic`."""

MATCH_COSTS = ("sq_l2", "l2", "step")
"""What the matching of Algorithms 1 and 3 minimises per pair: squared L2 (d itself), L2
(√d), or Algorithm 1's own per-pair term (d if d < δ, else 1 in hand, else 2). The paper does
not say; squared L2 lets one far object pull objects already on their goals away (the oracle
then never builds stack4: tests/planning/test_search.py), L2 and ``step`` do not, so the
planner's default (:class:`planning.search.SearchConfig`) is L2. The functions here default to
squared L2, the cost the heuristic's d is measured in."""


def pairwise_sq_dist(z_pred: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``(..., K, D)``, ``(..., G, D)`` → squared L2 distances ``(..., K, G)`` (exact, no
    ‖a‖² + ‖b‖² − 2ab cancellation)."""
    return (z_pred.unsqueeze(-2) - goal.unsqueeze(-3)).square().sum(-1)


def _step_costs(d: torch.Tensor, in_hand: torch.Tensor, delta: float) -> torch.Tensor:
    """Algorithm 1's per-object term: d if d < δ, elif in hand 1, else 2."""
    held = in_hand > IN_HAND_THRESHOLD
    far = torch.where(held, torch.ones_like(d), torch.full_like(d, 2.0))
    return torch.where(d < delta, d, far)


def _matched(z_pred: torch.Tensor, goal: torch.Tensor, match_cost: str = "sq_l2",
             in_hand: torch.Tensor | None = None, delta: float = 0.0,
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per predicted object: d to its matched goal object (0 if unmatched) and matched mask."""
    d = pairwise_sq_dist(z_pred, goal)
    if match_cost == "sq_l2":
        cost = d
    elif match_cost == "l2":
        cost = d.sqrt()
    elif match_cost == "step" and in_hand is not None:
        cost = _step_costs(d, in_hand.unsqueeze(-1).expand_as(d), delta)
    else:
        raise ValueError(f"unknown match cost {match_cost!r}; choose one of "
                         f"{', '.join(MATCH_COSTS)}")
    _, assign = min_cost_assignment(cost)
    return matched_costs(d, assign)


def interchangeable(z_pred: torch.Tensor, goal: torch.Tensor, in_hand: torch.Tensor,
                    delta: float, match_cost: str = "sq_l2") -> torch.Tensor:
    """Algorithm 1 (pick-and-place heuristic for interchangeable objects)."""
    d, matched = _matched(z_pred, goal, match_cost, in_hand, delta)
    terms = _step_costs(d, in_hand, delta)
    return torch.where(matched, terms, torch.zeros_like(terms)).sum(-1)


def sequential(z_pred: torch.Tensor, goal: torch.Tensor, in_hand: torch.Tensor, delta: float,
               order: torch.Tensor) -> torch.Tensor:
    """Algorithm 2 (pick-and-place heuristic for sequential tasks).

    ``order (..., L)`` lists object slots in the goal sequence (the demonstration's placement
    order); object k of ``z_pred`` corresponds to goal object k (same slot, ``G == K``).
    """
    if goal.shape[-2] != z_pred.shape[-2]:
        raise ValueError(f"sequential heuristic needs as many goal objects as predicted ones, "
                         f"got {goal.shape[-2]} and {z_pred.shape[-2]}")
    d = (z_pred - goal).square().sum(-1)  # (..., K): object k against goal object k
    lead = torch.broadcast_shapes(d.shape[:-1], in_hand.shape[:-1], order.shape[:-1])
    idx = order.expand(*lead, order.shape[-1])
    d = d.expand(*lead, d.shape[-1]).gather(-1, idx)
    held = (in_hand > IN_HAND_THRESHOLD).expand(*lead, in_hand.shape[-1]).gather(-1, idx)
    h = torch.zeros(lead, dtype=d.dtype, device=d.device)
    flag = torch.ones(lead, dtype=torch.bool, device=d.device)
    for k in range(order.shape[-1]):
        close, hand = d[..., k] < delta, held[..., k]
        in_hand_cost = torch.where(flag, 1.0, 3.0).to(d.dtype)
        h = h + torch.where(close, d[..., k], torch.where(hand, in_hand_cost, 2.0))
        flag = flag & close
    return h


def l2(z_pred: torch.Tensor, goal: torch.Tensor, match_cost: str = "sq_l2") -> torch.Tensor:
    """Algorithm 3 (FWM-L² baseline): sum of matched squared distances."""
    if match_cost == "step":
        raise ValueError("the L2 heuristic matches on sq_l2 or l2 (it has no step terms)")
    d, _ = _matched(z_pred, goal, match_cost)
    return d.sum(-1)


def heuristic(name: str, z_pred: torch.Tensor, goal: torch.Tensor, in_hand: torch.Tensor,
              delta: float, order: torch.Tensor | None = None,
              match_cost: str = "sq_l2") -> torch.Tensor:
    """Dispatch to the heuristic called ``name`` (one of :data:`HEURISTICS`)."""
    if name == "interchangeable":
        return interchangeable(z_pred, goal, in_hand, delta, match_cost)
    if name == "sequential":
        if order is None:
            raise ValueError("the sequential heuristic needs the goal sequence (order)")
        return sequential(z_pred, goal, in_hand, delta, order)
    if name == "l2":
        return l2(z_pred, goal, "l2" if match_cost == "step" else match_cost)
    raise ValueError(f"unknown heuristic {name!r}; choose one of {', '.join(HEURISTICS)}")
