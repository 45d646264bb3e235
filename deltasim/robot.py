"""A robot: its description (dimensions or CAD meshes), its validation, and the robot folder built from it.

A **description** (a JSON file, ``docs/robots.md``) says what a delta is: its `DeltaGeometry`
fields, or CAD meshes for the arm, the forearm rod and the platform with the points that place
them (`deltasim.cad`). `load_description` reads and checks one; `validate_geometry` refuses a
delta that cannot work before anything is built (no workspace below the base, a home pose outside
it or at a singularity, masses or lengths that are not physical, a gear of zero).

A **robot folder**, built by `write_robot_folder` (``deltasim model --geometry ROBOT.json --out
DIR``), is what every command runs: in the menagerie layout, ``delta.xml``, ``scene.xml``,
``assets/``, a README with the derived facts, and ``robot.json``, the folder's machine-readable
identity: the resolved geometry, the links' mass properties, the lumped parameters, the source
description, the sha256 of every model file, and a hash of all of it. `load_robot_folder` reads
that identity back at run time (standard library and numpy only: no trimesh, no MuJoCo) and
refuses a folder whose files no longer match it.

The same description gives the same bytes; writing is atomic (a temporary folder next to the
target, renamed when complete) and never replaces a different robot unless asked to.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from deltasim.config import read_capped
from deltasim.errors import FileAccessError, GeometryError, LogError, WorkspaceError, user_file
from deltasim.geometry import GRAVITY_M_S2, PAPER_GEOMETRY, DeltaGeometry
from deltasim.kinematics import DEFAULT_MIN_CHAIN_MARGIN, DeltaKinematics, arm_rotation, format_mm

if TYPE_CHECKING:  # build time only: trimesh
    from deltasim.cad import PlacedLink
    from deltasim.dynamics import LumpedParameters, MassProperties

DESCRIPTION_FORMAT = "deltasim-robot-description/1"
"""The ``format`` of a description file."""
FOLDER_FORMAT = "deltasim-robot/1"
"""The ``format`` of a robot folder's ``robot.json``."""
IDENTITY_FILE = "robot.json"
README_FILE = "README.md"
MAX_DESCRIPTION_BYTES = 2**20
"""Largest description or ``robot.json`` read (1 MiB), checked before reading."""
MAX_NOTES_BYTES = 256 * 2**10
LENGTH_RANGE_M = (0.001, 10.0)
"""Dimensions outside this range are a wrong unit, not a delta."""
MAX_LINK_MASS_KG = 1000.0
DEFAULT_TOLERANCE_MM = 0.5
"""How far declared points may disagree with each other and with their meshes, by default."""
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
DEFAULT_CHAIN_ANGLES_DEG = (0.0, 120.0, 240.0)

DIMENSION_FIELDS = ("base_radius_m", "platform_radius_m", "arm_length_m", "forearm_length_m", "parallelogram_width_m")
MASS_FIELDS = ("arm_mass_kg", "rod_mass_kg", "platform_mass_kg")
REQUIRED_FIELDS = (*DIMENSION_FIELDS, *MASS_FIELDS, "motor_inertia_kgm2")
"""What a dimensions description must state (the rest has defaults: `docs/robots.md`)."""
FROM_MESHES = ("platform_radius_m", "arm_length_m", "forearm_length_m", "parallelogram_width_m", *MASS_FIELDS,
               "arm_section_m", "rod_radius_m", "platform_thickness_m")
"""Fields a CAD description must not state: its meshes and their points give them."""
MESH_KEYS = ("file", "unit", "mass_kg", "density_kg_m3")
FOLDER_FILES = ("delta.xml", "scene.xml", "assets/base.stl", "assets/arm.stl", "assets/rod.stl", "assets/platform.stl")
"""The model files of a robot folder (what MuJoCo loads), hashed in ``robot.json``."""

ENVELOPE_HEIGHT_FRACTIONS = (0.1, 0.3, 0.5, 0.7, 0.9)
"""Heights (fractions of the axis' reachable z range) at which the README gives the workspace radius."""
ENVELOPE_DIRECTIONS = 72
SINGULARITY_DIRECTIONS = 200


# -- the description ------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RobotDescription:
    """A validated robot: name, resolved geometry, and (for a CAD description) the placed link meshes."""

    name: str
    geometry: DeltaGeometry
    links: dict[str, PlacedLink] | None = None
    """The arm, rod and platform meshes in their link frames (`deltasim.cad`), or None: shapes
    generated from the dimensions (`deltasim.modelgen.link_meshes`)."""
    notes_md: str = ""
    """Markdown copied into the folder's README (the description's ``notes`` file)."""
    document: dict | None = None
    """The description (without ``_`` comment keys) in the description format: what ``robot.json``
    records as its source."""
    origin: str = "a dimensions description"
    """Where it came from, for the README."""

    @property
    def kind(self) -> str:
        """``cad`` or ``dimensions``."""
        return "cad" if self.links is not None else "dimensions"

    def meshes(self):
        """The links' meshes for `deltasim.modelgen`, or None for the generated shapes."""
        return None if self.links is None else {k: link.mesh for k, link in self.links.items()}


def authors_description() -> RobotDescription:
    """The authors' prototype (`PAPER_GEOMETRY`), with the provenance notes of its README."""
    from deltasim.resources import data_path

    notes = data_path("robots", "delta_notes.md").read_text(encoding="utf-8")
    document = {"format": DESCRIPTION_FORMAT, "name": "delta", "geometry": PAPER_GEOMETRY.to_dict()}
    return RobotDescription("delta", PAPER_GEOMETRY, None, notes, json.loads(json.dumps(document)),
                            "the authors' prototype (`deltasim.geometry.PAPER_GEOMETRY`, rebuilt by `scripts/build_model.py`)")


def _strip_comments(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _strip_comments(v) for k, v in value.items() if not (isinstance(k, str) and k.startswith("_"))}
    if isinstance(value, list):
        return [_strip_comments(v) for v in value]
    return value


def _inside(folder: Path, relative: Any, where: str) -> Path:
    """`relative` (a path written in a description) resolved against `folder`; it must stay inside it."""
    if not isinstance(relative, str) or not relative:
        raise GeometryError(f"{where}: expected a relative file path, got {relative!r}")
    if Path(relative).is_absolute():
        raise GeometryError(f"{where}: {relative!r} is absolute; paths in a description are relative to its folder")
    root = folder.resolve()
    path = (root / relative).resolve()
    if not path.is_relative_to(root):
        raise GeometryError(f"{where}: {relative!r} leads outside the description's folder {root}")
    if not path.is_file():
        raise GeometryError(f"{where}: {relative!r}: no such file in {root}")
    return path


