//! SAC's tanh-squashed diagonal Gaussian policy head, with a **state-dependent** log-std
//! (Stable-Baselines3's `SquashedDiagGaussianDistribution`).
//!
//! Why it differs from [`crate::DiagGaussian`]: SAC's actor outputs a mean *and* a
//! log-std for every state, squashes the Gaussian sample through tanh so actions land in
//! (−1, 1), and trains by differentiating its loss `E[α·log π(a|s) − Q(s, a)]` *through
//! the sample* (the reparameterisation trick: `u = μ + σ·ε` with the noise ε held fixed).
//! So what the learner needs is not the log-density of given actions but a sample, its
//! log-density (with tanh's change-of-variables correction) and the gradient of any loss
//! of both with respect to the mean and the log-std. Those are the free functions here;
//! [`SquashedGaussian`] offers the same ones as associated items.
//!
//! Layout as everywhere in this crate: every matrix is `act_dim × batch`, one sample per
//! column; per-sample scalars are `batch`-vectors.

use crate::gaussian::HALF_LN_2PI;
use crate::{Mat, Vector};
use rand::Rng;
use rand_distr::StandardNormal;

/// Lower clamp of the log-std (SB3's `LOG_STD_MIN`): σ ≥ e⁻²⁰ ≈ 2e-9.
pub const LOG_STD_MIN: f32 = -20.0;
/// Upper clamp of the log-std (SB3's `LOG_STD_MAX`): σ ≤ e² ≈ 7.4.
pub const LOG_STD_MAX: f32 = 2.0;

/// Added to `1 − tanh(u)²` inside the log-density's logarithm (SB3's `epsilon`), so a
/// saturated tanh costs at most −ln 1e-6 ≈ 13.8 nats per dimension instead of +∞.
const TANH_EPS: f32 = 1e-6;

/// A reparameterised sample and everything [`rsample_backward`] needs to differentiate
/// through it. All matrices are `act_dim × batch`.
#[derive(Clone, Debug, PartialEq)]
pub struct SquashedSample {
    /// The Gaussian sample before squashing, `u = μ + σ·ε`.
    pub pre: Mat,
    /// The action `tanh(u)`, in (−1, 1) (±1 once |u| is large enough that f32 rounds).
    pub action: Mat,
    /// log π(action) per column: the Gaussian log-density of `u` minus
    /// `Σ_d ln(1 − tanh(u_d)² + 1e-6)`.
    pub log_prob: Vector,
    /// The log-std actually used: the raw one clamped to [`LOG_STD_MIN`, `LOG_STD_MAX`].
    pub log_std: Mat,
    /// The standard-normal noise ε the sample was drawn with.
    pub eps: Mat,
}

/// Draws the reparameterised sample for noise `eps` (see [`sample_eps`]).
///
/// `log_std = clamp(log_std_raw, LOG_STD_MIN, LOG_STD_MAX)`, `u = mean + exp(log_std)·eps`,
/// `action = tanh(u)` and, per column,
/// `log_prob = Σ_d [−½ε² − log_std − ½ ln 2π − ln(1 − tanh(u)² + 1e-6)]`.
///
/// The Gaussian part is written in terms of ε rather than `(u − μ)/σ` (the same number in
/// exact arithmetic) because with σ down to e⁻²⁰ the latter would be mostly rounding
/// error. tanh is libm's exact f32 one, not the fast approximation of the MLP's forward
/// pass: near saturation `1 − tanh²` is what matters and the approximation's 1e-6 error
/// would swamp it. For the same reason `1 − tanh(u)²` is evaluated as `sech²(u) =
/// 1/cosh²(u)`, which keeps its relative accuracy where the f32 `tanh(u)` has rounded to
/// within an ulp of ±1.
///
/// Panics unless `mean`, `log_std_raw` and `eps` have the same shape.
pub fn rsample(mean: &Mat, log_std_raw: &Mat, eps: &Mat) -> SquashedSample {
    assert_eq!(
        mean.shape(),
        log_std_raw.shape(),
        "rsample: mean and log_std_raw differ in shape"
    );
    assert_eq!(
        mean.shape(),
        eps.shape(),
        "rsample: mean and eps differ in shape"
    );
    let (d, batch) = mean.shape();
    let log_std = log_std_raw.map(|l| l.clamp(LOG_STD_MIN, LOG_STD_MAX));
    let mut pre = mean.clone();
    for ((u, &l), &e) in pre.iter_mut().zip(log_std.iter()).zip(eps.iter()) {
        *u += l.exp() * e;
    }
    let action = pre.map(f32::tanh);
    let mut log_prob = Vector::zeros(batch);
    if d > 0 {
        let cols = pre
            .as_slice()
            .chunks_exact(d)
            .zip(log_std.as_slice().chunks_exact(d))
            .zip(eps.as_slice().chunks_exact(d));
        for (lp, ((u, l), e)) in log_prob.iter_mut().zip(cols) {
            let mut sum = 0.0f32;
            for ((&u, &l), &e) in u.iter().zip(l).zip(e) {
                sum += -0.5 * e * e - l - HALF_LN_2PI - (sech2(u) + TANH_EPS).ln();
            }
            *lp = sum;
        }
    }
    SquashedSample {
        pre,
        action,
        log_prob,
        log_std,
        eps: eps.clone(),
    }
}

