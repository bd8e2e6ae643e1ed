"""Config conventions shared by every package (this is the lowest layer, so all may import it).

Each command's options live in one dataclass: a field made with :func:`option` carries its help
text (and, where it has them, its choices), so the dataclass is the one place for a setting's
name, type, default and help; :mod:`fwm.options` builds the command line from it. Validation
is done once, in the library, raising :class:`ConfigError`, which the CLI prints as one line
with exit code 2. :func:`resume_mismatch` is the one rule for "may this setting change when a
run is resumed".
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from typing import Any


class ConfigError(ValueError):
    """A setting or input that cannot work; its message is one line naming the problem."""


def option(default: Any = dataclasses.MISSING, *, help: str, choices: Sequence[Any] | None = None,
           cli: bool = True, default_factory: Any = dataclasses.MISSING,
           flag: str | None = None) -> Any:
    """A config field with its help text, for :mod:`fwm.options` and the docs.

    ``cli=False`` keeps a field out of the command line (set by code, not by users); ``flag``
    overrides the flag name (default ``--field-name``).
    """
    meta = {"help": help, "choices": tuple(choices) if choices is not None else None,
            "cli": cli, "flag": flag}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def require(ok: bool, message: str) -> None:
    """Raise :class:`ConfigError` with ``message`` unless ``ok``."""
    if not ok:
        raise ConfigError(message)


def check_choice(name: str, value: Any, choices: Iterable[Any]) -> None:
    """Raise :class:`ConfigError` unless ``value`` is one of ``choices``."""
    choices = tuple(choices)
    require(value in choices, f"unknown {name} {value!r}; choose one of "
            f"{', '.join(map(str, choices))}")


def check_min(name: str, value: float, minimum: float) -> None:
    """Raise :class:`ConfigError` if ``value`` is below ``minimum``."""
    require(value >= minimum, f"{name} must be >= {minimum}, got {value}")


def check_choices(cfg: Any) -> None:
    """Check every field of the dataclass ``cfg`` declared with ``choices``."""
    for f in dataclasses.fields(cfg):
        choices = f.metadata.get("choices")
        if choices is not None:
            check_choice(f.name, getattr(cfg, f.name), choices)


def resume_mismatch(saved: dict[str, Any], given: dict[str, Any], free: Iterable[str],
                    ) -> dict[str, tuple[Any, Any]]:
    """The settings of ``given`` that differ from ``saved`` and may not change on resume.

    ``free`` names the settings that say how a run runs (workers, device, progress, …), not
    what it makes; every other key present in both must be equal. Returns ``{key: (saved,
    given)}``; empty means the run may be resumed with ``given``.
    """
    free = set(free)
    return {k: (saved[k], given[k]) for k in sorted(saved.keys() & given.keys())
            if k not in free and _jsonable(saved[k]) != _jsonable(given[k])}


def describe_mismatch(diff: dict[str, tuple[Any, Any]]) -> str:
    """One line listing the differing settings of :func:`resume_mismatch`."""
    return "; ".join(f"{k}: {a!r} there, {b!r} now" for k, (a, b) in diff.items())


def _jsonable(value: Any) -> Any:
    """``value`` as JSON would give it back (tuples as lists), for comparing with saved configs."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value
