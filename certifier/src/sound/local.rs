//! Local exponential stability of the equilibrium: a contraction ellipsoid.
//!
//! Near the closed loop's fixed point the decrease condition on V cannot be proven by
//! boxes (G(x*) = aΔt·(V(x*) − offset) and V's minimum need not sit exactly at x*), so
//! the last step of the proof is a different one. With x̂ a Newton estimate of the fixed
//! point, J* the closed loop's Jacobian there and P the solution of the discrete
//! Lyapunov equation J*ᵀ P J* − P = −I (P = RᵀR), the ellipsoid
//! E = {x : ‖R(x − x̂)‖ ≤ ρ} is proven to satisfy, for every Jacobian J the interval
//! enclosure admits over E, ‖R J R⁻¹‖₂ ≤ q < 1, and q·ρ + δ ≤ ρ with δ ≥ ‖R(F(x̂) − x̂)‖
//! over every deployed action. By the mean-value theorem along segments (E is convex),
//! F maps E into itself; the exact-arithmetic loop has a unique fixed point x* in E
//! and converges to it at rate q per step (Banach), and the deployed loop is driven
//! into the R-ball of radius δ/(1 − q) around x̂.

use super::bounds::{ActionError, ClosedLoopBound};
use crate::candidates::Candidate;
use envs::interval::{Iv, Tv};
use envs::Env;
use nalgebra::DMatrix;

pub struct Ellipsoid {
    pub centre: Vec<f64>,
    pub r: DMatrix<f64>,
    pub radius: f64,
    pub contraction: f64,
    pub ultimate_radius: f64,
    pub box_lo: Vec<f64>,
    pub box_hi: Vec<f64>,
    /// Bounds of V over E's bounding box.
    pub v: Iv,
}

impl Ellipsoid {
    /// Whether the closed box lies inside E (every corner does; E is convex).
    pub fn contains_box(&self, lo: &[f64], hi: &[f64]) -> bool {
        let d = lo.len();
        // Quick reject on the bounding box.
        if (0..d).any(|k| lo[k] < self.box_lo[k] || hi[k] > self.box_hi[k]) {
            return false;
        }
        let r2 = Iv::point(self.radius).sqr().lo;
        (0..1usize << d).all(|corner| {
            let x: Vec<Iv> = (0..d)
                .map(|k| {
                    let v = if corner >> k & 1 == 1 { hi[k] } else { lo[k] };
                    Iv::point(v).sub(Iv::point(self.centre[k]))
                })
                .collect();
            let mut n2 = Iv::ZERO;
            for i in 0..d {
                let mut row = Iv::ZERO;
                for k in 0..d {
                    row = row.add(x[k].scale(self.r[(i, k)]));
                }
                n2 = n2.add(row.sqr());
            }
            n2.hi <= r2
        })
    }
}

/// Value and Jacobian (slope midpoints) of the closed loop at a point.
pub(crate) fn at_point(
    cl: &ClosedLoopBound,
    x: &[f64],
    how: ActionError,
) -> (Vec<Iv>, DMatrix<f64>) {
    let d = x.len();
    let xs = Tv::box_coordinates(x, x);
    let (_, f) = cl.step(&xs, 1, d, how);
    let j = DMatrix::from_fn(d, d, |i, k| f[i].g[k].mid());
    (f.iter().map(|t| t.v).collect(), j)
}

/// Newton's method on F(x) − x from `start`.
pub fn newton_fixed_point(cl: &ClosedLoopBound, start: &[f64], iterations: usize) -> Vec<f64> {
    let d = start.len();
    let mut x = start.to_vec();
    for _ in 0..iterations {
        let (f, j) = at_point(cl, &x, ActionError::Exact);
        let r = DMatrix::from_fn(d, 1, |i, _| f[i].mid() - x[i]);
        let Some(inv) = (j - DMatrix::identity(d, d)).try_inverse() else {
            break;
        };
        let step = inv * r;
        for i in 0..d {
            x[i] -= step[(i, 0)];
        }
        if step.norm() < 1e-15 {
            break;
        }
    }
    x
}

