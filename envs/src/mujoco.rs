//! Gymnasium's MuJoCo locomotion tasks `Hopper-v5` and `Walker2d-v5`, exactly, on MuJoCo
//! 3.17.0 (the `mujoco` feature; `envs/mujoco/setup.sh` installs the library).
//!
//! What it is for: training polyc's controllers on the legged robots that continuous-control
//! results are usually reported on, with gymnasium's model files, dynamics, reward, health
//! rule, reset and time limit, so a return here means what it means there.
//!
//! Key design decision: the polyc state is `qpos ⊕ qvel ⊕ qacc_warmstart`. [`Env`] is
//! stateless, and one MuJoCo step is not a function of qpos and qvel alone: the constraint
//! solver starts from `qacc_warmstart`, the accelerations of the step before, and another
//! start moves its result by about 1e-16 per step, which the contacts amplify until the
//! trajectory parts from gymnasium's. With the warm start carried, the state is all that
//! `mj_step` reads for these models (no actuator activations, no time-dependent terms, no
//! mocap bodies, plugins or history), and each step is bit-identical to gymnasium's on the
//! same MuJoCo build (`envs/tests/mujoco_golden.rs`). A reset's warm start is zero, as
//! gymnasium's `mj_resetData` leaves it. The scratch `MjData` comes from a pool: a step
//! takes one (or makes one), overwrites every input it reads, steps, copies the state back
//! and returns it, so the environment is `Send + Sync` and any number of threads step it.
//!
//! What each task is, after gymnasium 1.4.0's `hopper_v5.py` and `walker2d_v5.py` with
//! their defaults:
//! - one step is `frame_skip` = 4 MuJoCo steps of 0.002 s (RK4), so dt = 0.008 s; the
//!   action is the motors' controls in [−1, 1] (gear 200 on the hopper, 100 on the walker);
//! - the observation is qpos without the x position (`exclude_current_positions_from_
//!   observation`) followed by qvel clipped to ±10;
//! - the reward is `forward_reward_weight`·Δx/dt + `healthy_reward`·[healthy after the
//!   step] − `ctrl_cost_weight`·‖a‖², weights 1, 1 and 1e-3; the x position before the step
//!   is the state's first coordinate, so the step needs nothing else. The control cost is
//!   computed in f32, as numpy computes it for the float32 actions of gymnasium's action
//!   space;
//! - healthy means z and the torso angle strictly inside their ranges (hopper: z > 0.7,
//!   |angle| < 0.2; walker: 0.8 < z < 2, |angle| < 1) and, on the hopper only, every
//!   coordinate of qpos[2..] ⊕ qvel strictly inside ±100; an unhealthy state terminates
//!   the episode (`terminate_when_unhealthy`);
//! - a reset adds U(±0.005) (`reset_noise_scale`) to every coordinate of the model's
//!   reference pose `qpos0` and of a zero qvel;
//! - episodes last at most 1000 steps: `max_episode_steps`, which [`crate::VecEnv`]
//!   truncates at, as gymnasium's `TimeLimit` wrapper does.
//!
//! One difference, by the [`Env`] contract: the step clips the action to [−1, 1] before
//! it prices it. Gymnasium prices the action as given and lets MuJoCo clamp the control,
//! so the two agree for every action inside the bounds, the only ones the golden tests use.
//!
//! What it deliberately is not: certifiable soundly. A contact simulator's step has no
//! interval extension here ([`Env::sound_infeasible_because`]), so certificates of these
//! tasks are the heuristic sampling check.
//!
//! The model files are gymnasium's, vendored in `envs/mujoco/` (MIT licence, OpenAI and
//! the Farama Foundation: `envs/mujoco/LICENSE-gymnasium`); MuJoCo itself (Apache-2.0) is
//! linked, not vendored.

use crate::{Env, EnvSpec};
use anyhow::Context;
use mujoco_rs::mujoco_c::{mjVERSION_HEADER, mj_version};
use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, RngCore};
use std::sync::{Arc, Mutex};

/// Gymnasium 1.4.0's `hopper.xml` (Hopper-v5's default model).
const HOPPER_XML: &str = include_str!("../mujoco/hopper.xml");
/// Gymnasium 1.4.0's `walker2d_v5.xml` (Walker2d-v5's default model).
const WALKER2D_XML: &str = include_str!("../mujoco/walker2d_v5.xml");

