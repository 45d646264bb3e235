"""Running a campaign: tasks of lockstep batches, results as Parquet parts that survive a kill.

Tasks. One task is one trajectory x controller x chunk of `CampaignSpec.chunk_size` consecutive
samples: a `ChunkTask` carrying the chunk's `RunConfig` objects (same trajectory, controller,
gains and parameters; each sample's scenario and seed), which the worker hands to
`deltasim.lockstep.run_summaries` as one batch (advanced in lockstep when the engine can). A
task has no side effect: it returns its rows (and the MCAP logs it was asked for, as bytes), so
workers need no shared file system and a task that runs twice (a worker died) gives the same
rows. Tasks are submitted chunk by chunk (every trajectory and controller of chunk 0, then of
chunk 1, ...), so an interrupted campaign holds paired results.

Results. The client writes each task's rows as ``DIR/parts/part-t<T>-c<C>-k<K>.parquet`` (T, C
the trajectory's and controller's place in the spec, K the chunk), whole or not at all
(`deltasim.outputs.publishing`: a hidden temporary name, flushed, renamed), so the rows of a
killed campaign are lost only for the tasks in flight. Logs go to ``DIR/logs/`` the same way,
before their part. When every part is there the table is ``DIR/results.parquet``: one row per
(sample, trajectory, controller), sorted so, with the columns of `results_schema`. A session
holds ``DIR/campaign.lock`` (`deltasim.outputs.OutputLock`).

Resume. ``DIR/campaign.json`` records the spec's `fingerprint` (its content, the files it names
and deltasim's version). A folder with a campaign is continued only when asked (``resume``)
and only by the same spec: the tasks whose part exists are skipped, the others run. Chunking
is fixed by the spec (never by the number of workers), so each task has the same samples, in
the same lockstep batch, however often the campaign is interrupted: the final table equals an
uninterrupted campaign's, value for value (`tests/test_campaign_run.py`).

Logs. A diverged run is a result (status ``diverged`` and the reason); its sample is run again
with a log (`deltasim.simulate.simulate` with ``log_path``) kept as ``DIR/logs/<trajectory>_
<controller>_s<sample>.partial.mcap`` (the name of an incomplete log, `deltasim.outputs.partial_path`)
for ``deltasim replay``; the logs of the other runs (``.mcap``) only with
``keep_logs`` (each completed run is then simulated twice: once in its batch, once with its log).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deltasim.campaign import require
from deltasim.campaign.sampling import Sample, draw_samples
from deltasim.campaign.spec import CampaignSpec
from deltasim.errors import ConfigError, DeltaSimError, user_file
from deltasim.executors import Executor
from deltasim.metrics import INDEXES
from deltasim.outputs import OutputLock, inside, partial_path, publishing, remove_quietly, safe_label, write_bytes, write_json, write_text
from deltasim.robot.folder import robot_folder
from deltasim.runconfig import RunConfig

__all__ = [
    "INDEX_COLUMNS",
    "MANIFEST_FILE",
    "RESULTS_FILE",
    "SUMMARY_COLUMNS",
    "CampaignOutcome",
    "ChunkResult",
    "ChunkTask",
    "check_folder",
    "plan_tasks",
    "read_manifest",
    "read_results",
    "results_schema",
    "run_campaign",
    "run_chunk",
]

RESULTS_FILE = "results.parquet"
PARTS_DIR = "parts"
LOGS_DIR = "logs"
MANIFEST_FILE = "campaign.json"
SPEC_COPY = "spec.toml"
LOCK_STEM = "campaign"
TEMPORARY_GLOB = ".*.tmp*"
"""`deltasim.outputs`' temporary files (``.<name>.<random>.tmp<suffix>``): what a killed write leaves."""
METADATA_KEY = b"deltasim.campaign"
"""Parquet schema metadata key: the campaign's description (JSON), so a table describes itself."""

INDEX_COLUMNS: tuple[str, ...] = tuple(f"{index}.{signal}" for index, signals in INDEXES.items() for signal in signals)
"""eq. (43)-(46), one column per index and signal (``rmse_joint.alpha1``), the paper's units."""
SUMMARY_COLUMNS = ("peak_torque_nm", "max_loop_closure_error_mm", "max_platform_tilt_deg")


