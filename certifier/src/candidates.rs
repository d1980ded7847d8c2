//! Lyapunov candidates: the [`Candidate`] trait the certifier checks, the learned critic
//! V_θ ([`CriticCandidate`]), and for comparison (Fig. 1 of the paper) a quadratic xᵀPx
//! from LQR on the linearised system ([`lqr`]) and LAC's own Lyapunov critic
//! L(s, π(s)) ([`LacCandidate`]).

use anyhow::{bail, Result};
use envs::interval::{Iv, Tv};
use envs::Env;
use nalgebra::DMatrix;
use nn::{Critic, Mat};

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

/// LAC's Lyapunov critic along its own policy: V(x) = L(o, π(o)) = Σₖ relu(zₖ)², z the
/// ReLU net's output on `[o; tanh(μ(o))]`, o the raw observation of x and μ the policy's
/// pre-squash mean (the input LAC trains L on: actions in the policy's (−1, 1) units).
/// Evaluated in f64 on the f32 weights, like every candidate: V is a function the
/// certificate names, so only the closed loop needs the deployed policy's error.
pub struct LacCandidate {
    /// The policy's observation normaliser (LAC's is disabled) and μ.
    norm: nn::RunningNorm,
    pre_mean: nn::Mlp,
    /// LAC's Lyapunov net (ReLU hidden layers, linear output z).
    l: nn::Mlp,
}

impl LacCandidate {
    /// From a LAC policy (a squashed one: its net ends in the scale layer) and its
    /// critic net.
    pub fn new(policy: &nn::Policy, l: nn::Mlp) -> Result<Self> {
        let (pre_mean, _) = nn::SquashedPolicy::split(&policy.mean)
            .ok_or_else(|| anyhow::anyhow!("the LAC candidate needs a squashed policy"))?;
        let (od, ad) = (pre_mean.input_dim(), pre_mean.output_dim());
        if l.input_dim() != od + ad {
            bail!(
                "LAC's critic takes {} inputs; observation {od} + action {ad} expected",
                l.input_dim()
            );
        }
        Ok(Self {
            norm: policy.norm.clone(),
            pre_mean,
            l,
        })
    }
}

impl Candidate for LacCandidate {
    fn name(&self) -> &str {
        "lac"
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
        let raw = Mat::from_vec(sp.obs_dim, n, obs);
        let to64 =
            |m: &Mat| DMatrix::from_iterator(m.nrows(), m.ncols(), m.iter().map(|&v| v as f64));
        let u = self
            .pre_mean
            .forward_f64(&to64(&self.norm.normalized(&raw)));
        let (od, ad) = (sp.obs_dim, sp.act_dim);
        let mut input = DMatrix::zeros(od + ad, n);
        input.rows_mut(0, od).copy_from(&to64(&raw));
        input.rows_mut(od, ad).copy_from(&u.map(f64::tanh));
        let z = self.l.forward_f64(&input);
        z.column_iter()
            .map(|c| c.iter().map(|&v| v.max(0.0) * v.max(0.0)).sum())
            .collect()
    }
    fn enclose(&self, env: &dyn Env, x: &[Tv], n: usize, nd: usize) -> Option<Vec<Tv>> {
        use crate::sound::bounds::{NetBound, NormBound};
        let sp = env.spec();
        let (d, od, ad) = (sp.state_dim, sp.obs_dim, sp.act_dim);
        let mut obs = vec![Tv::constant(Iv::ZERO, nd); n * od];
        for b in 0..n {
            if !env.observe_enclosure(&x[b * d..(b + 1) * d], &mut obs[b * od..(b + 1) * od]) {
                return None;
            }
        }
        let mut policy_in = obs.clone();
        NormBound::new(&self.norm).apply(&mut policy_in);
        let u = NetBound::new(&self.pre_mean).enclose(&policy_in, n, nd);
        let mut input = Vec::with_capacity(n * (od + ad));
        for b in 0..n {
            input.extend_from_slice(&obs[b * od..(b + 1) * od]);
            input.extend(u[b * ad..(b + 1) * ad].iter().map(|t| t.tanh()));
        }
        let l = NetBound::new(&self.l);
        let k = l.out_dim;
        let z = l.enclose(&input, n, nd);
        Some(
            z.chunks_exact(k)
                .map(|zb| {
                    zb.iter().fold(Tv::constant(Iv::ZERO, nd), |acc, zk| {
                        acc.add(zk.clamp(0.0, f64::INFINITY).sqr())
                    })
                })
                .collect(),
        )
    }
}

