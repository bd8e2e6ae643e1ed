"""Tests of the task registry, the Shapes grammar/split and the vectorised goal predicates."""

from __future__ import annotations

import numpy as np
import pytest

from sim.blocks import BLOCK_SETS, BLOCK_SPECS, BlockType
from sim.tasks import (
    ROW_SPACING,
    SHAPES_STRUCTURES,
    TASKS,
    _assignments,
    _candidates,
    _Geometry,
    get_task,
    goal_checks,
    goal_reached,
    parse_structure,
    shape_interactions,
    tasks_for,
    upright,
    zero_shot_reached,
)

SITE = (0.5, 0.0)
ALL_TASKS = [(env, name) for env in TASKS for name in TASKS[env]]


def identity_quat(nworld, nobj):
    q = np.zeros((nworld, nobj, 4))
    q[..., 0] = 1.0
    return q


def yaw_quat(angle):
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def roll_quat(angle):
    return np.array([np.cos(angle / 2), np.sin(angle / 2), 0.0, 0.0])


def park(kinds):
    """Positions far from the site (outside the workspace) for objects a structure does not use."""
    return np.array([[1.0 + 0.2 * n, 1.0, BLOCK_SPECS[k].size[2] / 2] for n, k in enumerate(kinds)])


def assign(task, kinds):
    """Object slot of every part: the first free slot of the matching kind."""
    used, slots = set(), []
    for part in task.parts:
        s = next(n for n, k in enumerate(kinds) if k == part.kind and n not in used)
        used.add(s)
        slots.append(s)
    return slots


def goal_state(task, kinds, site=SITE, yaw=0.0):
    """One goal state from the task's own layout, the whole structure rotated by ``yaw``."""
    pos = park(kinds)
    quat = identity_quat(1, len(kinds))[0]
    lay = task.layout((0.0, 0.0))
    c, s = np.cos(yaw), np.sin(yaw)
    for p, n in enumerate(assign(task, kinds)):
        x, y, z = lay[p]
        pos[n] = (site[0] + c * x - s * y, site[1] + s * x + c * y, z)
        quat[n] = yaw_quat(yaw)
    return pos, quat, np.zeros(len(kinds), dtype=bool)


def check(task, kinds, states):
    pos = np.stack([s[0] for s in states])
    quat = np.stack([s[1] for s in states])
    held = np.stack([s[2] for s in states])
    return goal_reached(task, kinds, pos, quat, held)


# ------------------------------------------------------------------------------------------
# Registry and grammar.


def test_registry():
    assert [t.name for t in tasks_for("cubes", "train")] == ["stack4"]
    assert {t.name for t in tasks_for("cubes", "zero_shot")} == {
        "wall",
        "stairs",
        "wall_on_ground",
        "stairs_on_ground",
    }
    assert len(tasks_for("shapes", "train")) == 8
    assert len(tasks_for("shapes", "zero_shot")) == 8
    assert sorted(TASKS["shapes"]) == sorted(SHAPES_STRUCTURES)
    for env, name in ALL_TASKS:
        t = get_task(env, name)
        assert t.env == env and t.name == name and t.split in ("train", "zero_shot")
        assert sorted(t.build_order) == list(range(t.nparts))
        # supports are built before what rests on them
        rank = {p: i for i, p in enumerate(t.build_order)}
        for p, part in enumerate(t.parts):
            assert all(rank[s] < rank[p] for s in part.support)
            assert (part.level == 0) == (not part.support)
        need = {k: t.kinds.count(k) for k in set(t.kinds)}
        assert all(BLOCK_SETS[env].count(k) >= c for k, c in need.items())
        assert t.max_actions <= 20 and t.max_actions >= 2 * (t.nparts - 1)
        assert t.description
    assert all(t.max_actions == 10 for t in TASKS["cubes"].values())


def test_get_task_errors():
    with pytest.raises(ValueError, match="stack4"):
        get_task("cubes", "tower")
    with pytest.raises(ValueError, match="2b2r"):
        get_task("shapes", "3b")
    with pytest.raises(ValueError, match="cubes"):
        get_task("blocks", "stack4")
    with pytest.raises(ValueError):
        tasks_for("cubes", "test")


def test_grammar():
    assert parse_structure("2b1l2r") == ("2b", "1l", "2r")
    for bad in ("", "2l", "1r1b", "1b1x", "1b 1r", "3b1r"):
        with pytest.raises(ValueError):
            parse_structure(bad)
    t = get_task("shapes", "2b1l2r")
    assert t.kinds == (BlockType.CUBE, BlockType.CUBE, BlockType.BRICK, BlockType.ROOF)
    np.testing.assert_allclose(
        t.layout((0.5, 0.0)),
        [
            [0.5, -ROW_SPACING / 2, 0.015],
            [0.5, ROW_SPACING / 2, 0.015],
            [0.5, 0.0, 0.045],
            [0.5, 0.0, 0.0745],
        ],
    )


