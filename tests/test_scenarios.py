"""Scenarios and their effects, each against its definition: closed forms, MuJoCo's own statics and
friction, and the loop's records (quantised angles, delayed and limited torques)."""

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import stats

from deltasim.effects import ActuatorLimits, Delay, JointFriction, ModelMismatch, Payload, Quantisation, SensorNoise, TorqueDisturbance
from deltasim.errors import ConfigError
from deltasim.names import Condition
from deltasim.plant import DeltaPlant
from deltasim.scenarios import PRESETS, Scenario, compose, load_scenario, resolve_scenario
from deltasim.simulate import RunConfig, plant_for, simulate
from deltasim.trajectory import trajectory_from_dict

CONDITIONS = Condition.values()
DT = 0.001
SHORT = trajectory_from_dict({"name": "short", "waypoints_mm": [[0, 0, 360], [0, 0, 430], [40, 20, 430]]})


def _eq47(t: float) -> float:
    """eq. (47) written out independently: 15e6 e^(-2t) sin(500t) N m, t the absolute time."""
    return 15e6 * math.exp(-2.0 * t) * math.sin(500.0 * t)


def _run(scenario, controller="iopid", seed=0):
    return simulate(RunConfig(SHORT, controller, scenario=scenario, seed=seed))


# -- the paper's four presets ---------------------------------------------------------------------
def test_disturbance_at_onset_is_eq47_at_absolute_time():
    value = compose("disturbance").disturbance_nm(np.array([7.0]))
    expected = 15e6 * math.exp(-14.0) * math.sin(3500.0)
    assert value.shape == (1, 3)
    np.testing.assert_allclose(value[0], expected, rtol=1e-9)  # same on every joint
    assert 1.0 < abs(expected) < 12.5  # the size of the other torques, not 15 MN m


def test_disturbance_is_zero_outside_its_window_and_eq47_inside():
    t = np.round(np.arange(0.0, 10.0, DT), 9)
    d = compose("disturbance").disturbance_nm(t)
    inside = (t >= 7.0) & (t < 8.0)
    assert inside.sum() == 1000  # [7, 8) at 1 kHz: 7.000 ... 7.999
    assert np.all(d[~inside] == 0.0)
    expected = np.array([_eq47(x) for x in t[inside]])
    np.testing.assert_allclose(d[inside], np.repeat(expected[:, None], 3, axis=1), rtol=1e-9, atol=0)
    assert d[t == 7.999][0, 0] != 0.0 and np.all(d[t == 8.0] == 0.0)  # the window is half-open


def test_disturbance_window_and_amplitude_are_parameters():
    s = compose("disturbance").with_parameters(disturbance={"start_s": 2.0, "duration_s": 0.5, "amplitude_nm": 3.0})
    t = np.array([1.999, 2.0, 2.25, 2.499, 2.5, 3.0])
    d = s.disturbance_nm(t)[:, 0]
    expected = [0.0, 3 * math.exp(-4.0) * math.sin(1000.0), 3 * math.exp(-4.5) * math.sin(1125.0),
                3 * math.exp(-4.998) * math.sin(1249.5), 0.0, 0.0]
    np.testing.assert_allclose(d, expected, rtol=1e-9, atol=0)


