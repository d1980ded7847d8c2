//! Control environments for polyc: dynamics, reset, reward, and what certification needs.
//!
//! What it is for: rollout workers simulate these, the evaluator replays them and the
//! certifier steps them from arbitrary states. An environment is therefore a *stateless*
//! description ([`Env`]): the state lives in a caller-owned `&mut [f64]`, so "get/set
//! state" is just reading or writing that slice, and one `Env` value serves thousands of
//! parallel copies ([`VecEnv`]) or a million certification cells.
//!
//! Key design decision: each environment also states its certification domain (a box in
//! state coordinates), its equilibrium, and how to map a state to its canonical
//! representative (angles wrapped), because the certificate is a claim about the state
//! space, not about observations.
//!
//! The environments: gymnasium's [`Pendulum`] swing-up, and car path tracking ([`Car`], a
//! kinematic bicycle following a road in Frenet coordinates, on the training road and
//! two unseen ones; [`CarSlice`], the same car on a straight at a fixed target speed,
//! which has the interval extension that certification needs), and a [`Quadrotor`]
//! (Luukkonen's 12-state Newton–Euler model, four rotor speeds) tracking a reference
//! that flies at constant speed and altitude, in error coordinates; it has no interval
//! extension and is certified by sampling. With the `mujoco` feature, gymnasium's
//! MuJoCo Hopper-v5 and Walker2d-v5 too ([`mujoco::Locomotion`], bit-identical to
//! gymnasium's on the same MuJoCo build; certified by sampling). [`make`] builds them by id.
//!
//! What it deliberately is not: a learner-facing API. The learner never sees equations,
//! only the transitions actors send; nothing here is imported by the learner except
//! the [`EnvSpec`] dimensions.

pub mod car;
pub mod interval;
#[cfg(feature = "mujoco")]
pub mod mujoco;
mod pendulum;
pub mod quadrotor;
mod vec_env;

pub use car::{Car, CarSlice, Path, Pose};
pub use pendulum::Pendulum;
pub use quadrotor::Quadrotor;
pub use vec_env::{VecEnv, VecStep};

use interval::Tv;
use rand::RngCore;
use std::sync::Arc;

/// Static facts about an environment.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvSpec {
    pub id: &'static str,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub state_dim: usize,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    /// Simulation step, seconds; the Lie derivative is (V(s') − V(s)) / dt.
    pub dt: f64,
    /// Episodes are truncated after this many steps.
    pub max_episode_steps: u32,
    pub state_names: Vec<&'static str>,
    pub action_names: Vec<&'static str>,
    /// Certification domain D: one `(low, high)` per state coordinate.
    pub domain: Vec<(f64, f64)>,
    /// Per state coordinate: whether it is an angle whose domain interval wraps around
    /// (`low` and `high` are the same point). D is then a cylinder, not a box: a set may
    /// cross `low`/`high` and only the other axes have a boundary.
    pub periodic: Vec<bool>,
    /// Per state coordinate: whether the dynamics itself keeps it inside its domain
    /// interval (the simulator clips it, as Pendulum clips θ̇ to ±8). No trajectory can
    /// leave D across such a face, so a certified set may touch it.
    pub invariant: Vec<bool>,
    /// Lipschitz constant of the state → observation map (Euclidean norms), so a bound
    /// on a function of observations gives one on the same function of states.
    pub observation_lipschitz: f64,
    /// The equilibrium the controller should stabilise, in state coordinates.
    pub equilibrium: Vec<f64>,
    /// Mean evaluation return at which the task counts as solved.
    pub solved_return: f64,
}

/// What a tracking task's evaluation reports: its errors, and the test an episode passes.
#[derive(Clone, Debug, PartialEq)]
pub struct Tracking {
    /// Names of the errors (units in the name), e.g. `lateral_error_m`.
    pub names: Vec<&'static str>,
    /// The test, on the error `names[index]` (its absolute value).
    pub index: usize,
    pub tolerance: f64,
    pub test: TrackingTest,
}

