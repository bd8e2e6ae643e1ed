"""Training throughput: M members vectorised in one model vs the same M trained one by one.

For every M of ``--members`` this times ``--batches`` optimiser steps (after ``--warmup``
untimed ones) of

- **vectorised**: one :class:`training.ensemble.VectorizedEnsemble` of M members, one Adam,
  one step per batch for all members (what a ``fwm train`` worker does);
- **sequential**: the same M members (same seeds) as M ensembles of one, trained one after
  the other on the same device, each for the same number of steps, eager, in the first of
  ``--precisions`` (so ``speedup`` compares like with like: the vectorised eager step in that
  precision against it);

with the training step of :func:`training.train.train_step` and per-member batches built as in
training (:func:`training.train.member_batch` from ``--data``, or from a pool of random object
images when no dataset is given). Throughput is in member-samples per second (transitions
times members). Everything runs in this one process, on one device, one configuration after
the other. The table also extrapolates the wall time of the paper's workload, 20 members x
200 epochs x 200k transitions, from the largest M measured.

    python benchmarks/train_throughput.py --device cpu --members 1 5 20 --batches 3 --out r.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections.abc import Callable
from itertools import product
from pathlib import Path

import torch

from training.ensemble import VectorizedEnsemble, member_batch_indices
from training.model import default_config
from training.optim import make_optimizer
from training.precision import PRECISIONS
from training.train import loss_function, member_batch, train_step

PAPER_MEMBERS, PAPER_EPOCHS, PAPER_TRANSITIONS = 20, 200, 200_000


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def batch_source(args: argparse.Namespace, device: torch.device,
                 ) -> tuple[Callable[[torch.Tensor], object], int, int]:
    """``(get_batch(idx (M, B)) -> TransitionBatch, pool size, objects)``."""
    if args.data:
        from dataset.format import open_dataset

        frames = open_dataset(args.data, verify=False).load_frames(device)
        return (lambda idx: member_batch(frames, idx, torch.float32),
                frames.num_transitions, int(frames.crops.shape[1]))
    from dataset.format import TransitionBatch

    g = torch.Generator().manual_seed(0)
    pool, k = 2 * args.batch_size, args.objects
    obs = torch.rand(pool + 1, k, 14, 18, 18, generator=g).to(device)
    act = torch.rand(pool, 3, generator=g).to(device) * 2 - 1
    act[:, 2] = (act[:, 2] > 0).float()

    def get(idx: torch.Tensor) -> TransitionBatch:
        i = idx.to(device)
        zeros = torch.zeros(*i.shape, k, 3, device=device)
        held = torch.zeros(*i.shape, k, dtype=torch.bool, device=device)
        return TransitionBatch(obs=obs[i], action=act[i], next_obs=obs[i + 1], positions=zeros,
                               next_positions=zeros, in_hand=held, next_in_hand=held,
                               task=torch.zeros(i.shape, dtype=torch.long, device=device),
                               frame=i)

    return get, pool, k


def time_steps(ens: VectorizedEnsemble, get_batch: Callable, pool: int, batch_size: int,
               steps: int, warmup: int, device: torch.device, precision: str = "fp32",
               compile: bool = False, mode: str | None = None) -> float:
    """Seconds for ``steps`` training steps of ``ens`` (after ``warmup`` untimed steps, which
    also compile) in ``precision``, with the loss compiled if ``compile`` in torch.compile's
    ``mode`` (:func:`training.train.loss_function`)."""
    opt = make_optimizer(ens)
    loss_fn = loss_function(ens, compile, mode)
    seeds = ens.seeds
    idx = member_batch_indices(pool, batch_size, seeds, epoch=0)
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    elapsed = 0.0
    for i in range(warmup + steps):
        _sync(device)
        t0 = time.perf_counter()
        batch = get_batch(idx[:, i % idx.shape[1]])
        perm = torch.stack([torch.randperm(batch_size, generator=g) for g in gens]).to(device)
        train_step(ens, opt, batch, perm, precision, loss_fn)
        _sync(device)
        if i >= warmup:
            elapsed += time.perf_counter() - t0
    return elapsed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--members", type=int, nargs="+", default=[1, 5, 20])
    p.add_argument("--batches", type=int, default=5, help="timed steps per configuration")
    p.add_argument("--warmup", type=int, default=1, help="untimed steps first")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--objects", type=int, default=6, help="objects (without --data)")
    p.add_argument("--latent-dim", type=int, default=32)
    p.add_argument("--hidden-dim", type=int, default=512)
    p.add_argument("--data", help="transitions dataset to draw batches from (else random)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    p.add_argument("--precisions", nargs="+", default=["fp32"], choices=PRECISIONS,
                   help="vectorised step timed in each (sequential: the first, eager)")
    p.add_argument("--compile", action="store_true",
                   help="also time each precision with the loss compiled (PRECISION+compile)")
    p.add_argument("--compile-modes", nargs="+", default=["default"],
                   help="torch.compile modes of the compiled rows, e.g. default reduce-overhead "
                        "(CUDA graphs; rows PRECISION+compile:MODE)")
    p.add_argument("--out", help="JSON results file")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    get_batch, pool, k = batch_source(args, device)
    if pool < args.batch_size:
        p.error(f"--data holds {pool} transitions, fewer than one batch of {args.batch_size}")
    cfg = default_config(latent_dim=args.latent_dim, hidden_dim=args.hidden_dim)
    rows = []
    for m in args.members:
        seeds = list(range(m))
        vec_by = {}
        modes = [None, *(args.compile_modes if args.compile else [])]
        for precision, mode in product(args.precisions, modes):
            ens = VectorizedEnsemble(cfg, seeds).to(device)
            name = precision + ("" if mode is None else "+compile" + (
                "" if mode == "default" else f":{mode}"))
            vec_by[name] = time_steps(ens, get_batch, pool, args.batch_size, args.batches,
                                      args.warmup, device, precision, mode is not None, mode)
            del ens
        vec = vec_by[args.precisions[0]]
        seq = 0.0
        for s in seeds:
            one = VectorizedEnsemble(cfg, [s]).to(device)
            seq += time_steps(one, get_batch, pool, args.batch_size, args.batches, args.warmup,
                              device, args.precisions[0])
            del one
        samples = m * args.batches * args.batch_size
        rows.append({"members": m, "sequential_precision": args.precisions[0],
                     "vectorised_s": vec, "sequential_s": seq,
                     "vectorised_samples_per_s": samples / vec,
                     "sequential_samples_per_s": samples / seq, "speedup": seq / vec,
                     "fastest": min(vec_by, key=vec_by.get),
                     **{f"vectorised_{p}_samples_per_s": samples / t for p, t in vec_by.items()}})
        print(f"  M={m}: vectorised " + ", ".join(f"{p} {samples / t:,.0f}/s"
                                                  for p, t in vec_by.items())
              + f"; sequential {samples / seq:,.0f}/s", file=sys.stderr, flush=True)
    ref = max(rows, key=lambda r: r["members"])
    work = PAPER_MEMBERS * PAPER_EPOCHS * PAPER_TRANSITIONS
    extrapolation = {
        "workload": f"{PAPER_MEMBERS} members x {PAPER_EPOCHS} epochs x {PAPER_TRANSITIONS} "
                    "transitions", "member_samples": work, "from_members": ref["members"],
        "vectorised_hours": work / ref["vectorised_samples_per_s"] / 3600,
        "sequential_hours": work / ref["sequential_samples_per_s"] / 3600,
    }
    extrapolation["fastest"] = ref["fastest"]
    extrapolation["fastest_hours"] = (work / ref[f"vectorised_{ref['fastest']}_samples_per_s"]
                                      / 3600)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor()
    result = {"device": str(device), "device_name": name, "torch": torch.__version__,
              "threads": torch.get_num_threads(), "batch_size": args.batch_size,
              "batches": args.batches, "warmup": args.warmup, "objects": k,
              "latent_dim": args.latent_dim, "hidden_dim": args.hidden_dim,
              "data": args.data or "random", "results": rows, "extrapolation": extrapolation}
    print(f"\ntraining throughput on {device} ({name or 'cpu'}, {torch.get_num_threads()} "
          f"threads), batch {args.batch_size}, K={k}, D={args.latent_dim}, H={args.hidden_dim}")
    print(f"{'members':>8} {'vectorised/s':>14} {'sequential/s':>14} {'speedup':>8}")
    for r in rows:
        print(f"{r['members']:>8} {r['vectorised_samples_per_s']:>14,.0f} "
              f"{r['sequential_samples_per_s']:>14,.0f} {r['speedup']:>7.2f}x")
    print(f"{extrapolation['workload']} (from M={ref['members']}): vectorised "
          f"{extrapolation['vectorised_hours']:,.1f} h, sequential "
          f"{extrapolation['sequential_hours']:,.1f} h on this device; "
          f"{extrapolation['fastest']} {extrapolation['fastest_hours']:,.2f} h")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
