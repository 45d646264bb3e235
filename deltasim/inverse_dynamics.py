"""Motor sizing by inverse dynamics: the shoulder torques that make the plant follow a motion exactly.

The plant is a kinematic tree (shoulders, rod ball joints, a free platform: 27 dof) closed by six
`connect` equalities. Along a motion every dof's position, velocity and acceleration follows from
the platform's p, ṗ, p̈ (`deltasim.kinematics.closed_chain_states`: the loops closed exactly, the
rods without spin about their own axis). MuJoCo's recursive Newton–Euler of the tree
(`deltasim.plant.DeltaPlant.tree_forces`) gives the generalized force f the motors and the loops'
constraint forces must supply together; the loops' forces do no work on any motion that keeps
them closed, so with G = ∂q̇/∂ṗ (the loops' feasible velocities) and J = ∂α/∂p the motors'
share is the virtual-work balance

    Gᵀ f = Jᵀ diag(gear) τ     →     τ = diag(gear)⁻¹ J⁻ᵀ Gᵀ f,

exact for ideal (rigid) loops, and what MuJoCo's own simulation follows once its stiff, slightly
soft loops have settled (the forward simulation driven by these torques follows the motion:
``tests/test_inverse_dynamics.py``). MuJoCo's `mj_inverse` with the equality constraints enabled
does not give this: from a state whose loops are exactly closed it computes the constraints'
force from their softness (the velocity-product term J̇q̇ it leaves to the error feedback), not
from the balance, and the shoulders' part of its result is off by an order of magnitude
(``docs/torques.md``).

Speed. f is linear in q̈ and quadratic in q̇ at a configuration, and the configuration depends
on p alone, so per sample τ = τ_g(p) + A(p) p̈ + Q(p)[ṗ, ṗ] + D(p) ṗ. `shoulder_torques` evaluates
the coefficients through MuJoCo at knots along the path (every `knot_spacing_m` of platform
travel, and at both ends of every stretch of motion), interpolates them in time with cubic
splines, and evaluates τ at every sample with the sample's exact ṗ and p̈; ``knot_spacing_m=0``
puts a knot at every sample (and then evaluates f once per sample directly).

References
----------
Angel & Viola (2018), eq. (11)-(15) (the dynamic model this cross-checks: `deltasim.dynamics`).
"""

from __future__ import annotations

import itertools
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.dynamics import DynamicState, PhysicalModel
from deltasim.errors import ConfigError
from deltasim.kinematics import closed_chain_states
from deltasim.plant import DeltaPlant
from deltasim.trajectory import JointReference

KNOT_SPACING_M = 0.020
"""Platform travel between two knots of the coefficient splines. The coefficients vary over the
robot's lengths (L_a, L_b: 0.27 and 0.56 m for the authors' delta); with 20 mm the torques are
within 1.3·10⁻⁵ (T1) and 7.5·10⁻⁵ (a 0.6 m/s motion) of their RMS of MuJoCo at every sample
(``tests/test_inverse_dynamics.py``; 10 mm: 1.5·10⁻⁶ and 8·10⁻⁶; 5 mm: 1.3·10⁻⁷ and 6·10⁻⁷), and
T1 takes 105 knots (16 ms, against 21 ms with 10 mm: the rest is the samples' own arithmetic)."""
_PAIRS = ((0, 1), (0, 2), (1, 2))


