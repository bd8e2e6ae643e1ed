"""Per-step host cost of collection's "policy" stage against the number of worlds.

Collection's ``policy`` stage (``sim.runner.EpisodeRunner``: the policy's ``act`` and the goal
checks after every primitive) runs on the host, the policy for each policy group of at most
``--group`` worlds (default the runner's ``POLICY_CHUNK``, as in collection) on ``--threads``,
the checks for all worlds at once. This times its parts on real states, the frames of a
transitions dataset (``--data``; object positions and in-hand flags, upright orientations) tiled
to W worlds, median of ``--repeats`` after one warm-up:

- ``act``: the data policy of the dataset's environment (``sim.experts.make_policy``), its plans
  made in the warm-up call (a step in which no episode starts);
- ``replan``: the same after resetting every world, so that every world plans (the step after a
  reset; in collection ~1/5 of the worlds a step);
- ``goal``: ``sim.tasks.goal_reached`` for the first task of the split;
- ``zero_shot``: ``sim.tasks.zero_shot_reached``, the check that drops training episodes
  which build a zero-shot structure by chance.

Prints a table and writes JSON.

    python benchmarks/policy_throughput.py --data runs/tiny/data/train --worlds 1024 8192 \\
        --out r.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch
from plan_throughput import timed  # this folder's script, on sys.path when run

from dataset.format import open_dataset
from dataset.jobs import CollectConfig
from sim.experts import make_policy
from sim.runner import POLICY_CHUNK, policy_groups, thread_pool
from sim.tasks import default_kinds, goal_reached, tasks_for, zero_shot_reached


def states(data: str, worlds: int, seed: int) -> tuple[str, np.ndarray, np.ndarray]:
    """The dataset's environment and ``worlds`` of its frames (positions, in-hand flags)."""
    ds = open_dataset(data)
    arrays = [ds.read_shard(int(e["index"]), ("positions", "in_hand")) for e in ds.shards]
    pos = np.concatenate([a["positions"] for a in arrays]).astype(np.float64)
    held = np.concatenate([a["in_hand"] for a in arrays])
    idx = np.random.default_rng(seed).integers(0, len(pos), worlds)
    return ds.env, pos[idx], held[idx]


def measure(data: str, worlds: int, group: int, threads: int, repeats: int, seed: int) -> dict:
    """One row: the stage's parts at ``worlds`` worlds in groups of ``group``, the groups'
    policies on ``threads`` threads (the runner's pool) [ms per step]."""
    env, pos, held = states(data, worlds, seed)
    kinds = default_kinds(env)
    quat = np.zeros((*pos.shape[:2], 4))
    quat[..., 0] = 1.0
    task = tasks_for(env, "train")[0]
    groups = [g.worlds for g in policy_groups(np.zeros(worlds, dtype=np.int64), 1, group)]
    policies = [make_policy("data", task, kinds, len(g), np.random.default_rng([seed, i]))
                for i, g in enumerate(groups)]

    def act_group(i: int, replan: bool) -> None:
        if replan:
            policies[i].reset()
        policies[i].act(pos[groups[i]], quat[groups[i]], held[groups[i]])

    run = thread_pool(threads).map if threads > 1 else map  # as the runner: inline for one

    def act(replan: bool) -> None:
        list(run(lambda i: act_group(i, replan), range(len(groups))))

    cpu = torch.device("cpu")
    row = dict(env=env, worlds=worlds, group=group, groups=len(groups), threads=threads,
               act_ms=timed(lambda: act(False), cpu, repeats)[0],
               replan_ms=timed(lambda: act(True), cpu, repeats)[0],
               goal_ms=timed(lambda: goal_reached(task, kinds, pos, quat, held), cpu, repeats)[0],
               zero_shot_ms=timed(lambda: zero_shot_reached(env, kinds, pos, quat, held), cpu,
                                  repeats)[0])
    row["total_ms"] = row["act_ms"] + row["goal_ms"] + row["zero_shot_ms"]
    return row


def main() -> None:
    """Parse arguments, measure every world count, print the table, write the JSON."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a transitions dataset (its frames' states)")
    p.add_argument("--worlds", type=int, nargs="+", default=[1024, 8192])
    p.add_argument("--group", type=int, default=POLICY_CHUNK,
                   help="worlds per policy group (default: the runner's, as in collection)")
    p.add_argument("--threads", type=int, nargs="+", default=[CollectConfig.policy_threads],
                   help="policy threads (default: collection's); several: one row each")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="policy_throughput.json")
    args = p.parse_args()
    rows = [measure(args.data, w, args.group, t, args.repeats, args.seed)
            for w in args.worlds for t in args.threads]
    print("| env | worlds | groups | threads | act ms | replan ms | goal ms | zero-shot ms | "
          "total ms |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        cells = (r["env"], r["worlds"], r["groups"], r["threads"], *(
            f"{r[k]:.1f}" for k in ("act_ms", "replan_ms", "goal_ms", "zero_shot_ms", "total_ms")))
        print("| " + " | ".join(str(c) for c in cells) + " |")
    meta = dict(host=platform.node(), python=platform.python_version(),
                date=time.strftime("%Y-%m-%d"), args=vars(args))
    with open(args.out, "w") as f:
        json.dump(dict(meta=meta, rows=rows), f, indent=2)


if __name__ == "__main__":
    main()
