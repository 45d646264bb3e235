"""Inverse dynamics of the delta robot: the paper's regressor model (eq. 20) and a physical one.

Both give the motor torques τ (N·m, positive when the torque lifts the arm, i.e. acts against α)
as a linear function of parameters, ``τ_i = Y_i(state) · θ``, so that one regressor serves the
computed-torque law (eq. 25) and identification (eq. 16-21); ``forward_dynamics`` solves each for
the joint accelerations under given torques (the simulated robot of IV identification).

* `PaperModel` — eq. (20) as the authors evaluated it (``deltasim/data/reference/README.md``):
  ``τ_i = θ1 α̈_i − θ_a x sin α_i − θ_b y sin α_i + θ_c z cos α_i + θ5 cos α_i + θ_d sin α_i``
  with (θ_a, θ_b, θ_c, θ_d) = (θ2, θ3, θ4, θ6), (θ7..θ10), (θ11..θ14) for joints 1, 2, 3, the
  platform position x, y, z in **millimetres** and α̈ where the paper prints α̇. Here M(q) = θ1 I
  and C + g of eq. (24) are the remaining terms.
* `PhysicalModel` — eq. (14)-(15) solved per sample: the platform equation (14) gives the three
  Lagrange multipliers from the platform's acceleration, then the joint equation (15) gives τ.
  Base parameters θ = (I, G, M): I = θ1 = I_m + I_arm + m_b L_a² (kg·m²), G = θ5 = (m_a c_a +
  m_b L_a) g (N·m), M = m_mp + 3 m_b (kg), optionally a viscous friction coefficient (N·m·s/rad).
  The forearms are lumped as half their mass at each end, which is exact for gravity and leaves
  out only the rods' own rotational inertia (< 1 % of the torques here).

References
----------
Angel & Viola (2018), eq. (6)-(15), (20)-(21), (23)-(25).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.config import read_json_file
from deltasim.errors import ConfigError
from deltasim.geometry import DeltaGeometry
from deltasim.kinematics import DeltaKinematics
from deltasim.names import Controller, DynamicModel, ParametersPreset
from deltasim.resources import data_path

PAPER_PARAMETER_NAMES = tuple(f"theta{i}" for i in range(1, 15))
PHYSICAL_PARAMETER_NAMES = ("arm_inertia_kgm2", "arm_gravity_moment_nm", "platform_effective_mass_kg")
FRICTION_PARAMETER_NAME = "joint_viscous_friction_nms"
PAPER_JOINT_COLUMNS = ((1, 2, 3, 5), (6, 7, 8, 9), (10, 11, 12, 13))  # θa θb θc θd (0-based)
_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, eq=False)
class CTCTerms:
    """The computed-torque law along a planned trajectory, per sample k and joint (N·m):

    ``τ_k = inertia·a_k + sin_coef_k·sin α + cos_coef_k·cos α + offset_k``

    with a the outer loop's acceleration and α the measured joint angles (eq. 25). Both models
    take this form once the planner's platform state is substituted (the authors' Simulink
    wiring); arrays are (N, 3).
    """

    inertia: float
    sin_coef: np.ndarray
    cos_coef: np.ndarray
    offset: np.ndarray


@dataclass(frozen=True, eq=False)
class DynamicState:
    """What a dynamic model needs at one or many samples (arrays (..., 3), SI, Σ frame)."""

    position_m: np.ndarray
    acceleration_m_s2: np.ndarray
    alpha_rad: np.ndarray
    alpha_dot_rad_s: np.ndarray
    alpha_ddot_rad_s2: np.ndarray


class _LoopClosure:
    """The three loop-closure equations |p − C_i(α_i)|² = L_b² at one sample, in plain floats.

    Forward dynamics runs once per simulated control step (`deltasim.identification` simulates a
    model in closed loop), where numpy's per-call overhead on 3-vectors would cost ten times the
    arithmetic; so this is scalar Python. Differentiating the constraints twice gives
    D ṗ = b∘α̇ and D p̈ = b∘α̈ + c, with D's rows d_i = p − C_i, b_i = d_i·C_i', and
    c_i = (d_i·C_i'') α̇_i² − |ṗ − C_i' α̇_i|².
    """

    def __init__(self, kinematics: DeltaKinematics):
        g = kinematics.geometry
        self.kinematics = kinematics
        self.dr, self.la, self.lb2 = g.delta_r_m, g.arm_length_m, g.forearm_length_m**2
        self.cos_phi = tuple(float(v) for v in np.cos(g.chain_angles_rad))
        self.sin_phi = tuple(float(v) for v in np.sin(g.chain_angles_rad))

    def solve(self, alpha, alpha_dot, position_guess_m=None):
        """(p, D, D⁻¹, b, c, cos α, sin α) at joint angles α and velocities α̇ (p by a Newton step from the guess)."""
        la, dr = self.la, self.dr
        ca = [math.cos(a) for a in alpha]
        sa = [math.sin(a) for a in alpha]
        centres = [((dr + la * ca[i]) * self.cos_phi[i], (dr + la * ca[i]) * self.sin_phi[i], la * sa[i]) for i in range(3)]
        if position_guess_m is None:
            p = [float(v) for v in self.kinematics.forward(np.asarray(alpha, float))]
        else:
            p = [float(v) for v in position_guess_m]
        for _ in range(2):  # Newton on the constraints; from the previous step's p one step converges to < 1e-12 m
            d = [[p[0] - c[0], p[1] - c[1], p[2] - c[2]] for c in centres]
            f = [0.5 * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2] - self.lb2) for r in d]
            dinv = _inverse3(d)
            p = [p[j] - (dinv[j][0] * f[0] + dinv[j][1] * f[1] + dinv[j][2] * f[2]) for j in range(3)]
            if max(abs(v) for v in f) < 1e-14:
                break
        d = [[p[0] - c[0], p[1] - c[1], p[2] - c[2]] for c in centres]
        dinv = _inverse3(d)
        dc = [(-la * sa[i] * self.cos_phi[i], -la * sa[i] * self.sin_phi[i], la * ca[i]) for i in range(3)]
        ddc = [(-la * ca[i] * self.cos_phi[i], -la * ca[i] * self.sin_phi[i], -la * sa[i]) for i in range(3)]
        b = [d[i][0] * dc[i][0] + d[i][1] * dc[i][1] + d[i][2] * dc[i][2] for i in range(3)]
        rate = [b[i] * alpha_dot[i] for i in range(3)]
        pd = [dinv[j][0] * rate[0] + dinv[j][1] * rate[1] + dinv[j][2] * rate[2] for j in range(3)]
        c = []
        for i in range(3):
            u = [pd[j] - dc[i][j] * alpha_dot[i] for j in range(3)]
            c.append((d[i][0] * ddc[i][0] + d[i][1] * ddc[i][1] + d[i][2] * ddc[i][2]) * alpha_dot[i] ** 2 - (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]))
        return p, d, dinv, b, c, ca, sa


def _inverse3(m):
    """Inverse of a 3 × 3 matrix given as nested lists (adjugate over determinant)."""
    (a, b, c), (d, e, f), (g, h, i) = m
    co = (e * i - f * h, f * g - d * i, d * h - e * g)
    det = a * co[0] + b * co[1] + c * co[2]
    if det == 0.0 or not math.isfinite(det):
        raise ConfigError("singular configuration: the loop-closure equations have no unique solution")
    r = 1.0 / det
    return [[co[0] * r, (c * h - b * i) * r, (b * f - c * e) * r],
            [co[1] * r, (a * i - c * g) * r, (c * d - a * f) * r],
            [co[2] * r, (b * g - a * h) * r, (a * e - b * d) * r]]


def _solve3(m, v):
    inv = _inverse3(m)
    return [inv[j][0] * v[0] + inv[j][1] * v[1] + inv[j][2] * v[2] for j in range(3)]


class ForwardDynamics:
    """A model's forward dynamics at one sample: the joint accelerations α̈ under motor torques τ.

    Built by `PaperModel.forward_dynamics` / `PhysicalModel.forward_dynamics`; it keeps the last
    platform position as the starting point of the next sample's loop-closure solve, so a
    simulation that calls it once per step pays one Newton step for the forward kinematics.
    """

    def __init__(self, model: PaperModel | PhysicalModel, theta: np.ndarray, geometry: DeltaGeometry):
        self.model = model
        self.theta = tuple(float(v) for v in np.asarray(theta, float).reshape(-1))
        if len(self.theta) != len(model.parameter_names):
            raise ConfigError(f"{model.name} model: {len(model.parameter_names)} parameters expected, got {len(self.theta)}")
        self._loop = _LoopClosure(DeltaKinematics(geometry))
        self.position_m: list[float] | None = None
        """Platform position (m, Σ) of the last sample (None before the first)."""

    def reset(self) -> None:
        """Forget the last platform position (the next sample solves the forward kinematics in closed form)."""
        self.position_m = None

    def acceleration(self, alpha_rad, alpha_dot_rad_s, torque_nm) -> np.ndarray:
        """α̈ (rad/s², (3,)) at joint angles α (rad), velocities α̇ (rad/s) and motor torques τ (N·m, lifting-positive)."""
        alpha = [float(v) for v in alpha_rad]
        alpha_dot = [float(v) for v in alpha_dot_rad_s]
        terms = self._loop.solve(alpha, alpha_dot, self.position_m)
        self.position_m = terms[0]
        return np.array(self.model._joint_acceleration(self.theta, terms, alpha_dot, [float(v) for v in torque_nm]))


class PaperModel:
    """Eq. (20): 14 parameters, positions in mm (the authors' units)."""

    name = DynamicModel.PAPER.value
    parameter_names = PAPER_PARAMETER_NAMES

    def regressor(self, s: DynamicState) -> np.ndarray:
        """Y with τ = Y θ, shape (..., 3 joints, 14)."""
        alpha = np.asarray(s.alpha_rad, float)
        p_mm = np.asarray(s.position_m, float) * 1e3
        sin, cos = np.sin(alpha), np.cos(alpha)
        y = np.zeros(alpha.shape + (14,))
        y[..., :, 0] = np.asarray(s.alpha_ddot_rad_s2, float)
        y[..., :, 4] = cos
        for j, (ia, ib, ic, idd) in enumerate(PAPER_JOINT_COLUMNS):
            y[..., j, ia] = -p_mm[..., 0] * sin[..., j]
            y[..., j, ib] = -p_mm[..., 1] * sin[..., j]
            y[..., j, ic] = p_mm[..., 2] * cos[..., j]
            y[..., j, idd] = sin[..., j]
        return y

    @staticmethod
    def inertia(theta: np.ndarray) -> float:
        """M(q) = θ1 (eq. 24; negative in the lifting-torque convention)."""
        return float(theta[0])

    def forward_dynamics(self, theta: np.ndarray, geometry: DeltaGeometry) -> ForwardDynamics:
        """Eq. (20) solved for α̈: α̈_j = (τ_j − the rest of eq. 20) / θ1, p from the forward kinematics.

        Raises
        ------
        ConfigError
            If θ1 is not a positive inertia (θ1 < 0 in the lifting convention): the model then
            accelerates the arm along the torque that should lift it and cannot be simulated.
        """
        if not float(theta[0]) < 0.0:
            raise ConfigError(f"paper model: θ1 = {float(theta[0]):.4g} is not an inertia (it must be < 0 in the lifting-torque convention); cannot simulate it")
        return ForwardDynamics(self, theta, geometry)

    @staticmethod
    def _joint_acceleration(theta, terms, alpha_dot, torque) -> list[float]:
        p, _d, _dinv, _b, _c, ca, sa = terms
        x, y, z = (v * 1e3 for v in p)  # eq. (20) takes mm
        out = []
        for j, (ia, ib, ic, idd) in enumerate(PAPER_JOINT_COLUMNS):
            rest = -theta[ia] * x * sa[j] - theta[ib] * y * sa[j] + theta[ic] * z * ca[j] + theta[4] * ca[j] + theta[idd] * sa[j]
            out.append((torque[j] - rest) / theta[0])
        return out

    def ctc_terms(self, theta: np.ndarray, planned: DynamicState) -> CTCTerms:
        """Eq. (24)-(25) along the plan: τ_j = θ1 a + (−θa x − θb y + θd) sin α_j + (θc z + θ5) cos α_j."""
        p_mm = np.asarray(planned.position_m, float) * 1e3
        n = p_mm.shape[0]
        sin_coef, cos_coef = np.zeros((n, 3)), np.zeros((n, 3))
        for j, (ia, ib, ic, idd) in enumerate(PAPER_JOINT_COLUMNS):
            sin_coef[:, j] = -theta[ia] * p_mm[:, 0] - theta[ib] * p_mm[:, 1] + theta[idd]
            cos_coef[:, j] = theta[ic] * p_mm[:, 2] + theta[4]
        return CTCTerms(self.inertia(theta), sin_coef, cos_coef, np.zeros((n, 3)))


class PhysicalModel:
    """Eq. (14)-(15) with Lagrange multipliers solved per sample; 3 base parameters (+ friction)."""

    name = DynamicModel.PHYSICAL.value

    def __init__(self, geometry: DeltaGeometry, friction: bool = False):
        self.kinematics = DeltaKinematics(geometry)
        self.gravity_m_s2 = geometry.gravity_m_s2
        self.friction = friction
        self.parameter_names = PHYSICAL_PARAMETER_NAMES + ((FRICTION_PARAMETER_NAME,) if friction else ())

    def platform_load_arm(self, position_m, alpha_rad, acceleration_m_s2) -> np.ndarray:
        """Torque per kilogram of effective platform mass (N·m/kg), shape (..., 3).

        Eq. (14) with unit mass: ``2 Σ_i λ_i (p − C_i) = p̈ − g ẑ``; eq. (15): the multiplier
        acts on joint i through ∂f_i/∂α_i = −2 (p − C_i)·C_i'(α_i).
        """
        p = np.asarray(position_m, float)
        alpha = np.asarray(alpha_rad, float)
        k = self.kinematics
        d = p[..., None, :] - k.sphere_centres(alpha)
        rhs = np.asarray(acceleration_m_s2, float) - self.gravity_m_s2 * _Z
        lam = np.linalg.solve(2.0 * np.swapaxes(d, -1, -2), rhs[..., None])[..., 0]
        return -2.0 * lam * np.sum(d * k.sphere_centres_dalpha(alpha), axis=-1)

    def regressor(self, s: DynamicState) -> np.ndarray:
        """Y with τ = Y θ, shape (..., 3 joints, 3 or 4): columns −α̈, cos α, load arm (, −α̇)."""
        alpha = np.asarray(s.alpha_rad, float)
        cols = [-np.asarray(s.alpha_ddot_rad_s2, float), np.cos(alpha), self.platform_load_arm(s.position_m, alpha, s.acceleration_m_s2)]
        if self.friction:
            cols.append(-np.asarray(s.alpha_dot_rad_s, float))
        return np.stack(cols, axis=-1)

    @staticmethod
    def inertia(theta: np.ndarray) -> float:
        """The α̈ coefficient of τ: −I (lifting convention)."""
        return -float(theta[0])

    def forward_dynamics(self, theta: np.ndarray, geometry: DeltaGeometry | None = None) -> ForwardDynamics:
        """Eq. (14)-(15) solved together for α̈ (the coupled platform and arm equations).

        With D p̈ = b∘α̈ + c (the loop-closure constraints differentiated twice, `_LoopClosure`)
        and the platform equation (14), the load arm is ℓ = −b∘D⁻ᵀ(p̈ − g ẑ), so eq. (15) reads

            (I 𝟙 + M·(b bᵀ ∘ (D Dᵀ)⁻¹)) α̈ = G cos α − M b∘((D Dᵀ)⁻¹ c − g D⁻ᵀ ẑ) − b_v α̇ − τ,

        a symmetric positive-definite 3 × 3 system when I, M > 0.

        Raises
        ------
        ConfigError
            If I or M is not positive (no mass matrix to invert).
        """
        if not (float(theta[0]) > 0.0 and float(theta[2]) > 0.0):
            raise ConfigError(f"physical model: I = {float(theta[0]):.4g} kg·m² and M = {float(theta[2]):.4g} kg must be positive to simulate it")
        return ForwardDynamics(self, theta, geometry or self.kinematics.geometry)

    def _joint_acceleration(self, theta, terms, alpha_dot, torque) -> list[float]:
        _p, _d, dinv, b, c, ca, _sa = terms
        gravity_m_s2 = self.gravity_m_s2
        inertia, gravity, mass = theta[0], theta[1], theta[2]
        q = [[sum(dinv[k][i] * dinv[k][j] for k in range(3)) for j in range(3)] for i in range(3)]  # (D Dᵀ)⁻¹ = D⁻ᵀ D⁻¹
        qc = [q[i][0] * c[0] + q[i][1] * c[1] + q[i][2] * c[2] for i in range(3)]
        h = [[mass * b[i] * q[i][j] * b[j] + (inertia if i == j else 0.0) for j in range(3)] for i in range(3)]
        rhs = [gravity * ca[i] - mass * b[i] * (qc[i] - gravity_m_s2 * dinv[2][i]) - torque[i] for i in range(3)]
        if len(theta) > 3:
            rhs = [rhs[i] - theta[3] * alpha_dot[i] for i in range(3)]
        return _solve3(h, rhs)

    def ctc_terms(self, theta: np.ndarray, planned: DynamicState) -> CTCTerms:
        """Eq. (14)-(15) along the plan: τ = −I a + G cos α + M·(platform load on the plan) (− b α̇_plan).

        The Lagrange-multiplier term is evaluated on the planner's platform state, so only the
        arm's own gravity depends on the measured α; viscous friction (a fourth parameter) is fed
        forward on the planned joint velocity.
        """
        n = np.asarray(planned.alpha_rad).shape[0]
        offset = float(theta[2]) * self.platform_load_arm(planned.position_m, planned.alpha_rad, planned.acceleration_m_s2)
        if len(theta) > 3:  # viscous joint friction (regressor column −α̇)
            offset = offset - float(theta[3]) * np.asarray(planned.alpha_dot_rad_s, float)
        return CTCTerms(self.inertia(theta), np.zeros((n, 3)), np.full((n, 3), float(theta[1])), offset)


@dataclass(frozen=True, eq=False)
class ParameterSet:
    """A named parameter vector for one model, with its provenance."""

    model: str
    names: tuple[str, ...]
    values: np.ndarray
    source: str

    def to_dict(self) -> dict:
        return {"model": self.model, "source": self.source, "parameters": dict(zip(self.names, map(float, self.values)))}

    def scaled(self, inertia_scale: float, gravity_scale: float) -> ParameterSet:
        """A model mismatch: the inertia parameter (θ1 or I, the first) times `inertia_scale`, every
        other parameter (gravity, load, friction terms) times `gravity_scale`."""
        values = self.values * gravity_scale
        values[0] = self.values[0] * inertia_scale
        return ParameterSet(self.model, self.names, values,
                            f"{self.source} (inertia x{inertia_scale:g}, gravity and load x{gravity_scale:g})")

    def dynamic_model(self, geometry: DeltaGeometry) -> PaperModel | PhysicalModel:
        """The model these parameters belong to (with friction when the set has its coefficient)."""
        if self.model == DynamicModel.PAPER:
            return PaperModel()
        return PhysicalModel(geometry, friction=FRICTION_PARAMETER_NAME in self.names)


AUTHORS_THETA_PATH = data_path("reference", "authors_theta.csv")


def load_authors_theta(path: str | Path = AUTHORS_THETA_PATH) -> ParameterSet:
    """The authors' identified θ1..θ14 (their Simulink model's vector)."""
    with open(path, newline="") as f:
        rows = {r["parameter"]: float(r["value"]) for r in csv.DictReader(f)}
    return ParameterSet(DynamicModel.PAPER.value, PAPER_PARAMETER_NAMES, np.array([rows[n] for n in PAPER_PARAMETER_NAMES]), f"authors ({Path(path).name})")


def load_parameters(source: str | Path) -> ParameterSet:
    """`authors` (default θ) or a JSON parameter file written by `deltasim identify`."""
    if str(source) == ParametersPreset.AUTHORS:
        return load_authors_theta()
    path = Path(source)
    data = read_json_file(path, "parameter file", ConfigError)
    keys = sorted(data) if isinstance(data, dict) else []
    if not isinstance(data, dict) or "model" not in data or "parameters" not in data:
        what = f"keys {', '.join(keys)}" if keys else f"a JSON {type(data).__name__}"
        hint = "; it looks like a gains file: pass it to --gains" if set(keys) & set(Controller.values()) else ""
        raise ConfigError(f"parameter file {path} has no 'model' and 'parameters' keys (it has {what}){hint}; "
                          "`deltasim identify` writes parameter files")
    return parameters_from_dict(data, f"parameter file {path}", str(path))


def parameters_from_dict(data: dict, where: str = "parameters", source: str | None = None) -> ParameterSet:
    """A parameter set from its JSON form ``{"model", "parameters": {name: value}}`` (a file, a log's metadata).

    The names are put in the model's canonical order (the CTC law and the regressor index by
    position); the physical model's friction coefficient is optional.
    """
    try:
        model = data["model"]
        params = data["parameters"]
    except (KeyError, TypeError) as exc:
        raise ConfigError(f"cannot read {where}: missing {exc}") from None
    if not DynamicModel.has(model) or not isinstance(params, dict):
        raise ConfigError(f"{where}: 'model' must be paper or physical and 'parameters' an object, got model {model!r}")
    if model == DynamicModel.PAPER:
        names = PAPER_PARAMETER_NAMES
    else:  # canonical order (the CTC law and the regressor index by position), friction optional
        names = PHYSICAL_PARAMETER_NAMES + ((FRICTION_PARAMETER_NAME,) if FRICTION_PARAMETER_NAME in params else ())
    missing = [n for n in names if n not in params]
    unknown = sorted(set(params) - set(names))
    if missing or unknown:
        raise ConfigError(f"{where}: {model} model needs {', '.join(names)} (missing {missing}, unknown {unknown})")
    try:
        values = np.array([float(params[n]) for n in names])
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: every parameter must be a number") from None
    if not np.all(np.isfinite(values)):
        raise ConfigError(f"{where}: non-finite parameter value in {dict(zip(names, values.tolist()))}")
    _check_physical_meaning(model, dict(zip(names, values.tolist())), where)
    return ParameterSet(model, tuple(names), values, source if source is not None else str(data.get("source", where)))


MAX_INERTIA_KGM2 = 1000.0
"""Largest inertia a parameter file may give one shoulder (the authors' θ1 is 0.18 kg·m²)."""
MAX_MASS_KG = 10000.0
"""Largest effective platform mass (the links are at most 1000 kg each, the payload 1000 kg)."""
MAX_MOMENT_NM = 1e5
"""Largest gravity moment (or θ term) in N·m (the authors' θ5 is 2.2 N·m)."""


def _check_physical_meaning(model: str, values: dict[str, float], where: str) -> None:
    """Refuse parameters no robot has: a negative or absurd inertia, mass or friction, with its unit and range."""
    def refuse(name: str, value: float, unit: str, low: str, high: float, why: str) -> None:
        raise ConfigError(f"{where}: {name} = {value:.4g} {unit} is outside [{low}, {high:g}] {unit}: {why}")

    if model == DynamicModel.PHYSICAL:
        inertia, mass = values["arm_inertia_kgm2"], values["platform_effective_mass_kg"]
        if not 0.0 < inertia <= MAX_INERTIA_KGM2:
            refuse("arm_inertia_kgm2", inertia, "kg·m²", "0 (excluded)", MAX_INERTIA_KGM2, "an inertia is positive")
        if not 0.0 <= mass <= MAX_MASS_KG:
            refuse("platform_effective_mass_kg", mass, "kg", "0", MAX_MASS_KG, "a mass is not negative")
        if not abs(values["arm_gravity_moment_nm"]) <= MAX_MOMENT_NM:
            refuse("arm_gravity_moment_nm", values["arm_gravity_moment_nm"], "N·m", f"-{MAX_MOMENT_NM:g}", MAX_MOMENT_NM,
                   "no shoulder of a delta carries such a moment")
        friction = values.get(FRICTION_PARAMETER_NAME)
        if friction is not None and not 0.0 <= friction <= MAX_INERTIA_KGM2:
            refuse(FRICTION_PARAMETER_NAME, friction, "N·m·s/rad", "0", MAX_INERTIA_KGM2, "friction dissipates energy")
    else:
        theta1 = values["theta1"]
        if not -MAX_INERTIA_KGM2 <= theta1 < 0.0:  # eq. 24: M = θ1, negative in the lifting-torque convention
            refuse("theta1", theta1, "kg·m²", f"-{MAX_INERTIA_KGM2:g}", 0.0,
                   "θ1 is minus the inertia a shoulder sees (eq. 24, lifting-torque convention), so it is negative")
        for name, value in values.items():
            if not abs(value) <= MAX_MOMENT_NM:
                refuse(name, value, "(SI)", f"-{MAX_MOMENT_NM:g}", MAX_MOMENT_NM, "no term of eq. 20 is that large for a delta")


# -- the physical constants behind the paper's θ ------------------------------------------------
@dataclass(frozen=True)
class MassProperties:
    """Mass properties of one link in its body frame (SI): mass, centre of mass, inertia about the COM."""

    mass_kg: float
    com_m: tuple[float, float, float]
    inertia_kgm2: tuple[float, float, float, float, float, float]  # ixx iyy izz ixy ixz iyz about the COM


@dataclass(frozen=True)
class LumpedParameters:
    """The physical constants behind the paper's θ (eq. 15, 20)."""

    arm_inertia_kgm2: float
    """θ1 = I_m + I_arm(shoulder axis) + m_b L_a²: inertia seen by one motor, with the elbow share
    m_b of the forearm (half its two rods) as a point mass at the elbow."""
    arm_gravity_moment_nm: float
    """θ5 = (m_a c_a + m_b L_a) g: the arm's gravity torque at α = 0 (c_a: arm COM distance)."""
    platform_effective_mass_kg: float
    """m_mp + 3 m_b: the platform plus the platform-side halves of the six rods (eq. 14)."""
    forearm_end_mass_kg: float
    """m_b as read in eq. (14)-(15): half of one forearm (= one rod's mass), lumped at each end."""

    def physical_parameters(self, source: str) -> ParameterSet:
        """The physical model's base parameters (I, G, M) as a parameter set."""
        values = np.array([self.arm_inertia_kgm2, self.arm_gravity_moment_nm, self.platform_effective_mass_kg])
        return ParameterSet(DynamicModel.PHYSICAL.value, PHYSICAL_PARAMETER_NAMES, values, source)


def lumped_parameters_from(g: DeltaGeometry, links: dict[str, MassProperties]) -> LumpedParameters:
    """θ1, θ5 and the effective platform mass from the links' mass properties (arm frame: x to the
    elbow, y along the hinge axis; rod frame: z from the elbow ball to the platform ball; keys
    ``arm``, ``rod``, ``platform``).

    Each rod is lumped at its two ends in proportion to where its centre of mass lies, m (1 − c/L_b)
    at the elbow and m c/L_b at the platform: exact for its gravity and its ends' translations (half
    and half for a rod whose centre of mass is at its middle, the paper's m_b at each end).
    """
    arm = links["arm"]
    com = np.array(arm.com_m)
    iyy = arm.inertia_kgm2[1]
    # Inertia about the hinge axis (body y through the origin): I_yy(COM) + m (x_c² + z_c²).
    i_arm = iyy + arm.mass_kg * (com[0] ** 2 + com[2] ** 2)
    rod = links["rod"]
    bottom = min(1.0, max(0.0, rod.com_m[2] / g.forearm_length_m)) if rod.mass_kg > 0 else 0.5
    elbow_share, platform_share = 2 * rod.mass_kg * (1.0 - bottom), 2 * rod.mass_kg * bottom  # a forearm is two rods
    return LumpedParameters(
        arm_inertia_kgm2=float(g.reflected_motor_inertia_kgm2 + i_arm + elbow_share * g.arm_length_m**2),
        arm_gravity_moment_nm=float((arm.mass_kg * com[0] + elbow_share * g.arm_length_m) * g.gravity_m_s2),
        platform_effective_mass_kg=links["platform"].mass_kg + 3 * platform_share,
        forearm_end_mass_kg=rod.mass_kg,
    )
