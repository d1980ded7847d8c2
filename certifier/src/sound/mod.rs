//! Sound certification: a proof, over the whole continuum, that a sublevel set of the
//! candidate is a region of attraction of the closed loop as simulated.
//!
//! The stages, each its own module:
//! 1. [`bounds`]: rigorous enclosures (f64 intervals with outward rounding, mean-value
//!    form with interval slopes) of the policy, the environment's step with its clips,
//!    and the candidate V, for batches of boxes.
//! 2. [`local`]: a contraction ellipsoid E around the closed loop's fixed point near the
//!    equilibrium (local exponential stability, proven on E's boxes); then (2b)
//!    [`basin`]: when V's minimum near x* lies outside E, the larger ellipsoid T ⊇ E of
//!    E's own quadratic, proven by boxes to fall every step on T \ E. The stages below
//!    then read T for E.
//! 3. The level search here: a dyadic branch-and-bound paving of D. For the level c2 it
//!    settles on, every leaf of the equilibrium's component of {leaves with V_lo ≤ c2}
//!    that is not inside E has W = V − v_offset ≥ 0 and W(F(x)) < (1 − aΔt)·W(x) on the
//!    whole box, and F(box) meets no leaf of another component and does not leave D.
//!    Then (3b) [`reach`]: the backward-reachability extension R, cells of a uniform
//!    grid whose enclosure of F meets only S's proven boxes or cells accepted before.
//! 4. [`fixed`]: every fixed point of the closed loop in D, isolated in boxes.
//! 5. [`topology`]: components, holes and Euler characteristic of the certified boxes.
//!
//! What follows from 2–3: every trajectory from S = {x in those leaves : V(x) ≤ c2}
//! stays in S, W decays at rate a until the trajectory enters E, and inside E it
//! converges exponentially. From 3b: every trajectory from R is in S after at most its
//! cell's rank of steps, so S ∪ R is forward invariant and in x*'s region of
//! attraction. The certified volume is the volume of the leaves on which V ≤ c2 is
//! proven plus that of R's cells, nothing else.

// Loops over state axes index several parallel arrays at once; comparisons are written
// so that a NaN bound fails them (proves nothing).
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

pub mod basin;
pub mod bounds;
pub mod fixed;
pub mod funnel;
pub mod local;
pub mod paving;
pub mod reach;
pub mod topology;

use crate::candidates::Candidate;
use crate::cells::evaluate_cells;
use crate::certificate::{Findings, Subject};
use crate::closed_loop::{closed_loop_step, empirical_roa};
use crate::config::CertifyConfig;
use crate::landscape::{Landscape, LandscapeKind};
use anyhow::{bail, Result};
use bounds::ClosedLoopBound;
use envs::interval::{Iv, Tv, MAX_DIM};
use envs::Env;
use nn::Policy;
use paving::{BoxBounds, Cells, Evaluator, Geometry, Index};
use proto::status::{Certificate, Counterexample, FixedPoint, SoundReport};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Where a stage of the proof must stop: its wall-time limit, or the proof's
/// cancellation ([`CertifyConfig::cancel`]). A stage that stops proves less, never
/// more: what it has not decided is not accepted.
#[derive(Clone, Copy)]
pub struct Deadline<'a> {
    at: Instant,
    cfg: &'a CertifyConfig,
}

impl<'a> Deadline<'a> {
    /// At `at`, or sooner if `cfg`'s proof is cancelled.
    pub fn at(at: Instant, cfg: &'a CertifyConfig) -> Self {
        Self { at, cfg }
    }

    /// `limit_s` seconds from now, or sooner if `cfg`'s proof is cancelled.
    pub fn after(limit_s: f64, cfg: &'a CertifyConfig) -> Self {
        Self::at(Instant::now() + Duration::from_secs_f64(limit_s), cfg)
    }

    pub fn passed(&self) -> bool {
        Instant::now() > self.at || self.cfg.cancelled()
    }
}

/// What the level search found.
struct LevelSearch {
    leaves: Vec<Cells>,
    bounds: Vec<BoxBounds>,
    exempt: Vec<bool>,
    /// Per leaf, its rank in the funnel into E (0: not in it).
    funnel: Vec<u32>,
    join: Vec<f64>,
    c2: f64,
    evaluated: u64,
    splits: u64,
    limited_by: String,
    /// V's lower bound over the box that stopped the search, when what stopped it was
    /// only that V may fall below the offset there (W ≥ 0 unproven): a search with a
    /// lower offset may get past it.
    below_offset: Option<f64>,
}

/// The grid flood of the fast (deployed, f32) landscape: the level at which the first
/// cell whose centre violates the decrease condition joins the equilibrium's component.
/// Only a starting point for the search, which can only go down from it.
fn heuristic_start_level(
    sp: &envs::EnvSpec,
    grid: &[usize],
    values: &[f64],
    decrease: &[f64],
    skip: &dyn Fn(&[f64]) -> bool,
) -> f64 {
    use std::collections::BinaryHeap;
    let d = sp.state_dim;
    let total: usize = grid.iter().product();
    let mut strides = vec![1usize; d];
    for i in (0..d.saturating_sub(1)).rev() {
        strides[i] = strides[i + 1] * grid[i + 1];
    }
    let centre = |idx: usize| -> Vec<f64> {
        (0..d)
            .map(|k| {
                let i = idx / strides[k] % grid[k];
                let (lo, hi) = sp.domain[k];
                lo + (i as f64 + 0.5) * (hi - lo) / grid[k] as f64
            })
            .collect()
    };
    let cell_of = |x: &[f64]| -> usize {
        (0..d)
            .map(|k| {
                let (lo, hi) = sp.domain[k];
                let i = ((x[k] - lo) / (hi - lo) * grid[k] as f64).floor() as isize;
                i.clamp(0, grid[k] as isize - 1) as usize * strides[k]
            })
            .sum()
    };
    let start = cell_of(&sp.equilibrium);
    let mut done = vec![false; total];
    let mut heap = BinaryHeap::new();
    heap.push(HeapLevel(values[start], start));
    while let Some(HeapLevel(l, i)) = heap.pop() {
        if done[i] {
            continue;
        }
        done[i] = true;
        if !(decrease[i] < 0.0) && !skip(&centre(i)) {
            return l;
        }
        // Neighbours (3^d − 1), periodic axes wrap.
        for c in 0..3usize.pow(d as u32) {
            let mut rem = c;
            let mut j = 0isize;
            let mut ok = true;
            for k in 0..d {
                let off = (rem % 3) as isize - 1;
                rem /= 3;
                let mut ik = (i / strides[k] % grid[k]) as isize + off;
                if sp.periodic[k] {
                    ik = ik.rem_euclid(grid[k] as isize);
                } else if ik < 0 || ik >= grid[k] as isize {
                    ok = false;
                    break;
                }
                j += ik * strides[k] as isize;
            }
            let j = j as usize;
            if ok && !done[j] {
                heap.push(HeapLevel(l.max(values[j]), j));
            }
        }
    }
    f64::INFINITY
}

