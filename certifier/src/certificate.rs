//! Assembling a certificate: the one place a [`Certificate`] is built, whatever the
//! method that produced its numbers.

use crate::grid::{domain_intervals, rfc3339_now, CertifyConfig};
use proto::status::{Certificate, CERTIFICATE_SCHEMA_VERSION};
use std::time::Instant;

/// Everything a method decides; [`CertificateParts::build`] adds the run's context.
pub struct CertificateParts<'a> {
    pub run: &'a str,
    pub version: u64,
    pub sp: &'a envs::EnvSpec,
    pub cfg: &'a CertifyConfig,
    pub mode: &'a str,
    pub method: &'a str,
    pub candidate: &'a str,
    pub grid: Vec<u64>,
    pub epsilon: f64,
    pub c1: Option<f64>,
    pub c2: Option<f64>,
    pub cells_total: u64,
    pub cells_violating: u64,
    pub cells_certified: u64,
    pub violations_in_band: u64,
    pub largest_violation_component_volume: f64,
    pub certified_volume_fraction: f64,
    pub empirical_roa_fraction: f64,
    pub mc_trials: u64,
    pub mc_success_fraction: f64,
    pub validated: bool,
    pub reasons: Vec<String>,
    pub assumptions: Vec<String>,
    /// `sound` or `heuristic`.
    pub soundness: &'a str,
    pub claim: String,
    pub started: Instant,
}

impl CertificateParts<'_> {
    pub fn build(self) -> Certificate {
        Certificate {
            schema_version: CERTIFICATE_SCHEMA_VERSION,
            run: self.run.to_string(),
            env: self.sp.id.to_string(),
            checkpoint_version: self.version,
            created: rfc3339_now(),
            mode: self.mode.into(),
            method: self.method.into(),
            candidate: self.candidate.into(),
            domain: domain_intervals(self.sp, self.cfg),
            grid: self.grid,
            rate_a: self.cfg.rate_a,
            epsilon: self.epsilon,
            c1: self.c1,
            c2: self.c2,
            cells_total: self.cells_total,
            cells_violating: self.cells_violating,
            cells_certified: self.cells_certified,
            violations_in_band: self.violations_in_band,
            largest_violation_component_volume: self.largest_violation_component_volume,
            certified_volume_fraction: self.certified_volume_fraction,
            empirical_roa_fraction: self.empirical_roa_fraction,
            mc_trials: self.mc_trials,
            mc_success_fraction: self.mc_success_fraction,
            verdict: if self.validated {
                "validated"
            } else {
                "not_validated"
            }
            .into(),
            reasons: self.reasons,
            assumptions: self.assumptions,
            lipschitz: None,
            sampling: None,
            soundness: self.soundness.into(),
            claim: self.claim,
            fixed_points: Vec::new(),
            counterexamples: Vec::new(),
            sound: None,
            mc_success_lower_bound: None,
            mc_confidence: None,
            elapsed_s: self.started.elapsed().as_secs_f64(),
        }
    }
}
