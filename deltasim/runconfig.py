"""A run's identity: its settings, its name, the metadata its log and metrics file record, and
whether a recorded run equals it. `RunConfig` is the one owner; `deltasim.runfiles`,
`deltasim.simulate`, `deltasim.batch`, `deltasim.campaign` and `deltasim.replay` ask it and restate
nothing.

**Naming rule** (`run_stem`): ``<trajectory>_<controller>``, then, each only when it is not the
default, ``_<scenario>`` (``payload``, a composed ``payload+noise``), ``_seed<N>`` (only when
the scenario draws random numbers and N is not 0), ``_gains-<label>``, ``_model-<label>`` (a
preset's name, or the stem of the file's name) and ``_robot-<name>``: ``T1_fopid``,
``T1_fopid_payload``, ``T1_fopid_noise_seed3``, ``T1_fopid_gains-tuned``,
``T1_fopid_model-physical_T1``.

**Settings** (`RunConfig.settings`, `settings_from_metadata`): the name does not say everything
(a scenario's parameters, the FOPID's derivative input, what is inside a gains or trajectory
file), so every metrics file records the run's settings: its log's metadata without the run name
and the library versions, reduced to what changes the result (the scenario's applied effects
only, the seed only when the scenario draws random numbers, the FOPID's derivative input only for
the FOPID). Two runs are the same run when their settings are equal, the paths the gains and
parameters were read from aside (their contents are compared): `setting_differences`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import platform as _platform
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deltasim import __version__
from deltasim.control.gain_sets import Gains
from deltasim.control.gains import load_gains
from deltasim.control.plugins import ControllerSpec, load_controller, parse_controller_args
from deltasim.dynamics import ParameterSet, load_parameters
from deltasim.errors import ConfigError, DeltaSimError
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry
from deltasim.names import Controller, DerivativeInput, GainsPreset, ParametersPreset
from deltasim.outputs import check_name, safe_label
from deltasim.robot.folder import RobotFolder, is_authors_robot, robot_folder
from deltasim.scenarios import Scenario
from deltasim.trajectory import Motion

if TYPE_CHECKING:
    from deltasim.plant import DeltaPlant

__all__ = [
    "CONTROL_PERIOD_S",
    "DEFAULT_GAINS",
    "DEFAULT_PARAMETERS",
    "DEFAULT_SCENARIO",
    "RunConfig",
    "run_stem",
    "setting_differences",
    "settings_from_metadata",
]

CONTROL_PERIOD_S = 0.001
"""1 kHz, the paper's control rate."""
DEFAULT_SCENARIO = "nominal"
DEFAULT_GAINS = GainsPreset.PAPER.value
DEFAULT_PARAMETERS = ParametersPreset.AUTHORS.value
_SOURCE_KEYS = ("gains_source",)
"""Settings that name where a setting came from; the setting itself is compared instead."""


# -- the naming rule -----------------------------------------------------------------------------
def _source_label(source: str) -> str:
    text = str(source)
    return safe_label(Path(text).stem if ("/" in text or "\\" in text or text.endswith(".json")) else text)


def run_stem(trajectory: str, controller: str, scenario: str = DEFAULT_SCENARIO, gains: str = DEFAULT_GAINS,
             parameters: str = DEFAULT_PARAMETERS, seed: int | None = None, robot: str | None = None,
             controller_args: str | None = None) -> str:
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
    controller_args
        A plug-in's ``--ctrl-args`` (JSON), labelled by the first 8 hex digits of the sha256 of
        its canonical form (keys sorted), so that two runs of one plug-in with other arguments
        are two runs; None or ``{}``: none.

    Examples
    --------
    >>> run_stem("T1", "fopid"), run_stem("T1", "fopid", "payload"), run_stem("T1", "fopid", "noise", seed=3)
    ('T1_fopid', 'T1_fopid_payload', 'T1_fopid_noise_seed3')
    >>> run_stem("T1", "fopid", gains="tuned", parameters="deltasim/data/parameters/physical_T1.json")
    'T1_fopid_gains-tuned_model-physical_T1'
    >>> run_stem("T1", "PDGravity", controller_args='{"parameters": "authors"}')
    'T1_PDGravity_args-072ad4e4'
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
    arguments = parse_controller_args(controller_args)
    if arguments:
        canonical = json.dumps(arguments, sort_keys=True, separators=(",", ":"))
        parts.append(f"args-{hashlib.sha256(canonical.encode()).hexdigest()[:8]}")
    return "_".join(parts)


