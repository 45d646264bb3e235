"""The links' mass properties as a model has them: a description's ``links`` section (centre of mass,
inertia tensor, point masses per link), combined into the one inertial each MuJoCo body gets.

A dimensions description may state, per link (``arm``, ``rod``, ``platform``; `docs/robots.md`):

- ``mass_kg``: the link's own (distributed) mass, ≥ 0 (0: a massless link, e.g. an ADAMS forearm);
- ``com_m`` and ``inertia_kgm2``: its centre of mass in the link frame and its inertia tensor about
  it (ixx, iyy, izz, ixy, ixz, iyz); either left out: the generated shape's, at that mass;
- ``point_masses``: ``[{"mass_kg": m, "position_m": [x, y, z]}]`` in the link frame, or
  ``{"mass_kg": m, "at": NAME}`` at a named point: the arm's ``elbow`` (the midpoint of its elbow
  balls) or ``elbow_balls`` (m at each of the two), a rod's ``elbow_end`` or ``platform_end`` (its
  ball centres), the platform's ``corners`` (m at each of its six balls) or ``centre``.

Each body's inertial is its own part plus its point masses (parallel-axis theorem). MuJoCo needs a
positive mass and a positive-definite inertia on every body that moves; two cases need more:

- **A massless rod** (own mass and point masses together below `MASSLESS_ROD_FRACTION` of the
  platform's mass) becomes a uniform rod of that mass, and the same mass is taken from where its
  ends are (a forearm's two tops off the arm at the elbow, each bottom off the platform at its
  ball), so the masses at the elbows and the platform, what a lumped model sees, are the
  description's; what is left is the small rod's own rotational inertia. A lighter rod lets MuJoCo's soft loops open: on
  the point-mass delta of ``tests/test_inverse_dynamics.py`` (1.5 kg platform, 1.5 m/s) the loops
  opened 0.6 µm with 1.5 g rods, 1.9 µm with 0.5 g, 9 µm with 0.1 g, 80 µm with 10 mg and 7 mm with
  1 mg, while the inverse-dynamics torques moved 0.08 % of their RMS from the massless closed form
  with 1.5 g (0.22 % with 1 g added rather than taken from the ends).
- **A line or a point of masses** (an arm of point masses on its x axis has no inertia about it):
  principal moments below `INERTIA_FLOOR_FRACTION` of the largest are raised to it (about an axis
  the link cannot turn about, or by a negligible amount).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from deltasim.dynamics import MassProperties
from deltasim.errors import GeometryError
from deltasim.geometry import DeltaGeometry

LINKS = ("arm", "rod", "platform")
LINK_KEYS = ("mass_kg", "com_m", "inertia_kgm2", "point_masses")
NAMED_POINTS = {"arm": ("elbow", "elbow_balls"), "rod": ("elbow_end", "platform_end"), "platform": ("corners", "centre")}
MASSLESS_ROD_FRACTION = 1e-3
"""A rod lighter than this fraction of the platform's mass is given it (module docstring)."""
INERTIA_FLOOR_FRACTION = 1e-6
"""Principal moments of inertia below this fraction of a body's largest are raised to it."""


@dataclass(frozen=True)
class PointMass:
    mass_kg: float
    position_m: tuple[float, float, float] | None = None
    """In the link frame, or None when `at` names the point."""
    at: str | None = None


@dataclass(frozen=True)
class LinkSpec:
    """One link as a description states it (module docstring); what is not stated is None."""

    kind: str
    mass_kg: float | None = None
    com_m: tuple[float, float, float] | None = None
    inertia_kgm2: tuple[float, ...] | None = None
    point_masses: tuple[PointMass, ...] = ()

    @property
    def total_mass_kg(self) -> float:
        """Own mass and point masses (a named point of several balls counts each)."""
        counts = {"elbow_balls": 2, "corners": 6}
        return (self.mass_kg or 0.0) + sum(p.mass_kg * counts.get(p.at or "", 1) for p in self.point_masses)


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _vector(value: Any, count: int, where: str) -> tuple[float, ...]:
    if not (isinstance(value, list) and len(value) == count and all(_number(v) for v in value)):
        raise GeometryError(f"{where} must be {count} numbers, got {value!r}")
    return tuple(float(v) for v in value)


