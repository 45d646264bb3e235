"""The robustness batch: every trajectory × controller × condition of Section 5, headless, in parallel.

``deltasim batch`` (or `run_batch`) builds one `RunConfig` per combination (default 3 × 2 × 4 =
24 runs), hands them to an `Executor` (`deltasim.executors`: a local process pool by default),
and writes into the output folder

- ``<run_name>.mcap`` and ``<run_name>.metrics.json`` for every run (a run that diverged keeps
  its log, marked incomplete, and gets a metrics file with ``"complete": false`` and the reason);
- ``results.csv``: ``condition,trajectory,controller,index,signal,value``, the names of the
  paper's ``paper_results.csv``, one row per index and signal of every completed run, sorted
  (condition in `Condition` order, trajectory, controller, index and signal in table order)
  and each value written as ``repr(float)`` (shortest round-trip form), so the same inputs and
  seed give a byte-identical file;
- ``batch.json``: the manifest (settings, every run's status, reason and wall time); not
  byte-stable, because it records wall times;
- ``report.md`` and ``figures/`` (`deltasim.report`), unless asked not to.

A run that fails or diverges does not stop the batch: it is reported on the progress line, in
the manifest and the report (`BatchResult.failed`; ``deltasim batch`` then exits with status 3).

Every run uses the batch seed, so FOPID and IOPID see the same noise sequence in the noise test
(common random numbers: the comparison is between controllers, not noise draws).
"""

from __future__ import annotations

import csv
import enum
import io
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from deltasim.config import read_json_file
from deltasim.control.plugins import ControllerSpec
from deltasim.errors import ConfigError, ControllerRaised, DeltaSimError, DivergenceError, user_file
from deltasim.executors import Executor, SerialExecutor
from deltasim.metrics import flatten, read_numeric_csv
from deltasim.names import Condition, Controller, DerivativeInput, GainsPreset, ParametersPreset
from deltasim.outputs import OutputLock, remove_quietly, write_json, write_text
from deltasim.plant import route_mujoco_warnings_to_logging
from deltasim.robot.folder import RobotFolder
from deltasim.runconfig import CONTROL_PERIOD_S, RunConfig
from deltasim.runfiles import RunFiles, check_replaceable, record_failure
from deltasim.scenarios import PRESETS, Scenario
from deltasim.simulate import describe_stops, simulate_into
from deltasim.trajectory import Motion

__all__ = [
    "RESULTS_COLUMNS",
    "BatchResult",
    "RunJob",
    "RunOutcome",
    "RunStatus",
    "batch_configs",
    "progress_printer",
    "read_manifest",
    "read_results_csv",
    "run_batch",
    "run_job",
    "write_results_csv",
]

RESULTS_COLUMNS = ("condition", "trajectory", "controller", "index", "signal", "value")
RESULTS_FILE = "results.csv"
MANIFEST_FILE = "batch.json"
REPORT_FILE = "report.md"
"""The report (`deltasim.report`): the paper's tables and figures beside this batch's."""
FIGURES_DIR = "figures"
FIGURE_KINDS = ("tracking", "spatial_error", "joint_error", "torque")
"""The report's figures, ``figures/<condition>_<kind>.png``."""


class RunStatus(enum.StrEnum):
    """How a run of the batch ended."""

    OK = "ok"
    DIVERGED = "diverged"  # the loop left its envelope (DivergenceError); log kept, incomplete
    FAILED = "failed"  # any other error (bad input found late, a bug); see `reason`


@dataclass(frozen=True)
class RunJob:
    """One unit of work for an executor: a run and the folder its files go to."""

    config: RunConfig
    out_dir: Path
    log_in_child: bool | None = None
    """Whether the run's log is written by a forked child (`deltasim.runlog`; None: where a core is free)."""

    @property
    def files(self) -> RunFiles:
        return RunFiles(self.out_dir, self.config.run_name)

    @property
    def log_path(self) -> Path:
        return self.files.log

    @property
    def metrics_path(self) -> Path:
        return self.files.metrics


@dataclass(frozen=True, eq=False)
class RunOutcome:
    """What a worker sends back: identity, status and indexes of one run (small and picklable)."""

    run_name: str
    condition: str
    trajectory: str
    controller: str
    status: RunStatus
    reason: str
    wall_time_s: float
    simulated_s: float
    indexes: dict = field(default_factory=dict)
    log_path: Path | None = None
    metrics_path: Path | None = None
    stops: str = ""
    """The mechanical stops a completed run rode (`deltasim.simulate.describe_stops`); empty if none."""

    @property
    def ok(self) -> bool:
        return self.status is RunStatus.OK

    def sort_key(self) -> tuple:
        return _sort_key(self.condition, self.trajectory, self.controller)


