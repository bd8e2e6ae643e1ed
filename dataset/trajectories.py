"""Per-episode physics trajectories of a batch of worlds, replayable in MuJoCo C.

:class:`TrajectoryRecorder` keeps, for every world of a :class:`sim.env.BatchedEnv`, the qpos
of its running episode: the state it started from, then every physics step of every primitive
the world executed. :meth:`TrajectoryRecorder.save` writes one episode as ``.npz`` (``qpos``
(steps, nq), ``timestep``); with the scene's ``model.xml`` (:func:`write_model_xml`) any MuJoCo
replays it (``data.qpos[:] = qpos[t]; mj_kinematics``). Used by ``fwm sim rollout
--save-states`` and ``fwm plan --save-states``.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from dataset.fileio import atomic_write_bytes, atomic_write_text
from sim.env import BatchedEnv


def write_model_xml(env: BatchedEnv, out: str | Path) -> Path:
    """Write the compiled scene as ``out/model.xml`` (atomically); returns its path."""
    path = Path(out) / "model.xml"
    atomic_write_text(path, env.export_model_xml())
    return path


class TrajectoryRecorder:
    """qpos trajectories of every world's running episode (see the module doc).

    Per step: :meth:`start_step` before ``env.step``, :meth:`end_step` with the worlds that
    were active after it; :meth:`restart` when new episodes begin in some worlds.
    """

    def __init__(self, env: BatchedEnv) -> None:
        self.env = env
        self.traj: list[list[np.ndarray]] = [[q[None]] for q in env.world_qpos()]

    def start_step(self) -> None:
        """Record the physics steps of the next primitive."""
        self.env.start_recording()

    def end_step(self, active: np.ndarray) -> None:
        """Append the primitive's physics states of the worlds that were ``active``."""
        rec = self.env.stop_recording()
        for w in np.flatnonzero(active):
            self.traj[w].append(rec[:, w])

    def restart(self, mask: np.ndarray) -> None:
        """New episodes began in the worlds of ``mask``: their trajectories start over."""
        if np.any(mask):
            qpos0 = self.env.world_qpos()
            for w in np.flatnonzero(mask):
                self.traj[w] = [qpos0[w][None]]

    def episode(self, world: int) -> np.ndarray:
        """(steps, nq) qpos of ``world``'s episode so far (its start state first)."""
        return np.concatenate(self.traj[world], axis=0)

    def save(self, world: int, path: str | Path) -> None:
        """Write ``world``'s episode to ``path`` (.npz, atomically)."""
        buf = io.BytesIO()
        np.savez_compressed(buf, qpos=self.episode(world),
                            timestep=self.env.mj_model.opt.timestep)
        atomic_write_bytes(path, buf.getvalue())


__all__ = ["TrajectoryRecorder", "write_model_xml"]
