"""``fwm collect``: training datasets, evaluation trajectories and action-ranking sets.

Every option but the few below comes from :class:`dataset.jobs.CollectConfig`. CLI-only
conveniences: ``--ranking`` (kind ``ranking``, optimal expert), ``--shard-transitions`` /
``--shard-episodes`` / ``--shard-examples`` (the shard size, in the dataset's unit),
``--tasks a,b`` (commas as well as spaces) and ``--resume`` / ``--overwrite`` (exclusive).
"""

from __future__ import annotations

import argparse
import os
import sys

from fwm.cli import UsageError, check_device
from fwm.options import add_config_arguments, config_from_args

UNITS = ("transitions", "episodes", "examples")


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``collect``."""
    from dataclasses import fields

    from dataset.jobs import CollectConfig

    p = sub.add_parser("collect", help="collect a dataset of transitions or ranking examples",
                       description="Collect shards of whole episodes (or action-ranking "
                       "examples) in parallel worlds, on one process or on Ray workers.")
    add_config_arguments(p, CollectConfig)
    p.add_argument("--ranking", action="store_true",
                   help="write the paper's action-ranking set (kind 'ranking')")
    shard = p.add_mutually_exclusive_group()
    for unit in UNITS:
        shard.add_argument(f"--shard-{unit}", type=int, dest=f"shard_{unit}",
                           help=f"{unit} per shard (default: automatic)")
    helps = {f.name: f.metadata["help"] for f in fields(CollectConfig)}
    mode = p.add_mutually_exclusive_group()
    for name in ("resume", "overwrite"):
        mode.add_argument(f"--{name}", action="store_true", help=helps[name])
    p.set_defaults(func=collect)


def _config(args: argparse.Namespace):
    """The :class:`dataset.jobs.CollectConfig` of the parsed arguments."""
    from dataset.jobs import CollectConfig

    unit = "examples" if args.ranking else ("episodes" if args.episodes is not None
                                            else "transitions")
    shard = {u: getattr(args, f"shard_{u}") for u in UNITS}
    wrong = [u for u, v in shard.items() if v is not None and u != unit]
    if wrong:
        raise UsageError(f"--shard-{wrong[0]} does not match a dataset sized in {unit}")
    tasks = tuple(t for arg in args.tasks for t in arg.split(",") if t)
    fixed = dict(tasks=tasks, shard_size=shard[unit], resume=args.resume,
                 overwrite=args.overwrite)
    if args.ranking:
        fixed.update(kind="ranking", policy="optimal")
    return config_from_args(CollectConfig, args, **fixed)


def collect(args: argparse.Namespace) -> int:
    """Run ``fwm collect``."""
    from dataset.collect import run_collection

    cfg = _config(args)
    check_device(cfg.device)
    try:
        summary = run_collection(cfg, progress=sys.stderr.isatty() or "FWM_PROGRESS" in os.environ)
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
