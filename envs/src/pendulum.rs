//! Gymnasium `Pendulum-v1`, exactly.

use crate::interval::Tv;
use crate::{Env, EnvSpec};
use rand::{Rng, RngCore};
use std::f64::consts::PI;

/// The inverted pendulum swing-up of gymnasium `Pendulum-v1` (g = 10, m = 1, l = 1,
/// dt = 0.05, max speed 8, max torque 2). State `[θ, θ̇]` with θ = 0 upright; θ is not
/// wrapped in the state (as in gymnasium); observation `[cos θ, sin θ, θ̇]`.
#[derive(Clone, Debug)]
pub struct Pendulum {
    spec: EnvSpec,
    pub g: f64,
    pub m: f64,
    pub l: f64,
    pub max_speed: f64,
    pub max_torque: f64,
}

impl Default for Pendulum {
    fn default() -> Self {
        Self {
            spec: EnvSpec {
                id: "pendulum",
                obs_dim: 3,
                act_dim: 1,
                state_dim: 2,
                action_low: vec![-2.0],
                action_high: vec![2.0],
                dt: 0.05,
                max_episode_steps: 200,
                state_names: vec!["theta", "theta_dot"],
                action_names: vec!["torque"],
                domain: vec![(-PI, PI), (-8.0, 8.0)],
                periodic: vec![true, false],
                // θ̇' = clip(…, −8, 8): the speed never leaves [−8, 8].
                invariant: vec![false, true],
                // (θ, θ̇) ↦ (cos θ, sin θ, θ̇) has Jacobian norm 1.
                observation_lipschitz: 1.0,
                equilibrium: vec![0.0, 0.0],
                solved_return: -200.0,
            },
            g: 10.0,
            m: 1.0,
            l: 1.0,
            max_speed: 8.0,
            max_torque: 2.0,
        }
    }
}

/// Wraps an angle to [−π, π), as gymnasium's `angle_normalize`.
pub fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&self, rng: &mut dyn RngCore, state: &mut [f64]) {
        state[0] = rng.gen_range(-PI..PI);
        state[1] = rng.gen_range(-1.0..1.0);
    }

    fn observe(&self, state: &[f64], obs: &mut [f32]) {
        let (s, c) = state[0].sin_cos();
        obs[0] = c as f32;
        obs[1] = s as f32;
        obs[2] = state[1] as f32;
    }

    fn step(&self, state: &mut [f64], action: &[f32]) -> f64 {
        let (th, thdot) = (state[0], state[1]);
        let u = (action[0] as f64).clamp(-self.max_torque, self.max_torque);
        let dt = self.spec.dt;
        let cost = angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001 * u * u;
        let new_thdot = (thdot
            + (3.0 * self.g / (2.0 * self.l) * th.sin() + 3.0 / (self.m * self.l * self.l) * u)
                * dt)
            .clamp(-self.max_speed, self.max_speed);
        state[0] = th + new_thdot * dt;
        state[1] = new_thdot;
        -cost
    }

    fn canonicalize(&self, state: &mut [f64]) {
        state[0] = angle_normalize(state[0]);
    }

    fn observe_enclosure(&self, state: &[Tv], obs: &mut [Tv]) -> bool {
        obs[0] = state[0].cos();
        obs[1] = state[0].sin();
        obs[2] = state[1];
        true
    }

    /// The same formula as [`Pendulum::step`], in interval arithmetic with slopes.
    fn step_enclosure(&self, state: &mut [Tv], action: &[Tv]) -> bool {
        let (th, thdot) = (state[0], state[1]);
        let u = action[0].clamp(-self.max_torque, self.max_torque);
        let dt = self.spec.dt;
        let gravity = th.sin().scale(3.0 * self.g / (2.0 * self.l));
        let torque = u.scale(3.0 / (self.m * self.l * self.l));
        let new_thdot = thdot
            .add(gravity.add(torque).scale(dt))
            .clamp(-self.max_speed, self.max_speed);
        state[0] = th.add(new_thdot.scale(dt));
        state[1] = new_thdot;
        true
    }

    /// Each coordinate of `step` is a handful of f64 operations on numbers below 25 in
    /// magnitude (|θ| ≤ 2π for canonical states): seven roundings of at most 2⁻⁵³·25
    /// each plus libm's sin (below 1 ulp), far below 1e-13.
    fn step_rounding(&self) -> f64 {
        1e-13
    }
}

