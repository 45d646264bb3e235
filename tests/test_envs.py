"""The Gymnasium environment `deltasim/DeltaTracking-v0`: Gymnasium's and SB3's checkers, the built-in
FOPID driven through the environment's actions against ``deltasim run``, seeding, episodes,
random trajectories against the kinematics and the stops, the reward against the run's record,
termination in the loop's words, rendering with EGL and OSMesa, and one-line errors for bad options.

``RUN`` options make an episode what ``deltasim run`` runs (the trajectory from its start, torques
in N·m, float64 observations: the exact floats the loop's controller sees); the defaults are
the learning ones (segments, normalised actions, float32).

Skipped (with the reason) where Gymnasium is not installed; ``make test`` installs it (the
``rl`` extra), so CI runs them, including the check that deltasim works without it (in a
subprocess where ``import gymnasium`` fails).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from deltasim.errors import ConfigError
from deltasim.metrics import flatten
from deltasim.resources import data_path

EXACT = 1e-12
"""The environment runs the loop's own sensors, actuators, record and index code, and the policy
below computes the FOPID's torques from the observation with the same float operations as the
loop's controller: the indexes agree exactly here (0 difference measured). 1e-12 relative
leaves room only for the plain-form computed torque evaluating the model's terms for one sample
instead of along the plan (equal to 1e-12 for the physical model, `tests/test_ctc.py`)."""


def test_deltasim_works_without_gymnasium():
    """With gymnasium unimportable, deltasim, its loop and its CLI import; deltasim.envs says what to install."""
    code = """
import sys
sys.modules["gymnasium"] = None  # import gymnasium now raises ImportError
import deltasim, deltasim.simulate, deltasim.cli, deltasim.replay
try:
    import deltasim.envs
except ImportError as exc:
    print(exc)
else:
    raise SystemExit("deltasim.envs imported without gymnasium")
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "pip install 'deltasim[rl]'" in done.stdout


gym = pytest.importorskip("gymnasium", reason="the rl extra (gymnasium) is not installed: pip install 'deltasim[rl]'")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from deltasim.cli import main  # noqa: E402
from deltasim.control.ctc import ComputedTorque  # noqa: E402
from deltasim.control.gains import load_gains, make_controller  # noqa: E402
from deltasim.dynamics import load_parameters  # noqa: E402
from deltasim.envs import ENV_ID, OBSERVATION_LAYOUT, DeltaTrackingEnv, observation_records, random_trajectory  # noqa: E402
from deltasim.envs.tracking import STOP_MARGIN_DEG  # noqa: E402
from deltasim.errors import DivergenceError  # noqa: E402
from deltasim.geometry import PAPER_GEOMETRY  # noqa: E402
from deltasim.plant import DeltaPlant  # noqa: E402
from deltasim.simulate import RunConfig, simulate  # noqa: E402
from deltasim.trajectory import joint_reference, named_trajectory, validate  # noqa: E402

RUN = dict(episode_start="start", normalize_action=False, dtype="float64")


def outer_loop(controller: str):
    gains = load_gains(controller, "paper")
    return make_controller(controller, gains, dt_s=0.001, **({"derivative_input": "rate"} if controller == "fopid" else {}))


def drive(env, policy, seed: int):
    """One whole episode under `policy(obs, k)`; returns (rewards, last info, terminated, truncated)."""
    obs, info = env.reset(seed=seed)
    rewards, k = [], 0
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs, k))
        rewards.append(reward)
        k += 1
        if terminated or truncated:
            return np.array(rewards), info, terminated, truncated


def run_indexes(tmp_path: Path, argv: list[str]) -> dict:
    """`deltasim run ARGV` and the indexes of its metrics file."""
    assert main(["run", *argv, "--out", str(tmp_path), "--quiet"]) == 0
    (metrics,) = tmp_path.glob("*.metrics.json")
    return json.loads(metrics.read_text())["indexes"]


