"""Tasks of the two environments: goal structures, their build order and vectorised goal checks.

Every task describes one structure as a list of :class:`Part` (one block each, in build order:
bottom level first, within a level row by row) plus a list of :class:`Relation` that a world
state must satisfy. :func:`goal_reached` searches, per world and vectorised over worlds, for an
assignment of the world's objects (matched by kind) to the parts that satisfies every relation.
For a task with many assignments (the Cubes tasks), a count rules out most worlds first: each
relation implies a one-object condition for each of its parts (on the table, above or under
another object, side by side with one), and a world needs as many distinct objects meeting them
as the structure has parts of that kind and those conditions.

Layout conventions (used by the experts to build a structure): a structure is built along
world y (its "row" direction). Neighbours in a row are ``ROW_SPACING`` = 3.45 cm apart (0.45 cm
gap, the BulletArm ``2b`` pair); neighbouring rows are ``ROW_PITCH`` = 4.5 cm apart along x
(1.5 cm gap, room for a 0.5 cm finger pad). Objects on a level rest centred on the level below;
a width-2 object or a single cube/triangle on ``2b`` is centred between the two cubes, and ``2b``
on a brick is two cubes centred on it.

Cubes (6 cubes, at most 10 actions each):

* train ``stack4``: a tower of 4 cubes.
* zero-shot ``wall`` (a row of 3 on the table, 3 on top), ``stairs`` (a row of 3 columns of
  heights 3, 2, 1), ``wall_on_ground`` (3 x 2 flat on the table), ``stairs_on_ground``
  (rows of 3, 2 and 1 flat on the table, aligned at one end).

Shapes (4 cubes, 2 bricks, a triangle, a roof): the 16 structures of the BulletArm goal
grammar, read bottom level first, ``1b`` cube, ``2b`` two cubes side by side, ``1l`` brick,
``1r`` triangle, ``2r`` roof. ``max_actions`` = 2 x the number of blocks in the structure
(every block moved once, i.e. one spare pick-and-place over an anchored plan; at most 10).

Shapes split. An *interaction* is an ordered pair (lower level, upper level) of grammar tokens,
e.g. ``('1b', '1r')`` triangle on a cube or ``('2b', '2r')`` roof on two cubes; the table is
under every bottom level. The 16 structures hold 12 distinct interactions. Three of them appear
in exactly one structure (``1b1b``, ``1l1b``, ``2b1b``), which forces ``1b1b1r``, ``1l1b1r``
and ``2b1b1r`` into the training set; ``1l1l2r``, ``1l2b2r``, ``2b1l1r`` and ``2b2b1r`` then cover
the remaining eight, and ``2b2r`` completes the eight training tasks:

* train: ``1b1b1r 1l1b1r 2b1b1r 1l1l2r 1l2b2r 2b1l1r 2b2b1r 2b2r``
* zero-shot: ``1b1r 1l1l1r 1l1r 1l2b1r 1l2r 2b1l2r 2b1r 2b2b2r``

so every interaction of a zero-shot task appears in some training task (checked by
``tests/sim/test_tasks.py``), while no zero-shot goal is a training goal: four zero-shot tasks are
new two-level structures and four recombine known interactions into new three-level ones.

Goal tolerances (SI units; positions are bounding-box centres):

* *upright*: the block's up axis is within 20 degrees of world z (the tilt bounds both roll and
  pitch, so this is at least as strict as "roll and pitch under 20 degrees"). Symmetric blocks
  may rest on any face that gives the same shape: a cube on any face, a brick on any face
  parallel to its long axis; a triangle or roof only apex up. Every block of a structure must be
  upright.
* *held* objects never count as part of a structure.
* *on the table*: bottom of the world bounding box within 5 mm of z = 0.
* *on top of* (``on``): the upper centre is at least 1.5 cm higher, the vertical gap between the
  upper's bounding-box bottom and the lower's top is within +-5 mm, the two footprints overlap,
  and the x-y centres are within 1.5 cm. *Centred on two* (``on2``, e.g. roof on ``2b``): the
  upper touches both lower blocks as above and its x-y centre is within 1.5 cm of their
  midpoint. *Pair on one* (``pair_on``, ``2b`` on a brick): both cubes touch the brick and their
  midpoint is within 1.5 cm of its centre.
* *side by side*: |dz| < 1 cm and 3-D centre distance < 6.6 cm.
* *in a row* (3 blocks a-b-c): a-b and b-c side by side, b projects strictly between a and c and
  lies within 7.5 mm of the line a-c, i.e. an end block may be up to ~1.5 cm off the line through
  the other two (orientation free: a row along x counts).
* *parallel rows* (grids): the displacement between two neighbouring rows measured at two
  different cells agrees within 1.5 cm.
"""

