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
//! policy computes differs from that by at most [`PolicyBound::action_error`] anywhere
//! in the domain, and by at most a bound computed over each box where that is smaller
//! ([`NetBound::enclose_deployed`]); the closed-loop enclosure widens the action by it,
//! so the certificate covers the deployed controller, not only the exact-arithmetic one.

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
        self.enclose_tracking(inputs, n, nd, None).0
    }

    /// As [`NetBound::enclose`], and per box a bound on how far nn's deployed f32 forward
    /// pass (f32 dot products in any order, the fast tanh) can be from the exact net
    /// anywhere in the box, given `e_in`, the inputs' deployed error (`in_dim` per box).
    /// Returns `out_dim` error bounds per box, before [`PolicyBound`]'s safety factor.
    ///
    /// The same forward error analysis as [`PolicyBound::new`]'s, but with the box's own
    /// magnitudes and slopes: the dot products' rounding scales with the inputs'
    /// magnitudes over the box, a tanh passes on its input's error times its largest
    /// slope over the box, and adds the fast tanh's relative error times its largest
    /// output there. Near a fixed point, where a hidden unit's pre-activation is far from
    /// 0, both are well below the domain-wide bound's 1 (on the car, about 7× smaller).
    pub fn enclose_deployed(
        &self,
        inputs: &[Tv],
        n: usize,
        nd: usize,
        e_in: &[f64],
    ) -> (Vec<Tv>, Vec<f64>) {
        assert_eq!(e_in.len(), n * self.in_dim);
        self.enclose_tracking(inputs, n, nd, Some(e_in))
    }

    fn enclose_tracking(
        &self,
        inputs: &[Tv],
        n: usize,
        nd: usize,
        e_in: Option<&[f64]>,
    ) -> (Vec<Tv>, Vec<f64>) {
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
        // The deployed error, column-major `rows × n` (one column per box).
        let mut err: Vec<f64> = e_in.map(|e| e.to_vec()).unwrap_or_default();
        for (li, layer) in self.layers.iter().enumerate() {
            let g = layer.gamma;
            let out = layer.rows;
            // The deployed pre-activations' error: |W|·e for the inputs' error, and the
            // f32 dot product's rounding γₙ₊₁·(|b| + |W|·|x̃|), |x̃| ≤ |x| + e the
            // deployed inputs' magnitude (at most 1 after a tanh, which nn clamps).
            let mut e_pre = Vec::new();
            if e_in.is_some() {
                let g32 = gamma(layer.cols + 1, U32);
                let mag: Vec<f64> = (0..n * rows)
                    .map(|q| {
                        let (b, i) = (q / rows, q % rows);
                        let c = b * per * rows + i;
                        let m = (mid[c].abs() + rad[c] + err[q]).next_up();
                        if li > 0 {
                            m.min(1.0)
                        } else {
                            m
                        }
                    })
                    .collect();
                let mut prop = vec![0.0; out * n];
                let mut size = vec![0.0; out * n];
                dgemm(out, layer.cols, n, &layer.wabs, &err, &mut prop);
                dgemm(out, layer.cols, n, &layer.wabs, &mag, &mut size);
                e_pre = (0..out * n)
                    .map(|q| {
                        let total = prop[q] + g32 * (size[q] + layer.b[q % out].abs());
                        // The f64 sums above round too: a relative hair covers them.
                        (total * (1.0 + 1e-10)).next_up()
                    })
                    .collect();
            }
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
                        if e_in.is_some() {
                            let q = b * out + j;
                            e_pre[q] = deployed_activation_error(act, z, e_pre[q]);
                        }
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
            err = e_pre;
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
        (res, err)
    }
}