def assert_same_indexes(env_indexes: dict, run: dict, rel: float = EXACT):
    pairs = list(zip(flatten(env_indexes), flatten(run)))
    assert len(pairs) == 13
    for (index, signal, value), (index_run, signal_run, expected) in pairs:
        assert (index, signal) == (index_run, signal_run)
        assert value == pytest.approx(expected, rel=rel, abs=1e-300), (index, signal)


# -- registration and Gymnasium's checker ----------------------------------------------------------
def test_registered_with_gymnasium():
    assert gym.spec(ENV_ID).entry_point == "deltasim.envs.tracking:DeltaTrackingEnv"
    env = gym.make("deltasim.envs:" + ENV_ID, trajectory="T2")  # the module:id form imports deltasim.envs itself
    assert isinstance(env.unwrapped, DeltaTrackingEnv)
    obs, info = env.reset(seed=0)
    assert obs.shape == (25,) and obs.dtype == np.float32 and info["trajectory"].startswith("T2")
    assert env.spec.max_episode_steps == 3000 and env.spec.order_enforce and not env.spec.disable_env_checker
    timed = gym.wrappers.TimeAwareObservation(env)  # refuses an env without max_episode_steps
    assert timed.observation_space.shape == (26,)
    env.close()


@pytest.mark.slow(8)
def test_episodes_are_segments_cut_at_max_episode_steps():
    """Default episodes: from a waypoint drawn per episode, at rest there, 3 s at most (the FOPID tracking)."""
    env = gym.make(ENV_ID, trajectory="T1", action="residual")
    starts, lengths = set(), []
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        w = env.unwrapped.episode.start_waypoint
        starts.add(w)
        spec = env.unwrapped.episode.trajectory
        np.testing.assert_array_equal(spec.waypoints_array_m, named_trajectory("T1").waypoints_array_m[w:])
        np.testing.assert_array_equal(obs[3:6], 0.0)  # at rest
        steps = 0
        while True:
            *_, terminated, truncated, _ = env.step(np.zeros(3, dtype=np.float32))
            steps += 1
            if terminated or truncated:
                break
        assert truncated and not terminated and steps == min(3000, info["steps"])
        lengths.append(steps)
    assert len(starts) >= 4 and max(lengths) == 3000 and min(lengths) < 3000  # T1's last segment is 1.6 s


@pytest.mark.parametrize("action", ["torque", "residual"])
def test_passes_gymnasiums_env_checker(action):
    # Made through gym.make so that it has a spec: the checker then also re-makes it with its other render modes.
    env = gym.make(ENV_ID, trajectory="T3", scenario="noise", action=action, render_mode="rgb_array", render_width=64,
                   render_height=48).unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    assert [str(w.message) for w in caught] == []
    env.close()


@pytest.mark.parametrize("action", ["torque", "residual"])
def test_passes_stable_baselines3s_env_checker(action):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker",
                                      reason="Stable-Baselines3 is not installed (the learn extra: pip install torch==2.13.0 'deltasim[learn]')")
    env = gym.make(ENV_ID, trajectory="random", scenario="noise", action=action)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_checker.check_env(env, warn=True)
    assert [str(w.message) for w in caught] == []


# -- the built-in FOPID through the environment's actions --------------------------------------------
def test_fopid_through_the_actions_reproduces_deltasim_run(tmp_path):
    """T1, nominal: the FOPID's computed torque (plain controller interface), fed only from each
    observation, as the environment's torque actions; against the indexes `deltasim run` writes."""
    env = DeltaTrackingEnv(trajectory="T1", **RUN)
    ctc = ComputedTorque(outer_loop("fopid"), load_parameters("authors"), PAPER_GEOMETRY)
    ctc.reset()
    rewards, info, terminated, truncated = drive(env, lambda obs, k: ctc.torque(*observation_records(obs)), seed=0)
    assert truncated and not terminated and len(rewards) == len(env.loop.reference)
    assert_same_indexes(info["indexes"], run_indexes(tmp_path, ["--traj", "T1", "--ctrl", "fopid"]))


