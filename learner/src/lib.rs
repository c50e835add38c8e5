//! # learner — PPO on burn, fed by actors
//!
//! PPO as SPEC §10 describes it ([`ppo`], [`gae`], [`reward_scale`]), batch assembly from
//! many actors with a staleness bound, training runs ([`config`], [`train`], [`progress`])
//! and the directory they write ([`run_dir`]), exact checkpoints ([`checkpoint`]), the
//! paper's training figures ([`report`]), hyperparameter sweeps over seeds ([`sweep`]), the
//! throughput benchmark ([`bench`]), and the distributed side: the one ingest path every
//! chunk takes ([`hub`]), the gRPC `Learner` service ([`grpc`]) on bounded connections
//! ([`connections`]), gRPC health that follows
//! the trainer and the inference thread ([`health`]), iceoryx2 shared memory ([`shm`]),
//! supervised actor processes ([`supervise`]) tied together by [`cluster`], with Prometheus
//! metrics ([`metrics`]); a soak mode that runs such a cluster with churning actors and
//! samples what could leak ([`soak`]). The `learner` command line ([`cli`]): `train` spawns and
//! supervises actors and shows progress; `eval` tests a trained policy with the paper's
//! Table 4.
//!
//! It knows nothing of the simulator's internals beyond `sim-core`'s public API.
//!
//! Tests: `cargo test --workspace` (the PPO math against hand-computed values, checkpoint →
//! resume equality, the CLI as a user runs it, the gRPC service over a real socket, and a
//! small seeded learning test).

#![warn(missing_docs)]

pub mod bench;
pub mod bench_policy;
pub mod bench_transport;
pub mod checkpoint;
pub mod cli;
pub mod cluster;
pub mod config;
pub mod connections;
pub mod fused;
pub mod gae;
pub mod grpc;
pub mod health;
pub mod hub;
pub mod metrics;
pub mod policy_service;
pub mod ppo;
pub mod progress;
pub mod report;
pub mod reward_scale;
pub mod run_dir;
pub mod shm;
pub mod soak;
pub mod supervise;
pub mod sweep;
pub mod train;

pub use checkpoint::{CHECKPOINT_VERSION, Checkpoint, CheckpointError, LearnerState};
pub use config::{LocalTransport, TrainConfig};
pub use ppo::{Batch, PpoConfig, UpdateStats};
pub use progress::{Iteration, Progress, RunSummary, Validation};
pub use train::{Source, Trainer};
