//! The sampling certificate, for domains where a grid is infeasible (a 12-D grid of even
//! 10 cells per axis is 10¹² cells). It gives up connectivity (every component of
//! {V ≤ c2} must satisfy the conditions, not only the equilibrium's) and trades the
//! ε-volume test for a statistical statement: with zero violating samples among N
//! uniform samples of the domain, the violating part of the band has measure at most
//! ln(1/β)/N of the domain, with confidence 1 − β.
//!
//! The sampling method has no cells, so the landscape it returns for pictures and CSV is
//! V and L V evaluated on a separate display grid ([`display_grid`]), marked
//! [`LandscapeKind::Display`]: nothing in the certificate comes from it.

use crate::candidates::Candidate;
use crate::cells::evaluate_cells;
use crate::certificate::{Findings, Subject};
use crate::closed_loop::{closed_loop_step, empirical_roa};
use crate::config::CertifyConfig;
use crate::domain::{has_faces, in_target};
use crate::landscape::{Landscape, LandscapeKind};
use anyhow::Result;
use envs::{Env, EnvSpec};
use nn::Policy;
use proto::status::{Certificate, SamplingReport};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::sync::Arc;
use std::time::Instant;

/// The grid the sampling method evaluates V and L V on for display: `cfg.grid` when it
/// has one count per state axis, else [`crate::config::default_display_grid`].
pub fn display_grid(sp: &EnvSpec, cfg: &CertifyConfig) -> Vec<usize> {
    if cfg.grid.len() == sp.state_dim {
        return cfg.grid.clone();
    }
    crate::config::default_display_grid(sp.state_dim)
}

