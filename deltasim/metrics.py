"""The paper's performance indexes, eq. (43)-(46), and its published values (Tables 5-8).

Units follow the paper's tables: position errors in mm, joint errors in degrees, torques in
N m, tracking norms on joint errors in degrees and joint-velocity errors in degrees/s.

Reading of eq. (46). The printed formula is garbled (both terms read q~_k^2). It is read as the
individual norm (45) summed over the joints inside the root:

    N_total = sqrt( (1/n) * sum_k sum_i ( q~_k(i)^2 + dq~_k(i)^2 ) ) = sqrt( sum_k N_k^2 )

with no 1/k, because that is what the paper's tables satisfy: Table 5, T1, FOPID,
sqrt(5.616^2 + 5.616^2 + 5.618^2) = 9.728 (printed 9.728), whereas the mean over joints would be
5.617. Tables 5, 6 and 8 agree with this reading in all 18 controller/trajectory pairs to
within their rounding (0.002 where the global is printed with 3 decimals, 0.006 in Table 8,
which prints it with 2); Table 7 (payload) does not agree with any reading (its globals
are 1-8 % off sqrt(sum N_k^2), both above and below), which looks like an error in that table.

References
----------
L. Angel, J. Viola, "Fractional order PID for tracking control of a parallel robotic
manipulator type delta", ISA Transactions 79 (2018) 172-188, section 4.3, eq. (43)-(46).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from deltasim.errors import ConfigError, LogError
from deltasim.names import Controller
from deltasim.resources import data_path

if TYPE_CHECKING:  # metrics only needs the RunLog's arrays
    from deltasim.logs.reader import RunLog

__all__ = [
    "INDEXES",
    "INDEX_UNITS",
    "flatten",
    "format_table",
    "indexes_from_log",
    "indexes_from_log_file",
    "load_paper_results",
    "paper_indexes",
    "performance_indexes",
]

_JOINTS = ("alpha1", "alpha2", "alpha3")
_AXES = ("x", "y", "z")

#: index -> its signals, in the order of the paper's tables (and of paper_results.csv).
INDEXES: dict[str, tuple[str, ...]] = {
    "rmse_position": _AXES,
    "rmse_joint": _JOINTS,
    "rms_torque": _JOINTS,
    "tracking_norm": _JOINTS,
    "global_tracking_norm": ("all",),
}

#: index -> unit of its values.
INDEX_UNITS: dict[str, str] = {
    "rmse_position": "mm",
    "rmse_joint": "deg",
    "rms_torque": "N m",
    "tracking_norm": "deg, deg/s",
    "global_tracking_norm": "deg, deg/s",
}

_DEFAULT_PAPER_RESULTS = data_path("reference", "paper_results.csv")


def _as_samples(name: str, value, n: int | None) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} has {arr.shape[0]} samples, expected {n} like the first argument")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} has no samples")
    bad = ~np.isfinite(arr)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise ValueError(f"{name} is not finite at sample {row} ({arr[row].tolist()})")
    return arr


def performance_indexes(
    reference_position_mm,
    position_mm,
    reference_alpha_rad,
    alpha_rad,
    reference_alpha_dot_rad_s,
    alpha_dot_rad_s,
    torque_nm,
) -> dict[str, dict[str, float]]:
    """The performance indexes of eq. (43)-(46) of a tracking run, in the paper's units.

    Parameters
    ----------
    reference_position_mm, position_mm : array_like, shape (n, 3)
        Desired and obtained platform positions, base frame, mm.
    reference_alpha_rad, alpha_rad : array_like, shape (n, 3)
        Desired and obtained joint angles, rad.
    reference_alpha_dot_rad_s, alpha_dot_rad_s : array_like, shape (n, 3)
        Desired and obtained joint velocities, rad/s.
    torque_nm : array_like, shape (n, 3)
        Applied joint torques, N m.

    Returns
    -------
    dict
        ``{index: {signal: value}}`` with the indexes and signals of `INDEXES`:
        ``rmse_position`` (mm, eq. 43 on x, y, z), ``rmse_joint`` (deg, eq. 43),
        ``rms_torque`` (N m, eq. 44), ``tracking_norm`` (eq. 45 on the joint error in deg and
        the joint-velocity error in deg/s) and ``global_tracking_norm`` (eq. 46, read as
        sqrt of the sum over joints of the squared individual norms; see the module notes).

    Notes
    -----
    The paper's sums run over i = 0..n with a 1/n factor; here every sample is averaged
    (1/n over n samples), which is what "n is the number of samples" means. The error is
    reference minus obtained; its sign does not matter to any index.

    Raises
    ------
    ValueError
        If an input is not (n, 3), the inputs disagree on n, n = 0, or a value is not finite.
    """
    ref_p = _as_samples("reference_position_mm", reference_position_mm, None)
    n = ref_p.shape[0]
    p = _as_samples("position_mm", position_mm, n)
    ref_a = _as_samples("reference_alpha_rad", reference_alpha_rad, n)
    a = _as_samples("alpha_rad", alpha_rad, n)
    ref_ad = _as_samples("reference_alpha_dot_rad_s", reference_alpha_dot_rad_s, n)
    ad = _as_samples("alpha_dot_rad_s", alpha_dot_rad_s, n)
    tau = _as_samples("torque_nm", torque_nm, n)

    return performance_indexes_from_sums(square_sums(ref_p, p, ref_a, a, ref_ad, ad, tau), n)


def square_sums(reference_position_mm, position_mm, reference_alpha_rad, alpha_rad, reference_alpha_dot_rad_s,
                alpha_dot_rad_s, torque_nm, axis: int = 0) -> dict[str, np.ndarray]:
    """The sums over samples (along `axis`) that eq. (43)-(46) are made of, per signal: squared
    position error (mm²), joint error (deg²), torque (N²·m²) and joint error plus rate error
    (deg² + deg²/s², eq. 45). Sums of blocks of a run add up to the run's (`deltasim.lockstep`)."""
    joint_error_deg = np.degrees(np.subtract(reference_alpha_rad, alpha_rad))
    joint_rate_error_deg_s = np.degrees(np.subtract(reference_alpha_dot_rad_s, alpha_dot_rad_s))
    return {
        "position": np.sum(np.square(np.subtract(reference_position_mm, position_mm)), axis=axis),
        "joint": np.sum(np.square(joint_error_deg), axis=axis),
        "torque": np.sum(np.square(torque_nm), axis=axis),
        "tracking": np.sum(np.square(joint_error_deg) + np.square(joint_rate_error_deg_s), axis=axis),
    }


