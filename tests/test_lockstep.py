"""Runs in lockstep equal the same runs one at a time (the campaign engine's promise)."""

import json
from pathlib import Path

import numpy as np
import pytest

from deltasim.effects import ActuatorLimits, Delay, JointFriction, ModelMismatch, Payload, Quantisation, SensorNoise
from deltasim.lockstep import RunStatus, run_single, run_summaries
from deltasim.metrics import flatten
from deltasim.plant import DeltaPlant, payload_variant
from deltasim.scenarios import Scenario, compose
from deltasim.simulate import RunConfig
from deltasim.trajectory import trajectory_from_dict

SHORT = trajectory_from_dict({"name": "short", "waypoints_mm": [[0, 0, 360], [0, 0, 430], [40, 20, 430]]})
PLUGIN = str(Path(__file__).resolve().parent / "plugins" / "controllers.py")
SCENARIOS = [
    compose("nominal"), compose("noise"), compose("payload"),
    compose("disturbance").with_parameters(disturbance={"start_s": 0.5, "duration_s": 0.5, "amplitude_nm": 15.0}),
    Scenario("plant", payload=Payload(3.0, (10.0, 0.0, -5.0)), friction=JointFriction(0.1, 0.1)),
    Scenario("sensors", quantisation=Quantisation(4096), delay=Delay(2), velocity_source="difference"),
    Scenario("drive", limits=ActuatorLimits(3.0, 100.0), mismatch=ModelMismatch(1.05, 0.95), noise=SensorNoise(0.1, 1.0, "gaussian")),
    # diverges: a drive far too weak to hold the robot
    Scenario("weak", limits=ActuatorLimits(torque_max_nm=0.5)),
]
RELATIVE = 1e-9
from deltasim.plant import route_mujoco_warnings_to_logging  # noqa: E402

route_mujoco_warnings_to_logging()  # the diverging run's MuJoCo warnings go to logging, not stdout
"""The issue's bound. Observed 1e-12 to 2e-10: the outer loop's matmul over 3·B channels and the
indexes' blocked sums round differently, and a model mismatch scales the CTC terms after rather
than before they are formed."""
CLOSURE_ABSOLUTE_MM = 1e-9
"""Both paths read the loop closure from the same framepos sensors at the two ends of each
connect constraint, so they agree to the physics' own rounding (1e-12 mm observed)."""


@pytest.mark.parametrize("controller", ["fopid", "iopid"])
def test_lockstep_runs_equal_single_runs(controller):
    configs = [RunConfig(SHORT, controller, scenario=s, seed=i) for i, s in enumerate(SCENARIOS)]
    batched, single = run_summaries(configs), [run_single(c) for c in configs]
    for scenario, a, b in zip(SCENARIOS, batched, single):
        assert a.status == b.status, scenario.condition
        assert a.steps == b.steps and a.stops == b.stops, scenario.condition
        if b.status != RunStatus.OK:
            assert a.reason == b.reason
            continue
        for (index, signal, va), (_, _, vb) in zip(flatten(a.indexes), flatten(b.indexes)):
            assert va == pytest.approx(vb, rel=RELATIVE), (scenario.condition, index, signal)
        assert a.peak_torque_nm == pytest.approx(b.peak_torque_nm, rel=RELATIVE)
        assert a.max_platform_tilt_deg == pytest.approx(b.max_platform_tilt_deg, rel=RELATIVE, abs=1e-12)
        assert abs(a.max_loop_closure_error_mm - b.max_loop_closure_error_mm) < CLOSURE_ABSOLUTE_MM
    assert [s.status for s in batched].count(RunStatus.DIVERGED) == 1  # "weak", a result, not an error


def test_lockstep_runs_on_two_threads_as_on_one():
    configs = [RunConfig(SHORT, "fopid", scenario=compose("noise"), seed=s) for s in range(6)]
    assert run_summaries(configs, threads=2) == run_summaries(configs, threads=1)


def test_stops_are_found_in_lockstep_too():
    # a plug-in falls back to single runs; the built-ins' stops come from the configuration
    configs = [RunConfig(SHORT, f"{PLUGIN}:Constant", controller_args=json.dumps({"torque_nm": [3, 3, 3]}))]
    (summary,) = run_summaries(configs)
    assert {"shoulder1", "shoulder2", "shoulder3"} <= set(summary.stops)


def test_runs_that_do_not_share_a_trajectory_are_refused():
    other = trajectory_from_dict({"name": "other", "waypoints_mm": [[0, 0, 360], [0, 0, 400]]})
    with pytest.raises(ValueError, match="trajectory"):
        run_summaries([RunConfig(SHORT), RunConfig(other)])