def test_shapes_split_covers_every_interaction():
    train = set().union(*(shape_interactions(t.name) for t in tasks_for("shapes", "train")))
    every = set().union(*(shape_interactions(s) for s in SHAPES_STRUCTURES))
    assert len(every) == 12
    assert train == every
    for t in tasks_for("shapes", "zero_shot"):
        assert shape_interactions(t.name) <= train, t.name


# ------------------------------------------------------------------------------------------
# Goal predicates.


@pytest.mark.parametrize("env,name", ALL_TASKS)
def test_layout_goal_and_corruptions(env, name):
    task = get_task(env, name)
    kinds = BLOCK_SETS[env]
    goal = goal_state(task, kinds)
    top = assign(task, kinds)[task.build_order[-1]]
    flat = max(p.level for p in task.parts) == 0
    states = [goal]
    shifts = {"wall_on_ground": [0], "stairs_on_ground": [1]}.get(name, [0, 1])
    for ax in shifts:  # top block shifted 2 cm
        pos, quat, held = (a.copy() for a in goal)
        pos[top, ax] += 0.02
        states.append((pos, quat, held))
    pos, quat, held = (a.copy() for a in goal)  # tilted 30 degrees
    quat[top] = roll_quat(np.deg2rad(30.0))
    states.append((pos, quat, held))
    pos, quat, held = (a.copy() for a in goal)  # held in the gripper, still in place
    held[top] = True
    states.append((pos, quat, held))
    pos, quat, held = (a.copy() for a in goal)  # lifted off by the gripper
    held[top] = True
    pos[top, 2] += 0.1
    states.append((pos, quat, held))
    pos, quat, held = (a.copy() for a in goal)  # missing: parked away
    pos[top] = (0.9, -0.9, pos[top, 2] if flat else BLOCK_SPECS[kinds[top]].size[2] / 2)
    states.append((pos, quat, held))
    got = check(task, kinds, states)
    assert got.tolist() == [True] + [False] * (len(states) - 1)


def cubes_state(centres):
    pos = park(BLOCK_SETS["cubes"])
    pos[: len(centres)] = centres
    return pos, identity_quat(1, 6)[0], np.zeros(6, dtype=bool)


def literal_cubes_goals():
    x, s, g = 0.5, 0.0345, 0.045  # row spacing along y, row pitch along x
    return {
        "stack4": [(x, 0, 0.015), (x, 0, 0.045), (x, 0, 0.075), (x, 0, 0.105)],
        "wall": [
            (x, 0, 0.015),
            (x, s, 0.015),
            (x, 2 * s, 0.015),
            (x, 0, 0.045),
            (x, s, 0.045),
            (x, 2 * s, 0.045),
        ],
        "stairs": [
            (x, 0, 0.015),
            (x, 0, 0.045),
            (x, 0, 0.075),
            (x, s, 0.015),
            (x, s, 0.045),
            (x, 2 * s, 0.015),
        ],
        "wall_on_ground": [(x + i * g, j * s, 0.015) for i in range(2) for j in range(3)],
        "stairs_on_ground": [
            (x, 0, 0.015),
            (x, s, 0.015),
            (x, 2 * s, 0.015),
            (x + g, 0, 0.015),
            (x + g, s, 0.015),
            (x + 2 * g, 0, 0.015),
        ],
    }


def test_literal_cubes_goals_and_exclusivity():
    goals = literal_cubes_goals()
    kinds = BLOCK_SETS["cubes"]
    for name, centres in goals.items():
        task = get_task("cubes", name)
        for other in goals:
            reached = check(get_task("cubes", other), kinds, [cubes_state(centres)])[0]
            assert reached == (other == name), (name, other)
        # the literal state agrees with the layout-built state
        assert check(task, kinds, [goal_state(task, kinds)])[0]


def test_stack4_goal_is_no_zero_shot_goal_and_vice_versa():
    kinds = BLOCK_SETS["cubes"]
    stack4 = get_task("cubes", "stack4")
    tower = cubes_state(
        [(0.45, -0.05, 0.015 + 0.03 * i) for i in range(4)]
        + [(0.6, 0.1, 0.015), (0.6, 0.06, 0.015)]
    )  # spares side by side
    assert check(stack4, kinds, [tower])[0]
    assert not zero_shot_reached("cubes", kinds, tower[0][None], tower[1][None], tower[2][None])[0]
    for t in tasks_for("cubes", "zero_shot"):
        state = goal_state(t, kinds)
        assert not check(stack4, kinds, [state])[0], t.name
        assert zero_shot_reached("cubes", kinds, state[0][None], state[1][None], state[2][None])[0]