@dataclass(frozen=True, eq=False)
class MotorTorques:
    """The torques that follow a motion exactly, with what a motor needs to know (arrays (N, 3), SI, paper conventions).

    Torques are the shoulders' (after the gearbox), positive when they lift the arm; the motor's
    own torque is τ / N and its speed N α̇ (`gear_ratio`)."""

    name: str
    """The motion's name."""
    t_s: np.ndarray
    alpha_rad: np.ndarray
    alpha_dot_rad_s: np.ndarray
    alpha_ddot_rad_s2: np.ndarray
    torque_nm: np.ndarray
    """MuJoCo's closed-chain inverse dynamics of the plant."""
    physical_torque_nm: np.ndarray
    """The analytic physical model's (eq. 14-15, `deltasim.dynamics.PhysicalModel`) with the plant's lumped parameters."""
    gear_ratio: float
    payload_kg: float

    @property
    def power_w(self) -> np.ndarray:
        """Mechanical power each motor delivers, τ·(−α̇) (W; α is positive downward, τ lifts)."""
        return self.torque_nm * -self.alpha_dot_rad_s + 0.0  # + 0.0: no -0 at rest

    def summary(self) -> dict:
        """Per joint: peak and RMS torque and where the peak is, peak speed, peak power, at the shoulder and at the motor."""
        tau, model, speed, power = self.torque_nm, self.physical_torque_nm, self.alpha_dot_rad_s, self.power_w
        n = self.gear_ratio
        joints = {}
        for i in range(3):
            k = int(np.argmax(np.abs(tau[:, i])))
            rms = float(np.sqrt(np.mean(tau[:, i] ** 2)))
            rms_model = float(np.sqrt(np.mean(model[:, i] ** 2)))
            difference = float(np.sqrt(np.mean((tau[:, i] - model[:, i]) ** 2)))
            joints[f"joint{i + 1}"] = {
                "shoulder": {"peak_torque_nm": float(abs(tau[k, i])), "peak_torque_time_s": float(self.t_s[k]), "rms_torque_nm": rms,
                             "peak_speed_rad_s": float(np.max(np.abs(speed[:, i]))),
                             "peak_acceleration_rad_s2": float(np.max(np.abs(self.alpha_ddot_rad_s2[:, i]))),
                             "peak_power_w": float(np.max(power[:, i])), "peak_regenerated_power_w": float(max(0.0, -np.min(power[:, i])))},
                "motor": {"peak_torque_nm": float(abs(tau[k, i])) / n, "rms_torque_nm": rms / n,
                          "peak_speed_rad_s": float(np.max(np.abs(speed[:, i]))) * n,
                          "peak_speed_rpm": float(np.max(np.abs(speed[:, i]))) * n * 60.0 / (2.0 * math.pi)},
                "physical_model": {"peak_torque_nm": float(np.max(np.abs(model[:, i]))), "rms_torque_nm": rms_model,
                                   "rms_difference_nm": difference, "rms_difference_relative": difference / rms if rms > 0 else 0.0},
            }
        return {"motion": self.name, "samples": len(self.t_s), "duration_s": float(self.t_s[-1]), "gear_ratio": n,
                "payload_kg": self.payload_kg, "joints": joints}


# -- the closed chains' velocities ------------------------------------------------------------------
def velocity_map(plant: DeltaPlant, position_m: np.ndarray) -> np.ndarray:
    """G = ∂q̇/∂ṗ at platform positions (N, 3): every dof's velocity per unit platform velocity, (N, nv, 3)."""
    g, kin = plant.geometry, plant.kinematics
    p = np.asarray(position_m, float).reshape(-1, 3)
    columns = [closed_chain_states(g, p, np.broadcast_to(e, p.shape), kinematics=kin)[1] for e in np.eye(3)]
    return np.stack(columns, axis=-1)  # type: ignore[arg-type]


def _motor_share(plant: DeltaPlant, position_m: np.ndarray, force: np.ndarray, g_map: np.ndarray) -> np.ndarray:
    """τ = diag(gear)⁻¹ J⁻ᵀ Gᵀ f for forces (N, [V,] nv) at positions (N, 3): the virtual-work balance."""
    kin = plant.kinematics
    jacobian = kin.jacobian(position_m, kin.inverse(position_m, check=False))
    work = np.einsum("nvj,n...v->n...j", g_map, force)
    if work.ndim == 2:
        tau = np.linalg.solve(np.swapaxes(jacobian, -1, -2), work[..., None])[..., 0]
    else:
        tau = np.swapaxes(np.linalg.solve(np.swapaxes(jacobian, -1, -2), np.swapaxes(work, -1, -2)), -1, -2)
    return tau / plant.actuator_gears()


def _check_plant(plant: DeltaPlant) -> None:
    m = plant.model
    if m.opt.density > 0 or m.opt.viscosity > 0:  # fluid forces are not quadratic in the velocities
        raise ConfigError("inverse dynamics: the model has fluid forces (density or viscosity); deltasim's models do not")


