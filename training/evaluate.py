"""``fwm evaluate RUN --data DIR...``: the paper's offline metrics of a trained run.

Every dataset is evaluated with every member of the run (models in eval mode; the position
decoder and in-hand classifier come from the run's heads phase, see :mod:`training.train`):

- a **transitions** dataset (episodes of a task split) gives the block-position RMSE in cm
  (:mod:`training.metrics` defines it): ``rmse_t0_cm`` decodes the encoded latent of every
  frame; ``rmse_traj_cm`` starts at the first frame of every episode, rolls the transition
  model forward with the episode's recorded actions and decodes every predicted latent
  (t = 1 … end, pooled); ``rmse_by_t_cm[t]`` breaks it down by step (``[0]`` is the t = 0
  number). Also the in-hand accuracy of j_ψ on encoded (t = 0) and predicted (t > 0) latents.
- a **ranking** dataset gives Hits@1 and MRR over its examples, per perturbation bound eps
  (``by_eps``) and per task, for every member and for the ensemble (the mean over members of
  the distance to the encoded goal).

``RUN/metrics.json`` (or ``out``) holds, per dataset, the per-member numbers and the sufficient
statistics behind them, and a ``summary`` per split (``train`` / ``zero_shot``) that pools all
datasets of that split; :mod:`training.report` turns several runs into the paper's Table 2.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from cluster.driver import check_device
from dataset.fileio import atomic_write_text
from dataset.format import Dataset, DatasetError, Frames, RankingSet, normalize_action, open_dataset
from sim.config import check_min, option, require
from training.checkpoint import load_ensemble
from training.ensemble import VectorizedEnsemble
from training.metrics import (
    candidate_ranks,
    encode,
    latent_distance,
    ranking_by_eps,
    ranking_scores,
    rollout,
    squared_position_error,
)

DISTANCE = ("squared Euclidean distance over all objects and latent dimensions; "
            "ensemble: mean over members of the distance")


@dataclass
class EvaluateConfig:
    """One ``fwm evaluate`` run."""

    run: str = option("", help="run directory written by fwm train")
    data: tuple[str, ...] = option((), help="transitions (RMSE) and ranking (Hits@1, MRR) "
                                   "dataset directories")
    device: str = option("cpu", help="cpu, cuda or cuda:N")
    out: str | None = option(None, help="metrics file (default RUN/metrics.json)")
    chunk: int = option(256, help="states (or episodes, or ranking examples) per forward pass")
    overwrite: bool = option(False, help="replace an existing metrics file")
    progress: bool = option(True, help="show a progress bar", cli=False)


def default_config(**overrides: Any) -> EvaluateConfig:
    """Evaluate on the CPU into ``RUN/metrics.json``."""
    return EvaluateConfig(**overrides)


def episode_table(frames: Frames) -> tuple[torch.Tensor, torch.Tensor]:
    """Frame indices of every episode, ``(E, L)`` padded with −1, and the lengths ``(E,)``."""
    starts = torch.nonzero(frames.step == 0).view(-1)
    ends = torch.nonzero(frames.done).view(-1)
    if len(starts) != len(ends) or not bool((ends >= starts).all()):
        raise DatasetError("episodes must run from step 0 to a done frame")
    lengths = ends - starts + 1
    offs = torch.arange(int(lengths.max()), device=starts.device)
    table = starts[:, None] + offs[None]
    return torch.where(offs[None] < lengths[:, None], table, -1), lengths


@torch.no_grad()
def position_metrics(ens: VectorizedEnsemble, frames: Frames, chunk: int = 256,
                     ) -> list[dict[str, Any]]:
    """Per-member block-position RMSE (t = 0 and along episodes) and in-hand accuracy."""
    m = ens.num_members
    dtype = next(ens.parameters()).dtype
    sse0 = torch.zeros(m, dtype=torch.float64)
    hits0 = torch.zeros(m, dtype=torch.float64)
    n0 = 0
    for s in range(0, len(frames), chunk):
        idx = torch.arange(s, min(s + chunk, len(frames)), device=frames.crops.device)
        z = encode(ens, frames.observations(idx).to(dtype), chunk)
        sq = squared_position_error(ens.decode_position(z), frames.positions[idx])
        sse0 += sq.double().sum((-2, -1)).cpu()
        hits0 += ((ens.in_hand_logits(z) > 0) == frames.in_hand[idx]).double().sum((-2, -1)).cpu()
        n0 += idx.numel() * frames.positions.shape[1]
    table, lengths = episode_table(frames)
    steps = table.shape[1]
    sse_t = torch.zeros(m, steps, dtype=torch.float64)
    n_t = torch.zeros(steps, dtype=torch.float64)
    hits_t = torch.zeros(m, dtype=torch.float64)
    for s in range(0, len(table), chunk):
        tab = table[s : s + chunk]
        valid = tab >= 0  # (E, L)
        safe = tab.clamp(min=0)
        actions = normalize_action(frames.action[safe[:, :-1]])  # (E, L-1, 3)
        actions = torch.where(valid[:, 1:, None], actions, float("nan")).to(dtype)
        z0 = encode(ens, frames.observations(tab[:, 0]).to(dtype), chunk)
        traj = rollout(ens, z0, actions)  # (M, E, L, K, D)
        sq = squared_position_error(ens.decode_position(traj), frames.positions[safe])  # M,E,L,K
        mask = valid[None, :, :, None].expand_as(sq)
        sse_t += torch.where(mask, sq, 0).double().sum((1, 3)).cpu()
        n_t += valid.double().sum(0).cpu() * sq.shape[-1]
        hit = (ens.in_hand_logits(traj) > 0) == frames.in_hand[safe]
        hits_t += (hit & mask)[:, :, 1:].double().sum((1, 2, 3)).cpu()
    n_traj = float(n_t[1:].sum())
    out = []
    for i in range(m):
        by_t = [100.0 * math.sqrt(float(sse0[i]) / n0)] + [
            100.0 * math.sqrt(float(sse_t[i, t] / n_t[t])) if n_t[t] else float("nan")
            for t in range(1, steps)]
        sse_traj = float(sse_t[i, 1:].sum())
        out.append({
            "rmse_t0_cm": by_t[0],
            "rmse_traj_cm": 100.0 * math.sqrt(sse_traj / n_traj) if n_traj else float("nan"),
            "rmse_by_t_cm": by_t,
            "in_hand_accuracy_t0": float(hits0[i]) / n0,
            "in_hand_accuracy_traj": float(hits_t[i]) / n_traj if n_traj else float("nan"),
            "stats": {"sse_t0_m2": float(sse0[i]), "n_t0": n0, "sse_traj_m2": sse_traj,
                      "n_traj": n_traj, "episodes": len(table),
                      "mean_episode_frames": float(lengths.double().mean())},
        })
    return out


@torch.no_grad()
def ranking_distances(ens: VectorizedEnsemble, ranking: RankingSet, chunk: int = 256,
                      ) -> torch.Tensor:
    """Distances ``(M, E, C)`` of every candidate's predicted final latent to the encoded goal."""
    dtype = next(ens.parameters()).dtype
    e, c, t, _ = ranking.actions.shape
    out = []
    for s in range(0, e, chunk):
        sl = slice(s, min(s + chunk, e))
        z0 = encode(ens, ranking.start_obs[sl].to(dtype), chunk)  # (M, n, K, D)
        zg = encode(ens, ranking.goal_obs[sl].to(dtype), chunk)
        n = z0.shape[1]
        z0c = z0.repeat_interleave(c, dim=1)  # (M, n·C, K, D)
        final = rollout(ens, z0c, ranking.actions[sl].reshape(n * c, t, 3).to(dtype),
                        final_only=True)
        out.append(latent_distance(final.unflatten(1, (n, c)), zg[:, :, None]))
    return torch.cat(out, dim=1)