from __future__ import annotations

import itertools
import re
from collections import Counter
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

from sim.blocks import BLOCK_SETS, BLOCK_SPECS, LEVEL_HEIGHT, BlockType

ROW_SPACING = 0.0345
"""Centre distance of neighbours in a row (along y): the BulletArm ``2b`` pair."""
ROW_PITCH = 0.045
"""Centre distance of neighbouring rows (along x): a cube plus a 1.5 cm finger gap."""

UPRIGHT_MAX_TILT = np.deg2rad(20.0)
TABLE_GAP = 0.005
ON_MIN_DZ = 0.015
CONTACT_GAP = 0.005
STACK_XY_TOL = 0.015
SIDE_MAX_DZ = 0.01
SIDE_MAX_DIST = 0.066
ROW_TOL = 0.0075
PARALLEL_TOL = 0.015

ENVS = ("cubes", "shapes")
SPLITS = ("train", "zero_shot")
CUBES_MAX_ACTIONS = 10


@dataclass(frozen=True)
class Part:
    """One block of a goal structure."""

    kind: BlockType
    offset: tuple[float, float, float]
    """Target centre: x, y relative to the structure's site, z absolute (above the table)."""
    level: int
    support: tuple[int, ...]
    """Indices of the parts it rests on; empty for the table."""


@dataclass(frozen=True)
class Relation:
    """A goal condition on some parts (see the module docstring for tolerances).

    ``table (a)``, ``on (upper, lower)``, ``on2 (upper, lower1, lower2)``,
    ``pair_on (upper1, upper2, lower)``, ``side (a, b)``, ``row (a, b, c)`` with b in the middle,
    ``parallel (a, b, c, d)``: displacement a->b equals c->d.
    """

    name: str
    parts: tuple[int, ...]


@dataclass(frozen=True)
class Task:
    """A goal structure of one environment."""

    name: str
    env: str
    split: str
    max_actions: int
    structure: str
    """Compact structure string: the grammar string for Shapes, a column map for Cubes."""
    description: str
    parts: tuple[Part, ...]
    relations: tuple[Relation, ...]
    build_order: tuple[int, ...]
    """Order in which the parts are placed (indices into ``parts``; supports come first)."""

    @property
    def kinds(self) -> tuple[BlockType, ...]:
        return tuple(p.kind for p in self.parts)

    @property
    def nparts(self) -> int:
        return len(self.parts)

    def layout(self, site=(0.0, 0.0), flip=(1.0, 1.0)) -> np.ndarray:
        """Target centres (nparts, 3) with the site at ``site`` and offsets mirrored by ``flip``."""
        off = np.array([p.offset for p in self.parts], dtype=np.float64)
        out = off.copy()
        out[:, 0] = site[0] + flip[0] * off[:, 0]
        out[:, 1] = site[1] + flip[1] * off[:, 1]
        return out


# --------------------------------------------------------------------------------------------
# Cubes: structures on a grid of columns.


