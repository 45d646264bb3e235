"""Identification trajectories designed for the observation matrix: waypoints for the 6-1-6 planner.

How well a trajectory separates the physical model's parameters (I, G, M of eq. 14-15) is the
condition number of its observation matrix W (columns scaled to unit norm, `condition_number`):
the three columns are −α̈, cos α and the platform's load arm ℓ. Along T1 the arm's gravity column
cos α and the load arm are nearly parallel (their scaled inner product is 0.97: the platform
stays near the axis, between 360 and 500 mm), which gives T1 its condition number of 7.6. What
separates them is where the platform goes: the ratio ℓ/cos α runs from 0.6 near the base to 2.5
at the rim of the workspace, while the accelerations matter little (the design below reaches the
same condition number at 200 mm/s as at 800 mm/s).

`design_excitation` therefore chooses the waypoints of a 6-1-6 trajectory (the planner's own
file format, so the result is an ordinary trajectory for ``deltasim run --traj``), greedily: from
a seeded cloud of candidate points inside the stated limits, it appends at every step the
candidate whose straight segment lowers the condition number of the whole trajectory most
(the observation matrix is a stack of segments, so its Gram matrix is the sum of theirs),
skipping the last few waypoints used (no back-and-forth between two points). After half the
duration it returns home through the same waypoints in reverse: a segment's W is the same run
backwards, so the way back keeps the condition number, and the rods' directions retrace their
path, which unwinds the twist about their own axes that a tour of the workspace winds up (the
rods of a parallelogram spin freely; MuJoCo's ball-joint limit counts that spin, and a tour that
does not come back the same way reaches it: 60° at 53° of swing after 13-20 s, measured).

Every candidate segment is checked against the limits: the workspace (every chain reaches, the
Jacobian's condition number below ``max_jacobian_condition``), the shoulder stops and the rod
ball joints' cones of the geometry with a margin, the joint speed, and the torque the physical
model needs along the plan (feed-forward, with the robot's own parameters unless others are
given). The final trajectory is checked again at the control rate, and its condition number is
measured the way ``deltasim identify`` measures a log's: the observation matrix along the plan
through the parallel filter and decimation of Table 4's FOPID.

References
----------
J. Swevers, C. Ganseman, D. B. Tükel, J. De Schutter, H. Van Brussel, "Optimal robot excitation
and identification", IEEE Trans. Robotics and Automation 13 (1997) 730-740 (the criterion);
M. Gautier, W. Khalil, "Exciting trajectories for the identification of base inertial
parameters of robots", Int. J. Robotics Research 11 (1992) 362-375.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.differentiation import IdentificationFilter, closed_loop_bandwidth_hz
from deltasim.dynamics import DynamicState, ParameterSet, PhysicalModel
from deltasim.errors import ConfigError, ExcitationError, user_file
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry
from deltasim.kinematics import DeltaKinematics, home_position_m
from deltasim.names import Controller, DynamicModel
from deltasim.outputs import write_json
from deltasim.trajectory import TrajectorySpec, joint_reference, named_trajectory, sample

__all__ = [
    "ExcitationDesign",
    "ExcitationLimits",
    "design_excitation",
    "observation_condition_number",
    "write_trajectory",
]

DEFAULT_SPEED_M_S = 0.25
"""Cruise speed of the designed trajectory: 2.5× T1's; the condition number barely depends on it."""
DEFAULT_BLEND_S = 0.3
"""Blend time: the blends' acceleration pulses then lie below the 4.7 Hz identification band."""
DESIGN_SAMPLE_S = 0.02
"""Sampling of candidate segments during the search (the final check is at the control rate)."""
SPEED_SAFETY = 0.97
"""The search keeps joint speeds and torques below 97 % of the limits: peaks between its samples."""
RECENT_WAYPOINTS = 4
"""A waypoint used among the last four is not chosen again (no back-and-forth between two points)."""
MIN_SEGMENT_M = 0.03


