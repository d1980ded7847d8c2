//! The diagonal Gaussian head.

use polyc_nn::{DiagGaussian, Mat, Vector};
use rand::{rngs::StdRng, Rng, SeedableRng};

const LN_2PI: f64 = 1.837_877_066_409_345_5;

fn reference_log_prob(log_std: &[f64], mean: &[f64], a: &[f64]) -> f64 {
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

fn setup(rng: &mut StdRng, d: usize, n: usize) -> (DiagGaussian, Mat, Mat, Vector) {
    let mut g = DiagGaussian::new(d, 0.0);
    for l in g.log_std.iter_mut() {
        *l = rng.gen_range(-1.0..0.5);
    }
    let mean = Mat::from_fn(d, n, |_, _| rng.gen_range(-1.0..1.0));
    let actions = Mat::from_fn(d, n, |_, _| rng.gen_range(-2.0..2.0));
    let w = Vector::from_fn(n, |_, _| rng.gen_range(-1.0..1.0));
    (g, mean, actions, w)
}

#[test]
fn log_prob_matches_the_density() {
    let mut rng = StdRng::seed_from_u64(1);
    let (g, mean, actions, _) = setup(&mut rng, 3, 20);
    let lp = g.log_prob(&mean, &actions);
    assert_eq!(lp.len(), 20);
    let ls: Vec<f64> = g.log_std.iter().map(|&v| v as f64).collect();
    for j in 0..20 {
        let m: Vec<f64> = mean.column(j).iter().map(|&v| v as f64).collect();
        let a: Vec<f64> = actions.column(j).iter().map(|&v| v as f64).collect();
        let want = reference_log_prob(&ls, &m, &a);
        assert!(
            (lp[j] as f64 - want).abs() < 1e-5 * want.abs().max(1.0),
            "{} vs {want}",
            lp[j]
        );
    }
    // A standard normal at its mean: −d/2 · ln 2π.
    let std = DiagGaussian::new(2, 0.0);
    let z = Mat::zeros(2, 1);
    assert!((std.log_prob(&z, &z)[0] as f64 + LN_2PI).abs() < 1e-6);
}

#[test]
fn log_prob_grads_match_finite_differences() {
    let mut rng = StdRng::seed_from_u64(2);
    let (d, n) = (3, 7);
    let (g, mean, actions, w) = setup(&mut rng, d, n);
    let (d_mean, d_log_std) = g.log_prob_grads(&mean, &actions, &w);
    assert_eq!(d_mean.shape(), (d, n));
    assert_eq!(d_log_std.len(), d);

    let ls: Vec<f64> = g.log_std.iter().map(|&v| v as f64).collect();
    let m64: Vec<f64> = mean.iter().map(|&v| v as f64).collect();
    let a64: Vec<f64> = actions.iter().map(|&v| v as f64).collect();
    let objective = |ls: &[f64], m: &[f64]| -> f64 {
        (0..n)
            .map(|j| {
                w[j] as f64
                    * reference_log_prob(ls, &m[j * d..(j + 1) * d], &a64[j * d..(j + 1) * d])
            })
            .sum()
    };
    let h = 1e-6;
    for k in 0..d * n {
        let (mut p, mut q) = (m64.clone(), m64.clone());
        p[k] += h;
        q[k] -= h;
        let fd = (objective(&ls, &p) - objective(&ls, &q)) / (2.0 * h);
        let an = d_mean.as_slice()[k] as f64;
        assert!(
            (an - fd).abs() < 1e-4 * fd.abs().max(1.0),
            "d_mean[{k}]: {an} vs {fd}"
        );
    }
    for k in 0..d {
        let (mut p, mut q) = (ls.clone(), ls.clone());
        p[k] += h;
        q[k] -= h;
        let fd = (objective(&p, &m64) - objective(&q, &m64)) / (2.0 * h);
        let an = d_log_std[k] as f64;
        assert!(
            (an - fd).abs() < 1e-4 * fd.abs().max(1.0),
            "d_log_std[{k}]: {an} vs {fd}"
        );
    }
}

#[test]
fn samples_have_the_right_moments() {
    let mut rng = StdRng::seed_from_u64(3);
    let mut g = DiagGaussian::new(2, 0.0);
    g.log_std[0] = (0.5f32).ln();
    g.log_std[1] = (2.0f32).ln();
    let n = 100_000;
    let mut mean = Mat::zeros(2, n);
    for j in 0..n {
        mean[(0, j)] = 1.0;
        mean[(1, j)] = -3.0;
    }
    let a = g.sample(&mean, &mut rng);
    assert_eq!(a.shape(), (2, n));
    for (d, (mu, sd)) in [(1.0f64, 0.5f64), (-3.0, 2.0)].into_iter().enumerate() {
        let row: Vec<f64> = a.row(d).iter().map(|&v| v as f64).collect();
        let m = row.iter().sum::<f64>() / n as f64;
        let s = (row.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n as f64).sqrt();
        assert!(
            (m - mu).abs() < 4.0 * sd / (n as f64).sqrt() + 1e-3,
            "mean {m} vs {mu}"
        );
        assert!((s - sd).abs() < 0.02 * sd, "std {s} vs {sd}");
    }
    // Same seed, same samples.
    let b = g.sample(&mean, &mut StdRng::seed_from_u64(3));
    assert_eq!(a, b);
}

#[test]
fn entropy_matches_formula_and_monte_carlo() {
    let mut rng = StdRng::seed_from_u64(4);
    let mut g = DiagGaussian::new(3, 0.0);
    g.log_std = Vector::from_column_slice(&[-0.5, 0.0, 0.7]);
    let want: f64 = g
        .log_std
        .iter()
        .map(|&l| l as f64 + 0.5 * (LN_2PI + 1.0))
        .sum();
    assert!((g.entropy() as f64 - want).abs() < 1e-6);
    let n = 50_000;
    let mean = Mat::zeros(3, n);
    let a = g.sample(&mean, &mut rng);
    let mc = -g.log_prob(&mean, &a).iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    assert!((mc - want).abs() < 0.03, "Monte Carlo {mc} vs {want}");
}

#[test]
#[should_panic(expected = "action dimensions")]
fn wrong_action_dim_panics() {
    DiagGaussian::new(2, 0.0).log_prob(&Mat::zeros(3, 1), &Mat::zeros(3, 1));
}
