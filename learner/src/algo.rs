//! POLYC: PPO whose advantage is shaped by a self-learned Lyapunov critic.
//!
//! This file is Algorithm 1 of Chang & Gao, read top to bottom in [`Polyc::update`]:
//! line 10–12 train the Lyapunov critic V_θ on the discretised Lyapunov risk, line 14–17
//! compute GAE and the Lyapunov-shaped advantage under the *updated* critic, line 18–21
//! take PPO-clip steps on the policy and regression steps on the value net V^r.
//!
//! The certifier closes a second loop: states where it found the decrease condition
//! false, and the closed loop's fixed points other than the equilibrium, come back as
//! [`Counterexamples`] and enter every later critic update's risk (see
//! [`PolycConfig::counterexample_weight`] and [`PolycConfig::fixed_point_weight`]).

use crate::ppo::{
    gae, policy_gradient, shaped_advantage, shaped_advantage_balanced, value_gradient, PolicyBatch,
};
use anyhow::{bail, Result};
use nalgebra::DMatrix;
use nn::{clip_global_norm, Adam, DiagGaussian, Mat, Mlp, MlpGrads, RunningNorm, Vector};
use proto::status::UpdateMetrics;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// The quantile of V over a minibatch's states that V at a non-equilibrium fixed point
/// is pushed up to (see [`PolycConfig::fixed_point_weight`]).
pub const FIXED_POINT_QUANTILE: f32 = 0.9;

/// Hyper-parameters of POLYC. Defaults are the ones that solve Pendulum (README).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolycConfig {
    /// Discount γ of the reward return.
    pub gamma: f32,
    /// GAE λ.
    pub gae_lambda: f32,
    /// PPO clip range ε.
    pub clip: f32,
    /// Passes over the batch for policy and value (PPO epochs).
    pub epochs: usize,
    /// Minibatch size for policy and value steps.
    pub minibatch: usize,
    /// Stop the policy's steps for the rest of an update once a minibatch's approximate
    /// KL divergence from the collecting policy exceeds 1.5 × this, as SB3's
    /// `target_kl` (the value net keeps its epochs). Many epochs on a small batch
    /// otherwise run the policy far from the data it was collected with (0 = off).
    pub target_kl: f32,
    /// Adam learning rate of policy (mean net and log-std) and value net.
    pub lr: f32,
    /// Linearly anneal `lr` (and `critic_lr`) to 0 over `anneal_steps` env steps (0 = off).
    pub anneal_steps: u64,
    /// Entropy bonus coefficient (0 = off).
    pub ent_coef: f32,
    /// Global gradient-norm clip for each net.
    pub max_grad_norm: f32,
    /// Normalise advantages per minibatch.
    pub norm_adv: bool,
    /// Initial log-std of the Gaussian policy.
    pub init_log_std: f32,
    /// Hidden layer widths of all three nets.
    pub hidden: Vec<usize>,
    /// β: weight of the Lyapunov term in the advantage; 0 is plain PPO.
    pub beta: f32,
    /// Lagrangian update of β with this step size (0 = fixed β, the paper's default).
    pub beta_lr: f32,
    /// Passes over the batch for the Lyapunov critic.
    pub critic_epochs: usize,
    /// Minibatch size for critic steps.
    pub critic_minibatch: usize,
    /// Adam learning rate of the Lyapunov critic.
    pub critic_lr: f32,
    /// Margin rate a in the Lie term `max(0, L V + a·V)` (0 = the paper's plain risk).
    pub risk_rate: f32,
    /// Weight μ of the positive-definiteness term `max(0, μ‖x − x*‖² − V(x))`
    /// (0 = off; distances in normalised observation space).
    pub risk_pd_weight: f32,
    /// Weight λ of a term `λ·V(s)` that presses V down wherever the other terms allow,
    /// so V settles on the smallest function that still decreases along transitions and
    /// stays above the positive-definiteness floor: its sublevel sets then follow the
    /// floor's bowl instead of the narrow valley along the swing-up (0 = off).
    pub risk_shrink_weight: f32,
    /// Normalise observations with running statistics.
    pub normalize_obs: bool,
    /// Train the critic on mean-action successors where workers send them (the
    /// deterministic closed loop the certifier checks) instead of sampled ones.
    pub critic_mean_transitions: bool,
    /// Weight of the certifier's counterexamples in the critic's risk: each buffered
    /// state s is paired with its successor s' under the current policy mean and adds
    /// this weight times the mean per-transition risk of those pairs, up to a
    /// minibatch of them per critic step (0 = off: the default, since weight 1 with the
    /// fixed-point hinge wrecked seed 0's critic; see README).
    pub counterexample_weight: f32,
    /// Weight of the hinge `max(0, q − V(p))` at non-equilibrium fixed points p, q the
    /// minibatch's 90 % quantile of V (no gradient through q): a fixed point cannot
    /// decrease, so V there is pushed above most of the domain, out of the sublevel set
    /// (0 = off, the default).
    pub fixed_point_weight: f32,
    /// Weight ρ of the successor's gradient in the decrease hinge, away from s* (1 = the
    /// risk's true gradient). At a stalled state (s' ≈ s) the true gradient lowers V by
    /// a per unit, so the closed loop's saddles sink to the level of the bulk; with
    /// ρ < 1 − a·Δt the hinge lifts V there instead, and the lift spreads back along the
    /// saddles' stable manifolds as the ridge a large sublevel set needs.
    pub risk_successor_weight: f32,
    /// Radius r (normalised observation space) inside which ρ and the stall floor blend
    /// out towards s* as ‖s − s*‖²/r², so the closed loop's own equilibrium is never lifted.
    pub risk_lift_radius: f32,
    /// Height κ of a floor `max(0, κ·exp(−‖s′ − s‖²/(σΔt)²)·min(1, ‖s − s*‖²/r²) − V(s))`
    /// where the closed loop stalls away from s* (its other fixed points and their
    /// neighbourhoods), read off the transitions; the decrease hinge carries the lift back
    /// along the stable manifolds (0 = off).
    pub risk_stall_floor: f32,
    /// Speed σ (normalised observation units per second) below which a transition counts
    /// as stalled for [`PolycConfig::risk_stall_floor`].
    pub risk_stall_speed: f32,
    /// In critic-only updates, anchor V(·)² and centre the positive-definiteness floor
    /// at the closed loop's own fixed point, read off the transitions (the state near
    /// s* that its mean-action successor moves least), instead of the nominal s*.
    pub equilibrium_from_data: bool,
    /// Scale the Lyapunov term min(0, −L V_θ) of the shaped advantage to the GAE
    /// advantages' spread (the ratio of the two batch standard deviations) before mixing,
    /// so that β weighs the two at its stated ratio whatever the critic's scale and Δt.
    /// Off, Algorithm 1's raw sum: with the quadrotor's Δt of 0.02 s the raw term is
    /// many times the advantages, and the policy learns only to keep V from rising,
    /// which sampling noise always does, so its σ collapses (README).
    pub balance_lyapunov_term: bool,
    /// Let the Lyapunov term shape the exploration σ too (Algorithm 1: one advantage for
    /// the whole policy). Off, the log-std's gradient is the PPO loss's on the unshaped
    /// GAE advantages Â, and A_L shapes the mean only: V_θ grows along a noisy step on
    /// average wherever it is convex (Jensen), so min(0, −L V_θ) penalises the noise
    /// itself, and on the quadrotor σ collapsed to a few hundredths before the mean had
    /// learnt to fly (README). The certificate is of the mean.
    pub lyapunov_shapes_std: bool,
}

impl Default for PolycConfig {
    fn default() -> Self {
        Self {
            gamma: 0.9,
            gae_lambda: 0.95,
            clip: 0.2,
            epochs: 20,
            minibatch: 64,
            target_kl: 0.05,
            lr: 1e-3,
            anneal_steps: 0,
            ent_coef: 0.005,
            max_grad_norm: 0.5,
            norm_adv: true,
            init_log_std: 0.0,
            hidden: vec![64, 64],
            beta: 0.5,
            beta_lr: 0.0,
            critic_epochs: 10,
            critic_minibatch: 64,
            critic_lr: 1e-3,
            risk_rate: 0.3,
            risk_pd_weight: 0.2,
            risk_shrink_weight: 0.0,
            normalize_obs: true,
            critic_mean_transitions: true,
            counterexample_weight: 0.0,
            fixed_point_weight: 0.0,
            risk_successor_weight: 1.0,
            risk_lift_radius: 0.5,
            risk_stall_floor: 0.0,
            risk_stall_speed: 0.5,
            equilibrium_from_data: true,
            balance_lyapunov_term: false,
            lyapunov_shapes_std: true,
        }
    }
}