/// When an episode counts as tracking (see [`Tracking`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TrackingTest {
    /// Once the error has been within the tolerance for `capture_steps` steps in a row,
    /// it stays there to the end of an episode that runs to its time limit (the car:
    /// from a start up to 2 m off, it reaches the path and then never strays more than
    /// 0.5 m, through every curve and target-speed change). The capture run keeps a
    /// start inside the tolerance but heading out at 0.4 rad, whose overshoot no
    /// steering can prevent, from counting as a tracking failure. An episode that is
    /// never captured fails.
    StaysWithin { capture_steps: u32 },
    /// The error is within the tolerance at the last `hold_steps` states of an episode
    /// that runs to its time limit (the quadrotor: it converges and stays).
    SettlesWithin { hold_steps: u32 },
}

impl Tracking {
    /// The test in words, for reports.
    pub fn describe(&self) -> String {
        match self.test {
            TrackingTest::StaysWithin { capture_steps } => format!(
                "once |{}| ≤ {} for {capture_steps} steps in a row, it stays so to the end of an episode that runs to its time limit",
                self.names[self.index], self.tolerance
            ),
            TrackingTest::SettlesWithin { hold_steps } => format!(
                "|{}| ≤ {} over the last {hold_steps} steps of an episode that runs to its time limit",
                self.names[self.index], self.tolerance
            ),
        }
    }
}

/// The plane [`Env::world_xy`] positions are in, for pictures.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldFrame {
    /// The axes' labels, horizontal first.
    pub axes: [&'static str; 2],
    /// Draw both axes at the same scale.
    pub equal_scale: bool,
}

/// A control environment. All methods are pure functions of the state they are given.
pub trait Env: Send + Sync {
    fn spec(&self) -> &EnvSpec;
    /// Draws an initial state from the reset distribution.
    fn reset(&self, rng: &mut dyn RngCore, state: &mut [f64]);
    /// Writes the observation of `state`.
    fn observe(&self, state: &[f64], obs: &mut [f32]);
    /// Applies `action` (clipped to the action bounds) for one step, updating `state`
    /// in place; returns the reward, computed as the environment defines it.
    fn step(&self, state: &mut [f64], action: &[f32]) -> f64;
    /// Whether `state` is terminal (episode ends without bootstrap).
    fn terminated(&self, _state: &[f64]) -> bool {
        false
    }
    /// Maps a state to its canonical representative (e.g. wraps angles), in place.
    fn canonicalize(&self, _state: &mut [f64]) {}

