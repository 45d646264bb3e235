"""Controllers users bring: ``FILE.py:NAME`` or ``package.module:NAME`` specs, loaded and checked.

``NAME`` is a class or a function in that file or module. deltasim calls it with ``dt_s=`` (the
control period, s) and the user's keyword arguments (``--ctrl-args '{"kp": 100}'``), and the
result must satisfy `deltasim.control.interface.Controller` (``reset`` and ``torque``).

What ran is recorded in the run log's metadata: the spec, the arguments and, for a file, the
SHA-256 of its source, so a result can be traced to the exact controller code.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deltasim.config import read_capped
from deltasim.errors import ConfigError
from deltasim.names import Controller as BuiltinController

__all__ = ["ControllerSpec", "LoadedController", "load_controller", "parse_controller_args"]

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_MODULE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")
MAX_CONTROLLER_FILE_BYTES = 10_000_000
"""A controller's source file; anything larger is not one."""


def parse_controller_args(text: str | None) -> dict[str, Any]:
    """The ``--ctrl-args`` JSON object (``{}`` when absent): keyword arguments of a plug-in's factory."""
    if text is None or text == "":
        return {}
    try:
        value = json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:
        raise ConfigError(f"--ctrl-args is not a JSON object: {str(exc).splitlines()[0]}") from None
    if not isinstance(value, dict):
        raise ConfigError(f"--ctrl-args must be a JSON object of keyword arguments, got {type(value).__name__}")
    return value


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


@dataclass(frozen=True)
class ControllerSpec:
    """A controller as the user names it: a built-in (``fopid``, ``iopid``) or a plug-in spec."""

    text: str

    @property
    def is_builtin(self) -> bool:
        return BuiltinController.has(self.text)

    @property
    def label(self) -> str:
        """What the run is called after: the built-in name or the plug-in's ``NAME``."""
        return self.text if self.is_builtin else self._split()[1]

    def _split(self) -> tuple[str, str]:
        source, sep, name = self.text.rpartition(":")
        if not sep or not source or not _NAME.fullmatch(name):
            raise ConfigError(f"controller {self.text!r}: expected {BuiltinController.listing(' or ')}, FILE.py:NAME or "
                              "package.module:NAME (NAME a class or function)")
        return source, name

    def check(self) -> None:
        """Cheap syntax check (no import): a ConfigError if the spec cannot name a controller."""
        if not self.is_builtin:
            self._split()


@dataclass(frozen=True)
class LoadedController:
    """A plug-in controller, built, with what identifies it."""

    controller: Any
    metadata: dict


def load_controller(spec: ControllerSpec, dt_s: float, args: dict[str, Any]) -> LoadedController:
    """Import the plug-in named by `spec`, build it with ``dt_s`` and `args`, check its interface.

    Raises
    ------
    ConfigError
        No such file or module, no such name, a factory that refuses the arguments or raises, or a
        result without ``reset`` and ``torque`` — one line naming the spec.
    """
    source, name = spec._split()
    metadata: dict[str, Any] = {"spec": spec.text, "name": name, "args": args}
    if source.endswith(".py") or "/" in source or "\\" in source:
        module, sha256 = _module_from_file(Path(source), spec.text)
        metadata.update(file=str(Path(source)), sha256=sha256)
    else:
        if not _MODULE.fullmatch(source):
            raise ConfigError(f"controller {spec.text!r}: {source!r} is neither a .py file nor a module name")
        try:
            module = importlib.import_module(source)
        except ImportError as exc:
            raise ConfigError(f"controller {spec.text!r}: cannot import module {source!r}: {exc}") from None
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # the user's code, at import: sys.exit() or anything else it raises
            raise ConfigError(f"controller {spec.text!r}: importing module {source!r} {_what_it_did(exc)}") from None
        metadata["module"] = source
    factory = getattr(module, name, None)
    if factory is None or not callable(factory):
        raise ConfigError(f"controller {spec.text!r}: {source} has no class or function {name!r}")
    try:
        controller = factory(dt_s=dt_s, **args)
    except TypeError as exc:
        raise ConfigError(f"controller {spec.text!r}: {name}(dt_s=..., **ctrl-args) failed: {exc}") from None
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # the user's code: any failure to build (sys.exit included) is bad input
        raise ConfigError(f"controller {spec.text!r}: building it {_what_it_did(exc)}") from None
    missing = [m for m in ("reset", "torque") if not callable(getattr(controller, m, None))]
    if missing:
        raise ConfigError(f"controller {spec.text!r}: {name}(...) returned a {type(controller).__name__} without "
                          f"{' and '.join(missing)} (see deltasim.control.Controller)")
    return LoadedController(controller, metadata)


def _module_from_file(path: Path, spec_text: str):
    """Import a controller's source file as a private module; (module, SHA-256 of the source)."""
    if not path.exists():
        raise ConfigError(f"controller {spec_text!r}: no such file {path}")
    source = read_capped(path, MAX_CONTROLLER_FILE_BYTES, "controller file", ConfigError)
    sha256 = hashlib.sha256(source).hexdigest()
    module_name = f"deltasim_plugin_{sha256[:16]}"
    if module_name in sys.modules:  # the same source already imported in this process
        return sys.modules[module_name], sha256
    loader_spec = importlib.util.spec_from_file_location(module_name, path)
    if loader_spec is None or loader_spec.loader is None:
        raise ConfigError(f"controller {spec_text!r}: cannot import {path}")
    module = importlib.util.module_from_spec(loader_spec)
    sys.modules[module_name] = module
    folder = str(path.resolve().parent)
    sys.path.insert(0, folder)  # so the file can import the modules beside it
    try:
        loader_spec.loader.exec_module(module)
    except KeyboardInterrupt:
        del sys.modules[module_name]
        raise
    except BaseException as exc:  # sys.exit() at import must not end deltasim with the plug-in's status
        del sys.modules[module_name]
        raise ConfigError(f"controller {spec_text!r}: importing {path} {_what_it_did(exc)}") from None
    finally:
        sys.path.remove(folder)
    return module, sha256


def _what_it_did(exc: BaseException) -> str:
    """``called sys.exit(3)`` or ``raised ValueError: ...``, one line."""
    if isinstance(exc, SystemExit):
        return f"called sys.exit({exc.code!r})"
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"raised {type(exc).__name__}: {text}".rstrip(": ")
