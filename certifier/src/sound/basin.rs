//! Stage 2b: the quadratic basin T ⊇ E, for a critic whose minimum is not at x*.
//!
//! At a local minimum of V no motion lowers V, so a box holding one cannot be proven to
//! satisfy the decrease condition. When V's minimum near the closed loop's fixed point
//! x* lies outside the contraction ellipsoid E (the car's critic has its minimum 3 mm
//! from x*, just outside E), no level above V's maximum on E can be proven from V, at
//! any budget. What is provable there is the decrease of E's own quadratic,
//! Q(x) = ‖R(x − x*)‖²: it has its minimum at x* by construction, and it falls along
//! the closed loop well beyond E, because E asks for a contraction bound on every
//! Jacobian over the whole set while Q's decrease is a condition at each point.
//!
//! So T = {Q ≤ ρ_T²} is proven here by boxes, as S is by the level search: every box
//! that meets T and is not inside E has Q(F(x)) − Q(x) ≤ −ε_box < 0 over the whole box
//! (interval arithmetic, mean-value form, the deployed inference's action error
//! included). Then F maps T into itself (Q falls), no fixed point lies in T \ E, and a
//! trajectory from T is in E within ⌈ρ_T²/ε⌉ steps, ε the smallest margin. T lies in D.
//!
//! E's quadratic need not be the one that reaches far enough: on the car's seeds 1, 3
//! and 4 it stops falling about 0.11 from x* (in E's R-norm) while V fails out to
//! 0.12–0.16. So T's quadratic Q' = ‖R'(x − x*)‖² is chosen by a sample: E's own when it
//! falls at every sampled point out to where T must reach, else, among the Lyapunov
//! factors R' of the Jacobian at x* for the axis weights [`BASIN_WEIGHTS`] (every
//! combination) and the γs of [`BASIN_GAMMAS`], the one that reaches farthest relative
//! to what T needs. The sample only chooses; the proof is the boxes', and E ⊂ T is
//! proven (λP − P' positive definite with λρ_E² ≤ ρ_T²), so that F(E) ⊂ E ⊂ T. The level search then uses T where it would use E: V's decrease is
//! needed only outside T, and the level must exceed V's maximum over T, so T ⊂ S.
//!
//! T is grown only when V's minimum near x* lies outside E, and only as far as needed: a
//! larger T raises the lowest level the search may settle on. Two things say how far V
//! fails near x*, both only to choose T's radius (nothing sampled enters the proof):
//! V's minimum (no box holding it can be proven), and the farthest point of a sample
//! around E where V does not fall along the closed loop. Sampled violations alone do
//! not call for T: next to E the funnel proves what V cannot, and a T built for them
//! raised the level past what the search could prove on Pendulum's fixture. Pendulum's
//! critic has its minimum in E, and its certificate is unchanged.

use super::bounds::ClosedLoopBound;
use super::local::Ellipsoid;
use super::paving::{BoxBounds, Evaluator};
use crate::candidates::Candidate;
use envs::interval::{Iv, Tv};
use envs::Env;
use nalgebra::DMatrix;

/// How far T may reach: at most this many times E's R-radius, which is also how far the
/// sample around E reaches. Beyond, V's own decrease has the margin the paving resolves,
/// or the critic is too far off x* to be helped. T's quadratic may be more elongated than
/// E's, and the sample reaches only ‖RR'⁻¹‖⁻¹ of this in its norm: at 16 the car's seed
/// 3 got T out to 0.017 in the quadratic chosen, where it needed 0.027 (README).
pub const BASIN_REACH: f64 = 48.0;

/// T's radius is this many times the R-distance of V's minimum from x* (capped by what
/// is proven): the boxes around the minimum where V cannot fall must lie inside T too.
pub const BASIN_MARGIN: f64 = 2.0;

/// T's radius is at least this many times the R-distance of the farthest sampled point
/// where V does not fall: the level search needs V's decrease over whole boxes outside
/// T, so the region where it fails must lie inside T with room for those boxes.
pub const BASIN_VIOLATION_MARGIN: f64 = 1.5;

