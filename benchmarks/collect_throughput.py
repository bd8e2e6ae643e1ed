"""End-to-end collection throughput against the number of worlds (``fwm collect`` in-process).

For every ``--worlds`` value this runs a real collection — physics, rendering of the four
cameras, factored crops, the data policy and goal checks, and the compressed shard writes — of
``--transitions`` transitions into a scratch directory and reports transitions/s, rendered
camera frames/s, bytes per transition, the GPU-memory high-water mark (torch's
``max_memory_allocated`` plus Warp's mempool high-water mark, where CUDA is used) and the
seconds spent per stage (physics, render, crops, policy, write, other) with the bottleneck
named, the share of the simulated world-steps kept as transitions, and the time end to end
(set-up + the collection's wall) (``--profile`` adds a
cProfile per world count). Before timing, ``--warmup-steps`` primitives with the arm at home
load the kernels and, on CUDA, capture the primitive's graph (the set-up is reported in parts: the
env and observer built, the first primitive, the first observation); with ``--workers`` > 1 the
collection runs on Ray workers, whose start-up is then part of the wall time (the README's
main job). Rows are printed as a table and the JSON file is rewritten after every row.

    python benchmarks/collect_throughput.py --device cpu --worlds 4 16 --transitions 200 \\
        --out r.json
    RAY_worker_niceness=0 python benchmarks/collect_throughput.py --worlds 16 --workers 2 \\
        --transitions 400 --shard-transitions 200 --out main-job.json
    python benchmarks/collect_throughput.py --device cuda --worlds 256 1024 4096 \\
        --transitions 200000 --out r.json
"""

from __future__ import annotations

import argparse
import cProfile
import json
import platform
import pstats
import tempfile
import time
from dataclasses import asdict
from itertools import product
from pathlib import Path

import numpy as np
import torch
import warp as wp

from cluster.runtime import shutdown_ray
from dataset.collect import run_collection, simulator
from dataset.jobs import STAGES, CollectConfig, validate


def gpu_memory(device: str) -> dict[str, float] | None:
    """High-water marks of torch and of Warp's mempool on ``device`` [MiB]; None on the CPU."""
    if not device.startswith("cuda"):
        return None
    torch_mb = torch.cuda.max_memory_allocated(torch.device(device)) / 2**20
    warp_mb = wp.get_mempool_used_mem_high(device) / 2**20 \
        if wp.is_mempool_enabled(device) else 0.0
    return dict(torch_mib=torch_mb, warp_mempool_mib=warp_mb, total_mib=torch_mb + warp_mb)


def measure(cfg: CollectConfig, warmup_steps: int, profile: str | None = None) -> dict:
    """One collection of ``cfg``; its throughput, stage times and memory (and, with
    ``profile``, a cProfile of the collection written there, its top functions printed)."""
    parts = dict(build_s=0.0, first_step_s=0.0, first_observe_s=0.0)
    t0 = time.perf_counter()
    if cfg.workers == 1:
        env, observer = simulator(cfg, cfg.device)
        parts["build_s"] = time.perf_counter() - t0
        home = np.tile([[0.5, 0.0]], (env.nworld, 1))
        for i in range(warmup_steps):
            t1 = time.perf_counter()
            env.step(home, active=np.zeros(env.nworld, bool))
            t2 = time.perf_counter()
            observer.observe()
            if i == 0:
                parts["first_step_s"] = t2 - t1
                parts["first_observe_s"] = time.perf_counter() - t2
    setup = time.perf_counter() - t0
    print("setup: " + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()), flush=True)
    if cfg.device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats(torch.device(cfg.device))
    profiler = cProfile.Profile() if profile else None
    if profiler:
        profiler.enable()
    summary = run_collection(cfg, progress=True)
    if profiler:
        profiler.disable()
        profiler.dump_stats(profile)
        pstats.Stats(profiler).sort_stats("tottime").print_stats(15)
    seconds = summary["stage_seconds"]
    busy = sum(seconds.values())
    return dict(
        worlds=cfg.worlds, workers=cfg.workers, transitions=summary["counts"]["transitions"],
        episodes=summary["counts"]["episodes"], wall_s=summary["wall_time_s"],
        setup_s=setup, setup_parts=parts, end_to_end_s=setup + summary["wall_time_s"],
        transitions_per_s=summary["transitions_per_s"],
        camera_frames_per_s=summary["camera_frames_per_s"],
        bytes_per_transition=summary["bytes_per_transition"],
        stage_seconds=seconds,
        stage_share={k: v / busy for k, v in seconds.items()} if busy else {},
        kept_share=summary["counts"]["transitions"] / max(summary["stats"]["primitives"], 1),
        bottleneck=summary["bottleneck"], unstable_episodes=summary["unstable_episodes"],
        stats=summary["stats"], gpu_memory=gpu_memory(cfg.device),
    )


