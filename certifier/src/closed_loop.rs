//! The closed loop the certifier checks: the policy mean with clipped actions, stepped
//! through the environment's own simulator; and the controller's empirical region of
//! attraction, measured by simulating it.

use crate::config::CertifyConfig;
use crate::domain::{in_target, wrap_periodic};
use envs::Env;
use nn::{Mat, Policy};
use proto::status::{CoordinateExit, EquilibriumHold};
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

/// The closed loop from the equilibrium itself, for `cfg.roa_horizon` steps: whether the
/// controller holds x* on the coordinates that define it
/// ([`Env::equilibrium_coordinates`]), where it first leaves D, and whether it settles
/// back near x* by the end. Runs past the exit from D (so the swings it reports are the
/// closed loop's, not D's size) and stops only at the environment's termination or
/// when the simulation diverges.
pub fn equilibrium_hold(env: &dyn Env, policy: &Policy, cfg: &CertifyConfig) -> EquilibriumHold {
    const SETTLE: u64 = 20;
    let sp = env.spec();
    let coords = env.equilibrium_coordinates();
    let tolerance = |k: usize| cfg.roa_tolerance_fraction * (sp.domain[k].1 - sp.domain[k].0);
    let mut s = sp.equilibrium.clone();
    let mut hold = EquilibriumHold {
        steps: 0,
        coordinates: coords
            .iter()
            .map(|&k| sp.state_names[k].to_string())
            .collect(),
        held: false,
        settled: false,
        left_target_at: None,
        left_domain_at: None,
        terminated_at: None,
        exits: Vec::new(),
        max_deviation: vec![0.0; coords.len()],
    };
    let mut near_streak = 0;
    for step in 1..=cfg.roa_horizon as u64 {
        closed_loop_step(env, policy, &mut s);
        env.canonicalize(&mut s);
        wrap_periodic(sp, &mut s);
        hold.steps = step;
        let mut near = true;
        let mut diverged = false;
        for (i, &k) in coords.iter().enumerate() {
            let dev = (s[k] - sp.equilibrium[k]).abs();
            // A diverged simulation (NaN, ∞) is as far out as a number says.
            diverged |= !dev.is_finite();
            let dev = if dev.is_finite() { dev } else { f64::MAX };
            hold.max_deviation[i] = hold.max_deviation[i].max(dev);
            near &= dev <= tolerance(k);
        }
        if !near && hold.left_target_at.is_none() {
            hold.left_target_at = Some(step);
        }
        near_streak = if near { near_streak + 1 } else { 0 };
        if hold.left_domain_at.is_none() {
            hold.exits = coords
                .iter()
                .filter(|&&k| !(sp.domain[k].0..=sp.domain[k].1).contains(&s[k]))
                .map(|&k| CoordinateExit {
                    name: sp.state_names[k].to_string(),
                    value: s[k],
                    low: sp.domain[k].0,
                    high: sp.domain[k].1,
                })
                .collect();
            if !hold.exits.is_empty() {
                hold.left_domain_at = Some(step);
            }
        }
        if env.terminated(&s) {
            hold.terminated_at = Some(step);
        }
        if hold.terminated_at.is_some() || diverged {
            break;
        }
    }
    hold.held = hold.left_target_at.is_none()
        && hold.left_domain_at.is_none()
        && hold.terminated_at.is_none();
    hold.settled = hold.terminated_at.is_none()
        && hold.steps == cfg.roa_horizon as u64
        && near_streak >= SETTLE.min(hold.steps);
    hold
}