#[cfg(test)]
mod enclosure_tests {
    use super::*;
    use crate::interval::Iv;
    use rand::{Rng, SeedableRng};

    /// Dense samples of boxes (clips active or not) always lie inside the step's
    /// enclosure and its mean-value form.
    #[test]
    fn step_enclosure_holds_every_sampled_state() {
        let p = Pendulum::default();
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for _ in 0..500 {
            let th0 = rng.gen_range(-4.0..4.0);
            let w0 = rng.gen_range(-9.0..9.0);
            let (wt, ww) = (rng.gen_range(0.0..0.5), rng.gen_range(0.0..2.0));
            let (lo, hi) = ([th0, w0], [th0 + wt, w0 + ww]);
            let a0 = rng.gen_range(-3.0..3.0);
            let u = Tv::constant(Iv::new(a0, a0 + 0.3), 2);
            let mut x = Tv::box_coordinates(&lo, &hi);
            assert!(p.step_enclosure(&mut x, &[u]));
            for _ in 0..200 {
                let s = [rng.gen_range(lo[0]..=hi[0]), rng.gen_range(lo[1]..=hi[1])];
                let a = rng.gen_range(a0..=a0 + 0.3) as f32;
                if !(a0..=a0 + 0.3).contains(&(a as f64)) {
                    continue;
                }
                let mut n = s;
                p.step(&mut n, &[a]);
                for k in 0..2 {
                    assert!(
                        x[k].v.widen(p.step_rounding()).contains(n[k]),
                        "{k}: {n:?} {x:?}"
                    );
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values computed with gymnasium 1.x `Pendulum-v1` semantics by hand:
    /// from θ = 1, θ̇ = 0.5 with u = 1.5.
    #[test]
    fn one_step_matches_gymnasium_formula() {
        let p = Pendulum::default();
        let mut s = [1.0, 0.5];
        let r = p.step(&mut s, &[1.5]);
        let cost = 1.0 + 0.1 * 0.25 + 0.001 * 2.25;
        assert!((r + cost).abs() < 1e-12);
        let thdot = 0.5 + (15.0 * 1.0f64.sin() + 3.0 * 1.5) * 0.05;
        assert!((s[1] - thdot).abs() < 1e-12);
        assert!((s[0] - (1.0 + thdot * 0.05)).abs() < 1e-12);
    }

    #[test]
    fn torque_and_speed_are_clipped() {
        let p = Pendulum::default();
        let mut a = [0.0, 0.0];
        let mut b = [0.0, 0.0];
        p.step(&mut a, &[2.0]);
        p.step(&mut b, &[50.0]);
        assert_eq!(a, b);
        let mut s = [0.0, 7.99];
        p.step(&mut s, &[2.0]);
        assert_eq!(s[1], 8.0);
    }

    #[test]
    fn reward_uses_wrapped_angle_and_state_is_not_wrapped() {
        let p = Pendulum::default();
        let mut s = [2.0 * PI + 0.1, 0.0];
        let r = p.step(&mut s, &[0.0]);
        assert!((r + 0.01).abs() < 1e-9, "{r}");
        assert!(s[0] > 2.0 * PI);
        let mut c = s;
        p.canonicalize(&mut c);
        assert!((-PI..PI).contains(&c[0]));
    }

    #[test]
    fn upright_is_an_equilibrium_and_observation_is_cos_sin_speed() {
        let p = Pendulum::default();
        let mut s = [0.0, 0.0];
        assert_eq!(p.step(&mut s, &[0.0]), 0.0);
        assert_eq!(s, [0.0, 0.0]);
        let mut o = [0.0f32; 3];
        p.observe(&[PI / 2.0, -3.0], &mut o);
        assert!(o[0].abs() < 1e-6 && (o[1] - 1.0).abs() < 1e-6 && o[2] == -3.0);
    }

    #[test]
    fn reset_distribution_bounds() {
        let p = Pendulum::default();
        let mut rng = rand::rngs::mock::StepRng::new(0, 1 << 60);
        let mut s = [0.0; 2];
        for _ in 0..100 {
            p.reset(&mut rng, &mut s);
            assert!((-PI..PI).contains(&s[0]) && (-1.0..1.0).contains(&s[1]));
        }
    }
}
