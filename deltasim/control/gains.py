"""Controller gains as data: the IOPID and FOPID gain sets' JSON files and presets, and the
built-in outer loops built from them (`make_controller`). The gain sets themselves are
`deltasim.control.gain_sets` (importable from here too).

Presets (``source`` of :func:`load_gains`):

* ``paper``: Table 4 of the paper (``deltasim/data/gains/paper.json``). FOPID k_p 2861, k_i 10500,
  k_d 350, λ 1.1, μ 0.88; IOPID k_p 6480, k_i 3200, k_d 160. Table 4 prints k_d = 160 although
  eq. (33) with ζ = 1, ω_n = 80 rad/s, β = 0.5 gives 160.5; the preset keeps Table 4's 160.
* ``tuned``: this project's FOPID from :func:`deltasim.control.tuning.tune_fopid` and the IOPID
  of eq. (33) exactly (k_d 160.5), written by ``deltasim tune --write tuned.json`` and copied to
  ``deltasim/data/gains/tuned.json`` (no command writes into the installed package itself).
* any other string: a path to a JSON file in the same format.

File format: ``{"fopid": {"kp": .., "ki": .., "kd": .., "lam": .., "mu": ..},
"iopid": {"kp": .., "ki": .., "kd": ..}, "note": ".."}`` (either controller may be absent).

References
----------
Angel & Viola (2018), eq. (33), Table 4.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any, cast

from deltasim.config import read_json_file
from deltasim.control.gain_sets import FOPIDGains, Gains, IOPIDGains
from deltasim.errors import ConfigError, user_file
from deltasim.names import Controller, GainsPreset
from deltasim.outputs import write_json
from deltasim.resources import data_path

__all__ = [
    "GAINS_DIR",
    "FOPIDGains",
    "Gains",
    "IOPIDGains",
    "load_gain_sets",
    "load_gains",
    "load_gains_file",
    "make_controller",
    "save_gains_file",
]

GAINS_DIR = data_path("gains")
"""Folder of the preset gain files."""

# Named gain sources are `GainsPreset` (anything else is read as a path); controller names are
# `Controller` (both in `deltasim.names`).


_GAIN_TYPES = {Controller.FOPID.value: FOPIDGains, Controller.IOPID.value: IOPIDGains}


def _check_controller(controller: str) -> str:
    if not Controller.has(controller):
        raise ConfigError(f"unknown controller {controller!r}; choose one of: {Controller.listing()}")
    return str(controller)


def _gains_from_dict(controller: str, entry: Any, origin: str) -> Gains:
    cls = _GAIN_TYPES[controller]
    fields = [f.name for f in dataclasses.fields(cls)]
    if not isinstance(entry, dict):
        raise ConfigError(f"{origin}: '{controller}' must be an object with keys {', '.join(fields)}")
    missing = [f for f in fields if f not in entry]
    extra = [k for k in entry if k not in fields]
    if missing or extra:
        raise ConfigError(
            f"{origin}: '{controller}' needs exactly keys {', '.join(fields)}"
            + (f"; missing {', '.join(missing)}" if missing else "")
            + (f"; unexpected {', '.join(extra)}" if extra else "")
        )
    bad = [f for f in fields if isinstance(entry[f], bool) or not isinstance(entry[f], (int, float))]
    if bad:
        raise ConfigError(f"{origin}: '{controller}' gain(s) {', '.join(bad)} must be numbers, got "
                          + ", ".join(f"{f}={entry[f]!r}" for f in bad))
    gains = cls(**{f: float(entry[f]) for f in fields})
    if gains.kp == gains.ki == gains.kd == 0.0:
        raise ConfigError(f"{origin}: '{controller}' gains kp, ki and kd are all zero: the loop would have no feedback at all "
                          "(the computed torque alone, open loop); give kp > 0")
    return gains


def load_gains_file(path: str | Path) -> dict[str, Gains]:
    """All gain sets in a gains JSON file, keyed by controller name."""
    path = Path(path)
    document = read_json_file(path, "gains file", ConfigError)
    if not isinstance(document, dict):
        raise ConfigError(f"{path}: a gains file must be a JSON object with keys {', '.join(Controller.values())}")
    return {name: _gains_from_dict(name, document[name], str(path)) for name in Controller.values() if name in document}


def save_gains_file(path: str | Path, gains: dict[str, Gains], note: str = "") -> Path:
    """Write gain sets (keyed by controller name) to a gains JSON file; returns the path."""
    document: dict[str, Any] = {}
    for name, value in gains.items():
        _check_controller(name)
        if not isinstance(value, _GAIN_TYPES[name]):
            raise ConfigError(f"gains for {name} must be {_GAIN_TYPES[name].__name__}, got {type(value).__name__}")
        document[name] = asdict(value)
    if note:
        document["note"] = note
    path = Path(path)
    with user_file(path, "write the gains file"):
        path.parent.mkdir(parents=True, exist_ok=True)
    return write_json(path, document, "write the gains file")


def _source_path(source: str) -> Path:
    """The gains file of a preset or a path; an unknown name lists the presets."""
    if GainsPreset.has(source):
        return GAINS_DIR / f"{source}.json"
    path = Path(source)
    # Anything that looks like a file is read as one, so that a missing file, a folder or a
    # symlink loop is reported as what it is, not as an unknown preset.
    if os.path.lexists(path):
        return path
    if path.suffix.lower() == ".json" or "/" in str(source) or "\\" in str(source):
        raise ConfigError(f"gains file {path} does not exist; a gains source is a preset ({GainsPreset.listing()}) or a path to a JSON file")
    raise ConfigError(f"unknown gains source {source!r}; choose one of: {GainsPreset.listing()}, or a path to a JSON file")


def load_gain_sets(source: str = GainsPreset.PAPER) -> dict[str, Gains]:
    """Every gain set of a preset (`GainsPreset`) or a gains JSON file, keyed by controller name.

    Raises
    ------
    ConfigError
        Unknown preset or missing file (the message lists the presets), or a malformed file.
    """
    return load_gains_file(_source_path(source))


def load_gains(controller: str, source: str = GainsPreset.PAPER) -> Gains:
    """Gains for ``controller`` (`Controller`) from a preset (`GainsPreset`) or a JSON path.

    Raises
    ------
    ConfigError
        Unknown controller, missing file, or a file without that controller's gains.
    """
    controller = _check_controller(controller)
    path = _source_path(source)
    sets = load_gains_file(path)
    if controller not in sets:
        keys = sorted(read_json_file(path, "gains file", ConfigError))
        hint = "; it looks like a parameter file from `deltasim identify`: pass it to --model" if "model" in keys and "parameters" in keys else ""
        raise ConfigError(f"{path} has no '{controller}' gains (it has keys: {', '.join(keys) or 'none'}){hint}")
    return sets[controller]


def make_controller(controller: str, gains: Gains, dt_s: float = 0.001, **options: Any):
    """Build the joint controller (`Controller`) with ``gains`` at control period ``dt_s``.

    ``options`` go to the controller's constructor (FOPID: ``derivative_input``,
    ``operator_spec``). Returns an object satisfying :class:`deltasim.control.OuterLoop`.

    Raises
    ------
    ConfigError
        Unknown controller, gains of the other controller, an option the controller does not
        take, or an option value it rejects.
    """
    import inspect

    controller = _check_controller(controller)
    if not isinstance(gains, _GAIN_TYPES[controller]):
        raise ConfigError(
            f"{controller} needs {_GAIN_TYPES[controller].__name__}, got {type(gains).__name__}"
        )
    factory: Callable[..., Any]
    if controller == Controller.IOPID:
        from deltasim.control.pid import IOPIDController

        factory = cast(Callable[..., Any], IOPIDController)  # both take (gains, dt_s, **options)
    else:
        from deltasim.control.fopid import FOPIDController

        factory = cast(Callable[..., Any], FOPIDController)
    accepted = [name for name in inspect.signature(factory).parameters if name not in ("gains", "dt_s")]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ConfigError(f"bad option for {controller}: {', '.join(unknown)} (valid: {', '.join(accepted) or 'none'})")
    return factory(gains, dt_s=dt_s, **options)
