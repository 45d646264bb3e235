"""CAD link meshes: read one STL/OBJ per link, check it, and place it in its link frame (build time only).

A robot description (`deltasim.robot`, ``docs/robots.md``) may give the arm, the forearm rod and
the platform as CAD exports, each in its own CAD frame and unit, with the points that place it:

* arm: two points on the shoulder axis and the two elbow ball centres (where the rods hang);
* rod: its two ball centres, the elbow end first;
* platform: its six ball centres, two per chain, chain 1, 2, 3 (whatever their angles φ_i).

From those points come the link frames the generated model uses (`deltasim.modelgen`: the arm's
x from the shoulder axis to the elbow and y along the hinge, the rod's z from ball to ball, the
platform's frame parallel to Σ at the centre of its ball-centre plane) and the kinematic dimensions
L_a, L_b, r, the parallelogram width and the chain angles. Each mesh is moved into its link frame,
scaled to metres, and checked: closed (watertight, consistently wound, positive volume) so that its
volume integrals are its mass properties, and agreeing with its declared points (each point inside
the mesh's extent grown by the tolerance; the mesh not more than `SPAN_FACTOR` times as large as
its points are apart). Any defect is a one-line `GeometryError` naming the file.

Only the build imports this module (and trimesh); run time reads the robot folder's ``robot.json``.
"""

from __future__ import annotations

import hashlib
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.config import read_capped
from deltasim.errors import GeometryError
from deltasim.interrupts import interrupts_deferred

with interrupts_deferred():  # trimesh's optional imports catch BaseException: a Ctrl-C must not vanish in them
    import trimesh

MAX_MESH_BYTES = 64 * 2**20
"""Largest mesh file read (64 MiB, about 1.3 million triangles in binary STL): checked before reading."""
MAX_MESH_FACES = 2_000_000
"""Largest triangle count accepted once loaded."""
MESH_SUFFIXES = {".stl": "stl", ".obj": "obj"}
UNITS_M = {"m": 1.0, "mm": 1e-3}
"""Units a mesh and its declared points may be written in, with their size in metres."""
SPAN_FACTOR = 3.0
"""A mesh larger than this many times the distance spanned by its declared points belongs to
other points (or another unit): rejected."""
DENSITY_RANGE_KG_M3 = (1.0, 30000.0)
"""Apparent densities (mass / mesh volume) outside this range mean a wrong unit or mass (the
densest metals are about 22600 kg/m³; foams about 20)."""
LINKS = ("arm", "rod", "platform")
POINT_COUNTS = {"arm": {"shoulder_axis": 2, "elbow_balls": 2}, "rod": {"balls": 2}, "platform": {"balls": 6}}
"""The points each link declares, and how many."""


@dataclass(frozen=True, eq=False)
class LinkSource:
    """What a description says about one CAD link (points in the file's own frame and unit)."""

    kind: str
    file: str
    """The path as written in the description (relative to it)."""
    path: Path
    unit: str
    mass_kg: float | None
    density_kg_m3: float | None
    points: dict[str, np.ndarray]


@dataclass(frozen=True, eq=False)
class PlacedLink:
    """One CAD link moved into its link frame, in metres, with its mass."""

    kind: str
    file: str
    sha256: str
    """Of the file's bytes as read."""
    mesh: trimesh.Trimesh
    mass_kg: float
    volume_m3: float


@dataclass(frozen=True)
class CadDimensions:
    """The kinematic dimensions the declared points give, and the shape fields of `DeltaGeometry`
    measured on the placed meshes (SI)."""

    arm_length_m: float
    forearm_length_m: float
    platform_radius_m: float
    parallelogram_width_m: float
    arm_section_m: tuple[float, float]
    rod_radius_m: float
    platform_thickness_m: float


