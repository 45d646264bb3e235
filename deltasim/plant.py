"""The MuJoCo plant: the delta robot as a real robot's drive would see it — torques in, sensors out.

`DeltaPlant` wraps the generated MJCF (`deltasim/models/delta/`) with named accessors in the paper's
conventions (base frame Σ with z along gravity, α positive downward, torque positive when it
lifts an arm), an optional payload rigidly fixed to the platform, and the diagnostics the tests
and the loop need (loop-closure error, platform tilt, static holding torques, MuJoCo warnings).

References
----------
Angel & Viola (2018), Section 2.5 (the co-simulation plant this replaces), Section 5.2 (payload).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from deltasim.dynamics import (
    LumpedParameters,
    MassProperties,
    ParameterSet,
    lumped_parameters_from,
)
from deltasim.errors import ConfigError
from deltasim.geometry import PAPER_GEOMETRY, DeltaGeometry, world_to_base
from deltasim.kinematics import DeltaKinematics, closed_chain_qpos, home_position_m
from deltasim.resources import model_dir as shipped_model_dir

if TYPE_CHECKING:
    from deltasim.scenarios import Scenario

PAYLOAD_RADIUS_M = 0.06
"""Radius of the payload cylinder hung under the platform (its shape only sets its inertia)."""
PAYLOAD_HEIGHT_M = 0.10


def _strided_view(array: np.ndarray, index: np.ndarray) -> np.ndarray:
    """A view of array[index] when the indices are evenly spaced (they are in this model)."""
    step = int(index[1] - index[0])
    if step > 0 and np.all(np.diff(index) == step):
        return array[int(index[0]) : int(index[-1]) + 1 : step]
    raise ValueError(f"indices {index} are not evenly spaced; the model layout changed")


def platform_position_from_pose(geometry: DeltaGeometry, pose: np.ndarray) -> np.ndarray:
    """Platform centre in Σ (m) from free-joint poses (..., 7) in MuJoCo's world."""
    return world_to_base(geometry, np.asarray(pose)[..., :3])


def platform_tilt_from_pose(pose: np.ndarray) -> np.ndarray:
    """Tilt (rad) of free-joint poses (..., 7): the rotation angle relative to Σ's orientation.

    Σ's world quaternion is (0, 1, 0, 0), so the relative rotation's scalar part is q·(0,1,0,0) = q_x.
    """
    q = np.asarray(pose)[..., 3:7]
    w = np.minimum(1.0, np.abs(q[..., 1]) / np.linalg.norm(q, axis=-1))
    return 2.0 * np.arccos(w)


def platform_largest_tilt_deg(pose: np.ndarray, kept: np.ndarray | None) -> np.ndarray:
    """Per run, the largest platform tilt (deg) over the kept steps of poses (steps, runs, 7):
    `platform_tilt_from_pose` is 2·acos(w), decreasing in w, so only the smallest w needs the acos."""
    q = pose[..., 3:7]
    w = np.abs(q[..., 1]) / np.linalg.norm(q, axis=-1)  # as there: acos is ill-conditioned near 1
    w = w if kept is None else np.where(kept, w, 1.0)  # a step that does not count: no tilt
    return np.degrees(2.0 * np.arccos(np.minimum(1.0, np.min(w, axis=0))))


def loop_closure_from_violation(violation: np.ndarray) -> np.ndarray:
    """Largest loop opening (m) from the connect constraints' violations (..., 3·n_loops)."""
    v = np.asarray(violation)
    v = v.reshape(v.shape[:-1] + (-1, 3))
    return np.sqrt(np.max(np.sum(v * v, axis=-1), axis=-1))


def loop_force_from_efc(force: np.ndarray) -> np.ndarray:
    """Magnitude (N) of the force each connect constraint applies, from their rows' forces (..., 3·n_loops)."""
    f = np.asarray(force)
    return np.linalg.norm(f.reshape(f.shape[:-1] + (-1, 3)), axis=-1)


def _payload_inertia(mass_kg: float) -> list[float]:
    """Principal inertia (kg·m²) of the payload: a solid cylinder of radius r, height h, axis along z."""
    r, h = PAYLOAD_RADIUS_M, PAYLOAD_HEIGHT_M
    return [mass_kg * (3 * r * r + h * h) / 12, mass_kg * (3 * r * r + h * h) / 12, mass_kg * r * r / 2]


_STATE_KIND = mujoco.mjtState.mjSTATE_INTEGRATION
"""What `DeltaPlant.get_state` copies: MuJoCo's integration state (time, qpos, qvel, act, warm start, ...)."""

LOOP_SENSOR_PREFIX = "loop_"
"""Name prefix of the optional `framepos` sensors of the loops' two ends (``loop_rod1a_end``,
``loop_platform_joint1a``, ...): MuJoCo's own positions of what each connect constraint ties."""


