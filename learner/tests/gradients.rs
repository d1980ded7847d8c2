//! The learner's hand-derived gradients against finite differences, and its GAE and
//! shaped advantage against answers computed by hand — the functions checked here are the
//! ones `Polyc::update` calls (`polyc_learner::ppo`, `Polyc::step_risk`,
//! `Polyc::critic_gradient`).
//!
//! Style as in `nn/tests`: each loss is written again in f64 from its documented formula,
//! its value compared with the learner's, and the learner's (f32) gradient compared with
//! central differences of the f64 reference. Hinges are kept away from their kinks by
//! construction (or by rejection), so the differences are two-sided and exact up to
//! rounding.

use nn::{DiagGaussian, Mat, Mlp, Vector};
use polyc_learner::algo::{quantile, Columns, Polyc, PolycConfig, Segment, FIXED_POINT_QUANTILE};
use polyc_learner::ppo::{
    gae, policy_gradient, ppo_clip_loss, shaped_advantage, value_gradient, value_loss, PolicyBatch,
};
use rand::{rngs::StdRng, Rng, SeedableRng};

const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// Asserts `got ≈ want` entrywise, with a tolerance relative to each entry and to the
/// largest one (f32 analytic against an f64 reference).
fn assert_close(got: &[f32], want: &[f64], rel: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for (k, (&g, &w)) in got.iter().zip(want).enumerate() {
        let tol = rel * w.abs() + 1e-2 * rel * scale + 1e-6;
        assert!(
            (g as f64 - w).abs() <= tol,
            "{what}[{k}]: analytic {g}, finite difference {w} (tol {tol})"
        );
    }
}

/// Central differences of `f` at `x` in every coordinate.
fn central_differences(x: &[f64], h: f64, f: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    (0..x.len())
        .map(|k| {
            let (mut p, mut q) = (x.to_vec(), x.to_vec());
            p[k] += h;
            q[k] -= h;
            (f(&p) - f(&q)) / (2.0 * h)
        })
        .collect()
}

fn to64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// A net with non-trivial biases, so every parameter matters.
fn random_net(sizes: &[usize], gain: f32, rng: &mut StdRng) -> Mlp {
    let mut net = Mlp::new(sizes, gain, rng);
    for b in &mut net.biases {
        for v in b.iter_mut() {
            *v = rng.gen_range(-0.5..0.5);
        }
    }
    net
}