@dataclass(frozen=True, eq=False)
class BatchResult:
    """A finished batch: every run's outcome (sorted) and the files written."""

    out_dir: Path
    outcomes: tuple[RunOutcome, ...]
    wall_time_s: float
    results_path: Path
    manifest_path: Path

    @property
    def failed(self) -> tuple[RunOutcome, ...]:
        return tuple(o for o in self.outcomes if not o.ok)


def _sort_key(condition: str, trajectory: str, controller: str) -> tuple:
    conditions, controllers = Condition.values(), Controller.values()
    cond = conditions.index(condition) if condition in conditions else len(conditions)
    ctrl = controllers.index(controller) if controller in controllers else len(controllers)
    return (cond, condition, trajectory, ctrl, controller)


def _unique(values: Iterable) -> list:
    seen, out = set(), []
    for v in values:
        if v not in seen:
            seen.add(v)
            out.append(v)
    return out


def batch_configs(
    trajectories: Sequence[Motion],
    controllers: Sequence[str] = Controller.values(),
    scenarios: Sequence[Scenario] = tuple(PRESETS.values()),
    seed: int = 0,
    gains_source: str = GainsPreset.PAPER.value,
    parameters_source: str = ParametersPreset.AUTHORS.value,
    fopid_derivative: str = DerivativeInput.RATE.value,
    controller_args: str = "{}",
    robot: RobotFolder | None = None,
) -> list[RunConfig]:
    """One `RunConfig` per scenario × trajectory × controller, in report order, on `robot` (a robot
    folder; None for the authors' delta).

    `controllers` are built-in names or plug-in specs (``FILE.py:NAME``); `controller_args` (a
    JSON object) goes to every plug-in. `scenarios` default to the paper's four conditions.

    Raises
    ------
    ConfigError
        If a list is empty, a controller spec is malformed or cannot be loaded, or two
        trajectories, controllers or scenarios share a name (their files would overwrite each other).
    """
    trajectories = list(trajectories)
    # Plain strings from here on: the run names, logs and manifest hold the bare names.
    controllers = [str(c) for c in _unique(controllers)]
    scenarios = list(scenarios)
    if not trajectories or not controllers or not scenarios:
        raise ConfigError("batch: need at least one trajectory, one controller and one scenario")
    for what, names in (("trajectory", [t.name for t in trajectories]),
                        ("controller", [ControllerSpec(c).label for c in controllers]),
                        ("scenario", [s.condition for s in scenarios])):
        duplicated = sorted({n for n in names if names.count(n) > 1})
        if duplicated:
            raise ConfigError(f"batch: {what} name(s) {duplicated} given more than once")
    # A bad gains, parameter source or plug-in would fail every run in its worker: say so once, up front.
    from deltasim.control.gains import load_gains
    from deltasim.control.plugins import load_controller, parse_controller_args
    args = parse_controller_args(controller_args)
    for c in controllers:
        spec = ControllerSpec(c)
        if spec.is_builtin:
            load_gains(c, gains_source)
        else:
            load_controller(spec, CONTROL_PERIOD_S, args)
    configs = [
        RunConfig.on_robot(
            robot, trajectory=trajectory, controller=controller, gains_source=gains_source,
            parameters_source=parameters_source, scenario=scenario,
            seed=seed, fopid_derivative=fopid_derivative, controller_args=controller_args,
        )
        for scenario in scenarios
        for trajectory in sorted(trajectories, key=lambda t: t.name)
        for controller in controllers
    ]
    if any(c.controller_spec.is_builtin for c in configs):
        next(c for c in configs if c.controller_spec.is_builtin).ctc_parameters()  # refuses the authors' θ on another robot
    return sorted(configs, key=lambda c: _sort_key(c.scenario.condition, c.trajectory.name, c.controller_spec.label))


