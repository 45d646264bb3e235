"""One run's MCAP log as the closed loop sees it: the per-step channels and the Foxglove scene,
written in this process (`RunLog`) or by a forked child process (`ForkedRunLog`).

Encoding a step's messages as JSON, compressing and writing them costs 12-16 us of a logged
control step. On a machine with a core to spare, `open_run_log` forks a child that owns the log's
`RunLogWriter` and `SceneLogger`. The loop's record and body poses are in shared memory
(`deltasim.record.shared_empty`), so per block of steps the loop sends only its row range over a
socket (about 50 us a block of 100 steps) and goes on, while the child reads the rows, encodes
and writes them on the other core. The file is the same byte for byte either way
(``tests/test_runlog.py``).

What the child does when things go wrong:

- Ctrl-C: the child ignores SIGINT; the loop's ``close(complete=False, reason=...)`` reaches it as
  in-process, and the log records why the run stopped.
- The loop's process dies (SIGKILL): the child reads end-of-file, writes every block it has
  received, and leaves the log without its summary, as a killed in-process writer would (readers
  report it "never closed"). It holds the run's output lock until it has exited, so no new run
  can open the same partial log while it writes.
- Writing fails (a full disk): the child keeps the first error and the loop raises it as
  `LogError` at its next call (the next block, or `close`).
"""

from __future__ import annotations

import os
import pickle
import select
import signal
import socket
import struct
import sys
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from deltasim.errors import LogError
from deltasim.logs.writer import RunLogWriter
from deltasim.record import BodyPoses, StepRecord, is_shared

_LENGTH = struct.Struct("<Q")
_SIGNALS_HELD = {signal.SIGINT, signal.SIGTERM}


class RunLog:
    """The log of the run whose loop fills `record` and `body_poses`, in this process:
    `RunLogWriter` for the per-step channels, `SceneLogger` for ``/tf`` and ``/scene`` (none
    without a model; the reference path is ``record.reference_position_mm``, filled already).
    With `live` (a `deltasim.live.LiveStream`) the writer is a `deltasim.live.LiveRunLogWriter`:
    the same log, every message also streamed to Foxglove."""

    def __init__(self, path: str | os.PathLike, metadata: Mapping[str, Any], record: StepRecord, body_poses: BodyPoses,
                 model=None, geometry=None, live=None):
        self.record, self.body_poses = record, body_poses
        self.writer: Any = RunLogWriter(path, metadata)
        if live is not None:  # a `deltasim.live.LiveStream`: every message is also streamed to Foxglove
            from deltasim.live import LiveRunLogWriter

            try:
                self.writer = LiveRunLogWriter.open(self.writer, live, metadata)
            except BaseException:
                self.writer.close(complete=False, reason="the live server could not start")
                raise
        self.scene = None
        if model is not None:
            from deltasim.foxglove import SceneLogger

            try:
                self.scene = SceneLogger(self.writer, model, geometry, record.reference_position_mm)
            except BaseException:
                self.writer.close(complete=False, reason="the scene could not be written")
                raise

    @property
    def path(self) -> str:
        return self.writer.path

    @property
    def partial_path(self) -> str:
        return self.writer.partial_path

    def write_block(self, start: int, stop: int) -> None:
        """Log the record's steps [start, stop) (`RunLogWriter.write_steps`) and the body poses
        sampled among them (`SceneLogger.write_block`); the loop has finished those rows."""
        self.writer.write_steps(self.record.rows(start, stop))
        if self.scene is not None:
            steps, xpos_m, xquat = self.body_poses.between(start, stop)
            self.scene.write_block(self.record.time_s[steps], xpos_m, xquat)

    def write_event(self, time_s: float, kind: str, message: str, **details: str) -> None:
        self.writer.write_event(time_s, kind, message, **details)

    def close(self, complete: bool = True, reason: str = "") -> None:
        """`RunLogWriter.close`: publish the log if `complete`, else leave it partial with `reason`."""
        self.writer.close(complete=complete, reason=reason)

    def abandon(self) -> None:
        """`RunLogWriter.abandon`: write what was received, leave the log unclosed."""
        self.writer.abandon()


