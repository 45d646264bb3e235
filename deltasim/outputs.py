"""Safe outputs: names that stay in their folder, files that appear only when whole, one writer at a time.

Every file deltasim writes (logs, metrics, figures, reports, CSV, JSON parameter and gains files,
videos) goes through this module, which keeps five rules (``docs/outputs.md``):

1. **Names.** A name that reaches a path and comes from a file or the user (a trajectory's
   ``"name"``, a scenario's name) must match `NAME_PATTERN`: ASCII letters, digits and
   ``_ - . +``, starting with a letter, digit or ``_`` (so no path separator, no leading dot,
   never ``.`` or ``..``), at most `MAX_NAME_LENGTH` characters (`check_name`).
2. **Confinement.** Every output path is built by `inside(folder, filename)`, which resolves both
   and refuses a path that does not lie in the folder (a symlink pointing out of it included).
3. **Whole files only.** A file is written to a temporary name in its own folder
   (``.<name>.<random>.tmp<suffix>``: hidden, and with the same suffix so tools that infer a
   format from it still work) and renamed over the destination when complete (`publishing`,
   `write_bytes`, `write_text`, `write_json`). A reader sees the previous whole file or the new
   whole file, never a mixture; an interrupted writer leaves at most a hidden temporary file,
   which it removes when it can.
4. **One writer.** `OutputLock` is an exclusive ``fcntl.flock`` on ``<folder>/<stem>.lock``, held
   while a process writes a run's (or a batch's) files; a second process asking for it fails at
   once with `OutputError`. The kernel drops the lock when its process dies (even by SIGKILL), so
   a lock file left behind by a killed process never blocks the next run.
5. **Destinations.** Before the first byte, every destination passes `check_destination`: it is
   not a symbolic link (whatever it points to), not a folder, FIFO or device, not inside the
   installed deltasim package (its shipped robot and data), and — unless the writer is the run
   that owns it — not a run's file: a name ending in `RUN_FILE_SUFFIXES` (``.mcap``,
   ``.metrics.json``, ``.lock``) or a file that holds an MCAP log under any name. So no command's
   output ever replaces a complete run's log or metrics file, and nothing is written through a
   link planted in the output folder. Files are created with ``O_NOFOLLOW | O_EXCL``.

JSON is written with ``allow_nan=False``: a non-finite number is refused, naming its key, rather
than written as the non-standard ``NaN`` / ``Infinity``.

Standard library only: `deltasim.logs` imports it, and nothing here imports numerical code.
"""

from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import re
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from deltasim.config import file_kind
from deltasim.errors import ConfigError, DeltaSimError, FileAccessError, OutputError

__all__ = [
    "MAX_NAME_LENGTH",
    "NAME_CHARACTERS",
    "NAME_PATTERN",
    "PARTIAL_MARK",
    "RUN_FILE_SUFFIXES",
    "OutputLock",
    "check_destination",
    "check_folder_destination",
    "check_name",
    "inside",
    "installed_package_root",
    "output_folder",
    "partial_path",
    "publishing",
    "remove_quietly",
    "safe_label",
    "save_figure",
    "write_bytes",
    "write_json",
    "write_text",
]

NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*")
"""What a name from a file may look like (matched whole)."""
NAME_CHARACTERS = "ASCII letters, digits, '_', '-', '.' and '+', starting with a letter, a digit or '_'"
MAX_NAME_LENGTH = 64
"""Longest name from a file (as for scenario names); a run name too long for a file name is refused by `inside`."""
MAX_FILENAME_BYTES = 255
"""The limit of Linux file systems for one path component."""


