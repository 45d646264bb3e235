"""Comparing deltasim with another simulator: two time series of joint torques (or angles) on one time base.

Each side is a deltasim run log (``.mcap``, read with `deltasim.logs.read_run`), a `deltasim torques`
CSV, or a foreign table (`deltasim.tables`: CSV or whitespace columns under a header, such as an
ADAMS spreadsheet ``.tab`` export), with `SeriesOptions` for the columns, the units of time and of
the values, the sign, the joint order and a time shift. `compare` resamples both (linear
interpolation) onto a uniform grid over the time they share and gives per joint the RMS of each,
the RMS difference and its ratio to the second side's RMS (the second side is the reference),
the correlation and the peaks, optionally without the windows around the motion's acceleration
jumps, where a simulator's solver rings (ADAMS' integrator, MuJoCo's soft loops) and a sample's
offset of a fraction of a step decides the difference.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.errors import ConfigError, LogError
from deltasim.names import Quantity
from deltasim.tables import MAX_TABLE_ROWS, read_table
from deltasim.units import time_factor, unit_factor

JUMP_FRACTION = 0.05
"""An acceleration jump: α̈ of a joint changes by more than this fraction of its largest |α̈| from one
sample to the next (a smooth motion sampled at 1 ms changes by < 2 %; the authors' 6-1-6 plans by 1.5 %)."""
TIME_NAMES = ("t", "t_s", "time", "time_s", "t_ms", "time_ms")
"""Time column names found without ``--time`` (any case); otherwise a column whose name starts with "time", else the first."""

MAX_GRID_SAMPLES = MAX_TABLE_ROWS
"""The most samples of the common grid (10 million: 40 minutes at 0.25 ms, about 1 GB of arrays)."""


@dataclass(frozen=True)
class SeriesOptions:
    """How to read one side (each None: what the file says, or deltasim's conventions)."""

    columns: tuple[str, ...] | None = None
    """The three value columns (joints 1, 2, 3 unless `order` says otherwise)."""
    time_column: str | None = None
    time_unit: str | None = None
    """``s`` or ``ms`` ...: default from the column's name (``_ms``), else s."""
    unit: str | None = None
    """Of the values: default N·m (torques), rad (angles), or what deltasim's column names say."""
    sign: tuple[float, ...] = (1.0, 1.0, 1.0)
    """Multiplies each joint (after reordering): −1 where the other simulator's positive torque lowers the arm."""
    order: tuple[int, ...] = (1, 2, 3)
    """Which joint (1-3) each of the three columns is."""
    shift_s: float = 0.0
    """Added to the side's times."""
    flags: str = "--"
    """How the command line names this side's options in messages (``--b-`` for ``--b-columns``)."""


@dataclass(frozen=True, eq=False)
class Series:
    """One side, read and converted: times (N,), values (N, 3) in SI, and the motion's accelerations (N, 3) if the file has them."""

    label: str
    kind: str
    """``log``, ``torques`` (a `deltasim torques` CSV) or ``table``."""
    quantity: str
    t_s: np.ndarray
    values: np.ndarray
    acceleration_rad_s2: np.ndarray | None
    columns: tuple[str, ...]
    """Where the values came from (field or column names)."""


def read_series(path: str | os.PathLike, quantity: str = Quantity.TORQUE.value, options: SeriesOptions | None = None) -> Series:
    """Read one side of a comparison (module docstring).

    Raises
    ------
    ConfigError
        A column that is not there, a unit that is not known, a malformed option, times that go back.
    LogError
        An ``.mcap`` that is not a deltasim run log.
    """
    path = Path(path)
    options = options or SeriesOptions()
    if not Quantity.has(quantity):
        raise ConfigError(f"unknown quantity {quantity!r}; valid: {Quantity.listing()}")
    for name, value, valid in (("order", options.order, lambda v: sorted(v) == [1, 2, 3]),
                               ("sign", options.sign, lambda v: len(v) == 3 and all(s in (-1.0, 1.0) for s in v))):
        if not valid(tuple(value)):
            raise ConfigError(f"{path}: {options.flags}{name} must be three values ({'a permutation of 1, 2, 3' if name == 'order' else '1 or -1 each'}), got {value!r}")
    if not math.isfinite(options.shift_s):
        raise ConfigError(f"{path}: the time shift ({options.flags}shift-ms) must be a finite number, got {options.shift_s!r}")
    if path.suffix.lower() == ".mcap":
        t, values, acceleration, names, kind = _from_log(path, quantity, options)
    else:
        t, values, acceleration, names, kind = _from_table(path, quantity, options)
    values = values[:, np.argsort(np.asarray(options.order))] * np.asarray(options.sign, float)  # joint order[c] is column c
    t = t + options.shift_s
    if np.any(np.diff(t) < 0):
        k = int(np.argmax(np.diff(t) < 0)) + 1
        raise ConfigError(f"{path}: times go back at row {k + 1} (t = {t[k]:.6g} s after {t[k - 1]:.6g} s)")
    keep = np.concatenate([t[1:] != t[:-1], [True]])  # a repeated time (an event in an ADAMS table): its last row
    bad = ~np.all(np.isfinite(values[keep]), axis=1)
    if bad.any():
        raise ConfigError(f"{path}: a non-finite value at t = {t[keep][int(np.argmax(bad))]:.6g} s")
    return Series(path.name, kind, quantity, t[keep], values[keep], None if acceleration is None else acceleration[keep], names)


def _from_log(path: Path, quantity: str, options: SeriesOptions):
    from deltasim.logs.reader import fold_steps

    o = options
    if o.columns is not None or o.time_column is not None or o.unit is not None or o.time_unit is not None:
        raise ConfigError(f"{path}: a deltasim log has its own fields and units; "
                          f"{o.flags}columns, {o.flags}time, {o.flags}unit and {o.flags}time-unit are for tables")
    # Only the fields compared, a chunk at a time (an hour's log whole would need about 20 GB).
    compared = ("applied_torque_nm", "torque_nm") if quantity == Quantity.TORQUE else ("alpha_rad",)
    fields: tuple[str, ...] = (*compared, "reference_alpha_ddot_rad_s2")
    blocks: dict[str, list[np.ndarray]] = {}

    def keep(block) -> None:
        if block is None:  # the reader starts over
            blocks.clear()
            return
        for name in ("time_s", *fields):
            blocks.setdefault(name, []).append(np.array(block[name], float))

    fold_steps(path, keep, fields)
    series = {name: np.concatenate(parts) for name, parts in blocks.items()}
    if len(series.get("time_s", ())) < 2:
        raise LogError(f"{path}: fewer than 2 control steps logged")
    if quantity == Quantity.TORQUE:  # logs from before the applied torque carry the commanded one only
        field = "applied_torque_nm" if np.all(np.isfinite(series["applied_torque_nm"])) else "torque_nm"
    else:
        field = "alpha_rad"
    return series["time_s"], series[field], series["reference_alpha_ddot_rad_s2"], (field,), "log"


def _from_table(path: Path, quantity: str, options: SeriesOptions):
    table = read_table(path, "table", ConfigError)
    names = table.columns
    torques_csv = all(f"tau{i}_nm" in names for i in (1, 2, 3)) and "t_s" in names
    if torques_csv and options.columns is None:
        wanted = tuple(f"tau{i}_nm" for i in (1, 2, 3)) if quantity == Quantity.TORQUE else tuple(f"alpha{i}_rad" for i in (1, 2, 3))
        acceleration = np.column_stack([table.column(f"alpha{i}_ddot_rad_s2") for i in (1, 2, 3)]) if "alpha1_ddot_rad_s2" in names else None
        if options.unit is not None and unit_factor(options.unit, quantity) != 1.0:
            raise ConfigError(f"{path}: a deltasim torques file is in N·m and rad; {options.flags}unit does not apply")
        t = table.column(options.time_column) if options.time_column else table.column("t_s")
        return t * _time_factor(options.time_unit, "t_s"), np.column_stack([table.column(c) for c in wanted]), acceleration, wanted, "torques"
    time_name = options.time_column or _find_time(names)
    if time_name not in names:
        raise ConfigError(f"{path}: no column {time_name!r}; its columns are {', '.join(names)}")
    if options.columns is not None:
        wanted = tuple(options.columns)
    else:
        rest = tuple(n for n in names if n != time_name)
        if len(rest) != 3:
            raise ConfigError(f"{path}: {len(rest)} columns besides {time_name!r} ({', '.join(rest[:6])}{', ...' if len(rest) > 6 else ''}); "
                              f"say which three are the joints with {options.flags}columns")
        wanted = rest
    if len(wanted) != 3:
        raise ConfigError(f"{path}: {options.flags}columns must name three columns (joints 1, 2, 3), got {len(wanted)}")
    missing = [c for c in wanted if c not in names]
    if missing:
        raise ConfigError(f"{path}: no column {missing[0]!r}; its columns are {', '.join(names)}")
    unit = options.unit if options.unit is not None else ("N*m" if quantity == Quantity.TORQUE else "rad")
    factor = unit_factor(unit, quantity)
    values = np.column_stack([table.column(c) for c in wanted]) * factor
    return table.column(time_name) * _time_factor(options.time_unit, time_name), values, None, wanted, "table"


def _find_time(names: tuple[str, ...]) -> str:
    for name in names:
        if name.lower() in TIME_NAMES:
            return name
    for name in names:
        if name.lower().startswith("time"):
            return name
    return names[0]


def _time_factor(unit: str | None, column: str) -> float:
    if unit is None:
        return 1e-3 if column.lower().endswith("_ms") else 1.0
    return time_factor(unit)


# -- the comparison --------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Comparison:
    """Both sides on one grid and the agreement per joint (`joints`)."""

    a: Series
    b: Series
    t_s: np.ndarray
    a_values: np.ndarray
    b_values: np.ndarray
    kept: np.ndarray
    """(M,) samples that count (outside the jump windows)."""
    jump_times_s: tuple[float, ...]
    window_s: float

    @property
    def joints(self) -> list[dict]:
        """Per joint: RMS of each, RMS of the difference and its ratio to B's RMS, correlation, peaks (|x|) and their times."""
        out = []
        t = self.t_s[self.kept]
        for i in range(3):
            a, b = self.a_values[self.kept, i], self.b_values[self.kept, i]
            rms_a, rms_b = float(np.sqrt(np.mean(a * a))), float(np.sqrt(np.mean(b * b)))
            difference = float(np.sqrt(np.mean((a - b) ** 2)))
            correlation = float(np.corrcoef(a, b)[0, 1]) if np.std(a) > 0 and np.std(b) > 0 else None
            ka, kb = int(np.argmax(np.abs(a))), int(np.argmax(np.abs(b)))
            out.append({"joint": i + 1, "rms_a": rms_a, "rms_b": rms_b, "rms_difference": difference,
                        "rms_difference_relative": difference / rms_b if rms_b > 0 else None, "correlation": correlation,
                        "peak_a": float(abs(a[ka])), "peak_a_time_s": float(t[ka]), "peak_b": float(abs(b[kb])), "peak_b_time_s": float(t[kb]),
                        "rms_ratio": rms_a / rms_b if rms_b > 0 else None})
        return out

    def to_dict(self) -> dict:
        return {"a": {"file": self.a.label, "kind": self.a.kind, "columns": list(self.a.columns)},
                "b": {"file": self.b.label, "kind": self.b.kind, "columns": list(self.b.columns)},
                "quantity": self.a.quantity, "unit": "N·m" if self.a.quantity == Quantity.TORQUE else "rad",
                "start_s": float(self.t_s[0]), "end_s": float(self.t_s[-1]), "period_s": float(self.t_s[1] - self.t_s[0]),
                "samples": int(len(self.t_s)), "samples_kept": int(np.sum(self.kept)),
                "excluded_around_jumps_s": self.window_s, "jump_times_s": list(self.jump_times_s), "joints": self.joints}


def acceleration_jumps(t_s: np.ndarray, acceleration: np.ndarray, fraction: float = JUMP_FRACTION) -> np.ndarray:
    """Times (s) where the motion's acceleration jumps (`JUMP_FRACTION` from one sample to the next, any joint):
    the middle of each run of consecutive such steps (a jump smoothed over a few samples is one jump)."""
    peak = np.max(np.abs(acceleration), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        change = np.abs(np.diff(acceleration, axis=0)) / peak
    jumped = np.any(np.nan_to_num(change) > fraction, axis=1)
    steps = np.flatnonzero(jumped)
    if steps.size == 0:
        return np.empty(0)
    runs = np.split(steps, np.flatnonzero(np.diff(steps) > 1) + 1)
    return np.array([0.5 * (t_s[run[0]] + t_s[run[-1] + 1]) for run in runs])


def compare(a: Series, b: Series, dt_s: float | None = None, exclude_jumps_s: float = 0.0,
            jump_times_s: tuple[float, ...] | None = None) -> Comparison:
    """Both series on one uniform grid over their common time span, and the windows to leave out.

    Parameters
    ----------
    a, b
        The two sides; B is the reference of the relative difference.
    dt_s
        The grid's period; default the coarser of the two sides' median sample periods.
    exclude_jumps_s
        Leave out ±this around every acceleration jump: those of `jump_times_s` if given, else
        those found (`acceleration_jumps`) in whichever side carries the motion's accelerations.

    Raises
    ------
    ConfigError
        If the sides do not overlap in time, compare different quantities, or jumps are to be
        excluded but neither side has accelerations and none are given.
    """
    if a.quantity != b.quantity:
        raise ConfigError(f"cannot compare {a.quantity} ({a.label}) with {b.quantity} ({b.label})")
    start, end = max(a.t_s[0], b.t_s[0]), min(a.t_s[-1], b.t_s[-1])
    if not end > start:
        raise ConfigError(f"{a.label} ({a.t_s[0]:.4g} to {a.t_s[-1]:.4g} s) and {b.label} ({b.t_s[0]:.4g} to {b.t_s[-1]:.4g} s) "
                          "share no time span: shift one (--a-shift-ms, --b-shift-ms)?")
    if dt_s is None:
        dt_s = max(float(np.median(np.diff(a.t_s))), float(np.median(np.diff(b.t_s))))
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ConfigError(f"the grid's period must be a positive number, got {dt_s!r}")
    n = int(math.floor((end - start) / dt_s + 1e-9)) + 1
    if n < 3:
        raise ConfigError(f"{a.label} and {b.label} share {end - start:.4g} s: fewer than 3 samples of {dt_s * 1e3:g} ms")
    if n > MAX_GRID_SAMPLES:
        raise ConfigError(f"a grid of {dt_s * 1e3:g} ms over the {end - start:.4g} s {a.label} and {b.label} share is {n} samples; "
                          f"at most {MAX_GRID_SAMPLES} (a longer --dt-ms)")
    t = start + np.arange(n) * dt_s
    a_values = np.column_stack([np.interp(t, a.t_s, a.values[:, i]) for i in range(3)])
    b_values = np.column_stack([np.interp(t, b.t_s, b.values[:, i]) for i in range(3)])
    kept = np.ones(n, dtype=bool)
    jumps: tuple[float, ...] = ()
    if exclude_jumps_s > 0:
        if jump_times_s is not None:
            jumps = tuple(float(j) for j in jump_times_s)
        else:
            source = a if a.acceleration_rad_s2 is not None else b if b.acceleration_rad_s2 is not None else None
            if source is None:
                raise ConfigError("--exclude-jumps needs the motion's accelerations: a deltasim log or torques CSV on one side, "
                                  "or the jumps' times (--jump-times)")
            assert source.acceleration_rad_s2 is not None
            jumps = tuple(acceleration_jumps(source.t_s, source.acceleration_rad_s2).tolist())
        for jump in jumps:
            kept &= np.abs(t - jump) > exclude_jumps_s
        if kept.sum() < 3:
            raise ConfigError(f"the windows of ±{exclude_jumps_s * 1e3:g} ms around {len(jumps)} acceleration jumps leave fewer than 3 samples")
    return Comparison(a, b, t, a_values, b_values, kept, jumps, float(exclude_jumps_s))


def format_comparison(result: Comparison) -> str:
    """The per-joint table the command prints."""
    unit = "N·m" if result.a.quantity == Quantity.TORQUE else "rad"
    lines = [f"A = {result.a.label} ({result.a.kind}), B = {result.b.label} ({result.b.kind}): {result.a.quantity} in {unit}, "
             f"t = {result.t_s[0]:.4f} to {result.t_s[-1]:.4f} s every {(result.t_s[1] - result.t_s[0]) * 1e3:.4g} ms, "
             f"{int(result.kept.sum())} of {len(result.t_s)} samples"
             + (f" (±{result.window_s * 1e3:g} ms around {len(result.jump_times_s)} acceleration jumps left out)" if result.window_s else "")]
    lines.append(f"{'joint':<6}{'RMS A':>11}{'RMS B':>11}{'RMS(A-B)':>11}{'/ RMS B':>9}{'corr.':>9}{'peak A':>11}{'at t':>9}{'peak B':>11}{'at t':>9}")
    for j in result.joints:
        relative = f"{100 * j['rms_difference_relative']:.2f} %" if j["rms_difference_relative"] is not None else "-"
        correlation = f"{j['correlation']:.4f}" if j["correlation"] is not None else "-"
        lines.append(f"{j['joint']:<6}{j['rms_a']:>11.4g}{j['rms_b']:>11.4g}{j['rms_difference']:>11.4g}{relative:>9}{correlation:>9}"
                     f"{j['peak_a']:>11.4g}{j['peak_a_time_s']:>9.3f}{j['peak_b']:>11.4g}{j['peak_b_time_s']:>9.3f}")
    return "\n".join(lines)


def plot_comparison(result: Comparison, path: str | os.PathLike) -> Path:
    """The overlay figure: per joint A and B over time, their difference below, left-out windows shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from deltasim.outputs import save_figure

    unit = "N·m" if result.a.quantity == Quantity.TORQUE else "rad"
    fig, axes = plt.subplots(2, 3, sharex=True, figsize=(12, 5.5), gridspec_kw={"height_ratios": [3, 1.4]})
    t = result.t_s
    for i, joint in enumerate(result.joints):
        top, bottom = axes[0, i], axes[1, i]
        top.plot(t, result.a_values[:, i], lw=1.0, label=f"A: {result.a.label}")
        top.plot(t, result.b_values[:, i], "k--", lw=0.8, label=f"B: {result.b.label}")
        bottom.plot(t, result.a_values[:, i] - result.b_values[:, i], "C3", lw=0.8)
        relative = joint["rms_difference_relative"]
        top.set_title(f"joint {i + 1}: RMS(A−B)/RMS B = {100 * relative:.2f} %" if relative is not None else f"joint {i + 1}", fontsize=9)
        for jump in result.jump_times_s if result.window_s else ():
            for ax in (top, bottom):
                ax.axvspan(jump - result.window_s, jump + result.window_s, color="0.85", lw=0)
        bottom.set_xlabel("t [s]")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel(f"{result.a.quantity} [{unit}]")
    axes[1, 0].set_ylabel(f"A − B [{unit}]")
    axes[0, 0].legend(loc="best", fontsize=7)
    fig.tight_layout()
    try:
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)
    return Path(path)
