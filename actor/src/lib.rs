//! # actor — simulators, batched inference and rollout chunks
//!
//! An actor holds N environments ([`sim_core::VecEnv`]) and the newest policy it has seen.
//! It steps all N with one batched forward pass on a non-autodiff device, samples actions
//! from the Gaussian policy, and every H steps sends a [`proto::RolloutChunk`] through a
//! [`Transport`]. The loop is the same whatever the transport: the in-process channel
//! ([`channel`]), iceoryx2 shared memory ([`shm`]) or gRPC ([`grpc`]); the `actor` binary
//! ([`cli`]) runs it as a process that finds its learner, and finds it again after a restart.
//!
//! It knows nothing of PPO or of serving.

#![warn(missing_docs)]

pub mod channel;
pub mod cli;
pub mod grpc;
pub mod remote;
pub mod rollout;
pub mod shm;

pub use channel::{InProcess, LearnerEnd, in_process};
pub use grpc::GrpcTransport;
pub use remote::{Remote, RemoteConfig};
pub use rollout::{ActorConfig, ActorError, ActorLoop, ActorResume, ChunkTimings, CollectTimings};
pub use shm::ShmTransport;

use proto::PolicyUpdate;
use thiserror::Error;

/// Why a transport could not carry a message.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum TransportError {
    /// The learner is gone (its end was dropped); the actor stops or reconnects.
    #[error("the learner has disconnected")]
    Disconnected,
}

/// The actor's side of a connection to the learner.
pub trait Transport: Send {
    /// Sends one chunk. May wait while the learner's queue is full (backpressure); fails
    /// only when the learner is gone.
    fn send(&mut self, chunk: proto::RolloutChunk) -> Result<(), TransportError>;

    /// The newest policy published since the last call, if any; never waits.
    fn try_policy(&mut self) -> Option<PolicyUpdate>;

    /// Waits for a policy newer than `version`; fails when the learner is gone.
    fn wait_policy(&mut self, version: Option<u64>) -> Result<PolicyUpdate, TransportError>;

    /// True when the learner keeps the actor's resume state (for exact checkpoints); the
    /// actor then calls [`Transport::save_resume`] before every send.
    fn keeps_resume(&self) -> bool {
        false
    }

    /// Hands the learner the actor's state as of the chunk about to be sent.
    fn save_resume(&mut self, _state: ActorResume) {}
}
