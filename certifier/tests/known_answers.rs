//! The certifier on hand-made systems whose answer is known.

use envs::{Env, EnvSpec};
use nn::{DiagGaussian, Mlp, Policy, RunningNorm};
use polyc_certifier::grid::{certify, Candidate, CertifyConfig};
use rand::RngCore;
use std::sync::Arc;

/// x' = x + Δt·A·x on the box [−1, 1]², ignoring the action.
struct Linear {
    a: [[f64; 2]; 2],
    spec: EnvSpec,
}

impl Linear {
    fn env(a: [[f64; 2]; 2]) -> Arc<dyn Env> {
        Arc::new(Self {
            a,
            spec: EnvSpec {
                id: "linear",
                obs_dim: 2,
                act_dim: 1,
                state_dim: 2,
                action_low: vec![-1.0],
                action_high: vec![1.0],
                dt: 0.01,
                max_episode_steps: 1000,
                state_names: vec!["x", "y"],
                action_names: vec!["u"],
                domain: vec![(-1.0, 1.0), (-1.0, 1.0)],
                periodic: vec![false, false],
                invariant: vec![false, false],
                observation_lipschitz: 1.0,
                equilibrium: vec![0.0, 0.0],
                solved_return: 0.0,
            },
        })
    }
}

impl Env for Linear {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&self, _rng: &mut dyn RngCore, state: &mut [f64]) {
        state.fill(0.5);
    }
    fn observe(&self, state: &[f64], obs: &mut [f32]) {
        obs[0] = state[0] as f32;
        obs[1] = state[1] as f32;
    }
    fn step(&self, s: &mut [f64], _action: &[f32]) -> f64 {
        let (x, y) = (s[0], s[1]);
        s[0] = x + self.spec.dt * (self.a[0][0] * x + self.a[0][1] * y);
        s[1] = y + self.spec.dt * (self.a[1][0] * x + self.a[1][1] * y);
        0.0
    }
}

/// V(x) = |x|² plus an optional Gaussian bump (a planted violation: climbing its near
/// side makes V rise along trajectories that flow inward).
struct Quadratic {
    bump: Option<([f64; 2], f64, f64)>,
}

impl Candidate for Quadratic {
    fn name(&self) -> &str {
        "quadratic"
    }
    fn values(&self, _env: &dyn Env, states: &[f64]) -> Vec<f64> {
        states
            .chunks_exact(2)
            .map(|s| {
                let mut v = s[0] * s[0] + s[1] * s[1];
                if let Some((c, r, h)) = self.bump {
                    let d2 = (s[0] - c[0]).powi(2) + (s[1] - c[1]).powi(2);
                    v += h * (-d2 / (r * r)).exp();
                }
                v
            })
            .collect()
    }
}

/// A policy whose mean is 0 everywhere (the systems ignore it anyway).
fn zero_policy() -> Policy {
    let sizes = [2, 4, 1];
    Policy {
        squashed: None,
        version: 0,
        norm: RunningNorm::new(2, 10.0, false),
        mean: Mlp::from_flat(&sizes, &[0.0; 2 * 4 + 4 + 4 + 1]).unwrap(),
        dist: DiagGaussian::new(1, 0.0),
    }
}

/// The heuristic (almost-mode) grid check these known answers are about; sound mode has
/// its own in `sound.rs`.
fn config(n: usize) -> CertifyConfig {
    CertifyConfig {
        mode: polyc_certifier::Mode::Almost,
        grid: vec![n, n],
        mc_trials: 300,
        mc_horizon: 600,
        roa_samples: 300,
        roa_horizon: 600,
        ..CertifyConfig::default()
    }
}

#[test]
fn stable_linear_system_certifies_the_analytic_level_set() {
    let env = Linear::env([[-1.0, 0.0], [0.0, -1.0]]);
    let n = 201;
    let (cert, _) = certify(
        &env,
        &zero_policy(),
        &Quadratic { bump: None },
        &config(n),
        "t",
        0,
    )
    .unwrap();
    assert_eq!(cert.verdict, "validated", "{cert:#?}");
    // The largest sublevel set of |x|² inside the box is the unit disc: area π of 4.
    let h = 2.0 / n as f64;
    let expected = std::f64::consts::PI / 4.0;
    assert!(
        (cert.certified_volume_fraction - expected).abs() < 4.0 * h,
        "certified {} vs analytic {expected}",
        cert.certified_volume_fraction
    );
    let c2 = cert.c2.unwrap();
    assert!((c2 - 1.0).abs() < 4.0 * h, "c2 {c2} should be about 1");
    assert!(cert.mc_success_fraction >= 0.99, "{cert:#?}");
    assert!(cert.empirical_roa_fraction > 0.99, "{cert:#?}");
}

