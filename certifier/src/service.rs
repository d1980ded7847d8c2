//! The certifier process: follows checkpoints, certifies the newest, publishes
//! certificates.

pub use crate::checkpoint::{
    certify_checkpoint, certify_checkpoint_landscape, certify_checkpoint_with,
};
use crate::config::CertifyConfig;
use anyhow::{Context, Result};
use proto::status::Certificate;
use proto::{keys, Checkpoint};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::watch;
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::handlers::RingChannel;
use zenoh::Session;

/// What the certifier process is told.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CertifierConfig {
    pub run: String,
    pub id: String,
    /// Where `certificates.jsonl` is appended.
    pub run_dir: PathBuf,
    pub certify: CertifyConfig,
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
    let latest: Arc<Mutex<Option<(String, ZBytes)>>> = Arc::new(Mutex::new(None));
    {
        let q = session
            .declare_queryable(keys::certificates_all(&cfg.run))
            .await
            .map_err(proto::net::zerr)?;
        let latest = latest.clone();
        tokio::spawn(async move {
            while let Ok(query) = q.recv_async().await {
                let l = latest.lock().unwrap().clone();
                if let Some((key, bytes)) = l {
                    if query
                        .key_expr()
                        .intersects(&zenoh::key_expr::KeyExpr::new(key.clone()).expect("valid key"))
                    {
                        let _ = query
                            .reply(key, bytes)
                            .encoding(Encoding::APPLICATION_JSON)
                            .await;
                    }
                }
            }
        });
    }

    // The latest landscape picture, answered on `get` so a dashboard has one at once.
    let latest_picture: Arc<Mutex<Option<ZBytes>>> = Arc::new(Mutex::new(None));
    {
        let q = session
            .declare_queryable(keys::pictures_landscape(&cfg.run))
            .await
            .map_err(proto::net::zerr)?;
        let latest = latest_picture.clone();
        let key = keys::pictures_landscape(&cfg.run);
        tokio::spawn(async move {
            while let Ok(query) = q.recv_async().await {
                let png = latest.lock().unwrap().clone();
                if let Some(png) = png {
                    let _ = query
                        .reply(key.clone(), png)
                        .encoding(Encoding::IMAGE_PNG)
                        .await;
                }
            }
        });
    }

    // Start from the learner's latest checkpoint if one exists.
    let mut pending: Option<Checkpoint> = None;
    if let Ok(replies) = session.get(&ckey).timeout(Duration::from_secs(3)).await {
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.result() {
                match proto::decode::<Checkpoint>(&s.payload().to_bytes()) {
                    Ok(c) if pending.as_ref().is_none_or(|p| c.version > p.version) => {
                        pending = Some(c)
                    }
                    Ok(_) => {}
                    Err(e) => tracing::warn!("ignoring checkpoint reply: {e}"),
                }
            }
        }
    }
    tracing::info!(
        have_checkpoint = pending.is_some(),
        "certifier following {ckey}"
    );
    let mut certified = 0u64;
    let mut last_version: Option<u64> = None;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(cfg.run_dir.join("certificates.jsonl"))
        .context("opening certificates.jsonl")?;
    loop {
        let ckpt = match pending.take() {
            Some(c) => c,
            None => tokio::select! {
                s = sub.recv_async() => {
                    let s = s.map_err(|e| anyhow::anyhow!("checkpoint subscriber closed: {e}"))?;
                    match proto::decode::<Checkpoint>(&s.payload().to_bytes()) {
                        Ok(c) => c,
                        Err(e) => { tracing::warn!("dropped a checkpoint message: {e}"); continue; }
                    }
                }
                _ = stop.changed() => { if *stop.borrow() { break; } continue; }
            },
        };
        if ckpt.run != cfg.run || last_version == Some(ckpt.version) {
            continue;
        }
        let version = ckpt.version;
        // Sound certificates take seconds: publish the quick heuristic one first
        // (labelled so), then the proof unless a newer checkpoint has arrived meanwhile.
        let mut passes = vec![cfg.certify.clone()];
        if cfg.certify.mode == crate::Mode::Sound {
            let mut quick = cfg.certify.clone();
            quick.mode = crate::Mode::Almost;
            passes.insert(0, quick);
        }
        let ckpt = Arc::new(ckpt);
        for (pass, c) in passes.into_iter().enumerate() {
            if pass > 0 {
                if let Ok(Some(s)) = sub.try_recv() {
                    match proto::decode::<Checkpoint>(&s.payload().to_bytes()) {
                        Ok(newer) if newer.run == cfg.run && newer.version != version => {
                            pending = Some(newer);
                            break;
                        }
                        Ok(_) => {}
                        Err(e) => tracing::warn!("dropped a checkpoint message: {e}"),
                    }
                }
            }
            let ck = ckpt.clone();
            let cert = tokio::task::spawn_blocking(move || {
                let (cert, land) = certify_checkpoint_landscape(&ck, &c)?;
                // A picture that fails to render must not cost the certificate.
                let pictures = crate::plot::landscape_pictures(&land, &cert)
                    .map_err(|e| {
                        tracing::warn!("no landscape picture for version {}: {e:#}", ck.version)
                    })
                    .ok();
                anyhow::Ok((cert, pictures))
            })
            .await
            .context("certification task panicked")?;
            let (cert, pictures) = match cert {
                Ok(c) => c,
                Err(e) => {
                    tracing::warn!("could not certify checkpoint {version}: {e:#}");
                    continue;
                }
            };
            last_version = Some(version);
            let json = serde_json::to_string(&cert)?;
            writeln!(log, "{json}").context("appending certificates.jsonl")?;
            let key = keys::certificate(&cfg.run, version);
            *latest.lock().unwrap() = Some((key.clone(), ZBytes::from(json.clone().into_bytes())));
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

/// Writes `landscape-v<version>.png` and `.svg` into the run directory (temp-then-rename)
/// and publishes the PNG on `pictures/landscape`.
async fn publish_landscape(
    session: &Session,
    cfg: &CertifierConfig,
    version: u64,
    png: Vec<u8>,
    svg: String,
    latest: &Mutex<Option<ZBytes>>,
) -> Result<()> {
    for (ext, bytes) in [("png", png.as_slice()), ("svg", svg.as_bytes())] {
        let path = cfg.run_dir.join(format!("landscape-v{version}.{ext}"));
        if let Err(e) = crate::plot::write_atomic(&path, bytes) {
            tracing::warn!("{e:#}");
        }
    }
    let bytes = ZBytes::from(png);
    *latest.lock().unwrap() = Some(bytes.clone());
    let key = keys::pictures_landscape(&cfg.run);
    session
        .put(&key, bytes)
        .encoding(Encoding::IMAGE_PNG)
        .await
        .map_err(proto::net::zerr)?;
    tracing::debug!(version, "landscape picture published on {key}");
    Ok(())
}
