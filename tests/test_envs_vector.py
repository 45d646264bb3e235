"""The vector environment (`deltasim.envs.vector`) against N single environments, step by step.

The truth is the single environment: `deltasim.simulate`'s own loop (mj_step, the loop's sensors,
actuators and recorder), which `tests/test_envs.py` checks against ``deltasim run``. The vector
env steps the same episodes with `mujoco.rollout` and the lockstep loop's vectorised banks.

Tolerances: the plants differ in the solver's warm start (rollout is given this step's
acceleration from the velocity change, not MuJoCo's own) and the outer loop's matmul is over
3N channels instead of 3: `tests/test_lockstep.py` bounds the campaign's indexes at 1e-9
relative (observed 1e-12 to 2e-10). Here states and observations (float64 spaces) agree to
`STATE_ABS` = 1e-9 (rad, rad/s, m; observed 1e-12 to 2e-12 over 1000-1500 steps), rewards to 1e-9 relative
(plus 1e-12 absolute), the episode's indexes to 1e-8 relative; terminated, truncated, reasons
and episode draws exactly.
"""

from __future__ import annotations

import copy
import pickle
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="the rl extra (gymnasium) is not installed: pip install 'deltasim[rl]'")

from deltasim.envs import ENV_ID, DeltaTrackingEnv, DeltaTrackingVectorEnv  # noqa: E402
from deltasim.errors import ConfigError  # noqa: E402

STATE_ABS = 1e-9
REWARD_REL = 1e-9
INDEX_REL = 1e-8

RANDOMIZED = {"payload.mass_kg": {"uniform": [0.5, 6.0]}, "friction.viscous_nms": {"uniform": [0.0, 0.05]},
              "mismatch.inertia_scale": {"uniform": [0.8, 1.2]}, "mismatch.gravity_scale": {"normal": [1.0, 0.05]},
              "delay.steps": {"choice": [0, 1, 2]}, "noise.position_deg": {"uniform": [0.0, 0.3]}}
"""Every kind of randomisation the issue names: payload, friction, noise, delay, model mismatch."""


def lockstep(vec, singles, actions, steps: int, check_infos: bool = True):
    """Step `vec` and the single envs (gym.make's, so with TimeLimit) with the same actions; the
    singles reset the step after they end (Gymnasium's NEXT_STEP). Returns the number of episode ends."""
    n = len(singles)
    pending = np.zeros(n, dtype=bool)
    ends = 0
    for step in range(steps):
        act = actions(step)
        vobs, vrew, vterm, vtrunc, vinfo = vec.step(act)
        for i, env in enumerate(singles):
            if pending[i]:
                obs, info = env.reset()
                reward, terminated, truncated = 0.0, False, False
                assert vinfo["episode"][i] == info["episode"] and vinfo["trajectory"][i] == info["trajectory"]
                assert vinfo["noise_seed"][i] == info["noise_seed"]
            else:
                obs, reward, terminated, truncated, info = env.step(act[i])
            np.testing.assert_allclose(vobs[i], obs, rtol=0, atol=STATE_ABS, err_msg=f"step {step}, env {i}")
            assert vrew[i] == pytest.approx(reward, rel=REWARD_REL, abs=1e-12), (step, i)
            assert (vterm[i], vtrunc[i]) == (terminated, truncated), (step, i, info)
            if check_infos and (terminated or truncated):
                if "termination" in info:
                    assert vinfo["termination"][i] == info["termination"]
                if "indexes" in info:  # the env's own end (TimeLimit's carries none)
                    for name, by_signal in info["indexes"].items():
                        for signal, value in by_signal.items():
                            assert vinfo["indexes"][name][signal][i] == pytest.approx(value, rel=INDEX_REL), (name, signal)
                    assert {j: t for j, t in info["mechanical_stops"].items()} == {
                        j: vinfo["mechanical_stops"][j][i] for j in vinfo.get("mechanical_stops", {}) if not j.startswith("_")
                        and vinfo["mechanical_stops"]["_" + j][i]}
            pending[i] = terminated or truncated
            ends += int(terminated or truncated)
    return ends


