"""Simulation throughput: world-steps/s and primitives/s against nworld, MJWarp vs plain MuJoCo.

For each nworld, the same scene (Cubes, six blocks on the table, the arm executing real pick
primitives at a block) runs on MJWarp on the chosen device, and then as plain MuJoCo through
``mujoco.rollout`` on all CPU threads with the *same* control sequence (the ctrl trajectory that
MJWarp's primitive produced). Prints a table and writes JSON.

    python benchmarks/sim_throughput.py --device cuda --nworld 1024 2048 4096 8192 --out r.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import mujoco
import numpy as np
import warp as wp
from mujoco import rollout

from sim.env import BatchedEnv, EnvConfig


def bench_mjwarp(nworld: int, device: str, primitives: int) -> dict:
    """Time ``primitives`` pick/place primitives in ``nworld`` MJWarp worlds (after a warm-up)."""
    env = BatchedEnv(EnvConfig(env="cubes", nworld=nworld, device=device, seed=0))
    pos, _ = env.object_poses()
    env.step(pos[:, 0, :2])  # warm-up: compiles kernels, captures the CUDA graph
    times = []
    for k in range(primitives):
        pos, _ = env.object_poses()
        xy = pos[:, (k + 1) % env.nobj, :2]
        t0 = time.perf_counter()
        env.step(xy)
        times.append(time.perf_counter() - t0)
    steps = env.config.schedule.total
    sec = float(np.median(times))
    return dict(nworld=nworld, seconds_per_primitive=sec, primitives_per_s=nworld / sec,
                world_steps_per_s=nworld * steps / sec, physics_steps_per_primitive=steps,
                unstable=env.unstable_count)


def bench_mujoco(nworld: int, primitives: int) -> dict:
    """The same scene and control sequence in plain MuJoCo via ``mujoco.rollout`` (all threads)."""
    env = BatchedEnv(EnvConfig(env="cubes", nworld=1, device="cpu", seed=0))
    pos, _ = env.object_poses()
    qpos0 = env.world_qpos()[0]
    env.start_recording()
    env.step(pos[:, 0, :2])
    env.stop_recording()
    model = env.mj_model
    nstep = env.config.schedule.total
    ctrl_seq = env.recorded_ctrl[:, 0]
    data = [mujoco.MjData(model) for _ in range(os.cpu_count() or 1)]
    state0 = np.zeros((nworld, mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    d.qpos[:] = qpos0  # the MJWarp world's start: same blocks, same pick
    mujoco.mj_forward(model, d)
    mujoco.mj_getState(model, d, state0[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    state0[:] = state0[0]
    control = np.broadcast_to(ctrl_seq, (nworld, nstep, model.nu)).copy()
    with rollout.Rollout(nthread=len(data)) as r:
        r.rollout([model] * nworld, data, state0, control, nstep=nstep)  # warm-up
        times = []
        for _ in range(max(1, primitives // 2)):
            t0 = time.perf_counter()
            r.rollout([model] * nworld, data, state0, control, nstep=nstep)
            times.append(time.perf_counter() - t0)
    sec = float(np.median(times))
    return dict(nworld=nworld, seconds_per_primitive=sec, primitives_per_s=nworld / sec,
                world_steps_per_s=nworld * nstep / sec, threads=len(data))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--nworld", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--primitives", type=int, default=3)
    parser.add_argument("--mujoco-max-nworld", type=int, default=1 << 30,
                        help="skip the plain-MuJoCo baseline above this nworld")
    parser.add_argument("--out", default="sim_throughput.json")
    args = parser.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    info = dict(device=args.device, gpu=wp.get_device(args.device).name,
                cpu=platform.processor() or platform.machine(), cpu_threads=os.cpu_count(),
                rows=[])
    for n in args.nworld:
        w = bench_mjwarp(n, args.device, args.primitives)
        print(f"nworld {n:6d} | MJWarp({args.device}) {w['world_steps_per_s']:12.0f} world-steps/s"
              f" {w['primitives_per_s']:9.2f} prim/s", flush=True)
        row = {"mjwarp": w}
        info["rows"].append(row)
        _write(args.out, info)
        if n <= args.mujoco_max_nworld:
            m = bench_mujoco(n, args.primitives)
            row["mujoco"] = m
            print(f"nworld {n:6d} | MuJoCo(CPU x{m['threads']}) {m['world_steps_per_s']:12.0f} "
                  f"world-steps/s {m['primitives_per_s']:9.2f} prim/s | MJWarp/MuJoCo "
                  f"{w['world_steps_per_s'] / m['world_steps_per_s']:6.2f}", flush=True)
            _write(args.out, info)


def _write(path: str, info: dict) -> None:
    """Write results after every measurement, so a crash keeps what was measured."""
    with open(path, "w") as f:
        json.dump(info, f, indent=2)


if __name__ == "__main__":
    main()
