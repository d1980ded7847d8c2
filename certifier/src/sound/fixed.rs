//! Every fixed point of the closed loop in the domain, by branch-and-bound on F(x) − x.
//!
//! A box is excluded when some coordinate of F(X) − X (mean-value form met with the plain
//! enclosure) cannot be zero — on a periodic axis, cannot be a whole number of periods.
//! What remains at the minimum width is grouped into connected clusters; each cluster is
//! one reported fixed point, proven to hold exactly one when the Krawczyk test passes
//! on the cluster's (slightly inflated) hull.

use super::bounds::{ActionError, ClosedLoopBound};
use super::local::newton_fixed_point;
use super::paving::{Cells, Geometry};
use envs::interval::{Iv, Tv, MAX_DIM};
use nalgebra::DMatrix;

pub struct FixedPointBox {
    pub lo: Vec<f64>,
    pub hi: Vec<f64>,
    pub estimate: Vec<f64>,
    pub proven: bool,
    pub eigenvalue_moduli: Vec<f64>,
}

/// Whether the interval `iv` can hold a multiple of `period` (0 only, when not periodic).
fn may_vanish(iv: Iv, periodic: bool, period: f64) -> bool {
    if !periodic {
        return iv.contains(0.0);
    }
    // Multiples k·P with P slightly above the float period, to be safe on both sides.
    let p_lo = period;
    let p_hi = period.next_up().next_up();
    let k_lo = (iv.lo / p_hi).floor() as i64 - 1;
    let k_hi = (iv.hi / p_lo).ceil() as i64 + 1;
    (k_lo..=k_hi).any(|k| {
        let (a, b) = if k >= 0 {
            (k as f64 * p_lo, k as f64 * p_hi)
        } else {
            (k as f64 * p_hi, k as f64 * p_lo)
        };
        iv.lo <= b && a <= iv.hi
    })
}

/// F(X) − X per coordinate over `n` boxes, as mean-value enclosures.
fn residuals(cl: &ClosedLoopBound, boxes: &[(Vec<f64>, Vec<f64>)]) -> Vec<[Iv; MAX_DIM]> {
    let d = cl.env.spec().state_dim;
    let mut out = Vec::with_capacity(boxes.len());
    for chunk in boxes.chunks(64) {
        let n = chunk.len();
        let mut xs = Vec::with_capacity(n * d);
        let mut cs = Vec::with_capacity(n * d);
        for (lo, hi) in chunk {
            // Slopes of x ↦ F(x) − x: F's slopes minus the identity.
            xs.extend(Tv::box_coordinates(lo, hi));
            cs.extend(
                lo.iter()
                    .zip(hi)
                    .map(|(a, b)| Tv::constant(Iv::point(0.5 * (a + b)), 0)),
            );
        }
        let (_, fx) = cl.step(&xs, n, d, ActionError::Exact);
        let (_, fc) = cl.step(&cs, n, 0, ActionError::Exact);
        for b in 0..n {
            let (lo, hi) = &chunk[b];
            let c: Vec<f64> = lo.iter().zip(hi).map(|(a, b)| 0.5 * (a + b)).collect();
            let xiv: Vec<Iv> = (0..d).map(|k| Iv::new(lo[k], hi[k])).collect();
            let mut r = [Iv::ZERO; MAX_DIM];
            for k in 0..d {
                let t = fx[b * d + k].sub(xs[b * d + k]);
                let tc = fc[b * d + k].v.sub(Iv::point(c[k]));
                r[k] = t.mean_value(tc, &xiv, &c);
            }
            out.push(r);
        }
    }
    out
}

/// Parallel [`residuals`].
fn residuals_par(cl: &ClosedLoopBound, boxes: &[(Vec<f64>, Vec<f64>)]) -> Vec<[Iv; MAX_DIM]> {
    let threads = std::thread::available_parallelism()
        .map(|t| t.get())
        .unwrap_or(1);
    let per = boxes.len().div_ceil(threads).max(1);
    std::thread::scope(|s| {
        let hs: Vec<_> = boxes
            .chunks(per)
            .map(|part| s.spawn(move || residuals(cl, part)))
            .collect();
        hs.into_iter()
            .flat_map(|h| h.join().expect("fixed-point thread panicked"))
            .collect()
    })
}

