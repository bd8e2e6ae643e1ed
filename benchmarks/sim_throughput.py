"""Simulation throughput: world-steps/s and primitives/s against nworld, per physics backend.

For each nworld, the same scene (``--env``: Cubes, six blocks on the table, or Shapes, eight
blocks of three kinds; the arm executing real pick primitives at a block) runs in three columns,
in the same run:

* ``mjwarp``: ``BatchedEnv(backend="warp")`` on the chosen device (MJWarp);
* ``mjwarp_one_graph`` (not by default): the same with each primitive captured as one CUDA graph
  (``EnvConfig.graph_steps`` 0) instead of graphs of ``GRAPH_STEPS`` steps: the capture's cost
  (``warmup_s``, the first primitive) and the replay's speed, side by side;
* ``mujoco_backend``: ``BatchedEnv(backend="mujoco")``, plain MuJoCo ``mj_step`` per world on a
  thread pool of ``--threads`` (default all CPU threads), the whole env step (height rays, IK,
  control, state copy into the shared MJWarp data, finger-touch inspection) included;
* ``mujoco``: bare ``mujoco.rollout`` on the same threads with the *same* control sequence
  (the ctrl trajectory that the env's primitive produced), started from the env's world state:
  what the physics alone costs.

With ``--policy-steps K``, each env column then runs K steps of the data policy (the one
collection uses, through the same :class:`sim.runner.EpisodeRunner`) and times their physics
alone: the primitives of collection, where blocks are carried, stacked and dropped on each other,
beside the picks of blocks lying apart.

Prints a table and writes JSON (after every measurement, so a crash keeps what was measured).

    python benchmarks/sim_throughput.py --device cuda --nworld 1024 2048 4096 8192 --out r.json
    python benchmarks/sim_throughput.py --device cuda --env shapes --nworld 4096 8192 --out s.json
    python benchmarks/sim_throughput.py --device cpu --nworld 1 4 16 64 --out r.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Sequence

import mujoco
import numpy as np
import warp as wp
from mujoco import rollout

from dataset.jobs import StageTimer
from sim.blocks import BLOCK_SETS
from sim.env import BatchedEnv, EnvConfig
from sim.physics import default_threads
from sim.runner import EpisodeRunner
from sim.tasks import tasks_for


def bench_env(config: EnvConfig, primitives: int, policy_steps: int = 0,
              objects: Sequence[int] | None = None) -> dict:
    """Time ``primitives`` primitives in the worlds of ``config`` at the blocks ``objects`` in
    turn (default all, in order): a pick at the first (a warm-up that compiles kernels and
    captures the CUDA graph, timed as ``warmup_s``), then alternately a place at the next and
    a pick. Then ``policy_steps`` data-policy steps (:func:`bench_policy`)."""
    env = BatchedEnv(config)
    order = list(objects) if objects else list(range(env.nobj))
    t0 = time.perf_counter()
    env.step(env.object_poses()[0][:, order[0], :2])
    warmup = time.perf_counter() - t0
    times = []
    for k in range(primitives):
        xy = env.object_poses()[0][:, order[(k + 1) % len(order)], :2]
        t0 = time.perf_counter()
        env.step(xy)
        times.append(time.perf_counter() - t0)
    steps, nworld = env.config.schedule.total, env.nworld
    sec = float(np.median(times))
    out = dict(nworld=nworld, objects=order, warmup_s=warmup, seconds_per_primitive=sec,
               primitives_per_s=nworld / sec, world_steps_per_s=nworld * steps / sec,
               physics_steps_per_primitive=steps, unstable=env.unstable_count)
    if env.backend == "mujoco":
        out["threads"] = env.physics.threads
    if policy_steps:
        out["data_policy"] = bench_policy(env, policy_steps)
    return out


def data_policy_runner(env: BatchedEnv, seed: int, timer: StageTimer | None = None
                       ) -> EpisodeRunner:
    """Collection's data policy in ``env``: the training tasks round robin over the worlds."""
    tasks = tasks_for(env.config.env, "train")
    return EpisodeRunner.with_experts(env, tasks, "data", seed=seed,
                                      task_of=np.arange(env.nworld) % len(tasks), timer=timer)


def bench_policy(env: BatchedEnv, steps: int) -> dict:
    """Physics seconds of each of ``steps`` data-policy steps in ``env`` (the training tasks
    round robin, as collection assigns them; episodes restart as they end), timed by
    collection's own :class:`dataset.jobs.StageTimer`: per step, the primitive and the resets
    of finished worlds, waiting for the device. Also the peak constraint and contact use."""
    timer = StageTimer(env.device if env.backend == "warp" else None)
    runner = data_policy_runner(env, seed=0, timer=timer)
    per_step = []
    for _ in range(steps):
        before = timer.seconds["physics"]
        runner.step()
        per_step.append(timer.seconds["physics"] - before)
    sec = float(np.median(per_step))
    return dict(steps=steps, seconds=per_step, seconds_per_primitive=sec,
                primitives_per_s=env.nworld / sec,
                world_steps_per_s=env.nworld * env.config.schedule.total / sec,
                unstable=env.unstable_count, peak_usage=env.peak_usage())


