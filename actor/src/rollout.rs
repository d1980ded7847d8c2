//! Collecting one on-policy segment from a batch of environments.

use envs::{VecEnv, VecStep};
use nn::{Mat, Policy};
use proto::TransitionBatch;
use rand::rngs::StdRng;

/// A batch of environments plus the buffers one segment needs, reused across segments.
pub struct Rollout {
    pub envs: VecEnv,
    /// Also record where the policy mean would have led (`next_obs_mean`).
    pub mean_transitions: bool,
    step: VecStep,
    obs: Vec<f32>,
    probe: Vec<f32>,
}

impl Rollout {
    pub fn new(envs: VecEnv, mean_transitions: bool) -> Self {
        Self {
            envs,
            mean_transitions,
            step: VecStep::default(),
            obs: Vec::new(),
            probe: Vec::new(),
        }
    }

    /// Runs `n_steps` steps of every environment with actions sampled from `policy`,
    /// returning the segment (worker id and sequence number left for the caller).
    pub fn collect(
        &mut self,
        policy: &Policy,
        n_steps: usize,
        rng: &mut StdRng,
    ) -> TransitionBatch {
        let spec = self.envs.env().spec().clone();
        let (n, od, ad) = (self.envs.len(), spec.obs_dim, spec.act_dim);
        let total = n * n_steps;
        let mut b = TransitionBatch {
            worker: String::new(),
            seq: 0,
            incarnation: 0,
            policy_version: policy.version,
            env: spec.id.to_string(),
            n_envs: n as u32,
            n_steps: n_steps as u32,
            obs_dim: od as u32,
            act_dim: ad as u32,
            obs: Vec::with_capacity(total * od),
            actions: Vec::with_capacity(total * ad),
            log_probs: Vec::with_capacity(total),
            rewards: Vec::with_capacity(total),
            next_obs: Vec::with_capacity(total * od),
            terminated: Vec::with_capacity(total),
            truncated: Vec::with_capacity(total),
            episode_returns: Vec::new(),
            next_obs_mean: Vec::with_capacity(if self.mean_transitions { total * od } else { 0 }),
        };
        self.obs.resize(n * od, 0.0);
        self.probe.resize(n * od, 0.0);
        for _ in 0..n_steps {
            self.envs.observe(&mut self.obs);
            let raw = Mat::from_column_slice(od, n, &self.obs);
            let (mean, actions, logp) = policy.sample(&raw, rng);
            if self.mean_transitions {
                self.envs.probe(mean.as_slice(), &mut self.probe);
                b.next_obs_mean.extend_from_slice(&self.probe);
            }
            self.envs.step(actions.as_slice(), &mut self.step);
            b.obs.extend_from_slice(&self.obs);
            b.actions.extend_from_slice(actions.as_slice());
            b.log_probs.extend_from_slice(logp.as_slice());
            b.rewards.extend_from_slice(&self.step.rewards);
            b.next_obs.extend_from_slice(&self.step.next_obs);
            b.terminated.extend_from_slice(&self.step.terminated);
            b.truncated.extend_from_slice(&self.step.truncated);
            b.episode_returns
                .extend_from_slice(&self.step.finished_returns);
        }
        b
    }
}