    /// Interval extension of [`Env::observe`] (the exact real-valued map, before any
    /// f32 rounding): encloses the observation of every state of the box `state`, with
    /// slopes. Returns false when the environment has none (sound certification is then
    /// unavailable for it).
    fn observe_enclosure(&self, _state: &[Tv], _obs: &mut [Tv]) -> bool {
        false
    }
    /// Interval extension of [`Env::step`]: encloses, with slopes, the exact real-valued
    /// next state of every state of the box `state` under every action of the box
    /// `action` (clips included), in place. Returns false when the environment has none.
    fn step_enclosure(&self, _state: &mut [Tv], _action: &[Tv]) -> bool {
        false
    }
    /// A bound on how far [`Env::step`]'s f64 result can lie from the exact real-valued
    /// step, per next-state coordinate, for canonical states of the domain (the
    /// certifier widens its enclosures by it).
    fn step_rounding(&self) -> f64 {
        f64::INFINITY
    }
    /// A tracking task's errors, named by [`Env::tracking`]: written into `out` (one per
    /// name) for `state`. Nothing for a task that is not tracking (Pendulum).
    fn tracking_errors(&self, _state: &[f64], _out: &mut [f64]) {}
    /// The names of [`Env::tracking_errors`] and what counts as tracking, if this is a
    /// tracking task: what `polyc eval` and the run summary report besides returns.
    fn tracking(&self) -> Option<Tracking> {
        None
    }
    /// Where `state` puts the vehicle in the plane, metres (the car: its Cartesian
    /// position from the path's arc length and lateral offset), for pictures of the
    /// trajectory against [`Env::reference_xy`]; None for a system without one.
    fn world_xy(&self, _state: &[f64]) -> Option<(f64, f64)> {
        None
    }
    /// [`Env::world_xy`] of the state reached after `step` steps of an episode, for a
    /// system whose state does not say where it is on its own (the quadrotor's state is
    /// its error from a reference point that moves on with time).
    fn world_xy_at(&self, state: &[f64], _step: u32) -> Option<(f64, f64)> {
        self.world_xy(state)
    }
    /// What the two coordinates of [`Env::world_xy`] are, and whether a picture should
    /// draw them at equal scales (a map, as the car's).
    fn world_frame(&self) -> WorldFrame {
        WorldFrame {
            axes: ["x (m)", "y (m)"],
            equal_scale: true,
        }
    }
    /// The reference the vehicle should follow, as a polyline in the plane (the car:
    /// its path's centre line); empty without one.
    fn reference_xy(&self) -> Vec<(f64, f64)> {
        Vec::new()
    }
    /// The environment a checkpoint trained on this one is certified on, when not this
    /// one: a sub-system with the same observation and action spaces whose step has an
    /// interval extension (the car is certified on a straight at a fixed target speed,
    /// since its own step depends on the arc length through the path's curvature).
    fn certified_on(&self) -> Option<&'static str> {
        None
    }
    /// What a certificate on this environment is about, in words, when it is a
    /// sub-system of the one trained on (see [`Env::certified_on`]); None otherwise.
    fn certification_scope(&self) -> Option<String> {
        None
    }
    /// Why no certificate of this environment can be sound, when that is so (no interval
    /// extension, and no sub-system to certify instead): heuristic certificates say it,
    /// so a reader does not take their absence of a proof for an oversight.
    fn sound_infeasible_because(&self) -> Option<String> {
        None
    }
    /// The state coordinates that define the equilibrium a certificate is about, which
    /// the certifier checks the controller holds when started there; all of them by
    /// default. A sub-space when the rest is free or no physical coordinate (MuJoCo's
    /// locomotion: the hinge angles of the upright pose, as in the paper, since x walks
    /// on and the solver's warm start is bookkeeping).
    fn equilibrium_coordinates(&self) -> Vec<usize> {
        (0..self.spec().state_dim).collect()
    }
}

/// Whether `env` has the interval extensions sound certification needs (of its
/// observation map and of its step), tried on its equilibrium.
pub fn has_interval_extension(env: &dyn Env) -> bool {
    let sp = env.spec();
    let mut state: Vec<Tv> = sp
        .equilibrium
        .iter()
        .map(|&x| Tv::constant(interval::Iv::point(x), 0))
        .collect();
    let mut obs = vec![Tv::constant(interval::Iv::ZERO, 0); sp.obs_dim];
    let action = vec![Tv::constant(interval::Iv::ZERO, 0); sp.act_dim];
    env.observe_enclosure(&state, &mut obs) && env.step_enclosure(&mut state, &action)
}

/// Refuses to run a policy trained on `trained` on `other` unless their observations and
/// actions agree (dimensions and action bounds), so its networks apply unchanged.
pub fn check_compatible(trained: &dyn Env, other: &dyn Env) -> anyhow::Result<()> {
    let (a, b) = (trained.spec(), other.spec());
    if (a.obs_dim, a.act_dim, &a.action_low, &a.action_high)
        != (b.obs_dim, b.act_dim, &b.action_low, &b.action_high)
    {
        anyhow::bail!(
            "a policy of {} cannot run on {}: {} has {} observations and actions in {:?}..{:?}, {} has {} and {:?}..{:?}",
            a.id, b.id, a.id, a.obs_dim, a.action_low, a.action_high, b.id, b.obs_dim, b.action_low, b.action_high
        );
    }
    Ok(())
}

