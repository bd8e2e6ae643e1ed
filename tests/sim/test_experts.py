"""Tests of the policies on an idealised kinematic pick-and-place harness (defined here only)."""

from __future__ import annotations

import numpy as np
import pytest

from sim.blocks import BLOCK_SETS, BLOCK_SPECS, WORKSPACE_X, WORKSPACE_Y
from sim.experts import (
    CubesDataPolicy,
    OptimalExpert,
    RandomPolicy,
    ShapesDataPolicy,
    _covered,
    make_policy,
)
from sim.tasks import TASKS, get_task, goal_reached, half_sizes

LO = np.array([WORKSPACE_X[0], WORKSPACE_Y[0]])
HI = np.array([WORKSPACE_X[1], WORKSPACE_Y[1]])
HELD_Z = 0.3


class KinematicSim:
    """Idealised pick and place: a pick takes the highest object whose footprint contains (x, y);
    a place puts the held object's centre at (x, y + dy) on top of the highest object its
    footprint overlaps. Objects never fall or tilt; yaw stays 0."""

    def __init__(self, kinds, pos: np.ndarray):
        self.kinds = tuple(kinds)
        self.half = half_sizes(kinds)
        self.pos = np.array(pos, dtype=np.float64)
        nworld, nobj = self.pos.shape[:2]
        self.quat = np.zeros((nworld, nobj, 4))
        self.quat[..., 0] = 1.0
        self.held = np.zeros((nworld, nobj), dtype=bool)
        self.dy = np.zeros(nworld)

    def state(self):
        return self.pos.copy(), self.quat.copy(), self.held.copy()

    def step(self, actions: np.ndarray) -> None:
        for w, (x, y) in enumerate(np.asarray(actions)):
            h, p = self.half, self.pos[w]
            if self.held[w].any():
                k = int(np.flatnonzero(self.held[w])[0])
                cx, cy = x, y + self.dy[w]
                others = ~self.held[w]
                ov = (
                    (np.abs(p[:, 0] - cx) < h[:, 0] + h[k, 0] - 1e-9)
                    & (np.abs(p[:, 1] - cy) < h[:, 1] + h[k, 1] - 1e-9)
                    & others
                )
                base = float(np.max(p[ov, 2] + h[ov, 2])) if ov.any() else 0.0
                p[k] = (cx, cy, base + h[k, 2])
                self.held[w, k] = False
            else:
                inside = (np.abs(p[:, 0] - x) <= h[:, 0]) & (np.abs(p[:, 1] - y) <= h[:, 1])
                if not inside.any():
                    continue
                cand = np.flatnonzero(inside)
                k = int(cand[np.argmax(p[cand, 2] + h[cand, 2])])
                self.dy[w] = p[k, 1] - y
                p[k, 2] = HELD_Z
                self.held[w, k] = True


def random_placement(kinds, nworld: int, rng: np.random.Generator) -> np.ndarray:
    """Objects flat on the table, inside the workspace, with BulletArm's minimum separations
    (the larger of the two objects' values); the widest objects are placed first."""
    half = half_sizes(kinds)
    sep = np.array([BLOCK_SPECS[k].min_separation for k in kinds])
    order = np.argsort(-sep, kind="stable")
    pos = np.zeros((nworld, len(kinds), 3))
    for w in range(nworld):
        while True:
            done: list[int] = []
            for n in order:
                xy = rng.uniform(LO + half[n, :2], HI - half[n, :2], size=(256, 2))
                if done:
                    d = np.linalg.norm(xy[:, None, :] - pos[w, done, :2][None], axis=-1)
                    ok = np.all(d >= np.maximum(sep[done], sep[n])[None], axis=1)
                else:
                    ok = np.ones(len(xy), dtype=bool)
                if not ok.any():
                    break
                pos[w, n] = (*xy[np.argmax(ok)], half[n, 2])
                done.append(int(n))
            if len(done) == len(kinds):
                break
    return pos


ALL_TASKS = [(env, name) for env in TASKS for name in TASKS[env]]


@pytest.mark.parametrize("env,name", ALL_TASKS)
def test_optimal_expert_solves_every_task(env, name):
    task = get_task(env, name)
    kinds = BLOCK_SETS[env]
    nworld = 20
    rng = np.random.default_rng(1234)
    sim = KinematicSim(kinds, random_placement(kinds, nworld, rng))
    expert = OptimalExpert(task, kinds, nworld, np.random.default_rng(7))
    assert not goal_reached(task, kinds, *sim.state()).any()
    for _ in range(task.max_actions):
        a = expert.act(*sim.state())
        assert np.all((a >= LO - 1e-9) & (a <= HI + 1e-9))
        sim.step(a)
    done = goal_reached(task, kinds, *sim.state())
    assert done.all(), f"{env}/{name}: solved {done.sum()}/{nworld}"


