//! SAC: Soft Actor-Critic as Stable-Baselines3 implements it, as an off-policy learner
//! of the same service.
//!
//! [`Sac::update`] is one publication's worth of SAC: the segments that arrived go into
//! the replay buffer, then `utd × (transitions received)` gradient steps follow, each
//! the four lines of SB3's `SAC.train` in its order:
//! 1. the entropy temperature α: `log α ← log α − lr·∇(−log α·(log π(ã|s) + H̄))`,
//!    H̄ = −|A|;
//! 2. the twin Q nets on the soft Bellman target
//!    `y = r + γ(1 − d)·(min_k Q̄_k(s′, ã′) − α·log π(ã′|s′))`, ã′ ~ π(·|s′), loss
//!    `½ Σ_k mean (Q_k(s, a) − y)²`; time-outs are not terminal (`d` is `terminated`);
//! 3. the actor on `mean(α·log π(ã|s) − min_k Q_k(s, ã))`, ã = tanh(μ + σε)
//!    reparameterised, through ∂Q/∂a;
//! 4. Polyak averaging of the targets, `Q̄ ← (1 − τ)Q̄ + τQ`.
//!
//! The policy is SB3's tanh-squashed Gaussian with a state-dependent log-std (here a
//! separate net; SB3 shares the actor's trunk between μ and log σ), scaled to the
//! environment's symmetric action bounds. Its deterministic action `scale ⊙ tanh(μ(s))`
//! is what actors evaluate, the certifier certifies and `polyc eval` runs. Q nets are
//! ReLU as in SB3; the actor's nets are tanh, the activation the sound certifier bounds.
//!
//! SAC has no Lyapunov critic of its own. To put its controller through the same
//! certificate as POLYC's, [`Sac::lyapunov`] is a POLYC learner whose policy mirrors
//! SAC's deterministic action: it trains only its Lyapunov critic V_θ, and only once
//! the policy is final (the polish phase), on the frozen policy's transitions — the
//! paper's "critic fitted after the fact" for an off-policy controller.

use crate::algo::{sizes, Polyc, PolycConfig, Segment, UpdateStats};
use anyhow::{bail, Result};
use nn::{Activation, Adam, Mat, Mlp, MlpGrads, SquashedPolicy, Vector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};

/// Hyper-parameters of SAC. Defaults are SB3's with RL Zoo's Pendulum learning rate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacConfig {
    /// Discount γ.
    pub gamma: f32,
    /// Polyak coefficient τ of the target Q nets.
    pub tau: f32,
    /// Adam learning rate of actor, Q nets and α (RL Zoo's Pendulum: 1e-3).
    pub lr: f32,
    /// Transitions per gradient step, drawn uniformly from the replay buffer.
    pub batch: usize,
    /// Replay buffer capacity (oldest transitions are overwritten).
    pub buffer_size: usize,
    /// No gradient step before the buffer holds this many transitions.
    pub learning_starts: usize,
    /// Gradient steps per transition received (update-to-data ratio; SB3's
    /// `gradient_steps / train_freq`).
    pub utd: f32,
    /// Hidden layer widths of actor and Q nets.
    pub hidden: Vec<usize>,
    /// Initial entropy temperature α (SB3's `ent_coef = "auto"` starts at 1).
    pub init_alpha: f32,
    /// Target entropy H̄ (None: −|A|, SB3's default).
    pub target_entropy: Option<f32>,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            tau: 0.005,
            lr: 1e-3,
            batch: 256,
            buffer_size: 1_000_000,
            learning_starts: 100,
            utd: 1.0,
            hidden: vec![64, 64],
            init_alpha: 1.0,
            target_entropy: None,
        }
    }
}

impl SacConfig {
    /// Rejects values no run can use, naming the field and value.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [("gamma", self.gamma), ("tau", self.tau)] {
            if !(0.0..=1.0).contains(&v) {
                bail!("sac.{name} = {v} must be in [0, 1]");
            }
        }
        for (name, v) in [("lr", self.lr), ("init_alpha", self.init_alpha)] {
            if !(v.is_finite() && v > 0.0) {
                bail!("sac.{name} = {v} must be a positive number");
            }
        }
        if !(self.utd.is_finite() && self.utd >= 0.0) {
            bail!("sac.utd = {} must be a non-negative number", self.utd);
        }
        if self.batch == 0 || self.buffer_size == 0 {
            bail!(
                "sac.batch = {} and sac.buffer_size = {} must be at least 1",
                self.batch,
                self.buffer_size
            );
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            bail!(
                "sac.hidden = {:?} needs at least one non-zero width",
                self.hidden
            );
        }
        Ok(())
    }
}

