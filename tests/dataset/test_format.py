"""Tests of the dataset format (sim/dataset.py) on frames of real MJWarp rollouts (CPU): shard
round trip, observation rebuild against FactoredState, transitions, corruption, resume."""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass

import numpy as np
import pytest
import torch

import dataset.format
from dataset.format import (
    MANIFEST,
    SCHEMA_VERSION,
    TMP_PREFIX,
    DatasetError,
    DatasetWriter,
    concat_frames,
    denormalize_action,
    frame_arrays,
    iterate_transitions,
    normalize_action,
    observations_from_arrays,
    open_dataset,
    shard_name,
)
from sim.env import BatchedEnv, EnvConfig
from sim.experts import make_policy
from sim.observation import (
    FactoredObserver,
    FactoredState,
    coordinate_grids,
    crop_and_resize,
    default_config,
    factor_views,
)
from sim.tasks import get_task, goal_reached

NWORLD = 2


@dataclass
class Recorded:
    """Episodes of a real rollout: per-episode frame arrays and the float images observed."""

    episodes: list[dict[str, np.ndarray]]
    images: list[np.ndarray]
    """FactoredState.images of each episode's frames, (n, K, 14, 18, 18)."""
    meta: dict


def _meta(**config) -> dict:
    obs = default_config()
    return dict(kind="transitions", env="cubes", split="train", tasks=["stack4"], nobj=6,
                image_size=90, crop_size=18, obs=dict(padding=obs.padding, min_box=obs.min_box),
                config=dict(seed=3, episodes=5, **config))


def _occluding_placements(env: BatchedEnv) -> np.ndarray:
    """Cube 3 right behind a 3-cube tower as seen from side camera 0 (fully hidden there)."""
    q = env.sample_placements(env.nworld)
    cam, target = np.array([0.92, -0.36]), np.array([0.5, 0.0])
    away = (target - cam) / np.linalg.norm(target - cam)
    base = np.array([0.50, -0.03])
    for k, z in enumerate((0.015, 0.045, 0.075)):
        q[:, k, :3] = [*base, z]
    q[:, 3, :3] = [*(base + 0.06 * away), 0.015]
    q[:, 4, :3] = [0.38, 0.12, 0.015]
    q[:, 5, :3] = [0.62, 0.12, 0.015]
    return q


@pytest.fixture(scope="module")
def recorded() -> Recorded:
    """Five episodes of 2 Cubes worlds under the stack4 expert (so cubes get picked):
    world 0 runs two episodes (2 actions, then 2), world 1 one of 4 actions; then both worlds
    start from a scene where cube 3 is hidden in view 0 and pick the tower's top cube."""
    env = BatchedEnv(EnvConfig(env="cubes", nworld=NWORLD, seed=3))
    observer = FactoredObserver(env)
    task = get_task("cubes", "stack4")
    policy = make_policy("optimal", task, env.kinds, NWORLD, np.random.default_rng(4))
    buffers: list[list[tuple[dict, np.ndarray]]] = [[] for _ in range(NWORLD)]
    episodes, images = [], []
    episode_id = np.arange(NWORLD)
    next_id = NWORLD

    def observe() -> None:
        rgb, seg = observer.render()
        state = observer.observe_frames(rgb, seg)
        pos, quat = env.object_poses()
        arrays = frame_arrays(state, rgb, pos)
        goal = goal_reached(task, env.kinds, pos, quat, env.held)
        for w in range(NWORLD):
            frame = {k: v[w:w + 1] for k, v in arrays.items()}
            frame["goal"] = goal[w:w + 1].astype(bool)
            buffers[w].append((frame, state.images[w:w + 1].cpu().numpy()))

    def act(xy: np.ndarray) -> None:
        place = env.held.any(axis=1)
        for w in range(NWORLD):
            buffers[w][-1][0]["action"] = np.array([[*xy[w], place[w]]], np.float32)
        env.step(xy)

    def finish(w: int) -> None:
        frames = buffers[w]
        frames[-1][0]["action"] = np.full((1, 3), np.nan, np.float32)
        n = len(frames)
        ep = concat_frames([f for f, _ in frames], preview_frames=n)
        ep.update(episode=np.full(n, episode_id[w], np.int64), step=np.arange(n, dtype=np.int32),
                  task=np.zeros(n, np.int16), done=np.arange(n) == n - 1)
        episodes.append(ep)
        images.append(np.concatenate([i for _, i in frames]))
        buffers[w] = []

    observe()
    for t in range(4):
        pos, quat = env.object_poses()
        act(policy.act(pos, quat, env.held))
        observe()
        if t == 1:  # world 0's first episode ends after 2 actions
            finish(0)
            reset = np.array([True, False])
            env.reset(reset)
            policy.reset(reset)
            episode_id[0] = next_id
            next_id += 1
            observe()
            buffers[1].pop()  # world 1 was observed twice at this step
    for w in range(NWORLD):
        finish(w)
    env.reset(None, block_qpos=_occluding_placements(env))
    policy.reset(None)
    episode_id[:] = [next_id, next_id + 1]
    observe()
    pos, _ = env.object_poses()
    act(pos[:, 2, :2])
    observe()
    for w in range(NWORLD):
        finish(w)
    return Recorded(episodes=episodes, images=images, meta=_meta())


