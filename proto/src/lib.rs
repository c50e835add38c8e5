//! # proto — the contract between actors and the learner
//!
//! The messages every transport carries, whatever it is (the in-process channel, shared
//! memory, gRPC): rollout chunks with their finished-episode reports, and the checks a
//! receiver runs before trusting one. `proto/fuzzynav/v1/fuzzynav.proto` is the contract;
//! [`wire::pb`] is the code generated from it (with protox: no system `protoc`).
//!
//! It knows nothing of simulation or learning logic: these are plain data.

#![warn(missing_docs)]

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub mod shm;
pub mod wire;

pub use wire::pb;

/// Version of the message layout; receivers refuse other versions.
pub const FORMAT_VERSION: u32 = 2;

/// How an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EpisodeOutcome {
    /// Reached the goal.
    Arrived,
    /// Crashed.
    Crashed,
    /// Hit the step limit.
    Timeout,
}

/// The summary of one finished episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReport {
    /// Environment number (1–4).
    pub env: u8,
    /// How it ended.
    pub outcome: EpisodeOutcome,
    /// Crash cause (`gamma`, `contact`, `both`), when crashed.
    pub crash_cause: Option<String>,
    /// Undiscounted return of the training reward.
    pub episode_return: f32,
    /// Steps.
    pub length: u32,
    /// Arrival time (s), when arrived.
    pub arrival_time: Option<f32>,
    /// Distance travelled (m).
    pub distance_travelled: f32,
}

/// H steps of N environments from one actor, time-major: index `t * N + i`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RolloutChunk {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// The sending actor.
    pub actor_id: u32,
    /// Sequence number of this chunk from this actor (0, 1, …).
    pub sequence: u64,
    /// Version of the policy that chose the actions.
    pub policy_version: u64,
    /// N.
    pub num_envs: u32,
    /// H.
    pub horizon: u32,
    /// Observation length.
    pub obs_dim: u32,
    /// Action length.
    pub action_dim: u32,
    /// Raw (unnormalised) observations o_t, [H, N, obs_dim].
    pub observations: Vec<f32>,
    /// Raw (unclipped) sampled actions a_t, [H, N, action_dim].
    pub actions: Vec<f32>,
    /// Behaviour log π(a_t | o_t), [H, N].
    pub log_probs: Vec<f32>,
    /// Environment rewards r_t, [H, N].
    pub rewards: Vec<f32>,
    /// 1 where step t ended the episode in a terminal state, [H, N].
    pub terminated: Vec<u8>,
    /// 1 where step t hit the step limit, [H, N].
    pub truncated: Vec<u8>,
    /// For each truncated step, its index `t * N + i`…
    pub truncation_index: Vec<u32>,
    /// …and the final observation of the truncated episode, [len, obs_dim].
    pub truncation_observations: Vec<f32>,
    /// o_H, the observations after the last step, [N, obs_dim].
    pub last_observations: Vec<f32>,
    /// Episodes that ended inside the chunk.
    pub episodes: Vec<EpisodeReport>,
}

/// Why a chunk was refused; the label is the `reason` of the rejects counter.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
pub enum ChunkError {
    /// Another [`FORMAT_VERSION`].
    #[error("format version {0}, expected {FORMAT_VERSION}")]
    Version(u32),
    /// A field whose length does not match the declared shape.
    #[error("shape: {0}")]
    Shape(String),
    /// A NaN or infinity.
    #[error("non-finite value in `{0}`")]
    NonFinite(&'static str),
    /// A flag that is not 0 or 1, or a truncation index out of range.
    #[error("invalid flag: {0}")]
    Flag(String),
}

impl ChunkError {
    /// Metric label.
    pub fn reason(&self) -> &'static str {
        match self {
            ChunkError::Version(_) => "version",
            ChunkError::Shape(_) => "shape",
            ChunkError::NonFinite(_) => "non_finite",
            ChunkError::Flag(_) => "flag",
        }
    }
}

impl RolloutChunk {
    /// Number of transitions, H × N.
    pub fn len(&self) -> usize {
        self.horizon as usize * self.num_envs as usize
    }

