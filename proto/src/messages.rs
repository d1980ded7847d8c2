//! Binary message types (postcard behind a [`crate::Header`]).

use crate::codec::{check_finite, check_len, DecodeError, Message, MessageKind};
use serde::{Deserialize, Serialize};

/// Upper bounds that keep a hostile message from asking for absurd allocations
/// downstream. Generous for every environment polyc knows.
pub const MAX_DIM: u32 = 4096;
pub const MAX_TRANSITIONS: u64 = 1 << 22;
pub const MAX_LAYERS: usize = 16;

/// A rollout segment from one worker: `n_steps` consecutive steps of each of `n_envs`
/// environments, stored **time-major** (index `t * n_envs + e`), all collected with
/// policy version `policy_version`.
///
/// `actions` are the sampled (unclipped) actions that `log_probs` refer to; the
/// environment applied them clipped to its bounds. `next_obs` is the observation after
/// the step *before* any reset, so truncated episodes can be bootstrapped and the
/// Lyapunov critic sees the true successor state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransitionBatch {
    pub worker: String,
    /// Per-worker sequence number, starting at 0; gaps mean lost batches.
    pub seq: u64,
    /// The sending worker process's incarnation (random, nonzero, drawn at its start):
    /// a restarted worker counts `seq` from 0 again, so (worker, incarnation, seq)
    /// names one batch, and the learner applies none twice.
    pub incarnation: u64,
    pub policy_version: u64,
    pub env: String,
    pub n_envs: u32,
    pub n_steps: u32,
    pub obs_dim: u32,
    pub act_dim: u32,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub log_probs: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// The episode ended in a terminal state (no bootstrap).
    pub terminated: Vec<bool>,
    /// The episode was cut by the time limit (bootstrap from `next_obs`).
    pub truncated: Vec<bool>,
    /// Undiscounted returns of the episodes that finished inside this segment.
    pub episode_returns: Vec<f32>,
    /// Optional (empty, or `n × obs_dim`): the observation after the same state under
    /// the policy *mean* action — the deterministic closed loop that certificates are
    /// about, which the Lyapunov critic can be trained on.
    pub next_obs_mean: Vec<f32>,
}

