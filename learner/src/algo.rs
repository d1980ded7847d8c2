//! POLYC: PPO whose advantage is shaped by a self-learned Lyapunov critic.
//!
//! This file is Algorithm 1 of Chang & Gao, read top to bottom in [`Polyc::update`]:
//! line 10–12 train the Lyapunov critic V_θ on the discretised Lyapunov risk, line 14–17
//! compute GAE and the Lyapunov-shaped advantage under the *updated* critic, line 18–21
//! take PPO-clip steps on the policy and regression steps on the value net V^r.

use anyhow::{bail, Result};
use nalgebra::DMatrix;
use nn::{clip_global_norm, Adam, DiagGaussian, Mat, Mlp, RunningNorm, Vector};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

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
}

impl Default for PolycConfig {
    fn default() -> Self {
        Self {
            gamma: 0.9,
            gae_lambda: 0.95,
            clip: 0.2,
            epochs: 10,
            minibatch: 64,
            lr: 1e-3,
            anneal_steps: 0,
            ent_coef: 0.0,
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

/// What one update reports.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct UpdateStats {
    pub transitions: usize,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub lyapunov_risk: f64,
    pub lie_violation_fraction: f64,
    pub critic_min: f64,
    pub critic_max: f64,
    pub critic_at_equilibrium: f64,
    pub beta: f64,
    pub skipped_nonfinite_steps: u64,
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
    pub rng: StdRng,
}

fn sizes(input: usize, hidden: &[usize], output: usize) -> Vec<usize> {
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

        let mut stats = UpdateStats {
            transitions: n,
            ..Default::default()
        };

        // Lines 10–12: train V_θ on the discretised Lyapunov risk over the buffer.
        stats.lyapunov_risk = self.train_critic(&obs, &critic_next, &eq, &mut stats);
        if self.policy_frozen {
            let lie = self.lie_derivative(&obs, &critic_next);
            self.critic_stats(&obs, &eq, &lie, &mut stats);
            stats.beta = self.beta as f64;
            return Ok(stats);
        }

        // Line 14–16: GAE(λ) advantages and returns under the value net V^r.
        let v_obs = self.value.forward(&obs);
        let v_next = self.value.forward(&next);
        let (adv, returns) = self.gae(segments, v_obs.as_slice(), v_next.as_slice());

        // Line 17: A_L = (1 − β)·Â + β·min(0, −L V_θ), with L V_θ under the updated critic.
        let lie = self.lie_derivative(&obs, &next);
        self.critic_stats(&obs, &eq, &lie, &mut stats);
        let beta = self.beta;
        let adv_l: Vec<f32> = adv
            .iter()
            .zip(&lie)
            .map(|(&a, &l)| (1.0 - beta) * a + beta * (-l).min(0.0))
            .collect();

        // Optional Lagrangian step on β (paper, end of Section IV.B): β ← β + α·E[L V].
        if self.cfg.beta_lr > 0.0 {
            let mean_lie = lie.iter().map(|&l| l as f64).sum::<f64>() / n as f64;
            self.beta = (self.beta + self.cfg.beta_lr * mean_lie as f32).clamp(0.0, 1.0);
        }
        stats.beta = self.beta as f64;

        // Lines 18–21: PPO-clip on the policy, regression of V^r on the returns.
        self.train_policy_and_value(&obs, &actions, &old_logp, &adv_l, &returns, &mut stats);
        Ok(stats)
    }

    fn critic_stats(&self, obs: &Mat, eq: &Mat, lie: &[f32], stats: &mut UpdateStats) {
        let crit_obs = self.critic.forward(obs);
        stats.critic_min = crit_obs.min() as f64;
        stats.critic_max = crit_obs.max() as f64;
        stats.critic_at_equilibrium = self.critic.forward(eq)[0] as f64;
        stats.lie_violation_fraction =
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

    /// GAE(λ) per environment column of each segment; cut at episode ends, bootstrapped
    /// from V(s') unless the episode terminated.
    fn gae(&self, segments: &[Segment], v: &[f32], vn: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let (g, lam) = (self.cfg.gamma, self.cfg.gae_lambda);
        let n = v.len();
        let mut adv = vec![0.0f32; n];
        let mut offset = 0;
        for s in segments {
            for e in 0..s.n_envs {
                let mut last = 0.0f32;
                for t in (0..s.n_steps).rev() {
                    let i = t * s.n_envs + e;
                    let j = offset + i;
                    let not_term = if s.terminated[i] { 0.0 } else { 1.0 };
                    let not_done = if s.terminated[i] || s.truncated[i] {
                        0.0
                    } else {
                        1.0
                    };
                    let delta = s.rewards[i] + g * not_term * vn[j] - v[j];
                    last = delta + g * lam * not_done * last;
                    adv[j] = last;
                }
            }
            offset += s.n_envs * s.n_steps;
        }
        let returns = adv.iter().zip(v).map(|(a, v)| a + v).collect();
        (adv, returns)
    }

    /// Minimises the discretised Lyapunov risk
    /// `mean(max(−V(s), 0) + max(0, L V(s) + a·V(s)) + pd(s)) + V(s*)²` over minibatches;
    /// returns the mean risk of the last epoch.
    fn train_critic(&mut self, obs: &Mat, next: &Mat, eq: &Mat, stats: &mut UpdateStats) -> f64 {
        let n = obs.ncols();
        let od = self.obs_dim;
        let mb = self.cfg.critic_minibatch.min(n);
        let (dt, a, mu) = (self.dt, self.cfg.risk_rate, self.cfg.risk_pd_weight);
        let shrink = self.cfg.risk_shrink_weight;
        let mut idx: Vec<usize> = (0..n).collect();
        let mut grads = self.critic.zero_grads();
        let mut last_epoch_risk = 0.0;
        for _ in 0..self.cfg.critic_epochs {
            idx.shuffle(&mut self.rng);
            let mut epoch_risk = 0.0;
            for chunk in idx.chunks(mb) {
                let m = chunk.len();
                // One pass over [s … | s' … | s*] so a single backward gives all terms.
                let mut x = Mat::zeros(od, 2 * m + 1);
                for (k, &i) in chunk.iter().enumerate() {
                    x.column_mut(k).copy_from(&obs.column(i));
                    x.column_mut(m + k).copy_from(&next.column(i));
                }
                x.column_mut(2 * m).copy_from(&eq.column(0));
                let (out, tape) = self.critic.forward_train(&x);
                let mut g = Mat::zeros(1, 2 * m + 1);
                let inv = 1.0 / m as f32;
                let mut risk = 0.0f64;
                for k in 0..m {
                    let (v, vn) = (out[k], out[m + k]);
                    if v < 0.0 {
                        risk += -v as f64;
                        g[k] -= inv;
                    }
                    let lie = (vn - v) / dt + a * v;
                    if lie > 0.0 {
                        risk += lie as f64;
                        g[m + k] += inv / dt;
                        g[k] += inv * (a - 1.0 / dt);
                    }
                    if shrink > 0.0 {
                        risk += (shrink * v) as f64;
                        g[k] += inv * shrink;
                    }
                    if mu > 0.0 {
                        let d2: f32 = (0..od).map(|r| (x[(r, k)] - x[(r, 2 * m)]).powi(2)).sum();
                        let pd = mu * d2 - v;
                        if pd > 0.0 {
                            risk += pd as f64;
                            g[k] -= inv;
                        }
                    }
                }
                let v_eq = out[2 * m];
                risk = risk / m as f64 + (v_eq * v_eq) as f64;
                g[2 * m] = 2.0 * v_eq;
                grads.fill_zero();
                self.critic.backward(&tape, &g, &mut grads);
                let norm = clip_global_norm(&mut grads.slices_mut(), self.cfg.max_grad_norm);
                if !norm.is_finite() {
                    stats.skipped_nonfinite_steps += 1;
                    continue;
                }
                self.critic_opt
                    .step(&mut self.critic.param_slices_mut(), &grads.slices());
                epoch_risk += risk * m as f64;
            }
            last_epoch_risk = epoch_risk / n as f64;
        }
        last_epoch_risk
    }

    fn train_policy_and_value(
        &mut self,
        obs: &Mat,
        actions: &Mat,
        old_logp: &Vector,
        adv: &[f32],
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
        let (mut pl, mut vl, mut kl, mut cf, mut steps) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0usize);
        for _ in 0..self.cfg.epochs {
            idx.shuffle(&mut self.rng);
            for chunk in idx.chunks(mb) {
                let m = chunk.len();
                let x = gather(obs, chunk, od);
                let a = gather(actions, chunk, ad);
                let mut adv_mb: Vec<f32> = chunk.iter().map(|&i| adv[i]).collect();
                if self.cfg.norm_adv && m > 1 {
                    let mean = adv_mb.iter().sum::<f32>() / m as f32;
                    let var =
                        adv_mb.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / (m - 1) as f32;
                    let sd = var.sqrt() + 1e-8;
                    adv_mb.iter_mut().for_each(|x| *x = (*x - mean) / sd);
                }

                // Policy: L = −mean(min(r·A, clip(r)·A)) − c_ent·H.
                let (mean, tape) = self.policy.forward_train(&x);
                let logp = self.dist.log_prob(&mean, &a);
                let mut w = Vector::zeros(m);
                let mut loss = 0.0f64;
                for k in 0..m {
                    let log_ratio = logp[k] - old_logp[chunk[k]];
                    let r = log_ratio.exp();
                    let (u, c) = (r * adv_mb[k], r.clamp(1.0 - clip, 1.0 + clip) * adv_mb[k]);
                    loss -= u.min(c) as f64;
                    if u <= c {
                        w[k] = -adv_mb[k] * r / m as f32;
                    }
                    kl += ((r - 1.0) - log_ratio) as f64;
                    if (r - 1.0).abs() > clip {
                        cf += 1.0;
                    }
                }
                pl += loss / m as f64;
                let (g_mean, mut g_logstd) = self.dist.log_prob_grads(&mean, &a, &w);
                g_logstd.add_scalar_mut(-self.cfg.ent_coef);
                pgrads.fill_zero();
                self.policy.backward(&tape, &g_mean, &mut pgrads);
                {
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

                // Value: L = ½·mean((V^r(s) − G)²).
                let (v, vtape) = self.value.forward_train(&x);
                let mut gv = Mat::zeros(1, m);
                for k in 0..m {
                    let e = v[k] - returns[chunk[k]];
                    vl += 0.5 * (e * e) as f64 / m as f64;
                    gv[k] = e / m as f32;
                }
                vgrads.fill_zero();
                self.value.backward(&vtape, &gv, &mut vgrads);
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
        let total = (self.cfg.epochs * n) as f64;
        stats.policy_loss = pl / steps as f64;
        stats.value_loss = vl / steps as f64;
        stats.approx_kl = kl / total;
        stats.clip_fraction = cf / total;
        stats.entropy = self.dist.entropy() as f64;
    }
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
