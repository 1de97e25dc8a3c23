"""The checks every setting goes through: each returns the value it was given or raises a ConfigError that
names the setting and says what it must be."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from dronekt.pipeline.errors import ConfigError


def is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)  # `true` in a JSON config is no 1


def check_number(name: str, value: Any, zero: bool = False) -> Any:
    """`value` if it is a finite number above 0 (at least 0 with `zero`), else a ConfigError naming it."""
    if not (is_number(value) and math.isfinite(value) and (value >= 0 if zero else value > 0)):
        raise ConfigError(f"{name} must be a {'non-negative' if zero else 'positive'} number, got {value!r}")
    return value


def check_rate(name: str, value: Any) -> Any:
    """`value` if it is a learning rate: a finite number above 0 and at most 1 (Adam diverges far below it)."""
    if not (is_number(value) and math.isfinite(value) and 0 < value <= 1):
        raise ConfigError(f"{name} must be a number above 0 and at most 1, got {value!r}")
    return value


# Seeds pick blocks of world seeds (runinfo.SEED_BASE) and seed numpy's generators (below 2**32).
MAX_SEED = 2**31 - 1


def check_seed(name: str, value: Any) -> int:
    """`value` if it is a seed: an integer from 0 to MAX_SEED, else a ConfigError naming it."""
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= MAX_SEED:
        raise ConfigError(f"{name} must be an integer from 0 to {MAX_SEED:,}, got {value!r}")
    return value


def check_temperature(name: str, value: Any) -> Any:
    """`value` if it is a policy temperature from 1e-6 to 100: sharpening divides the float32 action head by T,
    which overflows to NaN weights far below it (1e-6 flies the argmax policy already)."""
    if not (is_number(value) and math.isfinite(value) and 1e-6 <= value <= 100):
        raise ConfigError(f"{name} must be a number from 1e-06 to 100, got {value!r}")
    return value


def check_fraction(name: str, value: Any) -> Any:
    """`value` if it is a number from 0 to 1, else a ConfigError naming it."""
    if not (is_number(value) and 0 <= value <= 1):
        raise ConfigError(f"{name} must be a number from 0 to 1, got {value!r}")
    return value


def with_changes(settings: Any, changes: dict[str, Any], what: str) -> Any:
    """`settings` (a frozen settings dataclass) with `changes` to its fields, which it checks itself. A field
    that is itself a settings dataclass takes an instance, or a dict of changes to its own fields; a name it
    does not have is refused, naming `what` was asked and the fields there are."""
    names = [f.name for f in dataclasses.fields(settings)]
    unknown = sorted(set(changes) - set(names))
    if unknown:
        raise ConfigError(f"{what}: unknown setting(s) {unknown}; {type(settings).__name__} has {names}")
    merged = {}
    for name, value in changes.items():
        inner = getattr(settings, name)
        if dataclasses.is_dataclass(inner) and isinstance(value, dict):
            value = with_changes(inner, value, f"{what} {name}")
        merged[name] = value
    return dataclasses.replace(settings, **merged)


def merged(changes: dict[str, Any], more: dict[str, Any]) -> dict[str, Any]:
    """`changes` to settings and `more` on top, a nested group's dicts merged name by name (as with_changes
    applies them), neither dict altered."""
    out = {name: merged(value, {}) if isinstance(value, dict) else value for name, value in changes.items()}
    for name, value in more.items():
        out[name] = merged(out[name], value) if isinstance(value, dict) and isinstance(out.get(name), dict) else value
    return out


GAP_LABELS = ("source", "marginal", "search")  # PretrainAids.gap_labels


def check_shift(value: Any) -> int:
    """`value` if it is a shift of Phase 2's images that fits them (0 to 16 pixels), else a ValueError naming it."""
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 16:
        raise ConfigError(f"pretrain aids.shift must be an integer from 0 to 16 pixels, got {value!r}")
    return value


def check_gap_labels(value: Any) -> str:
    """`value` if it is one of GAP_LABELS, else a ValueError naming it."""
    if value not in GAP_LABELS:
        raise ConfigError(f"pretrain aids.gap_labels must be one of {list(GAP_LABELS)}, got {value!r}")
    return value


def check_count(name: str, value: Any, zero: bool = False) -> int:
    """`value` if it is an integer of at least 1 (at least 0 with `zero`; not a bool), else a
    ConfigError naming it."""
    if not isinstance(value, int) or isinstance(value, bool) or value < (0 if zero else 1):
        raise ConfigError(f"{name} must be a {'non-negative' if zero else 'positive'} integer, got {value!r}")
    return value
