//! Stage 3b: the backward-reachability extension of a proven set.
//!
//! A sublevel set of one smooth critic cannot reach far past the closed loop's saddles:
//! it would need ridges above c2 along their stable manifolds. But the states beyond
//! them do reach S, and that can be proven one step at a time without any V. On a
//! uniform grid of cells over D, a cell is *accepted* when the interval enclosure of
//! F over the whole cell meets only cells that are inside S (covered by S's proven
//! boxes) or already accepted. Accepting in that order (a backward breadth-first
//! search with one counter per cell, linear in the number of edges) gives every
//! accepted cell a rank: every trajectory from it lies in S after at most that many
//! steps. A cell whose enclosure meets itself — a fixed point, a periodic orbit, or a
//! step shorter than the enclosure's excess — is never accepted, and neither is any
//! cell that can reach one, so R holds no fixed point and no cycle.
//!
//! What it proves, with S the level search's set: R ∪ S is forward invariant, and every
//! trajectory from R enters S within `max_steps` steps and then converges as S's proof
//! says. Nothing here is sampled.

use super::paving::{Cells, Evaluator, Geometry};
use super::Deadline;
use envs::interval::{Iv, MAX_DIM};
use std::collections::VecDeque;
use std::time::Instant;

/// The accepted cells beyond S.
pub struct Extension {
    /// Cells per axis of the finest grid tried (a dyadic level of the paving).
    pub per_axis: u32,
    /// Cells per axis of each pass, coarse to fine.
    pub passes: Vec<u32>,
    /// Accepted cells (of any pass), in the paving's integer coordinates.
    pub cells: Vec<Cells>,
    /// For each accepted cell, a bound on the steps its trajectories need to be in S.
    pub steps: Vec<u32>,
    /// Cells whose enclosure was computed, over all passes.
    pub evaluated: u64,
    /// Whether the deadline stopped it before every cell was tried.
    pub truncated: bool,
    pub seconds: f64,
    /// Accepted flags of every finest-grid cell, row-major, last axis fastest.
    accepted_map: Vec<bool>,
}

impl Extension {
    pub fn max_steps(&self) -> u32 {
        self.steps.iter().copied().max().unwrap_or(0)
    }
    fn shift(&self, geo: &Geometry) -> u32 {
        geo.levels - self.per_axis.trailing_zeros()
    }
    /// Whether the point x lies in an accepted cell (closed cells: any cell holding it).
    pub fn contains(&self, geo: &Geometry, x: &[f64]) -> bool {
        let d = geo.d;
        let shift = self.shift(geo);
        let ranges: Vec<(i64, i64)> = (0..d)
            .map(|k| {
                let (a, b) = geo.cell_range(k, Iv::point(x[k]));
                (a >> shift, b >> shift)
            })
            .collect();
        let m = self.per_axis as i64;
        let lo: Vec<i64> = ranges.iter().map(|r| r.0).collect();
        let hi: Vec<i64> = ranges.iter().map(|r| r.1).collect();
        let mut hit = false;
        for_each_cell(&lo, &hi, |cur| {
            let mut idx = 0usize;
            let mut inside = true;
            for k in 0..d {
                let c = if geo.periodic[k] {
                    cur[k].rem_euclid(m)
                } else {
                    cur[k].clamp(0, m - 1)
                };
                idx = idx * m as usize + c as usize;
                let lo = geo.coord(k, (c as u32) << shift);
                let hi = geo.coord(k, ((c as u32) + 1) << shift);
                inside &= lo <= x[k] && x[k] <= hi;
            }
            hit |= inside && self.accepted_map[idx];
        });
        hit
    }
}