# -- names and paths ---------------------------------------------------------------------------
def check_name(name: object, what: str = "name", error: type[Exception] = ConfigError) -> str:
    """Return `name` if it may become part of a file name (`NAME_PATTERN`, `MAX_NAME_LENGTH`), else raise `error`.

    The message quotes the name and says what is wrong with it and what is allowed.
    """
    if not isinstance(name, str) or not name:
        raise error(f"{what} must be a non-empty string, got {name!r}")
    if len(name) > MAX_NAME_LENGTH:
        raise error(f"{what} {name[:MAX_NAME_LENGTH]!r}... is {len(name)} characters long; at most {MAX_NAME_LENGTH} are allowed")
    if NAME_PATTERN.fullmatch(name) is None:
        if "/" in name or "\\" in name:
            why = "contains a path separator"
        elif name.startswith("."):
            why = "starts with a dot"
        elif not re.fullmatch(r"[A-Za-z0-9_]", name[0]):
            why = f"starts with {name[0]!r}"
        else:
            bad = next(c for c in name if not re.fullmatch(r"[A-Za-z0-9_.+-]", c))
            why = f"contains {bad!r}"
        raise error(f"{what} {name!r} {why}; a name may hold only {NAME_CHARACTERS} (it becomes part of file names)")
    return name


def safe_label(text: str, max_length: int = 32) -> str:
    """`text` reduced to the name characters (others become ``-``), no leading dot, at most `max_length` long.

    For labels made from things that are not names, such as the stem of a gains file's path.
    """
    label = re.sub(r"[^A-Za-z0-9_.+-]", "-", text).lstrip(".-") or "x"
    return label[:max_length]


def inside(folder: str | os.PathLike, filename: str) -> Path:
    """``folder / filename``, refused with `OutputError` unless it is a single file name that resolves to a path in `folder`."""
    folder = Path(folder)
    if not filename or filename in (".", "..") or "/" in filename or "\\" in filename or "\0" in filename:
        raise OutputError(f"output file name {filename!r} is not a single file name")
    if len(os.fsencode(filename)) > MAX_FILENAME_BYTES:
        raise OutputError(f"output file name {filename[:40]!r}... is longer than {MAX_FILENAME_BYTES} bytes")
    path = folder / filename
    root = folder.resolve()
    resolved = path.resolve()
    if resolved.parent != root and root not in resolved.parents:
        raise OutputError(f"output {path} resolves to {resolved}, outside the output folder {root}")
    return path


def output_folder(path: str | os.PathLike, option: str = "--out") -> Path:
    """Create the output folder `path` if needed; one-line `ConfigError` if it is empty, a file, or cannot be created."""
    text = os.fspath(path)
    if not text:
        raise ConfigError(f"{option} is empty; give a folder (e.g. {option} runs)")
    folder = Path(text)
    _check_dot_dot(folder, option)
    _check_outside_package(folder, option)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ConfigError(f"{option} {folder} exists and is not a folder") from None
    except OSError as exc:
        raise ConfigError(f"{option} {folder}: cannot create the folder: {exc.strerror or exc}") from None
    if not folder.is_dir():
        raise ConfigError(f"{option} {folder} exists and is not a folder")
    return folder


def _check_dot_dot(folder: Path, option: str) -> None:
    """Refuse ``a/../b`` when ``a`` does not exist: creating the folder would create ``a`` too, a
    folder nobody asked for (and ``..`` after a symbolic link is not the lexical parent)."""
    parts = folder.parts
    if ".." not in parts:
        return
    last = len(parts) - 1 - parts[::-1].index("..")
    before = Path(*parts[:last])
    if parts[:last] and not before.is_dir():
        raise ConfigError(f"{option} {folder}: {before} does not exist, so '..' after it means nothing; "
                          f"give the folder without '..' (e.g. {option} {os.path.normpath(folder)})")


# -- destinations ------------------------------------------------------------------------------
RUN_FILE_SUFFIXES = (".mcap", ".metrics.json", ".lock")
"""The endings of a run's own files: its log (complete or ``.partial.mcap``), its metrics file and
its lock. Only the run that owns them writes them (`check_destination` with ``run_file=True``)."""
MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The first bytes of every MCAP file (a run log under any name is recognised by them)."""


def installed_package_root() -> Path:
    """The folder of the deltasim package this process runs (its shipped robot, data and code)."""
    return Path(__file__).resolve().parent


def _check_outside_package(path: Path, option: str) -> None:
    root = installed_package_root()
    resolved = path.resolve()
    if resolved == root or root in resolved.parents:
        raise OutputError(f"{option} {path} is inside the installed deltasim package ({root}): writing there would "
                          "change the robot and data every later run uses; choose a folder of your own")


def is_run_file_name(name: str) -> bool:
    """True if a file of this name would be taken for a run's own file (`RUN_FILE_SUFFIXES`)."""
    return name.endswith(RUN_FILE_SUFFIXES)


