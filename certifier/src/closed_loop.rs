//! The closed loop the certifier checks: the policy mean with clipped actions, stepped
//! through the environment's own simulator; and the controller's empirical region of
//! attraction, measured by simulating it.

use crate::config::CertifyConfig;
use crate::domain::in_target;
use envs::Env;
use nn::{Mat, Policy};
use rand::rngs::StdRng;
use rand::Rng;

/// Closed-loop step of many states with the policy mean (actions clipped).
pub fn closed_loop_step(env: &dyn Env, policy: &Policy, states: &mut [f64]) {
    let sp = env.spec();
    let (sd, od, ad) = (sp.state_dim, sp.obs_dim, sp.act_dim);
    let n = states.len() / sd;
    let mut obs = vec![0.0f32; n * od];
    for i in 0..n {
        env.observe(
            &states[i * sd..(i + 1) * sd],
            &mut obs[i * od..(i + 1) * od],
        );
    }
    let a = policy.act_mean(&Mat::from_vec(od, n, obs));
    let mut u = vec![0.0f32; ad];
    for i in 0..n {
        for k in 0..ad {
            u[k] = a[(k, i)].clamp(sp.action_low[k], sp.action_high[k]);
        }
        env.step(&mut states[i * sd..(i + 1) * sd], &u);
    }
}

/// Fraction of uniform random starts in D whose trajectory ends near the equilibrium.
pub fn empirical_roa(env: &dyn Env, policy: &Policy, cfg: &CertifyConfig, rng: &mut StdRng) -> f64 {
    let sp = env.spec();
    let d = sp.state_dim;
    let n = cfg.roa_samples;
    if n == 0 {
        return 0.0;
    }
    let mut states = Vec::with_capacity(n * d);
    for _ in 0..n {
        for r in &sp.domain {
            states.push(rng.gen_range(r.0..r.1));
        }
    }
    // Converged = near the equilibrium at every one of the last `SETTLE` steps (a
    // trajectory swinging through the neighbourhood does not count).
    const SETTLE: usize = 20;
    let mut near_streak = vec![0usize; n];
    let mut s = vec![0.0; d];
    for _ in 0..cfg.roa_horizon {
        closed_loop_step(env, policy, &mut states);
        for i in 0..n {
            s.copy_from_slice(&states[i * d..(i + 1) * d]);
            env.canonicalize(&mut s);
            let near = in_target(sp, cfg, &mut s);
            near_streak[i] = if near { near_streak[i] + 1 } else { 0 };
        }
    }
    let hits = near_streak
        .iter()
        .filter(|&&k| k >= SETTLE.min(cfg.roa_horizon))
        .count();
    hits as f64 / n as f64
}
