"""The episode runner: a batch of worlds, each running episodes of one task with its policy.

:class:`EpisodeRunner` drives a :class:`sim.env.BatchedEnv`. Every world has a task; worlds of
one task are cut into *policy groups* of at most :data:`POLICY_CHUNK` worlds (see
:func:`policy_groups`), each with its own policy (and its own random stream). Every step the
groups' policies act on a thread pool, and the goals are checked once per task over all of its
worlds; the groups depend only on the worlds' tasks, never on the thread count, so neither do
the results.

An episode ends when its world reaches the task's goal, after the task's action limit, or when
the world becomes unstable (``fixed_length=True``: only at the action limit, for replaying
action sequences). A finished world is reset (new random placement) before the next step while
the episode budget (``episodes``) lasts, else it goes inactive: it keeps its arm at home and
reports nothing more. :meth:`EpisodeRunner.step` returns a :class:`StepReport` saying what
happened in each world; callers keep their own records. Between ``step`` and the next one the
worlds still hold their final states, so a caller may render them (:meth:`EpisodeRunner.render`,
:meth:`EpisodeRunner.observation`) before it starts the new episodes (:meth:`reset_done`,
called by ``step`` when the caller has not).

A policy gets a :class:`WorldView` of its group: object poses and held flags (numpy), and on
demand the factored observation (:class:`sim.observation.FactoredState`, torch tensors on the
env's device, computed once per state for all worlds). :class:`StatePolicy` adapts the
state-based policies of :mod:`sim.experts`.

Usage (four Cubes worlds, eight optimal-expert episodes of stack4)::

    env = BatchedEnv(EnvConfig(nworld=4))
    task = get_task("cubes", "stack4")
    runner = EpisodeRunner.with_experts(env, [task], "optimal", seed=0, episodes=8)
    successes = 0
    while runner.active.any():
        report = runner.step()
        for w in np.flatnonzero(report.done):
            successes += report.success[w]
            print(f"episode {report.episode[w]}: {report.steps[w]} actions")
    print(f"success {successes}/8")
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, fields
from typing import Protocol

import numpy as np
import torch

from sim.env import BatchedEnv
from sim.experts import Policy as ExpertPolicy
from sim.experts import make_policy
from sim.observation import FactoredObserver, FactoredState
from sim.tasks import Task, goal_checks

POLICY_CHUNK = 64
"""Most worlds in one policy group: the unit of work of the policy threads."""

Timer = Callable[[str], AbstractContextManager]
"""Times a stage (``physics``, ``policy``, ``render`` or ``crops``): ``with timer(stage):``."""


@dataclass(frozen=True)
class PolicyGroup:
    """Worlds of one task driven by one policy."""

    task: int
    """Index into the runner's ``tasks``."""
    worlds: np.ndarray
    """World indices, ascending."""


def policy_groups(task_of: np.ndarray, ntasks: int, chunk: int = POLICY_CHUNK,
                  ) -> list[PolicyGroup]:
    """The policy groups of worlds whose task indices are ``task_of``: per task (in task order)
    its worlds split into ``ceil(n / chunk)`` near-equal consecutive chunks."""
    out = []
    for t in range(ntasks):
        worlds = np.flatnonzero(task_of == t)
        if len(worlds):
            out += [PolicyGroup(t, c) for c in np.array_split(worlds, math.ceil(len(worlds)
                                                                                 / chunk))]
    return out


class WorldView:
    """What a policy sees of its group's worlds at the current state.

    ``pos`` (n, nobj, 3), ``quat`` (n, nobj, 4) and ``held`` (n, nobj) are numpy arrays of the
    group's rows; :meth:`observation` is the factored observation of those rows.
    """

    def __init__(self, runner: EpisodeRunner, group: PolicyGroup, pos: np.ndarray,
                 quat: np.ndarray, held: np.ndarray) -> None:
        self.task = runner.tasks[group.task]
        self.worlds = group.worlds
        self.pos, self.quat, self.held = pos, quat, held
        self._runner = runner

    def observation(self) -> FactoredState:
        """The group's rows of the runner's factored observation (needs an observer)."""
        state = self._runner.observation()
        rows = torch.as_tensor(self.worlds, device=state.images.device)
        return FactoredState(**{f.name: getattr(state, f.name)[rows] for f in fields(state)})


