"""What the commands share: exit codes, the one-line-error parser, argument types, the --out check,
the progress bar, and the scenario options of `run` and `batch`.

Imported while the parser is built, so it imports only the standard library, `deltasim.names`
and `deltasim.scenarios` (pure Python at import) at module level.
"""

from __future__ import annotations

import argparse
import enum
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from deltasim.names import DerivativeInput, VelocitySource

__all__ = [
    "ExitCode",
    "OneLineParser",
    "add_scenario_arguments",
    "output_folder",
    "path_type",
    "positive_int",
    "progress_bar",
    "scenario_from_args",
    "seed_type",
]


class ExitCode(enum.IntEnum):
    """Exit status of every ``deltasim`` command (the only place these numbers are defined)."""

    OK = 0
    METRICS_DIFFER = 1
    """``replay --metrics``: the indexes recomputed from the log differ from the metrics file."""
    INPUT = 2
    """A usage or input error: a bad option, name, value or file (any `DeltaSimError`)."""
    RUN_FAILED = 3
    """A run diverged (its log is kept, marked incomplete), or a run of a batch failed."""
    AT_STOP = 4
    """A run completed but a joint reached a mechanical stop (a shoulder's range, a rod ball joint's cone): its
    log and metrics are written, its results are not those of the motion asked for (``run``; ``batch`` when no
    run failed). docs/outputs.md, "Exit status"."""
    INTERNAL = 70
    """A bug (EX_SOFTWARE): any exception that is not a `DeltaSimError`."""
    INTERRUPTED = 130
    """Ctrl-C (128 + SIGINT): logs written so far are kept, marked incomplete."""
    TERMINATED = 143
    """SIGTERM (128 + 15: ``kill``, a scheduler's end of job): as Ctrl-C, logs written so far are kept, marked incomplete."""
    PIPE_CLOSED = 141
    """The reader of stdout went away (``deltasim model | head -1``): 128 + SIGPIPE, what a shell
    reports for any filter stopped that way; nothing is printed."""


MAX_SHOWN_CHARACTERS = 60
"""An argument echoed in an error message is cut to this many characters (a 100 KB argument is not a line)."""


def shown(text: str) -> str:
    """`text` quoted for an error message, cut to `MAX_SHOWN_CHARACTERS` with its length said."""
    if len(text) <= MAX_SHOWN_CHARACTERS:
        return repr(text)
    return f"{text[:MAX_SHOWN_CHARACTERS]!r}... ({len(text)} characters)"


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line usage errors (the usage block is in --help), long arguments cut short."""

    def error(self, message: str) -> NoReturn:
        import re

        message = " ".join(message.split())  # one line, whatever the argument held
        message = re.sub("'([^']{" + str(MAX_SHOWN_CHARACTERS + 1) + ",})'", lambda m: shown(m.group(1)), message)
        print(f"{self.prog}: error: {message[:1000]} (see '{self.prog} --help')", file=sys.stderr)
        raise SystemExit(ExitCode.INPUT)


def seed_type(text: str) -> int:
    """argparse type of --seed: a whole number in [0, 2**63)."""
    try:
        value = int(text) if len(text) <= 40 else None
    except ValueError:
        value = None
    if value is None:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {shown(text)}") from None
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"expected a whole number in [0, 2**63), got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1."""
    try:
        value = int(text) if len(text) <= 40 else None
    except ValueError:
        value = None
    if value is None:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {shown(text)}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {value}")
    return value


def output_folder(path: Path, option: str = "--out") -> Path:
    """Create --out if needed; a one-line error if it is a file or cannot be created (`deltasim.outputs.output_folder`)."""
    from deltasim.outputs import output_folder as create

    return create(path, option)


def path_type(text: str) -> Path:
    """argparse type of a file or folder option: a non-empty path (``--out ""`` would mean the current folder)."""
    if not text:
        raise argparse.ArgumentTypeError("expected a path, got an empty string")
    return Path(text)


