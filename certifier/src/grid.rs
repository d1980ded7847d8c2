//! The grid certificate: evaluate V and its discretised Lie derivative at every cell
//! centre of an ε-net over the domain, find violation components, choose levels, check
//! by Monte-Carlo.
//!
//! [`certify`] is the entry point of every method; the grid method runs in named stages:
//! [`CellConditions`] (V, L V and the violation flags at every cell centre) → [`Flood`]
//! (the equilibrium's sublevel component, by a priority flood) → [`LevelSearch`] (the
//! feasible (c1, c2) pairs) → [`MonteCarlo`] (the largest feasible level whose
//! trajectories behave) → the certificate, assembled by [`crate::certificate`] as for
//! every method.

// Loops over state axes index several parallel arrays at once; indices read clearer.
#![allow(clippy::needless_range_loop)]

pub use crate::candidates::{Candidate, CriticCandidate};
pub use crate::cells::evaluate_cells;
pub use crate::certificate::rfc3339_now;
pub use crate::closed_loop::{closed_loop_step, empirical_roa};
pub use crate::config::{CertifyConfig, Method, Mode};
pub use crate::domain::{domain_intervals, in_target};
pub use crate::landscape::{Landscape, LandscapeKind};

use crate::cells::Grid;
use crate::certificate::{Findings, Subject};
use crate::domain::has_faces;
use anyhow::Result;
use envs::{Env, EnvSpec};
use nn::Policy;
use proto::status::{Certificate, LipschitzReport};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::sync::Arc;
use std::time::Instant;

/// Certifies `policy`'s closed loop on `env` with `candidate`, by `cfg.method`: the
/// grid method here, or [`crate::sampling`]. Returns the certificate and a landscape of
/// V over the domain (for the sampling method one evaluated for display only, see
/// [`LandscapeKind`]).
pub fn certify(
    env: &Arc<dyn Env>,
    policy: &Policy,
    candidate: &dyn Candidate,
    cfg: &CertifyConfig,
    run: &str,
    version: u64,
) -> Result<(Certificate, Landscape)> {
    let cfg = &cfg.for_env(env.spec());
    if cfg.mode == Mode::Sound {
        return crate::sound::certify_sound(env, policy, candidate, cfg, run, version);
    }
    match cfg.method {
        Method::Grid => certify_grid(env, policy, candidate, cfg, run, version),
        Method::Sampling => {
            crate::sampling::certify_sampled(env, policy, candidate, cfg, run, version)
        }
    }
}

/// The grid method: evaluates the conditions, chooses c1 < c2, runs the Monte-Carlo
/// checks.
fn certify_grid(
    env: &Arc<dyn Env>,
    policy: &Policy,
    candidate: &dyn Candidate,
    cfg: &CertifyConfig,
    run: &str,
    version: u64,
) -> Result<(Certificate, Landscape)> {
    let started = Instant::now();
    let sp = env.spec().clone();
    cfg.validate(&sp)?;
    let grid = Grid::of(&sp, &cfg.grid);
    let mut reasons = Vec::new();

    // 1–3. V, L V and the violation set at every cell centre.
    let cells = CellConditions::evaluate(env.as_ref(), policy, candidate, cfg, &grid);
    cfg.check_cancelled("evaluating the grid")?;
    // 4. The equilibrium's sublevel component, and the levels that satisfy the grid
    // conditions on it.
    let flood = Flood::from_equilibrium(&sp, cfg, &grid, &cells.values);
    if flood.eq_cell.is_none() {
        reasons.push("the equilibrium lies outside the certification domain".to_string());
    }
    let search = LevelSearch::new(&sp, cfg, &grid, &cells, &flood);
    let feasible = search.feasible(&mut reasons);
    let epsilon = search.epsilon;
    // 5. Monte-Carlo, from the largest feasible level down.
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    let mc = MonteCarlo {
        env: env.as_ref(),
        policy,
        candidate,
        cfg,
        grid: &grid,
        values: &cells.values,
        flood: &flood,
    }
    .choose(&feasible, &mut rng, &mut reasons);
    cfg.check_cancelled("the Monte-Carlo trajectories")?;
    // 6. The controller's empirical region of attraction over D, and the certificate.
    let roa = empirical_roa(env.as_ref(), policy, cfg, &mut rng);
    cfg.check_cancelled("the empirical region of attraction")?;
    Ok(assemble(
        &Subject {
            spec: &sp,
            cfg,
            candidate: candidate.name(),
            run,
            version,
            started,
        },
        &grid,
        cells,
        &flood,
        mc,
        roa,
        reasons,
        epsilon,
    ))
}

