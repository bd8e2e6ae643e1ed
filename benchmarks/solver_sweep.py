"""Solver-settings sweep (issue 10): speed against the physical acceptance criteria.

For every variant of ``--variants`` (a :class:`sim.scene.SolverConfig`, a
:class:`sim.env.Schedule` of steps per primitive phase and the physics step: named below, or
``name=cone,impratio,iterations,ls_iterations,noslip``), in one run on one device and physics
backend (``--backend``: MJWarp, or plain MuJoCo on the CPU's threads):

- **speed**: world-steps/s and primitives/s (the figure that compares steps of different
  lengths) of real pick primitives at each ``--nworld`` in the ``--speed-env`` scene (median of
  ``--primitives`` after a warm-up primitive: ``sim_throughput.bench_env``), and with
  ``--policy-steps K`` the physics of K data-policy steps after them (cluttered tables);
- **carry slip**: ``--slip-worlds`` worlds each pick a block and place it 12 cm away; the
  held block's position in the tool frame is compared between the end of the pick (lifted)
  and the last step before the fingers open (after the carry): max and 95th percentile [mm],
  and the share of worlds still holding it;
- **settle**: the largest block speed at the end of every primitive of the expert runs [m/s];
- **expert**: the optimal expert's success on ``--tasks`` (``--episodes`` each, one batch of
  worlds per env), unstable worlds counted.

Prints a table and writes JSON after every measurement (a speed row, the slip test, an env's
experts), so a run cut short keeps what it measured.

    python benchmarks/solver_sweep.py --device cuda --nworld 4096 --episodes 100 --out s.json
    python benchmarks/solver_sweep.py --device cpu --nworld 4 --episodes 2 --slip-worlds 2 \
        --tasks cubes:stack4 --variants committed fast --out s.json
    python benchmarks/solver_sweep.py --device cuda --speed-env shapes --nworld 4096 \
        --policy-steps 5 --slip-worlds 0 --tasks shapes:2b2b2r --variants fast ccd10 nomccd \
        --out shapes_ccd.json
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace

import mujoco
import numpy as np
import warp as wp
from sim_throughput import bench_env  # this folder's script, on sys.path when run

from sim.blocks import WORKSPACE_CENTER
from sim.env import BatchedEnv, EnvConfig, Schedule
from sim.runner import EpisodeRunner
from sim.scene import SceneConfig, SolverConfig
from sim.tasks import get_task, tasks_for

SHORT = Schedule(approach=100, descend=50, grip=30, lift=50, retreat=100, settle=30)
"""360 physics steps per primitive instead of 480."""
STEP = SceneConfig.timestep
"""The committed physics step [s]."""


FAST = SolverConfig()
"""The default since issue 10: pyramidal, impratio 1, 5 / 5 iterations, no noslip."""
BEFORE = SolverConfig(cone="elliptic", impratio=10.0, iterations=20, ls_iterations=20,
                      noslip_iterations=4)
"""The settings before issue 10 (named ``committed`` in the results of 2026-12-15)."""
VARIANTS = {
    "committed": (BEFORE, Schedule(), STEP),
    "noslip0": (replace(BEFORE, noslip_iterations=0), Schedule(), STEP),
    "noslip0_it5": (replace(BEFORE, iterations=5, ls_iterations=5, noslip_iterations=0),
                    Schedule(), STEP),
    "fast": (FAST, Schedule(), STEP),
    "pyr_it10": (replace(FAST, iterations=10, ls_iterations=10), Schedule(), STEP),
    "ell_imp1_it5": (replace(FAST, cone="elliptic"), Schedule(), STEP),
    "fast_short": (FAST, SHORT, STEP),
    "transit100": (FAST, Schedule(approach=100, retreat=100), STEP),
    "transit80": (FAST, Schedule(approach=80, retreat=80), STEP),
    "dt3": (FAST, Schedule.at_timestep(0.003), 0.003),
    "dt4": (FAST, Schedule.at_timestep(0.004), 0.004),
    "ccd16": (replace(FAST, ccd_iterations=16, ccd_tolerance=1e-4), Schedule(), STEP),
    "ccd10": (replace(FAST, ccd_iterations=10, ccd_tolerance=1e-4), Schedule(), STEP),
    "nomccd": (replace(FAST, multiccd=False), Schedule(), STEP),
    "ccd10_nomccd": (replace(FAST, ccd_iterations=10, ccd_tolerance=1e-4, multiccd=False),
                     Schedule(), STEP),
    "pad8": (replace(FAST, pad_solref=(0.008, 1.0)), Schedule(), STEP),
    "pad20": (replace(FAST, pad_solref=(0.02, 1.0)), Schedule(), STEP),
    "pad_damp05": (replace(FAST, pad_solref=(0.004, 0.5)), Schedule(), STEP),
    "pad_margin1": (replace(FAST, pad_margin=0.001), Schedule(), STEP),
    "pad_margin3": (replace(FAST, pad_margin=0.003), Schedule(), STEP),
}
"""Named variants ``(solver, schedule, physics step [s])``: the committed settings, the issue's
probe variants, a shorter schedule, longer steps with each phase's duration kept, and cheaper
convex collisions (the Shapes prisms: fewer GJK/EPA iterations at a float32-sized tolerance,
one contact per convex pair), and the finger pads' contact (softer or less damped ``solref``,
a contact margin). MJWarp caps EPA at 16 iterations where every convex pair is
box-box (Cubes) and at ``ccd_iterations`` (MuJoCo's default 35) otherwise (Shapes)."""

DEFAULT_TASKS = ("cubes:stack4", "cubes:stairs", "cubes:wall", "shapes:2b2b2r",
                 "shapes:1l2b2r")


def parse_variant(text: str) -> tuple[str, SolverConfig, Schedule, float]:
    """``(name, solver, schedule, timestep)`` of a named variant, or of
    ``name=cone,impratio,iterations,ls_iterations,noslip`` (with the committed schedule and
    step)."""
    if "=" not in text:
        if text not in VARIANTS:
            raise SystemExit(f"unknown variant {text!r}; choose one of {', '.join(VARIANTS)}")
        return (text, *VARIANTS[text])
    name, spec = text.split("=", 1)
    cone, imp, it, ls, ns = spec.split(",")
    return name, SolverConfig(cone, float(imp), int(it), int(ls), int(ns)), Schedule(), STEP


def env_config(args: argparse.Namespace, variant: tuple, nworld: int, env: str = "cubes",
               seed: int = 0) -> EnvConfig:
    """``nworld`` worlds with the variant's solver options and schedule."""
    _, solver, schedule, timestep = variant
    return EnvConfig(env=env, nworld=nworld, device=args.device, seed=seed,
                     backend=args.backend, solver=solver, schedule=schedule, timestep=timestep)


def _in_tool_frame(model: mujoco.MjModel, qpos: np.ndarray, site: int, body: int) -> np.ndarray:
    """Position of ``body`` in the frame of ``site`` for one qpos row."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    rot = data.site_xmat[site].reshape(3, 3)
    return rot.T @ (data.xpos[body] - data.site_xpos[site])


def carry_slip(args: argparse.Namespace, variant: tuple, nworld: int) -> dict:
    """Pick block 0, carry it 12 cm, and measure how far it moved in the tool frame."""
    env = BatchedEnv(env_config(args, variant, nworld))
    pos = env.object_poses()[0]
    env.start_recording()
    env.step(pos[:, 0, :2])
    pick = env.stop_recording()
    held = env.held[:, 0].copy()
    target = pos[:, 0, :2].copy()
    target[:, 1] -= np.sign(target[:, 1] - WORKSPACE_CENTER[1]) * 0.12  # towards the far side
    env.start_recording()
    env.step(target)
    place = env.stop_recording()
    before_open = sum(env.config.schedule.segments()[:2]) - 1
    site, body = env.index.tcp_site, env.index.obj_body[0]
    slip = np.array([np.linalg.norm(
        _in_tool_frame(env.mj_model, place[before_open, w], site, body)
        - _in_tool_frame(env.mj_model, pick[-1, w], site, body)) for w in np.flatnonzero(held)])
    return dict(worlds=nworld, picked=int(held.sum()),
                slip_max_mm=float(1e3 * slip.max()) if slip.size else None,
                slip_p95_mm=float(1e3 * np.percentile(slip, 95)) if slip.size else None)


def expert(args: argparse.Namespace, variant: tuple, env_name: str,
           task_names: list[str]) -> list[dict]:
    """Optimal-expert success of every task of ``task_names`` (one batch of worlds for all of
    them, ``--episodes`` worlds each, one episode per world), and the largest speed of a block
    not held after a primitive (the settle phase must leave blocks at rest)."""
    tasks = [get_task(env_name, name) for name in task_names]
    episodes = args.episodes
    env = BatchedEnv(env_config(args, variant, episodes * len(tasks), env_name, args.seed))
    task_of = np.repeat(np.arange(len(tasks)), episodes)
    runner = EpisodeRunner.with_experts(env, tasks, "optimal", seed=args.seed,
                                        task_of=task_of, episodes=env.nworld)
    dofs = (env.index.obj_qvel[:, None] + np.arange(3)[None]).reshape(-1)
    success, unstable = np.zeros(env.nworld, bool), np.zeros(env.nworld, bool)
    settle = np.zeros(env.nworld)
    t0, step = time.perf_counter(), 0
    while runner.active.any():
        moving = runner.active.copy()
        report = runner.step()
        step += 1
        print(f"  {env_name} expert step {step}: {int(runner.active.sum())} of {env.nworld} "
              f"worlds running, {time.perf_counter() - t0:.0f} s", flush=True)
        speed_ = np.linalg.norm(env.qvel.cpu().numpy()[:, dofs].reshape(env.nworld, -1, 3), axis=-1)
        resting = (moving & ~report.unstable)[:, None] & ~env.held  # held blocks ride the arm
        settle = np.maximum(settle, np.where(resting, speed_, 0.0).max(axis=1))
        success |= report.success & report.done
        unstable |= report.unstable
    usage = env.peak_usage()
    return [dict(env=env_name, task=task.name, episodes=episodes,
                 success_rate=float(success[task_of == i].mean()),
                 unstable=int(unstable[task_of == i].sum()),
                 settle_max_speed=float(settle[task_of == i].max()), constraint_usage=usage)
            for i, task in enumerate(tasks)]


def by_env(tasks: list[str]) -> dict[str, list[str]]:
    """``env:task`` names grouped by env, in their order."""
    groups: dict[str, list[str]] = {}
    for text in tasks:
        env, task = text.split(":")
        groups.setdefault(env, []).append(task)
    return groups


def expand_tasks(names: list[str]) -> list[str]:
    """``env:task`` names: an env name stands for all its tasks (both splits), ``all`` for
    those of both envs."""
    out = []
    for text in names:
        if ":" in text:
            out.append(text)
            continue
        for env in ("cubes", "shapes") if text == "all" else (text,):
            out += [f"{env}:{t.name}" for split in ("train", "zero_shot")
                    for t in tasks_for(env, split)]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--backend", default="auto", choices=("auto", "warp", "mujoco"))
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--nworld", type=int, nargs="*", default=[4096], help="none: skip speed")
    p.add_argument("--primitives", type=int, default=3)
    p.add_argument("--speed-env", default="cubes", choices=("cubes", "shapes"),
                   help="the scene whose speed is timed")
    p.add_argument("--policy-steps", type=int, default=0,
                   help="also time the physics of this many data-policy steps per speed row "
                        "(sim_throughput.py --policy-steps)")
    p.add_argument("--slip-worlds", type=int, default=256, help="0: skip the slip test")
    p.add_argument("--tasks", nargs="*", default=list(DEFAULT_TASKS),
                   help="env:task ..., an env (all its tasks, both splits), or 'all' (the 21 "
                   "tasks of both envs)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="solver_sweep.json")
    args = p.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    args.tasks = expand_tasks(args.tasks)
    rows = []

    def save() -> None:  # after every measurement, so a run cut short keeps what it measured
        with open(args.out, "w") as f:
            json.dump(dict(device=args.device, backend=args.backend, args=vars(args), rows=rows),
                      f, indent=2)

    for text in args.variants:
        variant = parse_variant(text)
        t0 = time.perf_counter()
        row = dict(variant=variant[0], solver=asdict(variant[1]), schedule=asdict(variant[2]),
                   timestep=variant[3], speed=[], slip={}, expert=[])
        rows.append(row)
        for n in args.nworld:
            row["speed"].append(bench_env(env_config(args, variant, n, args.speed_env),
                                          args.primitives, args.policy_steps))
            print(f"  {variant[0]} speed at {n} worlds: {row['speed'][-1]['primitives_per_s']:.0f}"
                  f" primitives/s, {time.perf_counter() - t0:.0f} s", flush=True)
            save()
        if args.slip_worlds:
            row["slip"] = carry_slip(args, variant, args.slip_worlds)
            save()
        for env, names in by_env(args.tasks).items():
            row["expert"] += expert(args, variant, env, names)
            save()
        row["wall_s"] = time.perf_counter() - t0
        print_row(row, flush=True)
        save()


def print_row(row: dict, flush: bool = False) -> None:
    """One variant: speed per nworld, slip, and expert success per task."""
    sp = " ".join(f"{s['nworld']}w {s['world_steps_per_s'] / 1e6:.2f}M steps "
                  f"{s['primitives_per_s']:.0f} prim/s"
                  + (f" (data policy {s['data_policy']['primitives_per_s']:.0f})"
                     if "data_policy" in s else "") for s in row["speed"])
    sl = row["slip"] or dict(slip_max_mm=None, slip_p95_mm=None, picked=0, worlds=0)
    ex = " ".join(f"{e['task']} {e['success_rate']:.0%}/u{e['unstable']}"
                  f"/v{1e3 * e['settle_max_speed']:.1f}" for e in row["expert"])
    print(f"{row['variant']:14s} | {sp} | slip max {sl['slip_max_mm'] or 0:.2f} "
          f"p95 {sl['slip_p95_mm'] or 0:.2f} mm, held {sl['picked']}/{sl['worlds']} | "
          f"success/unstable/settle mm/s: {ex} | {row['wall_s']:.0f} s", flush=flush)


if __name__ == "__main__":
    main()
