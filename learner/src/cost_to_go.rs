//! Fitting the Lyapunov critic to the frozen policy's cost-to-go, by direct regression on
//! simulated rollouts of the deterministic closed loop (not TD, not the Lyapunov risk).
//!
//! For a state x, the closed loop F (policy mean, action clip, the env's step with its
//! clips: exactly what the certifier checks) is simulated for up to `horizon` steps and
//! the target is the growing-weight cost-to-go
//!
//! W(x) = Σ_t ρ^(−t) c(x_t),  ρ = 1 − a·Δt,  c(x) = Σ_k w_k (x_k − x*_k)²
//!
//! (periodic coordinates wrapped, x* the closed loop's own fixed point). It satisfies
//! W(F(x)) = ρ·(W(x) − c(x)) < ρ·W(x): the sound certifier's rate condition with margin
//! ρ·c(x), by construction, wherever the sum converges. At the other fixed points (the
//! Pendulum's saddles) W is infinite, and it grows along their stable manifolds, so its
//! sublevel sets are not capped at a saddle's level: what limits the certified set is the
//! fit error, not the saddle. Trajectories that do not converge within the horizon get
//! an infinite W, and targets are capped at a quantile of W over D (above the cap only
//! V > c2 matters, not the rate). The target is y = (min(W, cap)/cap)^p: then
//! y(F(x)) = ρ^p·((W − c)/cap)^p < ρ^p·y(x), so y meets the certifier's rate a_c (0.1)
//! by construction whenever p·a ≥ a_c (ρ^p ≤ 1 − a_c·Δt to first order). p = 1/2 with
//! a = 0.2 or more turns the quadratic bowl at x* into a cone, so the absolute accuracy
//! the fit needs near x* falls from O(‖x − x*‖²) to O(‖x − x*‖).
//!
//! The loss is a weighted regression on y (weights 1/(m + δ)^k, m = ρ·y(x) − y(F(x)) the
//! margin the fit must respect), plus the decrease hinge max(0, V(F(x)) − ρ_h·V(x)) on
//! the same (x, F(x)) pairs below the cap, plus V(x*)².

use anyhow::{bail, Context, Result};
use envs::Env;
use nn::{Adam, Mat, Mlp, Policy};
use proto::Checkpoint;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};

/// How the cost-to-go target is computed and fitted.
#[derive(Clone, Debug)]
pub struct CostToGoConfig {
    /// States drawn uniformly over the certification domain D.
    pub samples: usize,
    /// Extra states drawn uniformly in a box around x* of half-width `near_width` times
    /// D's half-width per axis (accuracy near the equilibrium, where the margin is small).
    pub near_samples: usize,
    pub near_width: f64,
    /// Steps simulated per state; a trajectory still moving after them gets W = ∞.
    pub horizon: usize,
    /// The rate a of the weights ρ^(−t), ρ = 1 − a·Δt (the certifier's a is 0.1).
    pub rate: f64,
    /// w_k of the cost c(x) = Σ_k w_k (x_k − x*_k)², one per state coordinate.
    pub weights: Vec<f64>,
    /// Height K and width σ of the cost's bumps at the closed loop's other fixed points
    /// (see [`Cost`]; K = 0: no bumps).
    pub bump_height: f64,
    pub bump_width: f64,
    /// The targets are capped at this quantile of W over the uniform samples.
    pub cap_quantile: f64,
    /// Exponent p > 0 of the target y = (min(W, cap)/cap)^p (by construction Lyapunov
    /// at the certifier's rate a_c when p·rate ≥ a_c).
    pub power: f64,
    /// Exponent k of the regression weights 1/(m + δ)^k (0: plain least squares).
    pub relative: f64,
    /// δ of the weights, as a fraction of the target's range.
    pub relative_floor: f64,
    /// Weight of the decrease hinge on the (x, F(x)) pairs below the cap (0 = off).
    pub hinge_weight: f32,
    /// The hinge's rate a_h: max(0, V(F(x)) − (1 − a_h·Δt)·V(x)).
    pub hinge_rate: f64,
    /// Passes over the samples.
    pub epochs: usize,
    pub minibatch: usize,
    /// Adam learning rate, annealed to 0 on a cosine over the epochs.
    pub lr: f32,
    /// Seed of the samples, the fresh critic and the minibatch order.
    pub seed: u64,
    /// Write every sample as CSV here (x, W, y, V(x), V(F(x)) − V(x*) − (1 − 0.1·Δt)·(V(x)
    /// − V(x*)), and the unwrapped last state's first coordinate).
    pub dump: Option<std::path::PathBuf>,
}