#[test]
fn a_system_with_an_unstable_direction_does_not_validate() {
    let env = Linear::env([[0.5, 0.0], [0.0, -1.0]]);
    let (cert, _) = certify(
        &env,
        &zero_policy(),
        &Quadratic { bump: None },
        &config(151),
        "t",
        0,
    )
    .unwrap();
    assert_eq!(cert.verdict, "not_validated", "{cert:#?}");
    assert!(!cert.reasons.is_empty());
}

#[test]
fn a_planted_violation_blob_larger_than_epsilon_leaves_no_component_above_epsilon_in_the_band() {
    let env = Linear::env([[-1.0, 0.0], [0.0, -1.0]]);
    let cand = Quadratic {
        bump: Some(([0.6, 0.0], 0.15, 0.3)),
    };
    let cfg = config(201);
    let (cert, land) = certify(&env, &zero_policy(), &cand, &cfg, "t", 0).unwrap();
    // The blob: violating cells within the bump's radius.
    let n = 201;
    let h = 2.0 / n as f64;
    let mut blob = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let (x, y) = (-1.0 + (i as f64 + 0.5) * h, -1.0 + (j as f64 + 0.5) * h);
            if ((x - 0.6).powi(2) + y * y).sqrt() < 0.2 && land.violating[i * n + j] {
                blob.push(i * n + j);
            }
        }
    }
    let blob_volume = blob.len() as f64 * h * h;
    assert!(
        blob_volume > cert.epsilon,
        "the planted blob ({blob_volume}) must exceed ε ({})",
        cert.epsilon
    );
    // Whatever levels the certifier drew, every violation component inside
    // B = {c1 ≤ V ≤ c2} ∩ certified set is at most ε (recomputed here by flood fill
    // with the 8-neighbourhood), so the blob cannot sit in B whole.
    let c1 = cert.c1.unwrap();
    let in_band = |k: usize| land.certified[k] && land.violating[k] && land.values[k] >= c1;
    let mut seen = vec![false; n * n];
    let mut largest = 0usize;
    for start in 0..n * n {
        if seen[start] || !in_band(start) {
            continue;
        }
        let (mut stack, mut size) = (vec![start], 0usize);
        seen[start] = true;
        while let Some(k) = stack.pop() {
            size += 1;
            let (i, j) = ((k / n) as isize, (k % n) as isize);
            for di in -1..=1 {
                for dj in -1..=1 {
                    let (a, b) = (i + di, j + dj);
                    if (di, dj) != (0, 0)
                        && (0..n as isize).contains(&a)
                        && (0..n as isize).contains(&b)
                    {
                        let m = a as usize * n + b as usize;
                        if !seen[m] && in_band(m) {
                            seen[m] = true;
                            stack.push(m);
                        }
                    }
                }
            }
        }
        largest = largest.max(size);
    }
    assert!(
        largest as f64 * h * h <= cert.epsilon + 1e-12,
        "a violation component of {} cells ({}) in B exceeds ε = {}",
        largest,
        largest as f64 * h * h,
        cert.epsilon
    );
    assert!(blob.iter().any(|&k| !in_band(k)), "the whole blob is in B");
    assert!(
        (cert.largest_violation_component_volume - largest as f64 * h * h).abs() < 1e-9,
        "{cert:#?}"
    );
    assert_eq!(cert.verdict, "validated", "{cert:#?}");
}

/// V(x) = |x|² plus many small Gaussian bumps at `centres` (radius `r`, height `h`).
struct Bumpy {
    centres: Vec<[f64; 2]>,
    r: f64,
    h: f64,
}

