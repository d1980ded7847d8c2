//! Certifying a checkpoint: rebuild its controller and a candidate from the checkpoint,
//! then [`crate::certify`] them. Shared by the certifier service, the pictures and the
//! command line.

use crate::candidates::CriticCandidate;
use crate::config::CertifyConfig;
use crate::grid::certify;
use crate::landscape::Landscape;
use anyhow::Result;
use proto::status::Certificate;
use proto::Checkpoint;

/// Certifies one checkpoint with the learned critic.
pub fn certify_checkpoint(ckpt: &Checkpoint, cfg: &CertifyConfig) -> Result<Certificate> {
    Ok(certify_checkpoint_landscape(ckpt, cfg)?.0)
}

/// As [`certify_checkpoint`], also returning the per-cell landscape.
pub fn certify_checkpoint_landscape(
    ckpt: &Checkpoint,
    cfg: &CertifyConfig,
) -> Result<(Certificate, Landscape)> {
    certify_checkpoint_with(ckpt, cfg, "critic")
}

/// Certifies the checkpoint's controller with a named candidate: `critic` (the learned
/// V_θ) or `lqr` (xᵀPx from LQR on the linearised system, the classical baseline).
pub fn certify_checkpoint_with(
    ckpt: &Checkpoint,
    cfg: &CertifyConfig,
    candidate: &str,
) -> Result<(Certificate, Landscape)> {
    let env = envs::make(&ckpt.env)?;
    let policy = runfiles::policy_from_checkpoint(ckpt)?;
    match candidate {
        "critic" => {
            let critic = CriticCandidate(runfiles::critic_from_checkpoint(ckpt)?);
            certify(&env, &policy, &critic, cfg, &ckpt.run, ckpt.version)
        }
        "lqr" => {
            let q = crate::candidates::lqr(env.as_ref())?;
            certify(&env, &policy, &q, cfg, &ckpt.run, ckpt.version)
        }
        other => anyhow::bail!("unknown candidate {other:?}; known: critic, lqr"),
    }
}