def progress_bar(label: str, enabled: bool) -> Callable[[float], None] | None:
    """A progress callback drawing ``label [####....]  42.0%  12 s left`` on stderr, or None if not `enabled`."""
    if not enabled:
        return None
    import time

    width = 30
    started = time.perf_counter()

    def show(fraction: float) -> None:
        filled = int(round(fraction * width))
        elapsed = time.perf_counter() - started
        if fraction >= 1.0:
            tail, end = f"  {elapsed:.0f} s", "\n"
        else:
            tail, end = (f"  {elapsed * (1 - fraction) / fraction:.0f} s left" if fraction > 0 else ""), ""
        print(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {fraction * 100:5.1f}%{tail}   ", end=end, file=sys.stderr, flush=True)

    return show


# -- scenario options of `run` and `batch` -----------------------------------------------------
def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by `run` and `batch`: scenario files, effect parameters, the sensing choices.

    The effect parameters change the effects a scenario has (a preset's, or a file's) and are
    ignored by scenarios without that effect (but checked all the same); unset, each effect keeps
    its own value.
    """
    from deltasim.effects import Payload, SensorNoise, TorqueDisturbance

    d, pl, nz = TorqueDisturbance(), Payload(), SensorNoise()
    g = p.add_argument_group("scenario effects (Section 5; docs/scenarios.md)")
    g.add_argument("--disturbance-start", type=float, metavar="S", help=f"disturbance onset, absolute time (default {d.start_s} s)")
    g.add_argument("--disturbance-duration", type=float, metavar="S", help=f"how long the disturbance lasts (default {d.duration_s} s)")
    g.add_argument("--disturbance-amplitude", type=float, metavar="NM", help=f"eq. 47 amplitude (default {d.amplitude_nm:g} N·m)")
    g.add_argument("--payload-kg", type=float, metavar="KG", help=f"payload mass (default {pl.mass_kg} kg)")
    g.add_argument("--noise-deg", type=float, metavar="DEG", help=f"position noise half-width (uniform) or standard deviation (default ±{nz.position_deg} deg)")
    g.add_argument("--noise-rate-hz", type=float, metavar="HZ", help=f"noise draws per second, held between draws (default {nz.rate_hz:g} Hz)")
    g.add_argument("--velocity", choices=VelocitySource.values(), default=None,
                   help="controller's velocity signal: the velocity sensor or the difference of the measured position "
                        "(default: the scenario's, sensor)")
    g.add_argument("--fopid-derivative", choices=DerivativeInput.values(), default=DerivativeInput.RATE.value,
                   help="FOPID D^mu acts on the error (eq. 35 as printed) or D^(mu-1) on the velocity error (default %(default)s)")


def scenario_from_args(args: argparse.Namespace, condition: str | None, scenario_file: Path | None = None):
    """The `Scenario` named by `condition` (presets joined by '+') and/or a scenario file, with the
    effect parameters given on the command line."""
    import dataclasses

    from deltasim.scenarios import resolve_scenario

    scenario = resolve_scenario(condition, scenario_file).with_parameters(
        disturbance=_given(start_s=args.disturbance_start, duration_s=args.disturbance_duration, amplitude_nm=args.disturbance_amplitude),
        payload=_given(mass_kg=args.payload_kg),
        noise=_given(position_deg=args.noise_deg, rate_hz=args.noise_rate_hz),
    )
    return dataclasses.replace(scenario, velocity_source=args.velocity) if args.velocity else scenario


def _given(**values):
    return {k: v for k, v in values.items() if v is not None}


def check_controller_args(controllers, ctrl_args: str | None) -> None:
    """Refuse ``--ctrl-args`` when no controller named takes them (built-ins take their gains from
    ``--gains``): ignored silently, they would look applied."""
    from deltasim.control.plugins import ControllerSpec, parse_controller_args
    from deltasim.errors import ConfigError

    if parse_controller_args(ctrl_args) and all(ControllerSpec(c).is_builtin for c in controllers):
        raise ConfigError(f"--ctrl-args are keyword arguments of a plug-in controller (FILE.py:NAME); {', '.join(controllers)} "
                          "take(s) no arguments: their gains come from --gains, their model from --model")


# -- the robot of `run`, `batch`, `replay`, `identify`, `tune` ---------------------------------------
def add_robot_argument(p: argparse.ArgumentParser, what: str = "the robot to simulate") -> None:
    """``--robot DIR``: a robot folder written by ``deltasim model --geometry ROBOT.json --out DIR``."""
    p.add_argument("--robot", type=Path, metavar="DIR",
                   help=f"{what}: a robot folder from 'deltasim model --geometry ROBOT.json --out DIR' (docs/robots.md; "
                        "default: the authors' delta)")


def model_default(args: argparse.Namespace, robot) -> str:
    """``--model`` as given, or its default on this robot: the authors' θ on the authors' delta,
    the robot's own physical model on any other (the authors' θ belongs to their robot)."""
    from deltasim.names import ParametersPreset
    from deltasim.robot.folder import is_authors_robot

    if args.model is not None:
        return str(args.model)
    return ParametersPreset.AUTHORS.value if is_authors_robot(robot) else ParametersPreset.ROBOT.value
