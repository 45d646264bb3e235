"""What a campaign varies: distributions of effect parameters, and the seeded draw of every sample.

A distribution is written in a spec as a one-key table naming it, its parameters in a list::

    payload.mass_kg       = { uniform = [0, 10] }             # low, high
    friction.viscous_nms  = { log_uniform = [0.001, 0.1] }    # low, high (both > 0)
    mismatch.inertia_scale = { normal = [1.0, 0.1] }          # mean, standard deviation
    mismatch.gravity_scale = { truncated_normal = [1.0, 0.1, 0.8, 1.2] }  # mean, sd, low, high
    delay.steps           = { choice = [0, 1, 2] }            # values (numbers or strings) ...
    noise.distribution    = { choice = ["uniform", "gaussian"], weights = [3, 1] }  # ... optionally weighted

Sample i of a campaign with seed s owns ``numpy.random.SeedSequence(s).spawn(n)[i]`` (spawn key
``(i,)``, the same whatever ``n`` is). Each varied parameter of the sample is one draw by inverse
CDF from a uniform number of its own stream, the sample's sequence extended by the CRC-32 of the
parameter's key; the run's seed (the sensor-noise generator of `deltasim.simulate`) comes from a
stream keyed the same way by ``"seed"``. So a sample's values depend only on (seed, i, key): not on
the number of samples, on the other parameters of the spec, on the order or place in which runs
execute, nor on the number of workers. Every controller and trajectory of a campaign runs the
same samples (common random numbers: the comparison between controllers is paired).
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from deltasim.effects import EFFECTS
from deltasim.errors import ConfigError
from deltasim.scenarios import Scenario

__all__ = ["DISTRIBUTIONS", "Distribution", "Parameter", "Sample", "SamplePlan", "draw_samples", "parse_distribution", "sample_scenario",
           "sample_seed_sequence", "stream_generator", "stream_run_seed", "stream_uniform"]

DISTRIBUTIONS: dict[str, str] = {
    "uniform": "[low, high]",
    "normal": "[mean, sd]",
    "truncated_normal": "[mean, sd, low, high]",
    "log_uniform": "[low, high] (both > 0)",
    "choice": "[value, ...] (optionally weights = [w, ...])",
}
"""The distributions a spec may name, with the parameters each takes."""

SEED_STREAM = "seed"
"""The stream key of a sample's run seed (no effect parameter is called that: keys hold a dot)."""


