"""``fwm sim rollout``: roll an expert or data policy out and write its summary and pictures;
``fwm sim kernels``: compile the simulator's Warp kernels for a GPU ahead of time."""

from __future__ import annotations

import argparse
import os
import sys

from fwm.cli import Parser, check_device
from fwm.options import add_config_arguments, config_from_args


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register the ``sim`` group."""
    from dataset.rollout import RolloutConfig

    sim = sub.add_parser("sim", help="simulation: rollouts of experts and policies")
    sim_sub = sim.add_subparsers(dest="command", required=True, parser_class=Parser)
    ro = sim_sub.add_parser("rollout", help="roll a policy out and write summary.json + PNGs")
    add_config_arguments(ro, RolloutConfig)
    ro.set_defaults(func=rollout)
    from sim.kernels import KernelsConfig

    kn = sim_sub.add_parser("kernels", help="compile the simulator's Warp kernels for a CUDA "
                            "architecture into Warp's kernel cache (WARP_CACHE_PATH); no GPU "
                            "needed")
    add_config_arguments(kn, KernelsConfig)
    kn.set_defaults(func=kernels)


def rollout(args: argparse.Namespace) -> int:
    """Run ``fwm sim rollout``."""
    from dataset.rollout import RolloutConfig, run_rollout

    cfg = config_from_args(RolloutConfig, args)
    check_device(cfg.device)
    summary = run_rollout(cfg, progress=sys.stderr.isatty() or "FWM_PROGRESS" in os.environ)
    print(f"{summary['env']}/{summary['task']} {summary['policy']}: success "
          f"{summary['success_rate']:.1%} over {summary['episodes']} episodes, "
          f"{summary['mean_actions']:.1f} actions/episode, "
          f"{summary['physics_steps_per_primitive']} physics steps/primitive, "
          f"{summary['unstable_worlds']} unstable, {summary['wall_time_s']:.1f} s -> {cfg.out}")
    return 130 if summary["interrupted"] else 0


def kernels(args: argparse.Namespace) -> int:
    """Run ``fwm sim kernels``."""
    from sim.kernels import KernelsConfig, build_kernels

    cfg = config_from_args(KernelsConfig, args)
    summary = build_kernels(cfg, progress=sys.stderr.isatty() or "FWM_PROGRESS" in os.environ)
    print(f"{summary['compiled']} modules compiled for sm_{summary['arch']}, "
          f"{summary['cached']} already cached ({', '.join(summary['envs'])}; "
          f"{len(summary['skipped'])} without kernels skipped) in {summary['seconds']:.0f} s "
          f"-> {summary['cache_dir']}")
    return 0