/// The environment ids `make` knows.
pub const ENV_IDS: &[&str] = &[
    "pendulum",
    "car",
    "car-s-curve",
    "car-lane-change",
    "car-slice-v5",
    "car-slice-v8",
    "car-slice-v11",
    "quadrotor",
    #[cfg(feature = "mujoco")]
    "hopper",
    #[cfg(feature = "mujoco")]
    "walker2d",
];

/// The environments that need MuJoCo, known to [`make`] only in a build with the `mujoco`
/// feature (`cargo build --release --features mujoco`; `envs/mujoco/setup.sh` first).
pub const MUJOCO_ENV_IDS: &[&str] = &["hopper", "walker2d"];

/// Looks an environment up by id.
pub fn make(id: &str) -> anyhow::Result<Arc<dyn Env>> {
    match id {
        "pendulum" => Ok(Arc::new(Pendulum::default())),
        "car" => Ok(Arc::new(Car::training())),
        // Paths the training never sees, with the same dynamics, reset and observation.
        "car-s-curve" => Ok(Arc::new(Car::new("car-s-curve", Path::s_curve()))),
        "car-lane-change" => Ok(Arc::new(Car::new("car-lane-change", Path::lane_change()))),
        // What gets certified: the car on a straight at a fixed target speed.
        "car-slice-v5" => Ok(Arc::new(CarSlice::new("car-slice-v5", 5.0))),
        "car-slice-v8" => Ok(Arc::new(CarSlice::new("car-slice-v8", 8.0))),
        "car-slice-v11" => Ok(Arc::new(CarSlice::new("car-slice-v11", 11.0))),
        "quadrotor" => Ok(Arc::new(Quadrotor::tracking())),
        #[cfg(feature = "mujoco")]
        "hopper" => Ok(Arc::new(mujoco::Locomotion::hopper()?)),
        #[cfg(feature = "mujoco")]
        "walker2d" => Ok(Arc::new(mujoco::Locomotion::walker2d()?)),
        #[cfg(not(feature = "mujoco"))]
        mujoco_id if MUJOCO_ENV_IDS.contains(&mujoco_id) => anyhow::bail!(
            "{mujoco_id:?} is a MuJoCo environment, and this build has no MuJoCo: build with `--features mujoco` (for polyc: `cargo build --release --features mujoco`, after `eval \"$(envs/mujoco/setup.sh)\"`; README, \"MuJoCo environments\")"
        ),
        other => anyhow::bail!(
            "unknown environment {other:?}; known: {}",
            ENV_IDS.join(", ")
        ),
    }
}

#[cfg(test)]
mod tests {
    /// Without the feature, asking for a MuJoCo environment says how to get one.
    #[cfg(not(feature = "mujoco"))]
    #[test]
    fn a_mujoco_id_without_the_feature_says_to_build_with_it() {
        for id in super::MUJOCO_ENV_IDS {
            assert!(!super::ENV_IDS.contains(id));
            let Err(e) = super::make(id) else {
                panic!("{id} made without MuJoCo");
            };
            let msg = e.to_string();
            assert!(
                msg.contains("--features mujoco") && msg.contains(id),
                "{msg}"
            );
        }
    }

    #[cfg(feature = "mujoco")]
    #[test]
    fn the_mujoco_ids_are_registered_with_the_feature() {
        for id in super::MUJOCO_ENV_IDS {
            assert!(super::ENV_IDS.contains(id));
            assert_eq!(super::make(id).unwrap().spec().id, *id);
        }
    }

    #[test]
    fn an_unknown_id_lists_the_known_ones() {
        let Err(e) = super::make("hoper") else {
            panic!("a misspelt id made an environment");
        };
        let msg = e.to_string();
        assert!(
            msg.contains("unknown environment") && msg.contains("pendulum"),
            "{msg}"
        );
    }
}