impl TransitionBatch {
    /// Number of transitions (`n_envs × n_steps`).
    pub fn len(&self) -> usize {
        self.n_envs as usize * self.n_steps as usize
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl Message for TransitionBatch {
    const KIND: MessageKind = MessageKind::TransitionBatch;
    fn validate(&self) -> Result<(), DecodeError> {
        check_incarnation(self.incarnation)?;
        for (name, d) in [("obs_dim", self.obs_dim), ("act_dim", self.act_dim)] {
            if d == 0 || d > MAX_DIM {
                return Err(DecodeError::Invalid(format!(
                    "{name} = {d} is outside 1..={MAX_DIM}"
                )));
            }
        }
        let n = self.n_envs as u64 * self.n_steps as u64;
        if n == 0 || n > MAX_TRANSITIONS {
            return Err(DecodeError::Invalid(format!(
                "n_envs × n_steps = {} × {} is outside 1..={MAX_TRANSITIONS}",
                self.n_envs, self.n_steps
            )));
        }
        let n = n as usize;
        let (od, ad) = (self.obs_dim as usize, self.act_dim as usize);
        check_len("obs", &self.obs, n * od)?;
        check_len("next_obs", &self.next_obs, n * od)?;
        check_len("actions", &self.actions, n * ad)?;
        check_len("log_probs", &self.log_probs, n)?;
        check_len("rewards", &self.rewards, n)?;
        check_len("terminated", &self.terminated, n)?;
        check_len("truncated", &self.truncated, n)?;
        check_finite("obs", &self.obs)?;
        check_finite("next_obs", &self.next_obs)?;
        check_finite("actions", &self.actions)?;
        check_finite("log_probs", &self.log_probs)?;
        check_finite("rewards", &self.rewards)?;
        check_finite("episode_returns", &self.episode_returns)?;
        if !self.next_obs_mean.is_empty() {
            check_len("next_obs_mean", &self.next_obs_mean, n * od)?;
            check_finite("next_obs_mean", &self.next_obs_mean)?;
        }
        Ok(())
    }
}

/// An MLP's layer sizes and flat parameters (layout defined by the `nn` crate:
/// layer by layer, weights column-major then biases).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MlpWeights {
    pub sizes: Vec<u32>,
    pub params: Vec<f32>,
}

impl MlpWeights {
    /// Parameters implied by `sizes`.
    pub fn expected_params(sizes: &[u32]) -> u64 {
        sizes
            .windows(2)
            .map(|w| w[0] as u64 * w[1] as u64 + w[1] as u64)
            .sum()
    }
    /// Parameters of the last layer alone (`sizes` has at least two entries).
    pub fn last_layer_params(sizes: &[u32]) -> usize {
        match sizes {
            [.., a, b] => *a as usize * *b as usize + *b as usize,
            _ => 0,
        }
    }
    pub fn input_dim(&self) -> u32 {
        self.sizes.first().copied().unwrap_or(0)
    }
    pub fn output_dim(&self) -> u32 {
        self.sizes.last().copied().unwrap_or(0)
    }
    /// Checks sizes, parameter count and finiteness; `name` goes into the error.
    pub fn validate(&self, name: &str) -> Result<(), DecodeError> {
        if self.sizes.len() < 2 || self.sizes.len() > MAX_LAYERS {
            return Err(DecodeError::Invalid(format!(
                "{name}: {} layer sizes, expected 2..={MAX_LAYERS}",
                self.sizes.len()
            )));
        }
        if let Some(s) = self.sizes.iter().find(|&&s| s == 0 || s > MAX_DIM) {
            return Err(DecodeError::Invalid(format!(
                "{name}: layer size {s} outside 1..={MAX_DIM}"
            )));
        }
        let expected = Self::expected_params(&self.sizes);
        if self.params.len() as u64 != expected {
            return Err(DecodeError::Invalid(format!(
                "{name}: {} parameters, sizes {:?} need {expected}",
                self.params.len(),
                self.sizes
            )));
        }
        check_finite(name, &self.params)
    }
}

/// Running mean/variance of observations (Welford / parallel update), shipped with the
/// weights so every process normalises identically: `clip((o − mean)/√(var + 1e-8))`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub mean: Vec<f32>,
    pub var: Vec<f32>,
    pub count: f64,
    /// Normalised observations are clipped to ±clip.
    pub clip: f32,
}

impl Normalizer {
    pub fn validate(&self) -> Result<(), DecodeError> {
        check_len("normalizer.var", &self.var, self.mean.len())?;
        check_finite("normalizer.mean", &self.mean)?;
        check_finite("normalizer.var", &self.var)?;
        if self.var.iter().any(|v| *v < 0.0) {
            return Err(DecodeError::Invalid(
                "normalizer.var has a negative entry".into(),
            ));
        }
        if !(self.count.is_finite()
            && self.count >= 0.0
            && self.clip.is_finite()
            && self.clip > 0.0)
        {
            return Err(DecodeError::Invalid(format!(
                "normalizer count {} / clip {} invalid",
                self.count, self.clip
            )));
        }
        Ok(())
    }
}

/// What rollout workers need to act, published by the learner after every update.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyWeights {
    pub run: String,
    pub env: String,
    /// The publishing learner's incarnation ([`Checkpoint::incarnation`]): with
    /// `version` it names one set of weights.
    pub incarnation: u64,
    pub version: u64,
    /// Policy mean network (obs → action mean).
    pub policy: MlpWeights,
    /// State-independent log standard deviation, one per action dimension.
    pub log_std: Vec<f32>,
    /// The Lyapunov critic V_θ (obs → scalar); actors do not need it, dashboards and
    /// the certifier may.
    pub critic: MlpWeights,
    pub normalizer: Normalizer,
    /// Present for a tanh-squashed Gaussian policy (SAC, LAC); absent for PPO's
    /// Gaussian with the state-independent `log_std`.
    pub squashed: Option<SquashedHead>,
}

