"""``deltasim compare A B``: another simulator's results against deltasim's, on one time base.

A and B are each a deltasim log (``.mcap``), a ``deltasim torques`` CSV, or a foreign table (CSV or
whitespace columns under a header, such as an ADAMS ``.tab`` spreadsheet export). Per joint: the
RMS of each, RMS(A − B) / RMS(B) (B is the reference), the correlation and the peaks; an overlay
figure and a JSON file in ``--out`` (docs/migrating-from-adams.md).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from deltasim.cli.common import ExitCode, output_folder, path_type


def _numbers(kind: type, count: int = 3):
    def parse(text: str):
        try:
            values = tuple(kind(v) for v in text.replace(" ", "").split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {count} comma-separated numbers, got {text!r}") from None
        if len(values) == 1 and count == 3 and kind is float:
            values = values * 3
        if len(values) != count:
            raise argparse.ArgumentTypeError(f"expected {count} comma-separated numbers, got {text!r}")
        return values
    return parse


def _times(text: str) -> tuple[float, ...]:
    """``--jump-times``: finite times in seconds, comma-separated."""
    try:
        values = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated times in s, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"every time must be a finite number of s, got {text!r}")
    return values


def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(","))
    if len(names) != 3 or not all(names):
        raise argparse.ArgumentTypeError(f"expected three comma-separated column names (joints 1, 2, 3), got {text!r}")
    return names


def add_parser(sub) -> None:
    """Register ``deltasim compare`` on the CLI's subparsers."""
    from deltasim.names import Quantity
    from deltasim.units import TORQUE_UNITS

    p = sub.add_parser("compare", help="compare torques (or joint angles) of two runs or simulators: RMS, difference, correlation, peaks, figure",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", type=path_type, metavar="A", help="a deltasim log (.mcap), a deltasim torques CSV, or a table")
    p.add_argument("b", type=path_type, metavar="B", help="the same kinds; the reference of the relative difference")
    p.add_argument("--quantity", choices=Quantity.values(), default=Quantity.TORQUE.value, help="what to compare (default %(default)s)")
    for side in ("a", "b"):
        g = p.add_argument_group(f"reading {side.upper()} (a table; a deltasim log or torques CSV knows its own)")
        g.add_argument(f"--{side}-columns", type=_names, metavar="C1,C2,C3", help="the three joints' columns (default: the only three besides time)")
        g.add_argument(f"--{side}-time", metavar="NAME", help="the time column (default: t, time, t_s ... or the first)")
        g.add_argument(f"--{side}-time-unit", metavar="UNIT", help="s or ms (default: ms if the column's name ends in _ms, else s)")
        g.add_argument(f"--{side}-unit", metavar="UNIT", help=f"the values' unit: {', '.join(TORQUE_UNITS)}, or rad, deg (default N*m, rad)")
        g.add_argument(f"--{side}-sign", type=_numbers(float), default=(1.0, 1.0, 1.0), metavar="S[,S,S]",
                       help="1 or -1, all joints or each: -1 where its positive torque lowers the arm (deltasim's lifts it) (default 1)")
        g.add_argument(f"--{side}-order", type=_numbers(int), default=(1, 2, 3), metavar="J,J,J",
                       help="which joint (1-3) each of its three columns is (default 1,2,3)")
        g.add_argument(f"--{side}-shift-ms", type=float, default=0.0, metavar="MS", help="added to its times (default 0)")
    p.add_argument("--dt-ms", type=float, metavar="MS", help="period of the common grid (default: the coarser side's sample period)")
    p.add_argument("--exclude-jumps", type=float, default=0.0, metavar="MS",
                   help="leave out ±MS ms around every acceleration jump of the motion (from the side that has accelerations, or --jump-times) "
                        "(default 0: none)")
    p.add_argument("--jump-times", type=_times, metavar="S,S,...",
                   help="the motion's acceleration jumps (s), for --exclude-jumps when neither side carries accelerations")
    p.add_argument("--out", type=path_type, default=Path("runs"), help="folder of the figure and the JSON (default %(default)s)")
    p.add_argument("--no-figure", action="store_true", help="write the JSON only")
    p.set_defaults(handler=handle)


def handle(args: argparse.Namespace) -> ExitCode:
    """Read both, compare, print the table, write the figure and the JSON."""
    from deltasim.comparison import SeriesOptions, compare, format_comparison, plot_comparison, read_series
    from deltasim.errors import ConfigError
    from deltasim.outputs import check_destination, inside, safe_label, write_json

    if args.dt_ms is not None and not (math.isfinite(args.dt_ms) and args.dt_ms > 0):
        raise ConfigError(f"--dt-ms must be a positive number, got {args.dt_ms}")
    if not (math.isfinite(args.exclude_jumps) and args.exclude_jumps >= 0):
        raise ConfigError(f"--exclude-jumps must be a number of ms >= 0, got {args.exclude_jumps}")
    folder = output_folder(args.out)
    stem = f"compare_{safe_label(Path(args.a).stem, 48)}_vs_{safe_label(Path(args.b).stem, 48)}"
    for suffix in (".json",) + (() if args.no_figure else (".png",)):  # before the work, not after it
        check_destination(inside(folder, stem + suffix))
    sides = []
    for side in ("a", "b"):
        shift = getattr(args, f"{side}_shift_ms")
        options = SeriesOptions(columns=getattr(args, f"{side}_columns"), time_column=getattr(args, f"{side}_time"),
                                time_unit=getattr(args, f"{side}_time_unit"), unit=getattr(args, f"{side}_unit"),
                                sign=getattr(args, f"{side}_sign"), order=getattr(args, f"{side}_order"),
                                shift_s=shift * 1e-3 if math.isfinite(shift) else shift, flags=f"--{side}-")
        sides.append(read_series(getattr(args, side), args.quantity, options))
    result = compare(sides[0], sides[1], None if args.dt_ms is None else args.dt_ms * 1e-3, args.exclude_jumps * 1e-3, args.jump_times)
    print(format_comparison(result))
    print(f"json:    {write_json(inside(folder, f'{stem}.json'), result.to_dict())}")
    if not args.no_figure:
        print(f"figure:  {plot_comparison(result, inside(folder, f'{stem}.png'))}")
    return ExitCode.OK
