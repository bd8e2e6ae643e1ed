"""Command-line options built from config dataclasses (fwm.options, sim.config.option)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import pytest

from fwm.options import add_config_arguments, config_from_args
from sim.config import ConfigError, check_choices, option, resume_mismatch


@dataclass
class _Cfg:
    env: str = option("cubes", help="environment", choices=("cubes", "shapes"))
    worlds: int = option(16, help="worlds per worker")
    address: str | None = option(None, help="Ray cluster")
    eps: tuple[float, ...] = option((0.01, 0.02), help="bounds")
    tasks: tuple[str, ...] | None = option(None, help="tasks")
    resume: bool = option(False, help="continue")
    internal: int = option(3, help="set by code", cli=False)


def _parse(argv, **kw):
    p = argparse.ArgumentParser(exit_on_error=False)
    add_config_arguments(p, _Cfg, **kw)
    return p, p.parse_args(argv)


def test_defaults_types_and_help_come_from_the_dataclass():
    p, args = _parse([])
    assert config_from_args(_Cfg, args) == _Cfg()
    text = p.format_help()
    assert "worlds per worker (default 16)" in text
    assert "(one of cubes, shapes)" in text and "--internal" not in text
    _, args = _parse(["--env", "shapes", "--worlds", "4", "--eps", "0.1", "0.2", "--resume",
                      "--tasks", "a", "b", "--address", "x:1"])
    cfg = config_from_args(_Cfg, args)
    assert cfg == _Cfg(env="shapes", worlds=4, address="x:1", eps=(0.1, 0.2), tasks=("a", "b"),
                       resume=True)


def test_required_and_replaced_defaults():
    p = argparse.ArgumentParser(exit_on_error=False)
    add_config_arguments(p, _Cfg, required=("worlds",), defaults={"env": argparse.SUPPRESS},
                         skip=("eps",))
    args = p.parse_args(["--worlds", "2"])
    assert not hasattr(args, "env") and not hasattr(args, "eps") and args.worlds == 2
    with pytest.raises((SystemExit, argparse.ArgumentError)):
        p.parse_args([])


def test_choices_checked_in_the_library():
    with pytest.raises(ConfigError, match="unknown env 'moon'; choose one of cubes, shapes"):
        check_choices(_Cfg(env="moon"))


def test_resume_mismatch_ignores_free_keys_and_tuple_vs_list():
    saved = {"worlds": 4, "eps": [0.1], "workers": 1}
    given = {"worlds": 4, "eps": (0.1,), "workers": 8}
    assert resume_mismatch(saved, given, free=("workers",)) == {}
    assert resume_mismatch(saved, {"worlds": 5, "eps": (0.1,)}, free=()) == {"worlds": (4, 5)}