impl Default for CostToGoConfig {
    fn default() -> Self {
        Self {
            samples: 131_072,
            near_samples: 16_384,
            near_width: 0.05,
            horizon: 600,
            rate: 0.25,
            weights: vec![1.0, 0.1],
            bump_height: 100.0,
            bump_width: 0.1,
            cap_quantile: 0.9,
            power: 0.5,
            relative: 1.0,
            relative_floor: 1e-3,
            hinge_weight: 1.0,
            hinge_rate: 0.2,
            epochs: 300,
            minibatch: 256,
            lr: 2e-3,
            seed: 0,
            dump: None,
        }
    }
}

impl CostToGoConfig {
    pub fn validate(&self, state_dim: usize) -> Result<()> {
        if self.samples == 0 || self.horizon == 0 || self.epochs == 0 || self.minibatch == 0 {
            bail!("cost-to-go fit: samples, horizon, epochs and minibatch must be positive");
        }
        if self.weights.len() != state_dim || self.weights.iter().any(|&w| w.is_nan() || w < 0.0) {
            bail!(
                "cost-to-go weights {:?}: need {state_dim} non-negative numbers",
                self.weights
            );
        }
        if !(self.cap_quantile > 0.0 && self.cap_quantile <= 1.0) {
            bail!("cap quantile {} must be in (0, 1]", self.cap_quantile);
        }
        if self.power.is_nan() || self.power <= 0.0 {
            bail!("power {} must be positive", self.power);
        }
        if !(self.rate >= 0.0 && self.hinge_rate >= 0.0 && self.relative >= 0.0) {
            bail!("rates and the weight exponent must be non-negative");
        }
        Ok(())
    }
}

/// One step of the deterministic closed loop for many states (`state_dim` numbers each):
/// the policy mean with actions clipped to the action bounds, then the env's step. The
/// same computation as the certifier's `closed_loop_step`.
pub fn closed_loop_step(env: &dyn Env, policy: &Policy, states: &mut [f64]) {
    let sp = env.spec();
    let (sd, od, ad) = (sp.state_dim, sp.obs_dim, sp.act_dim);
    let n = states.len() / sd;
    let mut obs = vec![0.0f32; n * od];
    for i in 0..n {
        env.observe(
            &states[i * sd..(i + 1) * sd],
            &mut obs[i * od..(i + 1) * od],
        );
    }
    let a = policy.act_mean(&Mat::from_vec(od, n, obs));
    let mut u = vec![0.0f32; ad];
    for i in 0..n {
        for k in 0..ad {
            u[k] = a[(k, i)].clamp(sp.action_low[k], sp.action_high[k]);
        }
        env.step(&mut states[i * sd..(i + 1) * sd], &u);
    }
}

/// The closed loop's fixed point near the env's nominal equilibrium: iterate F from it.
pub fn closed_loop_equilibrium(env: &dyn Env, policy: &Policy) -> Result<Vec<f64>> {
    let sp = env.spec();
    let mut x = sp.equilibrium.clone();
    for _ in 0..20_000 {
        closed_loop_step(env, policy, &mut x);
    }
    env.canonicalize(&mut x);
    let mut y = x.clone();
    closed_loop_step(env, policy, &mut y);
    env.canonicalize(&mut y);
    let moved = wrapped_diff(sp, &y, &x);
    let r = moved.iter().map(|d| d * d).sum::<f64>().sqrt();
    // The f32 policy leaves a jitter of about 1e-8 per step.
    if r.is_nan() || r >= 1e-6 {
        bail!(
            "the closed loop started at the equilibrium {:?} does not settle (still moving {r:.2e} per step at {x:?})",
            sp.equilibrium
        );
    }
    Ok(x)
}

