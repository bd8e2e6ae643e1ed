"""Grid search of the goal threshold δ on closed-loop stack4 (the paper's procedure, §4.4).

For every δ of ``--deltas`` runs ``fwm plan RUN --tasks stack4`` (:func:`planning.evaluate.
run_plan`) and records the success rate; writes ``--out`` (JSON, after every δ) and prints a
table. ``--write`` stores the best δ (highest success; ties: fewer actions per success, then
the smaller δ) in ``RUN/planning.json``, which ``fwm plan`` then uses by default.

    python benchmarks/plan_delta_sweep.py runs/cubes --deltas 0.05 0.1 0.175 0.3 0.5 \
        --episodes 40 --worlds 40 --device cuda --out delta.json --write
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dataset.fileio import atomic_write_text
from planning.evaluate import PLANNING_FILE, PlanConfig, default_config, run_plan


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", help="a finished training run (or 'oracle', without --write)")
    p.add_argument("--deltas", type=float, nargs="+", required=True)
    p.add_argument("--env", default="cubes", choices=("cubes", "shapes"))
    p.add_argument("--task", default="stack4")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--worlds", type=int, default=40)
    p.add_argument("--grid", type=int, default=100)
    p.add_argument("--members", type=int, nargs="*", default=None)
    p.add_argument("--failed-pick-radius", type=float,
                   default=default_config().failed_pick_radius,
                   help="as fwm plan's (m; 0: off, the paper's planner)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", required=True, help="JSON results")
    p.add_argument("--runs", default=None, help="plan directories (default: OUT's stem + _runs)")
    p.add_argument("--write", action="store_true", help=f"store the best δ in RUN/{PLANNING_FILE}")
    return p.parse_args()


def best(rows: list[dict]) -> dict:
    """Highest success; ties: fewer actions per success, then the smaller δ."""
    return min(rows, key=lambda r: (-(r["success"] or 0.0), r["actions_per_success"] or 1e9,
                                    r["delta"]))


def main() -> None:
    args = parse_args()
    if args.write and args.run == "oracle":
        raise SystemExit("--write needs a training run")
    out = Path(args.out)
    runs = Path(args.runs) if args.runs else out.with_name(out.stem + "_runs")
    rows: list[dict] = []
    for delta in args.deltas:
        d = runs / f"delta_{delta:g}"
        cfg = PlanConfig(model=args.run, env=args.env, tasks=(args.task,),
                         episodes=args.episodes, worlds=args.worlds, grid=args.grid,
                         members=tuple(args.members) if args.members else None, delta=delta,
                         failed_pick_radius=args.failed_pick_radius, device=args.device,
                         out=str(d), gifs=0, resume=(d / "config.json").is_file())
        t = run_plan(cfg)["tasks"][args.task]
        rows.append(dict(delta=delta, failed_pick_radius=args.failed_pick_radius,
                         success=t["success"], episodes=t["episodes"],
                         interval=t["interval"], actions_per_success=t["actions_per_success"],
                         reasons=t["reasons"]))
        atomic_write_text(out, json.dumps(dict(run=args.run, task=args.task, rows=rows),
                                          indent=2))
    chosen = best(rows)
    print(f"{'delta':>8} {'success':>8} {'n':>4} {'act/succ':>8}")
    for r in rows:
        aps = "–" if r["actions_per_success"] is None else f"{r['actions_per_success']:.1f}"
        mark = "  <- best" if r is chosen else ""
        print(f"{r['delta']:>8g} {100 * (r['success'] or 0):>7.0f}% {r['episodes']:>4} "
              f"{aps:>8}{mark}")
    atomic_write_text(out, json.dumps(dict(run=args.run, task=args.task, rows=rows,
                                           best=chosen["delta"]), indent=2))
    if args.write:
        path = Path(args.run) / PLANNING_FILE
        atomic_write_text(path, json.dumps(dict(delta=chosen["delta"], task=args.task,
                                                sweep=str(out)), indent=2))
        print(f"δ = {chosen['delta']:g} -> {path}")


if __name__ == "__main__":
    main()
