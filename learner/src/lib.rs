//! The POLYC learner: PPO with a self-learned Lyapunov critic, as a Zenoh service.
//!
//! What it is for: consuming transition batches from any number of rollout workers,
//! training the policy, the reward value net V^r and the Lyapunov critic V_θ
//! (Algorithm 1 of Chang & Gao, in [`algo`]), and publishing weights after every update
//! and checkpoints every few updates — and carrying the run's lifecycle wherever it runs
//! ([`lifecycle`]: evaluate after every update, stop at solved or the budget, polish the
//! critic on the frozen policy, write the final checkpoint, wait for its certificate,
//! write `summary.json`, publish each phase on `status`).
//!
//! Key design decision: the algorithm ([`algo::Polyc`]) is a plain synchronous struct
//! that knows nothing of Zenoh; the service ([`service::run`]) owns all I/O and runs each
//! update on a blocking thread while it keeps receiving (and validating) the next batch.
//! The losses with hand-derived gradients are pure functions ([`ppo`] for GAE, the shaped
//! advantage, PPO-clip and the value loss; [`algo::Polyc::step_risk`] for the Lyapunov
//! risk) that the update calls and `tests/gradients.rs` checks against finite differences.
//! The learner trains on transitions — never the environment's equations; from the
//! environment it takes dimensions, Δt and the equilibrium observation, and it steps the
//! certifier's counterexample states once under its current policy mean (a counterexample
//! is a bare state; [`algo::Counterexamples`]).
//!
//! The paper's baselines run in the same service behind one [`Agent`]: plain PPO is
//! POLYC with β = 0, and the off-policy learners [`sac`] (Stable-Baselines3's SAC) and
//! [`lac`] (the LAC authors' Lyapunov actor-critic) keep a replay buffer and train on
//! transitions of any policy version; each carries a POLYC learner whose critic V_θ is
//! fitted to its frozen controller in the polish phase, so every run ends with the same
//! kind of certificate.

pub mod agent;
pub mod algo;
pub mod checkpoint;
pub mod cost_to_go;
pub mod fit;
pub mod lac;
pub mod lifecycle;
pub mod ppo;
pub mod sac;
pub mod sequence;
pub mod service;

pub use agent::Agent;
pub use algo::{Counterexamples, Polyc, PolycConfig, Segment, UpdateStats};
pub use cost_to_go::{fit_cost_to_go, CostToGoConfig, CostToGoReport};
pub use fit::{fit_critic, FitCriticConfig, FittedCritic};
pub use lac::{Lac, LacConfig};
pub use lifecycle::RunPlan;
pub use sac::{Sac, SacConfig};
pub use service::{run, Counters, LearnerConfig, LearnerSummary, DEFAULT_COUNTEREXAMPLE_BUFFER};