/// The closed loop's fixed points in D other than `eq`: Newton on F(x) − x (forward
/// differences) from the local minima of ‖F(x) − x‖ on a 200-per-axis grid (2-D state
/// spaces; others get none).
pub fn other_fixed_points(env: &dyn Env, policy: &Policy, eq: &[f64]) -> Vec<Vec<f64>> {
    let sp = env.spec();
    if sp.state_dim != 2 {
        return Vec::new();
    }
    const G: usize = 200;
    let at = |i: usize, j: usize| -> [f64; 2] {
        let (a, b) = (sp.domain[0], sp.domain[1]);
        [
            a.0 + (i as f64 + 0.5) * (a.1 - a.0) / G as f64,
            b.0 + (j as f64 + 0.5) * (b.1 - b.0) / G as f64,
        ]
    };
    let resid = |x: &[f64]| -> Vec<f64> {
        let mut y = x.to_vec();
        closed_loop_step(env, policy, &mut y);
        wrapped_diff(sp, &y, x)
    };
    let mut grid = Vec::with_capacity(G * G * 2);
    for i in 0..G {
        for j in 0..G {
            grid.extend_from_slice(&at(i, j));
        }
    }
    let mut stepped = grid.clone();
    closed_loop_step(env, policy, &mut stepped);
    let r: Vec<f64> = (0..G * G)
        .map(|k| {
            let d = wrapped_diff(sp, &stepped[2 * k..2 * k + 2], &grid[2 * k..2 * k + 2]);
            d[0].hypot(d[1])
        })
        .collect();
    let mut found: Vec<Vec<f64>> = Vec::new();
    for i in 0..G {
        for j in 0..G {
            let k = i * G + j;
            let local_min = (0..9).all(|c| {
                let (di, dj) = (c / 3, c % 3);
                let ii = (i + G + di - 1) % G;
                let Some(jj) = (j + dj).checked_sub(1).filter(|&jj| jj < G) else {
                    return true;
                };
                r[ii * G + jj] >= r[k]
            });
            if !local_min || r[k] > 0.5 {
                continue;
            }
            let mut x = at(i, j).to_vec();
            let mut ok = false;
            for _ in 0..50 {
                let f = resid(&x);
                if f[0].hypot(f[1]) < 1e-10 {
                    ok = true;
                    break;
                }
                let h = 1e-7;
                let mut jac = [[0.0; 2]; 2];
                for c in 0..2 {
                    let mut xh = x.clone();
                    xh[c] += h;
                    let fh = resid(&xh);
                    for rr in 0..2 {
                        jac[rr][c] = (fh[rr] - f[rr]) / h;
                    }
                }
                let det = jac[0][0] * jac[1][1] - jac[0][1] * jac[1][0];
                if det.abs() < 1e-14 {
                    break;
                }
                x[0] -= (jac[1][1] * f[0] - jac[0][1] * f[1]) / det;
                x[1] -= (-jac[1][0] * f[0] + jac[0][0] * f[1]) / det;
                env.canonicalize(&mut x);
                if !(sp.domain[1].0..=sp.domain[1].1).contains(&x[1]) {
                    break;
                }
            }
            let near = |p: &[f64], q: &[f64]| {
                let d = wrapped_diff(sp, p, q);
                d[0].hypot(d[1]) < 1e-4
            };
            if ok && !near(&x, eq) && !found.iter().any(|p| near(p, &x)) {
                found.push(x);
            }
        }
    }
    found
}

/// x − y per coordinate, periodic coordinates wrapped to [−P/2, P/2).
fn wrapped_diff(sp: &envs::EnvSpec, x: &[f64], y: &[f64]) -> Vec<f64> {
    (0..sp.state_dim)
        .map(|k| {
            let d = x[k] - y[k];
            if sp.periodic[k] {
                let p = sp.domain[k].1 - sp.domain[k].0;
                (d + p / 2.0).rem_euclid(p) - p / 2.0
            } else {
                d
            }
        })
        .collect()
}