def _write(recorded: Recorded, out, split=((0, 2), (2, 5)), **kwargs) -> DatasetWriter:
    writer = DatasetWriter(out, recorded.meta, **kwargs)
    for index, (a, b) in enumerate(split):
        writer.write_shard(index, concat_frames(recorded.episodes[a:b], preview_frames=3))
    return writer


def _all(recorded: Recorded) -> dict[str, np.ndarray]:
    return concat_frames(recorded.episodes)


# --------------------------------------------------------------------- the data itself
def test_recorded_episodes_cover_hand_and_occlusion(recorded):
    a = _all(recorded)
    assert [len(e["done"]) for e in recorded.episodes] == [3, 3, 5, 2, 2]
    assert a["in_hand"].any(), "the expert's first pick holds a cube"
    assert (~a["visible"]).any(), "cube 3 is hidden behind the tower in view 0"
    assert not a["visible"][[11, 13], 3, 0].any() and a["visible"][[11, 13], 3, 1].all()


def test_frame_arrays_dtypes_shapes_and_quantisation(recorded):
    ep, images = recorded.episodes[0], recorded.images[0]
    n = len(ep["done"])
    assert ep["crops"].dtype == np.uint8 and ep["crops"].shape == (n, 6, 2, 3, 18, 18)
    assert ep["boxes"].dtype == np.int16 and ep["boxes"].shape == (n, 6, 2, 4)
    assert ep["visible"].shape == (n, 6, 2) and ep["visible"].dtype == np.bool_
    assert ep["in_hand"].shape == ep["in_workspace"].shape == (n, 6)
    assert ep["positions"].dtype == np.float32 and ep["positions"].shape == (n, 6, 3)
    assert ep["preview"].shape == (n, 2, 90, 90, 3) and ep["preview"].dtype == np.uint8
    rgb = images[:, :, [0, 1, 2, 7, 8, 9]].reshape(n, 6, 2, 3, 18, 18)
    np.testing.assert_array_equal(ep["crops"], np.round(rgb * 255).astype(np.uint8))


def test_frame_arrays_of_synthetic_factored_views():
    rng = np.random.default_rng(0)
    rgb = torch.from_numpy(rng.integers(0, 256, (3, 4, 90, 90, 3), dtype=np.uint8))
    boxes = torch.tensor([[10, 20, 16, 28], [50, 40, 70, 52]]).expand(3, 4, 2, 4).clone()
    visible = torch.ones(3, 4, 2, dtype=torch.bool)
    visible[1, 0, 1] = False  # object 1 unseen by side camera 0 of world 1
    in_hand = torch.tensor([[False, False], [False, False], [True, False]])
    images, crop_boxes, mboxes, vis, cams = factor_views(rgb, boxes, visible, in_hand)
    state = FactoredState(images=images, boxes=crop_boxes, mask_boxes=mboxes, visible=vis,
                          in_hand=in_hand, in_workspace=torch.ones(3, 2, dtype=torch.bool),
                          cameras=cams)
    pos = rng.uniform(0, 0.5, (3, 2, 3))
    out = frame_arrays(state, rgb[:1], pos)
    assert out["preview"].shape == (1, 2, 90, 90, 3)
    np.testing.assert_array_equal(out["preview"][0], rgb[0, :2].numpy())
    assert out["positions"].dtype == np.float32 and np.allclose(out["positions"], pos)
    np.testing.assert_array_equal(out["boxes"], crop_boxes.numpy())
    assert not out["visible"][1, 1, 0] and (out["crops"][1, 1, 0] == 0).all()
    assert out["in_hand"].tolist() == in_hand.tolist()
    rebuilt = observations_from_arrays(*(torch.from_numpy(out[k]) for k in (
        "crops", "boxes", "visible", "in_hand")), 90)
    assert (rebuilt - images).abs().max() <= 0.5 / 255 + 1e-6
    assert "preview" not in frame_arrays(state, None, pos)
    with pytest.raises(ValueError, match="positions"):
        frame_arrays(state, None, pos[:, :1])


