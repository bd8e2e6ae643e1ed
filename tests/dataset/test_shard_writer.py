"""The collection driver's background shard writer (dataset.collect.ShardWriter): shards are
written off the driver's thread, in arrival order, at most WRITE_QUEUE waiting, and an error
of a write reaches the driver."""

import threading
import time

import pytest

from dataset.collect import WRITE_QUEUE, ShardWriter
from dataset.format import DatasetError


def test_writes_run_in_order_on_another_thread_and_close_waits():
    seen: list[tuple[int, str]] = []

    def write(result: dict) -> None:
        time.sleep(0.02)
        seen.append((result["index"], threading.current_thread().name))

    w = ShardWriter(write)
    for i in range(5):
        w.submit({"index": i})
    w.close()
    assert [i for i, _ in seen] == list(range(5))
    assert all(name.startswith("fwm-shard-writer") for _, name in seen)


def test_the_driver_waits_only_when_the_queue_is_full():
    release = threading.Event()
    w = ShardWriter(lambda result: release.wait(5))
    t0 = time.perf_counter()
    for i in range(WRITE_QUEUE):
        w.submit({"index": i})
    assert time.perf_counter() - t0 < 1.0  # returned while the writes were still blocked
    blocked = threading.Thread(target=w.submit, args=({"index": WRITE_QUEUE},))
    blocked.start()
    blocked.join(0.2)
    assert blocked.is_alive()  # a third shard waits for a free slot
    release.set()
    blocked.join(5)
    w.close()


def test_a_failed_write_is_raised_to_the_driver():
    def write(result: dict) -> None:
        raise DatasetError(f"shard {result['index']} is already there")

    w = ShardWriter(write)
    w.submit({"index": 0})
    with pytest.raises(DatasetError, match="shard 0"):
        time.sleep(0.1)
        w.submit({"index": 1})
    with pytest.raises(DatasetError, match="shard 0"):
        w.close()
