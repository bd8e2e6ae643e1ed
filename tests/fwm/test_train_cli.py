"""``fwm train | evaluate | report`` end to end on data made with ``fwm collect``: Ray workers
with a killed-and-retried worker, Ctrl-C and resume, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import cv2
import pytest
import torch

SMALL = ("--ensemble", "2", "--epochs", "2", "--batch-size", "16", "--latent-dim", "8",
         "--hidden-dim", "32", "--heads-epochs", "1", "--val-fraction", "0.2")


def _fwm(*args: str, env: dict | None = None, timeout: float = 900,
         ) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fwm", *args], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


@pytest.fixture(scope="module")
def data(train_set, ranking_set):
    """The session's shared datasets (tests/conftest.py)."""
    return {"train": train_set, "ranking_zero_shot": ranking_set}


def _model_state(run, group):
    return torch.load(run / "checkpoints" / f"group_{group:03d}.pt", weights_only=True)


def test_train_on_ray_with_a_killed_worker_then_evaluate_and_report(fwm, data, tmp_path):
    run = tmp_path / "run"
    proc = _fwm("train", "--data", str(data["train"]), "--workers", "2", *SMALL,
                "--out", str(run), env={"FWM_FAULT_EXIT": "1:1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "latent 8 per object" in proc.stdout
    # group 1's worker exited hard after its epoch-1 checkpoint and was re-run from it
    assert (run / "checkpoints" / ".fault-injected-group_001").exists()
    config = json.loads((run / "config.json").read_text())
    assert config["groups"] == [[0], [1]] and config["train"]["workers"] == 2
    # ... ending exactly where an uninterrupted run on Ray ends
    ref = tmp_path / "ref"
    proc = _fwm("train", "--data", str(data["train"]), "--workers", "2", *SMALL,
                "--out", str(ref))
    assert proc.returncode == 0, proc.stderr[-3000:]
    for g in (0, 1):
        a, b = _model_state(run, g), _model_state(ref, g)
        assert (a["epoch"], a["heads_epoch"]) == (2, 1) == (b["epoch"], b["heads_epoch"])
        for name, value in b["model"].items():
            torch.testing.assert_close(a["model"][name], value, rtol=0, atol=1e-6, msg=name)
    for m in (0, 1):
        assert list((run / "tensorboard" / f"member_{m:03d}").glob("events.out.tfevents.*"))

    proc = fwm("evaluate", run, "--data", *data.values())
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "train: RMSE t=0" in proc.stdout and "zero_shot: Hits@1" in proc.stdout
    metrics = json.loads((run / "metrics.json").read_text())
    assert set(metrics["summary"]) == {"train", "zero_shot"}
    assert "hits_at_1" in metrics["summary"]["zero_shot"]
    proc = fwm("evaluate", run, "--data", data["train"])
    assert proc.returncode == 2 and "--overwrite" in proc.stderr

    rep = tmp_path / "report"
    proc = fwm("report", run, "--out", rep)
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = (rep / "table.md").read_text()
    assert "| **FWM (ours)** |" in table and "Zero-Shot Hits@1 (%)" in table
    png = cv2.imread(str(rep / "hits_at_1_vs_eps.png"))
    assert png is not None and png.shape[2] == 3

    # bad resumes and evaluations of this run
    for args, needle in [
        (("train", "--out", str(run), "--resume", "--lr", "0.1"), "cannot resume"),
        (("train", "--out", str(run), "--data", str(data["train"])), "not empty"),
        (("evaluate", str(run), "--data", str(tmp_path / "nope")), "does not exist"),
        (("evaluate", str(tmp_path), "--data", str(data["train"])), "not a training run"),
        (("report", str(data["train"]), "--out", str(tmp_path / "r2")), "no metrics.json"),
    ]:
        proc = fwm(*args)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], proc.stderr


def test_ctrl_c_keeps_the_last_epoch_and_resume_finishes(data, tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "fwm", "train", "--data", str(data["train"]), *SMALL,
           "--epochs", "1000", "--out", str(run)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ckpt = run / "checkpoints" / "group_000.pt"
    deadline = time.monotonic() + 600
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err[-2000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["interrupted"]
    done = torch.load(ckpt, weights_only=True)["epoch"]
    assert 1 <= done < 1000
    proc = _fwm("train", "--out", str(run), "--resume", "--epochs", str(done + 1))
    assert proc.returncode == 0, proc.stderr[-2000:]
    state = torch.load(ckpt, weights_only=True)
    assert (state["epoch"], state["heads_epoch"]) == (done + 1, 1)
    assert json.loads((run / "config.json").read_text())["train"]["epochs"] == done + 1


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--ablation", "bogus"), "--ablation: invalid choice"),
        (("--batch-size", "100000"), "fewer than one batch"),
        (("--ensemble", "0"), "ensemble must be >= 1"),
        (("--device", "cuda:3"), "cuda"),
        (("--val-fraction", "1.5"), "val_fraction"),
        (("--dtype", "float16"), "--dtype"),
        (("--margin", "-1"), "margin must be > 0"),
    ],
)
def test_bad_training_input_gives_one_line_and_exit_code_2(fwm, data, tmp_path, args, needle):
    out = tmp_path / "x"
    proc = fwm("train", "--data", data["train"], "--out", out, *args)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], proc.stderr
    assert not (out / "checkpoints").exists()


def test_help_shows_each_default_from_the_config(fwm):
    proc = fwm("train", "--help")
    assert proc.returncode == 0
    text = " ".join(proc.stdout.split())
    for needle in ("training epochs (default 200)",
                   "Adam learning rate (the peak one with a schedule) (default 5e-05)",
                   "(one of constant, cosine) (default constant)",
                   "latent size per object (default 32)", "(default 0.05)",
                   "latent distances is 2σ²γ) (default 16.0)"):
        assert needle in text, needle
    assert "--inline" not in text


def test_model_options_reach_the_model_config(tmp_path):
    from fwm.cli import build_parser
    from fwm.commands.train import _train_config

    args = build_parser().parse_args(["train", "--data", str(tmp_path), "--out",
                                      str(tmp_path / "r"), "--margin", "4", "--latent-dim", "16"])
    assert _train_config(args).model == {"latent_dim": 16, "margin": 4.0}


def test_missing_data_and_nothing_to_resume(fwm, tmp_path):
    for args, needle in [(("train", "--out", tmp_path / "a"), "data is required"),
                         (("train", "--out", tmp_path / "b", "--resume"), "nothing to resume")]:
        proc = fwm(*args)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], proc.stderr
