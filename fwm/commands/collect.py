"""``fwm collect``: training datasets, evaluation trajectories and action-ranking sets."""

from __future__ import annotations

import argparse
import os
import sys

from fwm.cli import UsageError, check_device
from sim.experts import POLICIES
from sim.tasks import ENVS, SPLITS


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``collect``."""
    p = sub.add_parser("collect", help="collect a dataset of transitions or ranking examples",
                       description="Collect shards of whole episodes (or action-ranking "
                       "examples) in parallel worlds, on one process or on Ray workers.")
    p.add_argument("--env", default="cubes", help=f"one of {', '.join(ENVS)}")
    p.add_argument("--split", default="train", help=f"one of {', '.join(SPLITS)}")
    p.add_argument("--tasks", default="", help="comma-separated tasks of the split "
                   "(default: all)")
    p.add_argument("--policy", default="data", help=f"one of {', '.join(POLICIES)}; optimal "
                   "keeps only goal-reaching episodes (evaluation sets)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--transitions", type=int, help="dataset size in transitions")
    size.add_argument("--episodes", type=int, help="dataset size in whole episodes")
    size.add_argument("--examples", type=int, help="ranking examples (with --ranking)")
    shard = p.add_mutually_exclusive_group()
    for unit in ("transitions", "episodes", "examples"):
        shard.add_argument(f"--shard-{unit}", type=int, dest=f"shard_{unit}",
                           help=f"{unit} per shard (default: automatic)")
    p.add_argument("--worlds", type=int, default=16, help="worlds per worker, in lockstep")
    p.add_argument("--workers", type=int, default=1, help="parallel workers (>1: Ray)")
    p.add_argument("--gpu-per-worker", type=float, help="GPU fraction per Ray worker")
    p.add_argument("--threads", type=int, help="policy threads per worker (default: its CPUs)")
    p.add_argument("--address", help="Ray cluster to join (default: RAY_ADDRESS, else an "
                   "embedded Ray when --workers > 1)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--colors", default="single", help="single or distinct block colours")
    p.add_argument("--preview-frames", type=int, default=4,
                   help="full camera images kept per transitions shard")
    p.add_argument("--ranking", action="store_true",
                   help="write the paper's action-ranking set (kind 'ranking')")
    p.add_argument("--eps", type=float, nargs="+", default=[0.01, 0.02, 0.04, 0.08],
                   help="ranking: perturbation bounds in metres")
    p.add_argument("--candidates", type=int, default=11,
                   help="ranking: sequences per example, the correct one included")
    p.add_argument("--ranking-steps", type=int, default=4, help="ranking: actions per sequence")
    p.add_argument("--max-resample", type=int, default=20,
                   help="ranking: re-draws of a perturbation that still reaches the goal")
    p.add_argument("--out", required=True, help="dataset directory")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="make only the missing shards")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.set_defaults(func=collect)


def collect(args: argparse.Namespace) -> int:
    """Run ``fwm collect``."""
    from dataset.collect import CollectConfig, CollectError, run_collection

    check_device(args.device)
    unit = "examples" if args.ranking else ("episodes" if args.episodes is not None
                                            else "transitions")
    shard = {u: getattr(args, f"shard_{u}") for u in ("transitions", "episodes", "examples")}
    wrong = [u for u, v in shard.items() if v is not None and u != unit]
    if wrong:
        raise UsageError(f"--shard-{wrong[0]} does not match a dataset sized in {unit}")
    if args.ranking and (args.transitions is not None or args.episodes is not None):
        raise UsageError("--ranking sets are sized in --examples")
    if args.examples is not None and not args.ranking:
        raise UsageError("--examples sizes --ranking sets; use --transitions or --episodes")
    cfg = CollectConfig(
        env=args.env, split=args.split, policy="optimal" if args.ranking else args.policy,
        kind="ranking" if args.ranking else "transitions", transitions=args.transitions,
        episodes=args.episodes, examples=args.examples, shard_size=shard[unit],
        tasks=tuple(t for t in args.tasks.split(",") if t), worlds=args.worlds,
        seed=args.seed, device=args.device, workers=args.workers, address=args.address,
        gpu_per_worker=args.gpu_per_worker, threads=args.threads, colors=args.colors,
        preview_frames=args.preview_frames, eps=tuple(args.eps), candidates=args.candidates,
        ranking_steps=args.ranking_steps, max_resample=args.max_resample, out=args.out,
        resume=args.resume, overwrite=args.overwrite)
    try:
        summary = run_collection(cfg, progress=sys.stderr.isatty() or "FWM_PROGRESS" in os.environ)
    except CollectError as err:
        raise UsageError(str(err)) from None
    finally:
        from cluster.runtime import shutdown_ray

        shutdown_ray()
    c = summary["counts"]
    made = f"{c['examples']} examples" if args.ranking else f"{c['transitions']} transitions"
    shards = summary["shards"]
    print(f"{cfg.env}/{cfg.split} {cfg.kind}: {made} ({c['episodes']} episodes) in "
          f"{shards['done']}/{shards['total']} shards, {summary['unstable_episodes']} unstable "
          f"episodes dropped, {summary['rate_per_s']:.2f} {summary['unit']}/s, "
          f"{summary['bytes'] / 1e6:.1f} MB -> {cfg.out}")
    return 130 if summary["interrupted"] else 0
