//! LAC: the Lyapunov-based Actor-Critic of Han et al. (2020), as the authors' code
//! implements it (`hithmh/Actor-critic-with-stability-guarantee`, `LAC/LAC_V1.py`), as an
//! off-policy learner of the same service.
//!
//! LAC learns a Lyapunov critic L(s, a) ≥ 0 of a *cost* c and constrains the policy so
//! that L decreases along transitions. [`Lac::gradient_step`] is one call of the authors'
//! `LAC.learn`, the ops of their training list on one batch:
//! 1. the targets move first (the authors' `ema.apply` runs under the target's control
//!    dependency): `L̄ ← (1 − τ)L̄ + τL`, `π̄ ← (1 − τ)π̄ + τπ`;
//! 2. the Lyapunov critic on `mean (L(s, a) − y)²`, `y = c + γ(1 − d)·L̄(s′, ã̄′)`,
//!    ã̄′ ~ π̄(·|s′) (no entropy term);
//! 3. the constraint `ΔL = mean(L(s′, ã′) − L(s, a) + α₃·c)`, ã′ ~ π(·|s′) reparameterised,
//!    and the multiplier: `log λ ← log λ − lr·∇(−log λ·ΔL)`, λ = clip(e^{log λ}, 0, 1);
//! 4. the actor on `λ·ΔL + α·mean log π(ã|s)` (uniform action prior), through ∂L/∂a at
//!    (s′, ã′) and the reparameterised log-probability at s — LAC's actor has no
//!    Q-term: the constraint is its whole objective beside the entropy;
//! 5. the entropy temperature: `log α ← log α − lr·∇(−log α·(log π(ã|s) + H̄))`, H̄ = −|A|.
//!
//! As in TensorFlow's single `session.run`, every gradient of one step is taken at the
//! parameters the step started with (after the target update), then all are applied.
//!
//! The critic is the authors' `_build_l`: ReLU layers [64, 64, 16] on `[s; a]` (the
//! authors' separate `w1_s`, `w1_a` are one dense layer on the stacked input), the last
//! layer's ReLU included, and L = Σₖ relu(zₖ)², the squared output. Actions are in the
//! policy's (−1, 1) units. Observations are raw (the authors normalise nothing).
//!
//! **The cost** is c = −r for every polyc environment: their rewards are negated costs
//! (Pendulum: c = θ² + 0.1·θ̇² + 0.001·u² ≥ 0, zero only upright at rest with no torque).
//!
//! Where this differs from the authors' code, and why:
//! - time-outs are not terminal (`d` is `terminated`): the authors set `terminal = 1` on
//!   the last step of every episode, which for Pendulum — no terminal states, only the
//!   200-step limit — makes L̄ the cost of a horizon that depends on the step index;
//! - the learning rates stay constant (the authors decay them linearly to zero over
//!   `max_global_steps` = 10⁶ env steps, under 5 % within the first 50 k);
//! - the actor's hidden layers are tanh (authors: ReLU), and log σ is a net of its own
//!   (authors: a second head on the actor's trunk), as in polyc's SAC: the deterministic
//!   action `scale ⊙ tanh(μ(s))` is then a tanh MLP, the kind the sound certifier bounds.
//!
//! Like SAC, LAC carries a POLYC learner ([`Lac::lyapunov`]) whose policy mirrors the
//! deterministic action and whose critic V_θ trains in the polish phase, so the run's
//! certificate is the same as every algorithm's; LAC's own L(s, π(s)) is certified with
//! `polyc certify --candidate lac` (the paper's Fig. 1).

use crate::algo::{sizes, Polyc, PolycConfig, Segment, UpdateStats};
use crate::sac::{stack, step, Replay};
use anyhow::{bail, Result};
use nn::{Activation, Adam, Mat, Mlp, MlpGrads, SquashedPolicy, Vector};
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};

