//! How to certify: the mode (which conditions), the method (how the domain is covered)
//! and every number the certificate depends on, checked up front by
//! [`CertifyConfig::validate`].

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// Which conditions a certificate checks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// The paper's Almost Lyapunov conditions: violation components in B of volume ≤ ε
    /// are tolerated; conditions are checked at cell centres.
    #[default]
    Almost,
    /// No violation anywhere in B, with a Lipschitz margin so that the check at a cell
    /// centre covers the whole cell.
    Strict,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Almost => "almost",
            Mode::Strict => "strict",
        }
    }
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "almost" => Ok(Mode::Almost),
            "strict" => Ok(Mode::Strict),
            other => Err(format!("unknown mode {other:?}; known: almost, strict")),
        }
    }
}

/// How to certify.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CertifyConfig {
    /// `almost` (the paper's conditions) or `strict`.
    pub mode: Mode,
    /// Strict mode: the slope of the decrease function F = L V + a·V (and of V) inside
    /// a cell is assumed to be at most this factor times the largest slope measured
    /// between the cell's centre and its neighbours' centres.
    pub lipschitz_safety: f64,
    /// Let the certified set touch the faces of D that the dynamics cannot cross
    /// (`EnvSpec::invariant`); when false every non-periodic face is a boundary to keep
    /// off, as for a domain the system could leave.
    pub use_invariant_faces: bool,
    /// Cells per state axis. The sampling method certifies from samples and uses this
    /// grid, when it has one count per state axis, only to draw and export V and L V.
    pub grid: Vec<usize>,
    /// Exponential rate a > 0: a cell violates when L V ≥ −a·V.
    pub rate_a: f64,
    /// Largest tolerated violation-component volume, as a fraction of the domain volume.
    pub epsilon_fraction: f64,
    /// Monte-Carlo trajectories from random states in {V < c2}.
    pub mc_trials: usize,
    /// Steps each Monte-Carlo trajectory is simulated.
    pub mc_horizon: usize,
    /// Uniform random starts over the domain for the empirical region of attraction.
    pub roa_samples: usize,
    /// Steps simulated from each of those starts.
    pub roa_horizon: usize,
    /// The equilibrium's neighbourhood N: every coordinate within this fraction of its
    /// domain width of the equilibrium. A trajectory has converged when it stays in N;
    /// the certificate's target set {V ≤ c1} must lie in N.
    pub roa_tolerance_fraction: f64,
    /// Minimum Monte-Carlo success fraction for a `validated` verdict.
    pub mc_required: f64,
    /// `grid` or `sampling` (for domains a grid cannot cover).
    pub method: Method,
    /// Sampling method: uniform samples of the domain.
    pub samples: usize,
    /// Sampling method: 1 − confidence of the violating-measure bound.
    pub sampling_beta: f64,
    /// Sampling method: the outer layer of each non-periodic axis (fraction of its
    /// width) that {V < c2} must keep off.
    pub boundary_layer_fraction: f64,
    pub seed: u64,
}

/// How the domain is covered.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// An ε-net of cells with connected components.
    #[default]
    Grid,
    /// Uniform samples with a statistical bound.
    Sampling,
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "grid" => Ok(Method::Grid),
            "sampling" => Ok(Method::Sampling),
            other => Err(format!("unknown method {other:?}; known: grid, sampling")),
        }
    }
}

impl CertifyConfig {
    /// Rejects settings that cannot certify `spec`'s domain, naming the value.
    pub fn validate(&self, spec: &envs::EnvSpec) -> Result<()> {
        let d = spec.state_dim;
        if self.method == Method::Grid && self.grid.len() != d || self.grid.iter().any(|&n| n < 3) {
            let given: Vec<String> = self.grid.iter().map(|n| n.to_string()).collect();
            bail!(
                "grid {} must give at least 3 cells for each of the {d} state axes of {} (e.g. {})",
                if given.is_empty() {
                    "(none)".into()
                } else {
                    given.join("x")
                },
                spec.id,
                vec!["301"; d].join("x")
            );
        }
        if !(self.rate_a.is_finite() && self.rate_a > 0.0) {
            bail!("rate a = {} must be positive", self.rate_a);
        }
        if !(self.epsilon_fraction.is_finite()
            && self.epsilon_fraction > 0.0
            && self.epsilon_fraction < 1.0)
        {
            bail!(
                "epsilon fraction {} must be in (0, 1)",
                self.epsilon_fraction
            );
        }
        if !(self.lipschitz_safety.is_finite() && self.lipschitz_safety >= 1.0) {
            bail!(
                "Lipschitz safety factor {} must be at least 1",
                self.lipschitz_safety
            );
        }
        if !(0.0..=1.0).contains(&self.mc_required) {
            bail!(
                "required Monte-Carlo success {} must be in [0, 1]",
                self.mc_required
            );
        }
        if self.method == Method::Sampling {
            if self.samples == 0 {
                bail!("sampling needs at least one sample");
            }
            if self.mode == Mode::Strict {
                bail!(
                    "strict mode needs the grid method (its margin comes from neighbouring cells): use --cert-method grid, or --cert-mode almost with sampling"
                );
            }
            if !(self.sampling_beta > 0.0 && self.sampling_beta < 1.0) {
                bail!("sampling β = {} must be in (0, 1)", self.sampling_beta);
            }
        }
        Ok(())
    }
}

impl Default for CertifyConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Almost,
            lipschitz_safety: 2.0,
            use_invariant_faces: true,
            grid: vec![301, 301],
            rate_a: 0.1,
            epsilon_fraction: 1e-3,
            mc_trials: 1000,
            mc_horizon: 400,
            roa_samples: 2000,
            roa_horizon: 400,
            roa_tolerance_fraction: 0.05,
            mc_required: 0.99,
            method: Method::Grid,
            samples: 200_000,
            sampling_beta: 1e-3,
            boundary_layer_fraction: 0.01,
            seed: 0,
        }
    }
}
