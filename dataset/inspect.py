"""Inspecting datasets (``fwm data info|show``): what a dataset holds, and pictures of it.

:func:`dataset_info` reports what a dataset holds (counts, tasks, size per transition) after
its manifest and shards are checked (:func:`dataset.format.open_dataset`), and
:func:`format_info` writes it as text; :func:`show` draws a few transitions (or ranking
examples) as PNGs: per frame the two side views — the stored camera image where the shard has
a ``preview`` of it, otherwise a grey 90 × 90 canvas — with every object's crop box drawn in
its colour, the 18 × 18 RGB crops of each object in both views, and the action, in-hand and
goal flags. Bad input raises :class:`dataset.format.DatasetError` or
:class:`sim.config.ConfigError`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from dataset.format import OBJECT_FIELDS, Dataset, open_dataset
from sim.config import check_min, option, require
from sim.scene import DISTINCT_COLORS


@dataclass
class ShowConfig:
    """One ``fwm data show`` run."""

    dir: str = option(help="dataset directory (holds manifest.json)", cli=False)
    out: str = option(help="directory for the PNGs (empty or new)")
    n: int = option(4, help="transitions (or examples) to draw")
    seed: int = option(0, help="which transitions are drawn")
    overwrite: bool = option(False, help="allow a non-empty --out")


def default_config(dir: str, out: str) -> ShowConfig:
    """Four transitions of ``dir`` drawn into ``out``."""
    return ShowConfig(dir=dir, out=out)


SCALE = 3
"""Pixels per image pixel in ``show``'s pictures."""


# ------------------------------------------------------------------------------ info
def dataset_info(ds: Dataset) -> dict:
    """What ``fwm data info`` reports about an opened :class:`dataset.format.Dataset`: the
    manifest's counts plus per-task counts read from the shards' small arrays."""
    per_task = {name: dict(frames=0, transitions=0, episodes=0, goal_episodes=0, examples=0)
                for name in ds.tasks}
    shape = None
    for s in ds.shards:
        keys = ("task", "done", "goal") if ds.kind == "transitions" else ("task", "actions")
        a = ds.read_shard(int(s["index"]), keys)
        for t, name in enumerate(ds.tasks):
            sel = a["task"] == t
            row = per_task[name]
            if ds.kind == "transitions":
                row["frames"] += int(sel.sum())
                row["episodes"] += int((sel & a["done"]).sum())
                row["transitions"] += int((sel & ~a["done"]).sum())
                row["goal_episodes"] += int((sel & a["done"] & a["goal"]).sum())
            else:
                row["examples"] += int(sel.sum())
        if ds.kind == "ranking":
            shape = list(a["actions"].shape[1:3])
    return dict(
        path=str(ds.path), kind=ds.kind, schema_version=ds.manifest["schema_version"],
        env=ds.env, split=ds.split, nobj=ds.nobj, image_size=ds.image_size,
        crop_size=ds.crop_size, created=ds.manifest.get("created"),
        counts=dict(ds.manifest["counts"]), shards=len(ds.shards), bytes=ds.num_bytes,
        bytes_per_transition=ds.num_bytes / ds.num_transitions if ds.num_transitions else None,
        bytes_per_example=ds.num_bytes / ds.num_examples if ds.num_examples else None,
        candidates_steps=shape, tasks=per_task,
    )


def _size(n: float) -> str:
    """Bytes in decimal units, e.g. ``11.7 kB``."""
    units = ("B", "kB", "MB", "GB")
    i = 0
    while n >= 1000 and i < len(units) - 1:
        n /= 1000
        i += 1
    return f"{n:.0f} B" if i == 0 else f"{n:.1f} {units[i]}"


