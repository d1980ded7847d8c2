//! The sampling method's landscape: V and L V on a display grid, flagged as the method
//! judges a sample, usable by every output (CSV, text, pictures) and marked as display
//! only.

use envs::{Env, EnvSpec};
use nn::{DiagGaussian, Mlp, Policy, RunningNorm};
use polyc_certifier::plot::{self, Caption, PlotOptions};
use polyc_certifier::sampling::display_grid;
use polyc_certifier::{certify, Candidate, CertifyConfig, LandscapeKind, Method};
use rand::RngCore;
use std::sync::Arc;

/// x' = x − Δt·x on [−1, 1]², ignoring the action.
struct Contracting(EnvSpec);

impl Contracting {
    fn env() -> Arc<dyn Env> {
        Arc::new(Self(EnvSpec {
            id: "contracting",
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
        }))
    }
}

impl Env for Contracting {
    fn spec(&self) -> &EnvSpec {
        &self.0
    }
    fn reset(&self, _rng: &mut dyn RngCore, state: &mut [f64]) {
        state.fill(0.5);
    }
    fn observe(&self, state: &[f64], obs: &mut [f32]) {
        obs[0] = state[0] as f32;
        obs[1] = state[1] as f32;
    }
    fn step(&self, s: &mut [f64], _action: &[f32]) -> f64 {
        for x in s.iter_mut() {
            *x -= self.0.dt * *x;
        }
        0.0
    }
}

/// V = |x|².
struct Square;

impl Candidate for Square {
    fn name(&self) -> &str {
        "square"
    }
    fn values(&self, _env: &dyn Env, states: &[f64]) -> Vec<f64> {
        states
            .chunks_exact(2)
            .map(|s| s[0] * s[0] + s[1] * s[1])
            .collect()
    }
}

fn zero_policy() -> Policy {
    Policy {
        squashed: None,
        version: 0,
        norm: RunningNorm::new(2, 10.0, false),
        mean: Mlp::from_flat(&[2, 4, 1], &[0.0; 2 * 4 + 4 + 4 + 1]).unwrap(),
        dist: DiagGaussian::new(1, 0.0),
    }
}

fn sampling(grid: Vec<usize>) -> CertifyConfig {
    CertifyConfig {
        mode: polyc_certifier::Mode::Almost,
        method: Method::Sampling,
        samples: 20_000,
        grid,
        mc_trials: 100,
        mc_horizon: 300,
        roa_samples: 100,
        roa_horizon: 300,
        ..CertifyConfig::default()
    }
}

#[test]
fn a_sampling_certificate_comes_with_a_display_landscape_every_output_can_use() {
    let env = Contracting::env();
    let cfg = sampling(vec![41, 31]);
    let (cert, land) = certify(&env, &zero_policy(), &Square, &cfg, "t", 1).unwrap();
    assert_eq!(cert.method, "sampling");
    assert_eq!(cert.verdict, "validated", "{:?}", cert.reasons);
    assert_eq!(land.kind, LandscapeKind::Display { samples: 20_000 });
    assert_eq!(land.grid, vec![41, 31]);
    land.check().unwrap();
    assert_eq!((land.c1, land.c2), (cert.c1, cert.c2));
    let c2 = cert.c2.unwrap();
    for k in 0..land.values.len() {
        let (v, lie) = (land.values[k], land.lie[k]);
        assert_eq!(land.violating[k], lie >= -cfg.rate_a * v, "cell {k}");
        assert_eq!(land.certified[k], v < c2, "cell {k}");
    }
    assert!(land.certified.iter().any(|&c| c));

    // CSV: a header and one row per display cell.
    let mut csv = Vec::new();
    land.write_csv(&mut csv).unwrap();
    let csv = String::from_utf8(csv).unwrap();
    assert_eq!(csv.lines().next(), Some("x0,x1,V,LV,violating,certified"));
    assert_eq!(csv.lines().count(), 1 + 41 * 31);
    assert!(land.ascii(40, 20).contains('o'));

    // Pictures, which say where their cells come from.
    let opts = PlotOptions::default();
    let svg = plot::landscape_svg(&land, env.spec(), &Caption::of(&cert), &opts).unwrap();
    assert!(svg.contains("display grid 41 × 31"), "no display-grid note");
    assert!(svg.contains("from 20000 uniform samples"));
    plot::landscape_png(&land, env.spec(), &Caption::of(&cert), &opts).unwrap();
}