#[derive(PartialEq)]
struct HeapLevel(f64, usize);
impl Eq for HeapLevel {}
impl PartialOrd for HeapLevel {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for HeapLevel {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}

fn vlo(b: &BoxBounds) -> f64 {
    if b.v.lo.is_nan() {
        f64::NEG_INFINITY
    } else {
        b.v.lo
    }
}

/// Undecided boxes split per round, at least, when they are split lowest-joining first.
const LOWEST_FIRST_MIN: usize = 4096;

/// Level searches run again with a lower offset after one stopped only because V may
/// fall below the offset (see the caller), at most, within the time limit.
const OFFSET_RETRIES: usize = 3;

/// The offset for a search again after one stopped at a box where V may fall below
/// `v_offset` (V ≥ `v_box` there): below the box, by the same rule as the first offset
/// (most of the way from `floor`, V's lower bound over the target, to the least V seen
/// outside it), or, where V dips below `floor` too, a tenth of the miss below the box.
fn lowered_offset(v_offset: f64, floor: f64, v_box: f64) -> f64 {
    if v_box > floor {
        basin::offset_toward(floor, v_box)
    } else {
        v_box - 0.1 * (v_offset - v_box)
    }
}

/// The branch-and-bound level search (stage 3).
#[allow(clippy::too_many_arguments)]
fn level_search(
    geo: &Geometry,
    ev: &Evaluator,
    cfg: &CertifyConfig,
    ellipsoid: &local::Ellipsoid,
    v_offset: f64,
    start_level: f64,
    faces: &[bool],
    deadline: Deadline,
    funnel_refine: bool,
) -> LevelSearch {
    let d = geo.d;
    let n0 = cfg.sound_initial as u32;
    let step = geo.n / n0;
    let mut leaves = Vec::new();
    for idx in 0..(n0 as usize).pow(d as u32) {
        let mut c = Cells {
            lo: [0; MAX_DIM],
            hi: [0; MAX_DIM],
        };
        let mut rem = idx;
        for k in (0..d).rev() {
            let i = (rem % n0 as usize) as u32;
            rem /= n0 as usize;
            c.lo[k] = i * step;
            c.hi[k] = (i + 1) * step;
        }
        leaves.push(c);
    }
    let boxes: Vec<_> = leaves.iter().map(|c| geo.real(c)).collect();
    let mut bounds = ev.evaluate(&boxes);
    let mut evaluated = leaves.len() as u64;
    let mut splits = 0u64;
    let mut c2 = start_level;
    let mut limited_by = format!(
        "the first grid cell whose centre violates the decrease condition joins the equilibrium's component at V = {start_level:.6}"
    );
    let mut below_offset = None;
    let domain = &ev.domain;
    let is_exempt = |c: &Cells| {
        let (lo, hi) = geo.real(c);
        ellipsoid.contains_box(&lo, &hi)
    };
    let good = |b: &BoxBounds, exempt: bool| -> bool {
        exempt
            || b.g_hi - ev_a_offset(ev, v_offset) < 0.0
                && b.v.lo >= v_offset
                && (0..d)
                    .all(|k| !faces[k] || (b.f[k].lo >= domain[k].0 && b.f[k].hi <= domain[k].1))
    };
    let splittable = |c: &Cells| (0..d).any(|k| c.hi[k] - c.lo[k] > 1);
    let start_leaves = |leaves: &[Cells]| -> Vec<usize> {
        leaves
            .iter()
            .enumerate()
            .filter(|(_, c)| {
                let (lo, hi) = geo.real(c);
                (0..d).all(|k| lo[k] <= ellipsoid.centre[k] && ellipsoid.centre[k] <= hi[k])
            })
            .map(|(i, _)| i)
            .collect()
    };
    let mut exempt: Vec<bool> = leaves.iter().map(is_exempt).collect();
    let (funnel_lo, funnel_hi) = funnel::region(ellipsoid, funnel::FUNNEL_REACH);
    let (inner_lo, inner_hi) = funnel::region(ellipsoid, funnel::FUNNEL_REFINE);
    // The search's result, from wherever it ends.
    macro_rules! finish {
        ($join:expr, $funnel:expr) => {
            LevelSearch {
                leaves,
                bounds,
                exempt,
                funnel: $funnel,
                join: $join,
                c2,
                evaluated,
                splits,
                limited_by,
                below_offset,
            }
        };
    }
    // V_lo of every leaf, the levels at which leaves join the equilibrium's component,
    // and the index of the leaves: recomputed only after a split (lowering c2 changes
    // none of them).
    let mut cache: Option<(Vec<f64>, Vec<f64>, Index)> = None;
    loop {
        if cache.is_none() {
            let levels: Vec<f64> = bounds.iter().map(vlo).collect();
            let join = paving::join_levels(geo, &leaves, &levels, &start_leaves(&leaves));
            cache = Some((levels, join, Index::build(geo, &leaves)));
        }
        let (levels, join, index) = cache.as_ref().expect("just filled");
        let out_of_budget = evaluated >= cfg.sound_max_boxes || deadline.passed();
        // Near E, leaves proven to fall into E (stage 3a) count as proven.
        let in_s = |i: usize| join[i] <= c2 && bounds[i].v.hi <= c2;
        let funnel = funnel::ranks(
            geo, &leaves, &bounds, &exempt, &in_s, index, ellipsoid, faces, domain,
        );
        // Leaves of the component at c2 that are not proven yet.
        let undecided: Vec<usize> = (0..leaves.len())
            .filter(|&i| join[i] <= c2 && !good(&bounds[i], exempt[i]) && funnel[i] == 0)
            .collect();
        let to_split: Vec<usize> = if out_of_budget {
            Vec::new()
        } else {
            let all: Vec<usize> = undecided
                .iter()
                .copied()
                .filter(|&i| splittable(&leaves[i]))
                .collect();
            // Next to E first: there the funnel needs boxes a fraction of E's size, and
            // every level c2 the search could settle on needs them decided, while the
            // budget spent far out only matters if they are.
            let near: Vec<usize> = all
                .iter()
                .copied()
                .filter(|&i| {
                    let (lo, hi) = geo.real(&leaves[i]);
                    (0..d).all(|k| funnel_lo[k] <= hi[k] && lo[k] <= funnel_hi[k])
                })
                .collect();
            if !funnel_refine {
                // With T as the target every level the search could settle on is
                // above V's maximum over T, and the boxes that join lowest decide
                // whether any is provable: they get the budget first, half of the
                // undecided ones per round (a quarter cost the car twice the rounds,
                // each of which redoes the join levels, the index and the funnel).
                let mut all = all;
                all.sort_by(|&a, &b| join[a].total_cmp(&join[b]));
                all.truncate((all.len() / 2).max(LOWEST_FIRST_MIN).min(all.len()));
                all
            } else if near.is_empty() {
                all
            } else {
                // The funnel's way into E: boxes just outside E that are proven (or
                // undecided) but not in the funnel block every funnel box whose
                // enclosure meets them, so they are cut until they join it.
                let mut near = near;
                near.extend((0..leaves.len()).filter(|&i| {
                    let (lo, hi) = geo.real(&leaves[i]);
                    join[i] <= c2
                        && !exempt[i]
                        && funnel[i] == 0
                        && splittable(&leaves[i])
                        && (0..d).all(|k| inner_lo[k] <= hi[k] && lo[k] <= inner_hi[k])
                }));
                near.sort_unstable();
                near.dedup();
                near
            }
        };
        if !to_split.is_empty() {
            split_leaves(
                geo,
                ev,
                &to_split,
                &mut leaves,
                &mut bounds,
                &mut exempt,
                &is_exempt,
            );
            evaluated += 2 * to_split.len() as u64;
            splits += to_split.len() as u64;
            cache = None;
            continue;
        }
        if let Some(&worst) = undecided
            .iter()
            .min_by(|&&a, &&b| join[a].total_cmp(&join[b]))
        {
            // Lower c2 below the first unprovable leaf.
            let (lo, hi) = geo.real(&leaves[worst]);
            let b = &bounds[worst];
            below_offset = None;
            let why = if b.g_centre_lo - ev_a_offset(ev, v_offset) >= 0.0 {
                "the decrease condition is violated at its centre (a counterexample)"
            } else if out_of_budget && splittable(&leaves[worst]) {
                "the box budget or time limit was reached before it was decided"
            } else if b.v.lo < v_offset {
                below_offset = Some(b.v.lo);
                "V may fall below the offset there"
            } else if b.g_hi - ev_a_offset(ev, v_offset) < 0.0 {
                "one step from it may leave D across a face the dynamics can cross"
            } else {
                "the condition could not be decided at the minimum box width"
            };
            limited_by = format!(
                "c2 stops below the box [{}] (joins the equilibrium's component at V = {:.6}; there V ∈ [{:.6}, {:.6}], the decrease function of W is at most {:.3e} over the box and at least {:.3e} at its centre): {why}",
                fmt_box(&lo, &hi),
                join[worst],
                b.v.lo,
                b.v.hi,
                b.g_hi - ev_a_offset(ev, v_offset),
                b.g_centre_lo - ev_a_offset(ev, v_offset),
            );
            c2 = join[worst].next_down();
            if !(c2 > ellipsoid.v.hi) {
                return finish!(join.clone(), funnel);
            }
            continue;
        }
        // Jumps: F(box) must meet no leaf with V_lo ≤ c2 outside the component.
        if out_of_budget {
            // No leaf will be split again, so join is final and the highest level
            // without a jump follows in one pass: leaf i (in the component from
            // join[i]) jumps into leaf j (foreign while V_lo(j) ≤ c2 < join[j]) exactly
            // for c2 in [max(V_lo(j), join[i]), join[j]). Lowering c2 one jumping leaf
            // at a time instead rescans every leaf per step (minutes on the car).
            let mut blocks: Vec<(f64, f64, usize)> = Vec::new();
            for i in 0..leaves.len() {
                if join[i] > c2 || exempt[i] || funnel[i] > 0 {
                    continue;
                }
                let ranges: Vec<(i64, i64)> =
                    (0..d).map(|k| geo.cell_range(k, bounds[i].f[k])).collect();
                index.visit(geo, &ranges, |j| {
                    let j = j as usize;
                    let a = levels[j].max(join[i]);
                    if a < join[j] && a <= c2 {
                        blocks.push((a, join[j], i));
                    }
                });
            }
            blocks.sort_by(|x, y| y.0.total_cmp(&x.0));
            let mut blocker = None;
            for &(a, b, i) in &blocks {
                if a <= c2 && c2 < b {
                    c2 = a.next_down();
                    blocker = Some((i, a));
                }
            }
            if let Some((i, a)) = blocker {
                let (lo, hi) = geo.real(&leaves[i]);
                below_offset = None;
                limited_by = format!(
                    "c2 stops below the box [{}] (V = {a:.6}): one step from it may land in another component of the sublevel set (box budget or time limit reached, so it was not split further)",
                    fmt_box(&lo, &hi),
                );
                // The funnel holds only leaves wholly in S: if the lower c2 cuts one
                // off, the funnel and what it proves are taken again at that level.
                let still_in_s = (0..leaves.len())
                    .filter(|&i| funnel[i] > 0)
                    .all(|i| join[i] <= c2 && bounds[i].v.hi <= c2);
                if !(c2 > ellipsoid.v.hi) || still_in_s {
                    return finish!(join.clone(), funnel);
                }
                continue;
            }
        }
        let foreign = |j: usize| levels[j] <= c2 && join[j] > c2;
        let mut jumping: Vec<usize> = Vec::new();
        for i in 0..leaves.len() {
            if join[i] > c2 || exempt[i] || funnel[i] > 0 {
                continue;
            }
            let ranges: Vec<(i64, i64)> =
                (0..d).map(|k| geo.cell_range(k, bounds[i].f[k])).collect();
            let mut hit = false;
            index.visit(geo, &ranges, |j| hit |= foreign(j as usize));
            if hit {
                jumping.push(i);
            }
        }
        if jumping.is_empty() {
            if c2 == f64::INFINITY {
                // Nothing limited the level: every leaf is in S. V's largest bound over
                // them names the same set with a finite level (an infinite one would
                // not survive JSON).
                let top = (0..leaves.len())
                    .filter(|&i| join[i] <= c2)
                    .map(|i| bounds[i].v.hi)
                    .fold(f64::NEG_INFINITY, f64::max);
                c2 = if top.is_finite() { top } else { f64::MAX };
                below_offset = None;
                limited_by = format!(
                    "nothing: every box of D is proven, and c2 = {c2:.6} is V's largest bound over them"
                );
            }
            return finish!(join.clone(), funnel);
        }
        let splittable_jumps: Vec<usize> = if out_of_budget {
            Vec::new()
        } else {
            jumping
                .iter()
                .copied()
                .filter(|&i| splittable(&leaves[i]))
                .collect()
        };
        if !splittable_jumps.is_empty() {
            // Splitting the foreign leaves too sharpens which of them V really puts low.
            let mut all = splittable_jumps.clone();
            for &i in &splittable_jumps {
                let ranges: Vec<(i64, i64)> =
                    (0..d).map(|k| geo.cell_range(k, bounds[i].f[k])).collect();
                index.visit(geo, &ranges, |j| {
                    let j = j as usize;
                    if foreign(j) && splittable(&leaves[j]) {
                        all.push(j);
                    }
                });
            }
            all.sort_unstable();
            all.dedup();
            split_leaves(
                geo,
                ev,
                &all,
                &mut leaves,
                &mut bounds,
                &mut exempt,
                &is_exempt,
            );
            evaluated += 2 * all.len() as u64;
            splits += all.len() as u64;
            cache = None;
            continue;
        }
        let worst = *jumping
            .iter()
            .min_by(|&&a, &&b| join[a].total_cmp(&join[b]))
            .expect("non-empty");
        let (lo, hi) = geo.real(&leaves[worst]);
        below_offset = None;
        limited_by = format!(
            "c2 stops below the box [{}] (V = {:.6}): one step from it may land in another component of the sublevel set",
            fmt_box(&lo, &hi),
            join[worst]
        );
        c2 = join[worst].next_down();
        if !(c2 > ellipsoid.v.hi) {
            return finish!(join.clone(), funnel);
        }
    }
}

/// aΔt·v_offset: the decrease function of W = V − v_offset is G − aΔt·v_offset.
fn ev_a_offset(ev: &Evaluator, v_offset: f64) -> f64 {
    (1.0 - ev.contraction) * v_offset
}

fn fmt_box(lo: &[f64], hi: &[f64]) -> String {
    lo.iter()
        .zip(hi)
        .map(|(a, b)| format!("{a:.4}, {b:.4}"))
        .collect::<Vec<_>>()
        .join(" × ")
}

/// Replaces each listed leaf by its two halves along its split axis and evaluates them.
fn split_leaves(
    geo: &Geometry,
    ev: &Evaluator,
    which: &[usize],
    leaves: &mut Vec<Cells>,
    bounds: &mut Vec<BoxBounds>,
    exempt: &mut Vec<bool>,
    is_exempt: &dyn Fn(&Cells) -> bool,
) {
    let d = geo.d;
    let mut children = Vec::with_capacity(2 * which.len());
    for &i in which {
        let c = leaves[i];
        let preferred = bounds[i].split;
        // The preferred axis if it can still be halved, else the widest that can.
        let k = if c.hi[preferred] - c.lo[preferred] > 1 {
            preferred
        } else {
            (0..d)
                .max_by_key(|&k| c.hi[k] - c.lo[k])
                .expect("at least one axis")
        };
        let mid = (c.lo[k] + c.hi[k]) / 2;
        let (mut a, mut b) = (c, c);
        a.hi[k] = mid;
        b.lo[k] = mid;
        children.push((i, a, b));
    }
    let boxes: Vec<_> = children
        .iter()
        .flat_map(|(_, a, b)| [geo.real(a), geo.real(b)])
        .collect();
    let evs = ev.evaluate(&boxes);
    for (n, (i, a, b)) in children.into_iter().enumerate() {
        leaves[i] = a;
        bounds[i] = evs[2 * n];
        exempt[i] = is_exempt(&a);
        leaves.push(b);
        bounds.push(evs[2 * n + 1]);
        exempt.push(is_exempt(&b));
    }
}

/// Clopper–Pearson lower bound on a success probability from `k` of `n`, one-sided at
/// confidence `conf`.
pub fn clopper_pearson_lower(k: u64, n: u64, conf: f64) -> f64 {
    if n == 0 || k == 0 {
        return 0.0;
    }
    let alpha = 1.0 - conf;
    if k == n {
        return alpha.powf(1.0 / n as f64);
    }
    // P(X ≥ k | p) is increasing in p; find p with P = α by bisection.
    let tail = |p: f64| -> f64 {
        let (lp, lq) = (p.ln(), (1.0 - p).ln());
        let mut lc = ln_choose(n, k);
        let mut s = 0.0;
        for j in k..=n {
            s += (lc + j as f64 * lp + (n - j) as f64 * lq).exp();
            lc += ((n - j) as f64).ln() - ((j + 1) as f64).ln();
        }
        s
    };
    let (mut lo, mut hi) = (0.0f64, k as f64 / n as f64);
    for _ in 0..100 {
        let m = 0.5 * (lo + hi);
        if tail(m) < alpha {
            lo = m;
        } else {
            hi = m;
        }
    }
    lo
}

fn ln_choose(n: u64, k: u64) -> f64 {
    let lg = |x: u64| (1..=x).map(|i| (i as f64).ln()).sum::<f64>();
    lg(n) - lg(k) - lg(n - k)
}

/// Sound certification of `candidate` for the closed loop of `policy` on `env`.
pub fn certify_sound(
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
    if d > MAX_DIM {
        bail!(
            "sound mode handles at most {MAX_DIM} state dimensions, {} has {d}",
            sp.id
        );
    }
    let cl = ClosedLoopBound::new(env.as_ref(), policy)?;
    {
        let probe = Tv::box_coordinates(&sp.equilibrium, &sp.equilibrium);
        if candidate.enclose(env.as_ref(), &probe, 1, d).is_none() {
            bail!(
                "candidate {} has no interval extension, so it cannot be certified in sound mode (use --cert-mode almost or strict)",
                candidate.name()
            );
        }
    }
    let dt = sp.dt;
    let contraction = 1.0 - cfg.rate_a * dt;
    let faces: Vec<bool> = (0..d)
        .map(|k| !(sp.periodic[k] || sp.invariant[k]))
        .collect();
    let domain_volume: f64 = sp.domain.iter().map(|r| r.1 - r.0).product();
    let levels = cfg.sound_initial.trailing_zeros() + cfg.sound_max_depth;
    let geo = Geometry::new(&sp.domain, &sp.periodic, levels);
    let ev = Evaluator {
        env: env.as_ref(),
        closed_loop: ClosedLoopBound::new(env.as_ref(), policy)?,
        candidate,
        contraction,
        invariant: sp.invariant.clone(),
        domain: sp.domain.clone(),
    };
    let mut reasons = Vec::new();

    // The fast landscape (deployed f32 arithmetic, cell centres): pictures, and where
    // the level search starts.
    let (values, lie) = evaluate_cells(env.as_ref(), policy, candidate, &cfg.grid);
    let decrease: Vec<f64> = values
        .iter()
        .zip(&lie)
        .map(|(v, l)| l * dt + (1.0 - contraction) * v)
        .collect();

    // Stage 2: local stability.
    let search_started = Instant::now();
    let ellipsoid = local::contraction_ellipsoid(env.as_ref(), &cl, candidate);
    // Stage 2b: where V's minimum near x* lies outside E, the quadratic basin T ⊇ E.
    let basin_started = Instant::now();
    let mut basin_failed = None;
    let basin = match &ellipsoid {
        Ok(e) => basin::quadratic_basin(env.as_ref(), policy, candidate, e, contraction)
            .unwrap_or_else(|why| {
                basin_failed = Some(why);
                None
            }),
        Err(_) => None,
    };
    if let Some(b) = &basin {
        tracing::info!(
            radius = b.set.radius,
            boxes = b.proven_boxes,
            max_steps = b.max_steps,
            v_minimum_radius = b.v_minimum_radius,
            violation_radius = b.violation_radius,
            limited_by = %b.limited_by,
            seconds = basin_started.elapsed().as_secs_f64(),
            "quadratic basin T around E"
        );
    }
    // What the level search works outside of: T where it was needed, else E.
    let target: Result<&local::Ellipsoid, String> = match (&basin, &ellipsoid) {
        (Some(b), _) => Ok(&b.set),
        (None, Ok(e)) => Ok(e),
        (None, Err(why)) => Err(why.clone()),
    };
    let target_name = if basin.is_some() { "T" } else { "E" };
    let deadline = Deadline::at(
        started + Duration::from_secs_f64(cfg.sound_time_limit_s),
        cfg,
    );
    let (search, v_offset) = match &target {
        Ok(e) => {
            // With T, an offset nearer V's least value outside it (see level_offset).
            let mut v_offset = basin.as_ref().map_or(e.v.lo, |b| b.level_offset());
            let skip = |x: &[f64]| e.contains_box(x, x);
            let start = heuristic_start_level(&sp, &cfg.grid, &values, &decrease, &skip);
            let search = |v_offset: f64| {
                level_search(
                    &geo,
                    &ev,
                    cfg,
                    e,
                    v_offset,
                    start,
                    &faces,
                    deadline,
                    // Cutting every box next to E for the funnel's sake is moot when
                    // T, which holds E with room to spare, is the target.
                    basin.is_none(),
                )
            };
            let mut s = search(v_offset);
            // The offset is chosen from samples, and a box outside the target may hold
            // lower values of V than any sample did (the car's seed 4: V 0.083 where the
            // offset was 0.094, with V falling fast). W ≥ 0 is checked box by box, so
            // a search that stopped only there is run again below that box's V: every
            // search is a whole proof, whichever offset it used.
            let mut retries = 0;
            while s.c2 <= e.v.hi && retries < OFFSET_RETRIES && !deadline.passed() {
                let Some(v_box) = s.below_offset else { break };
                let lower = lowered_offset(v_offset, e.v.lo, v_box);
                tracing::info!(
                    v_offset,
                    v_box,
                    lower,
                    "the level search stopped where V may fall below its offset; searching again with a lower one"
                );
                v_offset = lower;
                s = search(v_offset);
                retries += 1;
            }
            (Some(s), v_offset)
        }
        Err(why) => {
            reasons.push(format!("local stability not proven: {why}"));
            (None, f64::NAN)
        }
    };
    let search_s = search_started.elapsed().as_secs_f64();
    cfg.check_cancelled("the level search")?;

    // What the search proved.
    let mut certified_leaves: Vec<Cells> = Vec::new();
    let mut certified_volume = 0.0;
    let mut c2 = None;
    let mut counterexamples: Vec<Counterexample> = Vec::new();
    let mut c1 = None;
    if let (Some(s), Ok(e)) = (&search, &target) {
        if s.c2 > e.v.hi {
            c2 = Some(s.c2);
            for i in 0..s.leaves.len() {
                if s.join[i] <= s.c2 && s.bounds[i].v.hi <= s.c2 {
                    certified_leaves.push(s.leaves[i]);
                    certified_volume += geo.volume(&s.leaves[i]);
                }
            }
            // T = {V ≤ c1} ∩ S lies in E: c1 below V_lo of every non-exempt leaf of S.
            let t = (0..s.leaves.len())
                .filter(|&i| s.join[i] <= s.c2 && !s.exempt[i])
                .map(|i| s.bounds[i].v.lo)
                .fold(f64::INFINITY, f64::min);
            c1 = Some(t.min(s.c2).next_down());
        } else {
            let set = if basin.is_some() {
                "the quadratic basin T"
            } else {
                "the local-stability ellipsoid E"
            };
            reasons.push(format!(
                "no level c2 above V's maximum on {set} ({:.6}) could be proven: {}",
                e.v.hi, s.limited_by
            ));
            if let Some(why) = &basin_failed {
                reasons.push(format!("no quadratic basin T around E was proven: {why}"));
            }
        }
        // Counterexamples: proven violations at box centres, lowest V first.
        let off = (1.0 - contraction) * v_offset;
        let mut cx: Vec<(f64, usize)> = (0..s.leaves.len())
            .filter(|&i| !s.exempt[i] && s.bounds[i].g_centre_lo - off >= 0.0)
            .map(|i| (s.bounds[i].v_centre, i))
            .collect();
        cx.sort_by(|a, b| a.0.total_cmp(&b.0));
        for &(v, i) in cx.iter().take(cfg.sound_max_counterexamples) {
            let (lo, hi) = geo.real(&s.leaves[i]);
            counterexamples.push(Counterexample {
                state: lo.iter().zip(&hi).map(|(a, b)| 0.5 * (a + b)).collect(),
                v,
                g: s.bounds[i].g_centre_lo - off,
            });
        }
    }

    // Stage 3b: beyond S, the cells whose every trajectory is proven to enter S.
    let extension = match (&search, c2) {
        (Some(s), Some(c2v)) if cfg.sound_extension_cells > 0 => {
            let fine = ((cfg.sound_extension_cells.max(1) as f64).log2() / d as f64).floor() as u32;
            let coarse = fine.saturating_sub(2).max(1);
            let flags: Vec<bool> = (0..s.leaves.len())
                .map(|i| s.join[i] <= c2v && s.bounds[i].v.hi <= c2v)
                .collect();
            let ext_deadline = Deadline::after(cfg.sound_time_limit_s, cfg);
            let ext = reach::extend(
                &geo,
                &ev,
                &faces,
                &certified_leaves,
                coarse,
                fine,
                ext_deadline,
            );
            let (parts, pflags) = reach::union_partition(&geo, &s.leaves, &flags, &ext);
            tracing::info!(
                accepted = ext.cells.len(),
                per_axis = ext.per_axis,
                max_steps = ext.max_steps(),
                seconds = ext.seconds,
                "backward-reachability extension"
            );
            Some((ext, parts, pflags))
        }
        _ => None,
    };
    cfg.check_cancelled("the backward-reachability extension")?;
    let sublevel_volume = certified_volume;
    // Steps after which a Monte-Carlo trajectory from each certified box must be in S.
    let mut enter_within: Vec<usize> = vec![0; certified_leaves.len()];
    if let Some((ext, parts, pflags)) = &extension {
        certified_leaves.clear();
        enter_within.clear();
        let max_steps = ext.max_steps() as usize;
        for (c, p) in parts.iter().zip(pflags) {
            match p {
                reach::Part::Sublevel => enter_within.push(0),
                reach::Part::Reach => enter_within.push(max_steps),
                reach::Part::Outside => continue,
            }
            certified_leaves.push(*c);
        }
        certified_volume = certified_leaves.iter().map(|c| geo.volume(c)).sum();
    }

    // Stage 4: fixed points.
    let fp_started = Instant::now();
    let (fps, fp_evaluated, fp_complete) =
        fixed::find_fixed_points(&cl, &geo, cfg.sound_initial as u32, cfg.sound_max_boxes);
    let fixed_point_s = fp_started.elapsed().as_secs_f64();
    if !fp_complete {
        reasons.push(
            "the fixed-point search ran out of its box budget: the list may be incomplete".into(),
        );
    }
    let index = search.as_ref().map(|s| Index::build(&geo, &s.leaves));
    // Whether a fixed point lies in S: V ≤ c2 possible over its (tight) box, and its
    // estimate inside a leaf of the component; and, a contradiction with the proof, a
    // non-equilibrium one inside a leaf on which V ≤ c2 is proven.
    let leaf_with = |x: &[f64], proven: bool| -> bool {
        match (&search, &index, c2) {
            (Some(s), Some(index), Some(c2)) => {
                let ranges: Vec<(i64, i64)> =
                    (0..d).map(|k| geo.cell_range(k, Iv::point(x[k]))).collect();
                let mut hit = false;
                index.visit(&geo, &ranges, |j| {
                    let j = j as usize;
                    let (lo, hi) = geo.real(&s.leaves[j]);
                    let inside = (0..d).all(|k| lo[k] <= x[k] && x[k] <= hi[k]);
                    let level = if proven {
                        s.bounds[j].v.hi
                    } else {
                        s.bounds[j].v.lo
                    };
                    hit |= inside && s.join[j] <= c2 && level <= c2;
                });
                hit
            }
            _ => false,
        }
    };
    let mut contradictions = Vec::new();
    let fixed_points: Vec<FixedPoint> = fps
        .iter()
        .map(|f| {
            let v = local::v_over_box(env.as_ref(), candidate, &f.lo, &f.hi, 4);
            let is_eq = ellipsoid
                .as_ref()
                .is_ok_and(|e| (0..d).all(|k| f.lo[k] <= e.box_hi[k] && e.box_lo[k] <= f.hi[k]));
            let in_reach = extension
                .as_ref()
                .is_some_and(|(x, _, _)| x.contains(&geo, &f.estimate));
            let in_set =
                c2.is_some_and(|c2| v.lo <= c2) && leaf_with(&f.estimate, false) || in_reach;
            if !is_eq && (leaf_with(&f.estimate, true) || in_reach) {
                contradictions.push(f.estimate.clone());
            }
            let m = &f.eigenvalue_moduli;
            let kind = if is_eq {
                "equilibrium"
            } else if m.iter().all(|&x| x < 1.0) {
                "stable"
            } else if m.iter().all(|&x| x > 1.0) {
                "unstable"
            } else if m.iter().any(|&x| x < 1.0) && m.iter().any(|&x| x > 1.0) {
                "saddle"
            } else {
                "unknown"
            };
            FixedPoint {
                state: f.estimate.clone(),
                box_low: f.lo.clone(),
                box_high: f.hi.clone(),
                v_low: v.lo,
                v_high: v.hi,
                kind: kind.into(),
                eigenvalue_moduli: m.clone(),
                proven: f.proven,
                in_certified_set: in_set,
            }
        })
        .collect();
    // The proof excludes other fixed points from S; if one shows up, something is wrong.
    for x in &contradictions {
        reasons.push(format!(
            "inconsistent: a fixed point at {x:?} lies in a box on which V ≤ c2 is proven or in a cell proven to reach S, which the proof excludes; the certificate is withheld"
        ));
    }

    // Stage 5: topology.
    // Of S's proven boxes alone, and of S ∪ R when the extension ran.
    let sublevel_topo = search.as_ref().filter(|_| c2.is_some()).map(|s| {
        let flags: Vec<bool> = (0..s.leaves.len())
            .map(|i| s.join[i] <= s.c2 && s.bounds[i].v.hi <= s.c2)
            .collect();
        topology::topology(&geo, &s.leaves, &flags)
    });
    let topo = match &extension {
        Some((_, parts, pflags)) if c2.is_some() => {
            let flags: Vec<bool> = pflags.iter().map(|p| *p != reach::Part::Outside).collect();
            Some(topology::topology(&geo, parts, &flags))
        }
        _ => None,
    }
    .or_else(|| sublevel_topo.clone());

    tracing::debug!(seconds = started.elapsed().as_secs_f64(), "after topology");
    // Monte-Carlo inside S (deployed arithmetic): a consistency check of the proof.
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    let (mut mc_success, mut mc_trials, mut mc_lower) = (0.0, 0u64, None);
    if let (Some(c2v), Ok(e)) = (c2, &target) {
        if !certified_leaves.is_empty() && cfg.mc_trials > 0 {
            let vols: Vec<f64> = certified_leaves.iter().map(|c| geo.volume(c)).collect();
            let total: f64 = vols.iter().sum();
            let mut states = Vec::with_capacity(cfg.mc_trials * d);
            let mut from_step = Vec::with_capacity(cfg.mc_trials);
            for _ in 0..cfg.mc_trials {
                let mut r = rng.gen::<f64>() * total;
                let mut pick = vols.len() - 1;
                for (i, v) in vols.iter().enumerate() {
                    if r < *v {
                        pick = i;
                        break;
                    }
                    r -= v;
                }
                let (lo, hi) = geo.real(&certified_leaves[pick]);
                for k in 0..d {
                    states.push(lo[k] + rng.gen::<f64>() * (hi[k] - lo[k]));
                }
                from_step.push(enter_within[pick]);
            }
            let horizon = cfg.mc_horizon + from_step.iter().copied().max().unwrap_or(0);
            let n = cfg.mc_trials;
            let tol = 1e-4 * (1.0 + c2v.abs());
            let mut ok = vec![true; n];
            for step in 0..horizon {
                let v = candidate.values(env.as_ref(), &states);
                for t in 0..n {
                    if step >= from_step[t] && !(v[t] <= c2v + tol) {
                        ok[t] = false;
                    }
                }
                closed_loop_step(env.as_ref(), policy, &mut states);
            }
            let mut success = 0u64;
            for t in 0..n {
                let mut x = states[t * d..(t + 1) * d].to_vec();
                env.canonicalize(&mut x);
                let inside = e.contains_box(&x, &x)
                    || (0..d).all(|k| (x[k] - e.centre[k]).abs() <= e.box_hi[k] - e.centre[k]);
                if ok[t] && inside {
                    success += 1;
                }
            }
            mc_trials = n as u64;
            mc_success = success as f64 / n as f64;
            mc_lower = Some(clopper_pearson_lower(success, n as u64, cfg.mc_confidence));
            if success < n as u64 {
                reasons.push(format!(
                    "Monte-Carlo contradicts the proof: {} of {n} trajectories from the certified set were outside {{V ≤ c2}} after the steps it allows them or did not reach {target_name} in {horizon} steps; the certificate is withheld",
                    n as u64 - success
                ));
            }
        }
    }
    tracing::debug!(
        seconds = started.elapsed().as_secs_f64(),
        "after monte carlo"
    );
    let roa = empirical_roa(env.as_ref(), policy, cfg, &mut rng);

    if c2.is_some() && certified_volume == 0.0 {
        reasons.push("no box is proven inside S".into());
    }
    let validated = c2.is_some() && reasons.is_empty();
    if !validated {
        certified_leaves.clear();
        certified_volume = 0.0;
    }
    let certified_fraction = certified_volume / domain_volume;
    let (leaves_total, evaluated, splits, limited_by) = search
        .as_ref()
        .map(|s| {
            (
                s.leaves.len() as u64,
                s.evaluated,
                s.splits,
                s.limited_by.clone(),
            )
        })
        .unwrap_or((0, 0, 0, String::new()));
    let min_width: Vec<f64> = sp
        .domain
        .iter()
        .map(|r| (r.1 - r.0) / geo.n as f64)
        .collect();
    let w_def = if v_offset < 0.0 {
        format!("V + {:.6}", -v_offset)
    } else {
        format!("V − {v_offset:.6}")
    };
    // The funnel's leaves in S, and the most steps any of them needs to be in E.
    let funnel_in_s: (u64, u64) = match (&search, c2) {
        (Some(s), Some(c2v)) => (0..s.leaves.len())
            .filter(|&i| s.funnel[i] > 0 && s.join[i] <= c2v && s.bounds[i].v.hi <= c2v)
            .fold((0, 0), |(n, m), i| (n + 1, m.max(s.funnel[i] as u64))),
        _ => (0, 0),
    };
    let funnel_words = if funnel_in_s.0 > 0 {
        format!(
            "either falls into {t} — {} boxes next to {t}, each proven (the interval enclosure of F over the whole box meets only {t} and such boxes accepted before it, never the box itself) to be in {t} within at most {} steps — or has ",
            funnel_in_s.0,
            funnel_in_s.1,
            t = target_name
        )
    } else {
        "has ".to_string()
    };
    // Outside which set V's decrease is proven, and how that set reaches E.
    let target_words = match (&basin, &ellipsoid) {
        (Some(b), _) => format!(
            "outside the ellipsoid T = {{‖R_T(x − x*)‖ ≤ {:.4e}}} (R_T in sound.basin_r, x* as E's, below)",
            b.set.radius
        ),
        (None, Ok(e)) => format!(
            "outside the ellipsoid E = {{‖R(x − x*)‖ ≤ {:.4e}}}",
            e.radius
        ),
        _ => String::new(),
    };
    let basin_words = match (&basin, &ellipsoid) {
        (Some(b), Ok(e)) => format!(
            "T holds E = {{‖R(x − x*)‖ ≤ {:.4e}}}, and inside T but outside E, ‖R_T(x − x*)‖² is proven to fall every step ({} boxes, the deployed inference included), so T is forward invariant, holds no fixed point but x*, and every trajectory from T is in E within {} steps (T is needed because V's minimum near x* lies at R_T-distance {:.4e} or V does not fall at sampled points out to {:.4e}); ",
            e.radius, b.proven_boxes, b.max_steps, b.v_minimum_radius, b.violation_radius
        ),
        _ => String::new(),
    };
    let claim = match (&ellipsoid, c2) {
        (Ok(e), Some(c2v)) if validated => format!(
            "Every trajectory of the closed loop as simulated — the policy mean of checkpoint {version} with actions clipped to [{:?}, {:?}], the deployed f32 inference included (its actions lie within {:.2e} of the exact network's), and the environment's f64 step — that starts in S = {{x in D : V(x) ≤ {c2v:.6}}} ∩ (the equilibrium's component, as paved) stays in S and converges to the fixed point x* ≈ {:?}: {target_words}, every box of S {funnel_words}W = {w_def} non-negative and W(F(x)) < (1 − {}·{dt})·W(x), and F(x) stays in S; {basin_words}inside E the closed loop contracts at rate {:.4} per step (the deployed one into a ball of radius {:.2e}). Proven over the whole continuum of every box by interval arithmetic with outward rounding (mean-value form, {} boxes evaluated); the proven part of S is {:.4} of D and counts only boxes on which V ≤ c2 is proven. No fixed point other than x* lies in S.{}",
            sp.action_low,
            sp.action_high,
            cl.policy.action_error.iter().fold(0.0f64, |a, &b| a.max(b)),
            e.centre,
            cfg.rate_a,
            e.contraction,
            e.ultimate_radius,
            evaluated,
            sublevel_volume / domain_volume,
            match &extension {
                Some((x, _, _)) if !x.cells.is_empty() => format!(
                    " Beyond S, R: {} cells of a uniform {}-per-axis grid, each proven (the interval enclosure of F over the whole cell meets only S's proven boxes or cells of R accepted before it, never the cell itself) to have every trajectory enter S within at most {} steps; so S ∪ R is forward invariant, holds no fixed point but x* and no periodic orbit, and lies in x*'s region of attraction. The certified volume, S ∪ R, is {:.4} of D.",
                    x.cells.len(),
                    x.per_axis,
                    x.max_steps(),
                    certified_fraction
                ),
                _ => format!(" The certified volume is {certified_fraction:.4} of D."),
            }
        ),
        _ => "Nothing is certified: the proof did not go through (see reasons).".into(),
    };

    // The landscape for pictures: the fast centre values, with the proven set.
    let landscape = {
        let total: usize = cfg.grid.iter().product();
        let index = Index::build(&geo, &certified_leaves);
        let mut certified = vec![false; total];
        let mut x = vec![0.0; d];
        for (i, cert) in certified.iter_mut().enumerate() {
            // Row-major cell centres, last axis fastest (as the grid method's).
            let mut rem = i;
            for k in (0..d).rev() {
                let j = rem % cfg.grid[k];
                rem /= cfg.grid[k];
                let (lo, hi) = sp.domain[k];
                x[k] = lo + (j as f64 + 0.5) * (hi - lo) / cfg.grid[k] as f64;
            }
            let ranges: Vec<(i64, i64)> = (0..d)
                .map(|k| {
                    let (a, b) = geo.cell_range(k, Iv::point(x[k]));
                    (a + 1, b - 1)
                })
                .collect();
            let mut hit = false;
            index.visit(&geo, &ranges, |j| {
                let (lo, hi) = geo.real(&certified_leaves[j as usize]);
                hit |= (0..d).all(|k| lo[k] <= x[k] && x[k] <= hi[k]);
            });
            *cert = hit;
        }
        Landscape {
            grid: cfg.grid.clone(),
            domain: sp.domain.clone(),
            violating: decrease.iter().map(|g| !(*g < 0.0)).collect(),
            values,
            lie,
            certified,
            c1,
            c2,
            kind: LandscapeKind::Proof {
                boxes: leaves_total,
                extended: extension.as_ref().is_some_and(|e| !e.0.cells.is_empty()),
            },
        }
    };
    tracing::debug!(seconds = started.elapsed().as_secs_f64(), "after landscape");
    let cells_violating = landscape.violating.iter().filter(|&&b| b).count() as u64;
    let report = SoundReport {
        boxes_evaluated: evaluated + fp_evaluated,
        splits,
        leaves: leaves_total,
        leaves_certified: certified_leaves.len() as u64,
        min_width,
        v_offset,
        local_centre: ellipsoid
            .as_ref()
            .map(|e| e.centre.clone())
            .unwrap_or_default(),
        local_r: ellipsoid
            .as_ref()
            .map(|e| e.r.transpose().iter().copied().collect())
            .unwrap_or_default(),
        local_radius: ellipsoid.as_ref().map(|e| e.radius).unwrap_or(0.0),
        local_contraction: ellipsoid
            .as_ref()
            .map(|e| e.contraction)
            .unwrap_or(f64::NAN),
        local_ultimate_radius: ellipsoid
            .as_ref()
            .map(|e| e.ultimate_radius)
            .unwrap_or(f64::NAN),
        local_box_low: ellipsoid
            .as_ref()
            .map(|e| e.box_lo.clone())
            .unwrap_or_default(),
        local_box_high: ellipsoid
            .as_ref()
            .map(|e| e.box_hi.clone())
            .unwrap_or_default(),
        components: topo.as_ref().map(|t| t.components),
        holes: topo.as_ref().map(|t| t.holes),
        euler_characteristic: topo.as_ref().and_then(|t| t.euler_characteristic),
        wraps_around: topo.as_ref().map(|t| t.wraps_around),
        sublevel_components: sublevel_topo.as_ref().map(|t| t.components),
        sublevel_holes: sublevel_topo.as_ref().map(|t| t.holes),
        action_error_bound: cl.policy.action_error.clone(),
        simulator_rounding: cl.rounding,
        limited_by,
        search_s,
        fixed_point_s,
        sublevel_volume_fraction: if validated {
            sublevel_volume / domain_volume
        } else {
            0.0
        },
        extension_per_axis: extension.as_ref().map_or(0, |e| e.0.per_axis as u64),
        extension_cells: extension.as_ref().map_or(0, |e| e.0.cells.len() as u64),
        extension_evaluated: extension.as_ref().map_or(0, |e| e.0.evaluated),
        extension_max_steps: extension.as_ref().map_or(0, |e| e.0.max_steps() as u64),
        extension_truncated: extension.as_ref().is_some_and(|e| e.0.truncated),
        extension_s: extension.as_ref().map_or(0.0, |e| e.0.seconds),
        funnel_leaves: funnel_in_s.0,
        funnel_max_steps: funnel_in_s.1,
        basin_radius: basin.as_ref().map_or(0.0, |b| b.set.radius),
        basin_r: basin
            .as_ref()
            .map_or_else(Vec::new, |b| b.set.r.transpose().as_slice().to_vec()),
        basin_boxes: basin.as_ref().map_or(0, |b| b.proven_boxes),
        basin_max_steps: basin.as_ref().map_or(0, |b| b.max_steps),
    };
    let subject = Subject {
        spec: &sp,
        cfg,
        candidate: candidate.name(),
        run,
        version,
        started,
    };
    let mut cert = subject.certificate(Findings {
        method: "branch-and-bound",
        grid: vec![cfg.sound_initial as u64; d],
        epsilon: 0.0,
        levels: c1.zip(c2),
        cells_total: leaves_total.max(1),
        cells_violating,
        cells_in_set: certified_leaves.len() as u64,
        violations_in_band: 0,
        largest_violation_component_volume: 0.0,
        empirical_roa_fraction: roa,
        mc_trials,
        mc_success_fraction: mc_success,
        reasons,
        assumptions: vec![
            format!("the closed loop is the policy mean with actions clipped to the action bounds, as the actors and the certifier's simulator run it; the deployed f32 forward pass differs from the exact-arithmetic network by at most {:?} per action (a forward error analysis with f32's unit roundoff and nn's fast tanh error bound of {:.0e}, which nn tests on a dense sweep), and on each box by the same analysis over that box where it is smaller (the box's own magnitudes and tanh slopes, and the fast tanh's relative error bound of {:.0e}, tested on the same sweep and a logarithmic one); every bound holds for any action within that distance", cl.policy.action_error, bounds::FAST_TANH_ERROR, bounds::FAST_TANH_RELATIVE_ERROR),
            format!("V is the critic's exact real-valued function of its f32 weights (tanh from libm, widened by {:.0e} relative); the f64 simulator's step lies within {:.0e} of the exact step for canonical states", envs::interval::LIBM_SLACK, cl.rounding),
            "periodic axes are covered a hair past one f64 period, since the f64 value of 2π is below the true one".into(),
        ],
        lipschitz: None,
        sampling: None,
    });
    // The certified volume is the proven boxes' volume, not a cell count.
    cert.certified_volume_fraction = certified_fraction;
    cert.soundness = "sound".into();
    cert.claim = claim;
    cert.fixed_points = fixed_points;
    cert.counterexamples = counterexamples;
    cert.sound = Some(report);
    cert.mc_success_lower_bound = mc_lower;
    cert.mc_confidence = mc_lower.map(|_| cfg.mc_confidence);
    Ok((cert, landscape))
}

#[cfg(test)]
mod tests {
    use super::lowered_offset;

    /// A search run again must get past the box that stopped it: the new offset lies
    /// below V's lower bound there and below the old offset, and no lower than needed
    /// while V's bound over the target is below the box (every W must still fall at
    /// the rate, and a lower offset asks for more of it).
    #[test]
    fn a_lowered_offset_clears_the_box_that_stopped_the_search() {
        // The car's seed 4: offset 0.0939, the box's V from 0.0834, V over T from −0.1.
        let (old, floor, v_box) = (0.0939, -0.1, 0.0834);
        let new = lowered_offset(old, floor, v_box);
        assert!(new < v_box && new < old, "{new}");
        assert!(new > floor, "{new}: lower than V's bound over the target");
        // V below its bound over the target too: still below the box, and below the floor.
        let new = lowered_offset(0.05, 0.0, -0.02);
        assert!(new < -0.02, "{new}");
    }
}
