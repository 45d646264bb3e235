"""The files of one run: its name, where its log and metrics go, and when an earlier run may be replaced.

**Naming rule** (`run_stem`): ``<trajectory>_<controller>``, then, each only when it is not the
default, ``_<scenario>`` (``payload``; later a composed name such as ``payload+noise``),
``_seed<N>`` (only when the scenario draws random numbers, `Scenario.draws_random_numbers`, and N is not 0), ``_gains-<label>``
and ``_model-<label>`` (a preset's name, or the stem of the file's name), e.g. ``T1_fopid``,
``T1_fopid_payload``, ``T1_fopid_noise_seed3``, ``T1_fopid_gains-tuned``,
``T1_fopid_model-physical_T1``. Today's default runs keep the names they always had.

**Replacement rule** (`check_replaceable`): the name does not say everything (a scenario's
parameters, the FOPID's derivative input, what is inside a gains or trajectory file), so every
metrics file records the run's *settings*: the log's metadata without the run name and the
library versions, reduced to what changes the result (the scenario's applied effects only, the
seed only when the scenario draws random numbers). A run replaces an earlier *complete* run of its
name only if the settings are equal (the paths of the gains and parameter files aside: their
contents are compared); otherwise it refuses at once, before simulating, with `OutputError`.

**Partial rule**: a run writes ``<stem>.partial.mcap`` and renames it to ``<stem>.mcap`` when
it completes, then publishes ``<stem>.metrics.json`` (whole, `deltasim.outputs`). A run that
diverges, is interrupted or fails keeps ``<stem>.partial.mcap`` (readable, marked incomplete)
and gets ``<stem>.partial.metrics.json`` (``"complete": false`` and why); the earlier complete
run's files are never touched. Everything happens under the run's `OutputLock`
(``<stem>.lock``), so a second process writing the same run name fails at once.

Standard library only at import; the settings are computed with the library's loaders, imported
when needed (`deltasim.simulate` imports this module).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deltasim.errors import DeltaSimError, OutputError
from deltasim.outputs import OutputLock, check_name, inside, partial_path, remove_quietly, remove_stale_temporaries, safe_label, write_json

if TYPE_CHECKING:
    from deltasim.simulate import RunConfig, RunResult

__all__ = [
    "RunFiles",
    "check_replaceable",
    "claim",
    "record_failure",
    "record_success",
    "run_settings",
    "run_stem",
    "settings_from_metadata",
    "simulate_into",
    "write_failed_metrics",
    "write_metrics",
]

DEFAULT_SCENARIO = "nominal"
DEFAULT_GAINS = "paper"
DEFAULT_PARAMETERS = "authors"
_SOURCE_KEYS = ("gains_source",)
"""Settings that name where a setting came from; the setting itself is compared instead."""


# -- the naming rule -----------------------------------------------------------------------------
def _source_label(source: str) -> str:
    text = str(source)
    return safe_label(Path(text).stem if ("/" in text or "\\" in text or text.endswith(".json")) else text)


def run_stem(trajectory: str, controller: str, scenario: str = DEFAULT_SCENARIO, gains: str = DEFAULT_GAINS,
             parameters: str = DEFAULT_PARAMETERS, seed: int | None = None, robot: str | None = None) -> str:
    """The file stem of a run: ``<trajectory>_<controller>`` plus a suffix for every non-default setting.

    Parameters
    ----------
    trajectory, controller, scenario
        Names; the trajectory's and the scenario's come from files and are checked
        (`deltasim.outputs.check_name`).
    gains, parameters
        The gains and CTC-parameter sources: a preset name or a file path (labelled by its stem).
    seed
        The noise seed, or None when the scenario draws no random numbers (then it is left out;
        seed 0, the default, is left out too).
    robot
        The robot folder's name, or None for the authors' delta.

    Examples
    --------
    >>> run_stem("T1", "fopid"), run_stem("T1", "fopid", "payload"), run_stem("T1", "fopid", "noise", seed=3)
    ('T1_fopid', 'T1_fopid_payload', 'T1_fopid_noise_seed3')
    >>> run_stem("T1", "fopid", gains="tuned", parameters="deltasim/data/parameters/physical_T1.json")
    'T1_fopid_gains-tuned_model-physical_T1'
    """
    parts = [check_name(str(trajectory), "trajectory name"), check_name(str(controller), "controller name")]
    if str(scenario) != DEFAULT_SCENARIO:
        parts.append(check_name(str(scenario), "scenario name"))
    if seed is not None and int(seed) != 0:
        parts.append(f"seed{int(seed)}")
    if str(gains) != DEFAULT_GAINS:
        parts.append(f"gains-{_source_label(gains)}")
    if str(parameters) != DEFAULT_PARAMETERS:
        parts.append(f"model-{_source_label(parameters)}")
    if robot is not None:
        parts.append(f"robot-{check_name(str(robot), 'robot name')}")
    return "_".join(parts)


# -- a run's files -------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunFiles:
    """Where the files of the run `stem` go in `folder` (each checked to lie inside it)."""

    folder: Path
    stem: str

    @property
    def log(self) -> Path:
        return inside(self.folder, f"{self.stem}.mcap")

    @property
    def metrics(self) -> Path:
        return inside(self.folder, f"{self.stem}.metrics.json")

    @property
    def partial_log(self) -> Path:
        """Where the log is while the run runs, and stays if it does not complete."""
        return partial_path(self.log)

    @property
    def partial_metrics(self) -> Path:
        """The metrics file of a run that did not complete (beside its partial log)."""
        return inside(self.folder, f"{partial_path(self.log).stem}.metrics.json")

    def figure(self, kind: str) -> Path:
        return inside(self.folder, f"{self.stem}_{kind}.png")

    def lock(self) -> OutputLock:
        return OutputLock(self.folder, self.stem, f"run {self.stem}")


# -- settings ------------------------------------------------------------------------------------
def _plain(value: Any) -> Any:
    """The JSON form of a value (tuples -> lists, numpy -> Python), as a file would give it back."""
    def default(obj: Any) -> Any:
        tolist = getattr(obj, "tolist", None)
        if callable(tolist):
            return tolist()
        raise TypeError(f"{type(obj).__name__} is not JSON serialisable")

    return json.loads(json.dumps(value, default=default))


def settings_from_metadata(metadata: Mapping[str, Any]) -> dict:
    """The settings of a run from its log's metadata (`deltasim.simulate.run_metadata`): what decides its result.

    Drops the run name and the versions; the scenario as `Scenario.to_dict` writes it (its name,
    velocity source and the effects it applies, none other; a log from before effects is read
    into that form); the seed only when the scenario draws random numbers (else None); the
    FOPID's derivative input only for the FOPID.
    """
    from deltasim.scenarios import Scenario

    settings = {k: v for k, v in metadata.items() if k not in ("run", "versions")}
    scenario = settings.get("scenario")
    if isinstance(scenario, Mapping):
        try:
            parsed = Scenario.from_dict(dict(scenario))
        except DeltaSimError:
            parsed = None  # a scenario this deltasim cannot read: compared as recorded
        if parsed is not None:
            settings["scenario"] = parsed.to_dict()
            if not parsed.draws_random_numbers:
                settings["seed"] = None
    if settings.get("controller") != "fopid":
        settings.pop("fopid_derivative", None)
    return _plain(settings)


def run_settings(config: RunConfig, plant: Any = None) -> dict:
    """The settings of `config` (`settings_from_metadata` of the metadata its log would get).

    Loads the gains and the CTC parameters (or a plug-in controller's module), so a bad source is
    reported here, before a run starts; `plant` (the run's `DeltaPlant`) spares building one for
    the ``robot`` parameter preset.
    """
    from deltasim.simulate import controller_identity, run_metadata

    return settings_from_metadata(run_metadata(config, controller_identity(config, plant)))


def _comparable(settings: Mapping[str, Any]) -> dict:
    out = {k: v for k, v in settings.items() if k not in _SOURCE_KEYS}
    for key in ("parameters", "robot"):  # where they were read from: their contents (and the robot's hash) are compared
        value = out.get(key)
        if isinstance(value, Mapping):
            out[key] = {k: v for k, v in value.items() if k not in ("source", "path")}
    return out


def _differences(old: Any, new: Any, where: str = "") -> list[str]:
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out = []
        for key in sorted(set(old) | set(new), key=str):
            path = f"{where}.{key}" if where else str(key)
            if key not in old:
                out.append(f"{path}: not recorded there, {_short(new[key])} now")
            elif key not in new:
                out.append(f"{path}: {_short(old[key])} there, not set now")
            else:
                out.extend(_differences(old[key], new[key], path))
        return out
    if old == new:
        return []
    return [f"{where}: {_short(old)} there, {_short(new)} now"]


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _recorded_settings(files: RunFiles) -> tuple[dict | None, Path | None]:
    """(settings, file they were read from) of the complete run at `files`, or (None, None) if there is none."""
    metrics = files.metrics
    if metrics.exists():
        try:
            document = json.loads(metrics.read_text())
        except (OSError, ValueError, RecursionError):
            document = None
        if isinstance(document, dict) and isinstance(document.get("settings"), dict):
            return document["settings"], metrics
    log = files.log
    if not log.exists():
        return None, None  # a metrics file of an older deltasim without its log: nothing to protect
    from deltasim.logs import read_metadata

    try:
        metadata = read_metadata(log)
    except DeltaSimError as exc:
        raise OutputError(f"{log} is in the way and deltasim cannot tell which settings made it ({exc}); "
                          f"delete it or use another --out") from None
    return settings_from_metadata(metadata), log


def check_replaceable(files: RunFiles, settings: Mapping[str, Any]) -> None:
    """Refuse (`OutputError`) to let a run with `settings` replace a complete run made with other settings.

    The earlier run's settings are read from its metrics file (``"settings"``) or, for a metrics
    file of an older deltasim, from its log's metadata.
    """
    recorded, source = _recorded_settings(files)
    if recorded is None:
        return
    differences = _differences(_comparable(recorded), _comparable(_plain(dict(settings))))
    if differences:
        shown = "; ".join(differences[:3]) + (f"; and {len(differences) - 3} more" if len(differences) > 3 else "")
        raise OutputError(f"{source} is from a run {files.stem} made with other settings ({shown}); deltasim does not "
                          f"replace it: use another --out, or delete {files.folder / files.stem}.* first")


@contextmanager
def claim(files: RunFiles, settings: Mapping[str, Any]) -> Iterator[RunFiles]:
    """Hold the run's lock and check that its files may be replaced (`check_replaceable`) for the block."""
    with files.lock():
        remove_stale_temporaries(files.log, files.metrics, files.partial_log, files.partial_metrics)  # of a run killed by SIGKILL
        check_replaceable(files, settings)
        yield files


# -- metrics files -------------------------------------------------------------------------------
def write_metrics(result: RunResult, path: str | Path, settings: Mapping[str, Any] | None = None) -> Path:
    """`<run>.metrics.json`: the indexes (keys of paper_results.csv), the run's identity and its settings."""
    import numpy as np

    config = result.config
    document = {
        "run": config.run_name,
        "trajectory": config.trajectory.name,
        "controller": config.controller_spec.label,
        "condition": config.scenario.condition,
        "seed": config.seed,
        "complete": result.complete,
        "indexes": result.indexes,
        "max_loop_closure_error_mm": float(np.max(result.series["loop_closure_error_mm"])),
        "max_platform_tilt_deg": float(np.max(result.series["platform_tilt_deg"])),
        "mechanical_stops": {joint: record.to_dict(config.dt_s) for joint, record in result.stop_details.items()},
        "settings": run_settings(config) if settings is None else dict(settings),
    }
    return write_json(path, document, sort_keys=True)


def write_failed_metrics(config: RunConfig, path: str | Path, status: str, reason: str,
                         settings: Mapping[str, Any] | None = None) -> Path:
    """The metrics file of a run that did not complete: no indexes, ``"complete": false``, why, and its settings."""
    document = {
        "run": config.run_name, "trajectory": config.trajectory.name, "controller": config.controller_spec.label,
        "condition": config.scenario.condition, "seed": config.seed, "complete": False,
        "status": status, "reason": reason, "indexes": {},
        "settings": run_settings(config) if settings is None else dict(settings),
    }
    return write_json(path, document, sort_keys=True)


def record_success(files: RunFiles, result: RunResult, settings: Mapping[str, Any] | None = None) -> Path:
    """Publish the metrics of a completed run (its log is already published) and drop a stale partial metrics file."""
    path = write_metrics(result, files.metrics, settings)
    remove_quietly(files.partial_metrics)  # its partial log became this run's log
    return path


def record_failure(files: RunFiles, config: RunConfig, status: str, reason: str,
                   settings: Mapping[str, Any] | None = None) -> Path | None:
    """Write the partial metrics file of a run that did not complete; None if even that cannot be written (a full disk)."""
    try:
        return write_failed_metrics(config, files.partial_metrics, status, reason, settings)
    except (OSError, DeltaSimError):
        return None


def simulate_into(files: RunFiles, config: RunConfig, settings: Mapping[str, Any] | None = None,
                  simulate: Callable[..., RunResult] | None = None, **options: Any) -> RunResult:
    """Simulate `config` into `files` by the rules of this module; the caller holds ``files.lock()``.

    Checks that the run may replace what is there (`check_replaceable`), simulates with the log
    at ``files.log`` (written as ``files.partial_log`` until complete), then publishes the
    metrics file (`record_success`). A run that diverges, is interrupted or fails on the way
    gets its partial metrics file (`record_failure`) and the exception goes on; a divergence's
    message then names the partial log. `options` go to `simulate` (`deltasim.simulate.simulate`
    if None).
    """
    from deltasim.errors import DivergenceError

    if simulate is None:
        from deltasim.simulate import simulate as simulate_run
    else:
        simulate_run = simulate

    settings = run_settings(config) if settings is None else settings
    check_replaceable(files, settings)
    try:
        result = simulate_run(config, log_path=files.log, **options)
    except DivergenceError as exc:  # a ControllerError too: the type is kept, the message names the partial log
        record_failure(files, config, "diverged", str(exc), settings)
        exc.args = (f"{exc}; partial log {files.partial_log}", *exc.args[1:])
        raise
    except KeyboardInterrupt:
        record_failure(files, config, "interrupted", "interrupted (Ctrl-C or SIGINT)", settings)
        raise
    except DeltaSimError as exc:  # e.g. the disk filled up while the log was written
        record_failure(files, config, "failed", f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}", settings)
        raise
    record_success(files, result, settings)
    return result
