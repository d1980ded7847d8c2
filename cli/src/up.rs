//! `polyc up`: the embedded default. Learner, certifier and N actors in one process on
//! one Zenoh session (no router), listening on a TCP endpoint so outside clients can
//! watch; trains until "solved" (deterministic evaluation) or the step budget, then
//! waits for the certificate of the final checkpoint and writes `summary.json`.

use crate::args::*;
use crate::CertArgs;
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use proto::status::{Certificate, EvalMetrics, LearnerMetrics};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::watch;

#[derive(clap::Args)]
pub struct UpArgs {
    /// Environment id.
    #[arg(long, default_value = "pendulum", value_parser = env_id)]
    env: String,
    /// Random seed (runs are reproducible per seed).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run id (default: <env>-s<seed>-<UTC time>).
    #[arg(long, value_parser = run_id)]
    run: Option<String>,
    /// Parent of run directories.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// Rollout workers.
    #[arg(long, default_value_t = 2, value_parser = positive_usize)]
    actors: usize,
    /// Environments per worker.
    #[arg(long, default_value_t = 2, value_parser = positive_usize)]
    envs_per_actor: usize,
    /// Steps per environment per segment.
    #[arg(long, default_value_t = 1024, value_parser = positive_usize)]
    n_steps: usize,
    /// Transitions per update (default: actors × envs-per-actor × n-steps).
    #[arg(long, value_parser = positive_usize)]
    batch_size: Option<usize>,
    /// Stop after this many env steps even if not solved.
    #[arg(long, default_value_t = 300_000, value_parser = positive_u64)]
    max_env_steps: u64,
    /// Deterministic evaluation episodes that decide "solved".
    #[arg(long, default_value_t = 100, value_parser = positive_usize)]
    eval_episodes: usize,
    /// Checkpoint (and so certify) every this many updates.
    #[arg(long, default_value_t = 5, value_parser = positive_u64)]
    checkpoint_every: u64,
    /// Seconds to wait for the final certificate.
    #[arg(long, default_value_t = 600)]
    certify_timeout_s: u64,
    /// Fraction of actor episodes started uniformly over the certification domain.
    #[arg(long, default_value_t = 1.0, value_parser = fraction)]
    uniform_starts: f64,
    /// Truncate uniform-start episodes after this many steps (0 = the env's limit).
    #[arg(long, default_value_t = 50)]
    uniform_start_steps: u32,
    /// Once solved, train only the Lyapunov critic for this many more
    /// updates on the frozen final policy before the final certificate.
    #[arg(long, default_value_t = 80)]
    critic_polish_updates: u64,
    /// Anneal the critic's learning rate linearly to 0 over the polish updates.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    critic_polish_anneal: bool,
    /// Keep training to the step budget even once solved.
    #[arg(long)]
    no_early_stop: bool,
    /// No progress bar (one line per few updates instead).
    #[arg(long)]
    no_progress: bool,
    #[command(flatten)]
    algo: AlgoArgs,
    #[command(flatten)]
    cert: CertArgs,
    #[command(flatten)]
    net: NetArgs,
}

/// `runs/<run>/summary.json`.
#[derive(Serialize)]
struct Summary {
    run: String,
    env: String,
    algo: String,
    seed: u64,
    solved: bool,
    eval_mean_return: f64,
    eval_std_return: f64,
    eval_episodes: usize,
    env_steps: u64,
    /// Env steps at the first update whose evaluation was solved.
    solved_at_env_steps: Option<u64>,
    wall_s: f64,
    solved_at_wall_s: Option<f64>,
    policy_version: u64,
    updates: u64,
    dropped_stale: u64,
    dropped_malformed: u64,
    checkpoint: Option<PathBuf>,
    /// The final certificate (`--cert-mode`, sound by default): its verdict, whether it
    /// is a proof (`sound`) or `heuristic`, its levels and the proven volume.
    verdict: Option<String>,
    soundness: Option<String>,
    c1: Option<f64>,
    c2: Option<f64>,
    certified_volume_fraction: Option<f64>,
    empirical_roa_fraction: Option<f64>,
    /// certified_volume_fraction / empirical_roa_fraction.
    certified_over_empirical: Option<f64>,
    mc_success_fraction: Option<f64>,
    mc_success_lower_bound: Option<f64>,
    certificate_elapsed_s: Option<f64>,
    /// Sound mode: boxes evaluated and the closed loop's fixed points (kind and V).
    boxes_evaluated: Option<u64>,
    fixed_points: Vec<SummaryFixedPoint>,
    /// The paper's heuristic validation of the same checkpoint, labelled: almost mode
    /// (cell centres, violation components ≤ ε tolerated) and strict mode (cell
    /// centres with an assumed local-slope margin). Neither is a proof.
    heuristic_almost_verdict: Option<String>,
    heuristic_almost_certified_volume_fraction: Option<f64>,
    heuristic_strict_verdict: Option<String>,
    heuristic_strict_certified_volume_fraction: Option<f64>,
}

