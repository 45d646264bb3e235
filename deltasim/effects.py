"""Non-idealities of a real drive, each a small frozen dataclass with its model, units and defaults.

A `deltasim.scenarios.Scenario` holds at most one effect of each kind and applies them together:

=================  ==========  =========================================================================
effect             acts on     model
=================  ==========  =========================================================================
`Payload`          plant       a solid cylinder of ``mass_kg`` welded under the platform, its centre of
                               mass offset by ``com_offset_mm`` (Σ axes) from the mount (Section 5.2)
`TorqueDisturbance` plant      a torque added to every joint's motor torque over [start, start +
                               duration): eq. (47) ``P(t) = A e^(−decay·t) sin(ω t)`` with t the
                               absolute time (Section 5.1), a step ``A``, or a sinusoid ``A sin(ω (t −
                               start))``
`JointFriction`    plant       viscous ``b α̇`` and Coulomb ``F sign(α̇)`` friction at the shoulders
                               (MuJoCo ``damping`` and ``frictionloss``), unknown to the controller
`SensorNoise`      sensors     noise added to the measured angles (and velocities): uniform on ±a or
                               Gaussian with standard deviation a, drawn ``rate_hz`` times a second and
                               held in between (Section 5.3)
`Quantisation`     sensors     the encoder: measured angle rounded to a multiple of 2π/counts
`Delay`            actuators   whole control steps between sensing and actuation: the motor applies
                               the torque commanded ``steps`` steps earlier (the first command until
                               then)
`ActuatorLimits`   actuators   the drive's rate limit |Δτ| ≤ ``rate_max_nm_s``·dt per step, then its
                               saturation |τ| ≤ ``torque_max_nm``
`ModelMismatch`    controller  scale factors on the computed-torque model's parameters: its inertia
                               (θ1, or I) and its gravity and load terms (every other parameter)
=================  ==========  =========================================================================

Sensor effects apply in the order noise, then quantisation (the encoder quantises what it
measures); actuator effects in the order delay, rate limit, saturation, then the disturbance
is added. Angles in degrees and lengths in millimetres appear only in these user-facing
parameters, as in the paper; everything downstream is SI.

numpy is imported inside the methods that compute series: the command line reads the defaults
of this module before any numpy is needed.

References
----------
Angel & Viola (2018), Section 5 (5.1 disturbance, eq. 47; 5.2 payload; 5.3 noise).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from deltasim.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "EFFECTS",
    "ActuatorLimits",
    "Delay",
    "Effect",
    "JointFriction",
    "ModelMismatch",
    "Payload",
    "Quantisation",
    "SensorNoise",
    "TorqueDisturbance",
]


def _number(effect: str, name: str, value: Any, *, minimum: float | None = None, positive: bool = False,
            allow_inf: bool = False) -> float:
    """`value` as a float, or a ConfigError naming ``effect.name`` and what is wrong with it."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{effect}.{name} must be a number, got {value!r}")
    value = float(value)
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ConfigError(f"{effect}.{name} must be a finite number, got {value!r}")
    if positive and not value > 0:
        raise ConfigError(f"{effect}.{name} must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{effect}.{name} must be >= {minimum:g}, got {value!r}")
    return value


class Effect:
    """Base of the effects: a name (its key in a scenario), validation, and dict round trip."""

    kind: ClassVar[str]
    """The effect's key in a scenario (``"payload"``, ``"noise"``, ...)."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls, data: Any) -> Effect:
        """Build from a JSON object; unknown or mistyped keys are a ConfigError naming them."""
        if not isinstance(data, dict):
            raise ConfigError(f"{cls.kind}: expected an object of parameters, got {type(data).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ConfigError(f"{cls.kind}: unknown parameter(s) {', '.join(unknown)}; valid: {', '.join(names)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)


@dataclass(frozen=True)
class Payload(Effect):
    """A mass rigidly fixed under the platform (Section 5.2: 10 kg); the controller does not know it."""

    kind: ClassVar[str] = "payload"
    mass_kg: float = 10.0
    com_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Offset of the payload's centre of mass from its nominal place on the platform axis (Σ axes, mm)."""

    def __post_init__(self) -> None:
        self._set("mass_kg", _number(self.kind, "mass_kg", self.mass_kg, minimum=0.0))
        offset = self.com_offset_mm
        if not isinstance(offset, tuple | list) or len(offset) != 3:
            raise ConfigError(f"payload.com_offset_mm must be three numbers (x, y, z in mm), got {offset!r}")
        self._set("com_offset_mm", tuple(_number(self.kind, "com_offset_mm", v) for v in offset))