/// Extends the union of `target` boxes (each proven inside S) backward through the
/// closed loop, first on a grid of `2^coarse` cells per axis, then on each finer level
/// up to `2^fine` with the cells accepted so far as targets too (only the cells not yet
/// decided are cut finer, so the fine passes cost little more than the coarse one).
pub fn extend(
    geo: &Geometry,
    ev: &Evaluator,
    faces: &[bool],
    target: &[Cells],
    coarse: u32,
    fine: u32,
    deadline: Deadline,
) -> Extension {
    let started = Instant::now();
    let d = geo.d;
    let fine = fine.min(geo.levels);
    let coarse = coarse.min(fine);
    let mut targets = target.to_vec();
    let mut cells = Vec::new();
    let mut steps = Vec::new();
    let mut evaluated = 0;
    let mut truncated = false;
    let mut passes = Vec::new();
    let mut before = 0u32;
    for level in coarse..=fine {
        if truncated {
            break;
        }
        let pass = extend_level(geo, ev, faces, &targets, level, deadline);
        passes.push(1u32 << level);
        evaluated += pass.evaluated;
        truncated |= pass.truncated;
        let most = pass.steps.iter().copied().max().unwrap_or(0);
        targets.extend_from_slice(&pass.cells);
        cells.extend_from_slice(&pass.cells);
        steps.extend(pass.steps.iter().map(|s| s + before));
        before += most;
    }
    let per_axis = 1u32 << fine;
    let shift = geo.levels - fine;
    let mut accepted_map = vec![false; (per_axis as usize).pow(d as u32)];
    for c in &cells {
        let lo: Vec<u32> = (0..d).map(|k| c.lo[k] >> shift).collect();
        let hi: Vec<u32> = (0..d).map(|k| (c.hi[k] - 1) >> shift).collect();
        for_each_cell(&lo, &hi, |cur| {
            let idx = cur
                .iter()
                .fold(0usize, |a, &i| a * per_axis as usize + i as usize);
            accepted_map[idx] = true;
        });
    }
    Extension {
        per_axis,
        passes,
        cells,
        steps,
        evaluated,
        truncated,
        seconds: started.elapsed().as_secs_f64(),
        accepted_map,
    }
}

/// One pass of [`extend`] on a uniform grid.
struct LevelPass {
    cells: Vec<Cells>,
    steps: Vec<u32>,
    evaluated: u64,
    truncated: bool,
}

