//! `polyc`: one binary, one subcommand per role. Each subcommand parses flags, opens a
//! Zenoh session and calls the role's library entry point; nothing else lives here.

mod args;
mod bench;
mod defaults;
mod fit;
mod plot;
mod router;
mod up;

use anyhow::{Context, Result};
use args::*;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use tokio::sync::watch;

#[derive(Parser)]
#[command(
    name = "polyc",
    version,
    about = "Neural controllers with evidence of stability (POLYC over Zenoh)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Learner, certifier and actors in this process: train until solved, then certify.
    Up(Box<up::UpArgs>),
    /// A rollout worker.
    Actor(ActorArgs),
    /// The learner.
    Learner(LearnerArgs),
    /// The certifier: follows checkpoints, publishes certificates.
    Certifier(CertifierArgs),
    /// Deterministic evaluation of a checkpoint.
    Eval(EvalArgs),
    /// Certify one checkpoint and print the certificate JSON.
    Certify(CertifyArgs),
    /// Fit a fresh Lyapunov critic to a checkpoint's frozen policy (then `certify` it).
    FitCritic(fit::FitCriticArgs),
    /// Certify a checkpoint and draw it: landscape and phase plane, PNG and SVG.
    Plot(plot::PlotArgs),
    /// Benchmarks that need real processes (criterion covers the rest).
    Bench(bench::BenchArgs),
    /// A Zenoh router with the REST plugin built in (for clusters and dashboards).
    Router(router::RouterArgs),
}

#[derive(clap::Args)]
struct ActorArgs {
    /// Run id (the learner's `--run`).
    #[arg(long, value_parser = run_id)]
    run: String,
    /// Environment id.
    #[arg(long, default_value = "pendulum", value_parser = env_id)]
    env: String,
    /// Worker id, unique in the run (default: <hostname>-<pid>, so containers, whose
    /// pid is 1, still differ by hostname).
    #[arg(long, value_parser = run_id)]
    worker: Option<String>,
    /// Random seed (default: derived from the worker id, so that workers started
    /// alike, e.g. scaled containers, still collect different data).
    #[arg(long)]
    seed: Option<u64>,
    /// Stop after this many segments.
    #[arg(long, value_parser = positive_u64)]
    max_segments: Option<u64>,
    /// Exit once the learner says the run is done (default: idle until stopped).
    #[arg(long)]
    exit_when_done: bool,
    #[command(flatten)]
    worker_args: WorkerArgs,
    #[command(flatten)]
    net: NetArgs,
}

#[derive(clap::Args)]
struct LearnerArgs {
    /// Run id: the key prefix `polyc/<run>/` and the directory `<runs-dir>/<run>`.
    #[arg(long, value_parser = run_id)]
    run: String,
    /// Environment id.
    #[arg(long, default_value = "pendulum", value_parser = env_id)]
    env: String,
    /// Transitions per update, gathered across workers (default: the environment's,
    /// 1024; the quadrotor's 4096; SAC, LAC: 256).
    #[arg(long, value_parser = args::positive_usize_or_auto)]
    batch_size: Option<args::OrAuto<usize>>,
    /// Parent of run directories.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// Continue from the newest checkpoint of this run, in the phase it was in (or start
    /// it if there is none; a finished run is not trained again).
    #[arg(long)]
    resume: bool,
    /// The certificate mode the run waits for at the end (the certifier's `--cert-mode`;
    /// default: the certifier's default for the environment, sound where it can be).
    #[arg(long)]
    final_cert_mode: Option<certifier::Mode>,
    /// Once done, keep serving the run's status, weights and checkpoint until stopped
    /// (for clusters, whose dashboards ask for the status).
    #[arg(long)]
    linger: bool,
    #[command(flatten)]
    run_args: RunArgs,
    #[command(flatten)]
    net: NetArgs,
}

