"""What MJWarp's solver and collision do per physics step, table primitives against the data
policy's cluttered ones (issue 10: why Shapes collection's physics is 8x slower on a GPU than
its table-pick benchmark, while Cubes' is not).

For each ``--env``, ``--table`` primitives at blocks lying apart, then ``--policy-steps`` steps
of the data policy (collection's: ``sim_throughput.data_policy_runner``), in ``--nworld``
MJWarp worlds. Every physics step records the Newton iterations of each world
(``solver_niter``) and its constraint rows (``nefc``): a GPU launch loop runs until the last
world has converged, so it pays the *maximum* over worlds, the CPU about the mean. At the end
of every primitive it counts the broadphase candidates (``ncollision``) and the contacts by
geom-type pair (box-box and box-mesh go through GJK/EPA; MJWarp runs 16 EPA iterations when
every convex pair of the model is box-box, else ``opt.ccd_iterations``).

The primitives run step by step (recording, no CUDA graph), so this counts; it does not time.

    python benchmarks/clutter_probe.py --device cpu --env cubes shapes --nworld 16 --out p.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections import Counter
from collections.abc import Iterator

import mujoco
import numpy as np
import warp as wp
from sim_throughput import data_policy_runner  # this folder's script, on sys.path when run

import sim.physics
from sim.env import BatchedEnv, EnvConfig

GEOM_NAMES = {int(getattr(mujoco.mjtGeom, n)): n.removeprefix("mjGEOM_").lower()
              for n in dir(mujoco.mjtGeom) if n.startswith("mjGEOM_")}


@contextlib.contextmanager
def per_step(env: BatchedEnv, rows: list[tuple[np.ndarray, np.ndarray]]) -> Iterator[None]:
    """While open, every MJWarp step of ``env`` appends (solver_niter, nefc) per world to
    ``rows``; the env records, so the primitive runs step by step."""
    step, data = sim.physics.mjw.step, env.physics.data

    def counted(m, d) -> None:
        step(m, d)
        rows.append((data.solver_niter.numpy().copy(), data.nefc.numpy().copy()))

    sim.physics.mjw.step = counted
    env.start_recording()
    try:
        yield
    finally:
        env.stop_recording()
        sim.physics.mjw.step = step


def contacts_by_type(env: BatchedEnv) -> dict[str, float]:
    """Contacts per world by sorted geom-type pair, at the env's current state."""
    d, types = env.physics.data, env.mj_model.geom_type
    geoms = d.contact.geom.numpy()[: int(d.nacon.numpy()[0])]
    pairs = Counter("-".join(sorted((GEOM_NAMES[int(types[a])], GEOM_NAMES[int(types[b])])))
                    for a, b in geoms)
    return {k: v / env.nworld for k, v in sorted(pairs.items())}


def summarise(env: BatchedEnv, label: str, rows: list) -> dict:
    """One primitive's per-step figures and its end-state collision counts."""
    it = np.array([r[0] for r in rows])
    nefc = np.array([r[1] for r in rows])
    cap = env.mj_model.opt.iterations
    return dict(primitive=label, steps=len(rows), niter_mean=float(it.mean()),
                niter_max_over_worlds=float(it.max(axis=1).mean()),
                steps_at_cap=float((it.max(axis=1) >= cap).mean()),
                nefc_mean=float(nefc.mean()), nefc_max_over_worlds=float(nefc.max(axis=1).mean()),
                broadphase_per_world=int(env.physics.data.ncollision.numpy()[0]) / env.nworld,
                contacts_per_world=contacts_by_type(env))


def probe(env_name: str, args: argparse.Namespace) -> list[dict]:
    """The table primitives, then the data-policy steps, of one env."""
    env = BatchedEnv(EnvConfig(env=env_name, nworld=args.nworld, device=args.device,
                               seed=args.seed, backend="warp"))
    out = []
    for k in range(args.table):
        rows: list = []
        with per_step(env, rows):
            env.step(env.object_poses()[0][:, k % env.nobj, :2])
        out.append(summarise(env, f"table {k + 1}", rows))
        print_row(env_name, out[-1])
    runner = data_policy_runner(env, seed=args.seed)
    for k in range(args.policy_steps):
        rows = []
        with per_step(env, rows):
            runner.step()
        out.append(summarise(env, f"policy {k + 1}", rows))
        print_row(env_name, out[-1])
    return out


def print_row(env_name: str, r: dict) -> None:
    """One primitive as a table row."""
    con = " ".join(f"{k} {v:.2f}" for k, v in r["contacts_per_world"].items())
    print(f"{env_name:6s} {r['primitive']:9s} | niter mean {r['niter_mean']:.2f} max/world "
          f"{r['niter_max_over_worlds']:.2f} at cap {r['steps_at_cap']:5.1%} | nefc mean "
          f"{r['nefc_mean']:6.1f} max/world {r['nefc_max_over_worlds']:6.1f} | broadphase "
          f"{r['broadphase_per_world']:5.2f} | contacts/world {con}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--env", nargs="+", default=["cubes", "shapes"], choices=["cubes", "shapes"])
    p.add_argument("--nworld", type=int, default=16)
    p.add_argument("--table", type=int, default=2, help="primitives at blocks lying apart")
    p.add_argument("--policy-steps", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="clutter_probe.json")
    args = p.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    result = dict(device=args.device, nworld=args.nworld, envs={})
    for name in args.env:
        result["envs"][name] = probe(name, args)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