def _compile(scene_path: Path, payload_kg: float, offset_m: tuple[float, float, float], loop_sensors: bool,
             textures: bool = True) -> mujoco.MjModel:
    """The plant's MuJoCo model: the scene, with a payload if `payload_kg` > 0, with the loops'
    end-point sensors if asked (they observe, and change nothing of the dynamics), and without the
    scene's textures if not `textures` (5 MB of pixels, read only to draw)."""
    if payload_kg <= 0 and not loop_sensors and textures:
        return mujoco.MjModel.from_xml_path(str(scene_path))
    spec = mujoco.MjSpec.from_file(str(scene_path))
    if not textures:
        for material in spec.materials:
            material.textures = [""] * len(material.textures)
        for texture in list(spec.textures):
            spec.delete(texture)
    if payload_kg > 0:
        _add_payload(spec, payload_kg, offset_m)
    if loop_sensors:
        for eq in spec.equalities:
            for site in (eq.name1, eq.name2):
                sensor = spec.add_sensor(name=f"{LOOP_SENSOR_PREFIX}{site}", type=mujoco.mjtSensor.mjSENS_FRAMEPOS)
                sensor.objtype, sensor.objname = mujoco.mjtObj.mjOBJ_SITE, site
    return spec.compile()


def _add_payload(spec: mujoco.MjSpec, payload_kg: float, offset_m: tuple[float, float, float]) -> None:
    """A solid cylinder of `payload_kg` welded under the platform, its centre of mass moved by
    `offset_m` (Σ axes, m) from the platform axis."""
    platform = spec.body("platform")
    # The platform frame is Σ's orientation: +z points down, so the payload hangs at +z.
    mount_z = float(spec.site("payload_mount").pos[2])
    dx, dy, dz = offset_m
    body = platform.add_body(name="payload", pos=[dx, dy, mount_z + PAYLOAD_HEIGHT_M / 2 + dz])
    r, h = PAYLOAD_RADIUS_M, PAYLOAD_HEIGHT_M
    body.mass = payload_kg
    body.inertia = _payload_inertia(payload_kg)
    body.explicitinertial = True
    body.add_geom(
        name="payload", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r, h / 2, 0], contype=0, conaffinity=0,
        density=0, group=2, rgba=[0.8, 0.45, 0.1, 1.0],
    )


def payload_variant(template: DeltaPlant, payload_kg: float, offset_m: tuple[float, float, float]) -> mujoco.MjModel:
    """A copy of a plant's model (built with a payload) carrying another payload: the model
    `DeltaPlant` compiles for that payload, without compiling (used to build many runs' models).

    Mass, inertia and position of the payload body are set and MuJoCo's derived constants
    recomputed (`mj_setConst`); the result equals the compiled model field for field.
    """
    if template.payload_kg <= 0:
        raise ValueError("payload_variant needs a template plant that carries a payload")
    m = copy.copy(template.model)
    b = m.body("payload").id
    mount_z = float(m.site_pos[m.site("payload_mount").id][2])
    dx, dy, dz = offset_m
    position = np.array([dx, dy, mount_z + PAYLOAD_HEIGHT_M / 2 + dz])
    m.body_ipos[b] += position - m.body_pos[b]  # the compiler keeps the inertial frame with the body
    m.body_pos[b] = position
    m.body_mass[b] = payload_kg
    m.body_inertia[b] = _payload_inertia(payload_kg)
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


def route_mujoco_warnings_to_logging() -> None:
    """Send MuJoCo's warning text to the `deltasim.mujoco` logger (debug level) instead of stdout
    and ``MUJOCO_LOG.TXT``: the loop detects instabilities itself and reports them as
    `DivergenceError`. Process-wide; the CLI and the batch workers call it."""
    import logging

    logger = logging.getLogger("deltasim.mujoco")
    mujoco.set_mju_user_warning(lambda message: logger.debug("MuJoCo: %s", message))


SIMULATION_WARNINGS = {
    "mjWARN_BADCTRL": "MuJoCo refused a motor command (not finite, or beyond its limit of 1e10) and set every control to zero",
    "mjWARN_BADQACC": "MuJoCo reset the simulation after a bad acceleration",
    "mjWARN_BADQPOS": "MuJoCo reset the simulation after a bad position",
    "mjWARN_BADQVEL": "MuJoCo reset the simulation after a bad velocity",
    "mjWARN_CNSTRFULL": "MuJoCo ran out of memory for constraints and dropped some",
    "mjWARN_CONTACTFULL": "MuJoCo ran out of memory for contacts and dropped some",
    "mjWARN_INERTIA": "MuJoCo found a body with an invalid inertia",
}
"""MuJoCo's warnings, each a change it made to the simulation by itself (zeroed controls, a reset,
dropped constraints): none may pass silently (`DeltaPlant.stopping_warning`)."""
_SIMULATION_WARNING_INDEXES = tuple((int(getattr(mujoco.mjtWarning, name)), (name.removeprefix("mjWARN_"), what))
                                    for name, what in SIMULATION_WARNINGS.items())