def planned_policy(env, controller: str):
    """The built-in computed torque with `controller`'s outer loop, in its planned form, fed from each observation."""
    ctc = ComputedTorque(outer_loop(controller), load_parameters("authors"), PAPER_GEOMETRY)
    measured, rate = OBSERVATION_LAYOUT["alpha_measured_rad"], OBSERVATION_LAYOUT["alpha_dot_measured_rad_s"]

    def policy(obs, k):
        if k == 0:
            ctc.prepare(env.loop.reference)
            ctc.reset()
        return ctc.torque_at(k, obs[measured], obs[rate])

    return policy


@pytest.mark.parametrize(("trajectory", "controller", "condition", "seed"), [("T2", "fopid", "noise", 3), ("T3", "iopid", "payload", 0)])
def test_builtin_controllers_through_the_actions_reproduce_deltasim_run(tmp_path, trajectory, controller, condition, seed):
    env = DeltaTrackingEnv(trajectory=trajectory, scenario=condition, **RUN)
    _, info, terminated, truncated = drive(env, planned_policy(env, controller), seed)
    assert truncated and not terminated
    assert np.max(np.abs(env.loop.record.torque_nm)) < env.action_space.high[0]  # the action box never clipped
    argv = ["--traj", trajectory, "--ctrl", controller, "--condition", condition, "--seed", str(env.config.seed)]
    assert_same_indexes(info["indexes"], run_indexes(tmp_path, argv))


@pytest.mark.parametrize(("scenario", "seed"), [
    ("payload+noise", 3),
    (str(data_path("scenarios", "worn_drive.json")), 1),  # Gaussian noise, encoder, 1-step delay, drive limits, no velocity sensor
], ids=["payload+noise", "worn_drive.json"])
def test_composed_scenarios_through_the_actions_reproduce_the_loop(scenario, seed):
    """Against `simulate` with the RunConfig `deltasim run` builds (its CLI stops on composed
    scenarios of T1-T3 after the run, looking for paper columns that do not exist)."""
    env = DeltaTrackingEnv(trajectory="T2", scenario=scenario, **RUN)
    _, info, terminated, truncated = drive(env, planned_policy(env, "fopid"), seed)
    assert truncated and not terminated
    from deltasim.scenarios import resolve_scenario

    composed = resolve_scenario(None, scenario) if scenario.endswith(".json") else resolve_scenario(scenario)
    expected = simulate(RunConfig(named_trajectory("T2"), "fopid", scenario=composed, seed=env.config.seed))
    assert_same_indexes(info["indexes"], expected.indexes)
    # Under worn_drive's 20 N·m saturation the FOPID winds up and commands up to 189 N·m, which the
    # action box clips to 50 N·m; the drive applies ±20 N·m either way, so the applied torques match.
    np.testing.assert_array_equal(env.loop.record.applied_torque_nm, expected.series["applied_torque_nm"])


def test_zero_residual_is_the_builtin_controller():
    """action="residual" with zero actions runs `simulate`'s controller, model mismatch included."""
    scenario = data_path("scenarios", "worn_drive.json")
    env = DeltaTrackingEnv(trajectory="T2", scenario=str(scenario), action="residual", controller="iopid")
    _, info, terminated, truncated = drive(env, lambda obs, k: np.zeros(3), seed=4)
    assert truncated and not terminated
    assert env.config is not None
    expected = simulate(env.config)
    assert_same_indexes(info["indexes"], expected.indexes)
    np.testing.assert_array_equal(env.loop.record.torque_nm, expected.series["torque_nm"])


