"""Units of the numbers deltasim reads from other tools' files, and their factors to SI.

Pure Python (the command-line parser lists them in its help).
"""

from __future__ import annotations

import math

from deltasim.errors import ConfigError
from deltasim.names import Quantity

TORQUE_UNITS = {"N*m": 1.0, "N*mm": 1e-3, "N*cm": 1e-2, "kN*m": 1e3, "mN*m": 1e-3, "kN*mm": 1.0,
                "lbf*in": 0.112984829027617, "lbf*ft": 1.3558179483314, "ozf*in": 0.00706155181422604, "kgf*m": 9.80665}
"""Torque units, to N·m (``·``, ``.``, `` `` and ``-`` between the factors are read as ``*``; ``Nm``, ``Nmm`` too)."""
ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0, "mrad": 1e-3}
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "min": 60.0}


def _unit_key(text: str) -> str:
    key = text.strip()
    for separator in ("·", ".", " ", "-", "⋅"):
        key = key.replace(separator, "*")
    return {"Nm": "N*m", "Nmm": "N*mm", "Ncm": "N*cm", "kNm": "kN*m", "mNm": "mN*m"}.get(key, key)


def unit_factor(unit: str, quantity: str) -> float:
    """The factor from `unit` to SI (N·m, rad) for `quantity` (`deltasim.names.Quantity`); one line naming the valid units otherwise."""
    units = TORQUE_UNITS if quantity == Quantity.TORQUE else ANGLE_UNITS
    key = _unit_key(unit) if quantity == Quantity.TORQUE else unit.strip()
    if key not in units:
        raise ConfigError(f"unknown {quantity} unit {unit!r}; valid: {', '.join(units)}")
    return units[key]


def time_factor(unit: str) -> float:
    """The factor from a time unit to s."""
    if unit not in TIME_UNITS:
        raise ConfigError(f"unknown time unit {unit!r}; valid: {', '.join(TIME_UNITS)}")
    return TIME_UNITS[unit]