def test_make_vec_gives_deltasims_vector_env():
    vec = gym.make_vec(ENV_ID, num_envs=3)
    assert isinstance(vec, DeltaTrackingVectorEnv) and vec.num_envs == 3
    assert gym.spec(ENV_ID).vector_entry_point == "deltasim.envs.vector:DeltaTrackingVectorEnv"
    # Gymnasium 1.x vector envs reset the step after an episode ends unless told otherwise.
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP == gym.vector.SyncVectorEnv([lambda: DeltaTrackingEnv()]).autoreset_mode
    assert vec.limit == gym.spec(ENV_ID).max_episode_steps == 3000
    single = gym.make(ENV_ID)
    assert vec.single_observation_space == single.observation_space and vec.single_action_space == single.action_space
    obs, info = vec.reset(seed=0)
    assert obs.shape == (3, 25) and obs.dtype == np.float32 and vec.observation_space.contains(obs)
    assert list(info["episode"]) == [0, 0, 0] and info["_episode"].all()


def test_one_env_is_the_single_env_step_by_step():
    options = dict(action="residual", scenario="noise", dtype="float64")
    single = gym.make(ENV_ID, max_episode_steps=700, **options)
    vec = gym.make_vec(ENV_ID, num_envs=1, max_episode_steps=700, **options)
    single.reset(seed=5)
    vec.reset(seed=5)
    rng = np.random.default_rng(1)
    assert lockstep(vec, [single], lambda step: rng.uniform(-0.2, 0.2, (1, 3)), 1500) == 2


@pytest.mark.slow(20)
def test_eight_envs_are_eight_single_envs_with_their_seeds():
    """Randomised payload, friction, mismatch, delay and noise, segments of T2, 400-step episodes:
    several autoresets of every env."""
    options = dict(trajectory="T2", action="residual", scenario="noise", randomize=RANDOMIZED, dtype="float64")
    singles = [gym.make(ENV_ID, max_episode_steps=400, **options) for _ in range(8)]
    vec = gym.make_vec(ENV_ID, num_envs=8, max_episode_steps=400, **options)
    for i, env in enumerate(singles):
        env.reset(seed=40 + i)
    vec.reset(seed=40)
    draws = {tuple(sorted(e.randomized.items())) for e in vec.episodes}
    assert len(draws) == 8  # every env its own scenario
    rng = np.random.default_rng(2)
    assert lockstep(vec, singles, lambda step: rng.uniform(-0.3, 0.3, (8, 3)), 1300) >= 24


def test_terminations_are_the_single_envs():
    """Torque actions: a constant lift (mechanical stops), a push that opens the loops, a NaN."""
    options = dict(trajectory="T1", episode_start="start", normalize_action=False, dtype="float64")
    singles = [gym.make(ENV_ID, **options) for _ in range(3)]
    vec = gym.make_vec(ENV_ID, num_envs=3, **options)
    for i, env in enumerate(singles):
        env.reset(seed=i)
    vec.reset(seed=0)
    pushes = np.array([[5.0, 5.0, 5.0], [-50.0, -50.0, -50.0], [0.0, 0.0, 0.0]])

    def actions(step):
        a = pushes.copy()
        if step == 3:
            a[2, 1] = np.nan
        return a

    assert lockstep(vec, singles, actions, 1000) >= 3