def test_concat_frames_keeps_preview_of_the_first_frames(recorded):
    a = concat_frames(recorded.episodes, preview_frames=4)
    assert a["preview"].shape[0] == 4 and len(a["done"]) == 15
    np.testing.assert_array_equal(a["preview"][3], recorded.episodes[1]["preview"][0])
    assert "preview" not in concat_frames(recorded.episodes)


# ------------------------------------------------------------------------- round trip
def test_shard_round_trip(recorded, tmp_path):
    _write(recorded, tmp_path / "ds")
    ds = open_dataset(tmp_path / "ds")
    assert (ds.kind, ds.env, ds.tasks, ds.nobj) == ("transitions", "cubes", ["stack4"], 6)
    assert (ds.num_frames, ds.num_episodes, ds.num_transitions) == (15, 5, 10)
    m = json.loads((tmp_path / "ds" / MANIFEST).read_text())
    assert m["schema_version"] == SCHEMA_VERSION and m["counts"]["examples"] == 0
    assert [s["name"] for s in m["shards"]] == [shard_name(0), shard_name(1)]
    assert [(s["frames"], s["episodes"], s["transitions"]) for s in m["shards"]] == [
        (6, 2, 4), (9, 3, 6)]
    assert json.loads((tmp_path / "ds" / "config.json").read_text()) == recorded.meta["config"]
    frames = ds.load_frames()
    expect = _all(recorded)
    for key in ("crops", "boxes", "visible", "in_hand", "in_workspace", "positions", "action",
                "episode", "step", "task", "done", "goal"):
        got = getattr(frames, key).numpy()
        assert got.dtype == expect[key].dtype, key
        np.testing.assert_array_equal(got, expect[key], err_msg=key)
    np.testing.assert_array_equal(ds.preview(0), recorded.episodes[0]["preview"])  # 3 frames
    assert ds.preview(1).shape == (3, 2, 90, 90, 3)
    part = ds.load_frames(shards=[1])
    assert len(part) == 9 and torch.equal(part.crops, frames.crops[6:])


def test_observations_equal_factored_state(recorded, tmp_path):
    _write(recorded, tmp_path / "ds")
    frames = open_dataset(tmp_path / "ds").load_frames()
    obs = frames.observations(torch.arange(len(frames)))
    ref = torch.from_numpy(np.concatenate(recorded.images))
    assert obs.shape == ref.shape == (15, 6, 14, 18, 18) and obs.dtype == torch.float32
    rgb, grids = [0, 1, 2, 7, 8, 9], [3, 4, 5, 6, 10, 11, 12, 13]
    assert (obs[:, :, rgb] - ref[:, :, rgb]).abs().max() <= 0.5 / 255 + 1e-6
    assert (obs[:, :, grids] - ref[:, :, grids]).abs().max() <= 1e-5
    # The special cases are really in the data and handled: grids zero in hand, all zero hidden.
    held = frames.in_hand
    assert held.any() and (obs[held][:, grids] == 0).all() and obs[held][:, rgb].sum() > 0
    hidden = ~frames.visible[..., 0]
    assert hidden.any() and (obs[hidden][:, :7] == 0).all()
    assert (obs[~held & frames.visible[..., 0]][:, 3:7].abs().sum(dim=(1, 2, 3)) > 0).all()