def _grid_task(name: str, split: str, heights: dict[tuple[int, int], int], desc: str) -> Task:
    """Columns of cubes on grid cells (i along x, rows of cells j along y) with given heights."""
    cells = sorted(heights)
    parts: list[Part] = []
    index: dict[tuple[int, int, int], int] = {}
    for level in range(max(heights.values())):
        for i, j in cells:
            if heights[(i, j)] > level:
                support = () if level == 0 else (index[(i, j, level - 1)],)
                z = 0.5 * LEVEL_HEIGHT + level * LEVEL_HEIGHT
                index[(i, j, level)] = len(parts)
                offset = (i * ROW_PITCH, j * ROW_SPACING, z)
                parts.append(Part(BlockType.CUBE, offset, level, support))
    rels: list[Relation] = []
    for p, part in enumerate(parts):
        if part.support:
            rels.append(Relation("on", (p, part.support[0])))
        else:
            rels.append(Relation("table", (p,)))
    ground = {c: index[(c[0], c[1], 0)] for c in cells}
    for i, j in cells:
        for di, dj in ((1, 0), (0, 1)):
            nb = (i + di, j + dj)
            if nb not in ground:
                continue
            nb2 = (i + 2 * di, j + 2 * dj)
            prev = (i - di, j - dj)
            if nb2 in ground:
                rels.append(Relation("row", (ground[(i, j)], ground[nb], ground[nb2])))
            elif prev not in ground:  # a pair not covered by any row
                rels.append(Relation("side", (ground[(i, j)], ground[nb])))
        square = [(i, j), (i + 1, j), (i, j + 1), (i + 1, j + 1)]
        if all(c in ground for c in square):
            a, b, c, d = (ground[c] for c in square)
            rels.append(Relation("parallel", (a, b, c, d)))
    structure = " ".join(f"{i},{j}:{h}" for (i, j), h in sorted(heights.items()))
    return Task(
        name,
        "cubes",
        split,
        CUBES_MAX_ACTIONS,
        structure,
        desc,
        tuple(parts),
        tuple(rels),
        tuple(range(len(parts))),
    )


def _cubes_tasks() -> list[Task]:
    return [
        _grid_task("stack4", "train", {(0, 0): 4}, "a tower of 4 cubes"),
        _grid_task(
            "wall",
            "zero_shot",
            {(0, 0): 2, (0, 1): 2, (0, 2): 2},
            "a row of 3 cubes on the table with 3 cubes on top",
        ),
        _grid_task(
            "stairs",
            "zero_shot",
            {(0, 0): 3, (0, 1): 2, (0, 2): 1},
            "a row of 3 columns of heights 3, 2, 1",
        ),
        _grid_task(
            "wall_on_ground",
            "zero_shot",
            {(0, 0): 1, (0, 1): 1, (0, 2): 1, (1, 0): 1, (1, 1): 1, (1, 2): 1},
            "two parallel rows of 3 cubes flat on the table",
        ),
        _grid_task(
            "stairs_on_ground",
            "zero_shot",
            {(0, 0): 1, (0, 1): 1, (0, 2): 1, (1, 0): 1, (1, 1): 1, (2, 0): 1},
            "rows of 3, 2 and 1 cubes flat on the table, aligned at one end",
        ),
    ]


# --------------------------------------------------------------------------------------------
# Shapes: the BulletArm goal grammar.

SHAPES_STRUCTURES = (
    "1b1b1r 1b1r 1l1b1r 1l1l1r 1l1l2r 1l1r 1l2b1r 1l2b2r "
    "1l2r 2b1b1r 2b1l1r 2b1l2r 2b1r 2b2b1r 2b2b2r 2b2r"
).split()
SHAPES_TRAIN = ("1b1b1r", "1l1b1r", "2b1b1r", "1l1l2r", "1l2b2r", "2b1l1r", "2b2b1r", "2b2r")
SHAPES_ZERO_SHOT = tuple(s for s in SHAPES_STRUCTURES if s not in SHAPES_TRAIN)

_TOKEN_KINDS: dict[str, tuple[BlockType, ...]] = {
    "1b": (BlockType.CUBE,),
    "2b": (BlockType.CUBE, BlockType.CUBE),
    "1l": (BlockType.BRICK,),
    "1r": (BlockType.TRIANGLE,),
    "2r": (BlockType.ROOF,),
}


