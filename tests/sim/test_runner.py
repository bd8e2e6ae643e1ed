"""The episode runner (sim.runner) on real CPU physics: episode ends, masked resets, exact
episode counts, thread-count independence and the factored view a policy can ask for."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sim.env import BatchedEnv, EnvConfig
from sim.observation import FactoredObserver
from sim.runner import (
    EpisodeRunner,
    PolicyGroup,
    ReplayPolicy,
    StatePolicy,
    WorldView,
    expert_policies,
    policy_groups,
)
from sim.tasks import get_task, goal_checks

STACK4 = get_task("cubes", "stack4")


class _Recorder:
    """A policy that plays fixed actions and records its resets and what it was shown."""

    def __init__(self, xy: np.ndarray, observe: bool = False) -> None:
        self.xy, self.observe = np.asarray(xy, float), observe
        self.resets: list[np.ndarray | None] = []
        self.views: list = []

    def reset(self, mask=None) -> None:
        self.resets.append(None if mask is None else np.array(mask))

    def act(self, view: WorldView) -> np.ndarray:
        self.views.append(view.observation() if self.observe else view)
        return np.tile(self.xy, (len(view.worlds), 1))


def _three_stacked(env: BatchedEnv) -> np.ndarray:
    """Block poses with cubes 0-2 stacked at (0.5, 0.05) and the rest apart on the table."""
    qpos = np.zeros((env.nobj, 7))
    qpos[:, 3] = 1.0
    qpos[:, :3] = [[0.5, 0.05, 0.015], [0.5, 0.05, 0.045], [0.5, 0.05, 0.075],
                   [0.40, -0.08, 0.015], [0.60, -0.08, 0.015], [0.50, -0.10, 0.015]]
    return np.repeat(qpos[None], env.nworld, axis=0)


def test_policy_groups_split_each_task_in_chunks():
    groups = policy_groups(np.array([0] * 130 + [1] * 3), 2)
    assert [(g.task, len(g.worlds)) for g in groups] == [(0, 44), (0, 43), (0, 43), (1, 3)]
    assert np.array_equal(np.concatenate([g.worlds for g in groups]), np.arange(133))
    assert [len(g.worlds) for g in policy_groups(np.array([1, 0, 1, 0]), 2, chunk=1)] == [1] * 4


def test_episodes_end_at_the_limit_and_their_count_is_exact():
    env = BatchedEnv(EnvConfig(nworld=2, seed=1))
    policy = _Recorder([0.645, 0.145])  # a corner no block reaches: never a goal
    runner = EpisodeRunner(env, [STACK4], [policy], episodes=3, max_actions=2)
    done = []
    while runner.active.any():
        report = runner.step()
        done += [(int(report.episode[w]), int(report.steps[w]), bool(report.success[w]))
                 for w in np.flatnonzero(report.done)]
        assert not report.unstable.any()
    assert sorted(done) == [(0, 2, False), (1, 2, False), (2, 2, False)]
    assert runner.started == 3
    # World 1 went inactive after its first episode: its arm stayed home from then on.
    assert env.episode_steps.tolist() == [2, 2]
    assert [m.tolist() for m in policy.resets if m is not None] == [[True, False]]


def test_episode_ends_at_the_goal_before_the_limit():
    env = BatchedEnv(EnvConfig(nworld=2, seed=2))
    runner = EpisodeRunner.with_experts(env, [STACK4], "optimal", seed=0, episodes=2)
    runner.reset(block_qpos=_three_stacked(env))
    np.testing.assert_allclose(env.block_qpos(), _three_stacked(env), atol=1e-6)
    assert not runner.goal.any()
    reports = []
    while runner.active.any():
        reports.append(runner.step())
    last = reports[-1]
    assert last.done.all() and last.success.all() and len(reports) == 2 < STACK4.max_actions
    assert last.was_place.all() and not reports[0].was_place.any()


def test_masked_reset_leaves_the_other_worlds_untouched():
    env = BatchedEnv(EnvConfig(nworld=3, seed=4))
    policy = _Recorder([0.5, 0.0])
    runner = EpisodeRunner(env, [STACK4], [policy])
    runner.step()
    before = env.world_qpos()
    start = _three_stacked(env)[:1]
    runner.reset(np.array([False, True, False]), block_qpos=start)
    after = env.world_qpos()
    np.testing.assert_array_equal(after[[0, 2]], before[[0, 2]])
    np.testing.assert_allclose(env.block_qpos()[1], start[0], atol=1e-6)
    assert env.episode_steps.tolist() == [1, 0, 1]
    assert policy.resets[-1].tolist() == [False, True, False]
    assert runner.episode.tolist() == [0, 1, 2]  # a caller's reset starts no counted episode


def _actions(threads: int) -> np.ndarray:
    env = BatchedEnv(EnvConfig(nworld=4, seed=5))
    task_of = np.zeros(4, np.int64)
    groups = policy_groups(task_of, 1, chunk=1)
    rngs = [np.random.default_rng(g) for g in range(len(groups))]
    runner = EpisodeRunner(env, [STACK4], expert_policies("data", env, [STACK4], groups, rngs),
                           groups=groups, threads=threads)
    first = runner.step().action
    return np.stack([first, runner.act(), runner.act()])


def test_thread_count_does_not_change_actions():
    one, two = _actions(1), _actions(2)
    np.testing.assert_array_equal(one, two)
    assert not np.array_equal(one[1], one[2])  # the data policy's draws do differ


def test_goal_checks_merged_over_a_tasks_groups_answer_per_world():
    """Four stack4 worlds in four one-world groups (one check call covers them), towers
    placed in worlds 0 and 2: the runner's goal flags are those of each world alone."""
    env = BatchedEnv(EnvConfig(nworld=4, seed=7))
    groups = policy_groups(np.zeros(4, np.int64), 1, chunk=1)
    runner = EpisodeRunner(env, [STACK4], [_Recorder([0.5, 0.0]) for _ in groups], groups=groups)
    pos, quat = env.object_poses()
    qpos = np.concatenate([pos, quat], axis=-1)
    for w in (0, 2):  # cubes 0-3 stacked at cube 4's old place (clear of the others)
        qpos[w, :4, :2] = pos[w, 4, :2]
        qpos[w, :4, 2] = pos[w, 0, 2] + 0.03 * np.arange(4)
        qpos[w, :4, 3:] = [1.0, 0.0, 0.0, 0.0]
        qpos[w, 4, :2] = pos[w, 4, :2] + [0.0, 0.12 if pos[w, 4, 1] < 0 else -0.12]
    runner.reset(block_qpos=qpos)
    pos, quat = env.object_poses()
    alone = [goal_checks(STACK4, env.kinds, pos[w:w + 1], quat[w:w + 1], env.held[w:w + 1])[0][0]
             for w in range(4)]
    assert runner.goal.tolist() == alone == [True, False, True, False]


