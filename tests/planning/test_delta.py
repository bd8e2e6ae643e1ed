"""The δ grid search: its choice rule, bad input, and a resumed search that replans nothing."""

import json

import pytest

from planning.delta import DeltaConfig, best, search_delta
from planning.evaluate import PlanConfig
from sim.config import ConfigError


def test_best_prefers_success_then_fewer_actions_then_the_smaller_delta():
    rows = [dict(delta=0.5, success=0.5, actions_per_success=6.0),
            dict(delta=0.1, success=0.75, actions_per_success=7.0),
            dict(delta=0.05, success=0.75, actions_per_success=6.5),
            dict(delta=0.02, success=0.75, actions_per_success=6.5),
            dict(delta=1.0, success=None, actions_per_success=None)]
    assert best(rows)["delta"] == 0.02
    assert best(rows[:2])["delta"] == 0.1


@pytest.mark.parametrize(
    ("search", "plan", "write", "needle"),
    [
        (dict(deltas=()), {}, False, "names no δ"),
        (dict(deltas=(0.1, 0.0)), {}, False, "must be > 0"),
        (dict(deltas=(0.1,), task="wall"), {}, False, r"training task \(stack4\)"),
        (dict(deltas=(0.1,), episodes=0), {}, False, "delta.episodes"),
        (dict(deltas=(0.1,)), {}, True, "the oracle has none"),
        (dict(deltas=(0.1,), task="stack4"), dict(env="shapes"), False, "shapes training task"),
    ],
)
def test_bad_search_is_refused_before_anything_is_written(tmp_path, search, plan, write, needle):
    out = tmp_path / "search"
    with pytest.raises(ConfigError, match=needle):
        search_delta(PlanConfig(**plan), DeltaConfig(**search, out=str(out)), write=write)
    assert not out.exists()


def test_a_resumed_search_keeps_finished_deltas(tmp_path):
    """Real closed-loop planning with the oracle (1 episode of 1 action per δ)."""
    plan = PlanConfig(grid=4, max_actions=1, progress=False)
    cfg = DeltaConfig(deltas=(0.1, 0.5), episodes=1, out=str(tmp_path / "search"))
    first = search_delta(plan, cfg, write=False)
    assert [r["delta"] for r in first["rows"]] == [0.1, 0.5] and first["best"] in (0.1, 0.5)
    shards = sorted((tmp_path / "search").glob("delta_*/shards/*/*.json"))
    assert len(shards) == 2
    stamps = [p.stat().st_mtime_ns for p in shards]
    again = search_delta(plan, cfg, write=False, resume=True)
    assert [p.stat().st_mtime_ns for p in shards] == stamps  # nothing replanned
    assert again["rows"] == first["rows"]
    saved = json.loads((tmp_path / "search" / "summary.json").read_text())
    assert saved["best"] == first["best"] and saved["config"]["search"]["deltas"] == [0.1, 0.5]
