"""Ctrl-C that third-party code would swallow: held back while it runs, delivered right after.

Some libraries import their optional dependencies inside ``try: ... except BaseException:``
(trimesh does), so a Ctrl-C that arrives during such an import becomes a "missing optional
module" and the program carries on as if nothing had been pressed. `interrupts_deferred` blocks
SIGINT for the block (the kernel keeps it pending) and unblocks it afterwards, when Python's
handler raises `KeyboardInterrupt` at the next instruction, outside the library's ``except``.

Standard library only.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["interrupts_deferred"]


@contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold SIGINT back while the block runs (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    before = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)