/// Upper bound on the spectral norm of every matrix in the interval matrix `m`
/// (entries as intervals, row-major `d × d`): ‖M_c‖₂ + ‖M_r‖_F, with ‖M_c‖₂ bounded in
/// interval arithmetic (closed form for d = 2, Gershgorin on M_cᵀM_c otherwise).
pub fn spectral_norm_bound(m: &[Iv], d: usize) -> f64 {
    let mc: Vec<f64> = m.iter().map(|x| x.mid()).collect();
    let mut fro = Iv::ZERO;
    for (x, c) in m.iter().zip(&mc) {
        let r = (x.hi - c).max(c - x.lo).next_up();
        fro = fro.add(Iv::point(r).sqr());
    }
    let rad = sqrt_up(fro.hi);
    // A = McᵀMc.
    let a = |i: usize, j: usize| {
        let mut s = Iv::ZERO;
        for k in 0..d {
            s = s.add(Iv::point(mc[k * d + i]).mul(Iv::point(mc[k * d + j])));
        }
        s
    };
    let lam = if d == 2 {
        let (p, q, r) = (a(0, 0), a(0, 1), a(1, 1));
        let half = p.sub(r).scale(0.5);
        let disc = half.sqr().add(q.sqr());
        p.add(r).scale(0.5).hi + sqrt_up(disc.hi)
    } else {
        let gershgorin = (0..d)
            .map(|i| {
                let mut s = 0.0f64;
                for j in 0..d {
                    s = (s + a(i, j).mag()).next_up();
                }
                s
            })
            .fold(0.0, f64::max);
        let aa: Vec<Iv> = (0..d * d).map(|k| a(k / d, k % d)).collect();
        verified_top_eigenvalue(&aa, d).map_or(gershgorin, |s| s.min(gershgorin))
    };
    (sqrt_up(lam.next_up()) + rad).next_up()
}

/// A proven upper bound s on the largest eigenvalue of the symmetric matrix enclosed by
/// `a` (row-major `d × d`, d ≤ 6), near the floating-point estimate: s·I − A is shown
/// positive definite by Sylvester's criterion, every leading principal minor's interval
/// above zero. Gershgorin's row sums, the fallback, overestimate it badly when the
/// matrix is far from diagonal (a slow closed loop's R J R⁻¹ in three dimensions).
fn verified_top_eigenvalue(a: &[Iv], d: usize) -> Option<f64> {
    if d > 6 || a.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let mid = DMatrix::from_fn(d, d, |i, j| 0.5 * (a[i * d + j].mid() + a[j * d + i].mid()));
    let top = mid.symmetric_eigen().eigenvalues.max();
    let scale = (0..d * d).map(|k| a[k].mag()).fold(0.0, f64::max);
    let s = top + 1e-12 * scale.max(f64::MIN_POSITIVE) + 1e-300;
    let b: Vec<Iv> = (0..d * d)
        .map(|k| {
            let (i, j) = (k / d, k % d);
            let x = a[k].neg();
            if i == j {
                x.add_scalar(s)
            } else {
                x
            }
        })
        .collect();
    (1..=d)
        .all(|m| {
            let rows: Vec<usize> = (0..m).collect();
            determinant(&b, d, &rows, &rows).lo > 0.0
        })
        .then_some(s.next_up())
}

/// The determinant of the submatrix of `b` (row-major, `d` columns) on `rows` × `cols`,
/// in interval arithmetic by Laplace expansion along the first row.
pub(crate) fn determinant(b: &[Iv], d: usize, rows: &[usize], cols: &[usize]) -> Iv {
    if rows.len() == 1 {
        return b[rows[0] * d + cols[0]];
    }
    let mut det = Iv::ZERO;
    for (k, &c) in cols.iter().enumerate() {
        let rest: Vec<usize> = cols.iter().copied().filter(|&x| x != c).collect();
        let term = b[rows[0] * d + c].mul(determinant(b, d, &rows[1..], &rest));
        det = if k % 2 == 0 {
            det.add(term)
        } else {
            det.sub(term)
        };
    }
    det
}

