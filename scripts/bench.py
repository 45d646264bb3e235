"""Speed and memory of deltasim, as ratios against raw MuJoCo stepping of the same model.

Prints:
1. raw physics: mj_step of the delta model (steps/s, simulated s per wall s), with and without
   the 10 kg payload;
2. one closed-loop run (default T1, FOPID) without a log, with the MCAP log written in the loop's
   process, and with it written by a forked child (`deltasim.runlog`, what `deltasim run` does
   where a core is free): real-time factor and the cost per control step of everything that is
   not physics, as a multiple of the physics;
3. the parts: controller (outer loop) alone, log writing alone, what handing the log to a child
   costs the loop, per step;
4. peak resident memory;
5. whole processes side by side: ``deltasim run --traj T3 --ctrl fopid --quiet`` against a fresh
   Python that loads the same model (the plant's default model folder) and calls ``mj_step`` for
   the same number of control steps, and their ratio (wall time, best of --process-repeat);
6. with --batch: the wall time of the full default robustness batch (24 runs);
7. campaign throughput: lockstep batches of --lockstep-samples noise samples of T1 (FOPID), in
   us per run-step against raw mj_step, with 1 and 2 threads, and runs per core-second against one
   `simulate` per run without a log and against the `deltasim batch` path (log and metrics);
8. a user's controller and the Gymnasium environment (issue 11), per control step: the loop
   around a trivial plug-in (``tests/plugins/controllers.py:Constant``, the holding torque) next
   to raw physics; ``env.step`` of ``deltasim/DeltaTracking-v0`` with a constant torque action
   against that loop step, and with a zero residual on the built-in FOPID against the loop step
   of ``simulate`` with the FOPID (aim <= 2x). Each pair is measured alternately, best kept.
   Needs the rl extra (skipped without gymnasium);
9. the plant as a native FMU (``deltasim export-fmu``; FMPy from the ``[fmi]`` extra): a 1 ms
   communication step through FMPy (doStep alone, and getReal + setReal + doStep) against raw
   mj_step of the same model, measured alternately in the same run (aim <= 1.3x); and the
   host-side FOPID loop over --traj through FMPy against the same loop on `DeltaPlant.step`;
   skipped without FMPy or a C compiler (--no-fmu skips it, --only-fmu runs only it);
10. with --dask: the overhead of Dask distributed (a LocalCluster, `deltasim.executors.DaskExecutor`)
    against a bare process pool (`ProcessExecutor`) with the same number of worker processes, on
    the same campaign tasks (T1 x FOPID/IOPID x --dask-samples samples in chunks of
    --dask-chunk), side by side; engines started and warmed up outside the timing.
11. with --campaign: the wall time of ``deltasim campaign examples/campaigns/throughput.toml``
    (1000 samples x 2 controllers on T1) as a process, against its physics floor.
12. with --live (or --only-live): the loop with the log written by its child (as ``deltasim run``),
    without and with ``--live`` (no client; a Foxglove WebSocket client in another process
    subscribed to every channel), per control step against raw mj_step measured before and after,
    alternated --live-repeat times (needs the live extra).
13. motor sizing by inverse dynamics (``deltasim torques``, `deltasim.inverse_dynamics`): the
    shoulder torques along --traj at 1 ms (MuJoCo's coefficients at knots every 20 mm of travel,
    and MuJoCo at every sample), real-time factor and cost per 1 ms of motion as a fraction of one
    raw mj_step, the two measured alternately (best of --torques-repeat); the motion's sampling
    (the joint reference) and the analytic model's torques apart. --only-torques: this section alone.
14. with --only-replay: reading a long log (a run of --replay-s seconds, written first): the whole
    log in memory (`read_run`, what ``replay --info`` and ``--metrics`` did) against its summary
    and index alone (`read_log_summary`, ``--info``) and a chunk-at-a-time pass
    (`indexes_from_log_file`, ``--metrics``); wall time per logged step against raw mj_step, and
    the peak resident memory of a fresh process doing each.
15. the vector environment (``gymnasium.make_vec("deltasim/DeltaTracking-v0", num_envs=N)``, the
    rl extra) per env-step against raw mj_step and the batch's own rollout, measured in turn:
    N = --vector-envs (64) on one thread and on two, against the single env (``DeltaTrackingEnv``
    and through ``gymnasium.make``'s wrappers) and the loop step it wraps, with the built-in FOPID
    under a zero residual on T1's segments (the registered defaults), and with random trajectories
    (their resets included). ``--only-env`` runs sections 8 and 15 alone.

Usage: python scripts/bench.py [--traj T1] [--ctrl fopid] [--repeat 3] [--process-repeat 5] [--batch] [--jobs 2] [--env-repeat 5] [--no-fmu] [--only-fmu]
                               [--dask] [--dask-samples 16] [--dask-chunk 4] [--dask-repeat 3] [--only-dask] [--campaign]
                               [--live] [--only-live] [--live-repeat 3] [--only-torques] [--torques-repeat 7] [--only-replay] [--replay-s 120]
                               [--only-env] [--vector-envs 64] [--vector-repeat 3]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np

from deltasim.names import Controller, DerivativeInput, GainsPreset, TrajectoryName


def raw_physics(payload_kg: float, steps: int) -> float:
    """Seconds per mj_step of the model held by its static torque near home.

    The constant-torque equilibrium is unstable (the robot drifts away after a few seconds), so
    the robot is put back at home every 500 steps (0.5 s, drift < 0.01 mm) outside the timing;
    the states are then like those of a tracking run (loops closed, one Newton iteration).
    """
    from deltasim.plant import DeltaPlant

    plant = DeltaPlant(payload_kg=payload_kg)
    hold = plant.holding_torque_nm(np.array([0.0, 0.0, 0.36]))
    m, d = plant.model, plant.data
    elapsed, done = 0.0, 0
    while done < steps:
        plant.reset()
        d.ctrl[:] = hold
        start = time.perf_counter()
        for _ in range(500):
            mujoco.mj_step(m, d)
        elapsed += time.perf_counter() - start
        done += 500
    return elapsed / done


def closed_loop(traj: str, ctrl: str, log: bool, repeat: int, log_in_child: bool | None = None) -> tuple[float, float, int, float]:
    """(best wall seconds, best loop-only seconds, steps, simulated seconds) of one run (its log
    written in this process or by a forked child, `deltasim.runlog`, as `log_in_child` says)."""
    from deltasim.simulate import RunConfig, simulate
    from deltasim.trajectory import named_trajectory

    config = RunConfig(trajectory=named_trajectory(traj), controller=ctrl)
    best, best_loop = np.inf, np.inf
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeat):
            start = time.perf_counter()
            result = simulate(config, log_path=Path(tmp) / "bench.mcap" if log else None, log_in_child=log_in_child)
            best = min(best, time.perf_counter() - start)
            best_loop = min(best_loop, result.loop_wall_time_s)
    return best, best_loop, result.steps, float(result.series["time_s"][-1])


def controller_cost(ctrl: str, steps: int) -> float:
    """Seconds per call of the outer-loop controller (FOPID/IOPID) with the paper's gains."""
    from deltasim.control.gains import load_gains, make_controller

    fopid = ctrl == Controller.FOPID
    c = make_controller(ctrl, load_gains(ctrl, GainsPreset.PAPER), dt_s=0.001, **({"derivative_input": DerivativeInput.RATE} if fopid else {}))
    rng = np.random.default_rng(0)
    e = rng.normal(0, 1e-4, (steps, 3))
    start = time.perf_counter()
    zero = np.zeros(3)
    for k in range(steps):
        c.acceleration(e[k], e[k], zero)
    return (time.perf_counter() - start) / steps


