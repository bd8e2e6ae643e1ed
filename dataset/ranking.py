"""Action-ranking shards (``kind="ranking"``): the paper's action-sequence ranking (Hits@1, MRR).

The protocol (the paper's Section 5.1, "Action sequence ranking"):

- **The correct sequence** of an example is a whole successful episode of the optimal expert:
  its start state (a fresh placement, hand empty, arm home), every action it took and the
  primitive of each action (pick with an empty hand, place with a held object) — the plan a
  planner executing it knows. Its start and final frames are the example's start and goal.
- **Copies**: for one ``eps`` an example holds ``candidates - 1`` copies (the paper: 10) in
  which *every* action of the correct sequence is moved by ``r (cos θ, sin θ)``, ``r ~ U[0,
  eps)``, ``θ ~ U[0, 2π)`` (:func:`perturb`; clipping to the workspace never lengthens a move).
- **Copies must fail**: every copy is simulated from the start state; one that still reaches
  the task's goal after its last action (or goes unstable) is drawn again. The correct
  sequence is simulated along with them and must reach the goal again (else its examples are
  dropped: ``correct_not_reproduced``).
- **What the model gets** is what a planner would know: the start and goal frames and, per
  candidate, every action's ``(x, y)`` with the *plan's* pick/place flag — the same flags for
  all candidates. Never the primitive the simulator executed for a copy: after a perturbed
  pick that missed, the simulator's next primitive is a pick again, which would tell the model
  which copies failed. ``actions`` is ``(E, C, T, 3)`` with ``T`` the tasks' action limit;
  rows after a sequence's last action are NaN (the evaluator's rollout skips them).
- **Per eps**: the examples of a shard are spread evenly over ``eps`` (example ``i`` of a
  shard has ``eps[i % len(eps)]``); each correct sequence serves one example per eps. An
  example whose copies cannot all be made to fail within ``max_resample`` re-draw rounds is
  replaced by one from a fresh correct sequence and counted (``eps_<eps>_dropped``).

**One batch of worlds**: all sequences of a round — the correct ones and every copy of every
example of the shard — are simulated at once as the worlds of one :class:`sim.env.BatchedEnv`
(sized to the round, kept by the worker between shards) through :class:`sim.runner.EpisodeRunner`
with :class:`sim.runner.ReplayPolicy`, the same code on a CPU and a GPU. A re-draw round fills
the same worlds with draws of the copies still pending (several per copy; the first that fails
is kept), so a round costs one batch of physics however few copies are left.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, replace

import numpy as np

from cluster.driver import report_progress
from dataset.jobs import CollectConfig, ShardJob, frames
from sim.blocks import WORKSPACE_HI, WORKSPACE_LO
from sim.env import BatchedEnv
from sim.runner import EpisodeRunner, ReplayPolicy, policy_groups

BASE_TRIES = 50
"""Optimal episodes of one task that may all fail before a shard gives up on the task."""

MAX_STALLS = 5
"""Sets of fresh correct sequences in a row that may give no example before a shard fails."""

_REPLAY_ENV: list[BatchedEnv] = []
"""This process's replay worlds (at most one batch), reused while the batch size is the same."""

Key = tuple[int, int, int]
"""A copy: (correct sequence, eps index, candidate 1 … C−1)."""


@dataclass
class CorrectSequence:
    """A successful optimal episode: the example's correct action sequence."""

    task: int
    """Index into the runner's tasks."""
    start_qpos: np.ndarray
    """(nobj, 7) block poses at the episode's start (hand empty, arm home)."""
    xy: np.ndarray
    """(T, 2) every action of the episode."""
    place: np.ndarray
    """(T,) the plan's primitive of each action: the hand held an object before it."""
    start: dict[str, np.ndarray]
    """The start frame (one-frame arrays of :func:`dataset.jobs.frames`)."""
    goal: dict[str, np.ndarray]
    """The final frame, where the goal holds."""


def perturb(xy: np.ndarray, eps: float, rng: np.random.Generator) -> np.ndarray:
    """A copy of the actions ``xy`` (T, 2): each moved by a vector of length ~U[0, eps) at an
    angle ~U[0, 2π), clipped to the workspace (a projection: the move only gets shorter)."""
    r = rng.uniform(0.0, eps, len(xy))
    theta = rng.uniform(0.0, 2 * np.pi, len(xy))
    return np.clip(xy + np.c_[r * np.cos(theta), r * np.sin(theta)], WORKSPACE_LO, WORKSPACE_HI)


def _world(frame: dict[str, np.ndarray], w: int) -> dict[str, np.ndarray]:
    """World ``w``'s one-frame arrays."""
    return {k: v[w:w + 1] for k, v in frame.items()}


