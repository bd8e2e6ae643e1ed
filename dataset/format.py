"""The on-disk dataset format (schema version 1), its writer and the training loader.

A dataset is a directory::

    DIR/
      manifest.json              what the dataset is and which shards it holds (see below)
      config.json                the resolved config of the run that made it
      shards/shard-000000.npz    npz archives (zlib level :data:`SHARD_ZLIB_LEVEL`), one per shard

``manifest.json`` holds ``schema_version`` (= :data:`SCHEMA_VERSION`), ``kind``
(``"transitions"`` or ``"ranking"``), ``env``, ``split``, ``tasks`` (task names; the ``task``
arrays index into this list), ``nobj``, ``image_size`` (90), ``crop_size`` (18), ``obs`` (the
observation settings, e.g. ``padding`` and ``min_box``), ``counts`` (``frames``, ``transitions``,
``episodes``, ``examples`` summed over shards), ``shards`` (one entry per shard, sorted by
index: ``index``, ``name``, ``sha256``, ``bytes``, ``frames``, ``transitions``, ``episodes``,
``examples``), ``config`` (the resolved collection config) and ``created`` (ISO time).

Writes are atomic: a shard is written to a temporary file in ``shards/`` (a name starting with
``.tmp-``, never listed in the manifest) and ``os.replace``'d into place; the manifest is then
rewritten the same way. A shard is part of the dataset exactly when the manifest lists it, so an
interrupted run leaves a valid dataset of the shards completed so far and resumes from there.

**"transitions" shards** hold episodes that never span shards (its frames are consecutive and
in step order); each world's last episode of a shard may be cut at the shard's transition budget
(:func:`dataset.transitions.cuts_at_budget`), the others are whole. Per frame (F frames in the
shard, K objects, S = crop_size, H = image_size):

=================  =======  ==================  ============================================
key                dtype    shape               meaning
=================  =======  ==================  ============================================
``crops``          uint8    (F, K, 2, 3, S, S)  RGB crops of the two views (side cameras, or
                                                the hand cameras for an object in hand)
``boxes``          int16    (F, K, 2, 4)        crop boxes (x0, y0, x1, y1), exclusive end, in
                                                the H × H image; zero where not visible
``visible``        bool     (F, K, 2)           the object is seen in that view
``in_hand``        bool     (F, K)              held by the gripper
``in_workspace``   bool     (F, K)              centre inside the workspace (+ margin) or held
``positions``      float32  (F, K, 3)           object centre (x, y, z) in metres, world frame
``action``         float32  (F, 3)              (x, y, is_place) taken *from* this frame, x and
                                                y in metres as given to ``env.step``; NaN on
                                                the last frame of an episode
``episode``        int64    (F,)                globally unique episode id
``step``           int32    (F,)                index of the frame within its episode
``task``           int16    (F,)                index into the manifest's ``tasks``
``done``           bool     (F,)                last frame of its episode
``goal``           bool     (F,)                the task goal is reached at this frame
``preview``        uint8    (P, 2, H, H, 3)     optional: the two full side-camera images of
                                                the shard's first P <= F frames (for
                                                ``fwm data show``; keep P small)
=================  =======  ==================  ============================================

A *transition* is a pair of consecutive frames (i, i + 1) of one episode, so
transitions = frames − episodes.

**"ranking" shards** (the paper's action-ranking sets) hold E examples: ``start_<key>`` and
``goal_<key>`` for every per-object key above (``crops``, ``boxes``, ``visible``, ``in_hand``,
``in_workspace``, ``positions``) with leading dimension E, plus ``actions`` float32 (E, C, T, 3)
(candidate 0 the correct action sequence, 1..C−1 the perturbed ones, metres; a sequence shorter
than T is padded with whole NaN rows after its last action), ``eps`` float32 (E,) the
perturbation bound [m] and ``task`` int16 (E,).

**Observations are rebuilt at load time**: the 14-channel float image of an object is
``crops / 255`` for RGB and the four coordinate-grid channels of :mod:`sim.observation` cropped
from the stored ``boxes`` (all zero for an object in hand; RGB and grids zero for an invisible
view), so :meth:`Frames.observations` equals ``FactoredState.images`` up to the uint8
quantisation of RGB (≤ 1/510) and float rounding of the grids (< 1e-5). A six-object frame
takes 11.9 kB before compression instead of the 109 kB of its float images.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import BinaryIO

import numpy as np
import torch
from tqdm import tqdm

from dataset.fileio import TMP_PREFIX, atomic_open, atomic_write_bytes, write_zip
from sim.blocks import WORKSPACE_HI, WORKSPACE_LO
from sim.config import describe_mismatch, resume_mismatch
from sim.observation import (
    CHANNELS_PER_VIEW,
    SIDE_VIEWS,
    FactoredState,
)

SCHEMA_VERSION = 1
KINDS = ("transitions", "ranking")
MANIFEST = "manifest.json"
CONFIG = "config.json"
SHARD_DIR = "shards"
SHARD_ZLIB_LEVEL = 3
"""Deflate level of the shards' npz members: on recorded Cubes shards 2.4x faster to write than
``np.savez_compressed``'s level 6, for 1.3x the bytes (benchmarks/RESULTS.md). The last shard of
a collection is compressed after the simulation ends, so this is wall time."""
RGB_CHANNELS = (0, 1, 2, 7, 8, 9)
"""Channels of ``FactoredState.images`` holding RGB (view 0, then view 1)."""
META_KEYS = ("kind", "env", "split", "tasks", "nobj", "image_size", "crop_size", "obs",
             "config")
"""Keys every writer ``meta`` must have (it may have more; all are stored in the manifest)."""
RESUME_FREE_CONFIG_KEYS = ("workers", "address", "gpu_per_worker", "threads", "policy_threads",
                           "resume", "overwrite")
"""Config entries that may differ between a run and the run it resumes: they say how a
collection runs, not what it writes (the manifest keeps the first run's)."""

# Per-object frame arrays: name -> (dtype, shape after the leading frame dim; K = nobj,
# S = crop size).
OBJECT_FIELDS: dict[str, tuple[np.dtype, tuple[str | int, ...]]] = {
    "crops": (np.dtype(np.uint8), ("K", 2, 3, "S", "S")),
    "boxes": (np.dtype(np.int16), ("K", 2, 4)),
    "visible": (np.dtype(np.bool_), ("K", 2)),
    "in_hand": (np.dtype(np.bool_), ("K",)),
    "in_workspace": (np.dtype(np.bool_), ("K",)),
    "positions": (np.dtype(np.float32), ("K", 3)),
}
EPISODE_FIELDS: dict[str, tuple[np.dtype, tuple[str | int, ...]]] = {
    "action": (np.dtype(np.float32), (3,)),
    "episode": (np.dtype(np.int64), ()),
    "step": (np.dtype(np.int32), ()),
    "task": (np.dtype(np.int16), ()),
    "done": (np.dtype(np.bool_), ()),
    "goal": (np.dtype(np.bool_), ()),
}
TRANSITION_FIELDS = {**OBJECT_FIELDS, **EPISODE_FIELDS}
"""Required arrays of a "transitions" shard (plus the optional ``preview``)."""
RANKING_FIELDS: dict[str, tuple[np.dtype, tuple[str | int, ...]]] = {
    **{f"start_{k}": v for k, v in OBJECT_FIELDS.items()},
    **{f"goal_{k}": v for k, v in OBJECT_FIELDS.items()},
    "actions": (np.dtype(np.float32), ("C", "T", 3)),
    "eps": (np.dtype(np.float32), ()),
    "task": (np.dtype(np.int16), ()),
}
"""Required arrays of a "ranking" shard."""
PREVIEW_DTYPE = np.dtype(np.uint8)


class DatasetError(Exception):
    """A dataset that cannot be used: missing, corrupt or truncated shard (the message names the
    file), schema mismatch, malformed arrays, or a refused write."""


def shard_name(index: int) -> str:
    """File name of shard ``index`` inside ``shards/``."""
    return f"shard-{index:06d}.npz"


# ------------------------------------------------------------------------ actions
def normalize_action(action: torch.Tensor) -> torch.Tensor:
    """Map actions (..., D >= 2) from metres to workspace coordinates in [−1, 1].

    x and y (the first two entries) are scaled so the workspace edges map to ±1; further entries
    (``is_place``) are kept. Shared by training and planning so both see the same coordinates.
    """
    lo = torch.tensor(WORKSPACE_LO, dtype=action.dtype, device=action.device)
    hi = torch.tensor(WORKSPACE_HI, dtype=action.dtype, device=action.device)
    xy = (action[..., :2] - lo) * (2.0 / (hi - lo)) - 1.0
    return torch.cat([xy, action[..., 2:]], dim=-1)


def denormalize_action(action: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`normalize_action`: workspace coordinates in [−1, 1] back to metres."""
    lo = torch.tensor(WORKSPACE_LO, dtype=action.dtype, device=action.device)
    hi = torch.tensor(WORKSPACE_HI, dtype=action.dtype, device=action.device)
    xy = (action[..., :2] + 1.0) * (0.5 * (hi - lo)) + lo
    return torch.cat([xy, action[..., 2:]], dim=-1)


# ------------------------------------------------------------------- frame arrays
def frame_arrays(state: FactoredState, rgb: torch.Tensor | None,
                 positions: np.ndarray | torch.Tensor) -> dict[str, np.ndarray]:
    """The per-object frame arrays of one observation of W worlds, as numpy (W frames).

    ``state`` is a :class:`sim.observation.FactoredState` (any device), ``positions`` the object
    centres (W, K, 3) in metres (``env.object_poses()[0]``). If ``rgb`` — the renderer's images
    (P, ncam, H, H, 3) uint8, side cameras first, for all worlds or only the first P <= W — is
    given, their side views are returned as ``preview`` (P, 2, H, H, 3) too. RGB crops are
    quantised as ``round(x * 255)``. Everything is converted on the state's device and copied
    to the host in one transfer.

    Returns ``crops``, ``boxes``, ``visible``, ``in_hand``, ``in_workspace``, ``positions``
    (and ``preview``) with the dtypes and shapes of the format (see the module docstring); the
    caller adds the per-episode arrays (``action``, ``episode``, ``step``, ``task``, ``done``,
    ``goal``).
    """
    images = state.images
    dev = images.device
    w, k, _, s, _ = images.shape
    crops = images[:, :, list(RGB_CHANNELS)].mul(255.0).round_().clamp_(0, 255)
    parts = {
        "crops": crops.to(torch.uint8).view(w, k, 2, 3, s, s),
        "boxes": state.boxes.to(dev, torch.int16),
        "visible": state.visible.to(dev, torch.bool),
        "in_hand": state.in_hand.to(dev, torch.bool),
        "in_workspace": state.in_workspace.to(dev, torch.bool),
        "positions": torch.as_tensor(positions).to(dev, torch.float32),
    }
    if rgb is not None:
        parts["preview"] = rgb[:, list(SIDE_VIEWS)].to(dev, torch.uint8)
    if parts["positions"].shape != (w, k, 3):
        raise ValueError(f"positions must have shape ({w}, {k}, 3), got "
                         f"{tuple(parts['positions'].shape)}")
    # One host transfer: every array reinterpreted as bytes, concatenated, copied, split.
    flat = [t.contiguous().view(-1).view(torch.uint8) for t in parts.values()]
    host = torch.cat(flat).cpu().numpy()
    out, offset = {}, 0
    for (name, t), f in zip(parts.items(), flat, strict=True):
        dtype = np.dtype(str(t.dtype).removeprefix("torch.")) if t.dtype != torch.bool \
            else np.dtype(np.bool_)
        out[name] = host[offset:offset + f.numel()].view(dtype).reshape(tuple(t.shape))
        offset += f.numel()
    return out


def concat_frames(chunks: Sequence[dict[str, np.ndarray]], preview_frames: int = 0,
                  ) -> dict[str, np.ndarray]:
    """Concatenate per-frame arrays (e.g. one dict per episode) into one shard's arrays.

    Every key but ``preview`` is concatenated along the frame axis. ``preview`` is kept for the
    first ``preview_frames`` frames only, taken from the leading chunks that carry it (so a
    collector needs to keep camera images only for the first episode of a shard).
    """
    if not chunks:
        raise ValueError("no frames to concatenate")
    keys = [k for k in chunks[0] if k != "preview"]
    out = {k: np.concatenate([c[k] for c in chunks], axis=0) for k in keys}
    previews = []
    have = 0
    for c in chunks:
        if have >= preview_frames or "preview" not in c:
            break
        previews.append(c["preview"][: preview_frames - have])
        have += len(previews[-1])
    if previews:
        out["preview"] = np.concatenate(previews, axis=0)
    return out


# ------------------------------------------------------------------ validation
def _dims(meta: dict, arrays: dict[str, np.ndarray]) -> dict[str, int]:
    dims = {"K": int(meta["nobj"]), "S": int(meta["crop_size"])}
    if "actions" in arrays and np.ndim(arrays["actions"]) == 4:
        dims["C"], dims["T"] = arrays["actions"].shape[1:3]
    return dims


def _check_arrays(meta: dict, arrays: dict[str, np.ndarray], where: str) -> int:
    """Validate one shard's arrays against the format; return the leading size (F or E)."""
    kind = meta["kind"]
    fields = TRANSITION_FIELDS if kind == "transitions" else RANKING_FIELDS
    allowed = set(fields) | ({"preview"} if kind == "transitions" else set())
    missing = sorted(set(fields) - set(arrays))
    extra = sorted(set(arrays) - allowed)
    if missing or extra:
        raise DatasetError(f"{where}: {kind} shard arrays "
                           + (f"missing {missing}" if missing else "")
                           + (" and " if missing and extra else "")
                           + (f"unexpected {extra}" if extra else ""))
    dims = _dims(meta, arrays)
    n = None
    for name, (dtype, tail) in fields.items():
        a = arrays[name]
        if not isinstance(a, np.ndarray) or a.dtype != dtype:
            got = a.dtype if isinstance(a, np.ndarray) else type(a).__name__
            raise DatasetError(f"{where}: {name!r} must be {dtype}, got {got}")
        shape = tuple(dims.get(d, d) if isinstance(d, str) else d for d in tail)
        if a.ndim == 0:
            raise DatasetError(f"{where}: {name!r} needs a leading frame/example dimension")
        n = a.shape[0] if n is None else n
        if a.shape != (n, *shape):
            raise DatasetError(f"{where}: {name!r} must have shape ({n}, "
                               f"{', '.join(map(str, shape))}), got {a.shape}")
    if not n:
        raise DatasetError(f"{where}: a shard needs at least one frame or example")
    size = int(meta["image_size"])
    for name in [k for k in fields if k.endswith("boxes")]:
        b = arrays[name]
        if b.min() < 0 or b.max() > size:
            raise DatasetError(f"{where}: {name!r} outside the {size} x {size} image")
    task = arrays["task"]
    if task.min() < 0 or task.max() >= len(meta["tasks"]):
        raise DatasetError(f"{where}: 'task' must index the {len(meta['tasks'])} manifest tasks")
    if kind == "transitions":
        _check_episodes(arrays, where)
        if "preview" in arrays:
            p = arrays["preview"]
            if p.dtype != PREVIEW_DTYPE or p.ndim != 5 or p.shape[1:] != (2, size, size, 3) \
                    or p.shape[0] > n:
                raise DatasetError(f"{where}: 'preview' must be uint8 (P <= {n}, 2, {size}, "
                                   f"{size}, 3), got {p.dtype} {p.shape}")
    elif not _padded_sequences(arrays["actions"]):
        raise DatasetError(f"{where}: 'actions' must be finite but for whole NaN rows after "
                           "each sequence's last action")
    return int(n)


def _padded_sequences(actions: np.ndarray) -> bool:
    """Every sequence of ``actions`` (..., T, 3) starts with a finite row and, once a row is
    NaN, continues with whole NaN rows only."""
    pad = np.isnan(actions).all(-1)
    return bool(np.isfinite(actions[~pad]).all() and not pad[..., 0].any()
                and (pad[..., 1:] >= pad[..., :-1]).all())


def _check_episodes(arrays: dict[str, np.ndarray], where: str) -> None:
    """Whole episodes, consecutive, in step order; NaN actions exactly on their last frames."""
    ep, step, done = arrays["episode"], arrays["step"], arrays["done"]
    start = np.r_[True, ep[1:] != ep[:-1]]
    run = np.cumsum(start) - 1
    if len(np.unique(ep)) != int(start.sum()):
        raise DatasetError(f"{where}: an episode's frames must be consecutive")
    first = np.flatnonzero(start)
    if not np.array_equal(step, np.arange(len(ep)) - first[run]):
        raise DatasetError(f"{where}: 'step' must count 0, 1, ... within each episode")
    last = np.r_[start[1:], True]
    if not np.array_equal(done, last):
        raise DatasetError(f"{where}: 'done' must be true exactly on the last frame of each "
                           "episode (episodes may not span shards)")
    nan = np.isnan(arrays["action"]).any(axis=1)
    if not np.array_equal(nan, done) or not np.isfinite(arrays["action"][~done]).all():
        raise DatasetError(f"{where}: 'action' must be finite except NaN on each episode's "
                           "last frame")
    if not np.isin(arrays["action"][~done, 2], (0.0, 1.0)).all():
        raise DatasetError(f"{where}: 'action' is_place (column 2) must be 0 or 1")


def _counts(kind: str, arrays: dict[str, np.ndarray], n: int) -> dict[str, int]:
    if kind == "ranking":
        return dict(frames=0, transitions=0, episodes=0, examples=n)
    episodes = int(arrays["done"].sum())
    return dict(frames=n, transitions=n - episodes, episodes=episodes, examples=0)


# ---------------------------------------------------------------------- files
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_manifest(path: Path) -> dict:
    mpath = path / MANIFEST
    if not path.is_dir():
        raise DatasetError(f"dataset {str(path)!r} does not exist or is not a directory")
    if not mpath.is_file():
        raise DatasetError(f"{mpath}: missing (not a dataset directory)")
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{mpath}: unreadable manifest ({err})") from None
    if not isinstance(manifest, dict):
        raise DatasetError(f"{mpath}: the manifest must be a JSON object")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DatasetError(f"{mpath}: schema_version {version!r}, this fwm reads version "
                           f"{SCHEMA_VERSION}")
    missing = [k for k in (*META_KEYS, "counts", "shards") if k not in manifest]
    if missing:
        raise DatasetError(f"{mpath}: manifest lacks {missing}")
    if manifest["kind"] not in KINDS:
        raise DatasetError(f"{mpath}: unknown kind {manifest['kind']!r}")
    return manifest


def _load_npz(path: Path, keys: Sequence[str] | None = None, optional: bool = False,
              ) -> dict[str, np.ndarray]:
    """Arrays ``keys`` (all if None) of a shard file; a missing key is an error unless
    ``optional``. Any failure to parse the file is reported as a corrupt shard."""
    if not path.is_file():
        raise DatasetError(f"{path}: shard missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            names = z.files if keys is None else [k for k in keys if k in z.files or not optional]
            missing = [k for k in names if k not in z.files]
            if missing:
                raise DatasetError(f"{path}: shard lacks {missing}")
            return {k: z[k] for k in names}
    except DatasetError:
        raise
    except Exception as err:  # zipfile, zlib and the npy parser raise many kinds of errors
        raise DatasetError(f"{path}: corrupt shard ({type(err).__name__}: {err})") from None


# ---------------------------------------------------------------------- writer
class DatasetWriter:
    """Writes a dataset shard by shard; atomic, resumable.

    ``meta`` holds :data:`META_KEYS` (``kind``, ``env``, ``split``, ``tasks``, ``nobj``,
    ``image_size``, ``crop_size``, ``obs``, ``config``) and may add more; it goes into the
    manifest, ``config`` also into ``config.json``. A non-empty ``out`` is refused unless
    ``overwrite`` (the previous ``manifest.json``, ``config.json`` and ``shards/`` are removed)
    or ``resume`` (the manifest's meta must equal ``meta``, except the config entries
    :data:`RESUME_FREE_CONFIG_KEYS`; completed shards are kept, leftovers of an interrupted
    write are removed). ``resume`` of an empty or new directory starts a new dataset.
    """

    def __init__(self, out: str | Path, meta: dict, overwrite: bool = False,
                 resume: bool = False) -> None:
        if overwrite and resume:
            raise DatasetError("overwrite and resume exclude each other")
        missing = [k for k in META_KEYS if k not in meta]
        if missing:
            raise DatasetError(f"dataset meta lacks {missing}")
        if meta["kind"] not in KINDS:
            raise DatasetError(f"unknown dataset kind {meta['kind']!r}; choose one of {KINDS}")
        self.path = Path(out)
        self.meta = json.loads(json.dumps(meta))  # a JSON-clean copy (tuples -> lists)
        if self.path.exists() and not self.path.is_dir():
            raise DatasetError(f"output {str(self.path)!r} exists and is not a directory")
        nonempty = self.path.is_dir() and any(self.path.iterdir())
        self.shard_dir = self.path / SHARD_DIR
        if nonempty and resume:
            self.manifest = self._resume_manifest()
            self._remove_strays()
            return
        if nonempty and not overwrite:
            raise DatasetError(f"output {str(self.path)!r} exists and is not empty; pass "
                               "overwrite (--overwrite) or resume (--resume)")
        if nonempty:
            for name in (MANIFEST, CONFIG):
                (self.path / name).unlink(missing_ok=True)
            if self.shard_dir.exists():
                shutil.rmtree(self.shard_dir)
        self.shard_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(self.path / CONFIG,
                            json.dumps(self.meta["config"], indent=2).encode())
        self.manifest = dict(schema_version=SCHEMA_VERSION, **self.meta,
                             counts=dict(frames=0, transitions=0, episodes=0, examples=0),
                             shards=[],
                             created=datetime.now(UTC).isoformat(timespec="seconds"))
        self._write_manifest()

    def _resume_manifest(self) -> dict:
        manifest = _read_manifest(self.path)
        diff = resume_mismatch({k: manifest.get(k) for k in self.meta if k != "config"},
                               {k: v for k, v in self.meta.items() if k != "config"}, free=())
        diff.update({f"config.{k}": v for k, v in resume_mismatch(
            manifest.get("config", {}), self.meta["config"], RESUME_FREE_CONFIG_KEYS).items()})
        if diff:
            raise DatasetError(f"cannot resume {str(self.path)!r}: it was made with other "
                               f"settings ({describe_mismatch(diff)})")
        return manifest

    def _remove_strays(self) -> None:
        """Delete files in ``shards/`` the manifest does not list (interrupted writes)."""
        self.shard_dir.mkdir(exist_ok=True)
        listed = {s["name"] for s in self.manifest["shards"]}
        for f in self.shard_dir.iterdir():
            if f.name not in listed and f.is_file():
                f.unlink()
        for f in self.path.iterdir():
            if f.name.startswith(TMP_PREFIX) and f.is_file():
                f.unlink()

    def completed_shards(self) -> set[int]:
        """Indices of the shards already in the manifest (skip these when resuming)."""
        return {int(s["index"]) for s in self.manifest["shards"]}

    def write_shard(self, index: int, arrays: dict[str, np.ndarray]) -> dict:
        """Validate ``arrays`` (see the module docstring), write shard ``index`` atomically and
        add it to the manifest; returns its manifest entry. Shards may come in any order, each
        index once."""
        if index < 0:
            raise DatasetError(f"shard index must be >= 0, got {index}")
        if index in self.completed_shards():
            raise DatasetError(f"shard {index} is already in {self.path / MANIFEST}")
        name = shard_name(index)
        n = _check_arrays(self.meta, arrays, f"shard {name}")
        final = self.shard_dir / name
        with atomic_open(final, "wb") as f:
            write_npz(f, arrays)
        entry = dict(index=int(index), name=name, sha256=_sha256(final),
                     bytes=final.stat().st_size, **_counts(self.meta["kind"], arrays, n))
        shards = sorted([*self.manifest["shards"], entry], key=lambda s: s["index"])
        self.manifest["shards"] = shards
        self.manifest["counts"] = {c: sum(s[c] for s in shards)
                                   for c in ("frames", "transitions", "episodes", "examples")}
        self._write_manifest()
        return entry

    def _write_manifest(self) -> None:
        atomic_write_bytes(self.path / MANIFEST, json.dumps(self.manifest, indent=2).encode())


def write_npz(file: BinaryIO, arrays: dict[str, np.ndarray], threads: int | None = None) -> None:
    """``arrays`` as an npz archive (what ``np.savez_compressed`` writes, at
    :data:`SHARD_ZLIB_LEVEL`, deflated on ``threads`` threads by
    :func:`dataset.fileio.write_zip`); ``np.load`` reads it."""
    write_zip(file, ((f"{key}.npy", _npy_parts(value)) for key, value in arrays.items()),
              SHARD_ZLIB_LEVEL, threads)


def _npy_parts(value: np.ndarray) -> tuple[bytes, np.ndarray]:
    """The ``.npy`` file of ``value`` (format 1.0, C order) as its header and its data's bytes,
    the data not copied when ``value`` is C-contiguous."""
    arr = np.asarray(value, order="C")
    if arr.dtype.hasobject:
        raise DatasetError(f"object arrays cannot be stored in a shard (dtype {arr.dtype})")
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, np.lib.format.header_data_from_array_1_0(arr))
    return header.getvalue(), arr.reshape(-1).view(np.uint8)


# --------------------------------------------------------------------- loading
def grid_crops_1d(boxes: torch.Tensor, image_size: int, crop_size: int,
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The x and y coordinate-grid values of crops of ``boxes`` (..., 4), each (..., S).

    The coordinate grids of :func:`sim.observation.coordinate_grids` are linear in x (or y), and
    bilinear sampling of a linear function is exact, so the crop that
    :func:`sim.observation.crop_and_resize` takes of them is separable: output pixel (r, c) holds
    x[c] in the x channel, y[r] in the y channel and −x[c], −y[r] in the mirrored ones, where
    x[c] = lin(clamp(x0 + (c + 0.5)(x1 − x0)/S − 0.5, 0, W − 1)) is the sample coordinate of
    ``crop_and_resize`` (border padding = clamping) and lin(u) = −1 + 2u/(W − 1). This gives the
    same values (tested against ``crop_and_resize`` to 1e-6) at a fraction of the cost of a
    ``grid_sample``.
    """
    b = boxes.to(torch.float32)
    t = (torch.arange(crop_size, device=b.device, dtype=torch.float32) + 0.5) / crop_size
    last = float(image_size - 1)

    def axis(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        u = lo[..., None] + t * (hi - lo)[..., None] - 0.5
        return u.clamp_(0.0, last).mul_(2.0 / last).sub_(1.0)

    return axis(b[..., 0], b[..., 2]), axis(b[..., 1], b[..., 3])


def observations_from_arrays(crops: torch.Tensor, boxes: torch.Tensor, visible: torch.Tensor,
                             in_hand: torch.Tensor, image_size: int) -> torch.Tensor:
    """Rebuild the 14-channel factored images from stored crops and boxes, on their device.

    ``crops`` (B, K, 2, 3, S, S) uint8, ``boxes`` (B, K, 2, 4) integer, ``visible`` (B, K, 2),
    ``in_hand`` (B, K). Returns (B, K, 14, S, S) float32 laid out like
    ``FactoredState.images``: per view RGB = crops / 255, then the four coordinate grids of an
    ``image_size`` image cropped to the box (:func:`grid_crops_1d`), zero for objects in hand;
    both zero for an invisible view. One batched pass, no loop over images.
    """
    b, k, _, _, s, _ = crops.shape
    vis = visible.bool()
    gx, gy = grid_crops_1d(boxes, image_size, s)  # (B, K, 2, S)
    keep = (vis & ~in_hand.bool()[..., None]).to(torch.float32)[..., None]
    gx, gy = gx * keep, gy * keep
    out = torch.empty(b, k, 2, CHANNELS_PER_VIEW, s, s, device=crops.device)
    torch.mul(crops, vis.to(torch.float32)[..., None, None, None] / 255.0, out=out[:, :, :, :3])
    out[:, :, :, 3] = gx[..., None, :]
    out[:, :, :, 4] = gy[..., :, None]
    out[:, :, :, 5] = -gx[..., None, :]
    out[:, :, :, 6] = -gy[..., :, None]
    return out.view(b, k, 2 * CHANNELS_PER_VIEW, s, s)


@dataclass
class TransitionBatch:
    """A batch of transitions (frame i, action, frame i + 1), tensors on one device."""

    obs: torch.Tensor
    """(B, K, 14, S, S) float32 observation before the action."""
    action: torch.Tensor
    """(B, 3) float32: x, y normalised to [−1, 1] over the workspace, is_place 0/1."""
    next_obs: torch.Tensor
    """(B, K, 14, S, S) float32 observation after the action."""
    positions: torch.Tensor
    """(B, K, 3) float32 object centres before [m]."""
    next_positions: torch.Tensor
    """(B, K, 3) float32 object centres after [m]."""
    in_hand: torch.Tensor
    """(B, K) bool before."""
    next_in_hand: torch.Tensor
    """(B, K) bool after."""
    task: torch.Tensor
    """(B,) int64 task index (into the manifest's tasks)."""
    frame: torch.Tensor
    """(B,) int64 index of the first frame of each transition in its :class:`Frames`."""


@dataclass
class Frames:
    """All frames of the loaded shards, concatenated, as tensors on one device.

    Fields are the per-frame arrays of the format (see the module docstring), with the same
    dtypes; crops stay uint8 until a batch is built.
    """

    crops: torch.Tensor
    boxes: torch.Tensor
    visible: torch.Tensor
    in_hand: torch.Tensor
    in_workspace: torch.Tensor
    positions: torch.Tensor
    action: torch.Tensor
    episode: torch.Tensor
    step: torch.Tensor
    task: torch.Tensor
    done: torch.Tensor
    goal: torch.Tensor
    transition_index: torch.Tensor
    """(N,) int64 frame indices i whose frame i + 1 continues the same episode."""
    image_size: int = 90

    def __len__(self) -> int:
        return int(self.crops.shape[0])

    @property
    def num_transitions(self) -> int:
        """Number of transitions (length of :attr:`transition_index`)."""
        return int(self.transition_index.numel())

    def observations(self, idx: torch.Tensor) -> torch.Tensor:
        """(B, K, 14, S, S) float32 observations of frames ``idx``, coordinate grids rebuilt."""
        idx = idx.to(self.crops.device)
        return observations_from_arrays(self.crops[idx], self.boxes[idx], self.visible[idx],
                                        self.in_hand[idx], self.image_size)

    def transition_batch(self, idx: torch.Tensor) -> TransitionBatch:
        """The transitions ``idx`` (indices into :attr:`transition_index`)."""
        i = self.transition_index[idx.to(self.transition_index.device)]
        j = i + 1
        both = self.observations(torch.cat([i, j]))
        return TransitionBatch(
            obs=both[: len(i)], action=normalize_action(self.action[i]), next_obs=both[len(i):],
            positions=self.positions[i], next_positions=self.positions[j],
            in_hand=self.in_hand[i], next_in_hand=self.in_hand[j], task=self.task[i].long(),
            frame=i)


def iterate_transitions(frames: Frames, batch_size: int, generator: torch.Generator | None,
                        drop_last: bool = True) -> Iterator[TransitionBatch]:
    """One shuffled epoch over all transitions of ``frames`` in batches of ``batch_size``.

    The permutation is drawn with ``generator`` (on its device; the CPU default generator if
    None), so a seeded generator gives a reproducible order. ``drop_last`` skips a final
    incomplete batch.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    n = frames.num_transitions
    gen_device = generator.device if generator is not None else torch.device("cpu")
    perm = torch.randperm(n, generator=generator, device=gen_device)
    perm = perm.to(frames.transition_index.device)
    stop = n - n % batch_size if drop_last else n
    for start in range(0, stop, batch_size):
        yield frames.transition_batch(perm[start:start + batch_size])


@dataclass
class RankingSet:
    """The action-ranking examples of a "ranking" dataset, tensors on one device."""

    start_obs: torch.Tensor
    """(E, K, 14, S, S) float32."""
    goal_obs: torch.Tensor
    """(E, K, 14, S, S) float32: the state the correct sequence reached."""
    start_positions: torch.Tensor
    """(E, K, 3) float32 [m]."""
    goal_positions: torch.Tensor
    """(E, K, 3) float32 [m]."""
    actions: torch.Tensor
    """(E, C, T, 3) float32 normalised like :func:`normalize_action`; candidate 0 correct."""
    eps: torch.Tensor
    """(E,) float32 perturbation bound [m]."""
    task: torch.Tensor
    """(E,) int64 task index."""
    start_in_hand: torch.Tensor
    """(E, K) bool."""
    goal_in_hand: torch.Tensor
    """(E, K) bool."""

    def __len__(self) -> int:
        return int(self.eps.shape[0])


class Dataset:
    """An opened dataset directory: its manifest and loaders for its shards."""

    def __init__(self, path: Path, manifest: dict) -> None:
        self.path = path
        self.manifest = manifest
        self.kind: str = manifest["kind"]
        self.env: str = manifest["env"]
        self.split: str = manifest["split"]
        self.tasks: list[str] = list(manifest["tasks"])
        self.nobj: int = int(manifest["nobj"])
        self.image_size: int = int(manifest["image_size"])
        self.crop_size: int = int(manifest["crop_size"])
        counts = manifest["counts"]
        self.num_frames: int = int(counts["frames"])
        self.num_transitions: int = int(counts["transitions"])
        self.num_episodes: int = int(counts["episodes"])
        self.num_examples: int = int(counts["examples"])
        self.shards: list[dict] = list(manifest["shards"])

    @property
    def num_bytes(self) -> int:
        """Total size of the shard files."""
        return sum(int(s["bytes"]) for s in self.shards)

    def _entry(self, index: int) -> dict:
        for s in self.shards:
            if int(s["index"]) == index:
                return s
        raise DatasetError(f"{self.path / MANIFEST}: no shard {index} (has "
                           f"{[int(s['index']) for s in self.shards]})")

    def verify(self, checksum: bool = True) -> None:
        """Check that every shard exists with its manifest size (and sha256 if ``checksum``)."""
        for s in self.shards:
            p = self.path / SHARD_DIR / s["name"]
            if not p.is_file():
                raise DatasetError(f"{p}: shard missing")
            size = p.stat().st_size
            if size != int(s["bytes"]):
                raise DatasetError(f"{p}: truncated or altered shard ({size} bytes, the manifest "
                                   f"says {s['bytes']})")
            if checksum and _sha256(p) != s["sha256"]:
                raise DatasetError(f"{p}: corrupt shard (sha256 differs from the manifest)")

    def read_shard(self, index: int, keys: Sequence[str] | None = None,
                   ) -> dict[str, np.ndarray]:
        """The numpy arrays of shard ``index`` (all, or only ``keys``), checked against the
        format and the manifest entry."""
        entry = self._entry(index)
        p = self.path / SHARD_DIR / entry["name"]
        if keys is not None:
            return _load_npz(p, keys)
        arrays = _load_npz(p)
        n = _check_arrays(self.manifest, arrays, str(p))
        expect = entry["examples"] if self.kind == "ranking" else entry["frames"]
        if n != expect:
            raise DatasetError(f"{p}: holds {n} rows, the manifest says {expect}")
        return arrays

    def preview(self, index: int) -> np.ndarray | None:
        """The shard's ``preview`` side-camera images (P, 2, H, H, 3) uint8, or None."""
        p = self.path / SHARD_DIR / self._entry(index)["name"]
        return _load_npz(p, ["preview"], optional=True).get("preview")

    def load_frames(self, device: str | torch.device = "cpu",
                    shards: Sequence[int] | None = None, progress: bool = False) -> Frames:
        """All frames of ``shards`` (shard indices; all if None), concatenated on ``device``.

        Shards are decompressed one at a time into preallocated host arrays (peak host memory:
        the frames plus one shard), then copied to ``device`` once; ``progress`` shows a tqdm
        bar over the shards.
        """
        if self.kind != "transitions":
            raise DatasetError(f"{self.path}: a {self.kind} dataset holds no frames")
        indices = [int(s["index"]) for s in self.shards] if shards is None else list(shards)
        if not indices:
            raise DatasetError(f"{self.path}: no shards to load")
        total = sum(int(self._entry(i)["frames"]) for i in indices)
        dims = {"K": self.nobj, "S": self.crop_size}
        cat = {k: np.empty((total, *(dims.get(d, d) for d in tail)), dtype)
               for k, (dtype, tail) in TRANSITION_FIELDS.items()}
        start = 0
        for i in tqdm(indices, desc=f"load {self.path.name}", unit="shard", disable=not progress):
            arrays = self.read_shard(i)
            n = len(arrays["done"])
            for k in TRANSITION_FIELDS:
                cat[k][start:start + n] = arrays[k]
            start += n
        if len(np.unique(cat["episode"])) != int(cat["done"].sum()):
            raise DatasetError(f"{self.path}: episode ids repeat across shards")
        t = {k: torch.from_numpy(v).to(device) for k, v in cat.items()}
        transition_index = torch.nonzero(~t["done"]).view(-1)
        return Frames(**t, transition_index=transition_index, image_size=self.image_size)

    def load_ranking(self, device: str | torch.device = "cpu") -> RankingSet:
        """All action-ranking examples, concatenated on ``device``."""
        if self.kind != "ranking":
            raise DatasetError(f"{self.path}: a {self.kind} dataset holds no ranking examples")
        if not self.shards:
            raise DatasetError(f"{self.path}: no shards to load")
        parts = [self.read_shard(int(s["index"])) for s in self.shards]
        shapes = {p["actions"].shape[1:] for p in parts}
        if len(shapes) > 1:
            raise DatasetError(f"{self.path}: shards disagree on (candidates, steps): {shapes}")
        t = {k: torch.from_numpy(np.concatenate([p[k] for p in parts])).to(device)
             for k in RANKING_FIELDS}

        def obs(prefix: str) -> torch.Tensor:
            return observations_from_arrays(t[f"{prefix}_crops"], t[f"{prefix}_boxes"],
                                            t[f"{prefix}_visible"], t[f"{prefix}_in_hand"],
                                            self.image_size)

        return RankingSet(
            start_obs=obs("start"), goal_obs=obs("goal"), start_positions=t["start_positions"],
            goal_positions=t["goal_positions"], actions=normalize_action(t["actions"]),
            eps=t["eps"], task=t["task"].long(), start_in_hand=t["start_in_hand"],
            goal_in_hand=t["goal_in_hand"])


def open_dataset(path: str | Path, verify: bool = True) -> Dataset:
    """Open a dataset directory; check its manifest, that every shard is present with its
    recorded size, and (``verify``) every shard's sha256. Raises :class:`DatasetError`."""
    path = Path(path)
    ds = Dataset(path, _read_manifest(path))
    ds.verify(checksum=verify)
    return ds


__all__ = [
    "CONFIG", "KINDS", "MANIFEST", "META_KEYS", "RANKING_FIELDS", "RGB_CHANNELS",
    "SCHEMA_VERSION", "TRANSITION_FIELDS", "Dataset", "DatasetError", "DatasetWriter", "Frames",
    "RankingSet", "TransitionBatch", "concat_frames", "denormalize_action", "frame_arrays",
    "grid_crops_1d", "iterate_transitions", "normalize_action", "observations_from_arrays",
    "open_dataset", "shard_name",
]