#[derive(clap::Args, Clone)]
pub struct CertArgs {
    /// Cells per state axis, e.g. 301x301 (default: the same odd count on every axis,
    /// at most 301² cells: 301x301 for Pendulum, 43x43x43 for the car slices). With
    /// `--cert-method sampling` only the grid the landscape is drawn and exported on (if
    /// it does not fit the domain, the default), where 1 on an axis draws the slice
    /// through the domain's centre: 101x1x101x1x1x1x1x1x1x1x1x1 for the quadrotor's
    /// e_x–e_z plane.
    // The full path keeps clap from reading `Vec` as "repeatable flag": `grid` parses
    // one value into the whole vector.
    #[arg(long, value_parser = grid)]
    grid: Option<std::vec::Vec<usize>>,
    /// Exponential rate a > 0.
    #[arg(long, value_parser = positive_f32, allow_negative_numbers = true)]
    rate: Option<f32>,
    /// Largest violation-component volume, as a fraction of the domain.
    #[arg(long, value_parser = positive_f32, allow_negative_numbers = true)]
    epsilon_fraction: Option<f32>,
    /// Monte-Carlo trajectories per certificate.
    #[arg(long, value_parser = positive_usize)]
    mc_trials: Option<usize>,
    /// `sound` (a proof over the whole continuum by interval branch-and-bound), or the
    /// paper's heuristic validation: `almost` (conditions at cell centres or samples,
    /// violation components ≤ ε tolerated) or `strict` (no violating centre in B, with
    /// an assumed local-slope margin per cell). Default: sound where the environment
    /// certified has interval extensions (Pendulum, the car's slices), else almost with
    /// `--cert-method sampling` (the quadrotor).
    #[arg(id = "cert_mode", long = "cert-mode", value_name = "MODE")]
    mode: Option<certifier::Mode>,
    /// `grid` (ε-net of cells; sound mode's paving) or `sampling` (uniform samples with
    /// a statistical bound, for domains a grid cannot cover). Default: grid, or sampling
    /// where the default mode is almost.
    #[arg(id = "cert_method", long = "cert-method", value_name = "METHOD")]
    method: Option<certifier::Method>,
    /// Uniform samples for `--cert-method sampling`.
    #[arg(long, value_parser = positive_usize)]
    samples: Option<usize>,
    /// Sound mode: how many times a box of the initial 32-per-axis paving may be halved
    /// along one axis (default 9: the smallest box is 1/16384 of the domain's width per
    /// axis; at most 11). Deeper decides boxes where V barely falls, at more boxes.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=11))]
    sound_max_depth: Option<u32>,
    /// Sound mode: box evaluations the level search may spend (default 3000000; an
    /// intermediate checkpoint of a run gets a quarter). Its time limit, 600 s, still
    /// applies.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    sound_max_boxes: Option<u64>,
    /// Sound mode: wall-time budget, in seconds, of the level search and again of the
    /// backward extension (default 600; an intermediate checkpoint of a run gets a
    /// quarter). A proof cut short by it says so and does not validate what it did not
    /// prove.
    #[arg(long, value_parser = positive_f32, allow_negative_numbers = true)]
    sound_time_limit_s: Option<f32>,
    /// Treat every non-periodic face of the domain as a boundary to keep off, even
    /// where the dynamics cannot cross it (e.g. Pendulum's clipped speed).
    #[arg(long)]
    no_invariant_faces: bool,
    /// Certify on this environment (one with the checkpoint's observations and actions)
    /// instead of the checkpoint's own; the car's default is car-slice-v8, the car on a
    /// straight at 8 m/s (also car-slice-v5, car-slice-v11).
    #[arg(long, value_parser = env_id)]
    cert_env: Option<String>,
    /// Sound mode: cells of the uniform grid on which the proven sublevel set S is
    /// extended backward through the closed loop (R: cells each proven to enter S),
    /// rounded down to a power of two per axis; 0 certifies S alone. Default 1048576
    /// (1024² on Pendulum).
    #[arg(long)]
    extension_cells: Option<u64>,
}

impl CertArgs {
    /// The settings for certifying checkpoints trained on `trained`, with the mode and
    /// method not given filled in for the environment certified.
    pub fn config_for(&self, trained: &str) -> Result<certifier::CertifyConfig> {
        use certifier::{Method, Mode};
        let mut c = self.given();
        let env = c.certification_env(trained)?;
        let (mode, method) = certifier::config::default_mode_method(env.as_ref());
        (c.mode, c.method) = match (self.mode, self.method) {
            (Some(m), Some(k)) => (m, k),
            (None, Some(Method::Sampling)) => (Mode::Almost, Method::Sampling),
            (None, Some(k)) => (mode, k),
            (Some(Mode::Sound), None) => (Mode::Sound, Method::Grid),
            (Some(m), None) => (m, method),
            (None, None) => (mode, method),
        };
        Ok(c)
    }