def parse_structure(structure: str) -> tuple[str, ...]:
    """Split a grammar string into level tokens, bottom first; validates the grammar."""
    tokens = tuple(re.findall(r"[12][blr]", structure))
    if "".join(tokens) != structure or not tokens:
        raise ValueError(f"not a structure string: {structure!r}")
    for t in tokens:
        if t not in _TOKEN_KINDS:
            raise ValueError(f"unknown level {t!r} in {structure!r}")
    for t in tokens[:-1]:
        if t[1] == "r":
            raise ValueError(f"a prism can only be the top level: {structure!r}")
    return tokens


def shape_interactions(structure: str) -> set[tuple[str, str]]:
    """The (lower, upper) level pairs of a structure string."""
    tokens = parse_structure(structure)
    return set(zip(tokens[:-1], tokens[1:], strict=False))


def _shapes_task(structure: str, split: str) -> Task:
    tokens = parse_structure(structure)
    parts: list[Part] = []
    rels: list[Relation] = []
    below: list[int] = []
    base = 0.0
    for level, tok in enumerate(tokens):
        kinds = _TOKEN_KINDS[tok]
        height = BLOCK_SPECS[kinds[0]].size[2]
        z = base + 0.5 * height
        ys = (0.0,) if len(kinds) == 1 else (-0.5 * ROW_SPACING, 0.5 * ROW_SPACING)
        idx = []
        for kind, y in zip(kinds, ys, strict=True):
            idx.append(len(parts))
            parts.append(Part(kind, (0.0, y, z), level, tuple(below)))
        if not below:
            rels += [Relation("table", (p,)) for p in idx]
        elif len(below) == 1 and len(idx) == 1:
            rels.append(Relation("on", (idx[0], below[0])))
        elif len(below) == 2 and len(idx) == 1:
            rels.append(Relation("on2", (idx[0], below[0], below[1])))
        elif len(below) == 1 and len(idx) == 2:
            rels.append(Relation("pair_on", (idx[0], idx[1], below[0])))
        else:  # 2b on 2b: cube on cube, twice
            rels += [Relation("on", (idx[0], below[0])), Relation("on", (idx[1], below[1]))]
        if len(idx) == 2:
            rels.append(Relation("side", (idx[0], idx[1])))
        if len(below) == 2 and len(idx) == 2:
            parts[idx[0]] = Part(parts[idx[0]].kind, parts[idx[0]].offset, level, (below[0],))
            parts[idx[1]] = Part(parts[idx[1]].kind, parts[idx[1]].offset, level, (below[1],))
        below = idx
        base += height
    names = {"1b": "cube", "2b": "two cubes", "1l": "brick", "1r": "triangle", "2r": "roof"}
    desc = " on ".join(names[t] for t in reversed(tokens))
    return Task(
        structure,
        "shapes",
        split,
        2 * len(parts),
        structure,
        desc,
        tuple(parts),
        tuple(rels),
        tuple(range(len(parts))),
    )


def _shapes_tasks() -> list[Task]:
    return [
        _shapes_task(s, "train" if s in SHAPES_TRAIN else "zero_shot") for s in SHAPES_STRUCTURES
    ]


TASKS: dict[str, dict[str, Task]] = {
    "cubes": {t.name: t for t in _cubes_tasks()},
    "shapes": {t.name: t for t in _shapes_tasks()},
}
"""Registry: environment -> task name -> task."""


def get_task(env: str, name: str) -> Task:
    """Look a task up by environment and name."""
    if env not in TASKS:
        raise ValueError(f"unknown environment {env!r}; valid: {', '.join(ENVS)}")
    if name not in TASKS[env]:
        raise ValueError(f"unknown {env} task {name!r}; valid: {', '.join(TASKS[env])}")
    return TASKS[env][name]