fn sqrt_up(x: f64) -> f64 {
    x.max(0.0).sqrt().next_up()
}

/// R (upper triangular) with RᵀR = P, P solving the discrete Lyapunov equation
/// (J/γ)ᵀP(J/γ) − P = −W for the diagonal weights W, as (I − Jᵀ⊗Jᵀ/γ²) vec(P) = vec(W).
/// Then ‖R J R⁻¹‖ < γ at the point where J is the Jacobian.
pub(crate) fn lyapunov_factor(
    j: &DMatrix<f64>,
    gamma: f64,
    weights: &[f64],
) -> Result<DMatrix<f64>, &'static str> {
    let d = j.nrows();
    let jt = j.transpose() / gamma;
    let kron = jt.kronecker(&jt);
    let lhs = DMatrix::identity(d * d, d * d) - kron;
    let rhs = DMatrix::from_fn(d * d, 1, |i, _| {
        if i % (d + 1) == 0 {
            weights[i / (d + 1)]
        } else {
            0.0
        }
    });
    let p = lhs
        .lu()
        .solve(&rhs)
        .ok_or("the Lyapunov equation at the equilibrium is singular")?;
    let p = DMatrix::from_fn(d, d, |i, k| 0.5 * (p[(i + k * d, 0)] + p[(k + i * d, 0)]));
    let chol = p
        .cholesky()
        .ok_or("the Lyapunov matrix at the equilibrium is not positive definite")?;
    Ok(chol.l().transpose())
}