# -- reading -----------------------------------------------------------------------------------
def read_mesh(source: LinkSource) -> tuple[trimesh.Trimesh, str]:
    """Load `source`'s file (size capped before reading) as one closed mesh in its own frame and
    unit; returns the mesh and the sha256 of the bytes read."""
    name = source.file
    suffix = source.path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise GeometryError(f"{name}: a mesh must be an STL or OBJ file (.stl, .obj), got {suffix or 'no suffix'!r}")
    data = read_capped(source.path, MAX_MESH_BYTES, "mesh", GeometryError)
    if suffix == ".stl":
        _check_stl_size(name, data)
    try:
        with interrupts_deferred():  # trimesh imports optional parsers lazily, inside `except BaseException`
            mesh = trimesh.load(io.BytesIO(data), file_type=MESH_SUFFIXES[suffix], force="mesh", process=True)
    except ImportError as exc:  # trimesh reached for an optional module: the file is not the format it says
        raise GeometryError(f"{name}: cannot be read as {suffix[1:].upper()}: not a {suffix[1:].upper()} file trimesh can read "
                            f"without the optional module {exc.name or ''}".rstrip()) from None
    except Exception as exc:  # a third-party parser: any failure means the file is not a mesh it can read
        raise GeometryError(f"{name}: cannot be read as {suffix[1:].upper()}: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise GeometryError(f"{name}: holds no triangles (or only degenerate ones: every triangle of zero area)")
    if len(mesh.faces) > MAX_MESH_FACES:
        raise GeometryError(f"{name}: {len(mesh.faces)} triangles, more than the {MAX_MESH_FACES} a mesh may have")
    if not np.all(np.isfinite(mesh.vertices)):
        raise GeometryError(f"{name}: has non-finite vertex coordinates")
    check_closed(mesh, name)
    return mesh, hashlib.sha256(data).hexdigest()


def _check_stl_size(name: str, data: bytes) -> None:
    """A binary STL (not starting with ``solid``) must be 84 + 50 × its triangle count bytes long: a
    file that says otherwise is cut or padded, and trimesh would fall back to its ASCII parser."""
    import struct

    if data[:5].lower() == b"solid" or len(data) < 84:
        if len(data) < 84 and data[:5].lower() != b"solid":
            raise GeometryError(f"{name}: {len(data)} bytes: too short for a binary STL (84-byte header) and not ASCII STL")
        return
    (count,) = struct.unpack_from("<I", data, 80)
    expected = 84 + 50 * count
    if len(data) != expected:
        raise GeometryError(f"{name}: a binary STL whose header says {count} triangles ({expected} bytes) but the file has "
                            f"{len(data)} bytes: it is cut or padded; export it again")


def check_closed(mesh: trimesh.Trimesh, name: str) -> None:
    """Refuse a mesh whose volume integrals are not its mass properties: open, inconsistently
    wound or inside out."""
    extent = float(np.max(mesh.extents)) if len(mesh.vertices) else 0.0
    flat = int(np.sum(mesh.area_faces <= 1e-12 * max(extent, 1e-300) ** 2))
    if flat:
        raise GeometryError(f"{name}: {flat} of its {len(mesh.faces)} triangles are degenerate (zero area: repeated or collinear "
                            "vertices): mass properties need a closed surface of proper triangles")
    if not mesh.is_watertight:
        _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
        open_edges, shared = int(np.sum(counts == 1)), int(np.sum(counts > 2))
        if open_edges:
            why = f"{open_edges} open edges"
        elif shared:
            why = f"{shared} edges shared by more than two triangles: not a manifold surface"
        else:
            why = "degenerate triangles (zero area or repeated vertices)"
        raise GeometryError(f"{name}: not watertight ({why}): mass properties need a closed surface")
    if not mesh.is_winding_consistent:
        raise GeometryError(f"{name}: its faces are not consistently oriented: mass properties need a consistently wound surface")
    if not mesh.volume > 0:
        raise GeometryError(f"{name}: inside out (volume {mesh.volume:.3g}: its faces point inwards); re-export it with outward normals")


# -- link frames from declared points -----------------------------------------------------------
def _unit(v: np.ndarray, what: str, tolerance_m: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not n > tolerance_m:
        raise GeometryError(f"{what} ({n * 1e3:.3g} mm apart, tolerance {tolerance_m * 1e3:g} mm)")
    return v / n


def arm_frame(source: LinkSource, tolerance_m: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(origin, rotation CAD ← link, L_a, width) of the arm from its shoulder axis and elbow balls (m).

    The link frame's origin is the foot of the perpendicular from the elbow balls' midpoint onto
    the shoulder axis; x points to that midpoint, y along the axis from its first point to its
    second, z = x × y (the side that faces down, along gravity, when the arm is horizontal).
    """
    scale = UNITS_M[source.unit]
    s0, s1 = source.points["shoulder_axis"] * scale
    e0, e1 = source.points["elbow_balls"] * scale
    name = source.file
    y = _unit(s1 - s0, f"{name}: the two shoulder_axis points coincide", tolerance_m)
    mid = 0.5 * (e0 + e1)
    origin = s0 + float(np.dot(mid - s0, y)) * y
    x = _unit(mid - origin, f"{name}: the elbow balls' midpoint lies on the shoulder axis", tolerance_m)
    z = np.cross(x, y)
    across = e1 - e0
    width = abs(float(np.dot(across, y)))
    skew = float(np.linalg.norm(across - np.dot(across, y) * y))
    if skew > tolerance_m:
        raise GeometryError(f"{name}: the line through the elbow balls is not parallel to the shoulder axis "
                            f"(off by {skew * 1e3:.3g} mm over the width, tolerance {tolerance_m * 1e3:g} mm): the forearm would not be a parallelogram")
    if not width > tolerance_m:
        raise GeometryError(f"{name}: the two elbow balls coincide ({width * 1e3:.3g} mm apart): a forearm needs two rods side by side")
    return origin, np.column_stack([x, y, z]), float(np.linalg.norm(mid - origin)), width


def rod_frame(source: LinkSource, tolerance_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(origin, rotation CAD ← link, L_b) of a rod: origin at the elbow ball, z towards the platform ball."""
    scale = UNITS_M[source.unit]
    b0, b1 = source.points["balls"] * scale
    z = _unit(b1 - b0, f"{source.file}: the rod's two ball centres coincide", tolerance_m)
    # Any x perpendicular to the axis (the rod spins freely on its balls): the CAD axis least along z.
    e = np.eye(3)[int(np.argmin(np.abs(z)))]
    x = e - np.dot(e, z) * z
    x /= np.linalg.norm(x)
    return b0, np.column_stack([x, np.cross(z, x), z]), float(np.linalg.norm(b1 - b0))


def _circumcentre(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    u, v = a - c, b - c
    w = np.cross(u, v)
    return c + np.cross(np.dot(u, u) * v - np.dot(v, v) * u, w) / (2.0 * np.dot(w, w))


def platform_frame(source: LinkSource, chain_angles_deg, tolerance_m: float) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """(origin, rotation CAD ← link, r, widths (3,)) of the platform from its six ball centres (m).

    The pairs' midpoints lie on a circle: its centre is the origin, its radius r, its normal z
    (down, along gravity) the side from which the chains, in their order, turn as their angles
    φ_i do (counter-clockwise about z where the angles increase: 0, 120, 240; clockwise where
    they decrease: 0, 240, 120), and x is turned so that chain 1's midpoint lies at φ_1. The
    other chains must lie at their φ_i, each pair across its radius (parallel to its shoulder
    axis) and in the plane, all within the tolerance. So the chains are listed as a dimensions
    description numbers them, in any order of angles.
    """
    name = source.file
    balls = source.points["balls"] * UNITS_M[source.unit]
    pairs = balls.reshape(3, 2, 3)
    mids = pairs.mean(axis=1)
    normal = np.cross(mids[1] - mids[0], mids[2] - mids[0])
    scale = max(float(np.linalg.norm(mids[1] - mids[0])), float(np.linalg.norm(mids[2] - mids[0])), tolerance_m)
    if not np.linalg.norm(normal) > tolerance_m * scale:
        raise GeometryError(f"{name}: the three ball pairs' midpoints are in a line: they do not place a platform")
    phi = np.radians(np.asarray(chain_angles_deg, float))
    turn = float(np.sum(np.sin(np.roll(phi, -1) - phi)))  # > 0: the chains' angles go counter-clockwise about Σ's z
    z = (normal if turn >= 0 else -normal) / np.linalg.norm(normal)
    centre = _circumcentre(*mids)
    radius = float(np.linalg.norm(mids[0] - centre))
    if not radius > tolerance_m:
        raise GeometryError(f"{name}: the ball pairs' midpoints coincide: the platform radius r would be 0")
    u1 = (mids[0] - centre) / radius
    v1 = np.cross(z, u1)
    x = math.cos(phi[0]) * u1 - math.sin(phi[0]) * v1
    y = np.cross(z, x)
    rot = np.column_stack([x, y, z])
    widths = np.empty(3)
    for i in range(3):
        local = rot.T @ (mids[i] - centre)
        off = (math.degrees(math.atan2(local[1], local[0]) - phi[i]) + 180.0) % 360.0 - 180.0
        if abs(math.radians(off)) * radius > tolerance_m:
            raise GeometryError(f"{name}: chain {i + 1}'s ball pair lies at {math.degrees(phi[i]) + off:.3f} deg, not at its chain angle "
                                f"{math.degrees(phi[i]):g} deg ({abs(math.radians(off)) * radius * 1e3:.3g} mm off, tolerance {tolerance_m * 1e3:g} mm); "
                                "list the pairs chain by chain, chain i's at chain_angles_deg[i]")
        across = rot.T @ (pairs[i, 1] - pairs[i, 0])
        tangent = np.array([-math.sin(phi[i]), math.cos(phi[i]), 0.0])
        widths[i] = abs(float(np.dot(across, tangent)))
        skew = float(np.linalg.norm(across - np.dot(across, tangent) * tangent))
        if skew > tolerance_m:
            raise GeometryError(f"{name}: chain {i + 1}'s two balls are not side by side across its radius, in the platform plane "
                                f"(off by {skew * 1e3:.3g} mm, tolerance {tolerance_m * 1e3:g} mm): the forearm would not be a parallelogram")
    return centre, rot, radius, widths


def _placed(mesh: trimesh.Trimesh, origin: np.ndarray, rot: np.ndarray, scale: float) -> trimesh.Trimesh:
    vertices = (np.asarray(mesh.vertices, float) * scale - origin) @ rot
    return trimesh.Trimesh(vertices=vertices, faces=np.asarray(mesh.faces), process=False)


def check_extent(mesh: trimesh.Trimesh, points_m: dict[str, np.ndarray], name: str, tolerance_m: float) -> None:
    """The declared points must lie inside the placed mesh's extent (grown by the tolerance), and
    the mesh must not be more than `SPAN_FACTOR` times as large as the points are apart."""
    lo, hi = mesh.bounds
    for label, pts in points_m.items():
        for k, p in enumerate(np.atleast_2d(pts)):
            outside = float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi))))
            if outside > tolerance_m:
                raise GeometryError(f"{name}: declared point {label}[{k}] lies {outside * 1e3:.3g} mm outside the mesh's extent "
                                    f"(tolerance {tolerance_m * 1e3:g} mm): the points and the mesh disagree (wrong unit, frame or point?)")
    every = np.vstack([np.atleast_2d(p) for p in points_m.values()])
    span = float(np.max(np.linalg.norm(every[:, None, :] - every[None, :, :], axis=-1)))
    size = float(np.linalg.norm(hi - lo))
    if size > SPAN_FACTOR * span + 2.0 * tolerance_m:
        raise GeometryError(f"{name}: the mesh is {size * 1e3:.4g} mm across but its declared points span only {span * 1e3:.4g} mm "
                            f"(more than {SPAN_FACTOR:g} times): the points and the mesh disagree (wrong unit or points?)")