/// A tanh-squashed Gaussian policy with a state-dependent log-std (SAC's and LAC's):
/// `a = scale ⊙ tanh(μ(s) + σ(s)·ε)`, ε ~ N(0, I).
///
/// Key design decision: `policy` stays *the deterministic action network* for every
/// reader — certifier, evaluation, dashboards — and stays a tanh MLP whose output the
/// environment clips: for a squashed policy it is μ's net with one more layer,
/// `diag(scale)` with zero bias, so its former output layer becomes a tanh layer and
/// the net computes `scale ⊙ tanh(μ(s))` exactly. Dropping that last layer gives μ back
/// (what sampling needs); the head adds only σ(s)'s net.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SquashedHead {
    /// log σ(s): normalised obs → one pre-clamp log-std per action dimension.
    pub log_std: MlpWeights,
}

impl SquashedHead {
    /// The action scale, read off the policy net's last layer (validated: square,
    /// diagonal, positive, zero bias).
    pub fn scale(policy: &MlpWeights) -> Vec<f32> {
        let d = policy.output_dim() as usize;
        let n = policy.params.len();
        // The last layer is d × d weights (column-major) then d biases.
        let w = &policy.params[n - d - d * d..n - d];
        (0..d).map(|i| w[i * d + i]).collect()
    }

    fn validate(&self, policy: &MlpWeights, obs_dim: u32) -> Result<(), DecodeError> {
        self.log_std.validate("squashed.log_std")?;
        let d = policy.output_dim();
        if self.log_std.input_dim() != obs_dim || self.log_std.output_dim() != d {
            return Err(DecodeError::Invalid(format!(
                "squashed.log_std sizes {:?} do not fit obs dim {obs_dim} and act dim {d}",
                self.log_std.sizes
            )));
        }
        let k = policy.sizes.len();
        if k < 3 || policy.sizes[k - 2] != d {
            return Err(DecodeError::Invalid(format!(
                "a squashed policy's net ends in a {d} × {d} scale layer; sizes {:?} do not",
                policy.sizes
            )));
        }
        let (d, n) = (d as usize, policy.params.len());
        let last = &policy.params[n - d - d * d..];
        for r in 0..d {
            for c in 0..d {
                let v = last[c * d + r];
                if (r == c && v <= 0.0) || (r != c && v != 0.0) {
                    return Err(DecodeError::Invalid(format!(
                        "a squashed policy's scale layer must be diagonal and positive; \
                         entry ({r}, {c}) is {v}"
                    )));
                }
            }
        }
        if last[d * d..].iter().any(|&b| b != 0.0) {
            return Err(DecodeError::Invalid(
                "a squashed policy's scale layer has a nonzero bias".into(),
            ));
        }
        Ok(())
    }
}

fn check_policy_shapes(
    policy: &MlpWeights,
    log_std: &[f32],
    critic: &MlpWeights,
    normalizer: &Normalizer,
) -> Result<(), DecodeError> {
    policy.validate("policy")?;
    critic.validate("critic")?;
    normalizer.validate()?;
    let obs_dim = normalizer.mean.len() as u32;
    if policy.input_dim() != obs_dim || critic.input_dim() != obs_dim {
        return Err(DecodeError::Invalid(format!(
            "input dims policy {} / critic {} do not match the normaliser's {obs_dim}",
            policy.input_dim(),
            critic.input_dim()
        )));
    }
    if critic.output_dim() != 1 {
        return Err(DecodeError::Invalid(format!(
            "critic output dim {} (expected 1)",
            critic.output_dim()
        )));
    }
    check_len("log_std", log_std, policy.output_dim() as usize)?;
    check_finite("log_std", log_std)
}

