"""Command-line front end: ``deltasim run | tune | model | identify | excite | batch | campaign | replay | export-fmu | export-ros2 | torques | compare``.

The CLI is a face on the library: one module per command registers its options
(``add_parser``) and a handler that calls library functions, prints, and returns an `ExitCode`.
The library never imports this package.

Errors: a `DeltaSimError` (anything a user can get wrong: an option, a name, a value, a file) is
one line on stderr and exit 2; a run that diverges is one line and exit 3 (its log is kept,
marked incomplete); Ctrl-C is one line and exit 130; a closed stdout (``| head``) ends quietly
(141). Anything else is a bug: one line and exit 70, with the traceback when the environment has
``DELTASIM_TRACEBACK=1`` (which also shows the traceback of the other errors).

Start-up: building the parser imports argparse, `deltasim.names` and a few pure-Python modules
for their defaults; each handler imports what its command needs when it runs.
"""

from __future__ import annotations

import io
import os
import sys

INTERRUPTED_MESSAGE = "deltasim: interrupted (logs written so far are kept, marked incomplete)"
"""What Ctrl-C prints in the commands that write run logs (run, batch, campaign)."""
INTERRUPTED_NO_LOG_MESSAGE = "deltasim: interrupted (files are written whole or not at all: none is left half-written)"
"""What it prints in the others."""
LOG_WRITING_COMMANDS = ("run", "batch", "campaign")


def _interrupted_message(argv, signals: Sequence[int] = ()) -> str:
    """The Ctrl-C line for the command named in `argv` (None: ``sys.argv[1:]``); SIGTERM's among
    `signals` (those noted) says "terminated (SIGTERM)" instead of "interrupted"."""
    import signal

    words = list(sys.argv[1:] if argv is None else argv)
    command = next((w for w in words if not w.startswith("-")), None)
    line = INTERRUPTED_MESSAGE if command is None or command in LOG_WRITING_COMMANDS else INTERRUPTED_NO_LOG_MESSAGE
    return line.replace("interrupted", "terminated (SIGTERM)", 1) if signal.SIGTERM in signals else line


def _interrupted_status(signals: Sequence[int]) -> int:
    """`ExitCode.TERMINATED` after a SIGTERM, else `ExitCode.INTERRUPTED`."""
    import signal

    return ExitCode.TERMINATED if signal.SIGTERM in signals else ExitCode.INTERRUPTED

try:  # Ctrl-C while the command line is still being imported: one line and 130, not a traceback
    import argparse
    from collections.abc import Iterator, Sequence
    from contextlib import contextmanager

    from deltasim.cli import batch, campaign, compare, excite, export_fmu, export_ros2, identify, model, replay, run, torques, tune
    from deltasim.cli.common import ExitCode, OneLineParser
except (KeyboardInterrupt, ImportError) as _exc:
    if not isinstance(_exc, KeyboardInterrupt) and not (isinstance(_exc.__cause__, KeyboardInterrupt)
                                                        or isinstance(_exc.__context__, KeyboardInterrupt)):
        raise
    import multiprocessing

    if multiprocessing.parent_process() is None and "--multiprocessing-fork" not in sys.argv:  # a batch worker says nothing: its parent does
        print(_interrupted_message(None), file=sys.stderr)
    raise SystemExit(130) from None

__all__ = ["ExitCode", "build_parser", "main"]