def check_destination(path: str | os.PathLike, *, run_file: bool = False, what: str = "output",
                      mcap_profile: str | None = None) -> Path:
    """`path` if a file may be written there now, else `OutputError` (one line, naming it and why).

    Refused: a symbolic link at `path` (deltasim never writes through a link, wherever it points);
    an existing folder, FIFO, device or socket; a path inside the installed deltasim package; and,
    unless `run_file` (the writer is the run that owns the file), a run's file: a name ending in
    `RUN_FILE_SUFFIXES`, or an existing file that is an MCAP log. A writer of another kind of MCAP
    file (a ROS 2 bag) names its header's `mcap_profile`: it may write a ``.mcap`` name, and replace
    an existing MCAP file of that profile only. Call it before the first byte (before any work that
    takes long, too); `publishing` calls it again just before writing.
    """
    import stat

    path = Path(path)
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        info = None
    except OSError as exc:
        raise OutputError(f"cannot write {what} {path}: {exc.strerror or exc}") from None
    if info is not None:
        if stat.S_ISLNK(info.st_mode):
            raise OutputError(f"{what} {path} is a symbolic link; deltasim never writes through a link (it would change the "
                              "file it points to): remove the link or choose another name")
        if not stat.S_ISREG(info.st_mode):
            raise OutputError(f"{what} {path} exists and is {file_kind(info.st_mode)}; give a file name")
    _check_outside_package(path, what)
    if run_file:
        return path
    if mcap_profile is not None and path.name.endswith(".mcap") and not path.name.endswith(".partial.mcap"):
        if info is not None and _starts_with_mcap(path) and _mcap_profile(path) != mcap_profile:
            raise OutputError(f"{what} {path} holds an MCAP file that is not a {mcap_profile} file (a run's log?); deltasim "
                              "does not replace it with another command's output: choose another name")
        return path
    if is_run_file_name(path.name):
        suffix = next(s for s in RUN_FILE_SUFFIXES if path.name.endswith(s))
        raise OutputError(f"{what} {path}: a name ending in {suffix} is a run's {_RUN_FILE_KINDS[suffix]}; deltasim "
                          "writes it only for its run (a complete run's files are never replaced by another command's "
                          "output): choose another name")
    if info is not None and _starts_with_mcap(path):
        raise OutputError(f"{what} {path} holds an MCAP run log; deltasim does not replace a log with another command's "
                          "output: choose another name")
    return path


_RUN_FILE_KINDS = {".mcap": "log", ".metrics.json": "metrics file", ".lock": "lock file"}


def _mcap_profile(path: Path) -> str | None:
    """The profile in an MCAP file's Header record (magic, opcode 0x01, length, then the profile
    as a 4-byte length and UTF-8), or None if the first record is not a readable Header."""
    import struct

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        head = os.read(fd, len(MCAP_MAGIC) + 13 + 256)
    except OSError:
        return None
    finally:
        os.close(fd)
    start = len(MCAP_MAGIC)
    if len(head) < start + 13 or head[start] != 0x01:
        return None
    (size,) = struct.unpack_from("<I", head, start + 9)
    profile = head[start + 13:start + 13 + size]
    return profile.decode("utf-8", "replace") if len(profile) == size else None


