"""Physics backends of :class:`sim.env.BatchedEnv`: what steps the worlds through a primitive.

A backend holds ``nworld`` copies of one compiled scene and runs a primitive's physics steps.
Everything above physics (schedules, IK, targets, finger touch, inspection, resets, rendering,
recording) lives in the env and reads the batch's state from one MJWarp ``Data`` (``data``,
zero-copy torch views of its arrays), whichever backend steps it:

* :class:`WarpPhysics` (``backend="warp"``) is MJWarp itself: ``data`` *is* the simulation, on
  ``cpu`` or ``cuda:N``; on CUDA a primitive replays captured graphs of ``GRAPH_STEPS`` steps.
* :class:`MujocoPhysics` (``backend="mujoco"``, CPU only) steps one plain MuJoCo ``MjData`` per
  world with ``mujoco.mj_step`` on a thread pool (MuJoCo releases the GIL while it steps), each
  thread running whole primitives of single worlds, and after every primitive or reset copies
  the state, the poses the renderer and ray casts read, and the contact list into ``data``.
  Warp's CPU device runs its kernels one launch after another, one thread each, so this is
  several times faster per core for this scene. ``MjData`` stays the authoritative float64
  state; ``data`` holds its float32 copy.

``"auto"`` (the default of :class:`sim.env.EnvConfig`) is ``mujoco`` on the CPU and ``warp`` on
CUDA. Both use the same ``MjModel`` with the same solver options, and the same control law:
:func:`primitive_ctrl` (a Warp function) gives the actuator targets of every physics step from
the primitive's keyframes. The Warp backend evaluates it step by step on its device; the
MuJoCo backend evaluates it for the whole primitive at once on Warp's CPU device, since the
targets are open loop, and feeds one row per step.

Results are deterministic and do not depend on the thread count: each world is stepped by one
thread, alone.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import mujoco
import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp

BACKENDS = ("auto", "warp", "mujoco")
"""Accepted values of ``EnvConfig.backend``."""

OVERFLOW_UNSTABLE = int(
    mjw.OverflowType.NEFC | mjw.OverflowType.NJMAX_NNZ | mjw.OverflowType.BROADPHASE
    | mjw.OverflowType.NARROWPHASE | mjw.OverflowType.CCD | mjw.OverflowType.NVMAX
    | mjw.OverflowType.EPA_HORIZON
)
"""Buffer overflows that drop contacts or constraints; solver iteration limits are not."""

MIRRORED = ("qpos", "qvel", "ctrl", "xpos", "xquat", "site_xpos", "geom_xpos", "geom_xmat",
            "cam_xpos", "cam_xmat", "light_xpos", "light_xdir")
"""``MjData`` fields the MuJoCo backend copies into the shared MJWarp ``data``: the state, the
poses the env reads, and what the renderer and ray casts read."""


def resolve_backend(backend: str, device: str) -> str:
    """The backend that ``backend`` means on ``device``: ``auto`` is ``mujoco`` on the CPU and
    ``warp`` on CUDA. Raises ValueError for an unknown name or ``mujoco`` on CUDA."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    cuda = str(device).startswith("cuda")
    if backend == "auto":
        return "warp" if cuda else "mujoco"
    if backend == "mujoco" and cuda:
        raise ValueError(f"the mujoco backend runs on the CPU, not on {device!r}; "
                         "use backend 'warp' (or 'auto') on CUDA")
    return backend


# ------------------------------------------------------------------------------ control law
@wp.func
def primitive_ctrl(keys: wp.array3d(dtype=float), seg_end: wp.array(dtype=int),
                   ff_gain: wp.array(dtype=float), dt: float, w: int, j: int, t: int) -> float:
    """Actuator ``j``'s target of world ``w`` at physics step ``t`` of a primitive.

    ``keys`` (nworld, nseg + 1, nu) are the keyframes, ``seg_end`` the cumulative step counts
    of the segments. Within a segment the target moves from one keyframe to the next along a
    smoothstep; ``ff_gain[j] * d(target)/dt`` (``kv / kp`` of the position actuator) feeds the
    reference velocity forward through the position target.
    """
    nseg = seg_end.shape[0]
    k = int(0)
    start = int(0)
    for i in range(nseg - 1):
        if t >= seg_end[i]:
            k = i + 1
            start = seg_end[i]
    length = float(wp.max(seg_end[k] - start, 1))
    s = wp.clamp(float(t + 1 - start) / length, 0.0, 1.0)
    u = s * s * (3.0 - 2.0 * s)
    du_dt = 6.0 * s * (1.0 - s) / (length * dt)
    delta = keys[w, k + 1, j] - keys[w, k, j]
    return keys[w, k, j] + u * delta + ff_gain[j] * du_dt * delta


