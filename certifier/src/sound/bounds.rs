//! Rigorous enclosures of the networks and the closed loop over boxes of states.
//!
//! An MLP layer is bounded in midpoint–radius form so that the expensive part is two
//! plain f64 GEMMs per layer for a whole batch of boxes: for an input enclosure m ± r,
//! W·x + b lies in (W·m + b) ± (|W|·(r + γ|m|) + γ|b|)·(1 + 4γ), where γ = γₙ₊₂ =
//! (n+2)u/(1 − (n+2)u) bounds the rounding of an n-term dot product in any summation
//! order (Higham, Thm. 3.1; FMA only helps) and the factor covers the rounding of the
//! radius computation itself. Slopes with respect to the box coordinates travel in
//! further columns of the same matrices, so the batch is `in × n·(1 + nd)`.
//!
//! The weights are the checkpoint's f32 numbers, taken exactly; tanh is the exact
//! function (libm, widened by [`envs::interval::LIBM_SLACK`]). What the deployed f32
//! policy computes differs from that by at most [`PolicyBound::action_error`], and the
//! closed-loop enclosure widens the action by it, so the certificate covers the deployed
//! controller, not only the exact-arithmetic one.

use envs::interval::{Iv, Tv};
use envs::Env;
use nn::{Activation, Mlp, RunningNorm};

const U64: f64 = f64::EPSILON / 2.0;
const U32: f64 = f32::EPSILON as f64 / 2.0;

fn gamma(n: usize, u: f64) -> f64 {
    let nu = n as f64 * u;
    nu / (1.0 - nu)
}

struct Layer {
    rows: usize,
    cols: usize,
    /// Column-major `rows × cols`.
    w: Vec<f64>,
    wabs: Vec<f64>,
    b: Vec<f64>,
    gamma: f64,
    /// The activation after this layer (None: the linear output layer).
    act: Option<Activation>,
}

/// `c = a·b` for column-major `a` (m × k) and `b` (k × n).
fn dgemm(m: usize, k: usize, n: usize, a: &[f64], b: &[f64], c: &mut [f64]) {
    assert!(a.len() == m * k && b.len() == k * n && c.len() == m * n);
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the three buffers are dense column-major of exactly the sizes asserted
    // above and read/written with those strides; `c` is borrowed mutably, so it cannot
    // alias `a` or `b`.
    unsafe {
        matrixmultiply::dgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            1,
            m as isize,
            b.as_ptr(),
            1,
            k as isize,
            0.0,
            c.as_mut_ptr(),
            1,
            m as isize,
        );
    }
}

/// An MLP prepared for interval evaluation.
pub struct NetBound {
    layers: Vec<Layer>,
    pub in_dim: usize,
    pub out_dim: usize,
}

impl NetBound {
    pub fn new(mlp: &Mlp) -> Self {
        let n = mlp.weights.len();
        let layers = mlp
            .weights
            .iter()
            .zip(&mlp.biases)
            .enumerate()
            .map(|(i, (w, b))| {
                let wf: Vec<f64> = w.as_slice().iter().map(|&v| v as f64).collect();
                Layer {
                    rows: w.nrows(),
                    cols: w.ncols(),
                    wabs: wf.iter().map(|v| v.abs()).collect(),
                    w: wf,
                    b: b.iter().map(|&v| v as f64).collect(),
                    gamma: gamma(w.ncols() + 2, U64),
                    act: (i + 1 < n).then_some(mlp.activation),
                }
            })
            .collect();
        Self {
            layers,
            in_dim: mlp.input_dim(),
            out_dim: mlp.output_dim(),
        }
    }