# -- seeding and random trajectories -----------------------------------------------------------------
def test_seeded_episodes_repeat_and_seeds_differ():
    """Random waypoints and sensor noise from reset(seed=...): the same seed and actions give the
    same episode to the bit, in a fresh environment or the same one; another seed another."""

    def episode(env, seed, steps=400):
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(steps):
            obs, reward, terminated, truncated, _ = env.step(0.1 * env.action_space.sample())
            out.append(np.append(obs, reward))
            assert not (terminated or truncated)
        return env.config.trajectory, np.concatenate(out)

    options = dict(trajectory="random", scenario="noise", action="residual")
    a, b = DeltaTrackingEnv(**options), DeltaTrackingEnv(**options)
    spec_a, run_a = episode(a, 11)
    spec_b, run_b = episode(b, 11)
    assert spec_a == spec_b
    np.testing.assert_array_equal(run_a, run_b)
    spec_c, run_c = episode(a, 12)
    assert spec_c != spec_a and not np.array_equal(run_c[:25], run_a[:25])
    spec_a2, run_a2 = episode(a, 11)  # the same environment again: nothing carried over
    assert spec_a2 == spec_a
    np.testing.assert_array_equal(run_a2, run_a)
    # Unseeded resets continue the seeded generator: the same sequence in both environments.
    assert a.reset()[1] == b.reset()[1]
    assert a.config.trajectory == b.config.trajectory


@pytest.mark.parametrize("seed", range(6))
def test_random_trajectories_stay_inside_the_workspace_and_off_the_stops(seed):
    plant = DeltaPlant()
    spec = random_trajectory(np.random.default_rng(seed), plant, waypoints=4, radius_mm=200.0, z_mm=(380.0, 500.0))
    w = spec.waypoints_array_m
    assert w.shape == (5, 3)
    np.testing.assert_array_equal(w[0], [0.0, 0.0, 0.36])  # home, where the robot rests at reset
    assert np.all(np.hypot(w[1:, 0], w[1:, 1]) <= 0.200 + 1e-12)
    assert np.all((w[1:, 2] >= 0.380) & (w[1:, 2] <= 0.500))
    validate(spec, plant.kinematics)  # every segment reachable and away from singularities
    alpha = np.degrees(joint_reference(spec, plant.kinematics).alpha_rad)
    low, high = PAPER_GEOMETRY.shoulder_range_deg
    assert alpha.min() >= low + STOP_MARGIN_DEG - 1e-9 and alpha.max() <= high - STOP_MARGIN_DEG + 1e-9


def test_an_unreachable_region_is_one_line():
    with pytest.raises(ConfigError, match="no reachable waypoint") as caught:
        DeltaTrackingEnv(trajectory="random", random_z_mm=(1500.0, 1600.0)).reset(seed=0)
    assert "\n" not in str(caught.value)


# -- observation, reward, termination ----------------------------------------------------------------
def test_observation_holds_the_measurement_and_the_reference():
    env = DeltaTrackingEnv(trajectory="T1", scenario="noise", **RUN)
    obs, _ = env.reset(seed=2)
    for _ in range(250):
        obs, *_ = env.step(np.array([1.9, 1.9, 1.9]))
    k = 250
    reference, record = joint_reference(named_trajectory("T1"), env.plant.kinematics), env.loop.record
    sensors, ref = observation_records(obs)
    assert sensors.t_s == ref.t_s == pytest.approx(k * 1e-3, abs=1e-15)
    np.testing.assert_array_equal(ref.alpha_rad, reference.alpha_rad[k])
    np.testing.assert_array_equal(ref.alpha_ddot_rad_s2, reference.alpha_ddot_rad_s2[k])
    np.testing.assert_allclose(ref.position_mm, reference.position_m[k] * 1e3, rtol=1e-15)
    np.testing.assert_allclose(ref.acceleration_mm_s2, reference.acceleration_m_s2[k] * 1e3, rtol=1e-15)
    # The measured angles are the true ones plus this seed's noise (±0.5°), not the true ones.
    noise = np.degrees(sensors.alpha_rad - record.alpha_rad[k])
    assert 0 < np.max(np.abs(noise)) <= 0.5