def bench_rollout(env_name: str, nworld: int, primitives: int, threads: int,
                  block: int = 0) -> dict:
    """The same scene and control sequence (the pick at ``block``) in bare ``mujoco.rollout``
    on ``threads`` threads."""
    env = BatchedEnv(EnvConfig(env=env_name, nworld=1, device="cpu", seed=0, backend="mujoco"))
    pos, _ = env.object_poses()
    qpos0 = env.world_qpos()[0]
    env.start_recording()
    env.step(pos[:, block, :2])
    env.stop_recording()
    model = env.mj_model
    nstep = env.config.schedule.total
    ctrl_seq = env.recorded_ctrl[:, 0]
    data = [mujoco.MjData(model) for _ in range(threads)]
    state0 = np.zeros((nworld, mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    d.qpos[:] = qpos0  # the env world's start: same blocks, same pick
    mujoco.mj_forward(model, d)
    mujoco.mj_getState(model, d, state0[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    state0[:] = state0[0]
    control = np.broadcast_to(ctrl_seq, (nworld, nstep, model.nu)).copy()
    with rollout.Rollout(nthread=threads) as r:
        r.rollout([model] * nworld, data, state0, control, nstep=nstep)  # warm-up
        times = []
        for _ in range(max(1, primitives // 2)):
            t0 = time.perf_counter()
            r.rollout([model] * nworld, data, state0, control, nstep=nstep)
            times.append(time.perf_counter() - t0)
    sec = float(np.median(times))
    return dict(nworld=nworld, seconds_per_primitive=sec, primitives_per_s=nworld / sec,
                world_steps_per_s=nworld * nstep / sec, threads=threads)


def _line(label: str, n: int, r: dict) -> str:
    return (f"nworld {n:6d} | {label:24s} {r['world_steps_per_s']:12.0f} world-steps/s "
            f"{r['primitives_per_s']:9.2f} prim/s")


def _print_env(label: str, n: int, r: dict) -> None:
    print(_line(label, n, r), flush=True)
    if "data_policy" in r:
        print(_line(f"{label} data policy", n, r["data_policy"]), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="device of the MJWarp column")
    parser.add_argument("--env", default="cubes", choices=["cubes", "shapes"])
    parser.add_argument("--nworld", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--primitives", type=int, default=3)
    parser.add_argument("--objects", type=int, nargs="+", default=None,
                        help="the blocks the primitives go to, in turn (default all in order; "
                             "Shapes' prisms, its only meshes, are 6 and 7: e.g. 6 0 7)")
    parser.add_argument("--policy-steps", type=int, default=0,
                        help="then this many data-policy steps per env column (their physics "
                             "timed alone)")
    parser.add_argument("--threads", type=int, default=None,
                        help="threads of the plain-MuJoCo columns (default: all CPU threads)")
    parser.add_argument("--columns", nargs="+", default=["mjwarp", "mujoco_backend", "mujoco"],
                        choices=["mjwarp", "mjwarp_one_graph", "mujoco_backend", "mujoco"],
                        help="mjwarp_one_graph: MJWarp capturing each primitive as one CUDA "
                             "graph (graph_steps 0) instead of the default chunks, after "
                             "mjwarp: its warmup_s is the capture's cost")
    parser.add_argument("--mujoco-max-nworld", type=int, default=1 << 30,
                        help="skip the plain-MuJoCo columns above this nworld")
    parser.add_argument("--out", default="sim_throughput.json")
    args = parser.parse_args()
    nobj = len(BLOCK_SETS[args.env])
    if args.objects and not all(0 <= i < nobj for i in args.objects):
        parser.error(f"--objects must lie in 0..{nobj - 1} for {args.env}, got {args.objects}")
    wp.config.log_level = wp.LOG_WARNING
    threads = args.threads or default_threads()
    info = dict(env=args.env, device=args.device, gpu=wp.get_device(args.device).name,
                cpu=platform.processor() or platform.machine(), cpu_threads=os.cpu_count(),
                load_average=os.getloadavg(), rows=[])
    for n in args.nworld:
        row: dict = {}
        info["rows"].append(row)
        if "mjwarp" in args.columns:
            row["mjwarp"] = bench_env(EnvConfig(env=args.env, nworld=n, device=args.device,
                                                backend="warp"),
                                      args.primitives, args.policy_steps, args.objects)
            _print_env(f"MJWarp({args.device})", n, row["mjwarp"])
            _write(args.out, info)
        if "mjwarp_one_graph" in args.columns:
            row["mjwarp_one_graph"] = bench_env(
                EnvConfig(env=args.env, nworld=n, device=args.device, backend="warp",
                          graph_steps=0), args.primitives, args.policy_steps, args.objects)
            _print_env(f"MJWarp({args.device}) one graph", n, row["mjwarp_one_graph"])
            for name in ("mjwarp", "mjwarp_one_graph"):
                if name in row:
                    print(f"nworld {n:6d} | {name} warm-up primitive (capture) "
                          f"{row[name]['warmup_s']:.1f} s", flush=True)
            _write(args.out, info)
        if n > args.mujoco_max_nworld:
            continue
        if "mujoco_backend" in args.columns:
            row["mujoco_backend"] = bench_env(
                EnvConfig(env=args.env, nworld=n, device="cpu", backend="mujoco",
                          threads=threads),
                args.primitives, args.policy_steps, args.objects)
            _print_env(f"mujoco backend (x{threads})", n, row["mujoco_backend"])
        if "mujoco" in args.columns:
            row["mujoco"] = bench_rollout(args.env, n, args.primitives, threads,
                                          (args.objects or [0])[0])
            print(_line(f"MuJoCo rollout (x{threads})", n, row["mujoco"]), flush=True)
        base = row.get("mujoco_backend", row.get("mujoco"))
        if "mjwarp" in row and base:
            print(f"nworld {n:6d} | MJWarp / plain MuJoCo "
                  f"{row['mjwarp']['world_steps_per_s'] / base['world_steps_per_s']:.3f}",
                  flush=True)
        _write(args.out, info)


def _write(path: str, info: dict) -> None:
    """Write results after every measurement, so a crash keeps what was measured."""
    with open(path, "w") as f:
        json.dump(info, f, indent=2)


if __name__ == "__main__":
    main()