def load_description(path: str | os.PathLike) -> RobotDescription:
    """Read a description file (size-capped), check it, and place its meshes if it has any.

    Raises
    ------
    GeometryError
        One line naming the file and what is wrong (malformed JSON, unknown or missing fields, a
        mesh defect, a delta that cannot work: see `validate_geometry`).
    FileAccessError
        If the file cannot be read.
    """
    path = Path(path)
    if path.is_dir():
        raise GeometryError(f"{path} is a folder; a robot description is a JSON file (docs/robots.md)")
    data = read_capped(path, MAX_DESCRIPTION_BYTES, "robot description", GeometryError)
    try:
        document = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GeometryError(f"{path}: not valid JSON: {exc}") from None
    except RecursionError:
        raise GeometryError(f"{path}: nested too deeply to be a robot description") from None
    try:
        return description_from_document(document, path.parent, default_name=path.stem)
    except GeometryError as exc:
        raise GeometryError(f"{path}: {exc}") from None


def description_from_document(document: Any, folder: str | os.PathLike, default_name: str = "robot") -> RobotDescription:
    """A description from its parsed JSON; file paths in it are relative to `folder`.

    A document with ``"format": "deltasim-robot-description/1"`` is a description (`docs/robots.md`);
    one without is a bare `DeltaGeometry` (as `DeltaGeometry.to_json` writes), named `default_name`,
    its missing fields the authors'.
    """
    folder = Path(folder)
    if not isinstance(document, dict):
        raise GeometryError(f"a robot description is a JSON object, got {type(document).__name__}")
    document = _strip_comments(document)
    if "format" not in document:  # a bare geometry
        geometry = DeltaGeometry.from_dict(document)
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", default_name)[:64] or "robot"
        validate_geometry(geometry)
        name = name if NAME_PATTERN.fullmatch(name) else "robot"
        return RobotDescription(name, geometry, None, "", {"format": DESCRIPTION_FORMAT, "name": name, "geometry": document},
                                "a bare `DeltaGeometry` file (its missing fields the authors')")
    if document["format"] != DESCRIPTION_FORMAT:
        raise GeometryError(f"format {document['format']!r} is not {DESCRIPTION_FORMAT!r}")
    unknown = sorted(set(document) - {"format", "name", "notes", "geometry", "meshes"})
    if unknown:
        raise GeometryError(f"unknown key(s) {unknown}; valid: format, name, notes, geometry, meshes (and '_' comments)")
    name = document.get("name")
    if not (isinstance(name, str) and NAME_PATTERN.fullmatch(name)):
        raise GeometryError(f"'name' must be 1-64 letters, digits, '_', '-' or '.', starting with a letter or digit, got {name!r}")
    notes = ""
    if "notes" in document:
        notes_path = _inside(folder, document["notes"], "'notes'")
        try:
            notes = read_capped(notes_path, MAX_NOTES_BYTES, "notes file", GeometryError).decode("utf-8")
        except UnicodeDecodeError:
            raise GeometryError(f"'notes': {document['notes']} is not UTF-8 text") from None
    fields = document.get("geometry", {})
    if not isinstance(fields, dict):
        raise GeometryError(f"'geometry' must be an object of DeltaGeometry fields, got {type(fields).__name__}")
    valid = {f.name for f in dataclasses.fields(DeltaGeometry)}
    unknown = sorted(set(fields) - valid)
    if unknown:
        raise GeometryError(f"geometry: unknown field(s) {unknown}; valid: {sorted(valid)}")
    fields = dict(fields)
    links = None
    if "meshes" in document:
        stated = sorted(set(fields) & set(FROM_MESHES))
        if stated:
            raise GeometryError(f"geometry: {stated} come from the meshes and their declared points; remove them")
        for required in ("base_radius_m", "motor_inertia_kgm2"):
            if required not in fields:
                raise GeometryError(f"geometry: missing {required!r} (a CAD description still states it: docs/robots.md)")
        links, dims = _place_meshes(document["meshes"], folder, tuple(fields.get("chain_angles_deg", DEFAULT_CHAIN_ANGLES_DEG)))
        fields.update(dataclasses.asdict(dims))
        fields.update({f"{kind}_mass_kg": link.mass_kg for kind, link in links.items()})
    else:
        missing = [f for f in REQUIRED_FIELDS if f not in fields]
        if missing:
            raise GeometryError(f"geometry: missing {missing} (a description states every dimension, mass and the motor inertia: docs/robots.md)")
    _check_plausible(fields)
    fields.setdefault("base_height_m", max(1.0, round(fields["arm_length_m"] + fields["forearm_length_m"] + 0.1, 1)))
    geometry = DeltaGeometry.from_dict(fields)
    if "home_position_m" not in fields:  # (the authors' home until then: any pose below the base passes DeltaGeometry)
        geometry = dataclasses.replace(geometry, home_position_m=derived_home_m(geometry))
    validate_geometry(geometry)
    origin = "a CAD description (link meshes placed by their declared points)" if links is not None else "a dimensions description"
    return RobotDescription(name, geometry, links, notes, document, origin)


def _check_plausible(fields: dict) -> None:
    lo, hi = LENGTH_RANGE_M
    for name in DIMENSION_FIELDS:
        value = fields.get(name)
        if isinstance(value, int | float) and value > 0 and not lo <= value <= hi:
            raise GeometryError(f"geometry: {name} = {value:g} m is outside {lo:g}-{hi:g} m: is the unit right (lengths are in metres)?")
    for name in MASS_FIELDS:
        value = fields.get(name)
        if isinstance(value, int | float) and value > MAX_LINK_MASS_KG:
            raise GeometryError(f"geometry: {name} = {value:g} kg is more than {MAX_LINK_MASS_KG:g} kg: is the unit right?")


