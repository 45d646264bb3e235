"""The names a user types, each a `str` enum defined here once.

Members compare equal to their strings and hash like them, so a member goes wherever the plain
string went (dict keys, comparisons, f-strings, ``json.dumps``), and values read from files or
the command line are plain strings that compare equal to the members. What deltasim writes
(logs' metadata, metrics files, ``results.csv``, ``batch.json``) holds the plain value.

Help texts and error messages list the valid values with `NameEnum.listing`; argparse gets
`NameEnum.values` as its ``choices``. Membership of a string is `NameEnum.has` (``"x" in
Controller`` raises on Python 3.11).

Pure Python on purpose: the command-line parser imports this module at start-up.
"""

from __future__ import annotations

import enum

__all__ = [
    "RENAMED_IDENTIFICATION_METHODS",
    "Condition",
    "Controller",
    "DerivativeInput",
    "DynamicModel",
    "GainsPreset",
    "IdentificationMethod",
    "Interpolation",
    "NameEnum",
    "ParametersPreset",
    "Quantity",
    "TrajectoryName",
    "VelocitySource",
]


class NameEnum(enum.StrEnum):
    """A closed set of names; the helpers give its values in definition order."""

    @classmethod
    def values(cls) -> tuple[str, ...]:
        """The plain string values, in definition order."""
        return tuple(member.value for member in cls)

    @classmethod
    def listing(cls, separator: str = ", ") -> str:
        """The values joined for a message, e.g. ``"fopid, iopid"``."""
        return separator.join(cls.values())

    @classmethod
    def has(cls, value: object) -> bool:
        """True if `value` is one of the names (a member or its string)."""
        return isinstance(value, str) and value in cls._value2member_map_


class Controller(NameEnum):
    """Outer-loop joint controllers (Section 3): eq. (35) and eq. (28)."""

    FOPID = "fopid"
    IOPID = "iopid"


class Condition(NameEnum):
    """Test conditions of Section 5, in the paper's table order (Tables 5-8)."""

    NOMINAL = "nominal"
    DISTURBANCE = "disturbance"
    PAYLOAD = "payload"
    NOISE = "noise"


class VelocitySource(NameEnum):
    """Where the controller's joint-velocity signal comes from."""

    SENSOR = "sensor"
    """The joint velocity sensor (untouched by position noise)."""
    DIFFERENCE = "difference"
    """Backward difference of the measured (possibly noisy) position."""


class DerivativeInput(NameEnum):
    """The signal the FOPID's D^μ term acts on (`deltasim.control.fopid`)."""

    RATE = "rate"
    """D^(μ−1) of the measured velocity error (the IOPID's signal path)."""
    ERROR = "error"
    """D^μ of the joint error, eq. (35) as printed."""


class DynamicModel(NameEnum):
    """Dynamic models of `deltasim.dynamics`: eq. (20) and eq. (14)-(15)."""

    PAPER = "paper"
    PHYSICAL = "physical"


class IdentificationMethod(NameEnum):
    """Estimators of `deltasim.identification` (``batch`` of earlier versions is now ``ls``)."""

    LS = "ls"
    """Ordinary least squares on the filtered, decimated rows."""
    WLS = "wls"
    """Weighted least squares: each joint of each log weighted by its residual deviation."""
    IV = "iv"
    """Instrumental variables, instruments from the identified model simulated in closed loop."""
    RLS = "rls"
    """Recursive least squares, eq. (17)-(19)."""


RENAMED_IDENTIFICATION_METHODS = {"batch": IdentificationMethod.LS.value}
"""Method names of earlier versions -> their name now (the error for an old name says which)."""


class GainsPreset(NameEnum):
    """Named gain sets (`deltasim.control.gains`); any other gains source is a file path."""

    PAPER = "paper"
    """Table 4 of the paper."""
    TUNED = "tuned"
    """This project's tuned FOPID (``deltasim tune --write``)."""


class ParametersPreset(NameEnum):
    """Named CTC parameter sets (``--model``); any other source is a parameter file."""

    AUTHORS = "authors"
    """The authors' identified θ vector (of the authors' robot only)."""
    ROBOT = "robot"
    """The physical model (eq. 14-15) with the simulated robot's own lumped parameters: the
    default on any robot but the authors'."""


class TrajectoryName(NameEnum):
    """The paper's named trajectories: T1, T2 of Table 1 and T3, the authors' planner file."""

    T1 = "T1"
    T2 = "T2"
    T3 = "T3"


class Interpolation(NameEnum):
    """How a sampled trajectory is interpolated between its samples (`deltasim.sampled`)."""

    CUBIC = "cubic"
    """SciPy's `CubicSpline` (not-a-knot ends): C² everywhere, the default."""
    AKIMA = "akima"
    """SciPy's `Akima1DInterpolator`: C¹, no overshoot at steps or corners."""
    LINEAR = "linear"
    """Straight lines: velocity constant between samples, acceleration zero (jumps at the samples)."""


class Quantity(NameEnum):
    """What `deltasim compare` compares."""

    TORQUE = "torque"
    """The shoulder torques (N·m at the shoulder, positive lifting the arm in deltasim's files)."""
    ANGLE = "angle"
    """The joint angles α (rad, positive downward in deltasim's files)."""
