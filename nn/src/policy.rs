//! The inference-side nets every role shares: the acting policy and the Lyapunov
//! critic, each with the normaliser its inputs go through.

use crate::{DiagGaussian, Mat, Mlp, RunningNorm};

/// What acting needs: normaliser, policy mean network and the Gaussian head.
#[derive(Clone, Debug)]
pub struct Policy {
    pub version: u64,
    pub norm: RunningNorm,
    pub mean: Mlp,
    pub dist: DiagGaussian,
}

impl Policy {
    /// Deterministic action (the mean) for raw observations (`obs_dim × n`).
    pub fn act_mean(&self, obs: &Mat) -> Mat {
        self.mean.forward(&self.norm.normalized(obs))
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