/// Stage 1: the conditions at every cell centre.
struct CellConditions {
    values: Vec<f64>,
    lie: Vec<f64>,
    /// Strict mode: the margin V must keep above 0 in a cell, κ·s_V·r (0 in almost mode).
    v_margin: Vec<f64>,
    /// The violation set Ω = {L V ≥ −a·V} (with strict mode's margin).
    violating: Vec<bool>,
    cells_violating: u64,
    lipschitz: LipschitzReport,
}

impl CellConditions {
    fn evaluate(
        env: &dyn Env,
        policy: &Policy,
        candidate: &dyn Candidate,
        cfg: &CertifyConfig,
        grid: &Grid,
    ) -> Self {
        let n = grid.total;
        let (values, lie) = evaluate_cells(env, policy, candidate, &cfg.grid);
        // In strict mode a cell satisfies the condition only if it holds with a margin
        // that covers the whole cell: F(centre) + κ·s·r < 0, where F = L V + a·V, s is
        // F's largest slope to a neighbouring centre, κ the safety factor and r the cell
        // radius; and V > 0 in B likewise becomes V(centre) − κ·s_V·r > 0.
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
            env,
            policy,
            candidate,
            cfg,
            grid,
            &decrease,
            &mut StdRng::seed_from_u64(cfg.seed ^ 0x5eed),
        );
        let cells_violating = violating.iter().filter(|&&b| b).count() as u64;
        Self {
            values,
            lie,
            v_margin,
            violating,
            cells_violating,
            lipschitz,
        }
    }
}

/// Stage 2: the sublevel components containing the equilibrium. A priority flood from
/// the equilibrium's cell gives, for every cell, the lowest level c at which it joins the
/// equilibrium's component of {V ≤ c}, up to the level at which that component first
/// takes in a cell on a face of D it must keep off.
struct Flood {
    eq_cell: Option<usize>,
    /// Cells in the order they join (by level), up to the first boundary cell.
    order: Vec<usize>,
    /// Per cell, the level at which it joins (∞ where the flood never got).
    join: Vec<f64>,
    /// The level at which the component reaches the boundary (∞ if it never does).
    boundary_level: f64,
    /// The faces the certified set keeps off, per axis.
    faces: Vec<bool>,
}

impl Flood {
    fn from_equilibrium(sp: &EnvSpec, cfg: &CertifyConfig, grid: &Grid, values: &[f64]) -> Self {
        let d = sp.state_dim;
        let n = grid.total;
        let mut scratch = vec![0usize; d];
        let eq_cell = grid.cell_of(&sp.equilibrium);
        let faces: Vec<bool> = (0..d).map(|k| has_faces(sp, cfg, k)).collect();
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
        }
        Self {
            eq_cell,
            order,
            join,
            boundary_level,
            faces,
        }
    }
}

/// A level that satisfies the grid conditions: the first `len` cells of the flood's
/// order are the set {V ≤ c2}, `c1` is the smallest admissible target level and
/// `largest` the volume of the largest violation component in the band.
#[derive(Clone, Copy)]
struct Feasible {
    len: usize,
    c1: f64,
    largest: f64,
}

/// Stage 3: the levels c1 < c2 for which V > 0 on B = {c1 ≤ V ≤ c2} and every violation
/// component in B has volume ≤ ε, with {V ≤ c1} inside the equilibrium's neighbourhood N
/// and {V ≤ c2} beyond it.
struct LevelSearch<'a> {
    grid: &'a Grid,
    cells: &'a CellConditions,
    flood: &'a Flood,
    epsilon: f64,
    /// Prefix lengths of the flood's order whose levels stay strictly below the boundary
    /// level.
    interior_len: usize,
    /// Per cell, whether its centre lies in N.
    in_n: Vec<bool>,
    /// The level at which the equilibrium's component first takes in a cell outside N.
    target_level: f64,
    /// The target set {V ≤ c1} can be no smaller than the grid resolves: it holds at
    /// least the equilibrium's cell and its neighbours.
    c1_floor: f64,
}

