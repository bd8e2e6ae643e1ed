"""One-step heuristic search over a grid of pick/place actions, for all worlds at once.

Per decision (Section 3.3 of the paper): the current observation of every world is encoded
once per member; every candidate ``(x, y)`` of a ``G × G`` grid spanning the workspace gets the
primitive of its world's gripper state (pick when empty, place when holding); every member
predicts ẑ for every (world, candidate) pair; each member's heuristic is computed and the
ensemble value is their mean; the chosen action is the argmin per world (lowest grid index on
ties). The goal is encoded once per episode (:func:`encode_goal`).

Work goes in chunks of (world, candidate) pairs, all members at once, sized so that one chunk's
working memory stays under ``SearchConfig.memory_budget`` bytes; every chunk has the same shape
(the last is padded), which keeps compiled or cached kernels valid; every member's value of
every candidate (``M × W × n`` floats) is kept for the chosen actions' disagreement. A
candidate range lets a caller shard one decision's grid over workers; :func:`merge_decisions`
is the argmin reduction and gives exactly the unsharded choice.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from planning.heuristics import HEURISTICS, MATCH_COSTS, heuristic
from planning.models import PlanningModel
from sim.blocks import WORKSPACE_X, WORKSPACE_Y
from sim.config import ConfigError, check_choices, check_min, option


@dataclass
class SearchConfig:
    """How one decision is searched."""

    grid: int = option(100, help="grid points per workspace axis (G x G candidate actions)")
    heuristic: str = option("interchangeable", choices=HEURISTICS,
                            help="interchangeable (Alg. 1, Cubes), sequential (Alg. 2, Shapes) "
                                 "or l2 (Alg. 3, FWM-L2 baseline)")
    match_cost: str = option("l2", choices=MATCH_COSTS,
                             help="per-pair cost the object matching minimises (Alg. 1 and 3)")
    memory_budget: int = option(2**30, help="bytes of working memory per chunk of candidates")
    keep_grid: bool = option(False, help="return every candidate's heuristic (heat maps)")
    failed_pick_radius: float = option(0.0, help="pick candidates within this distance [m] of "
                                       "a world's failed picks (``exclude``) are not chosen "
                                       "(0: none are, the paper's planner)")

    def validate(self) -> None:
        check_choices(self)
        check_min("grid", self.grid, 2)
        check_min("memory_budget", self.memory_budget, 1)
        check_min("failed_pick_radius", self.failed_pick_radius, 0.0)


def default_config() -> SearchConfig:
    """The paper's search: 100 x 100 grid, Algorithm 1, 1 GiB chunks."""
    return SearchConfig()


@dataclass
class Goal:
    """A goal example encoded by every member, plus the goal sequence for Algorithm 2."""

    z: torch.Tensor
    """(M, W, G, D) goal latents."""
    order: torch.Tensor | None = None
    """(W, L) object slots in the demonstration's placement order (sequential heuristic)."""


@dataclass
class Decision:
    """The chosen action of every world and what the search knew about it."""

    action: torch.Tensor
    """(W, 3) x, y [m] and is_place (0/1)."""
    index: torch.Tensor
    """(W,) long flat grid index, ``ix * G + iy``."""
    value: torch.Tensor
    """(W,) ensemble heuristic (mean over members) of the chosen action."""
    member_values: torch.Tensor
    """(M, W) each member's heuristic of the chosen action."""
    grid_values: torch.Tensor | None = None
    """(W, n) ensemble heuristic of every searched candidate (``keep_grid``), else None."""

    @property
    def disagreement(self) -> torch.Tensor:
        """(W,) ensemble disagreement of the chosen action: std over members (population)."""
        return self.member_values.std(dim=0, correction=0)


