//! The grid certificate: evaluate V and its discretised Lie derivative at every cell
//! centre of an ε-net over the domain, find violation components, choose levels, check
//! by Monte-Carlo.

// Loops over state axes index several parallel arrays at once; indices read clearer.
#![allow(clippy::needless_range_loop)]

use anyhow::{bail, Result};
use envs::interval::Tv;
use envs::Env;
use nn::{Critic, Mat, Policy};
use proto::status::{Certificate, Interval, LipschitzReport, CERTIFICATE_SCHEMA_VERSION};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::sync::Arc;
use std::time::Instant;

/// A Lyapunov candidate: any function of the state.
pub trait Candidate: Sync {
    fn name(&self) -> &str;
    /// V at `n` states (`state_dim` numbers each, consecutive).
    fn values(&self, env: &dyn Env, states: &[f64]) -> Vec<f64>;
    /// A proven upper bound on V's Lipschitz constant over the domain (Euclidean norm in
    /// state coordinates), if the candidate has one.
    fn lipschitz_bound(&self, _env: &dyn Env) -> Option<f64> {
        None
    }
    /// Interval extension for sound mode: encloses V, with slopes, over each of `n`
    /// boxes (`x` holds `state_dim` coordinates per box, each with `nd` slopes). None
    /// when the candidate has no interval extension.
    fn enclose(&self, _env: &dyn Env, _x: &[Tv], _n: usize, _nd: usize) -> Option<Vec<Tv>> {
        None
    }
}

/// The learned critic V_θ, evaluated on the observation of each state.
pub struct CriticCandidate(pub Critic);

impl Candidate for CriticCandidate {
    fn name(&self) -> &str {
        "critic"
    }
    fn values(&self, env: &dyn Env, states: &[f64]) -> Vec<f64> {
        let sp = env.spec();
        let n = states.len() / sp.state_dim;
        let mut obs = vec![0.0f32; n * sp.obs_dim];
        for i in 0..n {
            env.observe(
                &states[i * sp.state_dim..(i + 1) * sp.state_dim],
                &mut obs[i * sp.obs_dim..(i + 1) * sp.obs_dim],
            );
        }
        self.0
            .values(&Mat::from_vec(sp.obs_dim, n, obs))
            .into_iter()
            .map(|v| v as f64)
            .collect()
    }
    /// Product of the layers' spectral norms (tanh is 1-Lipschitz), times the largest
    /// normaliser scale, times the observation map's Lipschitz constant.
    fn lipschitz_bound(&self, env: &dyn Env) -> Option<f64> {
        let norm = &self.0.norm;
        let scale = if norm.enabled {
            norm.var
                .iter()
                .map(|v| 1.0 / (v + 1e-8).sqrt())
                .fold(0.0, f64::max)
        } else {
            1.0
        };
        Some(self.0.net.lipschitz_bound() as f64 * scale * env.spec().observation_lipschitz)
    }
    fn enclose(&self, env: &dyn Env, x: &[Tv], n: usize, nd: usize) -> Option<Vec<Tv>> {
        Some(crate::sound::bounds::CriticBound::new(&self.0).enclose(env, x, n, nd))
    }
}

/// Which conditions a certificate checks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// A proof over the whole continuum: interval branch-and-bound (see [`crate::sound`]).
    #[default]
    Sound,
    /// Heuristic: the paper's Almost Lyapunov conditions: violation components in B of volume ≤ ε
    /// are tolerated; conditions are checked at cell centres.
    Almost,
    /// No violation anywhere in B, with a Lipschitz margin so that the check at a cell
    /// centre covers the whole cell.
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
    /// Cells per state axis.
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
    /// Sound mode: at most this many counterexample states in the certificate.
    pub sound_max_counterexamples: usize,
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