/// A bounded FIFO of transitions, raw observations, actions in the policy's (−1, 1)
/// units. Shared (not copied) between the learner's serving copy of the agent and the
/// copy an update works on.
#[derive(Debug)]
pub struct Replay {
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<bool>,
    len: usize,
    head: usize,
}

impl Replay {
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            capacity,
            obs_dim,
            act_dim,
            obs: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            next_obs: Vec::new(),
            terminated: Vec::new(),
            len: 0,
            head: 0,
        }
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Appends one transition (`a` already divided by the action scale).
    pub fn push(&mut self, s: &[f32], a: &[f32], r: f32, s2: &[f32], terminated: bool) {
        let (od, ad) = (self.obs_dim, self.act_dim);
        if self.len < self.capacity {
            self.obs.extend_from_slice(s);
            self.actions.extend_from_slice(a);
            self.rewards.push(r);
            self.next_obs.extend_from_slice(s2);
            self.terminated.push(terminated);
            self.len += 1;
        } else {
            let i = self.head;
            self.obs[i * od..(i + 1) * od].copy_from_slice(s);
            self.actions[i * ad..(i + 1) * ad].copy_from_slice(a);
            self.rewards[i] = r;
            self.next_obs[i * od..(i + 1) * od].copy_from_slice(s2);
            self.terminated[i] = terminated;
            self.head = (self.head + 1) % self.capacity;
        }
    }
    /// Appends every transition of `segments`, whose actions arrive in the
    /// environment's units inside its box, divided by the action `scale`; returns how
    /// many.
    pub fn push_segments(&mut self, segments: &[Segment], scale: &Vector) -> usize {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let mut a = vec![0.0f32; ad];
        let mut n = 0;
        for s in segments {
            for j in 0..s.n_envs * s.n_steps {
                for (k, v) in a.iter_mut().enumerate() {
                    *v = (s.actions[j * ad + k] / scale[k]).clamp(-1.0, 1.0);
                }
                self.push(
                    &s.obs[j * od..(j + 1) * od],
                    &a,
                    s.rewards[j],
                    &s.next_obs[j * od..(j + 1) * od],
                    s.terminated[j],
                );
                n += 1;
            }
        }
        n
    }
    /// `n` transitions drawn uniformly with replacement: (s, a, r, s′, d).
    pub fn sample(&self, n: usize, rng: &mut impl Rng) -> (Mat, Mat, Vector, Mat, Vector) {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let mut s = Vec::with_capacity(n * od);
        let mut a = Vec::with_capacity(n * ad);
        let mut r = Vec::with_capacity(n);
        let mut s2 = Vec::with_capacity(n * od);
        let mut d = Vec::with_capacity(n);
        for _ in 0..n {
            let i = rng.gen_range(0..self.len);
            s.extend_from_slice(&self.obs[i * od..(i + 1) * od]);
            a.extend_from_slice(&self.actions[i * ad..(i + 1) * ad]);
            r.push(self.rewards[i]);
            s2.extend_from_slice(&self.next_obs[i * od..(i + 1) * od]);
            d.push(if self.terminated[i] { 1.0 } else { 0.0 });
        }
        (
            Mat::from_vec(od, n, s),
            Mat::from_vec(ad, n, a),
            Vector::from_vec(r),
            Mat::from_vec(od, n, s2),
            Vector::from_vec(d),
        )
    }
}

