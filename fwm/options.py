"""Command-line options made from config dataclasses (fields declared with
:func:`sim.config.option`): one place for each setting's name, type, default and help.

``--field-name`` for every field with ``cli=True``; the type comes from the annotation
(``int``, ``float``, ``str``, ``bool`` as a ``--x/--no-x`` switch, ``X | None``, ``tuple[X, ...]``
as several values), the default from the dataclass (shown in the help), the choices from the
field. :func:`config_from_args` builds the dataclass back from the parsed arguments.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any, TypeVar

T = TypeVar("T")


def _flag(f: dataclasses.Field) -> str:
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    """``(X, True)`` for ``X | None``, else ``(tp, False)``."""
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return rest[0], True
    return tp, False


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _show(value: Any) -> str:
    if isinstance(value, tuple | list):
        return " ".join(map(str, value)) if value else "none"
    return "none" if value is None else str(value)


def cli_fields(cls: type) -> list[dataclasses.Field]:
    """The fields of the dataclass ``cls`` that are command-line options."""
    return [f for f in dataclasses.fields(cls) if f.metadata.get("cli", False)]


def add_config_arguments(parser: argparse.ArgumentParser, cls: type, *,
                         skip: tuple[str, ...] = (), required: tuple[str, ...] = (),
                         defaults: dict[str, Any] | None = None) -> None:
    """Add one option per command-line field of ``cls`` (except ``skip``) to ``parser``.

    ``required`` fields must be given; ``defaults`` replaces dataclass defaults (e.g. a
    command whose defaults are another config's, as ``--resume`` leaves them unset: pass
    ``argparse.SUPPRESS``).
    """
    hints = typing.get_type_hints(cls)
    defaults = defaults or {}
    for f in cli_fields(cls):
        if f.name in skip:
            continue
        tp, optional = _unwrap_optional(hints[f.name])
        default = defaults.get(f.name, _default(f))
        help_ = f.metadata["help"]
        kw: dict[str, Any] = {"dest": f.name, "default": default}
        choices = f.metadata.get("choices")
        if choices is not None:
            help_ += f" (one of {', '.join(map(str, choices))})"
        if tp is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(tp) is tuple:
            kw.update(type=typing.get_args(tp)[0], nargs="*" if optional else "+")
        else:
            kw["type"] = tp
            if choices is not None:
                kw["choices"] = choices
        if f.name in required:
            kw["required"] = True
            kw.pop("default")
        elif default is not argparse.SUPPRESS and "default" not in f.metadata["help"]:
            help_ += f" (default {_show(default)})"
        parser.add_argument(_flag(f), help=help_, **kw)


def add_positional(parser: argparse.ArgumentParser, cls: type, name: str,
                   nargs: str | None = None) -> None:
    """The field ``name`` of the dataclass ``cls`` as a positional argument, with its help."""
    (f,) = [f for f in dataclasses.fields(cls) if f.name == name]
    parser.add_argument(name, nargs=nargs, help=f.metadata["help"])


def config_from_args(cls: type[T], args: argparse.Namespace, **fixed: Any) -> T:
    """An instance of ``cls`` from the parsed ``args`` (fields they hold) and ``fixed``."""
    names = {f.name for f in dataclasses.fields(cls)}
    values = {k: v for k, v in vars(args).items() if k in names}
    hints = typing.get_type_hints(cls)
    for k, v in values.items():
        if isinstance(v, list) and typing.get_origin(_unwrap_optional(hints[k])[0]) is tuple:
            values[k] = tuple(v)
    values.update(fixed)
    return cls(**values)