def test_grid_rebuild_equals_crop_and_resize_for_any_box():
    torch.manual_seed(0)
    lo = torch.randint(0, 72, (500, 2))
    boxes = torch.cat([lo, lo + torch.randint(18, 40, (500, 2))], 1).clamp(max=90)
    edge = torch.tensor([[0, 0, 90, 90], [72, 72, 90, 90], [0, 0, 18, 18], [3, 5, 10, 9],
                         [0, 0, 0, 0], [40, 30, 41, 60]])
    boxes = torch.cat([boxes, edge])
    n = len(boxes)
    ref = crop_and_resize(coordinate_grids(90)[None], boxes[None], 18)[0]  # (n, 4, 18, 18)
    crops = torch.zeros(n, 1, 2, 3, 18, 18, dtype=torch.uint8)
    obs = observations_from_arrays(crops, boxes.view(n, 1, 1, 4).expand(n, 1, 2, 4).short(),
                                   torch.ones(n, 1, 2, dtype=torch.bool),
                                   torch.zeros(n, 1, dtype=torch.bool), 90)
    for v in range(2):
        assert (obs[:, 0, 7 * v + 3:7 * v + 7] - ref).abs().max() <= 1e-6


# ------------------------------------------------------------------------ transitions
def test_transition_index_never_spans_episodes(recorded, tmp_path):
    _write(recorded, tmp_path / "ds")
    frames = open_dataset(tmp_path / "ds").load_frames()
    ti = frames.transition_index
    assert frames.num_transitions == 10 and ti.dtype == torch.int64
    assert torch.equal(ti, torch.nonzero(~frames.done).view(-1))
    assert (frames.episode[ti] == frames.episode[ti + 1]).all()
    assert (frames.step[ti + 1] == frames.step[ti] + 1).all()
    assert torch.isfinite(frames.action[ti]).all() and torch.isnan(frames.action[frames.done]).all()
    # Boundaries between episodes (incl. between the two shards, frame 5 -> 6) are excluded.
    assert 2 not in ti.tolist() and 5 not in ti.tolist() and 14 not in ti.tolist()


def test_transition_batch_fields(recorded, tmp_path):
    _write(recorded, tmp_path / "ds")
    frames = open_dataset(tmp_path / "ds").load_frames()
    idx = torch.tensor([0, 3, 9])
    b = frames.transition_batch(idx)
    i = frames.transition_index[idx]
    assert b.obs.shape == b.next_obs.shape == (3, 6, 14, 18, 18)
    torch.testing.assert_close(b.obs, frames.observations(i))
    torch.testing.assert_close(b.next_obs, frames.observations(i + 1))
    torch.testing.assert_close(b.action, normalize_action(frames.action[i]))
    assert (b.action[:, :2].abs() <= 1).all() and set(b.action[:, 2].tolist()) <= {0.0, 1.0}
    assert torch.equal(b.next_positions, frames.positions[i + 1])
    assert torch.equal(b.in_hand, frames.in_hand[i]) and torch.equal(b.next_in_hand,
                                                                     frames.in_hand[i + 1])
    assert b.task.dtype == torch.int64
    # A pick (is_place 0) from an empty hand, a place (1) from a full one.
    assert torch.equal(b.action[:, 2].bool(), b.in_hand.any(dim=1))


def test_iterate_transitions_is_one_shuffled_reproducible_epoch(recorded, tmp_path):
    _write(recorded, tmp_path / "ds")
    frames = open_dataset(tmp_path / "ds").load_frames()

    def epoch(seed, batch, drop_last):
        g = torch.Generator().manual_seed(seed)
        return list(iterate_transitions(frames, batch, g, drop_last=drop_last))

    full = epoch(0, 4, False)
    assert [len(b.task) for b in full] == [4, 4, 2]
    seen = torch.cat([b.frame for b in full])
    assert torch.equal(seen.sort().values, frames.transition_index)  # each transition once
    for b in full:
        torch.testing.assert_close(b.obs, frames.observations(b.frame))
    assert [len(b.task) for b in epoch(0, 4, True)] == [4, 4]
    assert torch.equal(torch.cat([b.frame for b in epoch(0, 4, False)]), seen)
    assert not torch.equal(torch.cat([b.frame for b in epoch(1, 4, False)]), seen)


