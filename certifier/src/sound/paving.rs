//! The paving: boxes on a dyadic grid over the domain, their bounds, adjacency, and the
//! batched evaluation of every bound the proof needs.

use super::bounds::{ActionError, ClosedLoopBound};
use crate::candidates::Candidate;
use envs::interval::{Iv, Tv, MAX_DIM};
use envs::Env;
use std::collections::BinaryHeap;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Integer coordinates at the finest level: axis k of a box spans cells
/// `lo[k]..hi[k]` of `2^levels` cells.
#[derive(Clone, Copy, Debug)]
pub struct Cells {
    pub lo: [u32; MAX_DIM],
    pub hi: [u32; MAX_DIM],
}

/// Everything bounded over one box.
#[derive(Clone, Copy, Debug)]
pub struct BoxBounds {
    /// V over the box.
    pub v: Iv,
    /// Upper bound of V(F(x)) − (1 − aΔt)·V(x) over the box (before the V offset).
    pub g_hi: f64,
    /// Lower bound of the same at the box centre (≥ 0: a proven violation there).
    pub g_centre_lo: f64,
    /// V at the centre (midpoint of its enclosure).
    pub v_centre: f64,
    /// F over the box, per state coordinate.
    pub f: [Iv; MAX_DIM],
    /// The axis whose width contributes most to the excess of G's enclosure.
    pub split: usize,
}

/// The dyadic geometry of the domain.
pub struct Geometry {
    pub d: usize,
    pub levels: u32,
    pub n: u32,
    pub lo: Vec<f64>,
    pub width: Vec<f64>,
    /// The covered upper end per axis (a periodic axis is covered a hair past one
    /// period, since the f64 period is below the true 2π).
    pub hi_cover: Vec<f64>,
    pub periodic: Vec<bool>,
}

impl Geometry {
    pub fn new(domain: &[(f64, f64)], periodic: &[bool], levels: u32) -> Self {
        let lo: Vec<f64> = domain.iter().map(|r| r.0).collect();
        let width: Vec<f64> = domain.iter().map(|r| r.1 - r.0).collect();
        let hi_cover = domain
            .iter()
            .zip(periodic)
            .map(|(r, &p)| {
                if p {
                    (r.0 + (r.1 - r.0).next_up()).next_up().next_up()
                } else {
                    r.1
                }
            })
            .collect();
        Self {
            d: domain.len(),
            levels,
            n: 1 << levels,
            lo,
            width,
            hi_cover,
            periodic: periodic.to_vec(),
        }
    }
    pub fn coord(&self, k: usize, i: u32) -> f64 {
        if i >= self.n {
            self.hi_cover[k]
        } else {
            self.lo[k] + self.width[k] * (i as f64 / self.n as f64)
        }
    }
    pub fn real(&self, c: &Cells) -> (Vec<f64>, Vec<f64>) {
        (
            (0..self.d).map(|k| self.coord(k, c.lo[k])).collect(),
            (0..self.d).map(|k| self.coord(k, c.hi[k])).collect(),
        )
    }
    pub fn volume(&self, c: &Cells) -> f64 {
        (0..self.d)
            .map(|k| (c.hi[k] - c.lo[k]) as f64 / self.n as f64 * self.width[k])
            .product()
    }
    /// Whether two closed boxes meet (periodic axes wrap).
    pub fn touch(&self, a: &Cells, b: &Cells) -> bool {
        (0..self.d).all(|k| {
            (a.lo[k] <= b.hi[k] && b.lo[k] <= a.hi[k])
                || self.periodic[k]
                    && (a.hi[k] == self.n && b.lo[k] == 0 || b.hi[k] == self.n && a.lo[k] == 0)
        })
    }
    /// The cell index range (inclusive, may leave 0..n on periodic axes) that a real
    /// interval on axis k can meet, with one cell of margin against rounding.
    pub fn cell_range(&self, k: usize, iv: Iv) -> (i64, i64) {
        let s = self.n as f64 / self.width[k];
        let a = ((iv.lo - self.lo[k]) * s).floor() as i64 - 1;
        let b = ((iv.hi - self.lo[k]) * s).floor() as i64 + 1;
        if self.periodic[k] {
            (a, b)
        } else {
            (a.max(0), b.min(self.n as i64 - 1))
        }
    }
}

