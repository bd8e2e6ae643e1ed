"""Planning throughput: one decision over a G x G action grid with M members and K objects.

For every K of ``--objects`` and M of ``--members`` (a random-initialised default
:class:`training.ensemble.VectorizedEnsemble`, no checkpoint needed, or the first M members of
a finished training run ``--run``; one world) this times, median of ``--repeats`` after one
warm-up:

- **predict_next**: today's ``VectorizedEnsemble.predict_next`` for all G² candidates (model
  only, its own chunking; the issue's starting point);
- **decide <precision>**: a full :func:`planning.search.decide` (encode, all candidates for all
  members in chunks, Algorithm 1 with exact matching, argmin), per precision of
  ``--precisions`` (:data:`planning.models.PRECISIONS`), plus ``--compile`` variants; each
  reports how often its argmin agrees with fp32, and the fp32 regret of its choice
  (:func:`regret`), over ``--agree-worlds`` worlds (random
  observations, or frames of the dataset ``--data``: observation and goal two random frames;
  K is then the dataset's);
- **loop**: the straightforward baseline in the same run: M one-member models, one decide each,
  the mean of their grids and its argmin.

Also exact matching (:func:`planning.matching.min_cost_assignment`) per problem for 6 x 6 and
8 x 8 against scipy's ``linear_sum_assignment`` (CPU, one problem at a time), and on CUDA the
memory high-water mark of a decision per 1k (candidate x member) pairs of one chunk.
``--profile FILE`` appends the torch profiler's table of the last variant's decision.
δ is set huge so every matched pair adds its distance: continuous values, no artificial ties.

    python benchmarks/plan_throughput.py --device cpu --members 1 2 --grid 20 --out r.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from dataset.format import normalize_action, open_dataset
from planning.matching import min_cost_assignment
from planning.models import PRECISIONS, EnsembleModel, select_members
from planning.search import SearchConfig, action_grid, decide, encode_goal, pairs_per_chunk
from training.checkpoint import load_ensemble
from training.ensemble import VectorizedEnsemble
from training.model import default_config

DELTA = 1e9


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], object], device: torch.device, repeats: int) -> tuple[float, object]:
    """Median wall time [ms] of ``fn`` over ``repeats`` calls after one warm-up, and a result."""
    out = fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        out = fn()
        _sync(device)
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times), out


def _inputs(k: int, worlds: int, device: torch.device, seed: int):
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(worlds, k, 14, 18, 18, generator=g).to(device)
    goal = torch.rand(worlds, k, 14, 18, 18, generator=g).to(device)
    return obs, goal


def _ensemble(args: argparse.Namespace, m: int, device: torch.device) -> VectorizedEnsemble:
    """M members: a random-initialised default ensemble, or the first M of ``--run``."""
    if not args.run:
        return VectorizedEnsemble(default_config(), seeds=list(range(m))).to(device).eval()
    ens, _ = load_ensemble(args.run, device=str(device), require_done=True)
    return select_members(ens, m).eval()


def _agree_inputs(args: argparse.Namespace, k: int, device: torch.device, seed: int):
    """Observations and goals of the agreement worlds: random, or dataset frames."""
    if not args.data:
        return _inputs(k, args.agree_worlds, device, seed)
    frames = open_dataset(args.data, verify=False).load_frames(device)
    idx = torch.randint(frames.crops.shape[0], (2, args.agree_worlds),
                        generator=torch.Generator().manual_seed(seed))
    return frames.observations(idx[0].to(device)), frames.observations(idx[1].to(device))


def _decide_fn(model: EnsembleModel, obs, goal_obs, cfg: SearchConfig):
    goal = encode_goal(model, goal_obs)
    holding = torch.zeros(obs.shape[0], dtype=torch.bool, device=obs.device)
    return lambda: decide(model, obs, goal, holding, cfg)


def _loop_fn(singles: list[EnsembleModel], obs, goal_obs, cfg: SearchConfig):
    """Per-member decisions; the ensemble value is the mean of their grids."""
    keep = SearchConfig(grid=cfg.grid, heuristic=cfg.heuristic,
                        memory_budget=cfg.memory_budget, keep_grid=True)
    fns = [_decide_fn(m, obs, goal_obs, keep) for m in singles]
    return lambda: torch.stack([f().grid_values for f in fns]).mean(0).argmin(-1)


def _peak_per_1k(device: torch.device, fn: Callable[[], object], pairs: int) -> float | None:
    """Peak allocated bytes of ``fn`` above the resident baseline, per 1k pairs x members."""
    if device.type != "cuda":
        return None
    _sync(device)
    base = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    _sync(device)
    return (torch.cuda.max_memory_allocated(device) - base) / (pairs / 1000)


def regret(values: torch.Tensor, choice: torch.Tensor) -> float:
    """Mean over worlds of the fp32 heuristic of ``choice`` above the fp32 minimum, as a share
    of each world's range of values over the grid (0: as good as fp32's own choice; ties
    between equally good candidates cost nothing)."""
    lo, hi = values.min(1).values, values.max(1).values
    chosen = values.gather(1, choice[:, None])[:, 0]
    return float(((chosen - lo) / (hi - lo).clamp_min(1e-12)).mean())


def profile(fn: Callable[[], object], device: torch.device, path: Path, title: str) -> None:
    """Append to ``path`` the torch profiler's table of three calls of ``fn`` (after a
    warm-up), ops and kernels sorted by device time: where a decision's time goes."""
    fn()
    _sync(device)
    acts = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        acts.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=acts) as prof:
        for _ in range(3):
            fn()
        _sync(device)
    key = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    with open(path, "a") as f:
        f.write(f"{title} (3 calls)\n{prof.key_averages().table(sort_by=key, row_limit=25)}\n")


