"""The numbers of a ``fwm plan`` run (``summary.json``) from its episode records.

Per task: planned episodes (worlds whose expert twin failed are ``no_goal`` and not counted),
successes, the success rate with its Wilson 95 % score interval, mean actions per success, the
failure reasons, the mean ensemble disagreement, the mean number of repeated actions per
episode (a chosen (x, y) equal to the step before's: the planner trying again what it just
did) and the episodes that ended with a block outside the workspace (its centre beyond the
action grid, where a block more than about 2 cm past the edge cannot be picked again).
Over tasks (all, and per split): the mean of the task success rates, with the Wilson
interval of the pooled episodes (equal to the mean's rate when every task has as many planned
episodes). Decision latency: median and 90th percentile over decisions (every decision
plans all active worlds of a shard at once).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import asdict
from itertools import pairwise
from typing import Any

import numpy as np
import torch

from planning.closed_loop import REASONS
from sim.observation import workspace_flags

Z95 = 1.959964
"""Two-sided 95 % normal quantile."""


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ((0, 1) for n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def repeated_actions(chosen: list[list[float]]) -> int:
    """How many of an episode's chosen actions equal the action just before them."""
    return sum(a == b for a, b in pairwise(chosen))


def blocks_outside(episode: dict) -> int:
    """How many blocks of an episode ended outside the workspace (the centre beyond its x, y
    range or below the table top: :func:`sim.observation.workspace_flags` without margin), not
    counting a block in the hand (``final_held``)."""
    if not episode.get("final_positions"):
        return 0
    inside = workspace_flags(torch.tensor(episode["final_positions"]), margin=0.0)
    held = torch.tensor(episode.get("final_held", [False] * len(inside)))
    return int((~inside & ~held).sum())


def task_summary(split: str, episodes: list[dict]) -> dict:
    """Success, interval, actions per success and reasons of one task's episodes."""
    planned = [e for e in episodes if e["reason"] != "no_goal"]
    wins = [e for e in planned if e["success"]]
    reasons = Counter(e["reason"] for e in episodes)
    disagreement = [d for e in planned for d in e.get("disagreement", [])]
    return dict(split=split, episodes=len(planned), successes=len(wins),
                success=len(wins) / len(planned) if planned else None,
                interval=wilson(len(wins), len(planned)),
                actions_per_success=float(np.mean([e["actions"] for e in wins])) if wins
                else None,
                reasons={r: reasons.get(r, 0) for r in REASONS},
                mean_disagreement=float(np.mean(disagreement)) if disagreement else None,
                mean_repeated_actions=float(np.mean([repeated_actions(e.get("chosen", []))
                                                     for e in planned])) if planned else None,
                episodes_with_blocks_outside=sum(
                    blocks_outside(e) > 0 for e in planned))


def pooled(tasks: dict[str, dict]) -> dict:
    """Mean success over tasks (with planned episodes) and the pooled Wilson interval."""
    rated = [t for t in tasks.values() if t["success"] is not None]
    n, k = sum(t["episodes"] for t in rated), sum(t["successes"] for t in rated)
    return dict(tasks=len(rated), mean=float(np.mean([t["success"] for t in rated]))
                if rated else None, interval=wilson(k, n), episodes=n, successes=k)


def summarize(cfg: Any, tasks: list, records: list[dict], delta: float,
              interrupted: bool) -> dict:
    """``summary.json`` of the finished shards ``records``."""
    episodes = [e for r in records for e in r["episodes"]]
    per_task = {t.name: task_summary(t.split, [e for e in episodes if e["task"] == t.name])
                for t in tasks}
    latencies = np.array([x for r in records for x in r["latencies"]]) * 1000.0
    splits = {s: pooled({k: v for k, v in per_task.items() if v["split"] == s})
              for s in sorted({t.split for t in tasks})}
    return dict(
        env=cfg.env, model=cfg.model, heuristic=cfg.heuristic,
        members=None if cfg.members is None else list(cfg.members), delta=delta,
        grid=cfg.grid, max_actions=cfg.max_actions, episodes=len(episodes),
        shards=len(records), tasks=per_task, mean=pooled(per_task), splits=splits,
        decision_latency_ms=dict(
            decisions=len(latencies),
            median=float(np.median(latencies)) if len(latencies) else None,
            p90=float(np.percentile(latencies, 90)) if len(latencies) else None),
        interrupted=interrupted, config=asdict(cfg),
    )


__all__ = ["Z95", "pooled", "repeated_actions", "summarize", "task_summary", "wilson"]