/// The running cost c(x) = Σ_k w_k (x_k − x*_k)² + K·Σ_p max(0, 1 − d_p(x)²/σ²)², with
/// d_p the same weighted distance to each other fixed point p of the closed loop: the
/// bumps make trajectories that pass near a saddle expensive, so W has a ridge of width
/// about σ along the saddle's stable manifold instead of a log-thin spike (a ridge a
/// smooth critic can represent). Any positive cost gives W(F(x)) = ρ·(W(x) − c(x)).
#[derive(Clone, Debug)]
pub struct Cost {
    pub equilibrium: Vec<f64>,
    pub weights: Vec<f64>,
    pub bumps: Vec<Vec<f64>>,
    pub bump_height: f64,
    pub bump_width: f64,
}

impl Cost {
    /// The quadratic part (zero only at x*) and the bumps.
    fn parts(&self, sp: &envs::EnvSpec, x: &[f64]) -> (f64, f64) {
        let d2 = |p: &[f64]| -> f64 {
            wrapped_diff(sp, x, p)
                .iter()
                .zip(&self.weights)
                .map(|(d, wk)| wk * d * d)
                .sum()
        };
        let quad = d2(&self.equilibrium);
        let mut bump = 0.0;
        if self.bump_height > 0.0 {
            let s2 = self.bump_width * self.bump_width;
            for p in &self.bumps {
                let r = 1.0 - d2(p) / s2;
                if r > 0.0 {
                    bump += self.bump_height * r * r;
                }
            }
        }
        (quad, bump)
    }
    /// c(x) for a canonical state.
    pub fn eval(&self, sp: &envs::EnvSpec, x: &[f64]) -> f64 {
        let (q, b) = self.parts(sp, x);
        q + b
    }
}

/// The cost-to-go W(x) = Σ_{t < horizon} ρ^(−t) c(x_t) of each state (∞ when the
/// trajectory has not settled by the horizon: its last cost is above 1e-12), and F(x).
pub struct Rollouts {
    pub w: Vec<f64>,
    pub next: Vec<f64>,
    /// Where each trajectory ended (not canonicalised: a Pendulum's θ counts its turns).
    pub last: Vec<f64>,
}

/// Simulates the closed loop from every state of `x0` (`state_dim` numbers each), on
/// all cores.
pub fn cost_to_go(
    env: &dyn Env,
    policy: &Policy,
    x0: &[f64],
    cost: &Cost,
    rate: f64,
    horizon: usize,
) -> Rollouts {
    let sd = env.spec().state_dim;
    let n = x0.len() / sd;
    let threads = std::thread::available_parallelism()
        .map(|t| t.get())
        .unwrap_or(1)
        .clamp(1, 8);
    let per = n.div_ceil(threads).max(1);
    let mut w = vec![0.0; n];
    let mut next = x0.to_vec();
    let mut last = x0.to_vec();
    std::thread::scope(|s| {
        for ((wc, nc), lc) in w
            .chunks_mut(per)
            .zip(next.chunks_mut(per * sd))
            .zip(last.chunks_mut(per * sd))
        {
            s.spawn(move || rollout_chunk(env, policy, nc, wc, lc, cost, rate, horizon));
        }
    });
    Rollouts { w, next, last }
}