class ForkedRunLog:
    """A `RunLog` owned by a forked child process, with the same methods.

    `factory` builds the `RunLog` in the child (it sees the parent's memory as of the fork).
    Errors of the child (opening the file, writing it) are raised here as they were raised there
    (pickled), at the next call. Use only from a single-threaded process (`can_fork`).
    """

    def __init__(self, factory: Callable[[], RunLog], path: str | os.PathLike, partial: str | os.PathLike):
        self.path, self.partial_path = os.fspath(path), os.fspath(partial)
        self._closed = False
        parent, child = socket.socketpair()
        sys.stdout.flush()
        sys.stderr.flush()
        # SIGINT is held over the fork: the child must not die of a Ctrl-C before it ignores it.
        held = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS_HELD)
        try:
            pid = os.fork()
            if pid == 0:  # the child: never returns
                status = 1
                try:
                    signal.signal(signal.SIGINT, signal.SIG_IGN)
                    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a SIGTERM to the group is the loop's to answer: it closes the log
                    signal.pthread_sigmask(signal.SIG_SETMASK, held)
                    parent.close()
                    _serve(child, factory)
                    status = 0
                finally:
                    os._exit(status)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)
        child.close()
        self._pid, self._sock = pid, parent  # the child opens the log meanwhile: its errors come at the next call

    def write_block(self, start: int, stop: int) -> None:
        """`RunLog.write_block`: the child reads the rows from the shared record."""
        self._send(("write_block", (start, stop), {}))

    def write_event(self, time_s: float, kind: str, message: str, **details: str) -> None:
        self._send(("write_event", (time_s, kind, message), details))

    def close(self, complete: bool = True, reason: str = "") -> None:
        """Close the child's log (see `RunLog.close`) and wait for the child. Idempotent."""
        if self._closed:
            return
        held = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS_HELD)  # a Ctrl-C now waits until the log is closed
        try:
            try:
                self._write(("close", (), {"complete": bool(complete), "reason": str(reason)}))
            except OSError:
                pass  # the child is gone: its last answer (if any) is read below
            while not self._closed:
                self._take_answer()
        finally:
            self._end()
            signal.pthread_sigmask(signal.SIG_SETMASK, held)

    def __del__(self):  # dropped without close: the child leaves the log unclosed and exits
        if not getattr(self, "_closed", True):
            self._end()

    # -- internals -------------------------------------------------------------------------
    def _send(self, message: tuple) -> None:
        if self._closed:
            raise LogError(f"{self.partial_path}: writer is closed")
        if select.select([self._sock], [], [], 0)[0]:
            self._take_answer()  # the child failed: raise its error
        # A message cut by a Ctrl-C would garble the stream: SIGINT waits until it is sent.
        held = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS_HELD)
        try:
            self._write(message)
        except OSError:
            self._take_answer()  # the child is gone: raise its last error, if it sent one
            raise LogError(f"{self.partial_path}: the log writer process ended unexpectedly") from None
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)

    def _write(self, message: tuple) -> None:
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        self._sock.sendall(_LENGTH.pack(len(data)) + data, socket.MSG_NOSIGNAL)

    def _take_answer(self) -> None:
        """Read one answer of the child: raise the error it carries; after its last one, end."""
        answer = _receive(self._sock)
        if answer is None:
            self._end()
            raise LogError(f"{self.partial_path}: the log writer process ended unexpectedly")
        _, error, last = answer
        if last:
            self._end()
        if error is not None:
            raise error

    def _end(self) -> None:
        self._closed = True
        self._sock.close()
        try:
            os.waitpid(self._pid, 0)
        except ChildProcessError:
            pass


def can_fork() -> bool:
    """True where a forked log child pays: Linux, one Python thread, and a second usable core."""
    return (sys.platform.startswith("linux") and threading.active_count() == 1
            and len(os.sched_getaffinity(0)) >= 2)


