//! Assembling a certificate: what every certificate states whatever the method (who,
//! what, when, the domain, the verdict rule) around the numbers a method found.

use crate::config::CertifyConfig;
use crate::domain::domain_intervals;
use envs::EnvSpec;
use proto::status::{Certificate, LipschitzReport, SamplingReport, CERTIFICATE_SCHEMA_VERSION};
use std::time::Instant;

/// What a certificate is about: the run, checkpoint, environment, candidate and
/// settings, and when the work on it started.
pub struct Subject<'a> {
    pub spec: &'a EnvSpec,
    pub cfg: &'a CertifyConfig,
    pub candidate: &'a str,
    pub run: &'a str,
    pub version: u64,
    pub started: Instant,
}

/// A method's results, which [`Subject::certificate`] turns into a certificate.
pub struct Findings {
    /// `grid` or `sampling`.
    pub method: &'static str,
    /// Cells per axis the method checked (empty without a grid).
    pub grid: Vec<u64>,
    /// The tolerated violation-component volume (state units).
    pub epsilon: f64,
    /// (c1, c2) the method settled on or, if it does not validate, examined last.
    pub levels: Option<(f64, f64)>,
    /// Cells (or samples) evaluated, violating, and in the set {V ≤ c2}, the last counted
    /// whether or not the certificate validates.
    pub cells_total: u64,
    pub cells_violating: u64,
    pub cells_in_set: u64,
    pub violations_in_band: u64,
    pub largest_violation_component_volume: f64,
    pub empirical_roa_fraction: f64,
    pub mc_trials: u64,
    pub mc_success_fraction: f64,
    /// Why it does not validate; empty when it does.
    pub reasons: Vec<String>,
    pub assumptions: Vec<String>,
    pub lipschitz: Option<LipschitzReport>,
    pub sampling: Option<SamplingReport>,
}

impl Findings {
    /// A certificate validates when it has levels and nothing speaks against them.
    pub fn validated(&self) -> bool {
        self.levels.is_some() && self.reasons.is_empty()
    }
}

impl Subject<'_> {
    /// The certificate stating `f`. Nothing is certified by a certificate that does not
    /// validate: c1 and c2 then name the levels that were examined, but the certified
    /// cell count and volume are zero.
    pub fn certificate(&self, f: Findings) -> Certificate {
        let validated = f.validated();
        let cells_certified = if validated { f.cells_in_set } else { 0 };
        let claim = heuristic_claim(self.cfg, &f);
        Certificate {
            schema_version: CERTIFICATE_SCHEMA_VERSION,
            run: self.run.to_string(),
            env: self.spec.id.to_string(),
            checkpoint_version: self.version,
            // Set by whoever holds the bytes (the service, `polyc certify`).
            checkpoint_sha256: None,
            checkpoint_incarnation: None,
            created: rfc3339_now(),
            mode: self.cfg.mode.name().into(),
            method: f.method.into(),
            candidate: self.candidate.to_string(),
            domain: domain_intervals(self.spec, self.cfg),
            grid: f.grid,
            rate_a: self.cfg.rate_a,
            epsilon: f.epsilon,
            c1: f.levels.map(|l| l.0),
            c2: f.levels.map(|l| l.1),
            cells_total: f.cells_total,
            cells_violating: f.cells_violating,
            cells_certified,
            violations_in_band: f.violations_in_band,
            largest_violation_component_volume: f.largest_violation_component_volume,
            certified_volume_fraction: cells_certified as f64 / f.cells_total as f64,
            empirical_roa_fraction: f.empirical_roa_fraction,
            mc_trials: f.mc_trials,
            mc_success_fraction: f.mc_success_fraction,
            verdict: if validated {
                "validated"
            } else {
                "not_validated"
            }
            .into(),
            reasons: f.reasons,
            assumptions: f.assumptions,
            lipschitz: f.lipschitz,
            sampling: f.sampling,
            soundness: "heuristic".into(),
            claim,
            fixed_points: Vec::new(),
            counterexamples: Vec::new(),
            sound: None,
            mc_success_lower_bound: None,
            mc_confidence: None,
            // Set by `certify_checkpoint_with`, which knows the environment's own
            // coordinates of the equilibrium.
            equilibrium_hold: None,
            elapsed_s: self.started.elapsed().as_secs_f64(),
        }
    }
}

/// What a heuristic certificate checked, in words (sound mode replaces it with its claim).
fn heuristic_claim(cfg: &CertifyConfig, f: &Findings) -> String {
    use crate::config::{Method, Mode};
    let what = match cfg.method {
        Method::Grid => format!(
            "V and the discretised Lie derivative (V(x') − V(x))/Δt were evaluated at the {} cell centres of a {:?} grid only; nothing is known between the centres",
            f.cells_total, cfg.grid
        ),
        Method::Sampling => format!(
            "V and the discretised Lie derivative were evaluated at {} uniform random samples only; the violating measure in the band is bounded statistically (confidence 1 − β), not excluded",
            f.cells_total
        ),
    };
    let rule = match cfg.mode {
        Mode::Strict => format!(
            "no centre in the band {{c1 ≤ V ≤ c2}} violates L V < −a·V with a margin that assumes F = L V + a·V and V change inside a cell no faster than {} times their largest slope to a neighbouring centre (an assumption, not a bound)",
            cfg.lipschitz_safety
        ),
        _ => format!(
            "violation components of volume up to ε = {:.3e} inside the band {{c1 ≤ V ≤ c2}} were tolerated (the Almost Lyapunov theorem this imitates, Liu, Liberzon and Zharnitsky 2020, is for continuous time, needs a band without equilibria and concludes only for {{V < c2 − r(ε)}} with constants not computed here)",
            f.epsilon
        ),
    };
    format!(
        "{HEURISTIC_LABEL}{what}; {rule}; fixed points of the closed loop are not excluded from the set; the Monte-Carlo figure is a sample of trajectories."
    )
}

/// How every heuristic claim begins, so that whatever else a claim says, a reader (or a
/// dashboard) sees first that it is no proof.
pub const HEURISTIC_LABEL: &str = "Heuristic, not a proof: ";

pub use proto::status::rfc3339_now;
