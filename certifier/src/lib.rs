//! The certifier: sample-based validation of the Almost Lyapunov conditions
//! (Section IV.C of Chang & Gao) for a checkpoint's controller and critic.
//!
//! What it is for: turning a learned critic V_θ into a stated, checkable claim — a
//! sublevel set {V ≤ c2} inside the certification domain from which the closed loop
//! stays in the set and reaches {V ≤ c1} — published as a certificate JSON that anyone
//! can read, and checked against Monte-Carlo simulation in the same certificate.
//!
//! Key design decision: the certifier never trusts the learner. It rebuilds the policy
//! mean and the critic from the checkpoint, steps the *environment* itself from every
//! grid cell, and derives levels only from what it evaluated; the candidate function is
//! a trait ([`grid::Candidate`]) so other Lyapunov candidates can be checked the same
//! way. What it deliberately is not (yet): a formal verifier — the grid check covers the
//! cell centres, and the certificate lists the assumptions it rests on.

pub mod candidates;
pub mod certificate;
pub mod grid;
pub mod plot;
pub mod sampling;
pub mod service;
pub mod sound;

pub use grid::{certify, Candidate, CertifyConfig, CriticCandidate, Landscape, Method, Mode};
pub use service::{run, CertifierConfig};