    /// The settings given on the command line, the rest defaults.
    fn given(&self) -> certifier::CertifyConfig {
        let mut c = certifier::CertifyConfig::default();
        if let Some(g) = &self.grid {
            c.grid = g.clone();
        }
        if let Some(r) = self.rate {
            c.rate_a = r as f64;
        }
        if let Some(e) = self.epsilon_fraction {
            c.epsilon_fraction = e as f64;
        }
        if let Some(m) = self.mc_trials {
            c.mc_trials = m;
        }
        if let Some(s) = self.samples {
            c.samples = s;
        }
        if let Some(d) = self.sound_max_depth {
            c.sound_max_depth = d;
        }
        if let Some(n) = self.sound_max_boxes {
            c.sound_max_boxes = n;
        }
        if let Some(t) = self.sound_time_limit_s {
            c.sound_time_limit_s = t as f64;
        }
        c.use_invariant_faces = !self.no_invariant_faces;
        c.env = self.cert_env.clone();
        if let Some(n) = self.extension_cells {
            c.sound_extension_cells = n;
        }
        c
    }
}

#[derive(clap::Args)]
struct CertifierArgs {
    /// Run id (the learner's `--run`).
    #[arg(long, value_parser = run_id)]
    run: String,
    /// Environment of the run (the learner's --env): the certification settings are
    /// checked against its domain at start.
    #[arg(long, default_value = "pendulum", value_parser = env_id)]
    env: String,
    /// Parent of run directories (certificates.jsonl and pictures go to <runs-dir>/<run>).
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    #[command(flatten)]
    cert: CertArgs,
    #[command(flatten)]
    net: NetArgs,
}

