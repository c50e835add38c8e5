//! Checkpoints: everything a run needs to continue exactly where it stopped.
//!
//! A checkpoint is a directory of four files:
//!
//! | file | holds |
//! |---|---|
//! | `learner.json` | format version, resolved config, counters, normaliser and its per-version snapshots, reward scaler, shuffle RNG, one letter per episode so far (its outcome, for Table 3), the episodes not yet written to the run's `episodes.csv`, each actor's [`ActorResume`] |
//! | `model.bpk` | actor and critic weights (burnpack, with their parameter ids) |
//! | `optimizer.bpk` | Adam's moments and step counts, keyed by those ids (burnpack) |
//! | `policy.blob` | the current policy, loadable by `learner eval` and actors |
//! | `selected.blob` | only in runs that validate: the best validated policy so far |
//!
//! It is written to `<dir>.tmp`, synced, and swapped in only once complete; the one it
//! replaces stays as `<dir>.old`, the last good checkpoint, which `load` falls back to when
//! `<dir>` is missing or damaged. A crash at any moment of a save leaves one that loads.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use actor::ActorResume;
use policy::ObsNormalizer;
use proto::EpisodeReport;
use sim_core::RunningTable3;

use crate::config::TrainConfig;
use crate::progress::Validation;
use crate::reward_scale::RewardScaler;

/// Version of the checkpoint layout this learner writes. It reads this one and
/// [`OLDEST_CHECKPOINT_VERSION`] on; a checkpoint of any other version is refused.
pub const CHECKPOINT_VERSION: u32 = 2;

/// The oldest layout still read: version 1 kept Table 3 as one letter per episode.
pub const OLDEST_CHECKPOINT_VERSION: u32 = 1;

/// The learner's state besides the tensors (`learner.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnerState {
    /// [`CHECKPOINT_VERSION`] at save time.
    pub format_version: u32,
    /// The run's resolved config.
    pub config: TrainConfig,
    /// Policy version (PPO updates done).
    pub version: u64,
    /// Environment steps consumed.
    pub env_steps: u64,
    /// Chunks dropped as stale.
    pub stale_dropped: u64,
    /// Chunks rejected as malformed.
    pub rejected: u64,
    /// The running observation normaliser.
    pub normalizer: ObsNormalizer,
    /// Normaliser snapshots of the versions actors may still be using.
    pub snapshots: BTreeMap<u64, ObsNormalizer>,
    /// Reward scaler with each stream's running return.
    pub scaler: RewardScaler,
    /// Minibatch shuffle RNG.
    pub rng: rand_pcg::Pcg64Mcg,
    /// Table 3 over every episode so far, in the same few hundred bytes however long the
    /// run. Absent in format-1 checkpoints, which hold `outcomes` instead.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub table3: Option<RunningTable3>,
    /// Table 3 as it stood when the episode count reached the run's episode budget, when
    /// the last update finished episodes past it (Table 3 is over the budget's episodes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub table3_at_budget: Option<RunningTable3>,
    /// Format 1 only: every finished episode's outcome, in order, one letter each
    /// (`A`rrived, `C`rashed, `T`imeout) — or, empty there, `episodes` held every episode.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub outcomes: String,
    /// The episodes not yet in the run's `episodes.csv`, in order: the run's last ones.
    /// Empty when the trainer writes an episode log (what `learner train` does), so episode
    /// reports do not pile up in checkpoints; every episode when it does not.
    pub episodes: Vec<EpisodeReport>,
    /// Each actor's state as of its last consumed chunk.
    pub actors: Vec<ActorResume>,
    /// True when `actors` match the learner exactly (synchronous runs); false when actors ran
    /// ahead of the last update, so a resume continues them from their latest state.
    pub exact: bool,
    /// The best validation so far, of the policy in `selected.blob` (runs that validate).
    #[serde(default)]
    pub selected: Option<Validation>,
}

/// A checkpoint in memory: the state and the binary parts.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// `learner.json`.
    pub state: LearnerState,
    /// `model.bpk`.
    pub model: Vec<u8>,
    /// `optimizer.bpk`.
    pub optimizer: Vec<u8>,
    /// `policy.blob`.
    pub policy: Vec<u8>,
    /// `selected.blob`, present exactly when `state.selected` is.
    pub selected: Option<Vec<u8>>,
}

/// Why a checkpoint could not be saved or loaded.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// `learner.json` is not a learner state.
    #[error("{path}: not a fuzzynav learner state: {reason}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A checkpoint of another layout version.
    #[error(
        "{path}: checkpoint format {found}, this learner reads {OLDEST_CHECKPOINT_VERSION} to {CHECKPOINT_VERSION}"
    )]
    Version {
        /// The file.
        path: PathBuf,
        /// The version it holds.
        found: u32,
    },
}

/// `<dir>.old`: the checkpoint before the one in `dir`.
fn previous(dir: &Path) -> PathBuf {
    dir.with_extension("old")
}

/// Writes `bytes` to `path` and waits until they are on disk.
fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    use std::io::Write;
    let mut f = std::fs::File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))
}