impl<'a> LevelSearch<'a> {
    fn new(
        sp: &EnvSpec,
        cfg: &CertifyConfig,
        grid: &'a Grid,
        cells: &'a CellConditions,
        flood: &'a Flood,
    ) -> Self {
        let d = sp.state_dim;
        let n = grid.total;
        let values = &cells.values;
        let domain_volume: f64 = sp.domain.iter().map(|r| r.1 - r.0).product();
        // Strict mode tolerates no violation component at all.
        let epsilon = match cfg.mode {
            Mode::Almost | Mode::Sound => cfg.epsilon_fraction * domain_volume,
            Mode::Strict => 0.0,
        };
        let (order, join) = (&flood.order, &flood.join);
        let interior_len = order.partition_point(|&i| join[i] < flood.boundary_level);
        // The target {V ≤ c1} must lie in the equilibrium's neighbourhood N (the box the
        // empirical region of attraction counts as converged): otherwise "reaches
        // {V ≤ c1}" says nothing about reaching the equilibrium, and a large c1 would
        // make the band B thin and the check trivial. c1 must stay below the level at
        // which the equilibrium's component first takes in a cell outside N.
        let in_n: Vec<bool> = {
            let mut x = vec![0.0; d];
            (0..n)
                .map(|i| {
                    grid.centre(i, &mut x);
                    in_target(sp, cfg, &mut x)
                })
                .collect()
        };
        let target_level = order
            .iter()
            .find(|&&i| !in_n[i])
            .map(|&i| join[i])
            .unwrap_or(flood.boundary_level);
        let mut scratch = vec![0usize; d];
        let c1_floor = flood
            .eq_cell
            .map(|e| {
                let mut m = values[e];
                grid.for_neighbours(e, &mut scratch, |j| m = m.max(values[j]));
                m.max(0.0)
            })
            .unwrap_or(0.0);
        Self {
            grid,
            cells,
            flood,
            epsilon,
            interior_len,
            in_n,
            target_level,
            c1_floor,
        }
    }

