//! # learner — PPO on burn, fed by actors
//!
//! PPO as SPEC §10 describes it ([`ppo`], [`gae`], [`reward_scale`]), batch assembly from
//! many actors with a staleness bound, and training runs that write a run directory
//! ([`train`]). The `learner` binary's `train` spawns actors and shows progress; `eval`
//! tests a trained policy with the paper's Table 4.
//!
//! It knows nothing of the simulator's internals beyond `sim-core`'s public API.
//!
//! Tests: `cargo test -p learner` (the PPO math against hand-computed values, and a small
//! seeded learning test).

#![warn(missing_docs)]

pub mod bench;
pub mod checkpoint;
pub mod gae;
pub mod ppo;
pub mod report;
pub mod reward_scale;
pub mod train;

pub use checkpoint::{CHECKPOINT_VERSION, Checkpoint, CheckpointError, LearnerState};
pub use ppo::{Batch, PpoConfig, UpdateStats};
pub use train::{Iteration, Progress, RunSummary, TrainConfig, Trainer};
