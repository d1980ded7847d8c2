//! `polyc up`: the embedded default. The learner, the certifier and N actors in one
//! process on one Zenoh session (no router), listening on a TCP endpoint so outside
//! clients can watch. The roles do everything — the run's lifecycle lives in the learner
//! (`learner::lifecycle`) — and `up` only composes them and draws their progress from
//! the `status`, `metrics` and `certificates` topics, as any dashboard would.

use crate::args::*;
use crate::CertArgs;
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use proto::status::{Certificate, LearnerMetrics, RunPhase, RunStatus, RunSummary};
use std::path::PathBuf;
use std::time::Instant;
use tokio::sync::watch;

#[derive(clap::Args)]
pub struct UpArgs {
    /// Environment id.
    #[arg(long, default_value = "pendulum", value_parser = env_id)]
    env: String,
    /// Run id (default: <env>-s<seed>-<UTC time>).
    #[arg(long, value_parser = run_id)]
    run: Option<String>,
    /// Parent of run directories.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// Rollout workers.
    #[arg(long, default_value_t = 2, value_parser = positive_usize)]
    actors: usize,
    /// Transitions per update, gathered across the actors (default: the environment's,
    /// whatever the number of actors, 1024; the quadrotor's 4096; SAC, LAC: 256).
    #[arg(long, value_parser = positive_usize_or_auto)]
    batch_size: Option<OrAuto<usize>>,
    /// No progress bar (one line per few updates and per phase instead).
    #[arg(long)]
    no_progress: bool,
    #[command(flatten)]
    run_args: RunArgs,
    #[command(flatten)]
    workers: WorkerArgs,
    #[command(flatten)]
    cert: CertArgs,
    #[command(flatten)]
    net: NetArgs,
}

fn default_run_id(env: &str, seed: u64) -> String {
    let ts = proto::status::rfc3339_now().replace(['-', ':'], "");
    format!(
        "{env}-s{seed}-{}",
        ts.trim_end_matches('Z').replace('T', "-")
    )
}

pub async fn run(a: UpArgs) -> Result<()> {
    let seed = a.run_args.seed;
    let run = a
        .run
        .clone()
        .unwrap_or_else(|| default_run_id(&a.env, seed));
    let run_dir = a.runs_dir.join(&run);
    let mut endpoints = a.net.endpoints();
    if endpoints.listen.is_empty() {
        endpoints.listen = vec!["tcp/127.0.0.1:7447".into()];
    }
    endpoints.resolve_listen_ports()?;
    let certify = a.cert.config_for(&a.env)?;
    certify.check_for(&a.env).context("certifier settings")?;
    let lcfg = a.run_args.learner_config(
        run.clone(),
        a.env.clone(),
        "learner-0".into(),
        a.batch_size,
        run_dir.clone(),
        false,
        certify.mode.name(),
    )?;
    let session = endpoints.open().await?;
    eprintln!(
        "polyc up: run {run} ({}, env {}, seed {seed}), {} actors × {} envs, listening on {}",
        lcfg.algo_name(),
        a.env,
        a.actors,
        a.workers.n_envs,
        endpoints.listen.join(", ")
    );

    let (stop_tx, stop_rx) = watch::channel(false);
    let mut learner_task = tokio::spawn(learner::run(
        lcfg,
        session.clone(),
        endpoints.listen.clone(),
        stop_rx,
    ));
    // Actors and the certifier stop on their own signal, after the learner is done.
    let (astop_tx, astop_rx) = watch::channel(false);
    let (cert_tx, cert_rx) = watch::channel::<Option<Certificate>>(None);
    let certifier_task = tokio::spawn(certifier::run(
        certifier::CertifierConfig {
            run: run.clone(),
            id: "certifier-0".into(),
            run_dir: run_dir.clone(),
            certify: certify.clone(),
        },
        session.clone(),
        astop_rx.clone(),
        Some(cert_tx),
    ));
    let mut actor_tasks = Vec::new();
    for i in 0..a.actors {
        let acfg = a.workers.actor_config(
            run.clone(),
            format!("actor-{i}"),
            a.env.clone(),
            seed.wrapping_mul(1000).wrapping_add(i as u64 + 1),
        );
        actor_tasks.push(tokio::spawn(actor::run(
            acfg,
            session.clone(),
            astop_rx.clone(),
        )));
    }
    let progress = tokio::spawn(draw_progress(
        session.clone(),
        run.clone(),
        a.run_args.max_env_steps(&a.env),
        a.no_progress,
        cert_rx.clone(),
    ));

    let mut interrupted = crate::stop_on_signal();
    let started = Instant::now();
    let learner_summary = loop {
        tokio::select! {
            _ = interrupted.changed() => {
                eprintln!("stopping: the learner writes a checkpoint of where it is");
                let _ = stop_tx.send(true);
            }
            res = &mut learner_task => {
                break res.context("learner task panicked")??;
            }
        }
    };
    progress.abort();
    let _ = astop_tx.send(true);
    for t in actor_tasks {
        match t.await {
            Ok(Err(e)) => eprintln!("actor stopped with an error: {e:#}"),
            Err(e) => eprintln!("actor task panicked: {e}"),
            _ => {}
        }
    }
    certifier_task.abort();

    match &learner_summary.summary {
        Some(s) => {
            let final_cert = cert_rx
                .borrow()
                .clone()
                .filter(|c| c.checkpoint_version == s.policy_version);
            print_summary(s, final_cert.as_ref());
            println!("summary: {}", run_dir.join("summary.json").display());
        }
        None => println!(
            "stopped in phase {} at version {} after {:.1} s; no summary",
            learner_summary.phase.name(),
            learner_summary.version,
            started.elapsed().as_secs_f64()
        ),
    }
    session.close().await.map_err(proto::net::zerr)?;
    Ok(())
}

