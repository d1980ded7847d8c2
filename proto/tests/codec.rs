//! Every way a payload can be wrong is a named error, never a panic.

use polyc_proto as proto;

mod common;
use common::batch;

use proto::{
    codec::HEADER_LEN, decode, encode, DecodeError, MlpWeights, Normalizer, PolicyWeights,
    TransitionBatch, PROTOCOL_VERSION,
};

/// The IEEE CRC-32 written out bit by bit (what zlib computes), so the tests check the
/// header against the documented checksum rather than against the codec's own call.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xedb8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

#[test]
fn round_trip() {
    let b = batch();
    let bytes = encode(&b);
    assert_eq!(&bytes[0..4], b"PLYC");
    assert_eq!(decode::<TransitionBatch>(&bytes).unwrap(), b);
}

#[test]
fn header_is_magic_version_kind_reserved_and_the_body_crc() {
    let bytes = encode(&batch());
    assert_eq!(HEADER_LEN, 12);
    assert_eq!(&bytes[0..4], b"PLYC");
    assert_eq!(u16::from_le_bytes([bytes[4], bytes[5]]), PROTOCOL_VERSION);
    assert_eq!(PROTOCOL_VERSION, 5);
    assert_eq!(bytes[6], 1, "kind 1 = transition batch");
    assert_eq!(bytes[7], 0, "reserved");
    let crc = u32::from_le_bytes(bytes[8..12].try_into().unwrap());
    assert_eq!(crc, crc32(&bytes[HEADER_LEN..]));
    // The known answer of the IEEE CRC-32, so `crc32` above is the documented one.
    assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
}

#[test]
fn every_bit_flip_in_the_body_is_a_checksum_error() {
    let bytes = encode(&batch());
    for i in HEADER_LEN..bytes.len() {
        for bit in 0..8 {
            let mut flipped = bytes.clone();
            flipped[i] ^= 1 << bit;
            match decode::<TransitionBatch>(&flipped) {
                Err(DecodeError::ChecksumMismatch { len, .. }) => {
                    assert_eq!(len, bytes.len() - HEADER_LEN)
                }
                other => panic!("byte {i} bit {bit}: {other:?}"),
            }
        }
    }
    // So is a flip in the stored checksum itself.
    let mut flipped = bytes.clone();
    flipped[9] ^= 0x10;
    let e = decode::<TransitionBatch>(&flipped).unwrap_err();
    assert!(e.to_string().contains("checksum mismatch"), "{e}");
}

#[test]
fn every_truncation_is_an_error() {
    let bytes = encode(&batch());
    for cut in 0..bytes.len() {
        assert!(
            decode::<TransitionBatch>(&bytes[..cut]).is_err(),
            "cut at {cut} decoded"
        );
    }
}

#[test]
fn trailing_bytes_are_refused() {
    let mut bytes = encode(&batch());
    bytes.push(0);
    // With a checksum that covers them, so the body decoder is what refuses them.
    let crc = crc32(&bytes[HEADER_LEN..]);
    bytes[8..12].copy_from_slice(&crc.to_le_bytes());
    assert!(matches!(
        decode::<TransitionBatch>(&bytes),
        Err(DecodeError::Body(_))
    ));
}

#[test]
fn wrong_version_names_both_versions() {
    let mut bytes = encode(&batch());
    bytes[4..6].copy_from_slice(&(PROTOCOL_VERSION + 1).to_le_bytes());
    let e = decode::<TransitionBatch>(&bytes).unwrap_err();
    assert_eq!(
        e,
        DecodeError::VersionMismatch {
            got: PROTOCOL_VERSION + 1,
            expected: PROTOCOL_VERSION
        }
    );
    let msg = e.to_string();
    assert!(
        msg.contains(&format!("v{}", PROTOCOL_VERSION + 1))
            && msg.contains(&format!("v{PROTOCOL_VERSION}"))
    );
}

#[test]
fn bad_magic_and_wrong_kind() {
    let mut bytes = encode(&batch());
    bytes[0] = b'X';
    assert!(matches!(
        decode::<TransitionBatch>(&bytes),
        Err(DecodeError::BadMagic(_))
    ));
    let bytes = encode(&batch());
    assert!(matches!(
        decode::<PolicyWeights>(&bytes),
        Err(DecodeError::WrongKind { .. })
    ));
}