@pytest.mark.parametrize("env", ["cubes", "shapes"])
def test_goals_are_mutually_exclusive(env):
    kinds = BLOCK_SETS[env]
    tasks = list(TASKS[env].values())
    states = [goal_state(t, kinds) for t in tasks]
    for t in tasks:
        got = check(t, kinds, states)
        assert got.tolist() == [u.name == t.name for u in tasks], t.name
    zs = zero_shot_reached(env, kinds, *(np.stack([s[i] for s in states]) for i in range(3)))
    assert zs.tolist() == [t.split == "zero_shot" for t in tasks]


def test_literal_shapes_goals():
    kinds = BLOCK_SETS["shapes"]  # 4 cubes, 2 bricks, triangle, roof
    cube, brick, tri, roof = 0, 4, 6, 7
    h = 0.03451 / 2
    cases = {
        "1b1b1r": {cube: (0.5, 0, 0.015), cube + 1: (0.5, 0, 0.045), tri: (0.5, 0, 0.0745)},
        "2b1l2r": {
            cube: (0.5, -h, 0.015),
            cube + 1: (0.5, h, 0.015),
            brick: (0.5, 0, 0.045),
            roof: (0.5, 0, 0.0745),
        },
        "1l2b1r": {
            brick: (0.5, 0, 0.015),
            cube: (0.5, -h, 0.045),
            cube + 1: (0.5, h, 0.045),
            tri: (0.5, 0, 0.0745),
        },
        "2b2b2r": {
            cube: (0.5, -h, 0.015),
            cube + 1: (0.5, h, 0.015),
            cube + 2: (0.5, -h, 0.045),
            cube + 3: (0.5, h, 0.045),
            roof: (0.5, 0, 0.0745),
        },
        "1l1l1r": {brick: (0.5, 0, 0.015), brick + 1: (0.5, 0, 0.045), tri: (0.5, 0, 0.0745)},
    }
    for name, placed in cases.items():
        pos = park(kinds)
        for n, c in placed.items():
            pos[n] = c
        state = (pos, identity_quat(1, 8)[0], np.zeros(8, dtype=bool))
        for t in TASKS["shapes"].values():
            assert check(t, kinds, [state])[0] == (t.name == name), (name, t.name)


@pytest.mark.parametrize("env,name", ALL_TASKS)
def test_orientation_invariance(env, name):
    task = get_task(env, name)
    kinds = BLOCK_SETS[env]
    states = [goal_state(task, kinds, yaw=y) for y in (np.pi / 2, np.pi, -np.pi / 2, 0.4)]
    assert check(task, kinds, states).all()


def test_upright_symmetry():
    kinds = BLOCK_SETS["shapes"]
    quat = identity_quat(3, 8)
    quat[1] = roll_quat(np.pi / 2)  # on a side face
    quat[2] = roll_quat(np.pi)  # upside down
    up = upright(kinds, quat)
    assert up[0].all()
    cubes, bricks, prisms = slice(0, 4), slice(4, 6), slice(6, 8)
    assert up[1, cubes].all() and not up[1, bricks].any() and not up[1, prisms].any()
    assert up[2, cubes].all() and up[2, bricks].all() and not up[2, prisms].any()
    quat[0, :] = roll_quat(np.deg2rad(19.0))
    assert upright(kinds, quat)[0].all()
    quat[0, :] = roll_quat(np.deg2rad(21.0))
    assert not upright(kinds, quat)[0].any()


def test_side_by_side_and_contact_tolerances():
    kinds = BLOCK_SETS["shapes"]
    t = get_task("shapes", "2b2r")
    base = goal_state(t, kinds)
    cube1 = assign(t, kinds)[1]
    roof = assign(t, kinds)[2]
    states = []
    for dy, dz_roof in [(0.0, 0.0), (0.02, 0.0), (0.0, 0.004), (0.0, 0.007)]:
        pos, quat, held = (a.copy() for a in base)
        pos[cube1, 1] += dy  # 2b pair 5.45 cm apart: still side by side, roof still centred?
        pos[roof, 2] += dz_roof
        states.append((pos, quat, held))
    # 2 cm wider pair: roof centre now 1 cm from the pair midpoint, still touches both cubes.
    assert check(t, kinds, states).tolist() == [True, True, True, False]


