"""Configuration as data: the one way frozen dataclasses are rebuilt from JSON-like dicts."""

from __future__ import annotations

import dataclasses


def dataclass_kwargs(cls, data: dict, what: str, error: type[Exception]) -> dict:
    """Constructor arguments of dataclass `cls` from `data`; unknown keys raise `error` naming them.

    Lists become tuples (JSON has no tuples; the dataclasses are frozen and hashable).
    """
    if not isinstance(data, dict):
        raise error(f"{what}: expected an object of fields, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise error(f"{what}: unknown field(s) {unknown}; valid: {sorted(names)}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