/// MuJoCo steps per environment step (gymnasium's `frame_skip`).
pub const FRAME_SKIP: usize = 4;
/// Where the velocities are clipped in the observation (gymnasium's `_get_obs`).
const OBSERVED_VELOCITY_LIMIT: f64 = 10.0;

/// When a locomotion state is healthy (gymnasium's `is_healthy`); every range is open.
#[derive(Clone, Debug, PartialEq)]
pub struct HealthyRanges {
    /// The torso's height, qpos[1] (`healthy_z_range`).
    pub z: (f64, f64),
    /// The torso's angle, qpos[2] (`healthy_angle_range`).
    pub angle: (f64, f64),
    /// Every coordinate of qpos[2..] ⊕ qvel (`healthy_state_range`; the hopper's only).
    pub state: Option<(f64, f64)>,
}

impl HealthyRanges {
    /// Whether the state (qpos ⊕ qvel ⊕ …) is healthy.
    pub fn contain(&self, qpos: &[f64], qvel: &[f64]) -> bool {
        let inside = |x: f64, (lo, hi): (f64, f64)| lo < x && x < hi;
        inside(qpos[1], self.z)
            && inside(qpos[2], self.angle)
            && self
                .state
                .is_none_or(|range| qpos[2..].iter().chain(qvel).all(|&x| inside(x, range)))
    }
}

/// A planar legged robot of gymnasium's MuJoCo suite: Hopper-v5 ([`Locomotion::hopper`])
/// or Walker2d-v5 ([`Locomotion::walker2d`]). State `qpos ⊕ qvel ⊕ qacc_warmstart` (see
/// the module's documentation), observation `qpos[1..] ⊕ clip(qvel, ±10)`.
pub struct Locomotion {
    spec: EnvSpec,
    model: Arc<MjModel>,
    /// Scratch data not in use by any step; a step that finds none makes one.
    idle_data: Mutex<Vec<MjData<Arc<MjModel>>>>,
    nq: usize,
    nv: usize,
    /// One environment step, s: the model's timestep times [`FRAME_SKIP`], computed as
    /// gymnasium computes its `dt`.
    dt: f64,
    pub forward_reward_weight: f64,
    pub ctrl_cost_weight: f64,
    pub healthy_reward: f64,
    pub terminate_when_unhealthy: bool,
    pub healthy: HealthyRanges,
    pub reset_noise_scale: f64,
}

/// What distinguishes one task from the other.
struct Task {
    id: &'static str,
    xml: &'static str,
    /// The names of qpos and qvel (joint names of the model file, then their velocities).
    qpos_names: &'static [&'static str],
    qvel_names: &'static [&'static str],
    warmstart_names: &'static [&'static str],
    action_names: &'static [&'static str],
    healthy: HealthyRanges,
    solved_return: f64,
}

impl Locomotion {
    /// Gymnasium's `Hopper-v5` with its defaults: 6 joints (x, z, the torso's angle, thigh,
    /// leg and foot hinges), 3 motors, 18 state coordinates, 11 observations.
    pub fn hopper() -> anyhow::Result<Self> {
        Self::new(Task {
            id: "hopper",
            xml: HOPPER_XML,
            qpos_names: &[
                "rootx",
                "rootz",
                "rooty",
                "thigh_joint",
                "leg_joint",
                "foot_joint",
            ],
            qvel_names: &[
                "rootx_vel",
                "rootz_vel",
                "rooty_vel",
                "thigh_joint_vel",
                "leg_joint_vel",
                "foot_joint_vel",
            ],
            warmstart_names: &[
                "rootx_qacc_warmstart",
                "rootz_qacc_warmstart",
                "rooty_qacc_warmstart",
                "thigh_joint_qacc_warmstart",
                "leg_joint_qacc_warmstart",
                "foot_joint_qacc_warmstart",
            ],
            action_names: &["thigh_torque", "leg_torque", "foot_torque"],
            healthy: HealthyRanges {
                z: (0.7, f64::INFINITY),
                angle: (-0.2, 0.2),
                state: Some((-100.0, 100.0)),
            },
            // Gymnasium's reward_threshold for Hopper-v5.
            solved_return: 3800.0,
        })
    }

