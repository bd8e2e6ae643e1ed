import os
import signal

import pytest

from dataset.fileio import TMP_PREFIX, atomic_open, atomic_write_text, deferred_sigint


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