def _mass(source: LinkSource, volume_m3: float) -> float:
    if source.mass_kg is not None:
        mass = source.mass_kg
        density = mass / volume_m3
    else:
        assert source.density_kg_m3 is not None  # the description gives one of the two
        density = source.density_kg_m3
        mass = density * volume_m3
    lo, hi = DENSITY_RANGE_KG_M3
    if not lo <= density <= hi:
        raise GeometryError(f"{source.file}: {mass:.4g} kg in {volume_m3 * 1e6:.4g} cm³ is a density of {density:.4g} kg/m³, "
                            f"outside {lo:g}-{hi:g}: is the unit ({source.unit}) or the mass right?")
    return float(mass)


def place_links(sources: dict[str, LinkSource], chain_angles_deg, tolerance_m: float) -> tuple[dict[str, PlacedLink], CadDimensions]:
    """Read, check and place the arm, rod and platform meshes; the dimensions their points give.

    Raises
    ------
    GeometryError
        One line naming the file and its defect (unreadable, too large, open, inside out, points
        that contradict the mesh, a forearm that is not a parallelogram, an implausible density).
    """
    arm, rod, plate = sources["arm"], sources["rod"], sources["platform"]
    arm_origin, arm_rot, arm_length, arm_width = arm_frame(arm, tolerance_m)
    rod_origin, rod_rot, rod_length = rod_frame(rod, tolerance_m)
    plate_origin, plate_rot, radius, widths = platform_frame(plate, chain_angles_deg, tolerance_m)
    frames = {"arm": (arm_origin, arm_rot), "rod": (rod_origin, rod_rot), "platform": (plate_origin, plate_rot)}
    placed: dict[str, PlacedLink] = {}
    for kind in LINKS:
        source = sources[kind]
        raw, digest = read_mesh(source)
        origin, rot = frames[kind]
        mesh = _placed(raw, origin, rot, UNITS_M[source.unit])
        declared = {label: (pts * UNITS_M[source.unit] - origin) @ rot for label, pts in source.points.items()}
        if kind == "arm":  # the axis points may be anywhere on the axis: check where the arm crosses it
            declared["shoulder_axis"] = np.zeros((1, 3))
        check_extent(mesh, declared, source.file, tolerance_m)
        volume = float(mesh.volume)
        placed[kind] = PlacedLink(kind, source.file, digest, mesh, _mass(source, volume), volume)
    # across links, once each mesh is known to agree with its own points and unit
    for i, w in enumerate(widths):
        if abs(w - arm_width) > tolerance_m:
            raise GeometryError(f"{plate.file}: chain {i + 1}'s balls are {w * 1e3:.4g} mm apart but the arm's elbow balls "
                                f"({arm.file}) {arm_width * 1e3:.4g} mm (tolerance {tolerance_m * 1e3:g} mm): the forearm would not be a parallelogram")
    width = float(np.mean(np.append(widths, arm_width)))
    arm_lo, arm_hi = placed["arm"].mesh.bounds
    rod_vertices = np.asarray(placed["rod"].mesh.vertices)
    plate_lo, plate_hi = placed["platform"].mesh.bounds
    dims = CadDimensions(
        arm_length_m=arm_length,
        forearm_length_m=rod_length,
        platform_radius_m=radius,
        parallelogram_width_m=width,
        arm_section_m=(float(arm_hi[1] - arm_lo[1]), float(arm_hi[2] - arm_lo[2])),
        rod_radius_m=float(np.max(np.hypot(rod_vertices[:, 0], rod_vertices[:, 1]))),
        # where a payload hangs: the platform's lowest point below its ball plane (z down)
        platform_thickness_m=float(2.0 * plate_hi[2] if plate_hi[2] > 0 else plate_hi[2] - plate_lo[2]),
    )
    return placed, dims