/// The SAC learner: actor (μ and log σ nets), twin Q nets and their targets, α, the
/// replay buffer, and the POLYC critic that certifies the final controller.
#[derive(Clone)]
pub struct Sac {
    pub cfg: SacConfig,
    /// Its `policy` is SAC's deterministic net (kept in sync after every update), its
    /// critic V_θ trains in the polish phase; see the module doc.
    pub lyapunov: Polyc,
    /// μ(s): normalised obs → pre-squash mean.
    pub pre_mean: Mlp,
    /// log σ(s) before the clamp to [−20, 2].
    pub log_std: Mlp,
    /// Half-width of the environment's (symmetric) action box.
    pub scale: Vector,
    pub q: [Mlp; 2],
    pub q_target: [Mlp; 2],
    /// Covers `pre_mean` then `log_std`.
    pub actor_opt: Adam,
    pub q_opt: [Adam; 2],
    pub log_alpha: f32,
    pub alpha_opt: Adam,
    pub replay: Arc<Mutex<Replay>>,
    pub gradient_steps: u64,
    /// Fractional gradient steps owed (utd × transitions is rarely whole).
    owed: f32,
    rng: StdRng,
}

/// `[x; a]`: the Q nets' input, observation rows then action rows.
pub(crate) fn stack(x: &Mat, a: &Mat) -> Mat {
    let (od, ad, n) = (x.nrows(), a.nrows(), x.ncols());
    let mut out = Mat::zeros(od + ad, n);
    out.rows_mut(0, od).copy_from(x);
    out.rows_mut(od, ad).copy_from(a);
    out
}

/// One gradient step's losses, for the metrics.
#[derive(Clone, Copy, Debug, Default)]
pub struct SacLosses {
    pub critic: f64,
    pub actor: f64,
    pub alpha: f64,
    /// −mean log π(ã|s) of the step's batch.
    pub entropy: f64,
}