def test_normalize_action_maps_workspace_to_unit_square():
    a = torch.tensor([[0.35, -0.15, 0.0], [0.65, 0.15, 1.0], [0.5, 0.0, 1.0]])
    n = normalize_action(a)
    torch.testing.assert_close(n, torch.tensor([[-1.0, -1.0, 0.0], [1.0, 1.0, 1.0],
                                                [0.0, 0.0, 1.0]]))
    torch.testing.assert_close(denormalize_action(n), a)
    assert normalize_action(a[:, :2]).shape == (3, 2)


# ------------------------------------------------------------------- bad shards, schema
def test_corrupted_shard_is_rejected_naming_the_file(recorded, tmp_path):
    _write(recorded, tmp_path / "ds")
    path = tmp_path / "ds" / "shards" / shard_name(1)
    data = bytearray(path.read_bytes())
    for i in range(len(data) // 3, len(data) // 3 + 16):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=shard_name(1)) as err:
        open_dataset(tmp_path / "ds")
    assert "sha256" in str(err.value)
    # Without the checksum the damage is still caught when the shard is read.
    ds = open_dataset(tmp_path / "ds", verify=False)
    ds.load_frames(shards=[0])
    with pytest.raises(DatasetError, match=shard_name(1)):
        ds.load_frames()


def test_any_damaged_byte_is_caught_or_harmless_without_checksum(recorded, tmp_path):
    _write(recorded, tmp_path / "ds", split=((0, 1),))
    path = tmp_path / "ds" / "shards" / shard_name(0)
    good = path.read_bytes()
    expect = open_dataset(tmp_path / "ds").read_shard(0)
    for pos in np.linspace(0, len(good) - 1, 60).astype(int):
        data = bytearray(good)
        data[pos] ^= 0x5A
        path.write_bytes(bytes(data))
        with pytest.raises(DatasetError, match=shard_name(0)):
            open_dataset(tmp_path / "ds")
        try:
            got = open_dataset(tmp_path / "ds", verify=False).read_shard(0)
        except DatasetError as err:
            assert shard_name(0) in str(err)
        else:  # a byte the zip format does not check (e.g. a timestamp): the data is intact
            assert all(np.array_equal(got[k], expect[k], equal_nan=True) for k in expect)


def test_truncated_shard_is_rejected_naming_the_file(recorded, tmp_path):
    _write(recorded, tmp_path / "ds")
    path = tmp_path / "ds" / "shards" / shard_name(0)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    for verify in (True, False):
        with pytest.raises(DatasetError, match=f"{shard_name(0)}.*truncated"):
            open_dataset(tmp_path / "ds", verify=verify)
    path.unlink()
    with pytest.raises(DatasetError, match=f"{shard_name(0)}.*missing"):
        open_dataset(tmp_path / "ds")


def test_schema_version_mismatch_and_missing_dataset(recorded, tmp_path):
    _write(recorded, tmp_path / "ds")
    mpath = tmp_path / "ds" / MANIFEST
    m = json.loads(mpath.read_text())
    m["schema_version"] = SCHEMA_VERSION + 1
    mpath.write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="schema_version 2.*version 1"):
        open_dataset(tmp_path / "ds")
    mpath.write_text("{not json")
    with pytest.raises(DatasetError, match="unreadable manifest"):
        open_dataset(tmp_path / "ds")
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="manifest.json: missing"):
        open_dataset(tmp_path / "empty")


def test_writer_rejects_malformed_shards(recorded, tmp_path):
    writer = DatasetWriter(tmp_path / "ds", recorded.meta)
    good = recorded.episodes[0]

    def bad(**change):
        return {**good, **change}

    cases = [
        (bad(boxes=good["boxes"].astype(np.int64)), "'boxes' must be int16"),
        (bad(crops=good["crops"][:, :5]), "'crops' must have shape"),
        ({k: v for k, v in good.items() if k != "goal"}, "missing \\['goal'\\]"),
        (bad(done=np.zeros(3, bool)), "'done' must be true exactly"),
        (bad(step=np.array([0, 2, 3], np.int32)), "'step' must count"),
        (bad(action=np.zeros((3, 3), np.float32)), "NaN on each episode's last frame"),
        (bad(task=np.ones(3, np.int16)), "index the 1 manifest tasks"),
        (bad(action=(good["action"] * [1, 1, 0.5]).astype(np.float32)), "is_place"),
        (concat_frames([good, recorded.episodes[1], bad(episode=good["episode"])]),
         "consecutive"),
    ]
    for arrays, needle in cases:
        with pytest.raises(DatasetError, match=needle):
            writer.write_shard(0, arrays)
    assert open_dataset(tmp_path / "ds").shards == []
    writer.write_shard(0, good)
    with pytest.raises(DatasetError, match="already"):
        writer.write_shard(0, good)