/// Hyper-parameters of LAC. Defaults are the authors' (`variant.py`, `ALG_PARAMS['LAC']`
/// and the [64, 64, 16] critic of their `ENV_PARAMS`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LacConfig {
    /// Discount γ of the Lyapunov critic's target.
    pub gamma: f32,
    /// Polyak coefficient τ of the target critic and target actor.
    pub tau: f32,
    /// Adam learning rate of the actor and of α (`lr_a`).
    pub lr_actor: f32,
    /// Adam learning rate of the Lyapunov critic (`lr_l`).
    pub lr_lyapunov: f32,
    /// Adam learning rate of λ (the authors pass `lr_a`).
    pub lr_lambda: f32,
    /// Weight α₃ of the cost in the decrease constraint ΔL ≤ 0.
    pub alpha3: f32,
    /// Transitions per gradient step, drawn uniformly from the replay buffer.
    pub batch: usize,
    /// Replay buffer capacity (oldest transitions are overwritten).
    pub buffer_size: usize,
    /// No gradient step before the buffer holds more than this many transitions.
    pub learning_starts: usize,
    /// Gradient steps per transition received (the authors: 80 every 100 env steps).
    pub utd: f32,
    /// Hidden layer widths of the actor's nets.
    pub actor_hidden: Vec<usize>,
    /// Layer widths of the Lyapunov critic; the last is the squared output's.
    pub lyapunov_layers: Vec<usize>,
    /// Initial entropy temperature α.
    pub init_alpha: f32,
    /// Initial Lagrange multiplier λ (in (0, 1]).
    pub init_lambda: f32,
    /// Target entropy H̄ (None: −|A|).
    pub target_entropy: Option<f32>,
}

impl Default for LacConfig {
    fn default() -> Self {
        Self {
            gamma: 0.995,
            tau: 5e-3,
            lr_actor: 1e-4,
            lr_lyapunov: 3e-4,
            lr_lambda: 1e-4,
            alpha3: 0.1,
            batch: 256,
            buffer_size: 1_000_000,
            learning_starts: 1000,
            utd: 0.8,
            actor_hidden: vec![64, 64],
            lyapunov_layers: vec![64, 64, 16],
            init_alpha: 2.0,
            init_lambda: 1.0,
            target_entropy: None,
        }
    }
}

impl LacConfig {
    /// Rejects values no run can use, naming the field and value.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [("gamma", self.gamma), ("tau", self.tau)] {
            if !(0.0..=1.0).contains(&v) {
                bail!("lac.{name} = {v} must be in [0, 1]");
            }
        }
        for (name, v) in [
            ("lr_actor", self.lr_actor),
            ("lr_lyapunov", self.lr_lyapunov),
            ("lr_lambda", self.lr_lambda),
            ("init_alpha", self.init_alpha),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bail!("lac.{name} = {v} must be a positive number");
            }
        }
        if !(self.init_lambda > 0.0 && self.init_lambda <= 1.0) {
            bail!("lac.init_lambda = {} must be in (0, 1]", self.init_lambda);
        }
        if !(self.alpha3.is_finite() && self.alpha3 >= 0.0) {
            bail!("lac.alpha3 = {} must be a non-negative number", self.alpha3);
        }
        if !(self.utd.is_finite() && self.utd >= 0.0) {
            bail!("lac.utd = {} must be a non-negative number", self.utd);
        }
        if self.batch == 0 || self.buffer_size == 0 {
            bail!(
                "lac.batch = {} and lac.buffer_size = {} must be at least 1",
                self.batch,
                self.buffer_size
            );
        }
        for (name, v) in [
            ("actor_hidden", &self.actor_hidden),
            ("lyapunov_layers", &self.lyapunov_layers),
        ] {
            if v.is_empty() || v.contains(&0) {
                bail!("lac.{name} = {v:?} needs at least one non-zero width");
            }
        }
        Ok(())
    }
}

/// LAC's Lyapunov critic L(s, a) = Σₖ relu(zₖ)², z the output of a ReLU MLP on `[s; a]`
/// with a linear last layer (the relu of the authors' last layer is applied here).
pub fn lyapunov_values(net: &Mlp, input: &Mat) -> Vec<f32> {
    squared_output(&net.forward(input))
}

fn squared_output(z: &Mat) -> Vec<f32> {
    z.column_iter()
        .map(|c| c.iter().map(|&v| v.max(0.0) * v.max(0.0)).sum())
        .collect()
}

/// ∂(Σⱼ wⱼ·Lⱼ)/∂z = 2·wⱼ·relu(z).
fn squared_output_grad(z: &Mat, w: &[f32]) -> Mat {
    let mut g = z.clone();
    for (j, mut c) in g.column_iter_mut().enumerate() {
        for v in c.iter_mut() {
            *v = 2.0 * w[j] * v.max(0.0);
        }
    }
    g
}

