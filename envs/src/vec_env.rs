//! Many copies of one environment, stepped together.

use crate::Env;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::sync::Arc;

/// `n` independent episodes of one [`Env`], with auto-reset: when an episode ends its
/// successor state is drawn at once, after the true `next_obs` has been recorded.
pub struct VecEnv {
    env: Arc<dyn Env>,
    n: usize,
    states: Vec<f64>,
    steps: Vec<u32>,
    returns: Vec<f64>,
    /// Whether copy `i`'s current episode started uniformly over the domain.
    uniform_start: Vec<bool>,
    uniform_fraction: f64,
    /// Truncation of uniform-start episodes (steps; at most the env's own limit).
    uniform_steps: u32,
    rng: StdRng,
}

/// What one [`VecEnv::step`] produced, one entry (or `obs_dim` entries) per copy.
#[derive(Clone, Debug, Default)]
pub struct VecStep {
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// Returns of episodes that ended in this step and started from the environment's
    /// reset distribution (episodes started uniformly over the domain are not comparable
    /// with the task's return, so they are not reported).
    pub finished_returns: Vec<f32>,
}

impl VecEnv {
    pub fn new(env: Arc<dyn Env>, n: usize, seed: u64) -> Self {
        let sd = env.spec().state_dim;
        let mut v = Self {
            env,
            n,
            states: vec![0.0; n * sd],
            steps: vec![0; n],
            returns: vec![0.0; n],
            uniform_start: vec![false; n],
            uniform_fraction: 0.0,
            uniform_steps: u32::MAX,
            rng: StdRng::seed_from_u64(seed),
        };
        for i in 0..n {
            v.reset_copy(i);
        }
        v
    }

    /// Starts this fraction of episodes (drawn independently at each reset) from a
    /// uniform state over the certification domain instead of the reset distribution,
    /// so the data covers the region a certificate is asked about. Re-draws the current
    /// episodes' starts.
    /// Uniform-start episodes are truncated after `steps` steps (0 = the env's own
    /// limit): the closed loop soon joins the states the task's starts already cover, so
    /// short episodes put more of the data where the domain is otherwise unseen.
    pub fn with_uniform_starts(mut self, fraction: f64, steps: u32) -> Self {
        self.uniform_fraction = fraction.clamp(0.0, 1.0);
        self.uniform_steps = if steps == 0 { u32::MAX } else { steps };
        for i in 0..self.n {
            self.reset_copy(i);
        }
        self
    }

    fn reset_copy(&mut self, i: usize) {
        let sd = self.env.spec().state_dim;
        let s = &mut self.states[i * sd..(i + 1) * sd];
        let uniform = self.uniform_fraction > 0.0 && self.rng.gen_bool(self.uniform_fraction);
        if uniform {
            for (x, r) in s.iter_mut().zip(&self.env.spec().domain) {
                *x = self.rng.gen_range(r.0..r.1);
            }
        } else {
            self.env.reset(&mut self.rng, s);
        }
        self.uniform_start[i] = uniform;
        self.steps[i] = 0;
        self.returns[i] = 0.0;
    }

    pub fn env(&self) -> &Arc<dyn Env> {
        &self.env
    }
    pub fn len(&self) -> usize {
        self.n
    }
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }
    /// State of copy `i`.
    pub fn state(&self, i: usize) -> &[f64] {
        let sd = self.env.spec().state_dim;
        &self.states[i * sd..(i + 1) * sd]
    }
    /// Overwrites the state of copy `i` and restarts its episode clock.
    pub fn set_state(&mut self, i: usize, s: &[f64]) {
        let sd = self.env.spec().state_dim;
        self.states[i * sd..(i + 1) * sd].copy_from_slice(s);
        self.steps[i] = 0;
        self.returns[i] = 0.0;
    }

    /// The observations each copy *would* reach with `actions`, without changing any
    /// state (a probe of the dynamics from the current states).
    pub fn probe(&self, actions: &[f32], next_obs: &mut [f32]) {
        let sp = self.env.spec();
        let (sd, od, ad) = (sp.state_dim, sp.obs_dim, sp.act_dim);
        let mut s = vec![0.0; sd];
        for i in 0..self.n {
            s.copy_from_slice(&self.states[i * sd..(i + 1) * sd]);
            self.env.step(&mut s, &actions[i * ad..(i + 1) * ad]);
            self.env.observe(&s, &mut next_obs[i * od..(i + 1) * od]);
        }
    }

    /// Observations of all copies, `obs_dim` floats each.
    pub fn observe(&self, obs: &mut [f32]) {
        let sp = self.env.spec();
        let (sd, od) = (sp.state_dim, sp.obs_dim);
        for i in 0..self.n {
            self.env.observe(
                &self.states[i * sd..(i + 1) * sd],
                &mut obs[i * od..(i + 1) * od],
            );
        }
    }

    /// Steps every copy with its action (`act_dim` floats each).
    pub fn step(&mut self, actions: &[f32], out: &mut VecStep) {
        let sp = self.env.spec();
        let (sd, od, ad, max_t) = (sp.state_dim, sp.obs_dim, sp.act_dim, sp.max_episode_steps);
        out.rewards.resize(self.n, 0.0);
        out.next_obs.resize(self.n * od, 0.0);
        out.terminated.resize(self.n, false);
        out.truncated.resize(self.n, false);
        out.finished_returns.clear();
        for i in 0..self.n {
            let s = &mut self.states[i * sd..(i + 1) * sd];
            let r = self.env.step(s, &actions[i * ad..(i + 1) * ad]);
            self.env.observe(s, &mut out.next_obs[i * od..(i + 1) * od]);
            let term = self.env.terminated(s);
            self.steps[i] += 1;
            self.returns[i] += r;
            let limit = if self.uniform_start[i] {
                max_t.min(self.uniform_steps)
            } else {
                max_t
            };
            let trunc = !term && self.steps[i] >= limit;
            out.rewards[i] = r as f32;
            out.terminated[i] = term;
            out.truncated[i] = trunc;
            if term || trunc {
                if !self.uniform_start[i] {
                    out.finished_returns.push(self.returns[i] as f32);
                }
                self.reset_copy(i);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episodes_truncate_at_200_and_report_returns() {
        let env = crate::make("pendulum").unwrap();
        let mut v = VecEnv::new(env, 3, 7);
        let mut out = VecStep::default();
        let mut finished = 0;
        for t in 1..=400 {
            v.step(&[0.0, 1.0, -1.0], &mut out);
            assert_eq!(out.truncated.iter().all(|&x| x), t % 200 == 0);
            finished += out.finished_returns.len();
        }
        assert_eq!(finished, 6);
    }

    #[test]
    fn uniform_starts_cover_the_domain_and_are_not_reported() {
        let env = crate::make("pendulum").unwrap();
        let v = VecEnv::new(env.clone(), 2000, 3).with_uniform_starts(1.0, 0);
        let fast = (0..2000).filter(|&i| v.state(i)[1].abs() > 4.0).count();
        // θ̇ is uniform on [−8, 8]: about half the starts are faster than 4 rad/s, which
        // the reset distribution (|θ̇| < 1) never gives.
        assert!((800..1200).contains(&fast), "{fast}");
        let mut v = VecEnv::new(env, 4, 3).with_uniform_starts(1.0, 50);
        let mut out = VecStep::default();
        for t in 1..=200 {
            v.step(&[0.0; 4], &mut out);
            assert!(out.finished_returns.is_empty());
            assert_eq!(out.truncated.iter().all(|&x| x), t % 50 == 0);
        }
    }
}