def test_episode_ids_must_be_unique_across_shards(recorded, tmp_path):
    writer = DatasetWriter(tmp_path / "ds", recorded.meta)
    writer.write_shard(0, recorded.episodes[0])
    writer.write_shard(1, recorded.episodes[0])
    with pytest.raises(DatasetError, match="repeat across shards"):
        open_dataset(tmp_path / "ds").load_frames()


# ------------------------------------------------------------- overwrite, resume, atomic
def test_writer_refuses_a_non_empty_dir_and_overwrites_only_when_asked(recorded, tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "notes.txt").write_text("precious")
    with pytest.raises(DatasetError, match="not empty"):
        DatasetWriter(out, recorded.meta)
    assert (out / "notes.txt").read_text() == "precious" and not (out / MANIFEST).exists()
    _write(recorded, tmp_path / "full")
    with pytest.raises(DatasetError, match="not empty"):
        DatasetWriter(tmp_path / "full", recorded.meta)
    DatasetWriter(tmp_path / "full", recorded.meta, overwrite=True)
    ds = open_dataset(tmp_path / "full")
    assert ds.shards == [] and not any((tmp_path / "full" / "shards").iterdir())
    with pytest.raises(DatasetError, match="exclude"):
        DatasetWriter(tmp_path / "x", recorded.meta, overwrite=True, resume=True)


def test_resume_keeps_completed_shards_and_refuses_other_settings(recorded, tmp_path):
    out = tmp_path / "ds"
    _write(recorded, out, split=((0, 2),))
    first = (out / "shards" / shard_name(0)).read_bytes()
    # An interrupted second shard: a temp file and an unlisted shard file left behind.
    (out / "shards" / f"{TMP_PREFIX}{shard_name(1)}.999").write_bytes(b"partial")
    (out / "shards" / shard_name(1)).write_bytes(b"never listed")
    with pytest.raises(DatasetError, match="other settings.*env"):
        DatasetWriter(out, {**recorded.meta, "env": "shapes"}, resume=True)
    with pytest.raises(DatasetError, match="config.seed"):
        DatasetWriter(out, _meta() | {"config": {"seed": 4, "episodes": 5}}, resume=True)
    assert open_dataset(out).num_frames == 6  # the refused resume changed nothing
    writer = DatasetWriter(out, _meta(resume=True), resume=True)
    assert writer.completed_shards() == {0}
    assert sorted(p.name for p in (out / "shards").iterdir()) == [shard_name(0)]
    writer.write_shard(1, concat_frames(recorded.episodes[2:]))
    ds = open_dataset(out)
    assert (ds.num_frames, ds.num_episodes) == (15, 5)
    assert (out / "shards" / shard_name(0)).read_bytes() == first
    # Resuming an empty or new directory simply starts a dataset.
    assert DatasetWriter(tmp_path / "new", recorded.meta, resume=True).completed_shards() == set()