def tasks_for(env: str, split: str) -> tuple[Task, ...]:
    """All tasks of an environment in a split, in registry order."""
    if env not in TASKS:
        raise ValueError(f"unknown environment {env!r}; valid: {', '.join(ENVS)}")
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
    return tuple(t for t in TASKS[env].values() if t.split == split)


# --------------------------------------------------------------------------------------------
# Geometry helpers (also used by the experts).


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of (w, x, y, z) quaternions (..., 4)."""
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def half_sizes(kinds) -> np.ndarray:
    """Body-frame half extents (nobj, 3)."""
    return 0.5 * np.array([BLOCK_SPECS[BlockType(k)].size for k in kinds], dtype=np.float64)


def world_half_extents(kinds, quat: np.ndarray) -> np.ndarray:
    """Half extents (W, N, 3) of the world-axis-aligned bounding boxes of rotated blocks."""
    rot = quat_to_mat(quat)
    return np.einsum("wnij,nj->wni", np.abs(rot), half_sizes(kinds))


def upright(kinds, quat: np.ndarray) -> np.ndarray:
    """(W, N) bool: tilt of the block's (symmetry-equivalent) up axis below 20 degrees."""
    rot = quat_to_mat(quat)
    up = rot[..., 2, :]  # world-z component of each body axis, (W, N, 3)
    axes = np.zeros((len(kinds), 3), dtype=bool)
    for n, k in enumerate(kinds):
        k = BlockType(k)
        if k == BlockType.CUBE:
            axes[n] = True
        elif k == BlockType.BRICK:
            axes[n] = (True, False, True)
        else:
            axes[n] = (False, False, True)
    cos = np.cos(UPRIGHT_MAX_TILT)
    prism = np.array([BLOCK_SPECS[BlockType(k)].prism for k in kinds])
    align = np.where(prism[None, :, None], up, np.abs(up))
    return np.any((align >= cos) & axes[None], axis=-1)