def lockstep_section(physics_s: float, samples: int) -> None:
    """Section 7: campaign throughput. Lockstep batches (noise samples of T1 with the FOPID) in µs
    per run-step against raw mj_step, and runs per core-second against one `simulate` per run
    without a log and against the `deltasim batch` path (a run with its MCAP log and metrics)."""
    from deltasim.lockstep import run_single, run_summaries
    from deltasim.scenarios import compose
    from deltasim.simulate import RunConfig, simulate
    from deltasim.trajectory import named_trajectory

    trajectory = named_trajectory("T1")
    configs = [RunConfig(trajectory, "fopid", scenario=compose("noise"), seed=s) for s in range(samples)]
    steps = int(math.ceil(trajectory.duration_s / 1e-3 - 1e-9)) + 1
    print(f"\n7. campaign throughput: {samples} noise samples of T1 with fopid ({steps} steps each)")
    rates = {}
    for threads in (1, 2):
        start = time.perf_counter()
        run_summaries(configs, threads=threads)
        wall = time.perf_counter() - start
        per_run_step = wall / (samples * steps)
        rates[threads] = samples / (wall * threads)
        print(f"   lockstep, {threads} thread(s)   {per_run_step * 1e6:6.2f} us of wall per run-step = {per_run_step * threads / physics_s:4.2f}x "
              f"physics per core (aim <= 1.25x); {rates[threads]:5.2f} runs per core-second")
    few = configs[: max(2, samples // 16)]
    start = time.perf_counter()
    for c in few:
        run_single(c)
    single = len(few) / (time.perf_counter() - start)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        for i, c in enumerate(few):
            simulate(c, log_path=Path(tmp) / f"{i}.mcap", log_in_child=False)  # as a batch's workers log: one core each
        logged = len(few) / (time.perf_counter() - start)
    best = max(rates.values())
    print(f"   single runs without a log  {single:5.2f} runs per core-second; lockstep {best / single:4.2f}x that (aim >= 1.5x)")
    print(f"   batch path (MCAP log each) {logged:5.2f} runs per core-second; lockstep {best / logged:4.2f}x that (aim >= 3x)")


def logging_cost(steps: int) -> float:
    """Seconds per step of `RunLogWriter.write_steps` in blocks of 100 (three messages a step,
    zstd chunks), as the loop calls it."""
    from deltasim.logs import RunLogWriter
    from deltasim.record import StepRecord

    rng = np.random.default_rng(0)
    record = StepRecord.allocate(np.arange(steps) * 1e-3)
    for name, values in record.items():
        if name != "time_s":
            values[:] = rng.normal(size=values.shape)
    with tempfile.TemporaryDirectory() as tmp:
        writer = RunLogWriter(Path(tmp) / "bench.mcap", {"bench": True})
        start = time.perf_counter()
        for k in range(0, steps, 100):
            writer.write_steps(record.rows(k, min(k + 100, steps)))
        writer.close()
        return (time.perf_counter() - start) / steps


PROCESS_TRAJECTORY, PROCESS_CONTROLLER = TrajectoryName.T3.value, Controller.FOPID.value

# A fresh interpreter doing nothing but the physics of a run: import mujoco, load the model, hold
# the robot near home with its static torque (put back every 500 steps, as in section 1) and step.
RAW_PROCESS = """
import json, sys
import mujoco
scene, steps, qpos, hold = sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3]), json.loads(sys.argv[4])
m = mujoco.MjModel.from_xml_path(scene)
d = mujoco.MjData(m)
motors = [m.actuator(f"motor{i}").id for i in (1, 2, 3)]
for k in range(steps):
    if k % 500 == 0:
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos
        mujoco.mj_forward(m, d)
        d.ctrl[motors] = hold
    mujoco.mj_step(m, d)
"""


def best_wall_s(argv: list[str], repeat: int) -> float:
    """Best wall time of `repeat` runs of a command (stdout and stderr discarded; must succeed)."""
    best = math.inf
    for _ in range(repeat):
        start = time.perf_counter()
        subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        best = min(best, time.perf_counter() - start)
    return best


def whole_processes(repeat: int) -> tuple[float, float, float, int]:
    """(deltasim run process, raw-physics process, empty interpreter) best wall seconds, and the steps.

    deltasim's modules are byte-compiled first, as ``pip install`` does: an editable install run
    with PYTHONDONTWRITEBYTECODE (set on some machines, this one included) would otherwise compile
    every module from source at each start, about 0.1 s that an installed deltasim never pays.
    """
    import compileall

    import deltasim

    compileall.compile_dir(str(Path(deltasim.__file__).parent), quiet=1)
    from deltasim.plant import DeltaPlant
    from deltasim.resources import model_dir
    from deltasim.simulate import CONTROL_PERIOD_S
    from deltasim.trajectory import named_trajectory

    duration_s = named_trajectory(PROCESS_TRAJECTORY).duration_s
    steps = int(math.ceil(duration_s / CONTROL_PERIOD_S - 1e-9)) + 1  # the run's grid, t = 0 to the end
    plant = DeltaPlant()
    hold = plant.holding_torque_nm(np.array([0.0, 0.0, 0.36]))  # leaves the plant at rest at home
    scene = model_dir() / "scene.xml"  # the model DeltaPlant loads when given none
    console = Path(sys.executable).with_name("deltasim")
    front = [str(console)] if console.exists() else [sys.executable, "-m", "deltasim.cli"]
    raw = [sys.executable, "-c", RAW_PROCESS, str(scene), str(steps), json.dumps(plant.data.qpos.tolist()), json.dumps(hold.tolist())]
    run_s = raw_s = empty_s = math.inf
    with tempfile.TemporaryDirectory() as tmp:
        run = front + ["run", "--traj", PROCESS_TRAJECTORY, "--ctrl", PROCESS_CONTROLLER, "--quiet", "--out", tmp]
        for _ in range(repeat):  # in turn, so that the machine's drift reaches both alike
            run_s = min(run_s, best_wall_s(run, 1))
            raw_s = min(raw_s, best_wall_s(raw, 1))
            empty_s = min(empty_s, best_wall_s([sys.executable, "-c", "pass"], 1))
    return run_s, raw_s, empty_s, steps


# A near-rest trajectory of 0.405 s (406 steps): the robot held at home by its static torque drifts
# < 0.01 mm in that time (section 1), so a trivial controller's run stays off the stops.
HOLD_WAYPOINTS_M = ((0.0, 0.0, 0.360), (0.0, 0.0, 0.3601))
CONSTANT_PLUGIN = Path(__file__).resolve().parent.parent / "tests" / "plugins" / "controllers.py"


def alternate(repeat: int, *measures) -> list[float]:
    """Best per-step seconds of each measurement (each returns (seconds, steps)), taken in turn so
    that the machine's load drifts over all of them alike."""
    best = [math.inf] * len(measures)
    for _ in range(repeat):
        for i, measure in enumerate(measures):
            seconds, steps = measure()
            best[i] = min(best[i], seconds / steps)
    return best


def env_episodes(env, action, episodes: int) -> tuple[float, int]:
    """Seconds spent in env.step over `episodes` whole episodes under a fixed action, and the steps."""
    elapsed, steps = 0.0, 0
    for _ in range(episodes):
        env.reset(seed=0)
        step = env.step
        start = time.perf_counter()
        done = False
        while not done:
            _, _, terminated, truncated, _ = step(action)
            done = terminated or truncated
            steps += 1
        elapsed += time.perf_counter() - start
    return elapsed, steps


def loop_runs(config, runs: int) -> tuple[float, int]:
    """Loop-only seconds of `runs` simulate calls (no log), and the steps."""
    from deltasim.simulate import simulate

    elapsed, steps = 0.0, 0
    for _ in range(runs):
        result = simulate(config)
        elapsed += result.loop_wall_time_s
        steps += result.steps
    return elapsed, steps


def user_controller_and_env(repeat: int) -> None:
    """Section 8: the loop around a trivial user controller, and env.step, per control step.

    Raw physics is measured again here, in turn with the rest, so that every ratio compares
    measurements taken under the same load."""
    from deltasim.plant import DeltaPlant
    from deltasim.simulate import RunConfig
    from deltasim.trajectory import TrajectorySpec, named_trajectory

    hold = TrajectorySpec("hold", HOLD_WAYPOINTS_M)
    holding = DeltaPlant().holding_torque_nm(np.array(HOLD_WAYPOINTS_M[0]))
    runs = 20  # 20 x 406 steps per measurement
    constant = RunConfig(hold, f"{CONSTANT_PLUGIN}:Constant", controller_args=json.dumps({"torque_nm": holding.tolist()}))
    print(f"\n8. your controller and the Gymnasium environment, per control step (best of {repeat}, measured in turn)")
    try:
        import gymnasium

        from deltasim.envs import DeltaTrackingEnv
    except ImportError:
        physics, trivial = alternate(repeat, lambda: (raw_physics(0.0, 8000) * 8000, 8000), lambda: loop_runs(constant, runs))
        print(f"   loop around a constant plug-in {trivial * 1e6:6.1f} us = {trivial / physics:4.2f}x physics "
              f"(adds {(trivial - physics) * 1e6:5.1f} us); env.step skipped: no gymnasium (pip install 'deltasim[rl]')")
        return
    env = DeltaTrackingEnv(trajectory=hold, normalize_action=False)  # torques in N·m
    physics, trivial, env_constant = alternate(repeat, lambda: (raw_physics(0.0, 8000) * 8000, 8000), lambda: loop_runs(constant, runs),
                                               lambda: env_episodes(env, holding, runs))
    print(f"   physics (mj_step)                             {physics * 1e6:6.1f} us  1.00x")
    print(f"   loop around a constant plug-in (Constant)     {trivial * 1e6:6.1f} us  {trivial / physics:4.2f}x physics: "
          f"the loop adds {(trivial - physics) * 1e6:5.1f} us = {(trivial - physics) / physics:4.2f}x physics")
    print(f"   env.step, the same constant as torque action  {env_constant * 1e6:6.1f} us  {env_constant / physics:4.2f}x physics, "
          f"{env_constant / trivial:4.2f}x that loop step (aim <= 2x)")
    fopid = RunConfig(named_trajectory(TrajectoryName.T1), Controller.FOPID.value)
    residual = DeltaTrackingEnv(trajectory=TrajectoryName.T1.value, action="residual", episode_start="start")  # all of T1
    made = gymnasium.make("deltasim/DeltaTracking-v0", trajectory=TrajectoryName.T1.value, action="residual", episode_start="start")
    zero = np.zeros(3)
    loop_fopid, env_fopid, env_made = alternate(repeat, lambda: loop_runs(fopid, 1), lambda: env_episodes(residual, zero, 1),
                                                lambda: env_episodes(made, zero, 1))
    print(f"   loop step, T1 with the built-in FOPID         {loop_fopid * 1e6:6.1f} us  {loop_fopid / physics:4.2f}x physics")
    print(f"   env.step, T1, zero residual on that FOPID     {env_fopid * 1e6:6.1f} us  {env_fopid / physics:4.2f}x physics, "
          f"{env_fopid / loop_fopid:4.2f}x the loop step (aim <= 2x)")
    print(f"   the same through gymnasium.make's wrappers    {env_made * 1e6:6.1f} us  {env_made / loop_fopid:4.2f}x the loop step")


def _vector_steps(vec, steps: int) -> tuple[float, int]:
    """Seconds of `steps` vector-env steps under zero actions (autoresets included), and the env-steps."""
    zero = np.zeros(vec.action_space.shape, dtype=vec.action_space.dtype)
    step = vec.step
    start = time.perf_counter()
    for _ in range(steps):
        step(zero)
    return time.perf_counter() - start, steps * vec.num_envs


def _single_steps(env, steps: int, sample: bool = False) -> tuple[float, int]:
    """Seconds of `steps` single-env steps under zero actions (or `action_space.sample()`), resets outside the timing."""
    zero = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)
    elapsed, done = 0.0, 0
    env.reset(seed=done)
    while done < steps:
        start = time.perf_counter()
        for _ in range(500):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample() * 0.0 if sample else zero)
            done += 1
            if terminated or truncated:
                break
        elapsed += time.perf_counter() - start
        if terminated or truncated:
            env.reset()
    return elapsed, done


