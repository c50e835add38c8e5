//! The generated gRPC code (`fuzzynav.v1`) and the moves between it and the plain types.
//!
//! The plain [`RolloutChunk`] is what the actor loop builds and the learner consumes; the
//! generated [`pb::RolloutChunk`] is its wire twin. Conversions move the vectors, they never
//! copy them. Decoding fails only where the plain type cannot hold what came (an outcome
//! that is not set, an env past 255); every other check is [`RolloutChunk::validate`]'s.

use crate::{ChunkError, EpisodeOutcome, EpisodeReport, RolloutChunk};

/// The code generated from `proto/fuzzynav/v1/fuzzynav.proto`.
#[allow(missing_docs, clippy::all)]
pub mod pb {
    tonic::include_proto!("fuzzynav.v1");

    /// The encoded descriptor set of the `.proto`, for gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("fuzzynav_descriptor");
}

impl From<EpisodeOutcome> for pb::Outcome {
    fn from(o: EpisodeOutcome) -> Self {
        match o {
            EpisodeOutcome::Arrived => pb::Outcome::Arrived,
            EpisodeOutcome::Crashed => pb::Outcome::Crashed,
            EpisodeOutcome::Timeout => pb::Outcome::Timeout,
        }
    }
}

impl From<EpisodeReport> for pb::EpisodeReport {
    fn from(e: EpisodeReport) -> Self {
        pb::EpisodeReport {
            env: e.env as u32,
            outcome: pb::Outcome::from(e.outcome) as i32,
            crash_cause: e.crash_cause.unwrap_or_default(),
            episode_return: e.episode_return,
            length: e.length,
            arrival_time: e.arrival_time,
            distance_travelled: e.distance_travelled,
        }
    }
}

impl TryFrom<pb::EpisodeReport> for EpisodeReport {
    type Error = ChunkError;

    fn try_from(e: pb::EpisodeReport) -> Result<Self, ChunkError> {
        let outcome = match pb::Outcome::try_from(e.outcome) {
            Ok(pb::Outcome::Arrived) => EpisodeOutcome::Arrived,
            Ok(pb::Outcome::Crashed) => EpisodeOutcome::Crashed,
            Ok(pb::Outcome::Timeout) => EpisodeOutcome::Timeout,
            Ok(pb::Outcome::Unspecified) | Err(_) => {
                return Err(ChunkError::Episodes(format!(
                    "episode outcome {} is not arrived, crashed or timeout",
                    e.outcome
                )));
            }
        };
        let env = u8::try_from(e.env)
            .map_err(|_| ChunkError::Episodes(format!("env {} is not 1–4", e.env)))?;
        Ok(EpisodeReport {
            env,
            outcome,
            crash_cause: (!e.crash_cause.is_empty()).then_some(e.crash_cause),
            episode_return: e.episode_return,
            length: e.length,
            arrival_time: e.arrival_time,
            distance_travelled: e.distance_travelled,
        })
    }
}

/// Builds `$ty` from chunk `$c`, moving every field but the episodes, which are `$episodes`.
macro_rules! move_chunk {
    ($c:ident => $($ty:ident)::+, episodes: $episodes:expr) => {
        $($ty)::+ {
            format_version: $c.format_version,
            actor_id: $c.actor_id,
            sequence: $c.sequence,
            policy_version: $c.policy_version,
            learner_session: $c.learner_session,
            num_envs: $c.num_envs,
            horizon: $c.horizon,
            obs_dim: $c.obs_dim,
            action_dim: $c.action_dim,
            observations: $c.observations,
            actions: $c.actions,
            log_probs: $c.log_probs,
            rewards: $c.rewards,
            terminated: $c.terminated,
            truncated: $c.truncated,
            truncation_index: $c.truncation_index,
            truncation_observations: $c.truncation_observations,
            last_observations: $c.last_observations,
            episodes: $episodes,
        }
    };
}

impl From<RolloutChunk> for pb::RolloutChunk {
    fn from(c: RolloutChunk) -> Self {
        let episodes = c.episodes.into_iter().map(Into::into).collect();
        move_chunk!(c => pb::RolloutChunk, episodes: episodes)
    }
}

impl TryFrom<pb::RolloutChunk> for RolloutChunk {
    type Error = ChunkError;

    /// Moves the fields over and checks the episode reports; call
    /// [`RolloutChunk::validate`] for the rest.
    fn try_from(c: pb::RolloutChunk) -> Result<Self, ChunkError> {
        let episodes = c
            .episodes
            .into_iter()
            .map(EpisodeReport::try_from)
            .collect::<Result<_, _>>()?;
        Ok(move_chunk!(c => RolloutChunk, episodes: episodes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    fn chunk() -> RolloutChunk {
        RolloutChunk {
            format_version: crate::FORMAT_VERSION,
            actor_id: 3,
            sequence: 7,
            policy_version: 2,
            learner_session: 0,
            num_envs: 2,
            horizon: 1,
            obs_dim: 1,
            action_dim: 1,
            observations: vec![0.25, -1.5],
            actions: vec![0.5, 0.125],
            log_probs: vec![-1.0, -2.0],
            rewards: vec![3.0, -4.0],
            terminated: vec![1, 0],
            truncated: vec![0, 1],
            truncation_index: vec![1],
            truncation_observations: vec![9.0],
            last_observations: vec![1.0, 2.0],
            episodes: vec![
                EpisodeReport {
                    env: 4,
                    outcome: EpisodeOutcome::Crashed,
                    crash_cause: Some("contact".into()),
                    episode_return: -1000.0,
                    length: 12,
                    arrival_time: None,
                    distance_travelled: 0.5,
                },
                EpisodeReport {
                    env: 4,
                    outcome: EpisodeOutcome::Timeout,
                    crash_cause: None,
                    episode_return: 80.0,
                    length: 512,
                    arrival_time: None,
                    distance_travelled: 3.25,
                },
            ],
        }
    }

    #[test]
    fn a_chunk_survives_the_wire_unchanged() {
        let bytes = pb::RolloutChunk::from(chunk()).encode_to_vec();
        let back = RolloutChunk::try_from(pb::RolloutChunk::decode(&bytes[..]).unwrap()).unwrap();
        assert_eq!(back, chunk());
        back.validate().unwrap();
    }

    #[test]
    fn a_report_that_the_plain_type_cannot_hold_does_not_convert() {
        let mut wire = pb::RolloutChunk::from(chunk());
        wire.episodes[0].outcome = 0;
        let err = RolloutChunk::try_from(wire).unwrap_err();
        assert!(matches!(err, ChunkError::Episodes(_)));
        let mut wire = pb::RolloutChunk::from(chunk());
        wire.episodes[0].env = 300;
        assert!(
            RolloutChunk::try_from(wire)
                .unwrap_err()
                .to_string()
                .contains("env 300")
        );
        // What it can hold converts, and validation refuses it: the one check.
        let mut wire = pb::RolloutChunk::from(chunk());
        wire.episodes[0].env = 9;
        wire.episodes[1].episode_return = f32::NAN;
        let plain = RolloutChunk::try_from(wire).unwrap();
        assert!(matches!(
            plain.validate().unwrap_err(),
            ChunkError::Episodes(_)
        ));
    }

    #[test]
    fn the_descriptor_set_names_both_services() {
        let has = |name: &str| {
            pb::FILE_DESCRIPTOR_SET
                .windows(name.len())
                .any(|w| w == name.as_bytes())
        };
        assert!(has("fuzzynav.v1") && has("Learner") && has("Policy"));
    }
}
