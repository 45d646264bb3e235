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


def can_be_home(kin: DeltaKinematics, position_m: np.ndarray) -> np.ndarray:
    """Which poses (..., 3) pass every check a home must (`deltasim.robot.checks.validate_geometry`): reachable,
    below the base, away from singularities, the shoulders within their stops and the rods within their cones."""
    p = np.asarray(position_m, float)
    flat = p.reshape(-1, 3)
    ok = kin.regular(flat)
    if ok.any():  # the stops only where the pose is reachable (the inverse kinematics exists)
        ok[ok] = np.all(kin.stop_excess_deg(flat[ok]) <= 0.0, axis=-1)
    return ok.reshape(p.shape[:-1])


def derived_home_m(g: DeltaGeometry) -> tuple[float, float, float]:
    """The home a description gets when it states none: of the points of the axis that can be a home
    (`can_be_home`), the one where the Jacobian is best conditioned (velocities transmitted most
    evenly), rounded to the millimetre. For the authors' geometry that is 365 mm, their
    arms-horizontal pose (their planner's home: 360 mm).

    Raises
    ------
    GeometryError
        If no point of the axis can be a home: why, and what home (or what stop) would pass.
    """
    kin = DeltaKinematics(g)
    z = np.linspace(0.0, g.arm_length_m + g.forearm_length_m, 4001)[1:]
    p = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])
    regular = kin.regular(p)
    if not regular.any():
        raise GeometryError(no_workspace_message(g))
    ok = can_be_home(kin, p)
    if not ok.any():
        raise GeometryError(f"no point of the axis can be the home: {axis_stop_reason(kin, p[regular])}{passing_home_hint(g, kin)}")
    cond = np.full(z.shape, np.inf)
    cond[ok] = kin.condition_number(p[ok])
    k = int(np.argmin(cond))
    lo, hi = z[max(k - 1, 0)], z[min(k + 1, len(z) - 1)]

    def condition(c: float) -> float:
        point = np.array([0.0, 0.0, c])
        return float(kin.condition_number(point)) if can_be_home(kin, point) else math.inf

    for _ in range(60):  # golden-section refinement between the grid neighbours
        a, b = hi - 0.618 * (hi - lo), lo + 0.618 * (hi - lo)
        lo, hi = (lo, b) if condition(a) <= condition(b) else (a, hi)
    best = 0.5 * (lo + hi)
    # to the millimetre, on the side that passes when the best point is at the edge of what may be a home
    rounded = [c for c in (round(best, 3), math.floor(best * 1e3) / 1e3, math.ceil(best * 1e3) / 1e3) if condition(c) < math.inf]
    return (0.0, 0.0, min(rounded, key=condition) if rounded else float(z[k]))


def axis_stop_reason(kin: DeltaKinematics, regular_axis_m: np.ndarray) -> str:
    """Why no point of the axis where the robot works can be a home: the stop(s) every one of them passes."""
    g = kin.geometry
    excess = kin.stop_excess_deg(regular_axis_m)  # (N, 6)
    z = regular_axis_m[:, 2]
    span = f"where the robot works on the axis (z = {z.min() * 1e3:.1f} to {z.max() * 1e3:.1f} mm)"
    shoulder, cone = np.max(excess[:, :3], axis=1), np.max(excess[:, 3:], axis=1)
    if np.all(cone > 0) and not np.all(shoulder > 0):
        k = int(np.argmin(np.where(shoulder <= 0, cone, np.inf)))
        angle = g.ball_cone_deg + float(cone[k])
        return (f"{span} the rods lean beyond their ball joints' {g.ball_cone_deg:g} deg cone (ball_cone_deg) wherever the shoulders are "
                f"within their stops, {angle:.1f} deg at least (z = {z[k] * 1e3:.1f} mm); a cone of {math.ceil(angle * 10) / 10:g} deg or more would pass there")
    if np.all(shoulder > 0) and not np.all(cone > 0):
        k = int(np.argmin(np.where(cone <= 0, shoulder, np.inf)))
        return (f"{span} a shoulder is beyond its stops {g.shoulder_range_deg[0]:g} to {g.shoulder_range_deg[1]:g} deg (shoulder_range_deg) wherever the "
                f"rods are within their cone, by {float(shoulder[k]):.1f} deg at least (z = {z[k] * 1e3:.1f} mm)")
    worst = np.maximum(shoulder, cone)
    k = int(np.argmin(worst))
    return (f"{span} every point is beyond a stop (the shoulders' {g.shoulder_range_deg[0]:g} to {g.shoulder_range_deg[1]:g} deg, "
            f"the rods' {g.ball_cone_deg:g} deg cone), by {float(worst[k]):.1f} deg at least (z = {z[k] * 1e3:.1f} mm)")


def passing_home_m(g: DeltaGeometry, kin: DeltaKinematics | None = None, grid: int = 41) -> tuple[float, float, float] | None:
    """A pose that can be the home (`can_be_home`), to the millimetre: the best-conditioned of the axis, else of a
    grid over the reachable box; None if none is."""
    kin = kin or DeltaKinematics(g)
    reach = g.arm_length_m + g.forearm_length_m
    z = np.linspace(0.0, reach, 4001)[1:]
    candidates = [np.column_stack([np.zeros_like(z), np.zeros_like(z), z])]
    side = np.linspace(-reach, reach, grid)
    x, y, h = np.meshgrid(side, side, np.linspace(0.0, reach, grid)[1:], indexing="ij")
    candidates.append(np.column_stack([x.ravel(), y.ravel(), h.ravel()]))
    for p in candidates:
        p = np.round(p, 3)
        ok = can_be_home(kin, p)
        if ok.any():
            best = p[ok][int(np.argmin(kin.condition_number(p[ok])))]
            return (float(best[0]), float(best[1]), float(best[2]))
    return None


def passing_home_hint(g: DeltaGeometry, kin: DeltaKinematics | None = None) -> str:
    """``; a home that passes: (x, y, z) mm (home_position_m)``, or that none does."""
    home = passing_home_m(g, kin)
    if home is None:
        return "; no pose of the workspace passes every check: widen the stops (shoulder_range_deg, ball_cone_deg)"
    return f"; a home that passes: ({home[0] * 1e3:.0f}, {home[1] * 1e3:.0f}, {home[2] * 1e3:.0f}) mm (home_position_m, in m)"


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