/// The deployed error after an activation whose exact input lies in `z` and whose
/// deployed input is within `e` of it: the activation's largest slope over the widened
/// interval times `e`, plus, for tanh, the fast tanh's error at its largest output there
/// (relative [`FAST_TANH_RELATIVE_ERROR`], and [`FAST_TANH_ERROR_FLOOR`] absolute).
fn deployed_activation_error(act: Activation, z: Iv, e: f64) -> f64 {
    let lo = (z.lo - e).next_down();
    let hi = (z.hi + e).next_up();
    if !(lo <= hi) {
        return f64::INFINITY;
    }
    match act {
        Activation::Tanh => {
            // |x| over the widened interval: its least and largest.
            let least = if lo <= 0.0 && hi >= 0.0 {
                0.0
            } else {
                lo.abs().min(hi.abs())
            };
            let largest = lo.abs().max(hi.abs());
            // libm's tanh is within an ulp or two: shrink it before it bounds a slope
            // from above, grow it before it bounds an output.
            let t_least = (least.tanh() * (1.0 - 1e-14)).max(0.0);
            let slope = (1.0 - t_least * t_least).next_up().min(1.0);
            let t_largest = (largest.tanh() * (1.0 + 1e-14)).min(1.0);
            (slope * e + FAST_TANH_RELATIVE_ERROR * t_largest + FAST_TANH_ERROR_FLOOR).next_up()
        }
        // max(0, x) is exact in f32 and 1-Lipschitz, and 0 where both inputs are ≤ 0.
        Activation::Relu => {
            if hi <= 0.0 {
                0.0
            } else {
                e
            }
        }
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

/// The fast tanh's relative error bound, |fast_tanh(x) − tanh(x)| ≤ 1e-6·|tanh(x)|
/// for |x| ≥ 1e-30, as `nn` documents and tests on the same dense sweep and on a
/// logarithmic one down to 1e-30.
pub const FAST_TANH_RELATIVE_ERROR: f64 = 1e-6;

/// An absolute term under the relative bound, for |x| < 1e-30 (where the fast tanh is
/// x·(1 ± 1e-6) up to f32's subnormal rounding, far below this).
pub const FAST_TANH_ERROR_FLOOR: f64 = 1e-30;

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
        let (u, next, _) = self.step_deployed(x, n, nd, how);
        (u, next)
    }

    /// As [`ClosedLoopBound::step`], and the deployed action error bound used for each
    /// box (`act_dim` per box): the smaller of the domain-wide
    /// [`PolicyBound::action_error`] and the box's own (see
    /// [`NetBound::enclose_deployed`]). With [`ActionError::Slope`], slot
    /// `state_dim + k` of box b ranges over ± the k-th of box b's bounds.
    pub fn step_deployed(
        &self,
        x: &[Tv],
        n: usize,
        nd: usize,
        how: ActionError,
    ) -> (Vec<Tv>, Vec<Tv>, Vec<f64>) {
        let sp = self.env.spec();
        let (d, od, ad) = (sp.state_dim, sp.obs_dim, sp.act_dim);
        let mut obs = vec![Tv::constant(Iv::ZERO, nd); n * od];
        for b in 0..n {
            let ok = self
                .env
                .observe_enclosure(&x[b * d..(b + 1) * d], &mut obs[b * od..(b + 1) * od]);
            debug_assert!(ok);
        }
        // The deployed observation's error, as PolicyBound::new has it over the domain,
        // from the box's own observation magnitudes.
        let mut e_in = Vec::with_capacity(n * od);
        for b in 0..n {
            let mag: Vec<f64> = obs[b * od..(b + 1) * od]
                .iter()
                .map(|o| o.v.mag())
                .collect();
            let e_obs: Vec<f64> = mag.iter().map(|m| m * (U32 + 1e-15)).collect();
            e_in.extend(self.policy.norm.deployed_error(&e_obs, &mag));
        }
        self.policy.norm.apply(&mut obs);
        let (mut u, e_net) = self.policy.net.enclose_deployed(&obs, n, nd, &e_in);
        let errors: Vec<f64> = (0..n * ad)
            .map(|q| {
                let local = e_net[q] * 1.01 + 1e-12;
                let global = self.policy.action_error[q % ad];
                if local < global {
                    local
                } else {
                    global
                }
            })
            .collect();
        for b in 0..n {
            for k in 0..ad {
                let t = &mut u[b * ad + k];
                let e = errors[b * ad + k];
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
        (u, next, errors)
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

    /// A random obs→64→64→1 tanh policy with a non-trivial normaliser, for Pendulum.
    fn pendulum_test_policy(rng: &mut rand::rngs::StdRng) -> nn::Policy {
        let mlp = Mlp::new(&[3, 64, 64, 1], 1.0, rng);
        let mut norm = RunningNorm::new(3, 10.0, true);
        norm.mean = vec![0.1, -0.2, 0.3];
        norm.var = vec![0.5, 0.4, 9.0];
        nn::Policy {
            squashed: None,
            version: 0,
            norm,
            mean: mlp,
            dist: nn::DiagGaussian::new(1, 0.0),
        }
    }

    /// The deployed f32 forward pass stays within the stated action error bound.
    #[test]
    fn deployed_policy_within_action_error() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let policy = pendulum_test_policy(&mut rng);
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

    /// The per-box bound holds for the deployed policy at every state of the box, and it
    /// is tighter than the domain-wide one (what makes E provable on the car).
    #[test]
    fn deployed_policy_within_each_boxs_own_action_error() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(6);
        let policy = pendulum_test_policy(&mut rng);
        let env = envs::Pendulum::default();
        let cl = ClosedLoopBound::new(&env, &policy).unwrap();
        let global = cl.policy.action_error[0];
        let (mut tighter, mut boxes) = (0, 0);
        for _ in 0..300 {
            let w = [rng.gen_range(1e-4..0.1), rng.gen_range(1e-4..0.4)];
            let lo = [rng.gen_range(-3.1..3.0), rng.gen_range(-7.9..7.5)];
            let hi = [lo[0] + w[0], lo[1] + w[1]];
            let (_, _, errors) =
                cl.step_deployed(&Tv::box_coordinates(&lo, &hi), 1, 2, ActionError::Widen);
            let bound = errors[0];
            assert!(bound <= global);
            boxes += 1;
            tighter += usize::from(bound < 0.5 * global);
            for _ in 0..20 {
                let s = [rng.gen_range(lo[0]..hi[0]), rng.gen_range(lo[1]..hi[1])];
                let mut o = [0.0f32; 3];
                env.observe(&s, &mut o);
                let dep = policy.act_mean(&nn::Mat::from_column_slice(3, 1, &o))[(0, 0)] as f64;
                // The exact action, before the clip (the deployed one is compared unclipped).
                let mut obs = vec![Tv::constant(Iv::ZERO, 0); 3];
                env.observe_enclosure(&Tv::box_coordinates(&s, &s), &mut obs);
                cl.policy.norm.apply(&mut obs);
                let exact = cl.policy.net.enclose(&obs, 1, 0)[0].v;
                let gap = (dep - exact.lo).abs().max((dep - exact.hi).abs());
                assert!(gap <= bound + exact.width(), "{gap} > {bound} at {s:?}");
            }
        }
        assert!(
            tighter * 2 > boxes,
            "{tighter} of {boxes} boxes have half the global bound"
        );
    }
}