def test_a_payload_variant_is_the_compiled_model_field_for_field():
    template = DeltaPlant(payload_kg=1.0)
    for mass, offset in ((7.3, (0.01, -0.02, 0.005)), (10.0, (0.0, 0.0, 0.0))):
        compiled = DeltaPlant(payload_kg=mass, payload_offset_m=offset).model
        variant = payload_variant(template, mass, offset)
        for name in dir(compiled):
            value = getattr(compiled, name)
            if isinstance(value, np.ndarray) and value.dtype.kind in "fiu":
                np.testing.assert_array_equal(getattr(variant, name), value, err_msg=name)


def test_a_plant_without_textures_steps_bit_for_bit_as_the_drawn_one():
    """PlantBatch's models leave the scene's textures out: the same physics, 5 MB less a model."""
    start = np.array([0.02, -0.01, 0.40])
    drawn, bare = DeltaPlant(payload_kg=2.0, loop_sensors=True), DeltaPlant(payload_kg=2.0, loop_sensors=True, textures=False)
    assert drawn.model.ntex == 2 and bare.model.ntex == 0 and bare.model.nbuffer < drawn.model.nbuffer / 10
    for plant in (drawn, bare):
        plant.reset(start)
    at_start = bare.data.qpos.copy()
    torque = drawn.holding_torque_nm(start) + np.array([0.3, -0.2, 0.1])
    for _ in range(200):
        drawn.step(torque)
        bare.step(torque)
    assert np.array_equal(drawn.data.qpos, bare.data.qpos) and np.array_equal(drawn.data.sensordata, bare.data.sensordata)
    assert np.abs(bare.data.qpos - at_start).max() > 1e-4  # it moved, so equality means something


def test_a_plant_batch_steps_each_run_as_its_own_plant_does():
    """PlantBatch (one rollout call per layout and step) against one DeltaPlant per variant, under
    each plant's holding torque plus a small push, 300 steps: the same qpos to 1e-9 (MuJoCo's own
    warm start differs from the batch's carried one only at the solver's tolerance, 1e-10)."""
    from deltasim.plant import PlantBatch, PlantVariant

    variants = [PlantVariant(), PlantVariant(payload_kg=2.0, payload_offset_m=(0.01, 0.0, 0.0)),
                PlantVariant(shoulder_viscous_nms=0.2, shoulder_coulomb_nm=0.05), PlantVariant()]
    start = np.array([0.02, -0.01, 0.40])
    batch = PlantBatch(DeltaPlant().geometry, None, variants, threads=2)
    batch.reset(start)
    singles = [DeltaPlant(**{k: getattr(v, k) for k in ("payload_kg", "payload_offset_m", "shoulder_viscous_nms", "shoulder_coulomb_nm")})
               for v in variants]
    torque = []
    for plant in singles:
        plant.reset(start)
        torque.append(plant.holding_torque_nm(start) + np.array([0.3, -0.2, 0.1]))
    torque = np.array(torque)
    for _ in range(300):
        batch.step(torque)
        for plant, tau in zip(singles, torque):
            plant.step(tau)
    assert batch.time_ok.all()
    for r, plant in enumerate(singles):
        np.testing.assert_allclose(batch.qpos[r], plant.data.qpos, rtol=0, atol=1e-9)
        np.testing.assert_allclose(batch.alpha[r], plant.alpha_view, rtol=0, atol=1e-9)
    moved = np.abs(batch.alpha - batch.alpha[0]).max()
    assert moved > 1e-4  # the variants really differ (payload, friction), so the check can fail


VISCOUS_RELATIVE = 1e-6
"""The bound with shoulder viscous friction over a whole T1 (observed 9.6e-8 relative, FOPID, with
delay and model mismatch as well; 4e-13 with Coulomb friction alone). MuJoCo's implicitfast
integrator treats damping implicitly, so the velocity change a rollout returns is not the
acceleration its solver found: the warm start the batch carries (velocity change / dt) differs from
the one a single run's MuJoCo keeps by O(dt · damping / inertia), and the solver, converged to its
tolerance from another start, lands 1e-10 elsewhere each step; over 18 000 steps that adds up."""


def test_lockstep_with_viscous_friction_over_a_whole_run_stays_within_its_bound():
    from deltasim.trajectory import named_trajectory

    scenarios = [Scenario("viscous", friction=JointFriction(0.05, 0.2), delay=Delay(2), mismatch=ModelMismatch(1.1, 0.9)),
                 Scenario("coulomb", friction=JointFriction(0.0, 0.3), delay=Delay(1), mismatch=ModelMismatch(0.9, 1.1))]
    configs = [RunConfig(named_trajectory("T1"), "fopid", scenario=s, seed=3) for s in scenarios]
    batched, single = run_summaries(configs), [run_single(c) for c in configs]
    gaps = []
    for a, b in zip(batched, single):
        assert a.status == b.status == RunStatus.OK
        gaps.append(max(abs(va - vb) / abs(vb) for (_, _, va), (_, _, vb) in zip(flatten(a.indexes), flatten(b.indexes))))
    assert gaps[0] < VISCOUS_RELATIVE and gaps[1] < RELATIVE, gaps
