"""Configuration as data: the one way JSON input files are read, and frozen dataclasses rebuilt from them."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import stat
from pathlib import Path
from typing import Any


def dataclass_kwargs(cls, data: dict, what: str, error: type[Exception]) -> dict:
    """Constructor arguments of dataclass `cls` from `data`; unknown keys raise `error` naming them.

    Lists become tuples (JSON has no tuples; the dataclasses are frozen and hashable).
    """
    if not isinstance(data, dict):
        raise error(f"{what}: expected an object of fields, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise error(f"{what}: unknown field(s) {unknown}; valid: {sorted(names)}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}


MAX_JSON_FILE_BYTES = 64 * 1024 * 1024
"""Largest JSON input file read (a trajectory of 10⁵ waypoints takes about 2 MB)."""


def read_capped(path: str | os.PathLike, cap_bytes: int, what: str, error: type[Exception]) -> bytes:
    """The bytes of the input file `path`, at most `cap_bytes`; every way it can be bad is one `error` naming it.

    `what` names the file's kind in messages (``"mesh"``). A folder, a missing or unreadable file,
    a symlink loop and a file over the cap each say so. The size is checked before the file is
    read (cheap limits first), and no more than the cap is ever read (a file that grows, or
    ``/dev/zero``, is caught too).
    """
    path = Path(path)
    if path.is_dir():
        raise error(f"{what} {path} is a folder, not a file")
    try:
        info = path.stat()
        if not stat.S_ISREG(info.st_mode):  # a FIFO without a writer would block for ever, a device never ends
            raise error(f"{what} {path} is {file_kind(info.st_mode)}, not a regular file; deltasim reads inputs of known size")
        size = info.st_size
        if size <= cap_bytes:
            # O_NONBLOCK: a FIFO put in its place since the check does not block the open
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
            with open(fd, "rb") as f:
                if not stat.S_ISREG(os.fstat(fd).st_mode):
                    raise error(f"{what} {path} is not a regular file; deltasim reads inputs of known size")
                os.set_blocking(fd, True)
                data = f.read(cap_bytes + 1)
    except OSError as exc:
        hint = " (a symbolic link loop)" if exc.errno == errno.ELOOP else ""
        raise error(f"cannot read {what} {path}: {exc.strerror or exc}{hint}") from None
    if size > cap_bytes:
        raise error(f"{what} {path}: {size} bytes is larger than the {cap_bytes} bytes a {what} may be")
    if len(data) > cap_bytes:  # grew while being read, or a device
        raise error(f"{what} {path}: larger than the {cap_bytes} bytes a {what} may be")
    return data


def file_kind(mode: int) -> str:
    """What a file of `mode` (``st_mode``) is, for a message: "a folder", "a FIFO (named pipe)", "a
    device", "a socket", or "not a regular file"."""
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def read_json_file(path: str | os.PathLike, what: str, error: type[Exception]) -> Any:
    """The parsed contents of the JSON file `path`; every way it can be bad is one `error` naming it.

    `what` names the file's kind in messages (``"gains file"``). A missing file, a folder, a
    symlink loop, a file over `MAX_JSON_FILE_BYTES`, bytes that are not UTF-8, invalid JSON and
    JSON nested too deeply for the parser (``[[[[...]]]]``: Python's RecursionError) each say so.
    The size is checked before the file is read, and no more than the limit is ever read.
    """
    data = read_capped(path, MAX_JSON_FILE_BYTES, what, error)
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise error(f"{what} {path} is not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    except json.JSONDecodeError as exc:
        raise error(f"{what} {path} is not valid JSON: {exc}") from None
    except RecursionError:
        raise error(f"{what} {path} is nested too deeply to be a {what} (thousands of brackets)") from None
    except ValueError as exc:  # the parser's own limits: an integer of more than 4300 digits
        raise error(f"{what} {path} is not valid JSON for deltasim: {exc}") from None
