//! Failpoints: named places where a process can be told to stop dead, so a fault test
//! can `kill -9` it at exactly that moment instead of at a random one.
//!
//! `POLYC_FAILPOINT=<name>[@<n>]` makes the `n`-th arrival (default the first) at the
//! failpoint `name` print `polyc failpoint <name> reached (pid <pid>); holding until
//! killed` on stderr and block the calling thread for ever. The test waits for that line
//! and sends SIGKILL: whatever the process had half done at that point (a checkpoint half
//! written, an update half applied) is what the next life finds. Unset, a failpoint costs
//! one relaxed load.
//!
//! The failpoints there are:
//! - `torn-write:<file name>` — in `runfiles::write_atomic`, after half the bytes of
//!   `<file name>` (e.g. `ckpt-0000000003.bin`) are in its temp file, synced;
//! - `update` — in the learner, after the first epoch of an update has changed the nets
//!   in memory and before the update is published or checkpointed;
//! - `certify` — in the certifier, when a certificate is computed and not yet recorded
//!   in `certificates.jsonl` or published (each pass, heuristic or sound, arrives once);
//! - `proving` — in the certifier, at the start of each pass's computation (a proof that
//!   never ends, for the tests of a stop in the middle of one);
//! - `proof-stalls` — also there, but a [`stall`]: the pass's computation waits until
//!   its proof is cancelled (a proof longer than the rest of the run, for the test of
//!   the final checkpoint cancelling an intermediate one's).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

/// The armed failpoint, if any: its name and on which arrival it fires.
struct Armed {
    name: String,
    fire_at: u64,
    arrivals: AtomicU64,
}

fn armed() -> Option<&'static Armed> {
    static ARMED: OnceLock<Option<Armed>> = OnceLock::new();
    ARMED
        .get_or_init(|| {
            let spec = std::env::var("POLYC_FAILPOINT").ok()?;
            let (name, fire_at) = match spec.rsplit_once('@') {
                Some((name, n)) => match n.parse::<u64>() {
                    Ok(n) if n >= 1 => (name.to_string(), n),
                    _ => {
                        eprintln!("polyc: ignoring POLYC_FAILPOINT={spec:?}: {n:?} is not a count ≥ 1");
                        return None;
                    }
                },
                None => (spec, 1),
            };
            Some(Armed {
                name,
                fire_at,
                arrivals: AtomicU64::new(0),
            })
        })
        .as_ref()
}

/// Whether the armed failpoint's name starts with `prefix` (so a caller may skip
/// building a name it would only compare).
pub fn armed_for(prefix: &str) -> bool {
    armed().is_some_and(|a| a.name.starts_with(prefix))
}

/// Whether this arrival at `name` is the one the armed failpoint fires on.
fn fires(name: &str) -> bool {
    armed().is_some_and(|a| {
        a.name == name && a.arrivals.fetch_add(1, Ordering::Relaxed) + 1 == a.fire_at
    })
}

/// Arrives at failpoint `name`: returns at once unless it is armed and this is the
/// arrival it fires on, in which case it never returns.
pub fn hit(name: &str) {
    if !fires(name) {
        return;
    }
    eprintln!(
        "polyc failpoint {name} reached (pid {}); holding until killed",
        std::process::id()
    );
    loop {
        std::thread::sleep(std::time::Duration::from_secs(3600));
    }
}

/// Arrives at failpoint `name`: returns at once unless it is armed and this is the
/// arrival it fires on, in which case it returns only once `released()` is true (polled
/// every 10 ms), or after an hour.
pub fn stall(name: &str, released: impl Fn() -> bool) {
    if !fires(name) {
        return;
    }
    eprintln!(
        "polyc failpoint {name} reached (pid {}); stalling until released",
        std::process::id()
    );
    let started = std::time::Instant::now();
    while !released() && started.elapsed() < std::time::Duration::from_secs(3600) {
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    eprintln!("polyc failpoint {name} released");
}
