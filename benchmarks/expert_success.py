"""Optimal-expert success rate for every task (the ≥ 95 % bar of the simulation core).

Runs ``fwm sim rollout --policy optimal`` for each task of the chosen envs, prints a table and
writes JSON with per-task success, mean actions, unstable worlds and wall time.

    python benchmarks/expert_success.py --device cuda --episodes 100 --worlds 100 --out es.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import warp as wp

from dataset.rollout import RolloutConfig, run_rollout
from sim.tasks import tasks_for


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--env", nargs="+", default=["cubes", "shapes"])
    parser.add_argument("--tasks", nargs="*", default=None, help="subset of task names")
    parser.add_argument("--split", nargs="+", default=["train", "zero_shot"])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--worlds", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="expert_success.json")
    args = parser.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for env in args.env:
            for split in args.split:
                for task in tasks_for(env, split):
                    if args.tasks and task.name not in args.tasks:
                        continue
                    t0 = time.perf_counter()
                    s = run_rollout(RolloutConfig(
                        env=env, task=task.name, policy="optimal", episodes=args.episodes,
                        worlds=args.worlds, device=args.device, seed=args.seed,
                        out=f"{tmp}/{env}_{task.name}", images=0), progress=False)
                    row = dict(env=env, task=task.name, split=split, episodes=s["episodes"],
                               success_rate=s["success_rate"], mean_actions=s["mean_actions"],
                               max_actions=task.max_actions, unstable=s["unstable_worlds"],
                               constraint_usage=s["constraint_usage"],
                               wall_s=time.perf_counter() - t0)
                    rows.append(row)
                    print(f"{env:7s} {task.name:17s} {split:9s} success {row['success_rate']:6.1%}"
                          f" of {row['episodes']:4d}  actions {row['mean_actions']:5.2f}"
                          f"/{task.max_actions:2d}  unstable {row['unstable']:3d}"
                          f"  {row['wall_s']:7.1f} s", flush=True)
    with open(args.out, "w") as f:
        json.dump(dict(device=args.device, episodes=args.episodes, worlds=args.worlds,
                       rows=rows), f, indent=2)


if __name__ == "__main__":
    main()
