"""``fwm train``, ``fwm evaluate`` and ``fwm report``: train ensembles, measure them, tabulate.

``fwm train --data DIR --ensemble N --workers K --out RUN`` trains N members in K Ray worker
groups (:mod:`training.train`); ``--resume`` continues RUN (options left out are taken from
its ``config.json``). ``fwm evaluate RUN --data DIR...`` writes ``RUN/metrics.json``
(:mod:`training.evaluate`); ``fwm report RUN... --out DIR`` renders Table 2 and the
Hits@1-vs-eps figure (:mod:`training.report`).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from fwm.cli import UsageError, check_device, check_out_dir, check_positive


def _progress() -> bool:
    return sys.stderr.isatty() or "FWM_PROGRESS" in os.environ


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``train``, ``evaluate`` and ``report``."""
    from training.train import ABLATIONS

    tr = sub.add_parser("train", help="train an ensemble of FWMs on a transitions dataset")
    tr.add_argument("--data", help="transitions dataset directory (fwm collect)")
    tr.add_argument("--out", required=True, help="run directory (empty or new, or --resume)")
    tr.add_argument("--ensemble", type=int, help="members to train (default 1)")
    tr.add_argument("--workers", type=int,
                    help="Ray workers, each training a group of members vectorised (default 1)")
    tr.add_argument("--epochs", type=int, help="training epochs (default 200)")
    tr.add_argument("--batch-size", type=int, help="transitions per member and step (default 256)")
    tr.add_argument("--lr", type=float, help="Adam learning rate (default 5e-5)")
    tr.add_argument("--seed", type=int, help="run seed; member m gets seed*10000+m (default 0)")
    tr.add_argument("--device", help="cpu or cuda (default cpu)")
    tr.add_argument("--address", help="Ray cluster address (default: RAY_ADDRESS or embedded)")
    tr.add_argument("--ablation", help=f"one of {', '.join(ABLATIONS)} (default fwm)")
    tr.add_argument("--latent-dim", type=int, help="latent size per object (default 32)")
    tr.add_argument("--hidden-dim", type=int, help="MLP/GNN hidden size (default 512)")
    tr.add_argument("--heads-epochs", type=int,
                    help="epochs of the position decoder / in-hand classifier (default 5)")
    tr.add_argument("--val-fraction", type=float,
                    help="fraction of episodes held out for evaluation (default 0.05)")
    tr.add_argument("--log-every", type=int, help="steps between TensorBoard scalars (50)")
    tr.add_argument("--dtype", help="float32 (default) or float64 (for exact comparisons)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out")
    tr.add_argument("--overwrite", action="store_true", help="replace a run in --out")
    tr.set_defaults(func=train_command)

    ev = sub.add_parser("evaluate", help="offline metrics of a trained run (metrics.json)")
    ev.add_argument("run", help="run directory written by fwm train")
    ev.add_argument("--data", nargs="+", required=True,
                    help="transitions (RMSE) and ranking (Hits@1, MRR) dataset directories")
    ev.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ev.add_argument("--out", help="metrics file (default RUN/metrics.json)")
    ev.add_argument("--chunk", type=int, default=256, help="states per forward pass")
    ev.add_argument("--overwrite", action="store_true", help="replace an existing metrics file")
    ev.set_defaults(func=evaluate_command)

    rp = sub.add_parser("report", help="Table 2 (markdown) and Hits@1-vs-eps PNG of runs")
    rp.add_argument("runs", nargs="+", help="evaluated run directories (or metrics.json files)")
    rp.add_argument("--out", required=True, help="output directory (empty or new)")
    rp.add_argument("--overwrite", action="store_true", help="allow a non-empty --out")
    rp.set_defaults(func=report_command)