/// Shared check: 0 is no incarnation (every learner start draws a nonzero one).
fn check_incarnation(incarnation: u64) -> Result<(), DecodeError> {
    if incarnation == 0 {
        return Err(DecodeError::Invalid(
            "incarnation is 0; a learner always draws a nonzero one".into(),
        ));
    }
    Ok(())
}

impl Message for PolicyWeights {
    const KIND: MessageKind = MessageKind::PolicyWeights;
    fn validate(&self) -> Result<(), DecodeError> {
        check_incarnation(self.incarnation)?;
        check_policy_shapes(&self.policy, &self.log_std, &self.critic, &self.normalizer)?;
        if let Some(h) = &self.squashed {
            h.validate(&self.policy, self.normalizer.mean.len() as u32)?;
        }
        Ok(())
    }
}

/// Adam's resumable state for one parameter group.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OptimizerState {
    pub step: u64,
    pub lr: f32,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl OptimizerState {
    fn validate(&self, name: &str, n_params: usize) -> Result<(), DecodeError> {
        check_len(&format!("{name}.m"), &self.m, n_params)?;
        check_len(&format!("{name}.v"), &self.v, n_params)?;
        check_finite(&format!("{name}.m"), &self.m)?;
        check_finite(&format!("{name}.v"), &self.v)
    }
}

/// Everything needed to resume training or certify a policy: all nets, the normaliser,
/// optimiser states, counters, the environment id and the learner's configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    pub run: String,
    pub env: String,
    /// A random nonzero number the learner draws at each start: (incarnation, version)
    /// names one set of weights, so a reader can tell a resumed learner's version from
    /// an earlier incarnation's.
    pub incarnation: u64,
    /// Policy version this checkpoint holds.
    pub version: u64,
    pub env_steps: u64,
    pub created_unix_ms: u64,
    pub policy: MlpWeights,
    pub log_std: Vec<f32>,
    pub value: MlpWeights,
    pub critic: MlpWeights,
    pub normalizer: Normalizer,
    /// Policy optimiser covers the policy net then log_std.
    pub policy_opt: OptimizerState,
    pub value_opt: OptimizerState,
    pub critic_opt: OptimizerState,
    /// Current advantage mixing weight β (it may be adapted by the Lagrangian rule).
    pub beta: f32,
    /// The learner configuration, as JSON (kept opaque here: proto has no opinion on it).
    pub config_json: String,
    /// The learner's counters (steps consumed, dropped messages …), as JSON.
    pub counters_json: String,
    /// The squashed policy head, as in [`PolicyWeights::squashed`].
    pub squashed: Option<SquashedHead>,
    /// An off-policy learner's own nets and optimisers (SAC, LAC); None for POLYC/PPO.
    pub off_policy: Option<OffPolicyState>,
}

/// What an off-policy learner (SAC, LAC) needs to resume, beyond the policy. The replay
/// buffer is not kept: a resumed learner refills it from the actors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OffPolicyState {
    /// `sac` or `lac`.
    pub algo: String,
    /// SAC: the twin Q nets; LAC: the Lyapunov critic's net. ReLU hidden layers.
    pub critics: Vec<MlpWeights>,
    /// Their Polyak-averaged targets, one per critic.
    pub targets: Vec<MlpWeights>,
    /// The actor's optimiser: μ's net (the policy net without its scale layer), then
    /// the log-std net.
    pub actor_opt: OptimizerState,
    /// One per critic.
    pub critic_opts: Vec<OptimizerState>,
    /// log α, the entropy temperature, and its optimiser.
    pub log_alpha: f32,
    pub alpha_opt: OptimizerState,
    /// LAC's Lagrange multiplier λ (as log λ) and its optimiser; SAC leaves them at 0.
    pub log_lambda: f32,
    pub lambda_opt: OptimizerState,
    /// Gradient steps taken so far.
    pub gradient_steps: u64,
    /// LAC: the Polyak-averaged target actor (μ̄'s net, then log σ̄'s), which its
    /// critic's target uses; SAC: empty (its target is the Q nets' only).
    pub target_actor: Vec<MlpWeights>,
}

