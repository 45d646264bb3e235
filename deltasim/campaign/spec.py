"""Campaign specifications: a TOML file (read with `tomllib`), checked in full before anything runs.

A spec has three tables (``examples/campaigns/paper_claims.toml`` is a commented example)::

    [campaign]
    name = "paper_claims"            # optional: the file's stem
    samples = 200                    # required, >= 1
    seed = 2018                      # optional: 0
    trajectories = ["T1"]            # required: T1-T3, waypoint JSON files or sampled CSV/JSON/NPZ files (relative to the spec)
    allow_stops = false              # optional: run motions whose path reaches a mechanical stop
    controllers = ["fopid", "iopid"] # optional: fopid, iopid; built-ins or FILE.py:NAME / package.module:NAME
    controller_args = {}             # optional: keyword arguments of every plug-in controller
    gains = "paper"                  # optional: a preset or a gains JSON file
    model = "authors"                # optional: the CTC parameters, a preset or a parameter file
    fopid_derivative = "rate"        # optional: rate or error
    compare = ["fopid", "iopid"]     # optional: the paired ratio first/second (default FOPID/IOPID)
    chunk_size = 32                  # optional: samples per task (1-4096)

    [scenario]                       # optional: the base scenario, as a scenario file's object
    presets = ["noise"]              # (docs/scenarios.md): presets, effects, velocity_source
    noise = { distribution = "gaussian" }

    [parameters]                     # optional: effect parameters, fixed or drawn per sample
    payload.mass_kg = { uniform = [0, 10] }
    disturbance.form = "sinusoid"    # a fixed value
    delay.steps = { choice = [0, 1, 2] }

A sample's scenario is the base with the fixed values and its draws set; an effect a parameter
belongs to is added (with its defaults) when the base lacks it. The distributions and how each
sample draws are in `deltasim.campaign.sampling`.

Every check runs when the spec is loaded, so a bad spec stops before a worker starts: an unknown
table, key, effect, parameter or distribution, a distribution with missing or invalid
parameters, a bound or a draw its effect refuses, zero samples, an unknown trajectory or
controller. The `ConfigError` is one line naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deltasim.campaign.sampling import Distribution, Parameter, parse_distribution, sample_scenario
from deltasim.config import read_capped
from deltasim.effects import EFFECTS
from deltasim.errors import ConfigError, DeltaSimError
from deltasim.names import Controller, DerivativeInput, GainsPreset, ParametersPreset, TrajectoryName
from deltasim.scenarios import NAME_PATTERN, Scenario
from deltasim.trajectory import Motion

__all__ = ["CAMPAIGN_KEYS", "DEFAULT_CHUNK_SIZE", "CampaignSpec", "Parameter", "load_spec", "parse_spec"]

CAMPAIGN_KEYS = ("name", "samples", "seed", "trajectories", "controllers", "controller_args", "gains", "model",
                 "fopid_derivative", "compare", "chunk_size", "robot", "allow_stops")
"""The keys of the ``[campaign]`` table."""
TABLES = ("campaign", "scenario", "parameters")
DEFAULT_CHUNK_SIZE = 32
"""Samples per task. One task is one trajectory x controller x chunk, handed to
`deltasim.lockstep.run_summaries` as one batch: 32 T1 runs are 8-15 s of work, so Dask's ~3 ms per
task is 0.03 %, a killed worker or campaign loses at most that much per worker, a 1000-sample x
2-controller campaign is 64 tasks (2 workers finish within one task of each other: ~2 % tail),
and a lockstep batch of 32 already amortises most of its per-step overhead (the issue's
measurement: 17.0 us per run-step at B = 64 against 14.2 at 256)."""
MAX_CHUNK_SIZE = 4096
MAX_SAMPLES = 10_000_000
MAX_SPEC_BYTES = 1_000_000


@dataclass(frozen=True)
class CampaignSpec:
    """A parsed, checked campaign specification (see the module docstring for the file form)."""

    name: str
    samples: int
    seed: int
    trajectories: tuple[Motion, ...]
    controllers: tuple[str, ...]
    """Built-in names or plug-in specs (a relative plug-in file resolved against the spec's folder)."""
    scenario: Scenario
    """The base scenario."""
    fixed: tuple[Parameter, ...] = ()
    varied: tuple[Parameter, ...] = ()
    controller_args: str = "{}"
    gains_source: str = GainsPreset.PAPER.value
    parameters_source: str = ParametersPreset.AUTHORS.value
    fopid_derivative: str = DerivativeInput.RATE.value
    compare: tuple[str, str] | None = None
    """(first, second) controller labels of the paired ratio first/second, or None (one controller)."""
    chunk_size: int = DEFAULT_CHUNK_SIZE
    where: str = "campaign spec"
    """What error messages call the spec (its file)."""
    file_hashes: tuple[tuple[str, str], ...] = ()
    """SHA-256 of the files the spec names (plug-ins, gains, parameters, the robot folder), by what names them."""
    robot_dir: str | None = None
    """The robot folder the runs are on (None: the authors' delta)."""

    @property
    def fixed_values(self) -> dict[str, Any]:
        return {p.key: p.value for p in self.fixed}

    @property
    def controller_labels(self) -> tuple[str, ...]:
        from deltasim.control.plugins import ControllerSpec

        return tuple(ControllerSpec(c).label for c in self.controllers)

    @property
    def runs(self) -> int:
        """Runs in the campaign: samples x trajectories x controllers."""
        return self.samples * len(self.trajectories) * len(self.controllers)

    def to_dict(self) -> dict:
        """The spec as data (JSON): what defines the campaign's results, files by content."""
        return {
            "name": self.name, "samples": self.samples, "seed": self.seed,
            "trajectories": [t.to_dict() for t in self.trajectories],
            "controllers": list(self.controller_labels),
            "controller_args": json.loads(self.controller_args),
            "gains": self.gains_source if GainsPreset.has(self.gains_source) else "file",
            "model": self.parameters_source if ParametersPreset.has(self.parameters_source) else "file",
            "fopid_derivative": self.fopid_derivative,
            "compare": list(self.compare) if self.compare else None,
            "chunk_size": self.chunk_size,
            "scenario": self.scenario.to_dict(),
            "fixed": {p.key: list(p.value) if isinstance(p.value, tuple) else p.value for p in self.fixed},
            "parameters": {p.key: p.distribution.to_spec() for p in self.varied if p.distribution is not None},
            "files": dict(self.file_hashes),
        }

    @property
    def fingerprint(self) -> str:
        """SHA-256 of `to_dict` and deltasim's version: equal fingerprints give equal results."""
        from deltasim import __version__

        text = json.dumps({**self.to_dict(), "deltasim": __version__}, sort_keys=True, allow_nan=False)
        return hashlib.sha256(text.encode()).hexdigest()


def load_spec(path: str | Path, robot_dir: str | Path | None = None) -> CampaignSpec:
    """Read and check a campaign spec file (TOML); every error is a one-line `ConfigError`.

    `robot_dir` (``--robot``), if given, is the robot folder in place of the spec's ``robot``.
    """
    path = Path(path)
    raw = read_capped(path, MAX_SPEC_BYTES, "campaign spec", ConfigError)
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not a TOML file: {str(exc).splitlines()[0]}") from None
    return parse_spec(data, where=str(path), base_dir=path.parent, default_name=path.stem, robot_dir=robot_dir)


def _name_from(stem: str) -> str:
    cleaned = "".join(c if c.isalnum() or c in "_-+" else "_" for c in stem).lstrip("_-+")[:64]
    return cleaned or "campaign"


def parse_spec(data: dict, where: str = "campaign spec", base_dir: str | Path = ".", default_name: str = "campaign",
               robot_dir: str | Path | None = None) -> CampaignSpec:
    """Check a spec's tables (as `tomllib` gives them) and build the `CampaignSpec`.

    Relative trajectory, plug-in, gains and parameter files and the robot folder are resolved
    against `base_dir`; `robot_dir` (resolved as given) replaces the spec's ``robot``.
    """
    base = Path(base_dir)
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected tables {', '.join(TABLES)}")
    _unknown(where, "", data, TABLES, "table")
    if "campaign" not in data:
        raise ConfigError(f"{where}: missing table [campaign] (samples, trajectories, ...)")
    campaign = _table(where, "campaign", data["campaign"])
    _unknown(where, "campaign.", campaign, CAMPAIGN_KEYS)

    name = campaign.get("name", _name_from(default_name))
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise ConfigError(f"{where}: campaign.name must be letters, digits, '_', '-', '+' (at most 64, starting with a letter or digit), got {name!r}")
    if "samples" not in campaign:
        raise ConfigError(f"{where}: campaign.samples is missing (the number of samples, >= 1)")
    samples = _whole(where, "campaign.samples", campaign["samples"], 1, MAX_SAMPLES)
    seed = _whole(where, "campaign.seed", campaign.get("seed", 0), 0, 2**63 - 1)
    chunk_size = _whole(where, "campaign.chunk_size", campaign.get("chunk_size", DEFAULT_CHUNK_SIZE), 1, MAX_CHUNK_SIZE)
    fopid_derivative = campaign.get("fopid_derivative", DerivativeInput.RATE.value)
    if not DerivativeInput.has(fopid_derivative):
        raise ConfigError(f"{where}: campaign.fopid_derivative must be one of {DerivativeInput.listing()}, got {fopid_derivative!r}")

    hashes: dict[str, str] = {}
    robot = _robot(where, campaign, base, robot_dir, hashes)
    allow_stops = campaign.get("allow_stops", False)
    if not isinstance(allow_stops, bool):
        raise ConfigError(f"{where}: campaign.allow_stops must be true or false, got {allow_stops!r}")
    trajectories = _trajectories(where, campaign, base, robot.geometry, allow_stops)
    controllers = _controllers(where, campaign, base, hashes)
    controller_args = campaign.get("controller_args", {})
    if not isinstance(controller_args, dict):
        raise ConfigError(f"{where}: campaign.controller_args must be a table of keyword arguments, got {controller_args!r}")
    gains = _source(where, "campaign.gains", campaign.get("gains", GainsPreset.PAPER.value), GainsPreset.values(), base, hashes)
    default_model = ParametersPreset.ROBOT.value if robot_dir_of(robot) else ParametersPreset.AUTHORS.value  # the authors' θ is their robot's
    model = _source(where, "campaign.model", campaign.get("model", default_model), ParametersPreset.values(), base, hashes)
    labels = _labels(controllers)
    compare = _compare(where, campaign.get("compare"), labels)

    scenario = _base_scenario(where, data.get("scenario", {}))
    fixed, varied = _parameters(where, data.get("parameters", {}), scenario)
    spec = CampaignSpec(
        name=name, samples=samples, seed=seed, trajectories=trajectories, controllers=controllers, scenario=scenario,
        fixed=fixed, varied=varied, controller_args=json.dumps(controller_args, sort_keys=True), gains_source=gains,
        parameters_source=model, fopid_derivative=fopid_derivative, compare=compare, chunk_size=chunk_size, where=where,
        file_hashes=tuple(sorted(hashes.items())), robot_dir=robot_dir_of(robot),
    )
    _check_runs_can_start(spec, robot)
    from deltasim.campaign.sampling import draw_samples

    draw_samples(spec)  # every draw against its effect's checks, before anything starts
    return spec


# -- the pieces ----------------------------------------------------------------------------------
def _unknown(where: str, prefix: str, table: dict, valid: tuple[str, ...] | list[str], what: str = "key") -> None:
    unknown = sorted(set(table) - set(valid))
    if unknown:
        raise ConfigError(f"{where}: unknown {what} {prefix}{unknown[0]}; valid: {', '.join(valid)}")


def _table(where: str, key: str, value: Any) -> dict:
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: {key} must be a table, got {value!r}")
    return value


def _whole(where: str, key: str, value: Any, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ConfigError(f"{where}: {key} must be a whole number in [{low}, {high}], got {value!r}")
    return value


def _names(where: str, key: str, value: Any) -> list[str]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
        raise ConfigError(f"{where}: {key} must be a non-empty list of names, got {value!r}")
    duplicated = sorted({v for v in value if value.count(v) > 1})
    if duplicated:
        raise ConfigError(f"{where}: {key} lists {duplicated[0]!r} more than once")
    return value


def _looks_like_path(text: str) -> bool:
    return text.endswith((".json", ".py")) or "/" in text or "\\" in text


def _relative_to(base: Path, text: str) -> str:
    path = Path(text)
    return str(path if path.is_absolute() else base / path)


def _sha256(path: str) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return ""  # the loader says what is wrong with it


def _robot(where: str, campaign: dict, base: Path, robot_dir: str | Path | None, hashes: dict[str, str]):
    """The robot folder of the runs: `robot_dir`, the spec's ``robot`` (relative to the spec), or the authors' delta."""
    from deltasim.robot.folder import robot_folder

    text = campaign.get("robot")
    if text is not None and not (isinstance(text, str) and text):
        raise ConfigError(f"{where}: campaign.robot must be the path of a robot folder (deltasim model --geometry ... --out DIR), got {text!r}")
    path = Path(robot_dir) if robot_dir is not None else (_relative_to(base, text) if text is not None else None)
    try:
        folder = robot_folder(path)
    except DeltaSimError as exc:
        raise ConfigError(f"{where}: {'--robot' if robot_dir is not None else 'campaign.robot'}: {str(exc).splitlines()[0]}") from None
    if robot_dir_of(folder):
        hashes["robot"] = folder.hash
    return folder


def robot_dir_of(folder) -> str | None:
    """A robot folder as a `RunConfig.robot_dir`: None for the authors' delta."""
    from deltasim.robot.folder import is_authors_robot

    return None if is_authors_robot(folder) else str(folder.path)


def _trajectories(where: str, campaign: dict, base: Path, geometry, allow_stops: bool = False) -> tuple[Motion, ...]:
    from deltasim.kinematics import DeltaKinematics
    from deltasim.motion import resolve_motion

    if "trajectories" not in campaign:
        raise ConfigError(f"{where}: campaign.trajectories is missing ({TrajectoryName.listing()} or trajectory JSON files)")
    kinematics = DeltaKinematics(geometry)  # named trajectories must fit the robot's workspace
    out = []
    for text in _names(where, "campaign.trajectories", campaign["trajectories"]):
        named = TrajectoryName.has(text.upper())
        try:
            out.append(resolve_motion(text if named else _relative_to(base, text), kinematics, allow_stops=allow_stops))
        except DeltaSimError as exc:
            raise ConfigError(f"{where}: campaign.trajectories: {str(exc).splitlines()[0]}") from None
    names = [t.name for t in out]
    duplicated = sorted({n for n in names if names.count(n) > 1})
    if duplicated:
        raise ConfigError(f"{where}: campaign.trajectories: two trajectories are called {duplicated[0]!r}")
    return tuple(out)


def _controllers(where: str, campaign: dict, base: Path, hashes: dict[str, str]) -> tuple[str, ...]:
    from deltasim.control.plugins import ControllerSpec

    out = []
    for text in _names(where, "campaign.controllers", campaign.get("controllers", list(Controller.values()))):
        spec = ControllerSpec(text)
        if not spec.is_builtin:
            try:
                spec.check()
            except ConfigError as exc:
                raise ConfigError(f"{where}: campaign.controllers: {exc}") from None
            source, _, name = text.rpartition(":")
            if _looks_like_path(source):
                text = f"{_relative_to(base, source)}:{name}"
                hashes[f"controller {name}"] = _sha256(text.rpartition(":")[0])
        out.append(text)
    labels = _labels(out)
    duplicated = sorted({n for n in labels if labels.count(n) > 1})
    if duplicated:
        raise ConfigError(f"{where}: campaign.controllers: two controllers are called {duplicated[0]!r}")
    return tuple(out)


def _labels(controllers) -> list[str]:
    from deltasim.control.plugins import ControllerSpec

    return [ControllerSpec(c).label for c in controllers]


def _source(where: str, key: str, value: Any, presets: tuple[str, ...], base: Path, hashes: dict[str, str]) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{where}: {key} must be {', '.join(presets)} or a file, got {value!r}")
    if value in presets:
        return value
    path = _relative_to(base, value)
    hashes[key.rpartition(".")[2]] = _sha256(path)
    return path


def _compare(where: str, value: Any, labels: list[str]) -> tuple[str, str] | None:
    if value is None:
        if Controller.FOPID in labels and Controller.IOPID in labels:
            return (Controller.FOPID.value, Controller.IOPID.value)
        return (labels[0], labels[1]) if len(labels) >= 2 else None
    if (not isinstance(value, list) or len(value) != 2 or not all(isinstance(v, str) for v in value) or value[0] == value[1]):
        raise ConfigError(f"{where}: campaign.compare must be two different controllers [first, second], got {value!r}")
    for v in value:
        if v not in labels:
            raise ConfigError(f"{where}: campaign.compare names {v!r}, which is not among the controllers ({', '.join(labels)})")
    return (value[0], value[1])


def _base_scenario(where: str, data: Any) -> Scenario:
    table = _table(where, "scenario", data)
    for key in ("name", "condition"):
        if key in table:
            raise ConfigError(f"{where}: scenario.{key}: the scenario is named after the campaign (campaign.name)")
    try:
        return Scenario.from_dict(table, where=f"{where}: scenario")
    except ConfigError as exc:
        message = str(exc).splitlines()[0]
        raise ConfigError(message if message.startswith(where) else f"{where}: scenario: {message}") from None


def _field_kind(effect: str, name: str) -> str:
    """``float``, ``int``, ``str`` or ``vector``: what values an effect parameter takes."""
    default = next(f.default for f in dataclasses.fields(EFFECTS[effect]) if f.name == name)  # type: ignore[arg-type]
    if isinstance(default, tuple):
        return "vector"
    if isinstance(default, str):
        return "str"
    return "int" if isinstance(default, int) and not isinstance(default, bool) else "float"


def _parameters(where: str, data: Any, scenario: Scenario) -> tuple[tuple[Parameter, ...], tuple[Parameter, ...]]:
    table = _table(where, "parameters", data)
    fixed: list[Parameter] = []
    varied: list[Parameter] = []
    for effect, params in table.items():
        if effect not in EFFECTS:
            raise ConfigError(f"{where}: unknown effect parameters.{effect}; valid: {', '.join(EFFECTS)}")
        if not isinstance(params, dict):
            raise ConfigError(f"{where}: parameters.{effect} must be a table of {effect}'s parameters "
                              f"(e.g. parameters.{effect}.<name> = value or {{ uniform = [low, high] }})")
        names = [f.name for f in dataclasses.fields(EFFECTS[effect])]  # type: ignore[arg-type]
        for name, value in params.items():
            key = f"{effect}.{name}"
            if name not in names:
                raise ConfigError(f"{where}: unknown parameter parameters.{key}; {effect} has {', '.join(names)}")
            if isinstance(value, dict):
                varied.append(Parameter(key, distribution=_distribution(where, key, value, scenario)))
            else:
                fixed.append(Parameter(key, value=tuple(value) if isinstance(value, list) else value))
    fixed_values = {p.key: p.value for p in fixed}
    for p in fixed:
        try:
            sample_scenario(scenario, {p.key: p.value})
        except ConfigError as exc:
            raise ConfigError(f"{where}: parameters.{p.key}: {exc}") from None
    for p in varied:  # the bounds of each distribution on the base with the fixed values
        assert p.distribution is not None
        for bound in p.distribution.bounds:
            try:
                sample_scenario(scenario, {**fixed_values, p.key: bound})
            except ConfigError as exc:
                raise ConfigError(f"{where}: parameters.{p.key}: {p.distribution.describe()} reaches {bound!r}: {exc}") from None
    return tuple(fixed), tuple(varied)


def _distribution(where: str, key: str, value: dict, scenario: Scenario) -> Distribution:
    distribution = parse_distribution(f"{where}: parameters.{key}", value)
    kind = _field_kind(*key.split("."))
    takes = distribution.value_type
    if kind == "vector":
        raise ConfigError(f"{where}: parameters.{key} takes several numbers: it can be fixed, not drawn")
    if kind == "int" and takes != "int":
        raise ConfigError(f"{where}: parameters.{key} takes whole numbers: draw it with choice = [...] of whole numbers")
    if kind == "str" and takes != "str":
        raise ConfigError(f"{where}: parameters.{key} takes a name: draw it with choice = [\"...\", ...]")
    if kind == "float" and takes not in ("float", "int"):
        raise ConfigError(f"{where}: parameters.{key} takes a number, got a choice of {takes} values")
    if kind == "float" and takes == "int":  # a choice of whole numbers for a real parameter: a float column
        distribution = Distribution(distribution.kind, tuple(float(v) for v in distribution.params), distribution.weights)
    return distribution


def _check_runs_can_start(spec: CampaignSpec, robot) -> None:
    """Load the gains, plug-ins and CTC parameters once, as every run would (`batch_configs`' checks)."""
    from deltasim.batch import batch_configs

    try:
        batch_configs(spec.trajectories, spec.controllers, [spec.scenario], gains_source=spec.gains_source,
                      parameters_source=spec.parameters_source, fopid_derivative=spec.fopid_derivative,
                      controller_args=spec.controller_args, robot=robot)
    except DeltaSimError as exc:
        raise ConfigError(f"{spec.where}: {str(exc).splitlines()[0]}") from None
