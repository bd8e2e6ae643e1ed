"""The two physics backends of BatchedEnv: one control law, one shared state, the same physics.

MJWarp (``warp``, Warp's CPU device here) and plain MuJoCo (``mujoco``) step the same model
with the same solver options but not the same arithmetic, so they agree statistically, not bit
for bit: grasps hold in both with millimetre slip, and the optimal expert's success on stack4
matches (slow tier).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch
import warp as wp

from sim.env import BatchedEnv, EnvConfig, Schedule
from sim.physics import GRAPH_STEPS, MIRRORED, graph_chunks, make_physics, resolve_backend
from sim.render import BatchRenderer
from sim.runner import EpisodeRunner
from sim.scene import SceneConfig, build_model
from sim.tasks import get_task

BACKENDS = ("warp", "mujoco")


def test_auto_is_mujoco_on_the_cpu_and_warp_on_cuda():
    assert resolve_backend("auto", "cpu") == "mujoco"
    assert resolve_backend("auto", "cuda:1") == "warp"
    assert resolve_backend("warp", "cpu") == "warp"
    assert BatchedEnv(EnvConfig(nworld=1)).backend == "mujoco"
    with pytest.raises(ValueError, match="CPU"):
        resolve_backend("mujoco", "cuda")
    with pytest.raises(ValueError, match="unknown backend"):
        BatchedEnv(EnvConfig(nworld=1, backend="bullet"))


def test_a_primitive_replays_whole_graphs_and_the_remainder():
    assert graph_chunks(480) == [GRAPH_STEPS] * (480 // GRAPH_STEPS)
    assert graph_chunks(83, 40) == [40, 40, 3] and graph_chunks(17, 40) == [17]
    assert graph_chunks(0) == [] and graph_chunks(480, 0) == [480]  # 0: one graph
    with pytest.raises(ValueError, match="graph_steps must be >= 0"):
        BatchedEnv(EnvConfig(nworld=1, graph_steps=-1))


def test_one_control_law_gives_both_backends_the_same_targets():
    """Random keyframes through a short schedule: the recorded ctrl is identical, bit for bit
    (MJWarp evaluates it step by step, in chunks of the CUDA graphs' size with one step counter
    across them, MuJoCo for the whole primitive up front)."""
    model, _ = build_model(SceneConfig())
    segments, gains = (30, 10, 12, 3, 20, 8), [0.05] * 6 + [0.0]  # 83 steps: 40 + 40 + 3
    assert len(graph_chunks(sum(segments))) == 3
    keys = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (2, 7, model.nu)))
    ctrl = {}
    for name in BACKENDS:
        physics = make_physics(name, model, 2, wp.get_device("cpu"), segments, gains, 64, 320)
        ctrl[name] = physics.run(keys, record=True)[..., model.nq:].numpy()
    assert ctrl["warp"].shape == (sum(segments), 2, model.nu)
    np.testing.assert_array_equal(ctrl["mujoco"], ctrl["warp"])
    np.testing.assert_allclose(ctrl["warp"][-1], keys[:, -1].numpy(), atol=1e-6)


def test_mujoco_mirrors_what_mjwarp_computes_and_renders_the_same():
    """After the same reset, the state and poses the env and the renderer read from the shared
    MJWarp data are those MJWarp itself computes, and the images match; after the blocks
    settled for a short idle primitive, so do the contact pairs."""
    short = Schedule(10, 5, 5, 5, 5, 5)
    envs = {b: BatchedEnv(EnvConfig(env="shapes", nworld=2, seed=5, backend=b, schedule=short))
            for b in BACKENDS}
    warp, mj = envs["warp"].data, envs["mujoco"].data
    for field in MIRRORED:
        np.testing.assert_allclose(getattr(mj, field).numpy(), getattr(warp, field).numpy(),
                                   atol=2e-5, err_msg=field)
    (rgb_w, seg_w), (rgb_m, seg_m) = (BatchRenderer(envs[b]).render() for b in BACKENDS)
    assert (seg_m != seg_w).float().mean() < 1e-3
    assert (rgb_m.float() - rgb_w.float()).abs().mean() < 0.5
    for env in envs.values():
        env.step(np.zeros((2, 2)), active=np.zeros(2, bool))

    def pairs(data) -> list[set]:
        n = data.nacon.numpy()[0]
        geom, world = data.contact.geom.numpy()[:n], data.contact.worldid.numpy()[:n]
        return [{tuple(sorted(g)) for g in geom[world == w]} for w in range(2)]

    assert pairs(mj) == pairs(warp) and all(pairs(mj))


def test_mujoco_backend_results_do_not_depend_on_the_threads():
    qpos, held = [], []
    for threads in (1, 3):
        env = BatchedEnv(EnvConfig(nworld=3, seed=1, backend="mujoco", threads=threads))
        pos, _ = env.object_poses()
        held.append(env.step(pos[:, 0, :2]).held)
        qpos.append(env.world_qpos())
    np.testing.assert_array_equal(qpos[0], qpos[1])
    np.testing.assert_array_equal(held[0], held[1])
    assert held[0][:, 0].all()


def test_mujoco_backend_flags_a_diverging_world_and_overflowing_contacts(tmp_path,
                                                                       monkeypatch):
    """MuJoCo C would silently reset a world with bad accelerations; here it stays NaN and is
    flagged like on MJWarp. More final contacts than the shared contact list holds flag
    overflow. (MuJoCo logs its warning to MUJOCO_LOG.TXT in the working directory.)"""
    monkeypatch.chdir(tmp_path)
    env = BatchedEnv(EnvConfig(nworld=2, seed=2, backend="mujoco"))
    env.physics.worlds[0].qvel[:] = np.nan
    result = env.step(np.zeros((2, 2)) + [0.5, 0.0], active=np.array([False, False]))
    assert result.unstable.tolist() == [True, False]
    assert env.unstable_reasons["nan"] == 1
    small = BatchedEnv(EnvConfig(nworld=2, seed=2, backend="mujoco", nconmax=2))
    result = small.step(np.zeros((2, 2)) + [0.5, 0.0], active=np.array([False, False]))
    assert result.unstable.all() and small.unstable_reasons["overflow"] == 2


def _offsets(env: BatchedEnv, rec: np.ndarray, obj: np.ndarray, every: int = 5) -> np.ndarray:
    """Held-block centre minus TCP, (steps // every, nworld, 3), from recorded qpos."""
    data = mujoco.MjData(env.mj_model)
    out = np.zeros((len(range(0, rec.shape[0], every)), env.nworld, 3))
    for i, t in enumerate(range(0, rec.shape[0], every)):
        for w in range(env.nworld):
            data.qpos[:] = rec[t, w]
            mujoco.mj_kinematics(env.mj_model, data)
            out[i, w] = data.xpos[env.index.obj_body[obj[w]]] - data.site_xpos[env.index.tcp_site]
    return out


def _grasp_slip(backend: str, nworld: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pick block ``w % nobj`` in world w and carry it to the next block: held flags after the
    pick and before the release, and the slip [mm] of the block against the TCP while lifted
    and carried home (pick) and while carried to the target (place, until it opens)."""
    env = BatchedEnv(EnvConfig(nworld=nworld, seed=7, backend=backend))
    obj = np.arange(nworld) % env.nobj
    seg = np.cumsum(env.config.schedule.segments())
    pos, _ = env.object_poses()
    env.start_recording()
    held_pick = env.step(pos[np.arange(nworld), obj, :2]).held[np.arange(nworld), obj]
    lift = _offsets(env, env.stop_recording()[seg[2]:], obj)
    pos, _ = env.object_poses()
    env.start_recording()
    target = pos[np.arange(nworld), (obj + 1) % env.nobj, :2]
    env.step(target)
    carry = _offsets(env, env.stop_recording()[: seg[2]], obj)
    slip_pick = np.linalg.norm(lift - lift[0], axis=-1).max(axis=0) * 1e3
    slip_carry = np.linalg.norm(carry - lift[-1], axis=-1).max(axis=0) * 1e3
    return held_pick, slip_pick, slip_carry


def test_grasps_hold_without_slipping_in_both_backends():
    """~12 s on the 2-core CPU (MJWarp's CPU device is most of it). The block settles a few
    millimetres into the grasp as it is lifted (1-4 mm measured in both backends) and then
    stays put; the backends' mean slips agree to a fraction of a millimetre."""
    slips = {}
    for backend in BACKENDS:
        held, slip_pick, slip_carry = _grasp_slip(backend)
        assert held.all(), backend
        assert slip_pick.max() < 6.0 and slip_carry.max() < 6.0, (backend, slip_pick,
                                                                   slip_carry)
        slips[backend] = np.concatenate([slip_pick, slip_carry])
    assert abs(slips["warp"].mean() - slips["mujoco"].mean()) < 0.5, slips


@pytest.mark.slow
def test_optimal_expert_builds_stack4_as_often_in_both_backends():
    """32 episodes each in 16 worlds (~2.5 min on the 2-core CPU, MJWarp 95 % of it; 32/32 in
    both, 6.0 actions each, when written): success rates within the binomial noise of each
    other, and both high."""
    task = get_task("cubes", "stack4")
    rate = {}
    for backend in BACKENDS:
        env = BatchedEnv(EnvConfig(nworld=16, seed=11, backend=backend))
        runner = EpisodeRunner.with_experts(env, [task], "optimal", seed=3, episodes=32)
        runner.reset()
        success, episodes = 0, 0
        while runner.active.any():
            report = runner.step()
            success += int(report.success[report.done].sum())
            episodes += int(report.done.sum())
        assert episodes == 32
        rate[backend] = success / episodes
    p = (rate["warp"] + rate["mujoco"]) / 2
    sigma = np.sqrt(max(p * (1 - p), 1 / 32) * 2 / 32)
    assert abs(rate["warp"] - rate["mujoco"]) <= 3 * sigma, rate
    assert min(rate.values()) >= 0.9, rate
