"""``fwm data info|show``: inspect datasets (the work is in :mod:`dataset.inspect`)."""

from __future__ import annotations

import argparse
import json

from fwm.cli import Parser
from fwm.options import add_config_arguments, config_from_args


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register the ``data`` group."""
    from dataset.inspect import ShowConfig

    data = sub.add_parser("data", help="datasets: inspect and visualise")
    data_sub = data.add_subparsers(dest="command", required=True, parser_class=Parser)
    info = data_sub.add_parser("info", help="print counts, tasks and size of a dataset")
    info.add_argument("dir", help="dataset directory (holds manifest.json)")
    info.add_argument("--no-verify", action="store_true",
                      help="skip the sha256 check of every shard (sizes are still checked)")
    info.add_argument("--json", action="store_true", help="print one JSON object instead")
    info.set_defaults(func=info_command)
    show = data_sub.add_parser("show", help="draw a few transitions as PNG pictures")
    show.add_argument("dir", help="dataset directory (holds manifest.json)")
    add_config_arguments(show, ShowConfig, required=("out",))
    show.set_defaults(func=show_command)


def info_command(args: argparse.Namespace) -> int:
    """Run ``fwm data info``."""
    from dataset.format import open_dataset
    from dataset.inspect import dataset_info, format_info

    info = dataset_info(open_dataset(args.dir, verify=not args.no_verify))
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0


def show_command(args: argparse.Namespace) -> int:
    """Run ``fwm data show``."""
    from dataset.inspect import ShowConfig, show

    cfg = config_from_args(ShowConfig, args)
    ds, written = show(cfg)
    print(f"wrote {len(written)} pictures of {ds.kind} to {cfg.out}")
    return 0