/// [`cost_to_go`] of one chunk: `states` holds x0 on entry and F(x0) on return.
#[allow(clippy::too_many_arguments)]
fn rollout_chunk(
    env: &dyn Env,
    policy: &Policy,
    states: &mut [f64],
    w: &mut [f64],
    last: &mut [f64],
    cost: &Cost,
    rate: f64,
    horizon: usize,
) {
    const SETTLED: f64 = 1e-12;
    let sp = env.spec();
    let sd = sp.state_dim;
    let inv_rho = 1.0 / (1.0 - rate * sp.dt);
    // (c(x), whether x has settled at x*: its quadratic cost is below 1e-12).
    let cost = |x: &[f64]| -> (f64, bool) {
        let mut c = x.to_vec();
        env.canonicalize(&mut c);
        let (q, b) = cost.parts(sp, &c);
        (q + b, q < SETTLED)
    };
    let n = w.len();
    let mut cur = states.to_vec();
    let mut active: Vec<usize> = (0..n).collect();
    let mut disc = 1.0;
    let mut buf = Vec::with_capacity(n * sd);
    for t in 0..horizon {
        active.retain(|&i| {
            let (c, settled) = cost(&cur[i * sd..(i + 1) * sd]);
            w[i] += disc * c;
            !settled
        });
        if t == 0 {
            // F(x) of every state, settled or not.
            closed_loop_step(env, policy, states);
            cur.copy_from_slice(states);
        } else {
            if active.is_empty() {
                break;
            }
            buf.clear();
            for &i in &active {
                buf.extend_from_slice(&cur[i * sd..(i + 1) * sd]);
            }
            closed_loop_step(env, policy, &mut buf);
            for (j, &i) in active.iter().enumerate() {
                cur[i * sd..(i + 1) * sd].copy_from_slice(&buf[j * sd..(j + 1) * sd]);
            }
        }
        disc *= inv_rho;
    }
    last.copy_from_slice(&cur);
    // Still moving after the horizon: the trajectory has not converged.
    if horizon > 1 {
        for &i in &active {
            if !cost(&cur[i * sd..(i + 1) * sd]).1 {
                w[i] = f64::INFINITY;
            }
        }
    }
}

/// What the fit did, for the log.
#[derive(Clone, Debug, Default)]
pub struct CostToGoReport {
    pub equilibrium: Vec<f64>,
    /// The closed loop's other fixed points (found only when the cost has bumps).
    pub fixed_points: Vec<Vec<f64>>,
    pub samples: usize,
    /// Uniform samples whose trajectory had not settled by the horizon.
    pub unsettled: usize,
    /// The cap on W, and W's quantiles 0.25 / 0.5 / 0.75 over the uniform samples.
    pub cap: f64,
    pub w_quantiles: [f64; 3],
    /// Per epoch: the weighted regression loss and the hinge term.
    pub epoch_loss: Vec<(f64, f64)>,
    /// Below the cap: RMS of V − y, and the fraction of pairs with
    /// V(F(x)) − V(x*) ≥ (1 − a·Δt)·(V(x) − V(x*)) (a = `rate`).
    pub rms_error: f64,
    pub violation_fraction: f64,
    /// Wall times of the rollouts and of the fit.
    pub seconds_rollout: f64,
    pub seconds_fit: f64,
}

