"""Exception hierarchy of deltasim: every error a user can cause, subclassing the built-ins.

The library raises a `DeltaSimError` subclass for everything a user can get wrong (a value, a
name, a file); the CLI turns those into one line on stderr and exit status 2 (`DivergenceError`:
3). Any other exception is a bug, and the CLI says so (exit 70). Checks of what only a
programmer can get wrong (array shapes between internal functions) stay built-in exceptions.

Each class also subclasses the built-in it refines, so ``except ValueError`` / ``except OSError``
in callers keeps working.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager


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


class FileAccessError(DeltaSimError, OSError):
    """A file or folder the user named that cannot be read, written or created.

    The message names the path and the operating system's reason; raise it with
    `user_file` at the place that opens the file.
    """


class OutputError(DeltaSimError, OSError):
    """Outputs that cannot be written safely: another process holds the run's lock, a complete run
    made with other settings is in the way, or a path would leave the output folder."""


class DivergenceError(DeltaSimError, RuntimeError):
    """The closed loop left its safe envelope (NaN, loop-closure error, runaway torque)."""

    def __init__(self, message: str, time_s: float):
        super().__init__(message)
        self.time_s = time_s


class ControllerError(DivergenceError):
    """A user's controller failed during a run (raised, or returned a wrong shape, NaN or a runaway
    torque): the run stops like a divergence, its log kept and marked incomplete."""


class ControllerRaised(ControllerError):
    """A user's controller raised an exception or tried to end the process (``sys.exit``) during a
    run: its code failed, not the closed loop. The run stops the same way (log kept, marked
    incomplete); batches and campaigns report it as failed, not diverged."""


class TuningError(DeltaSimError, ValueError):
    """Controller specifications that cannot be met."""


class IdentificationError(DeltaSimError, ValueError):
    """Data that cannot identify the requested model (missing channel, too short, rank-deficient)."""


class ExcitationError(DeltaSimError, ValueError):
    """An identification trajectory that the stated limits (workspace, joint speed, torque) make infeasible."""


@contextmanager
def user_file(path: str | os.PathLike, action: str = "write") -> Iterator[None]:
    """Turn an `OSError` raised inside the block into `FileAccessError` naming `path` and the reason.

    ``action`` completes "cannot ... <path>" (``"write"``, ``"read"``, ``"create the folder"``).
    deltasim's own errors pass through unchanged.
    """
    try:
        yield
    except DeltaSimError:
        raise
    except OSError as exc:
        raise FileAccessError(f"cannot {action} {os.fspath(path)}: {exc.strerror or exc}") from exc
