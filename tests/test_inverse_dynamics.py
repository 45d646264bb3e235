"""Motor sizing by inverse dynamics: MuJoCo's closed-chain inverse dynamics against outside truths.

Truths: MuJoCo's own `mj_inverse` (constraints off) and static balance, finite differences of the
closed-chain configuration, MuJoCo's forward simulation driven by the computed torques, and a
point-mass delta whose inverse dynamics this file derives in closed form (Lagrange with
multipliers), independently of deltasim's dynamics.
"""

import copy
import json

import mujoco
import numpy as np
import pytest

from deltasim.cli import ExitCode, main
from deltasim.geometry import PAPER_GEOMETRY
from deltasim.inverse_dynamics import MotorTorques, motor_torques, physical_model_torques, shoulder_torques, velocity_map
from deltasim.kinematics import closed_chain_qpos, closed_chain_states
from deltasim.plant import DeltaPlant
from deltasim.robot import robot_folder
from deltasim.trajectory import joint_reference, named_trajectory, sample, trajectory_from_dict

FAST = trajectory_from_dict({"name": "fast", "waypoints_mm": [[0, 0, 360], [0, 0, 560], [250, 0, 520], [-150, 200, 450], [0, -250, 600],
                                                              [0, 0, 360]], "speed_mm_s": 600, "blend_s": 0.12, "dwell_s": 0.0, "start_time_s": 0.0})
"""3.5 s through the workspace at 0.6 m/s (6× the authors' speed), no holds at its corners."""


@pytest.fixture(scope="module")
def plant():
    return DeltaPlant()


def test_closed_chain_states_are_mujocos_kinematics(plant):
    """qpos closes every loop; qvel keeps them closed (MuJoCo's constraint velocity); qacc keeps them closed to
    second order (the loops' two ends accelerate alike, from MuJoCo's `mj_rnePostConstraint`); the shoulders and
    the platform move as finite differences of the configuration say (the rods' spin is free: not compared)."""
    m, d = plant.model, mujoco.MjData(plant.model)
    h = 1e-5
    for t0 in (2.1, 6.3, 9.1):
        t = np.array([t0 - h, t0, t0 + h])
        p, v, a = sample(named_trajectory("T1"), t)
        qpos, qvel, qacc = closed_chain_states(plant.geometry, p, v, a)
        assert np.allclose(qpos[1], closed_chain_qpos(plant.geometry, p[1]), rtol=0, atol=1e-15)
        d.qpos[:], d.qvel[:] = qpos[1], qvel[1]
        mujoco.mj_forward(m, d)
        rows = 3 * m.neq
        assert np.max(np.abs(d.efc_pos[:rows])) < 1e-9 and np.max(np.abs(d.efc_vel[:rows])) < 1e-10  # m, m/s
        d.qacc[:] = qacc[1]
        mujoco.mj_rnePostConstraint(m, d)
        for e in range(m.neq):
            ends = []
            for site in (m.eq_obj1id[e], m.eq_obj2id[e]):
                acc = np.zeros(6)
                mujoco.mj_objectAcceleration(m, d, mujoco.mjtObj.mjOBJ_SITE, site, acc, 0)
                ends.append(acc[3:])
            assert np.max(np.abs(ends[0] - ends[1])) < 1e-9  # m/s²
        before, after = np.zeros(m.nv), np.zeros(m.nv)
        mujoco.mj_differentiatePos(m, before, h, qpos[0], qpos[1])
        mujoco.mj_differentiatePos(m, after, h, qpos[1], qpos[2])
        kept = np.r_[plant.shoulder_dofs, np.arange(m.nv - 6, m.nv)]
        assert np.max(np.abs(0.5 * (before + after) - qvel[1])[kept]) < 1e-7
        assert np.max(np.abs((after - before) / h - qacc[1])[kept]) < 1e-3  # central second difference, h = 1e-5 s


@pytest.mark.parametrize("springs", [False, True])
def test_tree_forces_are_mj_inverse_without_constraints(plant, springs):
    """Both ways of getting the passive forces: the joints' damping alone (deltasim's models), and MuJoCo's
    `mj_passive` (here because the shoulders are given springs)."""
    if springs:
        plant = DeltaPlant()
        plant.model.jnt_stiffness[:] = 0.3
    reference = joint_reference(FAST, plant.kinematics)
    k = np.arange(0, len(reference), 311)
    qpos, qvel, qacc = closed_chain_states(plant.geometry, reference.position_m[k], reference.velocity_m_s[k], reference.acceleration_m_s2[k])
    ours = plant.tree_forces(qpos, qvel[:, None], qacc[:, None])[:, 0]
    model = copy.copy(plant.model)
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    data = mujoco.MjData(model)
    for row in range(len(k)):
        data.qpos[:], data.qvel[:], data.qacc[:] = qpos[row], qvel[row], qacc[row]
        mujoco.mj_inverse(model, data)
        assert np.max(np.abs(data.qfrc_inverse - ours[row])) < 1e-10