/// A fixed point of the final closed loop, as the summary lists it.
#[derive(Serialize)]
struct SummaryFixedPoint {
    kind: String,
    state: Vec<f64>,
    v_low: f64,
    v_high: f64,
    in_certified_set: bool,
}

/// What the after-update hook has seen.
#[derive(Default)]
struct Progress {
    last_eval: Option<(f64, f64)>,
    /// (env steps, wall seconds) at the first solved evaluation.
    solved_at: Option<(u64, f64)>,
}

fn default_run_id(env: &str, seed: u64) -> String {
    let ts = certifier::rfc3339_now().replace(['-', ':'], "");
    format!(
        "{env}-s{seed}-{}",
        ts.trim_end_matches('Z').replace('T', "-")
    )
}

pub async fn run(a: UpArgs) -> Result<()> {
    let algo = a.algo.config()?;
    let algo_name = if algo.beta == 0.0 { "ppo" } else { "polyc" };
    let run = a
        .run
        .clone()
        .unwrap_or_else(|| default_run_id(&a.env, a.seed));
    let run_dir = a.runs_dir.join(&run);
    let mut endpoints = a.net.endpoints();
    if endpoints.listen.is_empty() {
        endpoints.listen = vec!["tcp/127.0.0.1:7447".into()];
    }
    let env = envs::make(&a.env)?;
    let solved_return = env.spec().solved_return;
    a.cert
        .config()
        .validate(env.spec())
        .context("certifier settings")?;
    let session = endpoints.open().await?;
    let batch_size = a
        .batch_size
        .unwrap_or(a.actors * a.envs_per_actor * a.n_steps);
    eprintln!(
        "polyc up: run {run} ({algo_name}, env {}, seed {}), {} actors × {} envs, listening on {}",
        a.env,
        a.seed,
        a.actors,
        a.envs_per_actor,
        endpoints.listen.join(", ")
    );

    let (stop_tx, stop_rx) = watch::channel(false);
    let (ctx, mut crx) = watch::channel::<Option<Certificate>>(None);

    let bar = if a.no_progress {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(a.max_env_steps)
    };
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps | {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let started = Instant::now();
    let eval_seed = 1_000_000 + a.seed;
    let progress = Arc::new(Mutex::new(Progress::default()));

    // After every update, before the next: evaluate the new policy deterministically and
    // stop at exactly these weights once solved (SB3's EvalCallback does the same).
    // Evaluations go out on `metrics/eval/up` from a task of their own: the hook runs
    // inside the learner's loop and must not wait on the network.
    let (eval_tx, mut eval_rx) = tokio::sync::mpsc::unbounded_channel::<EvalMetrics>();
    let eval_publisher = {
        let (session, key) = (session.clone(), proto::keys::metrics(&run, "eval", "up"));
        tokio::spawn(async move {
            while let Some(m) = eval_rx.recv().await {
                if let Err(e) = proto::net::put_json(&session, &key, &m).await {
                    tracing::warn!("{e:#}");
                }
            }
        })
    };
    let hook: learner::AfterUpdate = {
        let (env, bar, progress, crx) = (env.clone(), bar.clone(), progress.clone(), crx.clone());
        let run = run.clone();
        let (episodes, no_early_stop, no_progress, max_steps) = (
            a.eval_episodes,
            a.no_early_stop,
            a.no_progress,
            a.max_env_steps,
        );
        Box::new(move |m: &LearnerMetrics, w: &proto::PolicyWeights| {
            let eval = nn::Policy::from_weights(w)
                .and_then(|p| actor::evaluate(&env, &p, episodes, eval_seed, None));
            let mut pr = progress.lock().unwrap();
            let mut stop = false;
            let eval_msg = match eval {
                Ok(r) => {
                    pr.last_eval = Some((r.mean_return, r.std_return));
                    let _ = eval_tx.send(EvalMetrics {
                        run: run.clone(),
                        policy_version: m.policy_version,
                        env_steps: m.env_steps,
                        mean_return: r.mean_return,
                        std_return: r.std_return,
                        episodes: r.episodes as u64,
                    });
                    if r.mean_return >= solved_return && pr.solved_at.is_none() {
                        pr.solved_at = Some((m.env_steps, started.elapsed().as_secs_f64()));
                        stop = !no_early_stop;
                    }
                    format!("eval {:.0}", r.mean_return)
                }
                Err(e) => format!("eval failed: {e:#}"),
            };
            let cert = crx
                .borrow()
                .as_ref()
                .map(|c| {
                    format!(
                        "cert v{} {} {:.1}%",
                        c.checkpoint_version,
                        c.verdict,
                        100.0 * c.certified_volume_fraction
                    )
                })
                .unwrap_or_else(|| "cert -".into());
            let msg = format!(
                "{:.0} steps/s | v{} ret {} {eval_msg} | {cert}",
                m.env_steps as f64 / started.elapsed().as_secs_f64().max(1e-9),
                m.policy_version,
                m.mean_return
                    .map(|r| format!("{r:.0}"))
                    .unwrap_or_else(|| "-".into()),
            );
            bar.set_position(m.env_steps.min(max_steps));
            if no_progress || bar.is_hidden() {
                if m.policy_version.is_multiple_of(5) || stop {
                    eprintln!(
                        "[{:6.1}s] {:>7} steps {msg}",
                        started.elapsed().as_secs_f64(),
                        m.env_steps
                    );
                }
            } else {
                bar.set_message(msg);
            }
            stop
        })
    };

    let lcfg = learner::LearnerConfig {
        run: run.clone(),
        env: a.env.clone(),
        id: "learner-0".into(),
        seed: a.seed,
        batch_size,
        max_policy_lag: 1,
        checkpoint_every: a.checkpoint_every,
        max_env_steps: Some(a.max_env_steps),
        run_dir: run_dir.clone(),
        resume: false,
        critic_polish_updates: a.critic_polish_updates,
        critic_polish_anneal: a.critic_polish_anneal,
        counterexample_buffer: learner::DEFAULT_COUNTEREXAMPLE_BUFFER,
        algo,
    };
    let mut learner_task = tokio::spawn(learner::run(
        lcfg,
        session.clone(),
        stop_rx.clone(),
        Some(hook),
    ));
    // Actors and certifier stop on their own signal, after the learner is done.
    let (astop_tx, astop_rx) = watch::channel(false);
    let ccfg = certifier::CertifierConfig {
        run: run.clone(),
        id: "certifier-0".into(),
        run_dir: run_dir.clone(),
        certify: a.cert.config(),
    };
    let certifier_task = tokio::spawn(certifier::run(
        ccfg,
        session.clone(),
        astop_rx.clone(),
        Some(ctx),
    ));
    let mut actor_tasks = Vec::new();
    for i in 0..a.actors {
        let acfg = actor::ActorConfig {
            run: run.clone(),
            worker: format!("actor-{i}"),
            env: a.env.clone(),
            n_envs: a.envs_per_actor,
            n_steps: a.n_steps,
            seed: a.seed.wrapping_mul(1000).wrapping_add(i as u64 + 1),
            max_wait_ms: 3000,
            max_segments: None,
            mean_transitions: true,
            uniform_start_fraction: a.uniform_starts,
            uniform_start_steps: a.uniform_start_steps,
        };
        actor_tasks.push(tokio::spawn(actor::run(
            acfg,
            session.clone(),
            astop_rx.clone(),
        )));
    }

    let mut interrupted = stop_on_ctrl_c();
    let learner_summary = loop {
        tokio::select! {
            _ = interrupted.changed() => {
                eprintln!("interrupted: stopping the learner and writing a final checkpoint");
                let _ = stop_tx.send(true);
            }
            res = &mut learner_task => {
                break res.context("learner task panicked")??;
            }
        }
    };
    bar.finish_and_clear();
    let wall = started.elapsed().as_secs_f64();

    // The final checkpoint's certificate.
    eprintln!(
        "training stopped at version {} after {} env steps ({:.1} s); certifying the final checkpoint…",
        learner_summary.version, learner_summary.counters.env_steps, wall
    );
    let want = learner_summary.version;
    let final_mode = a.cert.config().mode;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(a.certify_timeout_s);
    let final_cert = loop {
        if let Some(c) = crx.borrow().clone() {
            // The certifier may publish a quick heuristic certificate first.
            if c.checkpoint_version >= want && c.mode == final_mode.name() {
                break Some(c);
            }
        }
        tokio::select! {
            r = crx.changed() => { if r.is_err() { break None; } }
            _ = tokio::time::sleep_until(deadline) => {
                eprintln!("no certificate for version {want} within {} s", a.certify_timeout_s);
                break None;
            }
        }
    };
    let _ = astop_tx.send(true);
    for t in actor_tasks {
        match t.await {
            Ok(Err(e)) => eprintln!("actor stopped with an error: {e:#}"),
            Err(e) => eprintln!("actor task panicked: {e}"),
            _ => {}
        }
    }
    certifier_task.abort();

    // The summary evaluates the final checkpoint itself, not a cached number.
    let (eval_mean, eval_std) = match &learner_summary.last_checkpoint {
        Some(p) => {
            let ckpt = learner::checkpoint::load(p)?;
            let policy = nn::Policy::from_checkpoint(&ckpt)?;
            let r = actor::evaluate(&env, &policy, a.eval_episodes, eval_seed, None)?;
            (r.mean_return, r.std_return)
        }
        None => progress
            .lock()
            .unwrap()
            .last_eval
            .unwrap_or((f64::NEG_INFINITY, 0.0)),
    };
    let solved = eval_mean >= solved_return;
    let solved_at = progress.lock().unwrap().solved_at;
    // The heuristic figures for the same checkpoint (about a second each), labelled.
    let heuristic = |mode: certifier::Mode| {
        let p = learner_summary.last_checkpoint.clone();
        let mut cfg = a.cert.config();
        cfg.mode = mode;
        async move {
            let ckpt = learner::checkpoint::load(p.as_ref()?).ok()?;
            tokio::task::spawn_blocking(move || {
                certifier::checkpoint::certify_checkpoint(&ckpt, &cfg)
            })
            .await
            .ok()?
            .ok()
        }
    };
    let (almost, strict) = if final_cert.is_some() {
        (
            heuristic(certifier::Mode::Almost).await,
            heuristic(certifier::Mode::Strict).await,
        )
    } else {
        (None, None)
    };
    let summary = Summary {
        run: run.clone(),
        env: a.env.clone(),
        algo: algo_name.into(),
        seed: a.seed,
        solved,
        eval_mean_return: eval_mean,
        eval_std_return: eval_std,
        eval_episodes: a.eval_episodes,
        env_steps: learner_summary.counters.env_steps,
        solved_at_env_steps: solved_at.map(|s| s.0),
        wall_s: wall,
        solved_at_wall_s: solved_at.map(|s| s.1),
        policy_version: learner_summary.version,
        updates: learner_summary.counters.updates,
        dropped_stale: learner_summary.counters.dropped_stale,
        dropped_malformed: learner_summary.counters.dropped_malformed,
        checkpoint: learner_summary.last_checkpoint.clone(),
        verdict: final_cert.as_ref().map(|c| c.verdict.clone()),
        soundness: final_cert.as_ref().map(|c| c.soundness.clone()),
        c1: final_cert.as_ref().and_then(|c| c.c1),
        c2: final_cert.as_ref().and_then(|c| c.c2),
        certified_volume_fraction: final_cert.as_ref().map(|c| c.certified_volume_fraction),
        empirical_roa_fraction: final_cert.as_ref().map(|c| c.empirical_roa_fraction),
        certified_over_empirical: final_cert
            .as_ref()
            .filter(|c| c.empirical_roa_fraction > 0.0)
            .map(|c| c.certified_volume_fraction / c.empirical_roa_fraction),
        mc_success_fraction: final_cert.as_ref().map(|c| c.mc_success_fraction),
        mc_success_lower_bound: final_cert.as_ref().and_then(|c| c.mc_success_lower_bound),
        certificate_elapsed_s: final_cert.as_ref().map(|c| c.elapsed_s),
        boxes_evaluated: final_cert
            .as_ref()
            .and_then(|c| c.sound.as_ref())
            .map(|s| s.boxes_evaluated),
        fixed_points: final_cert
            .as_ref()
            .map(|c| {
                c.fixed_points
                    .iter()
                    .map(|f| SummaryFixedPoint {
                        kind: f.kind.clone(),
                        state: f.state.clone(),
                        v_low: f.v_low,
                        v_high: f.v_high,
                        in_certified_set: f.in_certified_set,
                    })
                    .collect()
            })
            .unwrap_or_default(),
        heuristic_almost_verdict: almost.as_ref().map(|c| c.verdict.clone()),
        heuristic_almost_certified_volume_fraction: almost
            .as_ref()
            .map(|c| c.certified_volume_fraction),
        heuristic_strict_verdict: strict.as_ref().map(|c| c.verdict.clone()),
        heuristic_strict_certified_volume_fraction: strict
            .as_ref()
            .map(|c| c.certified_volume_fraction),
    };
    let json = serde_json::to_string_pretty(&summary)?;
    learner::checkpoint::write_atomic(&run_dir.join("summary.json"), json.as_bytes())?;
    // The final checkpoint's pictures. Certifying again costs about a second and gives
    // the same certificate (it is seeded), with the landscape the phase plane needs.
    if let (Some(p), Some(_)) = (&learner_summary.last_checkpoint, &final_cert) {
        let ckpt = learner::checkpoint::load(p)?;
        let drawn = crate::plot::write_pictures(
            ckpt,
            a.cert.config(),
            "critic".into(),
            Default::default(),
            &run_dir,
        )
        .await;
        match drawn {
            Ok((_, paths)) => {
                let names: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
                eprintln!("pictures: {}", names.join(", "));
            }
            Err(e) => eprintln!("could not draw the final pictures: {e:#}"),
        }
    }
    println!(
        "{} {}: eval mean return {:.1} ± {:.1} over {} episodes after {} env steps in {:.1} s",
        if solved { "SOLVED" } else { "NOT SOLVED" },
        run,
        eval_mean,
        eval_std,
        a.eval_episodes,
        summary.env_steps,
        wall
    );
    match &final_cert {
        Some(c) => {
            println!(
                "certificate (version {}): {} [{}] — c1 {}, c2 {}, certified {:.2}% of the domain ({:.1}% of the empirical ROA {:.1}%), Monte-Carlo inside S {:.1}% of {}{} ({:.1} s){}",
                c.checkpoint_version,
                c.verdict,
                c.soundness,
                level(c.c1),
                level(c.c2),
                100.0 * c.certified_volume_fraction,
                100.0 * summary.certified_over_empirical.unwrap_or(0.0),
                100.0 * c.empirical_roa_fraction,
                100.0 * c.mc_success_fraction,
                c.mc_trials,
                c.mc_success_lower_bound
                    .map(|b| format!(", ≥ {:.1}% at {:.0}% confidence", 100.0 * b, 100.0 * c.mc_confidence.unwrap_or(0.0)))
                    .unwrap_or_default(),
                c.elapsed_s,
                if c.reasons.is_empty() { String::new() } else { format!("; {}", c.reasons.join("; ")) }
            );
            if let Some(s) = &c.sound {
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
                println!(
                    "  proof: {} boxes, {} splits; fixed points: {}; S has {} component(s), {} hole(s)",
                    s.boxes_evaluated,
                    s.splits,
                    fps.join(", "),
                    s.components.map_or("?".into(), |v| v.to_string()),
                    s.holes.map_or("?".into(), |v| v.to_string()),
                );
            }
            let h = |c: &Option<Certificate>| {
                c.as_ref().map_or("none".to_string(), |c| {
                    format!("{} {:.2}%", c.verdict, 100.0 * c.certified_volume_fraction)
                })
            };
            println!(
                "  heuristic (not proofs): almost {}, strict {}",
                h(&almost),
                h(&strict)
            );
        }
        None => println!("no certificate for the final checkpoint"),
    }
    println!("summary: {}", run_dir.join("summary.json").display());
    // The learner has dropped the hook, so the publisher has sent the last evaluation.
    eval_publisher.await.ok();
    session.close().await.map_err(proto::net::zerr)?;
    Ok(())
}

/// A sublevel-set level for people: four decimals, or "none".
fn level(c: Option<f64>) -> String {
    c.map_or_else(|| "none".into(), |c| format!("{c:.4}"))
}

fn stop_on_ctrl_c() -> watch::Receiver<bool> {
    let (tx, rx) = watch::channel(false);
    tokio::spawn(async move {
        if tokio::signal::ctrl_c().await.is_ok() {
            let _ = tx.send(true);
        }
    });
    rx
}