def open_run_log(path: str | Path, metadata: Mapping[str, Any], record: StepRecord, body_poses: BodyPoses, model=None,
                 geometry=None, in_child: bool | None = None, live=None) -> RunLog | ForkedRunLog:
    """The log of a run at `path` (see `RunLog`), in a forked child if `in_child` (None: `can_fork()`);
    then `record` and `body_poses` must be in shared memory (``allocate(..., shared=True)``).
    With `live` (a `deltasim.live.LiveStream`), streamed live from where it is written (in this
    process if foxglove-sdk is loaded here already)."""
    if in_child is None:
        in_child = can_fork()
    if live is not None:
        live.check_available()  # here, in the loop's process: a taken port is an error before the run
        # foxglove-sdk's runtime threads, once started here, would be missing in a forked child (it would hang)
        in_child = in_child and "foxglove._foxglove_py" not in sys.modules
    if not in_child:
        return RunLog(path, metadata, record, body_poses, model, geometry, live)
    if not (record.shared and is_shared(body_poses.xpos_m) and is_shared(body_poses.xquat)):
        raise ValueError("open_run_log: a log in a child needs the record and body poses in shared memory")
    from deltasim.outputs import partial_path

    return ForkedRunLog(lambda: RunLog(path, metadata, record, body_poses, model, geometry, live), path, partial_path(path))


def _receive(sock: socket.socket) -> tuple | None:
    """One length-prefixed pickled message, or None at end of file (also mid-message)."""
    header = _read_exactly(sock, _LENGTH.size)
    if header is None:
        return None
    body = _read_exactly(sock, _LENGTH.unpack(header)[0])
    return None if body is None else pickle.loads(body)


def _read_exactly(sock: socket.socket, n: int) -> bytes | None:
    buffer = bytearray(n)
    view, got = memoryview(buffer), 0
    while got < n:
        k = sock.recv_into(view[got:])
        if k == 0:
            return None
        got += k
    return bytes(buffer)


def _answer(sock: socket.socket, error: BaseException | None, last: bool) -> None:
    """Tell the parent: an error (raised at its next call), and whether this is the child's last word."""
    try:
        data = pickle.dumps(("answer", error, last), protocol=pickle.HIGHEST_PROTOCOL)
        pickle.loads(data)  # some exceptions pickle but do not unpickle (an __init__ of other arguments)
    except Exception:  # an exception that does not travel: its type and message
        data = pickle.dumps(("answer", LogError(f"{type(error).__name__}: {error}"), last), protocol=pickle.HIGHEST_PROTOCOL)
    try:
        sock.sendall(_LENGTH.pack(len(data)) + data, socket.MSG_NOSIGNAL)
    except OSError:
        pass  # the parent is gone


def _serve(sock: socket.socket, factory: Callable[[], RunLog]) -> None:
    """The child's loop: build the log, then apply each message until ``close`` or end of file.

    The child speaks only to report an error (at once; the parent raises it at its next call) and
    to answer ``close``, its last word."""
    try:
        log = factory()
    except BaseException as exc:
        _answer(sock, exc, last=True)
        return
    error: BaseException | None = None  # the first failure; later blocks are dropped
    while True:
        message = _receive(sock)
        if message is None:  # the parent died: keep what it sent, as a killed in-process writer would
            try:
                log.abandon() if error is None else log.close(complete=False, reason=f"writing the log failed: {error}")
            except BaseException:
                pass
            return
        name, args, kwargs = message
        if name == "close":
            if error is not None:  # the log stops where writing failed, never complete; the error is told
                kwargs = {"complete": False, "reason": f"writing the log failed: {error}"}
            try:
                log.close(**kwargs)
            except BaseException as exc:
                if error is None:
                    _answer(sock, exc, last=True)
                    return
            _answer(sock, None, last=True)
            return
        if error is None:
            try:
                getattr(log, name)(*args, **kwargs)
            except BaseException as exc:
                error = exc
                _answer(sock, error, last=False)
