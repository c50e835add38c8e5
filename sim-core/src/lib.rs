//! # sim-core — the world of Bingol (2025) as a fast, exact 2D simulator
//!
//! sim-core owns everything about the environment of fuzzynav: the 8 × 8 m arena, the
//! TurtleBot3 Burger's kinematics, the 360-beam LiDAR and its 4-sector reduction, static and
//! dynamic obstacles, Environments 1–4 and the multi-robot world, the 11-value state, γ and
//! θ, termination, the classic and fuzzy rewards, a general Mamdani engine, a vectorised
//! environment, the paper's Table 3 / Table 4 statistics and two classical controllers (a
//! reactive baseline and one that plans a detour round the midpoint). The `navsim` binary (feature `cli`) is its command line.
//!
//! It knows nothing of tensors, async code, networks or processes.
//!
//! Units are SI (m, s, rad); angles are wrapped to (−π, π]. Every default is the number in
//! SPEC.md; `docs/paper-to-code.md` maps the paper's equations to this crate and records
//! each interpretation choice.
//!
//! ```
//! use sim_core::{EnvKind, RewardConfig, RewardModel, StepBatch, VecEnv, WorldConfig};
//! use std::sync::Arc;
//!
//! let rewards = Arc::new(RewardModel::new(RewardConfig::default())?);
//! let mut envs = VecEnv::new(Arc::new(WorldConfig::default()), rewards, EnvKind::Env4, 8, 42)?;
//! let mut batch = StepBatch::default();
//! envs.step(&[[1.0, 0.0]; 8], &mut batch)?;
//! assert_eq!(batch.observations.len(), 8 * sim_core::STATE_DIM);
//! # Ok::<(), sim_core::ConfigError>(())
//! ```
//!
//! Tests: `cargo test -p sim-core`; benchmarks: `cargo bench -p sim-core` and
//! `navsim bench --env 4 --envs 64 --steps 200000 --json`.

#![warn(missing_docs)]

pub mod baseline;
pub mod config;
pub mod detour;
pub mod episode;
pub mod error;
pub mod fuzzy;
pub mod geometry;
pub mod lidar;
#[cfg(feature = "render")]
pub mod render;
pub mod reward;
pub mod robot;
pub mod scenario;
pub mod stats;
pub mod symmetry;
pub mod vec_env;
pub mod world;

pub use baseline::{Baseline, BaselineConfig, Controller};
pub use config::{
    LidarConfig, ObstacleConfig, ResetConfig, RobotConfig, SimConfig, TerminationConfig,
    WorldConfig,
};
pub use detour::{Detour, DetourConfig};
pub use episode::{Trace, TraceStep, evaluate};
pub use error::{ConfigError, LayoutError};
pub use fuzzy::{FuzzyError, FuzzySpec, MamdaniEngine};
pub use geometry::{Pose, Vec2, wrap_angle};
pub use reward::{
    FuzzyReward, MinChanges, Progress, RewardConfig, RewardKind, RewardModel, ZeroPolicy,
};
pub use robot::Velocity;
pub use scenario::Scenario;
pub use stats::{Counts, MeanSd, MinMaxMedian, RunningTable3, Table3, Table4, table3, table4};
pub use symmetry::{mirror_action, mirror_layout, mirror_state};
pub use vec_env::{EpisodeSummary, StepBatch, VecEnv, VecEnvState, derive_seed};
pub use world::{
    ACTION_DIM, CrashCause, EnvKind, Layout, Outcome, RobotLayout, STATE_DIM, StepInfo, World,
    WorldState,
};
