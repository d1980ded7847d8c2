//! The cells of a grid over the domain (row-major, last axis fastest) and the first stage
//! of every grid computation: V and its discretised Lie derivative at each cell centre.

// Loops over state axes index several parallel arrays at once; indices read clearer.
#![allow(clippy::needless_range_loop)]

use crate::candidates::Candidate;
use crate::closed_loop::closed_loop_step;
use envs::Env;
use nn::Policy;

/// A cell grid over a box, row-major with the last axis fastest. Periodic axes wrap:
/// their first and last cells are neighbours and they have no boundary.
pub(crate) struct Grid {
    pub(crate) n: Vec<usize>,
    pub(crate) lo: Vec<f64>,
    pub(crate) h: Vec<f64>,
    pub(crate) periodic: Vec<bool>,
    pub(crate) strides: Vec<usize>,
    pub(crate) total: usize,
}

impl Grid {
    pub(crate) fn of(spec: &envs::EnvSpec, n: &[usize]) -> Self {
        let mut g = Self::new(&spec.domain, n);
        g.periodic = spec.periodic.clone();
        g
    }
    pub(crate) fn new(domain: &[(f64, f64)], n: &[usize]) -> Self {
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
    pub(crate) fn coords(&self, mut idx: usize, out: &mut [usize]) {
        for i in 0..self.n.len() {
            out[i] = idx / self.strides[i];
            idx %= self.strides[i];
        }
    }
    pub(crate) fn centre(&self, idx: usize, out: &mut [f64]) {
        let mut rem = idx;
        for i in 0..self.n.len() {
            let k = rem / self.strides[i];
            rem %= self.strides[i];
            out[i] = self.lo[i] + (k as f64 + 0.5) * self.h[i];
        }
    }
    pub(crate) fn cell_of(&self, x: &[f64]) -> Option<usize> {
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
    pub(crate) fn cell_volume(&self) -> f64 {
        self.h.iter().product()
    }
    pub(crate) fn on_boundary(&self, idx: usize, scratch: &mut [usize], faces: &[bool]) -> bool {
        self.coords(idx, scratch);
        scratch
            .iter()
            .zip(&self.n)
            .zip(faces)
            .any(|((&k, &n), &f)| f && (k == 0 || k + 1 == n))
    }
    /// Calls `f` for each of the up to 3^d − 1 neighbours of `idx`.
    pub(crate) fn for_neighbours(
        &self,
        idx: usize,
        scratch: &mut [usize],
        mut f: impl FnMut(usize),
    ) {
        self.for_neighbours_at(idx, scratch, |j, _| f(j));
    }
    /// As [`Grid::for_neighbours`], also passing the distance between the two centres.
    pub(crate) fn for_neighbours_at(
        &self,
        idx: usize,
        scratch: &mut [usize],
        mut f: impl FnMut(usize, f64),
    ) {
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
    pub(crate) fn cell_radius(&self) -> f64 {
        0.5 * self.h.iter().map(|h| h * h).sum::<f64>().sqrt()
    }
    /// For each cell, the largest slope |g(j) − g(i)| / dist(i, j) to a neighbour.
    pub(crate) fn local_slopes(&self, g: &[f64]) -> Vec<f64> {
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
