"""Ctrl-C that third-party code would swallow: held back while it runs, delivered right after.

Some libraries import their optional dependencies inside ``try: ... except BaseException:``
(trimesh does), so a Ctrl-C that arrives during such an import becomes a "missing optional
module" and the program carries on as if nothing had been pressed. `interrupts_deferred` puts a
handler in place for the block that only notes SIGINT, and on leaving it calls the handler that
was there before (Python's, which raises `KeyboardInterrupt`) if the signal came: the interrupt
arrives at the first instruction after the library's ``except``. (Blocking the signal with
``pthread_sigmask`` is not enough: the kernel then hands it to another thread, OpenBLAS's, and
Python's handler still runs in the main thread, inside the library.)

Standard library only.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

__all__ = ["Terminated", "interrupts_deferred"]


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread of the deltasim command as Ctrl-C's KeyboardInterrupt is
    (`deltasim.cli.main`): the command stops as on Ctrl-C, and exits 143."""


@contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back while the block runs, then deliver the first that came to its
    previous handler (main thread only, and only for a signal whose handler is a Python function;
    otherwise a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous: dict[int, Callable[[int, FrameType | None], Any]] = {}
    for held in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(held)
        if callable(handler):  # SIG_IGN or SIG_DFL: nothing to defer to
            previous[held] = handler
    seen: list[tuple[int, FrameType | None]] = []
    for deferred in previous:
        signal.signal(deferred, lambda signum, frame: seen.append((signum, frame)))
    try:
        yield
    finally:
        for restored, handler in previous.items():
            signal.signal(restored, handler)
        if seen:
            first, frame = seen[0]
            previous[first](first, frame)