impl PolycConfig {
    /// Rejects values no run can use, naming the field and value.
    pub fn validate(&self) -> Result<()> {
        let unit = |name: &str, v: f32| -> Result<()> {
            if !(0.0..=1.0).contains(&v) {
                bail!("{name} = {v} must be in [0, 1]");
            }
            Ok(())
        };
        unit("gamma", self.gamma)?;
        unit("gae_lambda", self.gae_lambda)?;
        unit("beta", self.beta)?;
        unit("risk_successor_weight", self.risk_successor_weight)?;
        if !(self.target_kl.is_finite() && self.target_kl >= 0.0) {
            bail!(
                "target_kl = {} must be a non-negative number (0 = off)",
                self.target_kl
            );
        }
        for (name, v) in [
            ("risk_lift_radius", self.risk_lift_radius),
            ("risk_stall_speed", self.risk_stall_speed),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bail!("{name} = {v} must be a positive number");
            }
        }
        for (name, v) in [
            ("clip", self.clip),
            ("lr", self.lr),
            ("critic_lr", self.critic_lr),
            ("max_grad_norm", self.max_grad_norm),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bail!("{name} = {v} must be a positive number");
            }
        }
        for (name, v) in [
            ("ent_coef", self.ent_coef),
            ("beta_lr", self.beta_lr),
            ("risk_rate", self.risk_rate),
            ("risk_pd_weight", self.risk_pd_weight),
            ("risk_shrink_weight", self.risk_shrink_weight),
            ("counterexample_weight", self.counterexample_weight),
            ("fixed_point_weight", self.fixed_point_weight),
            ("risk_stall_floor", self.risk_stall_floor),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bail!("{name} = {v} must be a non-negative number");
            }
        }
        for (name, v) in [
            ("epochs", self.epochs),
            ("minibatch", self.minibatch),
            ("critic_minibatch", self.critic_minibatch),
        ] {
            if v == 0 {
                bail!("{name} must be at least 1");
            }
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            bail!(
                "hidden = {:?} needs at least one non-zero layer width",
                self.hidden
            );
        }
        if !self.init_log_std.is_finite() {
            bail!("init_log_std = {} must be finite", self.init_log_std);
        }
        Ok(())
    }
}

/// One update's worth of on-policy data, time-major per segment, raw observations.
pub struct Segment<'a> {
    pub n_envs: usize,
    pub n_steps: usize,
    pub obs: &'a [f32],
    pub next_obs: &'a [f32],
    pub actions: &'a [f32],
    pub log_probs: &'a [f32],
    pub rewards: &'a [f32],
    pub terminated: &'a [bool],
    pub truncated: &'a [bool],
    /// Successor under the policy mean (empty if the worker did not send it).
    pub next_obs_mean: &'a [f32],
}

impl<'a> Segment<'a> {
    /// A view of a worker's batch (already validated by the decoder).
    pub fn of(b: &'a proto::TransitionBatch) -> Self {
        Self {
            n_envs: b.n_envs as usize,
            n_steps: b.n_steps as usize,
            obs: &b.obs,
            next_obs: &b.next_obs,
            actions: &b.actions,
            log_probs: &b.log_probs,
            rewards: &b.rewards,
            terminated: &b.terminated,
            truncated: &b.truncated,
            next_obs_mean: &b.next_obs_mean,
        }
    }
}

/// What one update reports: the published figures ([`UpdateMetrics`], embedded as they
/// are in the learner's metrics) and the learner's own counters.
#[derive(Clone, Debug, Default)]
pub struct UpdateStats {
    pub metrics: UpdateMetrics,
    pub transitions: usize,
    pub skipped_nonfinite_steps: u64,
    /// Counterexample states and fixed points that entered this update's critic risk.
    pub counterexamples: usize,
    pub fixed_points: usize,
}

/// States the certifier reported, in state coordinates, with the environment that
/// steps them. The learner otherwise sees only transitions; a counterexample is a bare
/// state, so its successor under the current policy mean is simulated here (as
/// [`crate::fit`] and the actors do), one step per state and update.
#[derive(Clone)]
pub struct Counterexamples {
    pub env: Arc<dyn envs::Env>,
    /// States where the decrease condition failed, `state_dim` each.
    pub states: Vec<Vec<f64>>,
    /// Fixed points of the closed loop other than the equilibrium, `state_dim` each.
    pub fixed_points: Vec<Vec<f64>>,
}

/// One update's counterexample pairs and fixed points as observations.
struct Probes {
    cex: Mat,
    cex_next: Mat,
    fixed: Mat,
}

impl Probes {
    fn normalized(&self, norm: &RunningNorm) -> Self {
        Self {
            cex: norm.normalized(&self.cex),
            cex_next: norm.normalized(&self.cex_next),
            fixed: norm.normalized(&self.fixed),
        }
    }
}

/// Column layout of one critic step's forward pass:
/// `[s (m) | s' (m) | s* | c (kc) | c' (kc) | p (kf)]`: `m` transitions of the batch,
/// the equilibrium, `kc` counterexample pairs and `kf` fixed points.
#[derive(Clone, Copy, Debug)]
pub struct Columns {
    pub m: usize,
    pub kc: usize,
    pub kf: usize,
}

impl Columns {
    /// The column of s*.
    pub fn eq(&self) -> usize {
        2 * self.m
    }
    /// The column of counterexample state c_j.
    pub fn cex(&self, j: usize) -> usize {
        2 * self.m + 1 + j
    }
    /// The column of c_j's successor c'_j.
    pub fn cex_next(&self, j: usize) -> usize {
        2 * self.m + 1 + self.kc + j
    }
    /// The column of fixed point p_j.
    pub fn fixed(&self, j: usize) -> usize {
        2 * self.m + 1 + 2 * self.kc + j
    }
    /// Columns in all.
    pub fn total(&self) -> usize {
        2 * self.m + 1 + 2 * self.kc + self.kf
    }
}

/// The risk of one critic step and its gradient with respect to the critic's outputs.
#[derive(Clone, Debug)]
pub struct StepRisk {
    /// The batch's risk: mean per-transition risk plus V(s*)² (what `lyapunov_risk`
    /// reports, comparable with and without counterexamples).
    pub batch: f64,
    /// Mean per-transition risk of the counterexample pairs (unweighted; 0 if none).
    pub counterexample: f64,
    /// Mean fixed-point hinge (unweighted; 0 if none).
    pub fixed_point: f64,
    /// `batch + counterexample_weight·counterexample + fixed_point_weight·fixed_point`.
    pub total: f64,
    /// ∂total/∂V at every column (`1 × cols.total()`), the decrease hinge's successor
    /// columns scaled by [`PolycConfig::risk_successor_weight`] (exact when it is 1).
    pub grad: Mat,
}

/// The `p` quantile (nearest rank) of `v`; NaN sorts last.
pub fn quantile(v: &[f32], p: f32) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    s[((s.len() - 1) as f32 * p).round() as usize]
}

/// The learner's state: the three nets, their optimisers and the normaliser.
#[derive(Clone)]
pub struct Polyc {
    pub cfg: PolycConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Δt of the environment, for the discretised Lie derivative.
    pub dt: f32,
    /// The equilibrium s* as a raw observation.
    pub equilibrium_obs: Vec<f32>,
    pub policy: Mlp,
    pub dist: DiagGaussian,
    pub value: Mlp,
    pub critic: Mlp,
    pub norm: RunningNorm,
    pub policy_opt: Adam,
    pub value_opt: Adam,
    pub critic_opt: Adam,
    pub beta: f32,
    /// When set, [`Polyc::update`] trains only the Lyapunov critic: policy, value net and
    /// observation normaliser stay fixed (the critic-consolidation phase, see
    /// `LearnerConfig::critic_polish_updates`).
    pub policy_frozen: bool,
    /// States from the certifier that every update adds to the critic's risk (None or
    /// empty: the plain risk).
    pub counterexamples: Option<Counterexamples>,
    pub rng: StdRng,
}