    /// True when the chunk has no transitions.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks the format version, every length against the declared shape, that all
    /// numbers are finite and that flags and indices are in range. The receiver's own
    /// expectations (dimensions, known actor, policy lag) are checked by the receiver.
    pub fn validate(&self) -> Result<(), ChunkError> {
        if self.format_version != FORMAT_VERSION {
            return Err(ChunkError::Version(self.format_version));
        }
        let (n, h, d, a) = (
            self.num_envs as usize,
            self.horizon as usize,
            self.obs_dim as usize,
            self.action_dim as usize,
        );
        if n == 0 || h == 0 || d == 0 || a == 0 {
            return Err(ChunkError::Shape(
                "num_envs, horizon, obs_dim and action_dim must be positive".into(),
            ));
        }
        let len = n
            .checked_mul(h)
            .ok_or_else(|| ChunkError::Shape("num_envs × horizon overflows".into()))?;
        let want = [
            ("observations", self.observations.len(), len * d),
            ("actions", self.actions.len(), len * a),
            ("log_probs", self.log_probs.len(), len),
            ("rewards", self.rewards.len(), len),
            ("terminated", self.terminated.len(), len),
            ("truncated", self.truncated.len(), len),
            (
                "truncation_observations",
                self.truncation_observations.len(),
                self.truncation_index.len() * d,
            ),
            ("last_observations", self.last_observations.len(), n * d),
        ];
        for (name, got, expected) in want {
            if got != expected {
                return Err(ChunkError::Shape(format!(
                    "`{name}` has {got} values, expected {expected}"
                )));
            }
        }
        for (name, values) in [
            ("observations", &self.observations),
            ("actions", &self.actions),
            ("log_probs", &self.log_probs),
            ("rewards", &self.rewards),
            ("truncation_observations", &self.truncation_observations),
            ("last_observations", &self.last_observations),
        ] {
            if values.iter().any(|v| !v.is_finite()) {
                return Err(ChunkError::NonFinite(name));
            }
        }
        if self
            .terminated
            .iter()
            .chain(&self.truncated)
            .any(|&f| f > 1)
        {
            return Err(ChunkError::Flag(
                "terminated/truncated must be 0 or 1".into(),
            ));
        }
        let truncated = self.truncated.iter().filter(|&&f| f == 1).count();
        if truncated != self.truncation_index.len()
            || self
                .truncation_index
                .iter()
                .any(|&i| i as usize >= len || self.truncated[i as usize] != 1)
        {
            return Err(ChunkError::Flag(
                "truncation_index must list exactly the truncated steps".into(),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk() -> RolloutChunk {
        let (n, h, d, a) = (2usize, 3usize, 4usize, 2usize);
        let mut truncated = vec![0; n * h];
        truncated[3] = 1;
        RolloutChunk {
            format_version: FORMAT_VERSION,
            actor_id: 1,
            sequence: 0,
            policy_version: 5,
            num_envs: n as u32,
            horizon: h as u32,
            obs_dim: d as u32,
            action_dim: a as u32,
            observations: vec![0.5; n * h * d],
            actions: vec![0.1; n * h * a],
            log_probs: vec![-1.0; n * h],
            rewards: vec![0.5; n * h],
            terminated: vec![0; n * h],
            truncated,
            truncation_index: vec![3],
            truncation_observations: vec![0.0; d],
            last_observations: vec![0.0; n * d],
            episodes: vec![],
        }
    }

    #[test]
    fn a_well_formed_chunk_validates() {
        chunk().validate().unwrap();
        assert_eq!(chunk().len(), 6);
    }

    #[test]
    fn malformed_chunks_are_refused_with_a_reason() {
        let mut c = chunk();
        c.format_version = FORMAT_VERSION + 1;
        assert_eq!(c.validate().unwrap_err().reason(), "version");
        let mut c = chunk();
        c.rewards.pop();
        assert!(c.validate().unwrap_err().to_string().contains("`rewards`"));
        let mut c = chunk();
        c.actions[3] = f32::NAN;
        assert_eq!(c.validate().unwrap_err(), ChunkError::NonFinite("actions"));
        let mut c = chunk();
        c.terminated[0] = 2;
        assert_eq!(c.validate().unwrap_err().reason(), "flag");
        let mut c = chunk();
        c.truncation_index = vec![2];
        assert_eq!(c.validate().unwrap_err().reason(), "flag");
        let mut c = chunk();
        c.num_envs = 0;
        assert_eq!(c.validate().unwrap_err().reason(), "shape");
    }
}