/// Points sampled between E and [`BASIN_REACH`]·ρ_E to find where V does not fall.
pub const BASIN_SAMPLES: usize = 20_000;

/// Boxes the proof of T may evaluate. A box at whose centre Q does not fall caps T's
/// radius at once, so the budget goes to boxes that can still be proven.
pub const BASIN_MAX_BOXES: u64 = 1_600_000;

/// Bisections of T's bounding box per axis, at most: a box this small that is still
/// undecided caps T's radius below it.
pub const BASIN_MAX_DEPTH: u32 = 12;

/// Q(x) = ‖R(x − x*)‖², E's quadratic, as a candidate with an interval extension.
pub struct EllipsoidQuadratic {
    pub centre: Vec<f64>,
    pub r: DMatrix<f64>,
}

impl EllipsoidQuadratic {
    pub fn of(e: &Ellipsoid) -> Self {
        Self {
            centre: e.centre.clone(),
            r: e.r.clone(),
        }
    }
    /// The R-norm ‖R(x − x*)‖ at a point (floating point, for choosing radii only).
    pub fn norm_at(&self, x: &[f64]) -> f64 {
        let d = self.centre.len();
        let dx = DMatrix::from_fn(d, 1, |i, _| x[i] - self.centre[i]);
        (&self.r * dx).norm()
    }
}

impl Candidate for EllipsoidQuadratic {
    fn name(&self) -> &str {
        "ellipsoid-quadratic"
    }
    fn values(&self, _env: &dyn Env, states: &[f64]) -> Vec<f64> {
        let d = self.centre.len();
        states.chunks(d).map(|x| self.norm_at(x).powi(2)).collect()
    }
    fn enclose(&self, _env: &dyn Env, x: &[Tv], n: usize, nd: usize) -> Option<Vec<Tv>> {
        let d = self.centre.len();
        Some(
            (0..n)
                .map(|b| {
                    let dx: Vec<Tv> = (0..d)
                        .map(|k| x[b * d + k].add_scalar(-self.centre[k]))
                        .collect();
                    let mut q = Tv::constant(Iv::ZERO, nd);
                    for i in 0..d {
                        let mut row = Tv::constant(Iv::ZERO, nd);
                        for k in 0..d {
                            row = row.add(dx[k].scale(self.r[(i, k)]));
                        }
                        q = q.add(row.sqr());
                    }
                    q
                })
                .collect(),
        )
    }
}

/// A box as its lower and upper corners.
type BoxPair = (Vec<f64>, Vec<f64>);

/// What the proof of T established.
pub struct Basin {
    /// T itself, with E's centre and R, T's radius and bounding box, and V's bounds over
    /// the boxes that cover T.
    pub set: Ellipsoid,
    /// Boxes evaluated, and the boxes that cover T \ E with Q's decrease proven.
    pub evaluated: u64,
    pub proven_boxes: u64,
    /// Every trajectory from T is in E after at most this many steps.
    pub max_steps: u64,
    /// The R-distance from x* of V's minimum near x*, which T was grown to hold.
    pub v_minimum_radius: f64,
    /// The R-distance from x* of the farthest sampled point near E where V does not
    /// fall (0 when there is none), which T was grown to hold too.
    pub violation_radius: f64,
    /// Why T is not larger.
    pub limited_by: String,
    /// V's least value at sampled points outside T: the points sampled around E and
    /// [`BASIN_SAMPLES`] uniform points of D. Not a bound; the level search uses it only
    /// to choose its offset (see [`Basin::level_offset`]), and checks W ≥ 0 box by box.
    pub v_sampled_outside: f64,
}