    /// Gymnasium's `Walker2d-v5` with its defaults: 9 joints (x, z, the torso's angle, and
    /// thigh, leg and foot hinges of the right and the left leg), 6 motors, 27 state
    /// coordinates, 17 observations.
    pub fn walker2d() -> anyhow::Result<Self> {
        Self::new(Task {
            id: "walker2d",
            xml: WALKER2D_XML,
            qpos_names: &[
                "rootx",
                "rootz",
                "rooty",
                "thigh_joint",
                "leg_joint",
                "foot_joint",
                "thigh_left_joint",
                "leg_left_joint",
                "foot_left_joint",
            ],
            qvel_names: &[
                "rootx_vel",
                "rootz_vel",
                "rooty_vel",
                "thigh_joint_vel",
                "leg_joint_vel",
                "foot_joint_vel",
                "thigh_left_joint_vel",
                "leg_left_joint_vel",
                "foot_left_joint_vel",
            ],
            warmstart_names: &[
                "rootx_qacc_warmstart",
                "rootz_qacc_warmstart",
                "rooty_qacc_warmstart",
                "thigh_joint_qacc_warmstart",
                "leg_joint_qacc_warmstart",
                "foot_joint_qacc_warmstart",
                "thigh_left_joint_qacc_warmstart",
                "leg_left_joint_qacc_warmstart",
                "foot_left_joint_qacc_warmstart",
            ],
            action_names: &[
                "thigh_torque",
                "leg_torque",
                "foot_torque",
                "thigh_left_torque",
                "leg_left_torque",
                "foot_left_torque",
            ],
            healthy: HealthyRanges {
                z: (0.8, 2.0),
                angle: (-1.0, 1.0),
                state: None,
            },
            // Gymnasium registers no threshold for Walker2d-v5; 3000 is a placeholder of
            // the order PPO baselines reach, until polyc's own runs set one.
            solved_return: 3000.0,
        })
    }

    fn new(task: Task) -> anyhow::Result<Self> {
        // SAFETY: mj_version only reads a constant of the loaded library.
        let linked = unsafe { mj_version() } as u32;
        anyhow::ensure!(
            linked == mjVERSION_HEADER,
            "{}: the MuJoCo library loaded is version {linked}, but mujoco-rs was built for {mjVERSION_HEADER} (3.17.0); run envs/mujoco/setup.sh and build with the MUJOCO_DYNAMIC_LINK_DIR it prints",
            task.id
        );
        let model = MjModel::from_xml_string(task.xml)
            .with_context(|| format!("{}: MuJoCo could not load the vendored model", task.id))?;
        let m = model.ffi();
        let (nq, nv, nu) = (m.nq as usize, m.nv as usize, m.nu as usize);
        anyhow::ensure!(
            (nq, nv, nu, m.na)
                == (
                    task.qpos_names.len(),
                    task.qvel_names.len(),
                    task.action_names.len(),
                    0
                ),
            "{}: the model has nq {nq}, nv {nv}, nu {nu}, na {}, not the {} joints and {} motors its state is laid out for",
            task.id,
            m.na,
            task.qpos_names.len(),
            task.action_names.len()
        );
        let dt = m.opt.timestep * FRAME_SKIP as f64;
        let qpos0 = model.qpos0().to_vec();
        let state_dim = nq + 2 * nv;
        let mut state_names = task.qpos_names.to_vec();
        state_names.extend(task.qvel_names);
        state_names.extend(task.warmstart_names);
        // The equilibrium: the upright pose at rest, the model's reference pose (gymnasium's
        // init_qpos, which resets scatter around): every hinge at 0, so the torso upright
        // and the legs straight, the torso at z = 1.25 m (the feet 4 cm above the floor:
        // standing, the body settles a little lower), x = 0 — though x is free, since the
        // task walks forward and x enters neither the observation nor the health test.
        let mut equilibrium = qpos0.clone();
        equilibrium.extend(std::iter::repeat_n(0.0, 2 * nv));
        // The domain D: the states near that pose, where the Lyapunov critic's claims are
        // about and where uniform starts are drawn. ±0.5 m of x (it changes nothing but
        // the bookkeeping of the forward reward), ±0.1 m of z, ±0.2 rad of every hinge
        // (the hopper's healthy torso range; the hip and knee at 0 sit at their joint
        // limits, whose soft constraints push a positive angle back), ±1 m/s or rad/s of
        // every velocity. The warm start is no physical coordinate: any value gives the
        // same step up to the solver's tolerance, so its interval is a nominal ±1e-6
        // around the zero of a reset.
        let mut domain: Vec<(f64, f64)> = qpos0
            .iter()
            .enumerate()
            .map(|(k, &q)| {
                let half_width = match k {
                    0 => 0.5,
                    1 => 0.1,
                    _ => 0.2,
                };
                (q - half_width, q + half_width)
            })
            .collect();
        domain.extend(std::iter::repeat_n((-1.0, 1.0), nv));
        domain.extend(std::iter::repeat_n((-1e-6, 1e-6), nv));
        let spec = EnvSpec {
            id: task.id,
            obs_dim: nq - 1 + nv,
            act_dim: nu,
            state_dim,
            action_low: vec![-1.0; nu],
            action_high: vec![1.0; nu],
            dt,
            max_episode_steps: 1000,
            state_names,
            action_names: task.action_names.to_vec(),
            domain,
            periodic: vec![false; state_dim],
            invariant: vec![false; state_dim],
            // Dropping x and clipping the velocities: a projection and a clip, 1-Lipschitz.
            observation_lipschitz: 1.0,
            equilibrium,
            solved_return: task.solved_return,
        };
        Ok(Self {
            spec,
            model: Arc::new(model),
            idle_data: Mutex::new(Vec::new()),
            nq,
            nv,
            dt,
            forward_reward_weight: 1.0,
            ctrl_cost_weight: 1e-3,
            healthy_reward: 1.0,
            terminate_when_unhealthy: true,
            healthy: task.healthy,
            reset_noise_scale: 5e-3,
        })
    }

