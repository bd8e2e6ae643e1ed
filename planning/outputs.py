"""What ``fwm plan`` writes besides its shards: episode records, pictures and physics states.

* ``episodes.jsonl``: one record per episode (task, success, reason, actions, the chosen
  actions' heuristic values and ensemble disagreement), in shard order.
* ``episodes.gif``: the first shard's first episodes side by side (both side views per
  episode), one frame per action, the chosen (x, y) marked in red.
* ``final_states.png``: final side views, one row per task (up to :data:`FINAL_COLUMNS`
  episodes), framed green for a success and red otherwise.
* ``heatmap.png``: the ensemble heuristic over the action grid for the first decision of the
  first planned world of the first task (blue low, red high; the chosen action marked).
* ``--save-states``: ``model.xml`` and ``states/<task>/episode_XXXXX.npz`` (qpos per physics
  step, :mod:`dataset.trajectories`).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dataset.fileio import atomic_open, atomic_write_bytes, atomic_write_text
from dataset.trajectories import TrajectoryRecorder, write_model_xml
from sim.blocks import WORKSPACE_X, WORKSPACE_Y
from sim.env import BatchedEnv, EnvConfig
from sim.observation import FactoredObserver
from sim.render import tile_views
from sim.runner import EpisodeRunner
from sim.scene import SceneConfig, build_model, camera_parameters

FINAL_COLUMNS = 8
"""Episodes per task in ``final_states.png``."""
SCALE = 2
"""Pictures are drawn at this multiple of the camera resolution."""
FRAME_MS = 600
"""GIF frame duration."""


@lru_cache(maxsize=2)
def shard_envs(env: str, worlds: int, device: str) -> tuple[BatchedEnv, FactoredObserver]:
    """This process's env (and observer) for shards of ``worlds`` worlds: built once per
    worker; every shard resets all worlds and re-seeds ``env.rng``."""
    batched = BatchedEnv(EnvConfig(env=env, nworld=worlds, device=device))
    return batched, FactoredObserver(batched)


class StateWriter:
    """Records a shard's planning episodes (:class:`TrajectoryRecorder`) and writes each one
    when it ends: ``states/<task>/episode_XXXXX.npz``."""

    def __init__(self, env: BatchedEnv, out: Path, shard: Any) -> None:
        self.env, self.shard = env, shard
        self.dir = out / "states" / shard.task.name
        self.recorder: TrajectoryRecorder | None = None
        write_model_xml(env, out)

    def hook(self, stage: str, runner: EpisodeRunner, running: np.ndarray) -> None:
        """:data:`planning.closed_loop.StepHook`: record around each step, save ended ones."""
        if stage == "before":
            if self.recorder is None:  # the round's start state (after its reset)
                self.recorder = TrajectoryRecorder(self.env)
            self.recorder.start_step()
            return
        self.recorder.end_step(running)
        for w in np.flatnonzero(running & ~runner.active):
            if w < self.shard.episodes:
                self.recorder.save(w, self.dir / f"episode_{self.shard.first_episode + w:05d}.npz")


# ---------------------------------------------------------------------------- pictures


@lru_cache(maxsize=2)
def side_cameras(env: str) -> list[dict]:
    """Intrinsics and world poses of the two side cameras of ``env``'s scene."""
    model, index = build_model(SceneConfig(env=env))
    params = camera_parameters(model, SceneConfig(env=env).image_size)
    return [params[model.camera(int(c)).name] for c in index.camera_ids[:2]]


def project(camera: dict, point: np.ndarray) -> tuple[int, int]:
    """Pixel (u, v) of a world point in a side camera (MuJoCo cameras look along -z)."""
    xmat, pos = np.asarray(camera["xmat"]), np.asarray(camera["pos"])
    x, y, z = xmat.T @ (np.asarray(point) - pos)
    k = np.asarray(camera["K"])
    return int(round(k[0, 2] + k[0, 0] * x / -z)), int(round(k[1, 2] - k[1, 1] * y / -z))


def mark_views(views: np.ndarray, action: np.ndarray | None, env: str) -> np.ndarray:
    """Both side views (2, H, W, 3) tiled and enlarged, with ``action`` (x, y) marked: a red
    line from the table up 10 cm."""
    out = []
    for cam, img in zip(side_cameras(env), views, strict=True):
        img = cv2.resize(np.ascontiguousarray(img), None, fx=SCALE, fy=SCALE,
                         interpolation=cv2.INTER_NEAREST)
        if action is not None:
            lo = project(cam, [action[0], action[1], 0.0])
            hi = project(cam, [action[0], action[1], 0.1])
            lo, hi = tuple(SCALE * c for c in lo), tuple(SCALE * c for c in hi)
            cv2.line(img, lo, hi, (255, 0, 0), 2)
            cv2.circle(img, lo, 4, (255, 0, 0), -1)
        out.append(img)
    return tile_views(np.stack(out))


