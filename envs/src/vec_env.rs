//! Many copies of one environment, stepped together.

use crate::Env;
use rand::rngs::StdRng;
use rand::SeedableRng;
use std::sync::Arc;

/// `n` independent episodes of one [`Env`], with auto-reset: when an episode ends its
/// successor state is drawn at once, after the true `next_obs` has been recorded.
pub struct VecEnv {
    env: Arc<dyn Env>,
    n: usize,
    states: Vec<f64>,
    steps: Vec<u32>,
    returns: Vec<f64>,
    rng: StdRng,
}

/// What one [`VecEnv::step`] produced, one entry (or `obs_dim` entries) per copy.
#[derive(Clone, Debug, Default)]
pub struct VecStep {
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// Returns of episodes that ended in this step.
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
            rng: StdRng::seed_from_u64(seed),
        };
        for i in 0..n {
            v.env.reset(&mut v.rng, &mut v.states[i * sd..(i + 1) * sd]);
        }
        v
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
            let trunc = !term && self.steps[i] >= max_t;
            out.rewards[i] = r as f32;
            out.terminated[i] = term;
            out.truncated[i] = trunc;
            if term || trunc {
                out.finished_returns.push(self.returns[i] as f32);
                self.env.reset(&mut self.rng, s);
                self.steps[i] = 0;
                self.returns[i] = 0.0;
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
}