#[test]
fn the_display_grid_is_the_configured_grid_when_it_fits_else_an_even_one() {
    let env = Contracting::env();
    let mut spec = env.spec().clone();
    assert_eq!(display_grid(&spec, &sampling(vec![7, 9])), vec![7, 9]);
    assert_eq!(
        display_grid(&spec, &sampling(vec![5, 5, 5])),
        vec![301, 301]
    );
    spec.state_dim = 3;
    assert_eq!(display_grid(&spec, &sampling(vec![301, 301])), vec![43; 3]);
    spec.state_dim = 12;
    assert_eq!(display_grid(&spec, &sampling(vec![301, 301])), vec![3; 12]);

    // A grid that does not fit the domain does not stop the sampling method.
    let (cert, land) = certify(&env, &zero_policy(), &Square, &sampling(vec![9]), "t", 1).unwrap();
    assert!(cert.grid.is_empty());
    assert_eq!(land.grid, vec![301, 301]);
}

#[test]
fn a_sampling_certificate_that_does_not_validate_certifies_no_display_cell() {
    let env = Contracting::env();
    let cfg = CertifyConfig {
        mc_required: 1.0,
        mc_horizon: 1, // too short to reach {V ≤ c1} from most of the set
        ..sampling(vec![21, 21])
    };
    let (cert, land) = certify(&env, &zero_policy(), &Square, &cfg, "t", 1).unwrap();
    assert_eq!(cert.verdict, "not_validated");
    assert!(cert.c2.is_some());
    assert!(land.certified.iter().all(|&c| !c));
}

/// V = (x − 0.9)² + y² + 0.1: its minimum lies far from the equilibrium, where the flow
/// towards the origin climbs V.
struct OffCentre;

impl Candidate for OffCentre {
    fn name(&self) -> &str {
        "off-centre"
    }
    fn values(&self, _env: &dyn Env, states: &[f64]) -> Vec<f64> {
        states
            .chunks_exact(2)
            .map(|s| (s[0] - 0.9).powi(2) + s[1] * s[1] + 0.1)
            .collect()
    }
}

/// When the lowest samples outside the equilibrium's neighbourhood already violate, the
/// levels close onto each other with no sample between or below them: that empty set
/// must not validate (a quadrotor run once published "validated" with c1 = c2 and no
/// Monte-Carlo trial at all).
#[test]
fn levels_with_no_sample_below_them_do_not_validate() {
    let env = Contracting::env();
    let (cert, _) = certify(
        &env,
        &zero_policy(),
        &OffCentre,
        &sampling(vec![21, 21]),
        "t",
        1,
    )
    .unwrap();
    assert_eq!(cert.verdict, "not_validated", "{:?}", cert.reasons);
    assert_eq!(cert.cells_certified, 0);
    assert!(
        cert.reasons.iter().any(|r| r.contains("no sample lies")),
        "{:?}",
        cert.reasons
    );
}

/// A cancelled certification (the certifier service's way to drop an intermediate
/// checkpoint's pass when the final one arrives) returns an error, never a
/// certificate, for the sampling method and the grid method alike.
#[test]
fn a_cancelled_heuristic_certification_returns_no_certificate() {
    let env = Contracting::env();
    for method in [Method::Sampling, Method::Grid] {
        let cancel = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let cfg = CertifyConfig {
            method,
            cancel: Some(cancel.clone()),
            ..sampling(vec![41, 31])
        };
        let (cert, _) = certify(&env, &zero_policy(), &Square, &cfg, "t", 1).unwrap();
        assert_eq!(cert.verdict, "validated", "{method:?}: {:?}", cert.reasons);
        cancel.store(true, std::sync::atomic::Ordering::Relaxed);
        let Err(err) = certify(&env, &zero_policy(), &Square, &cfg, "t", 1) else {
            panic!("{method:?}: a cancelled certification gave a certificate");
        };
        assert!(
            format!("{err:#}").contains("cancelled"),
            "{method:?}: {err:#}"
        );
    }
}
