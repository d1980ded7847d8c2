#!/usr/bin/env python3
"""Stable-Baselines3 PPO or SAC on gymnasium Pendulum-v1: time to "solved", for
comparison with `polyc up --env pendulum [--algo sac]` (see bench/compare.sh).

SAC (--algo sac): RL Zoo's hyperparams/sac.yml Pendulum-v1 entry, learning_rate 1e-3,
everything else SB3's default (one env, buffer 1e6, learning_starts 100, batch 256,
tau 0.005, gamma 0.99, train_freq 1, gradient_steps 1, ent_coef auto, net_arch
[256, 256] ReLU unless --net-arch says otherwise). It is evaluated every
--sac-eval-every env steps (256: polyc's SAC publishes weights every 256 transitions).

Hyperparameters are RL Zoo's tuned Pendulum-v1 entry (rl-baselines3-zoo
hyperparams/ppo.yml): n_envs 4, MlpPolicy, n_steps 1024, gae_lambda 0.95, gamma 0.9,
n_epochs 10, ent_coef 0.0, learning_rate 1e-3, clip_range 0.2, use_sde True,
sde_sample_freq 4; everything else (batch_size 64, net arch, ...) is SB3's default.
The zoo trains for n_timesteps 1e5; here the budget is --max-steps (default 300000,
polyc's default --max-env-steps).

"Solved": after every PPO update (i.e. after each rollout of 4 x 1024 = 4096 env steps
has been trained on) the deterministic policy (mean action, clipped to [-2, 2]) is run
on --eval-episodes episodes of a separate set of Pendulum-v1 envs stepped in lockstep
(one batched policy call per time step), and training stops once the mean return is
>= --solved-return (-200). As in polyc, the evaluation episodes start from a fixed set
of initial states drawn from the reset distribution (env i is reset with seed
1_000_000 + seed * 1000 + i every time), so successive evaluations are comparable.

Held out: the stop set picks the luckiest update, so the final policy is also run on
--heldout-episodes episodes from other seeds (7_000_000_000 + seed * 1000 + i), never
used for the stop decision, as polyc's summary does; heldout_mean_return and
heldout_solved report it beside the stop-set figure.

Timing: train_wall_s is the wall time of model.learn() minus the time spent in the
evaluations (eval_wall_s); total_wall_s = train_wall_s + eval_wall_s. Model
construction (setup_wall_s) is reported but in neither.

Run with bench/setup_venv.sh's venv:
  /tmp/sb3-venv/bin/python bench/sb3_pendulum.py --seed 0 --out /tmp/sb3-s0.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=300_000, help="env-step budget")
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--solved-return", type=float, default=-200.0)
    p.add_argument("--heldout-episodes", type=int, default=100,
                   help="episodes of the held-out evaluation of the final policy")
    p.add_argument(
        "--torch-threads",
        default="1",
        help="torch.set_num_threads value, or 'auto' to time one PPO iteration with "
        "1 and with 2 threads first and use the faster (default 1: faster on this "
        "2-core machine, see bench/README.md)",
    )
    p.add_argument("--algo", choices=["ppo", "sac"], default="ppo")
    p.add_argument("--net-arch", default=None,
                   help="SAC only: hidden widths, e.g. 64,64 (default SB3's 256,256)")
    p.add_argument("--sac-eval-every", type=int, default=256)
    p.add_argument("--out", default=None, help="write the result JSON here")
    p.add_argument("--quiet", action="store_true", help="no per-evaluation lines")
    return p.parse_args()


# RL Zoo hyperparams/ppo.yml, Pendulum-v1 (n_timesteps replaced by --max-steps).
ZOO = dict(
    n_envs=4,
    policy="MlpPolicy",
    n_steps=1024,
    gae_lambda=0.95,
    gamma=0.9,
    n_epochs=10,
    ent_coef=0.0,
    learning_rate=1e-3,
    clip_range=0.2,
    use_sde=True,
    sde_sample_freq=4,
)


# RL Zoo hyperparams/sac.yml, Pendulum-v1.
ZOO_SAC = dict(policy="MlpPolicy", learning_rate=1e-3)


def make_sac(seed: int, net_arch):
    from stable_baselines3 import SAC
    import gymnasium as gym

    hp = dict(ZOO_SAC)
    policy = hp.pop("policy")
    kwargs = {}
    if net_arch:
        kwargs["policy_kwargs"] = dict(net_arch=net_arch)
    env = gym.make("Pendulum-v1")
    env.reset(seed=seed)
    return SAC(policy, env, seed=seed, device="cpu", verbose=0, **hp, **kwargs)


def make_model(seed: int):
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    hp = dict(ZOO)
    n_envs = hp.pop("n_envs")
    policy = hp.pop("policy")
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=seed)  # DummyVecEnv + Monitor
    return PPO(policy, env, seed=seed, device="cpu", verbose=0, **hp)


class LockstepEval:
    """N gymnasium Pendulum-v1 envs, all reset from fixed seeds, stepped together with
    one batched deterministic policy call per step."""

    def __init__(self, episodes: int, base_seed: int):
        import gymnasium as gym

        self.envs = [gym.make("Pendulum-v1") for _ in range(episodes)]
        self.seeds = [base_seed + i for i in range(episodes)]

    def __call__(self, model) -> tuple[float, float]:
        obs = np.stack([e.reset(seed=s)[0] for e, s in zip(self.envs, self.seeds)])
        n = len(self.envs)
        returns = np.zeros(n)
        active = np.ones(n, dtype=bool)
        while active.any():
            idx = np.flatnonzero(active)
            actions, _ = model.predict(obs[idx], deterministic=True)
            for j, i in enumerate(idx):
                o, r, term, trunc, _ = self.envs[i].step(actions[j])
                obs[i] = o
                returns[i] += r
                if term or trunc:
                    active[i] = False
        return float(returns.mean()), float(returns.std())


def make_callback(evaluate, solved_return: float, quiet: bool, t_learn: list, eval_every: int = 0):
    from stable_baselines3.common.callbacks import BaseCallback

    class SolveCallback(BaseCallback):
        """Evaluates after every PPO update and stops training once solved.

        SB3 calls on_rollout_start right after train() (and once before the first
        rollout), so evaluating there sees each freshly updated policy. Its return
        value is ignored, so the stop is signalled by the next on_step returning False
        (collect_rollouts then returns before the next update; that one extra vector
        step of 4 env steps is not counted in env_steps)."""

        def __init__(self):
            super().__init__()
            self.eval_wall_s = 0.0
            self.history: list[dict] = []
            self.solved_at: int | None = None
            self.evaluated_at = -1
            self.last: tuple[float, float] | None = None

        def _evaluate(self):
            t0 = time.perf_counter()
            mean, std = evaluate(self.model)
            dt = time.perf_counter() - t0
            self.eval_wall_s += dt
            steps = self.model.num_timesteps
            self.evaluated_at = steps
            self.last = (mean, std)
            train_s = time.perf_counter() - t_learn[0] - self.eval_wall_s
            self.history.append(
                dict(env_steps=steps, mean_return=mean, std_return=std,
                     train_wall_s=round(train_s, 3), eval_s=round(dt, 3))
            )
            if not quiet:
                print(f"[train {train_s:7.1f}s] {steps:>7} steps  eval {mean:8.1f} ± {std:5.1f}"
                      f"  ({dt:.2f}s)", file=sys.stderr, flush=True)
            if mean >= solved_return and self.solved_at is None:
                self.solved_at = steps

        def _on_rollout_start(self) -> None:
            if not eval_every and self.model.num_timesteps > 0 and self.solved_at is None:
                self._evaluate()

        def _on_step(self) -> bool:
            # SAC trains every step: evaluate every `eval_every` env steps instead.
            if eval_every and self.model.num_timesteps % eval_every == 0 and self.solved_at is None:
                self._evaluate()
            return self.solved_at is None

        def _on_training_end(self) -> None:
            # Budget exhausted: the last update has not been evaluated yet.
            if self.solved_at is None and self.evaluated_at != self.model.num_timesteps:
                self._evaluate()

    return SolveCallback()


def time_one_iteration(threads: int, seed: int) -> float:
    import torch

    torch.set_num_threads(threads)
    model = make_model(seed)
    t0 = time.perf_counter()
    model.learn(total_timesteps=ZOO["n_envs"] * ZOO["n_steps"])  # 1 rollout + 1 update
    return time.perf_counter() - t0


def main() -> int:
    a = parse_args()
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    import gymnasium
    import stable_baselines3
    import torch

    calibration = None
    if a.torch_threads == "auto":
        calibration = {str(n): round(time_one_iteration(n, a.seed), 3) for n in (1, 2)}
        threads = min((1, 2), key=lambda n: calibration[str(n)])
        print(f"thread calibration (s per 4096-step iteration): {calibration} -> {threads}",
              file=sys.stderr)
    else:
        threads = int(a.torch_threads)
    torch.set_num_threads(threads)

    t0 = time.perf_counter()
    net_arch = [int(w) for w in a.net_arch.split(",")] if a.net_arch else None
    model = make_sac(a.seed, net_arch) if a.algo == "sac" else make_model(a.seed)
    evaluate = LockstepEval(a.eval_episodes, 1_000_000 + a.seed * 1000)
    t_learn = [0.0]
    cb = make_callback(evaluate, a.solved_return, a.quiet, t_learn,
                       a.sac_eval_every if a.algo == "sac" else 0)
    setup_wall_s = time.perf_counter() - t0

    t_learn[0] = time.perf_counter()
    model.learn(total_timesteps=a.max_steps, callback=cb)
    learn_wall_s = time.perf_counter() - t_learn[0]

    t0 = time.perf_counter()
    heldout_mean, heldout_std = LockstepEval(a.heldout_episodes, 7_000_000_000 + a.seed * 1000)(model)
    heldout_wall_s = time.perf_counter() - t0

    solved = cb.solved_at is not None
    env_steps = cb.solved_at if solved else cb.evaluated_at
    mean, std = cb.last if cb.last is not None else (float("-inf"), 0.0)
    res = dict(
        algo=f"sb3-{a.algo}",
        env="Pendulum-v1",
        seed=a.seed,
        solved=solved,
        env_steps=env_steps,
        train_wall_s=round(learn_wall_s - cb.eval_wall_s, 3),
        eval_wall_s=round(cb.eval_wall_s, 3),
        total_wall_s=round(learn_wall_s, 3),
        setup_wall_s=round(setup_wall_s, 3),
        process_wall_s=round(time.perf_counter() - t_start, 3),
        eval_mean_return=mean,
        eval_std_return=std,
        eval_episodes=a.eval_episodes,
        heldout_mean_return=heldout_mean,
        heldout_std_return=heldout_std,
        heldout_episodes=a.heldout_episodes,
        heldout_solved=heldout_mean >= a.solved_return,
        heldout_wall_s=round(heldout_wall_s, 3),
        evaluations=len(cb.history),
        max_steps=a.max_steps,
        torch_threads=threads,
        thread_calibration_s=calibration,
        hyperparams=(dict(ZOO_SAC, net_arch=net_arch or [256, 256], batch_size=model.batch_size,
                          eval_every=a.sac_eval_every)
                     if a.algo == "sac" else dict(ZOO, batch_size=model.batch_size)),
        loadavg_start=load_start,
        loadavg_end=os.getloadavg(),
        versions=dict(
            python=platform.python_version(),
            torch=torch.__version__,
            stable_baselines3=stable_baselines3.__version__,
            gymnasium=gymnasium.__version__,
            numpy=np.__version__,
        ),
        history=cb.history,
    )
    text = json.dumps(res, indent=2)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")
    print(
        f"sb3-{a.algo} seed {a.seed}: {'SOLVED' if solved else 'NOT SOLVED'} at {env_steps} env steps, "
        f"eval {mean:.1f} (held out {heldout_mean:.1f}), train {res['train_wall_s']:.1f}s + eval {res['eval_wall_s']:.1f}s "
        f"= {res['total_wall_s']:.1f}s (torch threads {threads})",
        file=sys.stderr,
    )
    if not a.out:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