def _rollout_steps(n: int, steps: int) -> tuple[float, int]:
    """Seconds of `steps` PlantBatch steps of n robots at rest near home (the batch's physics floor)."""
    from deltasim.geometry import PAPER_GEOMETRY
    from deltasim.plant import PlantBatch, PlantVariant

    plants = PlantBatch(PAPER_GEOMETRY, None, [PlantVariant()] * n, 1)
    hold = np.tile(plants.base.holding_torque_nm(np.array([0.0, 0.0, 0.36])), (n, 1))
    elapsed = 0.0
    for _ in range(steps // 250):
        plants.reset(np.array([0.0, 0.0, 0.36]))
        start = time.perf_counter()
        for _ in range(250):
            plants.step(hold)
        elapsed += time.perf_counter() - start
    return elapsed, (steps // 250) * 250 * n


def vector_env_section(n: int, repeat: int) -> None:
    """Section 12: the vector env against raw physics, its rollout, the single env and the loop step."""
    try:
        import gymnasium

        import deltasim.envs  # noqa: F401  (registers the id)
        from deltasim.envs import DeltaTrackingEnv
    except ImportError:
        print("\n15. the vector environment: skipped (pip install 'deltasim[rl]')")
        return
    from deltasim.simulate import RunConfig
    from deltasim.trajectory import named_trajectory

    env_id = "deltasim/DeltaTracking-v0"
    options = dict(action="residual")  # the registered defaults otherwise: T1's segments, 3 s episodes
    one = gymnasium.make_vec(env_id, num_envs=n, threads=1, **options)
    two = gymnasium.make_vec(env_id, num_envs=n, threads=2, **options)
    randoms = gymnasium.make_vec(env_id, num_envs=n, threads=1, trajectory="random", **options)
    for vec in (one, two, randoms):
        vec.reset(seed=0)
    single = DeltaTrackingEnv(**options)
    made = gymnasium.make(env_id, **options)
    vector_steps = 300  # x n env-steps per measurement
    fopid = RunConfig(named_trajectory(TrajectoryName.T1), Controller.FOPID.value)
    measures = {
        "physics": lambda: (raw_physics(0.0, 5000) * 5000, 5000),
        "rollout": lambda: _rollout_steps(n, 500),
        "vector 1": lambda: _vector_steps(one, vector_steps),
        "vector 2": lambda: _vector_steps(two, vector_steps),
        "vector random": lambda: _vector_steps(randoms, 3 * vector_steps),
        "single": lambda: _single_steps(single, 5000),
        "made": lambda: _single_steps(made, 5000),
        "made sampled": lambda: _single_steps(made, 2000, sample=True),
        "loop": lambda: loop_runs(fopid, 1),
    }
    # In turn, each measurement between two of raw physics: the ratios are taken against the physics
    # measured just before and after it (the machine's load drifts within seconds), per round.
    samples: dict[str, list[float]] = {name: [] for name in measures}
    ratios: dict[str, list[float]] = {name: [] for name in measures}
    physics_of = measures.pop("physics")
    for _ in range(repeat):
        before = physics_of()
        for name, measure in measures.items():
            seconds, steps = measure()
            after = physics_of()
            physics_now = 0.5 * (before[0] / before[1] + after[0] / after[1])
            samples[name].append(seconds / steps)
            ratios[name].append(seconds / steps / physics_now)
            samples["physics"].append(physics_now)
            before = after
    best = {name: min(values) for name, values in samples.items()}

    def span(name: str) -> str:
        values = sorted(ratios[name])
        return f"{values[0]:4.2f}-{values[-1]:4.2f}x physics (median {values[len(values) // 2]:4.2f}x)"

    def us(name: str) -> str:
        return f"{best[name] * 1e6:6.2f} us"

    ratio_to = {name: sorted(a / b for a, b in zip(samples[name], samples[other])) for name, other in
                (("made", "loop"), ("single", "loop"))}
    speedup = sorted(a / b for a, b in zip(samples["single"], samples["vector 1"]))
    speedup2 = sorted(a / b for a, b in zip(samples["single"], samples["vector 2"]))
    print(f"\n15. the vector environment, N = {n}, zero residual on the built-in FOPID, T1's segments (per env-step; "
          f"ratios to the raw physics measured just before and after, over {repeat} rounds: the machine is shared)")
    print(f"   physics (mj_step)                                    {us('physics')} (fastest)")
    print(f"   PlantBatch rollout of {n} (the physics of the batch)   {us('rollout')}  {span('rollout')}")
    print(f"   vector env, 1 thread                                 {us('vector 1')}  {span('vector 1')} (aim <= 1.5x), "
          f"{1 / best['vector 1']:6.0f} env-steps/s")
    print(f"   vector env, 2 threads (wall)                         {us('vector 2')}  {1 / best['vector 2']:6.0f} env-steps/s at best, "
          f"{1 / max(samples['vector 2']):6.0f} at worst (aim >= 25000 on two cores)")
    print(f"   vector env, random trajectories (resets included)    {us('vector random')}  {span('vector random')}")
    print(f"   single env (DeltaTrackingEnv.step)                   {us('single')}  {span('single')}")
    print(f"   vector env against the single env                    {speedup[0]:5.2f}-{speedup[-1]:5.2f}x its steps/s on 1 thread, "
          f"{speedup2[0]:5.2f}-{speedup2[-1]:5.2f}x on 2 (aim >= 10x)")
    print(f"   single env through gymnasium.make                    {us('made')}  {ratio_to['made'][0]:4.2f}-{ratio_to['made'][-1]:4.2f}x "
          f"the loop step it wraps (aim <= 1.5x; the env alone {ratio_to['single'][0]:4.2f}-{ratio_to['single'][-1]:4.2f}x)")
    print(f"   the same, action_space.sample() each step            {us('made sampled')}  (Gymnasium's Box.sample is the difference)")
    print(f"   the loop step it wraps (simulate, T1, FOPID)         {us('loop')}  {span('loop')}")
    for vec in (one, two, randoms):
        vec.close()


def _fopid(step_s: float, reference):
    from deltasim.control.ctc import ComputedTorque
    from deltasim.control.gains import load_gains, make_controller
    from deltasim.dynamics import load_parameters
    from deltasim.geometry import PAPER_GEOMETRY

    ctc = ComputedTorque(make_controller(Controller.FOPID, load_gains(Controller.FOPID, GainsPreset.PAPER), dt_s=step_s,
                                         derivative_input=DerivativeInput.RATE), load_parameters("authors"), PAPER_GEOMETRY)
    ctc.prepare(reference)
    ctc.reset()
    return ctc


def fmu_costs(traj: str, repeat: int, blocks: int = 10, block: int = 500) -> dict[str, list[float]]:
    """Seconds per 1 ms step, one value per round (`repeat` rounds of `blocks` blocks of `block`
    steps; within a block the measures run one after the other, so that the load of a shared
    machine weighs on all of them alike):

    * ``raw``: a Python loop of mj_step on `DeltaPlant`'s model, held by its static torque near home
      (as `raw_physics`; put back at home before each block, outside the timing);
    * ``do_step``: the FMU through FMPy, ``doStep`` alone with the same torque held (put back at
      its saved start state before each block, outside the timing);
    * ``exchange``: ``getReal`` of the joint state, ``setReal`` of the torques, ``doStep``;
    * ``exchange_ctypes``: the same three calls into the library FMPy loaded, through ctypes with
      the arrays built once (as a C host calls an FMU: without FMPy's per-call wrapping);
    * ``direct_fopid`` and ``fmpy_fopid``: the host-side FOPID loop over `traj` driving
      `DeltaPlant.step`, and driving the FMU through FMPy (once per round).
    """
    import ctypes

    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    from deltasim.fmu.build import export_fmu
    from deltasim.fmu.variables import ALPHA, ALPHA_DOT, TORQUE
    from deltasim.plant import DeltaPlant
    from deltasim.trajectory import joint_reference, named_trajectory

    rounds: dict[str, list[float]] = {k: [] for k in ("raw", "do_step", "exchange", "exchange_ctypes", "direct_fopid", "fmpy_fopid")}
    plant = DeltaPlant()
    hold_array = plant.holding_torque_nm(np.array([0.0, 0.0, 0.36]))
    hold = hold_array.tolist()
    reference = joint_reference(named_trajectory(traj), plant.kinematics, dt_s=0.001)
    n, start = len(reference), reference.position_m[0]
    t_s = reference.t_s.tolist()
    with tempfile.TemporaryDirectory() as tmp:
        fmu_path = export_fmu(Path(tmp) / "delta.fmu").path
        description = read_model_description(str(fmu_path))
        vr = {v.name: v.valueReference for v in description.modelVariables}
        unzipped = extract(str(fmu_path), unzipdir=str(Path(tmp) / "unzipped"))
        outputs, inputs = [vr[n] for n in (*ALPHA, *ALPHA_DOT)], [vr[n] for n in TORQUE]

        def instance(start_mm: list[float] | None = None) -> FMU2Slave:
            fmu = FMU2Slave(guid=description.guid, unzipDirectory=unzipped, modelIdentifier=description.coSimulation.modelIdentifier,
                            instanceName="bench")
            fmu.instantiate()
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            if start_mm is not None:
                fmu.setReal([vr[f"start_position[{i}]"] for i in (1, 2, 3)], start_mm)
            fmu.exitInitializationMode()
            return fmu

        fmu = instance()
        fmu.setReal(inputs, hold)
        saved = fmu.getFMUState()
        get_real, set_real, do_step = fmu.getReal, fmu.setReal, fmu.doStep
        c_get, c_set, c_step = fmu.dll.fmi2GetReal, fmu.dll.fmi2SetReal, fmu.dll.fmi2DoStep
        c_step.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
        c_out, c_in = (ctypes.c_uint * 6)(*outputs), (ctypes.c_uint * 3)(*inputs)
        c_values, c_torque, component = (ctypes.c_double * 6)(), (ctypes.c_double * 3)(*hold), fmu.component
        m, d = plant.model, plant.data
        steps = range(block)
        for _ in range(repeat):
            spent = dict.fromkeys(("raw", "do_step", "exchange", "exchange_ctypes"), 0.0)
            for _ in range(blocks):
                plant.reset()
                d.ctrl[:] = hold_array
                t0 = time.perf_counter()
                for _ in steps:
                    mujoco.mj_step(m, d)
                spent["raw"] += time.perf_counter() - t0
                fmu.setFMUState(saved)
                t0 = time.perf_counter()
                for k in steps:
                    do_step(k * 0.001, 0.001)
                spent["do_step"] += time.perf_counter() - t0
                fmu.setFMUState(saved)
                t0 = time.perf_counter()
                for k in steps:
                    get_real(outputs)
                    set_real(inputs, hold)
                    do_step(k * 0.001, 0.001)
                spent["exchange"] += time.perf_counter() - t0
                fmu.setFMUState(saved)
                t0 = time.perf_counter()
                for k in steps:
                    c_get(component, c_out, 6, c_values)
                    c_set(component, c_in, 3, c_torque)
                    if c_step(component, k * 0.001, 0.001, 1):
                        raise RuntimeError("the FMU refused a step")
                spent["exchange_ctypes"] += time.perf_counter() - t0
            for key, value in spent.items():
                rounds[key].append(value / (blocks * block))
            direct, ctc = DeltaPlant(), _fopid(0.001, reference)
            direct.reset(start)
            t0 = time.perf_counter()
            for k in range(n):
                direct.step(ctc.torque_at(k, direct.alpha_view, direct.alpha_dot_view))
            rounds["direct_fopid"].append((time.perf_counter() - t0) / n)
            loop, ctc = instance((start * 1e3).tolist()), _fopid(0.001, reference)
            t0 = time.perf_counter()
            for k in range(n):
                y = np.array(loop.getReal(outputs))
                loop.setReal(inputs, ctc.torque_at(k, y[:3], y[3:]).tolist())
                loop.doStep(currentCommunicationPoint=t_s[k], communicationStepSize=0.001)
            rounds["fmpy_fopid"].append((time.perf_counter() - t0) / n)
            loop.terminate()
            loop.freeInstance()
        fmu.freeFMUState(saved)
        fmu.terminate()
        fmu.freeInstance()
    return rounds


def fmu_section(traj: str, repeat: int) -> None:
    """Print section 9: the native FMU's 1 ms step through FMPy against raw mj_step, same run."""
    try:
        import fmpy  # noqa: F401
    except ImportError:
        print("\n9. the FMU: skipped (pip install 'deltasim[fmi]')")
        return
    from deltasim.errors import ConfigError

    try:
        rounds = fmu_costs(traj, repeat)
    except ConfigError as exc:
        print(f"\n9. the FMU: skipped ({exc})")
        return
    print(f"\n9. the plant as a native FMU through FMPy, per 1 ms communication step ({repeat} rounds of 10 x 500 steps, the measures "
          "alternated per block: best round, range; ratios per round against that round's raw mj_step)")
    raw = rounds["raw"]
    label = {"raw": "raw mj_step (Python loop)", "do_step": "FMPy doStep alone", "exchange": "FMPy getReal + setReal + doStep", "exchange_ctypes": "the same, ctypes calls (no FMPy wrapping)",
             "direct_fopid": f"{traj} FOPID on the host, DeltaPlant.step", "fmpy_fopid": f"{traj} FOPID on the host, through FMPy"}
    for key, values in rounds.items():
        ratios = [v / r for v, r in zip(values, raw)]
        print(f"   {label[key]:<40} {min(values) * 1e6:6.1f} us ({min(values) * 1e6:.1f}-{max(values) * 1e6:.1f}); "
              f"{min(ratios):4.2f}-{max(ratios):4.2f}x raw" + ("  (aim <= 1.3x)" if key == "exchange" else ""))
    fopid = [f / d for f, d in zip(rounds["fmpy_fopid"], rounds["direct_fopid"])]
    print(f"   the FOPID loop through FMPy costs {min(fopid):4.2f}-{max(fopid):4.2f}x the same loop on DeltaPlant.step")


# -- 11. the 1000-sample x 2-controller T1 campaign -----------------------------------------------------
def raw_physics_on_cores(workers: int, steps: int = 20000) -> float:
    """Seconds per mj_step (section 1's measure) with `workers` processes stepping at once, as the
    campaign's workers do: the mean of the processes' own figures."""
    code = f"import sys; sys.path.insert(0, {str(Path(__file__).resolve().parent)!r}); import bench; print(bench.raw_physics(0.0, {steps}))"
    processes = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True) for _ in range(workers)]
    return float(np.mean([float(p.communicate()[0]) for p in processes]))


