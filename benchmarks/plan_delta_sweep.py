"""Grid search of the goal threshold δ on closed-loop stack4 (the paper's procedure, §4.4).

For every δ of ``--deltas`` plans ``--episodes`` episodes of ``--task`` with RUN
(:func:`planning.delta.search_delta`, the pipeline's ``delta`` step; finished δ are resumed
from ``--runs``) and records the success rate; writes ``--out`` (JSON, after every δ) and prints
a table. ``--write`` stores the best δ (highest success; ties: fewer actions per success, then
the smaller δ) in ``RUN/planning.json``, which ``fwm plan`` then uses by default.

    python benchmarks/plan_delta_sweep.py runs/cubes --deltas 0.02 0.05 0.1 0.175 \
        --episodes 40 --device cuda --out delta.json --write
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dataset.fileio import atomic_write_text
from planning.delta import DeltaConfig, search_delta
from planning.evaluate import PLANNING_FILE, PlanConfig, default_config


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", help="a finished training run (or 'oracle', without --write)")
    p.add_argument("--deltas", type=float, nargs="+", required=True)
    p.add_argument("--env", default="cubes", choices=("cubes", "shapes"))
    p.add_argument("--task", default=DeltaConfig.task)
    p.add_argument("--episodes", type=int, default=DeltaConfig.episodes,
                   help="episodes per δ (as many worlds)")
    p.add_argument("--grid", type=int, default=default_config().grid)
    p.add_argument("--members", type=int, nargs="*", default=None)
    p.add_argument("--failed-pick-radius", type=float,
                   default=default_config().failed_pick_radius,
                   help="as fwm plan's (m; 0: off, the paper's planner)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", required=True, help="JSON results")
    p.add_argument("--runs", default=None, help="plan directories (default: OUT's stem + _runs)")
    p.add_argument("--write", action="store_true", help=f"store the best δ in RUN/{PLANNING_FILE}")
    return p.parse_args()


def main() -> None:
    args = parse_args()
    out = Path(args.out)
    runs = Path(args.runs) if args.runs else out.with_name(out.stem + "_runs")
    plan = PlanConfig(model=args.run, env=args.env, grid=args.grid,
                      members=tuple(args.members) if args.members else None,
                      failed_pick_radius=args.failed_pick_radius, device=args.device)
    search = DeltaConfig(deltas=tuple(args.deltas), task=args.task, episodes=args.episodes,
                         out=str(runs))
    summary = search_delta(plan, search, write=args.write, resume=True)
    rows = summary["rows"]
    atomic_write_text(out, json.dumps(dict(run=args.run, task=args.task, rows=rows,
                                           best=summary["best"]), indent=2))
    print(f"{'delta':>8} {'success':>8} {'n':>4} {'act/succ':>8}")
    for r in rows:
        aps = "–" if r["actions_per_success"] is None else f"{r['actions_per_success']:.1f}"
        mark = "  <- best" if r["delta"] == summary["best"] else ""
        print(f"{r['delta']:>8g} {100 * (r['success'] or 0):>7.0f}% {r['episodes']:>4} "
              f"{aps:>8}{mark}")
    if args.write and summary["best"] is not None:
        print(f"δ = {summary['best']:g} -> {Path(args.run) / PLANNING_FILE}")


if __name__ == "__main__":
    main()
