"""Scaling of ``fwm collect`` and ``fwm train`` over Ray workers (one per GPU on a multi-GPU host).

Two measurements, each run through the real CLI (``python -m fwm``, an embedded Ray per call):

* **collection** — for every ``--workers`` count n, ``fwm collect --workers n`` of
  ``--transitions-per-worker × n`` transitions (weak scaling: the same work per worker) in
  ``--worlds`` worlds per worker; transitions/s from the collection's ``summary.json`` and the
  scaling efficiency throughput(n) / (n × throughput(1)).
* **training** — ``fwm train --ensemble M --workers n`` on one dataset for every n, the same seed
  and epochs: wall time to the fixed number of epochs, and whether every member's loss curves
  equal its run with the fewest workers: the held-out losses of every epoch (from the
  checkpoints' histories) and the TensorBoard training scalars ``losses/total``, as the largest
  absolute and relative differences over members and steps. In float32 the groups' different
  shapes (one vectorised group of M members vs smaller ones) change the rounding, which Adam
  and training amplify; ``--dtype float64`` shows whether the curves agree up to that.

On a multi-GPU host each worker takes one GPU (``--device cuda``); on a CPU machine each takes
CPU cores, which shows the same mechanics at toy sizes. Rows are printed as tables and the JSON
file is rewritten after every measurement.

    python benchmarks/worker_scaling.py --device cpu --workers 1 2 --worlds 8 \\
        --transitions-per-worker 64 --ensemble 4 --epochs 2 --out r.json
    python benchmarks/worker_scaling.py --device cuda --workers 1 2 4 8 --worlds 8192 \\
        --transitions-per-worker 40000 --ensemble 20 --epochs 3 --out r.json
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from training.checkpoint import group_checkpoint_path


def fwm(*args: str) -> None:
    """Run ``python -m fwm ARGS``; raise with its stderr tail if it fails."""
    proc = subprocess.run([sys.executable, "-m", "fwm", *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"fwm {' '.join(args)} exited {proc.returncode}:\n"
                           f"{proc.stderr[-3000:]}")


def collect(root: Path, args: argparse.Namespace, workers: int) -> dict:
    """One weak-scaling collection with ``workers`` workers; its throughput figures."""
    out = root / f"collect-{workers}"
    n = args.transitions_per_worker * workers
    shard = args.shard_transitions or math.ceil(args.transitions_per_worker / 2)
    fwm("collect", "--env", args.env, "--split", "train", "--transitions", str(n),
        "--shard-transitions", str(shard), "--worlds", str(args.worlds),
        "--workers", str(workers), "--device", args.device, "--seed", str(args.seed),
        "--out", str(out), "--overwrite")
    s = json.loads((out / "summary.json").read_text())
    return dict(workers=workers, transitions=s["counts"]["transitions"],
                wall_s=s["wall_time_s"], transitions_per_s=s["transitions_per_s"],
                camera_frames_per_s=s["camera_frames_per_s"], bottleneck=s["bottleneck"],
                devices=s["run"]["devices"], dataset=str(out))


def train(root: Path, data: str, args: argparse.Namespace, workers: int) -> dict:
    """Train the ensemble with ``workers`` workers; its wall time and run directory."""
    run = root / f"train-{workers}"
    fwm("train", "--data", data, "--ensemble", str(args.ensemble), "--workers", str(workers),
        "--epochs", str(args.epochs), "--heads-epochs", "1", "--batch-size",
        str(args.batch_size), "--seed", str(args.seed), "--device", args.device,
        "--dtype", args.dtype, "--out", str(run), "--overwrite")
    s = json.loads((run / "summary.json").read_text())
    return dict(workers=workers, groups=s["groups"], wall_s=s["wall_s"],
                member_samples_per_s=s["member_samples_per_s"], run=str(run))


def member_curves(run: str) -> dict[int, dict[str, list[float]]]:
    """Per member: held-out losses per epoch (checkpoint history) and ``losses/total`` per
    logged step (TensorBoard)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    config = json.loads((Path(run) / "config.json").read_text())
    curves: dict[int, dict[str, list[float]]] = {}
    for g, members in enumerate(config["groups"]):
        state = torch.load(group_checkpoint_path(run, g), weights_only=True)
        for i, m in enumerate(members):
            c: dict[str, list[float]] = {}
            for h in state["history"]:
                for k, v in h["eval"][i].items():
                    c.setdefault(f"eval/{k}", []).append(float(v))
            acc = EventAccumulator(str(Path(run) / "tensorboard" / f"member_{m:03d}"),
                                   size_guidance={"scalars": 0}).Reload()
            c["losses/total"] = [e.value for e in acc.Scalars("losses/total")]
            curves[m] = c
    return curves


