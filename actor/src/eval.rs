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
    /// A tracking task's errors and test (`Env::tracking`); None for other tasks.
    pub tracking: Option<TrackingReport>,
    /// Per episode, the vehicle's positions in the plane (`Env::world_xy`), start first;
    /// empty for a system without them. For pictures, not for the JSON report.
    #[serde(skip)]
    pub trajectories_xy: Vec<Vec<(f64, f64)>>,
    /// Per episode, a tracking task's tested error (`Tracking::index`, signed) at the
    /// start and after each step; empty for other tasks. For pictures, like the above.
    #[serde(skip)]
    pub tested_errors: Vec<Vec<f64>>,
}

/// How well a tracking task's episodes tracked.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrackingReport {
    /// The errors' names (units in the name).
    pub names: Vec<String>,
    /// Per error, the root mean square over every state of every episode (the start
    /// and the state after each step).
    pub rms: Vec<f64>,
    /// Per error, the largest absolute value over all episodes.
    pub max_abs: Vec<f64>,
    /// The test an episode passes, in words.
    pub test: String,
    /// Per episode, whether it passed.
    pub passed: Vec<bool>,
    /// Fraction of the episodes that passed.
    pub pass_fraction: f64,
}

/// Per-episode bookkeeping of [`TrackingReport`].
struct TrackingTally {
    spec: envs::Tracking,
    sum_sq: Vec<f64>,
    max_abs: Vec<f64>,
    samples: u64,
    /// Per episode: states recorded (the start, then one per step), the current run of
    /// states with the tested error within the tolerance, whether a run has reached
    /// the capture length (`StaysWithin`), whether a state was beyond the tolerance
    /// after that, the last state beyond it, termination.
    states: Vec<u32>,
    run_inside: Vec<u32>,
    captured: Vec<bool>,
    strayed: Vec<bool>,
    last_outside: Vec<Option<u32>>,
    terminated: Vec<bool>,
    /// The errors of the state recorded last.
    errors: Vec<f64>,
    /// Per episode, the tested error of every state recorded.
    series: Vec<Vec<f64>>,
}

impl TrackingTally {
    fn new(spec: envs::Tracking, episodes: usize) -> Self {
        let k = spec.names.len();
        TrackingTally {
            spec,
            sum_sq: vec![0.0; k],
            max_abs: vec![0.0; k],
            samples: 0,
            states: vec![0; episodes],
            run_inside: vec![0; episodes],
            captured: vec![false; episodes],
            strayed: vec![false; episodes],
            last_outside: vec![None; episodes],
            terminated: vec![false; episodes],
            errors: vec![0.0; k],
            series: vec![Vec::new(); episodes],
        }
    }

    /// Records episode `e`'s next state (its start first); the errors are left in
    /// `self.errors`.
    fn record(&mut self, env: &dyn Env, e: usize, state: &[f64], terminated: bool) {
        env.tracking_errors(state, &mut self.errors);
        for (k, &x) in self.errors.iter().enumerate() {
            self.sum_sq[k] += x * x;
            self.max_abs[k] = self.max_abs[k].max(x.abs());
        }
        self.samples += 1;
        self.series[e].push(self.errors[self.spec.index]);
        let i = self.states[e];
        self.states[e] += 1;
        let capture = match self.spec.test {
            envs::TrackingTest::StaysWithin { capture_steps } => capture_steps,
            envs::TrackingTest::SettlesWithin { .. } => u32::MAX,
        };
        // A NaN error is outside whatever the tolerance.
        if self.errors[self.spec.index].abs() <= self.spec.tolerance {
            self.run_inside[e] += 1;
            self.captured[e] |= self.run_inside[e] >= capture;
        } else {
            self.run_inside[e] = 0;
            self.strayed[e] |= self.captured[e];
            self.last_outside[e] = Some(i);
        }
        self.terminated[e] |= terminated;
    }

    fn report(&self, max_steps: u32) -> TrackingReport {
        let n = self.samples.max(1) as f64;
        let passed: Vec<bool> = (0..self.states.len())
            .map(|e| {
                // The start and one state per step: the episode ran to its limit.
                let last = self.states[e].saturating_sub(1);
                let whole = !self.terminated[e] && last == max_steps;
                whole
                    && match self.spec.test {
                        envs::TrackingTest::StaysWithin { .. } => {
                            self.captured[e] && !self.strayed[e]
                        }
                        envs::TrackingTest::SettlesWithin { hold_steps } => {
                            self.last_outside[e].is_none_or(|o| o + hold_steps <= last)
                        }
                    }
            })
            .collect();
        TrackingReport {
            names: self.spec.names.iter().map(|s| s.to_string()).collect(),
            rms: self.sum_sq.iter().map(|s| (s / n).sqrt()).collect(),
            max_abs: self.max_abs.clone(),
            test: self.spec.describe(),
            pass_fraction: passed.iter().filter(|&&p| p).count() as f64
                / passed.len().max(1) as f64,
            passed,
        }
    }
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
    let mut xy: Vec<Vec<(f64, f64)>> = Vec::new();
    if episodes > 0 && env.world_xy_at(&states[..sd], 0).is_some() {
        for e in 0..episodes {
            xy.push(
                env.world_xy_at(&states[e * sd..(e + 1) * sd], 0)
                    .into_iter()
                    .collect(),
            );
        }
    }
    let mut tally = env.tracking().map(|t| TrackingTally::new(t, episodes));
    if let Some(tr) = tally.as_mut() {
        for e in 0..episodes {
            let s = &states[e * sd..(e + 1) * sd];
            tr.record(env.as_ref(), e, s, env.terminated(s));
        }
    }
    if let Some(w) = csv.as_deref_mut() {
        let mut h = vec!["episode".to_string(), "step".to_string()];
        h.extend(spec.state_names.iter().map(|s| s.to_string()));
        h.extend(spec.action_names.iter().map(|s| s.to_string()));
        h.push("reward".into());
        h.extend(spec.state_names.iter().map(|s| format!("next_{s}")));
        // A tracking task's errors, of the state after the step.
        if let Some(t) = &tally {
            h.extend(t.spec.names.iter().map(|s| s.to_string()));
        }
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
            let terminated = env.terminated(s);
            if let (Some(path), Some(p)) = (xy.get_mut(e), env.world_xy_at(s, t + 1)) {
                path.push(p);
            }
            if let Some(tr) = tally.as_mut() {
                tr.record(env.as_ref(), e, s, terminated);
            }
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
                if let Some(tr) = &tally {
                    for x in &tr.errors {
                        row.push_str(&format!(",{x}"));
                    }
                }
                writeln!(w, "{row}").context("writing CSV row")?;
            }
            if terminated {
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
        tracking: tally.as_ref().map(|t| t.report(spec.max_episode_steps)),
        trajectories_xy: xy,
        tested_errors: tally.map(|t| t.series).unwrap_or_default(),
    })
}

