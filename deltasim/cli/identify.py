"""``deltasim identify``: identify the dynamic model from run logs (IDIM: LS, WLS, IV, RLS) and validate it."""

from __future__ import annotations

import argparse

from deltasim.cli.common import ExitCode, add_robot_argument, path_type, positive_int
from deltasim.names import RENAMED_IDENTIFICATION_METHODS, DynamicModel, IdentificationMethod

_REMOVED_OPTIONS = ("window", "polyorder", "raw_torque")
"""Savitzky-Golay options of earlier versions (the filter is now chosen from the closed-loop bandwidth)."""


def _method(text: str) -> str:
    if text in RENAMED_IDENTIFICATION_METHODS:
        raise argparse.ArgumentTypeError(f"'{text}' is now called '{RENAMED_IDENTIFICATION_METHODS[text]}' (ordinary least squares)")
    if not IdentificationMethod.has(text):
        raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {IdentificationMethod.listing()})")
    return text


def _frequency(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a frequency in Hz, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive frequency in Hz, got {text}")
    return value


def add_parser(sub) -> None:
    """Register ``deltasim identify`` on the CLI's subparsers."""
    p = sub.add_parser("identify", help="identify the dynamic model from run logs (LS, WLS, IV, RLS) and validate it",
                       description="Identify the paper's (eq. 20) or the physical (eq. 14-15) dynamic model from MCAP run logs, "
                                   "using only what a drive provides (encoder angles, a velocity sensor if the robot has one, the "
                                   "commanded torque). Several logs of one robot are stacked.")
    p.add_argument("logs", type=path_type, nargs="+", metavar="LOG", help="identification log(s) (the paper uses T1; `deltasim excite` designs one)")
    p.add_argument("--validate", type=path_type, nargs="+", default=[], metavar="LOG", help="validation log(s) (the paper uses T2; default: none)")
    p.add_argument("--model", choices=DynamicModel.values(), default=DynamicModel.PHYSICAL.value, help="dynamic model (default %(default)s)")
    p.add_argument("--method", type=_method, default=IdentificationMethod.IV.value, metavar="{" + ",".join(IdentificationMethod.values()) + "}",
                   help="ordinary, weighted least squares, instrumental variables (instruments from the identified model simulated "
                        "in the logs' closed loop), or recursive least squares (eq. 17-19) (default %(default)s)")
    p.add_argument("--cutoff-hz", type=_frequency, metavar="HZ",
                   help="parallel-filter cut-off (default: the closed-loop bandwidth of the logs' controller / 8: 4.7 Hz for Table 4's FOPID)")
    p.add_argument("--position-cutoff-hz", type=_frequency, metavar="HZ", help="position-filter cut-off, Hz (default 2 x --cutoff-hz)")
    p.add_argument("--decimate", type=positive_int, metavar="N", help="keep every N-th sample after the parallel filter (default 0.4 f_s / cut-off)")
    p.add_argument("--no-velocity-sensor", action="store_true", help="differentiate the angles even when the log has a velocity sensor")
    p.add_argument("--iterations", type=positive_int, default=10, help="IV: at most this many iterations (default %(default)s)")
    p.add_argument("--forgetting", type=float, default=1.0, help="RLS forgetting factor λ in (0, 1] (default %(default)s)")
    p.add_argument("--initial-covariance", type=float, default=1e6, metavar="DELTA", help="RLS P(0) = δ I (default %(default)g)")
    p.add_argument("--friction", action="store_true", help="physical model: add a viscous joint friction parameter")
    p.add_argument("--out", type=path_type, help="parameter file to write (default <first log's stem>_<model>.json beside it)")
    p.add_argument("--plot", action="store_true", help="also draw measured vs predicted torque per joint (PNG beside --out)")
    add_robot_argument(p, "the robot the logs were made on, if it is not where they say (default: the logs')")
    for name in _REMOVED_OPTIONS:  # accepted only to say what replaced them
        p.add_argument("--" + name.replace("_", "-"), dest=name, nargs="?", const=True, default=None, help=argparse.SUPPRESS)
    p.set_defaults(handler=handle)


def _options_of(args: argparse.Namespace) -> list[str]:
    """The options that shaped the result, as command-line words (for the file's provenance)."""
    words = ["--model", args.model, "--method", args.method]
    if args.validate:
        words += ["--validate", *map(str, args.validate)]
    if args.method == IdentificationMethod.RLS:
        words += ["--forgetting", f"{args.forgetting:g}", "--initial-covariance", f"{args.initial_covariance:g}"]
    if args.method == IdentificationMethod.IV:
        words += ["--iterations", str(args.iterations)]
    for option in ("cutoff_hz", "position_cutoff_hz", "decimate"):
        value = getattr(args, option)
        if value is not None:
            words += ["--" + option.replace("_", "-"), f"{value:g}"]
    words += ["--no-velocity-sensor"] * bool(args.no_velocity_sensor) + ["--friction"] * bool(args.friction)
    if args.robot is not None:
        words += ["--robot", str(args.robot)]
    return words


def handle(args: argparse.Namespace) -> ExitCode:
    """Identify, print the estimates, their deviations and the fits, write the parameter file (and plot)."""
    from deltasim.differentiation import IdentificationFilter
    from deltasim.errors import ConfigError
    from deltasim.identification.model import SCALED_CONDITION_WARNING
    from deltasim.identification.procedure import identify, write_parameter_file
    from deltasim.identification.report import format_estimates, format_nrmse, plot_predictions
    from deltasim.outputs import check_destination
    from deltasim.plant import route_mujoco_warnings_to_logging

    route_mujoco_warnings_to_logging()  # the truth column compiles the robot: MuJoCo's text never goes to MUJOCO_LOG.TXT here

    removed = [name for name in _REMOVED_OPTIONS if getattr(args, name) is not None]
    if removed:
        raise ConfigError(f"--{removed[0].replace('_', '-')} belonged to the Savitzky-Golay filter of earlier versions; the filters are now "
                          "zero-phase Butterworth low-passes chosen from the closed-loop bandwidth (--cutoff-hz, --position-cutoff-hz, --decimate)")
    first = args.logs[0]
    out = args.out or first.with_name(f"{first.stem}_{args.model}.json")
    check_destination(out, what="the parameter file")  # before the (slow) identification: never a run's log or metrics file, a link, a folder
    if args.plot:
        check_destination(out.with_suffix(".png"), what="--plot figure")
    filt = IdentificationFilter(cutoff_hz=args.cutoff_hz, position_cutoff_hz=args.position_cutoff_hz, decimation=args.decimate)
    result = identify(args.logs, model=args.model, method=args.method, validate=args.validate or None, filter=filt,
                      friction=args.friction, use_velocity_sensor=not args.no_velocity_sensor, forgetting=args.forgetting,
                      initial_covariance=args.initial_covariance, iv_iterations=args.iterations,
                      robot_dir=args.robot)
    f = result.filter
    detail = ""
    if result.method == IdentificationMethod.RLS:
        detail = f" (λ = {result.forgetting:g}, P(0) = {result.initial_covariance:g} I)"
    elif result.method == IdentificationMethod.IV and result.iv_iterations:
        n = len(result.iv_iterations)
        detail = f" ({n} iteration{'s' * (n != 1)}, {'settled' if result.iv_settled else 'not settled'}: last change {result.iv_iterations[-1].change:.2g})"
    logs = ", ".join(f"{fit.source} ({fit.samples} samples, velocity from {fit.velocity})" for fit in result.identification)
    print(f"{result.model} model, {result.method}{detail} on {logs}")
    bandwidth = f" = closed-loop bandwidth {f.bandwidth_hz:.3g} Hz / 8" if f.bandwidth_hz and args.cutoff_hz is None else ""
    print(f"filters: parallel {f.cutoff_hz:.3g} Hz{bandwidth}, position {f.position_cutoff_hz:.3g} Hz, decimation {f.decimation} "
          f"({result.equations} equations for {len(result.parameters.names)} parameters)")
    print(f"condition number of the observation matrix: {result.condition_number:.4g} (columns scaled to unit norm), "
          f"{result.condition_number_unscaled:.4g} (unscaled)")
    if result.condition_number > SCALED_CONDITION_WARNING:
        print("warning: poorly conditioned observation matrix; the estimates are sensitive to noise and model error")
    print(format_estimates(result))
    print(format_nrmse(result))
    write_parameter_file(result, out, command=" ".join(["deltasim identify", *map(str, args.logs), *_options_of(args)]))
    print(f"parameters: {out}")
    if args.plot:
        print(f"figure:     {plot_predictions(result, out.with_suffix('.png'))}")
    return ExitCode.OK