@wp.kernel
def _set_ctrl(keys: wp.array3d(dtype=float), seg_end: wp.array(dtype=int),
              t_arr: wp.array(dtype=int), ff_gain: wp.array(dtype=float), dt: float,
              ctrl: wp.array2d(dtype=float)):
    w, j = wp.tid()
    ctrl[w, j] = primitive_ctrl(keys, seg_end, ff_gain, dt, w, j, t_arr[0])


@wp.kernel
def _ctrl_trajectory(keys: wp.array3d(dtype=float), seg_end: wp.array(dtype=int),
                     ff_gain: wp.array(dtype=float), dt: float,
                     ctrl: wp.array3d(dtype=float)):
    t, w, j = wp.tid()
    ctrl[t, w, j] = primitive_ctrl(keys, seg_end, ff_gain, dt, w, j, t)


@wp.kernel
def _tick(t_arr: wp.array(dtype=int)):
    t_arr[0] = t_arr[0] + 1


@wp.kernel
def _track_peak(nefc: wp.array(dtype=int), nacon: wp.array(dtype=int),
                peak: wp.array2d(dtype=int)):
    w = wp.tid()
    wp.atomic_max(peak, w, 0, nefc[w])
    wp.atomic_max(peak, w, 1, nacon[0])


GRAPH_STEPS = 40
"""Physics steps per captured CUDA graph. A primitive replays graphs of this many steps (and
one of the remainder) rather than one graph of all its steps: capturing costs time per launch
captured (one ``mjw.step`` of the Cubes scene is ~114 launches; a whole 480-step primitive took
20 s to capture and run at 10,240 worlds on an H100), a replay costs the same either way."""


def graph_chunks(steps: int, size: int = GRAPH_STEPS) -> list[int]:
    """Step counts of the graphs one primitive of ``steps`` replays, in order (``size`` 0: one
    graph of all the steps)."""
    if steps == 0:
        return []
    whole, rest = divmod(steps, size or steps)
    return [size or steps] * whole + ([rest] if rest else [])


# ---------------------------------------------------------------------------------- backends
class Physics:
    """What both backends share: the MJWarp ``model``/``data`` of the batch on ``device``, the
    primitive's keyframes and schedule, and the usage peaks.

    ``reset(mask)`` puts the masked worlds into the model's default state (the env then writes
    their qpos and ctrl into ``data``), ``forward(mask)`` makes ``data`` consistent with the
    qpos and ctrl written there, ``run(keys, record)`` executes one primitive in every world.
    """

    name = ""

    def __init__(self, mj_model: mujoco.MjModel, nworld: int, device: wp.context.Device,
                 segments: Sequence[int], ff_gain: Sequence[float], nconmax: int,
                 njmax: int) -> None:
        self.mj_model, self.nworld, self.device = mj_model, nworld, device
        self.steps = int(sum(segments))
        with wp.ScopedDevice(device):
            self.model = mjw.put_model(mj_model)
            self.model.opt.warn_overflow = OVERFLOW_UNSTABLE
            self.data = mjw.make_data(mj_model, nworld=nworld, nconmax=nconmax, njmax=njmax,
                                      naconmax=nconmax * nworld)
            self._keys = wp.zeros((nworld, len(segments) + 1, mj_model.nu), dtype=float)
            self._seg_end = wp.array(np.cumsum(segments), dtype=int)
            self._ff_gain = wp.array(list(ff_gain), dtype=float)
            self.peak = wp.zeros((nworld, 2), dtype=int)
            """Per world: peak constraint rows; peak contacts of the whole batch (every row)."""

    def reset(self, mask: np.ndarray) -> None:
        raise NotImplementedError

    def forward(self, mask: np.ndarray) -> None:
        raise NotImplementedError

    def run(self, keys: torch.Tensor, record: bool) -> torch.Tensor | None:
        """One primitive through the keyframes ``keys`` (nworld, nseg + 1, nu); with ``record``
        returns qpos and ctrl of every physics step, (steps, nworld, nq + nu)."""
        raise NotImplementedError