# -- the torques ----------------------------------------------------------------------------------
def shoulder_torques(plant: DeltaPlant, reference: JointReference, knot_spacing_m: float = KNOT_SPACING_M) -> np.ndarray:
    """The shoulder torques (N, 3; N·m, positive lifting) that move `plant` along `reference` exactly.

    Parameters
    ----------
    plant
        The robot (with its payload, if any).
    reference
        The motion sampled at its rate (`deltasim.trajectory.joint_reference`).
    knot_spacing_m
        Platform travel between the knots where MuJoCo evaluates the coefficients (module
        docstring); 0: MuJoCo at every sample.
    """
    _check_plant(plant)
    if not (math.isfinite(knot_spacing_m) and knot_spacing_m >= 0):
        raise ConfigError(f"knot spacing must be >= 0 m, got {knot_spacing_m!r}")
    g, kin = plant.geometry, plant.kinematics
    p, v, a = reference.position_m, reference.velocity_m_s, reference.acceleration_m_s2
    if knot_spacing_m == 0:
        qpos, qvel, qacc = closed_chain_states(g, p, v, a, kin)
        assert qvel is not None and qacc is not None
        force = plant.tree_forces(qpos, qvel[:, None, :], qacc[:, None, :])[:, 0]
        return _motor_share(plant, p, force, velocity_map(plant, p))
    step = np.diff(p, axis=0)
    step_length = np.sqrt(np.einsum("ni,ni->n", step, step))
    travel = np.concatenate([[0.0], np.cumsum(step_length)])
    stretches = _stretches(step, step_length, v, a)
    knots = _knots(stretches, travel, knot_spacing_m)
    table = _coefficients(plant, p[knots]).reshape(len(knots), 39)  # 13 coefficients x 3 joints per knot
    # Every sample's coefficients are a cubic in its local coordinate x on one piece: the pieces of each
    # stretch's spline along the path, one constant piece per hold and per knot of a short stretch. The
    # samples of a piece are contiguous, so τ = [x^m · feature_f] · C_piece is one small product per piece.
    features = np.concatenate([np.ones((len(p), 1)), a, v * v, v, np.stack([v[:, i] * v[:, j] for i, j in _PAIRS], axis=1)], axis=1)
    tau = np.empty((len(p), 3))
    for first, last, moving in stretches:  # samples first..last, both included
        rows = np.arange(np.searchsorted(knots, first), np.searchsorted(knots, last) + 1)
        samples = slice(first, last + 1)
        if moving and len(rows) >= 4:
            spline = _spline(travel[knots[rows]], table[rows])  # PPoly: c (4, pieces, 39), breakpoints x
            s_here = travel[samples]
            found = np.clip(np.searchsorted(spline.x, s_here, side="right") - 1, 0, len(spline.x) - 2)
            x = (s_here - spline.x[found])[:, None]
            powers = np.empty((len(x), 4, 13))  # [x³ F, x² F, x F, F]: the powers of x times the features
            powers[:, 3] = features[samples]
            np.multiply(powers[:, 3], x, out=powers[:, 2])
            np.multiply(powers[:, 2], x, out=powers[:, 1])
            np.multiply(powers[:, 1], x, out=powers[:, 0])
            basis = powers.reshape(-1, 4 * 13)
            pieces = np.moveaxis(spline.c, 0, 1).reshape(spline.c.shape[1], 4 * 13, 3)  # (pieces, powers x features, joints)
            starts = np.flatnonzero(np.diff(found, prepend=-1))
            out = tau[samples]
            for begin, end in zip(starts, [*starts[1:], len(found)]):
                out[begin:end] = basis[begin:end] @ pieces[found[begin]]
        elif not moving:
            tau[samples] = features[samples] @ table[rows[0]].reshape(13, 3)  # a hold's one pose: its first sample is its knot
        else:  # a stretch of a few samples: every one is a knot
            tau[samples] = np.einsum("nf,nfk->nk", features[samples], table[np.searchsorted(knots, np.arange(first, last + 1))].reshape(-1, 13, 3))
    return tau