# -- tasks (run on the workers) ------------------------------------------------------------------
@dataclass(frozen=True)
class ChunkTask:
    """One trajectory x controller x chunk of samples: what a worker runs as one batch."""

    key: str
    """``part-t<T>-c<C>-k<K>``: the part's file stem and the Dask key's prefix."""
    trajectory: str
    controller: str
    """The controller's label (its column value)."""
    configs: tuple[RunConfig, ...]
    samples: tuple[int, ...]
    values: tuple[dict, ...]
    """Each sample's drawn parameter values, by key."""
    keep_logs: bool = False
    scratch_dir: str | None = None
    """Where a worker writes a log before sending it back: the campaign's ``logs/`` folder when the
    worker sees it (a local cluster), else (a remote worker without it) the worker's temp folder."""

    @property
    def part_name(self) -> str:
        return f"{self.key}.parquet"


@dataclass(frozen=True)
class ChunkResult:
    """What a task sends back: its rows and the logs it wrote, as bytes."""

    key: str
    rows: list[dict]
    logs: dict[str, bytes] = field(default_factory=dict)
    wall_time_s: float = 0.0
    cpu_time_s: float = 0.0
    """CPU seconds the worker process spent on the task (the load-independent cost)."""


def log_name(trajectory: str, controller: str, sample: int) -> str:
    """``<trajectory>_<controller>_s<sample>.mcap`` (``.partial.mcap`` when the log is incomplete),
    the names reduced to the characters a file name may hold (`deltasim.outputs.safe_label`)."""
    return f"{safe_label(trajectory, 64)}_{safe_label(controller, 64)}_s{sample:06d}.mcap"


def run_chunk(task: ChunkTask) -> ChunkResult:
    """Run one task (the worker function): its batch through `run_summaries`, logs where needed."""
    from deltasim.lockstep import RunStatus, run_summaries
    from deltasim.plant import route_mujoco_warnings_to_logging

    started, cpu_started = time.perf_counter(), time.process_time()
    route_mujoco_warnings_to_logging()
    summaries = run_summaries(task.configs)
    rows, logs = [], {}
    for config, sample, values, summary in zip(task.configs, task.samples, task.values, summaries):
        name = ""
        if summary.status == RunStatus.DIVERGED or (task.keep_logs and summary.status == RunStatus.OK):
            data, complete = _logged_run(config, task.scratch_dir)
            if data:
                name = log_name(task.trajectory, task.controller, sample)
                name = name if complete else partial_path(name).name  # an incomplete log says so in its name
                logs[name] = data
        rows.append(_row(sample, config.seed, task.trajectory, task.controller, values, summary, name))
    return ChunkResult(task.key, rows, logs, time.perf_counter() - started, time.process_time() - cpu_started)


def _logged_run(config: RunConfig, scratch_dir: str | None = None) -> tuple[bytes, bool]:
    """(the MCAP log of `config` run again with a log, whether it is complete): a diverged run's log
    is cut where it diverged and left under its partial name (`deltasim.outputs.partial_path`).
    Written in a hidden folder of `scratch_dir` (see `ChunkTask.scratch_dir`) and removed."""
    from deltasim.simulate import simulate

    where = scratch_dir if scratch_dir is not None and Path(scratch_dir).is_dir() else None
    with tempfile.TemporaryDirectory(prefix=".run-", suffix=".tmp-scratch", dir=where) as folder:
        path = Path(folder) / "run.mcap"
        with contextlib.suppress(DeltaSimError):  # the divergence again: the log is closed, marked incomplete
            simulate(config, log_path=path)
        for candidate, complete in ((path, True), (partial_path(path), False)):
            if candidate.exists():
                return candidate.read_bytes(), complete
        return b"", False


def _row(sample: int, seed: int, trajectory: str, controller: str, values: dict, summary, log: str) -> dict:
    row: dict[str, Any] = {"sample": sample, "seed": seed, "trajectory": trajectory, "controller": controller, **values,
                           "status": summary.status, "reason": summary.reason, "steps": int(summary.steps)}
    for index, signals in INDEXES.items():
        for signal in signals:
            row[f"{index}.{signal}"] = float(summary.indexes.get(index, {}).get(signal, math.nan))
    row.update(peak_torque_nm=float(summary.peak_torque_nm), max_loop_closure_error_mm=float(summary.max_loop_closure_error_mm),
               max_platform_tilt_deg=float(summary.max_platform_tilt_deg),
               mechanical_stops=json.dumps(summary.stops, sort_keys=True), log=log)
    return row