class Policy(Protocol):
    """A policy of one group: ``act`` gives one workspace (x, y) per world of the group."""

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Start new episodes in the group's worlds of ``mask`` (all if None)."""

    def act(self, view: WorldView) -> np.ndarray:
        """(n, 2) actions for the group's n worlds."""


class StatePolicy:
    """A :mod:`sim.experts` policy (``act(pos, quat, held)``) as a runner :class:`Policy`."""

    def __init__(self, policy: ExpertPolicy) -> None:
        self.policy = policy

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.policy.reset(mask)

    def act(self, view: WorldView) -> np.ndarray:
        return self.policy.act(view.pos, view.quat, view.held)


class ReplayPolicy:
    """Plays given action sequences, (n, T, 2): action t at the t-th step of an episode."""

    def __init__(self, actions: np.ndarray) -> None:
        self.actions = np.asarray(actions, np.float64)
        self.t = np.zeros(len(self.actions), np.int64)

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.t[slice(None) if mask is None else np.asarray(mask, bool)] = 0

    def act(self, view: WorldView) -> np.ndarray:
        t = np.minimum(self.t, self.actions.shape[1] - 1)
        self.t += 1
        return self.actions[np.arange(len(self.t)), t]


@dataclass
class StepReport:
    """What one :meth:`EpisodeRunner.step` did in each world (arrays of length nworld)."""

    action: np.ndarray
    """(nworld, 2) the (x, y) each world was given."""
    was_place: np.ndarray
    """The hand held an object before the step, so the action was a place."""
    unstable: np.ndarray
    """The world became unstable in this step."""
    ik_failed: np.ndarray
    """The action's target was unreachable: the arm stayed home and the action did nothing."""
    goal: np.ndarray
    """The world's task goal holds after the step."""
    success: np.ndarray
    """``goal`` and not ``unstable``."""
    zero_shot: np.ndarray
    """Some state of the episode so far solved a zero-shot task (train-split tasks only)."""
    done: np.ndarray
    """An active world's episode ended in this step."""
    episode: np.ndarray
    """Id of the episode each world ran in this step (0, 1, ... in start order)."""
    steps: np.ndarray
    """Actions taken in that episode, this one included."""


_POOLS: dict[int, ThreadPoolExecutor] = {}


def thread_pool(threads: int) -> ThreadPoolExecutor:
    """This process's pool of ``threads`` policy threads (made once, reused by all runners)."""
    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="fwm-policy")
    return _POOLS[threads]