class DisturbanceForm:
    """The shapes of `TorqueDisturbance` (plain strings in files and on the command line)."""

    EQ47 = "eq47"
    STEP = "step"
    SINUSOID = "sinusoid"
    ALL = (EQ47, STEP, SINUSOID)


@dataclass(frozen=True)
class TorqueDisturbance(Effect):
    """A torque added to every joint's motor torque (N·m, the motor's sign convention).

    ``eq47`` (default, Section 5.1): ``A e^(−decay·t) sin(ω t)`` with **t the absolute simulation
    time**: an envelope of 15·10⁶·e^(−14) ≈ 12.5 N·m at the 7 s onset (P(7) = 3.3 N·m since
    sin 3500 ≈ 0.26), ≈ 1.7 N·m at 8 s (reading t as time since onset would give 15 MN·m).
    ``step``: ``A``. ``sinusoid``: ``A sin(ω (t − start))``. Active for t in [start, start + duration).
    """

    kind: ClassVar[str] = "disturbance"
    form: str = DisturbanceForm.EQ47
    amplitude_nm: float = 15e6
    start_s: float = 7.0
    duration_s: float = 1.0
    decay_1_s: float = 2.0
    """eq47 only: the exponential's rate."""
    frequency_rad_s: float = 500.0
    """eq47 and sinusoid: ω."""

    def __post_init__(self) -> None:
        if self.form not in DisturbanceForm.ALL:
            raise ConfigError(f"disturbance.form must be one of {', '.join(DisturbanceForm.ALL)}, got {self.form!r}")
        self._set("amplitude_nm", _number(self.kind, "amplitude_nm", self.amplitude_nm))
        for name in ("start_s", "duration_s", "decay_1_s"):
            self._set(name, _number(self.kind, name, getattr(self, name), minimum=0.0))
        self._set("frequency_rad_s", _number(self.kind, "frequency_rad_s", self.frequency_rad_s))

    def torque_nm(self, t_s: np.ndarray) -> np.ndarray:
        """The torque added to each joint at the times `t_s` (N·m), shape (N, 3)."""
        import numpy as np

        t = np.asarray(t_s, float)
        out = np.zeros((t.size, 3))
        active = (t >= self.start_s - 1e-12) & (t < self.start_s + self.duration_s - 1e-12)
        ta = t[active]
        if self.form == DisturbanceForm.EQ47:
            p = self.amplitude_nm * np.exp(-self.decay_1_s * ta) * np.sin(self.frequency_rad_s * ta)
        elif self.form == DisturbanceForm.STEP:
            p = np.full(ta.shape, self.amplitude_nm)
        else:
            p = self.amplitude_nm * np.sin(self.frequency_rad_s * (ta - self.start_s))
        out[active] = p[:, None]
        return out


@dataclass(frozen=True)
class JointFriction(Effect):
    """Shoulder friction in the plant: viscous (N·m·s/rad) and Coulomb (N·m), MuJoCo's ``damping``
    and ``frictionloss`` of the three shoulder joints. The computed-torque model does not include it."""

    kind: ClassVar[str] = "friction"
    viscous_nms: float = 0.05
    coulomb_nm: float = 0.1

    def __post_init__(self) -> None:
        self._set("viscous_nms", _number(self.kind, "viscous_nms", self.viscous_nms, minimum=0.0))
        self._set("coulomb_nm", _number(self.kind, "coulomb_nm", self.coulomb_nm, minimum=0.0))


class NoiseDistribution:
    """The distributions of `SensorNoise`."""

    UNIFORM = "uniform"
    GAUSSIAN = "gaussian"
    ALL = (UNIFORM, GAUSSIAN)


