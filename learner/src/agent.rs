//! Which algorithm a learner runs: POLYC / PPO (on-policy, [`Polyc`]), SAC or LAC
//! (off-policy, [`Sac`], [`Lac`]). The service sees one [`Agent`]: it hands it segments, freezes
//! its policy at the end of training, and asks it for weights and checkpoints, which
//! have one wire form for both (an off-policy policy adds a squashed head).

use crate::algo::{Counterexamples, Polyc, Segment, UpdateStats};
use crate::checkpoint::{self, Stamp};
use crate::lac::Lac;
use crate::sac::Sac;
use crate::service::LearnerConfig;
use anyhow::Result;
use proto::{Checkpoint, SquashedHead};
use runfiles::mlp_to_wire;

// Boxing SAC and not POLYC keeps the on-policy path as it was; an agent is one value
// per learner, so the size difference costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Clone)]
pub enum Agent {
    OnPolicy(Polyc),
    Sac(Box<Sac>),
    Lac(Box<Lac>),
}

impl Agent {
    /// The agent `cfg` asks for, fresh.
    pub fn new(cfg: &LearnerConfig, spec: &envs::EnvSpec, eq_obs: Vec<f32>) -> Result<Self> {
        if cfg.sac.is_some() && cfg.lac.is_some() {
            anyhow::bail!("a learner runs one algorithm: both a SAC and a LAC config given");
        }
        Ok(match (&cfg.sac, &cfg.lac) {
            (Some(s), _) => Agent::Sac(Box::new(Sac::new(
                s.clone(),
                cfg.algo.clone(),
                spec,
                eq_obs,
                cfg.seed,
            )?)),
            (None, Some(l)) => Agent::Lac(Box::new(Lac::new(
                l.clone(),
                cfg.algo.clone(),
                spec,
                eq_obs,
                cfg.seed,
            )?)),
            (None, None) => Agent::OnPolicy(Polyc::new(cfg.algo.clone(), spec, eq_obs, cfg.seed)),
        })
    }

    /// Off-policy agents train on transitions of any policy version.
    pub fn is_off_policy(&self) -> bool {
        matches!(self, Agent::Sac(_) | Agent::Lac(_))
    }

    /// The POLYC learner whose policy, critic and normaliser the wire carries (SAC's
    /// carries its deterministic policy and the Lyapunov critic it polishes).
    pub fn lyapunov(&self) -> &Polyc {
        match self {
            Agent::OnPolicy(p) => p,
            Agent::Sac(s) => &s.lyapunov,
            Agent::Lac(l) => &l.lyapunov,
        }
    }
    fn lyapunov_mut(&mut self) -> &mut Polyc {
        match self {
            Agent::OnPolicy(p) => p,
            Agent::Sac(s) => &mut s.lyapunov,
            Agent::Lac(l) => &mut l.lyapunov,
        }
    }

    pub fn squashed_head(&self) -> Option<SquashedHead> {
        match self {
            Agent::OnPolicy(_) => None,
            Agent::Sac(s) => Some(SquashedHead {
                log_std: mlp_to_wire(&s.log_std),
            }),
            Agent::Lac(l) => Some(SquashedHead {
                log_std: mlp_to_wire(&l.log_std),
            }),
        }
    }

    pub fn update(&mut self, segments: &[Segment]) -> Result<UpdateStats> {
        match self {
            Agent::OnPolicy(p) => p.update(segments),
            Agent::Sac(s) => s.update(segments),
            Agent::Lac(l) => l.update(segments),
        }
    }

    /// From now on only the Lyapunov critic trains (the polish phase).
    pub fn freeze_policy(&mut self) {
        self.lyapunov_mut().policy_frozen = true;
    }

    pub fn set_counterexamples(&mut self, c: Option<Counterexamples>) {
        self.lyapunov_mut().counterexamples = c;
    }

    /// POLYC's learning-rate schedule (SAC and LAC keep constant rates).
    pub fn anneal(&mut self, env_steps: u64) {
        if let Agent::OnPolicy(p) = self {
            p.anneal(env_steps);
        }
    }

    /// The Lyapunov critic's polish schedule (every algorithm polishes it).
    pub fn anneal_critic(&mut self, fraction: f32) {
        self.lyapunov_mut().anneal_critic(fraction);
    }

    pub fn to_checkpoint(
        &self,
        stamp: Stamp<'_>,
        config_json: String,
        counters_json: String,
    ) -> Checkpoint {
        match self {
            Agent::OnPolicy(p) => checkpoint::to_checkpoint(p, stamp, config_json, counters_json),
            Agent::Sac(s) => checkpoint::sac_to_checkpoint(s, stamp, config_json, counters_json),
            Agent::Lac(l) => checkpoint::lac_to_checkpoint(l, stamp, config_json, counters_json),
        }
    }

    pub fn restore(&mut self, c: &Checkpoint) -> Result<()> {
        match self {
            Agent::OnPolicy(p) => {
                if c.off_policy.is_some() {
                    anyhow::bail!("this checkpoint holds an off-policy learner's state; resume it with the same --algo");
                }
                checkpoint::restore(p, c)
            }
            Agent::Sac(s) => checkpoint::restore_sac(s, c),
            Agent::Lac(l) => checkpoint::restore_lac(l, c),
        }
    }
}