def parse_links(section: Any) -> dict[str, LinkSpec]:
    """The ``links`` section of a dimensions description, checked; one line naming what is wrong."""
    if not isinstance(section, dict):
        raise GeometryError(f"'links' must be an object with arm, rod and/or platform, got {type(section).__name__}")
    unknown = sorted(set(section) - set(LINKS))
    if unknown:
        raise GeometryError(f"links: unknown link(s) {unknown}; valid: {list(LINKS)}")
    specs = {}
    for kind, entry in section.items():
        where = f"links.{kind}"
        if not isinstance(entry, dict):
            raise GeometryError(f"{where}: expected an object, got {type(entry).__name__}")
        unknown = sorted(set(entry) - set(LINK_KEYS))
        if unknown:
            raise GeometryError(f"{where}: unknown key(s) {unknown}; valid: {list(LINK_KEYS)}")
        mass = entry.get("mass_kg")
        if mass is not None and not (_number(mass) and mass >= 0):
            raise GeometryError(f"{where}.mass_kg must be a number >= 0, got {mass!r}")
        com = _vector(entry["com_m"], 3, f"{where}.com_m") if "com_m" in entry else None
        inertia = _vector(entry["inertia_kgm2"], 6, f"{where}.inertia_kgm2") if "inertia_kgm2" in entry else None
        if inertia is not None:
            tensor = _tensor(inertia)
            if np.min(np.linalg.eigvalsh(tensor)) < -1e-12 * max(1e-30, float(np.max(np.abs(tensor)))):
                raise GeometryError(f"{where}.inertia_kgm2 {list(inertia)} is not an inertia tensor (a negative principal moment)")
        if (com is not None or inertia is not None) and mass is None:
            raise GeometryError(f"{where}: com_m and inertia_kgm2 describe the link's own mass: give mass_kg too")
        points = []
        raw_points = entry.get("point_masses", [])
        if not isinstance(raw_points, list):
            raise GeometryError(f"{where}.point_masses must be a list of {{\"mass_kg\", \"position_m\" or \"at\"}}, got {raw_points!r}")
        for k, point in enumerate(raw_points):
            here = f"{where}.point_masses[{k}]"
            if not (isinstance(point, dict) and set(point) <= {"mass_kg", "position_m", "at"} and "mass_kg" in point
                    and (("position_m" in point) != ("at" in point))):
                raise GeometryError(f"{here} must be {{\"mass_kg\": m, \"position_m\": [x, y, z]}} or {{\"mass_kg\": m, \"at\": NAME}}, got {point!r}")
            if not (_number(point["mass_kg"]) and point["mass_kg"] >= 0):
                raise GeometryError(f"{here}.mass_kg must be a number >= 0, got {point['mass_kg']!r}")
            if "at" in point and point["at"] not in NAMED_POINTS[kind]:
                raise GeometryError(f"{here}.at must be one of {list(NAMED_POINTS[kind])} on the {kind}, got {point['at']!r}")
            position = _vector(point["position_m"], 3, f"{here}.position_m") if "position_m" in point else None
            points.append(PointMass(float(point["mass_kg"]), position, point.get("at")))  # type: ignore[arg-type]
        specs[kind] = LinkSpec(kind, None if mass is None else float(mass), com, inertia, tuple(points))  # type: ignore[arg-type]
    return specs


# -- rigid-body sums ---------------------------------------------------------------------------------
def _tensor(six) -> np.ndarray:
    ixx, iyy, izz, ixy, ixz, iyz = six
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]], float)


def _six(tensor: np.ndarray) -> tuple[float, float, float, float, float, float]:
    return (float(tensor[0, 0]), float(tensor[1, 1]), float(tensor[2, 2]), float(tensor[0, 1]), float(tensor[0, 2]), float(tensor[1, 2]))


def _shift(offset: np.ndarray) -> np.ndarray:
    """The parallel-axis term of a unit mass at `offset` from the reference point."""
    return float(offset @ offset) * np.eye(3) - np.outer(offset, offset)


def combined(parts: list[tuple[float, np.ndarray, np.ndarray]]) -> MassProperties:
    """The mass properties of rigidly joined parts, each (mass, COM (3,), inertia about its COM (3, 3));
    a negative mass takes a part away."""
    mass = sum(m for m, _, _ in parts)
    if not mass > 0:
        return MassProperties(0.0, (0.0, 0.0, 0.0), (0.0,) * 6)
    com = np.sum([m * c for m, c, _ in parts], axis=0) / mass
    inertia = np.sum([i + m * _shift(c - com) for m, c, i in parts], axis=0)
    return MassProperties(float(mass), (float(com[0]), float(com[1]), float(com[2])), _six(inertia))


@dataclass
class ResolvedLinks:
    """The inertials MuJoCo gets per link, and what was done to make them valid (for the README)."""

    inertials: dict[str, MassProperties]
    notes: list[str] = field(default_factory=list)


def _named_points(g: DeltaGeometry, kind: str, name: str) -> list[np.ndarray]:
    half = g.parallelogram_width_m / 2
    if kind == "arm":
        return [np.array([g.arm_length_m, 0.0, 0.0])] if name == "elbow" else [np.array([g.arm_length_m, s * half, 0.0]) for s in (1, -1)]
    if kind == "rod":
        return [np.zeros(3)] if name == "elbow_end" else [np.array([0.0, 0.0, g.forearm_length_m])]
    if name == "centre":
        return [np.zeros(3)]
    return platform_balls(g)


def platform_balls(g: DeltaGeometry) -> list[np.ndarray]:
    """The platform's six ball centres in its frame (the MJCF's ``platform_joint{i}{a,b}`` sites)."""
    return [g.platform_radius_m * g.radial_unit(i) + s * g.parallelogram_width_m / 2 * g.tangent_unit(i) for i in range(3) for s in (1, -1)]