def plan_tasks(spec: CampaignSpec, samples: Sequence[Sample] | None = None, keep_logs: bool = False) -> list[ChunkTask]:
    """Every task of `spec`, chunk by chunk (each chunk's trajectories x controllers together)."""
    samples = list(samples) if samples is not None else draw_samples(spec)
    robot = robot_folder(spec.robot_dir)  # read and hashed once, not per run
    tasks = []
    for k, start in enumerate(range(0, len(samples), spec.chunk_size)):
        chunk = samples[start:start + spec.chunk_size]
        for t, trajectory in enumerate(spec.trajectories):
            for c, (controller, label) in enumerate(zip(spec.controllers, spec.controller_labels)):
                configs = tuple(
                    RunConfig.on_robot(robot, trajectory=trajectory, controller=controller, gains_source=spec.gains_source,
                              parameters_source=spec.parameters_source, scenario=s.scenario, seed=s.seed,
                              fopid_derivative=spec.fopid_derivative, controller_args=spec.controller_args)
                    for s in chunk)
                tasks.append(ChunkTask(f"part-t{t}-c{c}-k{k:05d}", trajectory.name, label, configs,
                                       tuple(s.index for s in chunk), tuple(s.values for s in chunk), keep_logs))
    return tasks


# -- the table -------------------------------------------------------------------------------------
def describe(spec: CampaignSpec) -> dict:
    """What the report needs to know of the campaign besides its rows (kept in the table's metadata)."""
    return {
        "name": spec.name, "samples": spec.samples, "seed": spec.seed, "fingerprint": spec.fingerprint,
        "trajectories": [t.name for t in spec.trajectories], "controllers": list(spec.controller_labels),
        "compare": list(spec.compare) if spec.compare else None, "robot": spec.robot_dir,
        "parameters": {p.key: {"distribution": p.distribution.describe(), "type": p.distribution.value_type}
                       for p in spec.varied if p.distribution is not None},
        "fixed": {p.key: list(p.value) if isinstance(p.value, tuple) else p.value for p in spec.fixed},
        "scenario": spec.scenario.describe(), "chunk_size": spec.chunk_size,
        "gains": spec.gains_source, "model": spec.parameters_source, "fopid_derivative": spec.fopid_derivative,
    }


def results_schema(spec: CampaignSpec):
    """The table's columns (a `pyarrow.Schema`), the same for every part of a campaign."""
    pa = require("pyarrow")
    types = {"float": pa.float64(), "int": pa.int64(), "bool": pa.bool_(), "str": pa.string()}
    fields = [pa.field("sample", pa.int64()), pa.field("seed", pa.int64()), pa.field("trajectory", pa.string()),
              pa.field("controller", pa.string())]
    fields += [pa.field(p.key, types[p.distribution.value_type]) for p in spec.varied if p.distribution is not None]
    fields += [pa.field("status", pa.string()), pa.field("reason", pa.string()), pa.field("steps", pa.int64())]
    fields += [pa.field(c, pa.float64()) for c in (*INDEX_COLUMNS, *SUMMARY_COLUMNS)]
    fields += [pa.field("mechanical_stops", pa.string()), pa.field("log", pa.string())]
    return pa.schema(fields, metadata={METADATA_KEY: json.dumps(describe(spec), sort_keys=True)})


def table_description(table) -> dict:
    """The campaign description stored in a results table's metadata ({} if it has none)."""
    metadata = table.schema.metadata or {}
    return json.loads(metadata[METADATA_KEY]) if METADATA_KEY in metadata else {}


def read_results(out_dir: str | Path):
    """Every row the campaign folder holds so far (a `pyarrow.Table`), sorted by sample, then
    trajectory and controller in the spec's order; `ConfigError` if there is none."""
    pa = require("pyarrow")
    pq = require("pyarrow.parquet")
    out = Path(out_dir)
    final = out / RESULTS_FILE
    parts = sorted((out / PARTS_DIR).glob("part-*.parquet")) if (out / PARTS_DIR).is_dir() else []
    if not parts and final.exists():
        return pq.read_table(final)
    if not parts:
        raise ConfigError(f"{out}: no campaign results here (no {PARTS_DIR}/part-*.parquet, no {RESULTS_FILE})")
    try:
        tables = [pq.read_table(p) for p in parts]
    except (OSError, pa.ArrowException) as exc:
        raise ConfigError(f"{out}: cannot read the campaign's parts: {str(exc).splitlines()[0]}") from None
    return _sorted(pa.concat_tables(tables))