def _spline(x: np.ndarray, y: np.ndarray):
    from scipy.interpolate import CubicSpline  # at first use: a run never pays for it

    return CubicSpline(x, y, axis=0)


CORNER_DEG = 10.0
"""A turn of the platform's direction of travel by more than this from one sample to the next
(a waypoint passed without a hold) ends a stretch: the coefficients are splined along the path
within stretches, where they are smooth."""


def _stretches(step: np.ndarray, length: np.ndarray, v: np.ndarray, a: np.ndarray) -> list[tuple[int, int, bool]]:
    """(first, last, moving) sample ranges from the platform's steps between samples (N − 1, 3) and their
    lengths: holds (the platform exactly at rest: ṗ = p̈ = 0) and stretches of motion between holds and
    corners (`CORNER_DEG`); a corner sample ends one stretch and starts the next."""
    n = len(v)
    resting = ~(v != 0.0).any(axis=1) & ~(a != 0.0).any(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosine = np.einsum("ni,ni->n", step[1:], step[:-1]) / (length[1:] * length[:-1])
    corner = np.zeros(n, dtype=bool)
    corner[1:-1] = ~(cosine >= math.cos(math.radians(CORNER_DEG)))  # a zero step counts as a corner too
    changes = np.flatnonzero(resting[1:] != resting[:-1]) + 1
    out: list[tuple[int, int, bool]] = []
    for first, stop in zip([0, *changes.tolist()], [*changes.tolist(), n]):
        last = stop - 1
        if resting[first]:
            out.append((first, last, False))
            continue
        bounds = [first, *(np.flatnonzero(corner[first + 1:last]) + first + 1).tolist(), last]
        if first == last:
            bounds = [first, first]
        out.extend((a, b, True) for a, b in itertools.pairwise(bounds))
    return out


def _knots(stretches: list[tuple[int, int, bool]], travel: np.ndarray, spacing_m: float) -> np.ndarray:
    """Sample indices of the knots: both ends of every stretch of motion and one every `spacing_m` of
    travel in between (every sample of a stretch shorter than 4 samples); the first sample of every hold."""
    chosen = np.zeros(len(travel), dtype=bool)
    for first, last, moving in stretches:
        chosen[first] = True
        if not moving:
            continue
        chosen[last] = True
        if last - first < 3:
            chosen[first:last + 1] = True
            continue
        step = np.floor((travel[first:last + 1] - travel[first]) / spacing_m)
        chosen[first + 1:last + 1] |= step[1:] != step[:-1]
    return np.flatnonzero(chosen)


def _coefficients(plant: DeltaPlant, position_m: np.ndarray) -> np.ndarray:
    """The coefficients of τ = τ_g + A p̈ + Q[ṗ, ṗ] + D ṗ at knots (K, 13, 3): τ_g; A e_j; Q[e_j, e_j];
    D e_j; 2 Q[e_i, e_j] for the pairs `_PAIRS`; from τ at 10 states per knot (at rest; q̈ = G e_j;
    ṗ = e_j; ṗ = e_i + e_j) and D from the joints' damping (the passive forces linear in q̇)."""
    g, kin = plant.geometry, plant.kinematics
    k, nv = len(position_m), plant.model.nv
    directions = np.concatenate([np.eye(3), [np.eye(3)[i] + np.eye(3)[j] for i, j in _PAIRS]])  # (6, 3)
    velocities = np.broadcast_to(directions, (k, *directions.shape))
    qpos, vel, acc = closed_chain_states(g, position_m, velocities, np.zeros_like(velocities), kin)  # (K, 6, nv)
    assert vel is not None and acc is not None
    g_map = np.swapaxes(vel[:, :3], 1, 2)  # G e_j = the velocity of ṗ = e_j, (K, nv, 3)
    qvel = np.zeros((k, 10, nv))
    qacc = np.zeros((k, 10, nv))
    qacc[:, 1:4] = vel[:, :3]
    qvel[:, 4:], qacc[:, 4:] = vel, acc
    tau = _motor_share(plant, position_m, plant.tree_forces(qpos, qvel, qacc), g_map)  # (K, 10, 3)
    damping = _motor_share(plant, position_m, plant.model.dof_damping * vel[:, :3], g_map)  # D e_j
    gravity = tau[:, 0]
    once = tau[:, 4:7] - gravity[:, None]  # Q[e_j, e_j] + D e_j
    cross = np.stack([tau[:, 7 + s] - gravity - once[:, i] - once[:, j] for s, (i, j) in enumerate(_PAIRS)], axis=1)
    return np.concatenate([gravity[:, None], tau[:, 1:4] - gravity[:, None], once - damping, damping, cross], axis=1)


def physical_model_torques(plant: DeltaPlant, reference: JointReference) -> np.ndarray:
    """The analytic physical model's torques (eq. 14-15) along `reference`, with the plant's lumped parameters (a payload added to M)."""
    theta = plant.physical_parameters().values.copy()
    theta[2] += plant.payload_kg
    state = DynamicState(reference.position_m, reference.acceleration_m_s2, reference.alpha_rad, reference.alpha_dot_rad_s,
                         reference.alpha_ddot_rad_s2)
    return PhysicalModel(plant.geometry).regressor(state) @ theta


def motor_torques(plant: DeltaPlant, reference: JointReference, knot_spacing_m: float = KNOT_SPACING_M) -> MotorTorques:
    """`shoulder_torques` and `physical_model_torques` along `reference`, with what sizes a motor (`MotorTorques.summary`)."""
    return MotorTorques(reference.name, reference.t_s, reference.alpha_rad, reference.alpha_dot_rad_s, reference.alpha_ddot_rad_s2,
                        shoulder_torques(plant, reference, knot_spacing_m), physical_model_torques(plant, reference),
                        plant.geometry.gear_ratio, plant.payload_kg)


# -- files ----------------------------------------------------------------------------------------
def torques_table(result: MotorTorques) -> tuple[list[str], np.ndarray]:
    """The CSV's columns and rows: time, joint motion, MuJoCo's and the physical model's torques, power, motor side."""
    n = result.gear_ratio
    columns = ["t_s"]
    blocks = [result.t_s[:, None]]
    for label, values in (("alpha{}_rad", result.alpha_rad), ("alpha{}_dot_rad_s", result.alpha_dot_rad_s),
                          ("alpha{}_ddot_rad_s2", result.alpha_ddot_rad_s2), ("tau{}_nm", result.torque_nm),
                          ("tau{}_physical_nm", result.physical_torque_nm), ("power{}_w", result.power_w),
                          ("motor_tau{}_nm", result.torque_nm / n), ("motor_speed{}_rad_s", result.alpha_dot_rad_s * n)):
        columns += [label.format(i) for i in (1, 2, 3)]
        blocks.append(values)
    return columns, np.concatenate(blocks, axis=1)


def write_torques(result: MotorTorques, folder: str | os.PathLike, stem: str, identity: dict | None = None,
                  figure: bool = True) -> dict[str, Path]:
    """Write ``<stem>.csv`` (`torques_table`), ``<stem>.json`` (the summary and `identity`) and ``<stem>.png`` into `folder`, each whole."""
    import io

    from deltasim.outputs import inside, write_json, write_text

    columns, rows = torques_table(result)
    buffer = io.StringIO()
    np.savetxt(buffer, rows, delimiter=",", header=",".join(columns), comments="", fmt="%.10g")
    paths = {"csv": write_text(inside(folder, f"{stem}.csv"), buffer.getvalue())}
    document = {**(identity or {}), **result.summary(), "files": {"csv": f"{stem}.csv", "figure": f"{stem}.png" if figure else None},
                "units": "torques N·m at the shoulders (after the gearbox), positive lifting the arm; motor side: torque / N, speed × N"}
    paths["json"] = write_json(inside(folder, f"{stem}.json"), document)
    if figure:
        from deltasim.plots import plot_torques

        paths["figure"] = plot_torques(result.t_s, result.torque_nm, result.physical_torque_nm, result.alpha_dot_rad_s, result.power_w,
                                       inside(folder, f"{stem}.png"), title=result.name)
    return paths
