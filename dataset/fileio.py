"""Atomic, interrupt-safe file writes shared by datasets, checkpoints, configs and metrics.

A write goes to a temporary file next to the target, is flushed and fsync'd, and is then
``os.replace``'d over the target, so a crash leaves either the old or the new file, never a torn
one. A Ctrl-C (SIGINT) that arrives while the write is in progress is held back until the file is
in place and then raised as usual: an interrupt can stop a long job between writes, never in
the middle of one (``torch.save`` and ``zipfile`` turn an exception raised inside them into an
unrelated "unexpected pos" error and leave half a file).
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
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