#[derive(clap::Args)]
struct EvalArgs {
    /// Checkpoint file (runs/<run>/checkpoints/ckpt-*.bin).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Deterministic episodes from the environment's reset distribution.
    #[arg(long, default_value_t = 100, value_parser = positive_usize)]
    episodes: usize,
    /// Seed of the episodes' start states (1000000 + s is the stop set of a run with
    /// `--seed s`: the episodes that decided "solved").
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    /// Evaluate on this environment instead of the checkpoint's own (one with the same
    /// observations and actions): e.g. a car policy on the unseen paths car-s-curve and
    /// car-lane-change.
    #[arg(long, value_parser = env_id)]
    env: Option<String>,
    /// Write one CSV row per step here (a tracking task's errors in the last columns).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Draw the vehicle's trajectories against its path here (PNG, or SVG if the name
    /// ends in .svg): the car's Fig. 5.
    #[arg(long)]
    picture: Option<PathBuf>,
    /// Episodes drawn in the picture (the first ones).
    #[arg(long, default_value_t = 20, value_parser = crate::args::positive_usize)]
    picture_episodes: usize,
    /// Also print the whole report (per-episode returns, largest |angle|, fell over)
    /// as one JSON line.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
struct CertifyArgs {
    #[arg(long)]
    checkpoint: PathBuf,
    /// Also print a coarse text picture of the landscape (2-D domains) to stderr.
    #[arg(long)]
    ascii: bool,
    /// Write the per-cell landscape (V, L V, flags) as CSV here. With `--cert-method
    /// sampling` the cells are a display grid (`--grid`), not the samples certified.
    #[arg(long)]
    landscape_csv: Option<PathBuf>,
    /// Lyapunov candidate: the learned critic, LQR's xᵀPx on the linearised system, or
    /// (a LAC checkpoint) LAC's own Lyapunov critic L(s, π(s)).
    #[arg(long, default_value = "critic", value_parser = ["critic", "lqr", "lac"])]
    candidate: String,
    /// Also write the pictures (landscape.png/.svg, phase.png/.svg) into this directory.
    #[arg(long)]
    pictures: Option<PathBuf>,
    #[command(flatten)]
    picture_opts: plot::PictureArgs,
    #[command(flatten)]
    cert: CertArgs,
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("tokio runtime");
    let result = rt.block_on(dispatch(cli.cmd));
    // Dropping a runtime waits for its blocking threads, and a certifier stopped in the
    // middle of a proof has abandoned one that may run for many minutes more (nothing
    // of it is recorded until it returns): exit without waiting for it.
    rt.shutdown_background();
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// `<hostname>-<pid>`, reduced to the characters a key chunk allows; `actor-<pid>`
/// when the host has no usable name.
fn default_worker_id() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_default();
    let host: String = host
        .trim()
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        .take(64)
        .collect();
    let host = if host.is_empty() {
        "actor".into()
    } else {
        host
    };
    format!("{host}-{}", std::process::id())
}

/// A seed that depends only on `name` (FNV-1a), stable across builds and platforms.
fn seed_of(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// A stop signal that turns true on Ctrl-C or SIGTERM.
fn stop_on_signal() -> watch::Receiver<bool> {
    let (tx, rx) = watch::channel(false);
    tokio::spawn(async move {
        #[cfg(unix)]
        {
            let mut term =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                    .expect("SIGTERM handler");
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
        let _ = tx.send(true);
    });
    rx
}

async fn dispatch(cmd: Cmd) -> Result<()> {
    match cmd {
        Cmd::Up(a) => up::run(*a).await,
        Cmd::Bench(a) => bench::run(a).await,
        Cmd::Router(a) => router::run(a, stop_on_signal()).await,
        Cmd::Plot(a) => plot::run(a).await,
        Cmd::FitCritic(a) => fit::run(a).await,
        Cmd::Actor(a) => {
            let session = a.net.endpoints().open().await?;
            let worker = a.worker.unwrap_or_else(default_worker_id);
            let seed = a.seed.unwrap_or_else(|| seed_of(&worker));
            let mut cfg = a.worker_args.actor_config(a.run, worker, a.env, seed);
            cfg.max_segments = a.max_segments;
            cfg.exit_when_done = a.exit_when_done;
            let s = actor::run(cfg, session, stop_on_signal()).await?;
            println!("{}", serde_json::to_string(&s)?);
            Ok(())
        }
        Cmd::Learner(a) => {
            let final_mode = match a.final_cert_mode {
                Some(m) => m,
                None => {
                    let env = certifier::CertifyConfig::default().certification_env(&a.env)?;
                    certifier::config::default_mode_method(env.as_ref()).0
                }
            };
            let mut endpoints = a.net.endpoints();
            endpoints.resolve_listen_ports()?;
            let session = endpoints.open().await?;
            if !endpoints.listen.is_empty() {
                eprintln!("learner listening on {}", endpoints.listen.join(", "));
            }
            let cfg = a.run_args.learner_config(
                a.run.clone(),
                a.env,
                format!("learner-{}", std::process::id()),
                a.batch_size,
                a.runs_dir.join(&a.run),
                a.resume,
                final_mode.name(),
            )?;
            let mut stop = stop_on_signal();
            let s =
                learner::run(cfg, session.clone(), endpoints.listen.clone(), stop.clone()).await?;
            println!("{}", serde_json::to_string(&s)?);
            if a.linger && s.phase == proto::status::RunPhase::Done {
                eprintln!("run {} is done; serving its status until stopped", a.run);
                while !*stop.borrow() {
                    if stop.changed().await.is_err() {
                        break;
                    }
                }
            }
            session.close().await.map_err(proto::net::zerr)?;
            Ok(())
        }
        Cmd::Certifier(a) => {
            // Settings that cannot certify the run's domain are refused now, not with a
            // warning on every checkpoint.
            let certify = a.cert.config_for(&a.env)?;
            certify.check_for(&a.env).context("certifier settings")?;
            let session = a.net.endpoints().open().await?;
            let cfg = certifier::CertifierConfig {
                run_dir: a.runs_dir.join(&a.run),
                run: a.run,
                id: format!("certifier-{}", std::process::id()),
                certify,
            };
            let n = certifier::run(cfg, session, stop_on_signal(), None).await?;
            eprintln!("certifier stopped after {n} certificates");
            Ok(())
        }
        Cmd::Eval(a) => {
            let e = actor::evaluate_checkpoint(
                &a.checkpoint,
                a.env.as_deref(),
                a.episodes,
                a.seed,
                a.out.as_deref(),
            )?;
            let trained = if e.trained_on == e.env {
                String::new()
            } else {
                format!(", trained on {}", e.trained_on)
            };
            println!(
                "mean return {:.2} ± {:.2} over {} episodes (env {}{trained}, checkpoint version {})",
                e.report.mean_return, e.report.std_return, e.report.episodes, e.env, e.version
            );
            if let Some(t) = &e.report.tracking {
                let passed = t.passed.iter().filter(|&&p| p).count();
                println!(
                    "tracking: {passed} of {} episodes ({:.1} %) passed ({})",
                    t.passed.len(),
                    100.0 * t.pass_fraction,
                    t.test
                );
                for ((name, rms), max) in t.names.iter().zip(&t.rms).zip(&t.max_abs) {
                    println!("  {name}: RMS {rms:.4}, largest |·| {max:.4}");
                }
            }
            if let Some(f) = e.report.fell_over_fraction {
                let max = e.report.max_abs_angle.iter().cloned().fold(0.0, f64::max);
                println!(
                    "fell over (the angle left (−π, π]) in {} of {} episodes ({:.1} %); largest |angle| {max:.3} rad",
                    e.report.fell_over.iter().filter(|&&x| x).count(),
                    e.report.episodes,
                    100.0 * f
                );
            }
            if let Some(path) = &a.picture {
                write_tracking_picture(&e, path, a.picture_episodes)?;
                eprintln!("wrote {}", path.display());
            }
            if a.json {
                println!("{}", serde_json::to_string(&e)?);
            }
            Ok(())
        }
        Cmd::Certify(a) => {
            let trained = runfiles::load(&a.checkpoint)?.env;
            let cfg = a.cert.config_for(&trained)?;
            let opts = a.picture_opts.options();
            if a.pictures.is_some() {
                // Refused before a certification that could take minutes.
                let env = cfg.certification_env(&trained)?;
                opts.validate(env.spec()).context("picture settings")?;
            }
            let (path, candidate) = (a.checkpoint.clone(), a.candidate.clone());
            let done = tokio::task::spawn_blocking(move || {
                certifier::checkpoint::certify_file(&path, &cfg, &candidate)
            })
            .await??;
            // The certificate first: an output that cannot be written does not cost it.
            println!("{}", serde_json::to_string_pretty(&done.certificate)?);
            if a.ascii || a.landscape_csv.is_some() || a.pictures.is_some() {
                if let Some(note) = done.display_grid_note() {
                    eprintln!("note: {note}");
                }
            }
            if a.ascii {
                eprint!("{}", done.landscape.ascii(100, 40));
            }
            if let Some(p) = &a.landscape_csv {
                done.landscape.write_csv_file(p)?;
                eprintln!("wrote {}", p.display());
            }
            if let Some(dir) = &a.pictures {
                let pics = tokio::task::spawn_blocking(move || {
                    certifier::plot::checkpoint_pictures_of(
                        &done.checkpoint,
                        &done.certificate,
                        &done.landscape,
                        &opts,
                    )
                })
                .await??;
                for p in pics.write_to(dir)? {
                    eprintln!("wrote {}", p.display());
                }
            }
            Ok(())
        }
    }
}

/// `polyc eval --picture`: the first `episodes` trajectories against the path.
fn write_tracking_picture(
    e: &actor::CheckpointEval,
    path: &std::path::Path,
    episodes: usize,
) -> Result<()> {
    let env = envs::make(&e.env)?;
    if e.report.trajectories_xy.is_empty() {
        anyhow::bail!(
            "--picture draws a vehicle against its path, and {} has no positions in the plane",
            e.env
        );
    }
    let passed = |k: usize| {
        e.report
            .tracking
            .as_ref()
            .is_none_or(|t| t.passed.get(k).copied().unwrap_or(false))
    };
    let shown = episodes.min(e.report.trajectories_xy.len());
    let mut title = vec![format!(
        "{} — checkpoint v{}, trained on {}: {shown} of {} episodes",
        e.env, e.version, e.trained_on, e.report.episodes
    )];
    if let Some(t) = &e.report.tracking {
        title.push(format!(
            "all {} episodes: {:.1} % passed; RMS {} {:.3}, RMS {} {:.3}",
            t.passed.len(),
            100.0 * t.pass_fraction,
            t.names[0],
            t.rms[0],
            t.names.get(1).map(String::as_str).unwrap_or(""),
            t.rms.get(1).copied().unwrap_or(f64::NAN)
        ));
    }
    let picture = certifier::plot::TrackingPicture {
        title,
        reference: env.reference_xy(),
        axes: env.world_frame().axes.map(String::from),
        equal_scale: env.world_frame().equal_scale,
        trajectories: (0..shown)
            .map(|k| (e.report.trajectories_xy[k].clone(), passed(k)))
            .collect(),
        test: e
            .report
            .tracking
            .as_ref()
            .map(|t| t.test.clone())
            .unwrap_or_default(),
        error: env
            .tracking()
            .filter(|_| !e.report.tested_errors.is_empty())
            .map(|t| certifier::plot::ErrorPanel {
                name: t.names[t.index].to_string(),
                tolerance: t.tolerance,
                dt: env.spec().dt,
                series: e.report.tested_errors[..shown].to_vec(),
            }),
    };
    let bytes = if path.extension().is_some_and(|x| x == "svg") {
        picture.svg(1200, 1100)?.into_bytes()
    } else {
        picture.png(1200, 1100)?
    };
    runfiles::write_atomic(path, &bytes)
}
