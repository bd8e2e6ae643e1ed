"""The ``fwm`` command line. Subcommands grow with the project: ``fwm sim rollout`` for now."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ENVS = ("cubes", "shapes")
POLICIES = ("optimal", "data", "random")


class UsageError(Exception):
    """Bad command-line input: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line instead of usage + message
        raise UsageError(message)


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="fwm", description=__doc__)
    sub = parser.add_subparsers(dest="group", required=True, parser_class=_Parser)
    sim = sub.add_parser("sim", help="simulation: rollouts of experts and policies")
    sim_sub = sim.add_subparsers(dest="command", required=True, parser_class=_Parser)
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
    return parser


def _check_device(device: str) -> None:
    if device == "cpu":
        return
    if not (device == "cuda" or (device.startswith("cuda:") and device[5:].isdigit())):
        raise UsageError(f"unknown device {device!r}; use cpu, cuda or cuda:N")
    import torch

    if not torch.cuda.is_available():
        raise UsageError(f"device {device!r} requested but no CUDA device is available")
    import warp as wp

    if not wp.is_cuda_available():
        raise UsageError(f"device {device!r} requested but no CUDA device is available")
    ordinal = int(device[5:]) if ":" in device else 0
    if ordinal >= wp.get_cuda_device_count():
        raise UsageError(f"device {device!r} does not exist ({wp.get_cuda_device_count()} GPUs)")


def _rollout(args: argparse.Namespace) -> int:
    from sim.experts import POLICIES as known_policies
    from sim.rollout import RolloutConfig, run_rollout
    from sim.tasks import get_task

    if args.env not in ENVS:
        raise UsageError(f"unknown env {args.env!r}; choose one of {', '.join(ENVS)}")
    try:
        get_task(args.env, args.task)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if args.policy not in known_policies:
        raise UsageError(f"unknown policy {args.policy!r}; choose one of "
                         f"{', '.join(known_policies)}")
    if args.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
    if args.worlds < 1:
        raise UsageError(f"--worlds must be >= 1, got {args.worlds}")
    if args.images < 0:
        raise UsageError(f"--images must be >= 0, got {args.images}")
    if args.colors not in ("single", "distinct"):
        raise UsageError(f"unknown colors {args.colors!r}; choose single or distinct")
    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not args.overwrite:
        raise UsageError(f"output {str(out)!r} exists and is not empty; pass --overwrite "
                         "or choose another --out")
    _check_device(args.device)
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


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fwm`` console script."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    try:
        args = _build_parser().parse_args(argv)
        if args.group == "sim" and args.command == "rollout":
            return _rollout(args)
        raise UsageError(f"unknown command {args.group} {args.command}")
    except UsageError as err:
        print(f"fwm: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
