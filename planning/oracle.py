"""An analytic world model with the planner's interface: ground truth plus ideal primitives.

Run the planner with :class:`OracleModel` instead of a trained ensemble and every failure left
is the planner's (or the simulator's), not the model's. It "observes" privileged state
(:class:`OracleObservation`: block centres, orientations, kinds, held flags).

Latent of one object (``D = 7``, lengths in units of :data:`UNIT` = one cube, 3 cm):
``(x, y, z, in_hand, hx, hy, hz)`` — bounding-box centre, held flag (0/1) and the half extents
of its world-axis-aligned bounding box. The extents never change (the gripper keeps yaw 0), so
two objects of the same kind and orientation differ only in position and hand state, and δ is a
squared distance in cube units (:data:`DELTA` = 0.25: within half a cube, 1.5 cm).

Ideal primitives (``is_place`` decides, as in the environment):

- ``pick(x, y)`` with nothing held: of the blocks whose footprint (grown by ``pick_tolerance``,
  and cut to ``pick_radius`` around its centre if given) contains ``(x, y)``, the one with the
  highest top is grasped: in hand, centred under the
  gripper, lifted to :data:`HELD_HEIGHT`. Nothing there: no change.
- ``place(x, y)`` while holding: the held block is centred at ``(x, y)`` and rests on the
  highest top among the blocks its footprint overlaps (by more than :data:`CONTACT_OVERLAP`),
  or on the table. The footprint, not the point, decides support, so a roof placed over the
  gap between two cubes lands on them. Two blocks held in a pinch
  (:func:`sim.env.held_objects`) are set down side by side: their centre goes to ``(x, y)``,
  each keeps its offset from it and rests on what is under its own footprint. Holding
  nothing: no change.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from sim.blocks import LEVEL_HEIGHT
from sim.tasks import world_half_extents

UNIT = LEVEL_HEIGHT
"""Latent length unit [m]: one cube."""
DELTA = 0.25
"""Oracle goal threshold: squared distance (0.5 cube)²."""
HELD_HEIGHT = 0.25
"""Height [m] at which the oracle keeps a picked block."""
CONTACT_OVERLAP = 0.001
"""Footprints must overlap by more than this [m] along x and y for a block to support another."""
LATENT_DIM = 7


@dataclass
class OracleObservation:
    """Privileged state of W worlds: what the oracle observes instead of images."""

    positions: torch.Tensor
    """(W, K, 3) bounding-box centres [m]."""
    quats: torch.Tensor
    """(W, K, 4) orientations, wxyz."""
    kinds: Sequence[int]
    """(K,) block kinds (:class:`sim.blocks.BlockType`) in slot order."""
    held: torch.Tensor
    """(W, K) bool: held by the gripper."""

    @classmethod
    def from_env(cls, env) -> OracleObservation:
        """The current state of a :class:`sim.env.BatchedEnv`."""
        pos, quat = env.object_poses()
        return cls(torch.as_tensor(pos), torch.as_tensor(quat), tuple(env.kinds),
                   torch.as_tensor(env.held))


class OracleModel:
    """Ground-truth latents and ideal pick/place behind :class:`planning.models.PlanningModel`.

    ``members`` identical copies (default 1) exercise the ensemble code paths. ``pick_radius``
    [m] (per axis) keeps picks near a block's centre: in the simulator the fingers centre a
    block along x only, so a pick off-centre along y carries that offset into the place (and a
    pick near an edge brings a finger pad down onto the block).
    """

    def __init__(self, members: int = 1, device: str | torch.device = "cpu",
                 pick_tolerance: float = 0.0, delta: float = DELTA,
                 pick_radius: float | None = None):
        self.members = int(members)
        self.device = torch.device(device)
        self.pick_tolerance = float(pick_tolerance)
        self.pick_radius = pick_radius
        self.delta = float(delta)

    def encode(self, obs: OracleObservation) -> torch.Tensor:
        pos = torch.as_tensor(obs.positions, dtype=torch.float64)
        half = world_half_extents(obs.kinds, np.asarray(obs.quats, dtype=np.float64))
        hand = torch.as_tensor(obs.held, dtype=torch.float64)[..., None]
        z = torch.cat([pos / UNIT, hand, torch.as_tensor(half) / UNIT], dim=-1)
        z = z.to(self.device, torch.float32)
        return z.unsqueeze(0).expand(self.members, *z.shape).contiguous()

    def in_hand(self, z: torch.Tensor) -> torch.Tensor:
        return z[..., 3].clamp(0.0, 1.0)

    def bytes_per_prediction(self, num_objects: int) -> int:
        return 4 * num_objects * (6 * LATENT_DIM + 6 * num_objects)

    @torch.no_grad()
    def predict_next(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        a = actions.to(z.device, z.dtype)
        xy = (a[:, :2] / UNIT)[None, :, None, :]  # (1, B, 1, 2)
        place = (a[:, 2] > 0.5)[None, :, None]  # (1, B, 1)
        held = z[..., 3] > 0.5  # (M, B, K)
        picked = self._pick(z, xy, held) & ~place & ~held.any(-1, keepdim=True)
        dropped = held & place
        out = z.clone()
        placed_xy = self._placed_xy(z, xy, held)
        out[..., 0:2] = torch.where(picked[..., None], xy, z[..., 0:2])
        out[..., 0:2] = torch.where(dropped[..., None], placed_xy, out[..., 0:2])
        lift = torch.full_like(z[..., 2], HELD_HEIGHT / UNIT)
        out[..., 2] = torch.where(picked, lift, out[..., 2])
        out[..., 2] = torch.where(dropped, self._rest_height(z, placed_xy, held), out[..., 2])
        out[..., 3] = torch.where(picked, 1.0, torch.where(dropped, 0.0, z[..., 3]))
        return out

    def _pick(self, z: torch.Tensor, xy: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        """One-hot ``(M, B, K)``: the top block whose grown footprint contains ``xy``."""
        tol = self.pick_tolerance / UNIT
        reach = z[..., 4:6] + tol
        if self.pick_radius is not None:
            reach = reach.clamp(max=self.pick_radius / UNIT)
        inside = ((xy - z[..., 0:2]).abs() <= reach).all(-1) & ~held
        top = torch.where(inside, z[..., 2] + z[..., 6], torch.full_like(z[..., 2], -1e9))
        best = top.argmax(-1, keepdim=True)
        one_hot = torch.zeros_like(inside).scatter_(-1, best, True)
        return one_hot & inside.any(-1, keepdim=True)

    @staticmethod
    def _placed_xy(z: torch.Tensor, xy: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        """Centres ``(M, B, K, 2)`` of the held blocks placed at ``xy``: the held group's centre
        goes to ``xy`` and every held block keeps its offset from it (two blocks of a pinch
        are set down side by side; one block is centred at ``xy``)."""
        hold = held.to(z.dtype).unsqueeze(-1)  # (M, B, K, 1)
        centre = (z[..., 0:2] * hold).sum(-2, keepdim=True) / hold.sum(-2, keepdim=True).clamp(1)
        return xy + z[..., 0:2] - centre

    @staticmethod
    def _rest_height(z: torch.Tensor, placed_xy: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        """Centre heights ``(M, B, K)`` of blocks set down at ``placed_xy``: each on the highest
        top among the blocks not held that its footprint overlaps, or on the table."""
        gap = ((placed_xy.unsqueeze(-2) - z[..., None, :, 0:2]).abs()
               - (z[..., :, None, 4:6] + z[..., None, :, 4:6]))  # (M, B, K placed, K other, 2)
        under = (gap < -CONTACT_OVERLAP / UNIT).all(-1) & ~held.unsqueeze(-2)
        tops = torch.where(under, (z[..., 2] + z[..., 6]).unsqueeze(-2),
                           torch.zeros_like(under, dtype=z.dtype))
        return tops.amax(-1) + z[..., 6]