@dataclass(frozen=True)
class Distribution:
    """One parameter's distribution: its kind (`DISTRIBUTIONS`) and parameters, checked."""

    kind: str
    params: tuple
    weights: tuple[float, ...] | None = None

    def draw(self, u: float) -> Any:
        """The value at cumulative probability `u` in (0, 1) (inverse CDF: one uniform, one value)."""
        p = self.params
        if self.kind == "uniform":
            return p[0] + (p[1] - p[0]) * u
        if self.kind == "log_uniform":
            return math.exp(math.log(p[0]) + (math.log(p[1]) - math.log(p[0])) * u)
        if self.kind == "normal":
            from scipy.special import ndtri

            return p[0] + p[1] * float(ndtri(u))
        if self.kind == "truncated_normal":
            from scipy.special import ndtr, ndtri

            mean, sd, low, high = p
            a, b = (low - mean) / sd, (high - mean) / sd
            if a + b > 0:  # work in the lower tail, where ndtr keeps its precision: x -> -x
                a, b, sign, u = -b, -a, -1.0, 1.0 - u
            else:
                sign = 1.0
            lo, hi = float(ndtr(a)), float(ndtr(b))
            z = min(max(float(ndtri(lo + u * (hi - lo))), a), b)
            return mean + sign * sd * z
        # choice: the first value whose cumulative weight exceeds u
        cumulative = np.cumsum(self.weights if self.weights is not None else np.ones(len(p)))
        return p[int(np.searchsorted(cumulative / cumulative[-1], u, side="right"))]

    @property
    def bounds(self) -> tuple[Any, ...]:
        """The extreme values it can take (every value for a choice; none for a normal)."""
        if self.kind in ("uniform", "log_uniform"):
            return self.params
        if self.kind == "truncated_normal":
            return self.params[2:]
        if self.kind == "choice":
            return self.params
        return ()

    @property
    def value_type(self) -> str:
        """``float``, ``int``, ``bool`` or ``str``: the type of the values it draws (a table column's)."""
        if self.kind != "choice":
            return "float"
        kinds = {type(v) for v in self.params}
        if kinds == {bool}:
            return "bool"
        if kinds == {str}:
            return "str"
        return "int" if kinds == {int} else "float"

    def to_spec(self) -> dict:
        """As written in a spec (``{"uniform": [0, 10]}``)."""
        out: dict[str, Any] = {self.kind: list(self.params)}
        if self.weights is not None:
            out["weights"] = list(self.weights)
        return out

    def describe(self) -> str:
        """One line for the report: ``uniform [0, 10]``, ``choice {0, 1, 2}``..."""
        if self.kind == "choice":
            values = ", ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in self.params)
            weights = f" weighted {list(self.weights)}" if self.weights is not None else ""
            return f"choice {{{values}}}{weights}"
        names = DISTRIBUTIONS[self.kind].split(" (")[0].strip("[]").split(", ")
        return f"{self.kind.replace('_', '-')} " + ", ".join(f"{n} {v:g}" for n, v in zip(names, self.params))


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def parse_distribution(where: str, data: dict) -> Distribution:
    """A spec's distribution table (``{"uniform": [0, 10]}``), or a ConfigError naming `where` (the key)."""
    names = [k for k in data if k in DISTRIBUTIONS]
    unknown = sorted(set(data) - set(DISTRIBUTIONS) - {"weights"})
    if unknown:
        raise ConfigError(f"{where}: unknown distribution {', '.join(map(repr, unknown))}; valid: {', '.join(DISTRIBUTIONS)}")
    if len(names) != 1:
        got = "none" if not names else ", ".join(names)
        raise ConfigError(f"{where}: a distribution names exactly one of {', '.join(DISTRIBUTIONS)}, got {got}")
    kind = names[0]
    params = data[kind]
    shape = f"{kind} = {DISTRIBUTIONS[kind]}"
    if "weights" in data and kind != "choice":
        raise ConfigError(f"{where}: weights belong to a choice, not to {kind}")
    if not isinstance(params, list):
        raise ConfigError(f"{where}: expected {shape}, got {params!r}")
    if kind == "choice":
        if not params:
            raise ConfigError(f"{where}: choice needs at least one value")
        numbers = all(_is_number(v) for v in params)
        if not (numbers or all(isinstance(v, str) for v in params) or all(isinstance(v, bool) for v in params)):
            raise ConfigError(f"{where}: choice values must be all numbers, all strings or all booleans, got {params!r}")
        weights = data.get("weights")
        if weights is not None:
            if (not isinstance(weights, list) or len(weights) != len(params) or not all(_is_number(w) and w >= 0 for w in weights)
                    or not sum(weights) > 0):
                raise ConfigError(f"{where}: weights must be {len(params)} numbers >= 0, not all zero, got {weights!r}")
            weights = tuple(float(w) for w in weights)
        if numbers and not all(isinstance(v, int) for v in params):
            params = [float(v) for v in params]  # one column type: mixed ints and floats are floats
        return Distribution(kind, tuple(params), weights)
    expected = {"uniform": 2, "log_uniform": 2, "normal": 2, "truncated_normal": 4}[kind]
    if len(params) != expected or not all(_is_number(v) for v in params):
        raise ConfigError(f"{where}: expected {shape} (finite numbers), got {params!r}")
    p = tuple(float(v) for v in params)
    if kind in ("uniform", "log_uniform") and not p[0] < p[1]:
        raise ConfigError(f"{where}: {kind} needs low < high, got {list(params)} (a fixed value is written as a plain number)")
    if kind == "log_uniform" and not p[0] > 0:
        raise ConfigError(f"{where}: log_uniform needs low > 0, got {list(params)}")
    if kind in ("normal", "truncated_normal") and not p[1] > 0:
        raise ConfigError(f"{where}: {kind} needs sd > 0, got {list(params)}")
    if kind == "truncated_normal" and not p[2] < p[3]:
        raise ConfigError(f"{where}: truncated_normal needs low < high, got {list(params)}")
    return Distribution(kind, p)


@dataclass(frozen=True)
class Sample:
    """One sample of a campaign: its index, its run seed, the drawn values and its scenario."""

    index: int
    seed: int
    """The runs' seed (sensor noise), in [0, 2**63)."""
    values: dict[str, Any]
    """Drawn value of every varied parameter, by key (``"payload.mass_kg"``)."""
    scenario: Scenario


def sample_seed_sequence(seed: int, index: int) -> np.random.SeedSequence:
    """Sample `index`'s sequence: ``SeedSequence(seed).spawn(n)[index]`` for any n > index."""
    return np.random.SeedSequence(seed, spawn_key=(index,))


