//! Fitting a Lyapunov critic after the fact to a controller that is already trained.
//!
//! This is the third candidate of the paper's Fig. 1: train a policy without the
//! Lyapunov term (plain PPO, `--beta 0`), then fit a fresh critic to its closed loop and
//! certify that. Comparing it with the critic POLYC learned *while* training the policy
//! shows what co-training buys. The fit is the learner's critic-only update
//! ([`Polyc::policy_frozen`]) on transitions of the frozen policy: same risk, same
//! hyper-parameters as the checkpoint's run, a freshly initialised critic. Like the
//! learner, it sees only transitions, never the equations.

use crate::algo::{Polyc, Segment, UpdateStats};
use crate::checkpoint;
use crate::service::LearnerConfig;
use anyhow::{bail, Context, Result};
use proto::{Checkpoint, TransitionBatch};

/// How a critic is fitted to a frozen checkpoint policy.
#[derive(Clone, Debug)]
pub struct FitCriticConfig {
    /// Critic-only updates, each on one fresh batch of transitions.
    pub updates: u64,
    /// Seed of the fresh critic's initial weights and of its minibatch order.
    pub seed: u64,
    /// Anneal the critic's learning rate linearly to zero over the updates (as the
    /// learner's polish phase does with `critic_polish_anneal`).
    pub anneal_lr: bool,
    /// Hyper-parameters to fit with instead of the checkpoint's (recorded in the fitted
    /// checkpoint's configuration); None: the checkpoint's own.
    pub algo: Option<crate::PolycConfig>,
}

/// The checkpoint with its critic replaced by the fitted one, and each update's stats.
pub struct FittedCritic {
    pub checkpoint: Checkpoint,
    pub stats: Vec<UpdateStats>,
}