def test_reward_is_the_weighted_error_of_the_next_state():
    """r_k against the loop's record (rows k+1: the true state in degrees) and its torque row k;
    with w_τ = 0 the episode's mean cost is eq. (46)'s N_total² to within one sample."""
    env = DeltaTrackingEnv(trajectory="T2", action="residual", torque_weight=0.0, velocity_weight=1.0, **RUN)
    rewards, info, _, truncated = drive(env, lambda obs, k: np.zeros(3), seed=0)
    assert truncated
    r = env.loop.record
    e = np.degrees(r.alpha_rad - r.reference_alpha_rad)
    e_dot = np.degrees(r.alpha_dot_rad_s - r.reference_alpha_dot_rad_s)
    cost = np.sum(e**2 + e_dot**2, axis=1)
    np.testing.assert_allclose(-rewards[:-1], cost[1:], rtol=1e-12, atol=1e-18)
    n_total = info["indexes"]["global_tracking_norm"]["all"]
    assert -rewards.mean() == pytest.approx(n_total**2, rel=1e-3)

    weighted = DeltaTrackingEnv(trajectory="T2", action="residual", joint_weight=2.0, velocity_weight=0.5, torque_weight=0.01, **RUN)
    weighted.reset(seed=0)
    for _ in range(200):
        _, reward, *_ = weighted.step(np.zeros(3))
    r = weighted.loop.record
    e = np.degrees(r.alpha_rad[200] - r.reference_alpha_rad[200])
    e_dot = np.degrees(r.alpha_dot_rad_s[200] - r.reference_alpha_dot_rad_s[200])
    assert -reward == pytest.approx(2.0 * e @ e + 0.5 * e_dot @ e_dot + 0.01 * r.torque_nm[199] @ r.torque_nm[199], rel=1e-12)


def test_divergence_terminates_in_the_loops_words(tmp_path):
    """An unstable outer loop: the episode ends at the sample `simulate` stops at, with its message."""
    gains = tmp_path / "unstable.json"
    gains.write_text(json.dumps({"iopid": {"kp": 6480.0, "ki": 3200.0, "kd": 16000.0}}))
    with pytest.raises(DivergenceError) as run:
        simulate(RunConfig(named_trajectory("T2"), "iopid", gains_source=str(gains)))
    env = DeltaTrackingEnv(trajectory="T2", action="residual", controller="iopid", gains=str(gains), **RUN)
    rewards, info, terminated, truncated = drive(env, lambda obs, k: np.zeros(3), seed=0)
    assert terminated and not truncated
    assert info["termination"] == str(run.value) and "runaway torque" in info["termination"]
    assert len(rewards) - 1 == round(run.value.time_s / 1e-3)  # the step whose torque ran away
    # Bounded: the step's capped cost and the penalty, which exceeds every discounted future of capped costs (γ <= 0.99).
    assert -env.max_step_cost - env.termination_penalty <= rewards[-1] <= -env.termination_penalty
    assert env.termination_penalty == 100 * env.max_step_cost >= env.max_step_cost * 0.99 / (1 - 0.99)
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(3))


def test_torques_that_open_the_loops_terminate_as_the_loop_stops():
    """−50 N·m on every motor from rest: the loops open by more than 1 mm, reported as `simulate`
    reports the same constant torques from a plug-in controller."""
    constant = f"{Path(__file__).parent / 'plugins' / 'controllers.py'}:Constant"
    with pytest.raises(DivergenceError) as run:
        simulate(RunConfig(named_trajectory("T1"), constant, controller_args=json.dumps({"torque_nm": [-50.0, -50.0, -50.0]})))
    env = DeltaTrackingEnv(trajectory="T1", **RUN)
    _, info, terminated, _ = drive(env, lambda obs, k: np.full(3, -50.0), seed=0)
    assert terminated and info["termination"] == str(run.value) and "loop-closure error" in info["termination"]


def test_a_mechanical_stop_and_a_non_finite_action_terminate():
    env = DeltaTrackingEnv(trajectory="T1", **RUN)
    rewards, info, terminated, _ = drive(env, lambda obs, k: np.full(3, 5.0), seed=0)  # lifts every arm
    assert terminated and "mechanical stop" in info["termination"] and info["mechanical_stops"]
    assert len(rewards) < 1000
    env = DeltaTrackingEnv(trajectory="T1", terminate_at_stop=False, **RUN)  # goes on, the joint held by its stop
    env.reset(seed=0)
    for _ in range(1000):
        *_, terminated, _, info = env.step(np.full(3, 5.0))
        assert not terminated
    assert env.loop.recorder.stops

    env.reset(seed=0)
    env.step(np.zeros(3))
    obs, reward, terminated, truncated, info = env.step(np.array([0.0, math.nan, 0.0]))
    assert terminated and not truncated and "not finite" in info["termination"]
    assert reward == -env.max_step_cost - env.termination_penalty
    assert np.all(np.isfinite(obs)) and env.loop.recorder.steps == 1
    env.reset(seed=0)  # an infinite action too: not clipped to the limit (the box would make it full torque)
    *_, terminated, _, info = env.step(np.array([math.inf, 0.0, 0.0]))
    assert terminated and "not finite" in info["termination"]