impl Basin {
    /// The offset v₀ of W = V − v₀ for the level search outside T: most of the way from
    /// V's lower bound over T's covering boxes (loose: interval bounds over whole boxes)
    /// up to V's least sampled value outside T. The rate condition W(F) < (1 − aΔt)·W asks
    /// for a fall of aΔt·(V − v₀), so a loose v₀ makes it fail where V does fall (the
    /// car's seed 3: a fall of 2.9e-4 where 1.1e-3 was asked). A v₀ above V somewhere in
    /// S \ T is no unsoundness: the search checks W ≥ 0 on every box and stops there.
    pub fn level_offset(&self) -> f64 {
        let lo = self.set.v.lo;
        if self.v_sampled_outside.is_finite() && self.v_sampled_outside > lo {
            offset_toward(lo, self.v_sampled_outside)
        } else {
            lo
        }
    }
}

/// Most of the way from `floor` (V's lower bound over the target) up to `least`, the
/// least V known outside it: the level search's offset, first from samples
/// ([`Basin::level_offset`]) and again from a box that stopped a search.
pub fn offset_toward(floor: f64, least: f64) -> f64 {
    floor + 0.9 * (least - floor)
}

/// V's lowest point near x*: a pattern search from x* in E's coordinates, within
/// `reach`·ρ_E. Returns the point.
fn v_minimum_near(
    env: &dyn Env,
    candidate: &dyn Candidate,
    q: &EllipsoidQuadratic,
    e: &Ellipsoid,
    reach: f64,
) -> Vec<f64> {
    let d = e.centre.len();
    let r_inv =
        e.r.clone()
            .try_inverse()
            .unwrap_or_else(|| DMatrix::zeros(d, d));
    let mut best = e.centre.clone();
    let mut best_v = candidate.values(env, &best)[0];
    let mut step = 0.5 * e.radius;
    while step > 1e-3 * e.radius {
        // The 2d axis moves of R-length `step` (along R⁻¹'s columns).
        let mut probes = Vec::with_capacity(2 * d * d);
        for k in 0..d {
            for s in [-1.0, 1.0] {
                for i in 0..d {
                    probes.push(best[i] + s * step * r_inv[(i, k)]);
                }
            }
        }
        let vs = candidate.values(env, &probes);
        let mut moved = false;
        for (p, &v) in probes.chunks(d).zip(&vs) {
            if v < best_v && q.norm_at(p) <= reach * e.radius {
                best_v = v;
                best = p.to_vec();
                moved = true;
            }
        }
        if !moved {
            step *= 0.5;
        }
    }
    best
}

/// [`BASIN_SAMPLES`] points between E and `reach`·ρ_E (in D), their images under the
/// closed loop, and whether V does not fall there as the level search needs it to,
/// V(F(x)) − v_lo ≥ contraction·(V(x) − v_lo) with v_lo V's lower bound on E. The radii
/// are log-uniform, so every shell near E is looked at as closely as the far ones. A
/// fixed seed: the same checkpoint gets the same T. Nothing sampled enters the proof.
struct Sample {
    points: Vec<f64>,
    images: Vec<f64>,
    v_fails: Vec<bool>,
}

fn sample_near(
    env: &dyn Env,
    policy: &nn::Policy,
    candidate: &dyn Candidate,
    e: &Ellipsoid,
    reach: f64,
    contraction: f64,
) -> Option<Sample> {
    use rand::{Rng, SeedableRng};
    let sp = env.spec();
    let d = e.centre.len();
    let r_inv = e.r.clone().try_inverse()?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(0x7ba5_1a00);
    let mut points = Vec::with_capacity(BASIN_SAMPLES * d);
    let mut count = 0;
    while count < BASIN_SAMPLES {
        // A direction uniform on the sphere (rejection from the cube), a log-uniform
        // R-radius, and the point x* + R⁻¹u.
        let u: Vec<f64> = (0..d).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let n = u.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !(n > 1e-3 && n <= 1.0) {
            continue;
        }
        let r = e.radius * reach.powf(rng.gen_range(0.0..1.0));
        let x: Vec<f64> = (0..d)
            .map(|i| e.centre[i] + (0..d).map(|k| r_inv[(i, k)] * u[k] * r / n).sum::<f64>())
            .collect();
        if (0..d).any(|k| !(x[k] >= sp.domain[k].0 && x[k] <= sp.domain[k].1)) {
            continue;
        }
        points.extend_from_slice(&x);
        count += 1;
    }
    let v = candidate.values(env, &points);
    let mut images = points.clone();
    crate::closed_loop::closed_loop_step(env, policy, &mut images);
    for x in images.chunks_mut(d) {
        env.canonicalize(x);
    }
    let v_next = candidate.values(env, &images);
    let v_lo = e.v.lo;
    let v_fails = v
        .iter()
        .zip(&v_next)
        .map(|(v, vn)| !(*vn - v_lo < contraction * (*v - v_lo)))
        .collect();
    Some(Sample {
        points,
        images,
        v_fails,
    })
}