def bench_decisions(args, device: torch.device, k: int, m: int) -> dict:
    ens = _ensemble(args, m, device)
    cfg = SearchConfig(grid=args.grid, memory_budget=args.memory_budget)
    obs, goal_obs = _inputs(k, 1, device, seed=k)
    agree_obs, agree_goal = _agree_inputs(args, k, device, seed=100 + k)
    n = args.grid**2
    row = {"objects": k, "members": m, "candidates": n}
    z = ens.encode(obs[None].expand(m, *obs.shape))[:, 0]
    acts = normalize_action(torch.cat([action_grid(args.grid, device),
                                       torch.zeros(n, 1, device=device)], 1))
    row["predict_next_ms"], _ = timed(lambda: ens.predict_next(z, acts), device, args.repeats)
    variants = [(p, False) for p in args.precisions] + [(p, True) for p in args.compile]
    keep = SearchConfig(grid=cfg.grid, heuristic=cfg.heuristic,
                        memory_budget=cfg.memory_budget, keep_grid=True)
    ref = None
    for precision, comp in variants:
        name = precision + ("+compile" if comp else "")
        model = EnsembleModel(ens, DELTA, precision=precision, compile=comp)
        fn = _decide_fn(model, obs, goal_obs, cfg)
        row[f"decide_{name}_ms"], _ = timed(fn, device, args.repeats)
        if args.profile and (precision, comp) == variants[-1]:
            profile(fn, device, args.profile, f"K={k} M={m} decide {name}")
        got = _decide_fn(model, agree_obs, agree_goal, keep)()
        ref = got if ref is None else ref
        row[f"agree_{name}"] = float((got.index == ref.index).float().mean())
        row[f"regret_{name}"] = regret(ref.grid_values, got.index)
        if precision == "fp32" and not comp:
            chunk = min(n, pairs_per_chunk(model, k, k, ens.config.latent_dim, cfg.memory_budget))
            row["chunk_pairs"] = chunk
            row["peak_bytes_per_1k"] = _peak_per_1k(
                device, _decide_fn(model, obs, goal_obs, cfg), chunk * m)
    singles = [EnsembleModel(ens, DELTA, members=[i]) for i in range(m)]
    row["loop_ms"], _ = timed(_loop_fn(singles, obs, goal_obs, cfg), device, args.repeats)
    return row