def table(rows: list[dict]) -> str:
    """The rows as a Markdown table."""
    stages = (*STAGES, "other")
    head = ("| worlds | workers | policy threads | step ms | transitions | wall s | "
            "end to end s | transitions/s | camera frames/s | B/transition | kept % | "
            + " | ".join(f"{s} %" for s in stages) + " | bottleneck | GPU MiB |")
    lines = [head, "| " + " | ".join(["---:"] * (11 + len(stages)) + ["---", "---:"]) + " |"]
    for r in rows:
        share = [f"{100 * r['stage_share'].get(s, 0.0):.0f}" for s in stages]
        mem = f"{r['gpu_memory']['total_mib']:.0f}" if r["gpu_memory"] else "-"
        threads = r["config"]["policy_threads"]
        step = r["config"]["timestep"]
        cells = [r["worlds"], r["workers"], threads, f"{1e3 * step:g}" if step else "default",
                 r["transitions"], f"{r['wall_s']:.1f}", f"{r['end_to_end_s']:.1f}",
                 f"{r['transitions_per_s']:.2f}", f"{r['camera_frames_per_s']:.1f}",
                 f"{r['bytes_per_transition']:.0f}", f"{100 * r['kept_share']:.0f}", *share,
                 r["bottleneck"], mem]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def main() -> None:
    """Parse arguments, run every world count, print the table, write the JSON."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--env", default="cubes")
    p.add_argument("--split", default="train")
    p.add_argument("--policy", default="data")
    p.add_argument("--worlds", type=int, nargs="+", default=[4, 16])
    p.add_argument("--workers", type=int, default=1, help="collection workers (> 1: Ray)")
    p.add_argument("--transitions", type=int, default=200)
    p.add_argument("--shard-transitions", type=int, help="default: automatic (see fwm collect)")
    p.add_argument("--policy-threads", type=int, nargs="+",
                   default=[CollectConfig.policy_threads],
                   help="CollectConfig.policy_threads (default: its default); several values: "
                   "one row each, in this order, in one process (later rows start warm)")
    p.add_argument("--timestep", type=float, nargs="+", default=[None],
                   help="CollectConfig.timestep [s] (default: the scene's); several values: one "
                   "row each, side by side in one process")
    p.add_argument("--warmup-steps", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep", help="write the datasets under this directory (default: scratch)")
    p.add_argument("--profile", help="write a cProfile of each collection to PREFIX-W.prof")
    p.add_argument("--out", required=True, help="JSON results file")
    args = p.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    scratch = tempfile.TemporaryDirectory(prefix="collect-bench-")
    root = Path(args.keep or scratch.name)
    rows: list[dict] = []
    meta = dict(device=args.device, host=platform.node(), date=time.strftime("%Y-%m-%d"),
                gpu=torch.cuda.get_device_name(torch.device(args.device))
                if args.device.startswith("cuda") else None,
                torch=torch.__version__, warp=wp.config.version)
    for worlds, policy_threads, step in product(args.worlds, args.policy_threads, args.timestep):
        cfg = validate(CollectConfig(
            env=args.env, split=args.split, policy=args.policy, transitions=args.transitions,
            shard_size=args.shard_transitions, worlds=worlds, workers=args.workers,
            seed=args.seed, policy_threads=policy_threads, timestep=step,
            device=args.device, out=str(root / f"worlds-{worlds}"), overwrite=True))
        prof = f"{args.profile}-{worlds}-{policy_threads}-{step}.prof" if args.profile else None
        rows.append(dict(measure(cfg, args.warmup_steps, prof), config=asdict(cfg)))
        Path(args.out).write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
        print(table(rows[-1:]).split("\n", 2)[-1], flush=True)
    print(table(rows))
    shutdown_ray()
    scratch.cleanup()


if __name__ == "__main__":
    main()
