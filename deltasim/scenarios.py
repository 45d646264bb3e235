"""Test conditions as compositions of effects: the paper's four presets, ``+`` joins, JSON files.

A `Scenario` is data (a frozen dataclass): a name and at most one effect of each kind
(`deltasim.effects`), plus how the controller's velocity signal is obtained. The paper's four
conditions (Section 5) are named presets —

* ``nominal``: no effect;
* ``disturbance``: `TorqueDisturbance` (eq. 47, absolute time, from 7 s for 1 s);
* ``payload``: `Payload` (10 kg);
* ``noise``: `SensorNoise` (uniform ±0.5° on the measured angles at every step);

— and give exactly the numbers they gave before effects existed. Presets join with ``+``
(``payload+noise``, the same syntax in ``deltasim run`` and ``deltasim batch``), and a scenario
file (``--scenario FILE.json``) names a scenario, optionally starts from presets and sets any
effect's parameters::

    {"name": "worn_drive", "presets": ["noise"],
     "noise": {"position_deg": 0.2, "distribution": "gaussian"},
     "quantisation": {"counts_per_rev": 16384}, "delay": {"steps": 1},
     "velocity_source": "difference"}

``velocity_source`` says how the controller's velocity signal is obtained: from the joint
velocity sensor (``"sensor"``, a channel the position noise does not touch) or by backward
difference of the measured angles (``"difference"``: no velocity sensor).

References
----------
Angel & Viola (2018), Section 5: 5.1 (eq. 47), 5.2 (10 kg payload), 5.3 (±0.5° noise).
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deltasim.config import read_capped
from deltasim.effects import (
    EFFECTS,
    ActuatorLimits,
    Delay,
    DisturbanceForm,
    JointFriction,
    ModelMismatch,
    Payload,
    Quantisation,
    SensorNoise,
    TorqueDisturbance,
)
from deltasim.errors import ConfigError
from deltasim.names import Condition, VelocitySource

if TYPE_CHECKING:
    import numpy as np

__all__ = ["MAX_SCENARIO_FILE_BYTES", "PRESETS", "Scenario", "load_scenario", "resolve_scenario"]

JOIN = "+"
"""Joins preset names: ``payload+noise``."""
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_+\-]{0,63}")
"""A scenario name: letters, digits, ``_``, ``-``, ``+``; at most 64 characters; no leading dot or
separator (it becomes part of file names)."""
MAX_SCENARIO_FILE_BYTES = 1_000_000
"""A scenario file is a few hundred bytes; anything above 1 MB is not one."""


@dataclass(frozen=True)
class Scenario:
    """A test condition: its name and the effects applied together (None: not applied).

    The fields are the effect kinds of `deltasim.effects` (``payload``, ``disturbance``,
    ``friction``, ``noise``, ``quantisation``, ``delay``, ``limits``, ``mismatch``).
    """

    condition: str = Condition.NOMINAL.value
    """The scenario's name (a preset, presets joined by ``+``, or the name in its file)."""
    payload: Payload | None = None
    disturbance: TorqueDisturbance | None = None
    friction: JointFriction | None = None
    noise: SensorNoise | None = None
    quantisation: Quantisation | None = None
    delay: Delay | None = None
    limits: ActuatorLimits | None = None
    mismatch: ModelMismatch | None = None
    velocity_source: str = VelocitySource.SENSOR.value

    def __post_init__(self) -> None:
        if not isinstance(self.condition, str) or not NAME_PATTERN.fullmatch(self.condition):
            raise ConfigError(f"scenario name {self.condition!r} is not a name: use letters, digits, '_', '-', '+' "
                              "(at most 64, starting with a letter or digit)")
        if not VelocitySource.has(self.velocity_source):
            raise ConfigError(f"unknown velocity source {self.velocity_source!r}; valid: {VelocitySource.listing()}")
        # Stored as plain strings: what the scenario writes (logs, manifests) is the bare name.
        object.__setattr__(self, "condition", str(self.condition))
        object.__setattr__(self, "velocity_source", str(self.velocity_source))
        for kind, cls in EFFECTS.items():
            value = getattr(self, kind)
            if value is not None and not isinstance(value, cls):
                raise ConfigError(f"scenario {self.condition}: {kind} must be a {cls.__name__}, got {type(value).__name__}")

    # -- composition ---------------------------------------------------------------------------
    def effects(self) -> dict[str, Any]:
        """The effects applied, by kind, in `deltasim.effects.EFFECTS` order."""
        return {kind: getattr(self, kind) for kind in EFFECTS if getattr(self, kind) is not None}

    def combined(self, other: Scenario) -> Scenario:
        """Both scenarios' effects applied together (named ``self+other``); one effect twice is an error.

        The velocity comes from the angles' difference if either scenario says so (no sensor)."""
        both = sorted(set(self.effects()) & set(other.effects()))
        if both:
            raise ConfigError(f"scenarios {self.condition} and {other.condition} both set {', '.join(both)}; "
                              "a scenario holds one effect of each kind")
        names = [n for n in (self.condition, other.condition) if n != Condition.NOMINAL] or [Condition.NOMINAL.value]
        # Without a velocity sensor in either, there is none in both.
        velocity = VelocitySource.DIFFERENCE.value if VelocitySource.DIFFERENCE in (self.velocity_source, other.velocity_source) \
            else VelocitySource.SENSOR.value
        return dataclasses.replace(self, condition=JOIN.join(names), velocity_source=velocity, **other.effects())

    def with_parameters(self, **values: dict[str, Any]) -> Scenario:
        """This scenario with some parameters of the effects it has replaced: ``with_parameters(
        payload={"mass_kg": 5})``. Parameters of effects it does not have are ignored, but checked
        all the same (a value outside its range is refused either way)."""
        changes: dict[str, Any] = {}
        for kind, params in values.items():
            if kind not in EFFECTS:
                raise ConfigError(f"unknown effect {kind!r}; valid: {', '.join(EFFECTS)}")
            effect = getattr(self, kind)
            if params:
                changed = EFFECTS[kind].from_dict({**(effect or EFFECTS[kind]()).to_dict(), **params})
                if effect is not None:
                    changes[kind] = changed
        return dataclasses.replace(self, **changes)

    # -- what the run needs ----------------------------------------------------------------------
    @property
    def draws_random_numbers(self) -> bool:
        """True when the run's seed changes the result (sensor noise)."""
        return self.noise is not None and (self.noise.position_deg > 0 or self.noise.velocity_deg_s > 0)

    @property
    def plant_payload_kg(self) -> float:
        """Mass fixed to the platform in the MuJoCo model (the controller never knows it)."""
        return self.payload.mass_kg if self.payload is not None else 0.0

    def disturbance_nm(self, t_s: np.ndarray) -> np.ndarray:
        """Torque added to each joint (N·m, the motor torque's sign), (N, 3); zeros without a disturbance."""
        import numpy as np

        if self.disturbance is None:
            return np.zeros((np.asarray(t_s).size, 3))
        return self.disturbance.torque_nm(t_s)

    def sensor_noise(self, n_steps: int, dt_s: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """(position noise (rad), velocity noise (rad/s)) on the measurement, each (n_steps, 3)."""
        import numpy as np

        if self.noise is None:
            return np.zeros((n_steps, 3)), np.zeros((n_steps, 3))
        return self.noise.draws_rad(n_steps, dt_s, seed)

    def describe(self) -> str:
        """One line: every effect with its parameters in the paper's units."""
        parts = []
        if (d := self.disturbance) is not None:
            if d.form == DisturbanceForm.EQ47:
                shape = f"{d.amplitude_nm:.3g}·e^(−{d.decay_1_s}t)·sin({d.frequency_rad_s}t)"
            elif d.form == DisturbanceForm.STEP:
                shape = f"a step of {d.amplitude_nm:g}"
            else:
                shape = f"{d.amplitude_nm:g}·sin({d.frequency_rad_s}(t − {d.start_s}))"
            parts.append(f"disturbance {shape} N·m from t = {d.start_s} s for {d.duration_s} s")
        if (p := self.payload) is not None:
            offset = "" if not any(p.com_offset_mm) else f" (centre of mass offset {p.com_offset_mm} mm)"
            parts.append(f"payload {p.mass_kg} kg{offset}")
        if (f := self.friction) is not None:
            parts.append(f"shoulder friction {f.viscous_nms} N·m·s/rad viscous, {f.coulomb_nm} N·m Coulomb")
        if (nz := self.noise) is not None:
            sign = "±" if nz.distribution == "uniform" else "σ "
            velocity = f" and {sign}{nz.velocity_deg_s}°/s" if nz.velocity_deg_s else ""
            parts.append(f"noise {sign}{nz.position_deg}°{velocity} ({nz.distribution}) drawn at {nz.rate_hz:g} Hz")
        if (q := self.quantisation) is not None:
            parts.append(f"encoders of {q.counts_per_rev} counts per turn")
        if (dl := self.delay) is not None:
            parts.append(f"a delay of {dl.steps} control step(s)")
        if (lim := self.limits) is not None:
            parts.append(f"drive limits |τ| ≤ {lim.torque_max_nm:g} N·m, |dτ/dt| ≤ {lim.rate_max_nm_s:g} N·m/s")
        if (mm := self.mismatch) is not None:
            parts.append(f"CTC model inertia ×{mm.inertia_scale:g}, gravity and load ×{mm.gravity_scale:g}")
        if self.velocity_source == VelocitySource.DIFFERENCE:
            parts.append("velocity from the measured angles' difference (no velocity sensor)")
        return ", ".join(parts) if parts else "no effect"

    # -- as data ---------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain JSON: name, velocity source and the effects applied (absent ones left out)."""
        out: dict[str, Any] = {"condition": self.condition, "velocity_source": self.velocity_source}
        out.update({kind: effect.to_dict() for kind, effect in self.effects().items()})
        return out

    @classmethod
    def from_dict(cls, data: Any, where: str = "scenario") -> Scenario:
        """Build from `to_dict` output or a scenario file's object (``name``, ``presets``, effects).

        Unknown keys, effects and parameters are a ConfigError naming them (with `where`).
        """
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected an object, got {type(data).__name__}")
        if "disturbance_start_s" in data:  # logs written before effects existed
            return _from_flat_dict(data)
        keys = {"condition", "name", "presets", "velocity_source", *EFFECTS}
        unknown = sorted(set(data) - keys)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; valid: {', '.join(sorted(keys))}")
        presets = data.get("presets", [])
        if not isinstance(presets, list) or not all(isinstance(p, str) for p in presets):
            raise ConfigError(f"{where}: presets must be a list of preset names ({Condition.listing()})")
        base = compose(JOIN.join(presets)) if presets else Scenario()
        effects: dict[str, Any] = {}
        for kind, cls_ in EFFECTS.items():
            if kind in data:
                try:
                    effects[kind] = cls_.from_dict({**(getattr(base, kind).to_dict() if getattr(base, kind) else {}), **data[kind]}
                                                   if isinstance(data[kind], dict) else data[kind])
                except ConfigError as exc:
                    raise ConfigError(f"{where}: {exc}") from None
        fields: dict[str, Any] = {"condition": data.get("name", data.get("condition", base.condition)),
                                  "velocity_source": data.get("velocity_source", base.velocity_source), **effects}
        try:
            return dataclasses.replace(base, **fields)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None


def _from_flat_dict(data: dict) -> Scenario:
    """A scenario recorded by deltasim before effects (one condition, every parameter flat)."""
    try:
        scenario = compose(data.get("condition", Condition.NOMINAL.value)).with_parameters(
            disturbance={"amplitude_nm": data["disturbance_amplitude_nm"], "start_s": data["disturbance_start_s"],
                         "duration_s": data["disturbance_duration_s"], "decay_1_s": data["disturbance_decay_1_s"],
                         "frequency_rad_s": data["disturbance_frequency_rad_s"]},
            payload={"mass_kg": data["payload_kg"]},
            noise={"position_deg": data["noise_amplitude_deg"], "rate_hz": data["noise_rate_hz"]},
        )
    except KeyError as exc:
        raise ConfigError(f"scenario: a recorded scenario lacks {exc}") from None
    return dataclasses.replace(scenario, velocity_source=data.get("velocity_source", VelocitySource.SENSOR.value))


PRESETS: dict[str, Scenario] = {
    Condition.NOMINAL.value: Scenario(),
    Condition.DISTURBANCE.value: Scenario(Condition.DISTURBANCE.value, disturbance=TorqueDisturbance()),
    Condition.PAYLOAD.value: Scenario(Condition.PAYLOAD.value, payload=Payload()),
    Condition.NOISE.value: Scenario(Condition.NOISE.value, noise=SensorNoise()),
}
"""The paper's four test conditions (Section 5)."""


def compose(spec: str) -> Scenario:
    """The scenario of presets joined by ``+`` (``"payload+noise"``); an unknown preset is a ConfigError."""
    if not isinstance(spec, str) or not spec:
        raise ConfigError(f"a condition is one of {Condition.listing()} or several joined with '+', got {spec!r}")
    scenario: Scenario | None = None
    for name in spec.split(JOIN):
        if name not in PRESETS:
            raise ConfigError(f"unknown condition {name!r} in {spec!r}; valid: {Condition.listing()} (joined with '+')")
        scenario = PRESETS[name] if scenario is None else scenario.combined(PRESETS[name])
    assert scenario is not None
    return scenario


def load_scenario(path: str | Path) -> Scenario:
    """A scenario file (JSON, see the module docstring); its ``name`` defaults to the file's stem."""
    path = Path(path)
    raw = read_capped(path, MAX_SCENARIO_FILE_BYTES, "scenario file", ConfigError)
    try:
        data = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except (json.JSONDecodeError, RecursionError, ValueError) as exc:
        raise ConfigError(f"{path}: not a scenario file: {str(exc).splitlines()[0]}") from None
    if isinstance(data, dict) and "name" not in data:
        data = {**data, "name": path.stem}
    return Scenario.from_dict(data, where=str(path))


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number a scenario can hold")


def resolve_scenario(condition: str | None = None, scenario_file: str | Path | None = None) -> Scenario:
    """The scenario a user named: presets joined by ``+``, a scenario file, or both combined."""
    scenario = compose(condition) if condition is not None else Scenario()  # '' is a mistake, not "nominal"
    if scenario_file is not None:
        from_file = load_scenario(scenario_file)
        scenario = from_file if not condition or condition == Condition.NOMINAL else scenario.combined(from_file)
    return scenario