@dataclass(frozen=True)
class ExcitationLimits:
    """What the designed trajectory must respect (SI units)."""

    joint_speed_rad_s: float = math.radians(180.0)
    torque_nm: float = 10.0
    """Largest motor torque the physical model may need along the plan (feed-forward)."""
    margin_deg: float = 5.0
    """Distance kept from the shoulder stops and from the rod ball joints' cones."""
    max_jacobian_condition: float = 25.0
    """Stay this far from singularities (the workspace check of `deltasim.kinematics` allows 50)."""

    def __post_init__(self) -> None:
        for name in ("joint_speed_rad_s", "torque_nm", "max_jacobian_condition"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"excitation limits: {name} must be a positive number, got {value!r}")
        if not (isinstance(self.margin_deg, (int, float)) and 0 <= self.margin_deg < 45):
            raise ConfigError(f"excitation limits: margin_deg must be in [0, 45), got {self.margin_deg!r}")


@dataclass(frozen=True, eq=False)
class ExcitationDesign:
    """A designed identification trajectory and what it achieves."""

    trajectory: TrajectorySpec
    condition_number: float
    """Of the physical model's observation matrix along the plan (`observation_condition_number`)."""
    reference_condition_number: float
    """T1's, measured the same way."""
    peak_joint_speed_rad_s: float
    peak_torque_nm: float
    limits: ExcitationLimits
    seed: int
    candidates: int


def _model_state(kinematics: DeltaKinematics, position, velocity, acceleration) -> DynamicState:
    alpha = kinematics.inverse(position, check=False)
    alpha_dot = kinematics.joint_velocity(position, alpha, velocity)
    alpha_ddot = kinematics.joint_acceleration(position, alpha, velocity, alpha_dot, acceleration)
    return DynamicState(position, acceleration, alpha, alpha_dot, alpha_ddot)


def _ball_angles_deg(geometry: DeltaGeometry, kinematics: DeltaKinematics, position, alpha) -> np.ndarray:
    """Angle of each chain's rods from its arm's z axis (what the ball joints' cone limits), (..., 3)."""
    radial = np.array([geometry.radial_unit(i) for i in range(3)])
    rod = np.asarray(position)[..., None, :] - kinematics.sphere_centres(alpha)
    arm_z = -np.sin(alpha)[..., None] * radial + np.cos(alpha)[..., None] * np.array([0.0, 0.0, 1.0])
    cosine = np.sum(rod * arm_z, axis=-1) / np.linalg.norm(rod, axis=-1)
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


