//! # proto — the contract between actors and the learner
//!
//! The messages every transport carries, whatever it is (the in-process channel, shared
//! memory, gRPC): rollout chunks with their finished-episode reports, and the checks a
//! receiver runs before trusting one. `proto/fuzzynav/v1/fuzzynav.proto` is the contract;
//! [`wire::pb`] is the code generated from it (with protox: no system `protoc`).
//!
//! It knows nothing of simulation or learning logic: these are plain data.

#![warn(missing_docs)]

use std::sync::Arc;

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub mod metrics;
pub mod shm;
pub mod wire;

pub use wire::pb;

/// Version of the message layout; receivers refuse other versions.
pub const FORMAT_VERSION: u32 = 2;

/// How often both ends of a gRPC connection ping an idle peer (HTTP/2 keepalive), and the
/// TCP keepalive time: a peer gone behind a partition or a half-open socket is found within
/// this plus [`KEEPALIVE_TIMEOUT`], not after the kernel's retransmission limit (≈ 15 min).
pub const KEEPALIVE_INTERVAL: std::time::Duration = std::time::Duration::from_secs(10);

/// How long a keepalive ping may go unanswered before the connection is closed.
pub const KEEPALIVE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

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
    /// `RegisterResponse.learner_session` of the learner process whose policy that is: a
    /// learner's versions count on across `--resume`, so the version alone does not name
    /// a policy. A learner refuses a chunk of another session (`another_learner`). Only
    /// the gRPC message carries it: a shared-memory namespace and the in-process channel
    /// belong to one learner process, whose ingest fills it in.
    pub learner_session: u64,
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

/// Longest crash cause an episode report may name (bytes).
pub const MAX_CRASH_CAUSE: usize = 32;

/// A new policy as every transport delivers it, learner → actors: the version and the
/// encoded policy blob (the `policy` crate's `PolicyBlob`), shared rather than copied
/// between the transports that broadcast it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PolicyUpdate {
    /// Policy version: the learner's update counter.
    pub version: u64,
    /// The encoded blob.
    pub blob: Arc<Vec<u8>>,
}