@dataclass(frozen=True)
class SensorNoise(Effect):
    """Noise on the measured joint angles (and velocities), from the run's seeded generator.

    ``position_deg`` / ``velocity_deg_s`` are the half-width of the uniform distribution or the
    standard deviation of the Gaussian one. Draws are made every ``1/rate_hz`` s and held in
    between (Section 5.3: uniform ±0.5° at every 1 ms step). The position noise is drawn first, so
    adding velocity noise leaves the position noise of a seed unchanged.
    """

    kind: ClassVar[str] = "noise"
    position_deg: float = 0.5
    velocity_deg_s: float = 0.0
    distribution: str = NoiseDistribution.UNIFORM
    rate_hz: float = 1000.0

    def __post_init__(self) -> None:
        self._set("position_deg", _number(self.kind, "position_deg", self.position_deg, minimum=0.0))
        self._set("velocity_deg_s", _number(self.kind, "velocity_deg_s", self.velocity_deg_s, minimum=0.0))
        if self.distribution not in NoiseDistribution.ALL:
            raise ConfigError(f"noise.distribution must be one of {', '.join(NoiseDistribution.ALL)}, got {self.distribution!r}")
        self._set("rate_hz", _number(self.kind, "rate_hz", self.rate_hz, positive=True))

    def draws_rad(self, n_steps: int, dt_s: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """(position noise (rad), velocity noise (rad/s)), each (n_steps, 3), held between draws."""
        import numpy as np

        if self.rate_hz * dt_s > 1.0 + 1e-9:
            raise ConfigError(f"noise.rate_hz {self.rate_hz:g} exceeds the control rate {1.0 / dt_s:g} Hz "
                              "(the controller reads its sensors once per step)")
        rng = np.random.default_rng(seed)
        periods = 1.0 / (self.rate_hz * dt_s)  # control steps per draw
        hold = max(1, min(n_steps, int(round(periods)) if periods < n_steps else n_steps))
        size = (-(-n_steps // hold), 3)

        def draw(scale: float) -> np.ndarray:
            unit = rng.uniform(-1.0, 1.0, size=size) if self.distribution == NoiseDistribution.UNIFORM else rng.standard_normal(size)
            unit *= scale
            return unit if hold == 1 else np.repeat(unit, hold, axis=0)[:n_steps]

        position = draw(math.radians(self.position_deg))
        velocity = draw(math.radians(self.velocity_deg_s)) if self.velocity_deg_s > 0 else np.zeros((n_steps, 3))
        return position, velocity


@dataclass(frozen=True)
class Quantisation(Effect):
    """The encoder: the measured angle is a whole number of counts, 2π/``counts_per_rev`` each."""

    kind: ClassVar[str] = "quantisation"
    counts_per_rev: int = 2**14

    def __post_init__(self) -> None:
        counts = self.counts_per_rev
        if isinstance(counts, bool) or not isinstance(counts, int | float) or counts != int(counts) or counts < 1:
            raise ConfigError(f"quantisation.counts_per_rev must be a whole number >= 1, got {counts!r}")
        self._set("counts_per_rev", int(counts))

    @property
    def step_rad(self) -> float:
        """One count (rad)."""
        return 2.0 * math.pi / self.counts_per_rev


@dataclass(frozen=True)
class Delay(Effect):
    """Whole control steps between sensing and actuation: the motor applies, at step k, the torque
    commanded at step k − ``steps`` (the first command before that)."""

    kind: ClassVar[str] = "delay"
    steps: int = 1

    def __post_init__(self) -> None:
        steps = self.steps
        if isinstance(steps, bool) or not isinstance(steps, int | float) or steps != int(steps) or steps < 0:
            raise ConfigError(f"delay.steps must be a whole number >= 0, got {steps!r}")
        self._set("steps", int(steps))


@dataclass(frozen=True)
class ActuatorLimits(Effect):
    """The drive's limits: torque rate |Δτ|/dt ≤ ``rate_max_nm_s`` (N·m/s), then |τ| ≤ ``torque_max_nm``."""

    kind: ClassVar[str] = "limits"
    torque_max_nm: float = math.inf
    rate_max_nm_s: float = math.inf

    def __post_init__(self) -> None:
        self._set("torque_max_nm", _number(self.kind, "torque_max_nm", self.torque_max_nm, positive=True, allow_inf=True))
        self._set("rate_max_nm_s", _number(self.kind, "rate_max_nm_s", self.rate_max_nm_s, positive=True, allow_inf=True))

    def to_dict(self) -> dict:
        # JSON has no Infinity: an absent limit is written as null.
        return {k: (None if math.isinf(v) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Any) -> Effect:
        if isinstance(data, dict):
            data = {k: (math.inf if v is None else v) for k, v in data.items()}
        return super().from_dict(data)


@dataclass(frozen=True)
class ModelMismatch(Effect):
    """Scale factors on the parameters the computed-torque model uses (built-in controllers): the
    inertia (θ1 of eq. 20, I of the physical model) and the gravity and load terms (the others)."""

    kind: ClassVar[str] = "mismatch"
    inertia_scale: float = 1.0
    gravity_scale: float = 1.0

    def __post_init__(self) -> None:
        self._set("inertia_scale", _number(self.kind, "inertia_scale", self.inertia_scale, minimum=0.0))
        self._set("gravity_scale", _number(self.kind, "gravity_scale", self.gravity_scale, minimum=0.0))


EFFECTS: dict[str, type[Effect]] = {
    cls.kind: cls
    for cls in (Payload, TorqueDisturbance, JointFriction, SensorNoise, Quantisation, Delay, ActuatorLimits, ModelMismatch)
}
"""Every effect by its key, in the order a scenario lists them."""
