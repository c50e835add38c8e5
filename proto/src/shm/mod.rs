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
//! Bodies are laid out for copying, not parsing — shared memory exists to avoid
//! serialisation. A policy's body is its version (u64) and the encoded blob. A rollout's is a 48-byte little-endian field block followed by the arrays of
//! [`RolloutChunk`] in this order, each packed:
//!
//! | field block (u32 unless noted) | arrays |
//! | --- | --- |
//! | format_version, actor_id, sequence (u64), policy_version (u64), num_envs, horizon, obs_dim, action_dim, truncations, episode_bytes | observations, actions, log_probs, rewards, truncation_index (u32), truncation_observations, last_observations (f32 unless noted), terminated, truncated (u8), episodes (a protobuf `RolloutChunk` with only `episodes` set) |
//!
//! Every length follows from the field block; a frame whose size disagrees is refused
//! before anything is allocated. The receiver then runs the same [`crate::RolloutChunk::validate`]
//! as for gRPC. The service names of a run live here too: every actor and the learner
//! derive them from the run's namespace, and so do the services themselves ([`Services`]:
//! the iceoryx2 flavour, the limits, nodes, cleanup and publishing), which both sides open
//! the same way.

mod frame;
mod services;

pub use frame::*;
pub use services::*;