/// Certifies with `cfg.samples` uniform samples of the domain instead of a grid; the
/// landscape is for display only (see the module documentation).
pub fn certify_sampled(
    env: &Arc<dyn Env>,
    policy: &Policy,
    candidate: &dyn Candidate,
    cfg: &CertifyConfig,
    run: &str,
    version: u64,
) -> Result<(Certificate, Landscape)> {
    let started = Instant::now();
    let sp = env.spec().clone();
    let d = sp.state_dim;
    let cfg = &cfg.for_env(&sp);
    cfg.validate(&sp)?;
    let n = cfg.samples;
    let mut rng = StdRng::seed_from_u64(cfg.seed ^ 0x5a4d);
    let mut xs = Vec::with_capacity(n * d);
    for _ in 0..n {
        for r in &sp.domain {
            xs.push(rng.gen_range(r.0..r.1));
        }
    }
    let values = candidate.values(env.as_ref(), &xs);
    let mut next = xs.clone();
    closed_loop_step(env.as_ref(), policy, &mut next);
    let next_values = candidate.values(env.as_ref(), &next);
    cfg.check_cancelled("evaluating the samples")?;
    let violating: Vec<bool> = (0..n)
        .map(|i| {
            let lie = (next_values[i] - values[i]) / sp.dt;
            // NaN counts as a violation.
            lie.is_nan() || values[i].is_nan() || lie >= -cfg.rate_a * values[i]
        })
        .collect();

    // {V ≤ c2} must keep off the boundary of every non-periodic axis: no sample in the
    // outer layer (one `boundary_layer_fraction` of the width) may lie below c2. And
    // {V ≤ c1} must lie in the equilibrium's neighbourhood: no sample outside it below c1.
    let layer = cfg.boundary_layer_fraction;
    let mut boundary_level = f64::INFINITY;
    let mut target_level = f64::INFINITY;
    let mut x = vec![0.0; d];
    for i in 0..n {
        let s = &xs[i * d..(i + 1) * d];
        let near_edge = (0..d).any(|k| {
            let (lo, hi) = sp.domain[k];
            has_faces(&sp, cfg, k)
                && (s[k] - lo < layer * (hi - lo) || hi - s[k] < layer * (hi - lo))
        });
        if near_edge {
            boundary_level = boundary_level.min(values[i]);
        }
        x.copy_from_slice(s);
        if !in_target(&sp, cfg, &mut x) {
            target_level = target_level.min(values[i]);
        }
    }
    // c1 just below the target level (as large as the target allows, so violations
    // near the equilibrium fall below it); c2 below the boundary level and below the
    // first violating or non-positive sample above c1.
    let mut reasons = Vec::new();
    let c1 = target_level * (1.0 - 1e-9);
    let mut c2 = boundary_level;
    for i in 0..n {
        if values[i] >= c1 && (violating[i] || values[i] <= 0.0) {
            c2 = c2.min(values[i]);
        }
    }
    let ok_levels = c1.is_finite() && c2.is_finite() && c1 > 0.0 && c1 < c2;
    if !ok_levels {
        reasons.push(format!(
            "no c1 < c2: the target neighbourhood is left at V = {target_level:.4}, the boundary layer is reached at V = {boundary_level:.4}, and the first violation above c1 is at V = {c2:.4}"
        ));
    }
    // Levels are strict inequalities on the samples: B = {c1 ≤ V < c2}.
    let in_set = |v: f64| ok_levels && v < c2;
    let certified = values.iter().filter(|&&v| in_set(v)).count();
    let in_band = values.iter().filter(|&&v| in_set(v) && v >= c1).count();
    let bound = (1.0 / cfg.sampling_beta).ln() / n as f64;
    if ok_levels && certified == 0 {
        // Levels with nothing between them and below: an empty set validates nothing.
        reasons.push(format!(
            "no sample lies in {{V < c2}} (c1 = {c1:.4}, c2 = {c2:.4}): as far as the samples show the set is empty"
        ));
    }

    // Monte-Carlo from samples in {V < c2}.
    let (mut mc_success, mut mc_trials) = (0.0, 0u64);
    if ok_levels && certified > 0 && cfg.mc_trials > 0 {
        let pool: Vec<usize> = (0..n).filter(|&i| in_set(values[i])).collect();
        let trials = cfg.mc_trials;
        let mut states = Vec::with_capacity(trials * d);
        for _ in 0..trials {
            let i = pool[rng.gen_range(0..pool.len())];
            states.extend_from_slice(&xs[i * d..(i + 1) * d]);
        }
        let mut ok = vec![true; trials];
        let mut reached = vec![false; trials];
        for _ in 0..=cfg.mc_horizon {
            let v = candidate.values(env.as_ref(), &states);
            for t in 0..trials {
                ok[t] &= v[t] <= c2;
                reached[t] |= v[t] <= c1;
            }
            closed_loop_step(env.as_ref(), policy, &mut states);
        }
        let good = ok.iter().zip(&reached).filter(|(&a, &b)| a && b).count();
        mc_success = good as f64 / trials as f64;
        mc_trials = trials as u64;
        if mc_success < cfg.mc_required {
            reasons.push(format!(
                "Monte-Carlo success {mc_success:.4} is below the required {:.4}",
                cfg.mc_required
            ));
        }
    }
    cfg.check_cancelled("the Monte-Carlo trajectories")?;
    let roa = empirical_roa(env.as_ref(), policy, cfg, &mut rng);
    cfg.check_cancelled("the empirical region of attraction")?;
    let domain_volume: f64 = sp.domain.iter().map(|r| r.1 - r.0).product();
    let findings = Findings {
        method: "sampling",
        grid: Vec::new(),
        epsilon: bound * domain_volume,
        levels: ok_levels.then_some((c1, c2)),
        cells_total: n as u64,
        cells_violating: violating.iter().filter(|&&v| v).count() as u64,
        cells_in_set: certified as u64,
        violations_in_band: 0,
        largest_violation_component_volume: 0.0,
        empirical_roa_fraction: roa,
        mc_trials,
        mc_success_fraction: mc_success,
        reasons,
        assumptions: vec![
            format!(
                "with zero violating samples among {n} uniform samples of D, the violating part of B has measure ≤ ln(1/β)/N = {bound:.3e} of D with confidence 1 − β = {}; c1 and c2 are chosen from the same samples, which the bound does not account for",
                1.0 - cfg.sampling_beta
            ),
            "every component of {V < c2} is held to the conditions (no connectivity is computed)".into(),
            format!(
                "keeping off the domain boundary is checked on samples in the outer {:.1} % of each non-periodic axis",
                100.0 * layer
            ),
            format!("the discretised Lie derivative (V(x') − V(x))/Δt with Δt = {} stands for the continuous one", sp.dt),
        ],
        lipschitz: None,
        sampling: Some(SamplingReport {
            samples: n as u64,
            beta: cfg.sampling_beta,
            violating_fraction_bound: bound,
            samples_in_band: in_band as u64,
        }),
    };
    let validated = findings.validated();
    let cert = Subject {
        spec: &sp,
        cfg,
        candidate: candidate.name(),
        run,
        version,
        started,
    }
    .certificate(findings);
    let landscape = display_landscape(env.as_ref(), policy, candidate, cfg, &cert, validated);
    cfg.check_cancelled("the display landscape")?;
    Ok((cert, landscape))
}

/// V and L V on the [`display_grid`], flagged as the sampling method judges a sample:
/// violating where L V ≥ −a·V (or either is NaN), certified where V < c2 in a validated
/// certificate (every component of {V < c2}, as the certificate claims).
fn display_landscape(
    env: &dyn Env,
    policy: &Policy,
    candidate: &dyn Candidate,
    cfg: &CertifyConfig,
    cert: &Certificate,
    validated: bool,
) -> Landscape {
    let sp = env.spec();
    let grid = display_grid(sp, cfg);
    let (values, lie) = evaluate_cells(env, policy, candidate, &grid);
    let violating = values
        .iter()
        .zip(&lie)
        .map(|(&v, &l)| l.is_nan() || v.is_nan() || l >= -cfg.rate_a * v)
        .collect();
    let c2 = cert.c2.filter(|_| validated);
    let certified = values
        .iter()
        .map(|&v| c2.is_some_and(|c2| v < c2))
        .collect();
    Landscape {
        grid,
        domain: sp.domain.clone(),
        values,
        lie,
        violating,
        certified,
        c1: cert.c1,
        c2: cert.c2,
        kind: LandscapeKind::Display {
            samples: cfg.samples as u64,
        },
    }
}
