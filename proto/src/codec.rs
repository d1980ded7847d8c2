//! Header + postcard codec for binary messages.

use serde::{de::DeserializeOwned, Serialize};

/// First four bytes of every binary polyc payload.
pub const MAGIC: [u8; 4] = *b"PLYC";
/// Bumped whenever a message layout changes; a mismatch is reported, never decoded.
/// v3: the header carries the body's CRC-32; weights and checkpoints carry the
/// learner's incarnation. v4: weights and checkpoints may carry a squashed policy head
/// (SAC, LAC), checkpoints an off-policy learner's state. v5: that state carries LAC's
/// target actor.
pub const PROTOCOL_VERSION: u16 = 5;
/// Payloads larger than this are refused before decoding (a checkpoint of three 64×64
/// nets with Adam state is ~0.4 MB; transition batches are well under this too).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;
/// Magic (4) + version (2, little endian) + kind (1) + reserved (1) + CRC-32 of the body
/// (4, little endian; IEEE polynomial, as zlib and `crc32fast` compute it).
pub const HEADER_LEN: usize = 12;

/// What a binary payload holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum MessageKind {
    TransitionBatch = 1,
    PolicyWeights = 2,
    Checkpoint = 3,
}

impl MessageKind {
    fn from_u8(b: u8) -> Option<Self> {
        match b {
            1 => Some(Self::TransitionBatch),
            2 => Some(Self::PolicyWeights),
            3 => Some(Self::Checkpoint),
            _ => None,
        }
    }
}

/// The parsed header of a payload.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    pub version: u16,
    pub kind: MessageKind,
    /// CRC-32 of the body (the bytes after the header), checked by [`decode`].
    pub body_crc32: u32,
}

/// Why a payload was refused. Every variant is a dropped-and-counted message, never a
/// panic.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DecodeError {
    #[error("payload of {0} bytes is shorter than the {HEADER_LEN}-byte header")]
    Truncated(usize),
    #[error("payload of {0} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")]
    TooLarge(usize),
    #[error("bad magic {0:02x?}: not a polyc message")]
    BadMagic([u8; 4]),
    #[error("protocol version mismatch: payload is v{got}, this build speaks v{expected}")]
    VersionMismatch { got: u16, expected: u16 },
    #[error("unknown message kind {0}")]
    UnknownKind(u8),
    #[error("expected a {expected:?} message, got {got:?}")]
    WrongKind {
        expected: MessageKind,
        got: MessageKind,
    },
    /// A bit flipped somewhere in the body (disk, memory or a meddler): the bytes are
    /// not the ones that were encoded, so nothing in them is trusted.
    #[error(
        "body checksum mismatch: the header says CRC-32 {expected:08x}, the {len}-byte body \
         has {actual:08x} (corrupted in storage or transit)"
    )]
    ChecksumMismatch {
        expected: u32,
        actual: u32,
        len: usize,
    },
    #[error("malformed body: {0}")]
    Body(String),
    #[error("{0}")]
    Invalid(String),
}

/// Types that travel as binary polyc messages.
pub trait Message: Serialize + DeserializeOwned {
    const KIND: MessageKind;
    /// Checks dimensions, lengths and finiteness; called by [`decode`].
    fn validate(&self) -> Result<(), DecodeError>;
}

/// Header followed by the postcard body; the header's checksum covers the body.
pub fn encode<M: Message>(msg: &M) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_LEN + 64);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    out.push(M::KIND as u8);
    out.push(0);
    out.extend_from_slice(&[0; 4]);
    postcard::to_io(msg, &mut out).expect("writing to a Vec cannot fail");
    let crc = crc32fast::hash(&out[HEADER_LEN..]);
    out[8..12].copy_from_slice(&crc.to_le_bytes());
    out
}

/// Reads and checks the header alone.
pub fn peek_header(bytes: &[u8]) -> Result<Header, DecodeError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(DecodeError::TooLarge(bytes.len()));
    }
    if bytes.len() < HEADER_LEN {
        return Err(DecodeError::Truncated(bytes.len()));
    }
    let magic: [u8; 4] = bytes[0..4].try_into().expect("length checked");
    if magic != MAGIC {
        return Err(DecodeError::BadMagic(magic));
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version != PROTOCOL_VERSION {
        return Err(DecodeError::VersionMismatch {
            got: version,
            expected: PROTOCOL_VERSION,
        });
    }
    let kind = MessageKind::from_u8(bytes[6]).ok_or(DecodeError::UnknownKind(bytes[6]))?;
    let body_crc32 = u32::from_le_bytes(bytes[8..12].try_into().expect("length checked"));
    Ok(Header {
        version,
        kind,
        body_crc32,
    })
}

/// Checks the header and the body's checksum, decodes the body (which must be consumed
/// exactly) and validates it.
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, DecodeError> {
    let header = peek_header(bytes)?;
    if header.kind != M::KIND {
        return Err(DecodeError::WrongKind {
            expected: M::KIND,
            got: header.kind,
        });
    }
    let body = &bytes[HEADER_LEN..];
    let actual = crc32fast::hash(body);
    if actual != header.body_crc32 {
        return Err(DecodeError::ChecksumMismatch {
            expected: header.body_crc32,
            actual,
            len: body.len(),
        });
    }
    let (msg, rest): (M, &[u8]) =
        postcard::take_from_bytes(body).map_err(|e| DecodeError::Body(e.to_string()))?;
    if !rest.is_empty() {
        return Err(DecodeError::Body(format!(
            "{} trailing bytes after the message",
            rest.len()
        )));
    }
    msg.validate()?;
    Ok(msg)
}

/// Shared check: a named float array is all finite.
pub(crate) fn check_finite(name: &str, xs: &[f32]) -> Result<(), DecodeError> {
    match xs.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(DecodeError::Invalid(format!(
            "{name}[{i}] is not finite ({})",
            xs[i]
        ))),
    }
}

/// Shared check: a named array has the expected length.
pub(crate) fn check_len<T>(name: &str, xs: &[T], expected: usize) -> Result<(), DecodeError> {
    if xs.len() == expected {
        Ok(())
    } else {
        Err(DecodeError::Invalid(format!(
            "{name} has {} entries, expected {expected}",
            xs.len()
        )))
    }
}
