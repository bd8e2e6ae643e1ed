"""The scene's solver options: one dataclass, checked once, applied to the compiled model."""

import mujoco
import pytest

from sim.scene import SceneConfig, SolverConfig, build_model


def test_default_solver_is_the_measured_one():
    model, _ = build_model(SceneConfig())
    assert model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert (model.opt.impratio, model.opt.iterations, model.opt.ls_iterations,
            model.opt.noslip_iterations) == (1.0, 5, 5, 0)
    default = mujoco.MjModel.from_xml_string("<mujoco/>").opt  # convex collisions: MuJoCo's
    assert (model.opt.ccd_iterations, model.opt.ccd_tolerance) == (default.ccd_iterations,
                                                                   default.ccd_tolerance)
    assert not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_MULTICCD
    pad = model.geom("pad_left").id
    assert tuple(model.geom_solref[pad]) == pytest.approx((0.004, 1.0))  # 2 x timestep: the
    assert model.geom_margin[pad] == 0.0  # stiffest MuJoCo allows; softer slips (RESULTS.md)


def test_pad_contact_options_reach_both_pads():
    model, _ = build_model(SceneConfig(solver=SolverConfig(pad_solref=(0.01, 0.5),
                                                           pad_margin=0.002)))
    for side in ("left", "right"):
        pad = model.geom(f"pad_{side}").id
        assert tuple(model.geom_solref[pad]) == pytest.approx((0.01, 0.5))
        assert model.geom_margin[pad] == pytest.approx(0.002)


def test_solver_options_reach_the_model():
    solver = SolverConfig(cone="elliptic", impratio=10.0, iterations=20, ls_iterations=21,
                          noslip_iterations=4, ccd_iterations=12, ccd_tolerance=1e-4,
                          multiccd=False)
    model, _ = build_model(SceneConfig(env="shapes", solver=solver))
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert (model.opt.impratio, model.opt.iterations, model.opt.ls_iterations,
            model.opt.noslip_iterations, model.opt.ccd_iterations) == (10.0, 20, 21, 4, 12)
    assert model.opt.ccd_tolerance == pytest.approx(1e-4)
    assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_MULTICCD


@pytest.mark.parametrize("kw, match", [(dict(cone="round"), "unknown cone"),
                                       (dict(iterations=0), "iterations"),
                                       (dict(noslip_iterations=-1), "noslip"),
                                       (dict(ccd_iterations=0), "ccd"),
                                       (dict(ccd_tolerance=0.0), "ccd_tolerance"),
                                       (dict(pad_solref=(0.0, 1.0)), "pad_solref"),
                                       (dict(pad_margin=-0.001), "pad_margin")])
def test_bad_solver_options_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        SolverConfig(**kw)


def test_a_pad_margin_still_reads_the_grasp():
    """A contact margin holds the block that far from the pads; the grasp reading allows it."""
    from sim.env import BatchedEnv, EnvConfig

    env = BatchedEnv(EnvConfig(nworld=2, backend="mujoco",
                               solver=SolverConfig(pad_margin=0.003)))
    pos = env.object_poses()[0]
    env.step(pos[:, 0, :2])
    assert env.held[:, 0].all()
    assert (env.object_poses()[0][:, 0, 2] > pos[:, 0, 2] + 0.3).all()  # lifted, really held


def test_timestep_reaches_the_model_from_the_env_config():
    from sim.env import BatchedEnv, EnvConfig

    env = BatchedEnv(EnvConfig(nworld=1, timestep=0.004))
    assert env.mj_model.opt.timestep == 0.004
    assert EnvConfig().timestep == SceneConfig().timestep == 0.002


@pytest.mark.parametrize("step", [0.0, -0.002])
def test_bad_timestep_is_refused(step):
    with pytest.raises(ValueError, match="timestep must be > 0"):
        SceneConfig(timestep=step)