# ------------------------------------------------------------------------------ show
def _text(img: np.ndarray, lines: list[str], x: int, y: int) -> None:
    for i, line in enumerate(lines):
        cv2.putText(img, line, (x, y + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                    cv2.LINE_AA)


def frame_panel(frame: dict[str, np.ndarray], preview: np.ndarray | None, title: list[str],
                ) -> np.ndarray:
    """One frame as an RGB picture: both side views with the crop boxes, every object's crops.

    ``frame`` holds one frame's per-object arrays (``crops`` (K, 2, 3, S, S), ``boxes``,
    ``visible``, ``in_hand``, ``in_workspace``); ``preview`` (2, H, H, 3) the side-camera
    images if stored. Boxes of objects in hand are taken in the hand cameras, so they are not
    drawn on the side views; their crops are marked "hand".
    """
    colors = [tuple(round(255 * c) for c in rgba[:3]) for rgba in DISTINCT_COLORS]
    crops, boxes, visible, in_hand = frame["crops"], frame["boxes"], frame["visible"], \
        frame["in_hand"]
    k, _, _, s, _ = crops.shape
    size = 90 if preview is None else preview.shape[1]
    view_px, crop_px, pad = size * SCALE, s * SCALE, 8
    width = max(2 * view_px + 3 * pad, k * (crop_px + pad) + pad)
    text_h = 16 * len(title) + 8
    height = text_h + view_px + 2 * (crop_px + pad) + 2 * pad + 16
    img = np.full((height, width, 3), 255, np.uint8)
    _text(img, title, pad, 16)
    y0 = text_h
    for v in range(2):
        x0 = pad + v * (view_px + pad)
        canvas = np.full((size, size, 3), 200, np.uint8) if preview is None else preview[v]
        canvas = cv2.resize(np.ascontiguousarray(canvas), (view_px, view_px),
                            interpolation=cv2.INTER_NEAREST)
        for j in range(k):
            if visible[j, v] and not in_hand[j]:
                bx0, by0, bx1, by1 = (int(c) * SCALE for c in boxes[j, v])
                cv2.rectangle(canvas, (bx0, by0), (bx1 - 1, by1 - 1), colors[j % len(colors)], 2)
                cv2.putText(canvas, str(j), (bx0 + 3, by0 + 14), cv2.FONT_HERSHEY_SIMPLEX,
                            0.45, colors[j % len(colors)], 1, cv2.LINE_AA)
        img[y0:y0 + view_px, x0:x0 + view_px] = canvas
        _text(img, [f"side view {v}" + ("" if preview is not None else " (boxes only)")],
              x0, y0 + view_px + 14)
    y0 += view_px + pad + 16
    for v in range(2):
        for j in range(k):
            x0 = pad + j * (crop_px + pad)
            cell = crops[j, v].transpose(1, 2, 0)
            cell = cv2.resize(np.ascontiguousarray(cell), (crop_px, crop_px),
                              interpolation=cv2.INTER_NEAREST)
            if not visible[j, v]:
                cv2.line(cell, (0, 0), (crop_px - 1, crop_px - 1), (128, 128, 128), 1)
                cv2.line(cell, (0, crop_px - 1), (crop_px - 1, 0), (128, 128, 128), 1)
            cv2.rectangle(cell, (0, 0), (crop_px - 1, crop_px - 1), colors[j % len(colors)],
                          3 if in_hand[j] else 1)
            img[y0:y0 + crop_px, x0:x0 + crop_px] = cell
        y0 += crop_px + pad
    return img


def _flags(frame: dict[str, np.ndarray]) -> str:
    held = np.flatnonzero(frame["in_hand"]).tolist()
    out = np.flatnonzero(~frame["in_workspace"]).tolist()
    hidden = [f"{j}/{v}" for j, v in zip(*np.nonzero(~frame["visible"]), strict=True)]
    return (f"in hand {held or '-'}; outside workspace {out or '-'}; hidden (obj/view) "
            f"{', '.join(hidden) or '-'}")


def _describe_action(a: np.ndarray) -> str:
    if np.isnan(a).any():
        return "no action (last frame)"
    return f"{'place' if a[2] > 0.5 else 'pick'}(x={a[0]:.3f} m, y={a[1]:.3f} m)"


def _stack(panels: list[np.ndarray]) -> np.ndarray:
    width = max(p.shape[1] for p in panels)
    rows = [np.pad(p, ((0, 4), (0, width - p.shape[1]), (0, 0)), constant_values=255)
            for p in panels]
    return np.concatenate(rows, axis=0)


def _pick(counts: list[int], n: int, seed: int) -> list[tuple[int, int]]:
    """``n`` distinct (shard position, row) pairs drawn uniformly from the rows of all shards."""
    total = sum(counts)
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(total, size=min(n, total), replace=False))
    ends = np.cumsum(counts)
    pos = np.searchsorted(ends, rows, side="right")
    starts = ends - np.asarray(counts)
    return [(int(p), int(r - starts[p])) for p, r in zip(pos, rows, strict=True)]


