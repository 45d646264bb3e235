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
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["interrupts_deferred"]


@contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold SIGINT back while the block runs, then deliver it to the previous handler (main thread
    only, and only when that handler is a Python function; otherwise a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if not callable(previous):  # SIG_IGN or SIG_DFL: nothing to defer to
        yield
        return
    seen: list[tuple[int, FrameType | None]] = []
    signal.signal(signal.SIGINT, lambda signum, frame: seen.append((signum, frame)))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if seen:
            previous(*seen[0])