impl Candidate for Bumpy {
    fn name(&self) -> &str {
        "bumpy"
    }
    fn values(&self, _env: &dyn Env, states: &[f64]) -> Vec<f64> {
        states
            .chunks_exact(2)
            .map(|s| {
                let mut v = s[0] * s[0] + s[1] * s[1];
                for c in &self.centres {
                    let d2 = (s[0] - c[0]).powi(2) + (s[1] - c[1]).powi(2);
                    if d2 < 16.0 * self.r * self.r {
                        v += self.h * (-d2 / (self.r * self.r)).exp();
                    }
                }
                v
            })
            .collect()
    }
}

fn lattice(spacing: f64, keep: impl Fn(f64, f64) -> bool) -> Vec<[f64; 2]> {
    let k = (1.0 / spacing) as i64;
    let mut out = Vec::new();
    for i in -k..=k {
        for j in -k..=k {
            let (x, y) = (i as f64 * spacing, j as f64 * spacing);
            if keep(x, y) {
                out.push([x, y]);
            }
        }
    }
    out
}

#[test]
fn sparse_small_violations_validate_in_almost_mode_but_not_in_strict_mode() {
    use polyc_certifier::grid::Mode;
    let env = Linear::env([[-1.0, 0.0], [0.0, -1.0]]);
    // Tiny bumps every 0.1 outside the equilibrium's neighbourhood N (|x|∞ ≤ 0.1 here)
    // and eight on the circle of radius 0.1 at N's edge: each makes a violation
    // component of a few cells, far below ε.
    let mut centres = lattice(0.1, |x, y| x.abs().max(y.abs()) > 0.15);
    centres.extend((0..8).map(|k| {
        let t = k as f64 * std::f64::consts::TAU / 8.0;
        [0.1 * t.cos(), 0.1 * t.sin()]
    }));
    let cand = Bumpy {
        centres,
        r: 0.012,
        h: 0.02,
    };
    let cfg = config(201);
    let (almost, _) = certify(&env, &zero_policy(), &cand, &cfg, "t", 0).unwrap();
    assert_eq!(almost.verdict, "validated", "{almost:#?}");
    assert!(almost.violations_in_band > 0, "{almost:#?}");
    assert!(
        almost.largest_violation_component_volume <= almost.epsilon,
        "{almost:#?}"
    );
    assert!(almost.certified_volume_fraction > 0.5, "{almost:#?}");
    let strict_cfg = CertifyConfig {
        mode: Mode::Strict,
        ..config(201)
    };
    let (strict, _) = certify(&env, &zero_policy(), &cand, &strict_cfg, "t", 0).unwrap();
    assert_eq!(strict.mode, "strict");
    // Bumps sit on N's edge: no band reaching beyond N avoids them.
    assert_eq!(strict.verdict, "not_validated", "{strict:#?}");
    assert_eq!(strict.certified_volume_fraction, 0.0);
    // Without the bumps, strict mode certifies the smooth bowl.
    let (smooth, _) = certify(
        &env,
        &zero_policy(),
        &Quadratic { bump: None },
        &strict_cfg,
        "t",
        0,
    )
    .unwrap();
    assert_eq!(smooth.verdict, "validated", "{smooth:#?}");
    assert!(smooth.certified_volume_fraction > 0.7, "{smooth:#?}");
}

#[test]
fn a_violation_blob_larger_than_epsilon_around_the_target_does_not_validate() {
    let env = Linear::env([[-1.0, 0.0], [0.0, -1.0]]);
    // A ring of bumps on the edge of the equilibrium's neighbourhood N (|x|∞ ≤ 0.1
    // here) whose outer flanks merge into one violation component far larger than ε:
    // every set that reaches beyond N must cross it.
    let ring: Vec<[f64; 2]> = (0..48)
        .map(|k| {
            let t = k as f64 * std::f64::consts::TAU / 48.0;
            [0.1 * t.cos(), 0.1 * t.sin()]
        })
        .collect();
    let cand = Bumpy {
        centres: ring,
        r: 0.03,
        h: 0.05,
    };
    let (cert, land) = certify(&env, &zero_policy(), &cand, &config(201), "t", 0).unwrap();
    let blob_cells = land.violating.iter().filter(|&&v| v).count();
    let h = 2.0 / 201.0;
    assert!(
        blob_cells as f64 * h * h > 5.0 * cert.epsilon,
        "{blob_cells} violating cells"
    );
    assert_eq!(cert.verdict, "not_validated", "{cert:#?}");
    assert_eq!(cert.certified_volume_fraction, 0.0);
}
