"""Identification: the estimators against closed-form and synthetic ground truth, the filters
against analytic signals, identification from simulated logs (clean and with the paper's sensor
noise) against the plant's true parameters, the paper's Table 3, the CTC law with identified
parameters, stacking, and the one-line errors for bad logs."""

import dataclasses
import json
import math

import control
import numpy as np
import pytest
from scipy.stats import chi2

from deltasim.cli import main
from deltasim.control.gains import load_gains
from deltasim.differentiation import IdentificationFilter, closed_loop_bandwidth_hz
from deltasim.dynamics import DynamicState, PhysicalModel, load_parameters
from deltasim.effects import Quantisation
from deltasim.errors import ConfigError, IdentificationError, LogError
from deltasim.geometry import PAPER_GEOMETRY
from deltasim.identification import (
    PAPER_TABLE3,
    batch_least_squares,
    check_excitation,
    condition_number,
    drive_log,
    group_weights,
    identify,
    instrumental_variables,
    load_identification_data,
    make_model,
    nrmse,
    observe,
    read_drive_log,
    recursive_least_squares,
)
from deltasim.logs import RunLogWriter, read_run
from deltasim.plant import DeltaPlant
from deltasim.record import StepRecord
from deltasim.scenarios import Scenario, resolve_scenario
from deltasim.simulate import RunConfig, simulate
from deltasim.trajectory import named_trajectory

TRUTH = DeltaPlant().physical_parameters()


# -- synthetic regressions (ground truth: the generating θ and closed-form least squares) ----------
def _synthetic(n=400, m=3, p=5, noise=0.0, seed=1):
    rng = np.random.default_rng(seed)
    regressor = rng.normal(size=(n, m, p)) * np.array([1.0, 10.0, 0.1, 3.0, 1.0])[:p]
    theta = rng.uniform(-2.0, 2.0, size=p)
    y = regressor @ theta + noise * rng.normal(size=(n, m))
    return regressor, y, theta


def test_rls_recovers_a_noise_free_regression_exactly():
    regressor, y, theta = _synthetic()
    est = recursive_least_squares(regressor, y, initial_covariance=1e8)
    # P(0) = 1e8 I biases by ~ |θ| / (δ σ_min²) ~ 1e-11; round-off stays below 1e-9 relative
    np.testing.assert_allclose(est.theta, theta, rtol=1e-9, atol=1e-10)


def test_rls_error_lies_within_its_covariance_with_noise():
    sigma = 0.05
    for seed in range(5):
        regressor, y, theta = _synthetic(noise=sigma, seed=seed)
        est = recursive_least_squares(regressor, y)
        cov = sigma**2 * est.covariance  # Cov(θ̂) = σ² P for white noise of variance σ²
        err = est.theta - theta
        # Mahalanobis distance ~ χ²(p): bound at its 99.9 % quantile (5 seeds: false alarm < 0.5 %)
        assert err @ np.linalg.solve(cov, err) < chi2.ppf(0.999, len(theta))
        assert np.all(np.abs(err) < 4.0 * np.sqrt(np.diag(cov)))


def test_rls_and_batch_agree_on_a_noisy_regression():
    regressor, y, _ = _synthetic(noise=0.2, seed=7)
    rls = recursive_least_squares(regressor, y, initial_covariance=1e8)
    batch = batch_least_squares(regressor, y)
    np.testing.assert_allclose(rls.theta, batch.theta, rtol=1e-7)  # both minimise the same sum
    np.testing.assert_allclose(rls.covariance * batch.residual_variance, batch.covariance, rtol=1e-4)


def test_rls_single_output_form():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(200, 2))
    est = recursive_least_squares(a, a @ np.array([0.5, -1.5]), initial_covariance=1e8)
    np.testing.assert_allclose(est.theta, [0.5, -1.5], rtol=1e-9)