def performance_indexes_from_sums(sums: Mapping[str, np.ndarray], n: int) -> dict[str, dict[str, float]]:
    """eq. (43)-(46) from `square_sums` of n samples (each a (3,) array)."""

    def by(signals, values) -> dict[str, float]:
        return {s: float(v) for s, v in zip(signals, values)}

    # eq. (45): per joint, the mean of the squared angle and rate errors under one root.
    norm_sq = sums["tracking"] / n
    return {
        "rmse_position": by(_AXES, np.sqrt(sums["position"] / n)),
        "rmse_joint": by(_JOINTS, np.sqrt(sums["joint"] / n)),
        "rms_torque": by(_JOINTS, np.sqrt(sums["torque"] / n)),
        "tracking_norm": by(_JOINTS, np.sqrt(norm_sq)),
        "global_tracking_norm": {"all": float(math.sqrt(float(np.sum(norm_sq))))},
    }


def indexes_from_log(run: RunLog, start_s: float | None = None, end_s: float | None = None) -> dict[str, dict[str, float]]:
    """`performance_indexes` of a logged run, on the true state (not what the controller measured).

    Uses the MuJoCo platform position, the true joint angles and velocities and the torques the
    motors applied (the commanded ones in logs written before the applied torque was logged) of
    every step with start_s <= time_s <= end_s (all steps by default), as `simulate` does.

    Raises
    ------
    LogError
        If no step lies in the window, or a channel the indexes need is not finite (the
        message names the log and the channel).
    """
    mask = np.ones(len(run.time_s), dtype=bool)
    if start_s is not None:
        mask &= run.time_s >= start_s
    if end_s is not None:
        mask &= run.time_s <= end_s
    if not mask.any():
        raise LogError(f"{run.path}: no logged step in the window [{start_s}, {end_s}] s")
    applied = run.applied_torque_nm
    torque = run.torque_nm if np.all(np.isnan(applied)) else applied
    try:
        return performance_indexes(
            run.reference_position_mm[mask], run.platform_position_mm[mask],
            run.reference_alpha_rad[mask], run.alpha_rad[mask],
            run.reference_alpha_dot_rad_s[mask], run.alpha_dot_rad_s[mask],
            torque[mask],
        )
    except ValueError as exc:  # what a log holds is the user's input, not the caller's
        raise LogError(f"{run.path}: {exc}") from None


