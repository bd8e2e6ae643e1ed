"""``fwm sim rollout``: roll an expert or data policy out and write its summary and pictures."""

from __future__ import annotations

import argparse
import os
import sys

from fwm.cli import Parser, UsageError, check_device, check_out_dir, check_positive
from sim.experts import POLICIES
from sim.tasks import ENVS


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register the ``sim`` group."""
    sim = sub.add_parser("sim", help="simulation: rollouts of experts and policies")
    sim_sub = sim.add_subparsers(dest="command", required=True, parser_class=Parser)
    ro = sim_sub.add_parser("rollout", help="roll a policy out and write summary.json + PNGs")
    ro.add_argument("--env", default="cubes", help=f"one of {', '.join(ENVS)}")
    ro.add_argument("--task", default="stack4", help="task name of the env (see README)")
    ro.add_argument("--policy", default="optimal", help=f"one of {', '.join(POLICIES)}")
    ro.add_argument("--episodes", type=int, default=4)
    ro.add_argument("--worlds", type=int, default=4, help="worlds simulated in lockstep")
    ro.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ro.add_argument("--seed", type=int, default=0)
    ro.add_argument("--out", required=True, help="output directory (must be empty or new)")
    ro.add_argument("--save-states", action="store_true",
                    help="also write model.xml and each episode's qpos (steps x nq) as .npz")
    ro.add_argument("--images", type=int, default=4, help="episodes whose final views are saved")
    ro.add_argument("--colors", default="single", help="single or distinct block colours")
    ro.add_argument("--overwrite", action="store_true", help="allow a non-empty --out")
    ro.set_defaults(func=rollout)


def rollout(args: argparse.Namespace) -> int:
    """Run ``fwm sim rollout``."""
    from dataset.rollout import RolloutConfig, run_rollout
    from sim.tasks import get_task

    if args.env not in ENVS:
        raise UsageError(f"unknown env {args.env!r}; choose one of {', '.join(ENVS)}")
    try:
        get_task(args.env, args.task)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if args.policy not in POLICIES:
        raise UsageError(f"unknown policy {args.policy!r}; choose one of "
                         f"{', '.join(POLICIES)}")
    check_positive("--episodes", args.episodes)
    check_positive("--worlds", args.worlds)
    check_positive("--images", args.images, 0)
    if args.colors not in ("single", "distinct"):
        raise UsageError(f"unknown colors {args.colors!r}; choose single or distinct")
    out = check_out_dir(args.out, args.overwrite)
    check_device(args.device)
    cfg = RolloutConfig(env=args.env, task=args.task, policy=args.policy,
                        episodes=args.episodes, worlds=args.worlds, device=args.device,
                        seed=args.seed, out=str(out), save_states=args.save_states,
                        images=args.images, colors=args.colors)
    summary = run_rollout(cfg, progress=sys.stderr.isatty() or "FWM_PROGRESS" in os.environ)
    print(f"{summary['env']}/{summary['task']} {summary['policy']}: success "
          f"{summary['success_rate']:.1%} over {summary['episodes']} episodes, "
          f"{summary['mean_actions']:.1f} actions/episode, "
          f"{summary['physics_steps_per_primitive']} physics steps/primitive, "
          f"{summary['unstable_worlds']} unstable, {summary['wall_time_s']:.1f} s -> {out}")
    return 130 if summary["interrupted"] else 0