impl OffPolicyState {
    fn validate(&self) -> Result<(), DecodeError> {
        if self.critics.is_empty()
            || self.critics.len() > 4
            || self.targets.len() != self.critics.len()
            || self.critic_opts.len() != self.critics.len()
        {
            return Err(DecodeError::Invalid(format!(
                "off_policy: {} critics, {} targets, {} critic optimisers",
                self.critics.len(),
                self.targets.len(),
                self.critic_opts.len()
            )));
        }
        for (i, ((c, t), o)) in self
            .critics
            .iter()
            .zip(&self.targets)
            .zip(&self.critic_opts)
            .enumerate()
        {
            c.validate(&format!("off_policy.critics[{i}]"))?;
            t.validate(&format!("off_policy.targets[{i}]"))?;
            if c.sizes != t.sizes {
                return Err(DecodeError::Invalid(format!(
                    "off_policy: critic {i} sizes {:?} and its target's {:?} differ",
                    c.sizes, t.sizes
                )));
            }
            o.validate(&format!("off_policy.critic_opts[{i}]"), c.params.len())?;
        }
        for (name, v) in [
            ("log_alpha", self.log_alpha),
            ("log_lambda", self.log_lambda),
        ] {
            if !v.is_finite() {
                return Err(DecodeError::Invalid(format!(
                    "off_policy.{name} {v} is not finite"
                )));
            }
        }
        self.alpha_opt.validate("off_policy.alpha_opt", 1)?;
        self.lambda_opt.validate("off_policy.lambda_opt", 1)?;
        if !(self.target_actor.is_empty() || self.target_actor.len() == 2) {
            return Err(DecodeError::Invalid(format!(
                "off_policy: a target actor is two nets (μ̄, log σ̄), not {}",
                self.target_actor.len()
            )));
        }
        for (i, t) in self.target_actor.iter().enumerate() {
            t.validate(&format!("off_policy.target_actor[{i}]"))?;
        }
        Ok(())
    }
}

impl Message for Checkpoint {
    const KIND: MessageKind = MessageKind::Checkpoint;
    fn validate(&self) -> Result<(), DecodeError> {
        check_incarnation(self.incarnation)?;
        check_policy_shapes(&self.policy, &self.log_std, &self.critic, &self.normalizer)?;
        self.value.validate("value")?;
        if self.value.input_dim() as usize != self.normalizer.mean.len()
            || self.value.output_dim() != 1
        {
            return Err(DecodeError::Invalid(format!(
                "value net sizes {:?} do not fit",
                self.value.sizes
            )));
        }
        self.policy_opt
            .validate("policy_opt", self.policy.params.len() + self.log_std.len())?;
        self.value_opt
            .validate("value_opt", self.value.params.len())?;
        self.critic_opt
            .validate("critic_opt", self.critic.params.len())?;
        if !self.beta.is_finite() {
            return Err(DecodeError::Invalid(format!(
                "beta {} is not finite",
                self.beta
            )));
        }
        if let Some(h) = &self.squashed {
            h.validate(&self.policy, self.normalizer.mean.len() as u32)?;
        }
        if let Some(o) = &self.off_policy {
            o.validate()?;
            let actor = self.policy.params.len()
                - MlpWeights::last_layer_params(&self.policy.sizes)
                + self.squashed.as_ref().map_or(0, |h| h.log_std.params.len());
            o.actor_opt.validate("off_policy.actor_opt", actor)?;
        }
        Ok(())
    }
}