/// The weights of the Lyapunov equations whose solutions are tried as T's quadratic,
/// per state axis (all combinations, up to [`BASIN_WEIGHTED_MAX_DIM`] dimensions).
pub const BASIN_WEIGHTS: [f64; 5] = [0.01, 0.1, 1.0, 10.0, 100.0];

/// Where γ lies between the spectral radius at x* and 1 in the Lyapunov equations tried.
pub const BASIN_GAMMAS: [f64; 3] = [0.5, 0.75, 0.9];

/// Up to this many state dimensions, T's quadratic is chosen among the weighted
/// Lyapunov solutions; above, T uses E's.
pub const BASIN_WEIGHTED_MAX_DIM: usize = 4;

/// What the sample says of one quadratic Q' = ‖R'(x − x*)‖² for T.
struct QuadraticFit {
    r: DMatrix<f64>,
    /// The R'-radius T must reach: past V's minimum and the points where V does not
    /// fall (with their margins), and past E.
    needed: f64,
    /// The R'-radius below which Q' falls at every sampled point and the sample reaches
    /// everywhere.
    front: f64,
    /// That, and T's bounding box lies in D.
    feasible: f64,
    /// The R'-radius up to which T's bounding box lies in D and the sample reaches.
    in_domain: f64,
    v_min_r: f64,
    violation_r: f64,
}

fn fit(
    r: DMatrix<f64>,
    e: &Ellipsoid,
    sample: &Sample,
    v_min: &[f64],
    domain: &[(f64, f64)],
) -> Option<QuadraticFit> {
    let d = e.centre.len();
    let q = EllipsoidQuadratic {
        centre: e.centre.clone(),
        r,
    };
    let e_r_inv = e.r.clone().try_inverse()?;
    let r_inv = q.r.clone().try_inverse()?;
    // ‖RR'⁻¹‖ says how far the sample (an R-ball) reaches in R'.
    let shrink = (&e.r * &r_inv).singular_values().max();
    let reach = BASIN_REACH * e.radius / shrink;
    let mut front = reach;
    let mut violation_r: f64 = 0.0;
    for (i, (x, y)) in sample
        .points
        .chunks(d)
        .zip(sample.images.chunks(d))
        .enumerate()
    {
        let qx = q.norm_at(x);
        if q.norm_at(y) >= qx && !e.contains_box(x, x) {
            front = front.min(qx);
        }
        if sample.v_fails[i] && !e.contains_box(x, x) {
            violation_r = violation_r.max(qx);
        }
    }
    let p_inv = (q.r.transpose() * &q.r).try_inverse()?;
    let in_domain = (0..d)
        .map(|k| {
            let room = (e.centre[k] - domain[k].0).min(domain[k].1 - e.centre[k]);
            0.99 * room / p_inv[(k, k)].sqrt()
        })
        .fold(f64::INFINITY, f64::min);
    let v_min_r = q.norm_at(v_min);
    // ‖R'R⁻¹‖·ρ_E: how far E reaches in R'.
    let e_reach = e.radius * (&q.r * &e_r_inv).singular_values().max();
    Some(QuadraticFit {
        needed: (BASIN_MARGIN * v_min_r)
            .max(BASIN_VIOLATION_MARGIN * violation_r)
            .max(1.05 * e_reach),
        front,
        feasible: front.min(in_domain),
        in_domain: in_domain.min(reach),
        v_min_r,
        violation_r,
        r: q.r,
    })
}