_INDEX_SIGNALS = ("reference_position_mm", "platform_position_mm", "reference_alpha_rad", "alpha_rad",
                  "reference_alpha_dot_rad_s", "alpha_dot_rad_s")
"""The logged fields eq. (43)-(46) read besides the torque (`indexes_from_log`'s)."""


class _CompensatedSum:
    """Neumaier's compensated sum of arrays: the sum of a long run's block sums is as exact as one
    sum over the whole run (so a streamed index equals the run's to round-off)."""

    def __init__(self) -> None:
        self.total: np.ndarray | float = 0.0
        self.error: np.ndarray | float = 0.0

    def add(self, x: np.ndarray) -> None:
        t = self.total + x
        self.error = self.error + np.where(np.abs(self.total) >= np.abs(x), (self.total - t) + x, (x - t) + self.total)
        self.total = t

    @property
    def value(self) -> np.ndarray:
        return np.asarray(self.total + self.error)


def indexes_from_log_file(path: str | os.PathLike):
    """`indexes_from_log` of a log file, read a chunk at a time: memory independent of the log's
    length (``replay --metrics`` on an hour's run). Returns (indexes, the log's `LogSummary`).

    Raises
    ------
    LogError
        If the log holds no control step, or a channel the indexes need is not finite at some
        step (the message names the log, the channel and the step).
    """
    from deltasim.logs.reader import fold_steps

    name = os.fspath(path)
    state: dict = {}

    def start() -> None:
        state.update(sums={key: _CompensatedSum() for key in ("position", "joint", "torque", "tracking")},
                     commanded=_CompensatedSum(), steps=0, applied_nan=0)

    def fold(block) -> None:
        if block is None:  # the reader starts over
            start()
            return
        n0 = state["steps"]
        for field in (*_INDEX_SIGNALS, "torque_nm"):
            _check_finite(name, field, block[field], n0)
        applied = block["applied_torque_nm"]
        missing = np.isnan(applied).all(axis=1)  # a log from before the applied torque was logged
        state["applied_nan"] += int(missing.sum())
        if not missing.all() or state["applied_nan"] != n0 + len(missing):  # logged (for some steps at least): finite
            _check_finite(name, "applied_torque_nm", applied, n0)
        b = block
        sums = square_sums(b["reference_position_mm"], b["platform_position_mm"], b["reference_alpha_rad"], b["alpha_rad"],
                           b["reference_alpha_dot_rad_s"], b["alpha_dot_rad_s"], np.where(missing[:, None], 0.0, applied))
        for key, value in sums.items():
            state["sums"][key].add(value)
        state["commanded"].add(np.sum(np.square(block["torque_nm"]), axis=0))
        state["steps"] = n0 + len(missing)

    start()
    summary = fold_steps(path, fold, (*_INDEX_SIGNALS, "torque_nm", "applied_torque_nm"))
    n = state["steps"]
    if n == 0:
        raise LogError(f"{name}: holds no control step; no index to compute")
    sums = {key: total.value for key, total in state["sums"].items()}
    if state["applied_nan"] == n:  # a log written before the applied torque was: the commanded one, as `indexes_from_log`
        sums["torque"] = state["commanded"].value
    return performance_indexes_from_sums(sums, n), summary


def _check_finite(name: str, field: str, values: np.ndarray, first_step: int) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise LogError(f"{name}: {field} is not finite at sample {first_step + row} ({values[row].tolist()})")


def flatten(indexes: Mapping[str, Mapping[str, float]]) -> list[tuple[str, str, float]]:
    """``[(index, signal, value), ...]`` in the paper's table order (unknown keys last, sorted)."""
    rows: list[tuple[str, str, float]] = []
    for index in list(INDEXES) + sorted(set(indexes) - set(INDEXES)):
        if index not in indexes:
            continue
        signals = INDEXES.get(index, ())
        order = [s for s in signals if s in indexes[index]] + sorted(set(indexes[index]) - set(signals))
        rows.extend((index, s, float(indexes[index][s])) for s in order)
    return rows