    /// Encloses the net's output for `n` boxes: `inputs` holds `in_dim` quantities per
    /// box (box-major), each with `nd` slopes; returns `out_dim` per box.
    pub fn enclose(&self, inputs: &[Tv], n: usize, nd: usize) -> Vec<Tv> {
        let per = 1 + nd;
        let cols = n * per;
        let mut rows = self.in_dim;
        // Column-major `rows × cols`: column b·(1 + nd) is box b's value, the next nd
        // columns its slopes.
        let mut mid = vec![0.0; rows * cols];
        let mut rad = vec![0.0; rows * cols];
        for b in 0..n {
            for i in 0..rows {
                let t = &inputs[b * rows + i];
                let c0 = b * per;
                (mid[c0 * rows + i], rad[c0 * rows + i]) = mid_rad(t.v);
                for k in 0..nd {
                    (mid[(c0 + 1 + k) * rows + i], rad[(c0 + 1 + k) * rows + i]) = mid_rad(t.g[k]);
                }
            }
        }
        let mut spread = Vec::new();
        for layer in &self.layers {
            let g = layer.gamma;
            let out = layer.rows;
            // r + γ|m|, rounded up.
            spread.clear();
            spread.extend(
                mid.iter()
                    .zip(&rad)
                    .map(|(m, r)| (r + g * m.abs()).next_up()),
            );
            let mut zm = vec![0.0; out * cols];
            let mut zr = vec![0.0; out * cols];
            dgemm(out, layer.cols, cols, &layer.w, &mid, &mut zm);
            dgemm(out, layer.cols, cols, &layer.wabs, &spread, &mut zr);
            let grow = 1.0 + 4.0 * g;
            for c in 0..cols {
                let value = c % per == 0;
                let (zmc, zrc) = (
                    &mut zm[c * out..(c + 1) * out],
                    &mut zr[c * out..(c + 1) * out],
                );
                for j in 0..out {
                    let mut r = (zrc[j] * grow).next_up() + 1e-300;
                    if value {
                        zmc[j] += layer.b[j];
                        r = (r + g * layer.b[j].abs()).next_up();
                    }
                    zrc[j] = r;
                }
            }
            if let Some(act) = layer.act {
                for b in 0..n {
                    let c0 = b * per;
                    for j in 0..out {
                        let (m0, r0) = (zm[c0 * out + j], zr[c0 * out + j]);
                        let z = Iv::mid_rad(m0, r0);
                        let (t, slope) = match act {
                            Activation::Tanh => {
                                let t = if r0 < 1e-9 {
                                    // tanh is 1-Lipschitz: one libm call for a thin
                                    // interval.
                                    Iv::point(m0).tanh().widen(r0).clamp(-1.0, 1.0)
                                } else {
                                    z.tanh()
                                };
                                (t, Iv::tanh_slope_of(z, t))
                            }
                            // max(0, z) is exact in floating point; its slope is 1 or 0
                            // off the kink and [0, 1] across it.
                            Activation::Relu => {
                                let slope = if z.lo >= 0.0 {
                                    Iv::point(1.0)
                                } else if z.hi <= 0.0 {
                                    Iv::ZERO
                                } else {
                                    Iv::new(0.0, 1.0)
                                };
                                (Iv::new(z.lo.max(0.0), z.hi.max(0.0)), slope)
                            }
                        };
                        (zm[c0 * out + j], zr[c0 * out + j]) = mid_rad(t);
                        if nd > 0 {
                            // Midpoint–radius product (s_m ± s_r)(d_m ± d_r) ⊆ s_m·d_m ±
                            // (|s_m|·d_r + s_r·(|d_m| + d_r)), plus the rounding of s_m·d_m;
                            // (1 + 8u) covers the rounding of the radius itself.
                            let (sm, sr) = mid_rad(slope);
                            for k in 0..nd {
                                let i = (c0 + 1 + k) * out + j;
                                let (dm, dr) = (zm[i], zr[i]);
                                let m = sm * dm;
                                let r = sm.abs() * dr + sr * (dm.abs() + dr) + U64 * 2.0 * m.abs();
                                zm[i] = m;
                                zr[i] = r * (1.0 + 8.0 * U64) + 1e-300;
                            }
                        }
                    }
                }
            }
            mid = zm;
            rad = zr;
            rows = out;
        }
        let mut res = Vec::with_capacity(n * self.out_dim);
        for b in 0..n {
            let c0 = b * per;
            for j in 0..self.out_dim {
                let at = |c: usize| Iv::mid_rad(mid[c * rows + j], rad[c * rows + j]);
                let mut t = Tv::constant(at(c0), nd);
                for k in 0..nd {
                    t.g[k] = at(c0 + 1 + k);
                }
                res.push(t);
            }
        }
        res
    }
}

/// Midpoint and an upper bound on the radius of an interval.
fn mid_rad(x: Iv) -> (f64, f64) {
    let m = x.mid();
    (m, (x.hi - m).max(m - x.lo).next_up())
}

/// The observation normaliser as deployed: `clip((o − mean)·scale, ±clip)` with the
/// f32 constants the policy uses, taken exactly.
pub struct NormBound {
    mean: Vec<f64>,
    scale: Vec<f64>,
    clip: f64,
    enabled: bool,
}