def _framed(img: np.ndarray, ok: bool) -> np.ndarray:
    return cv2.copyMakeBorder(img, 4, 4, 4, 4, cv2.BORDER_CONSTANT,
                              value=(40, 180, 60) if ok else (200, 40, 40))


def _stack(rows: list[list[np.ndarray]]) -> np.ndarray:
    """Pictures in rows (padded white to the widest row)."""
    h, w = rows[0][0].shape[:2]
    width = max(len(r) for r in rows) * w
    out = []
    for r in rows:
        line = np.concatenate(r, axis=1)
        out.append(np.pad(line, ((0, 0), (0, width - line.shape[1]), (0, 0)),
                          constant_values=255))
    return np.concatenate(out, axis=0)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    assert ok
    atomic_write_bytes(path, data.tobytes())


def write_gif(path: Path, arrays: Any, records: list[dict], env: str) -> bool:
    """Animate the shard's GIF worlds side by side (one row each); False if it has none."""
    worlds = sorted(int(k.split("_")[1]) for k in arrays.files if k.startswith("frames_"))
    if not worlds:
        return False
    from PIL import Image

    movies = []
    for w in worlds:
        frames, actions = arrays[f"frames_{w}"], arrays[f"actions_{w}"]
        marked = [mark_views(f, actions[t] if t < len(actions) else None, env)
                  for t, f in enumerate(frames)]
        ok = records[w]["success"]
        movies.append([_framed(m, ok if t == len(marked) - 1 else True) for t, m in
                       enumerate(marked)])
    length = max(len(m) for m in movies)
    images = [Image.fromarray(_stack([[m[min(t, len(m) - 1)]] for m in movies]))
              for t in range(length)]
    with atomic_open(path, "wb") as fh:
        images[0].save(fh, format="GIF", save_all=True, append_images=images[1:],
                       duration=FRAME_MS, loop=0)
    return True


def final_states_png(path: Path, rows: list[tuple[np.ndarray, list[dict]]], env: str) -> None:
    """One row per task: its first episodes' final side views, framed by success."""
    pics = [[_framed(mark_views(v, None, env), r["success"])
             for v, r in zip(views[:FINAL_COLUMNS], recs, strict=False)]
            for views, recs in rows if len(views)]
    if pics:
        _write_png(path, _stack(pics))


def heatmap_png(path: Path, values: np.ndarray, size: int = 400) -> None:
    """The heuristic over the (G, G) grid (x down the rows as in the grid index, y across),
    colour-mapped low blue to high red, the argmin marked with a white circle."""
    g = values.shape[0]
    lo, hi = float(values.min()), float(values.max())
    norm = ((values - lo) / max(hi - lo, 1e-9) * 255).astype(np.uint8)
    img = cv2.applyColorMap(cv2.resize(norm, (size, size), interpolation=cv2.INTER_NEAREST),
                            cv2.COLORMAP_JET)
    ix, iy = np.unravel_index(int(values.argmin()), values.shape)
    cell = size / g
    cv2.circle(img, (int((iy + 0.5) * cell), int((ix + 0.5) * cell)), 8, (255, 255, 255), 2)
    canvas = np.full((size + 40, size, 3), 255, np.uint8)
    canvas[:size] = img
    text = (f"x {WORKSPACE_X[0]:.2f}..{WORKSPACE_X[1]:.2f} down, y {WORKSPACE_Y[0]:.2f}.."
            f"{WORKSPACE_Y[1]:.2f} across; h {lo:.2f}..{hi:.2f}")
    cv2.putText(canvas, text, (4, size + 25), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    _write_png(path, canvas[..., ::-1])


def write_outputs(cfg: Any, out: Path, tasks: list, jobs: list, records: list[dict],
                  summary: dict) -> None:
    """``summary.json``, ``episodes.jsonl`` and the pictures of the finished shards."""
    from planning.evaluate import shard_paths

    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    by_name = {r["shard"]: r for r in records}
    lines = [json.dumps(e) for s in jobs if s.name in by_name for e in by_name[s.name]["episodes"]]
    atomic_write_text(out / "episodes.jsonl", "".join(line + "\n" for line in lines))
    finished = [s for s in jobs if s.name in by_name]
    if not finished:
        return
    rows = []
    for task in tasks:
        first = next((s for s in finished if s.task.name == task.name), None)
        if first is not None:
            with np.load(shard_paths(out, first)[1]) as arrays:
                rows.append((arrays["final_views"], by_name[first.name]["episodes"]))
    final_states_png(out / "final_states.png", rows, cfg.env)
    head = jobs[0]
    if head.name in by_name:
        with np.load(shard_paths(out, head)[1]) as arrays:
            write_gif(out / "episodes.gif", arrays, by_name[head.name]["episodes"], cfg.env)
            if "heatmap" in arrays.files:
                heatmap_png(out / "heatmap.png", arrays["heatmap"])


__all__ = ["FINAL_COLUMNS", "StateWriter", "final_states_png", "heatmap_png", "mark_views",
           "project", "shard_envs", "side_cameras", "write_gif", "write_outputs"]