def run_job(job: RunJob) -> RunOutcome:
    """Simulate one run, write its log and metrics file, and summarise it (the worker function).

    Never raises for a failed run: divergence and errors become the outcome's status.
    """
    config = job.config
    started = time.perf_counter()
    route_mujoco_warnings_to_logging()
    identity = (config.run_name, config.scenario.condition, config.trajectory.name, config.controller_spec.label)
    files = job.files
    written = False  # whether this job got the run's lock (and so may have written a partial log)
    try:
        with files.lock():
            written = True
            try:
                result = simulate_into(files, config, log_in_child=job.log_in_child)
            except Exception as exc:
                if not isinstance(exc, DeltaSimError):  # a bug: simulate_into kept nothing for it
                    record_failure(files, config, RunStatus.FAILED.value, f"{type(exc).__name__}: {exc}")
                raise
        return RunOutcome(*identity, status=RunStatus.OK, reason="", wall_time_s=time.perf_counter() - started,
                          simulated_s=result.steps * config.dt_s, indexes=result.indexes,
                          log_path=files.log, metrics_path=files.metrics, stops=describe_stops(result.stop_details))
    except ControllerRaised as exc:  # the controller's code failed (raised, sys.exit): not a divergence
        status, reason = RunStatus.FAILED, str(exc)
    except DivergenceError as exc:
        status, reason = RunStatus.DIVERGED, str(exc)
    except DeltaSimError as exc:
        status, reason = RunStatus.FAILED, f"{type(exc).__name__}: {exc}"
    except Exception as exc:  # a bug: keep the batch going, but say where
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        status, reason = RunStatus.FAILED, f"{type(exc).__name__}: {exc} ({Path(frame.filename).name}:{frame.lineno})"
    reason = reason.splitlines()[0] if reason else status.value
    partial = written and files.partial_log.exists()
    return RunOutcome(*identity, status=status, reason=reason, wall_time_s=time.perf_counter() - started,
                      simulated_s=0.0, log_path=files.partial_log if partial else None,
                      metrics_path=files.partial_metrics if written and files.partial_metrics.exists() else None)


def run_batch(
    configs: Sequence[RunConfig],
    out_dir: str | Path,
    executor: Executor | None = None,
    progress: Callable[[RunOutcome, int, int], None] | None = None,
    settings: dict | None = None,
) -> BatchResult:
    """Run every config through `executor`, then write ``results.csv`` and ``batch.json``.

    Parameters
    ----------
    configs
        The runs (e.g. from `batch_configs`); their `run_name` must be unique.
    out_dir
        Folder for the logs, metrics files, results and manifest (created).
    executor
        Where the runs execute; `SerialExecutor` if None.
    progress
        Called in the parent as each run finishes: ``progress(outcome, done, total)``.
    settings
        Extra JSON-serialisable facts recorded in the manifest (e.g. the command line).
    """
    out = Path(out_dir)
    names = [c.run_name for c in configs]
    duplicated = sorted({n for n in names if names.count(n) > 1})
    if duplicated:
        raise ConfigError(f"batch: run name(s) {duplicated} occur more than once")
    if not configs:
        raise ConfigError("batch: nothing to run")
    with user_file(out, "create the folder"):
        out.mkdir(parents=True, exist_ok=True)
    executor = executor or SerialExecutor()
    with OutputLock(out, BATCH_LOCK, "a batch"):
        # Every run's files must be replaceable before any run starts (one line, nothing written).
        for config in configs:
            check_replaceable(RunFiles(out, config.run_name), config.settings())
        _start_batch(out, configs, executor, settings or {})
        return _run_batch(out, configs, executor, progress, settings or {})


BATCH_LOCK = "batch"
"""``batch.lock``: held while a batch runs or its report is written."""
BATCH_OUTPUTS = (RESULTS_FILE, REPORT_FILE)
"""The batch-level files, removed when a new batch starts (they would describe another batch)."""


def _start_batch(out: Path, configs, executor, settings: dict) -> None:
    """Mark the folder as holding a running batch and remove an earlier batch's results, report and figures."""
    _write_manifest(out / MANIFEST_FILE, configs, [], 0.0, executor, settings, status="running")
    for name in BATCH_OUTPUTS:
        remove_quietly(out / name)
    for condition in Condition.values():
        for kind in FIGURE_KINDS:
            remove_quietly(out / FIGURES_DIR / f"{condition}_{kind}.png")


def _run_batch(out: Path, configs, executor, progress, settings: dict) -> BatchResult:
    started = time.perf_counter()
    outcomes: list[RunOutcome] = []
    try:
        # Parallel runs keep every core busy already: a log child there only adds switching (+3-5 % measured).
        in_child = None if getattr(executor, "workers", 1) == 1 else False
        for outcome in executor.map_unordered(run_job, [RunJob(c, out, in_child) for c in configs]):
            outcomes.append(outcome)
            if progress is not None:
                progress(outcome, len(outcomes), len(configs))
    except Exception as exc:  # the engine lost jobs (a worker died, ...): report them as failed runs
        lost = f"executor error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": ")
        done = {o.run_name for o in outcomes}
        for config in configs:
            if config.run_name not in done:
                outcome = RunOutcome(config.run_name, config.scenario.condition, config.trajectory.name, config.controller_spec.label,
                                     RunStatus.FAILED, lost, 0.0, 0.0)
                outcomes.append(outcome)
                if progress is not None:
                    progress(outcome, len(outcomes), len(configs))
    wall = time.perf_counter() - started
    outcomes.sort(key=RunOutcome.sort_key)
    results_path = write_results_csv(outcomes, out / RESULTS_FILE)
    manifest_path = _write_manifest(out / MANIFEST_FILE, configs, outcomes, wall, executor, settings, status="finished")
    return BatchResult(out, tuple(outcomes), wall, results_path, manifest_path)