/// The LAC learner: actor and target actor, Lyapunov critic and its target, α, λ, the
/// replay buffer, and the POLYC critic that certifies the final controller.
#[derive(Clone)]
pub struct Lac {
    pub cfg: LacConfig,
    /// Its `policy` is LAC's deterministic net (kept in sync after every update), its
    /// critic V_θ trains in the polish phase; see the module doc.
    pub lyapunov: Polyc,
    /// μ(s): observation → pre-squash mean.
    pub pre_mean: Mlp,
    /// log σ(s) before the clamp to [−20, 2].
    pub log_std: Mlp,
    /// The target actor π̄ (μ̄ then log σ̄), which only the critic's target uses.
    pub pre_mean_target: Mlp,
    pub log_std_target: Mlp,
    /// Half-width of the environment's (symmetric) action box.
    pub scale: Vector,
    /// LAC's Lyapunov critic net (ReLU), see [`lyapunov_values`].
    pub l: Mlp,
    pub l_target: Mlp,
    /// Covers `pre_mean` then `log_std`.
    pub actor_opt: Adam,
    pub l_opt: Adam,
    pub log_alpha: f32,
    pub alpha_opt: Adam,
    pub log_lambda: f32,
    pub lambda_opt: Adam,
    pub replay: Arc<Mutex<Replay>>,
    pub gradient_steps: u64,
    /// Fractional gradient steps owed (utd × transitions is rarely whole).
    owed: f32,
    rng: StdRng,
}

/// One gradient step's figures, for the metrics.
#[derive(Clone, Copy, Debug, Default)]
pub struct LacLosses {
    /// mean (L(s, a) − y)².
    pub lyapunov: f64,
    /// λ·ΔL + α·mean log π.
    pub actor: f64,
    /// ΔL, the decrease constraint's value (≤ 0 when it holds on the batch).
    pub delta_l: f64,
    /// −mean log π(ã|s).
    pub entropy: f64,
}

impl Lac {
    pub fn new(
        cfg: LacConfig,
        lyapunov_cfg: PolycConfig,
        spec: &envs::EnvSpec,
        equilibrium_obs: Vec<f32>,
        seed: u64,
    ) -> Result<Self> {
        cfg.validate()?;
        let (od, ad) = (spec.obs_dim, spec.act_dim);
        let scale = crate::sac::symmetric_action_scale(spec, "LAC")?;
        let mut rng = StdRng::seed_from_u64(seed ^ 0x1ac0_1ac0);
        let pre_mean = Mlp::new(&sizes(od, &cfg.actor_hidden, ad), 0.01, &mut rng);
        let log_std = Mlp::new(&sizes(od, &cfg.actor_hidden, ad), 0.01, &mut rng);
        let (last, hidden) = cfg.lyapunov_layers.split_last().expect("validated");
        let l = Mlp::new_with(
            &sizes(od + ad, hidden, *last),
            1.0,
            Activation::Relu,
            &mut rng,
        );
        let lyapunov = crate::sac::mirror_learner(
            lyapunov_cfg,
            spec,
            equilibrium_obs,
            seed,
            &pre_mean,
            &scale,
            cfg.lr_actor,
        );
        let n_actor = pre_mean.n_params() + log_std.n_params();
        Ok(Self {
            actor_opt: Adam::new(n_actor, cfg.lr_actor),
            l_opt: Adam::new(l.n_params(), cfg.lr_lyapunov),
            alpha_opt: Adam::new(1, cfg.lr_actor),
            log_alpha: cfg.init_alpha.ln(),
            lambda_opt: Adam::new(1, cfg.lr_lambda),
            log_lambda: cfg.init_lambda.ln(),
            replay: Arc::new(Mutex::new(Replay::new(cfg.buffer_size, od, ad))),
            pre_mean_target: pre_mean.clone(),
            log_std_target: log_std.clone(),
            l_target: l.clone(),
            l,
            pre_mean,
            log_std,
            scale,
            lyapunov,
            gradient_steps: 0,
            owed: 0.0,
            rng,
            cfg,
        })
    }

    fn target_entropy(&self) -> f32 {
        self.cfg
            .target_entropy
            .unwrap_or(-(self.scale.len() as f32))
    }

    /// λ as the actor sees it: e^{log λ} clipped to [0, 1].
    pub fn lambda(&self) -> f32 {
        self.log_lambda.exp().clamp(0.0, 1.0)
    }

    /// The deterministic action network `scale ⊙ tanh(μ(s))`.
    pub fn deterministic(&self) -> Mlp {
        SquashedPolicy::deterministic(&self.pre_mean, &self.scale)
    }

    /// The acting policy at `version`, as actors rebuild it from the weights topic.
    pub fn policy(&self, version: u64) -> nn::Policy {
        crate::sac::squashed_policy(
            version,
            &self.lyapunov,
            &self.pre_mean,
            &self.log_std,
            &self.scale,
        )
    }

