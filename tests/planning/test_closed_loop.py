"""Closed-loop planning in the simulator with the oracle: stack4 (Algorithm 1) and a Shapes
roof (Algorithm 2) are built, success means goal and rest, and a decision split over two Ray
workers chooses exactly the unsharded action."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cluster.driver import WorkerPool, plan_workers
from cluster.runtime import shutdown_ray
from planning.closed_loop import (
    REACH_MARGIN,
    REASONS,
    PlannerPolicy,
    blocks_at_rest,
    buildable,
    expert_goals,
    local_decider,
    plan_round,
    within_reach,
)
from planning.evaluate import (
    ModelSpec,
    load_model,
    oracle_pick_radius,
    resolve_tasks,
    search_heuristic,
)
from planning.grid_workers import ShardedDecider, grid_ranges
from planning.oracle import OracleModel, OracleObservation
from planning.search import Decision, Goal, SearchConfig, decide, encode_goal
from planning.summary import blocks_outside, repeated_actions, task_summary, wilson
from sim.blocks import BlockType
from sim.config import ConfigError
from sim.env import BatchedEnv, EnvConfig
from sim.tasks import get_task, goal_reached

GRID = 50


def test_oracle_builds_stack4_in_the_simulator() -> None:
    """(~8 s on 2 CPU cores with plain MuJoCo.) Two worlds: goals from the expert twin, then the
    oracle planner in physics."""
    env = BatchedEnv(EnvConfig(nworld=2, seed=1))
    task = get_task("cubes", "stack4")
    qpos = env.sample_placements(2)
    active = np.ones(2, bool)
    goals = expert_goals(env, task, qpos, active, seed=0, observer=None, oracle=True)
    assert goals.ok.all() and (goals.actions == 6).all()
    assert sorted(goals.order[0].tolist()) == sorted(set(goals.order[0].tolist()))
    model = OracleModel(pick_radius=oracle_pick_radius(GRID))
    cfg = SearchConfig(grid=GRID, heuristic="interchangeable")
    result = plan_round(env, task, model, local_decider(model), cfg, qpos, goals, active, None,
                        keep_heatmap=True)
    assert [e["reason"] for e in result.episodes] == ["success", "success"]
    pos, quat = env.object_poses()
    assert goal_reached(task, env.kinds, pos, quat, env.held).all() and blocks_at_rest(env).all()
    for e in result.episodes:
        assert e["actions"] == len(e["heuristic"]) == len(e["chosen"]) <= 8
        assert e["heuristic"][-1] < 1.0 and e["disagreement"] == [0.0] * e["actions"]
        np.testing.assert_allclose(np.sort(np.asarray(e["final_positions"])[:, 2])[-1],
                                   0.105, atol=0.005)  # top cube of a 4-stack
        assert e["final_held"] == [False] * env.nobj and blocks_outside(e) == 0
    assert result.heatmap.shape == (GRID, GRID) and len(result.latencies) >= 6
    assert set(REASONS) >= {e["reason"] for e in result.episodes}


def test_oracle_builds_a_shapes_structure_with_algorithm_2() -> None:
    """(~8 s on 2 CPU cores.) The sequential heuristic in physics: goals and the placement order
    from the expert twin, then the oracle planner builds 2b2r (a roof on two cubes side by side)
    in two worlds."""
    env = BatchedEnv(EnvConfig(env="shapes", nworld=2, seed=2))
    task = get_task("shapes", "2b2r")
    qpos = env.sample_placements(2)
    active = np.ones(2, bool)
    goals = expert_goals(env, task, qpos, active, seed=0, observer=None, oracle=True)
    assert goals.ok.all()
    model = OracleModel(pick_radius=oracle_pick_radius(GRID))
    cfg = SearchConfig(grid=GRID, heuristic=search_heuristic("shapes", "fwm"))
    assert cfg.heuristic == "sequential"
    result = plan_round(env, task, model, local_decider(model), cfg, qpos, goals, active, None)
    assert [e["reason"] for e in result.episodes] == ["success", "success"]
    pos, quat = env.object_poses()
    assert goal_reached(task, env.kinds, pos, quat, env.held).all() and blocks_at_rest(env).all()
    for e, n in zip(result.episodes, goals.actions, strict=True):
        assert e["actions"] <= n + 4 and e["heuristic"][-1] < 1.0


def test_blocks_within_reach_and_whether_the_task_can_still_be_built() -> None:
    """A block is within reach in the hand, or on the table within REACH_MARGIN of the
    workspace; a task is buildable while every kind it uses has as many blocks within reach as
    it has parts of that kind."""
    edge = 0.65 + REACH_MARGIN
    pos = np.tile([0.5, 0.0, 0.015], (2, 6, 1))
    pos[0, 0, 0], pos[0, 1, 1], pos[0, 2, 2] = edge - 1e-3, -0.15 - REACH_MARGIN + 1e-3, 0.002
    pos[1, :3, 0] = edge + 1e-3  # three cubes past the margin ...
    pos[1, 3, 2] = -0.05  # ... and one below the table top
    held = np.zeros((2, 6), bool)
    held[1, 0] = True  # held: within reach wherever it is
    reach = within_reach(pos, held)
    assert reach[0].all() and reach[1].tolist() == [True, False, False, False, True, True]
    cubes = (BlockType.CUBE,) * 6
    assert buildable(get_task("cubes", "stack4"), cubes, reach).tolist() == [True, False]
    reach[1, 1] = True  # a fourth cube back within reach
    assert buildable(get_task("cubes", "stack4"), cubes, reach).all()
    shapes = (BlockType.CUBE,) * 4 + (BlockType.BRICK,) * 2 + (BlockType.TRIANGLE,
                                                              BlockType.ROOF)
    task = get_task("shapes", "2b2r")  # two cubes and a roof
    reach = np.ones((3, 8), bool)
    reach[1, 7] = False  # the only roof out of reach
    reach[2, :3] = False  # one cube of four left
    assert buildable(task, shapes, reach).tolist() == [True, False, False]


def test_reach_margin_matches_picks_at_the_workspace_edge() -> None:
    """(~2 s.) A pick at the workspace's edge holds a cube 1 cm past it, and none just past
    REACH_MARGIN, aligned or turned 45° (in x and in y): what within_reach assumes."""
    env = BatchedEnv(EnvConfig(nworld=6, seed=0))
    q = env.sample_placements(6)
    q[:, :, 3:] = [1.0, 0.0, 0.0, 0.0]
    q[:, 1:, :3] = [[0.40 + 0.05 * (k % 3), 0.1 * (k // 3) - 0.1, 0.015] for k in range(5)]
    past = [0.01, REACH_MARGIN + 0.005, REACH_MARGIN + 0.005] * 2
    xy = np.array([[0.65, 0.0]] * 3 + [[0.5, 0.15]] * 3)
    q[:, 0, :3] = np.c_[xy, np.full(6, 0.015)]
    q[:3, 0, 0] += past[:3]
    q[3:, 0, 1] += past[3:]
    q[[2, 5], 0, 3:] = [np.cos(np.pi / 8), 0.0, 0.0, np.sin(np.pi / 8)]
    env.reset(block_qpos=q)
    held = env.step(xy).held[:, 0]
    assert held.tolist() == [True, False, False, True, False, False]


def test_an_episode_with_too_few_blocks_within_reach_ends_out_of_reach() -> None:
    """(~1 s on 2 CPU cores.) The goal is built from a placement with two of six cubes past the
    margin; the planner then starts from one with three past it: after its first action the
    episode ends as ``out_of_reach`` instead of running to the budget."""
    env = BatchedEnv(EnvConfig(nworld=1, seed=3))
    task = get_task("cubes", "stack4")
    qpos = env.sample_placements(1)
    qpos[0, :2, :3] = [[0.72, -0.05, 0.015], [0.72, 0.05, 0.015]]
    goals = expert_goals(env, task, qpos, np.ones(1, bool), seed=0, observer=None, oracle=True)
    assert goals.ok.all()
    qpos[0, 2, :3] = [0.45, 0.22, 0.015]
    model = OracleModel(pick_radius=oracle_pick_radius(GRID))
    cfg = SearchConfig(grid=GRID, heuristic="interchangeable")
    result = plan_round(env, task, model, local_decider(model), cfg, qpos, goals,
                        np.ones(1, bool), None)
    (e,) = result.episodes
    assert e["reason"] == "out_of_reach" and not e["success"] and e["actions"] == 1
    assert blocks_outside(e) >= 3 and "out_of_reach" in REASONS


def _states(seed: int) -> tuple[OracleObservation, OracleObservation, torch.Tensor]:
    """Three worlds of six cubes (one holding cube 2) and goals that stack some of them."""
    g = np.random.default_rng(seed)
    pos = np.zeros((3, 6, 3))
    pos[..., 0] = g.uniform(0.37, 0.63, (3, 6))
    pos[..., 1] = g.uniform(-0.13, 0.13, (3, 6))
    pos[..., 2] = 0.015
    held = np.zeros((3, 6), bool)
    held[1, 2] = True
    goal = pos.copy()
    goal[:, 1, :2] = goal[:, 0, :2]
    goal[:, 1, 2] = 0.045
    quat = torch.tensor([1.0, 0, 0, 0]).expand(3, 6, 4)
    kinds = (BlockType.CUBE,) * 6

    def obs(p, h):
        return OracleObservation(torch.as_tensor(p), quat, kinds, torch.as_tensor(h))

    return obs(pos, held), obs(goal, np.zeros_like(held)), torch.as_tensor(held.any(1))


def test_grid_sharded_over_two_ray_workers_chooses_the_unsharded_actions() -> None:
    spec = ModelSpec("oracle", "cubes", 0.25, (3,), "cpu", "fp32", 20, False)
    model = load_model(spec)
    assert model.members == 3
    plan = plan_workers(2, device="cpu")
    try:
        with WorkerPool(plan) as pool:
            sharded = ShardedDecider(pool, spec, 2)
            for seed in range(3):
                for heuristic in ("interchangeable", "l2"):
                    obs, goal_obs, holding = _states(seed)
                    goal = encode_goal(model, goal_obs)
                    cfg = SearchConfig(grid=20, heuristic=heuristic, keep_grid=True)
                    ref = decide(model, obs, goal, holding, cfg)
                    got = sharded(obs, goal, holding, cfg)
                    assert torch.equal(got.index, ref.index)
                    assert torch.equal(got.value, ref.value)
                    assert torch.equal(got.member_values, ref.member_values)
                    assert torch.equal(got.grid_values, ref.grid_values)
    finally:
        if plan.embedded:
            shutdown_ray()


def test_grid_ranges_cover_the_grid() -> None:
    assert grid_ranges(10, 3) == [(0, 3), (3, 7), (7, 10)]
    assert grid_ranges(2, 4) == [(0, 1), (1, 2)]


def test_tasks_splits_and_grammar_strings() -> None:
    assert [t.name for t in resolve_tasks("cubes", ("train",))] == ["stack4"]
    assert len(resolve_tasks("shapes", ("all",))) == 16
    custom = resolve_tasks("shapes", ("2b2b1l1r",))[0]
    assert custom.split == "zero_shot" and custom.nparts == 6
    with pytest.raises(ConfigError, match="cannot build '1l1l1l1r'"):
        resolve_tasks("shapes", ("1l1l1l1r",))
    with pytest.raises(ConfigError, match="unknown shapes task '3b'"):
        resolve_tasks("shapes", ("3b",))
    with pytest.raises(ConfigError, match="unknown cubes task 'tower9'"):
        resolve_tasks("cubes", ("tower9",))
    assert search_heuristic("cubes", "fwm") == "interchangeable"
    assert search_heuristic("shapes", "fwm") == "sequential"
    assert search_heuristic("shapes", "l2") == "l2"


def test_wilson_interval() -> None:
    lo, hi = wilson(95, 100)
    assert lo == pytest.approx(0.8882, abs=1e-3) and hi == pytest.approx(0.9785, abs=1e-3)
    assert wilson(0, 0) == (0.0, 1.0)
    assert wilson(0, 10)[0] == pytest.approx(0.0) and wilson(10, 10)[1] == pytest.approx(1.0)


def test_task_summary_counts_repeated_actions_of_planned_episodes() -> None:
    again = dict(task="t", success=False, reason="budget", actions=4, disagreement=[0.1],
                 chosen=[[0.5, 0.1], [0.5, 0.1], [0.5, 0.1], [0.4, 0.0]])
    new = dict(task="t", success=True, reason="success", actions=2, disagreement=[0.3],
               chosen=[[0.5, 0.1], [0.4, 0.1]])
    summary = task_summary("train", [again, new, dict(task="t", success=False,
                                                      reason="no_goal")])
    assert repeated_actions(again["chosen"]) == 2 and repeated_actions([]) == 0
    assert summary["mean_repeated_actions"] == 1.0 and summary["episodes"] == 2
    assert summary["mean_disagreement"] == pytest.approx(0.2)


def test_task_summary_counts_episodes_ending_with_blocks_outside_the_workspace() -> None:
    inside = dict(task="t", success=True, reason="success", actions=3,
                  final_positions=[[0.36, -0.14, 0.015], [0.64, 0.149, 0.045]])
    outside = dict(task="t", success=False, reason="budget",
                   final_positions=[[0.714, 0.078, 0.015], [0.5, 0.0, 0.015],
                                    [0.5, -0.151, 0.015], [0.2, 0.3, 0.4]],
                   final_held=[False, False, False, True])  # the hand is outside too
    no_goal = dict(task="t", success=False, reason="no_goal")
    assert [blocks_outside(e) for e in (inside, outside, no_goal)] == [0, 2, 0]
    episodes = [outside, inside, no_goal]
    summary = task_summary("train", episodes)
    assert summary["episodes_with_blocks_outside"] == 1
    assert summary["mean_disagreement"] is None  # no decision recorded: nothing, not NaN


def test_planner_excludes_its_failed_picks_until_a_pick_succeeds() -> None:
    calls = []

    def decider(obs, goal, holding, config, exclude):
        calls.append(None if exclude is None else exclude.clone())
        xy = torch.tensor([[0.50, 0.00], [0.40, 0.10]])[: len(holding)]
        act = torch.cat([xy, holding[:, None].float()], 1)
        zero = torch.zeros(len(holding))
        return Decision(act, torch.zeros(len(holding), dtype=torch.long), zero, zero[None])

    policy = PlannerPolicy(decider, SearchConfig(failed_pick_radius=0.02), (BlockType.CUBE,), True)
    policy.goal, policy.active = Goal(torch.zeros(1, 2, 1, 4)), np.ones(2, bool)

    def act(*held: bool) -> None:
        h = np.array(held)[:, None]
        policy.act(SimpleNamespace(worlds=np.arange(2), pos=np.zeros((2, 1, 3)),
                                   quat=np.tile([1.0, 0, 0, 0], (2, 1, 1)), held=h))

    act(False, False)  # both pick
    act(False, True)  # world 0's pick failed, world 1 now holds (place)
    assert calls[0] is None
    torch.testing.assert_close(calls[1][0], torch.tensor([[0.50, 0.00]], dtype=torch.float64))
    assert calls[1][1].isnan().all()  # a world that holds a block excludes nothing
    act(False, False)  # world 0 failed again; world 1 placed (not a pick: nothing to judge)
    assert calls[2].shape == (2, 2, 2) and calls[2][1].isnan().all()
    act(True, False)  # world 0's pick succeeded: its failures are forgotten; world 1's failed
    assert calls[3][0].isnan().all()
    torch.testing.assert_close(calls[3][1], torch.tensor([[0.40, 0.10]], dtype=torch.float64))
    policy.reset()
    assert not policy.failed and not policy.pending
    off = PlannerPolicy(decider, SearchConfig(), (BlockType.CUBE,), True)
    off.goal, off.active, policy = policy.goal, policy.active, off
    act(False, False)
    act(False, False)
    assert calls[-1] is None  # radius 0: the paper's planner, no exclusion