/// Leaves bucketed on a coarse grid, for adjacency and for "which leaves can F(X) hit".
/// A crowded bucket (the boxes the search cut to the minimum width next to E) is cut
/// again, recursively, so a visit there costs what it costs elsewhere.
pub struct Index {
    bits: u32,
    shift: u32,
    per_axis: u32,
    buckets: Vec<Bucket>,
    d: usize,
}

/// One bucket: its leaves, or, when crowded, a grid of `2^SUB_BITS` sub-buckets per
/// axis over its cells (`shift`: log2 of a sub-bucket's width in the paving's units).
enum Bucket {
    Leaves(Vec<u32>),
    Grid {
        lo: [u32; MAX_DIM],
        shift: u32,
        children: Vec<Bucket>,
    },
}

/// A bucket with more leaves than this is cut into sub-buckets (when it can be).
const CROWDED: usize = 64;
/// Sub-buckets per axis of a crowded bucket: 2^SUB_BITS.
const SUB_BITS: u32 = 1;

impl Bucket {
    /// Sorts the leaves `items` of the box at `lo`, `2^width_shift` units wide per axis,
    /// into a bucket, cutting it while crowded.
    fn build(
        d: usize,
        leaves: &[Cells],
        lo: [u32; MAX_DIM],
        width_shift: u32,
        items: Vec<u32>,
    ) -> Bucket {
        if items.len() <= CROWDED || width_shift < SUB_BITS {
            return Bucket::Leaves(items);
        }
        let shift = width_shift - SUB_BITS;
        let per = 1u32 << SUB_BITS;
        let last = (1u32 << width_shift) - 1;
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); (per as usize).pow(d as u32)];
        // Leaves that cover the whole bucket land in every child, and cutting would not
        // thin the lists: when they are most of it, stop here.
        let mut spanning = 0usize;
        for &i in &items {
            let c = &leaves[i as usize];
            let mut child = [(0u32, 0u32); MAX_DIM];
            let mut all = true;
            for k in 0..d {
                let a = (c.lo[k].max(lo[k]) - lo[k]) >> shift;
                let b = ((c.hi[k] - 1).min(lo[k] + last) - lo[k]) >> shift;
                child[k] = (a, b);
                all &= a == 0 && b == per - 1;
            }
            spanning += all as usize;
            for_product(d, per, &child, |b| lists[b].push(i));
        }
        if spanning * 2 > items.len() {
            return Bucket::Leaves(items);
        }
        let children = lists
            .into_iter()
            .enumerate()
            .map(|(b, list)| {
                let mut clo = lo;
                let mut rem = b;
                for k in (0..d).rev() {
                    clo[k] = lo[k] + ((rem % per as usize) as u32) * (1 << shift);
                    rem /= per as usize;
                }
                Bucket::build(d, leaves, clo, shift, list)
            })
            .collect();
        Bucket::Grid {
            lo,
            shift,
            children,
        }
    }

    /// Calls `f` for the leaves of this bucket that can meet the unit ranges `r`.
    fn visit(&self, d: usize, r: &[(u32, u32); MAX_DIM], f: &mut impl FnMut(u32)) {
        match self {
            Bucket::Leaves(list) => list.iter().for_each(|&i| f(i)),
            Bucket::Grid {
                lo,
                shift,
                children,
            } => {
                let per = 1u32 << SUB_BITS;
                let top = (1u32 << (shift + SUB_BITS)) - 1;
                let mut child = [(0u32, 0u32); MAX_DIM];
                for k in 0..d {
                    let a = r[k].0.max(lo[k]);
                    let b = r[k].1.min(lo[k] + top);
                    if a > b {
                        return;
                    }
                    child[k] = ((a - lo[k]) >> shift, (b - lo[k]) >> shift);
                }
                for_product(d, per, &child, |c| children[c].visit(d, r, f));
            }
        }
    }
}

/// Calls `f` with the row-major index of every cell of a grid with `per` cells per axis
/// in the inclusive ranges.
fn for_product(d: usize, per: u32, ranges: &[(u32, u32)], mut f: impl FnMut(usize)) {
    let mut cur: Vec<u32> = ranges[..d].iter().map(|r| r.0).collect();
    loop {
        let mut b = 0usize;
        for k in 0..d {
            b = b * per as usize + cur[k] as usize;
        }
        f(b);
        let mut k = d;
        loop {
            if k == 0 {
                return;
            }
            k -= 1;
            if cur[k] < ranges[k].1 {
                cur[k] += 1;
                break;
            }
            cur[k] = ranges[k].0;
        }
    }
}