def _train_config(args: argparse.Namespace):
    """The :class:`training.train.TrainConfig` of the parsed arguments (new run or resume)."""
    from training.train import ABLATIONS, TrainConfig, resume_config

    given = dict(data=args.data, ensemble=args.ensemble, workers=args.workers,
                 epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                 device=args.device, address=args.address, ablation=args.ablation,
                 heads_epochs=args.heads_epochs, val_fraction=args.val_fraction,
                 log_every=args.log_every, dtype=args.dtype)
    model = {k: v for k, v in (("latent_dim", args.latent_dim), ("hidden_dim", args.hidden_dim))
             if v is not None}
    if args.resume and args.overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    if args.ablation is not None and args.ablation not in ABLATIONS:
        raise UsageError(f"unknown ablation {args.ablation!r}; choose one of "
                         f"{', '.join(ABLATIONS)}")
    for name in ("ensemble", "workers", "epochs", "batch_size", "log_every", "latent_dim",
                 "hidden_dim"):
        value = getattr(args, name)
        if value is not None:
            check_positive(f"--{name.replace('_', '-')}", value)
    if args.heads_epochs is not None:
        check_positive("--heads-epochs", args.heads_epochs, 0)
    if args.dtype is not None and args.dtype not in ("float32", "float64"):
        raise UsageError(f"--dtype must be float32 or float64, got {args.dtype!r}")
    if args.lr is not None and not args.lr > 0:
        raise UsageError(f"--lr must be > 0, got {args.lr}")
    if args.val_fraction is not None and not 0 <= args.val_fraction < 1:
        raise UsageError(f"--val-fraction must be in [0, 1), got {args.val_fraction}")
    if args.device is not None:
        check_device(args.device)
    common = dict(progress=_progress())
    if args.resume:
        try:
            return resume_config(args.out, model=model or None, **given, **common)
        except ValueError as err:
            raise UsageError(str(err)) from None
    check_out_dir(args.out, args.overwrite)
    if args.data is None:
        raise UsageError("--data is required (unless --resume)")
    return TrainConfig(out=args.out, model=model, overwrite=args.overwrite, **common,
                       **{k: v for k, v in given.items() if v is not None})


def train_command(args: argparse.Namespace) -> int:
    """Run ``fwm train``."""
    from dataset.format import DatasetError
    from training.checkpoint import CheckpointError
    from training.train import train

    cfg = _train_config(args)
    try:
        summary = train(cfg)
    except (ValueError, DatasetError, CheckpointError) as err:
        raise UsageError(str(err)) from None
    rate = summary["member_samples_per_s"]
    print(f"{summary['label']}: {cfg.ensemble} member(s), latent {summary['latent_dim']} per "
          f"object, {len(summary['groups'])} group(s), {cfg.epochs} epochs"
          + (f", {rate:,.0f} member-samples/s" if rate else "")
          + f", {summary['wall_s']:.1f} s" + (" (interrupted)" if summary["interrupted"] else "")
          + f" -> {cfg.out}")
    return 130 if summary["interrupted"] else 0


def evaluate_command(args: argparse.Namespace) -> int:
    """Run ``fwm evaluate``."""
    from dataset.format import DatasetError
    from training.checkpoint import CheckpointError
    from training.evaluate import EvaluateConfig, evaluate_run

    check_device(args.device)
    check_positive("--chunk", args.chunk)
    if not (Path(args.run) / "config.json").is_file():
        raise UsageError(f"{args.run!r} is not a training run (no config.json)")
    cfg = EvaluateConfig(run=args.run, data=list(args.data), device=args.device, out=args.out,
                         chunk=args.chunk, overwrite=args.overwrite, progress=_progress())
    try:
        metrics = evaluate_run(cfg)
    except (ValueError, DatasetError, CheckpointError, FileExistsError) as err:
        raise UsageError(str(err)) from None
    for split, s in metrics["summary"].items():
        parts = []
        for key, name, scale in (("rmse_t0_cm", "RMSE t=0", 1), ("rmse_traj_cm", "RMSE t>0", 1),
                                 ("hits_at_1", "Hits@1", 100), ("mrr", "MRR", 100)):
            if key in s:
                vals = [v for v in s[key] if v == v]
                if vals:
                    unit = " cm" if scale == 1 else " %"
                    parts.append(f"{name} {scale * sum(vals) / len(vals):.2f}{unit}")
        print(f"{split}: " + ", ".join(parts) + f" (mean of {metrics['members']} members)")
    print(f"-> {cfg.out or Path(args.run) / 'metrics.json'}")
    return 0


def report_command(args: argparse.Namespace) -> int:
    """Run ``fwm report``."""
    from training.report import report

    out = check_out_dir(args.out, args.overwrite)
    try:
        agg = report(args.runs, out)
    except (FileNotFoundError, KeyError, ValueError) as err:
        raise UsageError(str(err)) from None
    rows = sum(len(v) for v in agg.values())
    print(f"{rows} configuration(s) in {len(agg)} environment(s) -> {out / 'table.md'}, "
          f"{out / 'hits_at_1_vs_eps.png'}")
    return 0