def test_same_step_and_disabled_autoreset():
    options = dict(trajectory="T3", max_episode_steps=50, dtype="float64")
    next_step = gym.make_vec(ENV_ID, num_envs=2, **options)
    same_step = gym.make_vec(ENV_ID, num_envs=2, autoreset_mode="SameStep", **options)
    disabled = gym.make_vec(ENV_ID, num_envs=2, autoreset_mode=gym.vector.AutoresetMode.DISABLED, **options)
    for vec in (next_step, same_step, disabled):
        vec.reset(seed=9)
    zero = np.zeros((2, 3))
    for _ in range(49):
        for vec in (next_step, same_step, disabled):
            vec.step(zero)
    last, *_ = next_step.step(zero)
    obs, _, _, truncated, info = same_step.step(zero)
    assert truncated.all() and info["_final_obs"].all()
    np.testing.assert_array_equal(np.stack(info["final_obs"]), last)
    assert "indexes" in info["final_info"] and list(info["episode"]) == [1, 1]
    first, *_ = next_step.step(zero)  # the reset step
    np.testing.assert_array_equal(obs, first)
    disabled.step(zero)
    with pytest.raises(gym.error.ResetNeeded):
        disabled.step(zero)
    obs, info = disabled.reset(options={"reset_mask": np.array([True, False])})
    assert info["_episode"].tolist() == [True, False]


def test_episodes_draw_what_campaign_samples_draw():
    """Episode i of seed s randomises as sample i of a campaign of seed s with the same distributions."""
    from deltasim.campaign.sampling import draw_samples
    from deltasim.campaign.spec import parse_spec

    vec = gym.make_vec(ENV_ID, num_envs=2, trajectory="T2", max_episode_steps=20, randomize=RANDOMIZED)
    vec.reset(seed=77)
    drawn = [dict(vec.episodes[0].randomized)]
    for _ in range(20 * 3 + 2):
        vec.step(np.zeros((2, 3)))
        if vec.episodes[0].index == len(drawn):
            drawn.append(dict(vec.episodes[0].randomized))
    nested: dict = {}
    for key, value in RANDOMIZED.items():
        effect, _, name = key.partition(".")
        nested.setdefault(effect, {})[name] = value
    spec = parse_spec({"campaign": {"samples": len(drawn), "seed": 77, "trajectories": ["T2"]},
                       "scenario": {"presets": []}, "parameters": nested})
    samples = draw_samples(spec)
    assert len(drawn) >= 3
    for episode, sample in zip(drawn, samples):
        assert episode == sample.values
    assert vec.episodes[1].randomized != drawn[0]  # env 1 is seed 78


def test_bad_vector_options_are_one_line_config_errors():
    for kwargs in ({"num_envs": 0}, {"max_episode_steps": 0}, {"autoreset_mode": "Sometimes"}, {"threads": 0},
                   {"render_mode": "rgb_array"}, {"randomize": {"payload.mass_kg": {"uniform": [5, 1]}}},
                   {"randomize": {"wind.speed": 1}}):
        with pytest.raises(ConfigError) as caught:
            DeltaTrackingVectorEnv(**{"num_envs": 2, **kwargs})
        assert "\n" not in str(caught.value) and ENV_ID in str(caught.value)
    vec = DeltaTrackingVectorEnv(2)
    with pytest.raises(gym.error.ResetNeeded):
        vec.step(np.zeros((2, 3)))
    vec.reset(seed=0)
    with pytest.raises(ConfigError, match="shape"):
        vec.step(np.zeros(3))
    with pytest.raises(ConfigError, match="actions are numbers"):
        vec.step("abc")
    *_, terminated, _, _ = vec.step(np.array([[np.inf, 0.0, 0.0], [0.0, 0.0, 0.0]]))  # ends as NaN would, not clipped
    assert terminated.tolist() == [True, False]
    with pytest.raises(ConfigError, match=r"need 7\.8 GiB of episode tables"):  # refused before numpy is asked for the memory
        DeltaTrackingVectorEnv(10_000, max_episode_steps=3000)


# -- copies -------------------------------------------------------------------------------------------
MAX_PICKLE_BYTES = 20_000
"""A pickled environment is its options and its seeding (about 1 kB); its models (0.1-5 MB each)
and episode tables are rebuilt."""


@pytest.mark.parametrize("make", [lambda: gym.make(ENV_ID, trajectory="random", scenario="payload+noise").unwrapped,
                                  lambda: gym.make_vec(ENV_ID, num_envs=4, trajectory="random", randomize=RANDOMIZED)],
                         ids=["env", "vector env"])
