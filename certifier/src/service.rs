//! The certifier process: follows checkpoints, certifies the newest, publishes
//! certificates, and sends the learner what it found wrong (counterexamples and fixed
//! points) on `counterexamples/<version>`.

pub use crate::checkpoint::{
    certify_checkpoint, certify_checkpoint_landscape, certify_checkpoint_with,
};
use crate::config::CertifyConfig;
use anyhow::{Context, Result};
use proto::net::LatestValue;
use proto::status::{Certificate, CheckpointPhase, CounterexampleSet, RunPhase};
use proto::{keys, Checkpoint};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::handlers::RingChannel;
use zenoh::Session;

/// The share of the configured sound budget (boxes and seconds) an intermediate
/// checkpoint's proof gets. The run will supersede that checkpoint: a full-budget proof
/// (the car's takes about 10 min) would hold back the next one. The final checkpoint,
/// the one the run's summary waits for, does not wait for it at all: its arrival
/// cancels an intermediate proof (`CertifyConfig::cancel`).
pub const INTERMEDIATE_SOUND_SHARE: f64 = 0.25;

/// What the certifier process is told.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CertifierConfig {
    pub run: String,
    pub id: String,
    /// Where `certificates.jsonl` is appended.
    pub run_dir: PathBuf,
    pub certify: CertifyConfig,
}

/// At most this many counterexample states per published set (the most violated first),
/// so the message stays a few tens of kilobytes.
pub const MAX_PUBLISHED_COUNTEREXAMPLES: usize = 512;
/// At most this many fixed points per published set.
pub const MAX_PUBLISHED_FIXED_POINTS: usize = 64;

/// What to publish on `counterexamples/<version>` for `cert`: its counterexample states
/// (largest decrease bound `g` first, capped) and its fixed points other than the
/// equilibrium; None when it has neither.
pub fn counterexample_set(cert: &Certificate) -> Option<CounterexampleSet> {
    let finite = |s: &[f64]| s.iter().all(|v| v.is_finite());
    let mut cex: Vec<_> = cert
        .counterexamples
        .iter()
        .filter(|c| finite(&c.state) && c.g.is_finite())
        .collect();
    cex.sort_by(|a, b| b.g.total_cmp(&a.g));
    let states: Vec<Vec<f64>> = cex
        .iter()
        .take(MAX_PUBLISHED_COUNTEREXAMPLES)
        .map(|c| c.state.clone())
        .collect();
    let fixed_points: Vec<Vec<f64>> = cert
        .fixed_points
        .iter()
        .filter(|f| f.kind != "equilibrium" && finite(&f.state))
        .take(MAX_PUBLISHED_FIXED_POINTS)
        .map(|f| f.state.clone())
        .collect();
    if states.is_empty() && fixed_points.is_empty() {
        return None;
    }
    Some(CounterexampleSet {
        run: cert.run.clone(),
        env: cert.env.clone(),
        checkpoint_version: cert.checkpoint_version,
        states,
        fixed_points,
    })
}

