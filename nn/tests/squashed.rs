//! The tanh-squashed Gaussian head (SAC): log-density against an independent f64
//! change-of-variables reference, reparameterised gradients against finite differences,
//! and the sampled actions' distribution against the density.

use polyc_nn::squashed::{
    deterministic, rsample, rsample_backward, sample_eps, LOG_STD_MAX, LOG_STD_MIN,
};
use polyc_nn::{Mat, SquashedGaussian, Vector};
use rand::{rngs::StdRng, Rng, SeedableRng};

const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// Gaussian log-density of `u` under N(μ, σ²), in f64.
fn normal_log_pdf(u: f64, mu: f64, log_std: f64) -> f64 {
    let z = (u - mu) / log_std.exp();
    -0.5 * z * z - log_std - 0.5 * LN_2PI
}

/// Mean, raw log-std (some entries beyond either clamp bound, some pushing `u` to where
/// `1 − tanh²` is about the 1e-6) and noise, `d × n`.
fn setup(rng: &mut StdRng, d: usize, n: usize) -> (Mat, Mat, Mat) {
    let mut mean = Mat::from_fn(d, n, |_, _| rng.gen_range(-2.0..2.0));
    let mut raw = Mat::from_fn(d, n, |_, _| rng.gen_range(-3.0..1.0));
    let eps = sample_eps(d, n, rng);
    // Clamped below and above (and well beyond).
    raw[(0, 0)] = -25.0;
    raw[(1, 1)] = -20.5;
    raw[(0, 2)] = 2.5;
    raw[(2, 3)] = 30.0;
    // Saturated tanh: with σ = e⁻²⁰, u ≈ μ, and 1 − tanh(7.25)² ≈ 2e-6, the same order
    // as the 1e-6 added to it; |u| = 4 and 10 on either side of that.
    for (j, m) in [(4, 7.25f32), (5, -7.25), (6, 4.0), (7, -10.0)] {
        mean[(1, j)] = m;
        raw[(1, j)] = -30.0;
    }
    (mean, raw, eps)
}

/// log π per column in f64, computed as a change of variables: the Gaussian density of
/// `u = μ + σ·ε` minus `ln |d tanh/du| = ln(1 − tanh(u)²)` (with SB3's 1e-6 added).
fn reference_log_prob(mean: &Mat, raw: &Mat, eps: &Mat) -> Vec<f64> {
    (0..mean.ncols())
        .map(|j| {
            (0..mean.nrows())
                .map(|i| {
                    let mu = mean[(i, j)] as f64;
                    let l = (raw[(i, j)] as f64).clamp(LOG_STD_MIN as f64, LOG_STD_MAX as f64);
                    let u = mu + l.exp() * eps[(i, j)] as f64;
                    normal_log_pdf(u, mu, l) - (1.0 - u.tanh().powi(2) + 1e-6).ln()
                })
                .sum()
        })
        .collect()
}

#[test]
fn rsample_matches_the_change_of_variables_density() {
    let mut rng = StdRng::seed_from_u64(1);
    let (d, n) = (3, 60);
    let (mean, raw, eps) = setup(&mut rng, d, n);
    let s = rsample(&mean, &raw, &eps);
    assert_eq!(s.pre.shape(), (d, n));
    assert_eq!(s.action.shape(), (d, n));
    assert_eq!(s.log_prob.len(), n);
    assert_eq!(s.eps, eps);
    assert_eq!(s.log_std, raw.map(|l| l.clamp(LOG_STD_MIN, LOG_STD_MAX)));
    assert_eq!(s.log_std[(0, 0)], LOG_STD_MIN);
    assert_eq!(s.log_std[(2, 3)], LOG_STD_MAX);
    for k in 0..d * n {
        let (mu, l, e) = (
            mean.as_slice()[k],
            s.log_std.as_slice()[k],
            eps.as_slice()[k],
        );
        let u = s.pre.as_slice()[k];
        let want = mu as f64 + (l as f64).exp() * e as f64;
        assert!((u as f64 - want).abs() <= 1e-6 * want.abs().max(1.0));
        assert_eq!(s.action.as_slice()[k], u.tanh(), "the exact f32 tanh");
        assert!(s.action.as_slice()[k].abs() <= 1.0);
    }
    let want = reference_log_prob(&mean, &raw, &eps);
    for (j, (&got, &want)) in s.log_prob.iter().zip(&want).enumerate() {
        assert!(
            (got as f64 - want).abs() <= 2e-5 * want.abs().max(1.0),
            "column {j}: {got} vs {want}"
        );
    }
    // A standard normal at ε = 0: u = 0, so −d·(½ ln 2π + ln(1 + 1e-6)).
    let z = Mat::zeros(2, 1);
    let s = rsample(&z, &z, &z);
    let want = -2.0 * (0.5 * LN_2PI + (1.0f64 + 1e-6).ln());
    assert!((s.log_prob[0] as f64 - want).abs() < 1e-6);
}

