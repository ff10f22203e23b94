"""The rules of the configuration dataclasses' flag fields (their metadata,
documented in :mod:`epi_orm_keras.cli`), shared by the flags and by configs
read from files, so that a run's config.json is held to the CLI's rules.
"""

from __future__ import annotations

import dataclasses


def default_of(field: dataclasses.Field):
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None


def flag_fields(cls) -> list:
    """The fields of dataclass ``cls`` that are command-line flags."""
    return [f for f in dataclasses.fields(cls) if "help" in f.metadata]


def range_rules(meta) -> list:
    """``[(rule text, predicate)]`` of a field's ``min`` and ``positive`` metadata."""
    rules = []
    if meta.get("min") is not None:
        rules.append((f"must be >= {meta['min']}", lambda v, m=meta["min"]: v >= m))
    if meta.get("max") is not None:
        rules.append((f"must be <= {meta['max']}", lambda v, m=meta["max"]: v <= m))
    if meta.get("positive"):
        rules.append(("must be > 0", lambda v: v > 0))
    return rules


def config_problems(instance) -> list[str]:
    """Messages such as ``"TrainConfig.lr must be > 0, got -1.0"`` for the
    flag fields of ``instance`` that break their type, choices or range; empty when valid."""
    owner = type(instance).__name__
    problems = []
    for field in flag_fields(type(instance)):
        meta = field.metadata
        value, default = getattr(instance, field.name), default_of(field)
        where = f"{owner}.{field.name}"
        if value is None and default is None:
            continue
        if isinstance(default, tuple):
            if not isinstance(value, (tuple, list)):
                problems.append(f"{where} must be a list, got {value!r}")
                continue
            kind = meta.get("type", type(default[0]) if default else None)
            values = list(value)
        else:
            kind = meta.get("type", type(default) if default is not None else None)
            values = [value]
        for item in values:
            if kind is not None and not _is_a(item, kind):
                problems.append(f"{where} must be {kind.__name__}, got {item!r}")
                break
            if "choices" in meta and item not in meta["choices"]:
                problems.append(f"{where} must be one of {list(meta['choices'])}, got {item!r}")
                break
            broken = [rule for rule, holds in range_rules(meta) if not holds(item)]
            if broken:
                problems.append(f"{where} {broken[0]}, got {item!r}")
                break
    return problems


def _is_a(value, kind) -> bool:
    """``isinstance`` as JSON values need it: bools are not numbers, ints are floats."""
    if kind is bool:
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if kind is float:
        return isinstance(value, (int, float))
    return isinstance(value, kind)