/// Whether E ⊂ T' = {‖R'(x − x*)‖ ≤ ρ}: λ·P − P' is proven positive definite (interval
/// Sylvester criterion, P = RᵀR and P' = R'ᵀR' in interval arithmetic) for a λ with
/// λ·ρ_E² ≤ ρ², so Q' ≤ λ·Q ≤ λ·ρ_E² ≤ ρ² on E.
fn contains_e(e: &Ellipsoid, r: &DMatrix<f64>, rho: f64) -> bool {
    if r == &e.r {
        // Q' is Q: E ⊂ T exactly when ρ_E ≤ ρ.
        return Iv::point(e.radius).sqr().hi <= Iv::point(rho).sqr().lo;
    }
    let d = e.centre.len();
    let gram = |m: &DMatrix<f64>| -> Vec<Iv> {
        (0..d * d)
            .map(|q| {
                let (i, j) = (q / d, q % d);
                let mut s = Iv::ZERO;
                for k in 0..d {
                    s = s.add(Iv::point(m[(k, i)]).mul(Iv::point(m[(k, j)])));
                }
                s
            })
            .collect()
    };
    let (p, p2) = (gram(&e.r), gram(r));
    let Some(e_r_inv) = e.r.clone().try_inverse() else {
        return false;
    };
    let top = (r * e_r_inv).singular_values().max().powi(2);
    let lambda = top * (1.0 + 1e-6) + 1e-300;
    if !(Iv::point(lambda).mul(Iv::point(e.radius).sqr()).hi <= Iv::point(rho).sqr().lo) {
        return false;
    }
    let m: Vec<Iv> = (0..d * d).map(|q| p[q].scale(lambda).sub(p2[q])).collect();
    (1..=d).all(|k| {
        let rows: Vec<usize> = (0..k).collect();
        super::local::determinant(&m, d, &rows, &rows).lo > 0.0
    })
}

