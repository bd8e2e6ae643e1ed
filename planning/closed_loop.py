"""Closed-loop planning in the simulator: one round of episodes in a batch of worlds.

A *round* runs one episode in every world of a :class:`sim.env.BatchedEnv`, all in lockstep,
through the shared :class:`sim.runner.EpisodeRunner`:

1. **Goal examples (twin run).** The worlds are reset to the round's initial block placements
   (``block_qpos``) and the optimal expert (:class:`sim.experts.OptimalExpert`) builds the
   task from them. The final observation of each successful expert episode is that world's
   goal example, and the expert's final plan gives the order in which the structure's objects
   were placed (object slot of each part in ``task.build_order``), the goal sequence of
   Algorithm 2. A world whose expert fails (goal not reached, unstable, IK failure, or blocks
   still moving) gets no goal example and is not planned: it is reported as ``no_goal``.
2. **Planning.** The worlds are reset to the same placements and a :class:`PlannerPolicy`
   acts in all planned worlds at once: per step it observes (a trained model: the factored
   observation ``view.observation()``; the oracle: privileged state as
   :class:`planning.oracle.OracleObservation`), reads ``holding`` from the gripper (the hand
   closed on something, ``view.held.any(1)``, what the env itself uses to choose pick or place)
   and calls :func:`planning.search.decide` (or a sharded decider). Episodes end at the task's
   goal, when the world becomes unstable, after an IK failure, or after ``max_actions``
   actions (the paper's simulated budget is 20).

Success = the task's goal predicate holds after the step **and** every block is at rest
(linear speed below :data:`REST_LINEAR`, angular below :data:`REST_ANGULAR`, measured after
the primitive's settle phase). A record also holds the blocks' final centres
(``final_positions``) and which one the hand holds (``final_held``). Every other ending is a
failure with a reason: ``not_at_rest``, ``unstable``, ``ik_failed``, ``out_of_reach`` or
``budget``. ``out_of_reach``: after a step, some block kind has fewer blocks within reach
(:func:`within_reach`) than the task has parts of that kind, so no action of the grid can
finish the structure; the episode ends there instead of spending the rest of its budget.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from planning.oracle import OracleModel, OracleObservation
from planning.search import Decision, Goal, SearchConfig, decide, encode_goal
from sim.env import BatchedEnv
from sim.observation import FactoredObserver, workspace_flags
from sim.runner import EpisodeRunner, PolicyGroup, StepReport, WorldView
from sim.tasks import Task

MAX_ACTIONS = 20
"""Actions per planning episode (the paper's simulated budget)."""
REST_LINEAR = 0.02
"""Blocks are at rest below this linear speed [m/s] ..."""
REST_ANGULAR = 0.5
"""... and this angular speed [rad/s]."""
REACH_MARGIN = 0.03
"""A block whose centre lies further than this outside the workspace in x or y [m] cannot be
picked: the action grid ends at the workspace's edge. Measured with plain MuJoCo (a pick at
the edge, a cube beyond it): held up to 2.0–2.5 cm past the edge when aligned, never at
3.0 cm, and never from 2.5 cm when turned 45°."""
REASONS = ("success", "not_at_rest", "unstable", "ik_failed", "out_of_reach", "budget",
           "no_goal")
"""How an episode ended (``no_goal``: the expert twin failed, the world was not planned)."""

Decider = Callable[[Any, Goal, torch.Tensor, SearchConfig, torch.Tensor | None], Decision]
"""``decider(obs, goal, holding, config, exclude) -> Decision``: one decision for a batch of
worlds (``exclude``: :func:`planning.search.decide`'s points ruled out per world, or None)."""


def blocks_at_rest(env: BatchedEnv) -> np.ndarray:
    """(nworld,) bool: every block's linear and angular speed is below the rest thresholds."""
    dof = torch.as_tensor(env.index.obj_qvel[:, None] + np.arange(6)[None],
                          device=env.qvel.device)
    v = env.qvel[:, dof].double()  # (nworld, nobj, 6): linear then angular
    lin, ang = v[..., :3].norm(dim=-1), v[..., 3:].norm(dim=-1)
    return ((lin < REST_LINEAR) & (ang < REST_ANGULAR)).all(-1).cpu().numpy()


def within_reach(pos: np.ndarray, held: np.ndarray) -> np.ndarray:
    """(nworld, nobj) bool: the block is in the hand (``held``), or its centre (``pos``,
    (nworld, nobj, 3)) is on or above the table top and within :data:`REACH_MARGIN` of the
    workspace in x and y."""
    inside = workspace_flags(torch.as_tensor(pos), margin=REACH_MARGIN).numpy()
    return inside | np.asarray(held, bool)


def buildable(task: Task, kinds: tuple, reach: np.ndarray) -> np.ndarray:
    """(nworld,) bool: for every block kind the task uses, at least as many blocks of that kind
    are within reach (``reach``, (nworld, nobj)) as the task has parts of it."""
    ok = np.ones(len(reach), bool)
    for kind in set(task.kinds):
        slots = [k for k, kk in enumerate(kinds) if kk == kind]
        ok &= reach[:, slots].sum(1) >= task.kinds.count(kind)
    return ok


def observe(env: BatchedEnv, observer: FactoredObserver | None, oracle: bool) -> Any:
    """What the planning model observes of every world now: privileged state for the oracle,
    else the factored images (rendered now)."""
    if oracle:
        return OracleObservation.from_env(env)
    return observer.observe().images


def observe_view(view: WorldView, rows: np.ndarray, kinds: tuple, oracle: bool) -> Any:
    """:func:`observe` for the rows ``rows`` of a policy's :class:`WorldView` (the factored
    observation is the runner's, computed once per state)."""
    if oracle:
        return OracleObservation(torch.as_tensor(view.pos[rows]), torch.as_tensor(view.quat[rows]),
                                 kinds, torch.as_tensor(view.held[rows]))
    images = view.observation().images
    return images[torch.as_tensor(rows, device=images.device)]


@dataclass
class GoalExamples:
    """The expert twin's results for one round."""

    obs: Any
    """Goal observation of every world (see :func:`observe`)."""
    order: np.ndarray
    """(nworld, nparts) object slots in the expert's placement order."""
    ok: np.ndarray
    """(nworld,) the expert built the structure with blocks at rest: the world has a goal."""
    actions: np.ndarray
    """(nworld,) actions the expert took."""


def expert_goals(env: BatchedEnv, task: Task, block_qpos: np.ndarray, active: np.ndarray,
                 seed: int, observer: FactoredObserver | None, oracle: bool,
                 max_actions: int | None = None) -> GoalExamples:
    """Run the optimal expert from ``block_qpos`` in the ``active`` worlds (module doc, 1.)."""
    runner = EpisodeRunner.with_experts(env, [task], "optimal", seed, episodes=env.nworld,
                                        max_actions=max_actions)
    runner.reset(block_qpos=block_qpos)
    runner.active &= active
    ok = np.zeros(env.nworld, bool)
    actions = np.zeros(env.nworld, np.int64)
    while runner.active.any():
        running = runner.active.copy()
        report = runner.step()
        rest = blocks_at_rest(env)
        ok |= report.done & report.success & rest
        actions[running] = report.steps[running]
        _stop_ik_failures(runner, report)
    order = np.zeros((env.nworld, task.nparts), np.int64)
    build = np.asarray(task.build_order)
    for g, policy in zip(runner.groups, runner.policies, strict=True):
        expert = policy.policy
        done = ok[g.worlds] & expert.planned
        order[g.worlds[done]] = expert.slots[done][:, build]
    return GoalExamples(observe(env, observer, oracle), order, ok, actions)


def _stop_ik_failures(runner: EpisodeRunner, report: StepReport) -> np.ndarray:
    """End (deactivate) the episodes whose action just failed IK; returns their mask."""
    failed = report.ik_failed & runner.active & ~report.done
    runner.active &= ~failed
    return failed


class PlannerPolicy:
    """A :class:`sim.runner.Policy` that plans every active world of its group at once.

    ``goal`` (encoded once per round, all worlds of the env) and ``active`` (the runner's mask)
    are set by :func:`plan_round`; ``keep_first`` keeps the first decision's heuristic over the
    whole grid (heat map). Each decision's choice, value, disagreement and latency are kept in
    ``log`` for the caller.

    Failed picks: a pick after which the gripper is still empty is remembered per world until
    a pick succeeds, and while ``config.failed_pick_radius > 0`` the next pick decisions
    exclude the candidates within that radius of every remembered point (one-step search has
    no other memory: a model that predicts a grasp where none happens would choose the same
    pick again).
    """

    def __init__(self, decider: Decider, config: SearchConfig, kinds: tuple, oracle: bool,
                 keep_first: bool = False) -> None:
        self.decider, self.config, self.kinds, self.oracle = decider, config, kinds, oracle
        self.goal: Goal | None = None
        self.active: np.ndarray | None = None
        self.keep_first = keep_first
        self.heatmap: np.ndarray | None = None
        self.log: list[dict] = []
        self.failed: dict[int, list[np.ndarray]] = {}
        """Row of the group -> (x, y) of its failed picks since its last successful pick."""
        self.pending: dict[int, np.ndarray] = {}
        """Row of the group -> (x, y) of the pick it was last told to make, not yet judged."""

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Forget the failed picks of the group's rows in ``mask`` (all if None); the goal is
        set per round."""
        if mask is None:
            self.failed.clear()
            self.pending.clear()
            return
        for w in np.flatnonzero(mask):
            self.failed.pop(int(w), None)
            self.pending.pop(int(w), None)

    def _judge_picks(self, rows: np.ndarray, held: np.ndarray) -> None:
        """Each row's pending pick failed if its gripper is empty now; a success clears the
        row's failed picks."""
        for w, h in zip(rows.tolist(), held.tolist(), strict=True):
            last = self.pending.pop(w, None)
            if last is not None and h:
                self.failed.pop(w, None)
            elif last is not None:
                self.failed.setdefault(w, []).append(last)

    def _exclude(self, rows: np.ndarray, held: np.ndarray) -> torch.Tensor | None:
        """``(R, E, 2)`` failed picks of the empty-handed rows (NaN-padded), or None."""
        if self.config.failed_pick_radius <= 0:
            return None
        lists = [[] if h else self.failed.get(w, [])
                 for w, h in zip(rows.tolist(), held, strict=True)]
        most = max(map(len, lists), default=0)
        if most == 0:
            return None
        out = np.full((len(lists), most, 2), np.nan)
        for i, points in enumerate(lists):
            out[i, : len(points)] = np.reshape(points, (-1, 2))
        return torch.as_tensor(out, device=self.goal.z.device)

    def act(self, view: WorldView) -> np.ndarray:
        xy = np.zeros((len(view.worlds), 2))  # inactive worlds: ignored (arm stays home)
        rows = np.flatnonzero(self.active[view.worlds])
        if not len(rows):
            return xy
        obs = observe_view(view, rows, self.kinds, self.oracle)
        sel = torch.as_tensor(view.worlds[rows], device=self.goal.z.device)
        goal = Goal(self.goal.z[:, sel],
                    None if self.goal.order is None else self.goal.order[sel])
        held = view.held[rows].any(axis=1)
        self._judge_picks(rows, held)
        config = replace(self.config, keep_grid=self.keep_first and self.heatmap is None)
        exclude = self._exclude(rows, held)
        start = time.perf_counter()
        dec = self.decider(obs, goal, torch.as_tensor(held), config, exclude)
        latency = time.perf_counter() - start
        if dec.grid_values is not None:
            g = self.config.grid
            self.heatmap = dec.grid_values[0].float().cpu().numpy().reshape(g, g)
        xy[rows] = dec.action[:, :2].double().cpu().numpy()
        for w, h, a in zip(rows.tolist(), held, xy[rows], strict=True):
            if not h:
                self.pending[w] = a.copy()
        self.log.append(dict(worlds=view.worlds[rows], value=dec.value.float().cpu().numpy(),
                             disagreement=dec.disagreement.float().cpu().numpy(),
                             latency=latency))
        return xy


@dataclass
class RoundResult:
    """The planned episodes of one round, one record per world (``REASONS``)."""

    episodes: list[dict]
    latencies: list[float]
    """Seconds per decision (all planned worlds at once)."""
    heatmap: np.ndarray | None = None
    """(G, G) heuristic of the first decision in the first planned world (``keep_first``)."""
    final_views: np.ndarray | None = None
    """(nworld, 2, H, W, 3) side views of the final states (``views=True``)."""
    frames: dict[int, list[np.ndarray]] = field(default_factory=dict)
    """World -> side views (2, H, W, 3) before every action and after the last."""
    frame_actions: dict[int, list[np.ndarray]] = field(default_factory=dict)
    """World -> the (x, y) chosen at each of those frames."""


StepHook = Callable[[str, EpisodeRunner, np.ndarray], None]
"""``hook(stage, runner, active)`` around each planning step (stage ``before``/``after``):
how callers record states."""


def plan_round(env: BatchedEnv, task: Task, model: Any, decider: Decider,
               config: SearchConfig, block_qpos: np.ndarray, goals: GoalExamples,
               active: np.ndarray, observer: FactoredObserver | None, *,
               max_actions: int = MAX_ACTIONS, keep_heatmap: bool = False,
               views: bool = False, gif_worlds: tuple[int, ...] = (),
               hook: StepHook | None = None) -> RoundResult:
    """Plan one episode in every ``active`` world with a goal (module doc, 2.)."""
    oracle = isinstance(model, OracleModel)
    policy = PlannerPolicy(decider, config, tuple(env.kinds), oracle, keep_first=keep_heatmap)
    runner = EpisodeRunner(env, [task], [policy], groups=[PolicyGroup(0, np.arange(env.nworld))],
                           observer=observer, episodes=env.nworld, max_actions=max_actions)
    runner.reset(block_qpos=block_qpos)
    planned = active & goals.ok
    runner.active &= planned
    policy.active = runner.active
    order = torch.as_tensor(goals.order) if config.heuristic == "sequential" else None
    policy.goal = encode_goal(model, goals.obs, order)
    result = RoundResult([], [])
    records = {int(w): _record(task, "no_goal") for w in np.flatnonzero(active & ~goals.ok)}
    steps: dict[int, list[dict]] = {int(w): [] for w in np.flatnonzero(planned)}
    gif = [w for w in gif_worlds if planned[w]]
    while runner.active.any():
        running = runner.active.copy()
        _grab_frames(runner, gif, running, result)
        if hook:
            hook("before", runner, running)
        nlog = len(policy.log)
        report = runner.step()
        if hook:
            hook("after", runner, running)
        _log_steps(policy.log[nlog:], report, steps)
        for w in gif:
            if running[w]:
                result.frame_actions.setdefault(w, []).append(report.action[w].copy())
        ik = _stop_ik_failures(runner, report)
        rest = blocks_at_rest(env)
        pos = env.object_poses()[0]
        lost = runner.active & ~buildable(task, tuple(env.kinds), within_reach(pos, env.held))
        runner.active &= ~lost
        for w in np.flatnonzero(report.done | ik | lost):
            stop = "ik_failed" if ik[w] else "out_of_reach" if lost[w] else None
            records[int(w)] = _ending(task, report, stop, rest, int(w), steps[int(w)])
            records[int(w)]["final_positions"] = pos[w].round(5).tolist()
            records[int(w)]["final_held"] = env.held[w].tolist()
    _grab_frames(runner, gif, np.ones(env.nworld, bool), result)
    result.episodes = [records[w] for w in sorted(records)]
    result.latencies = [e["latency"] for e in policy.log]
    result.heatmap = policy.heatmap
    if views:
        result.final_views = runner.render()[0][:, :2].cpu().numpy()
    return result


def _record(task: Task, reason: str, **kw) -> dict:
    return dict(task=task.name, success=reason == "success", reason=reason, **kw)


def _ending(task: Task, report: StepReport, stop: str | None, rest: np.ndarray, w: int,
            steps: list[dict]) -> dict:
    """The record of world ``w``'s episode, which ended in this step (``stop``: the reason the
    planner loop ended it for, else None and the step's outcome decides)."""
    if stop:
        reason = stop
    elif report.unstable[w]:
        reason = "unstable"
    elif report.success[w]:
        reason = "success" if rest[w] else "not_at_rest"
    else:
        reason = "budget"
    return _record(task, reason, actions=int(report.steps[w]),
                   heuristic=[s["value"] for s in steps],
                   disagreement=[s["disagreement"] for s in steps],
                   chosen=[s["action"] for s in steps])


def _log_steps(log: list[dict], report: StepReport, steps: dict[int, list[dict]]) -> None:
    """Append this step's decision of every planned world to its step list."""
    for entry in log:
        for i, w in enumerate(entry["worlds"]):
            steps[int(w)].append(dict(value=float(entry["value"][i]),
                                      disagreement=float(entry["disagreement"][i]),
                                      action=[float(a) for a in report.action[w]]))


def _grab_frames(runner: EpisodeRunner, worlds: list[int], running: np.ndarray,
                 result: RoundResult) -> None:
    """Side views of the GIF worlds still running (or, at the end, all of them)."""
    live = [w for w in worlds if running[w]]
    if not live:
        return
    rgb = runner.render()[0][:, :2]
    for w in live:
        result.frames.setdefault(w, []).append(rgb[w].cpu().numpy())


def local_decider(model: Any) -> Decider:
    """Decisions in this process: :func:`planning.search.decide` on ``model``."""
    return lambda obs, goal, holding, config, exclude=None: decide(model, obs, goal, holding,
                                                                   config, exclude=exclude)


__all__ = ["MAX_ACTIONS", "REASONS", "REST_ANGULAR", "REST_LINEAR", "Decider", "GoalExamples",
           "PlannerPolicy", "REACH_MARGIN", "RoundResult", "blocks_at_rest", "buildable",
           "expert_goals", "local_decider", "observe", "observe_view", "plan_round",
           "within_reach"]