def _sorted(table):
    import numpy as np

    description = table_description(table)
    trajectories = {n: i for i, n in enumerate(description.get("trajectories", []))}
    controllers = {n: i for i, n in enumerate(description.get("controllers", []))}
    t = np.array([trajectories.get(v, len(trajectories)) for v in table.column("trajectory").to_pylist()])
    c = np.array([controllers.get(v, len(controllers)) for v in table.column("controller").to_pylist()])
    order = np.lexsort((c, t, table.column("sample").to_numpy()))
    return table.take(order)


def _write_table(path: Path, table) -> None:
    """A Parquet file written whole: to a hidden temporary name, flushed, renamed (`deltasim.outputs.publishing`)."""
    pq = require("pyarrow.parquet")
    with publishing(path, "write the campaign table") as temporary:
        pq.write_table(table, temporary)


def _write_part(path: Path, rows: list[dict], schema) -> None:
    pa = require("pyarrow")
    _write_table(path, pa.Table.from_pylist(rows, schema=schema))


def read_manifest(out_dir: str | Path) -> dict:
    """``DIR/campaign.json`` ({} if there is none)."""
    path = Path(out_dir) / MANIFEST_FILE
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the campaign manifest: {exc}") from None


# -- the campaign (client side) --------------------------------------------------------------------
@dataclass(frozen=True)
class CampaignOutcome:
    """A campaign session: what it found done, what it ran, what it lost, the statuses so far."""

    out_dir: Path
    tasks: int
    tasks_done_before: int
    tasks_run: int
    lost: tuple[tuple[str, str], ...]
    """(task key, why) of every task that did not finish in this session."""
    statuses: dict[str, int]
    """Runs by status in the folder's table."""
    wall_time_s: float
    results_path: Path | None
    """``DIR/results.parquet`` once every task is done, else None."""

    @property
    def complete(self) -> bool:
        return self.results_path is not None


Progress = Callable[[int, int, ChunkResult | None], None]
"""``progress(runs_done, runs_total, result)``: called once before the first task (result None)
and after every finished task."""


def _locked(out: Path) -> OutputLock:
    """``DIR/campaign.lock``, held for the session: a second campaign in the same folder stops at once."""
    return OutputLock(out, LOCK_STEM, what="campaign")


def _difference(recorded: dict, spec: dict) -> str:
    """The first top-level key in which two specs' `to_dict` differ, for the error message."""
    for key in sorted(set(recorded) | set(spec)):
        if recorded.get(key) != spec.get(key):
            return key
    return "deltasim version"


def _why_lost(exc: BaseException) -> str:
    """One line on why the engine lost a task."""
    if type(exc).__name__ == "KilledWorker":  # Dask's: the worker process died under the task, every time it was tried
        return ("every worker process that ran it died (a plug-in controller that ends its process, e.g. os._exit, "
                "or memory exhausted); Dask stopped retrying it")
    return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": ")


def check_folder(spec: CampaignSpec, out_dir: str | Path, resume: bool) -> dict:
    """The manifest of `out_dir` ({} if new) if `spec` may run there; else a `ConfigError` saying why.

    A folder that holds a campaign (a manifest or parts) is continued only with `resume`, and
    only by the spec it was started with (the same `CampaignSpec.fingerprint`).
    """
    out = Path(out_dir)
    manifest = read_manifest(out)
    done = len(list((out / PARTS_DIR).glob("part-*.parquet"))) if (out / PARTS_DIR).is_dir() else 0
    if (manifest or done) and not resume:
        raise ConfigError(f"{out} already holds a campaign ({done} task(s) done): add --resume to finish it, or choose another --out")
    if manifest and manifest.get("fingerprint") != spec.fingerprint:
        key = _difference(manifest.get("spec", {}), spec.to_dict())
        raise ConfigError(f"{out} holds campaign {manifest.get('spec', {}).get('name', '?')!r} of another spec ({key} differs): "
                          "resume it with the spec it was started with, or choose another --out")
    return manifest


