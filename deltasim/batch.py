"""The robustness batch: every trajectory × controller × condition of Section 5, headless, in parallel.

``deltasim batch`` (or `run_batch`) builds one `RunConfig` per combination (default 3 × 2 × 4 =
24 runs), hands them to an `Executor` (`deltasim.executors`: a local process pool by default),
and writes into the output folder

- ``<run_name>.mcap`` and ``<run_name>.metrics.json`` for every run (a run that diverged keeps
  its log, marked incomplete, and gets a metrics file with ``"complete": false`` and the reason);
- ``results.csv``: ``condition,trajectory,controller,index,signal,value``, the names of the
  paper's ``paper_results.csv``, one row per index and signal of every completed run, sorted
  (condition in `CONDITIONS` order, trajectory, controller, index and signal in table order)
  and each value written as ``repr(float)`` (shortest round-trip form), so the same inputs and
  seed give a byte-identical file;
- ``batch.json``: the manifest (settings, every run's status, reason and wall time); not
  byte-stable, because it records wall times;
- ``report.md`` and ``figures/`` (`deltasim.report`), unless asked not to.

A run that fails or diverges does not stop the batch: it is reported on the progress line, in
the manifest and the report, and the batch exits with status 3.

Every run uses the batch seed, so FOPID and IOPID see the same noise sequence in the noise test
(common random numbers: the comparison is between controllers, not noise draws).
"""

from __future__ import annotations

import csv
import dataclasses
import enum
import io
import json
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

from deltasim.errors import ConfigError, DeltaSimError, DivergenceError
from deltasim.executors import Executor, SerialExecutor, default_jobs, make_executor
from deltasim.metrics import flatten, read_numeric_csv
from deltasim.scenarios import CONDITIONS, Scenario
from deltasim.simulate import RunConfig, route_mujoco_warnings_to_logging, simulate, write_failed_metrics, write_metrics
from deltasim.trajectory import TRAJECTORY_NAMES, TrajectorySpec

__all__ = [
    "CONTROLLERS",
    "RESULTS_COLUMNS",
    "RunStatus",
    "RunJob",
    "RunOutcome",
    "BatchResult",
    "batch_configs",
    "run_job",
    "run_batch",
    "write_results_csv",
    "read_results_csv",
    "read_manifest",
    "add_parser",
]

CONTROLLERS = ("fopid", "iopid")
RESULTS_COLUMNS = ("condition", "trajectory", "controller", "index", "signal", "value")
RESULTS_FILE = "results.csv"
MANIFEST_FILE = "batch.json"
EXIT_RUN_FAILED = 3
"""Exit status of `deltasim batch` when at least one run failed or diverged (the CLI's EXIT_DIVERGED)."""


class RunStatus(str, enum.Enum):
    """How a run of the batch ended."""

    OK = "ok"
    DIVERGED = "diverged"  # the loop left its envelope (DivergenceError); log kept, incomplete
    FAILED = "failed"  # any other error (bad input found late, a bug); see `reason`


@dataclass(frozen=True)
class RunJob:
    """One unit of work for an executor: a run and the folder its files go to."""

    config: RunConfig
    out_dir: Path

    @property
    def log_path(self) -> Path:
        return self.out_dir / f"{self.config.run_name}.mcap"

    @property
    def metrics_path(self) -> Path:
        return self.out_dir / f"{self.config.run_name}.metrics.json"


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
    cond = CONDITIONS.index(condition) if condition in CONDITIONS else len(CONDITIONS)
    ctrl = CONTROLLERS.index(controller) if controller in CONTROLLERS else len(CONTROLLERS)
    return (cond, condition, trajectory, ctrl, controller)


def _unique(values: Iterable) -> list:
    seen, out = set(), []
    for v in values:
        if v not in seen:
            seen.add(v)
            out.append(v)
    return out


def batch_configs(
    trajectories: Sequence[TrajectorySpec],
    controllers: Sequence[str] = CONTROLLERS,
    conditions: Sequence[str] = CONDITIONS,
    scenario: Scenario = Scenario(),
    seed: int = 0,
    gains_source: str = "paper",
    parameters_source: str = "authors",
    fopid_derivative: str = "rate",
) -> list[RunConfig]:
    """One `RunConfig` per condition × trajectory × controller, in report order.

    `scenario` carries the parameters of every condition (disturbance, payload, noise, velocity
    source); its own `condition` is ignored and replaced by each of `conditions`.

    Raises
    ------
    ConfigError
        If a list is empty, a controller or condition is unknown, or two trajectories share a
        name (their files would overwrite each other).
    """
    trajectories = list(trajectories)
    controllers, conditions = _unique(controllers), _unique(conditions)
    if not trajectories or not controllers or not conditions:
        raise ConfigError("batch: need at least one trajectory, one controller and one condition")
    names = [t.name for t in trajectories]
    duplicated = sorted({n for n in names if names.count(n) > 1})
    if duplicated:
        raise ConfigError(f"batch: trajectory name(s) {duplicated} given more than once")
    for c in controllers:
        if c not in CONTROLLERS:
            raise ConfigError(f"batch: unknown controller {c!r}; valid: {', '.join(CONTROLLERS)}")
    for c in conditions:
        if c not in CONDITIONS:
            raise ConfigError(f"batch: unknown condition {c!r}; valid: {', '.join(CONDITIONS)}")
    # A bad gains or parameter source would fail every run in its worker: say so once, up front.
    from deltasim.control.gains import load_gains
    from deltasim.dynamics import load_parameters

    for c in controllers:
        load_gains(c, gains_source)
    load_parameters(parameters_source)
    configs = [
        RunConfig(
            trajectory=trajectory, controller=controller, gains_source=gains_source,
            parameters_source=parameters_source, scenario=dataclasses.replace(scenario, condition=condition),
            seed=seed, fopid_derivative=fopid_derivative,
        )
        for condition in conditions
        for trajectory in sorted(trajectories, key=lambda t: t.name)
        for controller in controllers
    ]
    return sorted(configs, key=lambda c: _sort_key(c.scenario.condition, c.trajectory.name, c.controller))


