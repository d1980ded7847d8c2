//! Checkpoints: the learner's whole state — nets, normaliser, the optimisers' moments
//! and β — in one `proto::Checkpoint`, and back. Reading, writing and finding
//! checkpoint files is `runfiles`' (no role owns the files).

use crate::algo::{Polyc, PolycConfig};
use anyhow::{bail, Result};
use nn::{Adam, AdamState, DiagGaussian, Vector};
use proto::{Checkpoint, OptimizerState};
use runfiles::{mlp_from_wire, mlp_to_wire, norm_from_wire, norm_to_wire};

fn opt_to_wire(a: &Adam) -> OptimizerState {
    OptimizerState {
        step: a.state.step,
        lr: a.lr,
        m: a.state.m.clone(),
        v: a.state.v.clone(),
    }
}

fn opt_from_wire(o: &OptimizerState, base_lr: f32) -> Adam {
    let mut a = Adam::new(o.m.len(), base_lr);
    a.lr = o.lr;
    a.state = AdamState {
        step: o.step,
        m: o.m.clone(),
        v: o.v.clone(),
    };
    a
}

/// Which weights a checkpoint holds and of which run: what the learner stamps on it.
pub struct Stamp<'a> {
    pub run: &'a str,
    pub env: &'a str,
    /// With `version`, the weights' name ([`Checkpoint::incarnation`]).
    pub incarnation: u64,
    pub version: u64,
    pub env_steps: u64,
}

/// The agent's state as a checkpoint; the counters and config are the service's.
pub fn to_checkpoint(
    p: &Polyc,
    stamp: Stamp<'_>,
    config_json: String,
    counters_json: String,
) -> Checkpoint {
    Checkpoint {
        run: stamp.run.to_string(),
        env: stamp.env.to_string(),
        incarnation: stamp.incarnation,
        version: stamp.version,
        env_steps: stamp.env_steps,
        created_unix_ms: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as u64)
            .unwrap_or(0),
        policy: mlp_to_wire(&p.policy),
        log_std: p.dist.log_std.as_slice().to_vec(),
        value: mlp_to_wire(&p.value),
        critic: mlp_to_wire(&p.critic),
        normalizer: norm_to_wire(&p.norm),
        policy_opt: opt_to_wire(&p.policy_opt),
        value_opt: opt_to_wire(&p.value_opt),
        critic_opt: opt_to_wire(&p.critic_opt),
        beta: p.beta,
        config_json,
        counters_json,
    }
}

/// Restores nets, normaliser, optimisers and β into `p` (built with the same config).
pub fn restore(p: &mut Polyc, c: &Checkpoint) -> Result<()> {
    let policy = mlp_from_wire(&c.policy)?;
    if policy.sizes() != p.policy.sizes() {
        bail!(
            "checkpoint policy sizes {:?} differ from this configuration's {:?}",
            policy.sizes(),
            p.policy.sizes()
        );
    }
    let cfg: &PolycConfig = &p.cfg;
    p.value = mlp_from_wire(&c.value)?;
    p.critic = mlp_from_wire(&c.critic)?;
    p.policy = policy;
    p.dist = DiagGaussian {
        log_std: Vector::from_column_slice(&c.log_std),
    };
    let enabled = p.norm.enabled;
    p.norm = norm_from_wire(&c.normalizer);
    p.norm.enabled = enabled;
    p.policy_opt = opt_from_wire(&c.policy_opt, cfg.lr);
    p.value_opt = opt_from_wire(&c.value_opt, cfg.lr);
    p.critic_opt = opt_from_wire(&c.critic_opt, cfg.critic_lr);
    p.beta = c.beta;
    Ok(())
}
