//! The inference-side nets every role shares: the acting policy and the Lyapunov
//! critic, each with the normaliser its inputs go through.

use crate::{DiagGaussian, Mat, Mlp, RunningNorm, Vector};
use rand::Rng;

/// What acting needs: normaliser, the deterministic action network and how actions are
/// sampled around it.
#[derive(Clone, Debug)]
pub struct Policy {
    pub version: u64,
    pub norm: RunningNorm,
    /// The deterministic action (PPO: the Gaussian's mean; SAC/LAC: `scale ⊙ tanh(μ(s))`,
    /// written as a tanh MLP ending in a diagonal scale layer). The environment clips it.
    pub mean: Mlp,
    /// PPO's Gaussian head (state-independent log-std); unused by a squashed policy.
    pub dist: DiagGaussian,
    /// SAC's and LAC's tanh-squashed Gaussian head, if this policy has one.
    pub squashed: Option<SquashedPolicy>,
}

/// `a = scale ⊙ tanh(μ(s) + σ(s)·ε)`: μ's net is the deterministic net without its
/// scale layer; log σ(s) has its own net (clamped to SB3's [−20, 2],
/// [`crate::squashed::LOG_STD_MIN`] and `MAX`).
#[derive(Clone, Debug)]
pub struct SquashedPolicy {
    pub pre_mean: Mlp,
    pub log_std: Mlp,
    pub scale: Vector,
}

impl SquashedPolicy {
    /// Splits a deterministic net `scale ⊙ tanh(μ(s))` (a tanh MLP whose last layer is
    /// `diag(scale)`, zero bias) into μ's net and the scale. None if the last layer is
    /// not such a layer.
    pub fn split(deterministic: &Mlp) -> Option<(Mlp, Vector)> {
        let n = deterministic.n_layers();
        let (w, b) = (deterministic.weights.last()?, deterministic.biases.last()?);
        let d = w.nrows();
        if n < 2 || w.ncols() != d || b.iter().any(|&v| v != 0.0) {
            return None;
        }
        let scale = Vector::from_fn(d, |i, _| w[(i, i)]);
        let diagonal = (0..d).all(|c| (0..d).all(|r| r == c || w[(r, c)] == 0.0));
        if !diagonal || scale.iter().any(|&s| s <= 0.0) {
            return None;
        }
        let mut pre = deterministic.clone();
        pre.weights.pop();
        pre.biases.pop();
        Some((pre, scale))
    }

    /// The deterministic net for μ's net and `scale`: one more layer, `diag(scale)`.
    pub fn deterministic(pre_mean: &Mlp, scale: &Vector) -> Mlp {
        let mut net = pre_mean.clone();
        net.weights.push(Mat::from_diagonal(scale));
        net.biases.push(Vector::zeros(scale.len()));
        net
    }
}

impl Policy {
    /// Deterministic action (the mean) for raw observations (`obs_dim × n`).
    pub fn act_mean(&self, obs: &Mat) -> Mat {
        self.mean.forward(&self.norm.normalized(obs))
    }

    /// Samples one action per column of raw observations: returns the deterministic
    /// action, the sampled action as the environment receives it (before its clip) and
    /// the sample's log-density (PPO: of the Gaussian; squashed: of `tanh(u)` in
    /// (−1, 1)ᵈ, with the tanh correction, as SB3 computes it).
    pub fn sample(&self, obs: &Mat, rng: &mut impl Rng) -> (Mat, Mat, Vector) {
        let x = self.norm.normalized(obs);
        let mean = self.mean.forward(&x);
        match &self.squashed {
            None => {
                let actions = self.dist.sample(&mean, rng);
                let logp = self.dist.log_prob(&mean, &actions);
                (mean, actions, logp)
            }
            Some(s) => {
                let mu = s.pre_mean.forward(&x);
                let log_std = s.log_std.forward(&x);
                let eps = crate::squashed::sample_eps(mu.nrows(), mu.ncols(), rng);
                let sample = crate::squashed::rsample(&mu, &log_std, &eps);
                let mut actions = sample.action;
                for mut col in actions.column_iter_mut() {
                    col.component_mul_assign(&s.scale);
                }
                let logp = sample.log_prob;
                (mean, actions, logp)
            }
        }
    }
}

/// The Lyapunov critic with the normaliser its inputs went through.
#[derive(Clone, Debug)]
pub struct Critic {
    pub norm: RunningNorm,
    pub net: Mlp,
}

impl Critic {
    /// V(o) for raw observations (`obs_dim × n`); one value per column.
    pub fn values(&self, obs: &Mat) -> Vec<f32> {
        self.net
            .forward(&self.norm.normalized(obs))
            .as_slice()
            .to_vec()
    }
}
