"""The files of one run: where its log and metrics go, and when an earlier run may be replaced.

A run is named by its identity (`deltasim.runconfig.RunConfig.run_name`); its files share that
stem in the output folder (`RunFiles`).

**Replacement rule** (`check_replaceable`): a run replaces an earlier *complete* run of its name
only if that run's recorded settings equal its own (`deltasim.runconfig.setting_differences`);
otherwise it refuses at once, before simulating, with `OutputError`. The recorded settings are
read from the metrics file, or from the log's metadata for a metrics file of an older deltasim.

**Partial rule**: a run writes ``<stem>.partial.mcap`` and renames it to ``<stem>.mcap`` when
it completes, then publishes ``<stem>.metrics.json`` (whole, `deltasim.outputs`). A run that
diverges, is interrupted or fails keeps ``<stem>.partial.mcap`` (readable, marked incomplete)
and gets ``<stem>.partial.metrics.json`` (``"complete": false`` and why); the earlier complete
run's files are never touched. Everything happens under the run's `OutputLock`
(``<stem>.lock``), so a second process writing the same run name fails at once.
(`deltasim.simulate.simulate_into` applies these rules to a simulation.)
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deltasim.config import read_json_file
from deltasim.errors import ConfigError, DeltaSimError, OutputError
from deltasim.outputs import (
    OutputLock,
    check_destination,
    inside,
    partial_path,
    remove_quietly,
    remove_stale_temporaries,
    write_json,
)
from deltasim.runconfig import RunConfig, run_stem, setting_differences, settings_from_metadata

__all__ = [
    "RunFiles",
    "check_replaceable",
    "claim",
    "read_metrics_file",
    "record_failure",
    "record_success",
    "recorded_settings",
    "run_stem",
    "write_failed_metrics",
    "write_metrics",
]

PARTIAL_SUFFIX = ".partial"


# -- a run's files -------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunFiles:
    """Where the files of the run `stem` go in `folder` (each checked to lie inside it)."""

    folder: Path
    stem: str

    @classmethod
    def of_log(cls, log_path: str | Path) -> RunFiles:
        """The files of the run whose log (complete, or ``<stem>.partial.mcap``) is `log_path`."""
        path = Path(log_path)
        stem = path.stem.removesuffix(PARTIAL_SUFFIX)
        return cls(path.parent, stem)

    @property
    def log(self) -> Path:
        return inside(self.folder, f"{self.stem}.mcap")

    @property
    def metrics(self) -> Path:
        return inside(self.folder, f"{self.stem}.metrics.json")

    @property
    def partial_log(self) -> Path:
        """Where the log is while the run runs, and stays if it does not complete."""
        return inside(self.folder, partial_path(self.log).name)

    @property
    def partial_metrics(self) -> Path:
        """The metrics file of a run that did not complete (beside its partial log)."""
        return inside(self.folder, f"{partial_path(self.log).stem}.metrics.json")

    def metrics_of(self, log_path: str | Path) -> Path:
        """The metrics file beside `log_path`, this run's complete or partial log."""
        return self.partial_metrics if Path(log_path).name == self.partial_log.name else self.metrics

    def figure(self, kind: str) -> Path:
        return inside(self.folder, f"{self.stem}_{kind}.png")

    def lock(self) -> OutputLock:
        return OutputLock(self.folder, self.stem, f"run {self.stem}")

    def check_destinations(self) -> None:
        """Refuse (`OutputError`) before the first byte if any of the run's files could not be written
        safely: a symbolic link or a non-regular file where its log, partial log or metrics go
        (`deltasim.outputs.check_destination`)."""
        for path in (self.log, self.partial_log, self.metrics, self.partial_metrics):
            check_destination(path, run_file=True, what=f"run {self.stem}'s file")