/// The reparameterised gradient of a loss `L(action, log_prob)` with ε held fixed:
/// given `grad_action = ∂L/∂action` (`act_dim × batch`) and `grad_log_prob = ∂L/∂log_prob`
/// (a `batch`-vector), returns `(∂L/∂mean, ∂L/∂log_std_raw)`, both `act_dim × batch`.
///
/// Per entry, with `t = tanh(u)`, `s = 1 − t²` (as `sech²(u)`, see [`rsample`]),
/// `g_a = grad_action` and `g_l = grad_log_prob` of its column:
/// - `∂t/∂u = s` and `∂log_prob/∂u = 2t·s/(s + 1e-6)` (from `−ln(s + 1e-6)`), so
///   `∂L/∂u = g_a·s + g_l·2t·s/(s + 1e-6)`;
/// - `∂u/∂mean = 1`, hence `∂L/∂mean = ∂L/∂u`;
/// - `∂u/∂log_std = σ·ε`, and `log_prob` has its own `−log_std` term, hence
///   `∂L/∂log_std = ∂L/∂u·σ·ε − g_l`. The `−½ε²` term depends on neither (ε is fixed;
///   this is also what autograd gives SB3, where `(u − μ)/σ` is ε whatever μ and σ are);
/// - through the clamp, `∂L/∂log_std_raw` is that where the raw log-std was inside
///   [`LOG_STD_MIN`, `LOG_STD_MAX`] and 0 where it was clamped. The sample keeps only
///   the clamped value, so an entry sitting exactly on a bound counts as clamped
///   (PyTorch would pass the gradient there; the two differ only on that measure-zero
///   set).
///
/// Panics if the shapes do not match `s`.
pub fn rsample_backward(
    s: &SquashedSample,
    grad_action: &Mat,
    grad_log_prob: &Vector,
) -> (Mat, Mat) {
    let (d, batch) = s.action.shape();
    for (m, what) in [(&s.pre, "pre"), (&s.log_std, "log_std"), (&s.eps, "eps")] {
        assert_eq!(
            m.shape(),
            (d, batch),
            "rsample_backward: the sample's {what} and action differ in shape"
        );
    }
    assert_eq!(
        s.log_prob.len(),
        batch,
        "rsample_backward: the sample's log_prob needs one entry per column"
    );
    assert_eq!(
        grad_action.shape(),
        (d, batch),
        "rsample_backward: grad_action and action differ in shape"
    );
    assert_eq!(
        grad_log_prob.len(),
        batch,
        "rsample_backward: grad_log_prob needs one entry per column"
    );
    let mut d_mean = Mat::zeros(d, batch);
    let mut d_log_std = Mat::zeros(d, batch);
    if d == 0 {
        return (d_mean, d_log_std);
    }
    let cols = d_mean
        .as_mut_slice()
        .chunks_exact_mut(d)
        .zip(d_log_std.as_mut_slice().chunks_exact_mut(d))
        .zip(s.pre.as_slice().chunks_exact(d))
        .zip(s.action.as_slice().chunks_exact(d))
        .zip(s.log_std.as_slice().chunks_exact(d))
        .zip(s.eps.as_slice().chunks_exact(d))
        .zip(grad_action.as_slice().chunks_exact(d))
        .zip(grad_log_prob.iter());
    for (((((((dm, dl), u), t), l), e), ga), &gl) in cols {
        for k in 0..d {
            let sd = sech2(u[k]);
            let du = ga[k] * sd + gl * 2.0 * t[k] * sd / (sd + TANH_EPS);
            dm[k] = du;
            let inside = l[k] > LOG_STD_MIN && l[k] < LOG_STD_MAX;
            dl[k] = if inside {
                du * l[k].exp() * e[k] - gl
            } else {
                0.0
            };
        }
    }
    (d_mean, d_log_std)
}

/// Standard-normal noise for [`rsample`], `act_dim × batch`, drawn in column-major order
/// (sample by sample, as [`crate::DiagGaussian::sample`] does).
pub fn sample_eps(act_dim: usize, batch: usize, rng: &mut impl Rng) -> Mat {
    let data: Vec<f32> = (0..act_dim * batch)
        .map(|_| rng.sample(StandardNormal))
        .collect();
    Mat::from_vec(act_dim, batch, data)
}

/// The deterministic action `tanh(mean)` (SB3's `deterministic=True`, used for
/// evaluation): exactly [`rsample`]'s action for ε = 0.
pub fn deterministic(mean: &Mat) -> Mat {
    mean.map(f32::tanh)
}

/// The same helpers as associated items, for callers who prefer
/// `SquashedGaussian::rsample(..)` to `squashed::rsample(..)`. It holds nothing: the
/// distribution's parameters are per-state outputs of the actor net, not stored state.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SquashedGaussian;

impl SquashedGaussian {
    pub const LOG_STD_MIN: f32 = LOG_STD_MIN;
    pub const LOG_STD_MAX: f32 = LOG_STD_MAX;

    /// See [`rsample`].
    pub fn rsample(mean: &Mat, log_std_raw: &Mat, eps: &Mat) -> SquashedSample {
        rsample(mean, log_std_raw, eps)
    }
    /// See [`rsample_backward`].
    pub fn rsample_backward(
        s: &SquashedSample,
        grad_action: &Mat,
        grad_log_prob: &Vector,
    ) -> (Mat, Mat) {
        rsample_backward(s, grad_action, grad_log_prob)
    }
    /// See [`sample_eps`].
    pub fn sample_eps(act_dim: usize, batch: usize, rng: &mut impl Rng) -> Mat {
        sample_eps(act_dim, batch, rng)
    }
    /// See [`deterministic`].
    pub fn deterministic(mean: &Mat) -> Mat {
        deterministic(mean)
    }
}

/// `1 − tanh(u)² = 1/cosh(u)²`, accurate to a few ulp relative even where `tanh(u)` is
/// within an ulp of ±1 (and 0, not NaN, once `cosh(u)²` overflows at |u| ≳ 44).
fn sech2(u: f32) -> f32 {
    let c = u.cosh();
    1.0 / (c * c)
}
