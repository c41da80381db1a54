"""How a config field is declared and checked: `knob` (a dataclass field with its help text and
choices, from which the CLI and its help are generated) and the validators that name the field
and the fix when a value is refused."""

from __future__ import annotations

import dataclasses


class ConfigError(ValueError):
    """A run that cannot start as asked; the message names the field (or flag) and the fix."""


def knob(default, help: str, *, choices: tuple | None = None, factory=None):
    """A config field with its help text and, for a string option, its choices."""
    metadata = {"help": help, "choices": choices}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def _require(ok: bool, field: str, message: str) -> None:
    if hasattr(ok, "dtype"):
        return      # a rule on a swept run's traced value (hipjax.sweep): each concrete value was checked
    if not ok:
        raise ConfigError(f"config field {field!r}: {message}")


def _validate(obj, section: str, checks) -> None:
    """Every field's choices, then `checks(name)`-style rules given as (field, ok, message)."""
    for f in dataclasses.fields(obj):
        choices = f.metadata.get("choices")
        value = getattr(obj, f.name)
        if choices is not None:
            _require(value in choices, section + f.name, f"must be one of {choices}, got {value!r}")
        elif f.type in ("bool", bool):
            _require(isinstance(value, bool), section + f.name, f"must be true or false, got {value!r}")
    for name, ok, message in checks:
        _require(ok, section + name, message)


def _is_int(value, lo=1) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= lo


def _positive_ints(obj, *names):
    return [(n, _is_int(getattr(obj, n)), f"must be an integer >= 1, got {getattr(obj, n)!r}") for n in names]


def _in_range(obj, name, lo, hi, *, lo_open=False, hi_open=False):
    value = getattr(obj, name)
    if hasattr(value, "dtype"):
        # A swept run's traced value (hipjax.sweep): every concrete value was checked before.
        return name, True, ""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = ok and (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)
    lo_b, hi_b = "(" if lo_open else "[", ")" if hi_open else "]"
    return name, ok, f"must lie in {lo_b}{lo}, {hi}{hi_b}, got {value!r}"


def _positive(obj, *names):
    return [_in_range(obj, n, 0.0, float("inf"), lo_open=True, hi_open=True) for n in names]


def _widths(obj, name):
    value = getattr(obj, name)
    return name, len(value) >= 1 and all(_is_int(h) for h in value), f"must be positive layer widths, got {value}"