def run_campaign(spec: CampaignSpec, out_dir: str | Path, executor: Executor, *, resume: bool = False, keep_logs: bool = False,
                 progress: Progress | None = None, spec_text: str | None = None, settings: dict | None = None) -> CampaignOutcome:
    """Run the tasks of `spec` that `out_dir` lacks on `executor`, writing parts as they finish.

    Parameters
    ----------
    resume
        Continue the campaign `out_dir` holds (it must be the same spec); without it a folder
        that already holds a campaign is an error.
    keep_logs
        Keep the MCAP log of every run, not only of those that diverged.
    progress
        See `Progress`.
    spec_text
        The spec file's text, copied to ``DIR/spec.toml`` for the record.
    settings
        Facts for the manifest's session record (engine, workers, command line).

    Raises
    ------
    ConfigError
        A folder holding another campaign, or this one without `resume`; a folder in use.
    """
    require("pyarrow.parquet")
    out = Path(out_dir)
    with user_file(out, "create the folder"):
        (out / PARTS_DIR).mkdir(parents=True, exist_ok=True)
        (out / LOGS_DIR).mkdir(exist_ok=True)
    with _locked(out):
        manifest = check_folder(spec, out, resume)
        parts = out / PARTS_DIR
        existing = {p.name for p in parts.glob("part-*.parquet")}
        for stale in (*parts.glob(TEMPORARY_GLOB), *(out / LOGS_DIR).glob(TEMPORARY_GLOB), *out.glob(TEMPORARY_GLOB)):
            if stale.is_dir() and not stale.is_symlink():  # a worker's scratch folder, or Dask's
                shutil.rmtree(stale, ignore_errors=True)
            else:
                remove_quietly(stale)  # a write that a kill cut short
        if spec_text is not None and not (out / SPEC_COPY).exists():
            write_text(out / SPEC_COPY, spec_text)
        manifest = {"fingerprint": spec.fingerprint, "spec": spec.to_dict(), "description": describe(spec),
                    "sessions": manifest.get("sessions", [])}
        write_json(out / MANIFEST_FILE, manifest, sort_keys=True)

        tasks = [dataclasses.replace(t, scratch_dir=str((out / LOGS_DIR).resolve())) for t in plan_tasks(spec, keep_logs=keep_logs)]
        todo = [t for t in tasks if t.part_name not in existing]
        runs_per_task = {t.key: len(t.samples) for t in tasks}
        done_runs = spec.runs - sum(runs_per_task[t.key] for t in todo)
        schema = results_schema(spec)
        started, clock = time.time(), time.perf_counter()
        if progress is not None:
            progress(done_runs, spec.runs, None)
        finished: set[str] = set()
        lost: list[tuple[str, str]] = []
        task_wall = task_cpu = 0.0
        try:
            for result in executor.map_unordered(run_chunk, todo):
                for name, data in result.logs.items():
                    write_bytes(inside(out / LOGS_DIR, name), data, "write the run log", run_file=True)  # a run's own log
                _write_part(parts / f"{result.key}.parquet", result.rows, schema)
                finished.add(result.key)
                done_runs += len(result.rows)
                task_wall, task_cpu = task_wall + result.wall_time_s, task_cpu + result.cpu_time_s
                if progress is not None:
                    progress(done_runs, spec.runs, result)
        except Exception as exc:  # a task raised, or the engine lost it: the others are written
            lost = [(t.key, _why_lost(exc)) for t in todo if t.key not in finished]
        wall = time.perf_counter() - clock

        results_path = None
        table = read_results(out) if any(parts.glob("part-*.parquet")) else None
        if not lost and table is not None and table.num_rows == spec.runs:
            results_path = out / RESULTS_FILE
            _write_table(results_path, table)
        statuses = dict(Counter(table.column("status").to_pylist())) if table is not None else {}
        manifest["sessions"].append({
            **(settings or {}), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(started)),
            "wall_time_s": round(wall, 3), "tasks_done_before": len(tasks) - len(todo), "tasks_run": len(finished),
            "tasks_lost": len(lost), "lost": [f"{k}: {why}" for k, why in lost[:10]],
            "runs": sum(runs_per_task[k] for k in finished), "task_wall_time_s": round(task_wall, 3),
            "task_cpu_time_s": round(task_cpu, 3),
        })
        manifest["complete"] = results_path is not None
        manifest["statuses"] = statuses
        write_json(out / MANIFEST_FILE, manifest, sort_keys=True)
        return CampaignOutcome(out, len(tasks), len(tasks) - len(todo), len(finished), tuple(lost), statuses, wall, results_path)
