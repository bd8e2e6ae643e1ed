"""Physics acceptance tests of the batched environment on the CPU, with each physics backend:
MJWarp on Warp's CPU device (the GPU code path) and plain MuJoCo."""

from __future__ import annotations

import mujoco
import mujoco_warp as mjw
import numpy as np
import pytest
import torch
import warp as wp

from sim import ik
from sim.blocks import BLOCK_SPECS, WORKSPACE_X, WORKSPACE_Y
from sim.env import PLACEMENT_TRIES, BatchedEnv, EnvConfig, _squared_need, held_objects
from sim.scene import HOME_QPOS, TOOL_OFFSET, build_model, default_config


@pytest.fixture(scope="module", params=["warp", "mujoco"])
def env(request) -> BatchedEnv:
    return BatchedEnv(EnvConfig(env="cubes", nworld=2, seed=3, backend=request.param))


def test_model_compiles_in_mujoco_and_mjwarp_with_matching_kinematics():
    model, index = build_model(default_config())
    rng = np.random.default_rng(0)
    data = mujoco.MjData(model)
    qpos = np.tile(model.qpos0, (3, 1))
    qpos[:, index.arm_qpos] = rng.uniform(-2.5, 2.5, (3, 6))
    with wp.ScopedDevice("cpu"):
        m = mjw.put_model(model)
        d = mjw.make_data(model, nworld=3)
        d.qpos.assign(qpos.astype(np.float32))
        mjw.kinematics(m, d)
        xpos = d.xpos.numpy()
        site = d.site_xpos.numpy()
    for w in range(3):
        data.qpos[:] = qpos[w]
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(xpos[w], data.xpos, atol=2e-5)
        flange = ik.fk(torch.tensor(qpos[w, index.arm_qpos], dtype=torch.float64)).numpy()
        tcp = flange[:3, 3] + TOOL_OFFSET * flange[:3, 2]
        np.testing.assert_allclose(data.site_xpos[index.tcp_site], tcp, atol=1e-9)
        np.testing.assert_allclose(site[w, index.tcp_site], tcp, atol=2e-5)


def test_home_is_top_down_and_behind_the_workspace():
    flange = ik.fk(torch.tensor(HOME_QPOS, dtype=torch.float64)).numpy()
    assert flange[2, 2] < -0.999
    tcp = flange[:3, 3] + TOOL_OFFSET * flange[:3, 2]
    assert tcp[0] < 0.3 and tcp[2] > 0.35


def test_pick_lifts_the_cube_and_a_pick_beside_a_block_grasps_nothing(env: BatchedEnv):
    env.reset()
    pos0, _ = env.object_poses()
    xy = pos0[:, 0, :2].copy()
    xy[1, 1] += 0.045 * np.sign(-xy[1, 1] + 1e-9)  # world 1: 4.5 cm beside cube 0
    env.start_recording()
    result = env.step(xy)
    rec = env.stop_recording()
    pos1, _ = env.object_poses()
    assert result.held[0, 0] and result.held[0].sum() == 1
    assert pos1[0, 0, 2] - pos0[0, 0, 2] >= 0.05
    assert not result.held[1].any()
    np.testing.assert_allclose(pos1[1, :, 2], pos0[1, :, 2], atol=2e-3)
    # While lifting and moving home, the cube stays between the fingers.
    data = mujoco.MjData(env.mj_model)
    lift_start = sum(env.config.schedule.segments()[:3])
    for t in range(lift_start, rec.shape[0], 20):
        data.qpos[:] = rec[t, 0]
        mujoco.mj_kinematics(env.mj_model, data)
        tcp = data.site_xpos[env.index.tcp_site]
        cube = data.xpos[env.index.obj_body[0]]
        assert np.linalg.norm(cube - tcp) < 0.012, t


