//! The PPO side of [`crate::Polyc::update`] as pure functions: GAE, the Lyapunov-shaped
//! advantage, the PPO-clip loss with its entropy bonus, and the value loss, each with the
//! gradient the update steps on. The update calls exactly these, and
//! `learner/tests/gradients.rs` checks them against finite differences and hand-computed
//! answers.

use crate::algo::Segment;
use nn::{DiagGaussian, Mat, Mlp, MlpGrads, Vector};

/// GAE(λ) advantages and returns `A + V(s)` per environment column of each segment, `v`
/// and `vn` the value net at every transition's observation and successor (segments
/// flattened in order, time-major within a segment).
///
/// The recursion is cut at every episode end; the successor's value is bootstrapped
/// unless the episode *terminated*: a time-out (truncation) is not a terminal state, so
/// its `V(s')` — the value of the episode's final observation — still counts. The end
/// of a segment is cut the same way, bootstrapped from `V(s')`.
pub fn gae(
    segments: &[Segment],
    v: &[f32],
    vn: &[f32],
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = v.len();
    let mut adv = vec![0.0f32; n];
    let mut offset = 0;
    for s in segments {
        for e in 0..s.n_envs {
            let mut last = 0.0f32;
            for t in (0..s.n_steps).rev() {
                let i = t * s.n_envs + e;
                let j = offset + i;
                let not_term = if s.terminated[i] { 0.0 } else { 1.0 };
                let not_done = if s.terminated[i] || s.truncated[i] {
                    0.0
                } else {
                    1.0
                };
                let delta = s.rewards[i] + gamma * not_term * vn[j] - v[j];
                last = delta + gamma * lambda * not_done * last;
                adv[j] = last;
            }
        }
        offset += s.n_envs * s.n_steps;
    }
    let returns = adv.iter().zip(v).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// Algorithm 1, line 17: `A_L = (1 − β)·Â + β·min(0, −L V_θ)` per transition, from the
/// GAE advantages `adv` and the critic's discretised Lie derivatives `lie`
/// ([`crate::Polyc::lie_derivative`]). The Lyapunov term only ever lowers the advantage:
/// a transition along which V_θ grows is penalised, one along which it falls earns nothing.
pub fn shaped_advantage(adv: &[f32], lie: &[f32], beta: f32) -> Vec<f32> {
    adv.iter()
        .zip(lie)
        .map(|(&a, &l)| (1.0 - beta) * a + beta * (-l).min(0.0))
        .collect()
}

/// [`shaped_advantage`] with the Lyapunov term min(0, −L V_θ) first scaled by
/// std(Â)/std(min(0, −L V_θ)) over the batch (left as it is where either spread is 0),
/// so that β is the weight of two terms of the same spread.
pub fn shaped_advantage_balanced(adv: &[f32], lie: &[f32], beta: f32) -> Vec<f32> {
    let term: Vec<f32> = lie.iter().map(|&l| (-l).min(0.0)).collect();
    let sd = |x: &[f32]| -> f64 {
        let n = x.len().max(1) as f64;
        let m = x.iter().map(|&v| v as f64).sum::<f64>() / n;
        (x.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / n).sqrt()
    };
    let (sa, st) = (sd(adv), sd(&term));
    let k = if sa > 0.0 && st > 0.0 && (sa / st).is_finite() {
        (sa / st) as f32
    } else {
        1.0
    };
    adv.iter()
        .zip(&term)
        .map(|(&a, &t)| (1.0 - beta) * a + beta * k * t)
        .collect()
}

/// One PPO minibatch: normalised observations (one column each), the actions taken,
/// their log-probabilities under the policy that collected them and their advantages
/// (already normalised if the update normalises them; constants of the loss).
pub struct PolicyBatch<'a> {
    pub obs: &'a Mat,
    pub actions: &'a Mat,
    pub old_log_probs: &'a [f32],
    pub advantages: &'a [f32],
}

/// The PPO-clip loss of one minibatch and its gradient.
#[derive(Clone, Debug)]
pub struct PolicyLoss {
    /// `−mean_k min(r_k·A_k, clip(r_k, 1 − ε, 1 + ε)·A_k)` with `r_k = π(a_k|s_k)/π_old(a_k|s_k)`
    /// (what the learner reports as `policy_loss`).
    pub surrogate: f64,
    /// `surrogate − c_ent·H(π)`: the loss the gradients below are of.
    pub total: f64,
    /// ∂total/∂μ, one column per sample (`act_dim × m`).
    pub d_mean: Mat,
    /// ∂total/∂log σ (`act_dim`).
    pub d_log_std: Vector,
    /// `Σ_k (r_k − 1) − log r_k`, the approximate-KL estimator summed over the minibatch.
    pub kl_sum: f64,
    /// Samples with `|r_k − 1| > ε`.
    pub clipped: usize,
}