def run_job(job: RunJob) -> RunOutcome:
    """Simulate one run, write its log and metrics file, and summarise it (the worker function).

    Never raises for a failed run: divergence and errors become the outcome's status.
    """
    config = job.config
    started = time.perf_counter()
    route_mujoco_warnings_to_logging()
    identity = dict(run_name=config.run_name, condition=config.scenario.condition,
                    trajectory=config.trajectory.name, controller=config.controller)
    try:
        job.out_dir.mkdir(parents=True, exist_ok=True)
        result = simulate(config, log_path=job.log_path)
        write_metrics(result, job.metrics_path)
        return RunOutcome(**identity, status=RunStatus.OK, reason="", wall_time_s=time.perf_counter() - started,
                          simulated_s=result.steps * config.dt_s, indexes=result.indexes,
                          log_path=job.log_path, metrics_path=job.metrics_path)
    except DivergenceError as exc:
        status, reason = RunStatus.DIVERGED, str(exc)
    except DeltaSimError as exc:
        status, reason = RunStatus.FAILED, f"{type(exc).__name__}: {exc}"
    except Exception as exc:  # a bug: keep the batch going, but say where
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        status, reason = RunStatus.FAILED, f"{type(exc).__name__}: {exc} ({Path(frame.filename).name}:{frame.lineno})"
    reason = reason.splitlines()[0] if reason else status.value
    _write_failed_metrics(job, status, reason)
    return RunOutcome(**identity, status=status, reason=reason, wall_time_s=time.perf_counter() - started,
                      simulated_s=0.0, log_path=job.log_path if job.log_path.exists() else None,
                      metrics_path=job.metrics_path)


def _write_failed_metrics(job: RunJob, status: RunStatus, reason: str) -> None:
    try:
        write_failed_metrics(job.config, job.metrics_path, status.value, reason)
    except OSError:
        pass  # the outcome still carries the reason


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
    out.mkdir(parents=True, exist_ok=True)
    executor = executor or SerialExecutor()
    started = time.perf_counter()
    outcomes: list[RunOutcome] = []
    try:
        for outcome in executor.map_unordered(run_job, [RunJob(c, out) for c in configs]):
            outcomes.append(outcome)
            if progress is not None:
                progress(outcome, len(outcomes), len(configs))
    except Exception as exc:  # the engine lost jobs (a worker died, ...): report them as failed runs
        lost = f"executor error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": ")
        done = {o.run_name for o in outcomes}
        for config in configs:
            if config.run_name not in done:
                outcome = RunOutcome(config.run_name, config.scenario.condition, config.trajectory.name, config.controller,
                                     RunStatus.FAILED, lost, 0.0, 0.0)
                outcomes.append(outcome)
                if progress is not None:
                    progress(outcome, len(outcomes), len(configs))
    wall = time.perf_counter() - started
    outcomes.sort(key=RunOutcome.sort_key)
    results_path = write_results_csv(outcomes, out / RESULTS_FILE)
    manifest_path = _write_manifest(out / MANIFEST_FILE, configs, outcomes, wall, executor, settings or {})
    return BatchResult(out, tuple(outcomes), wall, results_path, manifest_path)


def results_rows(outcomes: Iterable[RunOutcome]) -> list[tuple[str, str, str, str, str, float]]:
    """The rows of ``results.csv``, sorted, for the completed runs."""
    rows = []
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
    path = Path(path)
    path.write_text(buffer.getvalue())
    return path


def read_results_csv(path: str | Path) -> dict[tuple[str, str, str, str, str], float]:
    """``{(condition, trajectory, controller, index, signal): value}`` from a ``results.csv``."""
    return {fields: value for fields, (value,) in read_numeric_csv(path, RESULTS_COLUMNS, n_numeric=1, error=ConfigError)}


