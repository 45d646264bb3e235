"""Runs paced to the wall clock: one simulated second takes one second, for people watching it live.

`RealTimePacer` is a progress callback (`deltasim.simulate.simulate` calls it after every block of
control steps with the fraction of the run done): it sleeps until the wall clock has caught up
with the simulated time reached. The clock starts at the first block, so the set-up before the
loop (model, reference, log) and the first block are not counted: from then on block k ends
k blocks' worth of simulated time after the first did. A loop slower than real time never
sleeps: it runs as fast as it can.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

__all__ = ["RealTimePacer", "chain"]


class RealTimePacer:
    """Sleep, after each block, until wall time since the first block = simulated time since it.

    Parameters
    ----------
    duration_s : float
        Simulated time the whole run covers (fraction 1.0 of the progress callback).
    speed : float, default 1
        Simulated seconds per wall second (2: twice real time).
    """

    def __init__(self, duration_s: float, speed: float = 1.0):
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError(f"duration_s must be a number >= 0, got {duration_s!r}")
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number, got {speed!r}")
        self.duration_s, self.speed = float(duration_s), float(speed)
        self._origin: tuple[float, float] | None = None  # (wall clock, simulated time) at the first block

    def __call__(self, fraction: float) -> None:
        simulated_s = fraction * self.duration_s
        now = time.perf_counter()
        if self._origin is None:
            self._origin = (now, simulated_s)
            return
        wall0, sim0 = self._origin
        wait_s = wall0 + (simulated_s - sim0) / self.speed - now
        if wait_s > 0:
            time.sleep(wait_s)


def chain(*callbacks: Callable[[float], None] | None) -> Callable[[float], None] | None:
    """One progress callback calling each given one in order (None if none is given)."""
    given = [c for c in callbacks if c is not None]
    if not given:
        return None
    if len(given) == 1:
        return given[0]

    def each(fraction: float) -> None:
        for callback in given:
            callback(fraction)

    return each