def test_optimal_expert_replans_after_topple():
    task = get_task("cubes", "stack4")
    kinds = BLOCK_SETS["cubes"]
    rng = np.random.default_rng(0)
    sim = KinematicSim(kinds, random_placement(kinds, 4, rng))
    expert = OptimalExpert(task, kinds, 4, np.random.default_rng(1))
    for _ in range(4):  # two cubes on the anchor
        sim.step(expert.act(*sim.state()))
    # knock the top of every tower onto the table somewhere free
    for w in range(4):
        z = sim.pos[w, :, 2]
        top = int(np.argmax(z))
        sim.pos[w, top] = (0.37, 0.13 if w % 2 else -0.13, 0.015)
    for _ in range(8):
        sim.step(expert.act(*sim.state()))
    assert goal_reached(task, kinds, *sim.state()).all()


def test_optimal_expert_clears_a_foreign_object_in_hand():
    task = get_task("shapes", "2b2r")
    kinds = BLOCK_SETS["shapes"]
    rng = np.random.default_rng(3)
    sim = KinematicSim(kinds, random_placement(kinds, 5, rng))
    brick = kinds.index(next(k for k in kinds if k.name == "BRICK"))
    sim.held[:, brick] = True  # the hand starts with an object the task does not use
    sim.pos[:, brick, 2] = HELD_Z
    expert = OptimalExpert(task, kinds, 5, np.random.default_rng(4))
    for _ in range(task.max_actions + 2):
        sim.step(expert.act(*sim.state()))
    assert goal_reached(task, kinds, *sim.state()).all()
    assert not sim.held.any()


def _inside(a):
    return np.all((a >= LO - 1e-12) & (a <= HI + 1e-12))


def test_cubes_data_policy_actions():
    task = get_task("cubes", "stack4")
    kinds = BLOCK_SETS["cubes"]
    nworld = 16
    rng = np.random.default_rng(5)
    sim = KinematicSim(kinds, random_placement(kinds, nworld, rng))
    exact = CubesDataPolicy(task, kinds, nworld, np.random.default_rng(6), noise_std=0.0)
    noisy = CubesDataPolicy(task, kinds, nworld, np.random.default_rng(6))
    modes = []
    for _ in range(60):
        pos, quat, held = sim.state()
        a0 = exact.act(pos, quat, held)
        a1 = noisy.act(pos, quat, held)
        assert _inside(a0) and _inside(a1)
        modes.append(exact.last_mode.copy())
        for w in range(nworld):
            n = exact.last_target[w]
            if exact.last_mode[w] == CubesDataPolicy.MODE_PLACE:
                assert held[w].any() and not held[w, n]
                np.testing.assert_allclose(a0[w], pos[w, n, :2])
            elif exact.last_mode[w] == CubesDataPolicy.MODE_PICK:
                assert not held[w].any()
                np.testing.assert_allclose(a0[w], pos[w, n, :2])
                # uncovered: it is the highest object at its own centre
                over = np.linalg.norm(pos[w, :, :2] - pos[w, n, :2], axis=-1) < 0.015
                assert pos[w, n, 2] >= pos[w, over, 2].max() - 1e-9
            else:
                assert n == -1
        # same rng seed and calls: the noisy policy made the same choices, plus noise
        np.testing.assert_array_equal(noisy.last_mode, exact.last_mode)
        assert np.all(np.abs(a1 - a0) < 0.06)
        sim.step(a0)
    frac = np.mean(np.concatenate(modes) != CubesDataPolicy.MODE_RANDOM)
    assert 0.6 < frac < 0.8


