"""Learn a torque residual on top of computed-torque FOPID with PPO, under an unmodelled payload and model mismatch.

The plant carries a payload the controller does not know (4 kg) and the computed-torque model is
off (inertia ×0.8, gravity and load terms ×0.9): the FOPID alone tracks random trajectories with
a joint RMSE of about 0.25° (0.02° without them). PPO (Stable-Baselines3) learns a residual
torque, added to computed torque, from what the controller measures and the reference, on
`deltasim.envs.sb3.SB3VecEnv`: 16 robots stepped by one batched physics call per step, random
trajectories, 3 s episodes, the policy acting every 10 ms (``frame_skip=10``) over the 1 kHz FOPID. The policy is then compared with the zero residual (the FOPID alone)
on held-out random trajectories (seeds never trained on)::

    pip install torch==2.13.0 'deltasim[learn]'       # a CPU PyTorch, then Stable-Baselines3
    nice python examples/rl/train_residual_ppo.py --out runs/rl_residual
    nice python examples/rl/train_residual_ppo.py --timesteps 20000 --out runs/rl_quick   # a smoke run

Writes into ``--out``: ``policy.zip`` (the PPO model), ``normalization.pkl`` (SB3's
`VecNormalize` statistics the policy needs), ``results.json`` (the learning curve, both
controllers' joint RMSE on every held-out trajectory, the wall time), ``learning_curve.png`` and
``tracking.png`` (joint errors along one held-out trajectory, before and after).
"""

from __future__ import annotations

import argparse
import io
import math
import pickle
import sys
import time
from pathlib import Path

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from deltasim.envs import DeltaTrackingEnv
from deltasim.envs.sb3 import SB3VecEnv
from deltasim.errors import DeltaSimError
from deltasim.outputs import output_folder, save_figure, write_bytes, write_json
from deltasim.scenarios import Scenario

SCENARIO = Scenario.from_dict({"name": "payload_mismatch", "payload": {"mass_kg": 4.0},
                               "mismatch": {"inertia_scale": 0.8, "gravity_scale": 0.9}})
"""The unmodelled payload and the model mismatch the residual learns to make up for."""
FRAME_SKIP = 10
"""The policy acts every 10 ms (100 Hz; the FOPID under it still runs at 1 kHz): at 1 kHz, white
exploration noise averages out before it moves the robot, and the credit of an action is spread
over a thousand steps a second."""
EPISODE_STEPS = 300
"""3 s episodes (in policy steps)."""
ENV_OPTIONS = dict(trajectory="random", action="residual", action_limit_nm=5.0, scenario=SCENARIO, frame_skip=FRAME_SKIP,
                   joint_weight=1.0, velocity_weight=0.01, torque_weight=0.0)
"""A residual of at most ±5 N·m on each motor; the reward is the joint error (deg²), with the
rate error's weight small and no torque cost, so that it scores what the RMSE measures."""
GAMMA = 0.99
"""About 1 s ahead at 100 Hz: the closed loop answers a residual over tens to hundreds of milliseconds."""
HELD_OUT_SEED = 1_000_000
"""Held-out trajectories are episodes of seeds from here on; training uses seeds 0 .. envs − 1."""


class LearningCurve(BaseCallback):
    """After every rollout: the timesteps so far and the mean return of the last `window` training episodes."""

    def __init__(self, window: int = 32):
        super().__init__()
        self.rows: list[dict[str, float]] = []
        self.window = window
        self._returns: list[float] = []

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            if "episode" in info:
                self._returns.append(float(info["episode"]["r"]))
        return True

    def _on_rollout_end(self) -> None:
        if len(self._returns) >= self.window:
            self.rows.append({"timesteps": float(self.num_timesteps), "mean_return": float(np.mean(self._returns[-self.window:])),
                              "wall_s": time.perf_counter() - self.started})

    def _on_training_start(self) -> None:
        self.started = time.perf_counter()


def evaluate(policy, normalization: VecNormalize | None, seeds: list[int], episode_steps: int | None) -> tuple[list[float], dict]:
    """Mean joint RMSE (deg, over the three joints) on the episodes of `seeds` (None policy: zero
    residual), and the error series of the first one; `episode_steps` None: whole trajectories."""
    env = DeltaTrackingEnv(**ENV_OPTIONS)
    out, series = [], {}
    for n, seed in enumerate(seeds):
        obs, _ = env.reset(seed=seed)
        steps, k = 0, 0
        while True:
            if policy is None:
                action = np.zeros(3, dtype=np.float32)
            else:
                action, _ = policy.predict(normalization.normalize_obs(obs[None]) if normalization else obs[None], deterministic=True)
                action = action[0]
            obs, _, terminated, truncated, info = env.step(action)
            steps, k = steps + 1, info["step"]
            if terminated or truncated or steps == episode_steps:
                break
        record = env.loop.record
        error = np.degrees(record.alpha_rad[:k] - record.reference_alpha_rad[:k])
        out.append(float(np.mean(np.sqrt(np.mean(error**2, axis=0)))))
        if terminated:
            raise DeltaSimError(f"held-out episode {seed} terminated: {info.get('termination')}")
        if n == 0:
            series = {"t_s": record.time_s[:k], "error_deg": error}
    return out, series