def resolve_links(g: DeltaGeometry, specs: dict[str, LinkSpec], shapes: dict[str, MassProperties]) -> ResolvedLinks:
    """Each link's inertial: its stated or shape-derived own part plus its point masses, then made valid for
    MuJoCo (module docstring). `shapes` are the generated shapes' mass properties at the geometry's masses."""
    parts: dict[str, list[tuple[float, np.ndarray, np.ndarray]]] = {}
    notes: list[str] = []
    changed: set[str] = set()
    for kind in LINKS:
        spec = specs.get(kind)
        shape = shapes[kind]
        if spec is None:
            parts[kind] = [(shape.mass_kg, np.array(shape.com_m), _tensor(shape.inertia_kgm2))] if shape.mass_kg > 0 else []
            continue
        changed.add(kind)
        own = shape.mass_kg if spec.mass_kg is None else spec.mass_kg
        scale = own / shape.mass_kg if shape.mass_kg > 0 else 0.0
        com = np.array(spec.com_m if spec.com_m is not None else shape.com_m, float)
        inertia = _tensor(spec.inertia_kgm2) if spec.inertia_kgm2 is not None else _tensor(shape.inertia_kgm2) * scale
        parts[kind] = [(own, com, inertia)] if own > 0 else []
        for point in spec.point_masses:
            positions = [np.array(point.position_m, float)] if point.position_m is not None else _named_points(g, kind, point.at or "")
            parts[kind] += [(point.mass_kg, p, np.zeros((3, 3))) for p in positions if point.mass_kg > 0]
    platform_kg = sum(m for m, _, _ in parts["platform"])
    rod_kg = sum(m for m, _, _ in parts["rod"])
    floor = MASSLESS_ROD_FRACTION * platform_kg
    if rod_kg < floor:
        extra = floor - rod_kg
        lb, radius = g.forearm_length_m, g.rod_radius_m
        parts["rod"].append((extra, np.array([0.0, 0.0, lb / 2]), np.diag([extra * lb**2 / 12] * 2 + [extra * radius**2 / 2])))
        # the same mass off where the rods' ends are: a forearm's two tops at the elbow, each bottom at its platform ball
        taken = {"arm": [(-extra, np.array([g.arm_length_m, 0.0, 0.0]), np.zeros((3, 3)))],
                 "platform": [(-extra / 2, p, np.zeros((3, 3))) for p in platform_balls(g)]}
        changed.add("rod")
        given = [kind for kind, away in taken.items() if _valid(parts[kind] + away)]
        for kind in given:
            parts[kind] += taken[kind]
            changed.add(kind)
        kept = {"arm": "the elbows", "platform": "the platform"}
        text = (f"The rods are lighter than {MASSLESS_ROD_FRACTION:g} of the platform's mass ({rod_kg:.3g} kg each): MuJoCo gets uniform "
                f"rods of {floor:.4g} kg (a lighter rod lets its soft loops open), ")
        if len(given) == 2:
            text += "the same mass taken off the elbows and the platform, so the masses a lumped model sees there stay the description's."
        elif given:
            text += (f"the same mass taken off {kept[given[0]]}; added at {kept[({'arm', 'platform'} - set(given)).pop()]} "
                     "(too light there to give it up).")
        else:
            text += "added (the arms and the platform are too light there to give it up)."
        notes.append(text + " (`deltasim.robot.links`)")
    inertials = {}
    for kind in LINKS:
        if kind not in changed and shapes[kind].mass_kg > 0:
            inertials[kind], raised = _positive(shapes[kind])  # the generated shape as it is, unless MuJoCo cannot take it
            if raised:
                notes.append(f"The {kind}'s inertia had principal moments below {INERTIA_FLOOR_FRACTION:g} of its largest: raised to it, {raised}.")
            continue
        props = combined(parts[kind])
        if not props.mass_kg > 0:
            raise GeometryError(f"links: the {kind} has no mass (its own and its point masses are 0); MuJoCo needs a mass on every moving body")
        inertials[kind], raised = _positive(props)
        if raised:
            notes.append(f"The {kind}'s inertia had principal moments below {INERTIA_FLOOR_FRACTION:g} of its largest (point masses in a line or "
                         f"a point): raised to it, {raised}.")
    return ResolvedLinks(inertials, notes)


def _valid(parts: list[tuple[float, np.ndarray, np.ndarray]]) -> bool:
    props = combined(parts)
    return props.mass_kg > 0 and float(np.min(np.linalg.eigvalsh(_tensor(props.inertia_kgm2)))) > -1e-15


def _positive(props: MassProperties) -> tuple[MassProperties, str]:
    tensor = _tensor(props.inertia_kgm2)
    values, vectors = np.linalg.eigh(tensor)
    floor = max(INERTIA_FLOOR_FRACTION * float(np.max(values)), 1e-12 * props.mass_kg, 1e-15)
    if float(np.min(values)) >= floor:
        return props, ""
    raised = np.maximum(values, floor)
    text = ", ".join(f"{a:.3g} -> {b:.3g} kg·m²" for a, b in zip(values, raised) if a < floor)
    return MassProperties(props.mass_kg, props.com_m, _six(vectors @ np.diag(raised) @ vectors.T)), text