/// Syncs a directory, so that the names in it (a rename) are on disk.
fn sync_dir(dir: &Path) -> Result<(), CheckpointError> {
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(dir))
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Checkpoint {
    /// Writes the checkpoint to `dir` so that a crash at any moment leaves a loadable one:
    /// the files go to `<dir>.tmp` and are synced; the checkpoint in `dir` becomes
    /// `<dir>.old`, the new one `dir`, and the parent directory is synced. `<dir>.old`
    /// stays as the last good checkpoint before this one, for [`Checkpoint::load`] to fall
    /// back to.
    pub fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
        let tmp = dir.with_extension("tmp");
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        let json = serde_json::to_vec(&self.state).map_err(|e| CheckpointError::Corrupt {
            path: tmp.join("learner.json"),
            reason: e.to_string(),
        })?;
        for (name, bytes) in [
            ("learner.json", &json),
            ("model.bpk", &self.model),
            ("optimizer.bpk", &self.optimizer),
            ("policy.blob", &self.policy),
        ]
        .into_iter()
        .chain(self.selected.as_ref().map(|b| ("selected.blob", b)))
        {
            let path = tmp.join(name);
            write_synced(&path, bytes)?;
        }
        sync_dir(&tmp)?;
        let old = previous(dir);
        if dir.exists() {
            if old.exists() {
                std::fs::remove_dir_all(&old).map_err(io(&old))?;
            }
            std::fs::rename(dir, &old).map_err(io(dir))?;
        }
        std::fs::rename(&tmp, dir).map_err(io(&tmp))?;
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            sync_dir(parent)?;
        }
        Ok(())
    }

    /// Reads the checkpoint in `dir`, or — when it is missing or does not load (a crash
    /// between the two renames of [`Checkpoint::save`], a damaged file) — the last good one
    /// before it, `<dir>.old`, with a warning. The error is the one of `dir` when neither
    /// loads.
    pub fn load(dir: &Path) -> Result<Self, CheckpointError> {
        match Self::load_exact(dir) {
            Ok(c) => Ok(c),
            Err(e) => {
                let old = previous(dir);
                match Self::load_exact(&old) {
                    Ok(c) if old.exists() => {
                        tracing::warn!(
                            error = %e,
                            fallback = %old.display(),
                            "the checkpoint does not load; continuing from the one before it"
                        );
                        Ok(c)
                    }
                    _ => Err(e),
                }
            }
        }
    }

    /// Whether `dir` or the last good checkpoint before it exists: a run lives there.
    pub fn exists(dir: &Path) -> bool {
        dir.exists() || previous(dir).exists()
    }

    /// Reads exactly the checkpoint in `dir`; refuses other format versions and corrupt
    /// state. The binary parts are checked when they are loaded into a model.
    fn load_exact(dir: &Path) -> Result<Self, CheckpointError> {
        let read = |name: &str| {
            let path = dir.join(name);
            std::fs::read(&path).map_err(|source| CheckpointError::Io { path, source })
        };
        let path = dir.join("learner.json");
        let json = read("learner.json")?;
        // The version first, alone: a checkpoint of another layout gets a version error,
        // not a confusing field error. (Not via serde_json::Value: it cannot hold the u128
        // RNG states.)
        #[derive(Deserialize)]
        struct Head {
            format_version: Option<u32>,
        }
        let corrupt = |e: serde_json::Error| CheckpointError::Corrupt {
            path: path.clone(),
            reason: e.to_string(),
        };
        let head: Head = serde_json::from_slice(&json).map_err(corrupt)?;
        match head.format_version {
            Some(OLDEST_CHECKPOINT_VERSION..=CHECKPOINT_VERSION) => {}
            Some(found) => return Err(CheckpointError::Version { path, found }),
            None => {
                return Err(CheckpointError::Corrupt {
                    path,
                    reason: "no format_version".into(),
                });
            }
        }
        let state: LearnerState = serde_json::from_slice(&json).map_err(corrupt)?;
        let selected = match state.selected {
            Some(_) => Some(read("selected.blob")?),
            None => None,
        };
        Ok(Self {
            state,
            model: read("model.bpk")?,
            optimizer: read("optimizer.bpk")?,
            policy: read("policy.blob")?,
            selected,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checkpoint(version: u64) -> Checkpoint {
        let trainer = crate::Trainer::new(TrainConfig {
            preset: "8".into(),
            ..TrainConfig::default()
        })
        .unwrap();
        let mut c = trainer.checkpoint().unwrap();
        c.state.version = version;
        c
    }

    #[test]
    fn a_crash_between_the_renames_leaves_the_previous_checkpoint_loadable() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("checkpoint");
        checkpoint(1).save(&dir).unwrap();
        assert!(Checkpoint::exists(&dir));
        // The moment after `dir` became `<dir>.old` and before the new one took its name.
        std::fs::rename(&dir, previous(&dir)).unwrap();
        assert!(Checkpoint::exists(&dir), "a run still lives here");
        assert_eq!(Checkpoint::load(&dir).unwrap().state.version, 1);
        // The next save takes over from there.
        checkpoint(2).save(&dir).unwrap();
        assert_eq!(Checkpoint::load(&dir).unwrap().state.version, 2);
    }

    #[test]
    fn a_damaged_checkpoint_falls_back_to_the_last_good_one() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("checkpoint");
        checkpoint(1).save(&dir).unwrap();
        checkpoint(2).save(&dir).unwrap();
        assert_eq!(Checkpoint::load(&dir).unwrap().state.version, 2);
        std::fs::write(dir.join("learner.json"), b"{ torn").unwrap();
        assert_eq!(Checkpoint::load(&dir).unwrap().state.version, 1);
        // Without a good one before it, the error names the damaged file.
        std::fs::remove_dir_all(previous(&dir)).unwrap();
        let e = Checkpoint::load(&dir).err().unwrap().to_string();
        assert!(e.contains("learner.json"), "{e}");
        assert!(!Checkpoint::exists(&tmp.path().join("none")));
    }
}
