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
use std::path::Path;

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
/// V_θ), `lqr` (xᵀPx from LQR on the linearised system, the classical baseline) or `lac`
/// (a LAC learner's own L(s, π(s))).
pub fn certify_checkpoint_with(
    ckpt: &Checkpoint,
    cfg: &CertifyConfig,
    candidate: &str,
) -> Result<(Certificate, Landscape)> {
    let env = cfg.certification_env(&ckpt.env)?;
    let policy = runfiles::policy_from_checkpoint(ckpt)?;
    let (mut cert, landscape) = certify_on(&env, &policy, ckpt, cfg, candidate)?;
    note_equilibrium_hold(
        &mut cert,
        crate::closed_loop::equilibrium_hold(env.as_ref(), &policy, &cfg.for_env(env.spec())),
        env.spec().dt,
    );
    cfg.check_cancelled("the simulation from the equilibrium")?;
    if let Some(scope) = env.certification_scope() {
        // A sub-system's certificate says so where a reader looks first.
        cert.claim = format!("Scope: {scope}. {}", cert.claim);
        cert.assumptions.insert(
            0,
            format!(
                "the checkpoint was trained on {}; this certificate is about {}, {scope}, with the same observation and action spaces",
                ckpt.env,
                env.spec().id
            ),
        );
    }
    if let Some(why) = env.sound_infeasible_because() {
        if cert.soundness != "sound" {
            cert.claim = format!(
                "{} No sound certificate exists for {}: {why}.",
                cert.claim,
                env.spec().id
            );
            cert.assumptions
                .push(format!("heuristic only, no sound certificate: {why}"));
        }
    }
    Ok((cert, landscape))
}

/// Puts the equilibrium check into `cert`. A controller that leaves D from x* itself
/// refutes every invariant set in D around x*: the verdict is `not_validated` whatever
/// the level search found, with the reason first and in the claim.
fn note_equilibrium_hold(cert: &mut Certificate, hold: proto::status::EquilibriumHold, dt: f64) {
    if let Some(why) = crate::closed_loop::refuted_because(&hold, dt) {
        if cert.verdict == "validated" {
            // Cannot happen for a sound proof of the same model (its S is invariant and
            // holds x*) unless the f64 simulation and the enclosure disagree: say so.
            cert.reasons.push(format!(
                "the level search validated a set that the simulation from the equilibrium leaves ({} certificate): the simulation wins",
                cert.soundness
            ));
            cert.verdict = "not_validated".into();
            cert.cells_certified = 0;
            cert.certified_volume_fraction = 0.0;
        }
        cert.reasons.insert(0, why.clone());
        // A heuristic claim keeps its label first; the refutation follows it.
        use crate::certificate::HEURISTIC_LABEL;
        cert.claim = match cert.claim.strip_prefix(HEURISTIC_LABEL) {
            Some(rest) => format!("{HEURISTIC_LABEL}{why}. What was sampled: {rest}"),
            None => {
                let mut sentence = why;
                sentence[..1].make_ascii_uppercase();
                format!("{sentence}. {}", cert.claim)
            }
        };
    }
    cert.equilibrium_hold = Some(hold);
}

/// The candidate named, certified on `env` for `policy`.
fn certify_on(
    env: &std::sync::Arc<dyn envs::Env>,
    policy: &nn::Policy,
    ckpt: &Checkpoint,
    cfg: &CertifyConfig,
    candidate: &str,
) -> Result<(Certificate, Landscape)> {
    match candidate {
        "critic" => {
            let critic = CriticCandidate(runfiles::critic_from_checkpoint(ckpt)?);
            certify(env, policy, &critic, cfg, &ckpt.run, ckpt.version)
        }
        "lqr" => {
            let q = crate::candidates::lqr(env.as_ref())?;
            certify(env, policy, &q, cfg, &ckpt.run, ckpt.version)
        }
        "lac" => {
            let l = crate::candidates::LacCandidate::new(
                policy,
                runfiles::lac_critic_from_checkpoint(ckpt)?,
            )?;
            certify(env, policy, &l, cfg, &ckpt.run, ckpt.version)
        }
        other => anyhow::bail!("unknown candidate {other:?}; known: critic, lqr, lac"),
    }
}

/// A checkpoint file certified: what `polyc certify` prints and draws.
pub struct CertifiedFile {
    /// Carries `checkpoint_sha256`, the digest of the bytes certified.
    pub certificate: Certificate,
    pub landscape: Landscape,
    pub checkpoint: Checkpoint,
}

/// Reads the checkpoint at `path` and certifies it as [`certify_checkpoint_with`] does,
/// stamping the certificate with the SHA-256 of the file's bytes (so a reader can tell
/// which file it describes after the run directory changed).
pub fn certify_file(path: &Path, cfg: &CertifyConfig, candidate: &str) -> Result<CertifiedFile> {
    let (checkpoint, sha256) = runfiles::load_with_digest(path)?;
    let (mut certificate, landscape) = certify_checkpoint_with(&checkpoint, cfg, candidate)?;
    certificate.checkpoint_sha256 = Some(sha256);
    certificate.checkpoint_incarnation =
        Some(proto::status::incarnation_hex(checkpoint.incarnation));
    Ok(CertifiedFile {
        certificate,
        landscape,
        checkpoint,
    })
}

impl CertifiedFile {
    /// When the landscape is a display grid rather than the cells certified (the
    /// sampling method), a sentence that says so, for whoever shows or writes it.
    pub fn display_grid_note(&self) -> Option<String> {
        match self.landscape.kind {
            crate::LandscapeKind::Display { samples } => Some(format!(
                "the {} method certified from {samples} samples; the landscape drawn and written is V and L V on a {} display grid",
                self.certificate.method,
                self.landscape
                    .grid
                    .iter()
                    .map(|n| n.to_string())
                    .collect::<Vec<_>>()
                    .join("x")
            )),
            _ => None,
        }
    }
}