class WarpPhysics(Physics):
    """MJWarp on ``device``: ``data`` is the simulation (see the module doc)."""

    name = "warp"

    def __init__(self, *args, graph_steps: int = GRAPH_STEPS, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._chunks = graph_chunks(self.steps, graph_steps)
        self._t = wp.zeros(1, dtype=int, device=self.device)
        self._graphs: dict[int, wp.Graph] = {}
        """Captured graphs by step count (CUDA only)."""
        self._record: list[torch.Tensor] | None = None

    def reset(self, mask: np.ndarray) -> None:
        mjw.reset_data(self.model, self.data, reset=wp.array(mask, dtype=bool,
                                                             device=self.device))

    def forward(self, mask: np.ndarray) -> None:
        mjw.forward(self.model, self.data)

    def run(self, keys: torch.Tensor, record: bool) -> torch.Tensor | None:
        wp.copy(self._keys, wp.from_torch(keys.float().contiguous()))
        self._record = [] if record else None
        graphs = self.device.is_cuda and not record
        if graphs:
            for n in set(self._chunks) - self._graphs.keys():  # first use: capture, not run
                with wp.ScopedCapture(device=self.device) as capture:
                    self._loop(n)
                self._graphs[n] = capture.graph
        self._t.zero_()
        for n in self._chunks:
            if graphs:
                wp.capture_launch(self._graphs[n])
            else:
                self._loop(n)
        wp.synchronize_device(self.device)
        mjw.forward(self.model, self.data)
        rec, self._record = self._record, None
        return torch.stack(rec) if record else None

    def _loop(self, steps: int) -> None:
        """``steps`` physics steps from the step counter ``_t`` on."""
        qpos, ctrl = wp.to_torch(self.data.qpos), wp.to_torch(self.data.ctrl)
        for _ in range(steps):
            wp.launch(_set_ctrl, dim=(self.nworld, self.mj_model.nu),
                      inputs=[self._keys, self._seg_end, self._t, self._ff_gain,
                              self.mj_model.opt.timestep], outputs=[self.data.ctrl])
            mjw.step(self.model, self.data)
            wp.launch(_track_peak, dim=self.nworld, inputs=[self.data.nefc, self.data.nacon],
                      outputs=[self.peak])
            if self._record is not None:
                self._record.append(torch.cat([qpos, ctrl], dim=1))
            wp.launch(_tick, dim=1, inputs=[self._t])


def default_threads() -> int:
    """CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else \
        os.cpu_count() or 1


class MujocoPhysics(Physics):
    """One plain MuJoCo ``MjData`` per world, stepped on ``threads`` threads (module doc).

    MuJoCo C resets a world by itself when its accelerations turn bad; MJWarp does not, so this
    backend's copy of the model turns that off (``mjDSBL_AUTORESET``, no solver setting) and a
    diverging world reaches the env's NaN check as on MJWarp. A full contact or constraint
    arena, or more final contacts than ``data`` holds, sets the world's overflow flag.
    """

    name = "mujoco"

    def __init__(self, *args, threads: int | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if self.device.is_cuda:
            raise ValueError("the mujoco backend runs on the CPU")
        self._mj = copy.copy(self.mj_model)
        self._mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
        self.worlds = [mujoco.MjData(self._mj) for _ in range(self.nworld)]
        self.threads = max(1, min(threads or default_threads(), self.nworld))
        self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="fwm-physics") \
            if self.threads > 1 else None
        self._view = {f: getattr(self.data, f).numpy() for f in MIRRORED}
        self._contact = {f: getattr(self.data.contact, f).numpy()
                         for f in ("geom", "dist", "worldid")}
        self._nconmax = self._contact["dist"].shape[0] // self.nworld
        self._ctrl = wp.zeros((self.steps, self.nworld, self.mj_model.nu), dtype=float,
                              device=self.device)
        self._ncon = np.zeros((self.steps, self.nworld), np.int64)
        self._rec: np.ndarray | None = None
        self.peak_np = self.peak.numpy()

    def _map(self, fn, worlds: Sequence[int]) -> None:
        if self._pool is None:
            for w in worlds:
                fn(w)
        else:
            list(self._pool.map(fn, worlds))

    def reset(self, mask: np.ndarray) -> None:
        def one(w: int) -> None:
            mujoco.mj_resetData(self._mj, self.worlds[w])
            self._mirror(w)

        self._map(one, np.flatnonzero(mask))

    def forward(self, mask: np.ndarray) -> None:
        view = self._view

        def one(w: int) -> None:
            d = self.worlds[w]
            d.qpos[:], d.qvel[:], d.ctrl[:] = view["qpos"][w], view["qvel"][w], view["ctrl"][w]
            mujoco.mj_forward(self._mj, d)
            self._mirror(w)

        self._map(one, np.flatnonzero(mask))
        self._pack_contacts()

    def run(self, keys: torch.Tensor, record: bool) -> torch.Tensor | None:
        wp.copy(self._keys, wp.from_torch(keys.float().cpu().contiguous()))
        wp.launch(_ctrl_trajectory, dim=(self.steps, self.nworld, self.mj_model.nu),
                  inputs=[self._keys, self._seg_end, self._ff_gain, self.mj_model.opt.timestep],
                  outputs=[self._ctrl], device=self.device)
        ctrl = self._ctrl.numpy().astype(np.float64)
        nq = self.mj_model.nq
        self._rec = np.zeros((self.steps, self.nworld, nq), np.float64) if record else None

        def one(w: int) -> None:
            self._primitive(w, ctrl[:, w])

        self._map(one, range(self.nworld))
        self._pack_contacts()
        self.peak_np[:, 1] = np.maximum(self.peak_np[:, 1], self._ncon.sum(axis=1).max())
        if not record:
            return None
        return torch.from_numpy(np.concatenate([self._rec, ctrl], axis=2))

    def _primitive(self, w: int, ctrl: np.ndarray) -> None:
        """All physics steps of world ``w`` with the targets ``ctrl`` (steps, nu)."""
        m, d, rec, ncon = self._mj, self.worlds[w], self._rec, self._ncon
        nefc = 0
        for t in range(self.steps):
            d.ctrl[:] = ctrl[t]
            mujoco.mj_step(m, d)
            nefc = max(nefc, d.nefc)
            ncon[t, w] = d.ncon
            if rec is not None:
                rec[t, w] = d.qpos
        mujoco.mj_forward(m, d)
        self.peak_np[w, 0] = max(self.peak_np[w, 0], nefc)
        self._mirror(w)

    def _mirror(self, w: int) -> None:
        """Copy world ``w``'s state and poses into ``data``; note arena overflows."""
        d, view = self.worlds[w], self._view
        for f in MIRRORED:
            view[f][w] = getattr(d, f).reshape(view[f][w].shape)
        full = d.warning[mujoco.mjtWarning.mjWARN_CONTACTFULL].number \
            + d.warning[mujoco.mjtWarning.mjWARN_CNSTRFULL].number
        if full:
            self.data.overflow.numpy()[w] |= int(mjw.OverflowType.NARROWPHASE)
            for k in (mujoco.mjtWarning.mjWARN_CONTACTFULL, mujoco.mjtWarning.mjWARN_CNSTRFULL):
                d.warning[k].number = 0

    def _pack_contacts(self) -> None:
        """The current contacts of all worlds, world after world, into ``data.contact``."""
        c, n = self._contact, 0
        overflow = self.data.overflow.numpy()
        for w, d in enumerate(self.worlds):
            k = min(d.ncon, self._nconmax)
            if d.ncon > k:
                overflow[w] |= int(mjw.OverflowType.NARROWPHASE)
            if k:
                con = d.contact
                c["geom"][n:n + k] = con.geom[:k]
                c["dist"][n:n + k] = con.dist[:k]
                c["worldid"][n:n + k] = w
                n += k
        self.data.nacon.fill_(n)


def make_physics(backend: str, mj_model: mujoco.MjModel, nworld: int,
                 device: wp.context.Device, segments: Sequence[int], ff_gain: Sequence[float],
                 nconmax: int, njmax: int, threads: int | None = None,
                 graph_steps: int = GRAPH_STEPS) -> Physics:
    """The physics of ``backend`` (``warp`` or ``mujoco``; resolve ``auto`` first with
    :func:`resolve_backend`) for ``nworld`` copies of ``mj_model`` on ``device``; ``threads``
    concerns ``mujoco`` only, ``graph_steps`` (:func:`graph_chunks`) ``warp`` on CUDA only."""
    args = (mj_model, nworld, device, segments, ff_gain, nconmax, njmax)
    if backend == "warp":
        return WarpPhysics(*args, graph_steps=graph_steps)
    if backend == "mujoco":
        return MujocoPhysics(*args, threads=threads)
    raise ValueError(f"unknown backend {backend!r}")


__all__ = ["BACKENDS", "GRAPH_STEPS", "MIRRORED", "OVERFLOW_UNSTABLE", "MujocoPhysics",
           "Physics", "WarpPhysics", "default_threads", "graph_chunks", "make_physics",
           "primitive_ctrl", "resolve_backend"]
