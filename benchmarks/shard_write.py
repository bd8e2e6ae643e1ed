"""How long writing a shard takes: ``zipfile`` at level 3 (the writer before) against
:func:`dataset.format.write_npz` (deflate in pieces on threads) at each ``--threads``.

The arrays are a recorded shard's (``--shard``), tiled ``--tile`` times along the frames to reach
a collection-sized shard (81,920 Shapes transitions are ~90k frames). Each writer writes to
memory ``--repeats`` times (median); the table gives seconds, MB/s of raw arrays and the
archive's size; the JSON has every time.

    python benchmarks/shard_write.py --shard DATA/shards/shard-000000.npz --tile 8 \
        --threads 1 2 --out shard_write.json
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import time
import zipfile
from collections.abc import Callable

import numpy as np

from dataset.fileio import atomic_write_text
from dataset.format import SHARD_ZLIB_LEVEL, write_npz


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--shard", required=True, help="a shard (.npz) of any dataset")
    p.add_argument("--tile", type=int, default=1, help="copies of its frames")
    p.add_argument("--threads", type=int, nargs="+", default=[1, os.cpu_count() or 1])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", required=True, help="JSON results")
    return p.parse_args()


def zipfile_writer(file: io.BytesIO, arrays: dict[str, np.ndarray]) -> None:
    """The shard writer before ``write_zip``: one deflate stream per member, on this thread."""
    with zipfile.ZipFile(file, "w", zipfile.ZIP_DEFLATED, compresslevel=SHARD_ZLIB_LEVEL) as zf:
        for key, value in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def load(path: str, tile: int) -> dict[str, np.ndarray]:
    """The shard's arrays, those with the frames' length tiled ``tile`` times."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    n = len(arrays["crops"]) if "crops" in arrays else None
    return {k: np.concatenate([v] * tile) if v.ndim and len(v) == n else v
            for k, v in arrays.items()}


def timed(write: Callable[[io.BytesIO], None], repeats: int) -> tuple[list[float], int]:
    """Seconds of each of ``repeats`` writes to memory, and the archive's bytes."""
    times, size = [], 0
    for _ in range(repeats):
        buf = io.BytesIO()
        t0 = time.perf_counter()
        write(buf)
        times.append(time.perf_counter() - t0)
        size = buf.tell()
    return times, size


def main() -> None:
    args = parse_args()
    arrays = load(args.shard, args.tile)
    raw = sum(v.nbytes for v in arrays.values())
    writers: dict[str, Callable[[io.BytesIO], None]] = {
        "zipfile (before)": lambda f: zipfile_writer(f, arrays)}
    for t in args.threads:
        writers[f"write_npz, {t} thread(s)"] = lambda f, t=t: write_npz(f, arrays, threads=t)
    rows = []
    print(f"{raw / 1e6:.1f} MB of arrays, level {SHARD_ZLIB_LEVEL}, {os.cpu_count()} CPUs")
    print(f"{'writer':<26} {'median s':>9} {'MB/s':>8} {'archive MB':>11}")
    for name, write in writers.items():
        times, size = timed(write, args.repeats)
        med = statistics.median(times)
        rows.append(dict(writer=name, seconds=times, median_s=med, archive_bytes=size))
        print(f"{name:<26} {med:9.3f} {raw / med / 1e6:8.1f} {size / 1e6:11.2f}")
    atomic_write_text(args.out, json.dumps(dict(shard=args.shard, tile=args.tile, raw_bytes=raw,
                                                cpus=os.cpu_count(), rows=rows), indent=2))


if __name__ == "__main__":
    main()