/// Layer sizes `[input, hidden…, output]` (shared with [`crate::sac`]).
pub(crate) fn sizes(input: usize, hidden: &[usize], output: usize) -> Vec<usize> {
    let mut s = vec![input];
    s.extend_from_slice(hidden);
    s.push(output);
    s
}

impl Polyc {
    pub fn new(
        cfg: PolycConfig,
        spec: &envs::EnvSpec,
        equilibrium_obs: Vec<f32>,
        seed: u64,
    ) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let (od, ad) = (spec.obs_dim, spec.act_dim);
        let policy = Mlp::new(&sizes(od, &cfg.hidden, ad), 0.01, &mut rng);
        let value = Mlp::new(&sizes(od, &cfg.hidden, 1), 1.0, &mut rng);
        let critic = Mlp::new(&sizes(od, &cfg.hidden, 1), 1.0, &mut rng);
        let dist = DiagGaussian::new(ad, cfg.init_log_std);
        Self {
            policy_opt: Adam::new(policy.n_params() + ad, cfg.lr),
            value_opt: Adam::new(value.n_params(), cfg.lr),
            critic_opt: Adam::new(critic.n_params(), cfg.critic_lr),
            norm: RunningNorm::new(od, 10.0, cfg.normalize_obs),
            beta: cfg.beta,
            policy_frozen: false,
            counterexamples: None,
            obs_dim: od,
            act_dim: ad,
            dt: spec.dt as f32,
            equilibrium_obs,
            policy,
            dist,
            value,
            critic,
            rng,
            cfg,
        }
    }

    /// Sets the learning rates of all three optimisers for linear annealing at `env_steps`.
    pub fn anneal(&mut self, env_steps: u64) {
        if self.cfg.anneal_steps == 0 {
            return;
        }
        let frac = (1.0 - env_steps as f64 / self.cfg.anneal_steps as f64).max(0.0) as f32;
        self.policy_opt.lr = self.cfg.lr * frac;
        self.value_opt.lr = self.cfg.lr * frac;
        self.critic_opt.lr = self.cfg.critic_lr * frac;
    }

    /// Sets the critic's learning rate to `fraction` of `critic_lr` (a separate critic
    /// schedule, for the critic-only phases).
    pub fn anneal_critic(&mut self, fraction: f32) {
        self.critic_opt.lr = self.cfg.critic_lr * fraction.clamp(0.0, 1.0);
    }

    /// One iteration of Algorithm 1 on the segments gathered for this policy version.
    pub fn update(&mut self, segments: &[Segment]) -> Result<UpdateStats> {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let n: usize = segments.iter().map(|s| s.n_envs * s.n_steps).sum();
        if n == 0 {
            bail!("update called with no transitions");
        }
        // Flatten every segment into one column-per-transition batch.
        let mut obs = Vec::with_capacity(n * od);
        let mut next_obs = Vec::with_capacity(n * od);
        let mut actions = Vec::with_capacity(n * ad);
        let mut old_logp = Vec::with_capacity(n);
        let mut critic_next = Vec::with_capacity(n * od);
        for s in segments {
            obs.extend_from_slice(s.obs);
            next_obs.extend_from_slice(s.next_obs);
            if self.cfg.critic_mean_transitions && !s.next_obs_mean.is_empty() {
                critic_next.extend_from_slice(s.next_obs_mean);
            } else {
                critic_next.extend_from_slice(s.next_obs);
            }
            actions.extend_from_slice(s.actions);
            old_logp.extend_from_slice(s.log_probs);
        }
        let raw_obs = Mat::from_vec(od, n, obs);
        let raw_next = Mat::from_vec(od, n, next_obs);
        let actions = Mat::from_vec(ad, n, actions);
        let old_logp = Vector::from_vec(old_logp);
        let probes = self.counterexample_probes();

        // Observation statistics include this batch (as VecNormalize does on collection),
        // unless the policy is frozen: the normaliser is part of the policy.
        if !self.policy_frozen {
            self.norm.update(&raw_obs);
        }
        let obs = self.norm.normalized(&raw_obs);
        let next = self.norm.normalized(&raw_next);
        let critic_next = self.norm.normalized(&Mat::from_vec(od, n, critic_next));
        let mut eq = Mat::from_column_slice(od, 1, &self.equilibrium_obs);
        self.norm.apply(&mut eq);
        let nominal_eq = eq.clone();
        if self.policy_frozen && self.cfg.equilibrium_from_data {
            if let Some(k) = closed_loop_fixed_point(&obs, &critic_next, &eq) {
                eq = Mat::from_column_slice(od, 1, obs.column(k).as_slice());
            }
        }
        let probes = probes.normalized(&self.norm);

        let mut stats = UpdateStats {
            transitions: n,
            ..Default::default()
        };

        // Lines 10–12: train V_θ on the discretised Lyapunov risk over the buffer.
        stats.metrics.lyapunov_risk =
            self.train_critic(&obs, &critic_next, &eq, &probes, &mut stats);
        if probes.cex.ncols() > 0 {
            let lie = self.lie_derivative(&probes.cex, &probes.cex_next);
            let v = self.critic.forward(&probes.cex);
            let a = self.cfg.risk_rate;
            let bad = lie.iter().zip(v.iter()).filter(|(&l, &v)| l + a * v >= 0.0);
            stats.metrics.counterexample_violation_fraction =
                Some(bad.count() as f64 / probes.cex.ncols() as f64);
        }
        if self.policy_frozen {
            let lie = self.lie_derivative(&obs, &critic_next);
            self.critic_stats(&obs, &nominal_eq, &lie, &mut stats);
            stats.metrics.beta = self.beta as f64;
            return Ok(stats);
        }

        // Line 14–16: GAE(λ) advantages and returns under the value net V^r.
        let v_obs = self.value.forward(&obs);
        let v_next = self.value.forward(&next);
        let (adv, returns) = gae(
            segments,
            v_obs.as_slice(),
            v_next.as_slice(),
            self.cfg.gamma,
            self.cfg.gae_lambda,
        );

        // Line 17: A_L = (1 − β)·Â + β·min(0, −L V_θ), with L V_θ under the updated critic.
        let lie = self.lie_derivative(&obs, &next);
        self.critic_stats(&obs, &eq, &lie, &mut stats);
        let adv_l = if self.cfg.balance_lyapunov_term {
            shaped_advantage_balanced(&adv, &lie, self.beta)
        } else {
            shaped_advantage(&adv, &lie, self.beta)
        };

        // Optional Lagrangian step on β (paper, end of Section IV.B): β ← β + α·E[L V].
        if self.cfg.beta_lr > 0.0 {
            let mean_lie = lie.iter().map(|&l| l as f64).sum::<f64>() / n as f64;
            self.beta = (self.beta + self.cfg.beta_lr * mean_lie as f32).clamp(0.0, 1.0);
        }
        stats.metrics.beta = self.beta as f64;

        // Lines 18–21: PPO-clip on the policy, regression of V^r on the returns.
        let std_adv = (!self.cfg.lyapunov_shapes_std && self.beta > 0.0).then_some(&adv[..]);
        self.train_policy_and_value(
            &obs, &actions, &old_logp, &adv_l, std_adv, &returns, &mut stats,
        );
        Ok(stats)
    }

    fn critic_stats(&self, obs: &Mat, eq: &Mat, lie: &[f32], stats: &mut UpdateStats) {
        let crit_obs = self.critic.forward(obs);
        stats.metrics.critic_min = crit_obs.min() as f64;
        stats.metrics.critic_max = crit_obs.max() as f64;
        stats.metrics.critic_at_equilibrium = self.critic.forward(eq)[0] as f64;
        stats.metrics.lie_violation_fraction =
            lie.iter().filter(|&&l| l >= 0.0).count() as f64 / lie.len().max(1) as f64;
    }

    /// (V_θ(s') − V_θ(s)) / Δt for every transition, under the current critic.
    pub fn lie_derivative(&self, obs: &Mat, next: &Mat) -> Vec<f32> {
        let v = self.critic.forward(obs);
        let vn = self.critic.forward(next);
        v.iter()
            .zip(vn.iter())
            .map(|(&a, &b)| (b - a) / self.dt)
            .collect()
    }

    /// Counterexample pairs (s, s' = F(s) with F one step of the current policy mean)
    /// and fixed points, as raw observations; empty where their weight is 0. Called
    /// before the update changes the policy or the normaliser, so F is the closed loop
    /// the actors ran and the certifier checked.
    fn counterexample_probes(&self) -> Probes {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let empty = Probes {
            cex: Mat::zeros(od, 0),
            cex_next: Mat::zeros(od, 0),
            fixed: Mat::zeros(od, 0),
        };
        let Some(c) = &self.counterexamples else {
            return empty;
        };
        let env = c.env.as_ref();
        let sd = env.spec().state_dim;
        // The service validates; a state of the wrong length or not finite is skipped
        // rather than allowed to panic in the environment.
        let usable = |states: &[Vec<f64>], weight: f32| -> Vec<Vec<f64>> {
            if weight <= 0.0 {
                return Vec::new();
            }
            states
                .iter()
                .filter(|s| s.len() == sd && s.iter().all(|v| v.is_finite()))
                .cloned()
                .collect()
        };
        let observe = |states: &[Vec<f64>]| -> Mat {
            let mut o = vec![0.0f32; states.len() * od];
            for (s, out) in states.iter().zip(o.chunks_mut(od)) {
                env.observe(s, out);
            }
            Mat::from_vec(od, states.len(), o)
        };
        let states = usable(&c.states, self.cfg.counterexample_weight);
        let fixed = usable(&c.fixed_points, self.cfg.fixed_point_weight);
        if states.is_empty() && fixed.is_empty() {
            return empty;
        }
        let cex = observe(&states);
        let next: Vec<Vec<f64>> = if states.is_empty() {
            Vec::new()
        } else {
            let mean = self.policy.forward(&self.norm.normalized(&cex));
            states
                .iter()
                .zip(mean.as_slice().chunks(ad))
                .map(|(s, a)| {
                    let mut s = s.clone();
                    env.step(&mut s, a);
                    s
                })
                .collect()
        };
        Probes {
            cex,
            cex_next: observe(&next),
            fixed: observe(&fixed),
        }
    }

    /// Minimises the discretised Lyapunov risk
    /// `mean(max(−V(s), 0) + max(0, L V(s) + a·V(s)) + pd(s)) + V(s*)²` over minibatches,
    /// plus the counterexample and fixed-point terms of [`Polyc::step_risk`];
    /// returns the batch's mean risk of the last epoch.
    fn train_critic(
        &mut self,
        obs: &Mat,
        next: &Mat,
        eq: &Mat,
        probes: &Probes,
        stats: &mut UpdateStats,
    ) -> f64 {
        let n = obs.ncols();
        let od = self.obs_dim;
        let mb = self.cfg.critic_minibatch.min(n);
        // Up to a minibatch of counterexamples per step, cycling through all of them in
        // shuffled order; every fixed point in every step (there are few).
        let nc = probes.cex.ncols();
        let kc = nc.min(self.cfg.critic_minibatch);
        let kf = probes.fixed.ncols();
        stats.counterexamples = nc;
        stats.fixed_points = kf;
        let mut idx: Vec<usize> = (0..n).collect();
        let mut cidx: Vec<usize> = (0..nc).collect();
        let mut cursor = nc;
        let mut grads = self.critic.zero_grads();
        let mut last_epoch_risk = 0.0;
        let (mut last_cex, mut last_fp) = (None, None);
        for _ in 0..self.cfg.critic_epochs {
            idx.shuffle(&mut self.rng);
            let (mut epoch_risk, mut epoch_cex, mut epoch_fp, mut steps) = (0.0, 0.0, 0.0, 0);
            for chunk in idx.chunks(mb) {
                let m = chunk.len();
                let cols = Columns { m, kc, kf };
                // One pass over all columns so a single backward gives all terms.
                let mut x = Mat::zeros(od, cols.total());
                for (k, &i) in chunk.iter().enumerate() {
                    x.column_mut(k).copy_from(&obs.column(i));
                    x.column_mut(m + k).copy_from(&next.column(i));
                }
                x.column_mut(cols.eq()).copy_from(&eq.column(0));
                for j in 0..kc {
                    if cursor == nc {
                        cidx.shuffle(&mut self.rng);
                        cursor = 0;
                    }
                    let i = cidx[cursor];
                    cursor += 1;
                    x.column_mut(cols.cex(j)).copy_from(&probes.cex.column(i));
                    x.column_mut(cols.cex_next(j))
                        .copy_from(&probes.cex_next.column(i));
                }
                for j in 0..kf {
                    x.column_mut(cols.fixed(j))
                        .copy_from(&probes.fixed.column(j));
                }
                let r = self.critic_gradient(&x, cols, &mut grads);
                let norm = clip_global_norm(&mut grads.slices_mut(), self.cfg.max_grad_norm);
                if !norm.is_finite() {
                    stats.skipped_nonfinite_steps += 1;
                    continue;
                }
                self.critic_opt
                    .step(&mut self.critic.param_slices_mut(), &grads.slices());
                epoch_risk += r.batch * m as f64;
                epoch_cex += r.counterexample;
                epoch_fp += r.fixed_point;
                steps += 1;
            }
            last_epoch_risk = epoch_risk / n as f64;
            if steps > 0 {
                last_cex = (kc > 0).then(|| epoch_cex / steps as f64);
                last_fp = (kf > 0).then(|| epoch_fp / steps as f64);
            }
        }
        stats.metrics.counterexample_risk = last_cex;
        stats.metrics.fixed_point_risk = last_fp;
        last_epoch_risk
    }

    /// [`Polyc::step_risk`] of the critic on the columns `cols` of `x`, `q` the
    /// [`FIXED_POINT_QUANTILE`] of V over the minibatch's states, with the critic's
    /// parameter gradient of its total written into `grads` (overwritten).
    pub fn critic_gradient(&self, x: &Mat, cols: Columns, grads: &mut MlpGrads) -> StepRisk {
        let (out, tape) = self.critic.forward_train(x);
        let q = quantile(&out.as_slice()[..cols.m], FIXED_POINT_QUANTILE);
        let r = self.step_risk(x, &out, cols, q);
        grads.fill_zero();
        self.critic.backward(&tape, &r.grad, grads);
        r
    }

    /// The risk of one critic step, given the critic's outputs `out` on the columns
    /// `cols` of `x` (normalised observations), and its gradient with respect to `out`:
    ///
    /// - batch: `mean_k ℓ(s_k, s'_k) + V(s*)²`,
    /// - counterexamples: `mean_j ℓ(c_j, c'_j)`, weight `counterexample_weight`,
    /// - fixed points: `mean_j max(0, q − V(p_j))`, weight `fixed_point_weight`, with `q`
    ///   held constant (the caller passes the minibatch's quantile),
    ///
    /// where `ℓ(s, s') = max(−V(s), 0) + max(0, (V(s') − V(s))/Δt + a·V(s)) + λ·V(s)
    /// + max(0, μ‖s − s*‖² − V(s)) + max(0, stall(s, s′) − V(s))`, the stall floor of
    /// [`PolycConfig::risk_stall_floor`].
    pub fn step_risk(&self, x: &Mat, out: &Mat, cols: Columns, q: f32) -> StepRisk {
        let mut g = Mat::zeros(1, cols.total());
        let (m, e) = (cols.m, cols.eq());
        let inv = 1.0 / m as f32;
        let mut batch = 0.0f64;
        for k in 0..m {
            batch += self.transition_risk(x, out, &mut g, k, m + k, e, inv);
        }
        let v_eq = out[e];
        batch = batch / m as f64 + (v_eq * v_eq) as f64;
        g[e] = 2.0 * v_eq;

        let wc = self.cfg.counterexample_weight;
        let mut counterexample = 0.0f64;
        if cols.kc > 0 {
            let scale = wc / cols.kc as f32;
            for j in 0..cols.kc {
                counterexample +=
                    self.transition_risk(x, out, &mut g, cols.cex(j), cols.cex_next(j), e, scale);
            }
            counterexample /= cols.kc as f64;
        }

        let wf = self.cfg.fixed_point_weight;
        let mut fixed_point = 0.0f64;
        if cols.kf > 0 {
            let scale = wf / cols.kf as f32;
            for j in 0..cols.kf {
                let c = cols.fixed(j);
                let hinge = q - out[c];
                if hinge > 0.0 {
                    fixed_point += hinge as f64;
                    g[c] -= scale;
                }
            }
            fixed_point /= cols.kf as f64;
        }
        StepRisk {
            batch,
            counterexample,
            fixed_point,
            total: batch + wc as f64 * counterexample + wf as f64 * fixed_point,
            grad: g,
        }
    }

    /// The per-transition risk ℓ(s, s') of [`Polyc::step_risk`] for s at column `i` and
    /// s' at column `j` of `x` (`eq` the column of s*); adds `scale`·∂ℓ/∂V to `g`.
    #[allow(clippy::too_many_arguments)]
    fn transition_risk(
        &self,
        x: &Mat,
        out: &Mat,
        g: &mut Mat,
        i: usize,
        j: usize,
        eq: usize,
        scale: f32,
    ) -> f64 {
        let (dt, a, mu) = (self.dt, self.cfg.risk_rate, self.cfg.risk_pd_weight);
        let shrink = self.cfg.risk_shrink_weight;
        let (v, vn) = (out[i], out[j]);
        let d2: f32 = (0..self.obs_dim)
            .map(|r| (x[(r, i)] - x[(r, eq)]).powi(2))
            .sum();
        let mut risk = 0.0f64;
        if v < 0.0 {
            risk += -v as f64;
            g[i] -= scale;
        }
        let lie = (vn - v) / dt + a * v;
        if lie > 0.0 {
            risk += lie as f64;
            g[j] += scale * self.successor_weight(d2) / dt;
            g[i] += scale * (a - 1.0 / dt);
        }
        if shrink > 0.0 {
            risk += (shrink * v) as f64;
            g[i] += scale * shrink;
        }
        let kappa = self.cfg.risk_stall_floor;
        if kappa > 0.0 {
            let speed2: f32 = (0..self.obs_dim)
                .map(|r| (x[(r, j)] - x[(r, i)]).powi(2))
                .sum::<f32>()
                / (dt * dt);
            let sigma = self.cfg.risk_stall_speed;
            let floor = kappa * (-speed2 / (sigma * sigma)).exp() * self.lift_gate(d2);
            if floor > v {
                risk += (floor - v) as f64;
                g[i] -= scale;
            }
        }
        if mu > 0.0 {
            let pd = mu * d2 - v;
            if pd > 0.0 {
                risk += pd as f64;
                g[i] -= scale;
            }
        }
        risk
    }

    /// ρ of [`PolycConfig::risk_successor_weight`] at squared distance `d2` from s*:
    /// 1 at s*, blending to ρ at `risk_lift_radius`.
    fn successor_weight(&self, d2: f32) -> f32 {
        let rho = self.cfg.risk_successor_weight;
        if rho >= 1.0 {
            return 1.0;
        }
        1.0 - (1.0 - rho) * self.lift_gate(d2)
    }

    /// `min(1, d2/r²)`, r = `risk_lift_radius`: 0 at s*, 1 from the radius on.
    fn lift_gate(&self, d2: f32) -> f32 {
        let r = self.cfg.risk_lift_radius;
        (d2 / (r * r)).min(1.0)
    }

    /// PPO-clip epochs on `adv` and value regression on `returns`; with `std_adv`, the
    /// log-std's gradient comes from the loss on those advantages instead.
    #[allow(clippy::too_many_arguments)]
    fn train_policy_and_value(
        &mut self,
        obs: &Mat,
        actions: &Mat,
        old_logp: &Vector,
        adv: &[f32],
        std_adv: Option<&[f32]>,
        returns: &[f32],
        stats: &mut UpdateStats,
    ) {
        let n = obs.ncols();
        let (od, ad) = (self.obs_dim, self.act_dim);
        let mb = self.cfg.minibatch.min(n);
        let clip = self.cfg.clip;
        let mut idx: Vec<usize> = (0..n).collect();
        let mut pgrads = self.policy.zero_grads();
        let mut vgrads = self.value.zero_grads();
        let (mut pl, mut vl, mut kl, mut cf) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        let (mut steps, mut policy_steps, mut policy_samples) = (0usize, 0usize, 0usize);
        // Set once a minibatch's KL passes 1.5 × target_kl: no more policy steps.
        let mut policy_stopped = false;
        for epoch in 0..self.cfg.epochs {
            if epoch == 1 {
                // The nets in memory are half updated: a kill test's moment.
                proto::failpoint::hit("update");
            }
            idx.shuffle(&mut self.rng);
            for chunk in idx.chunks(mb) {
                let m = chunk.len();
                let x = gather(obs, chunk, od);
                let a = gather(actions, chunk, ad);
                let normalised = |adv: &[f32]| -> Vec<f32> {
                    let mut adv_mb: Vec<f32> = chunk.iter().map(|&i| adv[i]).collect();
                    if self.cfg.norm_adv && m > 1 {
                        let mean = adv_mb.iter().sum::<f32>() / m as f32;
                        let var =
                            adv_mb.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / (m - 1) as f32;
                        let sd = var.sqrt() + 1e-8;
                        adv_mb.iter_mut().for_each(|x| *x = (*x - mean) / sd);
                    }
                    adv_mb
                };
                let adv_mb = normalised(adv);

                // Policy: L = −mean(min(r·A, clip(r)·A)) − c_ent·H, until the policy
                // has moved target_kl away from the one that collected the batch.
                if !policy_stopped {
                    let old_lp: Vec<f32> = chunk.iter().map(|&i| old_logp[i]).collect();
                    let mut loss_on = |advantages: &[f32]| {
                        let batch = PolicyBatch {
                            obs: &x,
                            actions: &a,
                            old_log_probs: &old_lp,
                            advantages,
                        };
                        policy_gradient(
                            &self.policy,
                            &self.dist,
                            &batch,
                            clip,
                            self.cfg.ent_coef,
                            &mut pgrads,
                        )
                    };
                    // The log-std's gradient on the unshaped advantages, if asked for
                    // (the net's gradient of this pass is overwritten by the next).
                    let std_grad = std_adv.map(|std_adv| loss_on(&normalised(std_adv)).d_log_std);
                    let loss = loss_on(&adv_mb);
                    let target = self.cfg.target_kl as f64;
                    if target > 0.0 && loss.kl_sum / m as f64 > 1.5 * target {
                        policy_stopped = true;
                        stats.metrics.policy_epochs_stopped_at = Some(epoch as u64);
                    } else {
                        pl += loss.surrogate;
                        kl += loss.kl_sum;
                        cf += loss.clipped as f64;
                        policy_steps += 1;
                        policy_samples += m;
                        let mut g_logstd = std_grad.unwrap_or(loss.d_log_std);
                        let mut gs = pgrads.slices_mut();
                        gs.push(g_logstd.as_mut_slice());
                        let norm = clip_global_norm(&mut gs, self.cfg.max_grad_norm);
                        if norm.is_finite() {
                            let mut ps = self.policy.param_slices_mut();
                            ps.push(self.dist.log_std.as_mut_slice());
                            let mut gsr: Vec<&[f32]> = pgrads.slices();
                            gsr.push(g_logstd.as_slice());
                            self.policy_opt.step(&mut ps, &gsr);
                        } else {
                            stats.skipped_nonfinite_steps += 1;
                        }
                    }
                }

                // Value: L = ½·mean((V^r(s) − G)²).
                let ret: Vec<f32> = chunk.iter().map(|&i| returns[i]).collect();
                vl += value_gradient(&self.value, &x, &ret, &mut vgrads);
                let norm = clip_global_norm(&mut vgrads.slices_mut(), self.cfg.max_grad_norm);
                if norm.is_finite() {
                    self.value_opt
                        .step(&mut self.value.param_slices_mut(), &vgrads.slices());
                } else {
                    stats.skipped_nonfinite_steps += 1;
                }
                steps += 1;
            }
        }
        let samples = policy_samples.max(1) as f64;
        stats.metrics.policy_loss = pl / policy_steps.max(1) as f64;
        stats.metrics.value_loss = vl / steps as f64;
        stats.metrics.approx_kl = kl / samples;
        stats.metrics.clip_fraction = cf / samples;
        stats.metrics.entropy = self.dist.entropy() as f64;
    }
}

