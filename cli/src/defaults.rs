//! Per-environment training defaults: what `polyc up`, `polyc learner` and `polyc actor`
//! use for an environment when no flag (and no `--algo-config` field) says otherwise.
//!
//! One table, keyed by the environment's id, read by every role, so a run of separate
//! processes (or the compose cluster, `POLYC_ENV=quadrotor`) trains like `polyc up`. The
//! environments themselves know nothing of training (envs does not depend on the
//! learner); a system without an entry gets the shared defaults, which are Pendulum's
//! (`PolycConfig::default()`, 1024 transitions per update, 300 000 env steps, every
//! episode started uniformly over the certification domain and cut at 50 steps) and
//! which the car uses too: their README results were measured with exactly these. The
//! quadrotor and the MuJoCo tasks (hopper, walker2d) have their own.

use crate::args::POLYC_BATCH;
use learner::PolycConfig;

/// The settings an environment's runs start from.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainingDefaults {
    /// POLYC's / PPO's hyper-parameters (`--algo-config` fields and flags go on top).
    pub algo: PolycConfig,
    /// POLYC's / PPO's transitions per update (`--batch-size`; SAC and LAC keep theirs).
    pub batch_size: usize,
    /// The step budget (`--max-env-steps`; 0 = none).
    pub max_env_steps: u64,
    /// Updates between checkpoints, and so certificates (`--checkpoint-every`).
    pub checkpoint_every: u64,
    /// The workers' fraction of episodes started uniformly over the domain
    /// (`--uniform-starts`).
    pub uniform_starts: f64,
    /// The workers' cut of those episodes, steps (`--uniform-start-steps`; 0 = the
    /// environment's own limit).
    pub uniform_start_steps: u32,
    /// Deterministic evaluation episodes after every update, the stop set
    /// (`--eval-episodes`).
    pub eval_episodes: usize,
}

impl Default for TrainingDefaults {
    /// The shared defaults: Pendulum's, also the car's.
    fn default() -> Self {
        Self {
            algo: PolycConfig::default(),
            batch_size: POLYC_BATCH,
            max_env_steps: 300_000,
            checkpoint_every: 5,
            uniform_starts: 1.0,
            uniform_start_steps: 50,
            eval_episodes: 100,
        }
    }
}

/// The training defaults of environment `env` (an id of `envs::ENV_IDS`).
pub fn for_env(env: &str) -> TrainingDefaults {
    match env {
        // Why each value: README, "The quadrotor's training defaults".
        "quadrotor" => TrainingDefaults {
            algo: PolycConfig {
                // dt is 0.02 s: γ 0.99 looks 100 steps (2 s) ahead, where 0.9 saw
                // 0.2 s and no crash coming.
                gamma: 0.99,
                // σ = e^-1.6 ≈ 0.2 per rotor: at σ = 1 the rotors' noise alone tumbles
                // the quadrotor within a few tenths of a second.
                init_log_std: -1.6,
                lr: 3e-4,
                epochs: 10,
                // POLYC's weight of the Lyapunov term: at 0.25 and 0.5 seed 0 did not
                // fly in 400 k steps, at 0.1 it solved in 240 k (README).
                beta: 0.1,
                // The Lyapunov term at the advantages' spread: raw, (V(s′) − V(s))/Δt
                // at Δt = 0.02 s swamps them and POLYC's σ collapses.
                balance_lyapunov_term: true,
                // …and on the mean only: it penalises the sampling noise itself, and
                // shaping σ too collapsed it before the mean could fly.
                lyapunov_shapes_std: false,
                ..PolycConfig::default()
            },
            batch_size: 4096,
            max_env_steps: 2_000_000,
            checkpoint_every: 25,
            // Full 10 s flights from the task's own resets: a 50-step (1 s) cut of a
            // flight that needs seconds to converge bootstraps almost all its return.
            uniform_starts: 0.0,
            uniform_start_steps: 0,
            eval_episodes: 100,
        },
        // Gymnasium's MuJoCo tasks (`--features mujoco`), with the PPO settings their
        // usual baselines use (SB3's defaults, CleanRL's `ppo_continuous_action.py`), so
        // that plain PPO here is the peer's PPO. Why each value: README, "MuJoCo
        // environments".
        "hopper" | "walker2d" => TrainingDefaults {
            algo: PolycConfig {
                // 1000-step episodes at dt 0.008 s: γ 0.99 looks ~100 steps (0.8 s, a
                // hop or two) ahead.
                gamma: 0.99,
                lr: 3e-4,
                epochs: 10,
                ent_coef: 0.0,
                // SB3's and CleanRL's PPO have no KL stop.
                target_kl: 0.0,
                // As the quadrotor's: at dt 0.008 s the raw (V(s′) − V(s))/Δt swamps
                // the advantages, and a term that prices the sampling noise collapses σ.
                beta: 0.1,
                balance_lyapunov_term: true,
                lyapunov_shapes_std: false,
                ..PolycConfig::default()
            },
            batch_size: 2048,
            max_env_steps: 1_000_000,
            checkpoint_every: 50,
            // The task's own resets (±0.005 around the upright pose) and episodes to
            // the time limit: a locomotion return is earned over the whole episode.
            uniform_starts: 0.0,
            uniform_start_steps: 0,
            // An episode of a policy that hops lasts 1000 steps: 100 of them after every
            // 2048-step update would be 50 times the training's own simulation.
            eval_episodes: 10,
        },
        _ => TrainingDefaults::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pendulum and the car train exactly as before the table existed (their README
    /// results depend on it); only the quadrotor has its own entry.
    #[test]
    fn pendulum_and_the_car_keep_the_shared_defaults() {
        let shared = TrainingDefaults::default();
        assert_eq!(shared.algo, PolycConfig::default());
        assert_eq!(shared.algo.gamma, 0.9);
        assert_eq!((shared.batch_size, shared.max_env_steps), (1024, 300_000));
        assert_eq!(shared.checkpoint_every, 5);
        assert_eq!(
            (shared.uniform_starts, shared.uniform_start_steps),
            (1.0, 50)
        );
        for env in envs::ENV_IDS {
            if !["quadrotor", "hopper", "walker2d"].contains(env) {
                assert_eq!(for_env(env), shared, "{env}");
            }
        }
        let q = for_env("quadrotor");
        assert_eq!((q.algo.gamma, q.algo.beta), (0.99, 0.1));
        assert!(q.algo.balance_lyapunov_term && !q.algo.lyapunov_shapes_std);
        assert!(q.algo.validate().is_ok());
        assert_ne!(q, shared);
    }

    /// The MuJoCo tasks train as SB3's PPO would (the peer of Fig. 6), from the task's
    /// own resets, with a stop set small enough not to dwarf the training.
    #[test]
    fn the_mujoco_tasks_train_from_their_own_resets_with_the_peers_ppo_settings() {
        for env in ["hopper", "walker2d"] {
            let m = for_env(env);
            assert_eq!((m.algo.gamma, m.algo.lr, m.algo.epochs), (0.99, 3e-4, 10));
            assert_eq!((m.algo.ent_coef, m.algo.target_kl), (0.0, 0.0));
            assert_eq!((m.batch_size, m.max_env_steps), (2048, 1_000_000));
            assert_eq!((m.uniform_starts, m.uniform_start_steps), (0.0, 0));
            assert_eq!(m.eval_episodes, 10);
            assert!(m.algo.validate().is_ok(), "{env}");
        }
    }
}
