"""``fwm pipeline`` config: the shipped presets, overrides checked against the stage
dataclasses, and bad input (one line, exit 2, nothing written)."""

import json
import tomllib
from pathlib import Path

import pytest

from pipeline.config import (
    PRESET_DIR,
    load_preset,
    preset_names,
    resolve,
    resolved_json,
    step_configs,
)
from sim.config import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def test_shipped_presets_are_versioned_and_resolve(tmp_path):
    assert {"tiny", "cubes-paper", "shapes-paper", "cluster"} <= set(preset_names())
    for name in preset_names():
        cfg = load_preset(name)
        assert isinstance(cfg.version, int) and cfg.version >= 1 and cfg.description
        # the GPU presets are checked by every library's validation on the CPU
        steps = resolve(load_preset(name, ["run.device=cpu"]), tmp_path / name)
        searched = ["delta"] if name != "tiny" else []  # the GPU presets search δ
        assert list(steps) == ["collect", "train", "eval_train", "eval_zero_shot",
                               "ranking_train", "ranking_zero_shot", "evaluate", *searched,
                               "plan", "report"]
        if searched:
            assert steps["delta"].plan == steps["plan"] and steps["delta"].search.deltas
        assert steps["collect"].env == steps["plan"].env == cfg.settings["run"]["env"]
        assert steps["train"].data == steps["collect"].out
        assert set(steps["evaluate"].data) == {steps[n].out for n in steps
                                               if n.startswith(("eval_", "ranking_"))}
    assert not list(tmp_path.iterdir()), "resolving wrote files"


def test_presets_are_package_data():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "pipeline*" in project["packages"]["find"]["include"]
    assert project["package-data"]["pipeline"] == ["presets/*.toml"]
    assert PRESET_DIR == ROOT / "pipeline" / "presets"


def test_cluster_preset_runs_on_ray_gpu_workers():
    steps = step_configs(load_preset("cluster"), "RUN")
    for name in ("collect", "train", "plan"):
        assert steps[name].device == "cuda" and steps[name].workers > 1
        assert steps[name].address == "auto"


def test_overrides_are_typed_and_reach_their_step(tmp_path):
    cfg = load_preset("tiny", ["collect.transitions=800", "train.epochs=3",
                               "train.model.latent_dim=16", "plan.tasks=stack4,wall",
                               "evaluate.ranking.eps=[0.02, 0.04]", "run.seed=5",
                               "plan.delta=0.3", "plan.members=none", "run.device=cpu"])
    steps = resolve(cfg, tmp_path / "run")
    assert steps["collect"].transitions == 800 and steps["collect"].seed == 5
    assert steps["train"].epochs == 3 and steps["train"].model == {"latent_dim": 16}
    assert steps["plan"].tasks == ("stack4", "wall") and steps["plan"].delta == 0.3
    assert steps["ranking_train"].eps == (0.02, 0.04)
    assert steps["eval_train"].seed == 6 and steps["ranking_zero_shot"].seed == 9
    assert steps["collect"].shard_size is not None  # filled in by the collection's validation
    resolved = resolved_json(cfg, tmp_path / "run", steps)
    assert json.loads(json.dumps(resolved))["steps"]["train"]["epochs"] == 3


def test_list_items_are_toml_values(tmp_path):
    steps = resolve(load_preset("tiny", ["delta.deltas=0.02,0.05", "plan.tasks=stack4,wall"]),
                    tmp_path / "run")
    assert steps["delta"].search.deltas == (0.02, 0.05)
    assert steps["plan"].tasks == ("stack4", "wall")


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        (["collect.nosuch=1"], "unknown setting collect.nosuch; collect settings:"),
        (["nosuch.x=1"], "unknown section 'nosuch'"),
        (["collect.out=elsewhere"], "collect.out is set by the pipeline"),
        (["plan.model=oracle"], "plan.model is set by the pipeline"),
        (["evaluate.ranking.split=train"], "evaluate.ranking.split is set by the pipeline"),
        (["train.epochs=many"], "train.epochs must be an integer, got 'many'"),
        (["train.lr=true"], "train.lr must be a number"),
        (["train.model.depth=3"], "unknown setting train.model.depth"),
        (["collect.transitions"], "must be section.key=value"),
        (["epochs=3"], "must be section.key"),
    ],
)
def test_bad_override_is_refused(overrides, needle):
    with pytest.raises(ConfigError, match=None) as err:
        load_preset("tiny", overrides)
    assert needle in str(err.value)


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        (["collect.worlds=0"], "collect: worlds must be >= 1"),
        (["plan.tasks=tower9"], "plan: unknown cubes task 'tower9'"),
        (["evaluate.splits=train,test"], "evaluate.splits must be among"),
        (["train.device=cuda:7"], "train:"),
    ],
)
def test_settings_are_validated_by_the_libraries(tmp_path, overrides, needle):
    with pytest.raises(ConfigError) as err:
        resolve(load_preset("tiny", overrides), tmp_path / "run")
    assert needle in str(err.value)


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file()}


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--preset", "nosuch"], "unknown preset 'nosuch'; choose one of"),
        (["--preset", "tiny", "train.nosuch=1"], "unknown setting train.nosuch"),
        (["--preset", "tiny", "collect.worlds=0"], "collect: worlds must be >= 1"),
        (["--preset", "tiny", "--workers", "zero"], "run.workers must be an integer"),
    ],
)
def test_bad_input_gives_one_line_exit_2_and_writes_nothing(fwm, tmp_path, args, needle):
    out = tmp_path / "run"
    result = fwm("pipeline", *args, "--out", out)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and needle in result.stderr
    assert not out.exists()


def test_a_run_of_another_preset_or_no_run_is_refused_untouched(fwm, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "pipeline.json").write_text(json.dumps({"preset": "cubes-paper"}))
    (other / "status.json").write_text("{}")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    for run, needle in ((other, "was made by preset 'cubes-paper', not 'tiny'"),
                        (foreign, "is not a fwm pipeline run")):
        before = _tree(run)
        result = fwm("pipeline", "--preset", "tiny", "--out", run)
        assert result.returncode == 2 and needle in result.stderr
        assert result.stderr.strip().count("\n") == 0
        assert _tree(run) == before


def test_print_config_prints_the_resolved_config_and_writes_nothing(fwm, tmp_path):
    out = tmp_path / "run"
    result = fwm("pipeline", "--preset", "tiny", "--out", out, "train.epochs=3",
                 "--print-config")
    assert result.returncode == 0 and not out.exists()
    resolved = json.loads(result.stdout)
    assert resolved["preset"] == "tiny" and resolved["version"] >= 1
    assert resolved["settings"]["train"]["epochs"] == 3
    assert resolved["steps"]["train"]["epochs"] == 3
    assert resolved["steps"]["train"]["data"] == str(out / "data" / "train")