def test_step_and_sinusoid_disturbances():
    t = np.array([0.999, 1.0, 1.25, 1.999, 2.0])
    step = TorqueDisturbance(form="step", amplitude_nm=2.5, start_s=1.0, duration_s=1.0).torque_nm(t)[:, 1]
    np.testing.assert_array_equal(step, [0.0, 2.5, 2.5, 2.5, 0.0])
    sine = TorqueDisturbance(form="sinusoid", amplitude_nm=2.0, frequency_rad_s=10.0, start_s=1.0, duration_s=1.0).torque_nm(t)[:, 2]
    np.testing.assert_allclose(sine, [0.0, 0.0, 2 * math.sin(2.5), 2 * math.sin(9.99), 0.0], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("condition", [c for c in CONDITIONS if c != "disturbance"])
def test_no_disturbance_in_the_other_conditions(condition):
    assert not np.any(compose(condition).disturbance_nm(np.arange(0, 10, DT)))


def test_noise_is_uniform_within_half_a_degree():
    n = 200_000
    noise, velocity = compose("noise").sensor_noise(n, DT, seed=3)
    a = math.radians(0.5)
    assert noise.shape == (n, 3) and not np.any(velocity)  # the paper's noise is on the angles only
    assert np.all(np.abs(noise) <= a)
    assert np.max(np.abs(noise)) > 0.999 * a  # it does reach the bounds
    for j in range(3):  # Kolmogorov-Smirnov against U(-a, a); p > 1e-3 fails 1 seed in 1000
        assert stats.kstest(noise[:, j], stats.uniform(loc=-a, scale=2 * a).cdf).pvalue > 1e-3
    assert abs(np.corrcoef(noise[:, 0], noise[:, 1])[0, 1]) < 0.01  # independent joints


def test_gaussian_noise_and_velocity_noise():
    n = 100_000
    s = SensorNoise(position_deg=0.2, velocity_deg_s=3.0, distribution="gaussian")
    position, velocity = s.draws_rad(n, DT, seed=5)
    for values, sigma in ((position, math.radians(0.2)), (velocity, math.radians(3.0))):
        for j in range(3):  # KS against N(0, sigma)
            assert stats.kstest(values[:, j], stats.norm(scale=sigma).cdf).pvalue > 1e-3
    # adding velocity noise leaves a seed's position noise as it was
    alone, _ = SensorNoise(position_deg=0.2, distribution="gaussian").draws_rad(n, DT, seed=5)
    np.testing.assert_array_equal(alone, position)


def test_noise_is_seeded_reproducible():
    s = compose("noise")
    a, b, c = (s.sensor_noise(5000, DT, seed)[0] for seed in (11, 11, 12))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_noise_rate_holds_each_draw():
    noise = compose("noise").with_parameters(noise={"rate_hz": 100.0}).sensor_noise(1000, DT, seed=0)[0]
    blocks = noise.reshape(100, 10, 3)
    assert np.all(blocks == blocks[:, :1, :])  # held for 10 ms
    assert len(np.unique(noise[:, 0])) == 100


def test_noise_held_longer_than_the_run():
    # the slowest rate allowed (one draw per 100 s) holds the first draw for the whole run
    noise = SensorNoise(rate_hz=0.01).draws_rad(500, DT, seed=1)[0]
    assert noise.shape == (500, 3) and np.all(noise == noise[0])
    with pytest.raises(ConfigError, match=r"noise.rate_hz = 1e-300 Hz is below 0.01 Hz"):
        SensorNoise(rate_hz=1e-300)


@pytest.mark.parametrize("condition", [c for c in CONDITIONS if c != "noise"])
def test_no_noise_in_the_other_conditions(condition):
    assert not np.any(compose(condition).sensor_noise(1000, DT, seed=0)[0])
    assert not compose(condition).draws_random_numbers


def test_payload_is_carried_only_in_the_payload_condition():
    assert compose("payload").with_parameters(payload={"mass_kg": 7.5}).plant_payload_kg == 7.5
    assert all(compose(c).plant_payload_kg == 0.0 for c in CONDITIONS if c != "payload")


def test_payload_plant_is_heavier_by_the_payload_and_needs_its_holding_torque():
    p = np.array([0.0, 0.0, 0.5])
    light, heavy = DeltaPlant(), plant_for(compose("payload"))
    assert heavy.model.body_mass.sum() - light.model.body_mass.sum() == pytest.approx(10.0, abs=1e-9)
    extra = heavy.holding_torque_nm(p) - light.holding_torque_nm(p)
    # virtual work: with alpha_dot = J p_dot, a load F at the platform needs tau = J^-T F (positive lifting)
    k = light.kinematics
    jacobian = k.jacobian(p, k.inverse(p))
    expected = np.linalg.solve(jacobian.T, np.array([0.0, 0.0, 10.0 * 9.81]))
    np.testing.assert_allclose(extra, expected, rtol=1e-3)
    assert np.all(extra > 10.0)  # about 11.6 N m per joint: the paper's 10-15 N m RMS with payload


def test_payload_offset_moves_its_centre_of_mass():
    # 5 kg 30 mm off the axis along Σ's x: its weight's moment loads chain 1 differently from 2 and 3
    p = np.array([0.0, 0.0, 0.45])
    centred = plant_for(Scenario("x", payload=Payload(5.0)))
    offset = plant_for(Scenario("x", payload=Payload(5.0, com_offset_mm=(30.0, 0.0, 0.0))))
    body = offset.model.body("payload").id
    centred_pos = centred.model.body_pos[centred.model.body("payload").id]
    np.testing.assert_allclose(offset.model.body_pos[body] - centred_pos, [0.03, 0.0, 0.0], atol=1e-12)
    # the platform only translates: a pure translation needs the same torques whatever the offset
    np.testing.assert_allclose(offset.holding_torque_nm(p), centred.holding_torque_nm(p), rtol=1e-6)


# -- effects in the loop, against their definitions --------------------------------------------------
def test_quantised_angles_are_whole_counts():
    counts = 2**12
    r = _run(Scenario("q", quantisation=Quantisation(counts)))
    q = 2 * math.pi / counts
    measured = r.series.alpha_measured_rad
    np.testing.assert_allclose(measured / q, np.round(measured / q), rtol=0, atol=1e-9)
    assert np.max(np.abs(measured - r.series.alpha_rad)) <= q / 2 + 1e-12  # rounding, not truncation
    assert not np.array_equal(measured, r.series.alpha_rad)


def test_noise_then_quantisation_and_velocity_by_difference():
    scenario = Scenario("nq", noise=SensorNoise(0.05), quantisation=Quantisation(2**14), velocity_source="difference")
    r = _run(scenario, seed=4)
    noise = scenario.sensor_noise(len(r.series), DT, seed=4)[0]
    q = 2 * math.pi / 2**14
    np.testing.assert_allclose(r.series.alpha_measured_rad, np.round((r.series.alpha_rad + noise) / q) * q, rtol=0, atol=1e-12)
    dot = np.diff(r.series.alpha_measured_rad, axis=0) / DT
    np.testing.assert_allclose(r.series.alpha_dot_measured_rad_s[1:], dot, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("steps", [1, 3])
def test_delay_shifts_the_applied_torque_by_whole_steps(steps):
    r = _run(Scenario("d", delay=Delay(steps)))
    commanded, applied = r.series.torque_nm, r.series.applied_torque_nm
    np.testing.assert_array_equal(applied[steps:], commanded[:-steps])
    np.testing.assert_array_equal(applied[:steps], np.repeat(commanded[:1], steps, axis=0))


def test_saturation_and_rate_limit_clip_the_applied_torque():
    # the nominal run needs up to 2.93 N·m and changes its torque by up to 9.2 N·m/s: both limits bind a little
    limits = ActuatorLimits(torque_max_nm=2.85, rate_max_nm_s=8.0)
    r = _run(Scenario("lim", limits=limits))
    commanded, applied = r.series.torque_nm, r.series.applied_torque_nm
    assert np.max(np.abs(applied)) <= 2.85 + 1e-12 and np.max(np.abs(commanded)) > 2.85  # saturation clipped
    steps = np.abs(np.diff(applied, axis=0))
    assert np.max(steps) <= 8.0 * DT * (1 + 1e-12) and np.max(steps) > 0.99 * 8.0 * DT  # the rate limit bound
    # where neither limit binds the motor applies exactly what was asked
    expected = np.clip(np.clip(commanded[1:], applied[:-1] - 8.0 * DT, applied[:-1] + 8.0 * DT), -2.85, 2.85)
    np.testing.assert_array_equal(applied[1:], expected)


def test_friction_torque_is_mujocos():
    friction = JointFriction(viscous_nms=0.2, coulomb_nm=0.3)
    plant = plant_for(Scenario("f", friction=friction))
    m, d = plant.model, plant.data
    dofs = [m.jnt_dofadr[m.joint(f"shoulder{i}").id] for i in (1, 2, 3)]
    np.testing.assert_allclose(m.dof_damping[dofs], 0.2)
    np.testing.assert_allclose(m.dof_frictionloss[dofs], 0.3)
    plant.reset()
    d.qvel[dofs] = [0.5, -0.4, 0.0]
    import mujoco

    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qfrc_damper[dofs], [-0.1, 0.08, 0.0], atol=1e-12)  # −b α̇
    # Coulomb: one friction row per shoulder, its force bounded by the frictionloss
    rows = np.flatnonzero(d.efc_type == mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)
    assert sorted(int(d.efc_id[r]) for r in rows) == sorted(int(x) for x in dofs)
    assert np.all(np.abs(d.efc_force[rows]) <= 0.3 + 1e-9)


def test_friction_is_felt_by_the_tracking():
    plain, rough = _run(compose("nominal")), _run(Scenario("f", friction=JointFriction(0.5, 0.5)))
    assert max(rough.indexes["rmse_joint"].values()) > 1.5 * max(plain.indexes["rmse_joint"].values())


def test_model_mismatch_scales_the_ctc_parameters():
    plain = _run(compose("nominal"))
    scaled = _run(Scenario("m", mismatch=ModelMismatch(inertia_scale=1.2, gravity_scale=0.8)))
    assert scaled.indexes["rmse_joint"]["alpha1"] > plain.indexes["rmse_joint"]["alpha1"]
    unit = _run(Scenario("m1", mismatch=ModelMismatch(1.0, 1.0)))
    np.testing.assert_array_equal(unit.series.torque_nm, plain.series.torque_nm)  # scale 1 is no mismatch


def test_two_effects_together_equal_both_applied():
    # delay + noise composed equals the run with both effects set in one scenario
    composed = Scenario("a", delay=Delay(2)).combined(Scenario("b", noise=SensorNoise(0.1)))
    assert composed.condition == "a+b"
    direct = Scenario("a+b", delay=Delay(2), noise=SensorNoise(0.1))
    r1, r2 = _run(composed, seed=2), _run(direct, seed=2)
    np.testing.assert_array_equal(r1.series.applied_torque_nm, r2.series.applied_torque_nm)
    noise = direct.sensor_noise(len(r1.series), DT, seed=2)[0]
    np.testing.assert_allclose(r1.series.alpha_measured_rad, r1.series.alpha_rad + noise, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(r1.series.applied_torque_nm[2:], r1.series.torque_nm[:-2])


# -- composition, files, bad input ------------------------------------------------------------------
def test_presets_join_with_plus():
    s = compose("payload+noise")
    assert s.condition == "payload+noise" and s.payload == Payload() and s.noise == SensorNoise()
    assert compose("nominal+payload") == PRESETS["payload"]
    with pytest.raises(ConfigError, match="both set payload"):
        compose("payload+payload")
    with pytest.raises(ConfigError, match="unknown condition 'storm'"):
        compose("payload+storm")


def test_scenario_files_round_trip(tmp_path):
    path = tmp_path / "worn.json"
    path.write_text(json.dumps({"presets": ["noise"], "noise": {"position_deg": 0.2}, "delay": {"steps": 2},
                                "limits": {"torque_max_nm": 20}, "velocity_source": "difference"}))
    s = load_scenario(path)
    assert s.condition == "worn" and s.noise == SensorNoise(position_deg=0.2) and s.delay == Delay(2)
    assert s.limits.torque_max_nm == 20 and math.isinf(s.limits.rate_max_nm_s)
    assert Scenario.from_dict(json.loads(json.dumps(s.to_dict()))) == s  # through JSON (no Infinity)
    assert resolve_scenario("payload", path).condition == "payload+worn"


def test_scenarios_recorded_before_effects_still_read():
    old = {"condition": "noise", "disturbance_start_s": 7.0, "disturbance_duration_s": 1.0, "disturbance_amplitude_nm": 15e6,
           "disturbance_decay_1_s": 2.0, "disturbance_frequency_rad_s": 500.0, "payload_kg": 10.0, "noise_amplitude_deg": 0.3,
           "noise_rate_hz": 500.0, "velocity_source": "difference"}
    s = Scenario.from_dict(old)
    assert s.noise == SensorNoise(position_deg=0.3, rate_hz=500.0) and s.velocity_source == "difference" and s.payload is None


@pytest.mark.parametrize("document, match", [
    ({"storm": {}}, "unknown key"),
    ({"noise": {"position": 1}}, "unknown parameter"),
    ({"quantisation": {"counts_per_rev": -4}}, "counts_per_rev"),
    ({"delay": {"steps": 1.5}}, "delay.steps"),
    ({"payload": {"mass_kg": -1}}, "payload.mass_kg"),
    ({"noise": {"rate_hz": 0}}, "noise.rate_hz"),
    ({"noise": {"distribution": "cauchy"}}, "noise.distribution"),
    ({"disturbance": {"form": "impulse"}}, "disturbance.form"),
    ({"limits": {"torque_max_nm": 0}}, "limits.torque_max_nm"),
    ({"presets": ["storm"]}, "unknown condition"),
    ({"name": "../x"}, "not a name"),
    ({"velocity_source": "guess"}, "velocity source"),
])
def test_bad_scenario_files_say_which_key(tmp_path, document, match):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(document))
    with pytest.raises(ConfigError, match=match):
        load_scenario(path)


def test_nan_in_a_scenario_file_is_rejected(tmp_path):
    path = tmp_path / "nan.json"
    path.write_text('{"payload": {"mass_kg": NaN}}')
    with pytest.raises(ConfigError, match="NaN"):
        load_scenario(path)


def test_a_delay_longer_than_the_run_is_refused():
    with pytest.raises(ConfigError, match="delay"):
        _run(Scenario("long", delay=Delay(10**7)))


def test_scenarios_are_data():
    s = compose("disturbance+noise")
    assert dataclasses.replace(s) == s and hash(s) == hash(dataclasses.replace(s))