impl NormBound {
    pub fn new(n: &RunningNorm) -> Self {
        Self {
            mean: n.mean.iter().map(|&m| m as f32 as f64).collect(),
            scale: n
                .var
                .iter()
                .map(|v| (1.0 / (v + 1e-8).sqrt()) as f32 as f64)
                .collect(),
            clip: n.clip as f64,
            enabled: n.enabled,
        }
    }
    pub fn apply(&self, obs: &mut [Tv]) {
        if !self.enabled {
            return;
        }
        let d = self.mean.len();
        for (i, o) in obs.iter_mut().enumerate() {
            let k = i % d;
            *o = o
                .add_scalar(-self.mean[k])
                .scale(self.scale[k])
                .clamp(-self.clip, self.clip);
        }
    }
    /// Bound on |deployed − exact| normalised input given an observation error `e` and
    /// magnitude `mag` per coordinate (f32 subtraction and product rounding).
    fn deployed_error(&self, e: &[f64], mag: &[f64]) -> Vec<f64> {
        (0..e.len())
            .map(|k| {
                if self.enabled {
                    self.scale[k] * (e[k] + 2.02 * U32 * (mag[k] + self.mean[k].abs()))
                } else {
                    e[k]
                }
            })
            .collect()
    }
    /// Bound on |normalised input| given observation magnitudes.
    fn magnitude(&self, mag: &[f64]) -> Vec<f64> {
        (0..mag.len())
            .map(|k| {
                if self.enabled {
                    (self.scale[k] * (mag[k] + self.mean[k].abs())).min(self.clip)
                } else {
                    mag[k]
                }
            })
            .collect()
    }
}

/// Error bound of the deployed fast tanh (nn's rational approximation) against tanh:
/// the bound `nn` documents and tests on a dense sweep of f32 inputs.
pub const FAST_TANH_ERROR: f64 = 1e-6;

/// The policy mean network with its normaliser.
pub struct PolicyBound {
    pub norm: NormBound,
    pub net: NetBound,
    /// Bound on |deployed f32 action − exact action| per action coordinate, for every
    /// state of the domain.
    pub action_error: Vec<f64>,
}

impl PolicyBound {
    /// `obs_mag`: bounds on |observation| over the domain, per coordinate.
    pub fn new(policy: &nn::Policy, obs_mag: &[f64]) -> Self {
        let norm = NormBound::new(&policy.norm);
        let net = NetBound::new(&policy.mean);
        // Forward error analysis of nn::Mlp::forward in f32 (Higham's γₙ for each dot
        // product, in any order), starting from the f32 rounding of the observation
        // and libm's error in it; tanh is 1-Lipschitz and the fast tanh adds its bound.
        let e_obs: Vec<f64> = obs_mag.iter().map(|m| m * (U32 + 1e-15)).collect();
        let mut e = norm.deployed_error(&e_obs, obs_mag);
        let mut mag: Vec<f64> = norm
            .magnitude(obs_mag)
            .iter()
            .zip(&e)
            .map(|(m, e)| m + e)
            .collect();
        let layers = policy.mean.weights.len();
        for (i, (w, b)) in policy
            .mean
            .weights
            .iter()
            .zip(&policy.mean.biases)
            .enumerate()
        {
            let g = gamma(w.ncols() + 1, U32);
            let mut e_next = vec![0.0; w.nrows()];
            for j in 0..w.nrows() {
                let mut prop = 0.0;
                let mut size = (b[j] as f64).abs();
                for k in 0..w.ncols() {
                    let a = (w[(j, k)] as f64).abs();
                    prop += a * e[k];
                    size += a * mag[k];
                }
                e_next[j] = prop + g * size;
                if i + 1 < layers {
                    e_next[j] += FAST_TANH_ERROR;
                }
            }
            e = e_next;
            mag = if i + 1 < layers {
                vec![1.0; w.nrows()]
            } else {
                vec![f64::INFINITY; w.nrows()]
            };
        }
        Self {
            norm,
            net,
            action_error: e.iter().map(|v| v * 1.01 + 1e-12).collect(),
        }
    }
}

/// How the deployed policy's action error e, |e_k| ≤ `action_error[k]`, enters.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionError {
    /// Not at all: the exact-arithmetic policy (for the point at which a mean-value form
    /// is centred, with e = 0 there).
    Exact,
    /// The action's value interval is widened by it; slopes are those of the exact policy
    /// (valid for each fixed e).
    Widen,
    /// As extra box coordinates: slot `state_dim + k` is e_k ∈ [−bound, bound] with
    /// slope 1, so mean-value forms centred at e = 0 keep the correlation.
    Slope,
}