/// A checkpoint's evaluation: what `polyc eval` prints.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CheckpointEval {
    /// The environment evaluated on …
    pub env: String,
    /// … and the one the checkpoint was trained on (the same unless `--env` chose
    /// another, e.g. an unseen path).
    pub trained_on: String,
    pub version: u64,
    pub report: EvalReport,
}

/// Loads the checkpoint at `path` and evaluates its policy as [`evaluate`] does. The
/// per-step CSV, if asked for, is written whole (temp file, then rename) once every
/// episode has run, so a failed evaluation leaves no half file.
pub fn evaluate_checkpoint(
    path: &Path,
    env_id: Option<&str>,
    episodes: usize,
    seed: u64,
    csv: Option<&Path>,
) -> Result<CheckpointEval> {
    let ckpt = runfiles::load(path)?;
    let own = envs::make(&ckpt.env)?;
    let env = match env_id {
        Some(id) if id != ckpt.env => {
            let other = envs::make(id)?;
            envs::check_compatible(own.as_ref(), other.as_ref())?;
            other
        }
        _ => own,
    };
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
        env: env.spec().id.to_string(),
        trained_on: ckpt.env,
        version: ckpt.version,
        report,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A one-coordinate environment whose state is its own tracking error, for the
    /// tally's bookkeeping.
    struct Error1(envs::EnvSpec);

    impl Env for Error1 {
        fn spec(&self) -> &envs::EnvSpec {
            &self.0
        }
        fn reset(&self, _: &mut dyn rand::RngCore, _: &mut [f64]) {}
        fn observe(&self, s: &[f64], o: &mut [f32]) {
            o[0] = s[0] as f32;
        }
        fn step(&self, _: &mut [f64], _: &[f32]) -> f64 {
            0.0
        }
        fn tracking_errors(&self, s: &[f64], out: &mut [f64]) {
            out[0] = s[0];
        }
    }

    fn verdict(test: envs::TrackingTest, errors: &[f64], terminated_at_end: bool) -> bool {
        let env = Error1(envs::make("pendulum").unwrap().spec().clone());
        let spec = envs::Tracking {
            names: vec!["e"],
            index: 0,
            tolerance: 0.5,
            test,
        };
        let mut t = TrackingTally::new(spec, 1);
        for (i, &e) in errors.iter().enumerate() {
            t.record(&env, 0, &[e], terminated_at_end && i + 1 == errors.len());
        }
        t.report(errors.len() as u32 - 1).passed[0]
    }

    #[test]
    fn stays_within_passes_once_captured_for_good_and_fails_otherwise() {
        let stays = envs::TrackingTest::StaysWithin { capture_steps: 2 };
        assert!(verdict(stays, &[2.0, 1.0, 0.5, 0.1, -0.4], false));
        assert!(verdict(stays, &[0.1, 0.2, 0.3], false));
        // A start inside that overshoots before it settles is captured afterwards.
        assert!(verdict(stays, &[0.1, 0.7, 0.3, 0.2, 0.1], false));
        // Out again after the capture, never captured, or cut short.
        assert!(!verdict(stays, &[2.0, 0.1, 0.2, 0.6, 0.1], false));
        assert!(!verdict(stays, &[2.0, 0.1, 0.7, 0.1, 0.9], false));
        assert!(!verdict(stays, &[2.0, 1.0, 0.7], false));
        assert!(!verdict(stays, &[0.1, 0.1, 0.1], true));
        assert!(!verdict(stays, &[0.1, 0.1, f64::NAN, 0.1], false));
    }

    #[test]
    fn settles_within_needs_the_last_hold_steps_inside() {
        let settles = envs::TrackingTest::SettlesWithin { hold_steps: 2 };
        assert!(verdict(settles, &[2.0, 0.1, 0.9, 0.4, 0.3], false));
        assert!(!verdict(settles, &[2.0, 0.1, 0.4, 0.9, 0.3], false));
        assert!(!verdict(settles, &[0.1, 0.1, 0.1, 0.1], true));
    }
}
