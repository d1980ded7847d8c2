//! Subscribe to a run's learner metrics and print policy version, steps and return.
//!
//!     cargo run --release --example watch_learner -- tcp/127.0.0.1:7447
//!
//! Metrics are JSON (`application/json`) on `polyc/<run>/metrics/<role>/<id>`.

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let endpoint = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "tcp/127.0.0.1:7447".into());
    let mut config = zenoh::Config::default();
    config
        .insert_json5("mode", r#""client""#)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    config
        .insert_json5("connect/endpoints", &format!(r#"["{endpoint}"]"#))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let subscriber = session
        .declare_subscriber("polyc/*/metrics/learner/*")
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    while let Ok(sample) = subscriber.recv_async().await {
        let m: serde_json::Value = serde_json::from_slice(&sample.payload().to_bytes())?;
        println!(
            "{} v{} steps {} mean return {} lyapunov risk {:.4}",
            sample.key_expr(),
            m["policy_version"],
            m["env_steps"],
            m["mean_return"],
            m["lyapunov_risk"].as_f64().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}