def _write_manifest(path: Path, configs, outcomes, wall_s: float, executor, settings: dict) -> Path:
    scenario = configs[0].scenario.to_dict()
    scenario.pop("condition", None)
    document = {
        "settings": {
            **settings,
            "seed": configs[0].seed,
            "gains_source": configs[0].gains_source,
            "parameters_source": configs[0].parameters_source,
            "fopid_derivative": configs[0].fopid_derivative,
            "scenario": scenario,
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
    path.write_text(json.dumps(document, indent=2) + "\n")
    return path


def read_manifest(out_dir: str | Path) -> dict:
    """The ``batch.json`` of a batch folder ({} if there is none)."""
    path = Path(out_dir) / MANIFEST_FILE
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the batch manifest: {exc}") from None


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


# -- command line --------------------------------------------------------------------------------
def add_parser(sub) -> None:
    """Register ``deltasim batch`` on the CLI's subparsers."""
    from deltasim.cli import add_scenario_arguments, seed_type

    p = sub.add_parser(
        "batch", help="run the robustness batch (trajectories x controllers x conditions) and write results.csv and report.md",
        description="Run every selected trajectory x controller x condition headless in parallel worker processes; "
                    "write each run's MCAP log and metrics file, results.csv, batch.json and report.md into --out. "
                    "Exit status 3 if any run failed or diverged (the others still complete).",
    )
    p.add_argument("--traj", nargs="+", default=list(TRAJECTORY_NAMES), metavar="T", help="T1, T2, T3 or trajectory JSON files (default: %(default)s)")
    p.add_argument("--ctrl", nargs="+", choices=CONTROLLERS, default=list(CONTROLLERS), help="controllers (default: %(default)s)")
    p.add_argument("--condition", nargs="+", choices=CONDITIONS, default=list(CONDITIONS), help="test conditions of Section 5 (default: all)")
    p.add_argument("--jobs", type=int, default=default_jobs(), metavar="N", help="worker processes; 1 runs in this process (default: %(default)s, the CPUs available)")
    p.add_argument("--seed", type=seed_type, default=0, help="seed of the sensor-noise generator, the same for every run (default %(default)s)")
    p.add_argument("--out", type=Path, default=Path("runs") / "batch", help="output folder (default %(default)s)")
    p.add_argument("--gains", default="paper", help="paper (Table 4), tuned, or a gains JSON file (default %(default)s)")
    p.add_argument("--model", default="authors", help="CTC parameters: authors (their θ) or an identified parameter file (default %(default)s)")
    p.add_argument("--no-report", action="store_true", help="do not write report.md and the figures")
    p.add_argument("--no-figures", action="store_true", help="write report.md without the figures")
    p.add_argument("--quiet", action="store_true", help="no per-run progress lines")
    add_scenario_arguments(p)
    p.set_defaults(handler=cmd_batch)


def cmd_batch(args) -> int:
    """Handler of ``deltasim batch``: returns 0, or `EXIT_RUN_FAILED` if any run failed."""
    from deltasim.cli import output_folder, scenario_from_args
    from deltasim.kinematics import DeltaKinematics
    from deltasim.geometry import PAPER_GEOMETRY
    from deltasim.trajectory import resolve_trajectory

    kinematics = DeltaKinematics(PAPER_GEOMETRY)
    trajectories = [resolve_trajectory(t, kinematics) for t in _unique(args.traj)]
    configs = batch_configs(
        trajectories, args.ctrl, args.condition, scenario=scenario_from_args(args, "nominal"), seed=args.seed,
        gains_source=args.gains, parameters_source=args.model, fopid_derivative=args.fopid_derivative,
    )
    if args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
    output_folder(args.out)
    # More workers than runs would only start idle processes.
    with make_executor(min(args.jobs, len(configs))) as executor:
        return _run_cli_batch(args, configs, executor)


def _run_cli_batch(args, configs, executor) -> int:
    started = time.perf_counter()
    print(f"deltasim batch: {len(configs)} runs on {getattr(executor, 'workers', 1)} worker process(es) -> {args.out}",
          file=sys.stderr, flush=True)
    result = run_batch(configs, args.out, executor=executor,
                       progress=None if args.quiet else progress_printer(started=started),
                       settings={"trajectories": sorted({c.trajectory.name for c in configs}),
                                 "controllers": _unique(c.controller for c in configs),
                                 "conditions": _unique(c.scenario.condition for c in configs)})
    print(f"runs finished in {result.wall_time_s:.1f} s wall "
          f"({sum(o.wall_time_s for o in result.outcomes):.1f} s of run time); results: {result.results_path}", file=sys.stderr)
    if not args.no_report:
        from deltasim.report import write_report

        report = write_report(args.out, executor=executor, figures=not args.no_figures)
        print(f"report: {report}", file=sys.stderr)
    print(f"total: {time.perf_counter() - started:.1f} s wall", file=sys.stderr)
    if result.failed:
        print(f"deltasim: {len(result.failed)} of {len(result.outcomes)} runs did not complete: "
              + "; ".join(f"{o.run_name} {o.status.value}" for o in result.failed), file=sys.stderr)
        return EXIT_RUN_FAILED
    return 0