    /// For a candidate prefix (the component {V ≤ c2}), the smallest c1 such that V > 0
    /// on B = {c1 ≤ V ≤ c2} and every violation component in B has volume ≤ ε; and the
    /// volume of the largest violation component in B.
    fn min_c1(&self, len: usize) -> (f64, f64) {
        let grid = self.grid;
        let n = grid.total;
        let d = grid.n.len();
        let (values, violating) = (&self.cells.values, &self.cells.violating);
        let v_margin = &self.cells.v_margin;
        let cell_vol = grid.cell_volume();
        let cells = &self.flood.order[..len];
        let mut in_p = vec![false; 0];
        in_p.resize(n, false);
        let mut c1: f64 = self.c1_floor;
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
            if size as f64 * cell_vol > self.epsilon {
                c1 = c1.max(next_up(values[i]));
                break;
            }
            largest = largest.max(size);
        }
        (c1, largest as f64 * cell_vol)
    }

    /// The prefix of `len` cells, extended over ties to end at a level boundary, with its
    /// c1 and largest band component when the conditions hold.
    fn check(&self, len: usize) -> Option<Feasible> {
        let (order, join) = (&self.flood.order, &self.flood.join);
        let values = &self.cells.values;
        let c2 = join[order[len - 1]];
        let len = order[..self.interior_len].partition_point(|&i| join[i] <= c2);
        let (c1, largest) = self.min_c1(len);
        tracing::debug!(len, c2, c1, largest, "candidate level");
        // The certified set must reach beyond N (else it certifies nothing the target
        // does not already say), and hold cells of {V ≤ c1}.
        let ok = c1 < c2
            && c1 < self.target_level
            && c2 >= self.target_level
            && order[..len].iter().any(|&i| values[i] <= c1)
            // Below c1 the set may hold only cells of N: a pocket of low V elsewhere
            // would be a second target the band conditions never see.
            && order[..len].iter().all(|&i| values[i] >= c1 || self.in_n[i]);
        ok.then_some(Feasible { len, c1, largest })
    }

    /// The feasible levels, largest first: candidate c2 levels (prefixes of the flood's
    /// order) scanned coarsely, then refined below the largest coarse level that failed.
    /// Says in `reasons` why there is none.
    fn feasible(&self, reasons: &mut Vec<String>) -> Vec<Feasible> {
        let interior_len = self.interior_len;
        let mut feasible: Vec<Feasible> = Vec::new();
        if interior_len > 0 {
            let steps = 256.min(interior_len);
            let mut cands: Vec<usize> = (1..=steps).map(|k| k * interior_len / steps).collect();
            cands.dedup();
            let mut above: Option<usize> = None;
            for &len in cands.iter().rev() {
                match self.check(len) {
                    Some(f) if feasible.last().is_none_or(|l| l.len != f.len) => {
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
            if let (Some(&Feasible { len: lo, .. }), Some(hi)) = (feasible.first(), above) {
                let hi = hi.min(interior_len + 1);
                let mut refined: Vec<Feasible> = Vec::new();
                for k in (1..64).rev() {
                    let len = lo + (hi - lo) * k / 64;
                    if len > lo && len <= interior_len {
                        if let Some(f) = self.check(len) {
                            if f.len > lo && refined.last().is_none_or(|l| l.len != f.len) {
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
                    "no level c2 below the domain boundary (reached at V = {:.4}, {interior_len} cells below it) admits a c1 < c2 with V > 0 and violation components ≤ ε in between, {{V ≤ c1}} inside the equilibrium's neighbourhood N and {{V ≤ c2}} beyond it (N is left at V = {:.4})",
                    self.flood.boundary_level, self.target_level
                ));
            }
        } else if self.flood.eq_cell.is_some() {
            reasons.push(
                "the equilibrium's sublevel component touches the domain boundary at once".into(),
            );
        }
        feasible
    }
}

/// At most this many levels get a full Monte-Carlo run.
const MAX_MC_LEVELS: usize = 16;

/// Stage 4: from random states in {V < c2}, stay in {V ≤ c2} and reach {V ≤ c1}. The grid
/// conditions hold at cell centres only and the Almost Lyapunov theorem promises
/// invariance from {V < c2 − r(ε)} with an unknown r, so the check may fail at the
/// largest feasible level; then smaller feasible levels are tried (each at most 85 % of
/// the previous set's cells, at most [`MAX_MC_LEVELS`] of them).
struct MonteCarlo<'a> {
    env: &'a dyn Env,
    policy: &'a Policy,
    candidate: &'a dyn Candidate,
    cfg: &'a CertifyConfig,
    grid: &'a Grid,
    values: &'a [f64],
    flood: &'a Flood,
}

/// The level Monte-Carlo settled on (or the one reported when none passed).
struct McOutcome {
    best: Option<Feasible>,
    success: f64,
    trials: u64,
}

impl MonteCarlo<'_> {
    /// `trials` trajectories from the set of the first `len` cells below `l2`: the
    /// fraction that stays in {V ≤ l2} and reaches {V ≤ l1}, how many left, and how many
    /// stayed but never reached.
    fn run(
        &self,
        len: usize,
        l1: f64,
        l2: f64,
        trials: usize,
        rng: &mut StdRng,
    ) -> (f64, usize, usize) {
        let (grid, values, cfg) = (self.grid, self.values, self.cfg);
        let d = grid.n.len();
        let cells: Vec<usize> = self.flood.order[..len]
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
                if self.candidate.values(self.env, &x)[0] < l2 {
                    chosen.copy_from_slice(&x);
                    break;
                }
            }
            states.extend_from_slice(&chosen);
        }
        let mut ok = vec![true; trials];
        let mut reached = vec![false; trials];
        for _ in 0..=cfg.mc_horizon {
            let v = self.candidate.values(self.env, &states);
            for t in 0..trials {
                if v[t] > l2 || v[t].is_nan() {
                    ok[t] = false;
                }
                if v[t] <= l1 {
                    reached[t] = true;
                }
            }
            closed_loop_step(self.env, self.policy, &mut states);
        }
        let success = ok.iter().zip(&reached).filter(|(&a, &b)| a && b).count();
        let left = ok.iter().filter(|&&a| !a).count();
        let never = ok.iter().zip(&reached).filter(|(&a, &b)| a && !b).count();
        (success as f64 / trials.max(1) as f64, left, never)
    }

    /// The largest feasible level that passes, else the largest feasible level with the
    /// reason it failed in `reasons`.
    fn choose(
        &self,
        feasible: &[Feasible],
        rng: &mut StdRng,
        reasons: &mut Vec<String>,
    ) -> McOutcome {
        let cfg = self.cfg;
        let (order, join) = (&self.flood.order, &self.flood.join);
        let mut best: Option<Feasible> = None;
        let mut mc_success = 0.0;
        let mut mc_trials = 0u64;
        let mut mc_levels_tried = 0usize;
        let mut first_failure: Option<(Feasible, f64, usize, usize)> = None;
        let mut limit = usize::MAX;
        for &f in feasible {
            let Feasible { len, c1: l1, .. } = f;
            if len > limit {
                continue;
            }
            if mc_levels_tried == MAX_MC_LEVELS || cfg.mc_trials == 0 {
                break;
            }
            let l2 = join[order[len - 1]];
            // A cheap screen first: a level that fails 100 trials badly is not run in full.
            let screen = cfg.mc_trials.min(100);
            let (succ, left, never) = match self.run(len, l1, l2, screen, rng) {
                r if r.0 < cfg.mc_required - 0.05 && screen < cfg.mc_trials => (
                    r.0,
                    r.1 * cfg.mc_trials / screen,
                    r.2 * cfg.mc_trials / screen,
                ),
                _ => self.run(len, l1, l2, cfg.mc_trials, rng),
            };
            mc_levels_tried += 1;
            mc_trials = cfg.mc_trials as u64;
            if succ >= cfg.mc_required {
                best = Some(f);
                mc_success = succ;
                break;
            }
            first_failure.get_or_insert((f, succ, left, never));
            limit = len * 85 / 100;
        }
        if best.is_none() {
            if let Some((f, succ, left, never)) = first_failure {
                // Report the largest feasible level and why it failed.
                best = Some(f);
                mc_success = succ;
                reasons.push(format!(
                    "Monte-Carlo success {succ:.4} is below the required {:.4} at the largest feasible level (≈{left} trajectories left {{V ≤ c2}}, ≈{never} more stayed but never reached {{V ≤ c1}} in {} steps); {mc_levels_tried} levels tried, none passed",
                    cfg.mc_required, cfg.mc_horizon
                ));
            } else if let Some(&f) = feasible.first() {
                best = Some(f);
            }
        }
        McOutcome {
            best,
            success: mc_success,
            trials: mc_trials,
        }
    }
}