def test_policies_can_see_the_factored_observation_of_their_worlds():
    env = BatchedEnv(EnvConfig(nworld=2, seed=6))
    observer = FactoredObserver(env)
    groups = [PolicyGroup(0, np.array([0])), PolicyGroup(0, np.array([1]))]
    policies = [_Recorder([0.5, 0.0], observe=True) for _ in groups]
    runner = EpisodeRunner(env, [STACK4], policies, groups=groups, observer=observer)
    runner.act()
    full = observer.observe()
    for w, p in enumerate(policies):
        (seen,) = p.views
        assert seen.images.shape == (1, env.nobj, 14, 18, 18)
        torch.testing.assert_close(seen.images, full.images[w:w + 1])
    assert runner.camera_frames == 2 * 4  # rendered once for both groups


def test_replays_run_to_the_action_limit():
    env = BatchedEnv(EnvConfig(nworld=2, seed=7))
    xy = np.array([[[0.645, 0.145]] * 2, [[0.355, -0.145]] * 2])
    runner = EpisodeRunner(env, [STACK4], [ReplayPolicy(xy)], episodes=2, max_actions=2,
                           fixed_length=True)
    reports = [runner.step(), runner.step()]
    assert not reports[0].done.any() and reports[1].done.all() and not runner.active.any()
    np.testing.assert_array_equal(reports[1].action, xy[:, 1])


def test_a_runner_needs_one_policy_per_group():
    env = BatchedEnv(EnvConfig(nworld=2))
    with pytest.raises(ValueError, match="policy groups"):
        EpisodeRunner(env, [STACK4], [StatePolicy(None), StatePolicy(None)])
