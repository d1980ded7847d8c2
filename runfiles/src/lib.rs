//! A run's files and the nets' wire form, belonging to no role.
//!
//! What it is for: every process that reads or writes what a run leaves on disk — the
//! learner writing checkpoints and `summary.json`, the certifier writing pictures,
//! `polyc certify`/`plot`/`eval`/`fit-critic` reading a checkpoint — and every process
//! that turns a wire message back into nets (an actor's weights, a certifier's
//! checkpoint) goes through this crate, so none of them links another role to do it.
//!
//! Key design decision: one writer for every file, [`write_atomic`] (a temp file in the
//! same directory, fsync, rename), so a reader, or a `--resume` after a `kill -9`, only
//! ever sees complete files, and a killed writer's leftovers have one recognisable name
//! ([`remove_temp_files`]). The conversions between `nn`'s nets and `proto`'s messages
//! ([`wire`]) live here rather than in either: the maths does not know the wire format,
//! and the protocol does not know what an MLP computes. The learner's optimiser state
//! (Adam moments in a checkpoint) stays with the learner, which alone uses it.

mod files;
pub mod wire;

pub use files::{
    checkpoint_path, checkpoint_version, drop_torn_last_line, high_water_path, is_temp_name, load,
    load_latest, load_with_digest, lock_run_dir, read_high_water, remove_temp_files, sha256_hex,
    write_atomic, write_high_water, JsonLines, RunLock,
};
pub use wire::{
    critic_from_checkpoint, lac_critic_from_checkpoint, mlp_from_wire, mlp_to_wire, norm_from_wire,
    norm_to_wire, policy_from_checkpoint, policy_from_weights, relu_mlp_from_wire,
};