# -- the run -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunConfig:
    """Everything that defines one closed-loop run (all of it goes into the log's metadata)."""

    trajectory: Motion
    """A planned `TrajectorySpec` or a sampled `deltasim.sampled.SampledTrajectory` (`deltasim.motion`)."""
    controller: str = Controller.FOPID.value
    """A built-in controller (``fopid``, ``iopid``: computed torque with that outer loop) or a
    plug-in spec ``FILE.py:NAME`` / ``package.module:NAME`` (`deltasim.control.plugins`)."""
    gains_source: str = GainsPreset.PAPER.value
    parameters_source: str = ParametersPreset.AUTHORS.value
    scenario: Scenario = field(default_factory=Scenario)
    seed: int = 0
    fopid_derivative: str = DerivativeInput.RATE.value
    """Signal of the FOPID's D^μ term: ``error`` (eq. 35: D^μ of q̃) or ``rate`` (D^(μ−1) of q̃̇)."""
    dt_s: float = CONTROL_PERIOD_S
    geometry: DeltaGeometry = PAPER_GEOMETRY
    controller_args: str = "{}"
    """A plug-in controller's keyword arguments, as a JSON object (text, so the config stays hashable)."""
    robot_dir: str | None = None
    """The robot folder (`deltasim.robot`) the run is on; None for the authors' delta. `geometry`
    must be its geometry: build both with `RunConfig.on_robot`."""

    def __post_init__(self) -> None:
        disturbance = self.scenario.disturbance
        end_s = self.trajectory.duration_s
        if disturbance is not None and disturbance.start_s >= end_s:
            # A run named `_disturbance` that never felt one would be a lie in the results.
            raise ConfigError(f"scenario {self.scenario.condition}: the disturbance starts at {disturbance.start_s:g} s but trajectory "
                              f"{self.trajectory.name!r} ends at {end_s:.3g} s, so the run would have none; set --disturbance-start "
                              f"(disturbance.start_s) below {end_s:.3g} s, or leave the disturbance out")

    @classmethod
    def on_robot(cls, robot: RobotFolder | str | Path | None, **fields: Any) -> RunConfig:
        """A run on a robot folder (None: the authors' delta), its geometry taken from the folder."""
        folder = robot if isinstance(robot, RobotFolder) else robot_folder(robot)
        shipped = robot is None or is_authors_robot(folder)
        return cls(geometry=folder.geometry, robot_dir=None if shipped else str(folder.path), **fields)

    @property
    def robot(self) -> RobotFolder:
        """The robot folder of the run (checked against its recorded hash)."""
        return robot_folder(self.robot_dir)

    @property
    def controller_spec(self) -> ControllerSpec:
        return ControllerSpec(self.controller)

    # -- its name
    @property
    def run_name(self) -> str:
        """The log and metrics file stem: `run_stem` of every setting in the name
        (``T1_fopid``, ``T1_fopid_payload``, ``T1_fopid_noise_seed3``, ``T1_fopid_gains-tuned``)."""
        builtin = self.controller_spec.is_builtin  # gains and CTC parameters are the built-ins' only
        # On another robot its own physical model is the default, as the authors' θ is on theirs.
        default_parameters = ParametersPreset.ROBOT.value if self.robot_dir else ParametersPreset.AUTHORS.value
        parameters = self.parameters_source if builtin and self.parameters_source != default_parameters else ParametersPreset.AUTHORS.value
        return run_stem(self.trajectory.name, self.controller_spec.label, self.scenario.condition,
                        self.gains_source if builtin else GainsPreset.PAPER.value, parameters,
                        seed=self.seed if self.scenario.draws_random_numbers else None,
                        robot=self.robot.name if self.robot_dir else None,
                        controller_args=None if builtin else self.controller_args)

    # -- its controller, resolved
    def ctc_parameters(self, plant: DeltaPlant | None = None) -> ParameterSet:
        """The computed-torque model's parameters, before any model mismatch (`plant`: the run's
        plant, built if None and the ``robot`` preset needs it).

        ``robot``: the plant's own physical parameters; ``authors``: the authors' θ, which belongs to
        the authors' robot only (a ConfigError on any other); else an identified parameter file.
        """
        if self.parameters_source == ParametersPreset.ROBOT:
            from deltasim.plant import plant_for

            return (plant or plant_for(self.scenario, self.geometry, self.robot_dir)).physical_parameters()
        if self.parameters_source == ParametersPreset.AUTHORS and not is_authors_robot(self.robot):
            raise ConfigError(f"the authors' θ was identified on the authors' delta, not on robot {self.robot.name!r} "
                              f"({self.robot.path}); use --model robot (its own physical model) or an identified parameter file")
        return load_parameters(self.parameters_source)

    def builtin_gains_and_parameters(self, plant: DeltaPlant | None = None) -> tuple[Gains, ParameterSet]:
        """A built-in controller's gains and CTC parameters (with the scenario's model mismatch)."""
        gains = load_gains(self.controller, self.gains_source)
        parameters = self.ctc_parameters(plant)
        if (mismatch := self.scenario.mismatch) is not None:
            parameters = parameters.scaled(mismatch.inertia_scale, mismatch.gravity_scale)
        return gains, parameters

    def builtin_identity(self, gains: Gains, parameters: ParameterSet) -> dict:
        """What identifies a built-in controller: its gains (and where from), the FOPID's
        derivative input, the CTC parameters."""
        return {"gains_source": self.gains_source, "gains": dataclasses.asdict(gains),
                "fopid_derivative": self.fopid_derivative, "parameters": parameters.to_dict()}

    def controller_identity(self, plant: DeltaPlant | None = None) -> dict:
        """What the metadata records to identify the controller, without building it.

        Loads the gains and CTC parameters of a built-in (the ``robot`` preset's from `plant`,
        built if None), or the plug-in's module (its spec, arguments and source hash), so a bad
        source is reported here, before a run starts.
        """
        if self.controller_spec.is_builtin:
            return self.builtin_identity(*self.builtin_gains_and_parameters(plant))
        loaded = load_controller(self.controller_spec, self.dt_s, parse_controller_args(self.controller_args))
        return {"controller_spec": loaded.metadata}

    # -- what its files record
    def metadata(self, controller: dict) -> dict:
        """The log's /metadata: robot, trajectory, controller, gains, parameters, scenario, seed, geometry, versions.

        `controller` is what identifies the controller (`controller_identity`, or what
        `deltasim.simulate.build_controller` says of the controller it built).
        """
        import mujoco
        import numpy as np

        versions = {"deltasim": __version__, "mujoco": mujoco.__version__, "numpy": np.__version__, "python": _platform.python_version()}
        return {"run": self.run_name, **self._record(controller), "versions": versions}

    def _record(self, controller: dict) -> dict:
        """What the metadata says of the run besides its name and the library versions."""
        robot = self.robot
        return {
            "robot": {"name": robot.name, "hash": robot.hash, "path": self.robot_dir},
            "trajectory": self.trajectory.to_dict(),
            "controller": self.controller_spec.label,
            **controller,
            "scenario": self.scenario.to_dict(),
            "seed": self.seed,
            "control_period_s": self.dt_s,
            "geometry": self.geometry.to_dict(),
        }

    def settings(self, plant: DeltaPlant | None = None) -> dict:
        """The settings of the run: what `settings_from_metadata` gives of the metadata its log gets.

        Loads the gains and CTC parameters (or a plug-in's module), so a bad source is reported
        here, before a run starts; `plant` (the run's `DeltaPlant`) spares building one for the
        ``robot`` parameter preset.
        """
        return _reduced(self._record(self.controller_identity(plant)), self.scenario)

    def metrics_identity(self, settings: Mapping[str, Any]) -> dict:
        """What a metrics file records of the run besides its results: its name, trajectory,
        controller, condition, seed and `settings`."""
        return {"run": self.run_name, "trajectory": self.trajectory.name, "controller": self.controller_spec.label,
                "condition": self.scenario.condition, "seed": self.seed, "settings": dict(settings)}