def test_shard_writes_are_atomic(recorded, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    writer = _write(recorded, out, split=((0, 2),))
    before = (out / MANIFEST).read_text()

    def crash(f, arrays):
        f.write(b"PK\x03\x04 half a zip")
        raise KeyboardInterrupt

    monkeypatch.setattr(dataset.format, "write_npz", crash)
    with pytest.raises(KeyboardInterrupt):
        writer.write_shard(1, concat_frames(recorded.episodes[2:]))
    monkeypatch.undo()
    assert (out / MANIFEST).read_text() == before
    assert not (out / "shards" / shard_name(1)).exists()
    ds = open_dataset(out)
    assert ds.num_frames == 6 and all(not s["name"].startswith(TMP_PREFIX) for s in ds.shards)
    # Resume cleans the partial temp file up and writes the shard.
    writer = DatasetWriter(out, recorded.meta, resume=True)
    assert not any(p.name.startswith(TMP_PREFIX) for p in (out / "shards").iterdir())
    writer.write_shard(1, concat_frames(recorded.episodes[2:]))
    names = [s["name"] for s in json.loads((out / MANIFEST).read_text())["shards"]]
    assert names == [shard_name(0), shard_name(1)]
    assert not any(p.name.startswith(TMP_PREFIX) for p in out.rglob("*"))


# ---------------------------------------------------------------------------- ranking
def test_ranking_round_trip(recorded, tmp_path):
    a = _all(recorded)
    start, goal = np.array([0, 3, 11]), np.array([2, 5, 12])
    rng = np.random.default_rng(0)
    actions = rng.uniform([0.35, -0.15, 0], [0.65, 0.15, 1], (3, 11, 2, 3)).astype(np.float32)
    arrays = {f"{p}_{k}": a[k][idx] for p, idx in (("start", start), ("goal", goal))
              for k in ("crops", "boxes", "visible", "in_hand", "in_workspace", "positions")}
    arrays.update(actions=actions, eps=np.full(3, 0.02, np.float32), task=np.zeros(3, np.int16))
    meta = {**recorded.meta, "kind": "ranking"}
    DatasetWriter(tmp_path / "rank", meta).write_shard(0, arrays)
    ds = open_dataset(tmp_path / "rank")
    assert ds.kind == "ranking" and ds.num_examples == 3 and ds.num_transitions == 0
    rs = ds.load_ranking()
    assert len(rs) == 3 and rs.actions.shape == (3, 11, 2, 3)
    torch.testing.assert_close(rs.actions, normalize_action(torch.from_numpy(actions)))
    ref = torch.from_numpy(np.concatenate(recorded.images))
    assert (rs.start_obs - ref[start]).abs().max() <= 0.5 / 255 + 1e-6
    assert (rs.goal_obs - ref[goal]).abs().max() <= 0.5 / 255 + 1e-6
    assert torch.equal(rs.goal_positions, torch.from_numpy(a["positions"][goal]))
    with pytest.raises(DatasetError, match="holds no frames"):
        ds.load_frames()
    with pytest.raises(DatasetError, match="'actions' must be finite"):
        bad = {**arrays, "actions": np.full_like(actions, np.nan)}
        DatasetWriter(tmp_path / "bad", meta).write_shard(0, bad)


def test_write_npz_is_an_npz_at_the_shard_level(tmp_path):
    rng = np.random.default_rng(0)
    arrays = dict(crops=np.arange(6000, dtype=np.uint8).reshape(10, 600) % 7,
                  pos=np.linspace(0, 1, 30, dtype=np.float32).reshape(10, 3),
                  scalar=np.array(5, np.int64), empty=np.zeros((0, 3), np.float32),
                  fortran=np.asfortranarray(rng.random((5, 4))), strided=rng.random((6, 4))[:, ::2],
                  flags=np.array([True, False]), nan=np.array([np.nan, 1.0], np.float32))
    with open(tmp_path / "a.npz", "wb") as f:
        dataset.format.write_npz(f, arrays, threads=2)
    with np.load(tmp_path / "a.npz") as z:
        assert sorted(z.files) == sorted(arrays)
        for k, v in arrays.items():
            np.testing.assert_array_equal(z[k], v)
            assert z[k].dtype == v.dtype and z[k].shape == v.shape
    with zipfile.ZipFile(tmp_path / "a.npz") as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED}
        assert zf.testzip() is None
    with open(tmp_path / "a.npz", "rb") as f, np.load(tmp_path / "a.npz") as z:
        same = io.BytesIO()
        np.savez(same, **{k: z[k] for k in z.files})  # what numpy itself stores for them
        mine = zipfile.ZipFile(f)
        theirs = zipfile.ZipFile(same)
        assert {n: mine.read(n) for n in mine.namelist()} == {
            n: theirs.read(n) for n in theirs.namelist()}
    with pytest.raises(DatasetError, match="object arrays"):
        dataset.format.write_npz(io.BytesIO(), dict(o=np.array([None])))