/// Finds the largest proven contraction ellipsoid around the fixed point near the
/// environment's equilibrium, or says why there is none.
pub fn contraction_ellipsoid(
    env: &dyn Env,
    cl: &ClosedLoopBound,
    candidate: &dyn Candidate,
) -> Result<Ellipsoid, String> {
    let sp = env.spec();
    let d = sp.state_dim;
    let centre = newton_fixed_point(cl, &sp.equilibrium, 30);
    let (f, j) = at_point(cl, &centre, ActionError::Widen);
    let residual: f64 = (0..d).map(|i| (f[i].mid() - centre[i]).abs()).sum();
    if !residual.is_finite() || residual > 1e-6 {
        return Err(format!(
            "no fixed point of the closed loop was found near the equilibrium {:?} (Newton ended at {centre:?}, residual {residual:.2e})",
            sp.equilibrium
        ));
    }
    let moduli: Vec<f64> = j.complex_eigenvalues().iter().map(|z| z.norm()).collect();
    if moduli.iter().any(|&m| m >= 1.0) {
        return Err(format!(
            "the closed loop's fixed point near the equilibrium, {centre:?}, is not locally stable: its Jacobian's eigenvalue moduli are {moduli:?}"
        ));
    }
    // Discrete Lyapunov equation for J/γ, γ halfway between the spectral radius and 1:
    // (J/γ)ᵀ P (J/γ) − P = −I, as (I − Jᵀ⊗Jᵀ/γ²) vec(P) = vec(I). Then ‖R J R⁻¹‖ < γ at
    // the fixed point itself, leaving room 1 − γ for how J varies over E.
    let spectral_radius = moduli.iter().copied().fold(0.0, f64::max);
    let gamma = 0.5 * (1.0 + spectral_radius);
    let r = lyapunov_factor(&j, gamma, &vec![1.0; d])?;
    let p = r.transpose() * &r;
    let r_inv = r
        .clone()
        .try_inverse()
        .ok_or("the Lyapunov factor is singular")?;
    let p_inv = p.try_inverse().ok_or("the Lyapunov matrix is singular")?;
    // δ ≥ ‖R(F(x̂) − x̂)‖ over every deployed action.
    let delta = {
        let diff: Vec<Iv> = (0..d).map(|i| f[i].sub(Iv::point(centre[i]))).collect();
        let mut n2 = Iv::ZERO;
        for i in 0..d {
            let mut row = Iv::ZERO;
            for k in 0..d {
                row = row.add(diff[k].scale(r[(i, k)]));
            }
            n2 = n2.add(row.sqr());
        }
        sqrt_up(n2.hi)
    };
    // Try radii from a tenth of the domain down.
    let max_half: f64 = (0..d)
        .map(|k| 0.1 * (sp.domain[k].1 - sp.domain[k].0) / p_inv[(k, k)].sqrt())
        .fold(f64::INFINITY, f64::min);
    // Sub-boxes per axis of E's bounding box. The slope enclosures through the policy's
    // layers widen in proportion to a sub-box's width, so where six per axis leave the
    // bound on ‖RJR⁻¹‖ above what the offset allows, finer ones are tried before the
    // radius shrinks (three dimensions and more: the car's slices, whose lateral mode
    // contracts only at 0.92 a step; Pendulum's figures stay those of six).
    let subdivisions: &[usize] = if d >= 3 { &[6, 12, 24] } else { &[6] };
    let mut last_q = f64::NAN;
    let mut radius = max_half;
    for _ in 0..200 {
        let half: Vec<f64> = (0..d).map(|k| radius * p_inv[(k, k)].sqrt()).collect();
        let box_lo: Vec<f64> = (0..d).map(|k| (centre[k] - half[k]).next_down()).collect();
        let box_hi: Vec<f64> = (0..d).map(|k| (centre[k] + half[k]).next_up()).collect();
        for &sub in subdivisions {
            let subs = sub_boxes(&box_lo, &box_hi, sub);
            let count = subs.len();
            let xs: Vec<Tv> = subs
                .iter()
                .flat_map(|(lo, hi)| Tv::box_coordinates(lo, hi))
                .collect();
            let (_, fx) = cl.step(&xs, count, d, ActionError::Widen);
            let mut q: f64 = 0.0;
            for s in 0..count {
                // M = R·J·R⁻¹ in interval arithmetic.
                let jm: Vec<Iv> = (0..d * d).map(|e| fx[s * d + e / d].g[e % d]).collect();
                let mut rj = vec![Iv::ZERO; d * d];
                for i in 0..d {
                    for k in 0..d {
                        let mut acc = Iv::ZERO;
                        for l in 0..d {
                            acc = acc.add(jm[l * d + k].scale(r[(i, l)]));
                        }
                        rj[i * d + k] = acc;
                    }
                }
                let mut m = vec![Iv::ZERO; d * d];
                for i in 0..d {
                    for k in 0..d {
                        let mut acc = Iv::ZERO;
                        for l in 0..d {
                            acc = acc.add(rj[i * d + l].scale(r_inv[(l, k)]));
                        }
                        m[i * d + k] = acc;
                    }
                }
                q = q.max(spectral_norm_bound(&m, d));
            }
            last_q = q;
            if q < 1.0 && (q * radius + delta).next_up() <= radius {
                let v = v_over_box(env, candidate, &box_lo, &box_hi, 16);
                return Ok(Ellipsoid {
                    centre,
                    r,
                    radius,
                    contraction: q,
                    ultimate_radius: delta / (1.0 - q),
                    box_lo,
                    box_hi,
                    v,
                });
            }
            // Far off: finer sub-boxes will not close the gap at this radius.
            if q > 1.0 + 4.0 * (1.0 - gamma) {
                break;
            }
        }
        radius *= 0.8;
        if radius < 4.0 * delta / (1.0 - gamma) {
            break;
        }
    }
    Err(format!(
        "no contraction ellipsoid around the fixed point {centre:?} could be proven (spectral radius of the Jacobian there {spectral_radius:.4}, last bound on ‖RJR⁻¹‖ {last_q:.4} at R-radius {radius:.3e}, offset {delta:.2e})"
    ))
}

/// V over a box, as the hull of mean-value enclosures over `sub`^d sub-boxes.
pub fn v_over_box(
    env: &dyn Env,
    candidate: &dyn Candidate,
    lo: &[f64],
    hi: &[f64],
    sub: usize,
) -> Iv {
    v_over_boxes(env, candidate, &sub_boxes(lo, hi, sub))
}

