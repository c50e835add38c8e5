//! The shared-memory message layout: how a protobuf message of this contract travels in one
//! iceoryx2 sample.
//!
//! A sample is a 16-byte little-endian header followed by the message's protobuf encoding:
//!
//! | bytes | field |
//! | --- | --- |
//! | 0–3 | magic `FZNV` |
//! | 4–5 | [`SHM_FORMAT_VERSION`] |
//! | 6–7 | [`FrameKind`] |
//! | 8–15 | body length (bytes) |
//!
//! The body is the same message gRPC carries ([`crate::pb::RolloutChunk`] for rollouts, a
//! [`crate::pb::PolicyChunk`] holding the whole blob for policies), so one set of checks serves
//! both transports. The service names of a run live here too: every actor and the learner
//! derive them from the run's namespace.

use prost::Message;
use thiserror::Error;

/// Version of the frame layout; receivers refuse other versions.
pub const SHM_FORMAT_VERSION: u16 = 1;

/// The first four bytes of every frame.
pub const MAGIC: [u8; 4] = *b"FZNV";

/// Length of the frame header (bytes).
pub const HEADER_BYTES: usize = 16;

/// What a frame carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u16)]
pub enum FrameKind {
    /// A [`crate::pb::RolloutChunk`].
    Rollout = 1,
    /// A [`crate::pb::PolicyChunk`] with the whole blob (index 0 of 1).
    Policy = 2,
}

/// Why a frame was refused.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum FrameError {
    /// Shorter than the header, or the body length disagrees with the sample.
    #[error("frame of {got} bytes, expected {expected}")]
    Length {
        /// Bytes expected.
        expected: usize,
        /// Bytes present.
        got: usize,
    },
    /// Not a fuzzynav frame.
    #[error("bad magic {0:?}")]
    Magic([u8; 4]),
    /// Another layout version.
    #[error("frame format version {0}, this build speaks {SHM_FORMAT_VERSION}")]
    Version(u16),
    /// A kind other than the one expected.
    #[error("frame kind {got}, expected {expected:?}")]
    Kind {
        /// The kind wanted.
        expected: FrameKind,
        /// The kind field found.
        got: u16,
    },
    /// The body is not the protobuf message.
    #[error("frame body: {0}")]
    Decode(String),
}

impl FrameError {
    /// The rejects-counter label, as for gRPC acks.
    pub fn reason(&self) -> &'static str {
        match self {
            Self::Version(_) => "version",
            _ => "malformed",
        }
    }
}

/// Length of the frame of `msg` (bytes).
pub fn frame_len(msg: &impl Message) -> usize {
    HEADER_BYTES + msg.encoded_len()
}

/// Writes the frame of `msg` into `out`, which must be exactly [`frame_len`] bytes.
pub fn write_frame(kind: FrameKind, msg: &impl Message, out: &mut [u8]) {
    let body = out.len() - HEADER_BYTES;
    debug_assert_eq!(body, msg.encoded_len());
    out[0..4].copy_from_slice(&MAGIC);
    out[4..6].copy_from_slice(&SHM_FORMAT_VERSION.to_le_bytes());
    out[6..8].copy_from_slice(&(kind as u16).to_le_bytes());
    out[8..16].copy_from_slice(&(body as u64).to_le_bytes());
    let mut buf = &mut out[HEADER_BYTES..];
    msg.encode(&mut buf)
        .expect("the buffer has exactly the encoded length");
}

/// The frame of `msg` as a new buffer.
pub fn encode_frame(kind: FrameKind, msg: &impl Message) -> Vec<u8> {
    let mut out = vec![0; frame_len(msg)];
    write_frame(kind, msg, &mut out);
    out
}

