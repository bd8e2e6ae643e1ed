"""How far the ranking sets' failing copies end from the correct sequence, per ε (ground truth).

Makes ranking examples exactly as ``fwm collect --ranking`` does (:mod:`dataset.ranking`:
optimal correct sequences, every action perturbed, copies that reach the goal drawn again),
replays the correct sequences and every kept copy once more
(:func:`dataset.ranking.simulate`), and measures each copy's final
block positions against the correct final state: the largest block displacement per copy and,
per example, that of its *nearest* copy (the hardest negative, which decides Hits@1). A model
whose predicted positions are off by more than the nearest copy's displacement cannot rank that
example reliably, so this bounds what Hits@1 at each ε asks of a model's RMSE.

    python benchmarks/ranking_gap.py --env cubes --split train --sequences 25 --out gap.json
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from dataclasses import asdict

import numpy as np

from dataset.collect import simulator
from dataset.jobs import CollectConfig, ShardJob, StageTimer, shard_runner
from dataset.ranking import correct_sequences, failing_copies, replay_env, simulate


def gap_rows(eps: tuple[float, ...], keys: list[tuple[int, int, int]], copies: np.ndarray,
             correct: np.ndarray) -> list[dict]:
    """Per ε: the copies' largest block displacement [cm] from the correct final state, and the
    nearest copy's per example."""
    rows = []
    for e, bound in enumerate(eps):
        idx = [i for i, k in enumerate(keys) if k[1] == e]
        seq = np.array([keys[i][0] for i in idx])
        disp = np.linalg.norm(copies[idx] - correct[seq], axis=-1).max(-1) * 100
        nearest = np.array([disp[seq == s].min() for s in np.unique(seq)])
        rows.append(dict(eps_cm=bound * 100, copies=len(idx), examples=len(nearest),
                         copy_median_cm=float(np.median(disp)),
                         copy_p10_cm=float(np.percentile(disp, 10)),
                         nearest_median_cm=float(np.median(nearest)),
                         nearest_p10_cm=float(np.percentile(nearest, 10)),
                         examples_nearest_below_1cm=float((nearest < 1).mean()),
                         examples_nearest_below_2cm=float((nearest < 2).mean())))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="cubes")
    p.add_argument("--split", default="train")
    p.add_argument("--sequences", type=int, default=25, help="correct sequences (one example "
                   "per sequence and ε)")
    p.add_argument("--worlds", type=int, default=16)
    p.add_argument("--device", default="cpu")
    p.add_argument("--backend", default="auto")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    cfg = CollectConfig(env=args.env, split=args.split, kind="ranking",
                        examples=args.sequences * 4, worlds=args.worlds, device=args.device,
                        backend=args.backend, seed=args.seed, out="unused")
    env, observer = simulator(cfg, args.device, args.threads)
    env.rng = np.random.default_rng(args.seed)
    runner = shard_runner(cfg, ShardJob(0, cfg.examples, asdict(cfg)), env, observer,
                          StageTimer(env.device if env.device.is_cuda else None), "optimal",
                          args.seed + 1, 1)
    stats: dict = defaultdict(int)
    start = time.perf_counter()
    seqs = correct_sequences(runner, args.sequences, stats)
    examples = [(s, e) for s in range(len(seqs)) for e in range(len(cfg.eps))]
    kept = failing_copies(cfg, runner, seqs, examples, np.random.default_rng(args.seed + 2),
                          stats)
    keys = sorted(kept)
    worlds = [(s, q.xy) for s, q in enumerate(seqs)] + [(k[0], kept[k]) for k in keys]
    goal, _, final = simulate(replay_env(env, len(worlds)), runner, seqs, worlds)
    rows = gap_rows(cfg.eps, keys, final[len(seqs):], final[:len(seqs)])
    print(f"{args.env}/{args.split}: {len(seqs)} correct sequences (replayed to the goal: "
          f"{goal[:len(seqs)].mean():.0%}), {len(keys)} failing copies (replayed to the goal: "
          f"{goal[len(seqs):].mean():.0%}), {time.perf_counter() - start:.0f} s")
    print("| ε cm | copies | copy displacement median / p10 cm | nearest copy median / p10 cm "
          "| examples with nearest < 1 cm / < 2 cm |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['eps_cm']:g} | {r['copies']} | {r['copy_median_cm']:.2f} / "
              f"{r['copy_p10_cm']:.2f} | {r['nearest_median_cm']:.2f} / {r['nearest_p10_cm']:.2f} "
              f"| {r['examples_nearest_below_1cm']:.0%} / {r['examples_nearest_below_2cm']:.0%} |")
    with open(args.out, "w") as f:
        json.dump(dict(args=vars(args), stats=dict(stats), rows=rows), f, indent=2)


if __name__ == "__main__":
    main()
