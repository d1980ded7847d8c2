//! How to certify: the mode (which conditions), the method (how the domain is covered)
//! and every number the certificate depends on, checked up front by
//! [`CertifyConfig::validate`].

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Which conditions a certificate checks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// A proof over the whole continuum: interval branch-and-bound (see [`crate::sound`]).
    #[default]
    Sound,
    /// Heuristic: the paper's Almost Lyapunov conditions: violation components in B of
    /// volume ≤ ε are tolerated; conditions are checked at cell centres.
    Almost,
    /// Heuristic: no violating cell centre in B, with an assumed local-slope margin per
    /// cell.
    Strict,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Sound => "sound",
            Mode::Almost => "almost",
            Mode::Strict => "strict",
        }
    }
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "sound" => Ok(Mode::Sound),
            "almost" => Ok(Mode::Almost),
            "strict" => Ok(Mode::Strict),
            other => Err(format!(
                "unknown certification mode {other:?}; known: sound, almost, strict"
            )),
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
    /// Cells per state axis; empty: [`default_grid`] of the environment certified. The
    /// sampling method certifies from samples and uses this grid, when it has one count
    /// per state axis, only to draw and export V and L V.
    pub grid: Vec<usize>,
    /// Certify on this environment instead of the checkpoint's own (or the one its
    /// environment names, `Env::certified_on`): see [`CertifyConfig::certification_env`].
    pub env: Option<String>,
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
    /// Sound mode: boxes per axis of the initial paving (a power of two).
    pub sound_initial: usize,
    /// Sound mode: how many times a box may be halved along one axis beyond the
    /// initial paving (the minimum width is the domain width / (initial · 2^depth)).
    pub sound_max_depth: u32,
    /// Sound mode: budget of box evaluations for the level search (and again for the
    /// fixed-point search); past it undecided boxes count as unprovable.
    pub sound_max_boxes: u64,
    /// Sound mode: wall-time budget of the level search, seconds.
    pub sound_time_limit_s: f64,
    /// Set by whoever runs the certification to stop it early (the certifier service,
    /// when the run's final checkpoint arrives during an intermediate checkpoint's
    /// passes). Every mode checks it between its stages and a sound proof also inside
    /// its searches; a cancelled certification returns an error, never a certificate.
    /// Not configuration: never read from or written to a file.
    #[serde(skip)]
    pub cancel: Option<Arc<AtomicBool>>,
    /// Sound mode: at most this many counterexample states in the certificate.
    pub sound_max_counterexamples: usize,
    /// Sound mode: cells of the uniform grid on which the proven set is extended
    /// backward through the closed loop (rounded down to a power of two per axis);
    /// 0 certifies the critic's sublevel set alone.
    #[serde(default)]
    pub sound_extension_cells: u64,
    /// Confidence of the Monte-Carlo success fraction's Clopper–Pearson lower bound.
    pub mc_confidence: f64,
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

/// Cells a default grid has at most: Pendulum's 301 × 301, spread evenly over the axes.
pub const DEFAULT_GRID_CELLS: usize = 301 * 301;

/// The grid of a `d`-dimensional domain when none is given: the same odd count on every
/// axis (so a cell is centred on a centred equilibrium), at most [`DEFAULT_GRID_CELLS`]
/// cells in all and at least 3 per axis: 301 × 301 for Pendulum, 43³ for the car slices.
pub fn default_grid(d: usize) -> Vec<usize> {
    let mut k = (DEFAULT_GRID_CELLS as f64).powf(1.0 / d as f64).floor() as usize;
    while k > 3
        && (k.is_multiple_of(2)
            || k.checked_pow(d as u32)
                .is_none_or(|t| t > DEFAULT_GRID_CELLS))
    {
        k -= 1;
    }
    vec![k.max(3); d]
}

/// Cells the sampling method's default display grid has at most: the quadrotor's 3¹².
pub const MAX_DISPLAY_GRID_CELLS: usize = 531_441;

/// The sampling method's display grid of a `d`-dimensional domain when none is given:
/// [`default_grid`], but with 1 cell (the slice through the domain's centre) on the axes
/// past those whose 3 cells already make [`MAX_DISPLAY_GRID_CELLS`]. Three cells on each of
/// 18 axes (the MuJoCo hopper's state) are 3.9e8 environment steps, on 27 (the walker's)
/// 7.6e12, more than a display is worth or memory holds; up to 12 axes nothing changes.
pub fn default_display_grid(d: usize) -> Vec<usize> {
    let mut cells = 1usize;
    default_grid(d)
        .into_iter()
        .map(|n| match cells.checked_mul(n) {
            Some(t) if t <= MAX_DISPLAY_GRID_CELLS => {
                cells = t;
                n
            }
            _ => 1,
        })
        .collect()
}

