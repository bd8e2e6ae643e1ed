"""Gymnasium vector environment over one batch of worlds: every sub-environment is a world.

:class:`PickPlaceVectorEnv` is a ``gymnasium.vector.VectorEnv`` whose ``num_envs`` worlds are
one :class:`sim.env.BatchedEnv` (one batch in this process, on the CPU or a GPU, not N
processes), driven by the shared :class:`sim.runner.EpisodeRunner` (masked resets, goal checks,
episode ends); every world runs episodes of one task of :mod:`sim.tasks`.

* **Action** ``(num_envs, 2)`` float64: a workspace ``(x, y)`` in metres per world, inside
  ``WORKSPACE_LO``..``WORKSPACE_HI`` (values outside are clipped to it). As in the paper and
  ``BatchedEnv.step``, the gripper's state picks the primitive: a **pick** at (x, y) when the hand
  is empty, a **place** when it holds an object. One step is one whole primitive (~1 s of
  physics). ``gymnasium.wrappers.vector.RescaleAction`` maps it to [-1, 1] if wanted.
* **Observation**: a ``Dict``; ``held`` (nobj,) int8 (the objects in the hand: which primitive
  comes next) always, plus the groups named in ``obs``:

  - ``"state"``: ground truth, ``pos`` (nobj, 3) float32 bounding-box centres [m] and ``quat``
    (nobj, 4) float32 wxyz;
  - ``"factored"``: the paper's factored state (:class:`sim.observation.FactoredObserver`):
    ``crops`` (nobj, 14, 18, 18) float32, per side view RGB in [0, 1] and the four coordinate
    grids in [-1, 1] (hand-camera crops with zero grids for the object in hand), ``boxes``
    (nobj, 2, 4) int64 crop boxes in pixels, ``visible`` (nobj, 2) int8;
  - ``"images"``: ``images`` (2, H, W, 3) uint8, the two side cameras.

* **Reward** sparse: 1.0 on the step that reaches the task's goal (``sim.tasks.goal_reached``
  holds after the primitive and the world is stable), else 0.0.
* **terminated**: the goal is reached, or the world became unstable (physics failure, reward 0;
  ``info["unstable"]``). **truncated**: ``max_episode_steps`` actions without either (default
  20, the paper's simulated planning budget).
* **Autoreset** :attr:`AutoresetMode.SAME_STEP <gymnasium.vector.AutoresetMode>` (declared in
  ``metadata``): a world whose episode ends is reset within the same ``step``; the returned
  observation and info are its new episode's first, the ended episode's last observation is
  ``info["final_obs"][w]`` and its info ``info["final_info"]`` (rows where
  ``info["_final_obs"]`` is True). Same-step because a step moves all worlds in lockstep through
  a whole primitive: next-step autoreset would idle a finished world for one primitive.
* **info** (arrays of length ``num_envs``, describing the returned observation): ``task`` name,
  ``goal`` (the goal holds), ``success``, ``unstable``, ``ik_failed``, ``was_place`` (what the
  last action did; False after a reset), ``episode_steps`` (actions so far), ``zero_shot``
  (train tasks: some state of the episode solved a zero-shot task).
* **Seeding**: ``reset(seed=s)`` reseeds the generator of all initial placements (one stream for
  the batch, drawn in world order); the physics is deterministic.

Registered ids ``fwm/Cubes-<task>-v0`` and ``fwm/Shapes-<structure>-v0`` (all tasks of
:data:`sim.tasks.TASKS`) are added to Gymnasium's registry when this module is imported
(Gymnasium 1.x loads no plugins by itself)::

    import gymnasium as gym
    import sim.vector_env  # registers the fwm/ ids

    envs = gym.make_vec("fwm/Cubes-stack4-v0", num_envs=8, vectorization_mode="vector_entry_point")

:class:`PickPlaceEnv` is the one-world ``gymnasium.Env`` of the same ids (``gym.make``), for
Gymnasium's env checker and single-env tools.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from sim.blocks import WORKSPACE_HI, WORKSPACE_LO
from sim.env import BatchedEnv, EnvConfig
from sim.observation import CHANNELS_PER_VIEW, SIDE_VIEWS, FactoredObserver
from sim.render import tile_views
from sim.runner import EpisodeRunner, StepReport, WorldView, policy_groups
from sim.tasks import TASKS, get_task

MAX_EPISODE_STEPS = 20
"""Actions per episode before truncation: the paper's simulated planning budget."""
OBS_GROUPS = ("state", "factored", "images")
"""Observation groups a :class:`PickPlaceVectorEnv` can be asked for (``obs=``)."""
FLAGS = ("success", "unstable", "ik_failed", "was_place")
"""Info keys saying what the last action did."""
RENDER_FPS = 1
"""One frame per primitive (~1 s of simulated time)."""


