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
            allow_inf: bool = False, maximum: float | None = None, unit: str = "", why: str = "") -> float:
    """`value` as a float, or a ConfigError naming ``effect.name``, what is wrong with it, its unit
    and its range (`maximum`: the largest physically meaningful magnitude; `why` says why)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{effect}.{name} must be a number, got {value!r}")
    try:
        value = float(value)
    except OverflowError:  # an integer beyond any float
        raise ConfigError(f"{effect}.{name} = {str(value)[:20]}... is not a number deltasim can use") from None
    u = f" {unit}" if unit else ""
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise ConfigError(f"{effect}.{name} must be a finite number, got {value!r}")
    if positive and not value > 0:
        raise ConfigError(f"{effect}.{name} must be > 0{u}, got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{effect}.{name} must be >= {minimum:g}{u}, got {value!r}")
    if maximum is not None and abs(value) > maximum and not (allow_inf and math.isinf(value)):
        low = f"{minimum:g}" if minimum is not None else ("0" if positive else f"-{maximum:g}")
        raise ConfigError(f"{effect}.{name} = {value:g}{u} is outside [{low}, {maximum:g}]{u}" + (f": {why}" if why else ""))
    return value


MAX_PAYLOAD_KG = 1000.0
"""Largest payload: ten times the heaviest a delta robot carries (its links are at most 1000 kg too)."""
MAX_DISTURBANCE_NM = 1e9
"""Largest disturbance amplitude: MuJoCo refuses (zeroes) any control above 1e10, and anything near
it only shows that the loop cannot hold the robot (eq. 47's own A is 1.5e7 with an e^(-2t) envelope)."""
MAX_EFFECT_TIME_S = 3600.0
"""Disturbance onsets and durations: at most the longest run deltasim simulates."""
MAX_NOISE_DEG = 90.0
"""Position noise beyond ±90° is not a measurement of a shoulder (its stops span 145°)."""
MAX_NOISE_DEG_S = 10000.0
"""Velocity noise: 10000 °/s is thirty times the fastest shoulder of the paper's trajectories."""
MIN_NOISE_RATE_HZ = 0.01
"""At least one noise draw per 100 s; slower is a constant offset, better stated as such."""
MAX_COUNTS_PER_REV = 2**32
"""The finest encoder: 32 bits a turn (the best absolute encoders have 26-29)."""
MAX_DELAY_STEPS = 1_000_000
MAX_FRICTION = 1000.0
"""Shoulder friction in N·m·s/rad or N·m: beyond it the arm cannot move under any drive here."""
MAX_SCALE = 100.0
"""Model-mismatch factors: a model a hundred times off is not a model of this robot."""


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
        self._set("mass_kg", _number(self.kind, "mass_kg", self.mass_kg, minimum=0.0, maximum=MAX_PAYLOAD_KG, unit="kg",
                                     why="ten times the heaviest payload a delta robot carries"))
        offset = self.com_offset_mm
        if not isinstance(offset, tuple | list) or len(offset) != 3:
            raise ConfigError(f"payload.com_offset_mm must be three numbers (x, y, z in mm), got {offset!r}")
        self._set("com_offset_mm", tuple(_number(self.kind, "com_offset_mm", v, maximum=1000.0, unit="mm",
                                                 why="a payload's centre of mass within a metre of its mount") for v in offset))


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
        self._set("amplitude_nm", _number(self.kind, "amplitude_nm", self.amplitude_nm, maximum=MAX_DISTURBANCE_NM, unit="N·m",
                                          why="MuJoCo zeroes controls above 1e10 N·m"))
        for name in ("start_s", "duration_s"):
            self._set(name, _number(self.kind, name, getattr(self, name), minimum=0.0, maximum=MAX_EFFECT_TIME_S, unit="s",
                                    why="the longest run deltasim simulates"))
        self._set("decay_1_s", _number(self.kind, "decay_1_s", self.decay_1_s, minimum=0.0, maximum=1e4, unit="1/s"))
        self._set("frequency_rad_s", _number(self.kind, "frequency_rad_s", self.frequency_rad_s, maximum=1e6, unit="rad/s"))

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
        self._set("viscous_nms", _number(self.kind, "viscous_nms", self.viscous_nms, minimum=0.0, maximum=MAX_FRICTION, unit="N·m·s/rad"))
        self._set("coulomb_nm", _number(self.kind, "coulomb_nm", self.coulomb_nm, minimum=0.0, maximum=MAX_FRICTION, unit="N·m"))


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
        self._set("position_deg", _number(self.kind, "position_deg", self.position_deg, minimum=0.0, maximum=MAX_NOISE_DEG, unit="deg",
                                          why="noise beyond ±90° is not a measurement of a shoulder angle"))
        self._set("velocity_deg_s", _number(self.kind, "velocity_deg_s", self.velocity_deg_s, minimum=0.0, maximum=MAX_NOISE_DEG_S,
                                            unit="deg/s"))
        if self.distribution not in NoiseDistribution.ALL:
            raise ConfigError(f"noise.distribution must be one of {', '.join(NoiseDistribution.ALL)}, got {self.distribution!r}")
        self._set("rate_hz", _number(self.kind, "rate_hz", self.rate_hz, positive=True, unit="Hz"))
        if self.rate_hz < MIN_NOISE_RATE_HZ:
            raise ConfigError(f"noise.rate_hz = {self.rate_hz:g} Hz is below {MIN_NOISE_RATE_HZ:g} Hz (one draw per "
                              f"{1 / MIN_NOISE_RATE_HZ:g} s); a slower noise is a constant offset: the rate lies in "
                              f"[{MIN_NOISE_RATE_HZ:g}, the control rate] Hz")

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
        if (isinstance(counts, bool) or not isinstance(counts, int | float) or not math.isfinite(counts)
                or counts != int(counts) or not 1 <= counts <= MAX_COUNTS_PER_REV):
            shown = repr(counts) if len(repr(counts)) <= 24 else f"{repr(counts)[:20]}..."
            raise ConfigError(f"quantisation.counts_per_rev must be a whole number of counts per turn in [1, {MAX_COUNTS_PER_REV}] "
                              f"(2^32: finer than any encoder), got {shown}")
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
        if (isinstance(steps, bool) or not isinstance(steps, int | float) or not math.isfinite(steps) or steps != int(steps)
                or not 0 <= steps <= MAX_DELAY_STEPS):
            raise ConfigError(f"delay.steps must be a whole number of control steps in [0, {MAX_DELAY_STEPS}], got {steps!r}")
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
        self._set("inertia_scale", _number(self.kind, "inertia_scale", self.inertia_scale, minimum=0.0, maximum=MAX_SCALE))
        self._set("gravity_scale", _number(self.kind, "gravity_scale", self.gravity_scale, minimum=0.0, maximum=MAX_SCALE))


EFFECTS: dict[str, type[Effect]] = {
    cls.kind: cls
    for cls in (Payload, TorqueDisturbance, JointFriction, SensorNoise, Quantisation, Delay, ActuatorLimits, ModelMismatch)
}
"""Every effect by its key, in the order a scenario lists them."""
