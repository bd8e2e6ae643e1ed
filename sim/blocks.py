"""Block types, block sets and workspace constants shared by the scene, tasks and experts.

Conventions (all SI units, world frame with the robot base at the origin, z up):

* An object's frame sits at the centre of its axis-aligned bounding box, so a block resting flat
  on the table has ``z == size[2] / 2``.
* At yaw 0 the gripper closes along world x, so every block is 3 cm thick along its local x; its
  long side (if any) lies along local y. Prisms (triangle, roof) have their triangular cross
  section in the local y-z plane, extruded 3 cm along local x, apex up.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

WORKSPACE_X = (0.35, 0.65)
WORKSPACE_Y = (-0.15, 0.15)
WORKSPACE_CENTER = (0.5 * (WORKSPACE_X[0] + WORKSPACE_X[1]), 0.0)
WORKSPACE_LO = np.array([WORKSPACE_X[0], WORKSPACE_Y[0]])
"""Lowest (x, y) of the workspace: actions are clipped to [WORKSPACE_LO, WORKSPACE_HI]."""
WORKSPACE_HI = np.array([WORKSPACE_X[1], WORKSPACE_Y[1]])
"""Highest (x, y) of the workspace."""
LEVEL_HEIGHT = 0.03
"""Height of one level of a structure (one cube)."""


class BlockType(IntEnum):
    """Kind of a block; the integer is stored in datasets."""

    CUBE = 0
    BRICK = 1
    TRIANGLE = 2
    ROOF = 3


@dataclass(frozen=True)
class BlockSpec:
    """Geometry and mass of one kind of block."""

    kind: BlockType
    size: tuple[float, float, float]
    """Full extents (x, y, z) of the bounding box in metres."""
    mass: float
    prism: bool
    width_units: int
    """How many cubes wide the block is in a structure (brick and roof span two)."""
    min_separation: float
    """Minimum centre distance to any other block in a random initial placement."""


BLOCK_SPECS: dict[BlockType, BlockSpec] = {
    BlockType.CUBE: BlockSpec(BlockType.CUBE, (0.03, 0.03, 0.03), 0.10, False, 1, 0.072),
    BlockType.BRICK: BlockSpec(BlockType.BRICK, (0.03, 0.09, 0.03), 0.20, False, 2, 0.102),
    BlockType.TRIANGLE: BlockSpec(BlockType.TRIANGLE, (0.03, 0.039, 0.029), 0.06, True, 1, 0.072),
    BlockType.ROOF: BlockSpec(BlockType.ROOF, (0.03, 0.084, 0.029), 0.12, True, 2, 0.102),
}

BLOCK_SETS: dict[str, tuple[BlockType, ...]] = {
    "cubes": (BlockType.CUBE,) * 6,
    "shapes": (BlockType.CUBE,) * 4
    + (BlockType.BRICK,) * 2
    + (BlockType.TRIANGLE, BlockType.ROOF),
}
"""The paper's two environments: object kinds in slot order (slot k is always the same object)."""


def block_sizes(kinds: tuple[BlockType, ...]) -> np.ndarray:
    """Full extents of each block, shape (nobj, 3)."""
    return np.array([BLOCK_SPECS[k].size for k in kinds], dtype=np.float64)