def test_place_builds_a_two_stack_that_stands(env: BatchedEnv):
    assert env.held[0, 0], "depends on the pick test"
    pos, _ = env.object_poses()
    target = pos[0, 1, :2]
    xy = np.stack([target, pos[1, 2, :2] + [0.0, 0.2]])
    result = env.step(xy, active=np.array([True, False]))
    assert not result.held[0].any()
    # Hold still for > 2 s (idle primitives keep the arm home) and check the stack stands.
    for _ in range(3):
        env.step(xy, active=np.array([False, False]))
    pos2, quat2 = env.object_poses()
    top, bottom = pos2[0, 0], pos2[0, 1]
    assert abs(top[2] - 0.045) < 0.004
    assert np.linalg.norm(top[:2] - bottom[:2]) < 0.01
    assert abs(quat2[0, 0, 0]) > np.cos(np.deg2rad(10) / 2)
    assert not result.unstable.any()


def test_two_pinched_blocks_are_held_and_placed_together(env: BatchedEnv):
    """A pick beside a cube's centre, towards a neighbour 1 mm away, brings the far finger down
    on the neighbour and lifts both cubes. The hand is then closed on something: both are held,
    so the next action is a place, and it lets go of both on the table (before, the hand read as
    empty and the next pick opened it on the way, dropping both from the arm's home height)."""
    q = env.sample_placements(2)
    q[:, :, 3:] = [1.0, 0.0, 0.0, 0.0]
    q[:, 2:, :3] = [[0.40, -0.12, 0.015], [0.45, -0.12, 0.015], [0.50, -0.12, 0.015],
                    [0.62, 0.12, 0.015]]
    q[:, 0, :3] = [0.516, 0.021, 0.015]
    q[:, 1, :3] = [0.547, 0.021, 0.015]
    env.reset(block_qpos=q)
    result = env.step(np.array([[0.516, 0.021], [0.5195, 0.021]]))
    pos, _ = env.object_poses()
    assert result.held[0].tolist() == [True] + [False] * 5  # world 0: a centred pick, one cube
    assert result.held[1].tolist() == [True, True] + [False] * 4
    assert (pos[1, :2, 2] > 0.3).all()
    result = env.step(np.array([[0.45, 0.05], [0.45, 0.05]]))
    pos, _ = env.object_poses()
    assert result.was_place.all() and not result.held.any() and not result.unstable.any()
    np.testing.assert_allclose(pos[:, 0, 2], 0.015, atol=2e-3)
    np.testing.assert_allclose(pos[1, :2, 2], 0.015, atol=2e-3)
    np.testing.assert_allclose(pos[1, :2, :2].mean(0), [0.45, 0.05], atol=0.01)


def test_held_objects_reads_the_finger_pads():
    left = np.array([[1, 0, 0], [1, 0, 0], [1, 0, 0], [0, 0, 0]], bool)
    right = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, 0]], bool)
    held = held_objects(left, right)
    assert held.tolist() == [[True, False, False], [True, True, False], [False] * 3, [False] * 3]


def test_reset_mask_leaves_other_worlds_bit_identical(env: BatchedEnv):
    fields = ("qpos", "qvel", "ctrl", "act", "qacc_warmstart", "time", "xpos")
    before = {f: getattr(env.data, f).numpy().copy() for f in fields}
    env.reset(np.array([False, True]))
    for f in fields:
        after = getattr(env.data, f).numpy()
        np.testing.assert_array_equal(after[0], before[f][0], err_msg=f)
    assert not np.array_equal(env.data.qpos.numpy()[1], before["qpos"][1])


def test_unreachable_target_fails_cleanly(env: BatchedEnv):
    env.reset()
    pos0, _ = env.object_poses()
    xy = np.array([[2.0, 0.0], [0.5, 0.0]])
    result = env.step(xy)
    assert result.ik_failed.tolist() == [True, False]
    assert np.isfinite(env.world_qpos()).all()
    np.testing.assert_allclose(env.world_qpos()[0, :6], HOME_QPOS, atol=5e-3)
    pos1, _ = env.object_poses()
    np.testing.assert_allclose(pos1[0], pos0[0], atol=2e-3)