class _Checker:
    """The limits, vectorised over samples of the plan."""

    def __init__(self, geometry: DeltaGeometry, limits: ExcitationLimits, parameters: np.ndarray, safety: float):
        self.geometry, self.limits, self.safety = geometry, limits, safety
        self.kinematics = DeltaKinematics(geometry)
        self.model = PhysicalModel(geometry)
        self.theta = parameters
        low, high = np.radians(geometry.shoulder_range_deg)
        margin = math.radians(limits.margin_deg)
        self.alpha_range = (low + margin, high - margin)

    def evaluate(self, position, velocity, acceleration) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ok per sample, W (n, 3, 3), τ (n, 3)) at samples (n, 3) of the plan; W and τ are zero
        where the workspace check of `deltasim.kinematics` fails (unreachable, singular)."""
        position = np.asarray(position, float)
        n = len(position)
        ok = self.kinematics.regular(position)
        w, torque = np.zeros((n, 3, 3)), np.zeros((n, 3))
        if not ok.any():
            return ok, w, torque
        p = position[ok]
        state = _model_state(self.kinematics, p, np.asarray(velocity, float)[ok], np.asarray(acceleration, float)[ok])
        w[ok] = self.model.regressor(state)
        torque[ok] = w[ok] @ self.theta
        alpha, lim = state.alpha_rad, self.limits
        inside = np.all((alpha > self.alpha_range[0]) & (alpha < self.alpha_range[1]), axis=-1)
        inside &= np.all(_ball_angles_deg(self.geometry, self.kinematics, p, alpha) < self.geometry.ball_cone_deg - lim.margin_deg, axis=-1)
        inside &= np.all(np.abs(state.alpha_dot_rad_s) <= self.safety * lim.joint_speed_rad_s, axis=-1)
        inside &= np.all(np.abs(torque[ok]) <= self.safety * lim.torque_nm, axis=-1)
        inside &= np.linalg.cond(self.kinematics.jacobian(p, alpha)) < lim.max_jacobian_condition
        inside &= np.all(np.isfinite(w[ok]), axis=(-1, -2))
        ok[ok] = inside
        return ok, w, torque


def _scaled_condition(gram: np.ndarray) -> np.ndarray:
    """Condition numbers of W with unit-norm columns from Gram matrices G = WᵀW, (..., p, p) → (...)."""
    d = np.sqrt(np.einsum("...ii->...i", gram))
    with np.errstate(divide="ignore", invalid="ignore"):
        eig = np.linalg.eigvalsh(gram / (d[..., :, None] * d[..., None, :]))
        cond = np.sqrt(eig[..., -1] / eig[..., 0])
    return np.where(np.all(d > 0, axis=-1) & (eig[..., 0] > 0), cond, np.inf)


def observation_condition_number(spec: TrajectorySpec, geometry: DeltaGeometry = PAPER_GEOMETRY,
                                 filter: IdentificationFilter | None = None, dt_s: float = 0.001) -> float:
    """Condition number (columns scaled) of the physical model's observation matrix along a plan.

    W on the planner's state at the control rate, through the parallel filter and decimation
    `deltasim identify` applies to a log (default: the filter of Table 4's FOPID, cut-off 4.7 Hz):
    the number ``identify`` reports for a noise-free run that tracks the plan exactly.
    """
    from deltasim.control.ctc import planned_state
    from deltasim.control.gains import load_gains
    from deltasim.identification.model import condition_number

    kinematics = DeltaKinematics(geometry)
    reference = joint_reference(spec, kinematics, dt_s=dt_s)
    f = filter or IdentificationFilter()
    if not f.is_resolved:
        f = f.resolved(closed_loop_bandwidth_hz(load_gains(Controller.FOPID)), 1.0 / dt_s)
    w = PhysicalModel(geometry).regressor(planned_state(reference))
    return condition_number(f.parallel(w), scaled=True)


def _candidate_cloud(rng: np.random.Generator, checker: _Checker, count: int) -> np.ndarray:
    """`count` points at rest inside every limit, drawn uniformly from a box around the workspace."""
    g = checker.geometry
    reach = g.arm_length_m + g.forearm_length_m
    points: list[np.ndarray] = []
    for _ in range(100):  # batches of 2000 draws; a workspace gives hundreds in the first one
        draws = np.column_stack([rng.uniform(-reach, reach, 2000), rng.uniform(-reach, reach, 2000), rng.uniform(0.0, reach, 2000)])
        zero = np.zeros_like(draws)
        ok, _, _ = checker.evaluate(draws, zero, zero)
        points.extend(draws[ok])
        if len(points) >= count:
            break
    return np.array(points[:count]).reshape(-1, 3)


class _Segments:
    """The straight 6-1-6 segments from one point to many candidates, evaluated in one batch."""

    def __init__(self, checker: _Checker, speed_m_s: float, blend_s: float):
        self.checker, self.speed, self.blend = checker, speed_m_s, blend_s

    def spec(self, start, end) -> TrajectorySpec:
        return TrajectorySpec("segment", (tuple(start), tuple(end)), speed_m_s=self.speed, blend_s=self.blend, dwell_s=0.0, start_time_s=0.0)

    def evaluate(self, start: np.ndarray, ends: np.ndarray, allowed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(feasible, Gram matrices (n, 3, 3), durations (n,)) of the segments start → each allowed end."""
        n = len(ends)
        ok = np.zeros(n, bool)
        grams = np.zeros((n, 3, 3))
        durations = np.zeros(n)
        index = np.arange(n) if allowed is None else np.flatnonzero(allowed)
        self._batch(start, ends, index, ok, grams, durations)
        return ok, grams, durations

    def _batch(self, start, ends, index, ok, grams, durations) -> None:
        if not len(index):
            return
        specs = [self.spec(start, ends[i]) for i in index]
        samples = [sample(s, np.arange(0.0, s.duration_s + 1e-9, DESIGN_SAMPLE_S)) for s in specs]
        counts = np.array([len(p) for p, _, _ in samples])
        feasible, w, _ = self.checker.evaluate(*(np.concatenate(parts) for parts in zip(*samples)))
        bounds = np.concatenate([[0], np.cumsum(counts)[:-1]])
        ok[index] = np.logical_and.reduceat(feasible, bounds)
        grams[index] = np.add.reduceat(np.einsum("njp,njq->npq", w, w), bounds) * DESIGN_SAMPLE_S
        durations[index] = [s.duration_s for s in specs]


def design_excitation(
    duration_s: float = 20.0,
    seed: int = 0,
    limits: ExcitationLimits = ExcitationLimits(),
    speed_m_s: float = DEFAULT_SPEED_M_S,
    blend_s: float = DEFAULT_BLEND_S,
    geometry: DeltaGeometry = PAPER_GEOMETRY,
    parameters: ParameterSet | None = None,
    candidates: int = 250,
    name: str = "excite",
) -> ExcitationDesign:
    """Waypoints for the 6-1-6 planner that minimise the observation matrix's condition number.

    Starts and ends at the robot's home pose ((0, 0, 360) mm for the authors'); lasts about
    `duration_s` (out for half of it, up to the segment that crosses it, and back the same way).
    `parameters` are the physical model's used for the torque check (default: the shipped
    robot's own, from the MJCF's mass properties). Designs for the authors' delta: the criterion
    is T1's condition number, and T1 lies in that robot's workspace.

    Raises
    ------
    ExcitationError
        If the limits leave no feasible trajectory (the robot cannot hold itself at home within
        the torque limit, no candidate point or segment satisfies them), or the best trajectory's
        condition number is above half of T1's.
    ConfigError
        Bad options (a non-positive duration, speed or blend).
    """
    for label, value in (("duration", duration_s), ("speed", speed_m_s), ("blend time", blend_s)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ConfigError(f"excitation {label} must be a positive number, got {value!r}")
    if not (isinstance(candidates, int) and candidates >= 10):
        raise ConfigError(f"excitation candidates must be an integer >= 10, got {candidates!r}")
    if parameters is None:
        from deltasim.plant import DeltaPlant

        parameters = DeltaPlant(geometry).physical_parameters()
    if parameters.model != DynamicModel.PHYSICAL:
        raise ConfigError(f"the torque check needs the physical model's parameters, got the {parameters.model} model's")
    theta = np.asarray(parameters.values[:3], float)
    checker = _Checker(geometry, limits, theta, SPEED_SAFETY)
    home = home_position_m(geometry)
    zero = np.zeros((1, 3))
    ok, _, holding = checker.evaluate(home[None], zero, zero)
    if not ok[0]:
        need = float(np.max(np.abs(holding)))
        reason = (f"holding the robot at home needs {need:.3g} N·m, above the torque limit {limits.torque_nm:g} N·m"
                  if need > SPEED_SAFETY * limits.torque_nm else "the home pose is outside the stated margins")
        raise ExcitationError(f"no feasible excitation: {reason}")
    rng = np.random.default_rng(seed)
    cloud = _candidate_cloud(rng, checker, candidates)
    if len(cloud) < 10:
        raise ExcitationError(f"no feasible excitation: only {len(cloud)} points of the workspace satisfy the limits "
                              f"(torque {limits.torque_nm:g} N·m, margin {limits.margin_deg:g}°)")
    # The joint speed bounds the cruise speed: |α̇| ≤ max row norm of J × V over the cloud.
    jac = checker.kinematics.jacobian(cloud, checker.kinematics.inverse(cloud, check=False))
    gain = float(np.max(np.linalg.norm(jac, axis=-1)))
    speed = min(speed_m_s, SPEED_SAFETY * limits.joint_speed_rad_s / gain)
    if speed < 0.01:
        raise ExcitationError(f"no feasible excitation: the joint-speed limit {math.degrees(limits.joint_speed_rad_s):.3g}°/s "
                              f"allows only {speed * 1e3:.3g} mm/s of platform speed (at least 10 mm/s needed)")
    segments = _Segments(checker, speed, blend_s)
    # Out for half the duration, then back along the same waypoints: the rods' directions retrace
    # their path, so the twist about their own axes that a tour of the workspace winds up is
    # unwound on the way back (MuJoCo's ball-joint limit counts that twist). A segment's W is the
    # same run backwards, so the way back doubles the Gram matrix and keeps the condition number.
    path = [home]
    recent: list[int] = []
    gram = np.zeros((3, 3))
    elapsed = 0.0
    while 2.0 * elapsed < duration_s:
        allowed = np.linalg.norm(cloud - path[-1], axis=1) >= MIN_SEGMENT_M
        allowed[recent] = False
        ok, grams, durations = segments.evaluate(path[-1], cloud, allowed)
        if not ok.any():
            break
        scores = np.where(ok, _scaled_condition(gram + np.where(ok[:, None, None], grams, np.eye(3))), np.inf)
        best = int(np.argmin(scores))
        path.append(cloud[best])
        recent = (recent + [best])[-RECENT_WAYPOINTS:]
        gram += grams[best]
        elapsed += float(durations[best])
    if len(path) < 2:
        raise ExcitationError(f"no feasible excitation: no segment from home {np.round(home * 1e3, 1).tolist()} mm satisfies the limits")
    path = path + path[-2:0:-1]
    waypoints = tuple(tuple(round(float(c), 4) for c in p) for p in [*path, home])  # 0.1 mm: what the file keeps
    spec = TrajectorySpec(name, waypoints, speed_m_s=round(speed, 4), blend_s=blend_s)
    # Checked again at the control rate (the search sampled every 20 ms), and measured.
    exact = _Checker(geometry, limits, theta, 1.0)
    reference = joint_reference(spec, exact.kinematics, dt_s=0.001)
    ok, _, torque = exact.evaluate(reference.position_m, reference.velocity_m_s, reference.acceleration_m_s2)
    if not ok.all():
        t = float(reference.t_s[int(np.argmin(ok))])
        raise ExcitationError(f"no feasible excitation: the designed trajectory breaks the limits at t = {t:.3f} s "
                              "between the search's samples; lower the speed (--speed-mm-s)")
    cond = observation_condition_number(spec, geometry)
    reference_cond = observation_condition_number(named_trajectory("T1"), geometry)
    if cond > 0.5 * reference_cond:
        raise ExcitationError(f"no feasible excitation: the best trajectory under these limits has condition number {cond:.3g}, "
                              f"more than half of T1's ({reference_cond:.3g}); relax the limits or lengthen --duration")
    return ExcitationDesign(
        trajectory=spec, condition_number=cond, reference_condition_number=reference_cond,
        peak_joint_speed_rad_s=float(np.max(np.abs(reference.alpha_dot_rad_s))), peak_torque_nm=float(np.max(np.abs(torque))),
        limits=limits, seed=seed, candidates=len(cloud),
    )


def write_trajectory(spec: TrajectorySpec, path: str | Path) -> Path:
    """The trajectory file (`TrajectorySpec.to_dict`, what ``deltasim run --traj FILE`` reads)."""
    path = Path(path)
    with user_file(path, "write the trajectory file"):
        if path.parent and not path.parent.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
    return write_json(path, spec.to_dict(), "write the trajectory file")  # whole, and never over a run's file