def test_environments_pickle_and_copy_small_and_go_on_with_the_same_episodes(make):
    env = make()
    env.reset(seed=3)
    blob = pickle.dumps(env)
    assert len(blob) < MAX_PICKLE_BYTES
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        clones = [pickle.loads(blob), copy.deepcopy(env)]
    expected, _ = env.reset()
    for clone in clones:
        obs, _ = clone.reset()  # the next episode of the same seeding
        np.testing.assert_array_equal(obs, expected)


# -- Stable-Baselines3 ---------------------------------------------------------------------------------
def test_sb3_drives_the_vector_env_through_its_vecenv_adapter():
    """SB3's PPO learns a few hundred steps on the adapter; the adapter's dones and terminal
    observations are the vector env's SAME_STEP ones (SB3's own autoreset convention)."""
    pytest.importorskip("stable_baselines3", reason="Stable-Baselines3 is not installed (the learn extra: pip install torch==2.13.0 'deltasim[learn]')")
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from deltasim.envs.sb3 import SB3VecEnv

    options = dict(trajectory="T3", action="residual", max_episode_steps=60)
    venv = SB3VecEnv(3, seed=4, **options)
    twin = gym.make_vec(ENV_ID, num_envs=3, autoreset_mode="SameStep", **options)
    obs = venv.reset()
    np.testing.assert_array_equal(obs, twin.reset(seed=4)[0])
    actions = np.full((3, 3), 0.1, dtype=np.float32)
    for _ in range(70):
        venv.step_async(actions)
        obs, rewards, dones, infos = venv.step_wait()
        twin_obs, twin_rewards, terminated, truncated, twin_info = twin.step(actions)
        np.testing.assert_array_equal(obs, twin_obs)
        np.testing.assert_array_equal(rewards, twin_rewards.astype(np.float32))
        np.testing.assert_array_equal(dones, terminated | truncated)
        for i in np.flatnonzero(dones):
            np.testing.assert_array_equal(infos[i]["terminal_observation"], twin_info["final_obs"][i])
            assert infos[i]["TimeLimit.truncated"] and "indexes" in infos[i]
    model = PPO("MlpPolicy", VecNormalize(VecMonitor(SB3VecEnv(4, seed=0, **options))), n_steps=32, batch_size=64, n_epochs=1,
                seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps == 256


def test_frame_skip_holds_the_action_and_sums_the_rewards():
    """frame_skip = 5 (Gymnasium MuJoCo's name): one step is five control periods under the same
    action, as five single-env steps; the step limit counts steps; an env that ends within a step waits."""
    options = dict(trajectory="T2", action="residual", dtype="float64", frame_skip=5, randomize={"delay.steps": {"choice": [0, 1]}})
    singles = [gym.make(ENV_ID, max_episode_steps=90, **options) for _ in range(3)]
    vec = gym.make_vec(ENV_ID, num_envs=3, max_episode_steps=90, **options)
    for i, env in enumerate(singles):
        env.reset(seed=i)
    vec.reset(seed=0)
    rng = np.random.default_rng(3)
    assert lockstep(vec, singles, lambda step: rng.uniform(-0.2, 0.2, (3, 3)), 200) >= 6
    assert vec.episodes[0] is not None and vec._k[0] % 5 == 0

    plain = DeltaTrackingEnv(trajectory="T3", episode_start="start", dtype="float64")
    skipping = DeltaTrackingEnv(trajectory="T3", episode_start="start", dtype="float64", frame_skip=5)
    plain.reset(seed=1)
    skipping.reset(seed=1)
    action = np.array([0.01, -0.02, 0.0])
    steps = [plain.step(action) for _ in range(5)]
    obs, reward, _, _, info = skipping.step(action)
    assert reward == pytest.approx(sum(s[1] for s in steps), rel=1e-15) and info["step"] == 5
    np.testing.assert_array_equal(obs, steps[-1][0])
