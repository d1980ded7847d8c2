//! Mutation fuzzing of every decoder a role runs on bytes from the network or the disk:
//! the binary `TransitionBatch`, `PolicyWeights` and `Checkpoint`, and the JSON
//! `CounterexampleSet`, `RunStatus` and `Certificate`. Valid encodings are mutated (bit
//! flips, overwritten bytes, varint-sized length fields blown up, truncation, splicing,
//! random bodies), and half the time the header's checksum is fixed up so the mutation
//! reaches the body decoder instead of stopping at the CRC. Every case must return
//! (never panic); whatever decodes must satisfy what `validate` promises (consistent
//! lengths, finite numbers: no NaN into training); and no single allocation may be
//! larger than a fixed multiple of the input, so no length field sizes memory unchecked.
//!
//! `POLYC_FUZZ_CASES` sets the number of cases (default 200 000, about 2 s in a release build); the long
//! run in BENCHMARKS.md/README used 1 000 000.

use polyc_proto as proto;

mod common;
use common::batch;
use proto::codec::HEADER_LEN;
use proto::status::{Certificate, CounterexampleSet, RunStatus};
use proto::{decode, encode, Checkpoint, MlpWeights, Normalizer, PolicyWeights, TransitionBatch};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The system allocator, remembering the largest single request.
struct Largest;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Largest {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: Largest = Largest;

/// xorshift64*: deterministic, so a failing case can be replayed from its number.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

const CHECKPOINT: &[u8] = include_bytes!("../../certifier/tests/data/pendulum-seed0-v93.bin");

fn weights() -> PolicyWeights {
    let mlp = |sizes: Vec<u32>| MlpWeights {
        params: (0..MlpWeights::expected_params(&sizes))
            .map(|i| (i as f32 * 0.37).sin())
            .collect(),
        sizes,
    };
    PolicyWeights {
        run: "r".into(),
        env: "pendulum".into(),
        incarnation: 0x5eed,
        version: 3,
        policy: mlp(vec![3, 8, 1]),
        log_std: vec![-0.5],
        critic: mlp(vec![3, 8, 1]),
        normalizer: Normalizer {
            mean: vec![0.0, 0.1, -0.2],
            var: vec![1.0, 2.0, 0.5],
            count: 100.0,
            clip: 10.0,
        },
        squashed: None,
    }
}

const COUNTEREXAMPLES: &str = r#"{"run":"r","env":"pendulum","checkpoint_version":5,"states":[[0.4,0.1],[-2.5,4.0]],"fixed_points":[[0.41,0.0]]}"#;

fn all_finite(xs: &[f32]) -> bool {
    xs.iter().all(|x| x.is_finite())
}

/// What a decoded message must satisfy, whatever bytes it came from.
fn check_batch(b: &TransitionBatch) {
    let n = b.len();
    let (od, ad) = (b.obs_dim as usize, b.act_dim as usize);
    assert!(od > 0 && ad > 0);
    assert_eq!(b.obs.len(), n * od);
    assert_eq!(b.next_obs.len(), n * od);
    assert_eq!(b.actions.len(), n * ad);
    assert_eq!(b.log_probs.len(), n);
    assert_eq!(b.rewards.len(), n);
    assert_eq!(b.terminated.len(), n);
    assert_eq!(b.truncated.len(), n);
    assert!(b.next_obs_mean.is_empty() || b.next_obs_mean.len() == n * od);
    for xs in [
        &b.obs,
        &b.next_obs,
        &b.actions,
        &b.log_probs,
        &b.rewards,
        &b.episode_returns,
        &b.next_obs_mean,
    ] {
        assert!(all_finite(xs), "a non-finite value decoded");
    }
    assert_ne!(b.incarnation, 0);
}

fn check_mlp(m: &MlpWeights) {
    assert_eq!(m.params.len() as u64, MlpWeights::expected_params(&m.sizes));
    assert!(all_finite(&m.params));
}

fn check_weights(w: &PolicyWeights) {
    check_mlp(&w.policy);
    check_mlp(&w.critic);
    assert!(all_finite(&w.log_std) && all_finite(&w.normalizer.mean));
    assert!(w.normalizer.var.iter().all(|v| v.is_finite() && *v >= 0.0));
    assert_ne!(w.incarnation, 0);
}

fn check_checkpoint(c: &Checkpoint) {
    check_mlp(&c.policy);
    check_mlp(&c.critic);
    check_mlp(&c.value);
    assert!(all_finite(&c.log_std));
    assert_ne!(c.incarnation, 0);
}

/// One mutation of `seed_bytes`.
fn mutate(rng: &mut Rng, seed_bytes: &[u8]) -> Vec<u8> {
    let mut v = seed_bytes.to_vec();
    for _ in 0..1 + rng.below(4) {
        let len = v.len();
        if len == 0 {
            v.extend((0..rng.below(64)).map(|_| rng.next() as u8));
            continue;
        }
        match rng.below(8) {
            // Flip one bit.
            0 => {
                let i = rng.below(len);
                v[i] ^= 1 << rng.below(8);
            }
            // Overwrite a byte.
            1 => {
                let i = rng.below(len);
                v[i] = rng.next() as u8;
            }
            // A huge varint where a length or count may sit (postcard's lengths are
            // varints): 0xff bytes make the largest values.
            2 => {
                let i = HEADER_LEN.min(len - 1) + rng.below(len.saturating_sub(HEADER_LEN));
                let k = 1 + rng.below(9);
                for j in i..(i + k).min(v.len()) {
                    v[j] = 0xff;
                }
            }
            // Zero a run.
            3 => {
                let i = rng.below(len);
                let k = rng.below(64);
                for j in i..(i + k).min(v.len()) {
                    v[j] = 0;
                }
            }
            // Truncate.
            4 => v.truncate(rng.below(v.len() + 1)),
            // Append garbage.
            5 => v.extend((0..rng.below(64)).map(|_| rng.next() as u8)),
            // Duplicate a slice in place (shifts every later field).
            6 if !v.is_empty() => {
                let i = rng.below(v.len());
                let k = rng.below(32).min(v.len() - i);
                let piece: Vec<u8> = v[i..i + k].to_vec();
                let at = rng.below(v.len());
                v.splice(at..at, piece);
            }
            // Delete a slice.
            _ if !v.is_empty() => {
                let i = rng.below(v.len());
                let k = rng.below(32).min(v.len() - i);
                v.drain(i..i + k);
            }
            _ => {}
        }
    }
    v
}

/// Makes the header's checksum match the (mutated) body, as a meddler would.
fn fix_crc(v: &mut [u8]) {
    if v.len() >= HEADER_LEN {
        let crc = crc32fast::hash(&v[HEADER_LEN..]);
        v[8..12].copy_from_slice(&crc.to_le_bytes());
    }
}

#[test]
fn mutated_messages_never_panic_never_decode_to_nan_and_never_allocate_by_length() {
    let cases: u64 = std::env::var("POLYC_FUZZ_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(200_000);
    let seeds: Vec<Vec<u8>> = vec![
        encode(&batch()),
        encode(&weights()),
        CHECKPOINT.to_vec(),
        COUNTEREXAMPLES.as_bytes().to_vec(),
    ];
    // The seeds themselves decode, or mutating them tests nothing.
    check_batch(&decode::<TransitionBatch>(&seeds[0]).unwrap());
    check_weights(&decode::<PolicyWeights>(&seeds[1]).unwrap());
    check_checkpoint(&decode::<Checkpoint>(&seeds[2]).unwrap());
    serde_json::from_slice::<CounterexampleSet>(&seeds[3]).unwrap();

    let mut rng = Rng(0x00c0_ffee_1234_5678);
    let mut decoded = [0u64; 4];
    // The largest allocation seen, and the size of the input that made it.
    let mut largest_seen = (0usize, 0usize);
    for case in 0..cases {
        // The checkpoint is 160 kB: mutate it less often than the small messages.
        let which = match rng.below(16) {
            0 => 2,
            1..=3 => 3,
            k => k % 2,
        };
        let mut v = mutate(&mut rng, &seeds[which]);
        if which != 3 && rng.below(2) == 0 {
            fix_crc(&mut v);
        }
        LARGEST.store(0, Ordering::Relaxed);
        // Every decoder sees every input: a batch's bytes given to the checkpoint
        // decoder must fail as cleanly as its own.
        if let Ok(b) = decode::<TransitionBatch>(&v) {
            check_batch(&b);
            decoded[0] += 1;
        }
        if let Ok(w) = decode::<PolicyWeights>(&v) {
            check_weights(&w);
            decoded[1] += 1;
        }
        if let Ok(c) = decode::<Checkpoint>(&v) {
            check_checkpoint(&c);
            decoded[2] += 1;
        }
        if serde_json::from_slice::<CounterexampleSet>(&v).is_ok() {
            decoded[3] += 1;
        }
        let _ = serde_json::from_slice::<RunStatus>(&v);
        let _ = serde_json::from_slice::<Certificate>(&v);
        // The decoded message may own about as much as its input (a Vec<f32> from 4
        // bytes each, a bool from one byte: at most 4× per element), plus small fixed
        // buffers; a length field trusted blindly would ask for gigabytes.
        let largest = LARGEST.load(Ordering::Relaxed);
        let bound = 8 * v.len() + (1 << 20);
        if largest > largest_seen.0 {
            largest_seen = (largest, v.len());
        }
        assert!(
            largest <= bound,
            "case {case}: a {}-byte input made an allocation of {largest} bytes",
            v.len()
        );
    }
    eprintln!(
        "{cases} cases; decoded after mutation: {} batches, {} weights, {} checkpoints, {} counterexample sets; largest allocation {} bytes, for a {}-byte input",
        decoded[0], decoded[1], decoded[2], decoded[3], largest_seen.0, largest_seen.1
    );
}