/// Stage 5: the certificate and the landscape from what the stages found.
#[allow(clippy::too_many_arguments)]
fn assemble(
    subject: &Subject,
    grid: &Grid,
    cells: CellConditions,
    flood: &Flood,
    mc: McOutcome,
    roa: f64,
    reasons: Vec<String>,
    epsilon: f64,
) -> (Certificate, Landscape) {
    let (sp, cfg) = (subject.spec, subject.cfg);
    let n = grid.total;
    let radius = grid.cell_radius();
    let (order, join) = (&flood.order, &flood.join);
    let CellConditions {
        values,
        lie,
        violating,
        cells_violating,
        lipschitz,
        ..
    } = cells;
    let mut certified = vec![false; n];
    let (mut levels, mut band_viol, mut largest) = (None, 0u64, 0.0);
    if let Some(Feasible {
        len,
        c1: l1,
        largest: lg,
    }) = mc.best
    {
        let l2 = join[order[len - 1]];
        for &i in &order[..len] {
            certified[i] = true;
            if violating[i] && values[i] >= l1 {
                band_viol += 1;
            }
        }
        levels = Some((l1, l2));
        largest = lg;
    }
    let cells_in_set = certified.iter().filter(|&&b| b).count() as u64;
    let assumptions = grid_assumptions(sp, cfg, n, radius, &lipschitz, &flood.faces);
    let findings = Findings {
        method: "grid",
        grid: cfg.grid.iter().map(|&k| k as u64).collect(),
        epsilon,
        levels,
        cells_total: n as u64,
        cells_violating,
        cells_in_set,
        violations_in_band: band_viol,
        largest_violation_component_volume: largest,
        empirical_roa_fraction: roa,
        mc_trials: mc.trials,
        mc_success_fraction: mc.success,
        reasons,
        assumptions,
        lipschitz: Some(lipschitz),
        sampling: None,
    };
    // Nothing is certified by a certificate that does not validate.
    if !findings.validated() {
        certified.iter_mut().for_each(|c| *c = false);
    }
    let cert = subject.certificate(findings);
    let landscape = Landscape {
        grid: cfg.grid.clone(),
        domain: sp.domain.clone(),
        values,
        lie,
        violating,
        certified,
        c1: cert.c1,
        c2: cert.c2,
        kind: LandscapeKind::Certified,
    };
    (cert, landscape)
}

/// What a grid certificate rests on.
fn grid_assumptions(
    sp: &EnvSpec,
    cfg: &CertifyConfig,
    n: usize,
    radius: f64,
    lipschitz: &LipschitzReport,
    faces: &[bool],
) -> Vec<String> {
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
    a.push(format!(
        "the discretised Lie derivative (V(x') − V(x))/Δt with Δt = {} stands for the continuous one",
        sp.dt
    ));
    a.push(format!(
        "the closed loop is the policy mean with actions clipped to [{:?}, {:?}]",
        sp.action_low, sp.action_high
    ));
    a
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