/// Why a chunk is not a valid chunk of the contract (the learner counts each as a reject
/// reason of its own).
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
    /// The episode reports disagree with the chunk's flags or are not valid reports.
    #[error("episode reports: {0}")]
    Episodes(String),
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
    /// numbers are finite, that flags and indices are in range, and that the episode
    /// reports match the steps that ended episodes. The receiver's own expectations
    /// (dimensions, plausible values, known actor, policy lag) are the learner's ingest
    /// hub's.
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
        let times = |count: usize, width: usize| {
            count
                .checked_mul(width)
                .ok_or_else(|| ChunkError::Shape("the declared shape overflows".into()))
        };
        let want = [
            ("observations", self.observations.len(), times(len, d)?),
            ("actions", self.actions.len(), times(len, a)?),
            ("log_probs", self.log_probs.len(), len),
            ("rewards", self.rewards.len(), len),
            ("terminated", self.terminated.len(), len),
            ("truncated", self.truncated.len(), len),
            (
                "truncation_observations",
                self.truncation_observations.len(),
                times(self.truncation_index.len(), d)?,
            ),
            (
                "last_observations",
                self.last_observations.len(),
                times(n, d)?,
            ),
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
        if self
            .terminated
            .iter()
            .zip(&self.truncated)
            .any(|(&t, &u)| t == 1 && u == 1)
        {
            return Err(ChunkError::Flag(
                "a step cannot be both terminated and truncated".into(),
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
        self.validate_episodes(truncated)
    }

    /// Every step that ends an episode reports it: one arrival or crash per terminal step,
    /// one timeout per truncated step, each a well-formed report.
    fn validate_episodes(&self, truncated: usize) -> Result<(), ChunkError> {
        for e in &self.episodes {
            if !(1..=4).contains(&e.env) {
                return Err(ChunkError::Episodes(format!("env {} is not 1–4", e.env)));
            }
            if e.length == 0 {
                return Err(ChunkError::Episodes("an episode of 0 steps".into()));
            }
            // A cause is a word like `contact` or `gamma`: it ends up in CSV files and logs.
            if let Some(cause) = &e.crash_cause
                && (cause.is_empty()
                    || cause.len() > MAX_CRASH_CAUSE
                    || !cause.bytes().all(|b| b.is_ascii_lowercase() || b == b'_'))
            {
                return Err(ChunkError::Episodes(format!(
                    "crash cause of {} bytes is not a lowercase word of at most {MAX_CRASH_CAUSE}",
                    cause.len()
                )));
            }
            if !e.episode_return.is_finite()
                || !e.distance_travelled.is_finite()
                || e.arrival_time.is_some_and(|t| !t.is_finite())
            {
                return Err(ChunkError::NonFinite("episodes"));
            }
        }
        let terminal = self.terminated.iter().filter(|&&f| f == 1).count();
        let timeouts = self
            .episodes
            .iter()
            .filter(|e| e.outcome == EpisodeOutcome::Timeout)
            .count();
        let ends = self.episodes.len() - timeouts;
        if ends != terminal || timeouts != truncated {
            return Err(ChunkError::Episodes(format!(
                "{ends} arrivals and crashes and {timeouts} timeouts reported for {terminal} \
                 terminal and {truncated} truncated steps"
            )));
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
            learner_session: 0,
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
            episodes: vec![report(EpisodeOutcome::Timeout)],
        }
    }

    #[test]
    fn a_well_formed_chunk_validates() {
        chunk().validate().unwrap();
        assert_eq!(chunk().len(), 6);
    }

    #[test]
    fn a_declared_shape_that_overflows_is_refused_not_a_panic() {
        let mut c = chunk();
        (c.num_envs, c.horizon, c.obs_dim) = (u32::MAX, 4, u32::MAX);
        assert!(
            matches!(c.validate().unwrap_err(), ChunkError::Shape(m) if m.contains("overflows"))
        );
    }

    #[test]
    fn malformed_chunks_are_refused_with_a_reason() {
        let mut c = chunk();
        c.format_version = FORMAT_VERSION + 1;
        assert!(matches!(c.validate().unwrap_err(), ChunkError::Version(_)));
        let mut c = chunk();
        c.rewards.pop();
        assert!(c.validate().unwrap_err().to_string().contains("`rewards`"));
        let mut c = chunk();
        c.actions[3] = f32::NAN;
        assert_eq!(c.validate().unwrap_err(), ChunkError::NonFinite("actions"));
        let mut c = chunk();
        c.terminated[0] = 2;
        assert!(matches!(c.validate().unwrap_err(), ChunkError::Flag(_)));
        let mut c = chunk();
        c.truncation_index = vec![2];
        assert!(matches!(c.validate().unwrap_err(), ChunkError::Flag(_)));
        let mut c = chunk();
        c.num_envs = 0;
        assert!(matches!(c.validate().unwrap_err(), ChunkError::Shape(_)));
        let mut c = chunk();
        c.terminated[3] = 1;
        assert!(matches!(c.validate().unwrap_err(), ChunkError::Flag(_)));
    }

    fn report(outcome: EpisodeOutcome) -> EpisodeReport {
        EpisodeReport {
            env: 2,
            outcome,
            crash_cause: None,
            episode_return: 12.5,
            length: 40,
            arrival_time: None,
            distance_travelled: 1.5,
        }
    }

    #[test]
    fn episode_reports_must_match_the_steps_that_ended_episodes() {
        // The fixture truncates step 3 and reports its timeout; without the report:
        let mut c = chunk();
        c.episodes.clear();
        let e = c.validate().unwrap_err();
        assert!(matches!(e, ChunkError::Episodes(_)));
        assert!(
            e.to_string()
                .contains("0 timeouts reported for 0 terminal and 1 truncated")
        );
        let mut c = chunk();
        // A crash where no step terminated, or an arrival reported as a timeout.
        c.episodes.push(report(EpisodeOutcome::Crashed));
        assert!(matches!(c.validate().unwrap_err(), ChunkError::Episodes(_)));
        c.terminated[0] = 1;
        c.validate().unwrap();
        c.episodes[1].outcome = EpisodeOutcome::Timeout;
        assert!(matches!(c.validate().unwrap_err(), ChunkError::Episodes(_)));
    }

    #[test]
    fn a_malformed_episode_report_is_refused() {
        let good = chunk();
        let mut c = good.clone();
        c.episodes[0].env = 9;
        assert!(c.validate().unwrap_err().to_string().contains("env 9"));
        let mut c = good.clone();
        c.episodes[0].length = 0;
        assert!(matches!(c.validate().unwrap_err(), ChunkError::Episodes(_)));
        let mut c = good.clone();
        c.episodes[0].episode_return = f32::NAN;
        assert_eq!(c.validate().unwrap_err(), ChunkError::NonFinite("episodes"));
        let mut c = good.clone();
        c.episodes[0].crash_cause = Some("contact, then \"quoted\"\nnewline".into());
        assert!(matches!(c.validate().unwrap_err(), ChunkError::Episodes(_)));
        let mut c = good.clone();
        c.episodes[0].crash_cause = Some("x".repeat(MAX_CRASH_CAUSE + 1));
        assert!(matches!(c.validate().unwrap_err(), ChunkError::Episodes(_)));
        let mut c = good.clone();
        c.episodes[0].crash_cause = Some("gamma_and_contact".into());
        c.validate().unwrap();
        let mut c = good;
        c.episodes[0].arrival_time = Some(f32::INFINITY);
        assert_eq!(c.validate().unwrap_err(), ChunkError::NonFinite("episodes"));
    }
}
