"""Many UR5 block worlds, advanced in lockstep by pick/place primitives.

One :class:`BatchedEnv` holds ``nworld`` copies of the scene on one Warp device (``cpu`` or
``cuda:N``). ``step(xy)`` executes one primitive in every world at once: a pick at ``(x, y)`` when
the hand is empty, a place when it holds an object (the paper's convention). A primitive is a fixed
waypoint schedule (home → 10 cm above the target → target → close/open → lift → home → settle)
whose per-world joint keyframes come from batched analytic IK, so all worlds stay in lockstep and a
whole primitive is one CUDA graph on a GPU. Grasps hold by contact and friction only.

A physics backend (:mod:`sim.physics`, ``EnvConfig.backend``) only steps the worlds: MJWarp
(``warp``, any device) or plain MuJoCo on a thread pool (``mujoco``, CPU); ``auto`` picks
``mujoco`` on the CPU and ``warp`` on CUDA. Everything else here — schedules, IK, targets,
finger touch, inspection, resets, height queries, recording — and the renderer read the one
MJWarp ``Data`` both backends keep current. Host-side bookkeeping (policies, goal checks) uses
numpy; device state is read through zero-copy torch views of the Warp arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp

from sim import ik
from sim.blocks import (
    BLOCK_SPECS,
    WORKSPACE_CENTER,
    WORKSPACE_HI,
    WORKSPACE_LO,
    block_sizes,
)
from sim.physics import GRAPH_STEPS, OVERFLOW_UNSTABLE, make_physics, resolve_backend
from sim.scene import (
    ARM_KP,
    ARM_KV,
    FINGER_STROKE,
    HOME_QPOS,
    TOOL_OFFSET,
    SceneConfig,
    SolverConfig,
    build_model,
)
from sim.tasks import quat_to_mat

PRE_HEIGHT = 0.10
"""Height of the pre-grasp / pre-place pose above the target [m]."""
PICK_DEPTH = 0.015
"""A pick closes this far below the highest point found at (x, y) (the middle of a 3 cm block)."""
MIN_TCP_Z = 0.012
"""Lowest allowed TCP height: finger tips stay 2 mm above the table."""
PLACE_CLEARANCE = 0.006
"""A place releases the held block this far above the highest point under it [m]."""
HEIGHT_WINDOW = 0.01
"""Half width of the square window searched for the highest point at (x, y) [m]."""
GRIPPER_OPEN = 0.0075
"""Finger position for an open hand: a 6 cm gap."""
GRIPPER_RELEASE = 0.015
"""Finger position after a place: a 4.5 cm gap, so fingers don't push neighbouring blocks."""
RELEASE_MARGIN = 0.0075
"""A place opens each finger at least this far from where it grips [m], so a hand closed on
something wider than a cube (two pinched blocks) lets go; for a cube it opens to
:data:`GRIPPER_RELEASE`."""
PLACEMENT_TRIES = 200
"""Uniform candidates per block of an initial placement (:meth:`BatchedEnv.sample_placements`)."""
PLACEMENT_CHUNK = 512
"""Most whole draws (one world's candidates for every block) made and checked at once: bounds the
sampler's memory to ~16 MB."""
PLACEMENT_SPLITS = (0, 8, 40, PLACEMENT_TRIES)
"""A block's candidates are checked in these runs of tries, each only where none before fits."""
TOUCH_DIST = 0.002
"""A contact closer than this (beyond the pads' contact margin) counts as a finger touching an
object [m]."""
MAX_QVEL = 100.0
_GEOMGROUP_SCENE = mjw.vec6(1, 0, 0, 0, 0, 0) if hasattr(mjw, "vec6") else \
    wp.types.vector(6, float)(1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
MAX_PENETRATION = 0.01


@dataclass
class Schedule:
    """Physics steps of each phase of a primitive."""

    approach: int = 130
    descend: int = 70
    grip: int = 40
    lift: int = 70
    retreat: int = 130
    settle: int = 40

    def segments(self) -> tuple[int, ...]:
        """Steps of the six interpolation segments, in order."""
        return (self.approach, self.descend, self.grip, self.lift, self.retreat, self.settle)

    @property
    def total(self) -> int:
        """Physics steps of one primitive."""
        return sum(self.segments())

    @classmethod
    def at_timestep(cls, timestep: float) -> Schedule:
        """The default schedule with each phase's duration kept at a physics step of
        ``timestep`` seconds (e.g. 322 steps of 3 ms instead of 480 of 2 ms: each phase rounded)."""
        return cls(*(max(1, round(n * SceneConfig.timestep / timestep))
                     for n in cls().segments()))


@dataclass
class EnvConfig:
    """Everything that defines a batch of worlds."""

    env: str = "cubes"
    nworld: int = 4
    device: str = "cpu"
    seed: int = 0
    colors: str = "single"
    random_yaw: bool = False
    """Random initial block yaw; the gripper's yaw stays 0, so default is axis-aligned blocks."""
    nconmax: int = 64
    """Contacts per world. Measured peak in Shapes with all 8 blocks stacked and a grasp: see
    benchmarks/RESULTS.md; overflowing worlds are flagged unstable, never used silently."""
    njmax: int = 448
    """Constraint rows per world: a pyramidal contact of condim 4 takes 6 rows (elliptic: 4);
    measured peak 301 in Shapes with the default solver (benchmarks/RESULTS.md)."""
    schedule: Schedule = field(default_factory=Schedule)
    backend: str = "auto"
    """Physics backend (:mod:`sim.physics`): ``warp`` (MJWarp, any device), ``mujoco`` (plain
    MuJoCo on a thread pool, CPU only) or ``auto`` (``mujoco`` on the CPU, ``warp`` on CUDA)."""
    threads: int | None = None
    """Threads of the ``mujoco`` backend (None: every CPU of this process)."""
    solver: SolverConfig = field(default_factory=SolverConfig)
    """MuJoCo solver options (cone, impratio, iterations, noslip)."""
    timestep: float = SceneConfig.timestep
    """Physics step [s]; ``schedule`` counts steps, so scale it with the step to keep each
    phase's duration."""
    graph_steps: int = GRAPH_STEPS
    """Physics steps per captured CUDA graph (MJWarp on CUDA): a primitive replays graphs of
    this many steps and one of the remainder; 0 captures the whole primitive as one graph."""


def default_config() -> EnvConfig:
    """A 4-world Cubes batch on the CPU."""
    return EnvConfig()


def held_objects(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(nworld, nobj) objects in the closed hand, from which objects each finger pad touches.

    The hand is closed on something when both pads touch an object: the same one (a grasp) or
    two different ones (a pinch of two blocks side by side, lifted together). Then every object
    a pad touches is held; otherwise none is (a block resting on one pad is not in the hand).
    This, like a real gripper's grasp detection, reads the fingers, not the blocks' poses.
    """
    gripping = left.any(axis=1) & right.any(axis=1)
    return gripping[:, None] & (left | right)


@dataclass
class StepResult:
    """What one primitive did in each world (numpy arrays of length nworld)."""

    was_place: np.ndarray
    ik_failed: np.ndarray
    """The target was unreachable; the arm stayed home and the action did nothing."""
    held: np.ndarray
    """(nworld, nobj) objects in the closed hand after the primitive (:meth:`BatchedEnv.step`)."""
    unstable: np.ndarray
    """NaN, runaway velocity, deep penetration or contact/constraint overflow in this world."""


@wp.kernel
def _finger_touch(
    nacon: wp.array(dtype=int),
    contact_geom: wp.array(dtype=wp.vec2i),
    contact_dist: wp.array(dtype=float),
    contact_world: wp.array(dtype=int),
    geom_obj: wp.array(dtype=int),
    pad_left: int,
    pad_right: int,
    touch_dist: float,
    touch: wp.array3d(dtype=int),
    min_dist: wp.array(dtype=float),
):
    i = wp.tid()
    if i >= nacon[0]:
        return
    g = contact_geom[i]
    w = contact_world[i]
    dist = contact_dist[i]
    wp.atomic_min(min_dist, w, dist)
    if dist > touch_dist:
        return
    side = -1
    obj = -1
    if g[0] == pad_left or g[1] == pad_left:
        side = 0
    if g[0] == pad_right or g[1] == pad_right:
        side = 1
    if side >= 0:
        obj = wp.max(geom_obj[g[0]], geom_obj[g[1]])
    if obj >= 0:
        touch[w, obj, side] = 1


def _squared_need(need: np.ndarray) -> np.ndarray:
    """The least float64 ``t`` with ``sqrt(t) >= need``, elementwise. A correctly rounded sqrt is
    monotone, so ``sqrt(d2) >= need`` iff ``d2 >= t``: squared distances compare bit for bit as
    ``np.linalg.norm(d) >= need`` does."""
    t = need * need
    while (short := np.sqrt(t) < need).any():
        t = np.where(short, np.nextafter(t, np.inf), t)
    while (long := np.sqrt(np.nextafter(t, 0)) >= need).any():
        t = np.where(long, np.nextafter(t, 0), t)
    return t


def _free(cx: np.ndarray, cy: np.ndarray, px: np.ndarray, py: np.ndarray, need2: np.ndarray,
          ) -> np.ndarray:
    """Which candidates (cx, cy), each (m, t), lie at least ``sqrt(need2)`` (k,) from every placed
    centre (px, py), each (m, k), of their world: (m, t) bool, one placed block at a time."""
    free = np.ones(cx.shape, bool)
    dx, dy, far = np.empty_like(cx), np.empty_like(cy), np.empty(cx.shape, bool)
    for p in range(px.shape[1]):
        np.subtract(cx, px[:, p, None], out=dx)
        np.multiply(dx, dx, out=dx)
        np.subtract(cy, py[:, p, None], out=dy)
        np.multiply(dy, dy, out=dy)
        np.add(dx, dy, out=dx)  # dx*dx + dy*dy, as np.linalg.norm squares and sums
        np.greater_equal(dx, need2[p], out=far)
        free &= far
    return free


def _first_free(u: np.ndarray, rows: np.ndarray, low: np.ndarray, span: np.ndarray,
                px: np.ndarray, py: np.ndarray, need2: np.ndarray) -> tuple[np.ndarray, ...]:
    """Each world ``rows`` of ``u`` (nw, tries, 2)'s first candidate ``low + span * u``
    (``Generator.uniform``'s arithmetic) at least ``sqrt(need2)`` (k,) from every one of its placed
    centres (px, py), each (len(rows), k): its try (-1 where none fits) and its x and y.
    Candidates are scaled and checked one run of tries of :data:`PLACEMENT_SPLITS` at a time,
    each run only for the worlds where none of the runs before has a fit."""
    first, x, y = np.full(len(rows), -1), np.zeros(len(rows)), np.zeros(len(rows))
    todo = np.arange(len(rows))  # worlds where no candidate checked so far fits
    for a, b in zip(PLACEMENT_SPLITS[:-1], PLACEMENT_SPLITS[1:], strict=True):
        cx = u[rows[todo], a:b, 0] * span[0] + low[0]
        cy = u[rows[todo], a:b, 1] * span[1] + low[1]
        free = _free(cx, cy, px[todo], py[todo], need2)
        hit = free.argmax(axis=1)
        fits = free[np.arange(todo.size), hit]
        first[todo[fits]] = a + hit[fits]
        x[todo[fits]], y[todo[fits]] = cx[fits, hit[fits]], cy[fits, hit[fits]]
        todo = todo[~fits]
        if not todo.size:
            break
    return first, x, y


def _place(draws: np.ndarray, seps: np.ndarray, half: np.ndarray,
           ) -> tuple[np.ndarray, np.ndarray]:
    """One whole placement per world from ``draws`` (nw, nobj, tries, 2) uniform in [0, 1), with
    each block's minimum separation ``seps`` (nobj,) and edge distance ``half`` (nobj, 2): the
    block centres (nw, nobj, 2) and whether every block found a free candidate (nw,)."""
    order = np.argsort(-seps, kind="stable")
    need2 = _squared_need(np.maximum.outer(seps[order], seps[order]))
    px, py = np.zeros((2, len(draws), len(seps)))  # the centres in placing order
    alive = np.arange(len(draws))  # worlds whose blocks all fitted so far
    for j, i in enumerate(order):
        low = WORKSPACE_LO + half[i]
        first, x, y = _first_free(draws[:, j], alive, low, WORKSPACE_HI - half[i] - low,
                                  px[alive, :j], py[alive, :j], need2[j, :j])
        fits = first >= 0
        alive = alive[fits]
        px[alive, j], py[alive, j] = x[fits], y[fits]
    ok = np.zeros(len(draws), bool)
    ok[alive] = True
    xy = np.zeros((len(draws), len(seps), 2))
    xy[:, order, 0], xy[:, order, 1] = px, py
    return xy, ok


def _serve(queue: np.ndarray, placed: np.ndarray, ok: np.ndarray, xy: np.ndarray,
           ) -> tuple[np.ndarray, int]:
    """Hand out whole draws ``placed`` (n, nobj, 2), ``ok`` (n,) in turn to the worlds waiting in
    ``queue`` as the pass-by-pass sampler did: each to the head of the queue, which leaves with
    it (into ``xy``) if it fits and goes to the back if not. Returns the worlds still waiting and
    how many draws were used (all of them unless the queue empties)."""
    used = 0
    while queue.size and used < len(ok):
        k = min(queue.size, len(ok) - used)
        fits = ok[used:used + k]
        xy[queue[:k][fits]] = placed[used:used + k][fits]
        queue = np.concatenate([queue[k:], queue[:k][~fits]])
        used += k
    return queue, used


def _rewind(rng: np.random.Generator, state: dict, scratch: np.ndarray) -> None:
    """Put ``rng`` back at its bit generator's ``state`` and then past as many float64 draws as
    ``scratch`` holds (which it may overwrite), as if it had drawn only those."""
    bits = rng.bit_generator
    bits.state = state
    if isinstance(bits, np.random.PCG64 | np.random.PCG64DXSM):  # one 64-bit step per float64
        bits.advance(scratch.size)  # (which drops the buffered 32-bit half: put it back)
        bits.state = {**bits.state, "has_uint32": state["has_uint32"],
                      "uinteger": state["uinteger"]}
    else:
        rng.random(out=scratch)


class BatchedEnv:
    """``nworld`` UR5 block worlds on one device, driven by ``step(xy)`` pick/place primitives."""

    def __init__(self, config: EnvConfig) -> None:
        if config.nworld < 1:
            raise ValueError(f"nworld must be >= 1, got {config.nworld}")
        if config.graph_steps < 0:
            raise ValueError(f"graph_steps must be >= 0, got {config.graph_steps}")
        self.config = config
        self.device = wp.get_device(config.device)
        self.torch_device = torch.device("cuda", self.device.ordinal) if self.device.is_cuda \
            else torch.device("cpu")
        self.scene_config = SceneConfig(env=config.env, colors=config.colors,
                                        timestep=config.timestep, solver=config.solver)
        self.mj_model, self.index = build_model(self.scene_config)
        self.kinds = self.index.kinds
        self.nobj = len(self.kinds)
        self.sizes = block_sizes(self.kinds)
        self.rng = np.random.default_rng(config.seed)
        self._placement_tally = np.zeros(2, int)
        """Whole draws :meth:`sample_placements` made so far, and how many fitted every block: it
        sizes the next batch of draws."""
        nworld = config.nworld
        self.backend = resolve_backend(config.backend, config.device)
        """The physics backend in use: ``warp`` or ``mujoco``."""
        self.physics = make_physics(
            self.backend, self.mj_model, nworld, self.device, config.schedule.segments(),
            [kv / kp for kv, kp in zip(ARM_KV, ARM_KP, strict=True)] + [0.0],
            config.nconmax, config.njmax, threads=config.threads, graph_steps=config.graph_steps)
        self.model, self.data = self.physics.model, self.physics.data
        with wp.ScopedDevice(self.device):
            geom_obj = np.full(self.mj_model.ngeom, -1, dtype=np.int32)
            geom_obj[self.index.obj_geom] = np.arange(self.nobj)
            self._geom_obj = wp.array(geom_obj, dtype=int)
            self._touch = wp.zeros((nworld, self.nobj, 2), dtype=int)
            self._min_dist = wp.zeros(nworld, dtype=float)
            self._ray_pnt = wp.zeros((nworld, 9), dtype=wp.vec3)
            self._ray_vec = wp.array(
                np.tile(np.array([0.0, 0.0, -1.0], np.float32), (nworld, 9, 1)), dtype=wp.vec3
            )
            self._ray_exclude = wp.full(9, -1, dtype=int)
            self._ray_dist = wp.zeros((nworld, 9), dtype=float)
            self._ray_geom = wp.zeros((nworld, 9), dtype=int)
            self._ray_normal = wp.zeros((nworld, 9), dtype=wp.vec3)
        self._record: list[torch.Tensor] | None = None
        """qpos and ctrl of every physics step while recording (see :meth:`start_recording`)."""
        self.recorded_ctrl = np.zeros((0, config.nworld, self.mj_model.nu))
        """ctrl of every physics step of the last recording, (steps, nworld, nu)."""
        self.qpos = wp.to_torch(self.data.qpos)
        self.qvel = wp.to_torch(self.data.qvel)
        self.ctrl = wp.to_torch(self.data.ctrl)
        self.xpos = wp.to_torch(self.data.xpos)
        self.xquat = wp.to_torch(self.data.xquat)
        self.home = torch.tensor(HOME_QPOS, dtype=torch.float64, device=self.torch_device)
        self.held = np.zeros((nworld, self.nobj), dtype=bool)
        self.episode_steps = np.zeros(nworld, dtype=np.int64)
        """Primitives executed by each world since its last reset."""
        self.unstable_count = 0
        self.unstable_reasons = dict.fromkeys(
            ("nan", "velocity", "penetration", "overflow", "below_table"), 0)
        """How often each instability criterion fired (a world can trip several at once)."""
        self.physics_steps = 0
        self.reset()

    # ------------------------------------------------------------------ state
    @property
    def nworld(self) -> int:
        """Number of worlds in the batch."""
        return self.config.nworld

    def object_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Block bounding-box centres (nworld, nobj, 3) and quaternions wxyz (nworld, nobj, 4)."""
        body = torch.as_tensor(self.index.obj_body, device=self.torch_device, dtype=torch.long)
        return (self.xpos[:, body].double().cpu().numpy(),
                self.xquat[:, body].double().cpu().numpy())

    def tcp_position(self) -> np.ndarray:
        """Tool centre point of every world, (nworld, 3)."""
        return wp.to_torch(self.data.site_xpos)[:, self.index.tcp_site].double().cpu().numpy()

    def sample_placements(self, nworld: int) -> np.ndarray:
        """Random valid initial block poses as free-joint qpos, shape (nworld, nobj, 7).

        Blocks lie flat with their footprints inside the workspace shrunk by 2 cm and the
        documented minimum centre separations. Each block in turn (widest separation first)
        takes the first of :data:`PLACEMENT_TRIES` uniform candidates that keeps its distance
        from the blocks already placed; a world where some block finds none is drawn again
        whole (Shapes, with 8 blocks, needs ~50 whole draws per world). The result is that of
        drawing pass by pass: every waiting world in turn gets the next contiguous run of the
        random stream, (nobj, tries, 2) uniforms, and the worlds where a block finds no room wait
        for the next pass, so a batch where no world is drawn again (Cubes) gets the placements
        of a world-by-world loop. Whole draws are made and checked up to
        :data:`PLACEMENT_CHUNK` at a time, ahead of the pass they fall in (as many as the worlds
        waiting are expected to need, from the fit rate so far); the stream is then wound back
        to just past the draws used, so the speculation changes nothing.
        """
        xy = np.empty((nworld, self.nobj, 2))
        seps = np.array([BLOCK_SPECS[k].min_separation for k in self.kinds])
        half = self._placement_half_extents()
        queue = np.arange(nworld)  # the worlds waiting for a whole draw, in the order they get one
        buffer = np.empty((PLACEMENT_CHUNK, self.nobj, PLACEMENT_TRIES, 2))
        while queue.size:
            drawn, placed = self._placement_tally
            n = min(PLACEMENT_CHUNK, int(np.ceil(queue.size * (drawn + 1) / (placed + 1))))
            state = self.rng.bit_generator.state
            draws = self.rng.random(out=buffer[:n])
            block_xy, ok = _place(draws, seps, half)
            self._placement_tally += n, ok.sum()
            queue, used = _serve(queue, block_xy, ok, xy)
            if used < n:
                _rewind(self.rng, state, draws[:used])
        yaw = self.rng.uniform(0, 2 * np.pi, (nworld, self.nobj)) if self.config.random_yaw \
            else np.zeros((nworld, self.nobj))
        out = np.zeros((nworld, self.nobj, 7))
        out[..., :2] = xy
        out[..., 2] = self.sizes[:, 2] / 2
        out[..., 3] = np.cos(yaw / 2)
        out[..., 6] = np.sin(yaw / 2)
        return out

    def _placement_half_extents(self) -> np.ndarray:
        """(nobj, 2) how far each block's centre keeps from the workspace's edges: its footprint's
        half-extents (half its diagonal in both axes with a random yaw) plus a 2 cm margin."""
        half = 0.5 * self.sizes[:, :2]
        if self.config.random_yaw:
            half = np.repeat(np.linalg.norm(half, axis=1, keepdims=True), 2, axis=1)
        return half + 0.02

    def reset(self, mask: np.ndarray | None = None, block_qpos: np.ndarray | None = None) -> None:
        """Reset the worlds in ``mask`` (all if None) to home with new random block placements.

        Worlds outside the mask are left bit-identical. ``block_qpos`` (nreset, nobj, 7) sets the
        block poses explicitly instead of sampling them.
        """
        with wp.ScopedDevice(self.device):
            self._reset(mask, block_qpos)

    def _reset(self, mask: np.ndarray | None, block_qpos: np.ndarray | None) -> None:
        mask = np.ones(self.nworld, bool) if mask is None else np.asarray(mask, bool)
        if mask.shape != (self.nworld,):
            raise ValueError(f"reset mask must have shape ({self.nworld},), got {mask.shape}")
        nreset = int(mask.sum())
        if nreset == 0:
            return
        if block_qpos is None:
            block_qpos = self.sample_placements(nreset)
        elif block_qpos.shape != (nreset, self.nobj, 7):
            raise ValueError(f"block_qpos must have shape ({nreset}, {self.nobj}, 7)")
        self.physics.reset(mask)
        rows = torch.as_tensor(np.flatnonzero(mask), device=self.torch_device)
        qpos = self.qpos[rows].clone()
        qpos[:, torch.as_tensor(self.index.arm_qpos)] = self.home.float()
        adr = self.index.obj_qpos[:, None] + np.arange(7)[None]
        qpos[:, torch.as_tensor(adr.reshape(-1))] = torch.as_tensor(
            block_qpos.reshape(nreset, -1), dtype=qpos.dtype, device=self.torch_device)
        self.qpos[rows] = qpos
        ctrl = self.ctrl[rows].clone()
        ctrl[:, :6] = self.home.float()
        ctrl[:, 6] = 0.0
        self.ctrl[rows] = ctrl
        self.held[mask] = False
        self.episode_steps[mask] = 0
        self.physics.forward(mask)

    # ------------------------------------------------------------- primitives
    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Highest point of the table or any block in a 2 × 2 cm window around each (x, y)."""
        with wp.ScopedDevice(self.device):
            return self._height_at(xy)

    def _height_at(self, xy: np.ndarray) -> np.ndarray:
        offs = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1]), -1).reshape(9, 2) * HEIGHT_WINDOW
        pnt = np.zeros((self.nworld, 9, 3), np.float32)
        pnt[:, :, :2] = xy[:, None, :] + offs[None]
        pnt[:, :, 2] = 1.0
        self._ray_pnt.assign(pnt)
        mjw.rays(self.model, self.data, self._ray_pnt, self._ray_vec, _GEOMGROUP_SCENE, True,
                 self._ray_exclude, self._ray_dist, self._ray_geom, self._ray_normal)
        d = self._ray_dist.numpy()
        height = np.where(d >= 0, 1.0 - d, 0.0)
        return height.max(axis=1)

    def _held_bottom_offset(self, held: np.ndarray) -> np.ndarray:
        """TCP height above the lowest point of the held blocks, per world (0 when empty)."""
        w, o = np.nonzero(held)
        if len(w) == 0:
            return np.zeros(self.nworld)
        pos, quat = self.object_poses()
        corners = np.stack(np.meshgrid([-1, 1], [-1, 1], [-1, 1]), -1).reshape(8, 3)
        local = corners[None] * self.sizes[o][:, None, :] / 2
        rot = quat_to_mat(quat[w, o])
        bottom = pos[w, o, 2] + np.einsum("nij,nkj->nki", rot, local)[..., 2].min(axis=1)
        lowest = np.full(self.nworld, np.inf)
        np.minimum.at(lowest, w, bottom)
        return np.where(np.isfinite(lowest), self.tcp_position()[:, 2] - lowest, 0.0)

    def step(self, xy: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """Execute one pick or place primitive in every world.

        ``xy`` (nworld, 2) workspace coordinates; worlds where ``active`` is False (or whose
        target is unreachable) keep the arm at home for the duration of the primitive.
        """
        with wp.ScopedDevice(self.device):
            return self._step(xy, active)

    def _step(self, xy: np.ndarray, active: np.ndarray | None) -> StepResult:
        xy = np.asarray(xy, dtype=np.float64)
        if xy.shape != (self.nworld, 2):
            raise ValueError(f"xy must have shape ({self.nworld}, 2), got {xy.shape}")
        active = np.ones(self.nworld, bool) if active is None else np.asarray(active, bool)
        if not np.isfinite(xy[active]).all():
            raise ValueError("xy contains NaN or inf")
        # An inactive world does nothing; its xy may come from a state that went unstable.
        xy = np.where(np.isfinite(xy), xy, np.asarray(WORKSPACE_CENTER[:2]))
        was_place = self.held.any(axis=1)

        surface = self._height_at(xy)
        grasp_z = np.maximum(surface - PICK_DEPTH, MIN_TCP_Z)
        place_z = surface + self._held_bottom_offset(self.held) + PLACE_CLEARANCE
        target_z = np.where(was_place, place_z, grasp_z)
        tcp = np.concatenate([
            np.c_[xy, target_z + PRE_HEIGHT], np.c_[xy, target_z]], axis=0)
        q_all, ok_all = ik.ik_top_down(
            torch.as_tensor(tcp, device=self.torch_device), 0.0, self.home, TOOL_OFFSET)
        q_pre, q_tgt = q_all[: self.nworld], q_all[self.nworld:]
        ok = (ok_all[: self.nworld] & ok_all[self.nworld:]).cpu().numpy() & active
        ik_failed = active & ~ok
        okt = torch.as_tensor(ok, device=self.torch_device)[:, None]
        q_pre = torch.where(okt, q_pre, self.home)
        q_tgt = torch.where(okt, q_tgt, self.home)

        grip_now = self.ctrl[:, 6].double()
        place_t = torch.as_tensor(was_place, device=self.torch_device)
        okv = okt[:, 0]
        g_start = torch.where(place_t, grip_now, torch.full_like(grip_now, GRIPPER_OPEN))
        fingers = self.qpos[:, torch.as_tensor(self.index.finger_qpos)].double().mean(1)
        release = (fingers - RELEASE_MARGIN).clamp(0.0, GRIPPER_RELEASE)
        g_end = torch.where(place_t, release, torch.full_like(grip_now, FINGER_STROKE))
        g_start = torch.where(okv, g_start, grip_now)
        g_end = torch.where(okv, g_end, grip_now)
        home = self.home.expand(self.nworld, 6)
        arm = torch.stack([home, q_pre, q_tgt, q_tgt, q_pre, home, home], dim=1)
        grip = torch.stack([grip_now, g_start, g_start, g_end, g_end, g_end, g_end], dim=1)
        keys = torch.cat([arm, grip[..., None]], dim=-1)
        rec = self.physics.run(keys, record=self._record is not None)
        if rec is not None:
            self._record.append(rec)
        self.held, unstable = self._inspect()
        self.episode_steps += active
        self.physics_steps += self.config.schedule.total
        if unstable.any():
            self.unstable_count += int(unstable.sum())
        return StepResult(was_place=was_place, ik_failed=ik_failed, held=self.held.copy(),
                          unstable=unstable)

    def _inspect(self) -> tuple[np.ndarray, np.ndarray]:
        self._touch.zero_()
        self._min_dist.fill_(1.0)
        wp.launch(_finger_touch, dim=self.data.naconmax,
                  inputs=[self.data.nacon, self.data.contact.geom, self.data.contact.dist,
                          self.data.contact.worldid, self._geom_obj,
                          self.index.pad_geoms[0], self.index.pad_geoms[1],
                          TOUCH_DIST + self.config.solver.pad_margin],
                  outputs=[self._touch, self._min_dist], device=self.device)
        left, right = self._touch.numpy().transpose(2, 0, 1) == 1
        held = held_objects(left, right)
        qpos = self.qpos.cpu().numpy()
        qvel = self.qvel.cpu().numpy()
        overflow = self.data.overflow.numpy() & OVERFLOW_UNSTABLE
        self.data.overflow.zero_()
        pos, _ = self.object_poses()
        reasons = {
            "nan": ~np.isfinite(qpos).all(axis=1) | ~np.isfinite(qvel).all(axis=1),
            "velocity": (np.abs(np.nan_to_num(qvel)) > MAX_QVEL).any(axis=1),
            "penetration": self._min_dist.numpy() < -MAX_PENETRATION,
            "overflow": overflow != 0,
            "below_table": (np.nan_to_num(pos[..., 2]) < -0.05).any(axis=1),
        }
        unstable = np.zeros(self.nworld, bool)
        for name, flag in reasons.items():
            self.unstable_reasons[name] += int(flag.sum())
            unstable |= flag
        return held, unstable

    def peak_usage(self) -> dict[str, int]:
        """Peak constraint rows in any world and peak contacts of the whole batch, over all
        physics steps so far, next to the configured limits (how nconmax/njmax were chosen)."""
        peak = self.physics.peak.numpy()
        return dict(nefc=int(peak[:, 0].max()), njmax=self.config.njmax,
                    nacon=int(peak[:, 1].max()), naconmax=self.config.nconmax * self.nworld)

    # -------------------------------------------------------------- recording
    def start_recording(self) -> None:
        """Record qpos of every world at every physics step until :meth:`stop_recording`.

        On MJWarp, recording runs the primitive step by step (no CUDA graph) to copy each step's
        state.
        """
        self._record = []

    def stop_recording(self) -> np.ndarray:
        """Recorded qpos, shape (steps, nworld, nq) float64; the ctrl goes to ``recorded_ctrl``."""
        buf, self._record = self._record or [], None
        nq = self.mj_model.nq
        rec = torch.cat(buf).double().cpu().numpy() if buf else \
            np.zeros((0, self.nworld, nq + self.mj_model.nu))
        self.recorded_ctrl = rec[..., nq:]
        return rec[..., :nq]

    def world_qpos(self) -> np.ndarray:
        """Current qpos of all worlds, (nworld, nq)."""
        return self.qpos.double().cpu().numpy()

    def block_qpos(self) -> np.ndarray:
        """Free-joint qpos of every block, (nworld, nobj, 7): what ``reset(block_qpos=...)``
        takes to start from this state."""
        cols = (self.index.obj_qpos[:, None] + np.arange(7)[None]).reshape(-1)
        return self.world_qpos()[:, cols].reshape(self.nworld, -1, 7)

    def export_model_xml(self) -> str:
        """The compiled scene as MJCF, loadable by any MuJoCo to replay recorded qpos."""
        from sim.scene import build_spec

        spec = build_spec(self.scene_config)
        spec.compile()
        return spec.to_xml()


__all__ = ["BatchedEnv", "EnvConfig", "Schedule", "StepResult", "default_config"]