class _Geometry:
    """Pairwise predicate matrices of a batch of world states, and the triple-wise ones
    (midpoint, collinear, parallel) computed only for the (world, assignment) pairs that the
    pairwise ones still allow."""

    def __init__(self, kinds, pos, quat, held):
        pos = np.asarray(pos, dtype=np.float64)
        held = np.asarray(held, dtype=bool)
        he = world_half_extents(kinds, quat)
        self.xy = pos[..., :2]
        z = pos[..., 2]
        bottom, top = z - he[..., 2], z + he[..., 2]
        self.ok = upright(kinds, quat) & ~held
        self.table = np.abs(bottom) <= TABLE_GAP
        d = pos[:, :, None, :] - pos[:, None, :, :]  # (W, u, l, 3): u - l
        dist_xy = np.linalg.norm(d[..., :2], axis=-1)
        gap = bottom[:, :, None] - top[:, None, :]
        overlap = (np.abs(d[..., 0]) < he[:, :, None, 0] + he[:, None, :, 0]) & (
            np.abs(d[..., 1]) < he[:, :, None, 1] + he[:, None, :, 1]
        )
        self.above = (d[..., 2] >= ON_MIN_DZ) & (np.abs(gap) <= CONTACT_GAP) & overlap
        self.on = self.above & (dist_xy <= STACK_XY_TOL)
        self.side = (np.abs(d[..., 2]) < SIDE_MAX_DZ) & (np.linalg.norm(d, axis=-1) < SIDE_MAX_DIST)

    def take(self, w: np.ndarray) -> _Geometry:
        """The same matrices for the worlds ``w`` only."""
        out = object.__new__(_Geometry)
        out.__dict__.update({k: v[w] for k, v in vars(self).items() if isinstance(v, np.ndarray)})
        return out

    @cached_property
    def unary(self) -> dict[str, np.ndarray]:
        """(W, K) bool per one-object condition that a relation implies for one of its parts
        (of objects that may belong to a structure at all): on the table; above an object;
        under an object; side by side with another."""
        ok = self.ok
        pair = ok[:, :, None] & ok[:, None, :]
        side = self.side & pair & ~np.eye(ok.shape[1], dtype=bool)
        return dict(table=ok & self.table, upper=(self.above & pair).any(axis=2),
                    lower=(self.above & pair).any(axis=1), side=side.any(axis=2))

    def _mid(self, w, u, a, b):
        """(Q,) bool: object u's centre is within STACK_XY_TOL of the midpoint of a and b."""
        xy = self.xy
        return np.linalg.norm(xy[w, u] - 0.5 * (xy[w, a] + xy[w, b]), axis=-1) <= STACK_XY_TOL

    def _collinear(self, w, a, b, c):
        """(Q,) bool: b lies strictly between a and c, within ROW_TOL of the line a-c."""
        xy = self.xy
        v, u = xy[w, c] - xy[w, a], xy[w, b] - xy[w, a]
        vv = np.maximum(np.sum(v * v, axis=-1), 1e-12)
        t = np.sum(u * v, axis=-1) / vv
        cross = np.abs(u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]) / np.sqrt(vv)
        return (t > 0.0) & (t < 1.0) & (cross <= ROW_TOL)

    def _parallel(self, w, a, b, c, e):
        """(Q,) bool: the offsets b - a and e - c agree within PARALLEL_TOL."""
        xy = self.xy
        dv = (xy[w, b] - xy[w, a]) - (xy[w, e] - xy[w, c])
        return np.linalg.norm(dv, axis=-1) <= PARALLEL_TOL

    @staticmethod
    def _where(ok, fn, c):
        """(W, P) bool: ``fn(w, *objects)`` on the pairs where ``ok`` holds, False elsewhere."""
        w, q = np.nonzero(ok)
        out = np.zeros_like(ok)
        out[w, q] = fn(w, *(ci[q] for ci in c))
        return out

    def relation(self, rel: Relation, a: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """(W, P) truth of a relation for P assignments ``a`` (P, nparts) of objects to parts,
        on the pairs where ``ok`` (W, P) holds (False elsewhere)."""
        c = [a[:, i] for i in rel.parts]
        if rel.name == "table":
            return ok & self.table[:, c[0]]
        if rel.name == "on":
            return ok & self.on[:, c[0], c[1]]
        if rel.name == "on2":
            pre = ok & self.above[:, c[0], c[1]] & self.above[:, c[0], c[2]]
            return self._where(pre, self._mid, c)
        if rel.name == "pair_on":
            pre = ok & self.above[:, c[0], c[2]] & self.above[:, c[1], c[2]]
            return self._where(pre, self._mid, [c[2], c[0], c[1]])
        if rel.name == "side":
            return ok & self.side[:, c[0], c[1]]
        if rel.name == "row":
            pre = ok & self.side[:, c[0], c[1]] & self.side[:, c[1], c[2]]
            return self._where(pre, self._collinear, c)
        if rel.name == "parallel":
            return self._where(ok, self._parallel, c)
        raise ValueError(f"unknown relation {rel.name!r}")


@lru_cache(maxsize=256)
def _assignments(task: Task, kinds: tuple[int, ...]) -> np.ndarray:
    """All injective assignments (P, nparts) of object slots to parts with matching kinds."""
    groups = []
    for kind in sorted(set(task.kinds)):
        roles = [i for i, k in enumerate(task.kinds) if k == kind]
        slots = [n for n, k in enumerate(kinds) if k == kind]
        if len(slots) < len(roles):
            return np.zeros((0, task.nparts), dtype=np.int64)
        groups.append((roles, list(itertools.permutations(slots, len(roles)))))
    rows = []
    for combo in itertools.product(*(perms for _, perms in groups)):
        row = [0] * task.nparts
        for (roles, _), perm in zip(groups, combo, strict=True):
            for r, s in zip(roles, perm, strict=True):
                row[r] = s
        rows.append(row)
    return np.array(rows, dtype=np.int64).reshape(-1, task.nparts)


def goal_reached(task: Task, kinds, pos, quat, held) -> np.ndarray:
    """(W,) bool: some assignment of objects to the task's parts satisfies every relation."""
    return _reached(task, kinds, _Geometry(kinds, pos, quat, held))


PREFILTER_MIN_ASSIGNMENTS = 128
"""Tasks with at least this many assignments are pre-filtered by counts (:func:`_candidates`):
the Cubes tasks (360 and 720), where it makes the zero-shot check ~4x faster; with the few
assignments of a Shapes task (at most 24) the full search is cheaper than the count."""

_IMPLIED = {"table": ("table",), "on": ("upper", "lower"), "on2": ("upper", "lower", "lower"),
            "pair_on": ("upper", "upper", "lower"), "side": ("side", "side"),
            "row": ("side", "side", "side"), "parallel": ()}
"""What each relation implies for each of its parts alone (:attr:`_Geometry.unary`)."""


@lru_cache(maxsize=256)
def _part_conditions(task: Task) -> tuple[tuple[str, ...], ...]:
    """Per part, the one-object conditions its relations imply (sorted, no repeats)."""
    need: list[set[str]] = [set() for _ in task.parts]
    for rel in task.relations:
        for part, cond in zip(rel.parts, _IMPLIED[rel.name], strict=False):  # parallel: none
            need[part].add(cond)
    return tuple(tuple(sorted(n)) for n in need)


def _candidates(task: Task, kinds, geo: _Geometry) -> np.ndarray:
    """The worlds that may reach ``task``: parts of one kind and one set of conditions need as
    many distinct objects that meet them, a count that rules out most worlds before the search
    over assignments."""
    kind_of = np.asarray([int(k) for k in kinds])
    alive = np.ones(geo.ok.shape[0], dtype=bool)
    for (kind, conds), n in Counter(zip(task.kinds, _part_conditions(task), strict=True)).items():
        m = geo.ok & (kind_of == int(kind))[None]
        for c in conds:
            m = m & geo.unary[c]
        alive &= m.sum(axis=1) >= n
    return np.flatnonzero(alive)


def _reached(task: Task, kinds, geo: _Geometry) -> np.ndarray:
    a = _assignments(task, tuple(int(k) for k in kinds))
    out = np.zeros(geo.ok.shape[0], dtype=bool)
    if a.shape[0] == 0:
        return out
    w = _candidates(task, kinds, geo) if a.shape[0] >= PREFILTER_MIN_ASSIGNMENTS else slice(None)
    geo = geo.take(w)
    ok = np.all(geo.ok[:, a], axis=-1)  # (W', P)
    # Relations read off the pairwise matrices first: they leave few pairs for the float work
    # of ``parallel`` (the relative order of the rest is kept).
    for rel in sorted(task.relations, key=lambda r: r.name == "parallel"):
        if not ok.any():
            break
        ok = geo.relation(rel, a, ok)
    out[w] = ok.any(axis=1)
    return out


def zero_shot_reached(env: str, kinds, pos, quat, held) -> np.ndarray:
    """(W,) bool: the state solves any zero-shot task of ``env``."""
    return _zero_shot(env, kinds, _Geometry(kinds, pos, quat, held))


def _zero_shot(env: str, kinds, geo: _Geometry) -> np.ndarray:
    out = np.zeros(geo.ok.shape[0], dtype=bool)
    for task in tasks_for(env, "zero_shot"):
        out |= _reached(task, kinds, geo)
    return out


def goal_checks(task: Task, kinds, pos, quat, held) -> tuple[np.ndarray, np.ndarray | None]:
    """(W,) bools after a step of an episode of ``task``: its goal reached, and (for a training
    task) any zero-shot goal reached, else None; both from one set of pairwise relations."""
    geo = _Geometry(kinds, pos, quat, held)
    return (_reached(task, kinds, geo),
            _zero_shot(task.env, kinds, geo) if task.split == "train" else None)


def default_kinds(env: str) -> tuple[BlockType, ...]:
    """The object kinds of an environment in slot order."""
    return BLOCK_SETS[env]