def env_id(env: str, task: str) -> str:
    """The registered id of a task, e.g. ``fwm/Cubes-stack4-v0``."""
    return f"fwm/{env.capitalize()}-{task}-v0"


class _GivenActions:
    """A runner policy playing the actions handed to :meth:`PickPlaceVectorEnv.step`."""

    def __init__(self) -> None:
        self.xy = np.zeros((0, 2))

    def reset(self, mask: np.ndarray | None = None) -> None:
        pass

    def act(self, view: WorldView) -> np.ndarray:
        return self.xy[view.worlds]


class PickPlaceVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` worlds of one batch running ``task`` of ``env`` (see the module doc).

    ``obs`` names the observation groups (:data:`OBS_GROUPS`); ``env_config`` sets the batch
    (device, colours, primitive schedule, ...; its ``env`` and ``nworld`` are replaced by
    ``env`` and ``num_envs``); ``render_mode="rgb_array"`` makes :meth:`render` return the side
    views of every world. ``batch`` is the :class:`BatchedEnv`, ``runner`` its runner.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS,
                "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, env: str = "cubes", task: str = "stack4",
                 obs: Sequence[str] = ("state",),
                 max_episode_steps: int = MAX_EPISODE_STEPS,
                 env_config: EnvConfig | None = None, render_mode: str | None = None) -> None:
        obs = (obs,) if isinstance(obs, str) else tuple(obs)
        unknown = [g for g in obs if g not in OBS_GROUPS]
        if unknown or not obs:
            raise ValueError(f"obs must name groups of {OBS_GROUPS}, got {obs}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.task = get_task(env, task)
        self.obs_groups = obs
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.batch = BatchedEnv(dataclasses.replace(env_config or EnvConfig(), env=env,
                                                  nworld=num_envs))
        renders = render_mode is not None or "factored" in obs or "images" in obs
        self._actions = _GivenActions()
        ngroups = len(policy_groups(np.zeros(num_envs, np.int64), 1))
        self.runner = EpisodeRunner(
            self.batch, [self.task], [self._actions] * ngroups,
            observer=FactoredObserver(self.batch) if renders else None,
            max_actions=max_episode_steps)
        self.single_action_space = spaces.Box(WORKSPACE_LO, WORKSPACE_HI, dtype=np.float64)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.single_observation_space = self._observation_space()
        self.observation_space = batch_space(self.single_observation_space, num_envs)

    def _observation_space(self) -> spaces.Dict:
        nobj, size = self.batch.nobj, self.batch.scene_config.image_size
        space: dict[str, spaces.Space] = {"held": spaces.MultiBinary(nobj)}
        if "state" in self.obs_groups:
            space["pos"] = spaces.Box(-np.inf, np.inf, (nobj, 3), np.float32)
            space["quat"] = spaces.Box(-1.0, 1.0, (nobj, 4), np.float32)
        if "factored" in self.obs_groups:
            crop = self.runner.observer.config.crop_size
            channels = len(SIDE_VIEWS) * CHANNELS_PER_VIEW
            space["crops"] = spaces.Box(-1.0, 1.0, (nobj, channels, crop, crop), np.float32)
            space["boxes"] = spaces.Box(0, size, (nobj, 2, 4), np.int64)
            space["visible"] = spaces.MultiBinary((nobj, 2))
        if "images" in self.obs_groups:
            space["images"] = spaces.Box(0, 255, (len(SIDE_VIEWS), size, size, 3), np.uint8)
        return spaces.Dict(space)

    # ------------------------------------------------------------------------------ api
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None,
              ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """New random placements in every world (``seed`` reseeds them); no options."""
        if options:
            raise ValueError(f"reset takes no options, got {sorted(options)}")
        super().reset(seed=seed)
        self.batch.rng = self.np_random
        self.runner.reset()
        return self._observe(), self._info(None, np.ones(self.num_envs, bool))

    def step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray,
                                                 np.ndarray, dict[str, Any]]:
        """One pick or place primitive in every world, then same-step autoreset of the worlds
        whose episode ended."""
        xy = np.asarray(actions, np.float64)
        if xy.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, "
                             f"got {xy.shape}")
        self._actions.xy = np.clip(xy, WORKSPACE_LO, WORKSPACE_HI)
        report = self.runner.step()
        terminated = report.done & (report.success | report.unstable)
        truncated = report.done & ~terminated
        obs, info = self._observe(), self._info(report, np.zeros(self.num_envs, bool))
        if report.done.any():
            final_obs = np.full(self.num_envs, None, dtype=object)
            for w in np.flatnonzero(report.done):
                final_obs[w] = {k: v[w] for k, v in obs.items()}
            final_info = info
            self.runner.reset_done()
            obs, info = self._observe(), self._info(report, report.done)
            info.update(final_obs=final_obs, _final_obs=report.done.copy(),
                        final_info=final_info, _final_info=report.done.copy())
        return obs, report.success.astype(np.float64), terminated, truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        """Every world's side views side by side, (H, 2 W + 2, 3) uint8 (``rgb_array``)."""
        if self.render_mode is None:
            gym.logger.warn("render() needs render_mode='rgb_array'")
            return None
        rgb = self.runner.render()[0][:, list(SIDE_VIEWS)].cpu().numpy()
        return tuple(tile_views(views) for views in rgb)

    # --------------------------------------------------------------------------- helpers
    def _observe(self) -> dict[str, np.ndarray]:
        """The observation of every world at the current state."""
        obs = {"held": self.batch.held.astype(np.int8)}
        if "state" in self.obs_groups:
            pos, quat = self.batch.object_poses()
            obs["pos"], obs["quat"] = pos.astype(np.float32), quat.astype(np.float32)
        if "factored" in self.obs_groups:
            state = self.runner.observation()
            obs["crops"] = state.images.clamp(-1.0, 1.0).cpu().numpy()
            obs["boxes"] = state.boxes.cpu().numpy()
            obs["visible"] = state.visible.cpu().numpy().astype(np.int8)
        if "images" in self.obs_groups:
            obs["images"] = self.runner.render()[0][:, list(SIDE_VIEWS)].cpu().numpy()
        return obs

    def _info(self, report: StepReport | None, fresh: np.ndarray) -> dict[str, np.ndarray]:
        """Info of the current state; the last action's flags from ``report``, False in the
        ``fresh`` (just reset) worlds."""
        runner, n = self.runner, self.num_envs
        flags = {k: np.zeros(n, bool) if report is None else getattr(report, k) & ~fresh
                 for k in FLAGS}
        return {"task": np.full(n, self.task.name, dtype=object), "goal": runner.goal.copy(),
                "episode_steps": self.batch.episode_steps.copy(),
                "zero_shot": runner.zero_shot.copy(), **flags}


class PickPlaceEnv(gym.Env):
    """One world of :class:`PickPlaceVectorEnv` as a ``gymnasium.Env`` (same arguments, less
    ``num_envs``): an episode's last step returns its final observation and info; call
    :meth:`reset` to start the next."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(self, **kwargs: Any) -> None:
        self.vector = PickPlaceVectorEnv(1, **kwargs)
        self.observation_space = self.vector.single_observation_space
        self.action_space = self.vector.single_action_space
        self.render_mode = self.vector.render_mode

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None,
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self.vector.reset(seed=seed, options=options)
        self._np_random, self._np_random_seed = self.vector.np_random, self.vector.np_random_seed
        return _row(obs), _row(info)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool,
                                                dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.vector.step(np.asarray(action)[None])
        if terminated[0] or truncated[0]:
            obs, info = info["final_obs"][0], info["final_info"]
        else:
            obs = _row(obs)
        return obs, float(reward[0]), bool(terminated[0]), bool(truncated[0]), _row(info)

    def render(self) -> np.ndarray | None:
        frames = self.vector.render()
        return None if frames is None else frames[0]


def _row(batch: dict[str, Any]) -> dict[str, Any]:
    """World 0 of a batched observation or info."""
    return {k: v[0] for k, v in batch.items() if not k.startswith("_")}


def register_envs() -> None:
    """Register ``fwm/<Env>-<task>-v0`` for every task (vector and single-env entry points)."""
    for env, tasks in TASKS.items():
        for task in tasks:
            if env_id(env, task) not in gym.registry:
                gym.register(env_id(env, task), entry_point=f"{__name__}:PickPlaceEnv",
                             vector_entry_point=f"{__name__}:PickPlaceVectorEnv",
                             max_episode_steps=MAX_EPISODE_STEPS,
                             kwargs={"env": env, "task": task})


register_envs()

__all__ = ["MAX_EPISODE_STEPS", "OBS_GROUPS", "PickPlaceEnv", "PickPlaceVectorEnv", "env_id",
           "register_envs"]