def test_cubes_data_policy_draws_uniformly_among_its_candidates():
    """One stacked world (cube 1 on cube 0, so 0 is covered) and one holding cube 2, repeated:
    picks draw uniformly among the 5 uncovered cubes, places among the 5 cubes not held, and
    the batched cover check equals the one-world check in every world."""
    kinds = BLOCK_SETS["cubes"]
    pos = random_placement(kinds, 2, np.random.default_rng(3))
    pos[0, 1] = pos[0, 0] + [0.0, 0.0, 2 * half_sizes(kinds)[0, 2]]
    held = np.zeros((2, len(kinds)), bool)
    held[1, 2] = True
    pos[1, 2, 2] = HELD_Z
    nworld = 6000
    pos, held = np.repeat(pos, nworld // 2, axis=0), np.repeat(held, nworld // 2, axis=0)
    quat = np.zeros((*pos.shape[:2], 4))
    quat[..., 0] = 1.0
    he = np.broadcast_to(half_sizes(kinds), pos.shape)
    one_by_one = [_covered(p, h, c) for p, h, c in zip(pos, he, held, strict=True)]
    np.testing.assert_array_equal(_covered(pos, he, held), one_by_one)
    policy = CubesDataPolicy(get_task("cubes", "stack4"), kinds, nworld,
                             np.random.default_rng(0), p_structured=1.0, noise_std=0.0)
    policy.act(pos, quat, held)
    pick, place = policy.last_target[: nworld // 2], policy.last_target[nworld // 2:]
    assert (policy.last_mode[: nworld // 2] == CubesDataPolicy.MODE_PICK).all()
    assert (policy.last_mode[nworld // 2:] == CubesDataPolicy.MODE_PLACE).all()
    for targets, never in ((pick, 0), (place, 2)):
        counts = np.bincount(targets, minlength=len(kinds))
        assert counts[never] == 0
        others = np.delete(counts, never)
        assert np.all(np.abs(others / others.sum() - 0.2) < 0.03), counts


def _rollout(name, env, taskname, seed, steps=12, nworld=6):
    task = get_task(env, taskname)
    kinds = BLOCK_SETS[env]
    sim = KinematicSim(kinds, random_placement(kinds, nworld, np.random.default_rng(100)))
    pol = make_policy(name, task, kinds, nworld, np.random.default_rng(seed))
    acts = []
    for _ in range(steps):
        a = pol.act(*sim.state())
        acts.append(a)
        sim.step(a)
    return np.stack(acts)


@pytest.mark.parametrize(
    "name,env,task",
    [
        ("optimal", "cubes", "wall"),
        ("optimal", "shapes", "2b1l2r"),
        ("data", "cubes", "stack4"),
        ("data", "shapes", "1l2b2r"),
        ("random", "shapes", "1b1r"),
    ],
)
def test_policies_are_reproducible(name, env, task):
    a = _rollout(name, env, task, seed=11)
    b = _rollout(name, env, task, seed=11)
    c = _rollout(name, env, task, seed=12)
    np.testing.assert_array_equal(a, b)
    assert _inside(a)
    if name != "optimal" or env == "shapes":
        assert not np.array_equal(a, c)


def test_make_policy_types_and_errors():
    kinds = BLOCK_SETS["shapes"]
    task = get_task("shapes", "2b2r")
    rng = np.random.default_rng(0)
    assert isinstance(make_policy("optimal", task, kinds, 2, rng), OptimalExpert)
    assert isinstance(make_policy("data", task, kinds, 2, rng), ShapesDataPolicy)
    assert isinstance(make_policy("random", task, kinds, 2, rng), RandomPolicy)
    cubes = get_task("cubes", "stack4")
    assert isinstance(make_policy("data", cubes, BLOCK_SETS["cubes"], 2, rng), CubesDataPolicy)
    with pytest.raises(ValueError, match="optimal"):
        make_policy("sdqfd", task, kinds, 2, rng)


def test_shapes_data_policy_mostly_builds():
    task = get_task("shapes", "1l1l2r")
    kinds = BLOCK_SETS["shapes"]
    nworld = 20
    sim = KinematicSim(kinds, random_placement(kinds, nworld, np.random.default_rng(8)))
    pol = ShapesDataPolicy(task, kinds, nworld, np.random.default_rng(9))
    done = np.zeros(nworld, dtype=bool)
    for _ in range(20):
        a = pol.act(*sim.state())
        assert _inside(a)
        sim.step(a)
        done |= goal_reached(task, kinds, *sim.state())
    assert done.mean() >= 0.7


def test_reset_clears_plans():
    task = get_task("cubes", "wall")
    kinds = BLOCK_SETS["cubes"]
    sim = KinematicSim(kinds, random_placement(kinds, 3, np.random.default_rng(2)))
    expert = OptimalExpert(task, kinds, 3, np.random.default_rng(2))
    expert.act(*sim.state())
    assert expert.planned.all()
    expert.reset(np.array([True, False, True]))
    assert expert.planned.tolist() == [False, True, False]


def test_worlds_acting_together_draw_as_each_world_alone_in_turn():
    """The expert acts for all worlds at once, yet its draws (a site, a free spot) follow world
    order: W worlds together choose what W one-world experts sharing the generator choose when
    they act in turn. The experts start without plans on states where some structures stand
    already (a new plan's first action is then a free spot, so the draws after it are redone)
    and some hands hold the roof."""
    task = get_task("shapes", "1l1l2r")
    kinds = BLOCK_SETS["shapes"]
    nworld, roof = 12, len(kinds) - 1
    sim = KinematicSim(kinds, random_placement(kinds, nworld, np.random.default_rng(3)))
    builder = OptimalExpert(task, kinds, nworld, np.random.default_rng(1))
    for _ in range(4):
        sim.step(builder.act(*sim.state()))
    built = goal_reached(task, kinds, *sim.state())
    assert 0 < built.sum() < nworld
    hold = ~built & ~sim.held.any(axis=1) & (np.arange(nworld) % 2 == 0)
    sim.held[hold, roof] = True
    sim.pos[hold, roof, 2] = HELD_Z
    together = OptimalExpert(task, kinds, nworld, np.random.default_rng(11))
    shared = np.random.default_rng(11)
    alone = [OptimalExpert(task, kinds, 1, shared) for _ in range(nworld)]
    redone = []
    draw = together._draw_in_order
    together._draw_in_order = lambda order, start, *a: redone.append(start) or draw(order,
                                                                                    start, *a)
    for _ in range(6):
        pos, quat, held = sim.state()
        a = together.act(pos, quat, held)
        b = np.concatenate([e.act(pos[w:w + 1], quat[w:w + 1], held[w:w + 1])
                            for w, e in enumerate(alone)])
        np.testing.assert_array_equal(a, b)
        sim.step(a)
    assert any(start > 0 for start in redone)  # the redo after a new plan's free spot ran