def campaign_wall_time(workers: int) -> None:
    """Section 11: `deltasim campaign examples/campaigns/throughput.toml` as a process, its wall time
    against the physics floor: its run-steps times raw mj_step, spread over the workers. The machine's
    speed drifts by tens of percent within minutes, so raw mj_step is measured on the same number of
    cores just before and just after the campaign, and the floor is given for both."""
    from deltasim.trajectory import named_trajectory

    spec = Path(__file__).resolve().parent.parent / "examples" / "campaigns" / "throughput.toml"
    steps = (int(math.ceil(named_trajectory("T1").duration_s / 1e-3 - 1e-9)) + 1) * 2000
    console = Path(sys.executable).with_name("deltasim")
    before = raw_physics_on_cores(workers)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        subprocess.run([str(console), "campaign", str(spec), "--out", str(Path(tmp) / "c"), "--workers", str(workers)],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - start
        session = json.loads((Path(tmp) / "c" / "campaign.json").read_text())["sessions"][-1]
    after = raw_physics_on_cores(workers)
    print(f"\n11. the 1000-sample x 2-controller T1 campaign (examples/campaigns/throughput.toml, {steps / 1e6:.1f} M run-steps, {workers} workers)")
    print(f"   {wall / 60:5.2f} min wall (aim <= 6 min), of which tasks {session['wall_time_s'] / 60:5.2f} min")
    for label, physics_s in (("before", before), ("after", after)):
        floor = steps * physics_s / workers
        print(f"   raw mj_step on {workers} cores {label:6s} {physics_s * 1e6:5.2f} us: physics floor {floor / 60:5.2f} min, ratio {wall / floor:4.2f} (aim <= 1.4)")
    per_run_step = session["task_cpu_time_s"] / steps
    print(f"   the tasks' CPU time: {per_run_step * 1e6:5.2f} us per run-step = {per_run_step / (0.5 * (before + after)):4.2f}x raw mj_step "
          "(set-up, lockstep Python and physics; the floor's ratio without the start, the report and idle cores)")


# -- 10. Dask overhead against a bare process pool ----------------------------------------------------
def _campaign_tasks(samples: int, chunk: int):
    """The tasks of a T1 x FOPID/IOPID campaign over the paper_claims parameters (what `deltasim campaign` runs)."""
    from deltasim.campaign.run import plan_tasks
    from deltasim.campaign.spec import parse_spec

    spec = parse_spec({"campaign": {"samples": samples, "seed": 1, "trajectories": ["T1"], "chunk_size": chunk},
                       "parameters": {"payload": {"mass_kg": {"uniform": [0, 10]}}, "noise": {"position_deg": {"uniform": [0, 0.5]}},
                                      "delay": {"steps": {"choice": [0, 1, 2]}}, "mismatch": {"inertia_scale": {"uniform": [0.8, 1.2]}}}})
    return plan_tasks(spec)


def _timed_map(executor, tasks) -> tuple[float, float]:
    """(wall seconds of the whole map, CPU seconds the worker processes spent in the tasks)."""
    from deltasim.campaign.run import run_chunk

    start = time.perf_counter()
    results = list(executor.map_unordered(run_chunk, tasks))
    assert sum(len(r.rows) for r in results) == sum(len(t.samples) for t in tasks)
    return time.perf_counter() - start, sum(r.cpu_time_s for r in results)


def dask_overhead(workers: int, samples: int, chunk: int, repeat: int) -> dict:
    """Best wall seconds of the same campaign tasks on a process pool and on a LocalCluster, each
    started and warmed up (one task per worker) before the timing; engines alternate per repeat."""
    from deltasim.executors import DaskExecutor, ProcessExecutor

    tasks = _campaign_tasks(samples, chunk)
    warm = _campaign_tasks(workers, 1)[:workers]
    # Dask's nanny starts its workers with one BLAS/OpenMP thread each (distributed.nanny.pre-spawn-environ);
    # give the pool's workers the same, or the comparison measures thread oversubscription, not the engine.
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(name, "1")
    start = time.perf_counter()
    pool = ProcessExecutor(workers)
    _timed_map(pool, warm)
    pool_start = time.perf_counter() - start
    start = time.perf_counter()
    dask = DaskExecutor(workers=workers)
    _timed_map(dask, warm)
    dask_start = time.perf_counter() - start
    best = {"pool": math.inf, "dask": math.inf}
    cpu = {"pool": math.inf, "dask": math.inf}
    empty = {}
    try:
        for i in range(repeat):
            for name in (("pool", "dask") if i % 2 == 0 else ("dask", "pool")):
                wall, spent = _timed_map(pool if name == "pool" else dask, tasks)
                best[name], cpu[name] = min(best[name], wall), min(cpu[name], spent)
        for name, engine in (("pool", pool), ("dask", dask)):  # the per-task cost alone: tasks that do nothing
            start = time.perf_counter()
            assert len(list(engine.map_unordered(abs, range(EMPTY_TASKS)))) == EMPTY_TASKS
            empty[name] = (time.perf_counter() - start) / EMPTY_TASKS
    finally:
        pool.close()
        dask.close()
    return {"tasks": len(tasks), "runs": sum(len(t.samples) for t in tasks), "pool_s": best["pool"], "dask_s": best["dask"],
            "pool_start_s": pool_start, "dask_start_s": dask_start, "pool_task_s": empty["pool"], "dask_task_s": empty["dask"],
            "task_s": best["pool"] * workers / len(tasks), "pool_cpu_s": cpu["pool"], "dask_cpu_s": cpu["dask"]}


EMPTY_TASKS = 500


def print_dask_overhead(workers: int, samples: int, chunk: int, repeat: int) -> None:
    r = dask_overhead(workers, samples, chunk, repeat)
    overhead = r["dask_s"] / r["pool_s"] - 1
    print(f"\n10. Dask distributed against a bare process pool, {workers} worker processes, the same {r['tasks']} campaign tasks "
          f"({r['runs']} T1 runs in chunks of {chunk}; best of {repeat}, engines alternating)")
    print(f"   process pool (ProcessExecutor)   {r['pool_s']:7.2f} s   {r['runs'] / r['pool_s']:5.2f} runs/s   (start + warm-up {r['pool_start_s']:.1f} s)")
    print(f"   Dask LocalCluster (DaskExecutor) {r['dask_s']:7.2f} s   {r['runs'] / r['dask_s']:5.2f} runs/s   (start + warm-up {r['dask_start_s']:.1f} s)")
    print(f"   Dask overhead {100 * overhead:+.1f} % of the pool's wall time (target <= 5 %; on a shared machine the noise is larger)")
    print(f"   CPU seconds inside the tasks (process time of the worker, all its threads; best of {repeat}): pool {r['pool_cpu_s']:.1f} s, "
          f"Dask {r['dask_cpu_s']:.1f} s ({100 * (r['dask_cpu_s'] / r['pool_cpu_s'] - 1):+.1f} %: the worker's own threads, heartbeats, profiler)")
    print(f"   per task alone ({EMPTY_TASKS} empty tasks): pool {r['pool_task_s'] * 1e3:.2f} ms, Dask {r['dask_task_s'] * 1e3:.2f} ms; "
          f"a task here is {r['task_s']:.1f} s of work, so Dask's own cost is {100 * r['dask_task_s'] / r['task_s']:.3f} % of it")


# A Foxglove WebSocket client in its own process (so it takes no GIL from the loop measured): it
# subscribes to every channel advertised, says "subscribed" once it has all seven, counts the
# messages until the server closes, and prints the count.
_LIVE_CLIENT = r"""
import asyncio, json, sys, websockets
async def main(url):
    while True:
        try:
            ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None, max_queue=None)
            break
        except OSError:
            await asyncio.sleep(0.02)
    count, subscriptions = 0, 0
    async with ws:
        try:
            async for message in ws:
                if isinstance(message, str):
                    document = json.loads(message)
                    if document["op"] == "advertise":
                        new = [{"id": subscriptions + i + 1, "channelId": c["id"]} for i, c in enumerate(document["channels"])]
                        subscriptions += len(new)
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                        if subscriptions >= 7:
                            print("subscribed", flush=True)
                elif message[0] == 1:
                    count += 1
        except websockets.exceptions.ConnectionClosed:
            pass
    print(count, flush=True)
asyncio.run(main(sys.argv[1]))
"""


def live_loop(traj: str, ctrl: str, mode: str) -> tuple[float, int, int]:
    """(loop seconds per step, steps, messages a client received) of one run with its log in a
    child: `mode` "off" (no live stream), "no client" or "client" (one subscribed to everything)."""
    import socket

    from deltasim.live import LiveAddress, LiveStream
    from deltasim.simulate import RunConfig, simulate
    from deltasim.trajectory import named_trajectory

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    client, received = None, 0
    if mode == "client":
        client = subprocess.Popen([sys.executable, "-c", _LIVE_CLIENT, f"ws://127.0.0.1:{port}"], stdout=subprocess.PIPE, text=True)
    waited: list[bool] = []

    def first_block(fraction: float) -> None:  # the client subscribes during the first block (outside the comparison's point)
        if client is not None and not waited:
            waited.append(client.stdout.readline().strip() == "subscribed")

    with tempfile.TemporaryDirectory() as tmp:
        result = simulate(RunConfig(trajectory=named_trajectory(traj), controller=ctrl), log_path=Path(tmp) / "bench.mcap",
                          log_in_child=True, progress=first_block, live=None if mode == "off" else LiveStream(LiveAddress("127.0.0.1", port)))
    if client is not None:
        received = int(client.communicate(timeout=60)[0].strip() or 0)
    return result.loop_wall_time_s / result.steps, result.steps, received


def live_section(traj: str, ctrl: str, repeat: int) -> None:
    import importlib.util

    if importlib.util.find_spec("foxglove") is None:  # not imported here: the log's child starts the server
        print("\n12. live streaming: skipped (pip install 'deltasim[live]')")
        return
    modes = ("off", "no client", "client")
    ratios: dict[str, list[float]] = {m: [] for m in modes}
    costs: dict[str, list[float]] = {m: [] for m in modes}
    physics_us, messages = [], []
    steps = 0
    for _ in range(repeat):
        for mode in modes:
            physics = raw_physics(0.0, 5000)  # just before each run: the machine's load drifts
            per_step, steps, received = live_loop(traj, ctrl, mode)
            physics_us.append(physics * 1e6)
            costs[mode].append(per_step)
            ratios[mode].append(per_step / physics)
            if mode == "client":
                messages.append(received)
    print(f"\n12. live streaming to Foxglove ({traj}, {ctrl}, log in a child; the loop alone, {repeat} alternated runs each, "
          f"each against raw mj_step measured just before it: {min(physics_us):.1f}-{max(physics_us):.1f} us)")
    for mode in modes:
        label = {"off": "no --live", "no client": "--live, no client", "client": "--live, 1 client, all channels"}[mode]
        r, c = ratios[mode], costs[mode]
        print(f"   {label:32s} {float(np.median(r)):4.2f}x raw mj_step (median; range {min(r):.2f}-{max(r):.2f}), "
              f"{min(c) * 1e6:6.1f}-{max(c) * 1e6:.1f} us/step")
    print(f"   the client received {min(messages)}-{max(messages)} messages of a {steps}-step run (3 per step + /tf + latched)")


def torques_section(traj: str, repeat: int) -> None:
    """Section 13: the inverse dynamics of `deltasim torques` against raw mj_step, measured in turn."""
    from deltasim.inverse_dynamics import KNOT_SPACING_M, physical_model_torques, shoulder_torques
    from deltasim.plant import DeltaPlant
    from deltasim.trajectory import joint_reference, named_trajectory

    plant = DeltaPlant()
    spec = named_trajectory(traj)
    reference = joint_reference(spec, plant.kinematics)
    shoulder_torques(plant, reference)  # first call: imports (scipy.interpolate), caches
    steps = len(reference)

    def timed(function) -> float:
        start = time.perf_counter()
        function()
        return time.perf_counter() - start

    measured = {"physics": [], "knots": [], "exact": [], "reference": [], "model": []}
    for _ in range(repeat):
        measured["physics"].append(raw_physics(0.0, 5000))
        measured["knots"].append(timed(lambda: shoulder_torques(plant, reference)))
        measured["physics"].append(raw_physics(0.0, 5000))
        measured["exact"].append(timed(lambda: shoulder_torques(plant, reference, 0.0)))
        measured["reference"].append(timed(lambda: joint_reference(spec, plant.kinematics)))
        measured["model"].append(timed(lambda: physical_model_torques(plant, reference)))
    physics = min(measured["physics"])
    duration = spec.duration_s
    print(f"\n13. motor sizing by inverse dynamics, {traj} at 1 ms ({steps} samples, {duration:.2f} s of motion; best of {repeat}, "
          f"measured in turn with raw mj_step {physics * 1e6:.1f} us, range {min(measured['physics']) * 1e6:.1f}-"
          f"{max(measured['physics']) * 1e6:.1f})")
    for label, key in ((f"MuJoCo at knots every {KNOT_SPACING_M * 1e3:g} mm (the default)", "knots"), ("MuJoCo at every sample (--exact)", "exact")):
        best, worst = min(measured[key]), max(measured[key])
        per_ms = best / steps
        print(f"   {label:44s} {best * 1e3:7.1f} ms (worst {worst * 1e3:.1f}) = {duration / best:6.0f}x real time (worst {duration / worst:.0f}x); "
              f"{per_ms * 1e6:5.2f} us per 1 ms of motion = {per_ms / physics:5.3f} raw mj_step "
              f"(1000x real time is 1 us = {1e-6 / physics:5.3f} raw mj_step here)")
    print(f"   the motion's sampling (joint reference)       {min(measured['reference']) * 1e3:7.1f} ms; "
          f"the analytic model's torques {min(measured['model']) * 1e3:.1f} ms")


_REPLAY_OPERATIONS = {
    "read_run (the whole log)": "read_run(PATH)",
    "indexes_from_log(read_run)": "indexes_from_log(read_run(PATH))",
    "read_log_summary (--info)": "read_log_summary(PATH)",
    "indexes_from_log_file (--metrics)": "indexes_from_log_file(PATH)",
}
"""Timed after ``from deltasim.logs import read_log_summary, read_run`` and ``from deltasim.metrics import
indexes_from_log, indexes_from_log_file`` (the imports' memory is in the peak, their time is not)."""


def replay_section(seconds: float) -> None:
    """Section 14: the cost of reading a long log, whole against summary-only and streamed."""
    physics = raw_physics(0.0, 20000)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        legs = max(2, int(seconds / 1.05))  # each 100 mm leg at 100 mm/s with its blends lasts about 1.05 s
        corners = [[0, 0, 460], [60, 0, 460], [0, 60, 420], [0, 0, 360]]
        trajectory = {"name": "long", "waypoints_mm": [[0, 0, 360]] + [corners[i % 4] for i in range(legs)], "speed_mm_s": 100,
                      "blend_s": 0.2}
        (folder / "long.json").write_text(json.dumps(trajectory))
        started = time.perf_counter()
        subprocess.run([sys.executable, "-m", "deltasim.cli", "run", "--traj", str(folder / "long.json"), "--out", str(folder),
                        "--quiet"], check=True, stdout=subprocess.DEVNULL)
        log = folder / "long_fopid.mcap"
        from deltasim.logs import read_log_summary

        steps = len(read_log_summary(log))
        print(f"\n14. reading a long log: {steps * 1e-3:.0f} s run ({steps} steps, {log.stat().st_size / 2**20:.0f} MiB; written in "
              f"{time.perf_counter() - started:.0f} s); each operation in a fresh process, wall time inside it")
        for label, code in _REPLAY_OPERATIONS.items():
            probe = ("import resource, time\nfrom deltasim.logs import read_log_summary, read_run\n"
                     "from deltasim.metrics import indexes_from_log, indexes_from_log_file\n"
                     "t = time.perf_counter()\n" + code.replace("PATH", repr(str(log)))
                     + "\nprint(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)")
            out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True).stdout.split()
            wall_s, rss_mb = float(out[-2]), float(out[-1])
            print(f"   {label:36s} {wall_s:7.2f} s = {wall_s / steps / physics:6.3f}x physics per logged step, "
                  f"peak resident memory {rss_mb:7.0f} MB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--traj", default=TrajectoryName.T1.value)
    parser.add_argument("--ctrl", default=Controller.FOPID.value, choices=Controller.values())
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--process-repeat", type=int, default=5, help="runs of each whole process in section 5 (best kept)")
    parser.add_argument("--batch", action="store_true", help="also time the full default batch")
    parser.add_argument("--lockstep-samples", type=int, default=64, help="runs per lockstep batch in section 7 (default %(default)s)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--env-repeat", type=int, default=5, help="alternated measurements of each pair in section 8 (best kept)")
    parser.add_argument("--no-fmu", action="store_true", help="skip section 9 (the FMU)")
    parser.add_argument("--dask", action="store_true", help="also measure Dask's overhead against a process pool (section 10)")
    parser.add_argument("--campaign", action="store_true", help="also run the 1000-sample x 2-controller T1 campaign (section 11, ~5 min)")
    parser.add_argument("--only-fmu", action="store_true", help="only section 9")
    parser.add_argument("--only-dask", action="store_true", help="only section 10")
    parser.add_argument("--only-campaign", action="store_true", help="only section 11")
    parser.add_argument("--dask-samples", type=int, default=16, help="samples of the section-10 campaign (x 2 controllers)")
    parser.add_argument("--dask-chunk", type=int, default=4, help="samples per task in section 10")
    parser.add_argument("--dask-repeat", type=int, default=3)
    parser.add_argument("--live", action="store_true", help="also measure the loop with --live (section 12)")
    parser.add_argument("--only-live", action="store_true", help="only section 12")
    parser.add_argument("--live-repeat", type=int, default=3, help="alternated runs of each case in section 12")
    parser.add_argument("--only-torques", action="store_true", help="only section 13 (motor sizing by inverse dynamics)")
    parser.add_argument("--torques-repeat", type=int, default=7, help="alternated measurements in section 13 (best kept)")
    parser.add_argument("--only-replay", action="store_true", help="only section 14 (reading a long log)")
    parser.add_argument("--replay-s", type=float, default=120.0, help="length of the section-14 run, s (default %(default)s)")
    parser.add_argument("--only-env", action="store_true", help="only sections 8 and 15 (the environments)")
    parser.add_argument("--vector-envs", type=int, default=64, help="robots in the section-15 vector env (default %(default)s)")
    parser.add_argument("--vector-repeat", type=int, default=3, help="alternated measurements in section 15 (best and worst shown)")
    args = parser.parse_args()
    if args.only_live:
        live_section(args.traj, args.ctrl, max(1, args.live_repeat))
        return
    if args.only_torques:
        torques_section(args.traj, max(1, args.torques_repeat))
        return
    if args.only_fmu:
        fmu_section(args.traj, args.repeat)
        return
    if args.only_replay:
        replay_section(args.replay_s)
        return
    if args.only_env:
        user_controller_and_env(max(1, args.env_repeat))
        vector_env_section(args.vector_envs, max(1, args.vector_repeat))
        return
    if args.only_dask:
        print_dask_overhead(args.jobs, args.dask_samples, args.dask_chunk, args.dask_repeat)
        return
    if args.only_campaign:
        campaign_wall_time(args.jobs)
        return

    from deltasim.plant import DeltaPlant

    TIMESTEP_S = DeltaPlant().control_period_s
    print(f"deltasim benchmark: mujoco {mujoco.__version__}, numpy {np.__version__}, {os.cpu_count()} cores, timestep {TIMESTEP_S * 1e3:g} ms")
    physics = raw_physics(0.0, 20000)
    physics_payload = raw_physics(10.0, 20000)
    print("\n1. raw MuJoCo stepping (27 dof, 6 connect constraints, Newton)")
    for label, cost in (("no payload", physics), ("10 kg payload", physics_payload)):
        print(f"   {label:14s} {cost * 1e6:6.1f} us/step  {1 / cost:8.0f} steps/s  {TIMESTEP_S / cost:6.1f}x real time")

    print(f"\n2. closed loop, {args.traj} with {args.ctrl} (best of {args.repeat}; includes set-up: model load, reference, CTC terms)")
    rows = {}
    for label, log, in_child in (("no log", False, None), ("log in-process", True, False), ("log in a child", True, True)):
        wall, loop, steps, sim_s = closed_loop(args.traj, args.ctrl, log, args.repeat, in_child)
        per_step = loop / steps
        rows[label] = per_step
        print(f"   {label:14s} whole run {wall:6.3f} s for {sim_s:.2f} s simulated = {sim_s / wall:5.1f}x real time "
              f"(set-up {wall - loop:5.3f} s); loop alone {sim_s / loop:5.1f}x real time, "
              f"{per_step * 1e6:5.1f} us/step = {per_step / physics:4.2f}x physics, of which "
              f"controller+logging+loop {(per_step - physics) / physics:4.2f}x physics")

    print("\n3. parts, per control step")
    c = controller_cost(args.ctrl, 20000)
    w = logging_cost(20000)
    print(f"   physics (mj_step)        {physics * 1e6:6.1f} us  1.00x")
    print(f"   controller ({args.ctrl})      {c * 1e6:6.1f} us  {c / physics:4.2f}x physics")
    print(f"   log write (3 messages)   {w * 1e6:6.1f} us  {w / physics:4.2f}x physics (in-process; the child's work otherwise)")
    print(f"   log handed to a child    {(rows['log in a child'] - rows['no log']) * 1e6:6.1f} us  "
          f"{(rows['log in a child'] - rows['no log']) / physics:4.2f}x physics (what it costs the loop, section 2)")
    rest = rows["log in-process"] - physics - c - w
    print(f"   rest (CTC law, sensors, checks, Foxglove /tf) {rest * 1e6:6.1f} us  {rest / physics:4.2f}x physics")

    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\n4. peak resident memory of this process: {rss_mb:.0f} MB")

    run_s, raw_s, empty_s, steps = whole_processes(max(1, args.process_repeat))
    print(f"\n5. whole processes, {PROCESS_TRAJECTORY} with {PROCESS_CONTROLLER} ({steps} steps of 1 ms; wall time, best of {max(1, args.process_repeat)})")
    print(f"   deltasim run --traj {PROCESS_TRAJECTORY} --ctrl {PROCESS_CONTROLLER} --quiet   {run_s:6.3f} s")
    print(f"   raw physics (python, import mujoco, load the model, {steps} x mj_step)   {raw_s:6.3f} s")
    print(f"   ratio {run_s / raw_s:4.2f} (aim <= 2); an empty python process takes {empty_s:5.3f} s")

    lockstep_section(physics, args.lockstep_samples)
    user_controller_and_env(max(1, args.env_repeat))
    vector_env_section(args.vector_envs, max(1, args.vector_repeat))

    if not args.no_fmu:
        fmu_section(args.traj, args.repeat)

    if args.batch:
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "deltasim.cli", "batch", "--jobs", str(args.jobs), "--out", tmp], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            wall = time.perf_counter() - start
        print(f"\n6. full default batch (3 trajectories x 2 controllers x 4 conditions = 24 runs, --jobs {args.jobs}): {wall:.1f} s wall")

    torques_section(args.traj, max(1, args.torques_repeat))
    if args.dask:
        print_dask_overhead(args.jobs, args.dask_samples, args.dask_chunk, args.dask_repeat)
    if args.campaign:
        campaign_wall_time(args.jobs)
    if args.live:
        live_section(args.traj, args.ctrl, max(1, args.live_repeat))


if __name__ == "__main__":
    main()
