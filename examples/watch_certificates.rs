//! Subscribe to every polyc certificate on a Zenoh network and print one line each.
//!
//!     cargo run --release --example watch_certificates -- tcp/127.0.0.1:7447
//!
//! Certificates are JSON (`application/json`) on `polyc/<run>/certificates/<version>`;
//! each line shows the verdict with its soundness (`sound` or `heuristic`).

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
        .declare_subscriber("polyc/*/certificates/**")
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    println!("waiting for certificates via {endpoint} …");
    while let Ok(sample) = subscriber.recv_async().await {
        let c: serde_json::Value = serde_json::from_slice(&sample.payload().to_bytes())?;
        println!(
            "{} v{}: {} ({}) — certified {:.2}% of the domain, empirical ROA {:.1}%, Monte-Carlo {:.1}%",
            c["run"].as_str().unwrap_or("?"),
            c["checkpoint_version"],
            c["verdict"].as_str().unwrap_or("?"),
            // What the verdict is worth: a proof, or checks at cell centres (schema 2
            // certificates have no soundness; they were all heuristic).
            c["soundness"].as_str().unwrap_or("heuristic"),
            100.0 * c["certified_volume_fraction"].as_f64().unwrap_or(0.0),
            100.0 * c["empirical_roa_fraction"].as_f64().unwrap_or(0.0),
            100.0 * c["mc_success_fraction"].as_f64().unwrap_or(0.0),
        );
    }
    Ok(())
}