/// Fits a freshly initialised critic to the policy of `ckpt`, asking `collect` for one
/// batch of transitions per update (the caller rolls the policy out; the frozen policy
/// is passed so it can). Policy, value net, normaliser and β are returned unchanged.
pub fn fit_critic(
    ckpt: &Checkpoint,
    cfg: &FitCriticConfig,
    mut collect: impl FnMut(&nn::Policy) -> Result<TransitionBatch>,
) -> Result<FittedCritic> {
    if cfg.updates == 0 {
        bail!("fitting a critic needs at least one update");
    }
    let mut learner: LearnerConfig = serde_json::from_str(&ckpt.config_json)
        .context("reading the learner configuration stored in the checkpoint")?;
    let config_json = match &cfg.algo {
        Some(algo) => {
            algo.validate()?;
            learner.algo = algo.clone();
            serde_json::to_string(&learner).context("encoding the fitted configuration")?
        }
        None => ckpt.config_json.clone(),
    };
    let env = envs::make(&ckpt.env)?;
    let spec = env.spec().clone();
    let mut eq_obs = vec![0.0f32; spec.obs_dim];
    env.observe(&spec.equilibrium, &mut eq_obs);

    let mut agent = Polyc::new(learner.algo.clone(), &spec, eq_obs.clone(), cfg.seed);
    checkpoint::restore(&mut agent, ckpt)?;
    // A fresh critic and optimiser: nothing of the critic trained with the policy remains.
    let fresh = Polyc::new(learner.algo, &spec, eq_obs, cfg.seed);
    agent.critic = fresh.critic;
    agent.critic_opt = fresh.critic_opt;
    agent.rng = fresh.rng;
    agent.policy_frozen = true;

    let policy = runfiles::policy_from_checkpoint(ckpt)?;
    let mut stats = Vec::with_capacity(cfg.updates as usize);
    for u in 0..cfg.updates {
        let batch = collect(&policy).with_context(|| format!("collecting batch {u}"))?;
        if batch.env != ckpt.env {
            bail!("batch {u} is for env {:?}, not {:?}", batch.env, ckpt.env);
        }
        if cfg.anneal_lr {
            agent.anneal_critic((cfg.updates - u) as f32 / cfg.updates as f32);
        }
        stats.push(agent.update(&[Segment::of(&batch)])?);
    }
    let checkpoint = checkpoint::to_checkpoint(
        &agent,
        checkpoint::Stamp {
            run: &ckpt.run,
            env: &ckpt.env,
            // The policy's identity: fit-critic refits the critic of a copy, which it
            // writes to another file and never publishes.
            incarnation: ckpt.incarnation,
            version: ckpt.version,
            env_steps: ckpt.env_steps,
        },
        config_json,
        ckpt.counters_json.clone(),
    );
    Ok(FittedCritic { checkpoint, stats })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Polyc, PolycConfig};
    use rand::SeedableRng;

    /// An untrained controller's checkpoint, as the learner would write it.
    fn untrained_checkpoint() -> Checkpoint {
        let env = envs::make("pendulum").unwrap();
        let spec = env.spec().clone();
        let mut eq = vec![0.0f32; spec.obs_dim];
        env.observe(&spec.equilibrium, &mut eq);
        let cfg = LearnerConfig {
            run: "fit".into(),
            env: "pendulum".into(),
            id: "learner-test".into(),
            seed: 3,
            batch_size: 1024,
            max_policy_lag: 1,
            checkpoint_every: 1,
            max_env_steps: None,
            run_dir: "unused".into(),
            resume: false,
            critic_polish_updates: 0,
            critic_polish_anneal: false,
            counterexample_buffer: 0,
            plan: Default::default(),
            algo: PolycConfig {
                critic_epochs: 2,
                ..PolycConfig::default()
            },
            sac: None,
            lac: None,
            polish_batch_size: None,
            polish_exploration_std: None,
        };
        let p = Polyc::new(cfg.algo.clone(), &spec, eq, cfg.seed);
        checkpoint::to_checkpoint(
            &p,
            checkpoint::Stamp {
                run: "fit",
                env: "pendulum",
                incarnation: 1,
                version: 7,
                env_steps: 1234,
            },
            serde_json::to_string(&cfg).unwrap(),
            "{}".into(),
        )
    }

    fn rollouts() -> impl FnMut(&nn::Policy) -> Result<TransitionBatch> {
        let env = envs::make("pendulum").unwrap();
        let mut r = actor::Rollout::new(
            envs::VecEnv::new(env, 2, 5).with_uniform_starts(1.0, 50),
            true,
        );
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        move |policy| Ok(r.collect(policy, 256, &mut rng))
    }

    #[test]
    fn only_the_critic_changes() {
        let ckpt = untrained_checkpoint();
        let cfg = FitCriticConfig {
            updates: 6,
            seed: 11,
            anneal_lr: true,
            algo: None,
        };
        let fitted = fit_critic(&ckpt, &cfg, rollouts()).unwrap();
        let c = &fitted.checkpoint;
        assert_eq!(c.policy, ckpt.policy);
        assert_eq!(
            c.normalizer, ckpt.normalizer,
            "the normaliser is part of the policy"
        );
        assert_eq!((c.version, c.env_steps), (ckpt.version, ckpt.env_steps));
        assert_eq!(c.config_json, ckpt.config_json);
        assert_ne!(c.critic, ckpt.critic);
        // (Whether the fit finds a Lyapunov function is for a stabilising policy to
        // show: tests/tests/fit_critic.rs certifies one fitted to solved plain PPO.)
        assert_eq!(fitted.stats.len(), 6);
    }

    #[test]
    fn zero_updates_and_foreign_batches_are_refused() {
        let ckpt = untrained_checkpoint();
        let cfg = |updates| FitCriticConfig {
            updates,
            seed: 0,
            anneal_lr: false,
            algo: None,
        };
        let e = fit_critic(&ckpt, &cfg(0), rollouts()).err().unwrap();
        assert!(e.to_string().contains("at least one update"), "{e:#}");
        let mut collect = rollouts();
        let e = fit_critic(&ckpt, &cfg(2), |p| {
            let mut b = collect(p)?;
            b.env = "cartpole".into();
            Ok(b)
        })
        .err()
        .unwrap();
        assert!(format!("{e:#}").contains("cartpole"), "{e:#}");
    }
}
