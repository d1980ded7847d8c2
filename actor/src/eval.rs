//! Deterministic evaluation: the policy mean from the reset distribution.

use anyhow::{Context, Result};
use envs::Env;
use nn::{Mat, Policy};
use rand::rngs::StdRng;
use rand::SeedableRng;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;

/// Returns of deterministic evaluation episodes.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EvalReport {
    pub episodes: usize,
    pub mean_return: f64,
    pub std_return: f64,
    pub min_return: f64,
    pub returns: Vec<f64>,
    pub steps: u64,
    /// Per episode, for an environment with a periodic state axis (Pendulum's θ, kept
    /// unwrapped in the state): the largest |x| reached on that axis …
    pub max_abs_angle: Vec<f64>,
    /// … and whether it left the axis's domain (−π, π], i.e. the pendulum passed the
    /// bottom and fell over (or went round), the paper's Fig. 2 criterion.
    pub fell_over: Vec<bool>,
    /// Fraction of episodes that fell over (None without a periodic axis).
    pub fell_over_fraction: Option<f64>,
}

/// Runs `episodes` episodes in parallel with the policy mean (actions clipped to the
/// bounds when applied), from states drawn from the reset distribution with `seed`.
/// If `csv` is given, writes one row per step: episode, step, state before, action as
/// applied, reward, state after.
pub fn evaluate(
    env: &Arc<dyn Env>,
    policy: &Policy,
    episodes: usize,
    seed: u64,
    mut csv: Option<&mut dyn Write>,
) -> Result<EvalReport> {
    let spec = env.spec();
    let (sd, od, ad) = (spec.state_dim, spec.obs_dim, spec.act_dim);
    let mut rng = StdRng::seed_from_u64(seed);
    let mut states = vec![0.0f64; episodes * sd];
    for e in 0..episodes {
        env.reset(&mut rng, &mut states[e * sd..(e + 1) * sd]);
    }
    let mut returns = vec![0.0f64; episodes];
    let mut done = vec![false; episodes];
    let mut obs = vec![0.0f32; episodes * od];
    let mut steps = 0u64;
    let angle = spec.periodic.iter().position(|&p| p);
    let mut max_abs = vec![0.0f64; episodes];
    let mut fell = vec![false; episodes];
    let mut track = |e: usize, s: &[f64]| {
        if let Some(k) = angle {
            let (lo, hi) = spec.domain[k];
            max_abs[e] = max_abs[e].max(s[k].abs());
            fell[e] |= s[k] < lo || s[k] > hi;
        }
    };
    for e in 0..episodes {
        track(e, &states[e * sd..(e + 1) * sd]);
    }
    if let Some(w) = csv.as_deref_mut() {
        let mut h = vec!["episode".to_string(), "step".to_string()];
        h.extend(spec.state_names.iter().map(|s| s.to_string()));
        h.extend(spec.action_names.iter().map(|s| s.to_string()));
        h.push("reward".into());
        h.extend(spec.state_names.iter().map(|s| format!("next_{s}")));
        writeln!(w, "{}", h.join(",")).context("writing CSV header")?;
    }
    for t in 0..spec.max_episode_steps {
        if done.iter().all(|&d| d) {
            break;
        }
        for e in 0..episodes {
            env.observe(
                &states[e * sd..(e + 1) * sd],
                &mut obs[e * od..(e + 1) * od],
            );
        }
        let a = policy.act_mean(&Mat::from_column_slice(od, episodes, &obs));
        for e in 0..episodes {
            if done[e] {
                continue;
            }
            let applied: Vec<f32> = (0..ad)
                .map(|k| a[(k, e)].clamp(spec.action_low[k], spec.action_high[k]))
                .collect();
            let s = &mut states[e * sd..(e + 1) * sd];
            let before: Vec<f64> = s.to_vec();
            let r = env.step(s, &applied);
            returns[e] += r;
            steps += 1;
            track(e, s);
            if let Some(w) = csv.as_deref_mut() {
                let mut row = format!("{e},{t}");
                for x in &before {
                    row.push_str(&format!(",{x}"));
                }
                for x in &applied {
                    row.push_str(&format!(",{x}"));
                }
                row.push_str(&format!(",{r}"));
                for x in s.iter() {
                    row.push_str(&format!(",{x}"));
                }
                writeln!(w, "{row}").context("writing CSV row")?;
            }
            if env.terminated(s) {
                done[e] = true;
            }
        }
    }
    let n = episodes.max(1) as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    Ok(EvalReport {
        episodes,
        mean_return: mean,
        std_return: std,
        min_return: returns.iter().cloned().fold(f64::INFINITY, f64::min),
        returns,
        steps,
        fell_over_fraction: angle.map(|_| fell.iter().filter(|&&f| f).count() as f64 / n),
        max_abs_angle: if angle.is_some() { max_abs } else { Vec::new() },
        fell_over: if angle.is_some() { fell } else { Vec::new() },
    })
}

/// A checkpoint's evaluation: what `polyc eval` prints.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CheckpointEval {
    pub env: String,
    pub version: u64,
    pub report: EvalReport,
}

/// Loads the checkpoint at `path` and evaluates its policy as [`evaluate`] does. The
/// per-step CSV, if asked for, is written whole (temp file, then rename) once every
/// episode has run, so a failed evaluation leaves no half file.
pub fn evaluate_checkpoint(
    path: &Path,
    episodes: usize,
    seed: u64,
    csv: Option<&Path>,
) -> Result<CheckpointEval> {
    let ckpt = runfiles::load(path)?;
    let env = envs::make(&ckpt.env)?;
    let policy = runfiles::policy_from_checkpoint(&ckpt)?;
    let report = match csv {
        Some(out) => {
            let mut rows = Vec::new();
            let r = evaluate(&env, &policy, episodes, seed, Some(&mut rows))?;
            runfiles::write_atomic(out, &rows)?;
            r
        }
        None => evaluate(&env, &policy, episodes, seed, None)?,
    };
    Ok(CheckpointEval {
        env: ckpt.env,
        version: ckpt.version,
        report,
    })
}
