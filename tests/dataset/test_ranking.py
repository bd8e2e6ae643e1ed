"""The paper's action-ranking protocol (dataset/ranking.py): every action of a copy perturbed
within eps, copies that still reach the goal drawn again, only the plan's pick/place flags
stored; the shared Cubes set (tests/conftest.py) in the default tier, fresh physics in the slow
one."""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import asdict

import numpy as np
import pytest

from dataset.format import META_KEYS, RANKING_FIELDS, DatasetError, DatasetWriter, open_dataset
from dataset.jobs import CollectConfig, ShardJob
from dataset.ranking import (
    correct_sequences,
    failing_copies,
    keep_failures,
    perturb,
    ranking_shard,
    replay_env,
    simulate,
)
from sim.blocks import WORKSPACE_HI, WORKSPACE_LO
from sim.env import BatchedEnv, EnvConfig
from sim.observation import FactoredObserver
from sim.runner import EpisodeRunner
from sim.tasks import default_kinds, get_task, goal_reached


def test_perturb_moves_every_action_by_a_nonzero_amount_within_eps():
    rng = np.random.default_rng(0)
    xy = rng.uniform(WORKSPACE_LO, WORKSPACE_HI, (2000, 2))
    xy[:10] = WORKSPACE_LO  # on the edge: clipped moves get shorter (or vanish), never longer
    for eps in (0.01, 0.08):
        moved = np.linalg.norm(perturb(xy, eps, rng) - xy, axis=-1)
        assert (moved <= eps + 1e-12).all() and (moved[10:] > 0).all()
        assert moved[10:].max() > 0.95 * eps and np.median(moved[10:]) < 0.6 * eps  # ~U[0, eps)
    out = perturb(xy, 0.08, rng)
    assert (out >= WORKSPACE_LO).all() and (out <= WORKSPACE_HI).all()
    angles = np.arctan2(*(perturb(xy, 0.01, rng) - xy)[10:].T[::-1])
    assert np.histogram(angles, bins=4, range=(-np.pi, np.pi))[0].min() > 400  # any direction


def test_keep_failures_keeps_the_first_draw_that_missed_the_goal():
    draws = [(0, 0, 1), (0, 0, 2), (0, 0, 1), (1, 1, 1), (0, 0, 2), (0, 0, 1)]
    goal = np.array([True, False, False, True, False, False])
    unstable = np.array([False, True, False, False, False, False])
    first, rejected = keep_failures(draws, goal, unstable)
    assert first == {(0, 0, 1): 2, (0, 0, 2): 4}  # (1, 1, 1) reached the goal: drawn again
    assert rejected == {("reached_goal", 0): 1, ("reached_goal", 1): 1, ("unstable", 0): 1}


def _no_quat(n: int, nobj: int) -> tuple[np.ndarray, np.ndarray]:
    quat = np.zeros((n, nobj, 4))
    quat[..., 0] = 1.0
    return quat, np.zeros((n, nobj), bool)