    /// Puts the segments in the replay buffer and takes the gradient steps they pay for
    /// (none until the buffer holds more than `learning_starts`). With the policy frozen
    /// (the polish phase), only the POLYC critic V_θ trains, on these segments.
    pub fn update(&mut self, segments: &[Segment]) -> Result<UpdateStats> {
        if self.lyapunov.policy_frozen {
            let mut stats = self.lyapunov.update(segments)?;
            stats.metrics.entropy_coef = Some(self.log_alpha.exp() as f64);
            stats.metrics.lagrange_multiplier = Some(self.lambda() as f64);
            return Ok(stats);
        }
        let n = self
            .replay
            .lock()
            .expect("replay lock")
            .push_segments(segments, &self.scale);
        if n == 0 {
            bail!("update called with no transitions");
        }
        let mut stats = UpdateStats {
            transitions: n,
            ..Default::default()
        };
        let ready = self.replay.lock().expect("replay lock").len() > self.cfg.learning_starts;
        let mut losses = LacLosses::default();
        let mut steps = 0usize;
        if ready {
            self.owed += self.cfg.utd * n as f32;
            steps = self.owed.floor() as usize;
            self.owed -= steps as f32;
            let replay = Arc::clone(&self.replay);
            let replay = replay.lock().expect("replay lock");
            for _ in 0..steps {
                let l = self.gradient_step(&replay);
                losses.lyapunov += l.lyapunov;
                losses.actor += l.actor;
                losses.delta_l += l.delta_l;
                losses.entropy += l.entropy;
            }
        }
        self.lyapunov.policy = self.deterministic();
        let k = steps.max(1) as f64;
        let m = &mut stats.metrics;
        m.value_loss = losses.lyapunov / k;
        m.policy_loss = losses.actor / k;
        m.entropy = losses.entropy / k;
        m.entropy_coef = Some(self.log_alpha.exp() as f64);
        m.lagrange_multiplier = Some(self.lambda() as f64);
        m.lyapunov_decrease = Some(losses.delta_l / k);
        m.gradient_steps = Some(steps as u64);
        Ok(stats)
    }

    /// One call of the authors' `LAC.learn` on a batch from `replay`.
    pub fn gradient_step(&mut self, replay: &Replay) -> LacLosses {
        // 1. Targets first.
        let tau = self.cfg.tau;
        self.l_target.polyak_toward(&self.l, tau);
        self.pre_mean_target.polyak_toward(&self.pre_mean, tau);
        self.log_std_target.polyak_toward(&self.log_std, tau);
        let batch = self.draw(replay);
        let (losses, g) = self.losses_and_grads(&batch);
        // 5. All updates, at the gradients of this step's starting parameters.
        step(&mut self.l_opt, &mut [&mut self.l], &[&g.l]);
        let mut ll = [self.log_lambda];
        self.lambda_opt
            .step(&mut [&mut ll[..]], &[&[g.log_lambda][..]]);
        self.log_lambda = ll[0];
        step(
            &mut self.actor_opt,
            &mut [&mut self.pre_mean, &mut self.log_std],
            &[&g.pre_mean, &g.log_std],
        );
        let mut la = [self.log_alpha];
        self.alpha_opt
            .step(&mut [&mut la[..]], &[&[g.log_alpha][..]]);
        self.log_alpha = la[0];
        self.gradient_steps += 1;
        losses
    }

    /// A batch from `replay` with the noise of its three policy samples.
    pub fn draw(&mut self, replay: &Replay) -> LacBatch {
        let b = self.cfg.batch;
        let (x, a, r, x2, d) = replay.sample(b, &mut self.rng);
        let ad = a.nrows();
        LacBatch {
            cost: r.iter().map(|&r| -r).collect(),
            x,
            a,
            x2,
            d,
            eps_target: nn::squashed::sample_eps(ad, b, &mut self.rng),
            eps_next: nn::squashed::sample_eps(ad, b, &mut self.rng),
            eps: nn::squashed::sample_eps(ad, b, &mut self.rng),
        }
    }