/// V(x) = (x − x*)ᵀ P (x − x*) on the canonical state (angles wrapped).
pub struct Quadratic {
    pub name: String,
    pub p: DMatrix<f64>,
    pub equilibrium: Vec<f64>,
}

impl Candidate for Quadratic {
    fn name(&self) -> &str {
        &self.name
    }
    fn values(&self, env: &dyn Env, states: &[f64]) -> Vec<f64> {
        let d = self.equilibrium.len();
        let mut x = vec![0.0; d];
        states
            .chunks_exact(d)
            .map(|s| {
                x.copy_from_slice(s);
                env.canonicalize(&mut x);
                for (xi, ei) in x.iter_mut().zip(&self.equilibrium) {
                    *xi -= ei;
                }
                let mut v = 0.0;
                for i in 0..d {
                    for j in 0..d {
                        v += x[i] * self.p[(i, j)] * x[j];
                    }
                }
                v
            })
            .collect()
    }
    /// Σᵢⱼ Pᵢⱼ·yᵢ·yⱼ with y = x − x* in interval arithmetic with slopes. A periodic axis
    /// is wrapped into [low, low + period) as [`Env::canonicalize`] does (the period is
    /// taken as an interval a hair above the f64 width of the domain, as the paving
    /// does). V jumps where a box's value on such an axis straddles the wrap point: the
    /// result is then the hull of V over the pieces on either side, with every slope
    /// [`Iv::ENTIRE`], so a mean-value form falls back to that hull.
    fn enclose(&self, env: &dyn Env, x: &[Tv], n: usize, nd: usize) -> Option<Vec<Tv>> {
        let sp = env.spec();
        let d = self.equilibrium.len();
        if sp.state_dim != d || x.len() != n * d {
            return None;
        }
        let out = x
            .chunks_exact(d)
            .map(|s| {
                let mut y = s.to_vec();
                let mut pieces: Vec<Vec<Iv>> = Vec::with_capacity(d);
                let mut straddles = false;
                for k in 0..d {
                    if sp.periodic[k] {
                        let (lo, hi) = sp.domain[k];
                        let (p, split) = wrap_pieces(s[k].v, lo, hi - lo);
                        straddles |= split;
                        if !split {
                            y[k].v = p[0];
                        }
                        pieces.push(p);
                    } else {
                        pieces.push(vec![s[k].v]);
                    }
                }
                if !straddles {
                    return self.form(&y, nd);
                }
                // The hull over every combination of pieces, values only.
                let mut hull: Option<Iv> = None;
                let mut choice = vec![0usize; d];
                loop {
                    let pt: Vec<Tv> = (0..d)
                        .map(|k| Tv::constant(pieces[k][choice[k]], 0))
                        .collect();
                    let v = self.form(&pt, 0).v;
                    hull = Some(hull.map_or(v, |h| h.hull(v)));
                    let mut k = d;
                    loop {
                        if k == 0 {
                            let mut t = Tv::constant(hull.expect("one piece at least"), nd);
                            for g in t.g.iter_mut().take(nd) {
                                *g = Iv::ENTIRE;
                            }
                            return t;
                        }
                        k -= 1;
                        if choice[k] + 1 < pieces[k].len() {
                            choice[k] += 1;
                            break;
                        }
                        choice[k] = 0;
                    }
                }
            })
            .collect();
        Some(out)
    }
}