def _place_meshes(section: Any, folder: Path, chain_angles_deg: tuple) -> tuple[dict[str, PlacedLink], Any]:
    from deltasim.cad import LINKS, POINT_COUNTS, UNITS_M, LinkSource, place_links

    if not isinstance(section, dict):
        raise GeometryError(f"'meshes' must be an object with arm, rod, platform (and tolerance_mm), got {type(section).__name__}")
    unknown = sorted(set(section) - {*LINKS, "tolerance_mm"})
    missing = [k for k in LINKS if k not in section]
    if unknown or missing:
        raise GeometryError(f"meshes: needs {list(LINKS)} and optionally tolerance_mm (missing {missing}, unknown {unknown})")
    tolerance_mm = section.get("tolerance_mm", DEFAULT_TOLERANCE_MM)
    if not (_is_number(tolerance_mm) and 0 < tolerance_mm <= 100):
        raise GeometryError(f"meshes: tolerance_mm must be a number in (0, 100], got {tolerance_mm!r}")
    sources = {}
    for kind in LINKS:
        spec = section[kind]
        where = f"meshes.{kind}"
        if not isinstance(spec, dict):
            raise GeometryError(f"{where}: expected an object, got {type(spec).__name__}")
        counts = POINT_COUNTS[kind]
        unknown = sorted(set(spec) - set(MESH_KEYS) - set(counts))
        if unknown:
            raise GeometryError(f"{where}: unknown key(s) {unknown}; valid: {[*MESH_KEYS, *counts]}")
        for key in ("file", "unit", *counts):
            if key not in spec:
                raise GeometryError(f"{where}: missing {key!r}")
        if spec["unit"] not in UNITS_M:
            raise GeometryError(f"{where}: unit must be one of {list(UNITS_M)}, got {spec['unit']!r}")
        if ("mass_kg" in spec) == ("density_kg_m3" in spec):
            raise GeometryError(f"{where}: give exactly one of mass_kg and density_kg_m3")
        for key in ("mass_kg", "density_kg_m3"):
            if key in spec and not (_is_number(spec[key]) and spec[key] > 0 and math.isfinite(spec[key])):
                raise GeometryError(f"{where}: {key} must be a positive number, got {spec[key]!r}")
        points = {}
        for key, count in counts.items():
            raw = spec[key]
            if not (isinstance(raw, list) and len(raw) == count and all(isinstance(p, list) and len(p) == 3 and all(_is_number(c) for c in p) for p in raw)):
                raise GeometryError(f"{where}: {key} must be a list of {count} [x, y, z] points (in the mesh's unit), got {raw!r}")
            points[key] = np.array(raw, dtype=float)
            if not np.all(np.isfinite(points[key])):
                raise GeometryError(f"{where}: {key} has non-finite coordinates")
        sources[kind] = LinkSource(kind, spec["file"], _inside(folder, spec["file"], f"{where}.file"), spec["unit"],
                                   spec.get("mass_kg"), spec.get("density_kg_m3"), points)
    return place_links(sources, chain_angles_deg, float(tolerance_mm) * 1e-3)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


# -- validation before anything is built ----------------------------------------------------------
def axis_range_m(g: DeltaGeometry, kinematics: DeltaKinematics | None = None) -> tuple[float, float] | None:
    """The z range (m) of the base axis (x = y = 0) the robot reaches away from singularities,
    the longest such interval; None if it reaches none below the base."""
    kin = kinematics or DeltaKinematics(g)
    reach = g.arm_length_m + g.forearm_length_m
    z = np.linspace(0.0, reach, 4001)[1:]
    ok = kin.regular(np.column_stack([np.zeros_like(z), np.zeros_like(z), z]))
    if not ok.any():
        return None
    # the longest run of regular samples, then its ends refined by bisection
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    starts, stops = edges[0::2], edges[1::2]
    k = int(np.argmax(stops - starts))
    centre = np.array([0.0, 0.0, 0.5 * (z[starts[k]] + z[stops[k] - 1])])
    up, down = _ray_limits(kin, centre, np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]), reach)
    return float(centre[2] - down), float(centre[2] + up)


def derived_home_m(g: DeltaGeometry) -> tuple[float, float, float]:
    """The home a description gets when it states none: the point of the axis where the Jacobian
    is best conditioned (velocities transmitted most evenly), rounded to the millimetre. For the
    authors' geometry that is 365 mm, their arms-horizontal pose (their planner's home: 360 mm)."""
    kin = DeltaKinematics(g)
    z = np.linspace(0.0, g.arm_length_m + g.forearm_length_m, 4001)[1:]
    p = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])
    ok = kin.regular(p)
    if not ok.any():
        raise GeometryError(_no_workspace(g))
    cond = np.full(z.shape, np.inf)
    cond[ok] = kin.condition_number(p[ok])
    k = int(np.argmin(cond))
    lo, hi = z[max(k - 1, 0)], z[min(k + 1, len(z) - 1)]
    for _ in range(60):  # golden-section refinement between the grid neighbours
        a, b = hi - 0.618 * (hi - lo), lo + 0.618 * (hi - lo)
        ca, cb = (float(kin.condition_number(np.array([0.0, 0.0, c]))) if kin.regular(np.array([0.0, 0.0, c])) else math.inf for c in (a, b))
        lo, hi = (lo, b) if ca <= cb else (a, hi)
    best = round(float(0.5 * (lo + hi)), 3)
    return (0.0, 0.0, best if kin.regular(np.array([0.0, 0.0, best])) else float(z[k]))


def _no_workspace(g: DeltaGeometry) -> str:
    return (f"the delta cannot reach a workspace below the base: no point of its axis is reachable away from singularities "
            f"(R - r = {g.delta_r_m * 1e3:.1f} mm, L_a = {g.arm_length_m * 1e3:.1f} mm, L_b = {g.forearm_length_m * 1e3:.1f} mm)")


def validate_geometry(g: DeltaGeometry) -> None:
    """Refuse a delta that cannot work, before anything is built.

    `DeltaGeometry` itself refuses non-positive masses and lengths, a gear of zero, r ≥ R and a
    forearm not longer than the arm; here: implausible sizes (a wrong unit), no workspace below
    the base, and a home pose that is unreachable, above the base or at a singularity
    (`DeltaKinematics.check`).

    Raises
    ------
    GeometryError
        One line with the offending value.
    """
    _check_plausible(dataclasses.asdict(g))
    kin = DeltaKinematics(g)
    span = axis_range_m(g, kin)
    if span is None:
        raise GeometryError(_no_workspace(g))
    home = np.array(g.home_position_m)
    try:
        alpha = kin.inverse(home, check=True)
    except WorkspaceError as exc:
        raise GeometryError(f"home pose {format_mm(home)} cannot be the home: {exc} "
                            f"(on the axis the robot works from z = {span[0] * 1e3:.1f} to {span[1] * 1e3:.1f} mm)") from None
    lo, hi = g.shoulder_range_deg
    for i, a in enumerate(np.degrees(alpha)):
        if not lo <= a <= hi:
            raise GeometryError(f"home pose {format_mm(home)} cannot be the home: shoulder {i + 1} is at {a:.1f} deg there, "
                                f"outside its mechanical stops [{lo:g}, {hi:g}] deg (shoulder_range_deg)")
    for i, angle in enumerate(ball_angles_deg(g, home, kin)):
        if angle > g.ball_cone_deg:
            raise GeometryError(f"home pose {format_mm(home)} cannot be the home: chain {i + 1}'s rods lean {angle:.1f} deg from the arm's "
                                f"z axis there, outside their ball joints' {g.ball_cone_deg:g} deg cone (ball_cone_deg)")