def test_vectorised_many_worlds():
    kinds = BLOCK_SETS["cubes"]
    t = get_task("cubes", "wall")
    goal = goal_state(t, kinds)
    nworld = 64
    pos = np.repeat(goal[0][None], nworld, axis=0)
    quat = np.repeat(goal[1][None], nworld, axis=0)
    held = np.zeros((nworld, 6), dtype=bool)
    odd = np.arange(nworld) % 2 == 1
    held[odd, assign(t, kinds)[-1]] = True
    got = goal_reached(t, kinds, pos, quat, held)
    assert got.shape == (nworld,)
    assert got.tolist() == (~odd).tolist()


@pytest.mark.parametrize("env,name", ALL_TASKS)
def test_batched_goal_checks_equal_one_world_at_a_time(env, name):
    """Relations are checked only on the (world, assignment) pairs still standing: a batch of
    goals jittered by 0-4 cm gives each world the answer it gets alone."""
    task, kinds = get_task(env, name), BLOCK_SETS[env]
    rng = np.random.default_rng(0)
    pos, quat, held = goal_state(task, kinds)
    noise = rng.choice([0.0, 0.002, 0.005, 0.01, 0.04], size=(60, 1, 1))
    pos = pos[None] + noise * rng.standard_normal((60, *pos.shape))
    quat, held = np.repeat(quat[None], 60, axis=0), np.repeat(held[None], 60, axis=0)
    got = goal_reached(task, kinds, pos, quat, held)
    alone = [goal_reached(task, kinds, pos[w:w + 1], quat[w:w + 1], held[w:w + 1])[0]
             for w in range(60)]
    assert got.tolist() == alone
    assert got.any() and not got.all()


def full_search(task, kinds, pos, quat, held):
    """The goal search without the pre-filter by counts: every assignment, every relation."""
    geo = _Geometry(kinds, pos, quat, held)
    a = _assignments(task, tuple(int(k) for k in kinds))
    ok = np.all(geo.ok[:, a], axis=-1)
    for rel in task.relations:
        ok = geo.relation(rel, a, ok)
    return ok.any(axis=1)


@pytest.mark.parametrize("env,name", ALL_TASKS)
def test_prefilter_keeps_every_goal(env, name):
    """The count pre-filter only drops worlds that cannot reach the goal: on jittered goal
    states of every task of the env (some with a block held) it keeps every world the full
    search accepts and drops some others, and goal_reached (which uses it for the Cubes tasks)
    answers as the full search does."""
    task, kinds = get_task(env, name), BLOCK_SETS[env]
    rng = np.random.default_rng(1)
    states = [goal_state(t, kinds, yaw=y) for t in tasks_for(env, "train") + tasks_for(
        env, "zero_shot") for y in (0.0, 0.3)]
    pos = np.stack([s[0] for s in states for _ in range(8)])
    quat = np.stack([s[1] for s in states for _ in range(8)])
    held = np.zeros(pos.shape[:2], dtype=bool)
    pos += rng.choice([0.0, 0.003, 0.008, 0.02], size=(len(pos), 1, 1)) * rng.standard_normal(
        pos.shape)
    held[rng.random(len(pos)) < 0.2, 0] = True
    full = full_search(task, kinds, pos, quat, held)
    assert goal_reached(task, kinds, pos, quat, held).tolist() == full.tolist()
    assert full.any() and not full.all()
    worlds = _candidates(task, kinds, _Geometry(kinds, pos, quat, held))
    assert set(np.flatnonzero(full)) <= set(worlds.tolist()) and len(worlds) < len(pos)


@pytest.mark.parametrize("env", sorted(TASKS))
def test_goal_checks_share_one_geometry_with_the_same_answers(env):
    """The runner's one call per step equals goal_reached and zero_shot_reached apart, and a
    zero-shot task gets no zero-shot check."""
    kinds = BLOCK_SETS[env]
    states = [goal_state(t, kinds) for t in tasks_for(env, "train") + tasks_for(env, "zero_shot")]
    pos, quat, held = (np.stack([s[i] for s in states]) for i in range(3))
    for task in tasks_for(env, "train") + tasks_for(env, "zero_shot"):
        goal, zs = goal_checks(task, kinds, pos, quat, held)
        assert goal.tolist() == goal_reached(task, kinds, pos, quat, held).tolist()
        if task.split == "train":
            assert zs.tolist() == zero_shot_reached(env, kinds, pos, quat, held).tolist()
            assert zs.any() and not zs.all()
        else:
            assert zs is None