/// PPO-clip loss with entropy bonus `c_ent` of the Gaussian policy `dist` around `mean`
/// (the policy net's output on `b.obs`), clip range `clip`.
///
/// Where the clipped term is the smaller one (`r > 1 + ε` with `A > 0`, `r < 1 − ε` with
/// `A < 0`) the loss is constant in the policy and contributes no gradient; elsewhere
/// `∂/∂log π_k = −A_k·r_k/m`. The entropy of a state-independent diagonal Gaussian is
/// `Σ log σ + const`, so the bonus adds `−c_ent` to every log-std entry's gradient.
pub fn ppo_clip_loss(
    dist: &DiagGaussian,
    mean: &Mat,
    b: &PolicyBatch,
    clip: f32,
    ent_coef: f32,
) -> PolicyLoss {
    let m = mean.ncols();
    assert_eq!(
        b.old_log_probs.len(),
        m,
        "one old log-probability per sample"
    );
    assert_eq!(b.advantages.len(), m, "one advantage per sample");
    let logp = dist.log_prob(mean, b.actions);
    let mut w = Vector::zeros(m);
    let (mut loss, mut kl_sum, mut clipped) = (0.0f64, 0.0f64, 0usize);
    for k in 0..m {
        let log_ratio = logp[k] - b.old_log_probs[k];
        let r = log_ratio.exp();
        let adv = b.advantages[k];
        let (u, c) = (r * adv, r.clamp(1.0 - clip, 1.0 + clip) * adv);
        loss -= u.min(c) as f64;
        if u <= c {
            w[k] = -adv * r / m as f32;
        }
        kl_sum += ((r - 1.0) - log_ratio) as f64;
        if (r - 1.0).abs() > clip {
            clipped += 1;
        }
    }
    let surrogate = loss / m as f64;
    let (d_mean, mut d_log_std) = dist.log_prob_grads(mean, b.actions, &w);
    d_log_std.add_scalar_mut(-ent_coef);
    PolicyLoss {
        surrogate,
        total: surrogate - (ent_coef * dist.entropy()) as f64,
        d_mean,
        d_log_std,
        kl_sum,
        clipped,
    }
}

/// [`ppo_clip_loss`] of the policy net `policy` on `b`, with the net's parameter gradient
/// written into `grads` (overwritten) and the log-std gradient in the returned loss.
pub fn policy_gradient(
    policy: &Mlp,
    dist: &DiagGaussian,
    b: &PolicyBatch,
    clip: f32,
    ent_coef: f32,
    grads: &mut MlpGrads,
) -> PolicyLoss {
    let (mean, tape) = policy.forward_train(b.obs);
    let loss = ppo_clip_loss(dist, &mean, b, clip, ent_coef);
    grads.fill_zero();
    policy.backward(&tape, &loss.d_mean, grads);
    loss
}

/// `½·mean_k (V_k − G_k)²` of the value net's outputs `v` (`1 × m`) against the returns
/// `G`, and its gradient `(V_k − G_k)/m` with respect to `v`.
pub fn value_loss(v: &Mat, returns: &[f32]) -> (f64, Mat) {
    let m = v.len();
    assert_eq!(returns.len(), m, "one return per value");
    let mut g = Mat::zeros(1, m);
    let mut loss = 0.0f64;
    for k in 0..m {
        let e = v[k] - returns[k];
        loss += 0.5 * (e * e) as f64 / m as f64;
        g[k] = e / m as f32;
    }
    (loss, g)
}

/// [`value_loss`] of the value net `value` on `obs`, with its parameter gradient written
/// into `grads` (overwritten).
pub fn value_gradient(value: &Mlp, obs: &Mat, returns: &[f32], grads: &mut MlpGrads) -> f64 {
    let (v, tape) = value.forward_train(obs);
    let (loss, g) = value_loss(&v, returns);
    grads.fill_zero();
    value.backward(&tape, &g, grads);
    loss
}

#[cfg(test)]
mod balanced_tests {
    use super::*;

    /// The balanced term has the advantages' spread: a Lie derivative 1000 times the
    /// advantages' scale mixes in at β, not a thousandfold; the raw sum is left to the
    /// term, and β = 0 is plain PPO either way.
    #[test]
    fn the_balanced_lyapunov_term_has_the_advantages_spread() {
        let adv = [1.0f32, -1.0, 0.5, -0.5, 0.0, 2.0];
        let lie = [3000.0f32, -1000.0, 0.0, 1500.0, -200.0, 500.0];
        let sd = |x: &[f32]| {
            let m = x.iter().sum::<f32>() / x.len() as f32;
            (x.iter().map(|v| (v - m).powi(2)).sum::<f32>() / x.len() as f32).sqrt()
        };
        let balanced = shaped_advantage_balanced(&adv, &lie, 1.0);
        assert!(
            (sd(&balanced) - sd(&adv)).abs() < 1e-4 * sd(&adv),
            "{balanced:?}"
        );
        // Only violations are penalised, and in order of size.
        assert_eq!(balanced[1], 0.0);
        assert!(balanced[0] < balanced[3] && balanced[3] < balanced[5] && balanced[5] < 0.0);
        let raw = shaped_advantage(&adv, &lie, 0.5);
        assert!(sd(&raw) > 300.0 * sd(&adv));
        let half = shaped_advantage_balanced(&adv, &lie, 0.5);
        assert!(sd(&half) < 2.0 * sd(&adv), "{half:?}");
        assert_eq!(shaped_advantage_balanced(&adv, &lie, 0.0), adv.to_vec());
        // No violation at all: nothing to scale, the advantages pass through halved.
        let none = shaped_advantage_balanced(&adv, &[-1.0; 6], 0.5);
        assert_eq!(none, adv.map(|a| 0.5 * a).to_vec());
    }
}