/// The mode and method a certificate of `env` gets when none is asked for: a sound
/// proof on a grid when the environment has interval extensions (Pendulum, the car's
/// slices), else the paper's heuristic Almost Lyapunov check on uniform samples (the
/// quadrotor's twelve dimensions), which says `soundness: "heuristic"`.
pub fn default_mode_method(env: &dyn envs::Env) -> (Mode, Method) {
    if envs::has_interval_extension(env) {
        (Mode::Sound, Method::Grid)
    } else {
        (Mode::Almost, Method::Sampling)
    }
}

impl CertifyConfig {
    /// Whether the proof this configures was cancelled (see [`CertifyConfig::cancel`]).
    pub fn cancelled(&self) -> bool {
        self.cancel
            .as_ref()
            .is_some_and(|c| c.load(Ordering::Relaxed))
    }

    /// An error if the certification was cancelled, naming the stage it stopped after:
    /// what it has computed so far is dropped, so no certificate comes of it.
    pub fn check_cancelled(&self, after: &str) -> Result<()> {
        if self.cancelled() {
            bail!("the certification was cancelled after {after}; it gives no certificate");
        }
        Ok(())
    }

    /// These settings with the grid filled in for `spec` when none was given.
    pub fn for_env(&self, spec: &envs::EnvSpec) -> CertifyConfig {
        let mut c = self.clone();
        if c.grid.is_empty() {
            c.grid = match c.method {
                Method::Grid => default_grid(spec.state_dim),
                Method::Sampling => default_display_grid(spec.state_dim),
            };
        }
        c
    }

    /// The environment a checkpoint trained on `trained` is certified on: `env` when
    /// given, else the one `trained` names (`Env::certified_on`), else `trained` itself.
    /// Refused when its observations or actions differ from `trained`'s, since the
    /// checkpoint's networks must run on it unchanged.
    pub fn certification_env(&self, trained: &str) -> Result<std::sync::Arc<dyn envs::Env>> {
        let own = envs::make(trained)?;
        let id = match (&self.env, own.certified_on()) {
            (Some(id), _) => id.as_str(),
            (None, Some(id)) => id,
            (None, None) => return Ok(own),
        };
        let env = envs::make(id)?;
        envs::check_compatible(own.as_ref(), env.as_ref())
            .with_context(|| format!("certifying a checkpoint of {trained} on {id}"))?;
        Ok(env)
    }

    /// [`CertifyConfig::certification_env`] of `trained`, with these settings validated
    /// against it: what a role checks at start.
    pub fn check_for(&self, trained: &str) -> Result<std::sync::Arc<dyn envs::Env>> {
        let env = self.certification_env(trained)?;
        self.validate(env.spec())
            .with_context(|| format!("certifying on {}", env.spec().id))?;
        Ok(env)
    }