    /// Lines 2–4 of the module doc on one batch: the losses and the gradients of the
    /// Lyapunov loss (w.r.t. L), of λ's and α's losses, and of the actor's loss (w.r.t.
    /// μ and log σ), all at the current parameters.
    pub fn losses_and_grads(&self, batch: &LacBatch) -> (LacLosses, LacGrads) {
        let LacBatch {
            x, a, cost, x2, d, ..
        } = batch;
        let b = x.ncols();
        let (od, ad) = (x.nrows(), a.nrows());
        let inv_b = 1.0 / b as f32;

        // 2. The Lyapunov critic's regression target, with the target actor at s′.
        let pi_t = nn::squashed::rsample(
            &self.pre_mean_target.forward(x2),
            &self.log_std_target.forward(x2),
            &batch.eps_target,
        );
        let l_bar = lyapunov_values(&self.l_target, &stack(x2, &pi_t.action));
        let y: Vec<f32> = (0..b)
            .map(|j| cost[j] + self.cfg.gamma * (1.0 - d[j]) * l_bar[j])
            .collect();
        let (z_sa, tape_sa) = self.l.forward_train(&stack(x, a));
        let l_sa = squared_output(&z_sa);
        let mut lyapunov_loss = 0.0f64;
        for j in 0..b {
            let e = (l_sa[j] - y[j]) as f64;
            lyapunov_loss += e * e / b as f64;
        }
        let w: Vec<f32> = (0..b).map(|j| 2.0 * (l_sa[j] - y[j]) * inv_b).collect();
        let mut l_grads = self.l.zero_grads();
        self.l
            .backward(&tape_sa, &squared_output_grad(&z_sa, &w), &mut l_grads);

        // 3. The decrease constraint with the current actor at s′; λ's loss is
        //    −log λ·ΔL, so its gradient is −ΔL.
        let (mu2, mu2_tape) = self.pre_mean.forward_train(x2);
        let (ls2, ls2_tape) = self.log_std.forward_train(x2);
        let pi2 = nn::squashed::rsample(&mu2, &ls2, &batch.eps_next);
        let (z_next, tape_next) = self.l.forward_train(&stack(x2, &pi2.action));
        let l_next = squared_output(&z_next);
        let delta_l = (0..b)
            .map(|j| (l_next[j] - l_sa[j] + self.cfg.alpha3 * cost[j]) as f64)
            .sum::<f64>()
            / b as f64;
        let lambda = self.lambda();
        let alpha = self.log_alpha.exp();

        // 4. The actor: λ·∂ΔL through ã′ = π(s′), and α·∂ mean log π(ã|s).
        let mut scratch = self.l.zero_grads();
        let dx = self.l.backward(
            &tape_next,
            &squared_output_grad(&z_next, &vec![lambda * inv_b; b]),
            &mut scratch,
        );
        let (g_mu2, g_ls2) =
            nn::squashed::rsample_backward(&pi2, &dx.rows(od, ad).into_owned(), &Vector::zeros(b));
        let mut mu_grads = self.pre_mean.zero_grads();
        let mut ls_grads = self.log_std.zero_grads();
        self.pre_mean.backward(&mu2_tape, &g_mu2, &mut mu_grads);
        self.log_std.backward(&ls2_tape, &g_ls2, &mut ls_grads);
        let (mu, mu_tape) = self.pre_mean.forward_train(x);
        let (ls, ls_tape) = self.log_std.forward_train(x);
        let pi = nn::squashed::rsample(&mu, &ls, &batch.eps);
        let (g_mu, g_ls) = nn::squashed::rsample_backward(
            &pi,
            &Mat::zeros(ad, b),
            &Vector::from_element(b, alpha * inv_b),
        );
        self.pre_mean.backward(&mu_tape, &g_mu, &mut mu_grads);
        self.log_std.backward(&ls_tape, &g_ls, &mut ls_grads);
        let mean_logp = pi.log_prob.sum() * inv_b;
        let actor_loss = lambda as f64 * delta_l + (alpha * mean_logp) as f64;
        // 5 (α): its loss is −log α·(mean log π + H̄).
        let gap = mean_logp + self.target_entropy();
        (
            LacLosses {
                lyapunov: lyapunov_loss,
                actor: actor_loss,
                delta_l,
                entropy: -mean_logp as f64,
            },
            LacGrads {
                l: l_grads,
                pre_mean: mu_grads,
                log_std: ls_grads,
                log_lambda: -(delta_l as f32),
                log_alpha: -gap,
            },
        )
    }
}

/// One gradient step's sample: transitions and the noise ε of the three policy samples
/// (target actor at s′, actor at s′, actor at s).
#[derive(Clone, Debug)]
pub struct LacBatch {
    pub x: Mat,
    pub a: Mat,
    pub cost: Vec<f32>,
    pub x2: Mat,
    pub d: Vector,
    pub eps_target: Mat,
    pub eps_next: Mat,
    pub eps: Mat,
}

/// The gradients of one step, before they are applied.
pub struct LacGrads {
    pub l: MlpGrads,
    pub pre_mean: MlpGrads,
    pub log_std: MlpGrads,
    pub log_lambda: f32,
    pub log_alpha: f32,
}