/// "Not certifiable here", in words, when `hold` refutes every invariant set in D around
/// x* (the trajectory from x* left D, or the episode ended); None otherwise.
pub fn refuted_because(hold: &EquilibriumHold, dt: f64) -> Option<String> {
    let when = |step: u64| format!("step {step} ({:.3} s)", step as f64 * dt);
    let mut what = match (hold.left_domain_at, hold.terminated_at) {
        (Some(step), _) => format!(
            "leaves D at {}: {}",
            when(step),
            hold.exits
                .iter()
                .map(|e| format!(
                    "{} = {:.4} outside [{}, {}]",
                    e.name, e.value, e.low, e.high
                ))
                .collect::<Vec<_>>()
                .join(", ")
        ),
        (None, Some(step)) => format!(
            "ends the episode (the environment's termination rule) at {}",
            when(step)
        ),
        (None, None) => return None,
    };
    let swings = hold
        .coordinates
        .iter()
        .zip(&hold.max_deviation)
        .map(|(n, d)| format!("{n} {d:.3}"))
        .collect::<Vec<_>>()
        .join(", ");
    what += &match (hold.terminated_at, hold.settled) {
        (Some(step), _) if hold.left_domain_at.is_some() => format!(
            " and ends the episode at {}; its largest swings from x* until then: {swings}",
            when(step)
        ),
        (Some(_), _) => format!("; its largest swings from x* until then: {swings}"),
        (None, true) => format!(
            ", then settles back near x* by {} (largest swings {swings}): a larger D might hold it",
            when(hold.steps)
        ),
        (None, false) => format!(
            ", and has not settled back near x* by {} (largest swings from x*: {swings})",
            when(hold.steps)
        ),
    };
    Some(format!(
        "not certifiable here: started at the equilibrium itself, the controller's closed loop (policy mean, as simulated) {what}, checking {}; so no set in D that contains the equilibrium is invariant under this controller, whatever the candidate",
        hold.coordinates.join(", ")
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A policy whose mean is the constant `action` (zero weights, the output bias set).
    fn constant_policy(obs_dim: usize, action: &[f32]) -> Policy {
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(1);
        let mut mean = nn::Mlp::new(&[obs_dim, 8, action.len()], 0.0, &mut rng);
        for w in &mut mean.weights {
            w.fill(0.0);
        }
        for (b, &a) in mean.biases.last_mut().unwrap().iter_mut().zip(action) {
            *b = a;
        }
        Policy {
            version: 0,
            norm: nn::RunningNorm::new(obs_dim, 10.0, false),
            mean,
            dist: nn::DiagGaussian::new(action.len(), 0.0),
            squashed: None,
        }
    }

    /// No torque at the upright Pendulum: x* is an exact fixed point, held to the last
    /// step, and nothing is refuted.
    #[test]
    fn a_fixed_point_is_held() {
        let env = envs::make("pendulum").unwrap();
        let policy = constant_policy(env.spec().obs_dim, &[0.0]);
        let hold = equilibrium_hold(env.as_ref(), &policy, &CertifyConfig::default());
        assert!(hold.held && hold.settled, "{hold:?}");
        assert_eq!(hold.steps, CertifyConfig::default().roa_horizon as u64);
        assert_eq!(hold.coordinates, ["theta", "theta_dot"]);
        assert_eq!(refuted_because(&hold, env.spec().dt), None);
    }

    /// Full steering on the car's straight: from x* (on the line, heading along it, at
    /// the target speed) the car turns, its heading error leaves D's ±0.8 rad, and the
    /// check says which coordinate left, when, and that nothing around x* is
    /// certifiable for this controller.
    #[test]
    fn a_controller_that_drives_off_is_refuted() {
        let env = envs::make("car-slice-v8").unwrap();
        let sp = env.spec();
        let steer = sp.action_high[1];
        let policy = constant_policy(sp.obs_dim, &[0.0, steer]);
        let hold = equilibrium_hold(env.as_ref(), &policy, &CertifyConfig::default());
        assert!(!hold.held, "{hold:?}");
        let step = hold.left_domain_at.expect("left D");
        assert!(hold.left_target_at.unwrap() <= step);
        // It runs on past D until the car's own termination (off the road) ends it, and
        // never settles back on the line.
        let ended = hold.terminated_at.expect("the car leaves the road");
        assert!(ended > step, "{hold:?}");
        assert_eq!(hold.steps, ended);
        assert!(!hold.settled, "{hold:?}");
        assert!(hold.max_deviation[0] > 0.8, "{hold:?}");
        assert!(
            hold.exits.iter().any(|e| e.name == sp.state_names[0]),
            "{hold:?}"
        );
        for e in &hold.exits {
            assert!(!(e.low..=e.high).contains(&e.value), "{e:?}");
        }
        let why = refuted_because(&hold, sp.dt).unwrap();
        assert!(why.starts_with("not certifiable here"), "{why}");
        assert!(why.contains(&format!("step {step}")), "{why}");
        assert!(
            why.contains(&format!("ends the episode at step {ended}")),
            "{why}"
        );
    }
}
