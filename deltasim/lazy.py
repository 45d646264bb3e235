"""Packages whose public names live in their rooms (submodules), imported on first use.

``deltasim.robot``, ``deltasim.logs`` and ``deltasim.identification`` keep the names their users
import from them (``from deltasim.robot import load_description``) without importing every room
whenever one is needed: a run reads its robot folder (`deltasim.robot.folder`) and never builds one.
Standard library only.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(package: str, rooms: Mapping[str, Sequence[str]]) -> tuple[Callable[[str], Any], Callable[[], list[str]], list[str]]:
    """``(__getattr__, __dir__, __all__)`` for `package`, whose names are `rooms` (``{room: names}``,
    a room a submodule of the package, or a module of its own full dotted name); each name is
    imported from its room when first asked for."""
    where = {name: room if "." in room else f"{package}.{room}" for room, names in rooms.items() for name in names}

    def __getattr__(name: str) -> Any:
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(module), name)

    def __dir__() -> list[str]:
        return sorted(where)

    return __getattr__, __dir__, sorted(where)