/// The closed loop F(x) = step(x, clip(π(o(x)))) over boxes, as the simulator runs it.
pub struct ClosedLoopBound<'a> {
    pub env: &'a dyn Env,
    pub policy: PolicyBound,
    pub rounding: f64,
}

impl<'a> ClosedLoopBound<'a> {
    pub fn new(env: &'a dyn Env, policy: &nn::Policy) -> anyhow::Result<Self> {
        let sp = env.spec();
        let obs_mag = observation_magnitudes(env)
            .ok_or_else(|| anyhow::anyhow!("environment {} has no interval extension of its observation and step, so it cannot be certified in sound mode", sp.id))?;
        if policy.mean.activation != Activation::Tanh {
            // PolicyBound's forward error analysis bounds tanh layers' outputs by 1.
            anyhow::bail!(
                "sound mode bounds tanh policies only; this policy's hidden layers are {:?}",
                policy.mean.activation
            );
        }
        let rounding = env.step_rounding();
        if !rounding.is_finite() {
            anyhow::bail!(
                "environment {} states no bound on its simulator's rounding",
                sp.id
            );
        }
        Ok(Self {
            env,
            policy: PolicyBound::new(policy, &obs_mag),
            rounding,
        })
    }

    /// The actions and next states of `n` boxes (`x` holds `state_dim` coordinates per
    /// box, each with `nd` slopes), with the deployed action error handled as `how`.
    pub fn step(&self, x: &[Tv], n: usize, nd: usize, how: ActionError) -> (Vec<Tv>, Vec<Tv>) {
        let sp = self.env.spec();
        let (d, od, ad) = (sp.state_dim, sp.obs_dim, sp.act_dim);
        let mut obs = vec![Tv::constant(Iv::ZERO, nd); n * od];
        for b in 0..n {
            let ok = self
                .env
                .observe_enclosure(&x[b * d..(b + 1) * d], &mut obs[b * od..(b + 1) * od]);
            debug_assert!(ok);
        }
        self.policy.norm.apply(&mut obs);
        let mut u = self.policy.net.enclose(&obs, n, nd);
        for b in 0..n {
            for k in 0..ad {
                let t = &mut u[b * ad + k];
                let e = self.policy.action_error[k];
                let perturbed = match how {
                    ActionError::Exact => *t,
                    ActionError::Widen => t.widen(e),
                    ActionError::Slope => {
                        debug_assert_eq!(nd, sp.state_dim + ad);
                        t.add(Tv::coordinate(Iv::new(-e, e), sp.state_dim + k, nd))
                    }
                };
                *t = perturbed.clamp(sp.action_low[k] as f64, sp.action_high[k] as f64);
            }
        }
        let mut next = x.to_vec();
        for b in 0..n {
            self.env
                .step_enclosure(&mut next[b * d..(b + 1) * d], &u[b * ad..(b + 1) * ad]);
        }
        for t in next.iter_mut() {
            *t = t.widen(self.rounding);
        }
        (u, next)
    }
}

/// Bounds on |observation| over the domain, from the observation enclosure of the
/// whole domain (periodic axes wrap, so one period is all of them).
pub fn observation_magnitudes(env: &dyn Env) -> Option<Vec<f64>> {
    let sp = env.spec();
    let lo: Vec<f64> = sp.domain.iter().map(|r| r.0).collect();
    let hi: Vec<f64> = sp.domain.iter().map(|r| r.1).collect();
    let x = Tv::box_coordinates(&lo, &hi);
    let mut obs = vec![Tv::constant(Iv::ZERO, sp.state_dim); sp.obs_dim];
    env.observe_enclosure(&x, &mut obs)
        .then(|| obs.iter().map(|o| o.v.mag()).collect())
}

/// The learned critic V over boxes: exact arithmetic on its f32 weights.
pub struct CriticBound {
    pub norm: NormBound,
    pub net: NetBound,
}