/// Extends the union of `target` boxes backward through the closed loop on a uniform
/// grid of `2^level` cells per axis. `faces[k]` says whether F can leave D across axis
/// k's faces (a cell that may leave is never accepted).
fn extend_level(
    geo: &Geometry,
    ev: &Evaluator,
    faces: &[bool],
    target: &[Cells],
    level: u32,
    deadline: Deadline,
) -> LevelPass {
    let d = geo.d;
    let level = level.min(geo.levels);
    let shift = geo.levels - level;
    let m = 1u32 << level;
    let total = (m as usize).pow(d as u32);
    let unit = 1u64 << shift;
    let full = unit.pow(d as u32);
    // Strides of the row-major cell index, last axis fastest.
    let mut stride = [0usize; MAX_DIM];
    let mut s = 1usize;
    for k in (0..d).rev() {
        stride[k] = s;
        s *= m as usize;
    }
    // Grid cell i in the paving's integer coordinates.
    let cell_of = |i: usize| -> Cells {
        let mut cell = Cells {
            lo: [0; MAX_DIM],
            hi: [0; MAX_DIM],
        };
        for k in 0..d {
            let c = (i / stride[k] % m as usize) as u32;
            cell.lo[k] = c << shift;
            cell.hi[k] = (c + 1) << shift;
        }
        cell
    };

    // Which grid cells S's proven boxes cover completely (the boxes partition D, so
    // the covered volume tells).
    let mut covered = vec![0u64; total];
    for t in target {
        let lo: Vec<u32> = (0..d).map(|k| t.lo[k] >> shift).collect();
        let hi: Vec<u32> = (0..d).map(|k| (t.hi[k] - 1) >> shift).collect();
        for_each_cell(&lo, &hi, |cur| {
            let mut vol = 1u64;
            let mut idx = 0usize;
            for k in 0..d {
                let a = (cur[k] << shift).max(t.lo[k]);
                let b = ((cur[k] + 1) << shift).min(t.hi[k]);
                vol *= (b - a) as u64;
                idx += cur[k] as usize * stride[k];
            }
            covered[idx] += vol;
        });
    }
    let in_target: Vec<bool> = covered.iter().map(|&c| c == full).collect();
    drop(covered);

    // Successors of every other cell: the grid cells its enclosure of F can meet.
    // Enclosures meeting more than this many cells are not worth following.
    const MAX_SUCCESSORS: i64 = 256;
    let candidates: Vec<usize> = (0..total).filter(|&i| !in_target[i]).collect();
    let mut succ_start = vec![0u32; candidates.len() + 1];
    let mut succ: Vec<u32> = Vec::new();
    let mut slot = vec![u32::MAX; total];
    for (n, &i) in candidates.iter().enumerate() {
        slot[i] = n as u32;
    }
    let mut evaluated = 0u64;
    let mut truncated = false;
    const BATCH: usize = 4096;
    let mut hopeless = vec![false; candidates.len()];
    for (b, chunk) in candidates.chunks(BATCH).enumerate() {
        if deadline.passed() {
            truncated = true;
            for n in b * BATCH..candidates.len() {
                hopeless[n] = true;
                succ_start[n + 1] = succ.len() as u32;
            }
            break;
        }
        let boxes: Vec<(Vec<f64>, Vec<f64>)> =
            chunk.iter().map(|&i| geo.real(&cell_of(i))).collect();
        let images = ev.images(&boxes);
        evaluated += boxes.len() as u64;
        for (j, f) in images.iter().enumerate() {
            let n = b * BATCH + j;
            let mut ranges = [(0i64, 0i64); MAX_DIM];
            let mut count = 1i64;
            let mut ok = true;
            for k in 0..d {
                let iv: Iv = f[k];
                if !(iv.lo <= iv.hi) {
                    ok = false;
                    break;
                }
                if faces[k] && (iv.lo < ev.domain[k].0 || iv.hi > ev.domain[k].1) {
                    ok = false;
                    break;
                }
                let (a, bb) = geo.cell_range(k, iv);
                let (a, bb) = (a >> shift, bb >> shift);
                ranges[k] = (a, bb);
                count *= bb - a + 1;
                if count > MAX_SUCCESSORS {
                    ok = false;
                    break;
                }
            }
            if ok {
                let lo: Vec<i64> = (0..d).map(|k| ranges[k].0).collect();
                let hi: Vec<i64> = (0..d).map(|k| ranges[k].1).collect();
                for_each_cell(&lo, &hi, |cur| {
                    let mut idx = 0usize;
                    for k in 0..d {
                        let c = if geo.periodic[k] {
                            cur[k].rem_euclid(m as i64)
                        } else {
                            cur[k].clamp(0, m as i64 - 1)
                        };
                        idx += c as usize * stride[k];
                    }
                    if !in_target[idx] {
                        succ.push(slot[idx]);
                    }
                });
            } else {
                hopeless[n] = true;
            }
            succ_start[n + 1] = succ.len() as u32;
        }
    }

    let rank = backward_ranks(&succ_start, &mut succ, &hopeless);
    let accepted: Vec<usize> = (0..candidates.len()).filter(|&n| rank[n] > 0).collect();
    let cells = accepted.iter().map(|&n| cell_of(candidates[n])).collect();
    let steps = accepted.iter().map(|&n| rank[n]).collect();
    LevelPass {
        cells,
        steps,
        evaluated,
        truncated,
    }
}

/// The backward breadth-first search of the extension and of the funnel: node n's
/// successors are `succ[succ_start[n]..succ_start[n + 1]]` (sorted here, duplicates
/// allowed), and a node is accepted once every successor is, at rank 1 + the highest
/// successor rank (1 with none). A hopeless node, and any node whose successors
/// include itself or a node never accepted, gets rank 0: not accepted.
pub(super) fn backward_ranks(succ_start: &[u32], succ: &mut [u32], hopeless: &[bool]) -> Vec<u32> {
    let nc = hopeless.len();
    let mut pending = vec![0u32; nc];
    let mut pred_start = vec![0u32; nc + 1];
    for n in 0..nc {
        let list = &mut succ[succ_start[n] as usize..succ_start[n + 1] as usize];
        list.sort_unstable();
        let mut last = u32::MAX;
        let mut unique = 0;
        for &t in list.iter() {
            if t != last {
                unique += 1;
                pred_start[t as usize + 1] += 1;
                last = t;
            }
        }
        pending[n] = if hopeless[n] { u32::MAX } else { unique };
    }
    for n in 0..nc {
        pred_start[n + 1] += pred_start[n];
    }
    let mut fill = pred_start.clone();
    let mut pred = vec![0u32; pred_start[nc] as usize];
    for n in 0..nc {
        let mut last = u32::MAX;
        for &t in &succ[succ_start[n] as usize..succ_start[n + 1] as usize] {
            if t != last {
                pred[fill[t as usize] as usize] = n as u32;
                fill[t as usize] += 1;
                last = t;
            }
        }
    }
    let mut rank = vec![0u32; nc];
    let mut queue: VecDeque<u32> = (0..nc as u32)
        .filter(|&n| pending[n as usize] == 0)
        .collect();
    for &n in &queue {
        rank[n as usize] = 1;
    }
    while let Some(n) = queue.pop_front() {
        for &p in &pred[pred_start[n as usize] as usize..pred_start[n as usize + 1] as usize] {
            let p = p as usize;
            if pending[p] == u32::MAX || pending[p] == 0 {
                continue;
            }
            rank[p] = rank[p].max(rank[n as usize] + 1);
            pending[p] -= 1;
            if pending[p] == 0 {
                queue.push_back(p as u32);
            }
        }
    }
    for n in 0..nc {
        if pending[n] != 0 {
            rank[n] = 0;
        }
    }
    rank
}