#[test]
fn non_finite_values_are_refused() {
    for (field, v) in [
        ("obs", f32::NAN),
        ("rewards", f32::INFINITY),
        ("next_obs", f32::NEG_INFINITY),
        ("log_probs", f32::NAN),
        ("actions", f32::INFINITY),
    ] {
        let mut b = batch();
        match field {
            "obs" => b.obs[5] = v,
            "rewards" => b.rewards[1] = v,
            "next_obs" => b.next_obs[0] = v,
            "log_probs" => b.log_probs[2] = v,
            _ => b.actions[3] = v,
        }
        let e = decode::<TransitionBatch>(&encode(&b)).unwrap_err();
        assert!(e.to_string().contains(field), "{field}: {e}");
    }
}

#[test]
fn wrong_dimensions_are_refused() {
    let mut b = batch();
    b.obs.pop();
    assert!(decode::<TransitionBatch>(&encode(&b))
        .unwrap_err()
        .to_string()
        .contains("obs has"));
    let mut b = batch();
    b.n_steps = 4;
    assert!(decode::<TransitionBatch>(&encode(&b)).is_err());
    let mut b = batch();
    b.next_obs_mean.truncate(4);
    assert!(decode::<TransitionBatch>(&encode(&b))
        .unwrap_err()
        .to_string()
        .contains("next_obs_mean"));
    let mut b = batch();
    b.next_obs_mean.clear();
    assert!(
        decode::<TransitionBatch>(&encode(&b)).is_ok(),
        "next_obs_mean is optional"
    );
    let mut b = batch();
    b.obs_dim = 0;
    assert!(decode::<TransitionBatch>(&encode(&b)).is_err());
    let mut b = batch();
    b.n_envs = u32::MAX;
    b.n_steps = u32::MAX;
    assert!(decode::<TransitionBatch>(&encode(&b)).is_err());
}

#[test]
fn garbage_never_panics() {
    let mut x: u64 = 0x1234_5678;
    for len in 0..2000usize {
        let mut g = Vec::with_capacity(len);
        for _ in 0..len {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            g.push(x as u8);
        }
        // Half the time give it a valid header
        // (with the body's checksum) so the body decoder is exercised.
        if len >= HEADER_LEN && len % 2 == 0 {
            g[0..4].copy_from_slice(b"PLYC");
            g[4..6].copy_from_slice(&PROTOCOL_VERSION.to_le_bytes());
            g[6] = 1;
            let crc = crc32(&g[HEADER_LEN..]);
            g[8..12].copy_from_slice(&crc.to_le_bytes());
        }
        let _ = decode::<TransitionBatch>(&g);
        let _ = decode::<PolicyWeights>(&g);
    }
}

#[test]
fn weights_shapes_are_checked() {
    let mlp = |sizes: Vec<u32>| MlpWeights {
        params: vec![0.0; MlpWeights::expected_params(&sizes) as usize],
        sizes,
    };
    let w = PolicyWeights {
        run: "r".into(),
        env: "pendulum".into(),
        incarnation: 0x5eed,
        version: 1,
        policy: mlp(vec![3, 4, 1]),
        log_std: vec![0.0],
        critic: mlp(vec![3, 4, 1]),
        normalizer: Normalizer {
            mean: vec![0.0; 3],
            var: vec![1.0; 3],
            count: 1.0,
            clip: 10.0,
        },
        squashed: None,
    };
    assert_eq!(decode::<PolicyWeights>(&encode(&w)).unwrap(), w);
    let mut bad = w.clone();
    bad.critic = mlp(vec![2, 4, 1]);
    assert!(decode::<PolicyWeights>(&encode(&bad)).is_err());
    let mut bad = w.clone();
    bad.policy.params.pop();
    assert!(decode::<PolicyWeights>(&encode(&bad)).is_err());
    let mut bad = w.clone();
    bad.normalizer.var[0] = -1.0;
    assert!(decode::<PolicyWeights>(&encode(&bad)).is_err());
    let mut bad = w.clone();
    bad.log_std = vec![0.0, 0.0];
    assert!(decode::<PolicyWeights>(&encode(&bad)).is_err());
    let mut bad = w;
    bad.incarnation = 0;
    let e = decode::<PolicyWeights>(&encode(&bad)).unwrap_err();
    assert!(e.to_string().contains("incarnation"), "{e}");
}

#[test]
fn run_ids_are_single_key_chunks() {
    assert!(proto::keys::check_chunk("run id", "pendulum-s0").is_ok());
    for bad in ["", "a/b", "a*", "x$y", "has space"] {
        assert!(proto::keys::check_chunk("run id", bad).is_err(), "{bad}");
    }
}