    /// Whether `state` is healthy (gymnasium's `is_healthy`).
    pub fn is_healthy(&self, state: &[f64]) -> bool {
        let (qpos, rest) = state.split_at(self.nq);
        self.healthy.contain(qpos, &rest[..self.nv])
    }

    /// Advances `state` by [`FRAME_SKIP`] MuJoCo steps under the controls `ctrl`.
    fn simulate(&self, state: &mut [f64], ctrl: &[f64]) {
        let (nq, nv) = (self.nq, self.nv);
        let idle = self
            .idle_data
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .pop();
        let mut data = idle.unwrap_or_else(|| MjData::new(self.model.clone()));
        data.qpos_mut().copy_from_slice(&state[..nq]);
        data.qvel_mut().copy_from_slice(&state[nq..nq + nv]);
        data.qacc_warmstart_mut()
            .copy_from_slice(&state[nq + nv..nq + 2 * nv]);
        data.ctrl_mut().copy_from_slice(ctrl);
        for _ in 0..FRAME_SKIP {
            data.step();
        }
        state[..nq].copy_from_slice(data.qpos());
        state[nq..nq + nv].copy_from_slice(data.qvel());
        state[nq + nv..nq + 2 * nv].copy_from_slice(data.qacc_warmstart());
        self.idle_data
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(data);
    }
}