def test_an_inactive_world_may_be_given_nan(env: BatchedEnv):
    """A world whose episode ended (e.g. its state went unstable) is inactive; the xy a policy
    computes for it from NaN poses must not stop the other worlds."""
    env.reset()
    pos0, _ = env.object_poses()
    xy = np.array([[np.nan, np.nan], [0.5, 0.0]])
    with pytest.raises(ValueError, match="NaN"):
        env.step(xy)
    result = env.step(xy, active=np.array([False, True]))
    assert not result.ik_failed.any() and not result.unstable.any()
    np.testing.assert_allclose(env.object_poses()[0][0], pos0[0], atol=2e-3)


def test_bad_inputs_raise(env: BatchedEnv):
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full((2, 2), np.nan))
    with pytest.raises(ValueError, match="mask"):
        env.reset(np.ones(5, bool))
    with pytest.raises(ValueError, match="nworld"):
        BatchedEnv(EnvConfig(nworld=0))


def test_exported_model_replays_in_mujoco(env: BatchedEnv, tmp_path):
    xml = env.export_model_xml()
    model = mujoco.MjModel.from_xml_string(xml)
    assert model.nq == env.mj_model.nq and model.nbody == env.mj_model.nbody
    data = mujoco.MjData(model)
    data.qpos[:] = env.world_qpos()[1]
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.xpos, env.xpos[1].double().numpy(), atol=1e-4)


def _placements_world_by_world(env: BatchedEnv, nworld: int) -> np.ndarray:
    """The sampler before it drew all worlds at once: one world, one block at a time."""
    seps = np.array([BLOCK_SPECS[k].min_separation for k in env.kinds])
    out = np.zeros((nworld, env.nobj, 7))
    out[..., 2], out[..., 3] = env.sizes[:, 2] / 2, 1.0
    for w in range(nworld):
        while True:
            xy = np.full((env.nobj, 2), np.inf)
            for i in np.argsort(-seps, kind="stable"):
                half = 0.5 * env.sizes[i, :2].max() + 0.02
                cand = env.rng.uniform([WORKSPACE_X[0] + half, WORKSPACE_Y[0] + half],
                                       [WORKSPACE_X[1] - half, WORKSPACE_Y[1] - half],
                                       size=(PLACEMENT_TRIES, 2))
                dist = np.linalg.norm(cand[:, None, :] - xy[None], axis=-1)
                good = np.all((dist >= np.maximum(seps[i], seps)) | ~np.isfinite(xy[:, 0]), 1)
                if not good.any():
                    break
                xy[i] = cand[np.argmax(good)]
            else:
                break
        out[w, :, :2] = xy
    return out


def test_cubes_placements_equal_the_world_by_world_sampler():
    """All worlds are drawn at once, each from one contiguous run of the random stream, so Cubes
    (where no world is ever drawn again) keeps every placement, and every recorded dataset."""
    env = BatchedEnv(EnvConfig(nworld=1))
    for seed in (0, 1):
        env.rng = np.random.default_rng(seed)
        reference = _placements_world_by_world(env, 600)
        env.rng = np.random.default_rng(seed)
        np.testing.assert_array_equal(env.sample_placements(600), reference)


def _placements_pass_by_pass(env: BatchedEnv, nworld: int) -> np.ndarray:
    """The sampler before it drew ahead: each pass gives every waiting world, in turn, one whole
    draw; the worlds where a block finds no free candidate wait for the next pass."""
    seps = np.array([BLOCK_SPECS[k].min_separation for k in env.kinds])
    half = env._placement_half_extents()
    lo, hi = np.array([WORKSPACE_X[0], WORKSPACE_Y[0]]), np.array([WORKSPACE_X[1], WORKSPACE_Y[1]])
    order = np.argsort(-seps, kind="stable")
    xy = np.zeros((nworld, env.nobj, 2))
    waiting = list(range(nworld))
    while waiting:
        draws = env.rng.random((len(waiting), env.nobj, PLACEMENT_TRIES, 2))
        failed = []
        for w, draw in zip(waiting, draws, strict=True):
            for j, i in enumerate(order):
                cand = lo + half[i] + (hi - half[i] - (lo + half[i])) * draw[j]
                dist = np.linalg.norm(cand[:, None] - xy[w, order[:j]][None], axis=-1)
                good = np.all(dist >= np.maximum(seps[i], seps[order[:j]]), axis=1)
                if not good.any():
                    failed.append(w)
                    break
                xy[w, i] = cand[np.argmax(good)]
        waiting = failed
    return xy