def _ranking_block(ranks: torch.Tensor, ranking: RankingSet, tasks: list[str]) -> dict[str, Any]:
    task = ranking.task.cpu()
    return {**ranking_scores(ranks), "by_eps": ranking_by_eps(ranks, ranking.eps.cpu()),
            "by_task": {tasks[int(k)]: ranking_scores(ranks[task == k])
                        for k in torch.unique(task).tolist()}}


@torch.no_grad()
def ranking_metrics(ens: VectorizedEnsemble, ranking: RankingSet, tasks: list[str],
                    chunk: int = 256) -> dict[str, Any]:
    """Hits@1 / MRR of every member and of the ensemble (mean distance over members)."""
    dist = ranking_distances(ens, ranking, chunk).double().cpu()
    members = [_ranking_block(candidate_ranks(d), ranking, tasks) for d in dist]
    ensemble = _ranking_block(candidate_ranks(dist.mean(0)), ranking, tasks)
    return {"members": members, "ensemble": ensemble,
            "candidates": int(ranking.actions.shape[1]), "steps": int(ranking.actions.shape[2])}


def evaluate_dataset(ens: VectorizedEnsemble, ds: Dataset, device: str | torch.device,
                     chunk: int = 256) -> dict[str, Any]:
    """The metrics of one dataset (see the module docstring)."""
    head = {"path": str(ds.path), "kind": ds.kind, "env": ds.env, "split": ds.split,
            "tasks": ds.tasks, "counts": ds.manifest["counts"]}
    if ds.kind == "transitions":
        return {**head, "members": position_metrics(ens, ds.load_frames(device), chunk)}
    return {**head, **ranking_metrics(ens, ds.load_ranking(device), ds.tasks, chunk)}


