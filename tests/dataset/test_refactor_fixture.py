"""The three ``fwm collect`` commands of ``tests/fixtures/pre_refactor.json`` (a transitions
set, an evaluation set and a ranking set, recorded before the package refactor) still write
byte-identical shards. The datasets are the session's shared ones (tests/conftest.py); the
evaluation set is read by nothing else, so its check is in the slow tier."""

from __future__ import annotations

import hashlib

import pytest


def test_the_recording_collects_three_sets(pre_refactor):
    collect = [c for c in pre_refactor["commands"] if c.startswith("fwm collect")]
    outs = sorted(c.split("--out ")[1].split()[0] for c in collect)
    assert outs == ["/tmp/fx/evalset", "/tmp/fx/rank", "/tmp/fx/trans"]
    assert {p.split("/")[0] for p in pre_refactor["shards"]} == {"evalset", "rank", "trans"}


@pytest.mark.parametrize("name", ["trans", "rank", pytest.param("evalset", marks=pytest.mark.slow)])
def test_collect_command_writes_the_recorded_shards(pre_refactor, recorded_data, name):
    out = recorded_data(name)
    made = {str(p.relative_to(out.parent)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.glob("shards/*.npz"))}
    assert made == {k: v for k, v in pre_refactor["shards"].items() if k.startswith(f"{name}/")}
    assert made
