//! `polyc bench transport`: transitions per second between two OS processes over
//! loopback Zenoh, with the real message type, codec and validation on both ends.
//! `polyc bench flood`: a stranger publishing garbage on a run's transitions key as fast
//! as the link takes it (bench/flood.sh measures the learner's throughput beside it).

use anyhow::{bail, Context, Result};
use proto::{keys, TransitionBatch};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;

#[derive(clap::Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: BenchWhat,
}

#[derive(clap::Subcommand)]
enum BenchWhat {
    /// Publisher here, subscriber in a child process; prints transitions/s.
    Transport {
        /// Transitions per batch (pendulum: obs 3, act 1, with mean-action successors).
        #[arg(long, default_value_t = 4096, value_parser = crate::args::positive_usize)]
        batch: usize,
        /// Seconds to measure, from the first batch the subscriber receives.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    /// Publish garbage on `polyc/<run>/transitions/<worker>` as fast as the link takes
    /// it, for `--seconds`: in turn random bytes, a valid header and checksum over a
    /// random body (the body decoder runs), and a well-formed batch with a NaN (the
    /// whole decode and validation run). Prints messages/s sent.
    Flood {
        #[arg(long, value_parser = crate::args::run_id)]
        run: String,
        #[arg(long, default_value = "flood", value_parser = crate::args::run_id)]
        worker: String,
        /// The endpoint to connect to (the learner's or a router's).
        #[arg(long)]
        connect: String,
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Bytes of each random message, and transitions of each NaN batch / 4.
        #[arg(long, default_value_t = 16384, value_parser = crate::args::positive_usize)]
        bytes: usize,
    },
    /// The subscriber side (started by `transport`).
    #[command(hide = true)]
    TransportSink {
        #[arg(long)]
        listen: String,
        #[arg(long)]
        seconds: f64,
    },
}

fn batch(n: usize) -> TransitionBatch {
    let (od, ad) = (3, 1);
    let f = |k: usize, s: f32| {
        (0..k)
            .map(|i| ((i % 97) as f32 * s).sin())
            .collect::<Vec<f32>>()
    };
    TransitionBatch {
        worker: "bench".into(),
        seq: 0,
        incarnation: 1,
        policy_version: 0,
        env: "pendulum".into(),
        n_envs: 1,
        n_steps: n as u32,
        obs_dim: od,
        act_dim: ad,
        obs: f(n * od as usize, 0.1),
        actions: f(n * ad as usize, 0.2),
        log_probs: f(n, 0.3),
        rewards: f(n, 0.4),
        next_obs: f(n * od as usize, 0.5),
        terminated: vec![false; n],
        truncated: vec![false; n],
        episode_returns: vec![],
        next_obs_mean: f(n * od as usize, 0.6),
    }
}

pub async fn run(a: BenchArgs) -> Result<()> {
    match a.what {
        BenchWhat::TransportSink { listen, seconds } => sink(listen, seconds).await,
        BenchWhat::Flood {
            run,
            worker,
            connect,
            seconds,
            bytes,
        } => flood(run, worker, connect, seconds, bytes).await,
        BenchWhat::Transport { batch: n, seconds } => {
            let port = std::net::TcpListener::bind("127.0.0.1:0")?
                .local_addr()?
                .port();
            let endpoint = format!("tcp/127.0.0.1:{port}");
            let exe = std::env::current_exe().context("locating the polyc binary")?;
            let mut child = tokio::process::Command::new(exe)
                .args([
                    "bench",
                    "transport-sink",
                    "--listen",
                    &endpoint,
                    "--seconds",
                    &seconds.to_string(),
                ])
                .stdout(std::process::Stdio::piped())
                .kill_on_drop(true)
                .spawn()
                .context("starting the subscriber process")?;
            tokio::time::sleep(Duration::from_millis(300)).await;
            let session = proto::net::Endpoints {
                connect: vec![endpoint.clone()],
                ..Default::default()
            }
            .open()
            .await?;
            let publisher = session
                .declare_publisher(keys::transitions("bench", "w0"))
                .congestion_control(CongestionControl::Block)
                .await
                .map_err(proto::net::zerr)?;
            let mut b = batch(n);
            let bytes_per_batch = proto::encode(&b).len();
            let started = Instant::now();
            let mut sent = 0u64;
            loop {
                if let Some(status) = child.try_wait()? {
                    if !status.success() {
                        bail!("subscriber process failed: {status}");
                    }
                    break;
                }
                if started.elapsed() > Duration::from_secs_f64(seconds * 3.0 + 30.0) {
                    bail!("subscriber did not finish");
                }
                b.seq = sent;
                publisher
                    .put(proto::encode(&b))
                    .await
                    .map_err(proto::net::zerr)?;
                sent += 1;
            }
            let out = child.wait_with_output().await?;
            let report: serde_json::Value =
                serde_json::from_slice(&out.stdout).context("reading the subscriber's report")?;
            println!(
                "transport: {:.0} transitions/s ({:.0} batches/s of {n}, {:.1} MB/s, {bytes_per_batch} bytes per batch) over {endpoint}, two processes",
                report["transitions_per_s"].as_f64().unwrap_or(0.0),
                report["batches_per_s"].as_f64().unwrap_or(0.0),
                report["bytes_per_s"].as_f64().unwrap_or(0.0) / 1e6,
            );
            println!("{report}");
            Ok(())
        }
    }
}

async fn sink(listen: String, seconds: f64) -> Result<()> {
    let session = proto::net::Endpoints {
        listen: vec![listen],
        ..Default::default()
    }
    .open()
    .await?;
    let sub = session
        .declare_subscriber(keys::transitions_all("bench"))
        .await
        .map_err(proto::net::zerr)?;
    let (mut transitions, mut batches, mut bytes, mut bad) = (0u64, 0u64, 0u64, 0u64);
    let mut start: Option<Instant> = None;
    loop {
        let s = sub.recv_async().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        let payload = s.payload().to_bytes();
        let t0 = *start.get_or_insert_with(Instant::now);
        match proto::decode::<TransitionBatch>(&payload) {
            Ok(b) => {
                transitions += b.len() as u64;
                batches += 1;
                bytes += payload.len() as u64;
            }
            Err(_) => bad += 1,
        }
        let el = t0.elapsed().as_secs_f64();
        if el >= seconds {
            println!(
                "{}",
                serde_json::json!({
                    "transitions": transitions, "batches": batches, "bad": bad, "seconds": el,
                    "transitions_per_s": transitions as f64 / el, "batches_per_s": batches as f64 / el,
                    "bytes_per_s": bytes as f64 / el,
                })
            );
            // Undeclare before closing so in-flight samples do not hit a dropped channel.
            sub.undeclare().await.map_err(proto::net::zerr)?;
            session.close().await.map_err(proto::net::zerr)?;
            return Ok(());
        }
    }
}

async fn flood(
    run: String,
    worker: String,
    connect: String,
    seconds: f64,
    bytes: usize,
) -> Result<()> {
    let session = proto::net::Endpoints {
        connect: vec![connect.clone()],
        ..Default::default()
    }
    .open()
    .await?;
    let publisher = session
        .declare_publisher(keys::transitions(&run, &worker))
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(proto::net::zerr)?;
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut random = |n: usize| -> Vec<u8> {
        (0..n)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                x as u8
            })
            .collect()
    };
    let mut nan = batch((bytes / 4).max(1));
    nan.rewards[0] = f32::NAN;
    let nan = proto::encode(&nan);
    let header = &nan[..proto::codec::HEADER_LEN];
    let started = Instant::now();
    let (mut sent, mut sent_bytes) = (0u64, 0u64);
    while started.elapsed().as_secs_f64() < seconds {
        let msg = match sent % 3 {
            0 => random(bytes),
            1 => {
                let mut m = header.to_vec();
                let body = random(bytes);
                m[8..12].copy_from_slice(&crc32fast::hash(&body).to_le_bytes());
                m.extend_from_slice(&body);
                m
            }
            _ => nan.clone(),
        };
        sent_bytes += msg.len() as u64;
        publisher.put(msg).await.map_err(proto::net::zerr)?;
        sent += 1;
    }
    let s = started.elapsed().as_secs_f64();
    println!(
        "{{\"messages\": {sent}, \"messages_per_s\": {:.0}, \"mb_per_s\": {:.1}, \"seconds\": {s:.1}}}",
        sent as f64 / s,
        sent_bytes as f64 / s / 1e6
    );
    session.close().await.map_err(proto::net::zerr)?;
    Ok(())
}
