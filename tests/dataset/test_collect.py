"""Collection in this process: shard plans, transition shards, evaluation sets (ranking sets:
tests/dataset/test_ranking.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dataset.collect import run_collection
from dataset.format import DatasetError, open_dataset
from dataset.jobs import CollectConfig, plan_shards, shard_seeds, validate
from sim.config import ConfigError
from sim.env import BatchedEnv, EnvConfig
from sim.observation import FactoredObserver


def test_shards_have_fixed_sizes_and_seeds():
    cfg = validate(CollectConfig(transitions=10, shard_size=4))
    assert [(j.index, j.target) for j in plan_shards(cfg)] == [(0, 4), (1, 4), (2, 2)]
    assert shard_seeds(0, 1, 3) == shard_seeds(0, 1, 3)
    assert len({tuple(shard_seeds(0, i, 2)) for i in range(50)}) == 50
    assert shard_seeds(1, 0, 2) != shard_seeds(0, 0, 2)
    auto = validate(CollectConfig(transitions=10, worlds=1000))
    assert auto.shard_size == 10_000  # one longest Cubes episode (10 actions) per world
    one_task = validate(CollectConfig(env="shapes", tasks=("1b1b1r",), transitions=10,
                                      worlds=1000))
    assert one_task.shard_size == 6_000  # 1b1b1r: at most 6 actions


@pytest.mark.parametrize(("kwargs", "needle"), [
    (dict(), "exactly one size"),
    (dict(transitions=5, episodes=5), "exactly one size"),
    (dict(policy="optimal", transitions=5), "--episodes"),
    (dict(kind="ranking", transitions=5), "--examples"),
    (dict(transitions=5, tasks=("wall",)), "not in the cubes train tasks"),
    (dict(transitions=5, env="blocks"), "unknown env"),
    (dict(transitions=0), ">= 1"),
    (dict(kind="ranking", examples=2, eps=(0.0,)), "eps"),
    (dict(kind="ranking", examples=2, candidates=1), "candidates"),
    (dict(transitions=5, policy_threads=0), "policy threads must be >= 1"),
    (dict(transitions=5, timestep=0.0), "timestep must be > 0"),
])
def test_bad_configs_are_named(kwargs, needle):
    with pytest.raises(ConfigError, match=needle):
        validate(CollectConfig(**kwargs))


def test_transition_shard_holds_exact_count_of_recorded_frames(tmp_path):
    cfg = CollectConfig(env="cubes", split="train", policy="data", transitions=3, worlds=2,
                        seed=3, out=str(tmp_path / "d"))
    summary = run_collection(cfg, progress=False)
    ds = open_dataset(tmp_path / "d")
    assert ds.num_transitions == 3 and summary["counts"]["transitions"] == 3
    assert ds.tasks == ["stack4"] and ds.manifest["config"]["seed"] == 3
    assert json.loads((tmp_path / "d" / "config.json").read_text())["transitions"] == 3
    assert set(summary["stage_seconds"]) == {"physics", "render", "crops", "policy", "write",
                                             "other"}
    seconds = summary["stage_seconds"]
    assert summary["bottleneck"] == max(seconds, key=seconds.get)
    assert summary["transitions_per_s"] > 0
    assert summary["stats"]["truncated_episodes"] == 1
    f = ds.load_frames()
    assert len(f) == 4 and f.done.tolist() == [False, False, False, True]
    assert f.step.tolist() == [0, 1, 2, 3] and torch.isnan(f.action[-1]).all()
    # is_place is what the hand held before the action; the first frame lies on the table.
    assert f.action[:-1, 2].tolist() == f.in_hand[:-1].any(dim=1).float().tolist()
    assert torch.allclose(f.positions[0, :, 2], torch.full((6,), 0.015), atol=1e-3)
    # The first frame is the observation of a fresh env with the shard's seed.
    env = BatchedEnv(EnvConfig(env="cubes", nworld=2, seed=shard_seeds(3, 0, 3)[0]))
    state = FactoredObserver(env).observe()
    pos = torch.as_tensor(env.object_poses()[0], dtype=torch.float32)
    w = int(torch.argmin((pos - f.positions[0]).abs().flatten(1).max(1).values))
    assert torch.allclose(pos[w], f.positions[0], atol=1e-6)
    obs = f.observations(torch.tensor([0]))[0]
    assert (obs - state.images[w]).abs().max() <= 1 / 510 + 1e-5
    assert ds.preview(0) is not None


def test_a_budget_covering_every_worlds_episode_cuts_the_running_ones(tmp_path):
    """23 transitions in 2 worlds, at least one longest stack4 episode (10 actions) per world:
    the shard ends at the first step whose recorded transitions reach the budget, keeping the
    running episodes cut there instead of discarding them (dataset.transitions)."""
    cfg = CollectConfig(transitions=23, worlds=2, seed=3, preview_frames=0,
                        out=str(tmp_path / "d"))
    stats = run_collection(cfg, progress=False)["stats"]
    f = open_dataset(tmp_path / "d").load_frames()
    lengths = [int((f.episode == e).sum()) - 1 for e in torch.unique(f.episode)]
    assert sum(lengths) == 23
    # Every world's first episode is whole (to the action limit: the data policy missed the
    # goal); their second ones, running when the budget was reached after 12 steps, are kept in
    # world order, the last one cut to the remaining transition; one simulated one is left.
    assert lengths[:2] == [10, 10] and not f.goal.any()
    assert lengths[2:] == [2, 1]
    assert stats["primitives"] == 2 * 12 and stats["discarded_transitions"] == 1
    assert stats["truncated_episodes"] == 2 and stats["episodes_attempted"] == 2


def test_policy_threads_reach_the_runner_and_leave_the_data_unchanged(tmp_path, monkeypatch):
    """Four Shapes worlds (four tasks: four policy groups) with 1 and 2 policy threads: the
    runner gets the policy threads, not the physics threads, and the shards are identical."""
    import dataset.collect

    seen = []

    def spy(*args):
        seen.append(args[-1])
        return shard_runner(*args)

    shard_runner = dataset.collect.shard_runner
    monkeypatch.setattr(dataset.collect, "shard_runner", spy)
    arrays = []
    for n in (1, 2):
        out = tmp_path / f"p{n}"
        run_collection(CollectConfig(env="shapes", transitions=8, worlds=4, threads=1,
                                     policy_threads=n, preview_frames=0, out=str(out)),
                       progress=False)
        ds = open_dataset(out)
        arrays.append(ds.read_shard(0, ("positions", "action", "in_hand")))
    assert seen == [1, 2]
    for key in arrays[0]:  # NaN actions (episode ends) compare equal here
        np.testing.assert_array_equal(arrays[0][key], arrays[1][key], err_msg=key)


def test_timestep_reaches_the_worlds_with_each_phase_duration_kept(tmp_path):
    """``timestep`` sets the physics step of the collection's worlds and scales the schedule:
    the dataset records it, and a primitive still lasts 0.96 s (each phase to half a step)."""
    from dataset.collect import simulator
    from sim.env import Schedule

    cfg = CollectConfig(transitions=4, worlds=2, timestep=0.003, preview_frames=0,
                        out=str(tmp_path / "d"))
    env, _ = simulator(cfg, "cpu", 1)
    assert env.mj_model.opt.timestep == pytest.approx(0.003)
    assert env.config.schedule == Schedule.at_timestep(0.003)
    for n, n0 in zip(env.config.schedule.segments(), Schedule().segments(), strict=True):
        assert abs(n * 0.003 - n0 * 0.002) <= 0.0015
    run_collection(cfg, progress=False)
    assert open_dataset(tmp_path / "d").manifest["config"]["timestep"] == 0.003


def test_evaluation_set_keeps_goal_reaching_episodes(tmp_path):
    cfg = CollectConfig(env="shapes", split="zero_shot", tasks=("1b1r",), policy="optimal",
                        episodes=2, worlds=2, preview_frames=0, out=str(tmp_path / "e"))
    summary = run_collection(cfg, progress=False)
    f = open_dataset(tmp_path / "e").load_frames()
    assert summary["counts"]["episodes"] == 2 and len(torch.unique(f.episode)) == 2
    assert f.goal[f.done].all() and not f.goal[~f.done].any()
    assert summary["stats"]["episodes_success"] == 2


def test_resume_with_other_settings_is_refused(tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / "stray.txt").write_text("x")
    with pytest.raises(DatasetError, match="not empty"):
        run_collection(CollectConfig(transitions=2, out=str(out)), progress=False)