def test_shared_ranking_set_follows_the_protocol(ranking_set):
    """2 examples of ``wall`` (one correct sequence, eps 3 and 6 cm), 1 + 2 candidates each."""
    ds = open_dataset(ranking_set)
    assert ds.kind == "ranking" and ds.tasks == ["wall"] and ds.num_examples == 2
    raw = ds.read_shard(0)
    assert set(raw) == set(RANKING_FIELDS)  # no executed-outcome arrays
    actions = raw["actions"]
    assert actions.shape == (2, 3, get_task("cubes", "wall").max_actions, 3)
    assert raw["eps"].tolist() == [pytest.approx(0.03), pytest.approx(0.06)]
    steps = ~np.isnan(actions[:, :, :, 0])
    assert (steps == steps[:, :1]).all() and steps[:, :, :2].all()
    flags = actions[:, :, :, 2]
    np.testing.assert_array_equal(flags, np.broadcast_to(flags[:, :1], flags.shape))
    n = int(steps[0, 0].sum())  # the whole optimal episode, pick / place alternating
    assert flags[0, 0, :n].tolist() == [0.0, 1.0] * (n // 2)
    moved = np.linalg.norm(actions[:, 1:, :n, :2] - actions[:, :1, :n, :2], axis=-1)
    assert (moved > 0).all() and (moved <= raw["eps"][:, None, None] + 1e-6).all()
    np.testing.assert_array_equal(actions[0, 0], actions[1, 0])  # one correct sequence
    assert not raw["start_in_hand"].any()
    quat, held = _no_quat(2, 6)
    task, kinds = get_task("cubes", "wall"), default_kinds("cubes")
    assert goal_reached(task, kinds, raw["goal_positions"].astype(float), quat, held).all()
    assert not goal_reached(task, kinds, raw["start_positions"].astype(float), quat, held).any()
    stats = json.loads((ranking_set / "summary.json").read_text())["stats"]
    assert stats["eps_0.03_draws"] >= 2 and stats["eps_0.06_draws"] >= 2
    r = ds.load_ranking()
    assert r.actions.shape == actions.shape and r.actions[..., :2].nan_to_num().abs().max() <= 1


def test_padding_rows_must_be_whole_and_trailing(ranking_set, tmp_path):
    ds = open_dataset(ranking_set)
    raw, meta = ds.read_shard(0), {k: ds.manifest[k] for k in META_KEYS}
    padded = raw["actions"].copy()
    padded[:, :, -3:] = np.nan
    DatasetWriter(tmp_path / "ok", meta).write_shard(0, {**raw, "actions": padded})
    assert open_dataset(tmp_path / "ok").load_ranking().actions[:, :, -3:].isnan().all()
    middle = padded.copy()
    middle[0, 1, 3] = np.nan  # a gap before the last action
    partial = padded.copy()
    partial[0, 1, 3, 0] = np.nan  # half a row
    for i, bad in enumerate((middle, partial)):
        with pytest.raises(DatasetError, match="whole NaN rows after"):
            DatasetWriter(tmp_path / f"bad{i}", meta).write_shard(0, {**raw, "actions": bad})


@pytest.mark.slow
def test_copies_are_redrawn_until_they_miss_the_goal():
    """Shapes ``1b1r`` (two actions): at eps 2 cm most copies still build it and are drawn
    again; every copy kept misses the goal when played from the start state, the correct
    sequence reaches it, and the set pads the sequences to the task's action limit."""
    task = get_task("shapes", "1b1r")
    env = BatchedEnv(EnvConfig(env="shapes", nworld=2))
    runner = EpisodeRunner.with_experts(env, [task], "optimal", seed=1,
                                        observer=FactoredObserver(env))
    stats: dict = defaultdict(int)
    seqs = correct_sequences(runner, 1, stats)
    assert len(seqs) == 1 and len(seqs[0].xy) == 2 and seqs[0].place.tolist() == [False, True]
    assert not seqs[0].start["in_hand"].any()
    cfg = CollectConfig(env="shapes", split="zero_shot", kind="ranking", examples=1,
                        eps=(0.02,), candidates=5)
    kept = failing_copies(cfg, runner, seqs, [(0, 0)], np.random.default_rng(2), stats)
    assert sorted(kept) == [(0, 0, c) for c in range(1, 5)]
    assert stats["eps_0.02_redrawn_reached_goal"] > 0 and stats["correct_not_reproduced"] == 0
    worlds = [(0, seqs[0].xy)] + [(0, xy) for xy in kept.values()]
    goal, unstable, final = simulate(replay_env(env, len(worlds)), runner, seqs, worlds)
    assert goal.tolist() == [True, False, False, False, False] and not unstable.any()
    np.testing.assert_allclose(final[0], seqs[0].goal["positions"][0], atol=1e-3)
    for xy in kept.values():
        moved = np.linalg.norm(xy - seqs[0].xy, axis=-1)
        assert (moved > 0).all() and (moved <= 0.02).all()
    arrays, _ = ranking_shard(cfg, ShardJob(0, 1, asdict(cfg)), runner, noise_seed=3)
    actions = arrays["actions"]
    assert actions.shape == (1, 5, task.max_actions, 3) and np.isnan(actions[0, :, 2:]).all()
    assert (actions[0, :, :2, 2] == [0.0, 1.0]).all()  # the plan's flags on every candidate