/// Runs until `stop` turns true. Only the newest checkpoint is kept while one is being
/// certified (a ring of one), so a slow certifier never queues without bound.
/// `live`, if given, receives each certificate (for `polyc up`).
pub async fn run(
    cfg: CertifierConfig,
    session: Session,
    mut stop: watch::Receiver<bool>,
    live: Option<watch::Sender<Option<Certificate>>>,
) -> Result<u64> {
    keys::check_chunk("run id", &cfg.run).map_err(anyhow::Error::msg)?;
    std::fs::create_dir_all(&cfg.run_dir)
        .with_context(|| format!("creating {}", cfg.run_dir.display()))?;
    let ckey = keys::checkpoints(&cfg.run);
    let _token = session
        .liveliness()
        .declare_token(keys::alive(&cfg.run, "certifier", &cfg.id))
        .await
        .map_err(proto::net::zerr)?;
    let sub = session
        .declare_subscriber(&ckey)
        .with(RingChannel::new(1))
        .await
        .map_err(proto::net::zerr)?;
    // Late joiners get the newest certificate and picture on `get`.
    let latest = LatestValue::declare(
        &session,
        keys::certificates_all(&cfg.run),
        Encoding::APPLICATION_JSON,
    )
    .await?;
    // The (version, mode is the configured one) of the certificate `latest` holds: a
    // heuristic certificate never replaces the configured mode's of the same version.
    let mut latest_rank: Option<(u64, bool)> = None;
    let latest_picture = LatestValue::declare(
        &session,
        keys::pictures_landscape(&cfg.run),
        Encoding::IMAGE_PNG,
    )
    .await?;

    // Start from the newest checkpoint there is: the learner's latest (a `get`) or, when
    // no learner answers (it is down, or the run is over), the run directory's newest.
    // Each comes with the SHA-256 of its bytes, which is what a certificate is of.
    let mut pending: Option<(Checkpoint, String)> = None;
    if let Ok(replies) = session.get(&ckey).timeout(Duration::from_secs(3)).await {
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.result() {
                let bytes = s.payload().to_bytes();
                match proto::decode::<Checkpoint>(&bytes) {
                    Ok(c) if pending.as_ref().is_none_or(|(p, _)| c.version > p.version) => {
                        pending = Some((c, runfiles::sha256_hex(&bytes)))
                    }
                    Ok(_) => {}
                    Err(e) => tracing::warn!("ignoring checkpoint reply: {e}"),
                }
            }
        }
    }
    if pending.is_none() {
        match runfiles::load_latest(&cfg.run_dir) {
            Ok(Some((path, _))) => {
                match runfiles::load_with_digest(&path) {
                    Ok(c) => {
                        tracing::info!("no learner answered; certifying the run directory's newest checkpoint {}", path.display());
                        pending = Some(c);
                    }
                    Err(e) => tracing::warn!("{e:#}"),
                }
            }
            Ok(None) => {}
            Err(e) => tracing::warn!("no checkpoint of the run directory to start from: {e:#}"),
        }
    }
    tracing::info!(
        have_checkpoint = pending.is_some(),
        "certifier following {ckey}"
    );
    let mut certified = 0u64;
    // The (version, content digest) last certified: a version whose content changed
    // (a learner that rewrote it) is certified again.
    let mut last_certified: Option<(u64, String)> = None;
    let mut log = runfiles::JsonLines::open(&cfg.run_dir.join("certificates.jsonl"))?;
    // Failed appends to certificates.jsonl: logged and counted, and the certificate is
    // still published (the topic, not the file, is what dashboards read).
    let mut write_errors = 0u64;
    loop {
        let (ckpt, sha256) = match pending.take() {
            Some(c) => c,
            None => tokio::select! {
                s = sub.recv_async() => {
                    let s = s.map_err(|e| anyhow::anyhow!("checkpoint subscriber closed: {e}"))?;
                    match decode_checkpoint(&s) {
                        Some(c) => c,
                        None => continue,
                    }
                }
                _ = stop.changed() => { if *stop.borrow() { break; } continue; }
            },
        };
        if ckpt.run != cfg.run
            || last_certified
                .as_ref()
                .is_some_and(|(v, d)| *v == ckpt.version && *d == sha256)
        {
            continue;
        }
        if last_certified
            .as_ref()
            .is_some_and(|(v, _)| *v == ckpt.version)
        {
            tracing::warn!(version = ckpt.version, sha256 = %sha256, "checkpoint content changed since its certificate; certifying it again");
        }
        let version = ckpt.version;
        // Sound certificates take seconds: publish the quick heuristic one first
        // (labelled so), then the proof. Checkpoints that arrive meanwhile wait in the
        // ring of one, so the certifier always moves on to the newest.
        let mut passes = vec![cfg.certify.clone()];
        if cfg.certify.mode == crate::Mode::Sound {
            let mut quick = cfg.certify.clone();
            quick.mode = crate::Mode::Almost;
            passes.insert(0, quick);
        }
        // The run's final checkpoint also gets the paper's other heuristic check, for
        // the summary's labelled heuristic figures; the configured mode comes last, so
        // it is the one a `get` returns.
        let is_final = is_final_checkpoint(&ckpt);
        if is_final {
            for mode in [crate::Mode::Almost, crate::Mode::Strict] {
                // Strict mode's margin needs grid neighbours, which samples do not have.
                let possible =
                    mode != crate::Mode::Strict || cfg.certify.method == crate::Method::Grid;
                if possible && mode != cfg.certify.mode && !passes.iter().any(|p| p.mode == mode) {
                    let mut extra = cfg.certify.clone();
                    extra.mode = mode;
                    passes.insert(passes.len() - 1, extra);
                }
            }
        }
        if !is_final {
            for p in passes.iter_mut().filter(|p| p.mode == crate::Mode::Sound) {
                p.sound_time_limit_s *= INTERMEDIATE_SOUND_SHARE;
                p.sound_max_boxes = (p.sound_max_boxes as f64 * INTERMEDIATE_SOUND_SHARE) as u64;
            }
        }
        let ckpt = Arc::new(ckpt);
        // Raised when the run's final checkpoint arrives during this (intermediate)
        // checkpoint's proof: the proof stops at its next deadline check and nothing
        // of it is published, and the final checkpoint is certified next.
        let cancel = Arc::new(AtomicBool::new(false));
        for mut c in passes {
            if !is_final
                && pending
                    .as_ref()
                    .is_some_and(|(p, _)| p.run == cfg.run && is_final_checkpoint(p))
            {
                tracing::info!(
                    version,
                    mode = c.mode.name(),
                    "the run's final checkpoint is waiting; this checkpoint's other passes are skipped"
                );
                break;
            }
            c.cancel = Some(cancel.clone());
            let incarnation = ckpt.incarnation;
            let ck = ckpt.clone();
            // The final certificate's pictures (landscape and phase plane) go into the
            // run directory beside summary.json.
            let final_pictures =
                (is_final && c.mode == cfg.certify.mode).then(|| cfg.run_dir.clone());
            let mode = c.mode;
            let mut proof = tokio::task::spawn_blocking(move || {
                // Inside the computation: a stop test's moment (a proof that would
                // run for ever).
                proto::failpoint::hit("proving");
                proto::failpoint::stall("proof-stalls", || c.cancelled());
                let (cert, land) = certify_checkpoint_landscape(&ck, &c)?;
                if let Some(dir) = final_pictures {
                    let drawn = crate::plot::checkpoint_pictures_of(
                        &ck,
                        &cert,
                        &land,
                        &crate::plot::PlotOptions::default(),
                    )
                    .and_then(|p| p.write_to(&dir));
                    match drawn {
                        Ok(paths) => tracing::info!(
                            version = ck.version,
                            "final pictures: {}",
                            paths
                                .iter()
                                .map(|p| p.display().to_string())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                        Err(e) => tracing::warn!("could not draw the final pictures: {e:#}"),
                    }
                }
                // A picture that fails to render must not cost the certificate.
                let pictures = crate::plot::landscape_pictures(&land, &cert)
                    .map_err(|e| {
                        tracing::warn!("no landscape picture for version {}: {e:#}", ck.version)
                    })
                    .ok();
                anyhow::Ok((cert, pictures))
            });
            // A proof cannot be interrupted (the car's final one takes ~10 min), so a
            // stop does not wait for it: the computation is abandoned, nothing of it
            // was recorded yet, and the process's runtime is shut down without waiting
            // for its thread (`main`). The checkpoint is certified again by the next
            // certifier, from the run directory or the learner.
            let cert = loop {
                tokio::select! {
                    r = &mut proof => break r.context("certification task panicked")?,
                    _ = stopped(&mut stop) => {
                        tracing::info!(version, mode = mode.name(), "stopped while certifying; the computation is abandoned");
                        return Ok(certified);
                    }
                    // Checkpoints that arrive meanwhile: the newest waits (a final one
                    // is not displaced by a later training one), and a final one
                    // cancels an intermediate checkpoint's pass, whatever its mode.
                    s = sub.recv_async(), if !is_final => {
                        let s = s.map_err(|e| anyhow::anyhow!("checkpoint subscriber closed: {e}"))?;
                        let Some((next, digest)) = decode_checkpoint(&s) else { continue };
                        let next_final = next.run == cfg.run && is_final_checkpoint(&next);
                        if next_final && !cancel.load(Ordering::Relaxed) {
                            tracing::info!(
                                version,
                                final_version = next.version,
                                mode = mode.name(),
                                "the run's final checkpoint arrived; this intermediate checkpoint's proof is cancelled"
                            );
                            cancel.store(true, Ordering::Relaxed);
                        }
                        let keep = pending.as_ref().is_some_and(|(p, _)| {
                            p.run == cfg.run && is_final_checkpoint(p) && !next_final
                        });
                        if !keep {
                            pending = Some((next, digest));
                        }
                    }
                }
            };
            if cancel.load(Ordering::Relaxed) {
                break;
            }
            let (mut cert, pictures) = match cert {
                Ok(c) => c,
                Err(e) => {
                    tracing::warn!("could not certify checkpoint {version}: {e:#}");
                    continue;
                }
            };
            // Computed, not yet recorded or published: a kill test's moment.
            proto::failpoint::hit("certify");
            last_certified = Some((version, sha256.clone()));
            cert.checkpoint_sha256 = Some(sha256.clone());
            cert.checkpoint_incarnation = Some(proto::status::incarnation_hex(incarnation));
            let json = serde_json::to_string(&cert)?;
            if let Err(e) = log.append(&json) {
                write_errors += 1;
                tracing::error!(version, write_errors, "{e:#}");
            }
            let key = keys::certificate(&cfg.run, version);
            let rank = (version, cert.mode == cfg.certify.mode.name());
            if latest_rank.is_none_or(|r| rank >= r) {
                latest.set(key.clone(), json.clone().into_bytes());
                latest_rank = Some(rank);
            }
            session
                .put(&key, json)
                .encoding(Encoding::APPLICATION_JSON)
                .await
                .map_err(proto::net::zerr)?;
            tracing::info!(
                version,
                verdict = %cert.verdict,
                soundness = %cert.soundness,
                certified = cert.certified_volume_fraction,
                "certificate published on {key}"
            );
            // States of a sub-system (the car's slices) are not states the learner's
            // environment can step, so only a certificate on the run's own env feeds it.
            let own_env = cert.env == ckpt.env;
            if let Some(set) = counterexample_set(&cert).filter(|_| own_env) {
                let key = keys::counterexamples(&cfg.run, version);
                proto::net::put_json(&session, &key, &set).await?;
                tracing::info!(
                    version,
                    states = set.states.len(),
                    fixed_points = set.fixed_points.len(),
                    "counterexamples published on {key}"
                );
            }
            if let Some((png, svg)) = pictures {
                publish_landscape(&session, &cfg, version, png, svg, &latest_picture).await?;
            }
            certified += 1;
            if let Some(tx) = &live {
                let _ = tx.send(Some(cert));
            }
        }
        if *stop.borrow() {
            break;
        }
    }
    Ok(certified)
}