def test_at_rest_the_torques_are_mujocos_static_balance(plant):
    for position in ([0, 0, 0.36], [0.2, 0, 0.5], [-0.1, 0.15, 0.45]):
        p = np.array([position] * 4, float)
        spec = trajectory_from_dict({"name": "hold", "waypoints_mm": [list(p[0] * 1e3), list(p[0] * 1e3 + [0, 0, 1])]})
        reference = joint_reference(spec, plant.kinematics, duration_s=0.003)
        tau = shoulder_torques(plant, reference)
        assert np.allclose(tau, plant.holding_torque_nm(p[0]), rtol=0, atol=1e-9)


def test_mj_inverse_with_the_loops_is_not_the_balance(plant):
    """What the module docstring says of `mj_inverse` with the equality constraints: from exactly closed loops its
    shoulder forces are the constraints' softness, not the motors' share (at home: 0.2 instead of 1.95 N·m)."""
    data = mujoco.MjData(plant.model)
    data.qpos[:] = closed_chain_qpos(plant.geometry, np.array([0, 0, 0.36]))
    mujoco.mj_inverse(plant.model, data)
    soft = data.qfrc_inverse[plant.shoulder_dofs] / plant.actuator_gears()
    assert np.all(np.abs(soft - plant.holding_torque_nm(np.array([0, 0, 0.36]))) > 1.0)


@pytest.mark.parametrize("name", ["T1", "fast"])
def test_knots_agree_with_mujoco_at_every_sample(plant, name):
    """The default (coefficients splined between knots every 20 mm of travel) against MuJoCo at every sample."""
    reference = joint_reference(named_trajectory("T1") if name == "T1" else FAST, plant.kinematics)
    exact = shoulder_torques(plant, reference, knot_spacing_m=0.0)
    fast = shoulder_torques(plant, reference)
    rms = np.sqrt(np.mean(exact**2, axis=0))
    assert np.max(np.abs(fast - exact) / rms) < 2e-4  # measured 1.3e-5 (T1), 7.5e-5 (fast)
    assert np.max(np.abs(shoulder_torques(plant, reference, 0.005) - exact) / rms) < 2e-6  # measured 1.3e-7, 6e-7


def test_mujoco_driven_by_the_torques_follows_the_motion(plant):
    """Open loop, no feedback: MuJoCo's own (soft-loop) simulation driven by the torques stays on the motion; the
    analytic model's torques (rods lumped at their ends) or 1 % more torque drift away. Each step applies the
    mean of the torques at its two ends."""
    reference = joint_reference(FAST, plant.kinematics)

    def drift_deg(tau):
        sim = DeltaPlant()
        sim.reset(reference.position_m[0])
        worst = 0.0
        for k in range(len(reference) - 1):
            sim.step(0.5 * (tau[k] + tau[k + 1]))
            worst = max(worst, float(np.max(np.abs(sim.alpha_view - reference.alpha_rad[k + 1]))))
        return np.degrees(worst)

    tau = shoulder_torques(plant, reference)
    assert drift_deg(tau) < 0.15  # deg over 3.5 s; measured 0.082 (0.012 with a 0.1 ms step: the integration's error)
    assert drift_deg(physical_model_torques(plant, reference)) > 1.0  # measured 2.1
    assert drift_deg(1.01 * tau) > 10.0  # measured 124


def test_the_physical_model_agrees_on_the_authors_robot(plant):
    """Eq. (14)-(15) with the plant's lumped θ: the rods' lumping costs < 0.1 % of the RMS torque on T1, < 1 % at 0.6 m/s."""
    for spec, tolerance in ((named_trajectory("T1"), 1e-3), (FAST, 1e-2)):
        result = motor_torques(plant, joint_reference(spec, plant.kinematics))
        for joint in result.summary()["joints"].values():
            assert joint["physical_model"]["rms_difference_relative"] < tolerance  # measured 5-7e-4 and 6-9e-3


# -- a point-mass delta in closed form -----------------------------------------------------------------
ARM_KG, ELBOW_KG, CORNER_KG = 0.30, 0.15, 0.25
"""Arm mass at L_a/2 (no inertia of its own), a mass at each elbow, massless forearms, a mass at each of the
platform's six ball joints; no motor inertia; ADAMS' gravity."""
GRAVITY_M_S2 = 9.80665
SPRINT = {"name": "sprint", "waypoints_mm": [[0, 0, 360], [0, 0, 560], [250, 0, 520], [-150, 200, 450], [0, -250, 600], [0, 0, 360]],
          "speed_mm_s": 1500, "blend_s": 0.08, "dwell_s": 0.0, "start_time_s": 0.0}