def _starts_with_mcap(path: Path) -> bool:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        return os.read(fd, len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False
    finally:
        os.close(fd)


def check_folder_destination(path: str | os.PathLike, option: str = "--out") -> Path:
    """`path` if a folder may be written (or replaced) there: not a file or other non-folder, not
    inside the installed deltasim package, no ``a/../b`` over a missing ``a``; else `ConfigError` /
    `OutputError`."""
    import stat

    path = Path(path)
    if not os.fspath(path):
        raise ConfigError(f"{option} is empty; give a folder")
    _check_dot_dot(path, option)
    _check_outside_package(path, option)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        return path
    except OSError as exc:
        raise OutputError(f"{option} {path}: {exc.strerror or exc}") from None
    if not stat.S_ISDIR(info.st_mode):
        raise OutputError(f"{option} {path} exists and is {file_kind(info.st_mode) if not stat.S_ISREG(info.st_mode) else 'a file'}, "
                          "not a folder")
    return path


# -- whole files only --------------------------------------------------------------------------
def _temporary_path(path: Path) -> Path:
    # Hidden (a glob such as *.png never picks it up) and with the destination's suffix, so that
    # tools choosing a format by suffix (matplotlib, ffmpeg) still do.
    stem = path.name[: -len(path.suffix)] if path.suffix else path.name
    return path.with_name(f".{stem[:100]}.{secrets.token_hex(4)}.tmp{path.suffix}")


def remove_stale_temporaries(*paths: str | os.PathLike) -> int:
    """Delete the temporaries `publishing` left for the destinations `paths` (one folder; their
    writer was killed by SIGKILL before it could clean up); how many. Call only while holding the
    lock that makes this process those destinations' one writer: a live writer's temporary looks
    the same."""
    patterns = []
    for destination in map(Path, paths):
        stem = destination.name[: -len(destination.suffix)] if destination.suffix else destination.name
        patterns.append(rf"\.{re.escape(stem[:100])}\.[0-9a-f]{{8}}\.tmp{re.escape(destination.suffix)}")
    if not patterns:
        return 0
    own = re.compile("|".join(patterns))
    try:
        stale = [e.path for e in os.scandir(Path(paths[0]).parent) if e.name.startswith(".") and own.fullmatch(e.name)]
    except OSError:
        return 0
    for name in stale:
        remove_quietly(name)
    return len(stale)


def remove_quietly(path: str | os.PathLike) -> None:
    """Delete a file if it exists (cleaning up after a failure must not raise a second error)."""
    try:
        os.unlink(path)
    except OSError:
        pass


@contextmanager
def publishing(path: str | os.PathLike, action: str = "write", *, run_file: bool = False,
               mcap_profile: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; when the block ends without an exception, rename it onto `path`.

    `path` is checked first (`check_destination`; `run_file` for a run's own log or metrics file,
    `mcap_profile` for an MCAP file of another kind).
    The block writes the whole file to the yielded path (any tool, any format). On an exception
    (Ctrl-C included) the temporary file is removed and `path` is left as it was. An `OSError`
    becomes `FileAccessError` naming `path`. The data are flushed to disk (fsync) before the
    rename, so the new name never points at a file whose data are still in flight.
    """
    path = Path(path)
    check_destination(path, run_file=run_file, mcap_profile=mcap_profile)
    temporary = _temporary_path(path)
    try:
        yield temporary
        _fsync(temporary)
        os.replace(temporary, path)
    except DeltaSimError:
        remove_quietly(temporary)
        raise
    except OSError as exc:
        remove_quietly(temporary)
        raise FileAccessError(f"cannot {action} {path}: {exc.strerror or exc}") from exc
    except BaseException:
        remove_quietly(temporary)
        raise


def _fsync(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        raise  # the block did not write the file: a bug in the caller, let it show
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.EROFS):  # file systems that cannot fsync
            raise
    finally:
        os.close(fd)


def write_bytes(path: str | os.PathLike, data: bytes, action: str = "write", *, run_file: bool = False) -> Path:
    """Write `data` to `path` whole (temporary file, then rename); returns `path`."""
    path = Path(path)
    with publishing(path, action, run_file=run_file) as temporary:
        fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o666)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
    return path


def write_text(path: str | os.PathLike, text: str, action: str = "write", *, run_file: bool = False) -> Path:
    """Write `text` (UTF-8) to `path` whole; returns `path`."""
    return write_bytes(path, text.encode("utf-8"), action, run_file=run_file)


def write_json(path: str | os.PathLike, document: Any, action: str = "write", indent: int | None = 2,
               sort_keys: bool = False, *, run_file: bool = False) -> Path:
    """Write `document` as JSON to `path` whole, with a final newline; returns `path`.

    Raises
    ------
    ConfigError
        If the document holds a non-finite number (naming its key): JSON has no NaN or
        Infinity, and a file that needs them is a result that should not have been produced.
    """
    try:
        text = json.dumps(document, indent=indent, sort_keys=sort_keys, allow_nan=False)
    except ValueError:
        where = _first_non_finite(document)
        raise ConfigError(f"refusing to write {path}: {where or 'a value'} is not a finite number") from None
    return write_text(path, text + "\n", action, run_file=run_file)


def _first_non_finite(value: Any, where: str = "") -> str | None:
    """Dotted key of the first non-finite float in a JSON-like document, or None."""
    if isinstance(value, float) and not math.isfinite(value):
        return f"{where or 'the value'} = {value!r}"
    if isinstance(value, dict):
        items: Any = value.items()
    elif isinstance(value, (list, tuple)):
        items = enumerate(value)
    else:
        return None
    for key, item in items:
        found = _first_non_finite(item, f"{where}.{key}" if where else str(key))
        if found:
            return found
    return None


# -- one writer --------------------------------------------------------------------------------
class OutputLock:
    """Exclusive lock on the outputs named `stem` in `folder`: ``fcntl.flock`` on ``<folder>/<stem>.lock``.

    Use as a context manager. `acquire` never waits: if another process holds the lock it raises
    `OutputError` at once. The lock file is removed on release; one left by a killed process is
    harmless (the kernel released its lock) and is reused.

    Parameters
    ----------
    folder, stem
        Where the outputs are and their common stem (a run name, or ``"batch"`` for a batch folder).
    what
        What is locked, for the message (``"run T1_fopid"``, ``"batch"``).
    """

    def __init__(self, folder: str | os.PathLike, stem: str, what: str | None = None):
        self.path = inside(folder, f"{stem}.lock")
        self.what = what or stem
        self._fd: int | None = None

    def acquire(self) -> OutputLock:
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this object")
        check_destination(self.path, run_file=True, what="lock file")
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o666)
            except OSError as exc:
                if exc.errno == errno.ELOOP:  # a link planted since the check
                    raise OutputError(f"lock file {self.path} is a symbolic link; deltasim never writes through a link") from None
                raise FileAccessError(f"cannot create the lock file {self.path}: {exc.strerror or exc}") from exc
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise OutputError(f"{self.path.parent}: another deltasim process{holder} is writing {self.what} "
                                  f"(lock {self.path.name}); wait for it to finish or use another --out") from None
            except OSError as exc:
                os.close(fd)
                raise FileAccessError(f"cannot lock {self.path}: {exc.strerror or exc}") from exc
            # The previous holder removes the file on release: if it did so between our open and
            # our flock, we hold a lock on a deleted file; start again on the new one.
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        try:  # for the message another process shows; a full disk must not stop the lock itself
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        except OSError:
            pass
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        remove_quietly(self.path)  # while still holding the lock, so nobody else's lock file is removed
        os.close(self._fd)
        self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode().strip()
    except (OSError, UnicodeDecodeError):
        return ""
    return f" (pid {text})" if text.isdigit() else ""


# -- partial files -------------------------------------------------------------------------------
PARTIAL_MARK = ".partial"
"""Inserted before a file's suffix while it is being written, and kept if its run did not complete."""


def partial_path(path: str | os.PathLike) -> Path:
    """The name a file has until its run completes: ``runs/T1_fopid.mcap`` -> ``runs/T1_fopid.partial.mcap``."""
    path = Path(path)
    return path.with_name(f"{path.stem}{PARTIAL_MARK}{path.suffix}")


def save_figure(figure: Any, path: str | os.PathLike, **savefig_options: Any) -> Path:
    """``figure.savefig`` (matplotlib) to `path` whole: drawn to a temporary file, then renamed; returns `path`."""
    path = Path(path)
    with publishing(path, "write the figure") as temporary:
        figure.savefig(temporary, format=path.suffix.lstrip(".") or None, **savefig_options)
    return path
