"""Atomic, interrupt-safe file writes shared by datasets, checkpoints, configs and metrics.

A write goes to a temporary file next to the target, is flushed and fsync'd, and is then
``os.replace``'d over the target, so a crash leaves either the old or the new file, never a torn
one. A Ctrl-C (SIGINT) that arrives while the write is in progress is held back until the file is
in place and then raised as usual: an interrupt can stop a long job between writes, never in
the middle of one (``torch.save`` and ``zipfile`` turn an exception raised inside them into an
unrelated "unexpected pos" error and leave half a file).

:func:`write_zip` writes the zip archives of shards (npz) with the deflate spread over threads.
"""

from __future__ import annotations

import os
import signal
import struct
import threading
import zlib
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

TMP_PREFIX = ".tmp-"
"""Temporary files (shards and manifest being written) start with this; never in a manifest."""


@contextmanager
def deferred_sigint() -> Iterator[None]:
    """Hold back SIGINT for the duration of the block, then deliver it to the previous handler.

    Signals are only delivered to the main thread, so elsewhere this does nothing; so it does
    where SIGINT's handler was not installed from Python (it could not be put back).
    """
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is None):
        yield
        return
    received: list[tuple[int, Any]] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append((signum, frame)))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if received:
        if callable(previous):
            previous(*received[0])
        elif previous == signal.SIG_DFL:
            raise KeyboardInterrupt


@contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file that replaces ``path`` when the block ends without an error.

    The parent directory is created. On an error the temporary file is removed and ``path`` is
    left as it was.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open writes whole files: mode must be 'w' or 'wb', not {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}")
    with deferred_sigint():
        try:
            with open(tmp, mode) as fh:
                yield fh
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Atomically replace ``path`` with ``data``."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Atomically replace ``path`` with ``text`` (UTF-8)."""
    atomic_write_bytes(path, text.encode())


# ------------------------------------------------------------------ zip archives
DEFLATE_CHUNK = 1 << 20
"""Bytes of a member deflated as one piece by :func:`write_zip` (each primed with the 32 KiB
before it, so the archive is within a fraction of a percent of one-piece deflate's size)."""
_WINDOW = 1 << 15
_MASK32 = 0xFFFFFFFF  # a 32-bit field's "see the zip64 record" value
_ZIP64_LIMIT = _MASK32
"""Sizes and offsets from which zip64 records are written (lowered in tests)."""
_DOS_EPOCH = (0, 33)  # 1980-01-01 00:00 as DOS (time, date): same bytes for the same members


def _deflate(data: memoryview, start: int, stop: int, last: bool, level: int) -> bytes:
    """Raw deflate of ``data[start:stop]``, sync-flushed (finished if ``last``), with the window
    before ``start`` as its dictionary, so that the pieces concatenate into one stream."""
    zdict = bytes(data[max(0, start - _WINDOW):start])
    c = zlib.compressobj(level, zlib.DEFLATED, -15, **({"zdict": zdict} if zdict else {}))
    return c.compress(data[start:stop]) + c.flush(zlib.Z_FINISH if last else zlib.Z_SYNC_FLUSH)


def _pieces(parts: list[memoryview]) -> list[tuple[memoryview, int, int, bool]]:
    """The :data:`DEFLATE_CHUNK` pieces of a member made of ``parts``, the last one flagged."""
    bounds = [(p, s, s + DEFLATE_CHUNK) for p in parts for s in range(0, len(p), DEFLATE_CHUNK)]
    bounds = bounds or [(memoryview(b""), 0, 0)]
    return [(p, s, e, i == len(bounds) - 1) for i, (p, s, e) in enumerate(bounds)]


def _crc32(parts: list[memoryview]) -> int:
    crc = 0
    for p in parts:
        crc = zlib.crc32(p, crc)
    return crc


def _zip64_extra(*values: int) -> bytes:
    return struct.pack(f"<HH{len(values)}Q", 1, 8 * len(values), *values) if values else b""


def write_zip(file: IO[bytes], members: Iterable[tuple[str, Sequence[Any]]], level: int,
              threads: int | None = None) -> None:
    """Write a zip archive (deflate; zip64 where sizes need it) to ``file``: one member per
    (name, parts) pair, its content the concatenated bytes-like ``parts`` (no copy is made),
    deflated in :data:`DEFLATE_CHUNK` pieces on ``threads`` threads (zlib releases the GIL;
    default: the CPUs, at most 16). ``zipfile`` and ``np.load`` read it; its bytes depend on the
    members' parts and ``level``, not on the threads (no time stamps)."""
    base, central = file.tell(), []
    with ThreadPoolExecutor(threads or min(16, os.cpu_count() or 1),
                            thread_name_prefix="fwm-deflate") as pool:
        for name, payload in members:
            parts = [memoryview(p).cast("B") for p in payload]
            crc_job = pool.submit(_crc32, parts)
            compressed = list(pool.map(lambda a: _deflate(*a, level), _pieces(parts)))
            crc, offset = crc_job.result(), file.tell() - base
            csize, usize = sum(map(len, compressed)), sum(map(len, parts))
            big = max(csize, usize) >= _ZIP64_LIMIT
            key, extra = name.encode(), _zip64_extra(usize, csize) if big else b""
            version = 45 if big else 20
            file.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, version, 0, 8, *_DOS_EPOCH, crc,
                                   *((_MASK32,) * 2 if big else (csize, usize)), len(key),
                                   len(extra)))
            file.write(key + extra)
            for piece in compressed:
                file.write(piece)
            central.append((key, version, crc, csize, usize, offset))
    _write_central_directory(file, base, central)


def _write_central_directory(file: IO[bytes], base: int,
                             central: list[tuple[bytes, int, int, int, int, int]]) -> None:
    """The central directory and end records of :func:`write_zip`'s members."""
    start = file.tell() - base
    for key, version, crc, csize, usize, offset in central:
        big = [v for v in (usize, csize, offset) if v >= _ZIP64_LIMIT]
        fields = [_MASK32 if v >= _ZIP64_LIMIT else v for v in (csize, usize, offset)]
        extra = _zip64_extra(*big)
        version = 45 if big else version
        file.write(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 3 << 8 | version, version, 0, 8,
                               *_DOS_EPOCH, crc, fields[0], fields[1], len(key), len(extra), 0,
                               0, 0, 0o600 << 16, fields[2]))
        file.write(key + extra)
    size, n = file.tell() - base - start, len(central)
    if n >= 0xFFFF or start >= _ZIP64_LIMIT or size >= _ZIP64_LIMIT:
        end64 = file.tell() - base
        file.write(struct.pack("<IQHHIIQQQQ", 0x06064B50, 44, 45, 45, 0, 0, n, n, size, start))
        file.write(struct.pack("<IIQI", 0x07064B50, 0, end64, 1))
        n, size, start = (min(n, 0xFFFF), *(_MASK32 if v >= _ZIP64_LIMIT else v
                                             for v in (size, start)))
    file.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, n, n, size, start, 0))
