"""``fwm data info|show`` on small datasets of real Cubes rollouts (CPU), run in this process."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dataset.format import OBJECT_FIELDS, DatasetWriter, concat_frames, frame_arrays, shard_name
from dataset.inspect import SCALE, frame_panel
from sim.env import BatchedEnv, EnvConfig
from sim.experts import make_policy
from sim.observation import FactoredObserver
from sim.tasks import get_task, goal_reached

STEPS = 3


def _meta(kind: str) -> dict:
    return dict(kind=kind, env="cubes", split="train", tasks=["stack4"], nobj=6, image_size=90,
                crop_size=18, obs=dict(padding=4, min_box=18), config=dict(seed=1))


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> tuple[Path, Path]:
    """A transitions dataset (two shards, one 3-action data-policy episode per world, previews)
    and a ranking dataset (start = first frame, goal = last, 3 candidate sequences)."""
    env = BatchedEnv(EnvConfig(env="cubes", nworld=2, seed=1))
    observer = FactoredObserver(env)
    task = get_task("cubes", "stack4")
    policy = make_policy("data", task, env.kinds, 2, np.random.default_rng(2))
    frames, actions = [], []
    for t in range(STEPS + 1):
        rgb, seg = observer.render()
        pos, quat = env.object_poses()
        arrays = frame_arrays(observer.observe_frames(rgb, seg), rgb, pos)
        arrays["goal"] = goal_reached(task, env.kinds, pos, quat, env.held)
        if t < STEPS:
            xy = policy.act(pos, quat, env.held)
            actions.append(np.c_[xy, env.held.any(axis=1)].astype(np.float32))
            env.step(xy)
        else:
            actions.append(np.full((2, 3), np.nan, np.float32))
        frames.append(arrays)
    root = tmp_path_factory.mktemp("data")
    writer = DatasetWriter(root / "tr", _meta("transitions"))
    n = STEPS + 1
    for w in range(2):
        ep = concat_frames([{k: v[w:w + 1] for k, v in f.items()} for f in frames],
                           preview_frames=2)
        ep.update(action=np.stack([a[w] for a in actions]), episode=np.full(n, w, np.int64),
                  step=np.arange(n, dtype=np.int32), task=np.zeros(n, np.int16),
                  done=np.arange(n) == n - 1)
        writer.write_shard(w, ep)
    rank = {f"start_{k}": frames[0][k] for k in OBJECT_FIELDS}
    rank |= {f"goal_{k}": frames[-1][k] for k in OBJECT_FIELDS}
    correct = np.stack(actions[:STEPS], axis=1)  # (2 examples, T, 3)
    noise = np.random.default_rng(3).uniform(-0.02, 0.02, (2, 2, STEPS, 3)) * [1, 1, 0]
    rank |= dict(actions=np.concatenate([correct[:, None], correct[:, None] + noise],
                                        axis=1).astype(np.float32),
                 eps=np.full(2, 0.02, np.float32), task=np.zeros(2, np.int16))
    DatasetWriter(root / "rank", _meta("ranking")).write_shard(0, rank)
    return root / "tr", root / "rank"


def test_info_prints_counts_tasks_and_size(fwm, datasets):
    tr, rank = datasets
    proc = fwm("data", "info", str(tr))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "transitions dataset (schema 1)" in out and "env cubes, split train" in out
    assert "frames 8, transitions 6, episodes 2, shards 2" in out
    assert "/transition" in out and "stack4: 2 episodes, 6 transitions" in out
    info = json.loads(fwm("data", "info", str(tr), "--json").stdout)
    manifest = json.loads((tr / "manifest.json").read_text())
    total = sum(s["bytes"] for s in manifest["shards"])
    assert info["counts"] == manifest["counts"] and info["bytes"] == total
    assert info["bytes_per_transition"] == pytest.approx(total / 6)
    assert info["tasks"]["stack4"]["frames"] == 8
    proc = fwm("data", "info", str(rank))
    assert proc.returncode == 0, proc.stderr
    assert "examples 2 (3 candidate sequences of 3 actions)" in proc.stdout


@pytest.mark.parametrize("damage", ["missing", "flip", "truncate", "no_manifest"])
def test_info_rejects_missing_or_damaged_datasets(fwm, datasets, tmp_path, damage):
    import shutil

    tr = tmp_path / "tr"
    shutil.copytree(datasets[0], tr)
    shard = tr / "shards" / shard_name(1)
    if damage == "missing":
        tr = tmp_path / "nope"
    elif damage == "flip":
        data = bytearray(shard.read_bytes())
        data[len(data) // 2] ^= 0xFF
        shard.write_bytes(bytes(data))
    elif damage == "truncate":
        shard.write_bytes(shard.read_bytes()[:-100])
    else:
        (tr / "manifest.json").unlink()
    proc = fwm("data", "info", str(tr))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fwm: error:"), proc.stderr
    needle = {"missing": "does not exist", "flip": shard_name(1), "truncate": shard_name(1),
              "no_manifest": "manifest.json"}[damage]
    assert needle in lines[0]


def test_show_writes_pictures_of_transitions(fwm, datasets, tmp_path):
    tr, _ = datasets
    out = tmp_path / "png"
    proc = fwm("data", "show", str(tr), "--out", str(out), "--n", "4")
    assert proc.returncode == 0, proc.stderr
    pngs = sorted(out.glob("transition_*.png"))
    assert len(pngs) == 4
    assert json.loads((out / "config.json").read_text())["n"] == 4
    for p in pngs:
        img = cv2.imread(str(p))
        assert img is not None and img.shape[1] >= 2 * 90 * SCALE and img.std() > 10
    # Refuses a non-empty --out and bad sizes; draws ranking examples too.
    proc = fwm("data", "show", str(tr), "--out", str(out))
    assert proc.returncode == 2 and "exists" in proc.stderr
    proc = fwm("data", "show", str(tr), "--out", str(tmp_path / "x"), "--n", "0")
    assert proc.returncode == 2 and "--n" in proc.stderr and not (tmp_path / "x").exists()
    proc = fwm("data", "show", str(datasets[1]), "--out", str(tmp_path / "r"), "--n", "5")
    assert proc.returncode == 0, proc.stderr
    assert len(list((tmp_path / "r").glob("example_*.png"))) == 2


def test_frame_panel_shows_the_preview_and_the_boxes(datasets):
    from dataset.format import open_dataset

    ds = open_dataset(datasets[0])
    a = ds.read_shard(0)
    preview = ds.preview(0)
    assert preview.shape == (2, 2, 90, 90, 3)
    frame = {k: a[k][0] for k in OBJECT_FIELDS}
    with_cam = frame_panel(frame, preview[0], ["title"])
    boxes_only = frame_panel(frame, None, ["title"])
    assert with_cam.shape == boxes_only.shape
    top = 16 + 8  # one title line
    view = with_cam[top:top + 90 * SCALE, 8:8 + 90 * SCALE]
    big = cv2.resize(preview[0, 0], (90 * SCALE, 90 * SCALE), interpolation=cv2.INTER_NEAREST)
    # The camera image is shown except where the boxes and labels are drawn.
    assert (view == big).all(-1).mean() > 0.8
    x0, y0, x1, _ = (int(c) * SCALE for c in frame["boxes"][0, 0])
    assert not (view[y0, x0 + 5:x1 - 5] == big[y0, x0 + 5:x1 - 5]).all()
