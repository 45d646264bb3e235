"""DeltaGeometry: the single source of truth for the robot's dimensions and masses.

Frames
------
Everything in deltasim is expressed in the paper's base frame Σ (Section 2.1, Fig. 2): origin at
the centre of the fixed platform, z **along gravity** (downward), chain i's shoulder on the ray at
angle φ_i from x. The arm angle α_i is measured from the base plane and is positive downward.
MuJoCo's world has z up; the MJCF places a `base` body whose frame *is* Σ (rotated by π about the
world x axis, lifted to `base_height_m`), so the robot's bodies are written directly in Σ.

Units: SI inside (m, kg, s, rad). Millimetres and degrees appear only at the user-facing edges.

References
----------
Angel & Viola (2018), Section 2.1 and eq. (10) (Δr = R - r, L_a, L_b, φ_i).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.config import dataclass_kwargs
from deltasim.errors import GeometryError

GRAVITY_M_S2 = 9.81
"""The default gravitational acceleration (MuJoCo's default |g|); a robot states its own in
`DeltaGeometry.gravity_m_s2` (ADAMS' default is 9.80665)."""


@dataclass(frozen=True)
class DeltaGeometry:
    """Dimensions and masses of the delta robot (SI units).

    Defaults are the authors' prototype as recovered from their planner files
    (``deltasim/data/reference/README.md``, "Geometry": Δr = 0.160 m, L_a = 0.265 m,
    L_b = 0.560 m) and masses chosen so that the paper's lumped parameters θ1 and θ5 (eq. 20) match
    the authors' identified vector; ``deltasim/models/delta/README.md`` records the origin of every
    number.
    """

    base_radius_m: float = 0.200
    """R: shoulder axis distance from the base centre. Only R - r is observable in the authors'
    data; R = 0.200 m is a typical value for a delta of this size and leaves room for the motors."""
    platform_radius_m: float = 0.040
    """r: distance of each forearm's lower hinge line from the platform centre (R - r = 0.160 m)."""
    arm_length_m: float = 0.265
    """L_a: shoulder axis to elbow axis."""
    forearm_length_m: float = 0.560
    """L_b: rod length, ball centre to ball centre."""
    chain_angles_deg: tuple[float, float, float] = (0.0, 120.0, 240.0)
    """φ_i: angle of chain i's shoulder about the base z axis."""
    parallelogram_width_m: float = 0.060
    """Distance between the two rods of one forearm (the parallelogram's short side)."""

    arm_mass_kg: float = 0.0858
    """m_a: one arm's mass (beam + elbow bar); chosen with the rod mass so that θ5 = 0.2534 N·m."""
    rod_mass_kg: float = 0.045
    """Mass of one forearm rod (a forearm has two); a 8 mm carbon rod of 0.56 m. May be 0 (a
    massless rod: `deltasim.robot.links` says how MuJoCo is given one)."""
    platform_mass_kg: float = 1.865
    """m_mp: mobile platform mass; with the rods' platform-side halves it makes 2.0 kg, which gives
    the authors' holding torque at home (1.95 N·m) and RMS gravity torques of 2.1-2.8 N·m along T3."""
    motor_inertia_kgm2: float = 0.0632
    """I_m: inertia of the motor's rotor and gearbox input, on the motor shaft; the shoulder sees
    N² I_m (`reflected_motor_inertia_kgm2`, MuJoCo's `armature`). The authors' drive is described
    shoulder-side (N = 1), chosen so that θ1 = N² I_m + I_arm + m_b L_a² = 0.0693 kg·m²."""
    gear_ratio: float = 1.0
    """N: motor turns per shoulder turn (> 0). It reflects the rotor inertia to the shoulder as
    N² I_m; every torque in deltasim (controller output, logs, the MJCF's ctrl) is the shoulder's,
    after the gearbox, so the motor's own torque is τ / N."""
    joint_damping_nms: float = 0.0
    """Viscous friction of the shoulder joints; the paper's model (eq. 15) has none."""
    shoulder_range_deg: tuple[float, float] = (-45.0, 100.0)
    """Mechanical stops of the shoulders (α, deg, positive down): the arm meets the base above and
    its own forearm below. The defaults contain the paper's trajectories (α from −22° to 57°) with
    20° or more to spare."""
    ball_cone_deg: float = 60.0
    """Half-angle of the rod ball joints' cone about the arm's z axis (deg); T1–T3 need up to 50.4°."""

    arm_section_m: tuple[float, float] = (0.030, 0.020)
    """Arm beam cross-section (height along the hinge axis, thickness); shapes the arm mesh."""
    rod_radius_m: float = 0.004
    """Forearm rod radius; shapes the rod mesh."""
    platform_thickness_m: float = 0.016
    """Platform plate thickness; shapes the platform mesh."""
    base_height_m: float = 1.0
    """Height of the base frame Σ above MuJoCo's floor (world z up)."""
    home_position_m: tuple[float, float, float] = (0.0, 0.0, 0.360)
    """Home pose of the platform in Σ (m): the model's ``home`` keyframe and the plant's rest pose.
    The authors' planner starts and ends there: (0, 0, 360) mm."""
    gravity_m_s2: float = GRAVITY_M_S2
    """|g|, along Σ's z: the model's gravity and the physical model's (ADAMS uses 9.80665)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple | list) else (value,)
            if not all(_is_real(v) for v in values):
                raise GeometryError(f"geometry: {f.name} must be {'numbers' if len(values) > 1 else 'a number'}, got {value!r}")
        positive = {
            "base_radius_m": self.base_radius_m,
            "arm_length_m": self.arm_length_m,
            "forearm_length_m": self.forearm_length_m,
            "parallelogram_width_m": self.parallelogram_width_m,
            "arm_mass_kg": self.arm_mass_kg,
            "platform_mass_kg": self.platform_mass_kg,
            "gear_ratio": self.gear_ratio,
            "rod_radius_m": self.rod_radius_m,
            "platform_thickness_m": self.platform_thickness_m,
            "base_height_m": self.base_height_m,
            "gravity_m_s2": self.gravity_m_s2,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise GeometryError(f"geometry: {name} must be a positive finite number, got {value!r}")
        for name in ("platform_radius_m", "motor_inertia_kgm2", "joint_damping_nms", "rod_mass_kg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise GeometryError(f"geometry: {name} must be >= 0, got {value!r}")
        if self.platform_radius_m >= self.base_radius_m:
            raise GeometryError(
                f"geometry: platform radius r = {self.platform_radius_m} m must be smaller than the "
                f"base radius R = {self.base_radius_m} m (the paper's Δr = R - r > 0)"
            )
        if self.forearm_length_m <= self.arm_length_m:
            raise GeometryError(
                f"geometry: forearm L_b = {self.forearm_length_m} m must be longer than the arm "
                f"L_a = {self.arm_length_m} m for a workspace below the base"
            )
        lo, hi = self.shoulder_range_deg if len(self.shoulder_range_deg) == 2 else (math.nan, math.nan)
        if not (-180.0 < lo < hi < 180.0):
            raise GeometryError(f"geometry: shoulder_range_deg must be two angles -180 < low < high < 180, got {self.shoulder_range_deg!r}")
        if not (0.0 < self.ball_cone_deg <= 180.0):
            raise GeometryError(f"geometry: ball_cone_deg must be in (0, 180], got {self.ball_cone_deg!r}")
        if len(self.chain_angles_deg) != 3 or not all(math.isfinite(a) for a in self.chain_angles_deg):
            raise GeometryError(f"geometry: need 3 chain angles (finite numbers), got {self.chain_angles_deg!r}")
        if len(self.arm_section_m) != 2 or min(self.arm_section_m) <= 0:
            raise GeometryError(f"geometry: arm_section_m must be two positive numbers, got {self.arm_section_m!r}")
        if self.parallelogram_width_m / 2 + self.rod_radius_m > 0.5 * self.forearm_length_m:
            raise GeometryError("geometry: parallelogram wider than its rods are long")
        home = self.home_position_m
        if not (isinstance(home, tuple | list) and len(home) == 3 and all(_is_real(c) and math.isfinite(c) for c in home)):
            raise GeometryError(f"geometry: home_position_m must be three finite numbers (x, y, z in m), got {home!r}")
        object.__setattr__(self, "home_position_m", tuple(float(c) for c in home))
        if not home[2] > 0:
            raise GeometryError(f"geometry: home_position_m {list(home)} is not below the base plane (z must be > 0, along gravity)")

    # -- derived quantities -------------------------------------------------------------------
    @property
    def delta_r_m(self) -> float:
        """Δr = R - r (eq. 10), the only radius the kinematics sees."""
        return self.base_radius_m - self.platform_radius_m

    @property
    def chain_angles_rad(self) -> np.ndarray:
        """φ_i in radians, shape (3,)."""
        return np.radians(np.asarray(self.chain_angles_deg, dtype=float))

    def radial_unit(self, chain: int) -> np.ndarray:
        """Unit vector from the base centre towards chain `chain`'s shoulder (base frame)."""
        phi = self.chain_angles_rad[chain]
        return np.array([math.cos(phi), math.sin(phi), 0.0])

    def tangent_unit(self, chain: int) -> np.ndarray:
        """Unit vector along chain `chain`'s shoulder axis (perpendicular to radial, in the base plane)."""
        phi = self.chain_angles_rad[chain]
        return np.array([-math.sin(phi), math.cos(phi), 0.0])

    @property
    def reflected_motor_inertia_kgm2(self) -> float:
        """N² I_m: the motor's inertia as the shoulder sees it (MuJoCo's joint `armature`)."""
        return self.motor_inertia_kgm2 * self.gear_ratio**2

    @property
    def forearm_end_mass_kg(self) -> float:
        """m_b as read in eq. (14)-(15) and (20): half of one forearm (two rods), lumped at each end."""
        return self.rod_mass_kg

    # -- configuration as data ----------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain-JSON form (tuples become lists). `gravity_m_s2` is left out at its default, 9.81: robot
        folders, logs and run settings written before it was a field stay the same robot and run."""
        document = dataclasses.asdict(self)
        if document["gravity_m_s2"] == GRAVITY_M_S2:
            del document["gravity_m_s2"]
        return document

    @classmethod
    def from_dict(cls, data: dict) -> DeltaGeometry:
        """Build from `to_dict` output; unknown keys are an error that names them."""
        return cls(**dataclass_kwargs(cls, data, "geometry", GeometryError))

    @classmethod
    def from_json(cls, path: str | Path) -> DeltaGeometry:
        """Load from a JSON file written by `to_json`."""
        from deltasim.config import read_json_file

        return cls.from_dict(read_json_file(path, "geometry file", GeometryError))

    def to_json(self, path: str | Path) -> None:
        """Write as JSON."""
        from deltasim.outputs import write_json

        write_json(path, self.to_dict())


def _is_real(value) -> bool:
    return isinstance(value, int | float | np.floating | np.integer) and not isinstance(value, bool)


PAPER_GEOMETRY = DeltaGeometry()
"""The authors' prototype (defaults)."""


# -- frames: the paper's base frame Σ (z down) and MuJoCo's world (z up) ----------------------
BASE_QUAT_WORLD = (0.0, 1.0, 0.0, 0.0)
"""Orientation of Σ in MuJoCo's world: π about x (w, x, y, z)."""


def base_to_world(g: DeltaGeometry, point_base_m: np.ndarray) -> np.ndarray:
    """Map points of Σ (z down), shape (..., 3), to MuJoCo's world (z up): π about x, lifted."""
    p = np.asarray(point_base_m, float)
    return np.stack([p[..., 0], -p[..., 1], g.base_height_m - p[..., 2]], axis=-1)


def world_to_base(g: DeltaGeometry, point_world_m: np.ndarray) -> np.ndarray:
    """Inverse of `base_to_world`."""
    p = np.asarray(point_world_m, float)
    return np.stack([p[..., 0], -p[..., 1], g.base_height_m - p[..., 2]], axis=-1)