/// Squared distance (normalised observation space) within which a transition's state
/// can stand for the closed loop's own equilibrium.
pub const FIXED_POINT_SEARCH_RADIUS2: f32 = 0.25;

/// The column of `obs` within [`FIXED_POINT_SEARCH_RADIUS2`] of `eq` whose successor
/// moves least: episodes that have converged sit on the closed loop's fixed point, so
/// this is that fixed point to the data's precision (None if no state is that close).
fn closed_loop_fixed_point(obs: &Mat, next: &Mat, eq: &Mat) -> Option<usize> {
    let dist2 = |a: &Mat, i: usize, b: &Mat, j: usize| -> f32 {
        a.column(i)
            .iter()
            .zip(b.column(j).iter())
            .map(|(x, y)| (x - y).powi(2))
            .sum()
    };
    (0..obs.ncols())
        .filter(|&k| dist2(obs, k, eq, 0) < FIXED_POINT_SEARCH_RADIUS2)
        .map(|k| (k, dist2(obs, k, next, k)))
        .filter(|(_, m)| m.is_finite())
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(k, _)| k)
}

/// Copies the chosen columns of `m` (each `rows` long) into a new matrix.
fn gather(m: &Mat, cols: &[usize], rows: usize) -> Mat {
    let src = m.as_slice();
    let mut out = Vec::with_capacity(cols.len() * rows);
    for &c in cols {
        out.extend_from_slice(&src[c * rows..(c + 1) * rows]);
    }
    DMatrix::from_vec(rows, cols.len(), out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;
    use std::f64::consts::PI;

    fn pendulum() -> (Arc<dyn envs::Env>, envs::EnvSpec, Vec<f32>) {
        let env = envs::make("pendulum").unwrap();
        let spec = env.spec().clone();
        let mut eq = vec![0.0f32; spec.obs_dim];
        env.observe(&spec.equilibrium, &mut eq);
        (env, spec, eq)
    }

    /// A small agent whose risk has every term switched on.
    fn agent(counterexample_weight: f32, fixed_point_weight: f32) -> Polyc {
        let (_, spec, eq) = pendulum();
        let cfg = PolycConfig {
            hidden: vec![16, 16],
            risk_rate: 0.3,
            risk_pd_weight: 0.2,
            risk_shrink_weight: 0.05,
            risk_stall_floor: 1.5,
            risk_stall_speed: 30.0,
            risk_lift_radius: 1.0,
            counterexample_weight,
            fixed_point_weight,
            ..PolycConfig::default()
        };
        Polyc::new(cfg, &spec, eq, 7)
    }

    fn random_columns(cols: Columns, rng: &mut StdRng) -> Mat {
        let mut x = Mat::from_fn(3, cols.total(), |_, _| rng.gen_range(-1.5..1.5));
        x.column_mut(cols.eq()).fill(0.0);
        x
    }

    /// Checks `analytic` = ∂f/∂V at `out` entry by entry against finite differences. The
    /// risk is piecewise linear in V (plus V(s*)²), so one-sided differences are exact up
    /// to rounding; where the two sides disagree a kink lies within `h`, and the analytic
    /// value must be one of the two sides' slopes. Returns how many kinks were met.
    fn check_gradient(analytic: &Mat, out: &Mat, f: impl Fn(&Mat) -> f64, what: &str) -> usize {
        let h = 1e-3f32;
        let close = |g: f64, w: f64| (g - w).abs() <= 1e-3 * w.abs() + 2e-3;
        let mut kinks = 0;
        for k in 0..out.len() {
            let (mut p, mut m) = (out.clone(), out.clone());
            p[k] += h;
            m[k] -= h;
            let f0 = f(out);
            let fwd = (f(&p) - f0) / (p[k] - out[k]) as f64;
            let bwd = (f0 - f(&m)) / (out[k] - m[k]) as f64;
            let g = analytic[k] as f64;
            if close(fwd, bwd) {
                assert!(
                    close(g, 0.5 * (fwd + bwd)),
                    "{what}: ∂risk/∂V[{k}] analytic {g}, finite difference {}",
                    0.5 * (fwd + bwd)
                );
            } else {
                kinks += 1;
                assert!(
                    close(g, fwd) || close(g, bwd),
                    "{what}: ∂risk/∂V[{k}] analytic {g}, one-sided differences {bwd} / {fwd}"
                );
            }
        }
        kinks
    }

    #[test]
    fn step_risk_gradient_matches_finite_differences() {
        let mut rng = StdRng::seed_from_u64(3);
        for (cols, wc, wf) in [
            (Columns { m: 8, kc: 0, kf: 0 }, 0.0, 0.0),
            (Columns { m: 8, kc: 5, kf: 0 }, 3.0, 0.0),
            (Columns { m: 8, kc: 0, kf: 4 }, 0.0, 2.0),
            (Columns { m: 8, kc: 5, kf: 4 }, 1.5, 2.5),
        ] {
            let a = agent(wc, wf);
            let x = random_columns(cols, &mut rng);
            let out = Mat::from_fn(1, cols.total(), |_, _| rng.gen_range(-1.0..2.0));
            let q = quantile(&out.as_slice()[..cols.m], FIXED_POINT_QUANTILE);
            let r = a.step_risk(&x, &out, cols, q);
            // Every kind of term is exercised (not a vacuous check).
            if cols.kf > 0 {
                assert!(r.fixed_point > 0.0, "{cols:?}: no fixed-point hinge active");
            }
            if cols.kc > 0 {
                assert!(r.counterexample > 0.0, "{cols:?}: no counterexample term");
            }
            let what = format!("{cols:?}");
            let kinks = check_gradient(&r.grad, &out, |o| a.step_risk(&x, o, cols, q).total, &what);
            assert!(kinks <= 2, "{what}: {kinks} kinks, the check says little");
        }
    }

    /// The same through the critic: backward of the risk's output gradient is the
    /// derivative of the risk along random directions in parameter space.
    #[test]
    fn step_risk_parameter_gradient_matches_directional_differences() {
        let mut rng = StdRng::seed_from_u64(11);
        let a = agent(2.0, 1.5);
        let cols = Columns {
            m: 16,
            kc: 6,
            kf: 3,
        };
        let x = random_columns(cols, &mut rng);
        let (out, tape) = a.critic.forward_train(&x);
        let q = quantile(&out.as_slice()[..cols.m], FIXED_POINT_QUANTILE);
        let r = a.step_risk(&x, &out, cols, q);
        let mut grads = a.critic.zero_grads();
        a.critic.backward(&tape, &r.grad, &mut grads);
        let g = grads.to_flat();
        let flat = a.critic.to_flat();
        let sizes = a.critic.sizes();
        let risk_at = |p: &[f32]| {
            let net = Mlp::from_flat(&sizes, p).unwrap();
            a.step_risk(&x, &net.forward(&x), cols, q).total
        };
        for _ in 0..4 {
            let d: Vec<f32> = (0..flat.len()).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let h = 1e-3f32;
            let shifted =
                |s: f32| -> Vec<f32> { flat.iter().zip(&d).map(|(p, d)| p + s * d).collect() };
            let fd = (risk_at(&shifted(h)) - risk_at(&shifted(-h))) / (2.0 * h as f64);
            let analytic: f64 = g.iter().zip(&d).map(|(g, d)| (g * d) as f64).sum();
            assert!(
                (analytic - fd).abs() <= 0.02 * fd.abs() + 1e-2,
                "directional derivative: analytic {analytic}, finite difference {fd}"
            );
        }
    }

    /// With ρ < 1 the decrease hinge's gradient is the true one at every state column
    /// and ρ(‖s − s*‖²) times the true one at its successor's column; ρ is 1 at s* and
    /// the configured weight from the radius on.
    #[test]
    fn successor_weight_scales_only_the_successors_gradient() {
        let mut rng = StdRng::seed_from_u64(13);
        let cols = Columns {
            m: 12,
            kc: 4,
            kf: 0,
        };
        let mut a = agent(1.0, 0.0);
        a.cfg.risk_successor_weight = 0.4;
        a.cfg.risk_lift_radius = 1.5;
        let near = |d2: f32, w: f32| (a.successor_weight(d2) - w).abs() < 1e-6;
        assert_eq!(a.successor_weight(0.0), 1.0);
        assert!(near(1.5 * 1.5, 0.4) && near(9.0, 0.4) && near(1.125, 0.7));
        let x = random_columns(cols, &mut rng);
        let out = Mat::from_fn(1, cols.total(), |_, _| rng.gen_range(-1.0..2.0));
        let r = a.step_risk(&x, &out, cols, 0.0);
        let d2 = |i: usize| -> f32 {
            (0..3)
                .map(|k| (x[(k, i)] - x[(k, cols.eq())]).powi(2))
                .sum()
        };
        let pairs: Vec<(usize, usize)> = (0..cols.m)
            .map(|k| (k, cols.m + k))
            .chain((0..cols.kc).map(|j| (cols.cex(j), cols.cex_next(j))))
            .collect();
        let mut unscaled = r.grad.clone();
        let mut scaled = 0;
        for &(i, j) in &pairs {
            let rho = a.successor_weight(d2(i));
            if r.grad[j] != 0.0 && rho < 0.99 {
                scaled += 1;
            }
            unscaled[j] /= rho;
        }
        assert!(scaled >= 4, "only {scaled} successor gradients were scaled");
        let kinks = check_gradient(
            &unscaled,
            &out,
            |o| a.step_risk(&x, o, cols, 0.0).total,
            "successor weight",
        );
        assert!(kinks <= 2, "{kinks} kinks, the check says little");
    }

    /// At a stalled state away from s* (s' = s) a step on the true gradient lowers V, and
    /// a step with ρ below 1 − a·Δt raises it; at s* itself ρ is 1 and V is lowered.
    #[test]
    fn a_stalled_state_is_lifted_only_away_from_the_equilibrium() {
        let cols = Columns { m: 2, kc: 0, kf: 0 };
        let mut x = Mat::zeros(3, cols.total());
        // A state far from s* (outside the blend radius) where the fresh critic is
        // positive, so the decrease hinge a·V is active at the stall.
        let fresh = agent(0.0, 0.0).critic;
        let stalled: [f32; 3] = [
            [1.2f32, -0.8, 0.5],
            [-1.0, 1.0, -1.0],
            [1.5, 1.5, 1.5],
            [-1.5, -1.2, 0.9],
            [0.9, -1.4, -1.3],
            [-1.3, 0.7, 1.4],
        ]
        .into_iter()
        .find(|s| fresh.forward(&Mat::from_column_slice(3, 1, s))[0] > 0.05)
        .expect("no candidate state with V > 0");
        for r in 0..3 {
            x[(r, 0)] = stalled[r];
            x[(r, cols.m)] = stalled[r];
            // The second transition sits at s* (column eq is 0).
            x[(r, 1)] = 0.0;
            x[(r, cols.m + 1)] = 0.0;
        }
        let step_v = |rho: f32, at: usize| -> f32 {
            let mut a = agent(0.0, 0.0);
            a.cfg.risk_shrink_weight = 0.0;
            a.cfg.risk_pd_weight = 0.0;
            a.cfg.risk_stall_floor = 0.0;
            a.cfg.risk_successor_weight = rho;
            a.cfg.risk_lift_radius = 0.5;
            let (out, tape) = a.critic.forward_train(&x);
            // Only the chosen transition's terms enter the step.
            let mut r = a.step_risk(&x, &out, cols, 0.0);
            for k in 0..cols.total() {
                if k != at && k != cols.m + at {
                    r.grad[k] = 0.0;
                }
            }
            let mut grads = a.critic.zero_grads();
            a.critic.backward(&tape, &r.grad, &mut grads);
            let net = stepped(&a.critic, &grads.to_flat(), 1e-3);
            net.forward(&x)[at] - out[at]
        };
        let v = agent(0.0, 0.0).critic.forward(&x);
        assert!(
            v[0] > 0.0,
            "the stalled state's V must be positive for the hinge"
        );
        assert!(
            step_v(1.0, 0) < 0.0,
            "the true gradient lowers V at a stall"
        );
        assert!(step_v(0.5, 0) > 0.0, "ρ = 0.5 lifts V at a stall");
        if v[1] > 0.0 {
            assert!(step_v(0.5, 1) < 0.0, "V is lowered at s* whatever ρ");
        }
    }

    /// The state of the batch nearest to standing still within reach of s* is taken as
    /// the closed loop's fixed point; none when no state is near s*.
    #[test]
    fn the_closed_loops_fixed_point_is_read_off_the_transitions() {
        let eq = Mat::from_column_slice(3, 1, &[0.0, 0.0, 0.0]);
        let obs = Mat::from_column_slice(
            3,
            4,
            &[0.1, 0.0, 0.0, 0.05, 0.02, 0.0, 2.0, 2.0, 2.0, 0.2, 0.1, 0.0],
        );
        let mut next = obs.clone();
        next[(0, 0)] += 0.01;
        next[(2, 1)] += 1e-4;
        next[(2, 3)] += 0.02;
        // Column 2 does not move at all, but it is far from s*.
        assert_eq!(closed_loop_fixed_point(&obs, &next, &eq), Some(1));
        let far = Mat::from_column_slice(3, 1, &[2.0, 2.0, 2.0]);
        assert_eq!(closed_loop_fixed_point(&obs, &next, &far), Some(2));
        let nowhere = Mat::from_column_slice(3, 1, &[9.0, 9.0, 9.0]);
        assert_eq!(closed_loop_fixed_point(&obs, &next, &nowhere), None);
    }

    /// Mean of `max(0, L V + a·V)` over the counterexample columns, under `net`.
    fn counterexample_violation(a: &Polyc, net: &Mlp, x: &Mat, cols: Columns) -> f64 {
        let v = net.forward(x);
        (0..cols.kc)
            .map(|j| {
                let (vc, vn) = (v[cols.cex(j)], v[cols.cex_next(j)]);
                ((vn - vc) / a.dt + a.cfg.risk_rate * vc).max(0.0) as f64
            })
            .sum::<f64>()
            / cols.kc as f64
    }

    /// The critic's parameter gradient of one step's risk (counterexample and fixed-point
    /// weights as configured in `a`).
    fn param_grad(a: &Polyc, x: &Mat, cols: Columns) -> Vec<f32> {
        let (out, tape) = a.critic.forward_train(x);
        let q = quantile(&out.as_slice()[..cols.m], FIXED_POINT_QUANTILE);
        let r = a.step_risk(x, &out, cols, q);
        let mut grads = a.critic.zero_grads();
        a.critic.backward(&tape, &r.grad, &mut grads);
        grads.to_flat()
    }

    fn stepped(net: &Mlp, g: &[f32], lr: f32) -> Mlp {
        let p: Vec<f32> = net
            .to_flat()
            .iter()
            .zip(g)
            .map(|(p, g)| p - lr * g)
            .collect();
        Mlp::from_flat(&net.sizes(), &p).unwrap()
    }

    /// With counterexamples in the risk, a gradient step lowers the decrease violation at
    /// the counterexamples more than the plain risk's step does, and raises V at the fixed
    /// points more; with weight 0 the gradient is the plain risk's.
    #[test]
    fn counterexample_terms_turn_the_gradient_the_right_way() {
        let mut rng = StdRng::seed_from_u64(5);
        let cols = Columns {
            m: 32,
            kc: 8,
            kf: 2,
        };
        let plain = agent(0.0, 0.0);
        let mut x = random_columns(cols, &mut rng);
        // Counterexample pairs where the fresh critic does violate the condition, and
        // fixed points below the minibatch's quantile (both are what the certifier sends).
        let v = plain.critic.forward(&x);
        let q = quantile(&v.as_slice()[..cols.m], FIXED_POINT_QUANTILE);
        for j in 0..cols.kc {
            loop {
                let c = Mat::from_fn(3, 2, |_, _| rng.gen_range(-1.5..1.5));
                let vc = plain.critic.forward(&c);
                if (vc[1] - vc[0]) / plain.dt + 0.3 * vc[0] > 0.5 {
                    x.column_mut(cols.cex(j)).copy_from(&c.column(0));
                    x.column_mut(cols.cex_next(j)).copy_from(&c.column(1));
                    break;
                }
            }
        }
        for j in 0..cols.kf {
            loop {
                let p = Mat::from_fn(3, 1, |_, _| rng.gen_range(-1.5..1.5));
                if plain.critic.forward(&p)[0] < q - 0.1 {
                    x.column_mut(cols.fixed(j)).copy_from(&p.column(0));
                    break;
                }
            }
        }
        let with = {
            let mut a = agent(1.0, 1.0);
            a.critic = plain.critic.clone();
            a
        };
        let g_plain = param_grad(&plain, &x, cols);
        let g_with = param_grad(&with, &x, cols);
        assert_ne!(g_plain, g_with, "the counterexample terms changed nothing");
        let g_zero = {
            let mut a = agent(0.0, 0.0);
            a.critic = plain.critic.clone();
            param_grad(&a, &x, cols)
        };
        assert_eq!(g_plain, g_zero);

        let lr = 1e-3;
        let (net_plain, net_with) = (
            stepped(&plain.critic, &g_plain, lr),
            stepped(&plain.critic, &g_with, lr),
        );
        let before = counterexample_violation(&plain, &plain.critic, &x, cols);
        let after_plain = counterexample_violation(&plain, &net_plain, &x, cols);
        let after_with = counterexample_violation(&plain, &net_with, &x, cols);
        assert!(
            after_with < before && after_with < after_plain,
            "violation at the counterexamples: {before} before, {after_plain} after a plain \
             step, {after_with} after a step with counterexamples"
        );
        let v_fixed = |net: &Mlp| -> f64 {
            let v = net.forward(&x);
            (0..cols.kf).map(|j| v[cols.fixed(j)] as f64).sum::<f64>()
        };
        assert!(
            v_fixed(&net_with) > v_fixed(&net_plain),
            "V at the fixed points: {} after a plain step, {} with the hinge",
            v_fixed(&net_plain),
            v_fixed(&net_with)
        );
    }

    fn batch(a: &Polyc, seed: u64) -> proto::TransitionBatch {
        let (env, _, _) = pendulum();
        let policy = nn::Policy {
            squashed: None,
            version: 0,
            norm: a.norm.clone(),
            mean: a.policy.clone(),
            dist: a.dist.clone(),
        };
        let mut ro = actor::Rollout::new(
            envs::VecEnv::new(env, 2, seed).with_uniform_starts(1.0, 50),
            true,
        );
        ro.collect(&policy, 256, &mut StdRng::seed_from_u64(seed))
    }

    #[test]
    fn probes_are_the_policy_means_successors() {
        let (env, _, _) = pendulum();
        let mut a = agent(1.0, 1.0);
        let states = vec![vec![0.3, -1.0], vec![-2.5, 4.0]];
        a.counterexamples = Some(Counterexamples {
            env: env.clone(),
            // A wrong-length and a NaN state are skipped, not a panic.
            states: [states.clone(), vec![vec![1.0], vec![f64::NAN, 0.0]]].concat(),
            fixed_points: vec![vec![0.41, 0.0]],
        });
        let p = a.counterexample_probes();
        assert_eq!(
            (p.cex.ncols(), p.cex_next.ncols(), p.fixed.ncols()),
            (2, 2, 1)
        );
        for (j, s) in states.iter().enumerate() {
            let mut o = [0.0f32; 3];
            env.observe(s, &mut o);
            assert_eq!(p.cex.column(j).as_slice(), o);
            let mean = a
                .policy
                .forward(&a.norm.normalized(&Mat::from_column_slice(3, 1, &o)));
            let mut s = s.clone();
            env.step(&mut s, mean.as_slice());
            env.observe(&s, &mut o);
            assert_eq!(p.cex_next.column(j).as_slice(), o);
        }
        a.cfg.counterexample_weight = 0.0;
        a.cfg.fixed_point_weight = 0.0;
        let p = a.counterexample_probes();
        assert_eq!((p.cex.ncols(), p.fixed.ncols()), (0, 0));
    }

    /// Critic-only updates (the polish phase) with counterexamples lower the violation
    /// at them; weight 0 trains exactly as if there were none (the ablation switch).
    /// `target_kl` stops the policy's steps once a minibatch's KL passes 1.5 × it: with a
    /// tiny target the policy stops in the first epoch and says so (here before its first
    /// step: the normaliser has taken in the batch since it was collected); with 0 every
    /// epoch runs. The value net keeps all its epochs either way.
    #[test]
    fn target_kl_stops_the_policy_steps_and_says_when() {
        let b = batch(&agent(0.0, 0.0), 3);
        let run = |target_kl: f32| {
            let mut a = agent(0.0, 0.0);
            a.cfg.target_kl = target_kl;
            a.cfg.epochs = 10;
            let before = a.policy.to_flat();
            let s = a.update(&[Segment::of(&b)]).unwrap();
            let after = a.policy.to_flat();
            let moved: f32 = after.iter().zip(&before).map(|(x, y)| (x - y).abs()).sum();
            (s, moved, a.value.to_flat())
        };
        let (off, moved_off, value_off) = run(0.0);
        assert_eq!(off.metrics.policy_epochs_stopped_at, None);
        let (tight, moved_tight, value_tight) = run(1e-6);
        assert_eq!(tight.metrics.policy_epochs_stopped_at, Some(0));
        assert!(
            moved_off > 0.0 && moved_tight < 0.1 * moved_off,
            "the policy moved {moved_tight} with the stop, {moved_off} without"
        );
        assert_eq!(value_tight, value_off, "the value net lost epochs");
    }

    #[test]
    fn polish_updates_learn_from_counterexamples() {
        let (env, _, _) = pendulum();
        let base = {
            let mut a = agent(0.0, 0.0);
            a.policy_frozen = true;
            a.cfg.critic_epochs = 4;
            a
        };
        let batches: Vec<_> = (0..4).map(|i| batch(&base, 20 + i)).collect();
        // States where the fresh critic violates the decrease condition.
        let mut probe = base.clone();
        let mut rng = StdRng::seed_from_u64(9);
        let candidates: Vec<Vec<f64>> = (0..400)
            .map(|_| vec![rng.gen_range(-PI..PI), rng.gen_range(-8.0..8.0)])
            .collect();
        probe.cfg.counterexample_weight = 1.0;
        probe.counterexamples = Some(Counterexamples {
            env: env.clone(),
            states: candidates.clone(),
            fixed_points: vec![],
        });
        let p = probe.counterexample_probes();
        let p = p.normalized(&probe.norm);
        let lie = probe.lie_derivative(&p.cex, &p.cex_next);
        let v = probe.critic.forward(&p.cex);
        let bad: Vec<Vec<f64>> = candidates
            .iter()
            .zip(lie.iter().zip(v.iter()))
            .filter(|(_, (&l, &v))| l + 0.3 * v > 0.0)
            .map(|(s, _)| s.clone())
            .collect();
        assert!(bad.len() >= 20, "only {} violating states", bad.len());

        let train = |weight: f32, with: bool| -> (Polyc, UpdateStats) {
            let mut a = base.clone();
            a.cfg.counterexample_weight = weight;
            if with {
                a.counterexamples = Some(Counterexamples {
                    env: env.clone(),
                    states: bad.clone(),
                    fixed_points: vec![],
                });
            }
            let mut last = UpdateStats::default();
            for b in &batches {
                last = a.update(&[Segment::of(b)]).unwrap();
            }
            (a, last)
        };
        let (none, s_none) = train(0.0, false);
        let (off, s_off) = train(0.0, true);
        assert_eq!(
            none.critic.to_flat(),
            off.critic.to_flat(),
            "weight 0 is not off"
        );
        assert_eq!(s_off.counterexamples, 0);
        assert_eq!(s_off.metrics.counterexample_risk, None);
        assert_eq!(s_none.metrics.counterexample_violation_fraction, None);
        let (_, s_on) = train(5.0, true);
        assert_eq!(s_on.counterexamples, bad.len());
        // The untrained-on critic's violation fraction at the same states, for comparison.
        let frac_off = {
            let mut a = off.clone();
            a.cfg.counterexample_weight = 1.0;
            a.counterexamples = Some(Counterexamples {
                env: env.clone(),
                states: bad.clone(),
                fixed_points: vec![],
            });
            let p = a.counterexample_probes().normalized(&a.norm);
            let lie = a.lie_derivative(&p.cex, &p.cex_next);
            let v = a.critic.forward(&p.cex);
            lie.iter()
                .zip(v.iter())
                .filter(|(&l, &v)| l + 0.3 * v >= 0.0)
                .count() as f64
                / bad.len() as f64
        };
        let frac_on = s_on.metrics.counterexample_violation_fraction.unwrap();
        assert!(
            frac_on < frac_off,
            "violating fraction at the counterexamples: {frac_on} trained on them, \
             {frac_off} without"
        );
        assert!(s_on.metrics.counterexample_risk.unwrap().is_finite());
    }
}
