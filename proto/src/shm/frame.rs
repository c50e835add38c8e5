//! The frame layout: a protobuf message of the contract in one iceoryx2 sample.

use prost::Message;
use thiserror::Error;

use crate::{ChunkError, RolloutChunk, pb};

#[cfg(target_endian = "big")]
compile_error!("the shared-memory layout copies arrays as little-endian bytes");

/// Version of the frame layout; receivers refuse other versions.
pub const SHM_FORMAT_VERSION: u16 = 1;

/// The first four bytes of every frame.
pub const MAGIC: [u8; 4] = *b"FZNV";

/// Length of the frame header (bytes).
pub const HEADER_BYTES: usize = 16;

/// Length of a rollout body's field block (bytes).
pub const ROLLOUT_FIELDS_BYTES: usize = 48;

/// What a frame carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u16)]
pub enum FrameKind {
    /// A [`crate::pb::RolloutChunk`].
    Rollout = 1,
    /// A policy: its version (u64) and the encoded blob.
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
    /// The body does not hold what its header says.
    #[error("frame body: {0}")]
    Decode(String),
    /// Larger than a receiver takes.
    #[error("frame of {got} bytes; at most {max} are taken")]
    TooLarge {
        /// The largest frame taken.
        max: usize,
        /// Bytes present.
        got: usize,
    },
    /// The chunk decoded but is not a valid chunk.
    #[error(transparent)]
    Chunk(#[from] ChunkError),
}

/// Largest rollout frame a receiver decodes (bytes), as gRPC's largest message: a bigger
/// one is refused before anything is copied out of shared memory.
pub const MAX_ROLLOUT_FRAME_BYTES: usize = 16 << 20;

/// Length of the policy frame of a `blob_len`-byte blob (bytes).
pub fn policy_frame_len(blob_len: usize) -> usize {
    HEADER_BYTES + 8 + blob_len
}

/// Writes the policy frame (version, then the blob) into `out`, exactly
/// [`policy_frame_len`] bytes.
pub fn write_policy(version: u64, blob: &[u8], out: &mut [u8]) {
    write_header(FrameKind::Policy, out);
    out[HEADER_BYTES..HEADER_BYTES + 8].copy_from_slice(&version.to_le_bytes());
    out[HEADER_BYTES + 8..].copy_from_slice(blob);
}

/// Checks a policy frame; returns the version and a copy of the blob.
pub fn decode_policy(bytes: &[u8]) -> Result<(u64, Vec<u8>), FrameError> {
    let mut r = Reader {
        bytes: body(FrameKind::Policy, bytes)?,
    };
    let version = r.u64()?;
    Ok((version, r.bytes.to_vec()))
}

/// Checks the header of `bytes` (kind, version, length) and returns the body.
fn body(kind: FrameKind, bytes: &[u8]) -> Result<&[u8], FrameError> {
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
    Ok(&bytes[HEADER_BYTES..])
}

fn write_header(kind: FrameKind, out: &mut [u8]) {
    let body = out.len() - HEADER_BYTES;
    out[0..4].copy_from_slice(&MAGIC);
    out[4..6].copy_from_slice(&SHM_FORMAT_VERSION.to_le_bytes());
    out[6..8].copy_from_slice(&(kind as u16).to_le_bytes());
    out[8..16].copy_from_slice(&(body as u64).to_le_bytes());
}

fn episodes_message(chunk: &RolloutChunk) -> pb::RolloutChunk {
    pb::RolloutChunk {
        episodes: chunk.episodes.iter().cloned().map(Into::into).collect(),
        ..pb::RolloutChunk::default()
    }
}

/// Length of the rollout frame of `chunk` (bytes).
pub fn rollout_frame_len(chunk: &RolloutChunk) -> usize {
    let f32s = chunk.observations.len()
        + chunk.actions.len()
        + chunk.log_probs.len()
        + chunk.rewards.len()
        + chunk.truncation_observations.len()
        + chunk.last_observations.len();
    HEADER_BYTES
        + ROLLOUT_FIELDS_BYTES
        + 4 * (f32s + chunk.truncation_index.len())
        + chunk.terminated.len()
        + chunk.truncated.len()
        + episodes_message(chunk).encoded_len()
}

/// Writes the rollout frame of `chunk` into `out`, exactly [`rollout_frame_len`] bytes.
pub fn write_rollout(chunk: &RolloutChunk, out: &mut [u8]) {
    write_header(FrameKind::Rollout, out);
    let episodes = episodes_message(chunk);
    let mut at = HEADER_BYTES;
    let mut put = |bytes: &[u8]| {
        out[at..at + bytes.len()].copy_from_slice(bytes);
        at += bytes.len();
    };
    for v in [chunk.format_version, chunk.actor_id] {
        put(&v.to_le_bytes());
    }
    put(&chunk.sequence.to_le_bytes());
    put(&chunk.policy_version.to_le_bytes());
    for v in [
        chunk.num_envs,
        chunk.horizon,
        chunk.obs_dim,
        chunk.action_dim,
        chunk.truncation_index.len() as u32,
        episodes.encoded_len() as u32,
    ] {
        put(&v.to_le_bytes());
    }
    // Little-endian hosts only (x86-64, aarch64): the arrays are copied as they lie in memory.
    for a in [
        &chunk.observations,
        &chunk.actions,
        &chunk.log_probs,
        &chunk.rewards,
    ] {
        put(bytemuck::cast_slice(a));
    }
    put(bytemuck::cast_slice(&chunk.truncation_index));
    put(bytemuck::cast_slice(&chunk.truncation_observations));
    put(bytemuck::cast_slice(&chunk.last_observations));
    put(&chunk.terminated);
    put(&chunk.truncated);
    put(&episodes.encode_to_vec());
}

/// A cursor over a rollout body that refuses to read past its end.
struct Reader<'a> {
    bytes: &'a [u8],
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], FrameError> {
        if n > self.bytes.len() {
            return Err(FrameError::Decode(format!(
                "rollout body ends {} bytes early",
                n - self.bytes.len()
            )));
        }
        let (head, rest) = self.bytes.split_at(n);
        self.bytes = rest;
        Ok(head)
    }

    fn u32(&mut self) -> Result<u32, FrameError> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }

    fn u64(&mut self) -> Result<u64, FrameError> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }

    fn pod<T: bytemuck::Pod>(&mut self, count: usize) -> Result<Vec<T>, FrameError> {
        let bytes = count
            .checked_mul(std::mem::size_of::<T>())
            .ok_or_else(|| FrameError::Decode("array length overflows".into()))?;
        Ok(bytemuck::pod_collect_to_vec(self.take(bytes)?))
    }
}

