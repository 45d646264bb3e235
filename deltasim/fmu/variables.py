"""The FMU's interface: its variables, their value references and units (one table for the slave,
the model description, the docs and the tests).

Value references are the variables' positions in `VARIABLES`; the C slave
(``native/deltasim_plant.c``) numbers them the same way (a test checks it). Units are declared in the model description's ``UnitDefinitions`` with their
SI base-unit exponents, so an importing tool can check and convert them.

Standard library only.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ALPHA",
    "ALPHA_DOT",
    "LOOP_CLOSURE_ERROR",
    "MODEL_IDENTIFIER",
    "PAYLOAD_MASS",
    "POSITION",
    "START_POSITION",
    "TORQUE",
    "UNITS",
    "VARIABLES",
    "FmuVariable",
    "value_reference",
]

MODEL_IDENTIFIER = "deltasim_plant"
"""The FMU's model name and identifier (the name of its binaries)."""


@dataclass(frozen=True)
class FmuVariable:
    """One scalar variable of the FMU."""

    name: str
    causality: str
    """``input``, ``output`` or ``parameter`` (FMI 2.0 causality)."""
    unit: str | None
    """A key of `UNITS`, or None (a string)."""
    description: str


UNITS: dict[str, dict[str, float]] = {
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "mm": {"m": 1, "factor": 0.001},
    "kg": {"kg": 1},
}
"""Unit name -> FMI 2.0 ``BaseUnit`` attributes (SI exponents, and ``factor`` to SI)."""

_JOINTS = (1, 2, 3)
_AXES = ("x", "y", "z")

TORQUE = tuple(f"torque[{i}]" for i in _JOINTS)
ALPHA = tuple(f"alpha[{i}]" for i in _JOINTS)
ALPHA_DOT = tuple(f"alpha_dot[{i}]" for i in _JOINTS)
POSITION = tuple(f"position[{i}]" for i in _JOINTS)
LOOP_CLOSURE_ERROR = "loop_closure_error"
START_POSITION = tuple(f"start_position[{i}]" for i in _JOINTS)
PAYLOAD_MASS = "payload_mass"

VARIABLES: tuple[FmuVariable, ...] = (
    *(FmuVariable(n, "input", "N.m", f"motor torque at shoulder {i}, positive when it lifts the arm (held over the communication step)")
      for i, n in zip(_JOINTS, TORQUE)),
    *(FmuVariable(n, "output", "rad", f"joint angle alpha{i}, positive downward (the paper's convention)")
      for i, n in zip(_JOINTS, ALPHA)),
    *(FmuVariable(n, "output", "rad/s", f"joint velocity of alpha{i}") for i, n in zip(_JOINTS, ALPHA_DOT)),
    *(FmuVariable(n, "output", "mm", f"platform centre, {a} in the base frame (z along gravity)") for a, n in zip(_AXES, POSITION)),
    FmuVariable(LOOP_CLOSURE_ERROR, "output", "mm",
                "largest opening of the six closed kinematic loops (a physics health check; above 1 mm the FMU stops with an error)"),
    *(FmuVariable(n, "parameter", "mm", f"platform position at the start, {a} in the base frame; the robot starts at rest with every loop closed")
      for a, n in zip(_AXES, START_POSITION)),
    FmuVariable(PAYLOAD_MASS, "parameter", "kg", "mass welded under the platform (0: none); the controller does not know it"),
)
"""Every variable, in value-reference order."""

_REFERENCES = {v.name: i for i, v in enumerate(VARIABLES)}


def value_reference(name: str) -> int:
    """The value reference of a variable, by name (KeyError for a name the FMU does not have)."""
    return _REFERENCES[name]
