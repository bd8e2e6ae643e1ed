import io
import os
import signal
import zipfile
import zlib

import numpy as np
import pytest

import dataset.fileio
from dataset.fileio import TMP_PREFIX, atomic_open, atomic_write_text, deferred_sigint, write_zip


def test_a_ctrl_c_during_a_write_lands_after_the_file_is_complete(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(KeyboardInterrupt):
        with atomic_open(target) as fh:
            fh.write(b"first half ")
            os.kill(os.getpid(), signal.SIGINT)
            fh.write(b"second half")
    assert target.read_bytes() == b"first half second half"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_an_error_during_a_write_keeps_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.txt"
    atomic_write_text(target, "old")
    with pytest.raises(ValueError, match="boom"):
        with atomic_open(target, "w") as fh:
            fh.write("new, half written")
            raise ValueError("boom")
    assert target.read_text() == "old"
    assert not any(p.name.startswith(TMP_PREFIX) for p in tmp_path.iterdir())


def test_a_deferred_sigint_goes_to_the_handler_that_was_installed():
    seen = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: seen.append(signum))
    try:
        with deferred_sigint():
            os.kill(os.getpid(), signal.SIGINT)
            assert seen == []
        assert seen == [signal.SIGINT]
    finally:
        signal.signal(signal.SIGINT, previous)


def test_atomic_open_rejects_append_mode(tmp_path):
    with pytest.raises(ValueError, match="mode must be"):
        with atomic_open(tmp_path / "x", "ab"):
            pass


def _members(rng: np.random.Generator) -> dict[str, bytes]:
    return {"empty": b"", "small.npy": b"abc" * 5, "noise": rng.bytes(7000),
            "runs": np.repeat(rng.integers(0, 4, 3000, dtype=np.uint8), 7).tobytes()}


def _zip(members: dict[str, bytes], threads: int, split: int = 1) -> bytes:
    """``members`` written by write_zip, each in ``split`` parts."""
    buf = io.BytesIO()
    parts = {k: [v[i * len(v) // split:(i + 1) * len(v) // split] for i in range(split)]
             for k, v in members.items()}
    write_zip(buf, parts.items(), level=3, threads=threads)
    return buf.getvalue()


def test_write_zip_in_pieces_reads_back_with_zipfile(monkeypatch):
    monkeypatch.setattr(dataset.fileio, "DEFLATE_CHUNK", 1000)  # many pieces per member
    members = _members(np.random.default_rng(0))
    data = _zip(members, threads=3, split=2)
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        assert zf.testzip() is None  # every CRC checks
        assert [i.filename for i in zf.infolist()] == list(members)
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED}
        assert {k: zf.read(k) for k in members} == members
    assert _zip(members, threads=1, split=2) == data  # the bytes do not depend on the threads
    with zipfile.ZipFile(io.BytesIO(_zip(members, threads=2, split=3))) as zf:
        assert {k: zf.read(k) for k in members} == members


def test_write_zip_pieces_cost_almost_nothing_in_size(monkeypatch):
    rng = np.random.default_rng(1)
    payload = np.repeat(rng.integers(0, 16, 400_000, dtype=np.uint8), 3).tobytes()
    whole = len(zlib.compress(payload, 3))
    monkeypatch.setattr(dataset.fileio, "DEFLATE_CHUNK", 100_000)
    assert len(_zip({"a": payload}, threads=2)) < 1.01 * whole + 200


def test_write_zip_writes_zip64_records_where_sizes_need_them(monkeypatch):
    monkeypatch.setattr(dataset.fileio, "_ZIP64_LIMIT", 64)  # as if every size were over 4 GiB
    members = _members(np.random.default_rng(2))
    data = _zip(members, threads=2)
    assert b"PK\x06\x06" in data  # the zip64 end of central directory record
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        assert zf.testzip() is None
        assert {i.filename: i.file_size for i in zf.infolist()} == {
            k: len(v) for k, v in members.items()}
        assert {k: zf.read(k) for k in members} == members