def action_grid(grid: int, device: torch.device | str = "cpu",
                dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``(G*G, 2)`` candidate ``(x, y)`` [m]: G points per axis from edge to edge of the
    workspace; index ``ix * G + iy``."""
    xs = torch.linspace(*WORKSPACE_X, grid, device=device, dtype=torch.float64)
    ys = torch.linspace(*WORKSPACE_Y, grid, device=device, dtype=torch.float64)
    return torch.cartesian_prod(xs, ys).to(dtype)


def encode_goal(model: PlanningModel, goal_obs: Any, order: torch.Tensor | None = None) -> Goal:
    """Encode the goal example of every world once (per episode)."""
    z = model.encode(goal_obs)
    if order is not None:
        order = torch.as_tensor(order, dtype=torch.long, device=z.device)
    return Goal(z=z, order=order)


def pairs_per_chunk(model: PlanningModel, num_objects: int, goal_objects: int, latent_dim: int,
                    budget: int) -> int:
    """How many (world, candidate) pairs, times all members, fit ``budget`` bytes."""
    per_pair = model.bytes_per_prediction(num_objects) + 4 * (
        2 * num_objects * latent_dim  # gathered z and ẑ
        + 2 * num_objects * goal_objects * latent_dim  # heuristic's pairwise differences
        + 6 * (1 << goal_objects)  # matching dp table, choices, candidate sums
    )
    need = per_pair * model.members
    if need > budget:
        raise ConfigError(f"memory budget {budget} bytes cannot hold one candidate for "
                          f"{model.members} members ({need} bytes); raise the memory budget")
    return budget // need


def _score(model: PlanningModel, z: torch.Tensor, goal: Goal, cfg: SearchConfig,
           actions: torch.Tensor, world: torch.Tensor) -> torch.Tensor:
    """Each member's heuristic ``(M, B)`` of action ``actions[b]`` in world ``world[b]``."""
    z_pred = model.predict_next(z[:, world], actions)
    order = goal.order[world] if goal.order is not None else None
    return heuristic(cfg.heuristic, z_pred.float(), goal.z[:, world].float(),
                     model.in_hand(z_pred).float(), model.delta, order, cfg.match_cost)


def _candidate_actions(points: torch.Tensor, holding: torch.Tensor, world: torch.Tensor,
                       cand: torch.Tensor) -> torch.Tensor:
    """``(B, 3)`` actions: grid point ``cand[b]`` with world ``world[b]``'s primitive."""
    return torch.cat([points[cand], holding[world, None].to(points.dtype)], dim=-1)


def _excluded(points: torch.Tensor, exclude: torch.Tensor, radius: float) -> torch.Tensor:
    """``(W, n)`` bool: candidate ``points (n, 2)`` lies within ``radius`` of one of its world's
    ``exclude (W, E, 2)`` points (NaN rows exclude nothing)."""
    dist = torch.cdist(points[None].double(), exclude.double().to(points.device))
    return (dist < radius).any(-1)


@torch.no_grad()
def decide(model: PlanningModel, obs: Any, goal: Goal, holding: torch.Tensor,
           config: SearchConfig, candidates: tuple[int, int] | None = None,
           exclude: torch.Tensor | None = None) -> Decision:
    """Choose one action per world: argmin over the grid of the members' mean heuristic.

    ``holding (W,)`` bool says which worlds' grippers hold a block (place) and which are
    empty (pick). ``candidates = (start, stop)`` searches only that range of flat grid indices
    (a shard of the grid); ``Decision.index`` is always the global grid index. ``exclude
    (W, E, 2)`` points [m] (NaN rows: none) rule out the candidates within
    ``config.failed_pick_radius`` of them (their value is +inf; a world with every candidate
    excluded gets the lowest one).
    """
    config.validate()
    z = model.encode(obs)
    m, w, k, d = z.shape
    points = action_grid(config.grid, model.device)
    start, stop = candidates if candidates is not None else (0, len(points))
    if not 0 <= start < stop <= len(points):
        raise ConfigError(f"candidate range {start}..{stop} outside the {len(points)}-point grid")
    n = stop - start
    holding = torch.as_tensor(holding, dtype=torch.bool, device=model.device)
    total = w * n
    chunk = min(total, pairs_per_chunk(model, k, goal.z.shape[-2], d, config.memory_budget))
    values = torch.empty(m, total, device=model.device)
    for s in range(0, total, chunk):
        flat = torch.arange(s, s + chunk, device=model.device).clamp_(max=total - 1)
        world, cand = flat // n, flat % n + start
        h = _score(model, z, goal, config, _candidate_actions(points, holding, world, cand), world)
        values[:, s : s + chunk] = h[:, : min(chunk, total - s)]
    values = values.view(m, w, n)
    mean = values.mean(0)
    if exclude is not None and config.failed_pick_radius > 0:
        near = _excluded(points[start:stop], exclude, config.failed_pick_radius)
        mean = mean.masked_fill(near, float("inf"))
    value, best = mean.min(dim=1)  # first minimum: lowest index on ties
    worlds = torch.arange(w, device=model.device)
    return Decision(action=_candidate_actions(points, holding, worlds, best + start),
                    index=best + start, value=value, member_values=values[:, worlds, best],
                    grid_values=mean if config.keep_grid else None)


def merge_decisions(shards: Sequence[Decision]) -> Decision:
    """Argmin reduction of decisions over disjoint candidate ranges (ascending order of range):
    per world the lowest value, on ties the lowest grid index, as one unsharded search."""
    if not shards:
        raise ValueError("no decisions to merge")
    values = torch.stack([s.value for s in shards])  # (S, W)
    index = torch.stack([s.index for s in shards])
    low = values.min(dim=0, keepdim=True).values
    key = torch.where(values == low, index, torch.iinfo(index.dtype).max)
    pick = key.argmin(dim=0)  # lowest global index among the minimal shards
    w = torch.arange(values.shape[1], device=values.device)
    grids = [s.grid_values for s in shards]
    return Decision(
        action=torch.stack([s.action for s in shards])[pick, w],
        index=index[pick, w],
        value=values[pick, w],
        member_values=torch.stack([s.member_values for s in shards])[pick, :, w].T,
        grid_values=torch.cat(grids, dim=1) if all(g is not None for g in grids) else None,
    )