"""1.5 m/s, 35 m/s² peaks, no holds at its corners."""


def point_mass_description():
    g = PAPER_GEOMETRY
    return {"format": "deltasim-robot-description/1", "name": "point_mass",
            "geometry": {"base_radius_m": g.base_radius_m, "platform_radius_m": g.platform_radius_m, "arm_length_m": g.arm_length_m,
                         "forearm_length_m": g.forearm_length_m, "parallelogram_width_m": g.parallelogram_width_m,
                         "motor_inertia_kgm2": 0.0, "gravity_m_s2": GRAVITY_M_S2},
            "links": {"arm": {"mass_kg": 0.0, "point_masses": [{"mass_kg": ARM_KG, "position_m": [g.arm_length_m / 2, 0, 0]},
                                                               {"mass_kg": ELBOW_KG, "at": "elbow"}]},
                      "rod": {"mass_kg": 0.0},
                      "platform": {"mass_kg": 0.0, "point_masses": [{"mass_kg": CORNER_KG, "at": "corners"}]}}}


@pytest.fixture(scope="module")
def point_mass_robot(tmp_path_factory):
    """The point-mass delta as a robot folder, built from its description by `deltasim model`."""
    folder = tmp_path_factory.mktemp("point_mass")
    (folder / "point_mass.json").write_text(json.dumps(point_mass_description()))
    assert main(["model", "--geometry", str(folder / "point_mass.json"), "--out", str(folder / "robot")]) == 0
    (folder / "sprint.json").write_text(json.dumps(SPRINT))
    return folder


def closed_form_torques(reference, gravity_m_s2=GRAVITY_M_S2):
    """Lagrange's equations of the point-mass delta with multipliers for the loops |p − C_i(α_i)|² = L_b².

    Arm i (mass m_a at L_a/2, m_e at the elbow): T = ½ I α̇², I = m_a (L_a/2)² + m_e L_a²; V = −g k sin α (z is along
    gravity), k = m_a L_a/2 + m_e L_a. Platform (mass m_p = six corners): T = ½ m_p |ṗ|², V = −m_p g z. With the
    multipliers λ_i of φ_i = |p − C_i|² − L_b² (∂φ_i/∂p = 2(p − C_i), ∂φ_i/∂α_i = −2(p − C_i)·C_i'):

        m_p (p̈ − g ẑ) = Σ_i 2 λ_i (p − C_i)            (three equations for λ)
        I α̈_i − g k cos α_i = −τ_i − 2 λ_i (p − C_i)·C_i'   (τ lifts the arm: it acts against α)
    """
    g = PAPER_GEOMETRY
    la, dr = g.arm_length_m, g.delta_r_m
    phi = np.radians(g.chain_angles_deg)
    p, a = reference.position_m, reference.acceleration_m_s2
    alpha, alpha_ddot = reference.alpha_rad, reference.alpha_ddot_rad_s2
    radial = np.stack([np.cos(phi), np.sin(phi), np.zeros(3)], axis=-1)
    down = np.array([0.0, 0.0, 1.0])
    centre = (dr + la * np.cos(alpha))[..., None] * radial + (la * np.sin(alpha))[..., None] * down
    centre_dalpha = (-la * np.sin(alpha))[..., None] * radial + (la * np.cos(alpha))[..., None] * down
    rod = p[:, None, :] - centre
    platform_kg = 6 * CORNER_KG
    lam = np.linalg.solve(2 * np.swapaxes(rod, 1, 2), (platform_kg * (a - gravity_m_s2 * down))[..., None])[..., 0]
    inertia = ARM_KG * (la / 2) ** 2 + ELBOW_KG * la**2
    moment = ARM_KG * la / 2 + ELBOW_KG * la
    return -inertia * alpha_ddot + gravity_m_s2 * moment * np.cos(alpha) - 2 * lam * np.sum(rod * centre_dalpha, axis=-1)