    /// Rejects settings that cannot certify `spec`'s domain, naming the value.
    pub fn validate(&self, spec: &envs::EnvSpec) -> Result<()> {
        let d = spec.state_dim;
        let resolved = self.for_env(spec);
        let grid = &resolved.grid;
        // The sampling method's grid is for display only: 1 cell on an axis draws the
        // slice through the domain's centre there (the quadrotor's 12-D landscape).
        let least = if self.method == Method::Grid { 3 } else { 1 };
        if self.method == Method::Grid && grid.len() != d || grid.iter().any(|&n| n < least) {
            let given: Vec<String> = grid.iter().map(|n| n.to_string()).collect();
            bail!(
                "grid {} must give at least {least} cells for each of the {d} state axes of {} (e.g. {})",
                if given.is_empty() {
                    "(none)".into()
                } else {
                    given.join("x")
                },
                spec.id,
                default_grid(d)
                    .iter()
                    .map(|n| n.to_string())
                    .collect::<Vec<_>>()
                    .join("x")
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
        if !(self.sound_initial.is_power_of_two() && (2..=1024).contains(&self.sound_initial)) {
            bail!(
                "sound initial paving {} must be a power of two between 2 and 1024 boxes per axis",
                self.sound_initial
            );
        }
        if self.sound_initial.trailing_zeros() + self.sound_max_depth > 16 {
            bail!(
                "sound depth {} with an initial paving of {} gives more than 2^16 boxes per axis",
                self.sound_max_depth,
                self.sound_initial
            );
        }
        if !(self.mc_confidence > 0.0 && self.mc_confidence < 1.0) {
            bail!(
                "Monte-Carlo confidence {} must be in (0, 1)",
                self.mc_confidence
            );
        }
        if self.mode == Mode::Sound && self.method == Method::Sampling {
            bail!("sound mode paves the domain with boxes: use --cert-method grid (the default) with --cert-mode sound, or a heuristic mode with sampling");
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
            mode: Mode::Sound,
            lipschitz_safety: 2.0,
            use_invariant_faces: true,
            grid: Vec::new(),
            env: None,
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
            sound_initial: 32,
            sound_max_depth: 9,
            sound_max_boxes: 3_000_000,
            sound_time_limit_s: 600.0,
            cancel: None,
            sound_max_counterexamples: 256,
            sound_extension_cells: 1 << 20,
            mc_confidence: 0.95,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_grids_are_odd_and_at_most_pendulums_cell_count() {
        assert_eq!(default_grid(2), vec![301, 301]);
        assert_eq!(default_grid(3), vec![43; 3]);
        assert_eq!(default_grid(12), vec![3; 12]);
    }

    /// The sampling method's display grid stays within the quadrotor's 3¹² cells: past
    /// 12 axes (the MuJoCo hopper's 18, the walker's 27) the rest are centre slices.
    #[test]
    fn default_display_grids_stop_at_the_quadrotors_cell_count() {
        for d in [2, 3, 12] {
            assert_eq!(default_display_grid(d), default_grid(d), "{d}");
        }
        for d in [13, 18, 27, 64] {
            let g = default_display_grid(d);
            assert_eq!(g.len(), d);
            assert_eq!(g[..12], [3; 12], "{d}");
            assert!(g[12..].iter().all(|&n| n == 1), "{d}: {g:?}");
            assert_eq!(g.iter().product::<usize>(), MAX_DISPLAY_GRID_CELLS);
        }
        let mut spec = envs::make("quadrotor").unwrap().spec().clone();
        let sampling = CertifyConfig {
            mode: Mode::Almost,
            method: Method::Sampling,
            ..Default::default()
        };
        assert_eq!(sampling.for_env(&spec).grid, vec![3; 12]);
        spec.state_dim = 18; // all for_env reads
        let g = sampling.for_env(&spec).grid;
        assert_eq!(
            (g.len(), g.iter().product::<usize>()),
            (18, MAX_DISPLAY_GRID_CELLS)
        );
        // The grid method keeps its own default (and its own check of ≥ 3 cells per axis).
        assert_eq!(CertifyConfig::default().for_env(&spec).grid, vec![3; 18]);
        let spec = envs::make("car-slice-v8").unwrap().spec().clone();
        assert_eq!(CertifyConfig::default().for_env(&spec).grid, vec![43; 3]);
        let given = CertifyConfig {
            grid: vec![11, 13, 15],
            ..Default::default()
        };
        assert_eq!(given.for_env(&spec).grid, vec![11, 13, 15]);
    }

    /// One cell on an axis is a slice through the domain's centre: allowed for the
    /// sampling method's display grid (the quadrotor's 2-D landscape), never for the
    /// grid method, whose conditions need every axis resolved.
    #[test]
    fn a_one_cell_axis_is_a_display_slice_for_sampling_only() {
        let spec = envs::make("quadrotor").unwrap().spec().clone();
        let mut slice = vec![1; 12];
        (slice[0], slice[2]) = (101, 101);
        let sampling = CertifyConfig {
            mode: Mode::Almost,
            method: Method::Sampling,
            grid: slice.clone(),
            ..Default::default()
        };
        assert!(sampling.validate(&spec).is_ok());
        let grid = CertifyConfig {
            mode: Mode::Almost,
            method: Method::Grid,
            grid: slice,
            ..Default::default()
        };
        let e = grid.validate(&spec).unwrap_err().to_string();
        assert!(e.contains("at least 3 cells"), "{e}");
    }

    /// A car checkpoint is certified on the straight at 8 m/s unless told otherwise; a
    /// Pendulum one on Pendulum; and no checkpoint on an environment its networks do not
    /// fit.
    #[test]
    fn the_certification_env_is_the_one_named_or_the_trained_envs_choice() {
        let default = CertifyConfig::default();
        assert_eq!(
            default.certification_env("car").unwrap().spec().id,
            "car-slice-v8"
        );
        assert_eq!(
            default.certification_env("car-s-curve").unwrap().spec().id,
            "car-slice-v8"
        );
        assert_eq!(
            default.certification_env("pendulum").unwrap().spec().id,
            "pendulum"
        );
        let v5 = CertifyConfig {
            env: Some("car-slice-v5".into()),
            ..Default::default()
        };
        assert_eq!(
            v5.certification_env("car").unwrap().spec().id,
            "car-slice-v5"
        );
        let Err(err) = v5.certification_env("pendulum") else {
            panic!("a Pendulum checkpoint was let onto a car slice");
        };
        let msg = format!("{err:#}");
        assert!(
            msg.contains("pendulum") && msg.contains("car-slice-v5"),
            "{msg}"
        );
        // Checked up front with the settings, as a role does at start.
        assert!(default.check_for("car").is_ok());
        let sampling_strict = CertifyConfig {
            mode: Mode::Strict,
            method: Method::Sampling,
            ..Default::default()
        };
        assert!(sampling_strict.check_for("car").is_err());
    }

    #[test]
    fn the_default_mode_is_sound_where_the_env_has_interval_extensions() {
        let of = |id: &str| default_mode_method(envs::make(id).unwrap().as_ref());
        assert_eq!(of("pendulum"), (Mode::Sound, Method::Grid));
        assert_eq!(of("car-slice-v8"), (Mode::Sound, Method::Grid));
        assert_eq!(of("quadrotor"), (Mode::Almost, Method::Sampling));
        assert_eq!(of("car"), (Mode::Almost, Method::Sampling));
    }
}
