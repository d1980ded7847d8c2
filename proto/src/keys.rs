//! Key expressions. Everything of a run lives under `polyc/<run>/`.
//!
//! | key | payload |
//! |---|---|
//! | `weights` | [`crate::PolicyWeights`], binary; also answered on `get` |
//! | `transitions/<worker>` | [`crate::TransitionBatch`], binary |
//! | `checkpoints` | [`crate::Checkpoint`], binary; also answered on `get` |
//! | `certificates/<version>` | certificate JSON; a `get` returns the latest |
//! | `metrics/<role>/<id>` | metrics JSON |
//! | `counterexamples/<version>` | [`crate::status::CounterexampleSet`] JSON: states where the certifier found the decrease condition false |
//! | `pictures/landscape` | the latest certificate's landscape picture, PNG (`image/png`); a `get` returns it |
//! | `status` | [`crate::status::RunStatus`] JSON: the run's phase (and, when done, its summary); a `get` returns the latest |
//! | `alive/<role>/<id>` | liveliness token |
//! | `claims/<role>/<id>` | [`crate::status::Claim`] JSON, answered on `get` only: which process holds the id (learners: the run) |

/// Root of every polyc key.
pub const ROOT: &str = "polyc";

/// A run id must be one plain key chunk: no `/`, no wildcards, no `$`, not empty.
pub fn check_chunk(what: &str, s: &str) -> Result<(), String> {
    if s.is_empty() || s.len() > 128 {
        return Err(format!("{what} {s:?} must be 1..=128 characters"));
    }
    if let Some(c) = s
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')))
    {
        return Err(format!(
            "{what} {s:?} contains {c:?}; use letters, digits, '-', '_' or '.'"
        ));
    }
    Ok(())
}

pub fn weights(run: &str) -> String {
    format!("{ROOT}/{run}/weights")
}
pub fn transitions(run: &str, worker: &str) -> String {
    format!("{ROOT}/{run}/transitions/{worker}")
}
pub fn transitions_all(run: &str) -> String {
    format!("{ROOT}/{run}/transitions/*")
}
pub fn checkpoints(run: &str) -> String {
    format!("{ROOT}/{run}/checkpoints")
}
pub fn certificate(run: &str, version: u64) -> String {
    format!("{ROOT}/{run}/certificates/{version}")
}
pub fn certificates_all(run: &str) -> String {
    format!("{ROOT}/{run}/certificates/**")
}
pub fn counterexamples(run: &str, version: u64) -> String {
    format!("{ROOT}/{run}/counterexamples/{version}")
}
pub fn counterexamples_all(run: &str) -> String {
    format!("{ROOT}/{run}/counterexamples/**")
}
pub fn pictures_landscape(run: &str) -> String {
    format!("{ROOT}/{run}/pictures/landscape")
}
pub fn metrics(run: &str, role: &str, id: &str) -> String {
    format!("{ROOT}/{run}/metrics/{role}/{id}")
}
pub fn metrics_all(run: &str) -> String {
    format!("{ROOT}/{run}/metrics/**")
}
pub fn status(run: &str) -> String {
    format!("{ROOT}/{run}/status")
}
pub fn alive(run: &str, role: &str, id: &str) -> String {
    format!("{ROOT}/{run}/alive/{role}/{id}")
}
pub fn alive_all(run: &str) -> String {
    format!("{ROOT}/{run}/alive/**")
}
pub fn alive_role(run: &str, role: &str) -> String {
    format!("{ROOT}/{run}/alive/{role}/*")
}

pub fn claim(run: &str, role: &str, id: &str) -> String {
    format!("{ROOT}/{run}/claims/{role}/{id}")
}
pub fn claims_role(run: &str, role: &str) -> String {
    format!("{ROOT}/{run}/claims/{role}/*")
}

/// The last chunk of a key (`polyc/r/transitions/w3` → `w3`).
pub fn last_chunk(key: &str) -> &str {
    key.rsplit('/').next().unwrap_or(key)
}
