//! The polyc wire protocol: key expressions, message types and their codec.
//!
//! What it is for: every process of a polyc run (rollout workers, learner, certifier,
//! dashboards) agrees on what is published where and how it is encoded, and nothing
//! else. It holds no maths: it does not know what an MLP computes, only how many numbers
//! one has and that they are finite.
//!
//! Key design decision: hot-path messages (transitions, weights, checkpoints) are
//! [postcard] behind a 12-byte [`Header`] (magic, protocol version, message kind, CRC-32
//! of the body), and
//! every decoder validates lengths, dimensions and finiteness *before* a message reaches
//! training, returning a [`DecodeError`] that names what was wrong. Messages meant for
//! people and dashboards (certificates, metrics) are JSON with Zenoh encoding
//! `application/json`, so any Zenoh client — or a browser through the REST plugin —
//! reads them without our code. (Bincode was the original choice; its maintainers ended
//! the crate and its last release is a `compile_error!`, so postcard it is.)
//!
//! What it deliberately is not: a transport. [`net`] only builds Zenoh sessions from
//! endpoints; publishing and subscribing belong to the roles.

pub mod codec;
pub mod failpoint;
pub mod keys;
pub mod messages;
#[cfg(feature = "net")]
pub mod net;
pub mod status;

pub use codec::{
    decode, encode, DecodeError, Header, MessageKind, MAGIC, MAX_MESSAGE_BYTES, PROTOCOL_VERSION,
};
pub use messages::{
    Checkpoint, MlpWeights, Normalizer, OffPolicyState, OptimizerState, PolicyWeights,
    SquashedHead, TransitionBatch,
};