def correct_sequences(runner: EpisodeRunner, need: int, stats: dict) -> list[CorrectSequence]:
    """``need`` successful episodes of ``runner`` (the optimal expert), from fresh placements,
    with their start and final frames."""
    env, nworld = runner.env, runner.env.nworld
    runner.reset()
    start, qpos = frames(runner, preview=False), env.block_qpos()
    open_ = [(_world(start, w), qpos[w], [], []) for w in range(nworld)]
    out: list[CorrectSequence] = []
    tries: dict[int, int] = defaultdict(int)
    solved: set[int] = set()
    while len(out) < need:
        report = runner.step()
        stats["primitives"] += nworld
        for w in range(nworld):
            open_[w][2].append(report.action[w])
            open_[w][3].append(report.was_place[w])
        if not report.done.any():
            continue
        final = frames(runner, preview=False)
        for w in np.flatnonzero(report.done):
            task = int(runner.task_of[w])
            tries[task] += 1
            if report.success[w]:
                solved.add(task)
                first, q, xy, place = open_[w]
                out.append(CorrectSequence(task, q, np.array(xy), np.array(place), first,
                                           _world(final, w)))
            else:
                stats["correct_failed"] += 1
            if tries[task] >= BASE_TRIES and task not in solved:
                raise RuntimeError(f"task {runner.tasks[task].name}: no successful optimal "
                                   f"episode in {BASE_TRIES} tries; leave it out with --tasks")
        fresh = runner.reset_done()
        start, qpos = frames(runner, preview=False), env.block_qpos()
        for w in np.flatnonzero(fresh):
            open_[w] = (_world(start, w), qpos[w], [], [])
    return out[:need]


def replay_env(like: BatchedEnv, nworld: int) -> BatchedEnv:
    """``nworld`` worlds of ``like``'s scene on its device: this process's one replay batch,
    built once per batch size."""
    cfg = replace(like.config, nworld=nworld)
    if not _REPLAY_ENV or _REPLAY_ENV[0].config != cfg:
        _REPLAY_ENV[:] = [BatchedEnv(cfg)]
    return _REPLAY_ENV[0]


