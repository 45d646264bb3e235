"""A delta that cannot work is refused before anything is built: plausible sizes, a workspace below
the base, a home pose inside it, within the shoulders' stops and the rods' ball cones."""

from __future__ import annotations

import dataclasses

import numpy as np

from deltasim.errors import GeometryError, WorkspaceError
from deltasim.geometry import DeltaGeometry
from deltasim.kinematics import DeltaKinematics, format_mm
from deltasim.robot.workspace import axis_range_m, no_workspace_message, passing_home_hint

LENGTH_RANGE_M = (0.001, 10.0)
"""Dimensions outside this range are a wrong unit, not a delta."""


MAX_LINK_MASS_KG = 1000.0


GEAR_RATIO_RANGE = (0.01, 10000.0)
"""Motor turns per shoulder turn: gearheads and harmonic drives reach a few hundred; outside this a
wrong value is likelier than a drive (the shoulder sees N² times the motor's inertia)."""


DIMENSION_FIELDS = ("base_radius_m", "platform_radius_m", "arm_length_m", "forearm_length_m", "parallelogram_width_m")


SHAPE_LENGTH_FIELDS = ("base_height_m", "rod_radius_m", "platform_thickness_m", "arm_section_m")
"""The other lengths of a description (the generated shapes, where the base hangs): the same range."""


MASS_FIELDS = ("arm_mass_kg", "rod_mass_kg", "platform_mass_kg")


def check_plausible(fields: dict) -> None:
    """Refuse lengths outside `LENGTH_RANGE_M`, links over `MAX_LINK_MASS_KG` and gear ratios outside
    `GEAR_RATIO_RANGE`, naming the field, its value, its unit and the range."""
    lo, hi = LENGTH_RANGE_M
    for name in (*DIMENSION_FIELDS, *SHAPE_LENGTH_FIELDS):
        raw = fields.get(name)
        for value in (raw if isinstance(raw, tuple | list) else (raw,)):
            if isinstance(value, int | float) and not isinstance(value, bool) and value > 0 and not lo <= value <= hi:
                raise GeometryError(f"geometry: {name} = {value:g} m is outside {lo:g}-{hi:g} m: is the unit right "
                                    "(lengths are in metres)?")
    for name in MASS_FIELDS:
        value = fields.get(name)
        if isinstance(value, int | float) and value > MAX_LINK_MASS_KG:
            raise GeometryError(f"geometry: {name} = {value:g} kg is more than {MAX_LINK_MASS_KG:g} kg: is the unit right?")
    ratio = fields.get("gear_ratio")
    glo, ghi = GEAR_RATIO_RANGE
    if isinstance(ratio, int | float) and not isinstance(ratio, bool) and ratio > 0 and not glo <= ratio <= ghi:
        raise GeometryError(f"geometry: gear_ratio = {ratio:g} is outside {glo:g}-{ghi:g} (motor turns per shoulder turn; "
                            "the shoulder sees its square times the motor's inertia)")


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
    check_plausible(dataclasses.asdict(g))
    kin = DeltaKinematics(g)
    span = axis_range_m(g, kin)
    if span is None:
        raise GeometryError(no_workspace_message(g))
    home = np.array(g.home_position_m)
    try:
        alpha = kin.inverse(home, check=True)
    except WorkspaceError as exc:
        raise GeometryError(f"home pose {format_mm(home)} cannot be the home: {exc} "
                            f"(on the axis the robot works from z = {span[0] * 1e3:.1f} to {span[1] * 1e3:.1f} mm){passing_home_hint(g, kin)}") from None
    lo, hi = g.shoulder_range_deg
    for i, a in enumerate(np.degrees(alpha)):
        if not lo <= a <= hi:
            raise GeometryError(f"home pose {format_mm(home)} cannot be the home: shoulder {i + 1} is at {a:.1f} deg there, "
                                f"outside its mechanical stops [{lo:g}, {hi:g}] deg (shoulder_range_deg){passing_home_hint(g, kin)}")
    for i, angle in enumerate(ball_angles_deg(g, home, kin)):
        if angle > g.ball_cone_deg:
            raise GeometryError(f"home pose {format_mm(home)} cannot be the home: chain {i + 1}'s rods lean {angle:.1f} deg from the arm's "
                                f"z axis there, outside their ball joints' {g.ball_cone_deg:g} deg cone (ball_cone_deg){passing_home_hint(g, kin)}")


def ball_angles_deg(g: DeltaGeometry, position_m: np.ndarray, kinematics: DeltaKinematics | None = None) -> np.ndarray:
    """Angle (deg) of each chain's rods from its arm's z axis at platform position p: what the
    rod ball joints' cone (`DeltaGeometry.ball_cone_deg`) limits; shape (3,) (`DeltaKinematics.rod_angles_rad`)."""
    kin = kinematics or DeltaKinematics(g)
    return np.degrees(kin.rod_angles_rad(np.asarray(position_m, float)))
