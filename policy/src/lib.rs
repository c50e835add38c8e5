//! # policy — fuzzynav's agent
//!
//! The actor and critic networks (separate ReLU MLPs, burn modules), the Gaussian policy
//! with a state-independent log-std, orthogonal initialisation, the input encoding (the
//! features the network computes from the state), the running observation normaliser, and
//! the **policy blob**: actor weights + encoding + normaliser + version + preset in one
//! versioned, checksummed byte string that an actor, a server or a checkpoint can load —
//! and [`LoadedPolicy`], the one way to act with a loaded blob; [`host`] runs the same MLPs'
//! forward and backward passes on the host, without burn's per-operation overhead.
//!
//! Following CleanRL's agent, the networks answer two questions: the value of states
//! ([`ActorCritic::value`]) and the action distribution of states
//! ([`Actor::forward`] → mean, with [`Actor::log_std`]); [`gaussian`] turns those into
//! log-probabilities and entropies.
//!
//! It knows nothing of transports or of PPO.
//!
//! Tests: `cargo test -p policy`.

#![warn(missing_docs)]

pub mod blob;
pub mod encoding;
pub mod error;
pub mod gaussian;
pub mod host;
pub mod inference;
pub mod init;
pub mod net;
pub mod normalizer;
pub mod preset;
pub mod prior;

pub use blob::{BLOB_FORMAT_VERSION, PolicyBlob, PolicyHeader};
pub use encoding::Encoding;
pub use error::PolicyError;
pub use inference::LoadedPolicy;
pub use net::{Actor, ActorCritic, Critic, Mlp, flat_parameters};
pub use normalizer::{ObsNormalizer, RunningMeanStd};
pub use preset::{Activation, Preset};
pub use prior::Prior;

/// The burn device type used throughout (burn 0.22 dispatches backends at run time).
pub type Device = burn::tensor::Device;