# -- settings ------------------------------------------------------------------------------------
def _plain(value: Any) -> Any:
    """The JSON form of a value (tuples -> lists, numpy -> Python), as a file would give it back."""
    def default(obj: Any) -> Any:
        tolist = getattr(obj, "tolist", None)
        if callable(tolist):
            return tolist()
        raise TypeError(f"{type(obj).__name__} is not JSON serialisable")

    return json.loads(json.dumps(value, default=default))


def _reduced(record: Mapping[str, Any], scenario: Scenario | None) -> dict:
    """A run's metadata record reduced to what decides its result (`settings_from_metadata`);
    `scenario` is the record's scenario parsed (None: one this deltasim cannot read, kept as recorded)."""
    settings = {k: v for k, v in record.items() if k not in ("run", "versions")}
    if scenario is not None:
        settings["scenario"] = scenario.to_dict()
        if not scenario.draws_random_numbers:
            settings["seed"] = None
    if settings.get("controller") != Controller.FOPID:
        settings.pop("fopid_derivative", None)
    return _plain(settings)


def settings_from_metadata(metadata: Mapping[str, Any]) -> dict:
    """The settings of a run from its log's metadata (`RunConfig.metadata`): what decides its result.

    Drops the run name and the versions; the scenario as `Scenario.to_dict` writes it (its name,
    velocity source and the effects it applies, none other; a log from before effects is read
    into that form); the seed only when the scenario draws random numbers (else None); the
    FOPID's derivative input only for the FOPID.
    """
    recorded = metadata.get("scenario")
    scenario = None
    if isinstance(recorded, Mapping):
        try:
            scenario = Scenario.from_dict(dict(recorded))
        except DeltaSimError:
            pass  # a scenario this deltasim cannot read: compared as recorded
    return _reduced(metadata, scenario)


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


def setting_differences(recorded: Mapping[str, Any], settings: Mapping[str, Any]) -> list[str]:
    """How the settings of a recorded run differ from `settings`, one ``key: old there, new now``
    per difference (empty: the same run). Where the gains and parameters were read from is not
    compared, only what they hold."""
    return _differences(_comparable(recorded), _comparable(_plain(dict(settings))))
