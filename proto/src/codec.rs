//! Header + postcard codec for binary messages.

use serde::{de::DeserializeOwned, Serialize};

/// First four bytes of every binary polyc payload.
pub const MAGIC: [u8; 4] = *b"PLYC";
/// Bumped whenever a message layout changes; a mismatch is reported, never decoded.
pub const PROTOCOL_VERSION: u16 = 2;
/// Payloads larger than this are refused before decoding (a checkpoint of three 64×64
/// nets with Adam state is ~0.4 MB; transition batches are well under this too).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;
/// Magic (4) + version (2, little endian) + kind (1) + reserved (1).
pub const HEADER_LEN: usize = 8;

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

/// Header followed by the postcard body.
pub fn encode<M: Message>(msg: &M) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_LEN + 64);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    out.push(M::KIND as u8);
    out.push(0);
    postcard::to_io(msg, &mut out).expect("writing to a Vec cannot fail");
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
    Ok(Header { version, kind })
}

/// Checks the header, decodes the body (which must be consumed exactly) and validates it.
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, DecodeError> {
    let header = peek_header(bytes)?;
    if header.kind != M::KIND {
        return Err(DecodeError::WrongKind {
            expected: M::KIND,
            got: header.kind,
        });
    }
    let (msg, rest): (M, &[u8]) = postcard::take_from_bytes(&bytes[HEADER_LEN..])
        .map_err(|e| DecodeError::Body(e.to_string()))?;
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