/// The loss `Σ c1 ⊙ action + Σ_j c2_j · log_prob_j` in f64, as a function of the mean
/// and the raw log-std with ε fixed.
fn reference_loss(mean: &[f64], raw: &[f64], eps: &Mat, c1: &Mat, c2: &Vector) -> f64 {
    let d = eps.nrows();
    let mut loss = 0.0;
    for k in 0..mean.len() {
        let (i, j) = (k % d, k / d);
        let l = raw[k].clamp(LOG_STD_MIN as f64, LOG_STD_MAX as f64);
        let e = eps[(i, j)] as f64;
        let u = mean[k] + l.exp() * e;
        let t = u.tanh();
        let log_prob = -0.5 * e * e - l - 0.5 * LN_2PI - (1.0 - t * t + 1e-6).ln();
        loss += c1[(i, j)] as f64 * t + c2[j] as f64 * log_prob;
    }
    loss
}

#[test]
fn rsample_backward_matches_finite_differences() {
    let mut rng = StdRng::seed_from_u64(2);
    let (d, n) = (3, 12);
    let (mean, raw, eps) = setup(&mut rng, d, n);
    let c1 = Mat::from_fn(d, n, |_, _| rng.gen_range(-1.0..1.0));
    let c2 = Vector::from_fn(n, |_, _| rng.gen_range(-1.0..1.0));
    let s = rsample(&mean, &raw, &eps);
    let (d_mean, d_raw) = rsample_backward(&s, &c1, &c2);
    assert_eq!(d_mean.shape(), (d, n));
    assert_eq!(d_raw.shape(), (d, n));

    let m64: Vec<f64> = mean.iter().map(|&v| v as f64).collect();
    let r64: Vec<f64> = raw.iter().map(|&v| v as f64).collect();
    let loss = |m: &[f64], r: &[f64]| reference_loss(m, r, &eps, &c1, &c2);
    let h = 1e-6;
    let check = |what: &str, k: usize, an: f32, fd: f64| {
        let tol = 1e-3 * fd.abs() + 1e-5;
        assert!(
            (an as f64 - fd).abs() <= tol,
            "{what}[{k}]: analytic {an}, finite difference {fd}"
        );
    };
    for k in 0..d * n {
        let (mut p, mut q) = (m64.clone(), m64.clone());
        p[k] += h;
        q[k] -= h;
        let fd = (loss(&p, &r64) - loss(&q, &r64)) / (2.0 * h);
        check("d_mean", k, d_mean.as_slice()[k], fd);
        let (mut p, mut q) = (r64.clone(), r64.clone());
        p[k] += h;
        q[k] -= h;
        let fd = (loss(&m64, &p) - loss(&m64, &q)) / (2.0 * h);
        check("d_log_std_raw", k, d_raw.as_slice()[k], fd);
        let clamped = !(LOG_STD_MIN..=LOG_STD_MAX).contains(&raw.as_slice()[k]);
        if clamped {
            assert_eq!(fd, 0.0, "the clamp is flat at entry {k}");
            assert_eq!(
                d_raw.as_slice()[k],
                0.0,
                "no gradient through the clamp at {k}"
            );
        }
    }
    // Each kind of entry was exercised: clamped, and inside with a non-zero gradient.
    let n_clamped = raw
        .iter()
        .filter(|l| !(LOG_STD_MIN..=LOG_STD_MAX).contains(*l))
        .count();
    assert!(n_clamped >= 8, "{n_clamped}");
    assert!(d_raw.iter().filter(|&&g| g != 0.0).count() >= d * n - n_clamped);

    // The associated-function spelling is the same thing.
    let s2 = SquashedGaussian::rsample(&mean, &raw, &eps);
    assert_eq!(s2, s);
    assert_eq!(
        SquashedGaussian::rsample_backward(&s2, &c1, &c2),
        (d_mean, d_raw)
    );
}

/// Only one of the two loss terms at a time: the action path alone (tanh' = 1 − t²) and
/// the log-prob path alone (which has the extra −1 per log-std entry).
#[test]
fn rsample_backward_separates_the_two_paths() {
    let mean = Mat::from_column_slice(2, 1, &[0.4, -1.0]);
    let raw = Mat::from_column_slice(2, 1, &[-0.5, 0.3]);
    let eps = Mat::from_column_slice(2, 1, &[0.7, -1.2]);
    let s = rsample(&mean, &raw, &eps);
    let (dm, dl) = rsample_backward(&s, &Mat::from_element(2, 1, 1.0), &Vector::zeros(1));
    for i in 0..2 {
        let t = s.action[(i, 0)];
        let sigma_eps = raw[(i, 0)].exp() * eps[(i, 0)];
        assert!((dm[(i, 0)] - (1.0 - t * t)).abs() < 1e-6);
        assert!((dl[(i, 0)] - (1.0 - t * t) * sigma_eps).abs() < 1e-6);
    }
    let (dm, dl) = rsample_backward(&s, &Mat::zeros(2, 1), &Vector::from_element(1, 1.0));
    for i in 0..2 {
        let t = s.action[(i, 0)];
        let s2 = 1.0 - t * t;
        let dlogp_du = 2.0 * t * s2 / (s2 + 1e-6);
        let sigma_eps = raw[(i, 0)].exp() * eps[(i, 0)];
        assert!((dm[(i, 0)] - dlogp_du).abs() < 1e-5);
        assert!((dl[(i, 0)] - (dlogp_du * sigma_eps - 1.0)).abs() < 1e-5);
    }
}