impl CriticBound {
    pub fn new(critic: &nn::Critic) -> Self {
        Self {
            norm: NormBound::new(&critic.norm),
            net: NetBound::new(&critic.net),
        }
    }
    pub fn enclose(&self, env: &dyn Env, x: &[Tv], n: usize, nd: usize) -> Vec<Tv> {
        let sp = env.spec();
        let (d, od) = (sp.state_dim, sp.obs_dim);
        let mut obs = vec![Tv::constant(Iv::ZERO, nd); n * od];
        for b in 0..n {
            env.observe_enclosure(&x[b * d..(b + 1) * d], &mut obs[b * od..(b + 1) * od]);
        }
        self.norm.apply(&mut obs);
        self.net.enclose(&obs, n, nd)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;
    use rand::{Rng, SeedableRng};

    /// Random nets on random boxes: the value at dense samples lies in the enclosure
    /// and in its mean-value form, and the slopes hold between samples and the centre.
    #[test]
    fn random_nets_enclose_dense_samples() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        for trial in 0..40 {
            // Both activations: tanh (policies, V_θ) and ReLU (LAC's critic).
            let act = if trial < 20 {
                Activation::Tanh
            } else {
                Activation::Relu
            };
            let mlp = Mlp::new_with(&[2, 16, 16, 1], 1.0, act, &mut rng);
            let nb = NetBound::new(&mlp);
            let w = if trial % 2 == 0 { 0.05 } else { 1.0 };
            let lo = [rng.gen_range(-2.0..2.0), rng.gen_range(-2.0..2.0)];
            let hi = [lo[0] + w, lo[1] + w * 0.5];
            let c = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
            let t = nb.enclose(&Tv::box_coordinates(&lo, &hi), 1, 2)[0];
            let tc = nb.enclose(&Tv::box_coordinates(&c, &c), 1, 0)[0];
            let xs = [Iv::new(lo[0], hi[0]), Iv::new(lo[1], hi[1])];
            let mv = t.mean_value(tc.v, &xs, &c);
            let f = |x: f64, y: f64| {
                mlp.forward_f64(&DMatrix::from_column_slice(2, 1, &[x, y]))[(0, 0)]
            };
            let fc = f(c[0], c[1]);
            assert!(tc.v.contains(fc));
            for _ in 0..2000 {
                let (x, y) = (rng.gen_range(lo[0]..=hi[0]), rng.gen_range(lo[1]..=hi[1]));
                let v = f(x, y);
                assert!(
                    t.v.contains(v) && mv.contains(v),
                    "{v} outside {:?} / {mv:?}",
                    t.v
                );
                let s = t.g[0]
                    .mul(Iv::point(x - c[0]))
                    .add(t.g[1].mul(Iv::point(y - c[1])));
                assert!(s.widen(1e-9).contains(v - fc));
            }
            if trial % 2 == 0 {
                // Small boxes: the mean-value form is far tighter than plain intervals.
                assert!(mv.width() < t.v.width());
            }
        }
    }

    /// The deployed f32 forward pass stays within the stated action error bound.
    #[test]
    fn deployed_policy_within_action_error() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mlp = Mlp::new(&[3, 64, 64, 1], 1.0, &mut rng);
        let mut norm = RunningNorm::new(3, 10.0, true);
        norm.mean = vec![0.1, -0.2, 0.3];
        norm.var = vec![0.5, 0.4, 9.0];
        let policy = nn::Policy {
            squashed: None,
            version: 0,
            norm,
            mean: mlp,
            dist: nn::DiagGaussian::new(1, 0.0),
        };
        let env = envs::Pendulum::default();
        let pb = PolicyBound::new(&policy, &observation_magnitudes(&env).unwrap());
        assert!(pb.action_error[0] < 1e-2, "{:?}", pb.action_error);
        let mut worst: f64 = 0.0;
        for _ in 0..5000 {
            let s = [rng.gen_range(-3.2..3.2), rng.gen_range(-8.0..8.0)];
            let mut o = [0.0f32; 3];
            env.observe(&s, &mut o);
            let dep = policy.act_mean(&nn::Mat::from_column_slice(3, 1, &o))[(0, 0)] as f64;
            let x = Tv::box_coordinates(&s, &s);
            let mut obs = vec![Tv::constant(Iv::ZERO, 0); 3];
            env.observe_enclosure(&x, &mut obs);
            pb.norm.apply(&mut obs);
            let exact = pb.net.enclose(&obs, 1, 0)[0].v;
            let gap = (dep - exact.lo).abs().max((dep - exact.hi).abs());
            worst = worst.max(gap);
            assert!(
                gap <= pb.action_error[0] + exact.width(),
                "{gap} > {:?}",
                pb.action_error
            );
        }
        assert!(worst > 0.0);
    }
}