def test_actions_are_clipped_to_the_box():
    env = DeltaTrackingEnv(trajectory="T1", action_limit_nm=5.0, **RUN)
    env.reset(seed=0)
    env.step(np.array([100.0, -100.0, 2.0]))
    np.testing.assert_array_equal(env.loop.record.torque_nm[0], [5.0, -5.0, 2.0])
    normalised = DeltaTrackingEnv(trajectory="T1", action_limit_nm=5.0)  # [-1, 1] scaled to ±5 N·m
    assert normalised.action_space == gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    normalised.reset(seed=0)
    normalised.step(np.array([1.0, -0.5, 2.0], dtype=np.float32))
    np.testing.assert_array_equal(normalised.loop.record.torque_nm[0], [5.0, -2.5, 5.0])


def test_observations_stay_in_their_finite_bounds():
    """float32 spaces with finite bounds; a diverging run's observation is clipped there and finite."""
    env = DeltaTrackingEnv(trajectory="T1", normalize_action=False)
    space = env.observation_space
    assert space.dtype == np.float32 and np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
    low, high = np.degrees(space.low[:3]), np.degrees(space.high[:3])
    np.testing.assert_allclose(low, -45.0 - 10.0, rtol=1e-6)  # the shoulders' stops, 10° wider
    np.testing.assert_allclose(high, 100.0 + 10.0, rtol=1e-6)
    obs, _ = env.reset(seed=0)
    assert space.contains(obs)
    while True:
        obs, _, terminated, truncated, _ = env.step(np.full(3, -50.0, dtype=np.float32))  # opens the loops
        assert space.contains(obs) and np.all(np.isfinite(obs))
        if terminated or truncated:
            break
    assert terminated