/// Calls `f` with every integer point of the box `lo..=hi` (odometer order).
fn for_each_cell<T>(lo: &[T], hi: &[T], mut f: impl FnMut(&[T]))
where
    T: Copy + PartialOrd + std::ops::Add<Output = T> + From<u8>,
{
    let d = lo.len();
    if (0..d).any(|k| lo[k] > hi[k]) {
        return;
    }
    let mut cur = lo.to_vec();
    loop {
        f(&cur);
        let mut k = d;
        loop {
            if k == 0 {
                return;
            }
            k -= 1;
            if cur[k] < hi[k] {
                cur[k] = cur[k] + T::from(1u8);
                break;
            }
            cur[k] = lo[k];
        }
    }
}

/// Where a box of the union partition lies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// In none of the proven sets.
    Outside,
    /// Inside S's proven boxes.
    Sublevel,
    /// In an accepted cell of R (and not proven inside S).
    Reach,
}

/// A partition of D into boxes with a flag each (in S's proven boxes, in R, or
/// neither), exact for both: the paving's leaves, those not proven inside S cut
/// dyadically until each piece lies wholly in R or wholly outside it. What the
/// topology, the volume and the Monte-Carlo sample are taken of.
pub fn union_partition(
    geo: &Geometry,
    leaves: &[Cells],
    certified: &[bool],
    ext: &Extension,
) -> (Vec<Cells>, Vec<Part>) {
    let d = geo.d;
    let fine = ext.per_axis.trailing_zeros();
    // any[l] / all[l]: whether some / every finest cell under a level-l cell is in R.
    let mut any: Vec<Vec<bool>> = vec![Vec::new(); fine as usize + 1];
    let mut all: Vec<Vec<bool>> = vec![Vec::new(); fine as usize + 1];
    any[fine as usize] = ext.accepted_map.clone();
    all[fine as usize] = ext.accepted_map.clone();
    for l in (0..fine).rev() {
        let m = 1usize << l;
        let mut a = vec![false; m.pow(d as u32)];
        let mut b = vec![true; m.pow(d as u32)];
        let child_m = 2 * m;
        for (ci, (&ca, &cb)) in any[l as usize + 1]
            .iter()
            .zip(&all[l as usize + 1])
            .enumerate()
        {
            // The parent of child cell ci: halve every coordinate.
            let mut rem = ci;
            let mut parent = 0usize;
            let mut scale = 1usize;
            for _ in 0..d {
                parent += (rem % child_m / 2) * scale;
                rem /= child_m;
                scale *= m;
            }
            a[parent] |= ca;
            b[parent] &= cb;
        }
        any[l as usize] = a;
        all[l as usize] = b;
    }
    let mut out = Vec::with_capacity(leaves.len());
    let mut flags = Vec::with_capacity(leaves.len());
    let mut stack = Vec::new();
    for (leaf, &cert) in leaves.iter().zip(certified) {
        if cert {
            out.push(*leaf);
            flags.push(Part::Sublevel);
            continue;
        }
        stack.push(*leaf);
        while let Some(p) = stack.pop() {
            let width = (0..d).map(|k| p.hi[k] - p.lo[k]).min().unwrap_or(1);
            // The finest pyramid level whose cells are no wider than the piece.
            let l = (geo.levels - width.trailing_zeros()).min(fine);
            let shift = geo.levels - l;
            let m = 1usize << l;
            let lo: Vec<u32> = (0..d).map(|k| p.lo[k] >> shift).collect();
            let hi: Vec<u32> = (0..d).map(|k| (p.hi[k] - 1) >> shift).collect();
            let (mut some, mut every) = (false, true);
            for_each_cell(&lo, &hi, |cur| {
                let idx = cur.iter().fold(0usize, |a, &i| a * m + i as usize);
                some |= any[l as usize][idx];
                every &= all[l as usize][idx];
            });
            if every || !some || l == fine && (0..d).all(|k| p.hi[k] - p.lo[k] <= 1 << shift) {
                out.push(p);
                flags.push(if every { Part::Reach } else { Part::Outside });
                continue;
            }
            // Mixed: halve along the widest axis.
            let k = (0..d).max_by_key(|&k| p.hi[k] - p.lo[k]).expect("an axis");
            let mid = (p.lo[k] + p.hi[k]) / 2;
            let (mut a, mut b) = (p, p);
            a.hi[k] = mid;
            b.lo[k] = mid;
            stack.push(a);
            stack.push(b);
        }
    }
    (out, flags)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The union partition covers D exactly once, keeps S's proven leaves whole, and
    /// flags every piece outside them by the finest accepted map, however coarse the
    /// paving's leaves are.
    #[test]
    fn the_union_partition_covers_d_once_and_follows_the_accepted_map() {
        let geo = Geometry::new(&[(0.0, 1.0), (0.0, 1.0)], &[true, false], 6);
        let cell = |lo: [u32; 2], hi: [u32; 2]| {
            let mut c = Cells {
                lo: [0; MAX_DIM],
                hi: [0; MAX_DIM],
            };
            c.lo[..2].copy_from_slice(&lo);
            c.hi[..2].copy_from_slice(&hi);
            c
        };
        // A paving: four 32 × 32 quadrants, the first one cut into 1 × 2 slivers.
        let mut leaves = Vec::new();
        for i in 0..32 {
            for j in 0..16 {
                leaves.push(cell([i, 2 * j], [i + 1, 2 * j + 2]));
            }
        }
        leaves.push(cell([32, 0], [64, 32]));
        leaves.push(cell([0, 32], [32, 64]));
        leaves.push(cell([32, 32], [64, 64]));
        let certified: Vec<bool> = (0..leaves.len()).map(|i| i == leaves.len() - 1).collect();
        // Accepted: finest (8 × 8 grid, 8 units wide) cells with (i + j) odd.
        let per_axis = 8u32;
        let accepted_map: Vec<bool> = (0..64).map(|n| (n / 8 + n % 8) % 2 == 1).collect();
        let ext = Extension {
            per_axis,
            passes: vec![8],
            cells: Vec::new(),
            steps: Vec::new(),
            evaluated: 0,
            truncated: false,
            seconds: 0.0,
            accepted_map: accepted_map.clone(),
        };
        let (parts, flags) = union_partition(&geo, &leaves, &certified, &ext);
        let mut cover = vec![0u8; 64 * 64];
        for (p, f) in parts.iter().zip(&flags) {
            for i in p.lo[0]..p.hi[0] {
                for j in p.lo[1]..p.hi[1] {
                    cover[(i * 64 + j) as usize] += 1;
                    let expect = if i >= 32 && j >= 32 {
                        Part::Sublevel
                    } else if accepted_map[((i / 8) * 8 + j / 8) as usize] {
                        Part::Reach
                    } else {
                        Part::Outside
                    };
                    assert_eq!(*f, expect, "unit ({i}, {j}) in piece {p:?}");
                }
            }
        }
        assert!(cover.iter().all(|&c| c == 1), "not a partition");
        // The big quadrants are cut to the finest cells, no finer.
        assert!(parts.iter().all(|p| (0..2).all(|k| p.hi[k] - p.lo[k] >= 1)));
        assert_eq!(parts.len(), 32 * 16 + 16 + 16 + 1);
    }
}