fn random_unit(n: usize, rng: &mut StdRng) -> Vec<f32> {
    let d: Vec<f32> = (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let norm = d.iter().map(|x| x * x).sum::<f32>().sqrt();
    d.iter().map(|x| x / norm).collect()
}

fn shifted(p: &[f32], d: &[f32], s: f32) -> Vec<f32> {
    p.iter().zip(d).map(|(p, d)| p + s * d).collect()
}

// ---------------------------------------------------------------- PPO-clip and entropy

fn log_prob64(log_std: &[f64], mean: &[f64], a: &[f64]) -> f64 {
    log_std
        .iter()
        .zip(mean)
        .zip(a)
        .map(|((&l, &m), &a)| {
            let z = (a - m) / l.exp();
            -0.5 * z * z - l - 0.5 * LN_2PI
        })
        .sum()
}

/// The PPO-clip objective written out: `−mean min(r·A, clip(r)·A) − c_ent·H`, with the
/// Gaussian's entropy `Σ (log σ + ½ ln 2πe)`. Returns (surrogate, total).
#[allow(clippy::too_many_arguments)]
fn ppo64(
    log_std: &[f64],
    mean: &[f64],
    actions: &[f64],
    old: &[f32],
    adv: &[f32],
    clip: f64,
    ent: f64,
) -> (f64, f64) {
    let d = log_std.len();
    let m = old.len();
    let mut s = 0.0;
    for k in 0..m {
        let lp = log_prob64(
            log_std,
            &mean[k * d..(k + 1) * d],
            &actions[k * d..(k + 1) * d],
        );
        let r = (lp - old[k] as f64).exp();
        let a = adv[k] as f64;
        s += (r * a).min(r.clamp(1.0 - clip, 1.0 + clip) * a);
    }
    let h: f64 = log_std.iter().map(|l| l + 0.5 * (LN_2PI + 1.0)).sum();
    let surrogate = -s / m as f64;
    (surrogate, surrogate - ent * h)
}

/// Probability ratios the samples are given, cycling: inside the clip range ε = 0.2,
/// below and above it, each at least 0.08 from the kinks at 0.8 and 1.2.
const RATIOS: [f64; 7] = [0.55, 0.7, 0.92, 1.0, 1.08, 1.35, 1.6];
const CLIP: f32 = 0.2;

/// A Gaussian policy's minibatch whose samples sit at [`RATIOS`], with positive
/// advantages on even rounds through them and negative ones on odd rounds, so every
/// region of the clipped objective occurs: unclipped inside the range, unclipped
/// outside it (r < 1 − ε with A > 0, r > 1 + ε with A < 0) and clipped (the other two).
struct PpoCase {
    dist: DiagGaussian,
    mean: Mat,
    actions: Mat,
    old: Vec<f32>,
    adv: Vec<f32>,
}

impl PpoCase {
    fn new(dist: DiagGaussian, mean: Mat, rng: &mut StdRng) -> Self {
        let (d, m) = mean.shape();
        let actions = Mat::from_fn(d, m, |_, _| rng.gen_range(-2.0..2.0));
        let lp = dist.log_prob(&mean, &actions);
        let old = (0..m)
            .map(|k| lp[k] - (RATIOS[k % RATIOS.len()] as f32).ln())
            .collect();
        let adv = (0..m)
            .map(|k| {
                let sign = if (k / RATIOS.len()).is_multiple_of(2) {
                    1.0
                } else {
                    -1.0
                };
                sign * rng.gen_range(0.2..2.0)
            })
            .collect();
        PpoCase {
            dist,
            mean,
            actions,
            old,
            adv,
        }
    }

    fn batch<'a>(&'a self, obs: &'a Mat) -> PolicyBatch<'a> {
        PolicyBatch {
            obs,
            actions: &self.actions,
            old_log_probs: &self.old,
            advantages: &self.adv,
        }
    }

    /// Whether sample k's clipped term is the smaller one (no gradient flows).
    fn clipped(&self, k: usize) -> bool {
        let r = RATIOS[k % RATIOS.len()];
        let a = self.adv[k];
        (r > 1.2 && a > 0.0) || (r < 0.8 && a < 0.0)
    }
}

fn random_dist(d: usize, rng: &mut StdRng) -> DiagGaussian {
    let mut dist = DiagGaussian::new(d, 0.0);
    for l in dist.log_std.iter_mut() {
        *l = rng.gen_range(-0.8..0.3);
    }
    dist
}

#[test]
fn ppo_clip_gradient_matches_finite_differences_in_every_region() {
    let mut rng = StdRng::seed_from_u64(1);
    let (d, m) = (2, 56);
    let dist = random_dist(d, &mut rng);
    let mean = Mat::from_fn(d, m, |_, _| rng.gen_range(-1.0..1.0));
    let c = PpoCase::new(dist, mean, &mut rng);
    let ent = 0.07f32;
    let obs = Mat::zeros(1, m);
    let l = ppo_clip_loss(&c.dist, &c.mean, &c.batch(&obs), CLIP, ent);

    // Every region occurs, and clipped samples get exactly no gradient.
    let mut regions = [0usize; 4];
    for k in 0..m {
        let (clipped, pos) = (c.clipped(k), c.adv[k] > 0.0);
        regions[2 * clipped as usize + pos as usize] += 1;
        let col = l.d_mean.column(k);
        if clipped {
            assert!(
                col.iter().all(|&g| g == 0.0),
                "sample {k} is clipped: {col}"
            );
        } else {
            assert!(
                col.iter().any(|&g| g != 0.0),
                "sample {k} is not clipped: {col}"
            );
        }
    }
    assert!(regions.iter().all(|&n| n >= 4), "regions {regions:?}");

    let ls = to64(c.dist.log_std.as_slice());
    let mu = to64(c.mean.as_slice());
    let act = to64(c.actions.as_slice());
    let f = |ls: &[f64], mu: &[f64]| ppo64(ls, mu, &act, &c.old, &c.adv, CLIP as f64, ent as f64);

    let (surrogate, total) = f(&ls, &mu);
    assert!((l.surrogate - surrogate).abs() < 1e-5 * surrogate.abs().max(1.0));
    assert!((l.total - total).abs() < 1e-5 * total.abs().max(1.0));
    // The diagnostics of the same ratios.
    let kl: f64 = (0..m)
        .map(|k| RATIOS[k % 7] - 1.0 - RATIOS[k % 7].ln())
        .sum();
    assert!((l.kl_sum - kl).abs() < 1e-4 * kl, "{} vs {kl}", l.kl_sum);
    let outside = (0..m)
        .filter(|&k| (RATIOS[k % 7] - 1.0).abs() > 0.2)
        .count();
    assert_eq!(l.clipped, outside);

    let h = 1e-5;
    let fd_mean = central_differences(&mu, h, |mu| f(&ls, mu).1);
    assert_close(l.d_mean.as_slice(), &fd_mean, 1e-3, "∂L/∂μ");
    let fd_ls = central_differences(&ls, h, |ls| f(ls, &mu).1);
    assert_close(l.d_log_std.as_slice(), &fd_ls, 1e-3, "∂L/∂log σ");
}

/// The entropy bonus is the whole difference between `ent_coef` 0 and c: the loss drops
/// by c·H and every log-std gradient entry by c, the mean's gradient not at all.
#[test]
fn entropy_bonus_lowers_the_loss_by_c_h_and_the_log_std_gradient_by_c() {
    let mut rng = StdRng::seed_from_u64(2);
    let (d, m) = (3, 28);
    let dist = random_dist(d, &mut rng);
    let mean = Mat::from_fn(d, m, |_, _| rng.gen_range(-1.0..1.0));
    let c = PpoCase::new(dist, mean, &mut rng);
    let obs = Mat::zeros(1, m);
    let ent = 0.05f32;
    let off = ppo_clip_loss(&c.dist, &c.mean, &c.batch(&obs), CLIP, 0.0);
    let on = ppo_clip_loss(&c.dist, &c.mean, &c.batch(&obs), CLIP, ent);
    let h: f64 = c
        .dist
        .log_std
        .iter()
        .map(|&l| l as f64 + 0.5 * (LN_2PI + 1.0))
        .sum();
    assert_eq!(off.surrogate, on.surrogate);
    assert_eq!(off.total, off.surrogate);
    assert!((on.total - (off.total - ent as f64 * h)).abs() < 1e-6);
    assert_eq!(off.d_mean, on.d_mean);
    for k in 0..d {
        let diff = on.d_log_std[k] - off.d_log_std[k];
        assert!((diff + ent).abs() < 1e-6, "log σ[{k}]: {diff}");
    }
}

/// Through a random policy net: the parameter gradient `policy_gradient` hands the
/// optimiser (net weights and log-std) is the derivative of the loss along random
/// directions.
#[test]
fn policy_gradient_through_the_net_matches_directional_differences() {
    let mut rng = StdRng::seed_from_u64(3);
    let sizes = [3, 8, 8, 2];
    let net = random_net(&sizes, 1.0, &mut rng);
    let m = 42;
    let obs = Mat::from_fn(3, m, |_, _| rng.gen_range(-1.5..1.5));
    let c = PpoCase::new(random_dist(2, &mut rng), net.forward(&obs), &mut rng);
    let ent = 0.03;
    let b = c.batch(&obs);
    let mut grads = net.zero_grads();
    let l = policy_gradient(&net, &c.dist, &b, CLIP, ent, &mut grads);
    let mut g = grads.to_flat();
    g.extend_from_slice(l.d_log_std.as_slice());
    let mut p = net.to_flat();
    p.extend_from_slice(c.dist.log_std.as_slice());
    let np = net.n_params();
    let at = |p: &[f32]| {
        let net = Mlp::from_flat(&sizes, &p[..np]).unwrap();
        let dist = DiagGaussian {
            log_std: Vector::from_column_slice(&p[np..]),
        };
        let mean = net.forward(&obs);
        let ratios: Vec<f32> = dist
            .log_prob(&mean, &c.actions)
            .iter()
            .zip(&c.old)
            .map(|(lp, old)| (lp - old).exp())
            .collect();
        (ppo_clip_loss(&dist, &mean, &b, CLIP, ent).total, ratios)
    };
    let h = 1e-2f32;
    for _ in 0..6 {
        let d = random_unit(p.len(), &mut rng);
        let ((fp, rp), (fm, rm)) = (at(&shifted(&p, &d, h)), at(&shifted(&p, &d, -h)));
        // No sample crosses a kink of the clipped objective between the two points.
        for (k, (a, b)) in rp.iter().zip(&rm).enumerate() {
            let side = |r: f32| (r > 1.0 + CLIP) as i8 - (r < 1.0 - CLIP) as i8;
            assert_eq!(side(*a), side(*b), "sample {k} crossed a kink: {a} / {b}");
        }
        let fd = (fp - fm) / (2.0 * h as f64);
        let analytic: f64 = g.iter().zip(&d).map(|(g, d)| (g * d) as f64).sum();
        assert!(
            (analytic - fd).abs() <= 1e-2 * fd.abs() + 1e-4,
            "directional derivative: analytic {analytic}, finite difference {fd}"
        );
    }
}

// ---------------------------------------------------------------- value loss

#[test]
fn value_loss_gradient_matches_finite_differences() {
    let mut rng = StdRng::seed_from_u64(4);
    let m = 33;
    let v = Mat::from_fn(1, m, |_, _| rng.gen_range(-5.0..5.0));
    let returns: Vec<f32> = (0..m).map(|_| rng.gen_range(-5.0..5.0)).collect();
    let (loss, g) = value_loss(&v, &returns);
    let f = |v: &[f64]| -> f64 {
        v.iter()
            .zip(&returns)
            .map(|(v, &r)| 0.5 * (v - r as f64).powi(2))
            .sum::<f64>()
            / m as f64
    };
    let v64 = to64(v.as_slice());
    assert!((loss - f(&v64)).abs() < 1e-6 * f(&v64));
    assert_close(
        g.as_slice(),
        &central_differences(&v64, 1e-4, f),
        1e-4,
        "∂L/∂V",
    );

    // Through a random value net, along random parameter directions.
    let sizes = [3, 8, 8, 1];
    let net = random_net(&sizes, 1.0, &mut rng);
    let obs = Mat::from_fn(3, m, |_, _| rng.gen_range(-1.5..1.5));
    let mut grads = net.zero_grads();
    let l = value_gradient(&net, &obs, &returns, &mut grads);
    assert_eq!(l, value_loss(&net.forward(&obs), &returns).0);
    let g = grads.to_flat();
    let p = net.to_flat();
    let at = |p: &[f32]| value_loss(&Mlp::from_flat(&sizes, p).unwrap().forward(&obs), &returns).0;
    let h = 1e-2f32;
    for _ in 0..6 {
        let d = random_unit(p.len(), &mut rng);
        let fd = (at(&shifted(&p, &d, h)) - at(&shifted(&p, &d, -h))) / (2.0 * h as f64);
        let analytic: f64 = g.iter().zip(&d).map(|(g, d)| (g * d) as f64).sum();
        assert!(
            (analytic - fd).abs() <= 1e-2 * fd.abs() + 1e-3,
            "directional derivative: analytic {analytic}, finite difference {fd}"
        );
    }
}

// ---------------------------------------------------------------- Lyapunov risk

fn pendulum_agent(cfg: PolycConfig, seed: u64) -> Polyc {
    let env = envs::make("pendulum").unwrap();
    let spec = env.spec().clone();
    let mut eq = vec![0.0f32; spec.obs_dim];
    env.observe(&spec.equilibrium, &mut eq);
    Polyc::new(cfg, &spec, eq, seed)
}

/// The terms of the critic's risk, each switched on or off.
#[derive(Clone, Copy, Debug)]
struct Terms {
    rate: f32,
    pd: f32,
    shrink: f32,
    cex: f32,
    fixed: f32,
}

impl Terms {
    fn agent(&self, seed: u64) -> Polyc {
        pendulum_agent(
            PolycConfig {
                hidden: vec![8, 8],
                risk_rate: self.rate,
                risk_pd_weight: self.pd,
                risk_shrink_weight: self.shrink,
                counterexample_weight: self.cex,
                fixed_point_weight: self.fixed,
                ..PolycConfig::default()
            },
            seed,
        )
    }
}

/// What the risk's parts come to, written out from `Polyc::step_risk`'s documentation,
/// and how often each hinge is active.
#[derive(Debug, Default)]
struct Risk64 {
    batch: f64,
    counterexample: f64,
    fixed_point: f64,
    total: f64,
    /// Active positivity, decrease, positive-definiteness and fixed-point hinges.
    active: [usize; 4],
    /// The hinge argument closest to its kink.
    closest_kink: f64,
}

fn risk64(t: &Terms, dt: f64, x: &Mat, v: &[f64], cols: Columns, q: f64) -> Risk64 {
    let (a, mu, shrink) = (t.rate as f64, t.pd as f64, t.shrink as f64);
    let e = cols.eq();
    let mut r = Risk64 {
        closest_kink: f64::INFINITY,
        ..Default::default()
    };
    let ell = |r: &mut Risk64, i: usize, j: usize| -> f64 {
        let d2: f64 = (0..x.nrows())
            .map(|k| (x[(k, i)] as f64 - x[(k, e)] as f64).powi(2))
            .sum();
        let args = [-v[i], (v[j] - v[i]) / dt + a * v[i], mu * d2 - v[i]];
        let on = [true, true, mu > 0.0];
        let mut sum = shrink * v[i];
        for (k, (&arg, &on)) in args.iter().zip(&on).enumerate() {
            if on {
                r.closest_kink = r.closest_kink.min(arg.abs());
                if arg > 0.0 {
                    r.active[k] += 1;
                    sum += arg;
                }
            }
        }
        sum
    };
    let m = cols.m;
    let batch: f64 = (0..m).map(|k| ell(&mut r, k, m + k)).sum::<f64>() / m as f64;
    r.batch = batch + v[e] * v[e];
    if cols.kc > 0 {
        r.counterexample = (0..cols.kc)
            .map(|j| ell(&mut r, cols.cex(j), cols.cex_next(j)))
            .sum::<f64>()
            / cols.kc as f64;
    }
    if cols.kf > 0 {
        for j in 0..cols.kf {
            let arg = q - v[cols.fixed(j)];
            r.closest_kink = r.closest_kink.min(arg.abs());
            if arg > 0.0 {
                r.active[3] += 1;
                r.fixed_point += arg;
            }
        }
        r.fixed_point /= cols.kf as f64;
    }
    r.total = r.batch + t.cex as f64 * r.counterexample + t.fixed as f64 * r.fixed_point;
    r
}

/// Each term of the risk alone and together: the value against the formula, the gradient
/// with respect to every critic output against central differences, on random outputs
/// whose hinges all stay at least 0.02 from their kinks. Every hinge that is switched on
/// is active somewhere and inactive somewhere.
#[test]
fn every_lyapunov_risk_term_matches_its_formula_and_finite_differences() {
    let none = Terms {
        rate: 0.0,
        pd: 0.0,
        shrink: 0.0,
        cex: 0.0,
        fixed: 0.0,
    };
    let cases = [
        // Positivity hinge, plain decrease hinge, V(s*)².
        (none, 0, 0),
        // The decrease hinge with a rate.
        (Terms { rate: 0.3, ..none }, 0, 0),
        (Terms { pd: 0.2, ..none }, 0, 0),
        (
            Terms {
                shrink: 0.05,
                ..none
            },
            0,
            0,
        ),
        (Terms { cex: 3.0, ..none }, 6, 0),
        (Terms { fixed: 2.0, ..none }, 0, 5),
        (
            Terms {
                rate: 0.3,
                pd: 0.2,
                shrink: 0.05,
                cex: 1.5,
                fixed: 2.5,
            },
            6,
            5,
        ),
    ];
    let mut rng = StdRng::seed_from_u64(5);
    for (t, kc, kf) in cases {
        let agent = t.agent(7);
        let dt = agent.dt as f64;
        let cols = Columns { m: 16, kc, kf };
        // Every hinge that is switched on must be active somewhere and inactive somewhere.
        let n_ell = cols.m + kc;
        let covers = |r: &Risk64| {
            [
                (true, n_ell),
                (true, n_ell),
                (t.pd > 0.0, n_ell),
                (kf > 0, kf),
            ]
            .iter()
            .zip(r.active)
            .all(|(&(on, n), a)| !on || (a > 0 && a < n))
        };
        let mut tries = 0;
        let (x, out, q, reference) = loop {
            tries += 1;
            assert!(tries < 1000, "{t:?}: no draw clear of the kinks");
            let x = Mat::from_fn(3, cols.total(), |_, _| rng.gen_range(-1.5..1.5));
            let out = Mat::from_fn(1, cols.total(), |_, _| rng.gen_range(-1.0..2.0));
            let q = quantile(&out.as_slice()[..cols.m], FIXED_POINT_QUANTILE);
            let r = risk64(&t, dt, &x, &to64(out.as_slice()), cols, q as f64);
            if r.closest_kink > 0.02 && covers(&r) {
                break (x, out, q, r);
            }
        };
        let what = format!(
            "{t:?}, kc {kc}, kf {kf}: hinges active {:?}",
            reference.active
        );
        let r = agent.step_risk(&x, &out, cols, q);
        for (got, want, part) in [
            (r.batch, reference.batch, "batch"),
            (r.counterexample, reference.counterexample, "counterexample"),
            (r.fixed_point, reference.fixed_point, "fixed point"),
            (r.total, reference.total, "total"),
        ] {
            assert!(
                (got - want).abs() <= 1e-5 * want.abs().max(1.0),
                "{what}: {part} risk {got}, formula {want}"
            );
        }
        let fd = central_differences(&to64(out.as_slice()), 1e-4, |v| {
            risk64(&t, dt, &x, v, cols, q as f64).total
        });
        assert_close(r.grad.as_slice(), &fd, 1e-4, &format!("{what}: ∂risk/∂V"));
    }
}

/// Through the critic: `critic_gradient`'s parameter gradient is the derivative of the
/// step's risk along random directions in parameter space (the fixed-point quantile q
/// held, as the risk prescribes), every term on, and no hinge crossing its kink in between.
#[test]
fn critic_gradient_matches_directional_differences() {
    let mut rng = StdRng::seed_from_u64(6);
    let t = Terms {
        rate: 0.3,
        pd: 0.2,
        shrink: 0.05,
        cex: 2.0,
        fixed: 1.5,
    };
    let mut agent = t.agent(8);
    agent.critic = random_net(&[3, 8, 8, 1], 1.0, &mut rng);
    let cols = Columns {
        m: 24,
        kc: 6,
        kf: 3,
    };
    let x = Mat::from_fn(3, cols.total(), |_, _| rng.gen_range(-1.5..1.5));
    let mut grads = agent.critic.zero_grads();
    let r = agent.critic_gradient(&x, cols, &mut grads);
    let g = grads.to_flat();
    let out = agent.critic.forward(&x);
    let q = quantile(&out.as_slice()[..cols.m], FIXED_POINT_QUANTILE);
    assert_eq!(r.total, agent.step_risk(&x, &out, cols, q).total);
    let active = risk64(
        &t,
        agent.dt as f64,
        &x,
        &to64(out.as_slice()),
        cols,
        q as f64,
    )
    .active;
    assert!(active.iter().all(|&n| n > 0), "inactive hinges: {active:?}");

    let p = agent.critic.to_flat();
    let sizes = agent.critic.sizes();
    let at = |p: &[f32]| {
        let v = Mlp::from_flat(&sizes, p).unwrap().forward(&x);
        let r64 = risk64(&t, agent.dt as f64, &x, &to64(v.as_slice()), cols, q as f64);
        (agent.step_risk(&x, &v, cols, q).total, r64.active)
    };
    let h = 1e-3f32;
    let (mut checked, mut tries) = (0, 0);
    while checked < 5 {
        tries += 1;
        assert!(tries < 50, "only {checked} kink-free directions in {tries}");
        let d = random_unit(p.len(), &mut rng);
        let ((fp, ap), (fm, am)) = (at(&shifted(&p, &d, h)), at(&shifted(&p, &d, -h)));
        if ap != am || ap != active {
            continue;
        }
        let fd = (fp - fm) / (2.0 * h as f64);
        let analytic: f64 = g.iter().zip(&d).map(|(g, d)| (g * d) as f64).sum();
        assert!(
            (analytic - fd).abs() <= 1e-2 * fd.abs() + 1e-2,
            "directional derivative: analytic {analytic}, finite difference {fd}"
        );
        checked += 1;
    }
}

// ---------------------------------------------------------------- advantages

/// GAE on two segments computed by hand. Segment A has two envs over three steps
/// (time-major: index t·2 + e); env 0 terminates at t = 1, env 1 times out at t = 1.
/// Segment B is one env over two steps. γ = 0.9, λ = 0.8, so γλ = 0.72.
///
/// | i | r    | V    | V(s') | end       | δ = r + γ·V(s')·[not terminated] − V   | A = δ + γλ·A_next·[not done] |
/// |---|------|------|-------|-----------|----------------------------------------|------------------------------|
/// | 4 | −0.5 | 1.0  | 2.0   | seg. end  | −0.5 + 1.8 − 1.0 = 0.3                 | 0.3                          |
/// | 2 | 2.0  | −0.5 | 3.0   | terminal  | 2.0 − (−0.5) = 2.5 (V(s') unused)      | 2.5                          |
/// | 0 | 1.0  | 0.5  | 1.5   |           | 1.0 + 1.35 − 0.5 = 1.85                | 1.85 + 0.72·2.5 = 3.65       |
/// | 5 | 1.5  | 0.25 | −1.0  | seg. end  | 1.5 − 0.9 − 0.25 = 0.35                | 0.35                         |
/// | 3 | 0.5  | 2.0  | 4.0   | time-out  | 0.5 + 3.6 − 2.0 = 2.1 (bootstrapped)   | 2.1 (cut: A₅ not added)      |
/// | 1 | −1.0 | 1.0  | 0.0   |           | −1.0 + 0 − 1.0 = −2.0                  | −2.0 + 0.72·2.1 = −0.488     |
/// | 7 | 1.0  | 0.5  | 2.0   | seg. end  | 1.0 + 1.8 − 0.5 = 2.3                  | 2.3                          |
/// | 6 | 1.0  | 0.0  | 0.5   |           | 1.0 + 0.45 − 0 = 1.45                  | 1.45 + 0.72·2.3 = 3.106      |
///
/// Returns are A + V.
#[test]
fn gae_matches_a_hand_computed_trajectory_with_a_termination_and_a_time_out() {
    let a_rewards = [1.0, -1.0, 2.0, 0.5, -0.5, 1.5];
    let a_term = [false, false, true, false, false, false];
    let a_trunc = [false, false, false, true, false, false];
    let b_rewards = [1.0, 1.0];
    let b_done = [false, false];
    let seg = |n_envs, n_steps, rewards, terminated, truncated| Segment {
        n_envs,
        n_steps,
        obs: &[],
        next_obs: &[],
        actions: &[],
        log_probs: &[],
        rewards,
        terminated,
        truncated,
        next_obs_mean: &[],
    };
    let segments = [
        seg(2, 3, &a_rewards[..], &a_term[..], &a_trunc[..]),
        seg(1, 2, &b_rewards[..], &b_done[..], &b_done[..]),
    ];
    let v = [0.5, 1.0, -0.5, 2.0, 1.0, 0.25, 0.0, 0.5];
    let vn = [1.5, 0.0, 3.0, 4.0, 2.0, -1.0, 0.5, 2.0];
    let (adv, returns) = gae(&segments, &v, &vn, 0.9, 0.8);
    let want_adv = [3.65, -0.488, 2.5, 2.1, 0.3, 0.35, 3.106, 2.3];
    let want_ret = [4.15, 0.512, 2.0, 4.1, 1.3, 0.6, 3.106, 2.8];
    for i in 0..8 {
        assert!(
            (adv[i] - want_adv[i]).abs() < 1e-5,
            "A[{i}] = {}, by hand {}",
            adv[i],
            want_adv[i]
        );
        assert!(
            (returns[i] - want_ret[i]).abs() < 1e-5,
            "G[{i}] = {}, by hand {}",
            returns[i],
            want_ret[i]
        );
    }
}

/// `A_L = (1 − β)·Â + β·min(0, −L V)`, by hand: the Lyapunov term only penalises.
#[test]
fn shaped_advantage_matches_a_hand_computation() {
    let adv = [1.0, -2.0, 0.5, 3.0];
    let lie = [0.4, -0.3, 0.0, 2.0];
    // β = 0.25: 0.75·1 + 0.25·(−0.4) = 0.65; 0.75·(−2) + 0 = −1.5; 0.75·0.5 = 0.375;
    // 0.75·3 + 0.25·(−2) = 1.75.
    let got = shaped_advantage(&adv, &lie, 0.25);
    for (g, w) in got.iter().zip([0.65, -1.5, 0.375, 1.75]) {
        assert!((g - w).abs() < 1e-6, "{got:?}");
    }
    // β = 0 is plain PPO, β = 1 the Lyapunov term alone.
    assert_eq!(shaped_advantage(&adv, &lie, 0.0), adv);
    assert_eq!(shaped_advantage(&adv, &lie, 1.0), [-0.4, 0.0, 0.0, -2.0]);
}

/// The same through the critic, with a one-unit critic worked out by hand:
/// V(x) = 2·tanh(0.5·x₀ − 0.25·x₁ + 0.1·x₂ + 0.2) − 0.3 on pendulum (Δt = 0.05).
/// s = (1, 0, 2): tanh(0.9) = 0.716297870, V = 1.132595740;
/// s' = (0.8, 0.3, 1): tanh(0.625) = 0.554599722, V = 0.809199445;
/// L V(s → s') = (0.809199445 − 1.132595740)/0.05 = −6.467925914, and the reverse +6.467925914.
#[test]
fn shaped_advantage_of_a_hand_computed_critic() {
    let mut agent = pendulum_agent(PolycConfig::default(), 0);
    assert_eq!(agent.dt, 0.05);
    agent.critic = Mlp::from_flat(&[3, 1, 1], &[0.5, -0.25, 0.1, 0.2, 2.0, -0.3]).unwrap();
    let (s, s1) = ([1.0f32, 0.0, 2.0], [0.8f32, 0.3, 1.0]);
    let obs = Mat::from_column_slice(3, 2, &[s, s1].concat());
    let next = Mat::from_column_slice(3, 2, &[s1, s].concat());
    let lie = agent.lie_derivative(&obs, &next);
    for (l, w) in lie.iter().zip([-6.467925914, 6.467925914]) {
        assert!((*l as f64 - w).abs() < 1e-4, "{lie:?}");
    }
    // β = 0.5, Â = (1, 1): the decreasing transition keeps 0.5, the increasing one
    // 0.5 − 0.5·6.467925914 = −2.733962957.
    let got = shaped_advantage(&[1.0, 1.0], &lie, 0.5);
    for (g, w) in got.iter().zip([0.5, -2.733962957]) {
        assert!((*g as f64 - w).abs() < 1e-4, "{got:?}");
    }
}