impl CertifyConfig {
    /// Rejects settings that cannot certify `spec`'s domain, naming the value.
    pub fn validate(&self, spec: &envs::EnvSpec) -> Result<()> {
        let d = spec.state_dim;
        if self.method == Method::Grid && self.grid.len() != d || self.grid.iter().any(|&n| n < 3) {
            bail!(
                "grid {:?} must give at least 3 cells for each of the {d} state axes of {} (e.g. {})",
                self.grid,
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
        if !(0.0..=1.0).contains(&self.mc_required) {
            bail!(
                "required Monte-Carlo success {} must be in [0, 1]",
                self.mc_required
            );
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
            sound_initial: 32,
            sound_max_depth: 9,
            sound_max_boxes: 3_000_000,
            sound_time_limit_s: 600.0,
            sound_max_counterexamples: 256,
            mc_confidence: 0.95,
        }
    }
}

/// Per-cell results, kept for pictures and tests.
#[derive(Clone, Debug)]
pub struct Landscape {
    pub grid: Vec<usize>,
    pub domain: Vec<(f64, f64)>,
    pub values: Vec<f64>,
    pub lie: Vec<f64>,
    pub violating: Vec<bool>,
    /// Cells of the certified set {V ≤ c2} (equilibrium's component).
    pub certified: Vec<bool>,
    pub c1: Option<f64>,
    pub c2: Option<f64>,
}

/// A cell grid over a box, row-major with the last axis fastest. Periodic axes wrap:
/// their first and last cells are neighbours and they have no boundary.
struct Grid {
    n: Vec<usize>,
    lo: Vec<f64>,
    h: Vec<f64>,
    periodic: Vec<bool>,
    strides: Vec<usize>,
    total: usize,
}

impl Grid {
    fn of(spec: &envs::EnvSpec, n: &[usize]) -> Self {
        let mut g = Self::new(&spec.domain, n);
        g.periodic = spec.periodic.clone();
        g
    }
    /// Whether axis `k` has a boundary the certified set must keep off.
    fn has_faces(spec: &envs::EnvSpec, cfg: &CertifyConfig, k: usize) -> bool {
        !(spec.periodic[k] || cfg.use_invariant_faces && spec.invariant[k])
    }
    fn new(domain: &[(f64, f64)], n: &[usize]) -> Self {
        let d = n.len();
        let mut strides = vec![1; d];
        for i in (0..d.saturating_sub(1)).rev() {
            strides[i] = strides[i + 1] * n[i + 1];
        }
        Self {
            n: n.to_vec(),
            lo: domain.iter().map(|r| r.0).collect(),
            h: domain
                .iter()
                .zip(n)
                .map(|(r, &k)| (r.1 - r.0) / k as f64)
                .collect(),
            periodic: vec![false; d],
            total: n.iter().product(),
            strides,
        }
    }
    fn coords(&self, mut idx: usize, out: &mut [usize]) {
        for i in 0..self.n.len() {
            out[i] = idx / self.strides[i];
            idx %= self.strides[i];
        }
    }
    fn centre(&self, idx: usize, out: &mut [f64]) {
        let mut rem = idx;
        for i in 0..self.n.len() {
            let k = rem / self.strides[i];
            rem %= self.strides[i];
            out[i] = self.lo[i] + (k as f64 + 0.5) * self.h[i];
        }
    }
    fn cell_of(&self, x: &[f64]) -> Option<usize> {
        let mut idx = 0;
        for i in 0..self.n.len() {
            let mut k = ((x[i] - self.lo[i]) / self.h[i]).floor();
            if self.periodic[i] {
                k = k.rem_euclid(self.n[i] as f64);
            }
            if !(0.0..self.n[i] as f64).contains(&k) {
                return None;
            }
            idx += k as usize * self.strides[i];
        }
        Some(idx)
    }
    fn cell_volume(&self) -> f64 {
        self.h.iter().product()
    }
    fn on_boundary(&self, idx: usize, scratch: &mut [usize], faces: &[bool]) -> bool {
        self.coords(idx, scratch);
        scratch
            .iter()
            .zip(&self.n)
            .zip(faces)
            .any(|((&k, &n), &f)| f && (k == 0 || k + 1 == n))
    }
    /// Calls `f` for each of the up to 3^d − 1 neighbours of `idx`.
    fn for_neighbours(&self, idx: usize, scratch: &mut [usize], mut f: impl FnMut(usize)) {
        self.for_neighbours_at(idx, scratch, |j, _| f(j));
    }
    /// As [`Grid::for_neighbours`], also passing the distance between the two centres.
    fn for_neighbours_at(&self, idx: usize, scratch: &mut [usize], mut f: impl FnMut(usize, f64)) {
        let d = self.n.len();
        self.coords(idx, scratch);
        let combos = 3usize.pow(d as u32);
        'outer: for c in 0..combos {
            if c == combos / 2 {
                continue; // the cell itself
            }
            let mut rem = c;
            let mut j = 0usize;
            let mut dist2 = 0.0;
            for i in 0..d {
                let off = (rem % 3) as isize - 1;
                rem /= 3;
                dist2 += (off as f64 * self.h[i]).powi(2);
                let mut k = scratch[i] as isize + off;
                if self.periodic[i] {
                    k = k.rem_euclid(self.n[i] as isize);
                } else if k < 0 || k >= self.n[i] as isize {
                    continue 'outer;
                }
                j += k as usize * self.strides[i];
            }
            f(j, dist2.sqrt());
        }
    }
    /// Half the diagonal of a cell: every point of a cell is this close to its centre.
    fn cell_radius(&self) -> f64 {
        0.5 * self.h.iter().map(|h| h * h).sum::<f64>().sqrt()
    }
    /// For each cell, the largest slope |g(j) − g(i)| / dist(i, j) to a neighbour.
    fn local_slopes(&self, g: &[f64]) -> Vec<f64> {
        let threads = std::thread::available_parallelism()
            .map(|t| t.get())
            .unwrap_or(1);
        let mut out = vec![0.0; self.total];
        let per = self.total.div_ceil(threads).max(1);
        std::thread::scope(|scope| {
            for (t, chunk) in out.chunks_mut(per).enumerate() {
                scope.spawn(move || {
                    let mut scratch = vec![0usize; self.n.len()];
                    for (k, o) in chunk.iter_mut().enumerate() {
                        let i = t * per + k;
                        let mut m: f64 = 0.0;
                        self.for_neighbours_at(i, &mut scratch, |j, dist| {
                            m = m.max((g[j] - g[i]).abs() / dist);
                        });
                        *o = if m.is_finite() { m } else { f64::INFINITY };
                    }
                });
            }
        });
        out
    }
}

/// Union-find with component sizes.
struct Dsu {
    parent: Vec<u32>,
    size: Vec<u32>,
}

impl Dsu {
    fn new(n: usize) -> Self {
        Self {
            parent: (0..n as u32).collect(),
            size: vec![1; n],
        }
    }
    fn find(&mut self, mut x: usize) -> usize {
        while self.parent[x] as usize != x {
            let p = self.parent[x] as usize;
            self.parent[x] = self.parent[p];
            x = p;
        }
        x
    }
    fn union(&mut self, a: usize, b: usize) -> usize {
        let (mut a, mut b) = (self.find(a), self.find(b));
        if a == b {
            return self.size[a] as usize;
        }
        if self.size[a] < self.size[b] {
            std::mem::swap(&mut a, &mut b);
        }
        self.parent[b] = a as u32;
        self.size[a] += self.size[b];
        self.size[a] as usize
    }
}

#[derive(PartialEq)]
struct Level(f64, usize);
impl Eq for Level {}
impl PartialOrd for Level {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Level {
    // Min-heap on the level.
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}

fn next_up(v: f64) -> f64 {
    if v == 0.0 {
        f64::MIN_POSITIVE
    } else if v > 0.0 {
        f64::from_bits(v.to_bits() + 1)
    } else {
        f64::from_bits(v.to_bits() - 1)
    }
}

/// Closed-loop step of many states with the policy mean (actions clipped).
pub fn closed_loop_step(env: &dyn Env, policy: &Policy, states: &mut [f64]) {
    let sp = env.spec();
    let (sd, od, ad) = (sp.state_dim, sp.obs_dim, sp.act_dim);
    let n = states.len() / sd;
    let mut obs = vec![0.0f32; n * od];
    for i in 0..n {
        env.observe(
            &states[i * sd..(i + 1) * sd],
            &mut obs[i * od..(i + 1) * od],
        );
    }
    let a = policy.act_mean(&Mat::from_vec(od, n, obs));
    let mut u = vec![0.0f32; ad];
    for i in 0..n {
        for k in 0..ad {
            u[k] = a[(k, i)].clamp(sp.action_low[k], sp.action_high[k]);
        }
        env.step(&mut states[i * sd..(i + 1) * sd], &u);
    }
}

/// V(x) and the discretised Lie derivative (V(x') − V(x))/Δt at every cell centre of a
/// `grid` over the environment's domain (row-major, last axis fastest), where x' is one
/// closed-loop step with the policy mean. Batched in chunks so memory stays bounded.
pub fn evaluate_cells(
    env: &dyn Env,
    policy: &Policy,
    candidate: &dyn Candidate,
    grid: &[usize],
) -> (Vec<f64>, Vec<f64>) {
    let sp = env.spec();
    let d = sp.state_dim;
    let grid = Grid::of(sp, grid);
    let n = grid.total;
    let mut values = vec![0.0; n];
    let mut lie = vec![0.0; n];
    const CHUNK: usize = 1 << 14;
    // Chunks are independent: spread them over all cores.
    let threads = std::thread::available_parallelism()
        .map(|t| t.get())
        .unwrap_or(1);
    let per_thread = n.div_ceil(threads).div_ceil(CHUNK).max(1) * CHUNK;
    std::thread::scope(|scope| {
        for (t, (vals, lies)) in values
            .chunks_mut(per_thread)
            .zip(lie.chunks_mut(per_thread))
            .enumerate()
        {
            let grid = &grid;
            scope.spawn(move || {
                let base = t * per_thread;
                let mut x = vec![0.0; CHUNK * d];
                for off in (0..vals.len()).step_by(CHUNK) {
                    let m = CHUNK.min(vals.len() - off);
                    let xs = &mut x[..m * d];
                    for k in 0..m {
                        grid.centre(base + off + k, &mut xs[k * d..(k + 1) * d]);
                    }
                    let v = candidate.values(env, xs);
                    closed_loop_step(env, policy, xs);
                    let vn = candidate.values(env, xs);
                    for k in 0..m {
                        vals[off + k] = v[k];
                        lies[off + k] = (vn[k] - v[k]) / sp.dt;
                    }
                }
            });
        }
    });
    (values, lie)
}

/// Evaluates the conditions, chooses c1 < c2, runs the Monte-Carlo checks.
pub fn certify(
    env: &Arc<dyn Env>,
    policy: &Policy,
    candidate: &dyn Candidate,
    cfg: &CertifyConfig,
    run: &str,
    version: u64,
) -> Result<(Certificate, Landscape)> {
    if cfg.mode == Mode::Sound {
        return crate::sound::certify_sound(env, policy, candidate, cfg, run, version);
    }
    if cfg.method == Method::Sampling {
        let cert = crate::sampling::certify_sampled(env, policy, candidate, cfg, run, version)?;
        // No cells, so no landscape: pictures need the grid method.
        let landscape = Landscape {
            grid: Vec::new(),
            domain: env.spec().domain.clone(),
            values: Vec::new(),
            lie: Vec::new(),
            violating: Vec::new(),
            certified: Vec::new(),
            c1: cert.c1,
            c2: cert.c2,
        };
        return Ok((cert, landscape));
    }
    let started = Instant::now();
    let sp = env.spec().clone();
    let d = sp.state_dim;
    cfg.validate(&sp)?;
    let grid = Grid::of(&sp, &cfg.grid);
    let n = grid.total;
    let dt = sp.dt;
    let domain_volume: f64 = sp.domain.iter().map(|r| r.1 - r.0).product();
    // Strict mode tolerates no violation component at all.
    let epsilon = match cfg.mode {
        Mode::Almost => cfg.epsilon_fraction * domain_volume,
        Mode::Strict | Mode::Sound => 0.0,
    };
    let cell_vol = grid.cell_volume();

    // 1–2. V and L V at every cell centre.
    let (values, lie) = evaluate_cells(env.as_ref(), policy, candidate, &cfg.grid);
    // 3. Violation set Ω = {L V ≥ −a·V}.
    // In strict mode a cell satisfies the condition only if it holds with a margin that
    // covers the whole cell: F(centre) + κ·s·r < 0, where F = L V + a·V, s is F's largest
    // slope to a neighbouring centre, κ the safety factor and r the cell radius; and
    // V > 0 in B likewise becomes V(centre) − κ·s_V·r > 0.
    let decrease: Vec<f64> = (0..n).map(|i| lie[i] + cfg.rate_a * values[i]).collect();
    let radius = grid.cell_radius();
    let (margin, v_margin) = match cfg.mode {
        Mode::Almost | Mode::Sound => (vec![0.0; n], vec![0.0; n]),
        Mode::Strict => {
            let k = cfg.lipschitz_safety * radius;
            let m = grid
                .local_slopes(&decrease)
                .into_iter()
                .map(|s| k * s)
                .collect();
            let vm = grid
                .local_slopes(&values)
                .into_iter()
                .map(|s| k * s)
                .collect();
            (m, vm)
        }
    };
    let violating: Vec<bool> = (0..n)
        .map(|i| {
            decrease[i] + margin[i] >= 0.0 || !decrease[i].is_finite() || !values[i].is_finite()
        })
        .collect();
    let lipschitz = lipschitz_report(
        env.as_ref(),
        policy,
        candidate,
        cfg,
        &grid,
        &decrease,
        &mut StdRng::seed_from_u64(cfg.seed ^ 0x5eed),
    );
    let cells_violating = violating.iter().filter(|&&b| b).count() as u64;

    // 4. Sublevel components containing the equilibrium: a priority flood gives, for
    // every cell, the lowest level c at which it joins the equilibrium's component of
    // {V ≤ c}; `order` lists cells by that level.
    let mut scratch = vec![0usize; d];
    let mut reasons = Vec::new();
    let eq_cell = grid.cell_of(&sp.equilibrium);
    let faces: Vec<bool> = (0..d).map(|k| Grid::has_faces(&sp, cfg, k)).collect();
    let mut order: Vec<usize> = Vec::new();
    let mut join = vec![f64::INFINITY; n];
    let mut boundary_level = f64::INFINITY;
    if let Some(e) = eq_cell {
        let mut heap = BinaryHeap::new();
        join[e] = values[e];
        heap.push(Level(values[e], e));
        let mut done = vec![false; n];
        while let Some(Level(lv, i)) = heap.pop() {
            if done[i] {
                continue;
            }
            done[i] = true;
            if grid.on_boundary(i, &mut scratch, &faces) {
                boundary_level = lv;
                break;
            }
            order.push(i);
            let mut push = Vec::new();
            grid.for_neighbours(i, &mut scratch, |j| push.push(j));
            for j in push {
                let l = lv.max(values[j]);
                if !done[j] && l < join[j] {
                    join[j] = l;
                    heap.push(Level(l, j));
                }
            }
        }
    } else {
        reasons.push("the equilibrium lies outside the certification domain".to_string());
    }
    // Prefix lengths of `order` whose levels stay strictly below the boundary level.
    let interior_len = order.partition_point(|&i| join[i] < boundary_level);
    // The target {V ≤ c1} must lie in the equilibrium's neighbourhood N (the box the
    // empirical region of attraction counts as converged): otherwise "reaches {V ≤ c1}"
    // says nothing about reaching the equilibrium, and a large c1 would make the band
    // B thin and the check trivial. c1 must stay below the level at which the
    // equilibrium's component first takes in a cell outside N.
    let in_n: Vec<bool> = {
        let mut x = vec![0.0; d];
        (0..n)
            .map(|i| {
                grid.centre(i, &mut x);
                in_target(&sp, cfg, &mut x)
            })
            .collect()
    };
    let target_level = order
        .iter()
        .find(|&&i| !in_n[i])
        .map(|&i| join[i])
        .unwrap_or(boundary_level);

    // For a candidate prefix (the component {V ≤ c2}), the smallest c1 such that V > 0
    // on B = {c1 ≤ V ≤ c2} and every violation component in B has volume ≤ ε.
    // The target set {V ≤ c1} can be no smaller than the grid resolves: it holds at
    // least the equilibrium's cell and its neighbours.
    let c1_floor = eq_cell
        .map(|e| {
            let mut m = values[e];
            grid.for_neighbours(e, &mut scratch, |j| m = m.max(values[j]));
            m.max(0.0)
        })
        .unwrap_or(0.0);
    let min_c1 = |len: usize| -> (f64, f64) {
        let cells = &order[..len];
        let mut in_p = vec![false; 0];
        in_p.resize(n, false);
        let mut c1: f64 = c1_floor;
        let mut viol: Vec<usize> = Vec::new();
        for &i in cells {
            in_p[i] = true;
            if values[i] - v_margin[i] <= 0.0 {
                c1 = c1.max(next_up(values[i]));
            }
            if violating[i] {
                viol.push(i);
            }
        }
        // Add violating cells from the top level down; the first time a component
        // exceeds ε, c1 must lie above that cell's value.
        viol.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
        let mut dsu = Dsu::new(n);
        let mut added = vec![false; n];
        let mut scratch = vec![0usize; d];
        let mut largest = 0usize;
        for &i in &viol {
            if values[i] < c1 {
                break;
            }
            added[i] = true;
            let mut size = 1;
            let mut nb = Vec::new();
            grid.for_neighbours(i, &mut scratch, |j| nb.push(j));
            for j in nb {
                if added[j] {
                    size = dsu.union(i, j);
                }
            }
            let root = dsu.find(i);
            size = size.max(dsu.size[root] as usize);
            if size as f64 * cell_vol > epsilon {
                c1 = c1.max(next_up(values[i]));
                break;
            }
            largest = largest.max(size);
        }
        (c1, largest as f64 * cell_vol)
    };

    // Scan candidate c2 levels (prefixes of `order`), largest first, and keep those that
    // satisfy the grid conditions.
    let mut feasible: Vec<(usize, f64, f64)> = Vec::new();
    if interior_len > 0 {
        // A prefix must end at a level boundary: extend over ties. Returns the prefix
        // with its c1 and largest band component when the conditions hold.
        let check = |len: usize| -> Option<(usize, f64, f64)> {
            let c2 = join[order[len - 1]];
            let len = order[..interior_len].partition_point(|&i| join[i] <= c2);
            let (c1, largest) = min_c1(len);
            tracing::debug!(len, c2, c1, largest, "candidate level");
            // The certified set must reach beyond N (else it certifies nothing the
            // target does not already say), and hold cells of {V ≤ c1}.
            let ok = c1 < c2
                && c1 < target_level
                && c2 >= target_level
                && order[..len].iter().any(|&i| values[i] <= c1)
                // Below c1 the set may hold only cells of N: a pocket of low V elsewhere
                // would be a second target the band conditions never see.
                && order[..len].iter().all(|&i| values[i] >= c1 || in_n[i]);
            ok.then_some((len, c1, largest))
        };
        let steps = 256.min(interior_len);
        let mut cands: Vec<usize> = (1..=steps).map(|k| k * interior_len / steps).collect();
        cands.dedup();
        let mut above: Option<usize> = None;
        for &len in cands.iter().rev() {
            match check(len) {
                Some(f) if feasible.last().is_none_or(|l| l.0 != f.0) => {
                    if feasible.is_empty() {
                        above.get_or_insert(interior_len + 1);
                    }
                    feasible.push(f)
                }
                Some(_) => {}
                None if feasible.is_empty() => above = Some(len),
                None => {}
            }
        }
        // Refine between the largest feasible coarse level and the coarse level above
        // it, which failed: the coarse scan only resolves 1/256 of the cells.
        if let (Some(&(lo, _, _)), Some(hi)) = (feasible.first(), above) {
            let hi = hi.min(interior_len + 1);
            let mut refined = Vec::new();
            for k in (1..64).rev() {
                let len = lo + (hi - lo) * k / 64;
                if len > lo && len <= interior_len {
                    if let Some(f) = check(len) {
                        if f.0 > lo
                            && refined
                                .last()
                                .is_none_or(|l: &(usize, f64, f64)| l.0 != f.0)
                        {
                            refined.push(f);
                        }
                    }
                }
            }
            refined.extend(feasible);
            feasible = refined;
        }
        if feasible.is_empty() {
            reasons.push(format!(
                "no level c2 below the domain boundary (reached at V = {boundary_level:.4}, {interior_len} cells below it) admits a c1 < c2 with V > 0 and violation components ≤ ε in between, {{V ≤ c1}} inside the equilibrium's neighbourhood N and {{V ≤ c2}} beyond it (N is left at V = {target_level:.4})"
            ));
        }
    } else if eq_cell.is_some() {
        reasons.push(
            "the equilibrium's sublevel component touches the domain boundary at once".into(),
        );
    }

    // 5. Monte-Carlo: from random states in {V < c2}, stay in {V ≤ c2}, reach {V ≤ c1}.
    // The grid conditions hold at cell centres only and the Almost Lyapunov theorem
    // promises invariance from {V < c2 − r(ε)} with an unknown r, so the check may fail
    // at the largest feasible level; then smaller feasible levels are tried (each at
    // most 85 % of the previous set's cells, at most `MAX_MC_LEVELS` of them).
    const MAX_MC_LEVELS: usize = 16;
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    let mc =
        |len: usize, l1: f64, l2: f64, trials: usize, rng: &mut StdRng| -> (f64, usize, usize) {
            let cells: Vec<usize> = order[..len]
                .iter()
                .copied()
                .filter(|&i| values[i] < l2)
                .collect();
            // Uniform in the cells of {V < c2}, kept only where V < c2 holds at the drawn
            // point itself (rejection; after a few misses, the cell centre, where it holds).
            let mut states = Vec::with_capacity(trials * d);
            let mut c = vec![0.0; d];
            let mut x = vec![0.0; d];
            for _ in 0..trials {
                let i = cells[rng.gen_range(0..cells.len())];
                grid.centre(i, &mut c);
                let mut chosen = c.clone();
                for _ in 0..8 {
                    for k in 0..d {
                        x[k] = c[k] + (rng.gen::<f64>() - 0.5) * grid.h[k];
                    }
                    if candidate.values(env.as_ref(), &x)[0] < l2 {
                        chosen.copy_from_slice(&x);
                        break;
                    }
                }
                states.extend_from_slice(&chosen);
            }
            let mut ok = vec![true; trials];
            let mut reached = vec![false; trials];
            for _ in 0..=cfg.mc_horizon {
                let v = candidate.values(env.as_ref(), &states);
                for t in 0..trials {
                    if v[t] > l2 || v[t].is_nan() {
                        ok[t] = false;
                    }
                    if v[t] <= l1 {
                        reached[t] = true;
                    }
                }
                closed_loop_step(env.as_ref(), policy, &mut states);
            }
            let success = ok.iter().zip(&reached).filter(|(&a, &b)| a && b).count();
            let left = ok.iter().filter(|&&a| !a).count();
            let never = ok.iter().zip(&reached).filter(|(&a, &b)| a && !b).count();
            (success as f64 / trials.max(1) as f64, left, never)
        };
    let mut best: Option<(usize, f64, f64)> = None;
    let mut mc_success = 0.0;
    let mut mc_trials = 0u64;
    let mut mc_levels_tried = 0usize;
    let mut first_failure: Option<(usize, f64, f64, f64, usize, usize)> = None;
    let mut limit = usize::MAX;
    for &(len, l1, lg) in &feasible {
        if len > limit {
            continue;
        }
        if mc_levels_tried == MAX_MC_LEVELS || cfg.mc_trials == 0 {
            break;
        }
        let l2 = join[order[len - 1]];
        // A cheap screen first: a level that fails 100 trials badly is not run in full.
        let screen = cfg.mc_trials.min(100);
        let (succ, left, never) = match mc(len, l1, l2, screen, &mut rng) {
            r if r.0 < cfg.mc_required - 0.05 && screen < cfg.mc_trials => (
                r.0,
                r.1 * cfg.mc_trials / screen,
                r.2 * cfg.mc_trials / screen,
            ),
            _ => mc(len, l1, l2, cfg.mc_trials, &mut rng),
        };
        mc_levels_tried += 1;
        mc_trials = cfg.mc_trials as u64;
        if succ >= cfg.mc_required {
            best = Some((len, l1, lg));
            mc_success = succ;
            break;
        }
        first_failure.get_or_insert((len, l1, lg, succ, left, never));
        limit = len * 85 / 100;
    }
    if best.is_none() {
        if let Some((len, l1, lg, succ, left, never)) = first_failure {
            // Report the largest feasible level and why it failed.
            best = Some((len, l1, lg));
            mc_success = succ;
            reasons.push(format!(
                "Monte-Carlo success {succ:.4} is below the required {:.4} at the largest feasible level (≈{left} trajectories left {{V ≤ c2}}, ≈{never} more stayed but never reached {{V ≤ c1}} in {} steps); {mc_levels_tried} levels tried, none passed",
                cfg.mc_required, cfg.mc_horizon
            ));
        } else if let Some(&f) = feasible.first() {
            best = Some(f);
        }
    }

    let mut certified = vec![false; n];
    let (mut c1, mut c2, mut band_viol, mut largest) = (None, None, 0u64, 0.0);
    if let Some((len, l1, lg)) = best {
        let l2 = join[order[len - 1]];
        for &i in &order[..len] {
            certified[i] = true;
            if violating[i] && values[i] >= l1 {
                band_viol += 1;
            }
        }
        c1 = Some(l1);
        c2 = Some(l2);
        largest = lg;
    }
    let cells_certified = certified.iter().filter(|&&b| b).count() as u64;

    // The controller's empirical region of attraction over D.
    let roa = empirical_roa(env.as_ref(), policy, cfg, &mut rng);

    let validated = best.is_some() && reasons.is_empty();
    // Nothing is certified by a certificate that does not validate: c1 and c2 then name
    // the levels that were examined, but the certified set is empty.
    if !validated {
        certified.iter_mut().for_each(|c| *c = false);
    }
    let cells_certified = if validated { cells_certified } else { 0 };
    let cert = Certificate {
        schema_version: CERTIFICATE_SCHEMA_VERSION,
        run: run.to_string(),
        env: sp.id.to_string(),
        checkpoint_version: version,
        created: rfc3339_now(),
        mode: cfg.mode.name().into(),
        method: "grid".into(),
        candidate: candidate.name().to_string(),
        domain: domain_intervals(&sp, cfg),
        grid: cfg.grid.iter().map(|&k| k as u64).collect(),
        rate_a: cfg.rate_a,
        epsilon,
        c1,
        c2,
        cells_total: n as u64,
        cells_violating,
        cells_certified,
        violations_in_band: band_viol,
        largest_violation_component_volume: largest,
        certified_volume_fraction: cells_certified as f64 / n as f64,
        empirical_roa_fraction: roa,
        mc_trials,
        mc_success_fraction: mc_success,
        verdict: if validated {
            "validated"
        } else {
            "not_validated"
        }
        .into(),
        reasons,
        assumptions: {
            let mut a = Vec::new();
            match cfg.mode {
                Mode::Almost | Mode::Sound => a.push(format!(
                    "conditions are checked at the {n} cell centres of a {:?} grid only; the space between centres is covered by continuity, not by a Lipschitz margin",
                    cfg.grid
                )),
                Mode::Strict => a.push(format!(
                    "inside each of the {n} cells of a {:?} grid, F = L V + a·V and V change no faster than {} times their largest slope to a neighbouring centre (cell radius {radius:.4}); the proven global bound on F's Lipschitz constant ({}) would need a {} grid for the same margin",
                    cfg.grid,
                    cfg.lipschitz_safety,
                    lipschitz.decrease_bound.map_or("none".into(), |b| format!("{b:.3e}")),
                    lipschitz.global_bound_grid.as_ref().map_or("(no bound)".into(), |g| format!("{g:?}")),
                )),
            }
            a.push(format!(
                "the closed-loop one-step map is {:.3}-Lipschitz (the largest ratio over {} sampled pairs of states {:.4} apart), not proven",
                lipschitz.closed_loop_estimate, lipschitz.closed_loop_pairs, radius
            ));
            if faces.iter().zip(&sp.periodic).any(|(&f, &p)| !f && !p) {
                a.push("the certified set may touch the faces of D marked invariant: the simulator clips those coordinates, so no trajectory leaves D across them".into());
            }
            a.push(format!("the discretised Lie derivative (V(x') − V(x))/Δt with Δt = {dt} stands for the continuous one"));
            a.push(format!(
                "the closed loop is the policy mean with actions clipped to [{:?}, {:?}]",
                sp.action_low, sp.action_high
            ));
            a
        },
        lipschitz: Some(lipschitz),
        sampling: None,
        soundness: "heuristic".into(),
        claim: String::new(),
        fixed_points: Vec::new(),
        counterexamples: Vec::new(),
        sound: None,
        mc_success_lower_bound: None,
        mc_confidence: None,
        elapsed_s: started.elapsed().as_secs_f64(),
    };
    let landscape = Landscape {
        grid: cfg.grid.clone(),
        domain: sp.domain.clone(),
        values,
        lie,
        violating,
        certified,
        c1,
        c2,
    };
    Ok((cert, landscape))
}

/// The Lipschitz facts a certificate states: V's proven bound (if the candidate has
/// one), the closed loop's constant estimated from sampled pairs, the global bound on the
/// decrease function F = L V + a·V they imply, and F's largest measured local slope.
fn lipschitz_report(
    env: &dyn Env,
    policy: &Policy,
    candidate: &dyn Candidate,
    cfg: &CertifyConfig,
    grid: &Grid,
    decrease: &[f64],
    rng: &mut StdRng,
) -> LipschitzReport {
    let sp = env.spec();
    let d = sp.state_dim;
    const PAIRS: usize = 2000;
    let delta = grid.cell_radius();
    let mut xs = Vec::with_capacity(2 * PAIRS * d);
    let mut dir = vec![0.0; d];
    for _ in 0..PAIRS {
        let x: Vec<f64> = sp.domain.iter().map(|r| rng.gen_range(r.0..r.1)).collect();
        for v in dir.iter_mut() {
            *v = rng.gen::<f64>() * 2.0 - 1.0;
        }
        let len = dir.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
        xs.extend_from_slice(&x);
        xs.extend(x.iter().zip(&dir).map(|(a, b)| a + delta * b / len));
    }
    let before = xs.clone();
    closed_loop_step(env, policy, &mut xs);
    let wrapped = |k: usize, v: f64| {
        if sp.periodic[k] {
            let w = sp.domain[k].1 - sp.domain[k].0;
            v - w * (v / w).round()
        } else {
            v
        }
    };
    let mut closed_loop: f64 = 0.0;
    for p in 0..PAIRS {
        let (a, b) = (2 * p * d, (2 * p + 1) * d);
        let dist = |z: &[f64]| {
            (0..d)
                .map(|k| wrapped(k, z[b + k] - z[a + k]).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let (d0, d1) = (dist(&before), dist(&xs));
        if d0 > 0.0 && d1.is_finite() {
            closed_loop = closed_loop.max(d1 / d0);
        }
    }
    let candidate_bound = candidate.lipschitz_bound(env);
    let decrease_bound =
        candidate_bound.map(|lv| lv * (closed_loop + 1.0) / sp.dt + cfg.rate_a * lv);
    let slopes = grid.local_slopes(decrease);
    let decrease_local_max = slopes
        .iter()
        .copied()
        .filter(|s| s.is_finite())
        .fold(0.0, f64::max);
    // The grid a sound global margin would need: spacing at which L_F·r falls below the
    // median |F|.
    let global_bound_grid = decrease_bound.and_then(|lf| {
        let mut mags: Vec<f64> = decrease
            .iter()
            .map(|f| f.abs())
            .filter(|f| f.is_finite())
            .collect();
        if mags.is_empty() || lf <= 0.0 {
            return None;
        }
        let mid = mags.len() / 2;
        let median = *mags.select_nth_unstable_by(mid, f64::total_cmp).1;
        let factor = grid.cell_radius() * lf / median.max(1e-300);
        Some(grid.n.iter().map(|&k| (k as f64 * factor).ceil()).collect())
    });
    LipschitzReport {
        candidate_bound,
        closed_loop_estimate: closed_loop,
        closed_loop_pairs: PAIRS as u64,
        decrease_bound,
        decrease_local_max,
        cell_radius: grid.cell_radius(),
        safety_factor: cfg.lipschitz_safety,
        global_bound_grid,
    }
}

/// The certificate's description of D: one interval per state coordinate, with the
/// periodic and invariant flags the check used.
pub fn domain_intervals(sp: &envs::EnvSpec, cfg: &CertifyConfig) -> Vec<Interval> {
    sp.domain
        .iter()
        .zip(&sp.state_names)
        .enumerate()
        .map(|(k, (r, name))| Interval {
            name: name.to_string(),
            low: r.0,
            high: r.1,
            periodic: sp.periodic[k],
            invariant: cfg.use_invariant_faces && sp.invariant[k],
        })
        .collect()
}

/// Whether canonicalised `x` lies in the equilibrium's neighbourhood N: every coordinate
/// within `roa_tolerance_fraction` of its domain width (canonicalises `x` in place).
pub(crate) fn in_target(sp: &envs::EnvSpec, cfg: &CertifyConfig, x: &mut [f64]) -> bool {
    wrap_periodic(sp, x);
    (0..x.len()).all(|k| {
        (x[k] - sp.equilibrium[k]).abs()
            <= cfg.roa_tolerance_fraction * (sp.domain[k].1 - sp.domain[k].0)
    })
}

/// Maps periodic coordinates into their domain interval.
fn wrap_periodic(sp: &envs::EnvSpec, x: &mut [f64]) {
    for k in 0..x.len() {
        if sp.periodic[k] {
            let (lo, hi) = sp.domain[k];
            x[k] = lo + (x[k] - lo).rem_euclid(hi - lo);
        }
    }
}

/// Fraction of uniform random starts in D whose trajectory ends near the equilibrium.
pub fn empirical_roa(env: &dyn Env, policy: &Policy, cfg: &CertifyConfig, rng: &mut StdRng) -> f64 {
    let sp = env.spec();
    let d = sp.state_dim;
    let n = cfg.roa_samples;
    if n == 0 {
        return 0.0;
    }
    let mut states = Vec::with_capacity(n * d);
    for _ in 0..n {
        for r in &sp.domain {
            states.push(rng.gen_range(r.0..r.1));
        }
    }
    // Converged = near the equilibrium at every one of the last `SETTLE` steps (a
    // trajectory swinging through the neighbourhood does not count).
    const SETTLE: usize = 20;
    let mut near_streak = vec![0usize; n];
    let mut s = vec![0.0; d];
    for _ in 0..cfg.roa_horizon {
        closed_loop_step(env, policy, &mut states);
        for i in 0..n {
            s.copy_from_slice(&states[i * d..(i + 1) * d]);
            env.canonicalize(&mut s);
            let near = in_target(sp, cfg, &mut s);
            near_streak[i] = if near { near_streak[i] + 1 } else { 0 };
        }
    }
    let hits = near_streak
        .iter()
        .filter(|&&k| k >= SETTLE.min(cfg.roa_horizon))
        .count();
    hits as f64 / n as f64
}

/// Current UTC time as RFC 3339 (seconds), without a date-time dependency.
pub fn rfc3339_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    // Civil-from-days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let dd = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = if m <= 2 { y + 1 } else { y };
    format!(
        "{y:04}-{m:02}-{dd:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        (rem % 3600) / 60,
        rem % 60
    )
}

impl Landscape {
    /// A coarse text picture of a 2-D landscape (first axis across, second axis up):
    /// `o` certified and decreasing, `O` certified but violating, `#` violating,
    /// `.` decreasing. Higher dimensions are not drawn.
    pub fn ascii(&self, width: usize, height: usize) -> String {
        if self.grid.len() != 2 {
            return String::from("(text picture only for 2-D domains)\n");
        }
        let (nx, ny) = (self.grid[0], self.grid[1]);
        let mut out = String::new();
        for r in (0..height).rev() {
            for c in 0..width {
                let i = (c * nx / width).min(nx - 1);
                let j = (r * ny / height).min(ny - 1);
                let k = i * ny + j;
                out.push(match (self.certified[k], self.violating[k]) {
                    (true, false) => 'o',
                    (true, true) => 'O',
                    (false, true) => '#',
                    (false, false) => '.',
                });
            }
            out.push('\n');
        }
        out
    }

    /// The landscape as CSV: one row per cell centre.
    pub fn write_csv(&self, w: &mut dyn std::io::Write) -> std::io::Result<()> {
        let grid = Grid::new(&self.domain, &self.grid);
        let d = self.grid.len();
        let mut x = vec![0.0; d];
        let names: Vec<String> = (0..d).map(|k| format!("x{k}")).collect();
        writeln!(w, "{},V,LV,violating,certified", names.join(","))?;
        for i in 0..grid.total {
            grid.centre(i, &mut x);
            let xs: Vec<String> = x.iter().map(|v| format!("{v:.6}")).collect();
            writeln!(
                w,
                "{},{},{},{},{}",
                xs.join(","),
                self.values[i],
                self.lie[i],
                self.violating[i] as u8,
                self.certified[i] as u8
            )?;
        }
        Ok(())
    }
}
