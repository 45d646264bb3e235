"""Exception hierarchy of deltasim: every error a user can cause, subclassing the built-ins.

The CLI turns any `DeltaSimError` (and `ValueError`/`OSError` raised by input checks) into one
line on stderr and a non-zero exit status.
"""


class DeltaSimError(Exception):
    """Base class of all deltasim errors."""


class WorkspaceError(DeltaSimError, ValueError):
    """A platform position the robot cannot reach, or reaches only at a singularity."""


class GeometryError(DeltaSimError, ValueError):
    """Dimensions or masses that do not describe a buildable delta robot."""


class TrajectoryError(DeltaSimError, ValueError):
    """A trajectory specification that is malformed or leaves the workspace."""


class ConfigError(DeltaSimError, ValueError):
    """A gains, parameter or scenario file that is missing, malformed or out of range."""


class LogError(DeltaSimError, ValueError):
    """An MCAP log that is not readable or lacks what the caller needs."""


class DivergenceError(DeltaSimError, RuntimeError):
    """The closed loop left its safe envelope (NaN, loop-closure error, runaway torque)."""

    def __init__(self, message: str, time_s: float):
        super().__init__(message)
        self.time_s = time_s


class TuningError(DeltaSimError, ValueError):
    """Controller specifications that cannot be met."""


class IdentificationError(DeltaSimError, ValueError):
    """Data that cannot identify the requested model (missing channel, too short, rank-deficient)."""