def _stream_uniform(sequence: np.random.SeedSequence, key: str) -> float:
    """A uniform number in (0, 1) from the stream of `key` within a sample: 53 random bits, the
    midpoint of their cell (never 0 or 1, so every inverse CDF is finite)."""
    child = np.random.SeedSequence(sequence.entropy, spawn_key=(*sequence.spawn_key, zlib.crc32(key.encode())))
    return (float(child.generate_state(1, np.uint64)[0] >> np.uint64(11)) + 0.5) / 2.0**53


def _run_seed(sequence: np.random.SeedSequence) -> int:
    child = np.random.SeedSequence(sequence.entropy, spawn_key=(*sequence.spawn_key, zlib.crc32(SEED_STREAM.encode())))
    return int(child.generate_state(1, np.uint64)[0] >> np.uint64(1))


def stream_uniform(sequence: np.random.SeedSequence, key: str) -> float:
    """The uniform number in (0, 1) of stream `key` of a sample's (or an episode's) sequence: the
    number a campaign sample draws that parameter from."""
    return _stream_uniform(sequence, key)


def stream_generator(sequence: np.random.SeedSequence, key: str) -> np.random.Generator:
    """A generator of the stream `key` of a sequence (for draws that take many numbers)."""
    return np.random.default_rng(np.random.SeedSequence(sequence.entropy, spawn_key=(*sequence.spawn_key, zlib.crc32(key.encode()))))


def stream_run_seed(sequence: np.random.SeedSequence) -> int:
    """The run seed (sensor noise) of a sequence, as a campaign sample's `Sample.seed`."""
    return _run_seed(sequence)


def sample_scenario(base: Scenario, values: dict[str, Any], name: str | None = None) -> Scenario:
    """`base` with `values` (``{"payload.mass_kg": 4.2, ...}``) set; an effect the base lacks is added
    with its defaults for the parameters not given. Named `name` when given."""
    by_effect: dict[str, dict[str, Any]] = {}
    for key, value in values.items():
        effect, _, parameter = key.partition(".")
        by_effect.setdefault(effect, {})[parameter] = list(value) if isinstance(value, tuple) else value
    changes: dict[str, Any] = {}
    for effect, params in by_effect.items():
        present = getattr(base, effect)
        changes[effect] = EFFECTS[effect].from_dict({**(present.to_dict() if present is not None else {}), **params})
    if name is not None:
        changes["condition"] = name
    return dataclasses.replace(base, **changes)


@dataclass(frozen=True)
class Parameter:
    """An effect parameter a spec sets: fixed (`value`) or drawn per sample (`distribution`)."""

    key: str
    """``effect.parameter``, e.g. ``payload.mass_kg`` (also its table column)."""
    distribution: Distribution | None = None
    value: Any = None

    @property
    def effect(self) -> str:
        return self.key.partition(".")[0]

    @property
    def name(self) -> str:
        return self.key.partition(".")[2]


class SamplePlan(Protocol):
    """What `draw_samples` reads of a campaign (`deltasim.campaign.spec.CampaignSpec`)."""

    @property
    def name(self) -> str: ...
    @property
    def samples(self) -> int: ...
    @property
    def seed(self) -> int: ...
    @property
    def scenario(self) -> Scenario: ...
    @property
    def varied(self) -> tuple[Parameter, ...]: ...
    @property
    def where(self) -> str: ...
    @property
    def fixed_values(self) -> dict[str, Any]: ...


def draw_samples(spec: SamplePlan, indexes: Sequence[int] | None = None) -> list[Sample]:
    """The samples of `spec` (all, or those of `indexes`): seeds, values, scenarios.

    Raises
    ------
    ConfigError
        If a drawn value is not one its effect accepts (e.g. a normal's tail below a parameter's
        minimum): the message names the parameter, the sample and the value.
    """
    out = []
    for i in range(spec.samples) if indexes is None else indexes:
        sequence = sample_seed_sequence(spec.seed, i)
        values = {}
        for p in spec.varied:
            assert p.distribution is not None  # a varied parameter has one
            values[p.key] = p.distribution.draw(_stream_uniform(sequence, p.key))
        for p in spec.varied:  # each drawn value alone on the base, so an error names its parameter
            try:
                sample_scenario(spec.scenario, {**spec.fixed_values, p.key: values[p.key]})
            except ConfigError as exc:
                raise ConfigError(f"{spec.where}: parameters.{p.key}: sample {i} drew {values[p.key]!r}, which {p.effect} refuses: {exc}") from None
        scenario = sample_scenario(spec.scenario, {**spec.fixed_values, **values}, name=spec.name)
        out.append(Sample(i, _run_seed(sequence), values, scenario))
    return out
