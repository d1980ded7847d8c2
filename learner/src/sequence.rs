//! Which transition batches were already applied: each worker process numbers its
//! batches (`seq` from 0, under a random `incarnation` per start), and the network may
//! duplicate, reorder or replay them. A window per (worker, incarnation), as IPsec's
//! anti-replay window, remembers the highest number and the [`WINDOW`] below it, so a
//! batch is applied at most once however it arrives; anything older than the window is
//! refused as well (at one batch per policy version it is far beyond any policy lag).

use std::collections::HashMap;

/// Sequence numbers remembered below the highest one of a stream.
pub const WINDOW: u64 = 128;
/// Streams remembered at once (the least recently used is forgotten beyond this), so a
/// sender inventing incarnations cannot grow the learner's memory.
pub const MAX_STREAMS: usize = 4096;

#[derive(Clone, Copy, Debug, Default)]
struct Window {
    top: u64,
    /// Bit k: `top - k` was seen.
    seen: u128,
    last_used: u64,
}

/// The streams' windows.
#[derive(Debug, Default)]
pub struct SeqFilter {
    streams: HashMap<(String, u64), Window>,
    clock: u64,
}

impl SeqFilter {
    /// Records batch `seq` of (`worker`, `incarnation`); false if it was seen before or
    /// is older than the stream's window.
    pub fn first_time(&mut self, worker: &str, incarnation: u64, seq: u64) -> bool {
        self.clock += 1;
        let clock = self.clock;
        let key = (worker.to_string(), incarnation);
        if !self.streams.contains_key(&key) && self.streams.len() >= MAX_STREAMS {
            if let Some(oldest) = self
                .streams
                .iter()
                .min_by_key(|(_, w)| w.last_used)
                .map(|(k, _)| k.clone())
            {
                self.streams.remove(&oldest);
            }
        }
        let w = self.streams.entry(key).or_insert(Window {
            top: seq,
            seen: 0,
            last_used: clock,
        });
        w.last_used = clock;
        if seq > w.top {
            let shift = seq - w.top;
            w.seen = if shift >= 128 { 0 } else { w.seen << shift };
            w.top = seq;
            w.seen |= 1;
            return true;
        }
        let back = w.top - seq;
        if back >= WINDOW {
            return false;
        }
        let bit = 1u128 << back;
        let fresh = w.seen & bit == 0;
        w.seen |= bit;
        fresh
    }

    /// Streams remembered now.
    pub fn len(&self) -> usize {
        self.streams.len()
    }

    pub fn is_empty(&self) -> bool {
        self.streams.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_batch_once_in_any_order() {
        let mut f = SeqFilter::default();
        for seq in [0, 2, 1, 5, 3, 4] {
            assert!(f.first_time("w", 9, seq), "seq {seq}");
        }
        for seq in 0..=5 {
            assert!(!f.first_time("w", 9, seq), "duplicate {seq}");
        }
        // Another incarnation of the same worker (a restart) counts from 0 again.
        assert!(f.first_time("w", 10, 0));
        // Another worker is another stream.
        assert!(f.first_time("v", 9, 0));
    }

    #[test]
    fn older_than_the_window_is_refused_and_a_jump_clears_it() {
        let mut f = SeqFilter::default();
        assert!(f.first_time("w", 1, 1000));
        assert!(!f.first_time("w", 1, 1000 - WINDOW));
        assert!(f.first_time("w", 1, 1000 - WINDOW + 1));
        assert!(f.first_time("w", 1, 5000));
        assert!(!f.first_time("w", 1, 1000), "now far below the window");
        assert!(f.first_time("w", 1, 4999));
    }

    #[test]
    fn memory_is_bounded() {
        let mut f = SeqFilter::default();
        for inc in 0..(MAX_STREAMS as u64 + 100) {
            f.first_time("w", inc, 0);
        }
        assert_eq!(f.len(), MAX_STREAMS);
        // The most recent streams are the ones kept.
        assert!(!f.first_time("w", MAX_STREAMS as u64 + 99, 0));
    }
}