@pytest.mark.parametrize("bits", [np.random.PCG64, np.random.PCG64DXSM, np.random.MT19937])
def test_shapes_placements_equal_the_pass_by_pass_sampler(bits):
    """Drawing ahead (and winding the stream back to the draws used) keeps every placement and
    the stream after it, for calls of any size: one world, a few, more than a batch needs."""
    env = BatchedEnv(EnvConfig(env="shapes", nworld=1))
    for seed, nworld in enumerate((1, 3, 1, 12)):
        env.rng = np.random.Generator(bits(seed))
        env.rng.integers(2**16)  # a buffered 32-bit half the wind-back must keep
        reference = _placements_pass_by_pass(env, nworld)
        after = env.rng.integers(2**16, size=2), env.rng.random()
        env.rng = np.random.Generator(bits(seed))
        env.rng.integers(2**16)
        np.testing.assert_array_equal(env.sample_placements(nworld)[..., :2], reference)
        assert env.rng.integers(2**16, size=2).tolist() == after[0].tolist()
        assert env.rng.random() == after[1]


def test_squared_needs_compare_like_the_norm():
    """``d2 >= _squared_need(need)`` iff ``sqrt(d2) >= need``, at the float64 neighbours of the
    threshold too."""
    need = np.concatenate([[0.072, 0.102], np.random.default_rng(0).uniform(0.01, 0.2, 1000)])
    t = _squared_need(need)
    for d2 in (t, np.nextafter(t, 0), np.nextafter(np.nextafter(t, 0), 0), np.nextafter(t, 1)):
        np.testing.assert_array_equal(d2 >= t, np.sqrt(d2) >= need)
    assert (np.sqrt(t) >= need).all() and (np.sqrt(np.nextafter(t, 0)) < need).all()


@pytest.mark.parametrize("random_yaw", [False, True])
def test_shapes_placements_keep_margin_and_separations(random_yaw):
    env = BatchedEnv(EnvConfig(env="shapes", nworld=1, seed=2, random_yaw=random_yaw))
    nworld = 8 if random_yaw else 200  # a yawed brick needs room for its diagonal: slower
    q = env.sample_placements(nworld)
    half = 0.5 * env.sizes[:, :2]
    if random_yaw:  # any yaw: the footprint reaches out to its half diagonal
        half = np.repeat(np.linalg.norm(half, axis=1, keepdims=True), 2, axis=1)
    lo = np.array([WORKSPACE_X[0], WORKSPACE_Y[0]]) + half + 0.02
    hi = np.array([WORKSPACE_X[1], WORKSPACE_Y[1]]) - half - 0.02
    assert ((q[..., :2] >= lo) & (q[..., :2] <= hi)).all()
    seps = np.array([BLOCK_SPECS[k].min_separation for k in env.kinds])
    dist = np.linalg.norm(q[:, :, None, :2] - q[:, None, :, :2], axis=-1)
    off = ~np.eye(env.nobj, dtype=bool)
    assert (dist[:, off] >= np.maximum(seps[:, None], seps[None])[off]).all()
    np.testing.assert_allclose(q[..., 2], np.broadcast_to(env.sizes[:, 2] / 2, (nworld, env.nobj)))
    yaw = 2 * np.arctan2(q[..., 6], q[..., 3])
    assert (np.ptp(yaw) > 1.0) == random_yaw
    if random_yaw:
        return
    # the widest-separated block goes first, uniformly over its range: its spread is that
    # of a uniform draw (std = range / sqrt 12), not squeezed towards the middle
    first = int(np.argmax(seps))
    np.testing.assert_allclose(q[:, first, :2].std(0), (hi - lo)[first] / np.sqrt(12), rtol=0.2)
