"""Roll a policy out in a batch of worlds and summarise what happened (``fwm sim rollout``).

Every world runs episodes back to back through a :class:`sim.runner.EpisodeRunner`: an episode
ends when its task's goal is reached, after the task's maximum number of actions, or when the
world becomes unstable (then it is counted and dropped). Finished worlds are reset individually
with a mask, so the others keep their state.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from dataset.trajectories import TrajectoryRecorder, write_model_xml
from sim.config import ConfigError, check_choice, check_choices, check_min, option, require
from sim.env import BatchedEnv, EnvConfig
from sim.experts import POLICIES, make_policy
from sim.render import BatchRenderer, tile_views
from sim.runner import EpisodeRunner, PolicyGroup, StatePolicy, StepReport
from sim.scene import camera_parameters
from sim.tasks import ENVS, Task, get_task


@dataclass
class RolloutConfig:
    """One ``fwm sim rollout`` run."""

    env: str = option("cubes", help=f"environment: one of {', '.join(ENVS)}")
    task: str = option("stack4", help="task name of the env (see README)")
    policy: str = option("optimal", help=f"one of {', '.join(POLICIES)}")
    episodes: int = option(4, help="episodes to run")
    worlds: int = option(4, help="worlds simulated in lockstep")
    device: str = option("cpu", help="cpu, cuda or cuda:N")
    seed: int = option(0, help="seed of placements and policy")
    out: str = option("runs/rollout", help="output directory (must be empty or new)")
    save_states: bool = option(False, help="also write model.xml and each episode's qpos "
                               "(steps x nq) as .npz")
    images: int = option(4, help="episodes whose final camera views are written as PNG")
    colors: str = option("single", help="block colours", choices=("single", "distinct"))
    overwrite: bool = option(False, help="allow a non-empty --out")


def default_config() -> RolloutConfig:
    """Four optimal-expert stack4 episodes in four CPU worlds."""
    return RolloutConfig()


def validate(cfg: RolloutConfig) -> Task:
    """Check ``cfg`` (nothing is written); returns its task. Raises ConfigError."""
    check_choice("env", cfg.env, ENVS)
    check_choice("policy", cfg.policy, POLICIES)
    check_choices(cfg)
    check_min("--episodes", cfg.episodes, 1)
    check_min("--worlds", cfg.worlds, 1)
    check_min("--images", cfg.images, 0)
    out = Path(cfg.out)
    require(cfg.overwrite or not out.exists() or (out.is_dir() and not any(out.iterdir())),
            f"output {str(out)!r} exists and is not empty; pass --overwrite or choose another "
            "--out")
    try:
        return get_task(cfg.env, cfg.task)
    except ValueError as err:
        raise ConfigError(str(err)) from None


class _Outputs:
    """What a rollout writes besides its summary: PNGs of final views, per-episode states."""

    def __init__(self, cfg: RolloutConfig, env: BatchedEnv, out: Path) -> None:
        self.cfg, self.env, self.out = cfg, env, out
        self.renderer = BatchRenderer(env, segmentation=False) if cfg.images > 0 else None
        (out / "cameras.json").write_text(json.dumps(
            camera_parameters(env.mj_model, env.scene_config.image_size), indent=2))
        self.traj = TrajectoryRecorder(env) if cfg.save_states else None
        if cfg.save_states:
            write_model_xml(env, out)
            (out / "states").mkdir(exist_ok=True)

    def start_step(self) -> None:
        if self.traj:
            self.traj.start_step()

    def end_step(self, active: np.ndarray) -> None:
        """Append the step's physics states of the worlds that were ``active``."""
        if self.traj:
            self.traj.end_step(active)

    def finished(self, report: StepReport) -> None:
        """Write the final views and states of the episodes that ended in ``report``."""
        done = report.done
        if self.renderer is not None and (report.episode[done] < self.cfg.images).any():
            rgb = self.renderer.render()[0].cpu().numpy()
            for w in np.flatnonzero(done & (report.episode < self.cfg.images)):
                cv2.imwrite(str(self.out / f"episode_{report.episode[w]:05d}_views.png"),
                            tile_views(rgb[w])[..., ::-1])
        if self.traj:
            for w in np.flatnonzero(done):
                self.traj.save(w, self.out / "states" / f"episode_{report.episode[w]:05d}.npz")

    def restarted(self, mask: np.ndarray) -> None:
        """New episodes began in the worlds of ``mask``."""
        if self.traj:
            self.traj.restart(mask)


def _episode_record(report: StepReport, w: int) -> dict:
    return dict(episode=int(report.episode[w]), success=bool(report.success[w]),
                actions=int(report.steps[w]), unstable=bool(report.unstable[w]),
                zero_shot_goal=bool(report.zero_shot[w]))


def run_rollout(cfg: RolloutConfig, progress: bool = True) -> dict:
    """Run ``cfg`` and write ``summary.json``, ``config.json``, PNGs and (optionally) states.

    Raises ConfigError (before writing anything) for settings that cannot work.
    """
    task = validate(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    nworld = min(cfg.worlds, cfg.episodes)
    env = BatchedEnv(EnvConfig(env=cfg.env, nworld=nworld, device=cfg.device, seed=cfg.seed,
                               colors=cfg.colors))
    # One policy over all worlds (not chunks), so a seed gives the episodes it always gave.
    policy = make_policy(cfg.policy, task, env.kinds, nworld, np.random.default_rng(cfg.seed + 1))
    runner = EpisodeRunner(env, [task], [StatePolicy(policy)],
                           groups=[PolicyGroup(0, np.arange(nworld))], episodes=cfg.episodes)
    outputs = _Outputs(cfg, env, out)
    episodes: list[dict] = []
    start = time.perf_counter()
    bar = tqdm(total=cfg.episodes, desc=f"{cfg.env}/{cfg.task}/{cfg.policy}", unit="ep",
               disable=not progress)
    interrupted = False
    try:
        while runner.active.any():
            active = runner.active.copy()
            outputs.start_step()
            report = runner.step()
            outputs.end_step(active)
            outputs.finished(report)
            episodes += [_episode_record(report, w) for w in np.flatnonzero(report.done)]
            bar.update(int(report.done.sum()))
            outputs.restarted(runner.reset_done())
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    wall = time.perf_counter() - start
    summary = summarize(cfg, episodes, env, wall, interrupted)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def summarize(cfg: RolloutConfig, episodes: list[dict], env: BatchedEnv, wall: float,
              interrupted: bool) -> dict:
    """The numbers a rollout reports."""
    valid = [e for e in episodes if not e["unstable"]]
    n = len(valid)
    return dict(
        env=cfg.env, task=cfg.task, policy=cfg.policy, device=cfg.device, worlds=env.nworld,
        episodes=len(episodes),
        success_rate=float(np.mean([e["success"] for e in valid])) if n else 0.0,
        mean_actions=float(np.mean([e["actions"] for e in valid])) if n else 0.0,
        mean_actions_successful=float(np.mean([e["actions"] for e in valid if e["success"]]))
        if any(e["success"] for e in valid) else None,
        physics_steps_per_primitive=env.config.schedule.total,
        seconds_per_primitive=env.config.schedule.total * env.mj_model.opt.timestep,
        unstable_worlds=env.unstable_count,
        unstable_reasons=env.unstable_reasons,
        constraint_usage=env.peak_usage(),
        zero_shot_goal_episodes=sum(e["zero_shot_goal"] for e in episodes),
        wall_time_s=wall,
        interrupted=interrupted,
        per_episode=episodes,
    )


__all__ = ["RolloutConfig", "default_config", "run_rollout", "summarize", "validate"]