def _show_transitions(ds: Dataset, picks: list[tuple[int, int]], out: Path) -> list[str]:
    written, cache = [], {}
    for pos, row in picks:
        index = int(ds.shards[pos]["index"])
        if index not in cache:
            cache = {index: (ds.read_shard(index), ds.preview(index))}
        arrays, preview = cache[index]
        i = int(np.flatnonzero(~arrays["done"])[row])
        panels = []
        for f, label in ((i, "before"), (i + 1, "after")):
            frame = {k: arrays[k][f] for k in OBJECT_FIELDS}
            title = [f"{label}: episode {arrays['episode'][f]}, step {arrays['step'][f]}, task "
                     f"{ds.tasks[arrays['task'][f]]}"
                     + (", goal reached" if arrays["goal"][f] else ""),
                     _flags(frame)]
            if label == "before":
                title.insert(1, f"action: {_describe_action(arrays['action'][f])}")
            pv = preview[f] if preview is not None and f < len(preview) else None
            panels.append(frame_panel(frame, pv, title))
        name = f"transition_{len(written):03d}_shard{index:06d}_frame{i:06d}.png"
        cv2.imwrite(str(out / name), _stack(panels)[..., ::-1])
        written.append(name)
    return written


def _show_ranking(ds: Dataset, picks: list[tuple[int, int]], out: Path) -> list[str]:
    written, cache = [], {}
    for pos, row in picks:
        index = int(ds.shards[pos]["index"])
        if index not in cache:
            cache = {index: ds.read_shard(index)}
        a = cache[index]
        seq = "; ".join(f"({x:.3f}, {y:.3f})" for x, y, _ in a["actions"][row, 0])
        panels = []
        for prefix in ("start", "goal"):
            frame = {k: a[f"{prefix}_{k}"][row] for k in OBJECT_FIELDS}
            title = [f"{prefix}: example {row} of shard {index}, task {ds.tasks[a['task'][row]]}, "
                     f"eps {a['eps'][row]:.3f} m, {a['actions'].shape[1]} candidates",
                     _flags(frame)]
            if prefix == "start":
                title.insert(1, f"correct sequence: {seq}")
            panels.append(frame_panel(frame, None, title))
        name = f"example_{len(written):03d}_shard{index:06d}_row{row:06d}.png"
        cv2.imwrite(str(out / name), _stack(panels)[..., ::-1])
        written.append(name)
    return written


def format_info(info: dict) -> str:
    """:func:`dataset_info`'s report as the lines ``fwm data info`` prints."""
    c = info["counts"]
    lines = [
        f"{info['path']}: {info['kind']} dataset (schema {info['schema_version']}), created "
        f"{info['created']}",
        f"env {info['env']}, split {info['split']}, {info['nobj']} objects, "
        f"{info['image_size']} px images, {info['crop_size']} px crops",
    ]
    if info["kind"] == "transitions":
        unit = "transition"
        lines.append(f"frames {c['frames']}, transitions {c['transitions']}, episodes "
                     f"{c['episodes']}, shards {info['shards']}")
        rows = [f"{row['episodes']} episodes, {row['transitions']} transitions, "
                f"{row['goal_episodes']} end at the goal" for row in info["tasks"].values()]
    else:
        unit = "example"
        cand, steps = info["candidates_steps"] or (0, 0)
        lines.append(f"examples {c['examples']} ({cand} candidate sequences of {steps} "
                     f"actions), shards {info['shards']}")
        rows = [f"{row['examples']} examples" for row in info["tasks"].values()]
    per = info[f"bytes_per_{unit}"]
    lines.append(f"size {_size(info['bytes'])}"
                 + (f", {_size(per)}/{unit}" if per is not None else ""))
    lines.append("tasks:")
    lines += [f"  {name}: {row}" for name, row in zip(info["tasks"], rows, strict=True)]
    return "\n".join(lines)


def show(cfg: ShowConfig) -> tuple[Dataset, list[str]]:
    """Draw ``cfg.n`` transitions (or examples) of ``cfg.dir`` into ``cfg.out``; returns the
    dataset and the PNG names. Checks everything before writing."""
    check_min("--n", cfg.n, 1)
    ds = open_dataset(cfg.dir, verify=False)
    out = Path(cfg.out)
    require(cfg.overwrite or not out.exists() or (out.is_dir() and not any(out.iterdir())),
            f"output {str(out)!r} exists and is not empty; pass --overwrite or choose another "
            "--out")
    key = "transitions" if ds.kind == "transitions" else "examples"
    counts = [int(s[key]) for s in ds.shards]
    require(sum(counts) > 0, f"dataset {cfg.dir!r} holds no {key} to show")
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    picks = _pick(counts, cfg.n, cfg.seed)
    draw = _show_transitions if ds.kind == "transitions" else _show_ranking
    return ds, draw(ds, picks, out)


__all__ = ["SCALE", "ShowConfig", "dataset_info", "default_config", "format_info",
           "frame_panel", "show"]