/// Whether `ckpt` is a run's final checkpoint (its learner is certifying, not training).
fn is_final_checkpoint(ckpt: &Checkpoint) -> bool {
    serde_json::from_str::<CheckpointPhase>(&ckpt.counters_json)
        .is_ok_and(|p| p.phase == RunPhase::Certifying)
}

/// A checkpoint message, decoded, with the SHA-256 of its bytes (what a certificate is
/// of); a malformed one is logged and dropped.
fn decode_checkpoint(s: &zenoh::sample::Sample) -> Option<(Checkpoint, String)> {
    let bytes = s.payload().to_bytes();
    match proto::decode::<Checkpoint>(&bytes) {
        Ok(c) => Some((c, runfiles::sha256_hex(&bytes))),
        Err(e) => {
            tracing::warn!("dropped a checkpoint message: {e}");
            None
        }
    }
}

/// Resolves when `stop` is (or turns) true, or its sender is gone; never otherwise.
async fn stopped(stop: &mut watch::Receiver<bool>) {
    if stop.wait_for(|s| *s).await.is_err() {
        std::future::pending::<()>().await
    }
}

/// Writes `landscape-v<version>.png` and `.svg` into the run directory (temp-then-rename)
/// and publishes the PNG on `pictures/landscape`.
async fn publish_landscape(
    session: &Session,
    cfg: &CertifierConfig,
    version: u64,
    png: Vec<u8>,
    svg: String,
    latest: &LatestValue,
) -> Result<()> {
    for (ext, bytes) in [("png", png.as_slice()), ("svg", svg.as_bytes())] {
        let path = cfg.run_dir.join(format!("landscape-v{version}.{ext}"));
        if let Err(e) = runfiles::write_atomic(&path, bytes) {
            tracing::warn!("{e:#}");
        }
    }
    let bytes = ZBytes::from(png);
    let key = keys::pictures_landscape(&cfg.run);
    latest.set(key.clone(), bytes.clone());
    session
        .put(&key, bytes)
        .encoding(Encoding::IMAGE_PNG)
        .await
        .map_err(proto::net::zerr)?;
    tracing::debug!(version, "landscape picture published on {key}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::{certify, CertifyConfig, CriticCandidate};
    use nn::{Critic, DiagGaussian, Mlp, Policy, RunningNorm};
    use proto::status::{Counterexample, FixedPoint};
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    const METRICS_SCHEMA: &str = include_str!("../../docs/metrics.schema.json");

    /// A real (coarse) certificate of an untrained controller.
    fn certificate() -> Certificate {
        let mut rng = StdRng::seed_from_u64(3);
        let norm = RunningNorm::new(3, 10.0, true);
        let policy = Policy {
            squashed: None,
            version: 7,
            norm: norm.clone(),
            mean: Mlp::new(&[3, 8, 1], 0.01, &mut rng),
            dist: DiagGaussian::new(1, 0.0),
        };
        let critic = CriticCandidate(Critic {
            norm,
            net: Mlp::new(&[3, 8, 1], 1.0, &mut rng),
        });
        let env = envs::make("pendulum").unwrap();
        let cfg = CertifyConfig {
            grid: vec![21, 21],
            mc_trials: 10,
            roa_samples: 10,
            ..Default::default()
        };
        certify(&env, &policy, &critic, &cfg, "cex-test", 7)
            .unwrap()
            .0
    }

    fn fixed_point(kind: &str, theta: f64) -> FixedPoint {
        FixedPoint {
            state: vec![theta, 0.0],
            box_low: vec![theta - 1e-3, -1e-3],
            box_high: vec![theta + 1e-3, 1e-3],
            v_low: 0.0,
            v_high: 0.1,
            kind: kind.into(),
            eigenvalue_moduli: vec![1.2, 0.8],
            proven: true,
            in_certified_set: false,
        }
    }

    #[test]
    fn nothing_to_send_sends_nothing() {
        let mut cert = certificate();
        cert.counterexamples.clear();
        cert.fixed_points = vec![fixed_point("equilibrium", 0.0)];
        assert_eq!(counterexample_set(&cert), None);
    }

    #[test]
    fn the_set_is_capped_worst_first_and_leaves_out_the_equilibrium() {
        let mut cert = certificate();
        let n = MAX_PUBLISHED_COUNTEREXAMPLES + 100;
        cert.counterexamples = (0..n)
            .map(|i| Counterexample {
                state: vec![-3.0 + 6.0 * i as f64 / n as f64, 1.0],
                v: 0.5,
                g: i as f64,
            })
            .collect();
        cert.counterexamples.push(Counterexample {
            state: vec![f64::NAN, 0.0],
            v: 0.0,
            g: 1e9,
        });
        cert.fixed_points = vec![
            fixed_point("equilibrium", 0.0),
            fixed_point("saddle", 0.41),
            fixed_point("unstable", std::f64::consts::PI),
        ];
        let set = counterexample_set(&cert).unwrap();
        assert_eq!(
            (set.run.as_str(), set.env.as_str()),
            ("cex-test", "pendulum")
        );
        assert_eq!(set.checkpoint_version, 7);
        assert_eq!(set.states.len(), MAX_PUBLISHED_COUNTEREXAMPLES);
        // The largest g first; the NaN state is not sent.
        assert_eq!(set.states[0], cert.counterexamples[n - 1].state);
        assert!(set.states.iter().flatten().all(|v| v.is_finite()));
        assert_eq!(
            set.fixed_points,
            vec![vec![0.41, 0.0], vec![std::f64::consts::PI, 0.0]]
        );

        // What goes on the wire is what docs/metrics.schema.json documents.
        let schema: serde_json::Value = serde_json::from_str(METRICS_SCHEMA).unwrap();
        let v = serde_json::to_value(&set).unwrap();
        let def = serde_json::json!({
            "$schema": schema["$schema"],
            "$defs": schema["$defs"],
            "$ref": "#/$defs/counterexamples",
        });
        let validator = jsonschema::validator_for(&def).expect("the schema compiles");
        let errors: Vec<String> = validator.iter_errors(&v).map(|e| e.to_string()).collect();
        assert!(errors.is_empty(), "{errors:#?}");
        assert!(serde_json::to_vec(&set).unwrap().len() < 64 << 10);
    }
}