impl Index {
    pub fn build(geo: &Geometry, leaves: &[Cells]) -> Self {
        let d = geo.d;
        let budget_bits = (16 / d as u32).max(1);
        let bits = geo.levels.min(budget_bits);
        let shift = geo.levels - bits;
        let per_axis = 1u32 << bits;
        let total = (per_axis as usize).pow(d as u32);
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); total];
        for (i, c) in leaves.iter().enumerate() {
            let mut ranges = [(0u32, 0u32); MAX_DIM];
            for k in 0..d {
                ranges[k] = (c.lo[k] >> shift, (c.hi[k] - 1) >> shift);
            }
            for_product(d, per_axis, &ranges, |b| lists[b].push(i as u32));
        }
        let buckets = lists
            .into_iter()
            .enumerate()
            .map(|(b, list)| {
                let mut lo = [0u32; MAX_DIM];
                let mut rem = b;
                for k in (0..d).rev() {
                    lo[k] = ((rem % per_axis as usize) as u32) << shift;
                    rem /= per_axis as usize;
                }
                Bucket::build(d, leaves, lo, shift, list)
            })
            .collect();
        Self {
            bits,
            shift,
            per_axis,
            buckets,
            d,
        }
    }
    /// Calls `f` for every leaf in the buckets covering cell ranges `ranges` (inclusive;
    /// periodic axes wrap, others are clipped), possibly more than once.
    pub fn visit(&self, geo: &Geometry, ranges: &[(i64, i64)], mut f: impl FnMut(u32)) {
        // Unit ranges per axis, as a list of (lo, hi) pieces after wrapping.
        let n = geo.n as i64;
        let mut pieces: Vec<Vec<(u32, u32)>> = Vec::with_capacity(self.d);
        for (k, &(a, b)) in ranges.iter().enumerate() {
            let mut p = Vec::new();
            if b - a + 1 >= n {
                p.push((0, geo.n - 1));
            } else if geo.periodic[k] {
                let (a2, b2) = (a.rem_euclid(n), b.rem_euclid(n));
                if a2 <= b2 {
                    p.push((a2 as u32, b2 as u32));
                } else {
                    p.push((a2 as u32, geo.n - 1));
                    p.push((0, b2 as u32));
                }
            } else {
                let (a2, b2) = (a.clamp(0, n - 1), b.clamp(0, n - 1));
                p.push((a2 as u32, b2 as u32));
            }
            pieces.push(p);
        }
        // Every combination of pieces.
        let mut choice = vec![0usize; self.d];
        loop {
            let mut units = [(0u32, 0u32); MAX_DIM];
            let mut buckets = [(0u32, 0u32); MAX_DIM];
            for k in 0..self.d {
                units[k] = pieces[k][choice[k]];
                buckets[k] = (units[k].0 >> self.shift, units[k].1 >> self.shift);
            }
            for_product(self.d, self.per_axis, &buckets, |b| {
                self.buckets[b].visit(self.d, &units, &mut f)
            });
            let mut k = self.d;
            loop {
                if k == 0 {
                    return;
                }
                k -= 1;
                if choice[k] + 1 < pieces[k].len() {
                    choice[k] += 1;
                    break;
                }
                choice[k] = 0;
            }
        }
    }
    pub fn bits(&self) -> u32 {
        self.bits
    }
}

/// For every leaf, the lowest level c at which it joins the component of
/// {leaves with V_lo ≤ c} that holds the `start` leaves (a minimax flood).
pub fn join_levels(geo: &Geometry, leaves: &[Cells], vlo: &[f64], start: &[usize]) -> Vec<f64> {
    let index = Index::build(geo, leaves);
    let mut join = vec![f64::INFINITY; leaves.len()];
    let mut done = vec![false; leaves.len()];
    let mut heap = BinaryHeap::new();
    for &s in start {
        join[s] = vlo[s];
        heap.push(Level(vlo[s], s));
    }
    let mut stamp = vec![usize::MAX; leaves.len()];
    while let Some(Level(l, i)) = heap.pop() {
        if done[i] {
            continue;
        }
        done[i] = true;
        let c = &leaves[i];
        let ranges: Vec<(i64, i64)> = (0..geo.d)
            .map(|k| (c.lo[k] as i64 - 1, c.hi[k] as i64))
            .collect();
        index.visit(geo, &ranges, |j| {
            let j = j as usize;
            if done[j] || stamp[j] == i || !geo.touch(c, &leaves[j]) {
                return;
            }
            stamp[j] = i;
            let lj = l.max(vlo[j]);
            if lj < join[j] {
                join[j] = lj;
                heap.push(Level(lj, j));
            }
        });
    }
    join
}