/// Checks the header of `bytes` and decodes its body as a `M` of kind `kind`.
pub fn decode_frame<M: Message + Default>(kind: FrameKind, bytes: &[u8]) -> Result<M, FrameError> {
    if bytes.len() < HEADER_BYTES {
        return Err(FrameError::Length {
            expected: HEADER_BYTES,
            got: bytes.len(),
        });
    }
    let magic: [u8; 4] = bytes[0..4].try_into().expect("4 bytes");
    if magic != MAGIC {
        return Err(FrameError::Magic(magic));
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version != SHM_FORMAT_VERSION {
        return Err(FrameError::Version(version));
    }
    let got = u16::from_le_bytes([bytes[6], bytes[7]]);
    if got != kind as u16 {
        return Err(FrameError::Kind {
            expected: kind,
            got,
        });
    }
    let body = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes"));
    let expected = usize::try_from(body)
        .ok()
        .and_then(|b| b.checked_add(HEADER_BYTES))
        .unwrap_or(usize::MAX);
    if expected != bytes.len() {
        return Err(FrameError::Length {
            expected,
            got: bytes.len(),
        });
    }
    M::decode(&bytes[HEADER_BYTES..]).map_err(|e| FrameError::Decode(e.to_string()))
}

/// The iceoryx2 service names of one run, all under `fuzzynav/<namespace>/`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ShmNames {
    /// Publish-subscribe: actors → learner, [`FrameKind::Rollout`] frames.
    pub rollouts: String,
    /// Event: an actor has published a rollout.
    pub rollouts_ready: String,
    /// Publish-subscribe: learner → actors, [`FrameKind::Policy`] frames (history 1: the newest).
    pub policy: String,
    /// Event: the learner has published a policy.
    pub policy_ready: String,
}

impl ShmNames {
    /// The names of the run whose learner announced `namespace`.
    pub fn new(namespace: &str) -> Self {
        let base = format!("fuzzynav/{namespace}");
        Self {
            rollouts: format!("{base}/rollouts"),
            rollouts_ready: format!("{base}/rollouts-ready"),
            policy: format!("{base}/policy"),
            policy_ready: format!("{base}/policy-ready"),
        }
    }
}

/// The file prefix of every iceoryx2 resource of a run (in /dev/shm and the iceoryx2 root),
/// so a run's resources can be told apart from other programs' and checked for leftovers.
pub fn file_prefix(namespace: &str) -> String {
    format!("fuzzynav_{namespace}_")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pb;

    fn policy() -> pb::PolicyChunk {
        pb::PolicyChunk {
            version: 7,
            index: 0,
            count: 1,
            total_bytes: 3,
            data: vec![1, 2, 3],
        }
    }

    #[test]
    fn a_frame_round_trips() {
        let bytes = encode_frame(FrameKind::Policy, &policy());
        assert_eq!(&bytes[..4], b"FZNV");
        let back: pb::PolicyChunk = decode_frame(FrameKind::Policy, &bytes).unwrap();
        assert_eq!(back, policy());
    }

    #[test]
    fn bad_frames_name_the_problem() {
        let good = encode_frame(FrameKind::Policy, &policy());
        let short = decode_frame::<pb::PolicyChunk>(FrameKind::Policy, &good[..10]);
        assert!(matches!(short, Err(FrameError::Length { .. })));
        let truncated = decode_frame::<pb::PolicyChunk>(FrameKind::Policy, &good[..good.len() - 1]);
        assert!(matches!(truncated, Err(FrameError::Length { .. })));
        let mut magic = good.clone();
        magic[0] = b'X';
        assert!(matches!(
            decode_frame::<pb::PolicyChunk>(FrameKind::Policy, &magic),
            Err(FrameError::Magic(_))
        ));
        let mut version = good.clone();
        version[4] = 9;
        let err = decode_frame::<pb::PolicyChunk>(FrameKind::Policy, &version).unwrap_err();
        assert_eq!(err, FrameError::Version(9));
        assert_eq!(err.reason(), "version");
        let kind = decode_frame::<pb::RolloutChunk>(FrameKind::Rollout, &good);
        assert!(matches!(kind, Err(FrameError::Kind { got: 2, .. })));
        let mut body = good.clone();
        body[HEADER_BYTES] = 0xFF;
        assert!(matches!(
            decode_frame::<pb::PolicyChunk>(FrameKind::Policy, &body),
            Err(FrameError::Decode(_))
        ));
    }
}