COMMANDS = (run, tune, model, identify, excite, batch, campaign, replay, export_fmu, export_ros2, torques, compare)
"""The command modules, in the order ``deltasim --help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    """The ``deltasim`` parser with every command's options; each sets ``handler`` on the namespace."""
    from deltasim import __version__

    parser = OneLineParser(prog="deltasim", description="MuJoCo co-simulation of the Angel & Viola (2018) delta robot study")
    parser.add_argument("--version", action="version", version=f"deltasim {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse `argv` (default ``sys.argv[1:]``), run the command, map its outcome to an `ExitCode`.

    Usage errors, ``--help`` and ``--version`` end in argparse's `SystemExit` (status 2, 0, 0).
    Ctrl-C anywhere (building the parser, a handler, reporting an error) is one line and
    `ExitCode.INTERRUPTED`; SIGTERM (a `kill`, a batch scheduler's end of job) stops the command
    the same way, with `ExitCode.TERMINATED`. Run as the console script (`argv` None), either
    after the command has finished (while the interpreter shuts down, where Python would die of
    the signal without a word) is ignored: the command's files are complete and its status stands.
    """
    console = argv is None
    noted: list[int] = []
    try:
        with _interrupts_witnessed(ignore_afterwards=console) as noted:
            try:
                return _main(argv, noted, _ignore_interrupts if console else None)
            except KeyboardInterrupt:
                _traceback_if_asked()
                print(_interrupted_message(argv, noted), file=sys.stderr)
                return _interrupted_status(noted)
    except KeyboardInterrupt:  # in the instant between the command's end and the handler's removal
        print(_interrupted_message(argv, noted), file=sys.stderr)
        return _interrupted_status(noted)


@contextmanager
def _interrupts_witnessed(ignore_afterwards: bool = False) -> Iterator[list[int]]:
    """SIGINT raises KeyboardInterrupt as Python's own handler does, and SIGTERM raises `Terminated`
    (a KeyboardInterrupt: every path that keeps a log on Ctrl-C keeps it on SIGTERM); each is also
    noted in the list yielded: a C extension being imported (numpy) can turn the KeyboardInterrupt
    into an ImportError that does not even mention it. A process forked from this one (a batch
    worker, the log's child) that receives SIGTERM dies of it, as before. The previous handlers
    are back afterwards (tests call `main`), or both signals are ignored from then on with
    `ignore_afterwards` (the console script, about to exit)."""
    import os
    import signal
    import threading

    from deltasim.interrupts import Terminated

    seen: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield seen  # not ours to replace
        return
    ours = os.getpid()

    def interrupted(signum, frame):
        seen.append(signum)
        raise KeyboardInterrupt

    def terminated(signum, frame):
        if os.getpid() != ours:  # inherited by a forked child: the default action, death by SIGTERM
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        seen.append(signum)
        raise Terminated

    replaced = {}  # a handler not Python's default (a worker ignoring SIGINT, a caller's own) is not ours to replace
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        replaced[signal.SIGINT] = signal.signal(signal.SIGINT, interrupted)
    if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
        replaced[signal.SIGTERM] = signal.signal(signal.SIGTERM, terminated)
    try:
        yield seen
    finally:
        for signum, previous in replaced.items():
            signal.signal(signum, signal.SIG_IGN if ignore_afterwards else previous)


def _ignore_interrupts() -> None:
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if callable(signal.getsignal(signal.SIGTERM)):  # ours (`_interrupts_witnessed`): the command is done
            signal.signal(signal.SIGTERM, lambda signum, frame: None)  # not SIG_IGN: one caught already must not raise


def _main(argv: Sequence[str] | None, interrupted: list[int], finished=None) -> int:
    from deltasim.errors import ControllerError, DeltaSimError, DivergenceError

    args = build_parser().parse_args(argv)
    with _notes_to_stderr(), _opengl_unless_drawing(getattr(args, "renders", False)), _stdout_failures_deferred() as stdout:
        try:
            code = args.handler(args)
            if finished is not None:  # the command is done: a Ctrl-C now is too late to stop anything
                finished()
            stdout.flush()  # a closed pipe or a full disk shows here, not at interpreter exit
            if stdout.failure is not None:
                return _stdout_failed(stdout.failure, code)
            return int(code)
        except ControllerError as exc:
            _traceback_if_asked()
            _say(f"run stopped: {_first_line(exc)} (the log written so far is kept, marked incomplete)")
            return ExitCode.RUN_FAILED
        except DivergenceError as exc:
            _traceback_if_asked()
            _say(f"run diverged: {_first_line(exc)} (the log written so far is kept, marked incomplete)")
            return ExitCode.RUN_FAILED
        except DeltaSimError as exc:
            _traceback_if_asked()
            _say(f"error: {_first_line(exc) or type(exc).__name__}")
            return ExitCode.INPUT
        except BrokenPipeError:
            _discard_stdout()
            return ExitCode.PIPE_CLOSED
        except Exception as exc:  # a bug, not a user error: one line unless asked for more
            if interrupted or _caused_by_interrupt(exc):  # Ctrl-C inside a C extension's import comes back as ImportError
                _traceback_if_asked()
                print(_interrupted_message(argv, interrupted), file=sys.stderr)
                return _interrupted_status(interrupted)
            shown = _traceback_if_asked()
            _say(f"internal error: {type(exc).__name__}: {_first_line(exc)}"
                 + ("" if shown else " (DELTASIM_TRACEBACK=1 shows where)"))
            return ExitCode.INTERNAL


class _DeferredStdout:
    """sys.stdout while a command runs: a write or flush that fails (a reader that went away, a full
    disk, ``> /dev/full``) is remembered and the rest of the output discarded, so the command still
    finishes what it writes to files (nothing computed is lost to a closed pipe); `main` reports
    the failure once the command is done."""

    def __init__(self, stream) -> None:
        self._stream = stream
        self.failure: OSError | None = None

    def write(self, text: str) -> int:
        if self.failure is None:
            try:
                return self._stream.write(text)
            except OSError as exc:
                self.failure = exc
        return len(text)

    def flush(self) -> None:
        if self.failure is None:
            try:
                self._stream.flush()
            except OSError as exc:
                self.failure = exc

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


@contextmanager
def _stdout_failures_deferred() -> Iterator[_DeferredStdout]:
    real = sys.stdout
    guarded = _DeferredStdout(real)
    sys.stdout = guarded
    try:
        yield guarded
    finally:
        if sys.stdout is guarded:
            sys.stdout = real
        if guarded.failure is not None:
            _discard_stdout()  # what is still buffered cannot be written either, not even at exit


def _stdout_failed(failure: OSError, code: int) -> int:
    """The status of a command whose standard output failed: a closed pipe is the reader's choice
    (141, quiet); any other failure (a full disk) is one line and status 2, unless the command
    itself failed (its status wins)."""
    if code != ExitCode.OK:
        return int(code)
    if isinstance(failure, BrokenPipeError):
        return ExitCode.PIPE_CLOSED
    _say(f"error: cannot write to standard output: {failure.strerror or failure}")
    return ExitCode.INPUT


@contextmanager
def _opengl_unless_drawing(renders: bool) -> Iterator[None]:
    """While a command that draws nothing runs, MuJoCo is imported without an OpenGL backend (EGL's
    bindings cost about 25 ms of start-up), unless the user chose one with MUJOCO_GL. Commands
    that render (``replay --video``, the viewer) set ``renders`` on their namespace. The
    environment is put back afterwards (tests call `main`)."""
    import deltasim

    if renders or deltasim.OPENGL_CHOSEN_BY_USER or "mujoco" in sys.modules:
        yield
        return
    before = os.environ.get("MUJOCO_GL")
    os.environ["MUJOCO_GL"] = "disable"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MUJOCO_GL", None)
        else:
            os.environ["MUJOCO_GL"] = before


def _caused_by_interrupt(exc: BaseException) -> bool:
    """True if a KeyboardInterrupt is among the causes of `exc` (numpy's and mujoco's imports wrap it in ImportError)."""
    seen: set[int] = set()
    cause: BaseException | None = exc
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, KeyboardInterrupt):
            return True
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    return False


def _first_line(exc: BaseException) -> str:
    text = str(exc)
    return text.splitlines()[0] if text else ""


def _say(message: str) -> None:
    print(f"deltasim: {message}", file=sys.stderr)


def _traceback_if_asked() -> bool:
    """Print the exception being handled when DELTASIM_TRACEBACK is set (and not 0); True if printed."""
    if os.environ.get("DELTASIM_TRACEBACK", "") in ("", "0"):
        return False
    import traceback

    traceback.print_exc(file=sys.stderr)
    return True


def _discard_stdout() -> None:
    # Python flushes stdout again at exit; point it at /dev/null so that flush cannot fail too,
    # and drop what is still buffered (it could not be written either).
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError, io.UnsupportedOperation):  # not a real file (a test's capture): nothing to do
        pass


@contextmanager
def _notes_to_stderr() -> Iterator[None]:
    """Show the library's warnings (``logging``, logger ``deltasim``) as ``deltasim: note: ...`` lines."""
    import logging

    class NoteHandler(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            print(f"deltasim: note: {record.getMessage()}", file=sys.stderr)  # sys.stderr as it is now

    logger = logging.getLogger("deltasim")
    handler = NoteHandler(logging.WARNING)
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)