#[derive(PartialEq)]
struct Level(f64, usize);
impl Eq for Level {}
impl PartialOrd for Level {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Level {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}

/// What the evaluation of a batch of boxes needs.
pub struct Evaluator<'a> {
    pub env: &'a dyn Env,
    pub closed_loop: ClosedLoopBound<'a>,
    pub candidate: &'a dyn Candidate,
    /// 1 − a·Δt.
    pub contraction: f64,
    pub invariant: Vec<bool>,
    pub domain: Vec<(f64, f64)>,
}

impl Evaluator<'_> {
    /// Bounds over each box (lo, hi), in parallel over all cores.
    pub fn evaluate(&self, boxes: &[(Vec<f64>, Vec<f64>)]) -> Vec<BoxBounds> {
        tracing::debug!(boxes = boxes.len(), "bounding boxes");
        par_chunks(boxes, |c| self.evaluate_chunk(c))
    }

    /// F over each box only (no candidate), in parallel over all cores: what the
    /// backward-reachability extension needs.
    pub fn images(&self, boxes: &[(Vec<f64>, Vec<f64>)]) -> Vec<[Iv; MAX_DIM]> {
        par_chunks(boxes, |c| self.images_chunk(c))
    }

    fn images_chunk(&self, boxes: &[(Vec<f64>, Vec<f64>)]) -> Vec<[Iv; MAX_DIM]> {
        let sp = self.env.spec();
        let d = sp.state_dim;
        let nd = d + sp.act_dim;
        let n = boxes.len();
        let mut xs = Vec::with_capacity(n * d);
        let mut cs = Vec::with_capacity(n * d);
        for (lo, hi) in boxes {
            xs.extend((0..d).map(|k| Tv::coordinate(Iv::new(lo[k], hi[k]), k, nd)));
            cs.extend((0..d).map(|k| Tv::constant(Iv::point(0.5 * (lo[k] + hi[k])), 0)));
        }
        let (_, fx, errors) = self
            .closed_loop
            .step_deployed(&xs, n, nd, ActionError::Slope);
        let (_, fc) = self.closed_loop.step(&cs, n, 0, ActionError::Exact);
        let ad = sp.act_dim;
        (0..n)
            .map(|b| {
                let (lo, hi) = &boxes[b];
                let mut c: Vec<f64> = lo.iter().zip(hi).map(|(a, b)| 0.5 * (a + b)).collect();
                let mut xiv: Vec<Iv> = (0..d).map(|j| Iv::new(lo[j], hi[j])).collect();
                for e in &errors[b * ad..(b + 1) * ad] {
                    xiv.push(Iv::new(-e, *e));
                    c.push(0.0);
                }
                let mut f = [Iv::ZERO; MAX_DIM];
                for j in 0..d {
                    let mut fj = fx[b * d + j].mean_value(fc[b * d + j].v, &xiv, &c);
                    if self.invariant[j] {
                        fj = fj.meet(Iv::new(self.domain[j].0, self.domain[j].1));
                    }
                    f[j] = fj;
                }
                f
            })
            .collect()
    }

    fn evaluate_chunk(&self, boxes: &[(Vec<f64>, Vec<f64>)]) -> Vec<BoxBounds> {
        let sp = self.env.spec();
        let d = sp.state_dim;
        // Slopes with respect to the state and to the deployed action error.
        let nd = d + sp.act_dim;
        let n = boxes.len();
        let mut xs = Vec::with_capacity(n * d);
        let mut cs = Vec::with_capacity(n * d);
        let mut centres = Vec::with_capacity(n);
        for (lo, hi) in boxes {
            xs.extend((0..d).map(|k| Tv::coordinate(Iv::new(lo[k], hi[k]), k, nd)));
            let c: Vec<f64> = lo.iter().zip(hi).map(|(a, b)| 0.5 * (a + b)).collect();
            cs.extend(c.iter().map(|&v| Tv::constant(Iv::point(v), 0)));
            centres.push(c);
        }
        let (_, fx, errors) = self
            .closed_loop
            .step_deployed(&xs, n, nd, ActionError::Slope);
        let (_, fc) = self.closed_loop.step(&cs, n, 0, ActionError::Exact);
        let ad = sp.act_dim;
        let env = self.env;
        let none = || panic!("candidate without an interval extension");
        let vx = self.candidate.enclose(env, &xs, n, nd).unwrap_or_else(none);
        let vfx = self.candidate.enclose(env, &fx, n, nd).unwrap_or_else(none);
        let vc = self.candidate.enclose(env, &cs, n, 0).unwrap_or_else(none);
        let vfc = self.candidate.enclose(env, &fc, n, 0).unwrap_or_else(none);
        let k = self.contraction;
        (0..n)
            .map(|b| {
                let (lo, hi) = &boxes[b];
                let mut c = centres[b].clone();
                let mut xiv: Vec<Iv> = (0..d).map(|j| Iv::new(lo[j], hi[j])).collect();
                for e in &errors[b * ad..(b + 1) * ad] {
                    xiv.push(Iv::new(-e, *e));
                    c.push(0.0);
                }
                let c = &c;
                let g = vfx[b].sub(vx[b].scale(k));
                let gc = vfc[b].v.sub(vc[b].v.scale(k));
                let g_iv = g.mean_value(gc, &xiv, c);
                let v_iv = vx[b].mean_value(vc[b].v, &xiv, c);
                let mut f = [Iv::ZERO; MAX_DIM];
                for j in 0..d {
                    let mut fj = fx[b * d + j].mean_value(fc[b * d + j].v, &xiv, c);
                    if self.invariant[j] {
                        // The simulator clips this coordinate into the domain.
                        fj = fj.meet(Iv::new(self.domain[j].0, self.domain[j].1));
                    }
                    f[j] = fj;
                }
                let split = (0..d)
                    .max_by(|&i, &j| {
                        let wi = g.g[i].mag() * (hi[i] - lo[i]) + 1e-300 * (hi[i] - lo[i]);
                        let wj = g.g[j].mag() * (hi[j] - lo[j]) + 1e-300 * (hi[j] - lo[j]);
                        wi.total_cmp(&wj)
                    })
                    .unwrap_or(0);
                BoxBounds {
                    v: v_iv,
                    g_hi: if g_iv.hi.is_nan() {
                        f64::INFINITY
                    } else {
                        g_iv.hi
                    },
                    g_centre_lo: if gc.lo.is_nan() {
                        f64::NEG_INFINITY
                    } else {
                        gc.lo
                    },
                    v_centre: vc[b].v.mid(),
                    f,
                    split,
                }
            })
            .collect()
    }
}

/// `f` over chunks of 64 boxes, spread over all cores, results in the boxes' order.
fn par_chunks<T: Send>(
    boxes: &[(Vec<f64>, Vec<f64>)],
    f: impl Fn(&[(Vec<f64>, Vec<f64>)]) -> Vec<T> + Sync,
) -> Vec<T> {
    const CHUNK: usize = 64;
    let chunks: Vec<&[(Vec<f64>, Vec<f64>)]> = boxes.chunks(CHUNK).collect();
    let next = AtomicUsize::new(0);
    let threads = std::thread::available_parallelism()
        .map(|t| t.get())
        .unwrap_or(1)
        .min(chunks.len().max(1));
    let mut parts: Vec<Vec<(usize, Vec<T>)>> = Vec::new();
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut out = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        if i >= chunks.len() {
                            break;
                        }
                        out.push((i, f(chunks[i])));
                    }
                    out
                })
            })
            .collect();
        for h in handles {
            parts.push(h.join().expect("evaluation thread panicked"));
        }
    });
    let mut all: Vec<(usize, Vec<T>)> = parts.into_iter().flatten().collect();
    all.sort_by_key(|p| p.0);
    all.into_iter().flat_map(|p| p.1).collect()
}