class EpisodeRunner:
    """Episodes of ``tasks[task_of[w]]`` in every world ``w`` of ``env`` (see the module doc).

    ``policies`` holds one :class:`Policy` per entry of ``groups`` (default
    ``policy_groups(task_of, len(tasks))``). The first episodes start from the env's current
    state (call :meth:`reset` for new placements). ``episodes`` caps the episodes started
    (None: no cap; the first ``nworld`` count); ``max_actions`` overrides the tasks' action
    limits; ``observer`` gives :meth:`observation`; ``timer`` times the stages.
    """

    def __init__(self, env: BatchedEnv, tasks: Sequence[Task], policies: Sequence[Policy], *,
                 task_of: np.ndarray | None = None, groups: Sequence[PolicyGroup] | None = None,
                 observer: FactoredObserver | None = None, threads: int = 1,
                 episodes: int | None = None, max_actions: int | None = None,
                 fixed_length: bool = False, timer: Timer | None = None) -> None:
        nworld = env.nworld
        self.env, self.tasks, self.observer = env, tuple(tasks), observer
        self.task_of = np.zeros(nworld, np.int64) if task_of is None else np.asarray(task_of)
        self.groups = list(groups) if groups is not None else policy_groups(
            self.task_of, len(self.tasks))
        if len(policies) != len(self.groups):
            raise ValueError(f"{len(self.groups)} policy groups need as many policies, "
                             f"got {len(policies)}")
        if episodes is not None and episodes < nworld:
            raise ValueError(f"episodes ({episodes}) must cover the {nworld} worlds")
        self.policies = list(policies)
        self.max_actions = np.array([max_actions or self.tasks[t].max_actions
                                     for t in self.task_of])
        self.fixed_length = fixed_length
        self.episodes_cap = episodes
        self.timer: Timer = timer or (lambda _stage: nullcontext())
        self.threads = threads
        self.pool = thread_pool(threads) if threads > 1 and len(self.groups) > 1 else None
        self.active = np.ones(nworld, bool)
        """Worlds still running episodes (a finished world without budget goes inactive)."""
        self.episode = np.arange(nworld)
        """Id of each world's running episode."""
        self.started = nworld
        """Episodes started so far."""
        self.camera_frames = 0
        """Camera images rendered so far (worlds x cameras per render)."""
        self.zero_shot = np.zeros(nworld, bool)
        self.goal = np.zeros(nworld, bool)
        """Each world's task goal holds at the current state."""
        self._pending = np.zeros(nworld, bool)
        self._lock = threading.Lock()
        self._cache: dict[str, object] = {}
        self._check_goals(np.ones(nworld, bool))

    @classmethod
    def with_experts(cls, env: BatchedEnv, tasks: Sequence[Task], policy: str, seed: int, *,
                     task_of: np.ndarray | None = None, **kw) -> EpisodeRunner:
        """A runner whose groups run the :mod:`sim.experts` policy ``policy``; group g draws
        from ``SeedSequence([seed, g])``."""
        task_of = np.zeros(env.nworld, np.int64) if task_of is None else task_of
        groups = policy_groups(task_of, len(tasks))
        rngs = [np.random.default_rng([seed, g]) for g in range(len(groups))]
        return cls(env, tasks, expert_policies(policy, env, tasks, groups, rngs),
                   task_of=task_of, groups=groups, **kw)

    # ---------------------------------------------------------------------- state
    def _map(self, fn: Callable, items: Sequence) -> list:
        return list(self.pool.map(fn, items)) if self.pool else [fn(i) for i in items]

    def _changed(self) -> None:
        self._cache = {}

    def render(self) -> tuple[torch.Tensor, torch.Tensor]:
        """RGB and segmentation of every camera of every world at the current state (cached)."""
        with self._lock:
            if "render" not in self._cache:
                if self.observer is None:
                    raise ValueError("this runner has no observer to render with")
                with self.timer("render"):
                    rgb, seg = self.observer.render()
                self.camera_frames += rgb.shape[0] * rgb.shape[1]
                self._cache["render"] = (rgb, seg)
            return self._cache["render"]

    def observation(self) -> FactoredState:
        """The factored observation of every world at the current state (cached)."""
        rgb, seg = self.render()
        with self._lock:
            if "obs" not in self._cache:
                with self.timer("crops"):
                    self._cache["obs"] = self.observer.observe_frames(rgb, seg)
            return self._cache["obs"]

    def _check_goals(self, worlds: np.ndarray) -> None:
        """Update ``goal`` and ``zero_shot`` for the current state (groups with a world in
        ``worlds``): one check per task over all those groups' worlds (each world's answer
        is its own, so merging the groups changes none and saves the per-call overhead)."""
        env = self.env
        pos, quat = env.object_poses()
        held = env.held
        todo: dict[int, list[np.ndarray]] = {}
        for g in self.groups:
            if worlds[g.worlds].any():
                todo.setdefault(g.task, []).append(g.worlds)
        parts = [(t, np.concatenate(w)) for t, w in todo.items()]

        def check(part: tuple[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
            t, idx = part
            return goal_checks(self.tasks[t], env.kinds, pos[idx], quat[idx], held[idx])

        with self.timer("policy"):
            for (_, idx), (goal, zs) in zip(parts, self._map(check, parts), strict=True):
                self.goal[idx] = goal
                if zs is not None:
                    self.zero_shot[idx] |= zs

    def act(self) -> np.ndarray:
        """(nworld, 2): every group's policy acting on its :class:`WorldView`."""
        with self.timer("policy"):
            pos, quat = self.env.object_poses()
            held = self.env.held

            def act(i: int) -> np.ndarray:
                idx = self.groups[i].worlds
                view = WorldView(self, self.groups[i], pos[idx], quat[idx], held[idx])
                return self.policies[i].act(view)

            xy = np.empty((self.env.nworld, 2))
            for g, a in zip(self.groups, self._map(act, range(len(self.groups))), strict=True):
                xy[g.worlds] = a
        return xy

    # ---------------------------------------------------------------- episodes
    def reset(self, mask: np.ndarray | None = None, block_qpos: np.ndarray | None = None,
              ) -> None:
        """Start new episodes in the worlds of ``mask`` (all if None): new random placements,
        or ``block_qpos`` (nreset, nobj, 7); the other worlds are left untouched. Episode ids
        and the budget are not consumed (see :meth:`reset_done`)."""
        mask = np.ones(self.env.nworld, bool) if mask is None else np.asarray(mask, bool)
        with self.timer("physics"):
            self.env.reset(mask, block_qpos)
        for g, policy in zip(self.groups, self.policies, strict=True):
            policy.reset(mask[g.worlds])
        self.zero_shot[mask] = False
        self._pending &= ~mask
        self._changed()
        self._check_goals(mask)

    def reset_done(self) -> np.ndarray:
        """Start the next episodes of the worlds that finished in the last step (and have
        budget); returns their mask. :meth:`step` calls it first when the caller has not."""
        mask = self._pending.copy()
        if mask.any():
            n = int(mask.sum())
            self.reset(mask)
            self.episode[mask] = np.arange(self.started, self.started + n)
            self.started += n
        return mask

    def step(self) -> StepReport:
        """One action in every world (inactive ones keep the arm home); see :class:`StepReport`."""
        self.reset_done()
        xy = self.act()
        was_place = self.env.held.any(axis=1)
        with self.timer("physics"):
            result = self.env.step(xy, active=self.active)
        self._changed()
        self._check_goals(np.ones(self.env.nworld, bool))
        steps = self.env.episode_steps.copy()
        success = self.goal & ~result.unstable
        end = steps >= self.max_actions
        if not self.fixed_length:
            end |= success | result.unstable
        done = self.active & end
        report = StepReport(action=xy, was_place=was_place, unstable=result.unstable,
                            ik_failed=result.ik_failed, goal=self.goal.copy(), success=success,
                            zero_shot=self.zero_shot.copy(), done=done,
                            episode=self.episode.copy(), steps=steps)
        finished = np.flatnonzero(done)
        left = len(finished) if self.episodes_cap is None else max(
            0, min(len(finished), self.episodes_cap - self.started))
        self._pending[finished[:left]] = True
        self.active[finished[left:]] = False
        return report


def expert_policies(name: str, env: BatchedEnv, tasks: Sequence[Task],
                    groups: Sequence[PolicyGroup], rngs: Sequence[np.random.Generator],
                    ) -> list[Policy]:
    """One :mod:`sim.experts` policy ``name`` per group (group g draws from ``rngs[g]``)."""
    return [StatePolicy(make_policy(name, tasks[g.task], env.kinds, len(g.worlds), rng,
                                    device=env.torch_device))
            for g, rng in zip(groups, rngs, strict=True)]


__all__ = ["POLICY_CHUNK", "EpisodeRunner", "Policy", "PolicyGroup", "ReplayPolicy",
           "StatePolicy", "StepReport", "WorldView", "expert_policies", "policy_groups",
           "thread_pool"]