def read_metrics_file(path: str | Path) -> dict | None:
    """A metrics file's document (size-capped, one `ConfigError` for every way it can be bad);
    None if there is no such file."""
    path = Path(path)
    if not path.exists():
        return None
    document = read_json_file(path, "metrics file", ConfigError)
    if not isinstance(document, dict):
        raise ConfigError(f"{path}: not a metrics file (not a JSON object)")
    return document


# -- the replacement rule ------------------------------------------------------------------------
def recorded_settings(files: RunFiles) -> tuple[dict | None, Path | None]:
    """(settings, file they were read from) of the complete run at `files`, or (None, None) if there is none."""
    try:
        document = read_metrics_file(files.metrics)
    except ConfigError:
        document = None  # unreadable: the log says
    if document is not None and isinstance(document.get("settings"), dict):
        return document["settings"], files.metrics
    log = files.log
    if not log.exists():
        return None, None  # a metrics file of an older deltasim without its log: nothing to protect
    from deltasim.logs.reader import read_metadata

    try:
        metadata = read_metadata(log)
    except DeltaSimError as exc:
        raise OutputError(f"{log} is in the way and deltasim cannot tell which settings made it ({exc}); "
                          f"delete it or use another --out") from None
    return settings_from_metadata(metadata), log


def check_replaceable(files: RunFiles, settings: Mapping[str, Any]) -> None:
    """Refuse (`OutputError`) to let a run with `settings` (`RunConfig.settings`) replace a complete
    run made with other settings."""
    recorded, source = recorded_settings(files)
    if recorded is None:
        return
    differences = setting_differences(recorded, settings)
    if differences:
        shown = "; ".join(differences[:3]) + (f"; and {len(differences) - 3} more" if len(differences) > 3 else "")
        raise OutputError(f"{source} is from a run {files.stem} made with other settings ({shown}); deltasim does not "
                          f"replace it: use another --out, or delete {files.folder / files.stem}.* first")


@contextmanager
def claim(files: RunFiles, settings: Mapping[str, Any]) -> Iterator[RunFiles]:
    """Hold the run's lock and check that its files may be replaced (`check_replaceable`) for the block."""
    files.check_destinations()
    with files.lock():
        remove_stale_temporaries(files.log, files.metrics, files.partial_log, files.partial_metrics)  # of a run killed by SIGKILL
        check_replaceable(files, settings)
        yield files


# -- metrics files -------------------------------------------------------------------------------
def write_metrics(path: str | Path, config: RunConfig, settings: Mapping[str, Any], results: Mapping[str, Any]) -> Path:
    """`<run>.metrics.json`: the run's identity and settings (`RunConfig.metrics_identity`) and its
    `results` (``complete``, ``indexes`` with the keys of paper_results.csv, ...)."""
    return write_json(path, {**config.metrics_identity(settings), **results}, sort_keys=True, run_file=True)


def write_failed_metrics(config: RunConfig, path: str | Path, status: str, reason: str, settings: Mapping[str, Any]) -> Path:
    """The metrics file of a run that did not complete: no indexes, ``"complete": false``, why, and its settings."""
    return write_metrics(path, config, settings, {"complete": False, "status": status, "reason": reason, "indexes": {}})


def record_success(files: RunFiles, config: RunConfig, settings: Mapping[str, Any], results: Mapping[str, Any]) -> Path:
    """Publish the metrics of a completed run (its log is already published) and drop a stale partial metrics file."""
    path = write_metrics(files.metrics, config, settings, results)
    remove_quietly(files.partial_metrics)  # its partial log became this run's log
    return path


def record_failure(files: RunFiles, config: RunConfig, status: str, reason: str, settings: Mapping[str, Any] | None = None) -> Path | None:
    """Write the partial metrics file of a run that did not complete; None if even that cannot be
    written (a full disk), or if its settings cannot be known (`settings` None and a source that
    cannot be loaded)."""
    try:
        return write_failed_metrics(config, files.partial_metrics, status, reason, config.settings() if settings is None else settings)
    except (OSError, DeltaSimError):
        return None