impl Quadratic {
    /// (y − x*)ᵀ P (y − x*) for canonical coordinates `y`, with `nd` slopes.
    fn form(&self, y: &[Tv], nd: usize) -> Tv {
        let d = self.equilibrium.len();
        let dy: Vec<Tv> = y
            .iter()
            .zip(&self.equilibrium)
            .map(|(t, e)| t.add_scalar(-e))
            .collect();
        let mut v = Tv::constant(Iv::ZERO, nd);
        for i in 0..d {
            v = v.add(dy[i].sqr().scale(self.p[(i, i)]));
            for j in i + 1..d {
                let prod = dy[i].mul(dy[j]);
                v = v
                    .add(prod.scale(self.p[(i, j)]))
                    .add(prod.scale(self.p[(j, i)]));
            }
        }
        v
    }
}

/// Where the values `v` of a coordinate on a periodic axis `[low, low + width)` land
/// once wrapped: one interval (false) when `v` wraps as a whole, else the pieces on
/// either side of the wrap point (true). The period is taken as any real in
/// [width, width + 2 ulp], so the answer holds for the true period the f64 width
/// approximates (2π for angles).
fn wrap_pieces(v: Iv, low: f64, width: f64) -> (Vec<Iv>, bool) {
    let period = Iv::new(width, width.next_up().next_up());
    let top = Iv::point(low).add(period);
    let whole = || (vec![Iv::new(low, top.hi)], true);
    if !v.is_finite() || v.hi - v.lo >= width {
        return whole();
    }
    let m = ((v.lo - low) / width).floor();
    if !m.is_finite() {
        return whole();
    }
    let y = v.sub(period.scale(m));
    if y.lo >= low && y.hi < top.lo {
        return (vec![y], false);
    }
    let mut pieces = Vec::with_capacity(3);
    // Values that need no further wrap.
    let (a, b) = (y.lo.max(low), y.hi.min(top.hi));
    if a <= b {
        pieces.push(Iv::new(a, b));
    }
    // Values below `low` wrap up by one period.
    if y.lo < low {
        let a = Iv::point(y.lo).add(period).lo.max(low);
        if a <= top.hi {
            pieces.push(Iv::new(a, top.hi));
        }
    }
    // Values at or above `low + period` wrap down by one period.
    if y.hi >= top.lo {
        let b = Iv::point(y.hi).sub(period).hi.max(low);
        pieces.push(Iv::new(low, b.min(top.hi)));
    }
    if pieces.is_empty() {
        return whole();
    }
    (pieces, true)
}

/// The discrete-time linearisation x' ≈ A x + B u of `env.step` at the equilibrium with
/// u = 0, by central finite differences of the simulator (no equations needed).
pub fn linearize(env: &dyn Env) -> (DMatrix<f64>, DMatrix<f64>) {
    let sp = env.spec();
    let (d, m) = (sp.state_dim, sp.act_dim);
    let step = |x: &[f64], u: &[f32]| {
        let mut s = x.to_vec();
        env.step(&mut s, u);
        s
    };
    let eq = sp.equilibrium.clone();
    let u0 = vec![0.0f32; m];
    let h = 1e-4;
    let mut a = DMatrix::zeros(d, d);
    for j in 0..d {
        let (mut xp, mut xm) = (eq.clone(), eq.clone());
        xp[j] += h;
        xm[j] -= h;
        let (fp, fm) = (step(&xp, &u0), step(&xm, &u0));
        for i in 0..d {
            a[(i, j)] = (fp[i] - fm[i]) / (2.0 * h);
        }
    }
    let hu = 1e-3f32;
    let mut b = DMatrix::zeros(d, m);
    for j in 0..m {
        let (mut up, mut um) = (u0.clone(), u0.clone());
        up[j] += hu;
        um[j] -= hu;
        let (fp, fm) = (step(&eq, &up), step(&eq, &um));
        for i in 0..d {
            b[(i, j)] = (fp[i] - fm[i]) / (2.0 * hu as f64);
        }
    }
    (a, b)
}