def figures(out: Path, curve: list[dict[str, float]], before: dict, after: dict, rmse_before: list[float], rmse_after: list[float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6), constrained_layout=True)
    ax.plot([r["timesteps"] for r in curve], [r["mean_return"] for r in curve], marker=".")
    ax.set(xlabel="policy steps (10 ms each)", ylabel="mean return of the last 32 episodes (3 s each)", title="PPO residual on computed-torque FOPID")
    ax.grid(alpha=0.3)
    save_figure(fig, out / "learning_curve.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(6.4, 6.0), sharex=True, constrained_layout=True)
    for j, ax in enumerate(axes):
        ax.plot(before["t_s"], before["error_deg"][:, j], label=f"FOPID alone (joint RMSE {rmse_before[0]:.3f}°)", lw=0.9)
        ax.plot(after["t_s"], after["error_deg"][:, j], label=f"FOPID + learned residual ({rmse_after[0]:.3f}°)", lw=0.9)
        ax.set_ylabel(f"α{j + 1} error (°)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(f"a held-out random trajectory (4 kg unmodelled payload, model ×0.8 / ×0.9)\n"
                 f"mean joint RMSE of {len(rmse_before)} held-out: {np.mean(rmse_before):.3f}° alone, {np.mean(rmse_after):.3f}° with the residual",
                 fontsize=10)
    save_figure(fig, out / "tracking.png", dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="runs/rl_residual", help="output folder (default %(default)s)")
    parser.add_argument("--timesteps", type=int, default=300_000, help="policy steps of training, 10 ms each (default %(default)s)")
    parser.add_argument("--envs", type=int, default=16, help="robots in the vector env (default %(default)s)")
    parser.add_argument("--held-out", type=int, default=10, help="held-out random trajectories (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the training episodes and of PPO (default %(default)s)")
    parser.add_argument("--threads", type=int, default=1, help="PyTorch threads (default %(default)s)")
    args = parser.parse_args(argv)
    try:
        out = output_folder(args.out)
    except DeltaSimError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    venv = VecNormalize(VecMonitor(SB3VecEnv(args.envs, max_episode_steps=EPISODE_STEPS, seed=args.seed, **ENV_OPTIONS)), gamma=GAMMA)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=512, n_epochs=10, learning_rate=3e-4, gamma=GAMMA, gae_lambda=0.95,
                policy_kwargs=dict(net_arch=[64, 64], log_std_init=-1.0), seed=args.seed, verbose=0, device="cpu")
    curve = LearningCurve()
    model.learn(args.timesteps, callback=curve)
    trained_s = time.perf_counter() - started
    buffer = io.BytesIO()
    model.save(buffer)
    write_bytes(out / "policy.zip", buffer.getvalue())
    venv.training = False
    write_bytes(out / "normalization.pkl", pickle.dumps(venv))

    seeds = list(range(HELD_OUT_SEED, HELD_OUT_SEED + args.held_out))
    results = {"timesteps": args.timesteps, "envs": args.envs, "seed": args.seed, "training_wall_s": trained_s, "curve": curve.rows,
               "scenario": SCENARIO.to_dict(), "held_out_seeds": seeds}
    for label, steps in (("3 s", EPISODE_STEPS), ("whole", None)):
        before, series_before = evaluate(None, None, seeds, steps)
        after, series_after = evaluate(model, venv, seeds, steps)
        results[f"rmse_joint_deg_{label.replace(' ', '')}"] = {"fopid": before, "fopid_residual": after}
        print(f"held-out ({label}): joint RMSE FOPID {np.mean(before):.4f}°, FOPID + residual {np.mean(after):.4f}° "
              f"(better on {sum(a < b for a, b in zip(after, before))} of {len(seeds)})")
        if steps is None:
            figures(out, curve.rows, series_before, series_after, before, after)
    results["wall_s"] = time.perf_counter() - started
    write_json(out / "results.json", results)
    print(f"trained {args.timesteps} steps in {trained_s:.0f} s; everything {results['wall_s']:.0f} s; wrote {out}")
    return 0 if math.isfinite(results["wall_s"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