def load_paper_results(path: str | os.PathLike | None = None) -> dict[tuple[str, str, str, str], tuple[float, float]]:
    """The paper's Tables 5-8 as ``{(condition, trajectory, index, signal): (fopid, iopid)}``.

    `path` defaults to the project's copy ``deltasim/data/reference/paper_results.csv`` (columns
    condition, trajectory, index, signal, fopid, iopid). Conditions are ``nominal`` (Table 5),
    ``disturbance`` (6), ``payload`` (7) and ``noise`` (8). A missing or malformed file raises
    `ConfigError` naming it.
    """
    path = _DEFAULT_PAPER_RESULTS if path is None else Path(path)
    columns = ("condition", "trajectory", "index", "signal", *Controller.values())
    return {
        tuple(fields[:4]): (fopid, iopid)
        for fields, (fopid, iopid) in read_numeric_csv(path, columns, n_numeric=2, error=ConfigError)
    }


def read_numeric_csv(path: str | os.PathLike, columns: tuple[str, ...], n_numeric: int, error: type[Exception]):
    """Rows of a CSV with exactly `columns`, the last `n_numeric` of them numbers, as
    ``[(text fields, number fields)]``; any deviation raises `error` with the file and line."""
    path = Path(path)
    rows: list[tuple[tuple[str, ...], tuple[float, ...]]] = []
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames is None or tuple(reader.fieldnames) != tuple(columns):
                raise error(f"{path}: expected columns {','.join(columns)}, got {reader.fieldnames}")
            for line, row in enumerate(reader, start=2):
                if None in row or None in row.values():  # too many or too few fields
                    raise error(f"{path}:{line}: expected {len(columns)} fields")
                try:
                    numbers = tuple(float(row[c]) for c in columns[-n_numeric:])
                except (TypeError, ValueError):
                    raise error(f"{path}:{line}: {', '.join(columns[-n_numeric:])} must be numbers: {row}") from None
                rows.append((tuple(row[c] for c in columns[:-n_numeric]), numbers))
    except OSError as exc:
        raise error(f"{path}: cannot read: {exc.strerror or exc}") from None
    return rows


def paper_indexes(results: Mapping[tuple[str, str, str, str], tuple[float, float]],
                  condition: str, trajectory: str, controller: str) -> dict[str, dict[str, float]]:
    """One column of the paper's tables, nested like `performance_indexes` (for `format_table`).

    `results` is `load_paper_results()`; `controller` is a `Controller`.

    Raises
    ------
    ConfigError
        Unknown controller, or no paper column for that condition and trajectory.
    """
    if not Controller.has(controller):
        raise ConfigError(f"unknown controller {controller!r}; valid: {Controller.listing()}")
    column = 0 if controller == Controller.FOPID else 1
    out: dict[str, dict[str, float]] = {}
    for (cond, traj, index, signal), values in results.items():
        if cond == condition and traj == trajectory:
            out.setdefault(index, {})[signal] = values[column]
    if not out:
        conditions = sorted({(k[0], k[1]) for k in results})
        raise ConfigError(f"no paper results for {condition}/{trajectory}; have {conditions}")
    return out


def format_table(indexes: Mapping[str, Mapping[str, float]],
                 compare: Mapping[str, Mapping[str, float]] | None = None,
                 compare_label: str = "paper") -> str:
    """Plain-text table of the indexes, optionally next to another set (e.g. the paper's).

    With `compare`, adds its value and the ratio ours / theirs for every signal both have.
    """
    header = ["index", "signal", "unit", "value"]
    if compare is not None:
        header += [compare_label, "ratio"]
    lines = [header]
    for index, signal, value in flatten(indexes):
        row = [index, signal, INDEX_UNITS.get(index, ""), f"{value:.4g}"]
        if compare is not None:
            other = compare.get(index, {}).get(signal)
            if other is None:
                row += ["", ""]
            else:
                row += [f"{other:.4g}", f"{value / other:.3g}" if other else ""]
        lines.append(row)
    widths = [max(len(r[c]) for r in lines) for c in range(len(header))]
    text = []
    for k, row in enumerate(lines):
        text.append("  ".join(cell.ljust(w) if c < 3 else cell.rjust(w)
                              for c, (cell, w) in enumerate(zip(row, widths))).rstrip())
        if k == 0:
            text.append("  ".join("-" * w for w in widths))
    return "\n".join(text)
