"""The closed loop: determinism, computed-torque linearisation, divergence handling, logging."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deltasim.dynamics import PHYSICAL_PARAMETER_NAMES
from deltasim.errors import DivergenceError
from deltasim.geometry import PAPER_GEOMETRY
from deltasim.logs import read_channel, read_run
from deltasim.plant import DeltaPlant
from deltasim.scenarios import compose
from deltasim.simulate import RunConfig, simulate, write_metrics
from deltasim.trajectory import TrajectorySpec

# 0.36 -> 0.42 m down, then 60 mm sideways: 1.5 s of motion, ~1.8 s with the holds
SHORT = TrajectorySpec(name="short", waypoints_m=((0, 0, 0.36), (0, 0, 0.42), (0.06, 0, 0.42)))


def test_same_seed_same_run_different_seed_different_noise():
    # bit-for-bit: the loop has no hidden state and the noise generator is seeded
    noisy = compose("noise")
    a = simulate(RunConfig(SHORT, "fopid", scenario=noisy, seed=7))
    b = simulate(RunConfig(SHORT, "fopid", scenario=noisy, seed=7))
    c = simulate(RunConfig(SHORT, "fopid", scenario=noisy, seed=8))
    assert np.array_equal(a.series["torque_nm"], b.series["torque_nm"])
    assert np.array_equal(a.series["alpha_measured_rad"], b.series["alpha_measured_rad"])
    assert not np.array_equal(a.series["alpha_measured_rad"], c.series["alpha_measured_rad"])
    noise = a.series["alpha_measured_rad"] - a.series["alpha_rad"]
    assert np.max(np.abs(noise)) <= np.radians(0.5) + 1e-15  # uniform on ±0.5°


@pytest.mark.parametrize("controller", ["fopid", "iopid"])
def test_tracking_with_the_authors_model(controller):
    # the paper's scale: joint RMSE well below the paper's 0.04-0.1°, torques 1.5-3 N m
    r = simulate(RunConfig(SHORT, controller))
    assert max(r.indexes["rmse_joint"].values()) < 0.1  # deg
    assert all(1.0 < v < 3.5 for v in r.indexes["rms_torque"].values())  # N m
    assert np.max(r.series["loop_closure_error_mm"]) < 1e-3  # 1 µm, the README's bound
    assert np.max(r.series["platform_tilt_deg"]) < 0.002


def test_exact_model_makes_ctc_track_better(tmp_path):
    # computed torque with the plant's own (mesh) parameters: the residual error comes only from
    # the rods' inertia and the platform's inertia left out of the point-mass model, so it must
    # beat the authors' regression model on the same trajectory
    truth = DeltaPlant().physical_parameters()
    path = tmp_path / "truth.json"
    import json

    path.write_text(json.dumps({"model": "physical", "parameters": dict(zip(PHYSICAL_PARAMETER_NAMES, truth.values.tolist()))}))
    exact = simulate(RunConfig(SHORT, "iopid", parameters_source=str(path)))
    authors = simulate(RunConfig(SHORT, "iopid"))
    assert exact.indexes["global_tracking_norm"]["all"] < authors.indexes["global_tracking_norm"]["all"]
    assert max(exact.indexes["rmse_joint"].values()) < 0.5 * max(authors.indexes["rmse_joint"].values())


def test_log_holds_exactly_what_the_loop_computed(tmp_path):
    path = tmp_path / "short.mcap"
    r = simulate(RunConfig(SHORT, "fopid", scenario=compose("noise")), log_path=path)
    run = read_run(path)
    assert run.complete and len(run) == r.steps
    for name in ("torque_nm", "alpha_rad", "alpha_measured_rad", "platform_position_mm", "loop_closure_error_mm"):
        assert np.array_equal(getattr(run, name), r.series[name]), name  # JSON floats round-trip exactly
    assert run.metadata["controller"] == "fopid" and run.metadata["scenario"]["condition"] == "noise"
    assert np.allclose(np.diff(run.time_s), 1e-3, atol=1e-12)


def test_metrics_file_uses_the_paper_names(tmp_path):
    r = simulate(RunConfig(SHORT, "iopid"))
    import json

    doc = json.loads(write_metrics(r, tmp_path / "m.json").read_text())
    assert set(doc["indexes"]) == {"rmse_position", "rmse_joint", "rms_torque", "tracking_norm", "global_tracking_norm"}
    assert set(doc["indexes"]["rmse_position"]) == {"x", "y", "z"}
    assert set(doc["indexes"]["tracking_norm"]) == {"alpha1", "alpha2", "alpha3"}
    assert set(doc["indexes"]["global_tracking_norm"]) == {"all"}


def test_disturbance_enters_the_plant_at_the_right_time():
    # eq. (47) with t absolute; a window placed inside the short run, amplitude scaled so the
    # torque is 2 N m at onset: the joint error reacts only after the onset
    start = 1.0
    amplitude = 2.0 / np.exp(-2.0 * start)
    r = simulate(RunConfig(SHORT, "iopid", scenario=compose("disturbance").with_parameters(disturbance={"start_s": start, "duration_s": 0.3, "amplitude_nm": amplitude})))
    quiet = simulate(RunConfig(SHORT, "iopid"))
    t = r.series["time_s"]
    before, after = t < start, (t >= start) & (t < start + 0.3)
    assert np.array_equal(r.series["alpha_rad"][before], quiet.series["alpha_rad"][before])
    assert np.max(np.abs(r.series["alpha_rad"][after] - quiet.series["alpha_rad"][after])) > 1e-5
    assert r.series["disturbance_nm"][after][0, 0] == pytest.approx(amplitude * np.exp(-2 * t[after][0]) * np.sin(500 * t[after][0]), rel=1e-12)


def test_divergence_stops_the_run_and_keeps_an_incomplete_log(tmp_path):
    # a 1e9 N m disturbance at t = 0.5 s throws the robot apart
    path = tmp_path / "boom.mcap"
    scenario = compose("disturbance").with_parameters(disturbance={"start_s": 0.5, "amplitude_nm": 1e9})
    with pytest.raises(DivergenceError, match=r"at t = 0\.5\d\d s") as info:
        simulate(RunConfig(SHORT, "iopid", scenario=scenario), log_path=path)
    assert 0.5 <= info.value.time_s < 0.7
    assert not path.exists()  # kept under the partial name
    run = read_run(tmp_path / "boom.partial.mcap")
    assert not run.complete
    assert "t = 0.5" in run.reason
    assert 400 <= len(run) <= 700  # every step up to the failure, none after it
    assert np.all(np.isfinite(run.alpha_rad))


def test_running_a_simulation_does_not_import_the_model_builder():
    # run time takes frames, closed-chain configurations and lumped parameters from where they live
    # (geometry, kinematics, the compiled model), never from the mesh builder or trimesh
    code = ("import sys, deltasim.simulate, deltasim.replay, deltasim.identification, deltasim.foxglove; "
            "print(sorted(m for m in ('deltasim.modelgen', 'trimesh') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# -- what the plant reports: stops, loop forces, motor power -----------------------------------------
PLUGIN = str(Path(__file__).resolve().parent / "plugins" / "controllers.py")


def test_a_run_that_reaches_a_stop_says_so(tmp_path):
    # 3 N·m of lift on every arm (1 N·m more than holds the robot): the arms rise to their stops
    log = tmp_path / "stop.mcap"
    r = simulate(RunConfig(SHORT, f"{PLUGIN}:Constant", controller_args='{"torque_nm": [3, 3, 3]}'), log_path=log)
    low = math.radians(PAPER_GEOMETRY.shoulder_range_deg[0])
    assert {"shoulder1", "shoulder2", "shoulder3"} <= set(r.stops)
    # the stop holds the arm: at most 0.5° into it (the stop's softness), never through
    assert np.min(r.series.alpha_rad) > low - math.radians(0.5)
    assert np.max(r.series.loop_closure_error_mm) < 0.05  # the loops hold while pressed against the stops
    _, events = read_channel(log, "/events")
    stopped = {e["joint"]: e for e in events if e["kind"] == "mechanical_stop"}
    assert set(stopped) == set(r.stops) and all("reached its mechanical stop" in e["message"] for e in events)
    metrics = json.loads(write_metrics(r, tmp_path / "stop.metrics.json").read_text())["mechanical_stops"]
    assert {joint: m["first_s"] for joint, m in metrics.items()} == pytest.approx(r.stops)
    for joint in ("shoulder1", "shoulder2", "shoulder3"):
        m = metrics[joint]
        assert m["stop"] == "shoulder range" and m["first_s"] <= m["deepest_s"] <= m["last_s"]
        # MuJoCo's depth is the recorded angle's: the deepest step is as far below the stop as the arm went
        assert m["deepest_deg"] == pytest.approx(PAPER_GEOMETRY.shoulder_range_deg[0] - math.degrees(np.min(r.series.alpha_rad[:, int(joint[-1]) - 1])), abs=0.05)
        assert 0 < m["deepest_deg"] < 0.5 and m["time_at_stop_s"] > 0


def test_the_papers_runs_reach_no_stop():
    assert simulate(RunConfig(SHORT, "fopid")).stops == {}


def test_loop_forces_carry_the_platform():
    # at rest, the six connect forces hold the platform's weight; the record keeps their magnitudes
    plant = DeltaPlant()
    hold = plant.holding_torque_nm(np.array([0.0, 0.0, 0.36]))
    plant.reset()
    for _ in range(50):
        plant.step(hold)
    vectors = plant.data.efc_force[:18].reshape(6, 3)
    # each row pair pulls the platform site towards the rod end: the vertical parts sum to its weight
    platform_kg = plant.model.body_mass[plant.model.body("platform").id]
    assert abs(np.sum(vectors[:, 2])) == pytest.approx(platform_kg * 9.81, rel=1e-3)
    r = simulate(RunConfig(SHORT, "iopid"))
    assert r.series.loop_force_n.shape == (len(r.series), 6)
    assert 0.5 * platform_kg * 9.81 / 6 < np.median(r.series.loop_force_n) < 3 * platform_kg * 9.81 / 6


def test_motor_power_integrates_to_the_mechanisms_energy_change():
    # work-energy: ∫ Σ P dt = Δ(kinetic + potential) of the whole mechanism, from rest to rest
    # (the rods' spin damping and the constraints' softness dissipate < 1 %)
    import mujoco

    plant = DeltaPlant()
    plant.model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
    mujoco.mj_forward(plant.model, plant.data)
    r = simulate(RunConfig(SHORT, "iopid"), plant=plant)
    end_energy = float(np.sum(plant.data.energy))
    plant.reset(SHORT.waypoints_array_m[0])
    mujoco.mj_forward(plant.model, plant.data)
    start_energy = float(np.sum(plant.data.energy))
    work = float(np.sum(r.series.motor_power_w) * 1e-3)
    assert work == pytest.approx(end_energy - start_energy, rel=0.01, abs=2e-3)


def test_the_plant_owns_the_physics():
    """No library module steps MuJoCo, reads its constraint rows or copies its state,
    but `plant.py` (`DeltaPlant`, `PlantBatch`); the Gymnasium environment's render copy (an
    `MjData` posed by `mj_forward`, never stepped) and the live viewer's (`deltasim.viewer.RunViewer`:
    an `MjData` the plant's state is copied into, never stepped) are the others. A source scan: a new
    ``mj_step`` or ``data.efc_pos`` elsewhere fails here. (Rendering reads `plant.data`.)"""
    import ast

    import deltasim

    root = Path(deltasim.__file__).parent
    physics = {"mj_step", "mj_step1", "mj_step2", "rollout", "Rollout", "MjData", "mj_forward", "mj_fwdPosition",
               "mj_getState", "mj_setState", "efc_pos", "efc_force", "nefc"}
    found = {}
    for path in sorted(root.rglob("*.py")):
        nodes = list(ast.walk(ast.parse(path.read_text())))
        names = {node.attr for node in nodes if isinstance(node, ast.Attribute)} & physics
        names |= {alias.name for node in nodes if isinstance(node, ast.ImportFrom) for alias in node.names} & physics
        if names:
            found[path.relative_to(root).as_posix()] = names
    assert found.pop("plant.py") >= {"mj_step", "MjData", "rollout"}
    assert found == {"envs/tracking.py": {"MjData", "mj_forward"}, "viewer.py": {"MjData"}}
