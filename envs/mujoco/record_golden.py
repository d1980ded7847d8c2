#!/usr/bin/env python3
"""Records gymnasium's Hopper-v5 and Walker2d-v5 for the golden tests of polyc-envs.

What it is for: envs/tests/mujoco_golden.rs steps polyc's `hopper` and `walker2d` from the
same start states with the same actions and must reproduce every reward, termination
flag, x position and observation written here, bit for bit.

Key design decision: nothing relies on two random number generators agreeing. Each case's
start (qpos, qvel) is written out in full and set with `set_state` after `reset`, and the
actions are integers k in [-1000, 1000] standing for float32(k / 1000), which Python and
Rust round alike; so the files are the whole input as well as the output. The actions
are float32, the dtype of the environments' action space (the control cost is then
computed in float32, as polyc's step does for its f32 actions).

The cases (per environment): a noisy start under uniformly random actions for 1000 steps
(stepped on past the fall, so the comparison runs through 4000 MuJoCo steps of contacts),
the upright pose at rest under zero torque (it topples: termination by the torso angle),
full torque on every joint (a fast fall), and small random actions from a tilted start.
Termination does not stop a case: the flag is recorded every step, as is what follows.

Files (envs/tests/data/):
  <env>_starts.csv  case, qpos..., qvel...
  <env>_steps.csv   case, step, terminated, reward, x_position, action k..., obs...
The reward and x position are recorded every step, the observation at steps divisible by
OBS_EVERY and at the last step of a case (empty fields elsewhere), to keep the files small:
a divergence anywhere shows in the next step's reward and never hides for 10 steps.
Floats are Python's repr, which round-trips exactly.

Run (after envs/mujoco/setup.sh): $MUJOCO_PYTHON envs/mujoco/record_golden.py
It also checks that the vendored model files are gymnasium's, unchanged.
"""

import csv
import os
import sys

import gymnasium as gym
import mujoco
import numpy as np

OBS_EVERY = 10
HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(HERE, "..", "tests", "data")
ENVS = [
    # (gymnasium id, polyc id, vendored model, gymnasium's asset)
    ("Hopper-v5", "hopper", "hopper.xml", "hopper.xml"),
    ("Walker2d-v5", "walker2d", "walker2d_v5.xml", "walker2d_v5.xml"),
]


def check_vendored_model(vendored, asset):
    """The vendored file is polyc's licence comment followed by gymnasium's file, unchanged."""
    with open(os.path.join(HERE, vendored), "rb") as f:
        ours = f.read()
    assets = os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets")
    with open(os.path.join(assets, asset), "rb") as f:
        theirs = f.read()
    header_end = ours.index(b"-->\n") + len(b"-->\n")
    if not ours[:header_end].startswith(b"<!-- polyc:") or ours[header_end:] != theirs:
        sys.exit(f"{vendored} is not gymnasium {gym.__version__}'s {asset} under polyc's header")


def cases(model, rng):
    """(start qpos, start qvel, action integers of shape (steps, nu)) for each case."""
    nq, nv, nu = model.nq, model.nv, model.nu
    qpos0 = model.qpos0.copy()
    noisy = lambda: (
        qpos0 + rng.uniform(-5e-3, 5e-3, nq),
        rng.uniform(-5e-3, 5e-3, nv),
    )
    tilted_qpos = qpos0.copy()
    tilted_qpos[2] = 0.15  # the torso leaning forward, inside both health ranges
    tilted_qvel = np.zeros(nv)
    tilted_qvel[0], tilted_qvel[2] = 0.3, -0.5
    q, v = noisy()
    yield q, v, rng.integers(-1000, 1001, (1000, nu))
    yield qpos0.copy(), np.zeros(nv), np.zeros((300, nu), dtype=np.int64)
    yield qpos0.copy(), np.zeros(nv), np.full((150, nu), 1000, dtype=np.int64)
    yield tilted_qpos, tilted_qvel, rng.integers(-300, 301, (500, nu))


def record(gym_id, polyc_id):
    env = gym.make(gym_id)
    base = env.unwrapped
    model = base.model
    assert (model.opt.timestep, base.frame_skip) == (0.002, 4)
    rng = np.random.default_rng(15)
    starts, steps = [], []
    any_terminated = False
    for case, (qpos, qvel, ks) in enumerate(cases(model, rng)):
        env.reset(seed=case)
        base.set_state(qpos, qvel)
        assert not base.data.qacc_warmstart.any(), "reset leaves no warm start"
        starts.append([case, *map(float, qpos), *map(float, qvel)])
        for t, k in enumerate(ks, start=1):
            action = (k / 1000.0).astype(np.float32)
            # The unwrapped env: no TimeLimit cut and no complaint about stepping on after
            # termination; polyc's VecEnv truncates at 1000 steps as TimeLimit does.
            obs, reward, terminated, truncated, info = base.step(action)
            assert not truncated
            any_terminated |= bool(terminated)
            record_obs = t % OBS_EVERY == 0 or t == len(ks)
            steps.append(
                [case, t, int(terminated), float(reward), float(info["x_position"]), *map(int, k)]
                + ([*map(float, obs)] if record_obs else [""] * obs.shape[0])
            )
    assert any_terminated, f"no case of {gym_id} terminated"
    nq, nv, nu = model.nq, model.nv, model.nu
    nobs = env.observation_space.shape[0]
    write(
        f"{polyc_id}_starts.csv",
        ["case", *[f"qpos{i}" for i in range(nq)], *[f"qvel{i}" for i in range(nv)]],
        starts,
    )
    write(
        f"{polyc_id}_steps.csv",
        ["case", "step", "terminated", "reward", "x_position"]
        + [f"action{i}_per_mille" for i in range(nu)]
        + [f"obs{i}" for i in range(nobs)],
        steps,
    )
    env.close()


def write(name, header, rows):
    with open(os.path.join(DATA, name), "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows([repr(x) if isinstance(x, float) else x for x in row] for row in rows)
    print(f"wrote {name}: {len(rows)} rows", file=sys.stderr)


def main():
    if (mujoco.__version__, gym.__version__) != ("3.17.0", "1.4.0"):
        sys.exit(f"needs mujoco 3.17.0 and gymnasium 1.4.0, found {mujoco.__version__}, {gym.__version__}")
    os.makedirs(DATA, exist_ok=True)
    for gym_id, polyc_id, vendored, asset in ENVS:
        check_vendored_model(vendored, asset)
        record(gym_id, polyc_id)


if __name__ == "__main__":
    main()