/// Follows the run's `status` and the learner's metrics, as a dashboard does: a progress
/// bar through training, one line per phase after it (or plain lines with
/// `--no-progress`).
async fn draw_progress(
    session: zenoh::Session,
    run: String,
    max_steps: u64,
    no_progress: bool,
    certs: watch::Receiver<Option<Certificate>>,
) -> Result<()> {
    let bar = if no_progress {
        ProgressBar::hidden()
    } else if max_steps > 0 {
        ProgressBar::new(max_steps)
    } else {
        ProgressBar::new_spinner()
    };
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps | {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let status = session
        .declare_subscriber(proto::keys::status(&run))
        .await
        .map_err(proto::net::zerr)?;
    let metrics = session
        .declare_subscriber(proto::keys::metrics(&run, "learner", "*"))
        .await
        .map_err(proto::net::zerr)?;
    let started = Instant::now();
    let mut last: Option<LearnerMetrics> = None;
    let mut phase = RunPhase::Training;
    loop {
        tokio::select! {
            s = metrics.recv_async() => {
                let Ok(s) = s else { break };
                if let Ok(m) = serde_json::from_slice::<LearnerMetrics>(&s.payload().to_bytes()) {
                    last = Some(m);
                }
            }
            s = status.recv_async() => {
                let Ok(s) = s else { break };
                let Ok(st) = serde_json::from_slice::<RunStatus>(&s.payload().to_bytes()) else { continue };
                let cert = certs.borrow().as_ref().map(|c| {
                    format!("cert v{} {} [{}] {:.1}%", c.checkpoint_version, c.verdict, c.soundness, 100.0 * c.certified_volume_fraction)
                }).unwrap_or_else(|| "cert -".into());
                let ret = last.as_ref().and_then(|m| m.mean_return).map_or("-".into(), |r| format!("{r:.0}"));
                let eval = st.eval_mean_return.map_or("-".into(), |r| format!("{r:.0}"));
                let what = match st.phase {
                    RunPhase::Training => format!("training: ret {ret} eval {eval}"),
                    RunPhase::Polishing => format!("polishing the critic: {} updates left (eval {eval})", st.polish_updates_left.unwrap_or(0)),
                    RunPhase::Certifying => format!("certifying version {}", st.final_version.unwrap_or(st.policy_version)),
                    RunPhase::Done => "done".into(),
                };
                let msg = format!(
                    "{:.0} steps/s | v{} {what} | {cert}",
                    last.as_ref().map_or(0.0, |m| m.steps_per_s),
                    st.policy_version,
                );
                bar.set_position(if max_steps > 0 { st.env_steps.min(max_steps) } else { st.env_steps });
                let changed = st.phase != phase;
                phase = st.phase;
                if bar.is_hidden() {
                    if st.policy_version.is_multiple_of(5) || changed {
                        eprintln!("[{:6.1}s] {:>7} steps {msg}", started.elapsed().as_secs_f64(), st.env_steps);
                    }
                } else {
                    if changed {
                        bar.println(format!("[{:6.1}s] {}", started.elapsed().as_secs_f64(), what));
                    }
                    bar.set_message(msg);
                }
                if st.phase == RunPhase::Done {
                    bar.finish_and_clear();
                    break;
                }
            }
        }
    }
    Ok(())
}

/// The run's result for people: the solve, the proof and the heuristic checks beside it.
fn print_summary(s: &RunSummary, cert: Option<&Certificate>) {
    println!(
        "{} {}: eval mean return {:.1} ± {:.1} over {} episodes (the stop set) after {} env steps in {:.1} s",
        if s.solved { "SOLVED" } else { "NOT SOLVED" },
        s.run,
        s.eval_mean_return,
        s.eval_std_return,
        s.eval_episodes,
        s.env_steps,
        s.wall_s
    );
    println!(
        "held-out eval (episodes the stop decision never saw): mean return {:.1} ± {:.1} over {} episodes{}",
        s.heldout_mean_return,
        s.heldout_std_return,
        s.heldout_episodes,
        if s.solved && !s.heldout_solved {
            " — below the solved return: the stop set favours the update that happened to pass"
        } else {
            ""
        }
    );
    if let Some(t) = &s.heldout_tracking {
        let rms: Vec<String> = t
            .names
            .iter()
            .zip(&t.rms)
            .map(|(n, r)| format!("{n} {r:.3}"))
            .collect();
        println!(
            "held-out tracking: {:.1} % of episodes passed ({}); RMS {}",
            100.0 * t.pass_fraction,
            t.test,
            rms.join(", ")
        );
    }
    let Some(c) = cert else {
        println!("no certificate for the final checkpoint");
        return;
    };
    println!(
        "certificate (version {}): {} [{}] — c1 {}, c2 {}, certified {:.2}% of the domain ({:.1}% of the empirical ROA {:.1}%), Monte-Carlo inside the certified set {:.1}% of {}{} ({:.1} s){}",
        c.checkpoint_version,
        c.verdict,
        c.soundness,
        level(c.c1),
        level(c.c2),
        100.0 * c.certified_volume_fraction,
        100.0 * s.certified_over_empirical.unwrap_or(0.0),
        100.0 * c.empirical_roa_fraction,
        100.0 * c.mc_success_fraction,
        c.mc_trials,
        c.mc_success_lower_bound
            .map(|b| format!(", ≥ {:.1}% at {:.0}% confidence", 100.0 * b, 100.0 * c.mc_confidence.unwrap_or(0.0)))
            .unwrap_or_default(),
        c.elapsed_s,
        if c.reasons.is_empty() { String::new() } else { format!("; {}", c.reasons.join("; ")) }
    );
    if let Some(sr) = &c.sound {
        let fps: Vec<String> = c
            .fixed_points
            .iter()
            .map(|f| {
                format!(
                    "{} at {:?} (V {:.3})",
                    f.kind,
                    f.state
                        .iter()
                        .map(|x| (x * 1e4).round() / 1e4)
                        .collect::<Vec<_>>(),
                    f.v_low
                )
            })
            .collect();
        let set = if sr.extension_per_axis > 0 {
            format!(
                "S = {{V ≤ c2}} {:.2}% of the domain ({} component(s), {} hole(s)), R (cells of a {}-per-axis grid, proven to enter S within {} steps) the rest; S ∪ R",
                100.0 * sr.sublevel_volume_fraction,
                sr.sublevel_components.map_or("?".into(), |v| v.to_string()),
                sr.sublevel_holes.map_or("?".into(), |v| v.to_string()),
                sr.extension_per_axis,
                sr.extension_max_steps
            )
        } else {
            "S".into()
        };
        println!(
            "  proof: {} boxes, {} splits; fixed points: {}; {set} has {} component(s), {} hole(s)",
            sr.boxes_evaluated,
            sr.splits,
            fps.join(", "),
            sr.components.map_or("?".into(), |v| v.to_string()),
            sr.holes.map_or("?".into(), |v| v.to_string()),
        );
    }
    let h = |v: &Option<String>, f: Option<f64>| match (v, f) {
        (Some(v), Some(f)) => format!("{v} {:.2}%", 100.0 * f),
        _ => "none".into(),
    };
    println!(
        "  heuristic (not proofs): almost {}, strict {}",
        h(
            &s.heuristic_almost_verdict,
            s.heuristic_almost_certified_volume_fraction
        ),
        h(
            &s.heuristic_strict_verdict,
            s.heuristic_strict_certified_volume_fraction
        )
    );
}

/// A sublevel-set level for people: four decimals, or "none".
fn level(c: Option<f64>) -> String {
    c.map_or_else(|| "none".into(), |c| format!("{c:.4}"))
}
