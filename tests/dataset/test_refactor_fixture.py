"""The three ``fwm collect`` commands of ``tests/fixtures/pre_refactor.json`` (a transitions
set, an evaluation set and a ranking set, recorded before the package refactor) still write
byte-identical shards."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from fwm.cli import main

FIXTURE = Path(__file__).parents[1] / "fixtures" / "pre_refactor.json"


@pytest.mark.slow
def test_collect_commands_write_the_recorded_shards(tmp_path, capsys):
    fixture = json.loads(FIXTURE.read_text())
    commands = [c.split() for c in fixture["commands"] if c.startswith("fwm collect")]
    assert len(commands) == 3
    for argv in commands:
        argv = [a.replace("/tmp/fx", str(tmp_path)) for a in argv[1:]]
        assert main(argv) == 0, capsys.readouterr().err
    recorded = {k: v for k, v in fixture["shards"].items()}
    made = {str(p.relative_to(tmp_path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(tmp_path.glob("*/shards/*.npz"))}
    assert made == recorded