/// Simpson's rule for `f` on [lo, hi] with `n` (even) intervals.
fn simpson(f: impl Fn(f64) -> f64, lo: f64, hi: f64, n: usize) -> f64 {
    let h = (hi - lo) / n as f64;
    let mut sum = f(lo) + f(hi);
    for k in 1..n {
        sum += f(lo + k as f64 * h) * if k % 2 == 1 { 4.0 } else { 2.0 };
    }
    sum * h / 3.0
}

/// 200 000 one-dimensional samples: the fraction of actions in each of a few intervals
/// matches the integral of `exp(log_prob)` over it, so `log_prob` really is the log-density
/// of `action` (not of `pre`, and with the right Jacobian).
#[test]
fn actions_follow_the_density_exp_log_prob() {
    let mut rng = StdRng::seed_from_u64(3);
    let (mu, log_std) = (0.3f32, 0.8f32.ln());
    let n = 200_000;
    let eps = sample_eps(1, n, &mut rng);
    let s = rsample(
        &Mat::from_element(1, n, mu),
        &Mat::from_element(1, n, log_std),
        &eps,
    );
    // The noise is standard normal.
    let e: Vec<f64> = eps.iter().map(|&v| v as f64).collect();
    let m = e.iter().sum::<f64>() / n as f64;
    let var = e.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n as f64;
    assert!(
        m.abs() < 0.01 && (var - 1.0).abs() < 0.01,
        "ε: mean {m}, var {var}"
    );

    // The density of an action, through rsample itself: the ε that lands on it.
    let density = |a: f64| -> f64 {
        let u = a.atanh();
        let e = ((u - mu as f64) / (log_std as f64).exp()) as f32;
        let one = Mat::from_element(1, 1, 1.0);
        let s = rsample(&(&one * mu), &(&one * log_std), &(&one * e));
        (s.log_prob[0] as f64).exp()
    };
    let total = simpson(density, -0.999, 0.999, 4000);
    assert!((total - 1.0).abs() < 1e-3, "density integrates to {total}");
    for (lo, hi) in [
        (-0.95, -0.5),
        (-0.5, 0.0),
        (0.0, 0.3),
        (0.3, 0.7),
        (0.7, 0.95),
        (0.95, 0.999),
    ] {
        let want = simpson(density, lo, hi, 2000);
        let got = s
            .action
            .iter()
            .filter(|&&a| (lo..hi).contains(&(a as f64)))
            .count() as f64
            / n as f64;
        assert!(
            (got - want).abs() < 0.01,
            "P({lo} ≤ a < {hi}): sampled {got}, integrated {want}"
        );
    }
}

#[test]
fn deterministic_is_the_noise_free_sample() {
    let mut rng = StdRng::seed_from_u64(4);
    let mean = Mat::from_fn(2, 9, |_, _| rng.gen_range(-5.0..5.0));
    let raw = Mat::from_fn(2, 9, |_, _| rng.gen_range(-1.0..1.0));
    let a = deterministic(&mean);
    assert_eq!(a, mean.map(f32::tanh));
    assert_eq!(rsample(&mean, &raw, &Mat::zeros(2, 9)).action, a);
    assert_eq!(SquashedGaussian::deterministic(&mean), a);
}

#[test]
fn sample_eps_is_seeded_and_column_major() {
    let a = sample_eps(3, 4, &mut StdRng::seed_from_u64(5));
    let b = SquashedGaussian::sample_eps(3, 4, &mut StdRng::seed_from_u64(5));
    assert_eq!(a.shape(), (3, 4));
    assert_eq!(a, b);
    // The first three draws make the first sample.
    let first = sample_eps(3, 1, &mut StdRng::seed_from_u64(5));
    assert_eq!(a.column(0), first.column(0));
}

#[test]
fn empty_shapes_are_fine() {
    let s = rsample(&Mat::zeros(0, 4), &Mat::zeros(0, 4), &Mat::zeros(0, 4));
    assert_eq!(s.log_prob, Vector::zeros(4));
    let (dm, dl) = rsample_backward(&s, &Mat::zeros(0, 4), &Vector::zeros(4));
    assert_eq!((dm.shape(), dl.shape()), ((0, 4), (0, 4)));
    let s = rsample(&Mat::zeros(2, 0), &Mat::zeros(2, 0), &Mat::zeros(2, 0));
    assert_eq!(s.log_prob.len(), 0);
}

#[test]
#[should_panic(expected = "differ in shape")]
fn rsample_rejects_mismatched_shapes() {
    rsample(&Mat::zeros(2, 3), &Mat::zeros(2, 3), &Mat::zeros(3, 2));
}

#[test]
#[should_panic(expected = "one entry per column")]
fn rsample_backward_rejects_a_short_grad_log_prob() {
    let z = Mat::zeros(2, 3);
    let s = rsample(&z, &z, &z);
    rsample_backward(&s, &z, &Vector::zeros(2));
}