def simulate(env: BatchedEnv, base: EpisodeRunner, seqs: list[CorrectSequence],
             worlds: list[tuple[int, np.ndarray]],
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Play ``worlds[w] = (sequence index, actions (T_w, 2))`` in world ``w`` of ``env`` (one
    entry per world) from that sequence's start state; each world stops after its own last
    action. Returns per world whether the goal held after its last action, whether it went
    unstable, and its block positions (nworld, nobj, 3) there."""
    n = env.nworld
    lengths = np.array([len(xy) for _, xy in worlds])
    actions = np.zeros((n, lengths.max(), 2))
    for w, (_, xy) in enumerate(worlds):
        actions[w, :len(xy)], actions[w, len(xy):] = xy, xy[-1]  # the tail is never played
    task_of = np.array([seqs[s].task for s, _ in worlds])
    groups = policy_groups(task_of, len(base.tasks))
    replay = EpisodeRunner(env, base.tasks, [ReplayPolicy(actions[g.worlds]) for g in groups],
                           task_of=task_of, groups=groups, threads=base.threads, episodes=n,
                           fixed_length=True, timer=base.timer)
    replay.max_actions = lengths  # each world's episode is its own sequence
    replay.reset(block_qpos=np.stack([seqs[s].start_qpos for s, _ in worlds]))
    goal, unstable = np.zeros(n, bool), np.zeros(n, bool)
    final = np.zeros((n, env.nobj, 3))
    while replay.active.any():
        active = replay.active.copy()
        report = replay.step()
        unstable |= report.unstable & active
        goal[report.done] = report.goal[report.done]
        if report.done.any():
            final[report.done] = env.object_poses()[0][report.done]
    return goal, unstable, final


def keep_failures(draws: list[Key], goal: np.ndarray, unstable: np.ndarray,
                  ) -> tuple[dict[Key, int], Counter]:
    """The first draw (index into ``draws``) of every copy that missed the goal and stayed
    stable, and the other draws counted by ``(reason, eps index)``, reason ``reached_goal`` or
    ``unstable``."""
    first: dict[Key, int] = {}
    rejected: Counter = Counter()
    for i, key in enumerate(draws):
        if unstable[i]:
            rejected["unstable", key[1]] += 1
        elif goal[i]:
            rejected["reached_goal", key[1]] += 1
        else:
            first.setdefault(key, i)
    return first, rejected


def failing_copies(cfg: CollectConfig, runner: EpisodeRunner, seqs: list[CorrectSequence],
            examples: list[tuple[int, int]], rng: np.random.Generator, stats: dict,
            ) -> dict[Key, np.ndarray]:
    """Failing copies ``{(sequence, eps index, candidate): actions}`` of every example
    ``(sequence, eps index)`` of ``examples``, each round one batch of worlds: round 0 the
    correct sequences and one draw per copy, later rounds the batch filled with draws of the
    copies still pending. A copy missing after ``max_resample`` rounds (or whose correct
    sequence did not reach the goal again) is left out."""
    keys = [(s, e, c) for s, e in examples for c in range(1, cfg.candidates)]
    env = replay_env(runner.env, len(seqs) + len(keys))
    correct = [(s, seq.xy) for s, seq in enumerate(seqs)]
    draws, kept = keys, {}
    for rnd in range(cfg.max_resample + 1):
        xys = [perturb(seqs[s].xy, cfg.eps[e], rng) for s, e, _ in draws]
        copies = [(k[0], xy) for k, xy in zip(draws, xys, strict=True)]
        worlds = (correct if rnd == 0 else []) + copies
        goal, unstable, _ = simulate(env, runner, seqs, worlds)
        stats["primitives"] += env.nworld * max(len(xy) for _, xy in worlds)
        if rnd == 0:
            lost = set(np.flatnonzero(~goal[:len(seqs)] | unstable[:len(seqs)]).tolist())
            stats["correct_not_reproduced"] += len(lost)
            keys = [k for k in keys if k[0] not in lost]
            goal, unstable = goal[len(seqs):], unstable[len(seqs):]
        first, rejected = keep_failures(draws, goal, unstable)
        for (reason, e), count in rejected.items():
            stats[f"eps_{cfg.eps[e]:g}_redrawn_{reason}"] += count
        for _, e, _ in draws:
            stats[f"eps_{cfg.eps[e]:g}_draws"] += 1
        pending = [k for k in keys if k not in kept]
        kept.update({k: xys[first[k]] for k in pending if k in first})
        pending = [k for k in pending if k not in kept]
        if not pending:
            break
        draws = [pending[i % len(pending)] for i in range(env.nworld)]
    return kept


def _example(cfg: CollectConfig, seq: CorrectSequence, e: int, copies: list[np.ndarray],
             steps: int) -> dict[str, np.ndarray]:
    """One example's arrays: start and goal frames, the candidates (correct first) with the
    plan's pick/place flags, NaN rows after the last action up to ``steps``."""
    actions = np.full((1, cfg.candidates, steps, 3), np.nan, np.float32)
    t = len(seq.xy)
    actions[0, :, :t, :2] = np.stack([seq.xy, *copies])
    actions[0, :, :t, 2] = seq.place
    ex = {f"start_{k}": v for k, v in seq.start.items()}
    ex.update({f"goal_{k}": v for k, v in seq.goal.items()})
    ex.update(actions=actions, eps=np.array([cfg.eps[e]], np.float32),
              task=np.array([seq.task], np.int16))
    return ex


def ranking_shard(cfg: CollectConfig, job: ShardJob, runner: EpisodeRunner, noise_seed: int,
                  ) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays and statistics of ranking shard ``job``; ``runner`` runs the optimal expert
    for the correct sequences (see the module docstring)."""
    rng = np.random.default_rng(noise_seed)
    stats: dict = defaultdict(int)
    nper = len(cfg.eps)
    need = [len(range(e, job.target, nper)) for e in range(nper)]
    steps = max(t.max_actions for t in runner.tasks)
    examples: list[dict] = []
    stalled = 0
    while any(need):
        seqs = correct_sequences(runner, max(need), stats)
        wanted = [(s, e) for s in range(len(seqs)) for e in range(nper) if s < need[e]]
        kept = failing_copies(cfg, runner, seqs, wanted, rng, stats)
        made = len(examples)
        for s, e in wanted:
            copies = [kept.get((s, e, c)) for c in range(1, cfg.candidates)]
            if any(c is None for c in copies):
                stats[f"eps_{cfg.eps[e]:g}_dropped"] += 1
                continue
            examples.append(_example(cfg, seqs[s], e, copies, steps))
            need[e] -= 1
            report_progress(1)
        stalled = 0 if len(examples) > made else stalled + 1
        if stalled >= MAX_STALLS:
            missing = [f"{cfg.eps[e]:g}" for e in range(nper) if need[e]]
            raise RuntimeError(f"shard {job.index}: perturbed copies at eps {', '.join(missing)} "
                               f"keep reaching the goal ({MAX_STALLS} sets of correct sequences "
                               "in a row gave no example); raise --eps or --max-resample")
    stats["camera_frames"] += runner.camera_frames
    arrays = {k: np.concatenate([ex[k] for ex in examples]) for k in examples[0]}
    return arrays, dict(stats)


__all__ = ["BASE_TRIES", "MAX_STALLS", "CorrectSequence", "correct_sequences", "failing_copies",
           "keep_failures", "perturb", "ranking_shard", "replay_env", "simulate"]