def test_point_mass_delta_against_its_closed_form(point_mass_robot, capsys):
    """`deltasim torques` on the point-mass delta built from its description, a 1.5 m/s motion (35 m/s² peaks):
    within 0.5 % RMS of the closed form, peaks too."""
    folder = point_mass_robot
    argv = ["torques", "--robot", str(folder / "robot"), "--traj", str(folder / "sprint.json"), "--out", str(folder), "--no-figure"]
    assert main(argv) == 0
    table = np.genfromtxt(folder / "sprint_torques_robot-point_mass.csv", delimiter=",", names=True)
    ours = np.column_stack([table[f"tau{i}_nm"] for i in (1, 2, 3)])
    plant = DeltaPlant(robot_folder(folder / "robot").geometry, model_dir=folder / "robot")
    reference = joint_reference(trajectory_from_dict(SPRINT), plant.kinematics)
    assert np.max(np.abs(reference.acceleration_m_s2)) > 30 and np.allclose(table["t_s"], reference.t_s)
    truth = closed_form_torques(reference)
    rms = np.sqrt(np.mean(truth**2, axis=0))
    assert np.all(np.sqrt(np.mean((ours - truth) ** 2, axis=0)) / rms < 0.005)  # measured 6.9-7.6e-4: the rods' 1.5 g (`robot.links`)
    assert np.all(np.abs(np.max(np.abs(ours), axis=0) / np.max(np.abs(truth), axis=0) - 1) < 0.005)  # peaks too
    # at rest (t = 0) only gravity acts: the description's 9.80665, exactly, and not 9.81
    assert np.allclose(ours[0], truth[0], rtol=1e-7) and not np.allclose(ours[0], closed_form_torques(reference, 9.81)[0], rtol=1e-4)
    # and the lumped θ of its README are the closed form's
    lumped = json.loads((folder / "robot" / "robot.json").read_text())["lumped_parameters"]
    la = PAPER_GEOMETRY.arm_length_m
    assert lumped["arm_inertia_kgm2"] == pytest.approx(ARM_KG * (la / 2) ** 2 + ELBOW_KG * la**2, rel=1e-6)
    assert lumped["arm_gravity_moment_nm"] == pytest.approx((ARM_KG * la / 2 + ELBOW_KG * la) * GRAVITY_M_S2, rel=1e-6)
    assert lumped["platform_effective_mass_kg"] == pytest.approx(6 * CORNER_KG, rel=1e-6)


# -- the summary and the command ------------------------------------------------------------------
def test_summary_motor_side_is_through_the_gear():
    t = np.linspace(0, 1, 11)
    tau = np.column_stack([np.sin(t), 2 * np.cos(t), t])
    speed = np.column_stack([np.cos(t), -t, np.ones_like(t)])
    result = MotorTorques("x", t, 0 * tau, speed, 0 * tau, tau, tau * 1.01, gear_ratio=4.0, payload_kg=0.0)
    s = result.summary()["joints"]
    for i in range(3):
        joint = s[f"joint{i + 1}"]
        assert joint["shoulder"]["peak_torque_nm"] == pytest.approx(np.max(np.abs(tau[:, i])))
        assert joint["shoulder"]["rms_torque_nm"] == pytest.approx(np.sqrt(np.mean(tau[:, i] ** 2)))
        assert joint["motor"]["peak_torque_nm"] == pytest.approx(joint["shoulder"]["peak_torque_nm"] / 4)
        assert joint["motor"]["peak_speed_rad_s"] == pytest.approx(4 * np.max(np.abs(speed[:, i])))
        assert joint["shoulder"]["peak_power_w"] == pytest.approx(np.max(-tau[:, i] * speed[:, i]))
        assert joint["physical_model"]["rms_difference_relative"] == pytest.approx(0.01)


def test_velocity_map_is_the_derivative_of_the_configuration(plant):
    p = np.array([[0.05, -0.03, 0.45]])
    g_map = velocity_map(plant, p)[0]
    for j in range(3):
        step = np.zeros(3)
        step[j] = 1e-6
        qvel = closed_chain_states(plant.geometry, p, step[None] / 1e-6)[1][0]
        assert np.allclose(g_map[:, j], qvel)


def test_cli_torques_writes_csv_json_and_figure(tmp_path, capsys):
    assert main(["torques", "--traj", "T2", "--out", str(tmp_path), "--payload-kg", "2"]) == 0
    out = capsys.readouterr().out
    assert "T2_torques_payload2kg" in out and "peak τ" in out
    document = json.loads((tmp_path / "T2_torques_payload2kg.json").read_text())
    table = np.genfromtxt(tmp_path / "T2_torques_payload2kg.csv", delimiter=",", names=True)
    assert len(table) == document["samples"] == 12026
    assert document["payload_kg"] == 2 and document["trajectory"]["name"] == "T2"
    assert document["joints"]["joint1"]["shoulder"]["peak_torque_nm"] == pytest.approx(np.max(np.abs(table["tau1_nm"])), rel=1e-8)
    assert (tmp_path / "T2_torques_payload2kg.png").stat().st_size > 10_000
    assert main(["torques", "--traj", "T2", "--out", str(tmp_path), "--payload-kg", "-1"]) == ExitCode.INPUT
    assert main(["torques", "--traj", "T9", "--out", str(tmp_path)]) == ExitCode.INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("Traceback" not in line for line in err)
