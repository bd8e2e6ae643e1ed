"""``fwm plan``: closed-loop zero-shot planning; ``fwm plan-report``: Tables 3 and 1.

``fwm plan RUN|oracle --env cubes --tasks train zero_shot --episodes N --worlds W --out DIR``
plans with a finished training run (or the analytic oracle) and writes ``summary.json``,
``episodes.jsonl`` and pictures (:mod:`planning.evaluate`); ``--resume`` continues DIR
(finished shards are kept). ``fwm plan-report DIR... --out REPORT`` tabulates plan runs next
to the paper's numbers (:mod:`planning.report`). Options come from the config dataclasses;
the library validates them (``sim.config.ConfigError``: one line, exit 2).
"""

from __future__ import annotations

import argparse
import os
import sys

from fwm.options import add_config_arguments, add_positional, config_from_args


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``plan`` and ``plan-report``."""
    from planning.evaluate import PlanConfig
    from planning.report import PlanReportConfig

    pl = sub.add_parser("plan", help="closed-loop planning with a trained ensemble or the oracle")
    add_positional(pl, PlanConfig, "model")
    add_config_arguments(pl, PlanConfig, skip=("model",))
    pl.set_defaults(func=plan_command)

    rp = sub.add_parser("plan-report", help="Table 3 and Table 1 (markdown) of plan runs")
    add_positional(rp, PlanReportConfig, "plans", nargs="+")
    add_config_arguments(rp, PlanReportConfig, skip=("plans",), required=("out",))
    rp.set_defaults(func=report_command)


def plan_command(args: argparse.Namespace) -> int:
    """Run ``fwm plan``."""
    from planning.evaluate import PlanConfig, run_plan

    cfg = config_from_args(PlanConfig, args,
                           progress=sys.stderr.isatty() or "FWM_PROGRESS" in os.environ)
    summary = run_plan(cfg)
    for name, t in summary["tasks"].items():
        rate = "n/a" if t["success"] is None else f"{t['success']:.0%}"
        print(f"{name}: success {rate} ({t['successes']}/{t['episodes']}, "
              f"{t['reasons']['no_goal']} without goal, "
              f"{t['episodes_with_blocks_outside']} ending with a block outside the workspace)")
    mean, lat = summary["mean"], summary["decision_latency_ms"]
    if mean["mean"] is not None:
        lo, hi = mean["interval"]
        print(f"mean over {mean['tasks']} task(s): {mean['mean']:.1%} [{lo:.1%}, {hi:.1%}]"
              + (f", decision {lat['median']:.1f} ms median" if lat["median"] else "")
              + (" (interrupted)" if summary["interrupted"] else "") + f" -> {cfg.out}")
    return 130 if summary["interrupted"] else 0


def report_command(args: argparse.Namespace) -> int:
    """Run ``fwm plan-report``."""
    from planning.report import PlanReportConfig, report

    cfg = config_from_args(PlanReportConfig, args)
    paths = report(cfg)
    print(" ".join(str(p) for p in paths))
    return 0