def ball_angles_deg(g: DeltaGeometry, position_m: np.ndarray, kinematics: DeltaKinematics | None = None) -> np.ndarray:
    """Angle (deg) of each chain's rods from its arm's z axis at platform position p: what the
    rod ball joints' cone (`DeltaGeometry.ball_cone_deg`) limits; shape (3,)."""
    kin = kinematics or DeltaKinematics(g)
    p = np.asarray(position_m, float)
    alpha = kin.inverse(p, check=False)
    angles = np.empty(3)
    for i in range(3):
        rot = arm_rotation(g, i, float(alpha[i]))
        u = g.radial_unit(i)
        rod = rot.T @ (p + g.platform_radius_m * u - (g.base_radius_m * u + g.arm_length_m * rot[:, 0]))
        angles[i] = math.degrees(math.acos(max(-1.0, min(1.0, rod[2] / float(np.linalg.norm(rod))))))
    return angles


# -- the workspace envelope -----------------------------------------------------------------------
def _ray_limits(kin: DeltaKinematics, origin: np.ndarray, directions: np.ndarray, max_distance_m: float,
                samples: int = 400, bisections: int = 40) -> np.ndarray:
    """Distance (m) from `origin` along each unit direction (D, 3) to the first pose `check`
    refuses (``max_distance_m`` if none); the first crossing on a grid of `samples`, then bisected."""
    t = np.linspace(0.0, max_distance_m, samples + 1)[1:]
    ok = kin.regular(origin + t[None, :, None] * directions[:, None, :])
    first = np.argmax(~ok, axis=1)
    never = ok.all(axis=1)
    lo = np.where(first > 0, t[np.maximum(first - 1, 0)], 0.0)
    hi = t[first]
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        good = kin.regular(origin + mid[:, None] * directions)
        lo, hi = np.where(good, mid, lo), np.where(good, hi, mid)
    return np.where(never, max_distance_m, hi)


@dataclass(frozen=True)
class SingularPose:
    """A pose where the workspace ends nearest to home, and why."""

    position_m: tuple[float, float, float]
    distance_m: float
    reason: str


@dataclass(frozen=True)
class WorkspaceEnvelope:
    """Where the robot works away from singularities (cond(J) ≤ the kinematics' threshold)."""

    axis_z_m: tuple[float, float]
    """Reachable z range on the base axis."""
    radii_m: tuple[tuple[float, float], ...]
    """(z, radius): the radius of the disk about the axis, at height z, that is all workspace."""
    singular: tuple[SingularPose, ...]
    """Nearest pose of each kind where the workspace ends, seen from home, nearest first."""
    max_condition: float


def _fibonacci_sphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    theta = math.pi * (1.0 + math.sqrt(5.0)) * k
    rho = np.sqrt(1.0 - z * z)
    return np.column_stack([rho * np.cos(theta), rho * np.sin(theta), z])


def _why_not_regular(kin: DeltaKinematics, p: np.ndarray) -> str:
    """What ends the workspace at p (just outside it)."""
    g = kin.geometry
    if p[2] <= 0.0:
        return "the base plane (z = 0)"
    try:
        alpha = kin.inverse(p, check=False)
    except WorkspaceError as exc:
        chain = re.search(r"chain (\d)", str(exc))
        how = "stretched out" if "too far" in str(exc) else "folded"
        return f"chain {chain.group(1) if chain else '?'} cannot reach further: arm and forearm {how} (workspace boundary)"
    c = kin.sphere_centres(alpha)
    forearms = p[None, :] - c
    forearms /= np.linalg.norm(forearms, axis=-1, keepdims=True)
    elbow_motion = kin.sphere_centres_dalpha(alpha) / g.arm_length_m
    alignment = np.abs(np.sum(forearms * elbow_motion, axis=-1))  # 0: forearm in the plane of arm and hinge axis
    coplanar = float(np.linalg.cond(forearms))
    serial = float(np.max(alignment) / np.min(alignment))
    if coplanar >= serial:
        return "the three forearms nearly coplanar (parallel singularity: the platform gains a free motion)"
    k = int(np.argmin(alignment))
    return f"chain {k + 1}'s forearm nearly in the plane of its arm and hinge axis (serial singularity: arm and forearm in line)"


def workspace_envelope(g: DeltaGeometry) -> WorkspaceEnvelope:
    """The axis' z range, the workspace radius at a few heights, and the nearest singular poses."""
    kin = DeltaKinematics(g)
    span = axis_range_m(g, kin)
    if span is None:
        raise GeometryError(_no_workspace(g))
    reach = g.arm_length_m + g.forearm_length_m + g.delta_r_m
    angles = 2.0 * math.pi * np.arange(ENVELOPE_DIRECTIONS) / ENVELOPE_DIRECTIONS
    horizontal = np.column_stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)])
    radii = []
    for fraction in ENVELOPE_HEIGHT_FRACTIONS:
        z = span[0] + fraction * (span[1] - span[0])
        radii.append((float(z), float(np.min(_ray_limits(kin, np.array([0.0, 0.0, z]), horizontal, reach)))))
    home = np.array(g.home_position_m)
    directions = _fibonacci_sphere(SINGULARITY_DIRECTIONS)
    distances = _ray_limits(kin, home, directions, 2.0 * reach)
    nearest: dict[str, SingularPose] = {}
    for k in np.argsort(distances, kind="stable"):
        d = float(distances[k])
        if d >= 2.0 * reach:
            break
        p = home + d * directions[k]
        reason = _why_not_regular(kin, home + (d + 1e-7 * reach) * directions[k])
        if reason not in nearest:
            nearest[reason] = SingularPose((float(p[0]), float(p[1]), float(p[2])), d, reason)
    return WorkspaceEnvelope(span, tuple(radii), tuple(nearest.values()), kin.max_condition)