/// Proves T, or returns None when V's minimum near x* lies in E (T is not needed).
/// `contraction` is the level search's decrease factor for W = V − v_offset.
pub fn quadratic_basin(
    env: &dyn Env,
    policy: &nn::Policy,
    candidate: &dyn Candidate,
    e: &Ellipsoid,
    contraction: f64,
) -> Result<Option<Basin>, String> {
    let sp = env.spec();
    let d = sp.state_dim;
    let v_min = v_minimum_near(env, candidate, &EllipsoidQuadratic::of(e), e, BASIN_REACH);
    let Some(sample) = sample_near(env, policy, candidate, e, BASIN_REACH, contraction) else {
        return Err("E's quadratic is singular".into());
    };
    let own =
        fit(e.r.clone(), e, &sample, &v_min, &sp.domain).ok_or("E's quadratic is singular")?;
    // Only V's minimum decides whether T is built: next to E the funnel proves what V
    // cannot, and a T built for sampled violations alone raised the level past what the
    // search could prove on Pendulum's fixture and the README's worked example. Once T
    // is needed, the violations size it too.
    if own.v_min_r <= e.radius {
        return Ok(None);
    }
    // T's quadratic: E's own where the sample says it falls as far as T must reach (it
    // keeps T closest to E; D's faces limit every quadratic alike), else the weighted
    // Lyapunov solution the sample likes best.
    let cl = ClosedLoopBound::new(env, policy).map_err(|e| e.to_string())?;
    let mut chosen = own;
    if chosen.front < chosen.needed && d <= BASIN_WEIGHTED_MAX_DIM {
        let (_, j) = super::local::at_point(&cl, &e.centre, super::bounds::ActionError::Exact);
        let rho_j = j
            .complex_eigenvalues()
            .iter()
            .map(|z| z.norm())
            .fold(0.0, f64::max);
        let mut best = chosen.feasible / chosen.needed;
        for g in BASIN_GAMMAS {
            let gamma = rho_j + g * (1.0 - rho_j);
            for combo in 0..BASIN_WEIGHTS.len().pow(d as u32) {
                let w: Vec<f64> = (0..d)
                    .map(|k| {
                        BASIN_WEIGHTS
                            [combo / BASIN_WEIGHTS.len().pow(k as u32) % BASIN_WEIGHTS.len()]
                    })
                    .collect();
                let Ok(r) = super::local::lyapunov_factor(&j, gamma, &w) else {
                    continue;
                };
                if let Some(f) = fit(r, e, &sample, &v_min, &sp.domain) {
                    let score = f.feasible / f.needed;
                    if score > best {
                        best = score;
                        chosen = f;
                    }
                }
            }
        }
    }
    let (v_min_r, violation_r) = (chosen.v_min_r, chosen.violation_r);
    let q = EllipsoidQuadratic {
        centre: e.centre.clone(),
        r: chosen.r,
    };
    // T's bounding box must lie in D: T ⊂ D, so F maps T into T ⊂ D.
    let p_inv = (q.r.transpose() * &q.r)
        .try_inverse()
        .ok_or("T's quadratic is singular")?;
    let axis = |k: usize| p_inv[(k, k)].sqrt();
    let cap = chosen.needed.min(chosen.in_domain);
    let half: Vec<f64> = (0..d).map(|k| cap * axis(k)).collect();
    let lo: Vec<f64> = (0..d)
        .map(|k| (e.centre[k] - half[k].next_up()).next_down())
        .collect();
    let hi: Vec<f64> = (0..d)
        .map(|k| (e.centre[k] + half[k].next_up()).next_up())
        .collect();
    let min_width: Vec<f64> = (0..d)
        .map(|k| (hi[k] - lo[k]) / f64::from(1u32 << BASIN_MAX_DEPTH))
        .collect();
    let ev = Evaluator {
        env,
        closed_loop: cl,
        candidate: &q,
        contraction: 1.0,
        invariant: sp.invariant.clone(),
        domain: sp.domain.clone(),
    };
    // ρ² so far: every box that meets {Q ≤ rho2} and is not in E is proven.
    let mut rho2 = Iv::point(cap).sqr().lo;
    let mut limited_by = if chosen.in_domain < chosen.needed {
        format!(
            "D's faces or the sample's reach ({BASIN_REACH}× E's radius), at R'-radius {cap:.4e}, short of the {:.4e} that {BASIN_MARGIN}× the R-distance of V's minimum near x* ({v_min_r:.4e}) and {BASIN_VIOLATION_MARGIN}× that of the farthest sampled point where V does not fall ({violation_r:.4e}) ask for",
            chosen.needed
        )
    } else {
        format!(
            "nothing below its cap: {BASIN_MARGIN}× the R-distance of V's minimum near x* ({v_min_r:.4e}) or {BASIN_VIOLATION_MARGIN}× that of the farthest sampled point where V does not fall ({violation_r:.4e}), at most {BASIN_REACH}× E's radius"
        )
    };
    let mut pending: Vec<BoxPair> = super::local::sub_boxes(&lo, &hi, 4);
    // Proven boxes with Q's lower bound over them and their margin ε_box.
    let mut proven: Vec<(BoxPair, f64, f64)> = Vec::new();
    let mut evaluated = 0u64;
    while !pending.is_empty() {
        let bounds = ev.evaluate(&pending);
        evaluated += pending.len() as u64;
        // Inner boxes first: where the budget runs out, it caps T's radius at the
        // innermost box left undecided, so it is spent from the inside out.
        let mut round: Vec<(BoxPair, BoxBounds)> = pending.into_iter().zip(bounds).collect();
        round.sort_by(|a, b| a.1.v.lo.total_cmp(&b.1.v.lo));
        let mut next = Vec::new();
        for (b, bb) in round {
            // bb.v encloses Q over the box, bb.g_hi bounds Q(F(x)) − Q(x).
            if bb.v.lo > rho2 || e.contains_box(&b.0, &b.1) {
                continue;
            }
            if bb.g_hi < 0.0 {
                proven.push((b, bb.v.lo, -bb.g_hi));
                continue;
            }
            if bb.g_centre_lo >= 0.0 && bb.v_centre < rho2 {
                // Q does not fall at the centre: T stops short of it now, so the budget
                // is not spent refining what lies beyond. The rest of the box below the
                // new radius is still to be proven (lowering ρ² never undoes a proof).
                rho2 = (bb.v_centre * (1.0 - 1e-12)).max(0.0);
                limited_by = format!(
                    "Q does not fall at the centre of the box [{}], at R-distance {:.4e}",
                    super::fmt_box(&b.0, &b.1),
                    rho2.sqrt()
                );
            }
            let splittable = (0..d).any(|k| b.1[k] - b.0[k] > 1.5 * min_width[k]);
            if splittable && evaluated + 2 * (next.len() as u64 + 1) <= BASIN_MAX_BOXES {
                // Along the axis where the decrease bound's slope times the width is
                // largest (as the level search splits), else the longest one.
                let k = if b.1[bb.split] - b.0[bb.split] > 1.5 * min_width[bb.split] {
                    bb.split
                } else {
                    (0..d)
                        .max_by(|&a, &c| {
                            ((b.1[a] - b.0[a]) / min_width[a])
                                .total_cmp(&((b.1[c] - b.0[c]) / min_width[c]))
                        })
                        .expect("d ≥ 1")
                };
                let mid = 0.5 * (b.0[k] + b.1[k]);
                let (mut left, mut right) = (b.clone(), b.clone());
                left.1[k] = mid;
                right.0[k] = mid;
                next.push(left);
                next.push(right);
            } else {
                // Undecided at the smallest width or the budget: T stops short of it.
                let below = bb.v.lo.max(0.0).next_down();
                if below < rho2 {
                    rho2 = below;
                    let why = if bb.g_centre_lo >= 0.0 {
                        "Q does not fall at its centre"
                    } else if splittable {
                        "the box budget was spent before it was decided"
                    } else {
                        "Q's decrease could not be decided at the smallest width"
                    };
                    limited_by = format!(
                        "the box [{}] at R-distance {:.4e}: {why}",
                        super::fmt_box(&b.0, &b.1),
                        below.max(0.0).sqrt()
                    );
                }
            }
        }
        pending = next;
    }
    // The square root rounded down, and below the cap's, which the first boxes cover
    // with a hair to spare.
    let rho = rho2.max(0.0).sqrt().next_down().min(cap.next_down());
    // T must hold E (then F(T) ⊂ T: E is forward invariant, and Q falls on T \ E).
    if !contains_e(e, &q.r, rho) {
        return Err(format!(
            "V's minimum near x* lies at R-distance {v_min_r:.4e} and V does not fall at a sampled point at {violation_r:.4e} (in T's quadratic), one of them outside E, and Q's decrease could not be proven on an ellipsoid of it that holds E: {limited_by}"
        ));
    }
    proven.retain(|(_, q_lo, _)| *q_lo <= rho2);
    let margin = proven
        .iter()
        .map(|(_, _, m)| *m)
        .fold(f64::INFINITY, f64::min);
    let covering: Vec<BoxPair> = proven.into_iter().map(|(b, _, _)| b).collect();
    // Q' ≥ 0, so a trajectory can spend at most ρ²/ε steps in T \ E.
    let gap = Iv::point(rho).sqr().hi;
    let max_steps = if margin.is_finite() && margin > 0.0 {
        (gap / margin).ceil().max(1.0) as u64
    } else {
        1
    };
    let half: Vec<f64> = (0..d).map(|k| rho * axis(k)).collect();
    let box_lo: Vec<f64> = (0..d)
        .map(|k| (e.centre[k] - half[k]).next_down())
        .collect();
    let box_hi: Vec<f64> = (0..d).map(|k| (e.centre[k] + half[k]).next_up()).collect();
    // V over T: over the proven boxes that meet T, and over E's bounding box.
    let mut v = e.v;
    for chunk in covering.chunks(4096) {
        let w = super::local::v_over_boxes(env, candidate, chunk);
        v = Iv::new(v.lo.min(w.lo), v.hi.max(w.hi));
    }
    // V's least sampled value outside T: around E, and uniform over D.
    let v_sampled_outside = {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(0x7ba5_1a01);
        let mut points = sample.points.clone();
        for _ in 0..BASIN_SAMPLES {
            for r in &sp.domain {
                points.push(rng.gen_range(r.0..r.1));
            }
        }
        let values = candidate.values(env, &points);
        points
            .chunks(d)
            .zip(&values)
            .filter(|(x, _)| q.norm_at(x) > rho)
            .map(|(_, v)| *v)
            .fold(f64::INFINITY, f64::min)
    };
    Ok(Some(Basin {
        set: Ellipsoid {
            centre: e.centre.clone(),
            r: q.r.clone(),
            radius: rho,
            contraction: e.contraction,
            ultimate_radius: e.ultimate_radius,
            box_lo,
            box_hi,
            v,
        },
        evaluated,
        proven_boxes: covering.len() as u64,
        max_steps,
        v_minimum_radius: v_min_r,
        violation_radius: violation_r,
        limited_by,
        v_sampled_outside,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ellipsoid(r: DMatrix<f64>, radius: f64) -> Ellipsoid {
        let d = r.nrows();
        Ellipsoid {
            centre: vec![0.5; d],
            r,
            radius,
            contraction: 0.9,
            ultimate_radius: 0.0,
            box_lo: vec![-10.0; d],
            box_hi: vec![10.0; d],
            v: Iv::ZERO,
        }
    }

    /// E ⊂ T is what makes T forward invariant when T's quadratic is not E's, so it is
    /// decided exactly where the answer is known: the unit disc lies in
    /// {‖R'x‖ ≤ ρ} exactly when ρ ≥ ‖R'‖₂.
    #[test]
    fn e_lies_in_t_exactly_when_t_reaches_past_e_in_every_direction() {
        let e = ellipsoid(DMatrix::identity(2, 2), 1.0);
        // R' = diag(2, 0.5): ‖R'‖₂ = 2, reached along the first axis.
        let r = DMatrix::from_row_slice(2, 2, &[2.0, 0.0, 0.0, 0.5]);
        assert!(contains_e(&e, &r, 2.001));
        assert!(!contains_e(&e, &r, 1.999));
        // A rotation of it, off-diagonal: the same norm.
        let (c, s) = (0.6f64, 0.8f64);
        let rot = DMatrix::from_row_slice(2, 2, &[c, -s, s, c]);
        let rr = &r * &rot;
        assert!(contains_e(&e, &rr, 2.001));
        assert!(!contains_e(&e, &rr, 1.999));
        // E of radius 0.5 in the R-norm of diag(4, 1): the extreme point is (0.125, 0),
        // where ‖R'x‖ = 0.25 for R' = diag(2, 0.5); along the second axis (0, 0.5) it is
        // 0.25 as well.
        let e2 = ellipsoid(DMatrix::from_row_slice(2, 2, &[4.0, 0.0, 0.0, 1.0]), 0.5);
        assert!(contains_e(&e2, &r, 0.2501));
        assert!(!contains_e(&e2, &r, 0.2499));
        // T's quadratic equal to E's: ρ_T ≥ ρ_E, and nothing else, decides.
        assert!(contains_e(&e, &DMatrix::identity(2, 2), 1.0 + 1e-12));
        assert!(!contains_e(
            &e,
            &DMatrix::identity(2, 2),
            1.0f64.next_down()
        ));
    }
}
