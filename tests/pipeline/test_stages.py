"""``fwm pipeline`` end to end on a micro preset (real physics, training, planning; 10-30 s
on the 2-core machine): every step runs once, a second run skips all of them, a changed
setting reruns its step and the steps that read it (and no other), an interrupted output is
resumed, and the report holds every table and picture (parsed; in headless Chromium in the
slow tier when it is installed). The ``tiny`` preset itself is in ``test_tiny.py`` (slow).
"""

import json
import shutil
import time
from html.parser import HTMLParser
from pathlib import Path

import pytest

from pipeline.config import load_preset, resolve
from pipeline.stages import RESUME, RUN, SKIP, build_steps, load_status, schedule

MICRO = """
version = 1
description = "micro: one of everything"
[run]
env = "cubes"
workers = 1
[collect]
transitions = 8
worlds = 2
[train]
ensemble = 2
epochs = 1
batch_size = 4
heads_epochs = 1
[train.model]
latent_dim = 8
hidden_dim = 32
[evaluate]
splits = ["train"]
episodes = 1
examples = 1
worlds = 1
[evaluate.ranking]
eps = [0.08]
candidates = 2
[delta]
deltas = [0.1, 0.5]
episodes = 1
[plan]
tasks = ["stack4"]
episodes = 1
worlds = 1
grid = 4
max_actions = 1
gifs = 1
[report]
views = 1
positions = 1
"""
STEPS = ["collect", "train", "eval_train", "ranking_train", "evaluate", "delta", "plan",
         "report"]


@pytest.fixture(scope="module")
def micro(tmp_path_factory):
    """A finished micro pipeline run: (preset file, run directory, first invocation's wall s)."""
    from fwm.cli import main

    root = tmp_path_factory.mktemp("pipeline")
    preset = root / "micro.toml"
    preset.write_text(MICRO)
    run = root / "run"
    start = time.perf_counter()
    assert main(["pipeline", "--preset", str(preset), "--out", str(run)]) == 0
    return preset, run, time.perf_counter() - start


def _actions(preset, run, *overrides):
    steps = build_steps(resolve(load_preset(str(preset), list(overrides)), run))
    return schedule(steps, load_status(run))


def _copy(micro, tmp_path):
    preset, run, _ = micro
    shutil.copytree(run, tmp_path / "run")
    return preset, tmp_path / "run"


def test_every_step_ran_and_finished(micro):
    _, run, wall = micro
    status = load_status(run)
    assert list(status) == STEPS and all(status[s]["done"] for s in STEPS)
    resolved = json.loads((run / "pipeline.json").read_text())
    assert resolved["preset"] == "micro" and list(resolved["steps"]) == STEPS
    assert (run / "model" / "metrics.json").is_file() and (run / "plan" / "summary.json").is_file()
    print(f"micro pipeline: {wall:.0f} s")


def test_a_second_run_skips_every_step_and_touches_nothing(fwm, micro, tmp_path):
    """(In a copy of the run at another path: finished outputs of a moved run still count.)"""
    preset, run = _copy(micro, tmp_path)
    assert set(_actions(preset, run).values()) == {SKIP}
    watched = [run / "data" / "train" / "manifest.json", run / "model" / "checkpoints" /
               "group_000.pt", run / "model" / "metrics.json", run / "plan" / "summary.json",
               run / "report" / "index.html"]
    before = [p.stat().st_mtime_ns for p in watched]
    result = fwm("pipeline", "--preset", preset, "--out", run)
    assert result.returncode == 0 and "ran nothing" in result.stdout
    assert [p.stat().st_mtime_ns for p in watched] == before


def test_a_changed_setting_reruns_its_step_and_what_reads_it(micro):
    preset, run, _ = micro
    searched = {"delta": RUN, "plan": RUN, "report": RUN}
    assert _actions(preset, run, "plan.grid=5") == {**dict.fromkeys(STEPS, SKIP), **searched}
    assert _actions(preset, run, "plan.episodes=2") == {
        **dict.fromkeys(STEPS, SKIP), "plan": RUN, "report": RUN}  # the search sets its own
    assert _actions(preset, run, "delta.deltas=[0.1, 0.3]") == {
        **dict.fromkeys(STEPS, SKIP), **searched}
    assert _actions(preset, run, "train.lr=1e-3") == {
        **dict.fromkeys(STEPS, SKIP), "train": RUN, "evaluate": RUN, **searched}
    # more epochs continue the training run (fwm train --resume), the readers rerun
    assert _actions(preset, run, "train.epochs=2") == {
        **dict.fromkeys(STEPS, SKIP), "train": RESUME, "evaluate": RUN, **searched}
    assert _actions(preset, run, "evaluate.episodes=2") == {
        **dict.fromkeys(STEPS, SKIP), "eval_train": RUN, "evaluate": RUN, "report": RUN}
    assert _actions(preset, run, "collect.seed=1") == {
        **dict.fromkeys(STEPS, RUN), "eval_train": SKIP, "ranking_train": SKIP}
    assert _actions(preset, run, "report.views=2") == {**dict.fromkeys(STEPS, SKIP),
                                                       "report": RUN}
    assert _actions(preset, run, "run.workers=2") == dict.fromkeys(STEPS, SKIP)