# -- rendering ----------------------------------------------------------------------------------------
def test_render_gives_a_frame_and_leaves_the_simulation_alone():
    rendered = DeltaTrackingEnv(trajectory="T1", render_mode="rgb_array", render_width=96, render_height=64, **RUN)
    plain = DeltaTrackingEnv(trajectory="T1", **RUN)
    frames = []
    for env in (rendered, plain):
        env.reset(seed=0)
    for k in range(60):
        a, *_ = rendered.step(np.full(3, 2.0))
        if k % 20 == 0:
            frames.append(rendered.render())
        b, *_ = plain.step(np.full(3, 2.0))
        np.testing.assert_array_equal(a, b)
    frame = frames[-1]
    assert frame.shape == (64, 96, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # a picture, not a blank
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert plain.render() is None  # no render_mode: nothing drawn
    rendered.close()


RENDER_CODE = """
import os
import numpy as np
import gymnasium as gym
import deltasim.envs
from mujoco.rendering.classic import gl_context
env = gym.make("deltasim/DeltaTracking-v0", render_mode="rgb_array", render_width=64, render_height=48)
env.reset(seed=0)
env.step(np.zeros(3, dtype=np.float32))
frame = env.render()
env.close()
print(gl_context.GLContext.__module__, frame.shape, frame.dtype, float(frame.std()))
"""


def _has_osmesa() -> bool:
    import ctypes.util

    return ctypes.util.find_library("OSMesa") is not None


@pytest.mark.parametrize("backend", ["egl", pytest.param("osmesa", marks=pytest.mark.skipif(
    not _has_osmesa(), reason="OSMesa is not installed (Debian: apt-get install libosmesa6)"))])
def test_rgb_array_renders_headless_with_the_opengl_of_mujoco_gl(backend):
    """MUJOCO_GL as the user set it, no display: MuJoCo's context of that backend draws the frame."""
    environment = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM")}
    done = subprocess.run([sys.executable, "-c", RENDER_CODE], capture_output=True, text=True, env={**environment, "MUJOCO_GL": backend},
                          timeout=120)
    assert done.returncode == 0, done.stderr
    module, shape, dtype, spread = done.stdout.split(" ", 1)[0], *done.stdout.split(" ", 1)[1].rsplit(" ", 2)
    assert module == f"mujoco.{backend}" and shape == "(48, 64, 3)" and dtype == "uint8"
    assert float(spread) > 5  # a picture, not a blank
    assert done.stderr == ""


def test_human_rendering_without_a_display_is_one_line(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ConfigError) as caught:
        gym.make(ENV_ID, render_mode="human")
    message = str(caught.value)
    assert "\n" not in message and "no display" in message and "rgb_array" in message


# -- errors ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("options", "named"), [
    ({"trajectory": "T9"}, "trajectory"),
    ({"trajectory": "/no/such/file.json"}, "trajectory"),
    ({"trajectory": 3}, "trajectory"),
    ({"scenario": "payload+wind"}, "scenario"),
    ({"scenario": "/no/such/scenario.json"}, "scenario"),
    ({"action": "velocity"}, "action"),
    ({"action": "residual", "controller": "pid"}, "controller"),
    ({"action": "residual", "gains": "fast"}, "gains"),
    ({"action_limit_nm": -1.0}, "action_limit_nm"),
    ({"action_limit_nm": 800.0}, "action_limit_nm"),
    ({"torque_weight": math.nan}, "torque_weight"),
    ({"max_step_cost": 0}, "max_step_cost"),
    ({"random_waypoints": 0}, "random_waypoints"),
    ({"random_z_mm": (500.0, 400.0)}, "random_z_mm"),
    ({"render_mode": "vr"}, "render_mode"),
    ({"dtype": "float16"}, "dtype"),
    ({"episode_start": "middle"}, "episode_start"),
    ({"normalize_action": 1}, "normalize_action"),
    ({"randomize": {"payload.mass_kg": {"uniform": [-5, 1]}}}, "randomize"),
    ({"randomize": {"payload": 3}}, "randomize"),
    ({"render_width": 33}, "render_width"),
    ({"terminate_at_stop": "yes"}, "terminate_at_stop"),
    ({"trajectroy": "T1"}, "trajectroy"),
])
def test_bad_options_are_one_line_config_errors(options, named):
    with pytest.raises(ConfigError) as caught:
        DeltaTrackingEnv(**options)
    message = str(caught.value)
    assert "\n" not in message and named in message and ENV_ID in message


def test_bad_reset_options_and_actions_are_one_line_config_errors():
    env = DeltaTrackingEnv()
    with pytest.raises(ConfigError, match="unknown reset option"):
        env.reset(options={"scenario": "noise"})
    with pytest.raises(ConfigError, match="option trajectory"):
        env.reset(options={"trajectory": "T7"})
    env.reset(options={"trajectory": "T3"})
    assert env.config.trajectory.name.startswith("T3")
    with pytest.raises(ConfigError, match="three torques"):
        env.step(np.zeros(2))
    for action in (["a", "b", "c"], None, {"x": 1}, np.zeros(3, dtype=complex)):  # numpy's casting errors, in the env's words
        with pytest.raises(ConfigError, match="an action is three numbers"):
            env.step(action)


def test_the_examples_of_docs_gym_md_run(capsys):
    """Every Python block of docs/gym.md, as a user would paste it."""
    document = (Path(__file__).resolve().parent.parent / "docs" / "gym.md").read_text()
    blocks = [block.split("```", 1)[0] for block in document.split("```python\n")[1:]]
    assert len(blocks) == 3
    for block in blocks:
        exec(compile(block, "docs/gym.md", "exec"), {})
    printed = capsys.readouterr().out
    assert "FOPID through the actions:" in printed and "mean reward" in printed
