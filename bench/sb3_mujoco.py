#!/usr/bin/env python3
"""Stable-Baselines3 PPO or SAC on gymnasium Hopper-v5 or Walker2d-v5 for a fixed
env-step budget: the peer of `polyc up --env hopper|walker2d [--beta 0 | --algo sac]
--max-env-steps N`.

PPO (`--algo ppo`, the default): SB3's PPO defaults (n_steps 2048, batch 64, n_epochs
10, gamma 0.99, gae_lambda 0.95, clip 0.2, lr 3e-4, ent_coef 0, [64, 64] tanh, log_std
0), which polyc's MuJoCo training defaults copy (cli/src/defaults.rs), on one env, so
one update trains on 2048 transitions as polyc's does. Observations are normalised with
running statistics (VecNormalize, observations only), as polyc's learner does
(`normalize_obs`); `--no-normalize` turns that off.

SAC (`--algo sac`): SB3 2.9's SAC defaults as they are (buffer 1e6, learning_starts 100,
batch 256, lr 3e-4, tau 0.005, gamma 0.99, train_freq 1, one gradient step, entropy
coefficient learned from 1, [256, 256] ReLU), printed in the JSON line as the installed
SB3 has them, on one env. No VecNormalize: polyc's SAC does not normalise observations
either (learner/src/sac.rs), and a replay buffer would hold observations normalised with
statistics that have drifted since; the zoo's MuJoCo SAC entries use none.

At the end the deterministic policy (the mean action) runs --heldout-episodes episodes,
env i reset with seed 7_000_000_000 + seed * 1000 + i, and the script prints one JSON
line: mean and std of their returns, env steps, wall time.

`--curve FILE.csv` adds a learning curve (for bench/curves.py): every --curve-every env
steps, and once more at the end, the deterministic policy runs --curve-episodes episodes
on an env of its own, episode i reset with seed 6_000_000_000 + seed * 1000 + i (the same
episodes every time, none of them held out), PPO's observations normalised with the
training statistics as they are then, not updated by the evaluation. Rows
`env_steps,mean_return` go to FILE.csv.part, flushed one by one so a long run can be
watched; the file is renamed to FILE.csv only when the run ends, so a killed run never
leaves a short curve under the name bench/curves.py globs for. The curve's evaluation
time is left out of `train_wall_s` (it is `curve_wall_s`).

Run with a venv that has stable-baselines3, gymnasium[mujoco]==1.4.0 and mujoco==3.17.0:
  /tmp/sb3-venv/bin/python bench/sb3_mujoco.py --env Hopper-v5 --seed 0 --max-steps 300000
  /tmp/sb3-venv/bin/python bench/sb3_mujoco.py --env Hopper-v5 --algo sac --seed 0 \\
      --max-steps 1000000 --curve bench/results/sb3-hopper-sac-s0.csv
"""

from __future__ import annotations

import argparse
import json
import os
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

HELDOUT_SEED = 7_000_000_000
CURVE_SEED = 6_000_000_000


def run_episodes(env, model, normalize, episodes: int, seed0: int) -> list[float]:
    """Returns of the deterministic policy, episode i reset with seed seed0 + i."""
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed0 + i)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(normalize(obs), deterministic=True)
            obs, r, term, trunc, _ = env.step(action)
            total += float(r)
            done = term or trunc
        returns.append(total)
    return returns


