//! The certifier: sound verification that a sublevel set of a checkpoint's critic is a
//! region of attraction of its controller, and, labelled heuristic, the paper's
//! sample-based validation of the Almost Lyapunov conditions (Section IV.C of Chang &
//! Gao).
//!
//! What it is for: turning a learned critic V_θ into a stated, checkable claim — a
//! sublevel set {V ≤ c2} inside the certification domain from which the closed loop
//! stays in the set and reaches {V ≤ c1} — published as a certificate JSON that anyone
//! can read, and checked against Monte-Carlo simulation in the same certificate.
//!
//! Key design decision: the certifier never trusts the learner. It rebuilds the policy
//! mean and the critic from the checkpoint, steps the *environment* itself from every
//! grid cell, and derives levels only from what it evaluated; the candidate function is
//! a trait ([`Candidate`]) so other Lyapunov candidates can be checked the same way.
//! Two kinds of evidence, never confused: `soundness: "sound"` certificates are proofs
//! over the whole continuum of the set they name (interval arithmetic with outward
//! rounding, [`sound`]); `almost` and `strict` check cell centres or samples and say
//! `soundness: "heuristic"`. Every certificate states its claim and its assumptions.
//!
//! Modules, each depending only on those above it:
//! - [`config`] (how to certify), [`domain`] (facts about D), [`candidates`],
//!   [`closed_loop`] (the policy mean stepped through the simulator), [`cells`] (grid
//!   cells and V, L V at their centres), [`landscape`], [`certificate`] (assembling a
//!   certificate, shared by every method);
//! - [`sampling`] (the sampling method), [`grid`] (the grid method and [`certify`], the
//!   entry point of every method);
//! - [`sound`] (the proof: interval enclosures, branch-and-bound, local stability,
//!   fixed points, topology), beside the heuristic methods;
//! - [`checkpoint`] (certify a checkpoint), [`plot`] (pictures), [`service`] (the
//!   certifier process).

pub mod candidates;
pub mod cells;
pub mod certificate;
pub mod checkpoint;
pub mod closed_loop;
pub mod config;
pub mod domain;
pub mod grid;
pub mod landscape;
pub mod plot;
pub mod sampling;
pub mod service;
pub mod sound;

pub use candidates::{Candidate, CriticCandidate};
pub use certificate::rfc3339_now;
pub use closed_loop::{closed_loop_step, empirical_roa};
pub use config::{CertifyConfig, Method, Mode};
pub use grid::certify;
pub use landscape::{Landscape, LandscapeKind};
pub use service::{run, CertifierConfig};
