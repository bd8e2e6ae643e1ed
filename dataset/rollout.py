"""Roll a policy out in a batch of worlds and summarise what happened (``fwm sim rollout``).

Every world runs episodes back to back: an episode ends when its task's goal is reached, after
the task's maximum number of actions, or when the world becomes unstable (then it is counted and
dropped). Finished worlds are reset individually with a mask, so the others keep their state.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from sim.env import BatchedEnv, EnvConfig
from sim.experts import make_policy
from sim.render import BatchRenderer, tile_views
from sim.scene import camera_parameters
from sim.tasks import get_task, goal_reached, zero_shot_reached


@dataclass
class RolloutConfig:
    """One ``fwm sim rollout`` run."""

    env: str = "cubes"
    task: str = "stack4"
    policy: str = "optimal"
    episodes: int = 4
    worlds: int = 4
    device: str = "cpu"
    seed: int = 0
    out: str = "runs/rollout"
    save_states: bool = False
    images: int = 4
    """Number of episodes whose final camera views are written as PNG."""
    colors: str = "single"


def default_config() -> RolloutConfig:
    """Four optimal-expert stack4 episodes in four CPU worlds."""
    return RolloutConfig()


def run_rollout(cfg: RolloutConfig, progress: bool = True) -> dict:
    """Run ``cfg`` and write ``summary.json``, ``config.json``, PNGs and (optionally) states."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    task = get_task(cfg.env, cfg.task)
    nworld = min(cfg.worlds, cfg.episodes)
    env = BatchedEnv(EnvConfig(env=cfg.env, nworld=nworld, device=cfg.device, seed=cfg.seed,
                               colors=cfg.colors))
    policy = make_policy(cfg.policy, task, env.kinds, nworld, np.random.default_rng(cfg.seed + 1))
    renderer = BatchRenderer(env, segmentation=False) if cfg.images > 0 else None
    (out / "cameras.json").write_text(json.dumps(
        camera_parameters(env.mj_model, env.scene_config.image_size), indent=2))
    if cfg.save_states:
        (out / "model.xml").write_text(env.export_model_xml())
        (out / "states").mkdir(exist_ok=True)

    episode_id = np.arange(nworld)
    next_id = nworld
    zero_shot_hit = np.zeros(nworld, bool)
    active = np.ones(nworld, bool)
    traj: list[list[np.ndarray]] = [[q] for q in env.world_qpos()] if cfg.save_states else []
    episodes: list[dict] = []
    start = time.perf_counter()
    bar = tqdm(total=cfg.episodes, desc=f"{cfg.env}/{cfg.task}/{cfg.policy}", unit="ep",
               disable=not progress)
    interrupted = False
    try:
        while active.any():
            pos, quat = env.object_poses()
            xy = policy.act(pos, quat, env.held)
            if cfg.save_states:
                env.start_recording()
            result = env.step(xy, active=active)
            if cfg.save_states:
                rec = env.stop_recording()
                for w in np.flatnonzero(active):
                    traj[w].append(rec[:, w])
            steps = env.episode_steps
            pos, quat = env.object_poses()
            success = goal_reached(task, env.kinds, pos, quat, env.held) & ~result.unstable
            if task.split == "train":
                zero_shot_hit |= zero_shot_reached(cfg.env, env.kinds, pos, quat, env.held)
            done = active & (success | result.unstable | (steps >= task.max_actions))
            if not done.any():
                continue
            if renderer is not None and (episode_id[done] < cfg.images).any():
                rgb = renderer.render()[0].cpu().numpy()
                for w in np.flatnonzero(done):
                    if episode_id[w] < cfg.images:
                        cv2.imwrite(str(out / f"episode_{episode_id[w]:05d}_views.png"),
                                    tile_views(rgb[w])[..., ::-1])
            for w in np.flatnonzero(done):
                episodes.append(dict(
                    episode=int(episode_id[w]), success=bool(success[w]), actions=int(steps[w]),
                    unstable=bool(result.unstable[w]), zero_shot_goal=bool(zero_shot_hit[w]),
                ))
                if cfg.save_states:
                    qpos = np.concatenate([traj[w][0][None]] + traj[w][1:], axis=0)
                    np.savez_compressed(out / "states" / f"episode_{episode_id[w]:05d}.npz",
                                        qpos=qpos, timestep=env.mj_model.opt.timestep)
                bar.update(1)
            done_w = np.flatnonzero(done)
            nrestart = min(len(done_w), cfg.episodes - next_id)
            active[done_w[nrestart:]] = False
            if nrestart:
                restart = np.zeros(nworld, bool)
                restart[done_w[:nrestart]] = True
                env.reset(restart)
                policy.reset(restart)
                episode_id[restart] = np.arange(next_id, next_id + nrestart)
                next_id += nrestart
                zero_shot_hit[restart] = False
                if cfg.save_states:
                    qpos0 = env.world_qpos()
                    for w in done_w[:nrestart]:
                        traj[w] = [qpos0[w]]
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
