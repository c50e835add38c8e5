//! Property tests of every decoder a peer's bytes reach — the shared-memory rollout and
//! policy frames and the protobuf chunk — with chunks of random shapes, flags and reports:
//! every valid chunk survives both encodings unchanged and validates on arrival; arbitrary
//! bytes, and a valid frame with any byte changed, give an error or a chunk, never a panic.

use proptest::collection::vec;
use proptest::prelude::*;
use prost::Message;

use proto::shm::{decode_policy, decode_rollout, rollout_frame_len, write_rollout};
use proto::{EpisodeOutcome, EpisodeReport, FORMAT_VERSION, RolloutChunk, pb};

/// One step's flags: 0 running, 1 terminated (arrived or crashed), 2 truncated.
fn ends() -> impl Strategy<Value = u8> {
    prop_oneof![6 => Just(0u8), 1 => Just(1u8), 1 => Just(2u8)]
}

fn report(outcome: EpisodeOutcome, length: u32, ret: f32) -> EpisodeReport {
    EpisodeReport {
        env: 1 + (length % 4) as u8,
        outcome,
        crash_cause: (outcome == EpisodeOutcome::Crashed).then(|| "contact".to_string()),
        episode_return: ret,
        length,
        arrival_time: (outcome == EpisodeOutcome::Arrived).then_some(length as f32 * 0.1),
        distance_travelled: ret.abs(),
    }
}

/// Valid chunks: any shape up to 4 × 6 × 5 × 3, finite values, episodes ending anywhere
/// with the reports and truncation observations that go with them.
fn chunks() -> impl Strategy<Value = RolloutChunk> {
    (1usize..=4, 1usize..=6, 1usize..=5, 1usize..=3).prop_flat_map(|(n, h, d, a)| {
        let len = n * h;
        let value = -1e3f32..1e3;
        (
            (any::<u32>(), any::<u64>(), any::<u64>()),
            vec(value.clone(), len * d),
            vec(value.clone(), len * a),
            vec(-50f32..0.0, len),
            vec(value.clone(), len),
            vec(ends(), len),
            vec(value.clone(), len * d),
            vec(value, n * d),
        )
            .prop_map(move |(ids, obs, act, logp, rew, ends, trunc_pool, last)| {
                let mut chunk = RolloutChunk {
                    format_version: FORMAT_VERSION,
                    actor_id: ids.0,
                    sequence: ids.1,
                    policy_version: ids.2,
                    learner_session: 0,
                    num_envs: n as u32,
                    horizon: h as u32,
                    obs_dim: d as u32,
                    action_dim: a as u32,
                    observations: obs,
                    actions: act,
                    log_probs: logp,
                    rewards: rew,
                    terminated: ends.iter().map(|&e| u8::from(e == 1)).collect(),
                    truncated: ends.iter().map(|&e| u8::from(e == 2)).collect(),
                    truncation_index: vec![],
                    truncation_observations: vec![],
                    last_observations: last,
                    episodes: vec![],
                };
                for (k, &e) in ends.iter().enumerate() {
                    let length = 1 + k as u32;
                    match e {
                        1 => {
                            let outcome = if k % 2 == 0 {
                                EpisodeOutcome::Arrived
                            } else {
                                EpisodeOutcome::Crashed
                            };
                            chunk
                                .episodes
                                .push(report(outcome, length, chunk.rewards[k]));
                        }
                        2 => {
                            chunk.truncation_index.push(k as u32);
                            chunk
                                .truncation_observations
                                .extend_from_slice(&trunc_pool[k * d..(k + 1) * d]);
                            chunk.episodes.push(report(
                                EpisodeOutcome::Timeout,
                                length,
                                chunk.rewards[k],
                            ));
                        }
                        _ => {}
                    }
                }
                chunk
            })
    })
}

fn frame(chunk: &RolloutChunk) -> Vec<u8> {
    let mut out = vec![0; rollout_frame_len(chunk)];
    write_rollout(chunk, &mut out);
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn a_valid_chunk_survives_shared_memory_and_protobuf_unchanged(chunk in chunks()) {
        chunk.validate().unwrap();
        prop_assert_eq!(&decode_rollout(&frame(&chunk)).unwrap(), &chunk);
        let bytes = pb::RolloutChunk::from(chunk.clone()).encode_to_vec();
        let wire = pb::RolloutChunk::decode(bytes.as_slice()).unwrap();
        prop_assert_eq!(&RolloutChunk::try_from(wire).unwrap(), &chunk);
    }

    #[test]
    fn a_frame_with_any_byte_changed_decodes_or_errs_without_panicking(
        chunk in chunks(),
        at in any::<prop::sample::Index>(),
        byte in any::<u8>(),
    ) {
        let mut bytes = frame(&chunk);
        let i = at.index(bytes.len());
        bytes[i] = byte;
        if let Ok(decoded) = decode_rollout(&bytes) {
            let _ = decoded.validate();
        }
        let mut wire = pb::RolloutChunk::from(chunk).encode_to_vec();
        let i = at.index(wire.len());
        wire[i] = byte;
        if let Ok(decoded) = pb::RolloutChunk::decode(wire.as_slice()) {
            let _ = RolloutChunk::try_from(decoded);
        }
    }

    #[test]
    fn arbitrary_bytes_never_panic_a_decoder(bytes in vec(any::<u8>(), 0..2048)) {
        let _ = decode_rollout(&bytes);
        let _ = decode_policy(&bytes);
        if let Ok(wire) = pb::RolloutChunk::decode(bytes.as_slice()) {
            let _ = RolloutChunk::try_from(wire);
        }
        let _ = pb::PolicyChunk::decode(bytes.as_slice());
        let _ = pb::RegisterRequest::decode(bytes.as_slice());
    }

    /// A frame whose header is right and whose body is random: the field block's counts
    /// can announce anything, and must never allocate or read beyond the frame.
    #[test]
    fn a_well_headed_frame_with_a_random_body_never_panics(body in vec(any::<u8>(), 0..512)) {
        let mut bytes = frame(&chunks_one());
        bytes.truncate(proto::shm::HEADER_BYTES);
        bytes[8..16].copy_from_slice(&(body.len() as u64).to_le_bytes());
        bytes.extend_from_slice(&body);
        let _ = decode_rollout(&bytes);
    }
}

/// The smallest valid chunk, for its header.
fn chunks_one() -> RolloutChunk {
    RolloutChunk {
        format_version: FORMAT_VERSION,
        actor_id: 0,
        sequence: 0,
        policy_version: 0,
        learner_session: 0,
        num_envs: 1,
        horizon: 1,
        obs_dim: 1,
        action_dim: 1,
        observations: vec![0.0],
        actions: vec![0.0],
        log_probs: vec![0.0],
        rewards: vec![0.0],
        terminated: vec![0],
        truncated: vec![0],
        truncation_index: vec![],
        truncation_observations: vec![],
        last_observations: vec![0.0],
        episodes: vec![],
    }
}