def bench_matching(args, device: torch.device, k: int) -> dict:
    g = torch.Generator().manual_seed(k)
    cost = torch.rand(args.matching_problems, k, k, generator=g).to(device)
    ms, _ = timed(lambda: min_cost_assignment(cost), device, args.repeats)
    small = cost[: args.scipy_problems].double().cpu().numpy()
    t0 = time.perf_counter()
    for p in small:
        linear_sum_assignment(p)
    scipy_us = 1e6 * (time.perf_counter() - t0) / len(small)
    return {"size": k, "problems": args.matching_problems, "torch_ms": ms,
            "torch_us_per_problem": 1e3 * ms / args.matching_problems,
            "scipy_us_per_problem": scipy_us}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--members", type=int, nargs="+", default=[1, 5, 20])
    p.add_argument("--objects", type=int, nargs="+", default=[6, 8])
    p.add_argument("--grid", type=int, default=100)
    p.add_argument("--precisions", nargs="+", default=list(PRECISIONS), choices=PRECISIONS)
    p.add_argument("--compile", nargs="*", default=[], choices=PRECISIONS,
                   help="precisions to time again with torch.compile")
    p.add_argument("--memory-budget", type=int, default=None,
                   help="bytes per chunk (default 16 GiB on cuda, 1 GiB on cpu)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--agree-worlds", type=int, default=8)
    p.add_argument("--matching-problems", type=int, default=200_000)
    p.add_argument("--scipy-problems", type=int, default=2000)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--run", default=None, help="a finished training run (default: random model)")
    p.add_argument("--data", default=None, help="dataset whose frames the agreement worlds use")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("--profile", type=Path, default=None,
                   help="append a torch profiler table of the last variant's decision here")
    args = p.parse_args(argv)
    if args.memory_budget is None:
        args.memory_budget = 2**34 if args.device == "cuda" else 2**30
    if args.data:
        args.objects = [open_dataset(args.data, verify=False).nobj]
    if "fp32" not in args.precisions:
        args.precisions = ["fp32", *args.precisions]  # the reference for argmin agreement
    return args


def print_table(rows: list[dict], matching: list[dict]) -> None:
    keys = [k for k in rows[0] if k.endswith("_ms")]
    print(f"{'K':>2} {'M':>3} " + " ".join(f"{k[:-3]:>22}" for k in keys))
    for r in rows:
        print(f"{r['objects']:>2} {r['members']:>3} " + " ".join(f"{r[k]:>22.1f}" for k in keys))
    agree = [k for k in rows[0] if k.startswith("agree_")]
    print("argmin agreement with fp32: " + ", ".join(
        f"{k[6:]} {np.mean([r[k] for r in rows]):.2f}" for k in agree))
    regrets = [k for k in rows[0] if k.startswith("regret_")]
    print("regret (fp32 value of the choice above fp32's best, share of the grid's range): "
          + ", ".join(f"{k[7:]} {np.mean([r[k] for r in rows]):.4f}" for k in regrets))
    for r in rows:
        if r.get("peak_bytes_per_1k") is not None:
            print(f"K={r['objects']} M={r['members']}: peak {r['peak_bytes_per_1k'] / 2**20:.1f} "
                  f"MiB per 1k candidate x member (chunk {r['chunk_pairs']} candidates)")
    for mt in matching:
        print(f"matching {mt['size']}x{mt['size']}: {mt['problems']} problems "
              f"{mt['torch_ms']:.1f} ms ({mt['torch_us_per_problem']:.3f} us/problem), "
              f"scipy {mt['scipy_us_per_problem']:.1f} us/problem")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("plan_throughput: error: --device cuda but CUDA is not available", file=sys.stderr)
        return 2
    torch.manual_seed(0)
    torch._dynamo.config.cache_size_limit = 64  # one graph per (K, M, chunk shape) compiled
    rows: list[dict] = []
    for k in args.objects:
        for m in args.members:
            rows.append(bench_decisions(args, device, k, m))
            print(json.dumps(rows[-1]), flush=True)
            write_results(args, device, rows, [])  # partial results survive a killed run
    matching = [bench_matching(args, device, k) for k in (6, 8)]
    print_table(rows, matching)
    write_results(args, device, rows, matching)
    return 0


def write_results(args: argparse.Namespace, device: torch.device, rows: list[dict],
                  matching: list[dict]) -> None:
    """Write the rows measured so far to ``--out`` (when given) as JSON."""
    if not args.out:
        return
    info = {"device": torch.cuda.get_device_name(device) if device.type == "cuda"
            else platform.processor() or platform.machine(),
            "torch": torch.__version__, "threads": torch.get_num_threads(),
            "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}}
    args.out.write_text(json.dumps({"info": info, "decisions": rows, "matching": matching},
                                   indent=2))


if __name__ == "__main__":
    sys.exit(main())