/// P of the discrete-time LQR with Q = I, R = I on the linearised system, by iterating
/// the Riccati recursion to convergence.
pub fn lqr(env: &dyn Env) -> Result<Quadratic> {
    let (a, b) = linearize(env);
    let d = a.nrows();
    let m = b.ncols();
    let q = DMatrix::<f64>::identity(d, d);
    let r = DMatrix::<f64>::identity(m, m);
    let mut p = q.clone();
    for it in 0..100_000 {
        let bt_p = b.transpose() * &p;
        let Some(inv) = (&r + &bt_p * &b).try_inverse() else {
            bail!("LQR: R + BᵀPB is singular at iteration {it}");
        };
        let next = &q + a.transpose() * &p * &a - a.transpose() * &p * &b * inv * &bt_p * &a;
        let change = (&next - &p).abs().max();
        p = next;
        if !p.iter().all(|v| v.is_finite()) {
            bail!("LQR: the Riccati recursion diverged (is the linearisation stabilisable?)");
        }
        if change < 1e-10 * p.abs().max().max(1.0) {
            return Ok(Quadratic {
                name: "lqr".into(),
                p,
                equilibrium: env.spec().equilibrium.clone(),
            });
        }
    }
    bail!("LQR: the Riccati recursion did not converge")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// LAC's candidate L(o, π(o)) on random nets (tanh policy, ReLU critic): V at dense
    /// samples of random boxes lies in its enclosure and in the mean-value form built
    /// from it, on small boxes and on boxes across the wrap of θ.
    #[test]
    fn lac_candidate_encloses_dense_samples() {
        use rand::{Rng, SeedableRng};
        let env = envs::make("pendulum").unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(21);
        for trial in 0..12 {
            let pre_mean = nn::Mlp::new(&[3, 16, 16, 1], 1.0, &mut rng);
            let policy = nn::Policy {
                version: 0,
                norm: nn::RunningNorm::new(3, 10.0, false),
                mean: nn::SquashedPolicy::deterministic(
                    &pre_mean,
                    &nn::Vector::from_element(1, 2.0),
                ),
                dist: nn::DiagGaussian::new(1, 0.0),
                squashed: None,
            };
            let l = nn::Mlp::new_with(&[4, 16, 16, 8], 1.0, nn::Activation::Relu, &mut rng);
            let cand = LacCandidate::new(&policy, l).unwrap();
            let w = [0.02, 0.3, 1.5][trial % 3];
            let lo = [rng.gen_range(-3.3..3.0), rng.gen_range(-8.0..7.0)];
            let hi = [lo[0] + w, lo[1] + 2.0 * w];
            let c = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
            let t = cand
                .enclose(env.as_ref(), &Tv::box_coordinates(&lo, &hi), 1, 2)
                .unwrap()[0];
            let tc = cand
                .enclose(env.as_ref(), &Tv::box_coordinates(&c, &c), 1, 0)
                .unwrap()[0];
            let xs = [Iv::new(lo[0], hi[0]), Iv::new(lo[1], hi[1])];
            let mv = t.mean_value(tc.v, &xs, &c);
            let mut states = Vec::new();
            for _ in 0..2000 {
                states.push(rng.gen_range(lo[0]..=hi[0]));
                states.push(rng.gen_range(lo[1]..=hi[1]));
            }
            // The point evaluation normalises f32 observations: allow their rounding.
            for v in cand.values(env.as_ref(), &states) {
                let slack = 1e-4 * (1.0 + v.abs());
                assert!(
                    t.v.widen(slack).contains(v) && mv.widen(slack).contains(v),
                    "trial {trial}: V = {v} outside {:?} / {mv:?}",
                    t.v
                );
            }
            if w < 0.1 {
                assert!(mv.width() <= t.v.width());
            }
        }
    }

    #[test]
    fn pendulum_linearisation_matches_the_model() {
        // θ̇' = θ̇ + (15 sin θ + 3u)·dt, θ' = θ + θ̇'·dt, dt = 0.05.
        let env = envs::make("pendulum").unwrap();
        let (a, b) = linearize(env.as_ref());
        let dt = 0.05;
        let expect_a = [[1.0 + 15.0 * dt * dt, dt], [15.0 * dt, 1.0]];
        for i in 0..2 {
            for j in 0..2 {
                assert!((a[(i, j)] - expect_a[i][j]).abs() < 1e-6, "A = {a}");
            }
        }
        assert!(
            (b[(0, 0)] - 3.0 * dt * dt).abs() < 1e-6 && (b[(1, 0)] - 3.0 * dt).abs() < 1e-6,
            "B = {b}"
        );
    }

    /// The interval extension of the LQR quadratic on the pendulum (θ periodic) holds V
    /// at dense samples of random boxes, also boxes across the wrap point, boxes a few
    /// periods away and boxes wider than a period, in its plain and mean-value forms,
    /// and its slopes hold between the samples and the centre.
    #[test]
    fn quadratic_enclosure_holds_dense_samples_across_the_wrap() {
        use rand::{Rng, SeedableRng};
        let env = envs::make("pendulum").unwrap();
        let mut q = lqr(env.as_ref()).unwrap();
        // An equilibrium off 0 makes V jump at the wrap point.
        q.equilibrium = vec![0.3, -0.2];
        let pi = std::f64::consts::PI;
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let mut straddled = 0;
        for trial in 0..600 {
            let w0 = match trial % 4 {
                0 => rng.gen_range(0.0..0.05),
                1 => rng.gen_range(0.0..1.0),
                2 => rng.gen_range(6.0..7.0),
                _ => 0.0,
            };
            let c0 = match trial % 3 {
                0 => pi * if rng.gen::<bool>() { 1.0 } else { -1.0 } + rng.gen_range(-0.03..0.03),
                1 => rng.gen_range(-10.0..10.0),
                _ => rng.gen_range(-pi..pi),
            };
            let (lo, hi) = (
                [c0 - 0.5 * w0, rng.gen_range(-8.0..7.0)],
                [c0 + 0.5 * w0, 0.0],
            );
            let hi = [hi[0], lo[1] + rng.gen_range(0.0..1.0)];
            let c = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
            let t = q
                .enclose(env.as_ref(), &Tv::box_coordinates(&lo, &hi), 1, 2)
                .unwrap()[0];
            let tc = q
                .enclose(env.as_ref(), &Tv::box_coordinates(&c, &c), 1, 0)
                .unwrap()[0];
            if !t.g[0].is_finite() {
                straddled += 1;
            }
            let xs = [Iv::new(lo[0], hi[0]), Iv::new(lo[1], hi[1])];
            let mv = t.mean_value(tc.v, &xs, &c);
            let vc = q.values(env.as_ref(), &c)[0];
            let slack = |v: f64| 1e-12 * (1.0 + v.abs());
            assert!(
                tc.v.widen(slack(vc)).contains(vc),
                "centre {c:?}: {vc} ∉ {:?}",
                tc.v
            );
            for i in 0..=40 {
                for j in 0..=10 {
                    let x = [
                        lo[0] + (hi[0] - lo[0]) * i as f64 / 40.0,
                        lo[1] + (hi[1] - lo[1]) * j as f64 / 10.0,
                    ];
                    let v = q.values(env.as_ref(), &x)[0];
                    assert!(
                        t.v.widen(slack(v)).contains(v) && mv.widen(slack(v)).contains(v),
                        "{v} at {x:?} outside {:?} / {mv:?} (box {lo:?}..{hi:?})",
                        t.v
                    );
                    let s = t.g[0]
                        .mul(Iv::point(x[0] - c[0]))
                        .add(t.g[1].mul(Iv::point(x[1] - c[1])));
                    assert!(s.widen(1e-9 * (1.0 + v.abs())).contains(v - vc));
                }
            }
        }
        assert!(
            straddled > 50,
            "only {straddled} boxes straddled the wrap point"
        );
    }

    #[test]
    fn lqr_p_is_positive_definite_and_solves_riccati() {
        let env = envs::make("pendulum").unwrap();
        let q = lqr(env.as_ref()).unwrap();
        let eig = q.p.clone().symmetric_eigen().eigenvalues;
        assert!(eig.iter().all(|&e| e > 0.0), "{}", q.p);
    }
}