def test_forgetting_factor_tracks_a_parameter_step():
    rng = np.random.default_rng(11)
    n = 2000
    a = rng.normal(size=(n, 2))
    theta = np.where(np.arange(n)[:, None] < n // 2, [1.0, 2.0], [1.5, 2.0])  # θ1 steps at n/2
    y = np.sum(a * theta, axis=1) + 0.01 * rng.normal(size=n)
    tracking = recursive_least_squares(a, y, forgetting=0.98, keep_history=True)
    frozen = recursive_least_squares(a, y, forgetting=1.0, keep_history=True)
    # λ = 0.98 forgets over ~50 samples: 300 samples after the step it sits on the new value (1 %)
    np.testing.assert_allclose(tracking.history[n // 2 + 300:, 0], 1.5, rtol=0.01)
    np.testing.assert_allclose(tracking.history[n // 2 - 1, 0], 1.0, rtol=0.01)
    # λ = 1 averages both halves: still more than 0.2 away from the new value at the end
    assert abs(frozen.theta[0] - 1.5) > 0.2


def test_rls_rejects_bad_options():
    regressor, y, _ = _synthetic(n=10)
    with pytest.raises(ValueError, match="forgetting"):
        recursive_least_squares(regressor, y, forgetting=1.2)
    with pytest.raises(ValueError, match="covariance"):
        recursive_least_squares(regressor, y, initial_covariance=0.0)


def test_wls_weights_are_the_groups_residual_deviations():
    # two groups (joints) with noise 0.01 and 1.0: the weights are 1/σ_g to 5 % (10⁴ rows each)
    rng = np.random.default_rng(4)
    regressor = rng.normal(size=(10_000, 2, 3))
    theta = np.array([1.0, -2.0, 0.5])
    noise = np.array([0.01, 1.0])
    y = regressor @ theta + noise * rng.normal(size=(10_000, 2))
    groups = np.tile([0, 1], (10_000, 1))
    w = group_weights(regressor, y, groups).reshape(-1, 2)
    np.testing.assert_allclose(w[0], 1.0 / noise, rtol=0.05)
    # WLS: the covariance of the weighted estimate is within 10 % of the closed form (Σ_g W_gᵀW_g/σ_g²)⁻¹
    est = batch_least_squares(regressor, y, w.reshape(-1))
    exact = np.linalg.inv(sum(regressor[:, g].T @ regressor[:, g] / noise[g] ** 2 for g in range(2)))
    np.testing.assert_allclose(np.diag(est.covariance), np.diag(exact), rtol=0.1)


def test_iv_removes_the_errors_in_variables_bias_of_least_squares():
    # y = x θ + e, regressed on x + u (noisy regressor, as differentiated noisy angles are): LS is
    # biased by θ σ_u²/(σ_x² + σ_u²) = 20 % here; instruments uncorrelated with u (the noise-free
    # x, as a simulated robot gives) are not. Ground truth: the generating θ.
    rng = np.random.default_rng(8)
    n, theta = 20_000, np.array([2.0, -1.0])
    x = rng.normal(size=(n, 1, 2))
    measured = x + 0.5 * rng.normal(size=x.shape)
    y = x @ theta + 0.1 * rng.normal(size=(n, 1))
    ls = batch_least_squares(measured, y)
    iv = instrumental_variables(measured, x, y)
    np.testing.assert_allclose(ls.theta, 0.8 * theta, rtol=0.03)  # σ_x² / (σ_x² + σ_u²) = 0.8
    std = np.sqrt(np.diag(iv.covariance))
    assert np.all(np.abs(iv.theta - theta) < 4.0 * std)
    np.testing.assert_allclose(iv.theta, theta, rtol=0.02)


def test_nrmse_is_equation_22():
    ref = np.column_stack([np.sin(np.linspace(0, 6, 100))] * 3)
    assert np.allclose(nrmse(ref, ref), 1.0)  # perfect fit
    assert np.allclose(nrmse(np.full_like(ref, ref.mean()), ref), 0.0)  # the mean: no better than nothing
    np.testing.assert_allclose(nrmse(1.1 * ref, ref)[0], 1 - 0.1 * np.linalg.norm(ref[:, 0]) / np.linalg.norm(ref[:, 0] - ref[:, 0].mean()))


def test_condition_number_scaling_removes_units():
    regressor, _, _ = _synthetic()
    rescaled = regressor * np.array([1e3, 1.0, 1e-3, 1.0, 1.0])  # change of units of θ
    assert condition_number(rescaled, scaled=True) == pytest.approx(condition_number(regressor, scaled=True), rel=1e-9)
    assert condition_number(rescaled, scaled=False) > 100 * condition_number(regressor, scaled=False)


# -- the filters -------------------------------------------------------------------------------------------
def test_closed_loop_bandwidth_of_the_iopid_matches_python_control():
    # ground truth: python-control's bandwidth of the rational T = L/(1+L), L = (kd s² + kp s + ki)/s³
    g = load_gains("iopid")
    loop = control.tf([g.kd, g.kp, g.ki], [1, 0, 0, 0])
    expected = control.bandwidth(control.feedback(loop, 1)) / (2 * math.pi)
    # a grid of 1000 points a decade, interpolated: measured agreement 1e-7
    assert closed_loop_bandwidth_hz(g) == pytest.approx(expected, rel=1e-5)
    assert closed_loop_bandwidth_hz(load_gains("fopid")) == pytest.approx(37.51, rel=1e-3)  # measured


def test_filter_defaults_follow_the_bandwidth():
    f = IdentificationFilter().resolved(37.6, 1000.0)
    assert f.cutoff_hz == pytest.approx(4.7) and f.position_cutoff_hz == pytest.approx(9.4) and f.decimation == 85
    assert f.minimum_samples(3) == 2 * 213 + 85 * 3
    with pytest.raises(ConfigError, match="--cutoff-hz"):
        IdentificationFilter().resolved(None, 1000.0)
    with pytest.raises(ConfigError, match="Nyquist"):
        IdentificationFilter(cutoff_hz=600.0).resolved(None, 1000.0)
    with pytest.raises(ConfigError, match="decimation"):
        IdentificationFilter(decimation=0)


def test_filters_have_no_lag_and_differentiate_a_sine():
    # a 1 Hz sine through the 4.7 Hz filters: zero phase, gain within 1e-4 (order 4 forwards and
    # backwards: |H|² = 1/(1 + (f/fc)⁸)²), derivatives within 0.1 % of the analytic ones
    f = IdentificationFilter().resolved(37.6, 1000.0)
    t = np.arange(6000) * 1e-3
    w = 2 * math.pi
    alpha, alpha_dot, alpha_ddot = f.positions(np.sin(w * t)[:, None])
    inner = slice(1000, 5000)
    np.testing.assert_allclose(alpha[inner, 0], np.sin(w * t[inner]), atol=2e-4)
    np.testing.assert_allclose(alpha_dot[inner, 0], w * np.cos(w * t[inner]), atol=1e-3 * w)
    np.testing.assert_allclose(alpha_ddot[inner, 0], -w * w * np.sin(w * t[inner]), atol=1e-3 * w * w)
    # the kept samples of the parallel filter: within 1e-3 next to the dropped edges (the odd
    # extension is centred on a parabola fitted to the end period, which a sine ending mid-swing
    # misses by 7e-4), within 2e-4 further in
    kept, times = f.parallel(np.sin(w * t)), t[f.kept(len(t))]
    np.testing.assert_allclose(kept, np.sin(w * times), atol=1e-3)
    inside = (times > 0.5) & (times < 5.5)
    np.testing.assert_allclose(kept[inside], np.sin(w * times[inside]), atol=2e-4)


def test_a_noise_draw_at_the_end_does_not_leak_into_the_kept_samples():
    # a constant 2 with one draw of 200 at each end (a noisy torque's last sample): reflecting the
    # signal about its end sample (scipy's odd padding) would shift the kept samples by 6.7; about
    # a parabola fitted to the end period they stay within 0.5 (measured 0.33)
    f = IdentificationFilter().resolved(37.6, 1000.0)
    x = np.full(3000, 2.0)
    x[0], x[-1] = -150.0, 200.0
    assert np.max(np.abs(f.parallel(x) - 2.0)) < 0.5


# -- simulated logs ---------------------------------------------------------------------------------------
def _run(folder, name, scenario=Scenario(), seed=0):
    path = folder / f"{name}_{scenario.condition}_{scenario.velocity_source}.mcap"
    simulate(RunConfig(trajectory=named_trajectory(name), scenario=scenario, seed=seed), log_path=path)
    return path


@pytest.fixture(scope="session")
def logs(tmp_path_factory):
    """T1 (identification) and T2 (validation) FOPID runs with the authors' θ in the CTC law."""
    folder = tmp_path_factory.mktemp("identification_logs")
    return {name: _run(folder, name) for name in ("T1", "T2")}


@pytest.fixture(scope="session")
def noisy_logs(tmp_path_factory):
    """The same with the paper's ±0.5° uniform position noise and the default velocity sensor."""
    folder = tmp_path_factory.mktemp("identification_noisy_logs")
    noise = resolve_scenario("noise")
    return {"T1": _run(folder, "T1", noise, seed=1), "T2": _run(folder, "T2", noise, seed=2)}


@pytest.fixture(scope="session")
def encoder_logs(tmp_path_factory):
    """2¹⁴-count encoders and no velocity sensor (the controller differentiates the counts)."""
    folder = tmp_path_factory.mktemp("identification_encoder_logs")
    encoder = Scenario(condition="encoder14", quantisation=Quantisation(counts_per_rev=2**14), velocity_source="difference")
    return {"T1": _run(folder, "T1", encoder), "T2": _run(folder, "T2", encoder)}


@pytest.fixture(scope="session")
def data(logs):
    return {name: load_identification_data(path) for name, path in logs.items()}


@pytest.fixture(scope="session")
def physical_result(data):
    return identify(data["T1"], model="physical", method="wls", validate=data["T2"])


def test_physical_parameters_identified_within_5_percent_of_the_meshes(physical_result):
    est = physical_result.parameters.values
    # measured: -3.15 %, -0.22 %, +0.03 % (I low because the point-mass forearms carry m L²/4 of
    # rotational inertia per rod where the real rods have m L²/12; docs/identification.md)
    np.testing.assert_allclose(est, TRUTH.values, rtol=0.05)
    np.testing.assert_allclose(est[2], TRUTH.values[2], rtol=0.005)  # the platform mass: 0.5 %
    assert physical_result.condition_number < 20  # measured 7.6: a well-excited trajectory
    assert physical_result.filter.cutoff_hz == pytest.approx(37.51 / 8, rel=1e-3)  # from the FOPID's bandwidth
    assert physical_result.poorly_excited == []


def test_physical_model_validates_on_t2(physical_result):
    # the bar is 0.95; measured 0.998 (T1) and 0.998 (T2)
    assert np.all(physical_result.nrmse_identification >= 0.99)
    assert np.all(physical_result.nrmse_validation >= 0.99)
    assert physical_result.identification[0].trajectory == "T1" and physical_result.validation[0].trajectory == "T2"
    assert physical_result.identification[0].velocity == "sensor"


def test_paper_model_fit_is_of_the_size_of_table_3_and_flags_what_it_cannot_see(data):
    result = identify(data["T1"], model="paper", method="ls", validate=data["T2"])
    # measured T1 0.919 0.922 0.922, T2 0.812 0.882 0.915 against Table 3's 0.879 0.884 0.883 /
    # 0.800 0.881 0.866: the constant-λ model caps the fit near 0.9 here as in the paper
    np.testing.assert_allclose(result.nrmse_identification[0], PAPER_TABLE3["T1"], atol=0.06)
    np.testing.assert_allclose(result.nrmse_validation[0], PAPER_TABLE3["T2"], atol=0.06)
    assert np.all(result.nrmse_validation < 0.95)  # and clearly below the physical model
    # θ3 multiplies y sin α1: chain 1 sits on the x axis, so by symmetry the platform's y moves it
    # both ways alike and the term is zero; its estimate is noise (measured σ/|θ| ~ 10⁴ %)
    assert "theta3" in result.poorly_excited
    assert "theta1" not in result.poorly_excited and "theta5" not in result.poorly_excited


def test_rls_and_least_squares_agree_on_a_log(data):
    model = make_model("paper")
    obs = observe(model, data["T1"])
    rls = recursive_least_squares(obs.regressor, obs.torque_nm)
    batch = batch_least_squares(obs.regressor, obs.torque_nm)
    # 14 parameters, P(0) = 1e6 I (a ridge prior of 1e-6 against the tiny θ3 column): measured
    # agreement 1.3e-6 relative
    np.testing.assert_allclose(rls.theta, batch.theta, rtol=1e-5)


def test_only_what_a_drive_provides_is_read(logs, physical_result):
    # replace the simulator's true state (and MuJoCo's platform position) by NaN: same estimate
    run = read_run(logs["T1"])
    arrays = {name: np.array(run.record[name]) for name in run.record}
    for name in ("alpha_rad", "alpha_dot_rad_s", "platform_position_mm"):
        arrays[name][:] = np.nan
    blind = dataclasses.replace(run, record=StepRecord(arrays))
    result = identify(drive_log(blind), method="wls", validate=logs["T2"])
    np.testing.assert_array_equal(result.parameters.values, physical_result.parameters.values)


def test_iv_settles_and_agrees_with_least_squares_on_a_clean_log(data, physical_result):
    result = identify(data["T1"], method="iv")
    assert result.iv_settled and len(result.iv_iterations) <= 3 and result.iv_iterations[-1].change < 1e-4
    # no noise: instruments and regressors carry the same information (measured agreement 1e-5)
    np.testing.assert_allclose(result.parameters.values, physical_result.parameters.values, rtol=2e-3)


def test_noisy_log_with_the_velocity_sensor(noisy_logs):
    # the bar: ±0.5° position noise, default velocity signal (the sensor), physical
    # parameters within 5 % and T2 NRMSE >= 0.95 per joint. Measured (IV): -3.06 %, -0.35 %, +0.04 %;
    # NRMSE 0.996-0.997 on T2
    result = identify(noisy_logs["T1"], method="iv", validate=noisy_logs["T2"])
    np.testing.assert_allclose(result.parameters.values, TRUTH.values, rtol=0.05)
    assert np.all(result.nrmse_validation >= 0.95)
    assert result.identification[0].velocity == "sensor" and result.iv_settled


def test_quantised_encoders_without_a_velocity_sensor(encoder_logs):
    # the second bar: 2¹⁴ counts per turn (0.022°), no velocity sensor (the log says so:
    # velocity from the angles), within 5 % and T2 NRMSE >= 0.95. Measured (IV): -3.39 %, -0.17 %,
    # +0.02 %; NRMSE 0.997-0.998 on T2
    result = identify(encoder_logs["T1"], method="iv", validate=encoder_logs["T2"])
    assert result.identification[0].velocity == "angles"
    np.testing.assert_allclose(result.parameters.values, TRUTH.values, rtol=0.05)
    assert np.all(result.nrmse_validation >= 0.95)


def test_iv_survives_noisy_angles_where_least_squares_does_not(noisy_logs):
    # the same log, velocity from the ±0.5° angles (the sensor ignored): differentiating the noise
    # puts it into the α̈ column, and least squares takes I 24-30 % low (seeds 0-5); IV's
    # instruments come from a noise-free simulated robot: I -0.6 to -7.2 % (σ/|θ| 3.3-3.8 %: the
    # noise is still in the regressor, only no longer biasing it), G and M within 1 %.
    # Bounds: LS below -15 %, IV within 10 % and at most a third of LS's error, G and M within 2 %.
    ls = identify(noisy_logs["T1"], method="ls", use_velocity_sensor=False)
    iv = identify(noisy_logs["T1"], method="iv", use_velocity_sensor=False)
    ls_error, iv_error = ls.parameters.values / TRUTH.values - 1, iv.parameters.values / TRUTH.values - 1
    assert ls_error[0] < -0.15
    assert abs(iv_error[0]) < 0.10 and abs(iv_error[0]) < abs(ls_error[0]) / 3
    assert np.all(np.abs(iv_error[1:]) < 0.02)
    assert iv.identification[0].velocity == "angles" and iv.relative_standard_deviation_percent[0] < 6


def test_logs_are_stacked(data, physical_result):
    both = identify([data["T1"], data["T2"]], method="wls")
    assert both.equations == physical_result.equations + 3 * len(observe(make_model("physical"), data["T2"]))
    np.testing.assert_allclose(both.parameters.values, TRUTH.values, rtol=0.05)
    assert len(both.identification) == 2 and both.nrmse_identification.shape == (2, 3)


def test_logs_of_different_robots_or_rates_are_not_stacked(data):
    other = dataclasses.replace(data["T2"].log, geometry=dataclasses.replace(PAPER_GEOMETRY, arm_length_m=0.30))
    with pytest.raises(IdentificationError, match=r"different robots.*arm_length_m 0\.265 vs 0\.3"):
        identify([data["T1"], other], method="ls")
    faster = dataclasses.replace(data["T2"].log, sample_rate_hz=2000.0)
    with pytest.raises(IdentificationError, match="different control rates"):
        identify([data["T1"]], validate=[faster], method="ls")


def test_cli_refuses_to_stack_logs_of_another_robot_or_rate(logs, tmp_path, capsys):
    run = read_run(logs["T2"])
    other_robot = tmp_path / "other_robot.mcap"
    metadata = dict(run.metadata, geometry=dict(run.metadata["geometry"], arm_length_m=0.30))
    with RunLogWriter(other_robot, metadata) as w:
        w.write_steps(run.record.rows(0, len(run)))
    slower = tmp_path / "slower.mcap"  # every other sample: a 500 Hz log
    rows = {name: np.asarray(values)[::2] for name, values in run.record.rows(0, len(run)).items()}
    with RunLogWriter(slower, run.metadata) as w:
        w.write_steps(rows)
    for second, says in ((other_robot, "different robots"), (slower, "different control rates")):
        assert main(["identify", str(logs["T1"]), str(second), "--method", "ls", "--out", str(tmp_path / "p.json")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and says in err and "Traceback" not in err
    # --robot names a folder that is not a robot folder: one line, nothing written
    assert main(["identify", str(logs["T1"]), "--method", "ls", "--robot", str(tmp_path), "--out", str(tmp_path / "p.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(tmp_path) in err and not (tmp_path / "p.json").exists()


def test_a_log_on_another_robot_is_checked_against_its_own_folder(logs, tmp_path):
    # the industrial example robot, a T1 scaled to its size, its own physical model in the CTC
    # law: the estimates are set beside the parameters of the folder the log names (within 5 %),
    # and its log does not stack with the authors' delta's
    from pathlib import Path

    from deltasim.identification import format_estimates
    from deltasim.robot import load_description, robot_folder, write_robot_folder

    example = Path(__file__).resolve().parent.parent / "examples" / "robots" / "industrial_delta.json"
    folder = robot_folder(write_robot_folder(load_description(example), tmp_path / "industrial").path)
    g, t1 = folder.geometry, named_trajectory("T1")
    scale = g.forearm_length_m / PAPER_GEOMETRY.forearm_length_m
    waypoints = np.array(g.home_position_m) + scale * (t1.waypoints_array_m - np.array(PAPER_GEOMETRY.home_position_m))
    spec = dataclasses.replace(t1, name="T1_scaled", waypoints_m=tuple(map(tuple, waypoints)), speed_m_s=t1.speed_m_s * scale)
    log = tmp_path / "industrial.mcap"
    simulate(RunConfig.on_robot(folder, trajectory=spec, parameters_source="robot"), log_path=log)
    result = identify(log, method="wls")
    truth = DeltaPlant(g, model_dir=folder.path).physical_parameters().values
    np.testing.assert_allclose(result.parameters.values, truth, rtol=0.05)
    table = format_estimates(result)
    assert f"{truth[2]:14.6g}" in table and "—" not in table
    with pytest.raises(IdentificationError, match="different robots"):
        identify([log, logs["T1"]], method="ls")
    # moved: the log's recorded folder is gone, so no truth column, until --robot says where it is
    import shutil

    from deltasim.errors import LogError

    moved = tmp_path / "moved"
    shutil.copytree(folder.path, moved)
    shutil.rmtree(folder.path)
    assert "—" in format_estimates(identify(log, method="wls"))
    assert f"{truth[2]:14.6g}" in format_estimates(identify(log, method="wls", robot_dir=moved))
    with pytest.raises(LogError, match="was made on robot"):
        identify(log, method="wls", robot_dir=robot_folder(None).path)


def test_cli_identify_writes_a_parameter_file_the_ctc_law_reads(logs, tmp_path, capsys):
    out = tmp_path / "physical_T1.json"
    assert main(["identify", str(logs["T1"]), "--validate", str(logs["T2"]), "--model", "physical", "--method", "wls",
                 "--out", str(out), "--plot"]) == 0
    printed = capsys.readouterr().out
    assert "condition number" in printed and "0.879" in printed and "true (meshes)" in printed
    assert "closed-loop bandwidth 37.5 Hz / 8" in printed and "poorly excited: none" in printed
    doc = json.loads(out.read_text())
    assert doc["model"] == "physical" and doc["method"] == "wls" and doc["iv"] is None
    assert len(doc["nrmse"]["identification"][0]) == 3 and len(doc["nrmse"]["validation"][0]) == 3
    assert set(doc["relative_standard_deviation_percent"]) == set(TRUTH.names) and doc["condition_number"] < 20
    assert doc["filter"]["cutoff_hz"] == pytest.approx(4.689, rel=1e-3) and doc["poorly_excited"] == []
    assert out.with_suffix(".png").stat().st_size > 10_000
    params = load_parameters(out)
    np.testing.assert_allclose(params.values, TRUTH.values, rtol=0.05)


def test_ctc_with_parameters_from_noisy_logs_tracks_t2_at_least_as_well_as_the_authors(noisy_logs, tmp_path, capsys):
    out = tmp_path / "physical_noisy.json"
    assert main(["identify", str(noisy_logs["T1"]), "--validate", str(noisy_logs["T2"]), "--out", str(out)]) == 0
    assert "iv (" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["iv"]["settled"] and doc["method"] == "iv"
    runs = {src: simulate(RunConfig(trajectory=named_trajectory("T2"), parameters_source=src)).indexes
            for src in ("authors", str(out))}
    authors, identified = runs["authors"], runs[str(out)]
    # the issue's bar: no worse than the authors' θ; measured ratio ~0.06 (joint RMSE) and ~0.08
    # (global norm), so bound at half
    for joint in ("alpha1", "alpha2", "alpha3"):
        assert identified["rmse_joint"][joint] <= 0.5 * authors["rmse_joint"][joint]
    assert identified["global_tracking_norm"]["all"] <= 0.5 * authors["global_tracking_norm"]["all"]


def test_cli_paper_model_without_validation(logs, tmp_path, capsys):
    out = tmp_path / "paper.json"
    assert main(["identify", str(logs["T1"]), "--model", "paper", "--method", "ls", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Table 2" in printed and "poorly excited (" in printed and "theta3" in printed
    doc = json.loads(out.read_text())
    assert doc["nrmse"]["validation"] is None and doc["rls"] is None and "theta3" in doc["poorly_excited"]
    assert load_parameters(out).model == "paper"


@pytest.mark.parametrize("argv, message", [
    (["--method", "batch"], "'batch' is now called 'ls'"),
    (["--window", "21"], "Savitzky-Golay"),
    (["--cutoff-hz", "-3"], "positive frequency"),
])
def test_cli_old_and_bad_options_are_one_line(logs, argv, message, capsys):
    try:
        code = main(["identify", str(logs["T1"]), *argv])
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err


def test_library_names_the_renamed_method(data):
    with pytest.raises(ConfigError, match="now called 'ls'"):
        identify(data["T1"], method="batch")


# -- bad input --------------------------------------------------------------------------------------------
def _write_still_log(path, steps, metadata=None):
    """A log of a robot standing still at home, holding itself with the true model's torque."""
    model = PhysicalModel(PAPER_GEOMETRY)
    p = np.array([0.0, 0.0, 0.36])
    alpha = model.kinematics.inverse(p)
    zero = np.zeros(3)
    state = DynamicState(p, zero, alpha, zero, zero)
    tau = model.regressor(state) @ TRUTH.values
    with RunLogWriter(path, metadata or {"trajectory": {"name": "still"}}) as w:
        rows = {"time_s": np.arange(steps) * 1e-3, "loop_closure_error_mm": np.zeros(steps), "platform_tilt_deg": np.zeros(steps),
                "loop_force_n": np.zeros((steps, 6)), "motor_power_w": np.zeros((steps, 3))}
        for name, value in (("reference_position_mm", p * 1e3), ("reference_alpha_rad", alpha), ("reference_alpha_dot_rad_s", zero),
                            ("reference_alpha_ddot_rad_s2", zero), ("alpha_rad", alpha), ("alpha_dot_rad_s", zero),
                            ("alpha_measured_rad", alpha), ("alpha_dot_measured_rad_s", zero), ("platform_position_mm", p * 1e3),
                            ("torque_nm", tau), ("applied_torque_nm", tau), ("disturbance_nm", zero)):
            rows[name] = np.tile(value, (steps, 1))
        w.write_steps(rows)
    return path


def test_robot_standing_still_is_not_enough_excitation(tmp_path, capsys):
    log = _write_still_log(tmp_path / "still.mcap", 1500)
    with pytest.raises(IdentificationError, match="arm_inertia_kgm2 not excited"):
        identify(log, model="physical", method="ls", filter=IdentificationFilter(cutoff_hz=5.0))
    assert main(["identify", str(log), "--method", "ls", "--cutoff-hz", "5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not excited" in err and "Traceback" not in err


def test_a_log_without_its_controller_needs_a_cutoff_and_cannot_do_iv(tmp_path, capsys):
    log = _write_still_log(tmp_path / "still.mcap", 1500)
    assert main(["identify", str(log), "--method", "ls"]) == 2
    assert "give --cutoff-hz" in capsys.readouterr().err
    with pytest.raises(IdentificationError, match="does not describe its controller"):
        from deltasim.identification import simulate_model

        simulate_model(make_model("physical"), TRUTH.values, read_drive_log(log))


def test_too_short_log_says_how_many_samples_are_needed(logs, tmp_path, capsys):
    run = read_run(logs["T1"])
    short = tmp_path / "short.mcap"
    with RunLogWriter(short, run.metadata) as w:
        w.write_steps(run.record.rows(0, 500))
    need = IdentificationFilter().resolved(closed_loop_bandwidth_hz(load_gains("fopid")), 1000.0).minimum_samples(3)
    with pytest.raises(IdentificationError, match=f"too short for the identification filter: 500 samples, need at least {need}"):
        identify(short, model="physical")
    assert main(["identify", str(short)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "too short" in err


def test_a_log_is_cut_at_its_first_mechanical_stop(logs, tmp_path, caplog):
    # the models have no stop forces: samples from the first stop event on are not used
    run = read_run(logs["T1"])
    stopped = tmp_path / "stopped.mcap"
    with RunLogWriter(stopped, run.metadata) as w:
        w.write_steps(run.record.rows(0, len(run)))
        w.write_event(10.0, "mechanical_stop", "rod1a_ball reached its mechanical stop at t = 10.000 s", joint="rod1a_ball")
    drive = read_drive_log(stopped)
    assert len(drive) == 10_000 and drive.time_s[-1] < 10.0
    assert "rod1a_ball reached its mechanical stop" in caplog.text and "only the 10000 samples before it" in caplog.text


def test_log_without_torque_channel(tmp_path, capsys):
    from mcap.writer import Writer

    path = tmp_path / "no_control.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("s", "jsonschema", b"{}")
        ref = w.register_channel("/reference", "json", schema)
        state = w.register_channel("/state", "json", schema)
        for k in range(200):
            t = k * 1_000_000
            w.add_message(ref, t, b'{"position_mm": [0, 0, 360], "alpha_rad": [0, 0, 0], "alpha_dot_rad_s": [0, 0, 0], "alpha_ddot_rad_s2": [0, 0, 0]}', t)
            w.add_message(state, t, b'{"alpha_rad": [0, 0, 0]}', t)
        w.finish()
    with pytest.raises(LogError, match="/control"):
        identify(path)
    assert main(["identify", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "/control" in err and "torques" in err


def test_missing_file(tmp_path):
    with pytest.raises(LogError, match="no such log file"):
        identify(tmp_path / "nope.mcap")


def test_rank_deficient_regressor_names_the_inseparable_parameters():
    rng = np.random.default_rng(5)
    regressor = rng.normal(size=(500, 3, 3))
    regressor[..., 2] = 2.0 * regressor[..., 1]  # G and M columns collinear
    with pytest.raises(IdentificationError, match="arm_gravity_moment_nm, platform_effective_mass_kg cannot be separated"):
        check_excitation(make_model("physical"), regressor)


def test_platform_that_never_moves_in_x_and_y_does_not_excite_the_paper_model(data):
    d = data["T1"]
    p = d.state.position_m.copy()
    p[:, :2] = 1e-9 * np.random.default_rng(0).normal(size=(len(d), 2))  # sensor jitter only
    flat = dataclasses.replace(d, state=dataclasses.replace(d.state, position_m=p))
    with pytest.raises(IdentificationError, match="theta2, theta3, theta7, theta8, theta11, theta12 not excited"):
        identify(flat, model="paper", method="ls")


def test_cli_notes_an_incomplete_log_on_stderr(logs, tmp_path, capsys):
    # the library logs the note (logger "deltasim.identification"); the CLI prints it in one line
    cut = tmp_path / "cut.mcap"
    raw = logs["T1"].read_bytes()
    cut.write_bytes(raw[: len(raw) // 2])
    assert main(["identify", str(cut), "--model", "physical", "--method", "ls", "--out", str(tmp_path / "p.json")]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"deltasim: note: {cut} is incomplete") and "identifying from the" in err



# -- refusing what cannot be identified, writing nothing non-finite ----------------------------------------
def test_an_absurd_disturbance_is_refused_before_anything_is_written(tmp_path, capsys):
    # issue 10's case, `run --disturbance-amplitude 1e300` then `identify` on its log, now ends at
    # the run: the amplitude is refused with its unit and range, and no log exists to identify from
    import json

    trajectory = tmp_path / "short.json"
    trajectory.write_text(json.dumps({"name": "short", "waypoints_mm": [[0, 0, 360], [0, 0, 420], [60, 0, 420], [0, 60, 400]]}))
    assert main(["run", "--traj", str(trajectory), "--condition", "disturbance", "--disturbance-amplitude", "1e300",
                 "--disturbance-start", "1.0", "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["deltasim: error: disturbance.amplitude_nm = 1e+300 N·m is outside [-1e+09, 1e+09] N·m: "
                   "MuJoCo zeroes controls above 1e10 N·m"], err
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())