class Curve(BaseCallback):
    """Evaluates every `every` env steps while SB3 trains, writing one row each.

    SB3 calls `_on_step` after every env step of collection (PPO: inside a rollout, whose
    policy is the one the rollout started with; SAC: between gradient steps), and one
    env steps once per call, so the rows fall on exact multiples of `every`.
    """

    def __init__(self, path: str, every: int, episodes: int, seed0: int, env_id, normalize):
        super().__init__()
        self.path, self.part = path, path + ".part"
        self.every, self.episodes, self.seed0 = every, episodes, seed0
        self.env = gym.make(env_id)
        self.normalize = normalize
        self.next_at = every
        self.last_row = None
        self.wall_s = 0.0
        self.rows = 0
        self.file = open(self.part, "w", encoding="utf-8")
        self.file.write("env_steps,mean_return\n")
        self.file.flush()

    def row(self) -> None:
        t = time.perf_counter()
        steps = int(self.model.num_timesteps)
        returns = run_episodes(self.env, self.model, self.normalize, self.episodes, self.seed0)
        self.file.write(f"{steps},{float(np.mean(returns))!r}\n")
        self.file.flush()
        self.last_row, self.rows = steps, self.rows + 1
        self.wall_s += time.perf_counter() - t

    def _on_step(self) -> bool:
        if self.model.num_timesteps >= self.next_at:
            self.row()
            while self.next_at <= self.model.num_timesteps:
                self.next_at += self.every
        return True

    def finish(self) -> None:
        """The final policy's row (unless the last multiple was the end), then the rename."""
        if self.last_row != int(self.model.num_timesteps):
            self.row()
        self.file.close()
        os.replace(self.part, self.path)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--env", default="Hopper-v5", choices=["Hopper-v5", "Walker2d-v5"])
    p.add_argument("--algo", default="ppo", choices=["ppo", "sac"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=300_000, help="env-step budget")
    p.add_argument("--heldout-episodes", type=int, default=100)
    p.add_argument("--no-normalize", action="store_true", help="PPO only (SAC never normalises)")
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--curve", metavar="FILE.csv", help="write a learning curve (see above)")
    p.add_argument("--curve-every", type=int, default=10_000, metavar="N")
    p.add_argument("--curve-episodes", type=int, default=5, metavar="K")
    a = p.parse_args()
    if a.curve_every < 1 or a.curve_episodes < 1:
        p.error("--curve-every and --curve-episodes must be at least 1")
    if a.algo == "sac" and a.no_normalize:
        p.error("--no-normalize is PPO's: SAC runs without VecNormalize anyway")
    if a.curve:
        parent = os.path.dirname(os.path.abspath(a.curve))
        if not os.path.isdir(parent):
            p.error(f"--curve {a.curve}: directory {parent} does not exist")
    torch.set_num_threads(a.torch_threads)

    normalize_obs = a.algo == "ppo" and not a.no_normalize
    venv = DummyVecEnv([lambda: gym.make(a.env)])
    if normalize_obs:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=False)
        # The training statistics as they are at the call; normalize_obs never updates them.
        normalize = venv.normalize_obs
    else:
        normalize = lambda obs: obs  # noqa: E731
    if a.algo == "ppo":
        model = PPO("MlpPolicy", venv, seed=a.seed, verbose=0, device="cpu")
    else:
        model = SAC("MlpPolicy", venv, seed=a.seed, verbose=0, device="cpu")

    curve = None
    if a.curve:
        seed0 = CURVE_SEED + a.seed * 1000
        curve = Curve(a.curve, a.curve_every, a.curve_episodes, seed0, a.env, normalize)
    t0 = time.perf_counter()
    model.learn(total_timesteps=a.max_steps, callback=curve)
    train_s = time.perf_counter() - t0
    if curve is not None:
        curve.finish()
        train_s -= curve.wall_s

    # Held out: the deterministic policy, observations normalised with the frozen
    # training statistics.
    env = gym.make(a.env)
    returns = run_episodes(env, model, normalize, a.heldout_episodes, HELDOUT_SEED + a.seed * 1000)
    out = {
        "env": a.env,
        "algo": f"sb3-{a.algo}",
        "seed": a.seed,
        "normalize_obs": normalize_obs,
        "env_steps": int(model.num_timesteps),
        "train_wall_s": round(train_s, 1),
        "heldout_episodes": a.heldout_episodes,
        "heldout_mean_return": float(np.mean(returns)),
        "heldout_std_return": float(np.std(returns)),
    }
    if a.algo == "sac":
        # What "SB3's defaults" were in this run, from the model, not from memory.
        out["sac"] = {
            "buffer_size": int(model.buffer_size),
            "learning_starts": int(model.learning_starts),
            "batch_size": int(model.batch_size),
            "learning_rate": float(model.learning_rate),
            "tau": float(model.tau),
            "gamma": float(model.gamma),
            "train_freq": int(model.train_freq.frequency),
            "gradient_steps": int(model.gradient_steps),
        }
    if curve is not None:
        out.update(
            curve=a.curve,
            curve_rows=curve.rows,
            curve_episodes=a.curve_episodes,
            curve_wall_s=round(curve.wall_s, 1),
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