/// Checks a rollout frame's layout and decodes it; the chunk itself is validated where every
/// chunk is, in the learner's ingest hub, whatever transport brought it.
pub fn decode_rollout(bytes: &[u8]) -> Result<RolloutChunk, FrameError> {
    if bytes.len() > MAX_ROLLOUT_FRAME_BYTES {
        return Err(FrameError::TooLarge {
            max: MAX_ROLLOUT_FRAME_BYTES,
            got: bytes.len(),
        });
    }
    let mut r = Reader {
        bytes: body(FrameKind::Rollout, bytes)?,
    };
    let format_version = r.u32()?;
    let actor_id = r.u32()?;
    let sequence = r.u64()?;
    let policy_version = r.u64()?;
    let (num_envs, horizon, obs_dim, action_dim) = (r.u32()?, r.u32()?, r.u32()?, r.u32()?);
    let (truncations, episode_bytes) = (r.u32()? as usize, r.u32()? as usize);
    let too_big = || FrameError::Decode("rollout dimensions overflow".into());
    let len = (num_envs as usize)
        .checked_mul(horizon as usize)
        .ok_or_else(too_big)?;
    let dim = |d: u32| len.checked_mul(d as usize).ok_or_else(too_big);
    let observations = r.pod(dim(obs_dim)?)?;
    let actions = r.pod(dim(action_dim)?)?;
    let log_probs = r.pod(len)?;
    let rewards = r.pod(len)?;
    let truncation_index = r.pod(truncations)?;
    let truncation_observations = r.pod(
        truncations
            .checked_mul(obs_dim as usize)
            .ok_or_else(too_big)?,
    )?;
    let last_observations = r.pod(
        (num_envs as usize)
            .checked_mul(obs_dim as usize)
            .ok_or_else(too_big)?,
    )?;
    let terminated = r.take(len)?.to_vec();
    let truncated = r.take(len)?.to_vec();
    let episodes = pb::RolloutChunk::decode(r.take(episode_bytes)?)
        .map_err(|e| FrameError::Decode(format!("episodes: {e}")))?;
    if !r.bytes.is_empty() {
        return Err(FrameError::Decode(format!(
            "{} bytes after the rollout",
            r.bytes.len()
        )));
    }
    let chunk = RolloutChunk {
        format_version,
        actor_id,
        sequence,
        policy_version,
        learner_session: 0,
        num_envs,
        horizon,
        obs_dim,
        action_dim,
        observations,
        actions,
        log_probs,
        rewards,
        terminated,
        truncated,
        truncation_index,
        truncation_observations,
        last_observations,
        episodes: episodes
            .episodes
            .into_iter()
            .map(TryInto::try_into)
            .collect::<Result<_, _>>()?,
    };
    Ok(chunk)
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
    use crate::{EpisodeOutcome, EpisodeReport};

    fn rollout() -> RolloutChunk {
        let (n, h, d) = (3usize, 2usize, 11usize);
        RolloutChunk {
            format_version: crate::FORMAT_VERSION,
            actor_id: 4,
            sequence: 9,
            policy_version: 2,
            learner_session: 0,
            num_envs: n as u32,
            horizon: h as u32,
            obs_dim: d as u32,
            action_dim: 2,
            observations: (0..n * h * d).map(|i| i as f32 * 0.5).collect(),
            actions: (0..n * h * 2).map(|i| -(i as f32)).collect(),
            log_probs: vec![-1.5; n * h],
            rewards: (0..n * h).map(|i| i as f32).collect(),
            terminated: vec![0, 1, 0, 0, 0, 0],
            truncated: vec![0, 0, 0, 1, 0, 0],
            truncation_index: vec![3],
            truncation_observations: vec![7.0; d],
            last_observations: vec![0.25; n * d],
            episodes: vec![
                EpisodeReport {
                    env: 3,
                    outcome: EpisodeOutcome::Crashed,
                    crash_cause: Some("contact".into()),
                    episode_return: -4.0,
                    length: 17,
                    arrival_time: None,
                    distance_travelled: 1.25,
                },
                EpisodeReport {
                    env: 3,
                    outcome: EpisodeOutcome::Timeout,
                    crash_cause: None,
                    episode_return: 8.0,
                    length: 512,
                    arrival_time: None,
                    distance_travelled: 4.5,
                },
            ],
        }
    }

    #[test]
    fn a_rollout_frame_larger_than_any_chunk_taken_is_refused_before_decoding() {
        let huge = vec![0u8; MAX_ROLLOUT_FRAME_BYTES + 1];
        assert!(matches!(
            decode_rollout(&huge),
            Err(FrameError::TooLarge { got, .. }) if got == MAX_ROLLOUT_FRAME_BYTES + 1
        ));
    }

    #[test]
    fn a_rollout_frame_round_trips() {
        let chunk = rollout();
        let mut out = vec![0; rollout_frame_len(&chunk)];
        write_rollout(&chunk, &mut out);
        assert_eq!(decode_rollout(&out).unwrap(), chunk);
        chunk.validate().unwrap();
    }

    #[test]
    fn a_bad_rollout_frame_is_refused_with_its_reason() {
        let chunk = rollout();
        let mut out = vec![0; rollout_frame_len(&chunk)];
        write_rollout(&chunk, &mut out);
        // Cut short: the header's length disagrees.
        let short = decode_rollout(&out[..out.len() - 3]).unwrap_err();
        assert!(matches!(short, FrameError::Length { .. }));
        // Claims more environments than the bytes hold.
        let mut lying = out.clone();
        lying[HEADER_BYTES + 24..HEADER_BYTES + 28].copy_from_slice(&1000u32.to_le_bytes());
        assert!(matches!(decode_rollout(&lying), Err(FrameError::Decode(_))));
        // Absurd dimensions overflow instead of allocating.
        let mut huge = out.clone();
        huge[HEADER_BYTES + 24..HEADER_BYTES + 32].copy_from_slice(&[0xFF; 8]);
        assert!(decode_rollout(&huge).is_err());
        // A NaN observation travels as it is; validation, the same for every transport,
        // refuses it.
        let mut nan = chunk.clone();
        nan.observations[5] = f32::NAN;
        let mut out = vec![0; rollout_frame_len(&nan)];
        write_rollout(&nan, &mut out);
        let decoded = decode_rollout(&out).unwrap();
        assert!(matches!(
            decoded.validate().unwrap_err(),
            ChunkError::NonFinite(_)
        ));
        // Another layout version.
        let mut version = out.clone();
        version[4] = 7;
        assert!(matches!(
            decode_rollout(&version).unwrap_err(),
            FrameError::Version(_)
        ));
    }

    fn policy_frame() -> Vec<u8> {
        let blob = [1u8, 2, 3, 4, 5];
        let mut out = vec![0; policy_frame_len(blob.len())];
        write_policy(7, &blob, &mut out);
        out
    }

    #[test]
    fn a_policy_frame_round_trips() {
        let bytes = policy_frame();
        assert_eq!(&bytes[..4], b"FZNV");
        assert_eq!(decode_policy(&bytes).unwrap(), (7, vec![1, 2, 3, 4, 5]));
    }

    #[test]
    fn bad_frames_name_the_problem() {
        let good = policy_frame();
        assert!(matches!(
            decode_policy(&good[..10]),
            Err(FrameError::Length { .. })
        ));
        assert!(matches!(
            decode_policy(&good[..good.len() - 1]),
            Err(FrameError::Length { .. })
        ));
        let mut magic = good.clone();
        magic[0] = b'X';
        assert!(matches!(decode_policy(&magic), Err(FrameError::Magic(_))));
        let mut version = good.clone();
        version[4] = 9;
        let err = decode_policy(&version).unwrap_err();
        assert_eq!(err, FrameError::Version(9));
        assert!(matches!(err, FrameError::Version(_)));
        assert!(matches!(
            decode_rollout(&good),
            Err(FrameError::Kind { got: 2, .. })
        ));
    }
}