def results_rows(outcomes: Iterable[RunOutcome]) -> list[tuple[str, str, str, str, str, float]]:
    """The rows of ``results.csv``, sorted, for the completed runs."""
    rows: list[tuple[str, str, str, str, str, float]] = []
    for o in sorted((o for o in outcomes if o.ok), key=RunOutcome.sort_key):
        rows.extend((o.condition, o.trajectory, o.controller, index, signal, value)
                    for index, signal, value in flatten(o.indexes))
    return rows


def write_results_csv(outcomes: Iterable[RunOutcome], path: str | Path) -> Path:
    """``results.csv`` of the completed runs; values as ``repr(float)``, LF line ends."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(RESULTS_COLUMNS)
    for *keys, value in results_rows(outcomes):
        writer.writerow([*keys, repr(float(value))])
    return write_text(path, buffer.getvalue())


def read_results_csv(path: str | Path) -> dict[tuple[str, str, str, str, str], float]:
    """``{(condition, trajectory, controller, index, signal): value}`` from a ``results.csv``."""
    return {fields: value for fields, (value,) in read_numeric_csv(path, RESULTS_COLUMNS, n_numeric=1, error=ConfigError)}


def _write_manifest(path: Path, configs, outcomes, wall_s: float, executor, settings: dict, status: str) -> Path:
    scenarios = {c.scenario.condition: c.scenario.to_dict() for c in configs}
    document = {
        "status": status,
        "report": None,
        "settings": {
            **settings,
            "seed": configs[0].seed,
            "gains_source": configs[0].gains_source,
            "parameters_source": configs[0].parameters_source,
            "fopid_derivative": configs[0].fopid_derivative,
            "scenarios": scenarios,
            "scenario_descriptions": {c.scenario.condition: c.scenario.describe() for c in configs},
            "executor": type(executor).__name__,
            "workers": getattr(executor, "workers", None),
        },
        "wall_time_s": round(wall_s, 3),
        "runs": [
            {
                "run": o.run_name, "condition": o.condition, "trajectory": o.trajectory, "controller": o.controller,
                "status": o.status.value, "reason": o.reason, "wall_time_s": round(o.wall_time_s, 3),
                "simulated_s": round(o.simulated_s, 3),
                "log": o.log_path.name if o.log_path else None,
                "metrics": o.metrics_path.name if o.metrics_path else None,
            }
            for o in outcomes
        ],
    }
    if status == "running":
        document["runs"] = [{"run": c.run_name, "condition": c.scenario.condition, "trajectory": c.trajectory.name,
                             "controller": c.controller_spec.label, "status": "pending"} for c in configs]
    return write_json(path, document)


def mark_reported(out_dir: str | Path, report_name: str) -> None:
    """Record in ``batch.json`` that the report `report_name` describes this batch (written last)."""
    manifest = read_manifest(out_dir)
    if manifest:
        write_json(Path(out_dir) / MANIFEST_FILE, {**manifest, "report": report_name})


def read_manifest(out_dir: str | Path) -> dict:
    """The ``batch.json`` of a batch folder ({} if there is none)."""
    path = Path(out_dir) / MANIFEST_FILE
    if not path.exists():
        return {}
    document = read_json_file(path, "batch manifest", ConfigError)
    if not isinstance(document, dict):
        raise ConfigError(f"{path}: a batch manifest must be a JSON object")
    return document


# -- progress ----------------------------------------------------------------------------------
def progress_printer(stream=None, started: float | None = None) -> Callable[[RunOutcome, int, int], None]:
    """One line per finished run on `stream` (stderr): count, name, status, wall time, elapsed."""
    stream = stream or sys.stderr
    t0 = time.perf_counter() if started is None else started

    def show(outcome: RunOutcome, done: int, total: int) -> None:
        width = len(str(total))
        line = (f"[{done:>{width}}/{total}] {outcome.run_name:<24} {outcome.status.value:<8} "
                f"{outcome.wall_time_s:6.2f} s   (elapsed {time.perf_counter() - t0:6.1f} s)")
        if not outcome.ok:
            line += f"  {outcome.reason}"
        print(line, file=stream, flush=True)

    return show