def test_the_delta_search_sets_the_plans_delta(micro):
    """The δ search plans stack4 at every δ, stores the best in the training run's
    planning.json, and the plan step (no plan.delta) plans with it."""
    _, run, _ = micro
    search = json.loads((run / "delta" / "summary.json").read_text())
    assert [r["delta"] for r in search["rows"]] == [0.1, 0.5]
    assert all(r["episodes"] == 1 for r in search["rows"])
    assert search["best"] in (0.1, 0.5) and not search["interrupted"]
    stored = json.loads((run / "model" / "planning.json").read_text())
    assert stored["delta"] == search["best"] and stored["task"] == "stack4"
    assert json.loads((run / "plan" / "summary.json").read_text())["delta"] == search["best"]


def test_a_rerun_step_reruns_its_readers_in_the_run(fwm, micro, tmp_path):
    preset, run = _copy(micro, tmp_path)
    metrics = (run / "model" / "metrics.json").stat().st_mtime_ns
    gif = run / "plan" / "episodes.gif"
    result = fwm("pipeline", "--preset", preset, "--out", run, "plan.grid=5")
    assert result.returncode == 0 and "ran delta, plan, report in" in result.stdout
    assert json.loads((run / "plan" / "config.json").read_text())["grid"] == 5
    assert (run / "model" / "metrics.json").stat().st_mtime_ns == metrics and gif.is_file()
    assert load_status(run)["plan"]["done"]
    assert set(_actions(preset, run, "plan.grid=5").values()) == {SKIP}


class _Page(HTMLParser):
    """Tables, images and headings of a page."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.tables = 0
        self.headings: list[str] = []
        self._in_h2 = False

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.images.append(dict(attrs)["src"])
        self.tables += tag == "table"
        self._in_h2 = tag == "h2"

    def handle_data(self, data):
        if self._in_h2:
            self.headings.append(data)
            self._in_h2 = False


def test_report_holds_every_table_and_picture(micro):
    _, run, _ = micro
    report = run / "report"
    page = _Page()
    page.feed((report / "index.html").read_text())
    for heading in ("Does it learn?", "Table 2: offline evaluation", "Training curves",
                    "What the model sees", "Decoded against true block positions",
                    "Table 3: planning", "Time per step", "Configuration"):
        assert heading in page.headings
    assert {"training_curves.png", "camera_views.png", "positions.png",
            "table2/hits_at_1_vs_eps.png", "final_states.png", "heatmap.png"} <= set(page.images)
    assert {"episode_success.gif", "episode_failure.gif"} & set(page.images)
    for src in page.images:
        assert (report / src).stat().st_size > 0, src
        assert not src.startswith(("http", "/"))
    # learning numbers, Table 2 with the paper's rows, details, per eps, Table 3 and Table 1
    assert page.tables >= 8  # and the δ search
    text = (report / "index.html").read_text()
    assert "paper: FWM (ours)" in text and "1.27 ± 0.33" in text  # the paper's Table 2
    assert "95.0 ±0.0" in text  # the paper's Table 3
    search = json.loads((run / "delta" / "summary.json").read_text())
    assert "δ search" in text and f"The plan step used δ = {search['best']:g}" in text


def test_unknown_inputs_rerun_and_a_moved_partial_output_is_made_anew(micro, tmp_path):
    preset, run = _copy(micro, tmp_path)
    status = json.loads((run / "status.json").read_text())
    del status["steps"]["evaluate"]  # unknown inputs: what was it made from?
    del status["steps"]["collect"]  # a dataset: its own config decides
    (run / "status.json").write_text(json.dumps(status))
    next((run / "plan" / "shards").rglob("*.json")).unlink()
    # fwm plan --resume continues a plan run only where it was made: in a moved RUN it reruns
    assert _actions(preset, run) == {**dict.fromkeys(STEPS, SKIP), "evaluate": RUN,
                                     "plan": RUN, "report": RUN}


def test_an_interrupted_step_is_resumed(fwm, micro):
    """(Last: it changes the shared run.) A plan run that lost a shard resumes, making only
    that shard; the report is remade."""
    preset, run, _ = micro
    shard = next((run / "plan" / "shards").rglob("*.json"))
    record = shard.read_text()
    shard.unlink()
    (run / "report" / "positions.png").unlink()
    assert _actions(preset, run) == {**dict.fromkeys(STEPS, SKIP), "plan": RESUME,
                                     "report": RUN}
    result = fwm("pipeline", "--preset", preset, "--out", run)
    assert result.returncode == 0 and "ran plan, report in" in result.stdout
    assert json.loads(shard.read_text())["episodes"] == json.loads(record)["episodes"]
    assert set(_actions(preset, run).values()) == {SKIP}


@pytest.mark.slow
@pytest.mark.skipif(not any(map(shutil.which, ("chromium", "chromium-browser", "google-chrome"))),
                    reason="no chromium installed")
def test_report_renders_in_headless_chromium(micro, tmp_path):
    """benchmarks/report_browser_check.py: every image decodes, every table is there."""
    import subprocess
    import sys

    _, run, _ = micro
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "report_browser_check.py"
    done = subprocess.run([sys.executable, str(script), str(run / "report" / "index.html"),
                           "--screenshot", str(tmp_path / "report.png")],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "FAIL" not in done.stdout, done.stdout + done.stderr