impl Env for Locomotion {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&self, rng: &mut dyn RngCore, state: &mut [f64]) {
        let (nq, nv, s) = (self.nq, self.nv, self.reset_noise_scale);
        for (x, &q0) in state[..nq].iter_mut().zip(self.model.qpos0()) {
            *x = q0 + rng.gen_range(-s..s);
        }
        for v in &mut state[nq..nq + nv] {
            *v = rng.gen_range(-s..s);
        }
        state[nq + nv..nq + 2 * nv].fill(0.0);
    }

    fn observe(&self, state: &[f64], obs: &mut [f32]) {
        let (nq, nv) = (self.nq, self.nv);
        for (o, &q) in obs.iter_mut().zip(&state[1..nq]) {
            *o = q as f32;
        }
        for (o, &v) in obs[nq - 1..].iter_mut().zip(&state[nq..nq + nv]) {
            *o = v.clamp(-OBSERVED_VELOCITY_LIMIT, OBSERVED_VELOCITY_LIMIT) as f32;
        }
    }

    fn step(&self, state: &mut [f64], action: &[f32]) -> f64 {
        let action: Vec<f32> = action.iter().map(|a| a.clamp(-1.0, 1.0)).collect();
        let ctrl: Vec<f64> = action.iter().map(|&a| a as f64).collect();
        let x_before = state[0];
        self.simulate(state, &ctrl);
        let x_velocity = (state[0] - x_before) / self.dt;
        let forward_reward = self.forward_reward_weight * x_velocity;
        let healthy_reward = if self.is_healthy(state) {
            self.healthy_reward
        } else {
            0.0
        };
        // numpy's `ctrl_cost_weight * np.sum(np.square(action))` on a float32 action: the
        // squares, their sum (in order: fewer than 8 terms) and the product all in f32.
        let ctrl_cost = self.ctrl_cost_weight as f32 * action.iter().map(|a| a * a).sum::<f32>();
        forward_reward + healthy_reward - ctrl_cost as f64
    }

    fn terminated(&self, state: &[f64]) -> bool {
        self.terminate_when_unhealthy && !self.is_healthy(state)
    }

    /// The hinge angles (qpos from `rooty` on: the torso's pitch and every joint): the
    /// joint-angle sub-space of the upright pose the paper's critic stabilises.
    fn equilibrium_coordinates(&self) -> Vec<usize> {
        (2..self.nq).collect()
    }

    fn sound_infeasible_because(&self) -> Option<String> {
        Some(format!(
            "{} is a MuJoCo contact simulation (soft contacts, joint limits and an iterative constraint solver, 4 RK4 steps per step): its step has no interval extension, and its {} state coordinates are far beyond what a paving can cover at a useful resolution",
            self.spec.id, self.spec.state_dim
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    fn both() -> [Locomotion; 2] {
        [
            Locomotion::hopper().unwrap(),
            Locomotion::walker2d().unwrap(),
        ]
    }

    /// The health rule's edges: open ranges, the hopper's state range, none on the walker.
    #[test]
    fn health_ranges_are_open_and_the_state_range_is_the_hoppers_only() {
        let [hopper, walker] = both();
        let upright = |env: &Locomotion| env.spec().equilibrium.clone();
        for env in [&hopper, &walker] {
            assert!(env.is_healthy(&upright(env)), "{}", env.spec().id);
            assert!(!env.terminated(&upright(env)));
            let (z_lo, _) = env.healthy.z;
            let (a_lo, a_hi) = env.healthy.angle;
            for (k, x, healthy) in [
                (1, z_lo, false),
                (1, z_lo + 1e-9, true),
                (2, a_hi, false),
                (2, a_lo, false),
                (2, a_hi - 1e-9, true),
                (2, f64::NAN, false),
            ] {
                let mut s = upright(env);
                s[k] = x;
                assert_eq!(env.is_healthy(&s), healthy, "{} {k} {x}", env.spec().id);
                assert_eq!(env.terminated(&s), !healthy);
            }
        }
        let mut s = upright(&walker);
        s[1] = 2.0;
        assert!(!walker.is_healthy(&s), "the walker's z must stay below 2");
        // A thigh velocity of 100: unhealthy on the hopper, not on the walker.
        let mut s = upright(&hopper);
        s[hopper.nq + 3] = 100.0;
        assert!(!hopper.is_healthy(&s));
        let mut s = upright(&walker);
        s[walker.nq + 3] = 100.0;
        assert!(walker.is_healthy(&s));
        // The warm start is no part of the health test.
        let mut s = upright(&hopper);
        s[hopper.nq + hopper.nv] = 1e6;
        assert!(hopper.is_healthy(&s));
    }

    /// The step is a function of the state and the action alone: the pooled scratch data
    /// carries nothing from one step to the next, and threads may step at once.
    #[test]
    fn a_step_depends_on_its_state_and_action_only() {
        for env in both() {
            let mut rng = StdRng::seed_from_u64(3);
            let mut start = vec![0.0; env.spec().state_dim];
            env.reset(&mut rng, &mut start);
            let action: Vec<f32> = (0..env.spec().act_dim)
                .map(|i| 0.3 - 0.2 * i as f32)
                .collect();
            let mut first = start.clone();
            let r1 = env.step(&mut first, &action);
            // Other states, other actions, on the same pool, from two threads.
            std::thread::scope(|scope| {
                for t in 0..2 {
                    let env = &env;
                    scope.spawn(move || {
                        let mut s = env.spec().equilibrium.clone();
                        for _ in 0..50 {
                            env.step(&mut s, &vec![0.9 - t as f32; env.spec().act_dim]);
                        }
                    });
                }
            });
            let mut again = start.clone();
            let r2 = env.step(&mut again, &action);
            assert_eq!(first, again, "{}", env.spec().id);
            assert_eq!(r1.to_bits(), r2.to_bits());
            assert_ne!(first, start, "the step moved nothing");
        }
    }

    /// Resets scatter ±0.005 around the reference pose with a zero warm start; the
    /// observation drops x and clips the velocities at ±10.
    #[test]
    fn resets_and_observations_are_gymnasiums() {
        for env in both() {
            let sp = env.spec().clone();
            let (nq, nv) = (env.nq, env.nv);
            let mut rng = StdRng::seed_from_u64(9);
            let mut s = vec![f64::NAN; sp.state_dim];
            for _ in 0..100 {
                env.reset(&mut rng, &mut s);
                for (k, (&x, &e)) in s.iter().zip(&sp.equilibrium).enumerate() {
                    let bound = if k < nq + nv { 5e-3 } else { 0.0 };
                    assert!((x - e).abs() <= bound, "{} {k}: {x}", sp.id);
                }
                assert!(env.is_healthy(&s));
            }
            s[nq] = 12.0;
            s[nq + 1] = -30.0;
            let mut obs = vec![0.0f32; sp.obs_dim];
            env.observe(&s, &mut obs);
            assert_eq!(
                obs[..nq - 1],
                s[1..nq].iter().map(|&x| x as f32).collect::<Vec<_>>()[..]
            );
            assert_eq!((obs[nq - 1], obs[nq]), (10.0, -10.0));
            assert_eq!(obs.len(), nq - 1 + nv);
        }
    }

    /// Under zero torque the upright body topples: the episode terminates within the time
    /// limit, every healthy step earns the healthy reward on top of the forward reward, and
    /// the terminal step earns none.
    #[test]
    fn zero_torque_topples_and_terminates() {
        for env in both() {
            let sp = env.spec().clone();
            let mut s = sp.equilibrium.clone();
            s[2] = 0.05; // a lean, so the fall has a side
            let zero = vec![0.0f32; sp.act_dim];
            let mut steps = 0;
            while steps < sp.max_episode_steps && !env.terminated(&s) {
                let x = s[0];
                let reward = env.step(&mut s, &zero);
                steps += 1;
                let forward = (s[0] - x) / sp.dt;
                let healthy = if env.terminated(&s) { 0.0 } else { 1.0 };
                assert_eq!(reward, forward + healthy, "{} step {steps}", sp.id);
            }
            assert!(
                env.terminated(&s),
                "{}: still standing after {steps} steps",
                sp.id
            );
            assert!(steps > 10, "{}: fell at once ({steps} steps)", sp.id);
            eprintln!(
                "{}: toppled after {steps} steps (angle {:.3}, z {:.3})",
                sp.id, s[2], s[1]
            );
        }
    }

    /// Actions outside [−1, 1] act, and are priced, as the nearest bound.
    #[test]
    fn actions_are_clipped_before_they_act_and_are_priced() {
        for env in both() {
            let sp = env.spec().clone();
            let (mut a, mut b) = (sp.equilibrium.clone(), sp.equilibrium.clone());
            let wild: Vec<f32> = (0..sp.act_dim)
                .map(|i| if i % 2 == 0 { 7.0 } else { -3.0 })
                .collect();
            let bound: Vec<f32> = wild.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
            assert_eq!(
                env.step(&mut a, &wild).to_bits(),
                env.step(&mut b, &bound).to_bits()
            );
            assert_eq!(a, b);
        }
    }

    #[test]
    fn the_spec_names_every_coordinate_and_says_why_no_sound_certificate() {
        for env in both() {
            let sp = env.spec();
            assert_eq!(sp.state_names.len(), sp.state_dim);
            assert_eq!(sp.state_dim, env.nq + 2 * env.nv);
            assert_eq!(sp.dt, 0.008);
            assert!(!crate::has_interval_extension(&env));
            let why = env.sound_infeasible_because().unwrap();
            assert!(why.contains("interval extension"), "{why}");
            for (k, &(lo, hi)) in sp.domain.iter().enumerate() {
                assert!(
                    lo < sp.equilibrium[k] && sp.equilibrium[k] < hi,
                    "{} {k}",
                    sp.id
                );
            }
        }
    }
}
