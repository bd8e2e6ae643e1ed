"""Experts and data policies in real MJWarp physics (CPU): one world per task, all in lockstep."""

from __future__ import annotations

import numpy as np
import pytest

from sim.env import BatchedEnv, EnvConfig
from sim.experts import make_policy
from sim.tasks import TASKS, goal_reached, zero_shot_reached


def _run_tasks(env_name: str, seed: int) -> dict[str, bool]:
    """Run the optimal expert of every task of ``env_name``, one world per task."""
    tasks = list(TASKS[env_name].values())
    env = BatchedEnv(EnvConfig(env=env_name, nworld=len(tasks), seed=seed))
    policies = [make_policy("optimal", t, env.kinds, 1, np.random.default_rng(seed + i))
                for i, t in enumerate(tasks)]
    solved = np.zeros(len(tasks), bool)
    steps = np.zeros(len(tasks), int)
    limits = np.array([t.max_actions for t in tasks])
    while True:
        active = ~solved & (steps < limits)
        if not active.any():
            break
        pos, quat = env.object_poses()
        xy = np.concatenate([p.act(pos[i:i + 1], quat[i:i + 1], env.held[i:i + 1])
                             for i, p in enumerate(policies)])
        result = env.step(xy, active=active)
        assert not result.unstable.any()
        steps += active
        pos, quat = env.object_poses()
        for i, t in enumerate(tasks):
            solved[i] |= bool(goal_reached(t, env.kinds, pos[i:i + 1], quat[i:i + 1],
                                           env.held[i:i + 1])[0])
    return {t.name: bool(s) for t, s in zip(tasks, solved, strict=True)}


def test_optimal_expert_solves_every_cubes_task():
    solved = _run_tasks("cubes", seed=11)
    assert all(solved.values()), solved


@pytest.mark.slow
def test_optimal_expert_solves_shapes_tasks():
    solved = _run_tasks("shapes", seed=12)
    assert sum(solved.values()) >= 15, solved


@pytest.mark.slow
@pytest.mark.parametrize("seed", [5])
def test_cubes_data_policy_never_reaches_a_zero_shot_goal(seed: int):
    task = TASKS["cubes"]["stack4"]
    env = BatchedEnv(EnvConfig(env="cubes", nworld=4, seed=seed))
    policy = make_policy("data", task, env.kinds, env.nworld, np.random.default_rng(seed))
    pos0, _ = env.object_poses()
    picked = 0
    for _ in range(10):
        pos, quat = env.object_poses()
        result = env.step(policy.act(pos, quat, env.held))
        picked += int(result.held.any(axis=1).sum())
        pos, quat = env.object_poses()
        assert not zero_shot_reached("cubes", env.kinds, pos, quat, env.held).any()
    assert picked > 0
    assert np.abs(env.object_poses()[0] - pos0).max() > 0.03