# -- the robot folder -----------------------------------------------------------------------------
def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _canonical(doc: Any) -> bytes:
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def identity_hash(identity: dict) -> str:
    """The hash of a robot folder's identity: sha256 of its canonical JSON without the ``hash`` key."""
    return "sha256:" + _sha256(_canonical({k: v for k, v in identity.items() if k != "hash"}))


def _flat(value: Any) -> bool:
    return not isinstance(value, dict | list) or (isinstance(value, list) and all(not isinstance(v, dict | list) for v in value))


def _json_text(value: Any, indent: int = 0) -> str:
    """Indented JSON with lists of numbers (and lists of points) on one line."""
    pad = " " * indent
    if isinstance(value, dict) and value:
        items = [f"{pad}  {json.dumps(k, ensure_ascii=False)}: {_json_text(v, indent + 2)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(value, list) and not all(_flat(v) for v in value):
        return "[\n" + ",\n".join(f"{pad}  {_json_text(v, indent + 2)}" for v in value) + "\n" + pad + "]"
    return json.dumps(value, ensure_ascii=False, allow_nan=False, separators=(", ", ": "))


def _mass_properties_doc(props: MassProperties, volume_m3: float | None = None) -> dict:
    doc = {"mass_kg": props.mass_kg, "com_m": list(props.com_m), "inertia_kgm2": list(props.inertia_kgm2)}
    if volume_m3 is not None:
        doc["volume_m3"] = float(f"{volume_m3:.12g}")
    return doc


def _identity(description: RobotDescription, links: dict[str, MassProperties], lumped: LumpedParameters, files: dict[str, bytes]) -> dict:
    source: dict[str, Any] = {"kind": description.kind, "description": description.document}
    if description.links is not None:
        source["meshes"] = {k: {"file": link.file, "sha256": link.sha256} for k, link in description.links.items()}
    volumes = {k: link.volume_m3 for k, link in (description.links or {}).items()}
    identity = {
        "format": FOLDER_FORMAT,
        "name": description.name,
        "hash": "",
        "geometry": description.geometry.to_dict(),
        "links": {k: _mass_properties_doc(p, volumes.get(k)) for k, p in links.items()},
        "lumped_parameters": {k: float(f"{v:.12g}") for k, v in dataclasses.asdict(lumped).items()},
        "source": source,
        "files": {name: _sha256(files[name]) for name in FOLDER_FILES},
    }
    identity = json.loads(json.dumps(identity))  # tuples become lists: the form robot.json reads back as
    identity["hash"] = identity_hash(identity)
    return identity


@dataclass(frozen=True)
class HoldingTorque:
    """MuJoCo's static balance of the built model at a pose."""

    position_m: tuple[float, float, float]
    torque_nm: tuple[float, float, float]
    """Shoulder torques (N·m, positive lifting)."""
    loop_closure_m: float


def build_robot_files(description: RobotDescription, scratch: str | os.PathLike) -> dict[str, bytes]:
    """Every file of the robot folder by relative path, deterministic for a description.

    The model files are written into `scratch` first, compiled by MuJoCo and balanced statically
    there (the README's holding torque is MuJoCo's, and a model that does not compile or close its
    loops fails here rather than at run time).
    """
    from deltasim import modelgen
    from deltasim.plant import DeltaPlant

    g = description.geometry
    meshes = description.meshes()
    from deltasim.dynamics import MassProperties, lumped_parameters_from

    files = modelgen.model_files(g, meshes, description.name)
    # the mass properties as the MJCF states them (9 significant digits), and the lumped parameters
    # from those: what run time reads back from the compiled model
    links = {kind: MassProperties(modelgen.as_written(p.mass_kg), tuple(modelgen.as_written(v) for v in p.com_m),  # type: ignore[arg-type]
                                  tuple(modelgen.as_written(v) for v in p.inertia_kgm2))  # type: ignore[arg-type]
             for kind, p in modelgen.link_mass_properties(g, meshes).items()}
    lumped = lumped_parameters_from(g, links)
    scratch = Path(scratch)
    for name, content in files.items():
        (scratch / name).parent.mkdir(parents=True, exist_ok=True)
        (scratch / name).write_bytes(content)
    plant = DeltaPlant(g, model_dir=scratch)
    home = np.array(g.home_position_m)
    tau = plant.holding_torque_nm(home)
    closure = plant.loop_closure_error_m()
    if plant.last_static_residual > 1e-6 or closure > 1e-9:  # a builder bug, not bad input
        raise RuntimeError(f"built model does not balance at home (residual {plant.last_static_residual:.3g}, closure {closure:.3g} m)")
    holding = HoldingTorque((float(home[0]), float(home[1]), float(home[2])), (float(tau[0]), float(tau[1]), float(tau[2])), closure)
    identity = _identity(description, links, lumped, files)
    files[IDENTITY_FILE] = (_json_text(identity) + "\n").encode()
    files[README_FILE] = readme_text(description, identity, links, lumped, holding, workspace_envelope(g)).encode()
    return files


@dataclass(frozen=True)
class WrittenRobot:
    """Where `write_robot_folder` put a robot, its hash, and whether anything changed."""

    path: Path
    name: str
    hash: str
    status: str
    """``written`` (a new folder), ``replaced`` (another robot was there), ``updated`` (the same
    robot, some file rewritten) or ``unchanged``."""


def _existing_hash(folder: Path) -> str | None:
    try:
        doc = json.loads(read_capped(folder / IDENTITY_FILE, MAX_DESCRIPTION_BYTES, IDENTITY_FILE, GeometryError))
        return str(doc["hash"]) if isinstance(doc, dict) and "hash" in doc else None
    except (FileAccessError, GeometryError, ValueError, RecursionError):
        return None


def _foreign_files(folder: Path) -> list[str]:
    """Files in `folder` that a robot folder does not have."""
    known = {*FOLDER_FILES, IDENTITY_FILE, README_FILE}
    found = []
    for path in sorted(folder.rglob("*")):
        relative = path.relative_to(folder).as_posix()
        if path.is_dir() and relative == "assets":
            continue
        if relative not in known:
            found.append(relative)
    return found


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_robot_folder(description: RobotDescription, out: str | os.PathLike, replace: bool = False) -> WrittenRobot:
    """Build `description`'s robot folder at `out`, atomically.

    Everything is written into a temporary folder next to `out` and renamed into place when
    complete. An existing `out` is left alone when it already holds this robot byte for byte,
    updated when it holds the same robot (same hash), and otherwise refused unless `replace` —
    and even then only if it holds nothing but a robot folder's files.

    Raises
    ------
    FileAccessError
        If `out` holds another robot (without `replace`) or other files, or cannot be written.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileAccessError(f"cannot write the robot folder {out}: it exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        foreign = _foreign_files(out)
        if foreign:
            raise FileAccessError(f"cannot write the robot folder {out}: it holds files a robot folder does not ({', '.join(foreign[:3])}"
                                  f"{', ...' if len(foreign) > 3 else ''}); choose an empty or new folder")
    parent = out.parent
    with user_file(parent, "create the folder"):
        parent.mkdir(parents=True, exist_ok=True)
    with user_file(parent, "write into"):
        scratch = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    try:
        files = build_robot_files(description, scratch)
        identity_hash_ = json.loads(files[IDENTITY_FILE])["hash"]
        status = "written"
        if out.is_dir() and any(out.iterdir()):
            existing = _existing_hash(out)
            if existing == identity_hash_:
                if all((out / n).is_file() and (out / n).read_bytes() == c for n, c in files.items()) and not _foreign_files(out):
                    return WrittenRobot(out, description.name, identity_hash_, "unchanged")
                status = "updated"
            elif not replace:
                what = f"robot {existing}" if existing else "a robot folder without robot.json"
                raise FileAccessError(f"cannot write the robot folder {out}: it holds another robot ({what}); "
                                      "choose another --out, or pass --replace to replace it")
            else:
                status = "replaced"
        with user_file(scratch, "write"):
            for name, content in files.items():
                (scratch / name).parent.mkdir(parents=True, exist_ok=True)
                (scratch / name).write_bytes(content)
            mode = 0o777 & ~_umask()
            os.chmod(scratch, mode)
            os.chmod(scratch / "assets", mode)
        with user_file(out, "write"):
            if out.is_dir():
                old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=parent))
                os.replace(out, old / "robot")
                os.replace(scratch, out)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(scratch, out)
        return WrittenRobot(out, description.name, identity_hash_, status)
    finally:
        if scratch.exists():
            shutil.rmtree(scratch, ignore_errors=True)


# -- reading a robot folder back (run time: no trimesh, no MuJoCo) ------------------------------
@dataclass(frozen=True, eq=False)
class RobotFolder:
    """A built robot folder, checked against its ``robot.json``."""

    path: Path
    name: str
    hash: str
    geometry: DeltaGeometry
    identity: dict
    """``robot.json`` as read."""


def load_robot_folder(path: str | os.PathLike) -> RobotFolder:
    """Read a robot folder's identity and check that its model files are the ones it records.

    Raises
    ------
    GeometryError
        If ``robot.json`` is missing, malformed, of another format, edited after the build (its
        hash does not match), or a model file differs from its recorded sha256.
    """
    folder = Path(path)
    if not (folder / IDENTITY_FILE).is_file():
        raise GeometryError(f"{folder}: not a robot folder (no {IDENTITY_FILE}; build one with 'deltasim model --geometry ROBOT.json --out DIR')")
    try:
        identity = json.loads(read_capped(folder / IDENTITY_FILE, MAX_DESCRIPTION_BYTES, IDENTITY_FILE, GeometryError).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GeometryError(f"{folder / IDENTITY_FILE}: not valid JSON: {exc}") from None
    except RecursionError:
        raise GeometryError(f"{folder / IDENTITY_FILE}: nested too deeply to be a robot identity") from None
    if not isinstance(identity, dict) or identity.get("format") != FOLDER_FORMAT:
        raise GeometryError(f"{folder / IDENTITY_FILE}: not a {FOLDER_FORMAT} identity file")
    try:
        recorded, computed = identity["hash"], identity_hash(identity)
        files = identity["files"]
        geometry = DeltaGeometry.from_dict(identity["geometry"])
    except (KeyError, TypeError, ValueError) as exc:
        raise GeometryError(f"{folder / IDENTITY_FILE}: malformed: {exc}") from None
    if recorded != computed:
        raise GeometryError(f"{folder / IDENTITY_FILE} was edited after the build (hash {computed} != recorded {recorded}): rebuild the folder with 'deltasim model'")
    for name in FOLDER_FILES:
        file = folder / name
        if not file.is_file():
            raise GeometryError(f"{folder}: {name} is missing: rebuild the folder with 'deltasim model'")
        with user_file(file, "read"):
            digest = _sha256(file.read_bytes())
        if digest != files.get(name):
            raise GeometryError(f"{file} differs from what {IDENTITY_FILE} records: rebuild the folder with 'deltasim model'")
    return RobotFolder(folder, str(identity["name"]), str(recorded), geometry, identity)


@functools.lru_cache(maxsize=16)
def _cached_folder(path: str, mtime_ns: int) -> RobotFolder:
    return load_robot_folder(path)


def robot_folder(path: str | os.PathLike | None = None) -> RobotFolder:
    """The robot folder at `path` (None: the authors' delta shipped with deltasim), read and checked
    once per process while ``robot.json`` is unchanged."""
    from deltasim.resources import model_dir

    folder = Path(model_dir() if path is None else path)
    identity = folder / IDENTITY_FILE
    try:
        mtime = identity.stat().st_mtime_ns
    except OSError:
        mtime = 0  # load_robot_folder says what is wrong
    return _cached_folder(str(folder), mtime)


def is_authors_robot(folder: RobotFolder) -> bool:
    """True for the authors' prototype (the robot the authors' θ was identified on)."""
    return folder.hash == robot_folder(None).hash


def robot_of_run(metadata: Any, robot_dir: str | os.PathLike | None = None, where: str = "log") -> RobotFolder:
    """The robot a logged run was made on, from its metadata's ``robot`` record (name, hash, path).

    With `robot_dir` given, that folder, which must be the recorded robot. Without it, the folder
    the log names, checked against its hash; logs that name no folder (the authors' delta, or
    written before robots were recorded) are the authors' delta.

    Raises
    ------
    LogError
        If the log's robot is not where it names, or has changed, or `robot_dir` is another robot.
    """
    recorded = metadata.get("robot") if isinstance(metadata, dict) else None
    recorded = recorded if isinstance(recorded, dict) else {}
    name, digest, path = recorded.get("name", "?"), recorded.get("hash"), recorded.get("path")
    if robot_dir is not None:
        folder = robot_folder(robot_dir)
        if digest is not None and folder.hash != digest:
            raise LogError(f"{where} was made on robot {name!r} (hash {digest[:12]}), not on {folder.name!r} in {robot_dir}")
        return folder
    if path is None:
        shipped = robot_folder(None)
        if digest is not None and digest != shipped.hash:
            raise LogError(f"{where} was made on robot {name!r} (hash {digest[:12]}), which it does not locate: pass --robot DIR")
        return shipped
    try:
        folder = robot_folder(path)
    except (GeometryError, OSError) as exc:
        raise LogError(f"{where} was made on robot {name!r} in {path}, which cannot be read ({str(exc).splitlines()[0]}): "
                       "pass --robot DIR") from None
    if digest is not None and folder.hash != digest:
        raise LogError(f"{where} was made on robot {name!r} in {path}, which has changed since (hash {folder.hash[:12]}, "
                       f"the log's {digest[:12]}): pass --robot DIR")
    return folder


# -- the README -----------------------------------------------------------------------------------
def _mm(v: float) -> str:
    return f"{v * 1e3:.1f} mm"


def _pos_mm(p) -> str:
    return "(" + ", ".join(f"{c * 1e3:.1f}" for c in p) + ") mm"


def _g(v: float, digits: int = 5) -> str:
    s = f"{v:.{digits}g}"
    return "0" if s in ("-0", "0") else s


def readme_text(description: RobotDescription, identity: dict, links: dict[str, MassProperties], lumped: LumpedParameters,
                holding: HoldingTorque, envelope: WorkspaceEnvelope) -> str:
    """The robot folder's README: what it holds, every derived number, and the model's conventions."""
    g = description.geometry
    name = description.name
    lines: list[str] = []
    add = lines.append
    add(f"# Robot `{name}` (`delta.xml`, `scene.xml`, `assets/`, `robot.json`)")
    add("")
    add(f"Generated by deltasim (`deltasim model`, `deltasim.robot.write_robot_folder`) from {description.origin}; do not")
    add("edit by hand: edit the description and rebuild (the same description always gives the same bytes).")
    add("`robot.json` is the folder's machine-readable identity (the resolved geometry, the links' mass properties, the")
    add("lumped parameters, the source description and the sha256 of every model file); its hash is")
    add(f"`{identity['hash']}`.")
    if description.links is not None:
        add("")
        add("| link | CAD file | sha256 | volume | mass |")
        add("| --- | --- | --- | --- | --- |")
        for kind, link in description.links.items():
            add(f"| {kind} | `{link.file}` | `{link.sha256[:16]}…` | {_g(link.volume_m3 * 1e6)} cm³ | {_g(link.mass_kg)} kg |")
    add("")
    add("## Dimensions")
    add("| quantity | value |")
    add("| --- | --- |")
    add(f"| R (shoulder axes from the base centre) | {_mm(g.base_radius_m)} |")
    add(f"| r (forearm ends from the platform centre) | {_mm(g.platform_radius_m)} |")
    add(f"| Δr = R − r (the kinematics' radius) | {_mm(g.delta_r_m)} |")
    add(f"| L_a (arm: shoulder axis to elbow) | {_mm(g.arm_length_m)} |")
    add(f"| L_b (forearm: ball centre to ball centre) | {_mm(g.forearm_length_m)} |")
    add(f"| φ_i (chain angles) | {', '.join(f'{a:g}°' for a in g.chain_angles_deg)} |")
    add(f"| parallelogram width | {_mm(g.parallelogram_width_m)} |")
    add(f"| classic parameterisation: base and platform triangle sides f, e | f = 2√3 R = {_mm(2 * math.sqrt(3) * g.base_radius_m)}, e = 2√3 r = {_mm(2 * math.sqrt(3) * g.platform_radius_m)} |")
    add(f"| home (keyframe `home`) | {_pos_mm(g.home_position_m)} |")
    add(f"| base frame Σ above the floor | {_mm(g.base_height_m)} |")
    add("")
    add("## Drive")
    add("| quantity | value |")
    add("| --- | --- |")
    add(f"| motor inertia I_m (motor shaft) | {_g(g.motor_inertia_kgm2)} kg·m² |")
    add(f"| gear ratio N | {_g(g.gear_ratio)} |")
    add(f"| reflected to the shoulder, N² I_m (MuJoCo `armature`) | {_g(g.reflected_motor_inertia_kgm2)} kg·m² |")
    add(f"| viscous friction at the shoulder (MuJoCo `damping`) | {_g(g.joint_damping_nms)} N·m·s/rad |")
    add(f"| mechanical stops: shoulders (α, MuJoCo `range`) | {g.shoulder_range_deg[0]:g}° to {g.shoulder_range_deg[1]:g}° |")
    add(f"| mechanical stops: rod ball joints' cone about the arm's z axis | {g.ball_cone_deg:g}° |")
    add("")
    add("Every torque deltasim reports is the shoulder's (after the gearbox); the motor's is τ / N.")
    add("")
    add("## Links")
    add("Mass properties in each link's body frame (arm: x to the elbow, y along the hinge; rod: z from the elbow ball to the")
    add("platform ball; platform: parallel to Σ at the centre of its ball plane), from the meshes' volume integrals at the")
    add("link's mass; written as explicit `<inertial>` elements.")
    add("")
    add("| link | mass | centre of mass | inertia about the COM: ixx, iyy, izz, ixy, ixz, iyz |")
    add("| --- | --- | --- | --- |")
    for kind, label in (("arm", "arm (each)"), ("rod", "rod (each; two per forearm)"), ("platform", "platform")):
        p = links[kind]
        add(f"| {label} | {_g(p.mass_kg)} kg | {_pos_mm(p.com_m)} | {', '.join(_g(v, 4) for v in p.inertia_kgm2)} kg·m² |")
    add("")
    add("## Lumped parameters (eq. 14–15, 20)")
    add("| parameter | value |")
    add("| --- | --- |")
    add(f"| θ1 = N² I_m + I_arm + m_b L_a² (inertia one motor sees) | {_g(lumped.arm_inertia_kgm2)} kg·m² |")
    add(f"| θ5 = (m_a c_a + m_b L_a) g (arm gravity torque at α = 0) | {_g(lumped.arm_gravity_moment_nm)} N·m |")
    add(f"| m_mp + 3 m_b (platform with the rods' lower halves) | {_g(lumped.platform_effective_mass_kg)} kg |")
    add(f"| m_b (half a forearm, lumped at each end) | {_g(lumped.forearm_end_mass_kg)} kg |")
    add("")
    arm = links["arm"]
    rod = links["rod"]
    add("The physical model (`deltasim.dynamics.PhysicalModel`) takes the arm's centre of mass on the shoulder–elbow line and")
    add("each rod's at its middle. Here the arm's lies "
        f"{_g(abs(arm.com_m[2]) * 1e3, 3)} mm off that line (an unmodelled gravity torque of at most "
        f"{_g(arm.mass_kg * GRAVITY_M_S2 * abs(arm.com_m[2]), 3)} N·m) and the rod's "
        f"{_g(abs(rod.com_m[2] - g.forearm_length_m / 2) * 1e3, 3)} mm from its middle.")
    add("It also lumps each rod as half its mass at each end, which over-counts a rod's kinetic energy by (m/12)|v₁ − v₂|²;")
    add(f"the rods' share of θ1, m_rod L_a² / (3 θ1), is {100 * rod.mass_kg * g.arm_length_m**2 / (3 * lumped.arm_inertia_kgm2):.2g} %, and θ1 identified from a run's")
    add("log comes out low by about 1.6–1.8 times that (measured on three robots, `tests/test_robot_dynamics.py`).")
    add("")
    home_alpha = np.degrees(DeltaKinematics(g).inverse(np.array(g.home_position_m)))
    add("## At home")
    add(f"α = ({', '.join(f'{a:.2f}' for a in home_alpha)})°; the rods lean "
        f"({', '.join(f'{a:.1f}' for a in ball_angles_deg(g, np.array(g.home_position_m)))})° from their arms' z axes (cone {g.ball_cone_deg:g}°).")
    add("")
    add(f"Holding torque, MuJoCo's static balance of this model (gravity, the six loop constraints, the motors) at {_pos_mm(holding.position_m)}:")
    add(f"τ = ({', '.join(f'{t:.4f}' for t in holding.torque_nm)}) N·m at the shoulders"
        + (f", ({', '.join(f'{t / g.gear_ratio:.4g}' for t in holding.torque_nm)}) N·m at the motors." if g.gear_ratio != 1.0 else "."))
    add("")
    add("## Workspace envelope")
    add("Poses the kinematics accepts (`deltasim.kinematics.DeltaKinematics.check`): reachable by every chain, below the base")
    add(f"plane, every chain's margin at least {DEFAULT_MIN_CHAIN_MARGIN:g} (each forearm at least {math.degrees(math.asin(DEFAULT_MIN_CHAIN_MARGIN)):.1f}° out of the plane of")
    add(f"its arm and hinge axis) and the Jacobian's condition number at most {envelope.max_condition:g}.")
    add("")
    add(f"- On the axis (x = y = 0): z from {_mm(envelope.axis_z_m[0])} to {_mm(envelope.axis_z_m[1])}.")
    add("- Radius of the disk about the axis that is all workspace, by height:")
    add("")
    add("| z | radius |")
    add("| --- | --- |")
    for z, r in envelope.radii_m:
        add(f"| {_mm(z)} | {_mm(r)} |")
    add("")
    add(f"Nearest poses where the workspace ends, seen from home ({SINGULARITY_DIRECTIONS} directions), one per cause:")
    add("")
    add("| pose | distance from home | what ends it |")
    add("| --- | --- | --- |")
    for s in envelope.singular:
        add(f"| {_pos_mm(s.position_m)} | {_mm(s.distance_m)} | {s.reason} |")
    add("")
    add(_CONVENTIONS.format(base_height=_mm(g.base_height_m), home=_pos_mm(g.home_position_m)).rstrip("\n"))
    if description.notes_md.strip():
        add("")
        add(description.notes_md.strip("\n"))
    return "\n".join(lines) + "\n"


_CONVENTIONS = """## Frames
- The body `base` *is* the paper's base frame Σ (Section 2.1): origin at the centre of the fixed
  platform, **z along gravity**, rotated π about MuJoCo's world x and lifted {base_height} above the floor.
  Every body below it is written directly in Σ.
- Arm *i*'s frame: x from the shoulder axis to the elbow, y along the hinge axis, z down; its hinge
  `shoulder{{i}}` has axis −y so that **qpos = α_i, positive downward** (the paper's convention).
- The platform is a free body whose frame is parallel to Σ at home; `framepos`/`framequat` sensors
  report it relative to the `base_origin` site, i.e. directly in Σ.

## Default classes
`delta` (every robot element: no contacts, the equality softness, sites), `visual` (mesh geoms in
group 2), `shoulder`, `rod_ball`, `motor`. There is no `collision` class: contacts are off for the
whole robot (the links of a delta never touch inside its workspace, and contact detection would
only cost time), so every geom is visual.

## Joints, actuators, sensors
- `shoulder{{1,2,3}}`: hinges, armature = N² I_m, damping = the shoulder's viscous friction, `range` =
  the mechanical stops (a stop only adds a constraint while a joint is at it).
- `rod{{i}}{{a,b}}_ball`: ball joints at the elbow bar, their `range` the cone the rods may lean in;
  damping 1e-4 N·m·s/rad only damps the rods' free spin about their own axis.
- `platform`: free joint; six `connect` equalities `loop{{i}}{{a,b}}` tie each rod end to its platform site.
- `motor{{i}}`: torque motors with gear −1, so **ctrl is the shoulder torque, positive when it lifts
  the arm** (the sign of the authors' θ model).
- Sensors: `alpha{{i}}` (jointpos), `alpha{{i}}_dot` (jointvel), `torque{{i}}` (actuatorfrc),
  `platform_position` and `platform_orientation` (in Σ).
- Keyframe `home`: platform at {home}, every loop closed exactly (error < 1e-9 m).

## Solver choices
- Timestep 1 ms (= the 1 kHz control period, no substeps), Newton solver, `implicitfast`
  integrator, 50 iterations, tolerance 1e-10. Contacts are off (all `contype = conaffinity = 0`).
- Equality softness `solref = "0.002 1"` (time constant twice the timestep, critically damped) and
  `solimp = "0.9999 0.9999 0.001 0.5 2"`. MuJoCo's default (0.02 s, impedance 0.9–0.95) lets the
  loops open by millimetres under the platform's weight; MuJoCo's docs recommend a time constant of
  at least twice the timestep for stability, which is exactly what is used.
"""
