"""``fwm collect`` end to end: usage errors, Ray workers on an embedded cluster, a killed inline
collection resumed, a two-node cluster joined by address, all making the same shards."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dataset.format import open_dataset

EVAL_SET = ("--env", "shapes", "--split", "zero_shot", "--tasks", "1b1r", "--policy", "optimal",
            "--episodes", "2", "--shard-episodes", "1", "--worlds", "2", "--seed", "5")
"""Two one-episode shards of a two-action task: the cheapest real collection with a shard to
interrupt and one job for each of two workers."""


def _fwm(*args: str, timeout: int = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fwm", *args], capture_output=True, text=True,
                          timeout=timeout)


def _shards(path: Path) -> list[tuple[int, str, int]]:
    return [(s["index"], s["sha256"], s["frames"])
            for s in json.loads((path / "manifest.json").read_text())["shards"]]


def _collect_until_a_shard_is_written(out: Path) -> subprocess.Popen:
    """Start ``fwm collect EVAL_SET --out OUT``; return it, still running, once a shard is in."""
    proc = subprocess.Popen([sys.executable, "-m", "fwm", "collect", *EVAL_SET, "--out",
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if (out / "manifest.json").exists() and _shards(out):
            break
        time.sleep(0.2)
    assert proc.poll() is None, "finished before a shard could be interrupted"
    return proc


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    """EVAL_SET collected in one go by two Ray workers on an embedded cluster: the reference
    that the inline, the resumed and the joined-cluster runs must match shard for shard."""
    out = tmp_path_factory.mktemp("collect") / "full"
    proc = _fwm("collect", *EVAL_SET, "--workers", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 episodes" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["inline"] is False and summary["run"]["devices"] == ["cpu", "cpu"]
    assert summary["run"]["cluster"]["embedded"] is True
    return out


@pytest.mark.parametrize(("args", "needle"), [
    (("--env", "blocks", "--transitions", "2"), "unknown env"),
    (("--transitions", "2", "--tasks", "wall"), "not in the cubes train tasks"),
    (("--examples", "2"), "--ranking"),
    (("--ranking", "--transitions", "2"), "--examples"),
    (("--transitions", "4", "--shard-episodes", "2"), "--shard-episodes"),
    (("--policy", "optimal", "--transitions", "4"), "--episodes"),
    (("--transitions", "2", "--workers", "0"), "workers"),
    (("--transitions", "2", "--device", "cuda:7"), "cuda"),
    (("--transitions", "2", "--resume", "--overwrite"), "not allowed with"),
])
def test_usage_errors(fwm, tmp_path, args, needle):
    proc = fwm("collect", *args, "--out", tmp_path / "o")
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert needle in proc.stderr and proc.stderr.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_existing_dataset_is_kept_unless_overwrite_or_resume(fwm, uninterrupted):
    before = _shards(uninterrupted)
    proc = fwm("collect", *EVAL_SET, "--out", uninterrupted)
    assert proc.returncode == 2 and "--overwrite" in proc.stderr
    other = [a if a != "5" else "6" for a in EVAL_SET]
    proc = fwm("collect", *other, "--out", uninterrupted, "--resume")
    assert proc.returncode == 2 and "config.seed" in proc.stderr
    assert _shards(uninterrupted) == before
    done = fwm("collect", *EVAL_SET, "--out", uninterrupted, "--resume")
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads((uninterrupted / "summary.json").read_text())["shards"]["skipped"] == 2


def test_killed_collection_resumes_to_the_same_dataset(uninterrupted, tmp_path):
    out = tmp_path / "killed"
    proc = _collect_until_a_shard_is_written(out)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(_shards(out)) == 1
    resumed = _fwm("collect", *EVAL_SET, "--out", str(out), "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert _shards(out) == _shards(uninterrupted)  # inline here, on Ray there
    a, b = open_dataset(out), open_dataset(uninterrupted)
    assert a.manifest["counts"] == b.manifest["counts"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["inline"] is True
    assert summary["shards"]["skipped"] + summary["shards"]["this_run"] == 2


def test_a_two_node_cluster_joined_by_address_makes_the_same_shards(uninterrupted, tmp_path):
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        out, address = tmp_path / "two_nodes", cluster.address
        proc = _fwm("collect", *EVAL_SET, "--workers", "2", "--address", address,
                    "--out", str(out))
        assert proc.returncode == 0, proc.stderr[-3000:]
    finally:
        cluster.shutdown()
    joined = json.loads((out / "summary.json").read_text())["run"]["cluster"]
    assert joined["embedded"] is False and joined["address"] == address
    assert joined["nodes"] == 2 and joined["resources"]["CPU"] == 2.0
    assert _shards(out) == _shards(uninterrupted)


def test_ctrl_c_keeps_finished_shards_and_says_so(tmp_path):
    out = tmp_path / "interrupted"
    proc = _collect_until_a_shard_is_written(out)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True
    assert summary["shards"]["done"] == len(_shards(out)) >= 1
    open_dataset(out)  # what was written is a valid dataset