class DeltaPlant:
    """The simulated robot. Units: SI, paper conventions (see module docstring).

    Parameters
    ----------
    geometry
        Must be the geometry the model in `model_dir` was generated from (the default pair is
        the authors' prototype and its model, ``deltasim/models/delta``).
    model_dir
        Folder holding the model's ``scene.xml``; None for the model shipped in the package
        (`deltasim.resources.model_dir`).
    payload_kg
        Mass rigidly fixed under the platform (Section 5.2 uses 10 kg); 0 for none.
    payload_offset_m
        Offset of the payload's centre of mass from its place on the platform axis (Σ axes, m).
    shoulder_viscous_nms, shoulder_coulomb_nm
        Friction at the three shoulders, added to the model's own (MuJoCo ``damping`` and
        ``frictionloss``): a plant effect the controller does not know.
    loop_sensors
        Add `framepos` sensors at both ends of every loop (`LOOP_SENSOR_PREFIX`), so that a
        rollout's sensor data carries the loops' closure (`deltasim.lockstep`).
    textures
        Keep the scene's textures (skybox, floor: 5 MB a model); False for plants that are never
        drawn (`PlantBatch`), whose physics is the same.
    substeps
        Physics steps per `step` call (the control period is ``substeps * model timestep``).
    model_files
        The model folder's files by relative path (``scene.xml``, ``delta.xml``, ``assets/*.stl``),
        compiled from memory instead of `model_dir` (a description being checked: nothing written).
    model
        A model built by `variant_model` for these arguments (payload, friction, sensors,
        textures), used instead of compiling the scene: a plant per episode at the cost of a
        model copy (about 1 ms) instead of a compilation (about 30 ms).
    """

    def __init__(
        self,
        geometry: DeltaGeometry = PAPER_GEOMETRY,
        model_dir: str | Path | None = None,
        payload_kg: float = 0.0,
        substeps: int = 1,
        payload_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        shoulder_viscous_nms: float = 0.0,
        shoulder_coulomb_nm: float = 0.0,
        loop_sensors: bool = False,
        textures: bool = True,
        model_files: Mapping[str, bytes] | None = None,
        model: mujoco.MjModel | None = None,
    ):
        if not (math.isfinite(payload_kg) and payload_kg >= 0):
            raise ConfigError(f"payload mass must be >= 0 kg, got {payload_kg!r}")
        for name, value in (("shoulder viscous friction", shoulder_viscous_nms), ("shoulder Coulomb friction", shoulder_coulomb_nm)):
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be >= 0, got {value!r}")
        if int(substeps) < 1:
            raise ConfigError(f"substeps must be >= 1, got {substeps!r}")
        self.geometry = geometry
        self.kinematics = DeltaKinematics(geometry)
        self.payload_kg = float(payload_kg)
        self.substeps = int(substeps)
        if model is not None:  # a variant of a compiled model (`variant_model`): no compilation
            self.model = model
        elif model_files is not None:  # a model not written anywhere (checking a description): compiled from memory
            if payload_kg > 0 or loop_sensors or not textures or model_dir is not None:
                raise ValueError("model_files compiles the model as it is: no payload, loop sensors, texture stripping or model_dir")
            self.model = mujoco.MjModel.from_xml_string(model_files["scene.xml"].decode(), assets=dict(model_files))
        else:
            scene = Path(shipped_model_dir() if model_dir is None else model_dir) / "scene.xml"
            if not scene.is_file():
                raise ConfigError(f"model not found: {scene} (run scripts/build_model.py)")
            self.model = _compile(scene, payload_kg, payload_offset_m, loop_sensors, textures)
        m = self.model
        self._shoulder_qpos = np.array([m.jnt_qposadr[m.joint(f"shoulder{i}").id] for i in (1, 2, 3)])
        self._shoulder_dof = np.array([m.jnt_dofadr[m.joint(f"shoulder{i}").id] for i in (1, 2, 3)])
        if model is None:  # a model from `variant_model` has its friction already
            m.dof_damping[self._shoulder_dof] += shoulder_viscous_nms
            m.dof_frictionloss[self._shoulder_dof] += shoulder_coulomb_nm
        self.data = mujoco.MjData(self.model)
        free = m.joint("platform")
        self._platform_qpos = int(m.jnt_qposadr[free.id])
        self._platform_dof = int(m.jnt_dofadr[free.id])
        self._actuators = np.array([m.actuator(f"motor{i}").id for i in (1, 2, 3)])
        self._bad_qacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
        self._substep_range = range(self.substeps)
        self.control_period_s = m.opt.timestep * self.substeps
        self._make_views()
        self.reset()

    # -- state -----------------------------------------------------------------------------------
    def reset(self, position_m: np.ndarray | None = None) -> None:
        """Put the robot at rest at platform position p (Σ, m; default home) with every loop closed."""
        p = home_position_m(self.geometry) if position_m is None else np.asarray(position_m, float)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = closed_chain_qpos(self.geometry, p, self.kinematics)
        mujoco.mj_forward(self.model, self.data)
        # MuJoCo orders its constraint rows equality, friction, limits (contacts are off): the
        # loops' rows come first at fixed places, the shoulders' friction rows (if any) follow,
        # and limit rows exist only while a joint is at its stop (none at a closed-chain start).
        d, n_loop = self.data, 3 * self.model.neq
        if not np.all(d.efc_type[:n_loop] == mujoco.mjtConstraint.mjCNSTR_EQUALITY):  # a bug, not bad input
            raise RuntimeError(f"expected the first {n_loop} constraint rows to be the loops', MuJoCo has {d.efc_type[:n_loop]}")
        self.free_constraint_rows = int(d.nefc)
        """Constraint rows when no joint is at a stop (the loops and the friction rows)."""
        # MuJoCo lays its constraint arrays out by row count: these views are valid while the
        # count is `free_constraint_rows` (no joint at a stop); read `data.efc_*` afresh otherwise.
        self.loop_violation_view = d.efc_pos[:n_loop]
        self.loop_force_view = d.efc_force[:n_loop]
        """Forces of the loops' constraint rows (N), computed during the last step (`loop_force_from_efc`)."""

    @property
    def shoulder_qpos(self) -> np.ndarray:
        """Indices of α1..3 in MuJoCo's qpos."""
        return self._shoulder_qpos

    @property
    def shoulder_dofs(self) -> np.ndarray:
        """Indices of α̇1..3 in MuJoCo's qvel (the shoulders' degrees of freedom)."""
        return self._shoulder_dof

    @property
    def time_s(self) -> float:
        """Simulation time (s)."""
        return float(self.data.time)

    def alpha_rad(self) -> np.ndarray:
        """Joint angles α (rad, positive down), shape (3,) (a copy)."""
        return self.alpha_view.copy()

    def alpha_dot_rad_s(self) -> np.ndarray:
        """Joint velocities α̇ (rad/s), shape (3,) (a copy)."""
        return self.alpha_dot_view.copy()

    def platform_position_m(self) -> np.ndarray:
        """Platform centre in Σ (m), from MuJoCo's body pose."""
        return platform_position_from_pose(self.geometry, self.platform_pose_view)

    def platform_tilt_rad(self) -> float:
        """Angle (rad) between the platform's orientation and the base's (zero for a perfect delta)."""
        return float(platform_tilt_from_pose(self.platform_pose_view))

    def loop_closure_error_m(self) -> float:
        """Largest distance between a rod end and its platform joint (m), over the six loops.

        Read from the equality constraints' violation of the last computed state (after `step`,
        the state at the start of that step)."""
        return float(loop_closure_from_violation(self.data.efc_pos[: self.loop_violation_view.size]))

    # -- zero-copy views for the 1 kHz loop (live MuJoCo memory; copy before keeping) ----------
    def _make_views(self) -> None:
        d = self.data
        self.alpha_view = _strided_view(d.qpos, self._shoulder_qpos)
        self.alpha_dot_view = _strided_view(d.qvel, self._shoulder_dof)
        self.platform_pose_view = d.qpos[self._platform_qpos : self._platform_qpos + 7]
        self.ctrl_view = _strided_view(d.ctrl, self._actuators)
        self.body_xpos_view = d.xpos
        """World positions of every body (nbody, 3) as of the last step's forward pass (for /tf)."""
        self.body_xquat_view = d.xquat
        """World orientations (w, x, y, z) of every body (nbody, 4), same instant."""
        self.warning_counts_view = d.warning.number
        """How often MuJoCo raised each of its warnings (`mujoco.mjtWarning` order), live."""

    # -- actuation -------------------------------------------------------------------------------
    def step(self, torque_nm: np.ndarray) -> None:
        """Apply motor torques (N·m, positive lifts the arm) for one control period.

        After the call, the state views hold the new state, while `loop_violation_view` and the
        body poses hold the values MuJoCo computed for the state at the start of the period.
        """
        self.ctrl_view[:] = torque_nm
        model, data = self.model, self.data
        for _ in self._substep_range:
            mujoco.mj_step(model, data)

    def set_configuration(self, qpos: np.ndarray) -> None:
        """Pose every joint (a full qpos, e.g. `kinematics.closed_chain_qpos`) without simulating: for replay."""
        self.data.qpos[:] = qpos
        mujoco.mj_forward(self.model, self.data)

    def at_stops(self) -> list[str]:
        """Names of the joints held by a mechanical stop (their limit is active) in the last step."""
        d, m = self.data, self.model
        rows = np.flatnonzero(d.efc_type[: d.nefc] == mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT)
        return sorted({m.joint(int(d.efc_id[r])).name for r in rows})

    def stop_depths_rad(self) -> dict[str, float]:
        """How far (rad) each joint held by a mechanical stop is beyond it in the last step, by joint name:
        the shoulder's angle past its range, the rod ball joint's rotation past its cone (MuJoCo's limit rows)."""
        d, m = self.data, self.model
        rows = np.flatnonzero(d.efc_type[: d.nefc] == mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT)
        depths: dict[str, float] = {}
        for row in rows.tolist():
            name = m.joint(int(d.efc_id[row])).name
            depths[name] = max(depths.get(name, 0.0), max(0.0, -float(d.efc_pos[row])))
        return depths

    def physics_was_reset(self) -> bool:
        """True once MuJoCo has reset the simulation after a bad acceleration (an instability)."""
        return self.data.warning[self._bad_qacc].number > 0

    def stopping_warning(self) -> str | None:
        """What MuJoCo did to the simulation of its own accord, if anything, as one line: a warning
        of `SIMULATION_WARNINGS` raised since the last reset (the first in that order), else None.
        The closed loop stops there: the physics after it is not the run's any more."""
        counts = self.warning_counts_view
        if not counts.any():  # the usual case, in about a microsecond
            return None
        for index, (name, what) in _SIMULATION_WARNING_INDEXES:
            if counts[index] > 0:
                return f"{what} (MuJoCo warning {name}, {int(counts[index])} time(s))"
        return None

    def bad_acceleration_resets(self) -> int:
        """How many times MuJoCo has reset the simulation after a bad acceleration."""
        return int(self.data.warning[self._bad_qacc].number)

    def loop_rows(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """(violation (m), force (N), moved) of the loops' constraint rows MuJoCo computed during the
        last step (for the state it started from). While no joint is at a stop these are the
        zero-copy views `loop_violation_view`, `loop_force_view`; a stop's rows move MuJoCo's
        arrays (``moved``), and then they are fresh slices, valid until the next step."""
        d = self.data
        if d.nefc == self.free_constraint_rows:
            return self.loop_violation_view, self.loop_force_view, False
        n = self.loop_violation_view.size
        return d.efc_pos[:n], d.efc_force[:n], True

    def loop_closure_now_m(self) -> float:
        """Largest loop opening (m) of the current state (MuJoCo's position stage, computed now)."""
        mujoco.mj_fwdPosition(self.model, self.data)
        return float(loop_closure_from_violation(self.data.efc_pos[: self.loop_violation_view.size]))

    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(MuJoCo's integration state, its warning counts): everything `set_state` needs to come back here."""
        buffer = np.empty(mujoco.mj_stateSize(self.model, _STATE_KIND))
        mujoco.mj_getState(self.model, self.data, buffer, _STATE_KIND)
        return buffer, np.array([w.number for w in self.data.warning], dtype=np.int64)

    def state_size(self) -> int:
        """Length of `get_state`'s integration state (it depends on the model)."""
        return int(mujoco.mj_stateSize(self.model, _STATE_KIND))

    def set_state(self, state: np.ndarray, warnings: np.ndarray) -> None:
        """Go back (or forward) to a state from `get_state`."""
        mujoco.mj_setState(self.model, self.data, state, _STATE_KIND)
        for w, count in zip(self.data.warning, warnings.tolist()):
            w.number = count

    # -- inverse dynamics ------------------------------------------------------------------------
    def tree_forces(self, qpos: np.ndarray, qvel: np.ndarray, qacc: np.ndarray) -> np.ndarray:
        """The generalized forces f = M(q) q̈ + c(q, q̇) − f_passive(q, q̇) that the model's kinematic
        tree needs to move with given states: MuJoCo's recursive Newton–Euler (`mj_rne` with the
        accelerations: body inertias, Coriolis, centrifugal and gravity terms) plus the joints'
        armature times q̈, minus the passive forces (`mj_passive`: the joints' damping). The loops'
        equality constraints and the joints' limits are left out: f is what the motors and the
        loops' constraint forces supply together (`deltasim.inverse_dynamics` separates the two).

        Parameters
        ----------
        qpos
            (N, nq) configurations.
        qvel, qacc
            (N, V, nv): V velocity and acceleration states at each configuration (the positions'
            kinematics are computed once per configuration).

        Returns
        -------
        (N, V, nv) generalized forces; equal to MuJoCo's `mj_inverse` with the constraints disabled
        (``tests/test_inverse_dynamics.py``).
        """
        m = self.model
        qpos, qvel, qacc = (np.ascontiguousarray(x, dtype=float) for x in (qpos, qvel, qacc))
        if qpos.ndim != 2 or qpos.shape[1] != m.nq or qvel.ndim != 3 or qvel.shape[::2] != (len(qpos), m.nv) or qacc.shape != qvel.shape:
            raise ValueError(f"expected qpos (N, {m.nq}), qvel and qacc (N, V, {m.nv}), got {qpos.shape}, {qvel.shape}, {qacc.shape}")
        data = mujoco.MjData(m)  # the plant's own state stays as it is
        out = np.empty(qvel.shape)
        if not (m.jnt_stiffness.any() or m.body_gravcomp.any() or m.ntendon or m.opt.density or m.opt.viscosity):
            # the passive forces are the joints' damping alone (deltasim's models): −damping ∘ q̇, without a call per state
            kinematics, com_position, com_velocity, rne = mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_comVel, mujoco.mj_rne
            qpos_v, qvel_v, qacc_v = data.qpos, data.qvel, data.qacc
            same = np.concatenate([np.zeros((len(qpos), 1), dtype=bool), np.all(qvel[:, 1:] == qvel[:, :-1], axis=2)], axis=1).tolist()
            for k in range(len(qpos)):
                qpos_v[:] = qpos[k]
                kinematics(m, data)
                com_position(m, data)
                for vel, acc, force, repeated in zip(qvel[k], qacc[k], out[k], same[k]):
                    if not repeated:
                        qvel_v[:] = vel
                        com_velocity(m, data)
                    qacc_v[:] = acc
                    rne(m, data, 1, force)
            return out + qacc * m.dof_armature + qvel * m.dof_damping
        passive = np.empty(qvel.shape)
        qpos_v, qvel_v, qacc_v, passive_v = data.qpos, data.qvel, data.qacc, data.qfrc_passive
        kinematics, com_position, com_velocity, rne, passive_forces = (mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_comVel,
                                                                       mujoco.mj_rne, mujoco.mj_passive)
        # a variant with the velocity of the one before it needs neither its velocity stage nor its passive forces again
        same = np.concatenate([np.zeros((len(qpos), 1), dtype=bool), np.all(qvel[:, 1:] == qvel[:, :-1], axis=2)], axis=1).tolist()
        for k in range(len(qpos)):
            qpos_v[:] = qpos[k]
            kinematics(m, data)
            com_position(m, data)
            for vel, acc, force, passive_row, repeated in zip(qvel[k], qacc[k], out[k], passive[k], same[k]):
                if repeated:
                    passive_row[:] = passive_v
                else:
                    qvel_v[:] = vel
                    com_velocity(m, data)
                    passive_forces(m, data)
                    passive_row[:] = passive_v
                qacc_v[:] = acc
                rne(m, data, 1, force)
        return out + qacc * m.dof_armature - passive

    def actuator_gears(self) -> np.ndarray:
        """The three motors' gears (generalized force on its shoulder per unit ctrl; −1: ctrl lifts the arm)."""
        return self.model.actuator_gear[self._actuators, 0].copy()

    # -- diagnostics -----------------------------------------------------------------------------
    def holding_torque_nm(self, position_m: np.ndarray) -> np.ndarray:
        """Motor torques (N·m, positive lifting) that hold the robot at rest at p (Σ, m).

        Solves the static balance of MuJoCo's own model, ``qfrc_bias = J_cᵀ λ + Bᵀ τ`` (gravity
        in every dof, the constraint Jacobian of the six connects, the actuator moment arms), by
        least squares; the residual is returned in `last_static_residual` as a check.
        """
        self.reset(position_m)
        m, d = self.model, self.data
        jc = np.zeros((d.nefc, m.nv))
        if mujoco.mj_isSparse(m):
            mujoco.mju_sparse2dense(jc, d.efc_J, d.efc_J_rownnz, d.efc_J_rowadr, d.efc_J_colind)
        else:
            jc[:] = d.efc_J[: d.nefc * m.nv].reshape(d.nefc, m.nv)
        moment = np.zeros((m.nu, m.nv))
        mujoco.mju_sparse2dense(moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
        lhs = np.vstack([jc, moment[self._actuators]]).T
        sol, *_ = np.linalg.lstsq(lhs, d.qfrc_bias, rcond=None)
        self.last_static_residual = float(np.linalg.norm(lhs @ sol - d.qfrc_bias))
        # ctrl τ produces generalized force moment·τ; holding needs moment·τ + J_cᵀλ = qfrc_bias.
        return sol[-3:]

    def link_mass_properties(self) -> dict[str, MassProperties]:
        """Mass properties of the moving links as MuJoCo compiled them (body frames, SI), by link kind."""
        m = self.model
        out = {}
        for kind, body in (("arm", "arm1"), ("rod", "rod1a"), ("platform", "platform")):
            b = m.body(body).id
            flat = np.zeros(9)
            mujoco.mju_quat2Mat(flat, m.body_iquat[b])
            rot = flat.reshape(3, 3)
            tensor = rot @ np.diag(m.body_inertia[b]) @ rot.T
            x, y, z = (float(v) for v in m.body_ipos[b])
            out[kind] = MassProperties(
                mass_kg=float(m.body_mass[b]), com_m=(x, y, z),
                inertia_kgm2=(tensor[0, 0], tensor[1, 1], tensor[2, 2], tensor[0, 1], tensor[0, 2], tensor[1, 2]),
            )
        return out

    def lumped_parameters(self) -> LumpedParameters:
        """θ1, θ5 and the effective platform mass of the simulated robot (a payload is a body of its own, not counted)."""
        return lumped_parameters_from(self.geometry, self.link_mass_properties())

    def physical_parameters(self) -> ParameterSet:
        """The physical model's base parameters (eq. 14-15) of this plant: the identification's truth."""
        return self.lumped_parameters().physical_parameters("MuJoCo model")

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised so far, by name (empty when the simulation is clean)."""
        return {
            mujoco.mjtWarning(i).name: int(self.data.warning[i].number)
            for i in range(len(self.data.warning))
            if self.data.warning[i].number > 0
        }


@dataclass(frozen=True)
class PlantVariant:
    """What makes one run's plant differ from the robot's own: the `DeltaPlant` arguments a
    scenario sets (a payload and shoulder friction)."""

    payload_kg: float = 0.0
    payload_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shoulder_viscous_nms: float = 0.0
    shoulder_coulomb_nm: float = 0.0


def plant_variant(scenario: Scenario) -> PlantVariant:
    """How a scenario changes the robot's plant: its payload and shoulder friction."""
    payload, friction = scenario.payload, scenario.friction
    offset = tuple(v * 1e-3 for v in payload.com_offset_mm) if payload is not None else (0.0, 0.0, 0.0)
    return PlantVariant(
        payload_kg=scenario.plant_payload_kg, payload_offset_m=offset,  # type: ignore[arg-type]
        shoulder_viscous_nms=friction.viscous_nms if friction is not None else 0.0,
        shoulder_coulomb_nm=friction.coulomb_nm if friction is not None else 0.0,
    )


def plant_for(scenario: Scenario, geometry: DeltaGeometry = PAPER_GEOMETRY, model_dir: str | Path | None = None) -> DeltaPlant:
    """The plant a scenario runs on: the robot with the scenario's payload and shoulder friction."""
    return DeltaPlant(geometry, model_dir=model_dir, **dataclasses.asdict(plant_variant(scenario)))


def variant_model(base: DeltaPlant, variant: PlantVariant, payload_template: DeltaPlant | None = None) -> mujoco.MjModel:
    """The model of `base`'s robot changed by `variant`, without compiling: `base`'s own model when
    the variant changes nothing, a copy with the shoulders' friction added, or with a payload
    `payload_variant` of `payload_template` (a plant of the same robot and flags built with a
    payload). `base` must carry neither payload nor friction of its own."""
    if variant.payload_kg > 0:
        if payload_template is None:
            raise ValueError("variant_model: a variant with a payload needs a payload_template")
        model = payload_variant(payload_template, variant.payload_kg, variant.payload_offset_m)
    elif variant.shoulder_viscous_nms or variant.shoulder_coulomb_nm:
        model = copy.copy(base.model)
    else:
        return base.model
    dofs = base.shoulder_dofs  # a payload is a body without joints: the same dofs
    model.dof_damping[dofs] += variant.shoulder_viscous_nms
    model.dof_frictionloss[dofs] += variant.shoulder_coulomb_nm
    return model


class PlantBatch:
    """B plants of one robot stepped together, one control step at a time: one threaded
    `mujoco.rollout` call per model layout (with or without a payload body) and step.

    Each run has its own model (shared between runs whose `PlantVariant` is the same; a payload is
    set on a copy by `payload_variant`, not compiled again) and its own full physics state
    (``mjSTATE_FULLPHYSICS``: time, qpos, qvel, ...), rows of `state`. The solver's warm start is
    carried per run (this step's acceleration, from the velocity change; the exact one is not
    among rollout's outputs), so a run does not depend on which thread stepped it before. Loop
    closure comes from the `framepos` sensors at both ends of every loop (`LOOP_SENSOR_PREFIX`),
    the positions MuJoCo's constraint rows subtract. The models carry no textures (never drawn):
    B copies of 5 MB of pixels would cost more to make than the batch's set-up otherwise.

    Parameters
    ----------
    geometry, model_dir
        The robot, as for `DeltaPlant`.
    variants
        One per run.
    threads
        Rollout threads (0 or 1: the calling thread).
    """

    def __init__(self, geometry: DeltaGeometry, model_dir: str | Path | None, variants: list[PlantVariant], threads: int = 1):
        from mujoco import rollout

        self.b = len(variants)
        self.base = DeltaPlant(geometry, model_dir=model_dir, loop_sensors=True, textures=False)
        """The plant of a run without payload or friction: kinematics, shapes and the start state."""
        base, m = self.base, self.base.model
        self._models, self._layouts = self._models_of(geometry, model_dir, variants)
        threads = max(0, int(threads))
        self._threads = threads
        self._rollout = rollout.Rollout(nthread=threads if threads > 1 else 0)
        self._datas = {layout: [mujoco.MjData(self._models[idx[0]]) for _ in range(max(1, threads))]
                       for layout, idx in self._layouts.items()}
        self._layout_models = {layout: [self._models[i] for i in idx] for layout, idx in self._layouts.items()}
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        nstate = mujoco.mj_stateSize(m, self._spec)
        self._layout_out = {layout: np.empty((len(idx), 1, nstate)) for layout, idx in self._layouts.items()}
        self._layout_sensors = {layout: np.empty((len(idx), 1, m.nsensordata)) for layout, idx in self._layouts.items()}
        self._sensors = np.empty((self.b, m.nsensordata))
        loop = [i for i in range(m.nsensor) if m.sensor(i).name.startswith(LOOP_SENSOR_PREFIX)]
        self._loop_sensors = slice(int(m.sensor_adr[loop[0]]), int(m.sensor_adr[loop[-1]]) + 3)
        self.n_loop_sensors = self._loop_sensors.stop - self._loop_sensors.start
        self.nq = m.nq
        qpos_at = 1 + np.arange(m.nq)  # FULLPHYSICS: time, qpos, qvel, ...
        self._qvel = slice(1 + m.nq, 1 + m.nq + m.nv)
        self._alpha_at, self._alpha_dot_at = qpos_at[base.shoulder_qpos], 1 + m.nq + base.shoulder_dofs
        self.dt_s = base.control_period_s
        self.state = np.empty((self.b, nstate))
        """Every run's full physics state, (B, n): ``state[:, 1:1 + nq]`` is qpos."""
        self._out = np.empty((self.b, 1, nstate))
        self._warmstart = np.zeros((self.b, m.nv))
        self._steps = 0
        self.time_ok = np.ones(self.b, dtype=bool)
        """Per run, False when MuJoCo reset it during the last step (a bad acceleration)."""
        self.loop_ends = self._sensors[:, self._loop_sensors]
        """Both ends of every loop (world frame, m) for the state the last step started from, (B, 6·2·3)."""

    def _models_of(self, geometry: DeltaGeometry, model_dir: str | Path | None, variants: list[PlantVariant]):
        """A MuJoCo model per run (shared where the variants are equal) and the runs of each layout."""
        self._geometry, self._model_dir = geometry, model_dir
        self._template: DeltaPlant | None = None
        self._cache: dict[PlantVariant, mujoco.MjModel] = {}
        models = [self._model_of(v) for v in variants]
        self._variants = list(variants)
        return models, self._layouts_of(self._variants)

    def _model_of(self, variant: PlantVariant) -> mujoco.MjModel:
        if variant not in self._cache:
            if variant.payload_kg > 0 and self._template is None:
                self._template = DeltaPlant(self._geometry, model_dir=self._model_dir, payload_kg=1.0, loop_sensors=True, textures=False)
            self._cache[variant] = variant_model(self.base, variant, self._template)
        return self._cache[variant]

    @staticmethod
    def _layouts_of(variants: list[PlantVariant]) -> dict[bool, np.ndarray]:
        layouts: dict[bool, list[int]] = {}
        for i, v in enumerate(variants):
            layouts.setdefault(v.payload_kg > 0, []).append(i)
        return {k: np.array(idx) for k, idx in layouts.items()}

    def set_variants(self, runs: list[int], variants: list[PlantVariant]) -> None:
        """Give `runs` other plants (a payload, friction: a new episode's scenario), between steps.

        Models are made as at construction (shared between equal variants; a model no run uses any
        more is dropped), and the runs regrouped by layout; their states are left as they are
        (`reset_runs` next)."""
        changed = False
        for r, v in zip(runs, variants):
            if v != self._variants[r]:
                self._variants[r], self._models[r] = v, self._model_of(v)
                changed = True
        if not changed:
            return
        used = set(self._variants)
        self._cache = {v: m for v, m in self._cache.items() if v in used}
        layouts = self._layouts_of(self._variants)
        m = self.base.model
        for layout, idx in layouts.items():
            if layout not in self._datas:
                self._datas[layout] = [mujoco.MjData(self._models[idx[0]]) for _ in range(max(1, self._threads))]
            self._layout_out[layout] = np.empty((len(idx), 1, self.state.shape[1]))
            self._layout_sensors[layout] = np.empty((len(idx), 1, m.nsensordata))
        self._layouts = layouts
        self._layout_models = {layout: [self._models[i] for i in idx] for layout, idx in layouts.items()}

    def start_state(self, position_m: np.ndarray) -> np.ndarray:
        """The full physics state of a run at rest at platform position p (Σ, m), every loop closed."""
        base = self.base
        base.reset(position_m)
        start = np.empty(self.state.shape[1])
        mujoco.mj_getState(base.model, base.data, start, self._spec)
        return start

    def reset_runs(self, runs: np.ndarray, states: np.ndarray) -> None:
        """Put `runs` in `states` (rows of `start_state`), with no warm start, between steps."""
        self.state[runs] = states
        self._warmstart[runs] = 0.0
        self.time_ok[runs] = True

    def reset(self, position_m: np.ndarray) -> None:
        """Every run at rest at platform position p (Σ, m) with every loop closed, no warm start."""
        self.state[:] = self.start_state(position_m)
        self._warmstart[:] = 0.0
        self._steps = 0
        self.time_ok[:] = True

    @property
    def alpha(self) -> np.ndarray:
        """Shoulder angles α (rad), (B, 3), a copy."""
        return self.state[:, self._alpha_at]

    @property
    def alpha_dot(self) -> np.ndarray:
        """Shoulder velocities (rad/s), (B, 3), a copy."""
        return self.state[:, self._alpha_dot_at]

    @property
    def qpos(self) -> np.ndarray:
        """Every run's qpos, (B, nq), a view valid until the next step."""
        return self.state[:, 1:1 + self.nq]

    def step(self, ctrl: np.ndarray) -> None:
        """Apply each run's motor torques (B, 3; N·m, positive lifting) for one control period."""
        state, out, warmstart = self.state, self._out, self._warmstart
        if len(self._layouts) == 1:  # every run has the same layout: no gathering
            ((layout, runs),) = self._layouts.items()
            sensors = self._layout_sensors[layout]
            self._rollout.rollout(self._layout_models[layout], self._datas[layout], state, ctrl[:, None, :], nstep=1,
                                  initial_warmstart=warmstart, state=out, sensordata=sensors, skip_checks=True)
            self._sensors[:] = sensors[:, 0]
        else:
            for layout, runs in self._layouts.items():
                sub_out, sensors = self._layout_out[layout], self._layout_sensors[layout]
                self._rollout.rollout(self._layout_models[layout], self._datas[layout], state[runs], ctrl[runs][:, None, :],
                                      nstep=1, initial_warmstart=warmstart[runs], state=sub_out, sensordata=sensors,
                                      skip_checks=True)
                out[runs] = sub_out
                self._sensors[runs] = sensors[:, 0]
        np.subtract(out[:, 0, self._qvel], state[:, self._qvel], out=warmstart)
        warmstart *= 1.0 / self.dt_s
        self._steps += 1
        # MuJoCo restarts a run's clock when it resets the run: its time did not advance by dt.
        self.time_ok = np.abs(out[:, 0, 0] - state[:, 0] - self.dt_s) < 0.5 * self.dt_s
        self.state, self._out = out[:, 0, :], state[:, None, :]  # ping-pong: the next step reads this one's output
