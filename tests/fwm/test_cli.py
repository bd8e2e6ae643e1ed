"""``fwm sim rollout``: a real episode in a subprocess (summary, pictures, states that replay
in MuJoCo C, the same steps for the same seed), bad input and kept output in this process."""

from __future__ import annotations

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest


def _fwm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fwm", *args], capture_output=True,
                          text=True, timeout=900)


def test_rollout_writes_summary_pictures_and_replayable_states(fwm, tmp_path):
    out = tmp_path / "run"
    proc = _fwm("sim", "rollout", "--env", "cubes", "--task", "stack4", "--policy", "optimal",
                "--episodes", "1", "--worlds", "1", "--out", str(out), "--save-states")
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 1 and summary["success_rate"] == 1.0
    assert summary["physics_steps_per_primitive"] <= 600
    assert json.loads((out / "config.json").read_text())["task"] == "stack4"
    png = (out / "episode_00000_views.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    model = mujoco.MjModel.from_xml_path(str(out / "model.xml"))
    qpos = np.load(out / "states" / "episode_00000.npz")["qpos"]
    actions = summary["per_episode"][0]["actions"]
    assert qpos.shape == (1 + actions * summary["physics_steps_per_primitive"], model.nq)
    data = mujoco.MjData(model)
    data.qpos[:] = qpos[-1]
    mujoco.mj_kinematics(model, data)
    heights = sorted(data.xpos[model.body(f"obj{k}").id][2] for k in range(6))
    assert heights[-1] > 0.09  # the top of a 4-stack stands at ~10.5 cm

    # The same seed on the CPU gives the same episode, step for step (here in this process).
    again = tmp_path / "again"
    proc = fwm("sim", "rollout", "--env", "cubes", "--task", "stack4", "--policy", "optimal",
               "--episodes", "1", "--worlds", "1", "--out", again, "--save-states",
               "--images", "0")
    assert proc.returncode == 0, proc.stderr[-2000:]
    np.testing.assert_array_equal(np.load(again / "states" / "episode_00000.npz")["qpos"], qpos)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--env", "blocks"), "unknown env"),
        (("--task", "tower9"), "tower9"),
        (("--policy", "clever"), "unknown policy"),
        (("--episodes", "0"), "--episodes"),
        (("--worlds", "-3"), "--worlds"),
        (("--device", "cuda:7"), "cuda"),
        (("--episodes", "many"), "invalid int"),
    ],
)
def test_bad_input_gives_one_line_and_exit_code_2(fwm, tmp_path, args, needle):
    proc = fwm("sim", "rollout", "--out", tmp_path / "x", *args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], proc.stderr
    assert not (tmp_path / "x").exists()


def test_existing_output_is_not_overwritten(fwm, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    proc = fwm("sim", "rollout", "--out", out)
    assert proc.returncode == 2 and "exists" in proc.stderr
    assert (out / "keep.txt").read_text() == "precious"


@pytest.mark.parametrize(("args", "needle"), [(("--envs", "cube"), "envs must be among"),
                                              (("--arch", "sm90"), "invalid int")])
def test_sim_kernels_bad_input_gives_one_line_and_exit_code_2(fwm, args, needle):
    proc = fwm("sim", "kernels", *args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], proc.stderr
