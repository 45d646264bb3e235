"""A robot description (a JSON file, ``docs/robots.md``): what a delta is, read and checked.

Its `DeltaGeometry` fields, or CAD meshes for the arm, the forearm rod and the platform with the
points that place them (`deltasim.cad`, build time only). `load_description` reads and checks
one; the checks are `deltasim.robot.checks`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from deltasim.config import read_capped
from deltasim.errors import GeometryError
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry
from deltasim.robot.checks import DIMENSION_FIELDS, MASS_FIELDS, check_plausible, validate_geometry
from deltasim.robot.links import LinkSpec, parse_links
from deltasim.robot.workspace import derived_home_m

if TYPE_CHECKING:  # build time only: trimesh
    from deltasim.cad import PlacedLink


DESCRIPTION_FORMAT = "deltasim-robot-description/1"
"""The ``format`` of a description file."""


MAX_DESCRIPTION_BYTES = 2**20
"""Largest description or ``robot.json`` read (1 MiB), checked before reading."""


MAX_NOTES_BYTES = 256 * 2**10


DEFAULT_TOLERANCE_MM = 0.5
"""How far declared points may disagree with each other and with their meshes, by default."""


NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


DEFAULT_CHAIN_ANGLES_DEG = (0.0, 120.0, 240.0)


REQUIRED_FIELDS = (*DIMENSION_FIELDS, *MASS_FIELDS, "motor_inertia_kgm2")
"""What a dimensions description must state (the rest has defaults: `docs/robots.md`)."""


FROM_MESHES = ("platform_radius_m", "arm_length_m", "forearm_length_m", "parallelogram_width_m", *MASS_FIELDS,
               "arm_section_m", "rod_radius_m", "platform_thickness_m")
"""Fields a CAD description must not state: its meshes and their points give them."""


MESH_KEYS = ("file", "unit", "mass_kg", "density_kg_m3")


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
    link_specs: dict[str, LinkSpec] | None = None
    """A dimensions description's stated link mass properties (its ``links`` section:
    `deltasim.robot.links`), their own masses resolved; None: the generated shapes' at the geometry's masses."""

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
    unknown = sorted(set(document) - {"format", "name", "notes", "geometry", "meshes", "links"})
    if unknown:
        raise GeometryError(f"unknown key(s) {unknown}; valid: format, name, notes, geometry, meshes, links (and '_' comments)")
    if "meshes" in document and "links" in document:
        raise GeometryError("'links' is for a dimensions description: a CAD description's masses and inertias come from its meshes")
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
    link_specs = None
    if "links" not in document and "meshes" not in document:
        missing = [f for f in REQUIRED_FIELDS if f not in fields]
        if missing:
            raise GeometryError(f"geometry: missing {missing} (a description states every dimension, mass and the motor inertia: docs/robots.md)")
    elif "links" in document:
        link_specs = {}
        for kind, spec in parse_links(document["links"]).items():
            key = f"{kind}_mass_kg"
            if spec.mass_kg is not None and key in fields:
                raise GeometryError(f"geometry.{key} and links.{kind}.mass_kg both state the {kind}'s own mass: give it once")
            own = spec.mass_kg if spec.mass_kg is not None else float(fields.get(key, 0.0))
            link_specs[kind] = dataclasses.replace(spec, mass_kg=own)
            fields[key] = float(f"{link_specs[kind].total_mass_kg:.12g}")  # what the geometry records: the link's whole mass
        missing = [f for f in REQUIRED_FIELDS if f not in fields]
        if missing:
            raise GeometryError(f"geometry: missing {missing} (a description states every dimension, each link's mass (here or in "
                                "'links') and the motor inertia: docs/robots.md)")
    check_plausible(fields)
    fields.setdefault("base_height_m", max(1.0, round(fields["arm_length_m"] + fields["forearm_length_m"] + 0.1, 1)))
    geometry = DeltaGeometry.from_dict(fields)
    if "home_position_m" not in fields:  # (the authors' home until then: any pose below the base passes DeltaGeometry)
        geometry = dataclasses.replace(geometry, home_position_m=derived_home_m(geometry))
    validate_geometry(geometry)
    origin = "a CAD description (link meshes placed by their declared points)" if links is not None else "a dimensions description"
    return RobotDescription(name, geometry, links, notes, document, origin, link_specs)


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