impl Sac {
    pub fn new(
        cfg: SacConfig,
        lyapunov_cfg: PolycConfig,
        spec: &envs::EnvSpec,
        equilibrium_obs: Vec<f32>,
        seed: u64,
    ) -> Result<Self> {
        cfg.validate()?;
        let (od, ad) = (spec.obs_dim, spec.act_dim);
        let scale = symmetric_action_scale(spec, "SAC")?;
        let mut rng = StdRng::seed_from_u64(seed ^ 0x5ac0_5ac0);
        let pre_mean = Mlp::new(&sizes(od, &cfg.hidden, ad), 0.01, &mut rng);
        let log_std = Mlp::new(&sizes(od, &cfg.hidden, ad), 0.01, &mut rng);
        let q_sizes = sizes(od + ad, &cfg.hidden, 1);
        let q = [
            Mlp::new_with(&q_sizes, 1.0, Activation::Relu, &mut rng),
            Mlp::new_with(&q_sizes, 1.0, Activation::Relu, &mut rng),
        ];
        let lyapunov = mirror_learner(
            lyapunov_cfg,
            spec,
            equilibrium_obs,
            seed,
            &pre_mean,
            &scale,
            cfg.lr,
        );
        let n_actor = pre_mean.n_params() + log_std.n_params();
        Ok(Self {
            actor_opt: Adam::new(n_actor, cfg.lr),
            q_opt: [
                Adam::new(q[0].n_params(), cfg.lr),
                Adam::new(q[1].n_params(), cfg.lr),
            ],
            alpha_opt: Adam::new(1, cfg.lr),
            log_alpha: cfg.init_alpha.ln(),
            replay: Arc::new(Mutex::new(Replay::new(cfg.buffer_size, od, ad))),
            q_target: q.clone(),
            q,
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

    /// The deterministic action network `scale ⊙ tanh(μ(s))`.
    pub fn deterministic(&self) -> Mlp {
        SquashedPolicy::deterministic(&self.pre_mean, &self.scale)
    }

    /// The acting policy at `version`, as actors rebuild it from the weights topic.
    pub fn policy(&self, version: u64) -> nn::Policy {
        squashed_policy(
            version,
            &self.lyapunov,
            &self.pre_mean,
            &self.log_std,
            &self.scale,
        )
    }

    /// Puts the segments in the replay buffer and takes the gradient steps they pay for
    /// (none before `learning_starts`). With the policy frozen (the polish phase), only
    /// the Lyapunov critic trains, on these segments.
    pub fn update(&mut self, segments: &[Segment]) -> Result<UpdateStats> {
        if self.lyapunov.policy_frozen {
            let mut stats = self.lyapunov.update(segments)?;
            stats.metrics.entropy_coef = Some(self.log_alpha.exp() as f64);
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
        let ready = self.replay.lock().expect("replay lock").len() >= self.cfg.learning_starts;
        let mut losses = SacLosses::default();
        let mut steps = 0usize;
        if ready {
            self.owed += self.cfg.utd * n as f32;
            steps = self.owed.floor() as usize;
            self.owed -= steps as f32;
            let replay = Arc::clone(&self.replay);
            let replay = replay.lock().expect("replay lock");
            for _ in 0..steps {
                let l = self.gradient_step(&replay);
                losses.critic += l.critic;
                losses.actor += l.actor;
                losses.alpha += l.alpha;
                losses.entropy += l.entropy;
            }
        }
        self.lyapunov.policy = self.deterministic();
        let k = steps.max(1) as f64;
        let m = &mut stats.metrics;
        m.value_loss = losses.critic / k;
        m.policy_loss = losses.actor / k;
        m.entropy = losses.entropy / k;
        m.entropy_coef = Some(self.log_alpha.exp() as f64);
        m.gradient_steps = Some(steps as u64);
        Ok(stats)
    }

    /// One gradient step of SB3's `SAC.train` on a batch from `replay`.
    pub fn gradient_step(&mut self, replay: &Replay) -> SacLosses {
        let b = self.cfg.batch;
        let (s, a, r, s2, d) = replay.sample(b, &mut self.rng);
        let x = self.lyapunov.norm.normalized(&s);
        let x2 = self.lyapunov.norm.normalized(&s2);
        let ad = a.nrows();
        let inv_b = 1.0 / b as f32;

        // The actor's sample at s (kept for lines 1 and 3).
        let (mu, mu_tape) = self.pre_mean.forward_train(&x);
        let (ls, ls_tape) = self.log_std.forward_train(&x);
        let eps = nn::squashed::sample_eps(ad, b, &mut self.rng);
        let pi = nn::squashed::rsample(&mu, &ls, &eps);
        let alpha = self.log_alpha.exp();

        // 1. Entropy temperature (α of this step is the one before its own update).
        let target_entropy = self.target_entropy();
        let mean_gap = pi.log_prob.iter().map(|&l| l + target_entropy).sum::<f32>() * inv_b;
        let alpha_loss = -self.log_alpha * mean_gap;
        let mut la = [self.log_alpha];
        self.alpha_opt.step(&mut [&mut la[..]], &[&[-mean_gap][..]]);
        self.log_alpha = la[0];

        // 2. Twin Q nets on the soft Bellman target.
        let mu2 = self.pre_mean.forward(&x2);
        let ls2 = self.log_std.forward(&x2);
        let eps2 = nn::squashed::sample_eps(ad, b, &mut self.rng);
        let pi2 = nn::squashed::rsample(&mu2, &ls2, &eps2);
        let next_in = stack(&x2, &pi2.action);
        let qt0 = self.q_target[0].forward(&next_in);
        let qt1 = self.q_target[1].forward(&next_in);
        let y: Vec<f32> = (0..b)
            .map(|j| {
                let soft = qt0[j].min(qt1[j]) - alpha * pi2.log_prob[j];
                r[j] + self.cfg.gamma * (1.0 - d[j]) * soft
            })
            .collect();
        let q_in = stack(&x, &a);
        let mut critic_loss = 0.0f64;
        for k in 0..2 {
            let (q, tape) = self.q[k].forward_train(&q_in);
            let mut g = Mat::zeros(1, b);
            for j in 0..b {
                let e = q[j] - y[j];
                critic_loss += 0.5 * (e * e) as f64 / b as f64;
                g[j] = e * inv_b;
            }
            let mut grads = self.q[k].zero_grads();
            self.q[k].backward(&tape, &g, &mut grads);
            step(&mut self.q_opt[k], &mut [&mut self.q[k]], &[&grads]);
        }

        // 3. The actor, through the updated Q nets' action gradient.
        let pi_in = stack(&x, &pi.action);
        let (q0, t0) = self.q[0].forward_train(&pi_in);
        let (q1, t1) = self.q[1].forward_train(&pi_in);
        let mut g0 = Mat::zeros(1, b);
        let mut g1 = Mat::zeros(1, b);
        let mut actor_loss = 0.0f64;
        for j in 0..b {
            let qmin = q0[j].min(q1[j]);
            actor_loss += (alpha * pi.log_prob[j] - qmin) as f64 / b as f64;
            if q0[j] <= q1[j] {
                g0[j] = -inv_b;
            } else {
                g1[j] = -inv_b;
            }
        }
        let mut scratch = self.q[0].zero_grads();
        let dx0 = self.q[0].backward(&t0, &g0, &mut scratch);
        let mut scratch = self.q[1].zero_grads();
        let dx1 = self.q[1].backward(&t1, &g1, &mut scratch);
        let od = x.nrows();
        let grad_action = dx0.rows(od, ad) + dx1.rows(od, ad);
        let grad_logp = Vector::from_element(b, alpha * inv_b);
        let (g_mu, g_ls) = nn::squashed::rsample_backward(&pi, &grad_action, &grad_logp);
        let mut mu_grads = self.pre_mean.zero_grads();
        self.pre_mean.backward(&mu_tape, &g_mu, &mut mu_grads);
        let mut ls_grads = self.log_std.zero_grads();
        self.log_std.backward(&ls_tape, &g_ls, &mut ls_grads);
        step(
            &mut self.actor_opt,
            &mut [&mut self.pre_mean, &mut self.log_std],
            &[&mu_grads, &ls_grads],
        );

        // 4. Polyak averaging of the targets.
        for k in 0..2 {
            self.q_target[k].polyak_toward(&self.q[k], self.cfg.tau);
        }
        self.gradient_steps += 1;
        SacLosses {
            critic: critic_loss,
            actor: actor_loss,
            alpha: alpha_loss as f64,
            entropy: -(pi.log_prob.sum() * inv_b) as f64,
        }
    }
}

/// The half-widths of `spec`'s action box, which a tanh-squashed policy scales to; an
/// asymmetric box is refused, naming `algo`.
pub(crate) fn symmetric_action_scale(spec: &envs::EnvSpec, algo: &str) -> Result<Vector> {
    if spec
        .action_low
        .iter()
        .zip(&spec.action_high)
        .any(|(&l, &h)| l != -h || h <= 0.0)
    {
        bail!(
            "{algo} squashes actions into a symmetric box; {} has bounds {:?}..{:?}",
            spec.id,
            spec.action_low,
            spec.action_high
        );
    }
    Ok(Vector::from_column_slice(&spec.action_high))
}

/// The POLYC learner an off-policy learner carries for its certificate: on unnormalised
/// observations (the squashed policy sees them raw, as in SB3 and the LAC authors' code),
/// its policy replaced by the deterministic net `scale ⊙ tanh(μ(s))`.
pub(crate) fn mirror_learner(
    cfg: PolycConfig,
    spec: &envs::EnvSpec,
    equilibrium_obs: Vec<f32>,
    seed: u64,
    pre_mean: &Mlp,
    scale: &Vector,
    lr: f32,
) -> Polyc {
    let mut lyapunov = Polyc::new(
        PolycConfig {
            normalize_obs: false,
            ..cfg
        },
        spec,
        equilibrium_obs,
        seed,
    );
    lyapunov.policy = SquashedPolicy::deterministic(pre_mean, scale);
    // Unused (the actor has its own optimiser), but shaped like the policy it nominally
    // covers, as a checkpoint's readers check.
    lyapunov.policy_opt = Adam::new(lyapunov.policy.n_params() + spec.act_dim, lr);
    lyapunov
}

/// A squashed acting policy at `version`, as actors rebuild it from the weights topic.
pub(crate) fn squashed_policy(
    version: u64,
    lyapunov: &Polyc,
    pre_mean: &Mlp,
    log_std: &Mlp,
    scale: &Vector,
) -> nn::Policy {
    nn::Policy {
        version,
        norm: lyapunov.norm.clone(),
        mean: SquashedPolicy::deterministic(pre_mean, scale),
        dist: lyapunov.dist.clone(),
        squashed: Some(SquashedPolicy {
            pre_mean: pre_mean.clone(),
            log_std: log_std.clone(),
            scale: scale.clone(),
        }),
    }
}

/// One Adam step over several nets at once (their parameters in order).
pub(crate) fn step(opt: &mut Adam, nets: &mut [&mut Mlp], grads: &[&MlpGrads]) {
    let mut params: Vec<&mut [f32]> = Vec::new();
    for n in nets.iter_mut() {
        params.extend(n.param_slices_mut());
    }
    let mut g: Vec<&[f32]> = Vec::new();
    for gr in grads {
        g.extend(gr.slices());
    }
    opt.step(&mut params, &g);
}
