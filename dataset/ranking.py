"""Action-ranking shards (``kind="ranking"``, the paper's action-sequence ranking).

From successful optimal episodes, the last ``ranking_steps`` actions and the state before them
(hand empty) form a correct sequence; for every ``eps`` there are ``candidates - 1`` perturbed
copies (each action moved by a vector of length ~U[0, eps] at a random angle). All sequences
are re-simulated from the start state as parallel worlds (:class:`sim.runner.ReplayPolicy`):
the correct one must reach the goal again (its final frame is the example's goal), each
perturbed one must not and must stay stable (otherwise its noise is re-drawn, for up to
``max_resample`` rounds).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from cluster.driver import report_progress
from dataset.jobs import CollectConfig, ShardJob, frames
from sim.blocks import WORKSPACE_HI, WORKSPACE_LO
from sim.runner import EpisodeRunner, ReplayPolicy, policy_groups

MAX_DRAWS = 16
"""At most this many re-draws of one perturbed sequence per simulation round."""


@dataclass
class _Base:
    """A correct action sequence: its task, start state and actions."""

    task: int
    start_qpos: np.ndarray
    """(nobj, 7) block poses before the first action (hand empty, arm home)."""
    xy: np.ndarray
    """(T, 2) actions."""


@dataclass
class _Replays:
    """What re-simulating action sequences gave, per sequence."""

    goal: np.ndarray
    """The task goal holds after the last action."""
    unstable: np.ndarray
    """The world went unstable at some step."""
    place: np.ndarray
    """(n, T) the hand held an object before each action."""
    starts: list[dict[str, np.ndarray]]
    """With ``render``: the start frame of each sequence, one-frame arrays."""
    finals: list[dict[str, np.ndarray]]
    """With ``render``: the final frame of each sequence."""


def _base_sequences(cfg: CollectConfig, runner: EpisodeRunner, need: int, stats: dict,
                    ) -> list[_Base]:
    """At least ``need`` correct sequences from successful optimal episodes of ``runner``."""
    env, steps = runner.env, cfg.ranking_steps
    nworld = env.nworld
    runner.reset()
    qpos: list[list[np.ndarray]] = [[q] for q in env.block_qpos()]
    held: list[list[bool]] = [[False] for _ in range(nworld)]
    xys: list[list[np.ndarray]] = [[] for _ in range(nworld)]
    out: list[_Base] = []
    tries: dict[str, int] = defaultdict(int)
    usable: set[str] = set()
    while len(out) < need:
        report = runner.step()
        stats["primitives"] += nworld
        block, holding = env.block_qpos(), env.held.any(axis=1)
        for w in range(nworld):
            xys[w].append(report.action[w])
            qpos[w].append(block[w])
            held[w].append(bool(holding[w]))
        for w in np.flatnonzero(report.done):
            name = runner.tasks[runner.task_of[w]].name
            tries[name] += 1
            n = len(xys[w])
            if not report.success[w]:
                stats["base_failed"] += 1
            elif n < steps or held[w][n - steps]:
                stats["base_unusable"] += 1
            else:
                out.append(_Base(int(runner.task_of[w]), qpos[w][n - steps],
                                 np.array(xys[w][n - steps:])))
                usable.add(name)
            if tries[name] >= 50 and name not in usable:
                raise RuntimeError(f"task {name}: no successful optimal episode with >= {steps} "
                                   "actions and an empty hand before them in 50 tries; lower "
                                   "--ranking-steps or leave the task out with --tasks")
        if report.done.any():
            fresh = runner.reset_done()
            block = env.block_qpos()
            for w in np.flatnonzero(fresh):
                qpos[w], held[w], xys[w] = [block[w]], [False], []
    return out


def _perturb(xy: np.ndarray, eps: float, rng: np.random.Generator) -> np.ndarray:
    """Move each action by a vector of length ~U[0, eps] at an angle ~U[0, 2π), in the
    workspace."""
    r = rng.uniform(0.0, eps, len(xy))
    theta = rng.uniform(0.0, 2 * np.pi, len(xy))
    return np.clip(xy + np.c_[r * np.cos(theta), r * np.sin(theta)], WORKSPACE_LO, WORKSPACE_HI)


def _frame_slice(frame: dict[str, np.ndarray], w: int) -> dict[str, np.ndarray]:
    """World ``w``'s frame (``preview`` exists only for the first worlds)."""
    return {k: v[w:w + 1] for k, v in frame.items() if len(v) > w}