/// The checkpoint with its critic replaced by one fitted to the policy's cost-to-go.
pub fn fit_cost_to_go(
    ckpt: &Checkpoint,
    cfg: &CostToGoConfig,
) -> Result<(Checkpoint, CostToGoReport)> {
    let env = envs::make(&ckpt.env)?;
    let sp = env.spec().clone();
    cfg.validate(sp.state_dim)?;
    let policy = runfiles::policy_from_checkpoint(ckpt)?;
    let old = runfiles::critic_from_checkpoint(ckpt)?;
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    let t0 = std::time::Instant::now();
    let eq = closed_loop_equilibrium(env.as_ref(), &policy)
        .context("finding the closed loop's equilibrium")?;

    // Samples: uniform over D, then a small box around x*.
    let sd = sp.state_dim;
    let n = cfg.samples + cfg.near_samples;
    let mut x0 = Vec::with_capacity(n * sd);
    for _ in 0..cfg.samples {
        for &(lo, hi) in &sp.domain {
            x0.push(rng.gen_range(lo..hi));
        }
    }
    for _ in 0..cfg.near_samples {
        for (k, &(lo, hi)) in sp.domain.iter().enumerate() {
            let h = cfg.near_width * (hi - lo) / 2.0;
            x0.push((eq[k] + rng.gen_range(-h..h)).clamp(lo, hi));
        }
    }
    let bumps = if cfg.bump_height > 0.0 {
        other_fixed_points(env.as_ref(), &policy, &eq)
    } else {
        Vec::new()
    };
    let cost = Cost {
        equilibrium: eq.clone(),
        weights: cfg.weights.clone(),
        bumps,
        bump_height: cfg.bump_height,
        bump_width: cfg.bump_width,
    };
    let ro = cost_to_go(env.as_ref(), &policy, &x0, &cost, cfg.rate, cfg.horizon);
    let seconds_rollout = t0.elapsed().as_secs_f64();

    let mut sorted: Vec<f64> = ro.w[..cfg.samples].to_vec();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let q =
        |p: f64| sorted[((p * (sorted.len() - 1) as f64).round() as usize).min(sorted.len() - 1)];
    let cap = q(cfg.cap_quantile);
    if !(cap.is_finite() && cap > 0.0) {
        bail!(
            "the {} quantile of the cost-to-go is {cap}: too few trajectories settle within {} steps",
            cfg.cap_quantile,
            cfg.horizon
        );
    }
    let unsettled = sorted.iter().filter(|w| w.is_infinite()).count();
    let rho = 1.0 - cfg.rate * sp.dt;
    let rho_cert = 1.0 - 0.1 * sp.dt;
    let y_of = |w: f64| (w.min(cap) / cap).powf(cfg.power);
    // Targets and per-sample weights.
    let mut y = Vec::with_capacity(n);
    let mut weight = Vec::with_capacity(n);
    let mut below = Vec::with_capacity(n);
    for i in 0..n {
        let w = ro.w[i];
        y.push(y_of(w) as f32);
        let c0 = {
            // c(x) from W(F(x)) = ρ(W(x) − c(x)) needs c; recompute it directly.
            let mut s = x0[i * sd..(i + 1) * sd].to_vec();
            env.canonicalize(&mut s);
            cost.eval(&sp, &s)
        };
        let w1 = rho * (w - c0);
        let inside = w < cap && w1 < cap;
        below.push(inside);
        let m = if inside {
            (rho_cert * y_of(w) - y_of(w1)).max(0.0)
        } else {
            1.0
        };
        weight.push(1.0 / (m + cfg.relative_floor).powf(cfg.relative));
    }
    let mean_w = weight.iter().sum::<f64>() / n as f64;
    let weight: Vec<f32> = weight.iter().map(|w| (w / mean_w) as f32).collect();

    // Observations of x and F(x), normalised as the critic sees them.
    let od = sp.obs_dim;
    let observe = |states: &[f64]| -> Mat {
        let mut o = vec![0.0f32; n * od];
        for i in 0..n {
            env.observe(&states[i * sd..(i + 1) * sd], &mut o[i * od..(i + 1) * od]);
        }
        old.norm.normalized(&Mat::from_vec(od, n, o))
    };
    let obs = observe(&x0);
    let obs_next = observe(&ro.next);
    let mut eq_obs = vec![0.0f32; od];
    env.observe(&eq, &mut eq_obs);
    let eq_obs = old.norm.normalized(&Mat::from_vec(od, 1, eq_obs));

    // A fresh critic of the checkpoint's architecture.
    let mut net = Mlp::new(&old.net.sizes(), 1.0, &mut rng);
    let mut opt = Adam::new(net.n_params(), cfg.lr);
    let mb = cfg.minibatch.min(n);
    let rho_h = (1.0 - cfg.hinge_rate * sp.dt) as f32;
    let mut idx: Vec<usize> = (0..n).collect();
    let mut grads = net.zero_grads();
    let total_steps = cfg.epochs * n.div_ceil(mb);
    let mut step = 0usize;
    let mut epoch_loss = Vec::with_capacity(cfg.epochs);
    let t1 = std::time::Instant::now();
    for _ in 0..cfg.epochs {
        idx.shuffle(&mut rng);
        let (mut reg, mut hin) = (0.0f64, 0.0f64);
        for chunk in idx.chunks(mb) {
            let m = chunk.len();
            let mut x = Mat::zeros(od, 2 * m + 1);
            for (k, &i) in chunk.iter().enumerate() {
                x.column_mut(k).copy_from(&obs.column(i));
                x.column_mut(m + k).copy_from(&obs_next.column(i));
            }
            x.column_mut(2 * m).copy_from(&eq_obs.column(0));
            let (out, tape) = net.forward_train(&x);
            let mut g = Mat::zeros(1, 2 * m + 1);
            let inv = 1.0 / m as f32;
            for (k, &i) in chunk.iter().enumerate() {
                let e = out[(0, k)] - y[i];
                reg += (weight[i] * e * e) as f64;
                g[(0, k)] += 2.0 * weight[i] * e * inv;
                if cfg.hinge_weight > 0.0 && below[i] {
                    let h = out[(0, m + k)] - rho_h * out[(0, k)];
                    if h > 0.0 {
                        let s = cfg.hinge_weight * weight[i].sqrt() * inv;
                        hin += (weight[i].sqrt() * h) as f64;
                        g[(0, m + k)] += s;
                        g[(0, k)] -= s * rho_h;
                    }
                }
            }
            let v_eq = out[(0, 2 * m)];
            g[(0, 2 * m)] = 2.0 * v_eq;
            grads.fill_zero();
            net.backward(&tape, &g, &mut grads);
            let frac = step as f64 / total_steps as f64;
            opt.lr = cfg.lr * (0.5 * (1.0 + (std::f64::consts::PI * frac).cos())) as f32;
            step += 1;
            if grads
                .slices()
                .iter()
                .all(|s| s.iter().all(|v| v.is_finite()))
            {
                opt.step(&mut net.param_slices_mut(), &grads.slices());
            }
        }
        epoch_loss.push((reg / n as f64, hin / n as f64));
    }
    let seconds_fit = t1.elapsed().as_secs_f64();

    // How well V fits, and how often it decreases, below the cap.
    let v = net.forward(&obs);
    let vn = net.forward(&obs_next);
    let v_eq = net.forward(&eq_obs)[0];
    let (mut se, mut bad, mut k) = (0.0f64, 0usize, 0usize);
    for i in 0..n {
        if below[i] {
            k += 1;
            se += ((v[i] - y[i]) as f64).powi(2);
            if (vn[i] - v_eq) as f64 >= rho_cert * (v[i] - v_eq) as f64 {
                bad += 1;
            }
        }
    }
    if let Some(path) = &cfg.dump {
        // For inspection: state, W, target, V, the decrease residual and the last state.
        let mut text = String::from("x0,x1,w,y,v,g,last0\n");
        for i in 0..n {
            let g = (vn[i] - v_eq) as f64 - rho_cert * (v[i] - v_eq) as f64;
            text.push_str(&format!(
                "{},{},{},{},{},{},{}\n",
                x0[i * sd],
                x0[i * sd + 1],
                ro.w[i],
                y[i],
                v[i],
                g,
                ro.last[i * sd]
            ));
        }
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    let mut out = ckpt.clone();
    out.critic = runfiles::mlp_to_wire(&net);
    let report = CostToGoReport {
        equilibrium: eq,
        fixed_points: cost.bumps.clone(),
        samples: n,
        unsettled,
        cap,
        w_quantiles: [q(0.25), q(0.5), q(0.75)],
        epoch_loss,
        rms_error: (se / k.max(1) as f64).sqrt(),
        violation_fraction: bad as f64 / k.max(1) as f64,
        seconds_rollout,
        seconds_fit,
    };
    Ok((out, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use envs::EnvSpec;
    use nn::RunningNorm;

    /// x' = A x, the observation is the state, no action enters.
    struct Linear {
        spec: EnvSpec,
        a: [[f64; 2]; 2],
    }

    impl Env for Linear {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn reset(&self, _: &mut dyn rand::RngCore, s: &mut [f64]) {
            s.fill(0.0);
        }
        fn observe(&self, s: &[f64], o: &mut [f32]) {
            o[0] = s[0] as f32;
            o[1] = s[1] as f32;
        }
        fn step(&self, s: &mut [f64], _: &[f32]) -> f64 {
            let (x, y) = (s[0], s[1]);
            s[0] = self.a[0][0] * x + self.a[0][1] * y;
            s[1] = self.a[1][0] * x + self.a[1][1] * y;
            0.0
        }
    }

    fn linear() -> Linear {
        Linear {
            spec: EnvSpec {
                id: "linear",
                obs_dim: 2,
                act_dim: 1,
                state_dim: 2,
                action_low: vec![-1.0],
                action_high: vec![1.0],
                dt: 0.05,
                max_episode_steps: 100,
                state_names: vec!["x", "y"],
                action_names: vec!["u"],
                domain: vec![(-1.0, 1.0), (-1.0, 1.0)],
                periodic: vec![false, false],
                invariant: vec![false, false],
                observation_lipschitz: 1.0,
                equilibrium: vec![0.0, 0.0],
                solved_return: 0.0,
            },
            a: [[0.9, 0.05], [-0.1, 0.8]],
        }
    }

    fn zero_policy() -> Policy {
        let mut rng = StdRng::seed_from_u64(1);
        let mut mean = Mlp::new(&[2, 4, 1], 1.0, &mut rng);
        for s in mean.param_slices_mut() {
            s.fill(0.0);
        }
        Policy {
            squashed: None,
            version: 0,
            norm: RunningNorm::new(2, 10.0, false),
            mean,
            dist: nn::DiagGaussian::new(1, 0.0),
        }
    }

    /// On x' = A x the target is the analytic sum xᵀPx, P = Σ_t ρ^(−t) (Aᵗ)ᵀ Q Aᵗ, the
    /// fixed point of P = Q + ρ^(−1)·AᵀPA; and W(F(x)) = ρ·(W(x) − c(x)).
    #[test]
    fn the_target_is_the_analytic_cost_to_go_of_a_linear_system() {
        let env = linear();
        let policy = zero_policy();
        let (q, rate) = ([1.0, 0.1], 0.1);
        let rho = 1.0 - rate * env.spec.dt;
        let a = nalgebra::Matrix2::new(0.9, 0.05, -0.1, 0.8);
        let qm = nalgebra::Matrix2::new(q[0], 0.0, 0.0, q[1]);
        let mut p = qm;
        for _ in 0..5000 {
            p = qm + a.transpose() * p * a / rho;
        }
        let eq = closed_loop_equilibrium(&env, &policy).unwrap();
        assert_eq!(eq, vec![0.0, 0.0]);
        let x0 = [0.5, -0.3, -1.0, 1.0, 0.01, 0.02, 0.0, 0.7];
        let cost = Cost {
            equilibrium: eq.clone(),
            weights: q.to_vec(),
            bumps: Vec::new(),
            bump_height: 0.0,
            bump_width: 0.1,
        };
        let ro = cost_to_go(&env, &policy, &x0, &cost, rate, 5000);
        for i in 0..4 {
            let x = nalgebra::Vector2::new(x0[2 * i], x0[2 * i + 1]);
            let analytic = (x.transpose() * p * x)[0];
            assert!(
                (ro.w[i] - analytic).abs() <= 1e-9 * analytic + 1e-10,
                "state {x:?}: rollout {} vs analytic {analytic}",
                ro.w[i]
            );
            let fx = a * x;
            assert!((ro.next[2 * i] - fx[0]).abs() < 1e-15);
            assert!((ro.next[2 * i + 1] - fx[1]).abs() < 1e-15);
            let c = q[0] * x[0] * x[0] + q[1] * x[1] * x[1];
            let w_next = (fx.transpose() * p * fx)[0];
            assert!((w_next - rho * (analytic - c)).abs() <= 1e-9 * analytic + 1e-10);
        }
    }

    /// A trajectory that has not settled by the horizon gets W = ∞.
    #[test]
    fn unsettled_trajectories_get_an_infinite_target() {
        let mut env = linear();
        env.a = [[1.0, 0.0], [0.0, 1.0]];
        let policy = zero_policy();
        let cost = Cost {
            equilibrium: vec![0.0, 0.0],
            weights: vec![1.0, 1.0],
            bumps: Vec::new(),
            bump_height: 0.0,
            bump_width: 0.1,
        };
        let ro = cost_to_go(&env, &policy, &[0.5, 0.0, 0.0, 0.0], &cost, 0.1, 50);
        assert!(ro.w[0].is_infinite());
        assert_eq!(ro.w[1], 0.0);
    }
}
