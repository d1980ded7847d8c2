//! The rollout worker: simulates many environments with the current policy and
//! publishes transition batches.
//!
//! What it is for: `polyc actor` processes (any number, on any machine) that fetch the
//! latest weights with a Zenoh `get`, then follow the weights topic, step a batch of
//! environments with actions sampled from the policy, and publish each segment stamped
//! with worker id, sequence number and the policy version that produced it.
//!
//! Key design decision: one segment per policy version. After publishing, a worker
//! waits (up to `max_wait`) for newer weights before collecting again, so data stays
//! on-policy when the learner keeps up, and training never stalls when a worker dies
//! or the learner is slow (the worker simply collects another segment with the weights
//! it has; the learner drops what is too old). The simulation itself ([`rollout`]) and
//! deterministic evaluation ([`eval`]) are plain functions with no Zenoh in them.

pub mod eval;
pub mod rollout;
pub mod service;

pub use eval::{evaluate, EvalReport};
pub use rollout::Rollout;
pub use service::{run, ActorConfig, ActorSummary};