def _replay_chunk(base: EpisodeRunner, chunk: list[tuple[int, np.ndarray, np.ndarray]],
                  render: bool, out: _Replays) -> int:
    """Replay ``chunk`` (at most one sequence per world; the rest padded with its first) and
    append the outcomes to ``out``; returns the camera images rendered."""
    env = base.env
    pad = chunk + [chunk[0]] * (env.nworld - len(chunk))
    task_of = np.array([s[0] for s in pad])
    actions = np.stack([s[2] for s in pad])
    groups = policy_groups(task_of, len(base.tasks))
    replay = EpisodeRunner(env, base.tasks, [ReplayPolicy(actions[g.worlds]) for g in groups],
                           task_of=task_of, groups=groups, observer=base.observer,
                           threads=base.threads, episodes=env.nworld,
                           max_actions=actions.shape[1], fixed_length=True, timer=base.timer)
    replay.reset(block_qpos=np.stack([s[1] for s in pad]))
    n = len(chunk)
    if render:
        start = frames(replay, preview=False)
        out.starts += [_frame_slice(start, w) for w in range(n)]
    bad = np.zeros(env.nworld, bool)
    place = []
    while replay.active.any():
        report = replay.step()
        bad |= report.unstable
        place.append(report.was_place)
    if render:
        final = frames(replay, preview=False)
        out.finals += [_frame_slice(final, w) for w in range(n)]
    out.goal = np.r_[out.goal, report.goal[:n]]
    out.unstable = np.r_[out.unstable, bad[:n]]
    out.place = np.concatenate([out.place, np.stack(place, axis=1)[:n]])
    return replay.camera_frames


def _simulate(base: EpisodeRunner, sims: list[tuple[int, np.ndarray, np.ndarray]],
              render: bool, stats: dict) -> _Replays:
    """Run action sequences from start states as parallel worlds, ``nworld`` at a time.

    ``sims``: (task index into ``base.tasks``, start block qpos (nobj, 7), actions (T, 2)).
    """
    steps = len(sims[0][2])
    out = _Replays(np.zeros(0, bool), np.zeros(0, bool), np.zeros((0, steps), bool), [], [])
    for lo in range(0, len(sims), base.env.nworld):
        stats["camera_frames"] += _replay_chunk(base, sims[lo: lo + base.env.nworld], render,
                                                out)
    return out


def _candidates(cfg: CollectConfig, base: EpisodeRunner, bases: list[_Base], good: np.ndarray,
                rng: np.random.Generator, stats: dict) -> tuple[dict, dict, set]:
    """Perturbed candidates of every (base, eps e, candidate c) of the ``good`` bases, re-drawn
    until they miss the goal; a re-draw round fills idle worlds with several draws per
    candidate still pending. Returns the actions and is-place flags by key and the (base, eps)
    pairs left unverified."""
    nper = len(cfg.eps)
    pending = [(b, e, c) for b in np.flatnonzero(good) for e in range(nper)
               for c in range(1, cfg.candidates)]
    cand: dict = {}
    cand_place: dict = {}
    for rnd in range(cfg.max_resample + 1):
        if not pending:
            break
        reps = 1 if rnd == 0 else max(1, min(MAX_DRAWS, base.env.nworld // len(pending)))
        draws = [(key, _perturb(bases[key[0]].xy, cfg.eps[key[1]], rng))
                 for key in pending for _ in range(reps)]
        sim = _simulate(base, [(bases[k[0]].task, bases[k[0]].start_qpos, xy)
                               for k, xy in draws], False, stats)
        for (key, xy), h, u, p in zip(draws, sim.goal, sim.unstable, sim.place, strict=True):
            if key in cand_place:
                continue
            if h or u:
                stats["rejected_perturbations"] += 1
            else:
                cand[key], cand_place[key] = xy, p
        pending = [k for k in pending if k not in cand_place]
    return cand, cand_place, {(b, e) for b, e, _ in pending}


def ranking_shard(cfg: CollectConfig, job: ShardJob, runner: EpisodeRunner, noise_seed: int,
                  ) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays and statistics of ranking shard ``job``; ``runner`` runs the optimal expert
    (its worlds also replay the sequences)."""
    rng = np.random.default_rng(noise_seed)
    stats: dict = defaultdict(int)
    nper = len(cfg.eps)
    examples: list[dict] = []
    while len(examples) < job.target:
        bases = _base_sequences(cfg, runner, math.ceil((job.target - len(examples)) / nper),
                                stats)
        # The correct sequences, re-simulated from their start states.
        sim = _simulate(runner, [(b.task, b.start_qpos, b.xy) for b in bases], True, stats)
        good = sim.goal & ~sim.unstable
        stats["correct_not_reproduced"] += int((~good).sum())
        cand, cand_place, failed = _candidates(cfg, runner, bases, good, rng, stats)
        stats["dropped_unverified"] += len(failed)
        for b in np.flatnonzero(good):
            for e in range(nper):
                if (b, e) in failed or len(examples) >= job.target:
                    continue
                seqs = [np.c_[bases[b].xy, sim.place[b]]] + [
                    np.c_[cand[(b, e, c)], cand_place[(b, e, c)]]
                    for c in range(1, cfg.candidates)]
                ex = {f"start_{k}": v for k, v in sim.starts[b].items()}
                ex.update({f"goal_{k}": v for k, v in sim.finals[b].items()})
                ex.update(actions=np.stack(seqs).astype(np.float32)[None],
                          eps=np.array([cfg.eps[e]], np.float32),
                          task=np.array([bases[b].task], np.int16))
                examples.append(ex)
                report_progress(1)
    stats["camera_frames"] += runner.camera_frames
    arrays = {k: np.concatenate([ex[k] for ex in examples]) for k in examples[0]}
    return arrays, dict(stats)


__all__ = ["MAX_DRAWS", "ranking_shard"]
