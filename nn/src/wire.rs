//! Conversions between nets and their wire form in `proto`, and the inference-side
//! policy every role shares.

use crate::{DiagGaussian, Mat, Mlp, RunningNorm, Vector};
use anyhow::{Context, Result};

/// An MLP in wire form.
pub fn mlp_to_wire(m: &Mlp) -> proto::MlpWeights {
    proto::MlpWeights {
        sizes: m.sizes().iter().map(|&s| s as u32).collect(),
        params: m.to_flat(),
    }
}

/// An MLP from wire form (already validated by the decoder, re-checked here).
pub fn mlp_from_wire(w: &proto::MlpWeights) -> Result<Mlp> {
    let sizes: Vec<usize> = w.sizes.iter().map(|&s| s as usize).collect();
    Mlp::from_flat(&sizes, &w.params).context("rebuilding an MLP from its wire form")
}

pub fn norm_to_wire(n: &RunningNorm) -> proto::Normalizer {
    proto::Normalizer {
        mean: n.mean.iter().map(|&x| x as f32).collect(),
        var: if n.enabled {
            n.var.iter().map(|&x| x as f32).collect()
        } else {
            vec![1.0; n.dim()]
        },
        count: if n.enabled { n.count } else { 0.0 },
        clip: n.clip,
    }
}

/// `count == 0` on the wire means "normalisation disabled".
pub fn norm_from_wire(w: &proto::Normalizer) -> RunningNorm {
    RunningNorm {
        mean: w.mean.iter().map(|&x| x as f64).collect(),
        var: w.var.iter().map(|&x| x as f64).collect(),
        count: w.count,
        clip: w.clip,
        enabled: w.count > 0.0,
    }
}

/// What acting needs: normaliser, policy mean network and the Gaussian head.
#[derive(Clone, Debug)]
pub struct Policy {
    pub version: u64,
    pub norm: RunningNorm,
    pub mean: Mlp,
    pub dist: DiagGaussian,
}

impl Policy {
    pub fn from_weights(w: &proto::PolicyWeights) -> Result<Self> {
        Ok(Self {
            version: w.version,
            norm: norm_from_wire(&w.normalizer),
            mean: mlp_from_wire(&w.policy).context("policy net")?,
            dist: DiagGaussian {
                log_std: Vector::from_column_slice(&w.log_std),
            },
        })
    }
    pub fn from_checkpoint(c: &proto::Checkpoint) -> Result<Self> {
        Ok(Self {
            version: c.version,
            norm: norm_from_wire(&c.normalizer),
            mean: mlp_from_wire(&c.policy).context("policy net")?,
            dist: DiagGaussian {
                log_std: Vector::from_column_slice(&c.log_std),
            },
        })
    }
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
    pub fn from_checkpoint(c: &proto::Checkpoint) -> Result<Self> {
        Ok(Self {
            norm: norm_from_wire(&c.normalizer),
            net: mlp_from_wire(&c.critic).context("critic net")?,
        })
    }
    /// V(o) for raw observations (`obs_dim × n`); one value per column.
    pub fn values(&self, obs: &Mat) -> Vec<f32> {
        self.net
            .forward(&self.norm.normalized(obs))
            .as_slice()
            .to_vec()
    }
}