def summarize(datasets: list[dict[str, Any]], members: int) -> dict[str, Any]:
    """Pool the datasets of each split: per-member RMSE, Hits@1, MRR, Hits@1 by eps."""
    out: dict[str, Any] = {}
    for split in sorted({d["split"] for d in datasets}):
        rows = [d for d in datasets if d["split"] == split]
        pos = [d for d in rows if d["kind"] == "transitions"]
        rank = [d for d in rows if d["kind"] == "ranking"]
        s: dict[str, Any] = {}
        if pos:
            for key, sse, n in (("rmse_t0_cm", "sse_t0_m2", "n_t0"),
                                ("rmse_traj_cm", "sse_traj_m2", "n_traj")):
                vals = []
                for i in range(members):
                    tot = sum(d["members"][i]["stats"][n] for d in pos)
                    err = sum(d["members"][i]["stats"][sse] for d in pos)
                    vals.append(100.0 * math.sqrt(err / tot) if tot else float("nan"))
                s[key] = vals
        if rank:
            for who in ("members", "ensemble"):
                blocks = ([[d["members"][i] for d in rank] for i in range(members)]
                          if who == "members" else [[d["ensemble"] for d in rank]])
                pooled = [_pool_ranking(b) for b in blocks]
                pre = "" if who == "members" else "ensemble_"
                s[f"{pre}hits_at_1"] = [p["hits_at_1"] for p in pooled]
                s[f"{pre}mrr"] = [p["mrr"] for p in pooled]
                s[f"{pre}hits_at_1_by_eps"] = _by_eps_lists(pooled)
        out[split] = s
    return out


def _pool_ranking(blocks: list[dict[str, Any]]) -> dict[str, Any]:
    """Example-weighted pooling of ranking blocks (overall and per eps)."""
    n = sum(b["n"] for b in blocks)
    by_eps: dict[float, list[float]] = {}
    for b in blocks:
        for e in b["by_eps"]:
            acc = by_eps.setdefault(e["eps"], [0.0, 0.0])
            acc[0] += e["hits_at_1"] * e["n"]
            acc[1] += e["n"]
    return {"hits_at_1": sum(b["hits_at_1"] * b["n"] for b in blocks) / n if n else float("nan"),
            "mrr": sum(b["mrr"] * b["n"] for b in blocks) / n if n else float("nan"),
            "by_eps": {k: v[0] / v[1] for k, v in sorted(by_eps.items()) if v[1]}}


def _by_eps_lists(pooled: list[dict[str, Any]]) -> dict[str, list[float]]:
    keys = sorted({k for p in pooled for k in p["by_eps"]})
    return {f"{k:g}": [p["by_eps"].get(k, float("nan")) for p in pooled] for k in keys}


def evaluate_run(cfg: EvaluateConfig) -> dict[str, Any]:
    """Evaluate ``cfg.run`` on every dataset of ``cfg.data``; write and return the metrics."""
    require(bool(cfg.data), "evaluation needs at least one dataset")
    check_min("chunk", cfg.chunk, 1)
    check_device(cfg.device)
    out = Path(cfg.out) if cfg.out else Path(cfg.run) / "metrics.json"
    datasets = [open_dataset(p, verify=True) for p in cfg.data]
    ens, run_cfg = load_ensemble(cfg.run, device=cfg.device)
    require(not out.exists() or cfg.overwrite,
            f"{str(out)!r} exists; pass --overwrite or choose another --out")
    model_cfg = ens.config
    for ds in datasets:
        if not model_cfg.factored and ds.nobj != model_cfg.num_objects:
            raise DatasetError(f"{ds.path}: {ds.nobj} objects, but the run's No Factorization "
                               f"model is built for {model_cfg.num_objects}")
    start = time.perf_counter()
    results = []
    for ds in tqdm(datasets, desc="evaluate", unit="dataset", disable=not cfg.progress):
        results.append(evaluate_dataset(ens, ds, cfg.device, cfg.chunk))
    metrics = {
        "run": str(Path(cfg.run).resolve()), "label": run_cfg["label"],
        "ablation": run_cfg["train"]["ablation"], "env": run_cfg["dataset"]["env"],
        "latent_dim": model_cfg.latent_dim, "members": ens.num_members,
        "member_seeds": ens.seeds, "distance": DISTANCE, "config": asdict(cfg),
        "wall_s": time.perf_counter() - start, "datasets": results,
        "summary": summarize(results, ens.num_members),
    }
    atomic_write_text(out, json.dumps(metrics, indent=2))
    return metrics
