"""``fwm plan``: bad input (one line, exit 2, nothing written over), a trained run's closed
loop end to end, resume after an interruption, and states that replay in MuJoCo C."""

import json

import mujoco
import numpy as np
import pytest

import planning.evaluate as evaluate
from fwm.cli import main


def _plan(capsys, *args):
    code = main(["plan", *map(str, args)])
    return code, capsys.readouterr()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("oracle", "--tasks", "tower9"), "unknown cubes task 'tower9'"),
        (("oracle", "--env", "shapes", "--tasks", "1l1l1l1r"), "cannot build '1l1l1l1r'"),
        (("oracle", "--env", "shapes", "--tasks", "2x"), "unknown shapes task '2x'"),
        (("{tmp}/nothing",), "not a training run"),
        (("{run}", "--members", "4"), "exceeds the ensemble's 3 members"),
        (("{run}", "--members", "0", "7"), "distinct indices"),
        (("{run}", "--env", "shapes"), "trained on env 'cubes' with 6 objects"),
        (("{unfinished}",), "unfinished"),
        (("{run}", "--memory-budget", "1000"), "memory budget 1000 bytes cannot hold"),
        (("oracle", "--grid", "1"), "grid must be >= 2"),
        (("oracle", "--failed-pick-radius", "-0.01"), "failed_pick_radius must be >= 0"),
        (("oracle", "--episodes", "0"), "--episodes"),
        (("oracle", "--workers", "2", "--grid-workers", "2"), "cannot both exceed 1"),
        (("oracle", "--device", "cuda:7"), "cuda"),
        (("oracle", "--heuristic", "dream"), "invalid choice"),
    ],
)
def test_bad_input_gives_one_line_and_exit_code_2(tmp_path, capsys, fake_run, args, needle):
    run, unfinished = tmp_path / "run", tmp_path / "unfinished"
    fake_run(run, nobj=6)
    fake_run(unfinished, nobj=6, epoch=0)
    args = [a.format(tmp=tmp_path, run=run, unfinished=unfinished) for a in args]
    code, cap = _plan(capsys, *args, "--out", tmp_path / "out")
    lines = cap.err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and needle in lines[0], cap.err
    assert not (tmp_path / "out").exists()


def test_existing_output_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    code, cap = _plan(capsys, "oracle", "--out", out)
    assert code == 2 and "exists and is not empty" in cap.err
    code, cap = _plan(capsys, "oracle", "--out", out, "--resume")
    assert code == 2 and "no config.json" in cap.err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_trained_run_plans_from_images(tmp_path, capsys, fake_run):
    """A (random) trained ensemble plans from the factored observation: one world, one
    action, 2 of its 3 members; records carry values and the members' disagreement."""
    run = tmp_path / "run"
    fake_run(run, nobj=6)
    (run / "planning.json").write_text(json.dumps({"delta": 0.4}))
    out = tmp_path / "out"
    code, cap = _plan(capsys, run, "--episodes", "1", "--worlds", "1", "--max-actions", "1",
                      "--grid", "10", "--members", "2", "--out", out, "--gifs", "1")
    assert code == 0, cap.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["delta"] == 0.4 and summary["member_count"] == 2
    (ep,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert ep["reason"] in ("budget", "success", "unstable", "not_at_rest")
    assert ep["actions"] == 1 and len(ep["heuristic"]) == 1 and ep["disagreement"][0] >= 0.0
    for name in ("episodes.gif", "final_states.png", "heatmap.png", "config.json"):
        assert (out / name).stat().st_size > 0

    assert main(["plan-report", str(out), "--out", str(tmp_path / "report")]) == 0
    text = (tmp_path / "report" / "planning.md").read_text()
    assert "| run | FWM-H | 2 |" in text and "| paper | FWM-H | 20 | 95.0 ±0.0 |" in text
    assert "| stack4 | train |" in text


@pytest.mark.slow
def test_interrupted_run_resumes_and_states_replay_in_mujoco(tmp_path, capsys, monkeypatch):
    """(~1-2 min on 2 CPU cores.) Two one-world shards of oracle stack4: Ctrl-C during the
    second keeps the first; --resume plans only the second; its states replay in MuJoCo C."""
    out = tmp_path / "out"
    args = ("oracle", "--tasks", "stack4", "--episodes", "2", "--worlds", "1", "--grid", "50",
            "--save-states", "--out", out)
    real = evaluate.run_shard
    calls = []

    def interrupt_second(job, spec, decider=None):
        calls.append(job.shard.index)
        if job.shard.index == 1:
            raise KeyboardInterrupt
        return real(job, spec, decider)

    monkeypatch.setattr(evaluate, "run_shard", interrupt_second)
    code, _ = _plan(capsys, *args)
    assert code == 130 and calls == [0, 1]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["episodes"] == 1
    first = (out / "shards" / "stack4" / "0000.json").read_text()

    monkeypatch.setattr(evaluate, "run_shard", lambda job, spec, decider=None: (
        calls.append(job.shard.index), real(job, spec, decider))[1])
    code, cap = _plan(capsys, *args, "--resume")
    assert code == 0, cap.err
    assert calls == [0, 1, 1] and (out / "shards" / "stack4" / "0000.json").read_text() == first
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 2 and not summary["interrupted"]
    task = summary["tasks"]["stack4"]
    assert task["successes"] >= 1, task

    episodes = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [e["episode"] for e in episodes] == [0, 1]
    ep = next(e for e in episodes if e["success"])
    model = mujoco.MjModel.from_xml_path(str(out / "model.xml"))
    qpos = np.load(out / "states" / "stack4" / f"episode_{ep['episode']:05d}.npz")["qpos"]
    assert qpos.shape == (1 + ep["actions"] * 480, model.nq)
    data = mujoco.MjData(model)
    data.qpos[:] = qpos[-1]
    mujoco.mj_kinematics(model, data)
    replayed = np.array([data.xpos[model.body(f"obj{k}").id] for k in range(6)])
    np.testing.assert_allclose(replayed, np.asarray(ep["final_positions"]), atol=0.003)
    assert np.sort(replayed[:, 2])[-1] > 0.09  # the top of the 4-stack
