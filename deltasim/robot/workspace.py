"""Where a delta works: the reachable range of its axis, the home it gets when it states none, and the
workspace envelope (radii by height, the nearest singular poses) its README reports."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from deltasim.errors import GeometryError, WorkspaceError
from deltasim.geometry import DeltaGeometry
from deltasim.kinematics import DeltaKinematics

ENVELOPE_HEIGHT_FRACTIONS = (0.1, 0.3, 0.5, 0.7, 0.9)
"""Heights (fractions of the axis' reachable z range) at which the README gives the workspace radius."""


ENVELOPE_DIRECTIONS = 72


SINGULARITY_DIRECTIONS = 200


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
        raise GeometryError(no_workspace_message(g))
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


def no_workspace_message(g: DeltaGeometry) -> str:
    return (f"the delta cannot reach a workspace below the base: no point of its axis is reachable away from singularities "
            f"(R - r = {g.delta_r_m * 1e3:.1f} mm, L_a = {g.arm_length_m * 1e3:.1f} mm, L_b = {g.forearm_length_m * 1e3:.1f} mm)")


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
        raise GeometryError(no_workspace_message(g))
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