/// Searches D for fixed points; returns the clusters and how many boxes were evaluated.
pub fn find_fixed_points(
    cl: &ClosedLoopBound,
    geo: &Geometry,
    initial: u32,
    max_boxes: u64,
) -> (Vec<FixedPointBox>, u64, bool) {
    let d = geo.d;
    let step = geo.n / initial;
    let mut work: Vec<Cells> = Vec::new();
    let mut cur = vec![0u32; d];
    loop {
        let mut c = Cells {
            lo: [0; MAX_DIM],
            hi: [0; MAX_DIM],
        };
        for k in 0..d {
            c.lo[k] = cur[k] * step;
            c.hi[k] = (cur[k] + 1) * step;
        }
        work.push(c);
        let mut k = d;
        let mut done = true;
        while k > 0 {
            k -= 1;
            if cur[k] + 1 < initial {
                cur[k] += 1;
                done = false;
                break;
            }
            cur[k] = 0;
        }
        if done {
            break;
        }
    }
    let mut kept: Vec<Cells> = Vec::new();
    let mut evaluated = 0u64;
    let mut complete = true;
    while !work.is_empty() {
        let boxes: Vec<(Vec<f64>, Vec<f64>)> = work.iter().map(|c| geo.real(c)).collect();
        evaluated += boxes.len() as u64;
        let res = residuals_par(cl, &boxes);
        let mut next = Vec::new();
        for (c, r) in work.iter().zip(&res) {
            let possible = (0..d)
                .all(|k| may_vanish(r[k], geo.periodic[k], geo.width[k]) || !r[k].is_finite());
            if !possible {
                continue;
            }
            // Split the widest axis (in cells) until the finest level.
            let k = (0..d).max_by_key(|&k| c.hi[k] - c.lo[k]).unwrap_or(0);
            if c.hi[k] - c.lo[k] <= 1 || evaluated >= max_boxes {
                if evaluated >= max_boxes && c.hi[k] - c.lo[k] > 1 {
                    complete = false;
                }
                kept.push(*c);
                continue;
            }
            let mid = (c.lo[k] + c.hi[k]) / 2;
            let (mut a, mut b) = (*c, *c);
            a.hi[k] = mid;
            b.lo[k] = mid;
            next.push(a);
            next.push(b);
        }
        work = next;
    }
    // Clusters of touching boxes.
    let mut label = vec![usize::MAX; kept.len()];
    let mut clusters: Vec<Vec<usize>> = Vec::new();
    for i in 0..kept.len() {
        if label[i] != usize::MAX {
            continue;
        }
        let id = clusters.len();
        let mut stack = vec![i];
        label[i] = id;
        let mut members = Vec::new();
        while let Some(j) = stack.pop() {
            members.push(j);
            for k in 0..kept.len() {
                if label[k] == usize::MAX && geo.touch(&kept[j], &kept[k]) {
                    label[k] = id;
                    stack.push(k);
                }
            }
        }
        clusters.push(members);
    }
    let out = clusters
        .iter()
        .map(|members| {
            let mut lo = vec![f64::INFINITY; d];
            let mut hi = vec![f64::NEG_INFINITY; d];
            for &m in members {
                let (a, b) = geo.real(&kept[m]);
                for k in 0..d {
                    lo[k] = lo[k].min(a[k]);
                    hi[k] = hi[k].max(b[k]);
                }
            }
            let start: Vec<f64> = (0..d).map(|k| 0.5 * (lo[k] + hi[k])).collect();
            let estimate = newton_fixed_point(cl, &start, 30);
            let proven = krawczyk(cl, &lo, &hi, &estimate);
            let moduli = {
                let xs = Tv::box_coordinates(&estimate, &estimate);
                let (_, f) = cl.step(&xs, 1, d, ActionError::Exact);
                let j = DMatrix::from_fn(d, d, |i, k| f[i].g[k].mid());
                let mut m: Vec<f64> = j.complex_eigenvalues().iter().map(|z| z.norm()).collect();
                m.sort_by(f64::total_cmp);
                m
            };
            FixedPointBox {
                lo,
                hi,
                estimate,
                proven,
                eigenvalue_moduli: moduli,
            }
        })
        .collect();
    (out, evaluated, complete)
}

/// The Krawczyk test for f(x) = F(x) − x on the hull `lo..hi` inflated by half its
/// width: K = x̃ − Y f(x̃) + (I − Y·J_f(X))(X − x̃) ⊂ int X proves exactly one zero in X.
fn krawczyk(cl: &ClosedLoopBound, lo: &[f64], hi: &[f64], est: &[f64]) -> bool {
    let d = lo.len();
    let pad: Vec<f64> = (0..d).map(|k| 0.5 * (hi[k] - lo[k]).max(1e-9)).collect();
    let xl: Vec<f64> = (0..d).map(|k| lo[k].min(est[k]) - pad[k]).collect();
    let xh: Vec<f64> = (0..d).map(|k| hi[k].max(est[k]) + pad[k]).collect();
    let xs = Tv::box_coordinates(&xl, &xh);
    let (_, fx) = cl.step(&xs, 1, d, ActionError::Exact);
    let ps = Tv::box_coordinates(est, est);
    let (_, fp) = cl.step(&ps, 1, d, ActionError::Exact);
    let jc = DMatrix::from_fn(d, d, |i, k| {
        fp[i].g[k].mid() - if i == k { 1.0 } else { 0.0 }
    });
    let Some(y) = jc.try_inverse() else {
        return false;
    };
    let fe: Vec<Iv> = (0..d).map(|i| fp[i].v.sub(Iv::point(est[i]))).collect();
    (0..d).all(|i| {
        let mut k = Iv::point(est[i]);
        for l in 0..d {
            k = k.sub(fe[l].scale(y[(i, l)]));
        }
        for j in 0..d {
            // (I − Y·J_f)_{ij}
            let mut m = Iv::point(if i == j { 1.0 } else { 0.0 });
            for l in 0..d {
                let jf = fx[l].g[j].sub(Iv::point(if l == j { 1.0 } else { 0.0 }));
                m = m.sub(jf.scale(y[(i, l)]));
            }
            k = k.add(m.mul(Iv::new(xl[j], xh[j]).sub(Iv::point(est[j]))));
        }
        xl[i] < k.lo && k.hi < xh[i]
    })
}