def compare(base: str, other: str) -> dict:
    """Largest absolute and relative differences between the members' curves of two runs, for
    the training loss (``losses/total``) and the held-out numbers (``eval/*``) separately."""
    a, b = member_curves(base), member_curves(other)
    if a.keys() != b.keys():
        raise RuntimeError(f"members differ: {sorted(a)} vs {sorted(b)}")
    out = {kind: dict(max_abs_diff=0.0, max_rel_diff=0.0, points=0) for kind in ("train", "eval")}
    for m in a:
        if a[m].keys() != b[m].keys():
            raise RuntimeError(f"member {m}: curves {sorted(a[m])} vs {sorted(b[m])}")
        for k in a[m]:
            if len(a[m][k]) != len(b[m][k]):
                raise RuntimeError(f"member {m} {k}: {len(a[m][k])} vs {len(b[m][k])} points")
            row = out["eval" if k.startswith("eval/") else "train"]
            for x, y in zip(a[m][k], b[m][k], strict=True):
                d = abs(x - y)
                row["max_abs_diff"] = max(row["max_abs_diff"], d)
                row["max_rel_diff"] = max(row["max_rel_diff"], d / max(abs(x), 1e-12))
                row["points"] += 1
    return out


def tables(result: dict) -> str:
    """The collection (if measured) and training rows as Markdown tables."""
    lines = []
    if result["collect"]:
        lines += ["| workers | transitions | wall s | transitions/s | camera frames/s | "
                  "efficiency | bottleneck |", "| ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
        lines += [f"| {r['workers']} | {r['transitions']} | {r['wall_s']:.1f} | "
                  f"{r['transitions_per_s']:.2f} | {r['camera_frames_per_s']:.1f} | "
                  f"{r['efficiency']:.2f} | {r['bottleneck']} |" for r in result["collect"]]
        lines.append("")
    lines += ["| workers | members per worker | wall s | speed-up | member-samples/s | "
              "training loss: max rel diff | held-out: max rel diff |",
              "| ---: | --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in result["train"]:
        groups = "/".join(str(len(g)) for g in r["groups"])
        same = r.get("same_as_base") or {}
        diffs = [f"{same[k]['max_rel_diff']:.1e}" if k in same else "-" for k in ("train", "eval")]
        lines.append(f"| {r['workers']} | {groups} | {r['wall_s']:.1f} | {r['speedup']:.2f} | "
                     f"{r['member_samples_per_s'] or 0:.0f} | {diffs[0]} | {diffs[1]} |")
    return "\n".join(lines)


def main() -> None:
    """Parse arguments, run both measurements, print the tables, write the JSON."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu", help="cpu or cuda (one GPU per worker)")
    p.add_argument("--env", default="cubes")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--worlds", type=int, default=8, help="worlds per collection worker")
    p.add_argument("--transitions-per-worker", type=int, default=64)
    p.add_argument("--shard-transitions", type=int, help="default: half a worker's share")
    p.add_argument("--ensemble", type=int, default=4)
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dtype", default="float32", help="float32, or float64 for an exact check")
    p.add_argument("--data", help="train on this dataset (default: the largest collection's)")
    p.add_argument("--skip-collect", action="store_true", help="only the training measurement")
    p.add_argument("--keep", help="keep datasets and runs under this directory")
    p.add_argument("--out", required=True, help="JSON results file")
    args = p.parse_args()
    if args.skip_collect and not args.data:
        p.error("--skip-collect needs --data")
    counts = sorted(set(args.workers))
    if counts[0] < 1:
        p.error("--workers counts must be >= 1")
    scratch = tempfile.TemporaryDirectory(prefix="scaling-bench-")
    root = Path(args.keep or scratch.name)
    root.mkdir(parents=True, exist_ok=True)
    result: dict = dict(meta=dict(
        device=args.device, host=platform.node(), date=time.strftime("%Y-%m-%d"),
        gpus=[torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())],
        torch=torch.__version__, args=vars(args)), collect=[], train=[])

    def save() -> None:
        Path(args.out).write_text(json.dumps(result, indent=2))

    if not args.skip_collect:
        for n in counts:
            row = collect(root, args, n)
            base = result["collect"][0] if result["collect"] else row
            row["efficiency"] = (row["transitions_per_s"] / n) / (
                base["transitions_per_s"] / base["workers"])
            result["collect"].append(row)
            save()
            print(f"collect: {n} workers {row['transitions_per_s']:.2f} transitions/s", flush=True)
    data = args.data or result["collect"][-1]["dataset"]
    for n in counts:
        row = train(root, data, args, n)
        base = result["train"][0] if result["train"] else None
        row["speedup"] = base["wall_s"] / row["wall_s"] if base else 1.0
        if base:
            row["same_as_base"] = compare(base["run"], row["run"])
        result["train"].append(row)
        save()
        print(f"train: {n} workers {row['wall_s']:.1f} s", flush=True)
    print(tables(result))
    scratch.cleanup()


if __name__ == "__main__":
    main()
