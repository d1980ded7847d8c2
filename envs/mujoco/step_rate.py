#!/usr/bin/env python3
"""Raw env steps per second of gymnasium's Hopper-v5 and Walker2d-v5 in one process (one
core): uniformly random float32 actions, a reset whenever an episode terminates or is
truncated, as envs/examples/mujoco_step_rate.rs measures polyc's. Both `gym.make`'s env
(with its TimeLimit, OrderEnforcing and PassiveEnvChecker wrappers) and the unwrapped env.

Run (after envs/mujoco/setup.sh): $MUJOCO_PYTHON envs/mujoco/step_rate.py [seconds per env]
"""

import sys
import time

import gymnasium as gym
import numpy as np


def rate(env, seconds, rng, nu, unwrapped):
    env.reset(seed=0)
    steps, episodes, t = 0, 0, 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(1000):
            _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, nu).astype(np.float32))
            steps += 1
            t += 1
            if terminated or truncated or (unwrapped and t >= 1000):
                env.reset()
                episodes, t = episodes + 1, 0
    wall = time.perf_counter() - start
    return steps / wall, steps, episodes, wall


def main():
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 5.0
    for gym_id in ["Hopper-v5", "Walker2d-v5"]:
        wrapped = gym.make(gym_id)
        nu = wrapped.action_space.shape[0]
        for name, env, unwrapped in [("gym.make", wrapped, False), ("unwrapped", wrapped.unwrapped, True)]:
            r, steps, episodes, wall = rate(env, seconds, np.random.default_rng(0), nu, unwrapped)
            print(f"{gym_id} ({name}): {r:.0f} env steps/s ({steps} steps, {episodes} episodes, {wall:.1f} s)")


if __name__ == "__main__":
    main()