/// V over the union of `boxes`, as the hull of their mean-value enclosures.
pub fn v_over_boxes(
    env: &dyn Env,
    candidate: &dyn Candidate,
    boxes: &[(Vec<f64>, Vec<f64>)],
) -> Iv {
    let Some((first, _)) = boxes.first() else {
        return Iv::new(f64::INFINITY, f64::NEG_INFINITY);
    };
    let d = first.len();
    let count = boxes.len();
    let mut xs = Vec::with_capacity(count * d);
    let mut cs = Vec::with_capacity(count * d);
    let mut centres = Vec::with_capacity(count);
    for (a, b) in boxes {
        xs.extend(Tv::box_coordinates(a, b));
        let c: Vec<f64> = a.iter().zip(b).map(|(p, q)| 0.5 * (p + q)).collect();
        cs.extend(c.iter().map(|&v| Tv::constant(Iv::point(v), 0)));
        centres.push(c);
    }
    let (Some(vx), Some(vc)) = (
        candidate.enclose(env, &xs, count, d),
        candidate.enclose(env, &cs, count, 0),
    ) else {
        return Iv::ENTIRE;
    };
    let mut out = Iv::new(f64::INFINITY, f64::NEG_INFINITY);
    for (i, ((a, b), c)) in boxes.iter().zip(&centres).enumerate() {
        let xiv: Vec<Iv> = (0..d).map(|k| Iv::new(a[k], b[k])).collect();
        let v = vx[i].mean_value(vc[i].v, &xiv, c);
        out = Iv::new(out.lo.min(v.lo), out.hi.max(v.hi));
    }
    out
}

/// The `sub`^d boxes that split `lo..hi` evenly along every axis (the last one per axis
/// ends exactly at `hi`, so they cover the box).
pub(crate) fn sub_boxes(lo: &[f64], hi: &[f64], sub: usize) -> Vec<(Vec<f64>, Vec<f64>)> {
    let d = lo.len();
    (0..sub.pow(d as u32))
        .map(|s| {
            let mut rem = s;
            let (mut a, mut b) = (vec![0.0; d], vec![0.0; d]);
            for k in 0..d {
                let i = rem % sub;
                rem /= sub;
                let w = (hi[k] - lo[k]) / sub as f64;
                a[k] = lo[k] + w * i as f64;
                b[k] = if i + 1 == sub {
                    hi[k]
                } else {
                    lo[k] + w * (i + 1) as f64
                };
            }
            (a, b)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The bound holds for every matrix of the interval matrix (dense samples), and for
    /// point matrices in 3 to 5 dimensions it is the spectral norm itself up to 1e-9
    /// relative, where Gershgorin on MᵀM overestimates far-from-diagonal matrices.
    #[test]
    fn spectral_norm_bound_encloses_and_is_tight_in_three_dimensions_and_more() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        for trial in 0..300 {
            let d = 3 + trial % 3;
            let width = if trial % 2 == 0 { 0.0 } else { 1e-3 };
            let lo: Vec<f64> = (0..d * d).map(|_| rng.gen_range(-1.5..1.5)).collect();
            let m: Vec<Iv> = lo.iter().map(|&l| Iv::new(l, l + width)).collect();
            let bound = spectral_norm_bound(&m, d);
            let norm_of = |x: &[f64]| DMatrix::from_row_slice(d, d, x).singular_values().max();
            for _ in 0..50 {
                let x: Vec<f64> = m.iter().map(|v| rng.gen_range(v.lo..=v.hi)).collect();
                assert!(norm_of(&x) <= bound, "{x:?}: {} > {bound}", norm_of(&x));
            }
            if width == 0.0 {
                let exact = norm_of(&lo);
                assert!(bound <= exact * (1.0 + 1e-9) + 1e-12, "{bound} vs {exact}");
            }
        }
    }
}
