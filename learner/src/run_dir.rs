//! A run directory: what `learner train` writes and `eval`, `report`, `render`, `serve`,
//! `sweep` and `summarize` read, in one place.
//!
//! | file | written | what |
//! | --- | --- | --- |
//! | `config.toml` | at the start | the resolved [`TrainConfig`] |
//! | `checkpoint/` | every `checkpoint_every` updates and at the end | [`crate::Checkpoint`] |
//! | `updates.jsonl` | after every update (appended across resumes) | one [`crate::Progress`] per line |
//! | `episodes.csv` | at the end | every training episode, in order |
//! | `policy.blob` | at the end | the trained policy |
//! | `summary.json` | at the end (also when stopped by a signal) | [`RunSummary`] |
//! | `learner.addr` | once actors can connect | the gRPC address the learner bound |

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use thiserror::Error;

use proto::EpisodeReport;

use crate::config::TrainConfig;
use crate::progress::RunSummary;

/// Why a run directory could not be read or written.
#[derive(Debug, Error)]
pub enum RunDirError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A file holds something else than what `learner train` writes.
    #[error("{path}: {reason}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// The header of `episodes.csv`.
pub const EPISODES_HEADER: &str =
    "episode,env,outcome,crash_cause,return,length,arrival_time,distance";

/// One run's directory.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunDir {
    path: PathBuf,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RunDirError + '_ {
    move |source| RunDirError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), RunDirError> {
    std::fs::write(path, bytes).map_err(io(path))
}

impl RunDir {
    /// The run directory at `path`.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self { path: path.into() }
    }

    /// Where a run of `cfg` goes when no directory is given:
    /// `runs/env<E>-<reward>-seed<S>`.
    pub fn default_for(cfg: &TrainConfig) -> Self {
        Self::new(format!(
            "runs/env{}-{}-seed{}",
            cfg.env,
            cfg.sim.reward.kind.name(),
            cfg.seed
        ))
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// `config.toml`.
    pub fn config(&self) -> PathBuf {
        self.path.join("config.toml")
    }

    /// `checkpoint/`.
    pub fn checkpoint(&self) -> PathBuf {
        self.path.join("checkpoint")
    }

    /// `updates.jsonl`.
    pub fn updates(&self) -> PathBuf {
        self.path.join("updates.jsonl")
    }

    /// `episodes.csv`.
    pub fn episodes(&self) -> PathBuf {
        self.path.join("episodes.csv")
    }

    /// `policy.blob`.
    pub fn policy(&self) -> PathBuf {
        self.path.join("policy.blob")
    }

    /// `summary.json`.
    pub fn summary(&self) -> PathBuf {
        self.path.join("summary.json")
    }

    /// `learner.addr`.
    pub fn learner_addr(&self) -> PathBuf {
        self.path.join("learner.addr")
    }

    /// Whether a run lives here already (it has a checkpoint, or the last good one of a
    /// save that crashed).
    pub fn holds_run(&self) -> bool {
        crate::Checkpoint::exists(&self.checkpoint())
    }

    /// Creates the directory and writes the run's resolved config.
    pub fn create(&self, cfg: &TrainConfig) -> Result<(), RunDirError> {
        std::fs::create_dir_all(&self.path).map_err(io(&self.path))?;
        let text = toml::to_string(cfg).map_err(|e| RunDirError::Parse {
            path: self.config(),
            reason: e.to_string(),
        })?;
        write(&self.config(), text.as_bytes())
    }

    /// The run's config; `None` when the directory has none (a bare policy was copied there).
    /// A damaged one is an error, never a silent fall-back to the defaults.
    pub fn read_config(&self) -> Result<Option<TrainConfig>, RunDirError> {
        let path = self.config();
        match std::fs::read_to_string(&path) {
            Ok(text) => toml::from_str(&text)
                .map(Some)
                .map_err(|e| RunDirError::Parse {
                    path,
                    reason: e.to_string(),
                }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(source) => Err(RunDirError::Io { path, source }),
        }
    }

    /// `updates.jsonl`, opened for appending one record per update.
    pub fn append_updates(&self) -> Result<BufWriter<File>, RunDirError> {
        let path = self.updates();
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map(BufWriter::new)
            .map_err(io(&path))
    }

    /// Writes `episodes.csv`: one row per training episode, in order, under
    /// [`EPISODES_HEADER`] (read back by [`crate::report::read_episodes`]).
    pub fn write_episodes(&self, episodes: &[EpisodeReport]) -> Result<(), RunDirError> {
        let path = self.episodes();
        let mut csv = BufWriter::new(File::create(&path).map_err(io(&path))?);
        let mut rows = || -> std::io::Result<()> {
            writeln!(csv, "{EPISODES_HEADER}")?;
            for (i, e) in episodes.iter().enumerate() {
                let outcome = serde_json::to_value(e.outcome)?;
                writeln!(
                    csv,
                    "{},{},{},{},{},{},{},{}",
                    i + 1,
                    e.env,
                    outcome.as_str().unwrap_or(""),
                    e.crash_cause.as_deref().unwrap_or(""),
                    e.episode_return,
                    e.length,
                    e.arrival_time.map_or(String::new(), |t| t.to_string()),
                    e.distance_travelled
                )?;
            }
            csv.flush()
        };
        rows().map_err(io(&path))
    }

    /// Writes `policy.blob`.
    pub fn write_policy(&self, blob: &[u8]) -> Result<(), RunDirError> {
        write(&self.policy(), blob)
    }

    /// Writes `summary.json`.
    pub fn write_summary(&self, summary: &RunSummary) -> Result<(), RunDirError> {
        let text = serde_json::to_string_pretty(summary).map_err(|e| RunDirError::Parse {
            path: self.summary(),
            reason: e.to_string(),
        })?;
        write(&self.summary(), text.as_bytes())
    }

    /// Reads `summary.json`.
    pub fn read_summary(&self) -> Result<RunSummary, RunDirError> {
        let path = self.summary();
        let text = std::fs::read_to_string(&path).map_err(io(&path))?;
        serde_json::from_str(&text).map_err(|e| RunDirError::Parse {
            path,
            reason: e.to_string(),
        })
    }
}

/// Where a policy is, for the commands that take "a policy blob or a run directory": the
/// blob file itself (and no config), or a run directory's `policy.blob` and its config.
pub fn policy_source(path: &Path) -> Result<(PathBuf, Option<TrainConfig>), RunDirError> {
    if path.is_dir() {
        let dir = RunDir::new(path);
        Ok((dir.policy(), dir.read_config()?))
    } else {
        Ok((path.to_path_buf(), None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::EpisodeOutcome;

    #[test]
    fn what_train_writes_the_readers_read_back() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = RunDir::new(tmp.path().join("run"));
        let cfg = TrainConfig {
            env: 2,
            seed: 5,
            ..TrainConfig::default()
        };
        assert!(!dir.holds_run());
        dir.create(&cfg).unwrap();
        assert_eq!(dir.read_config().unwrap(), Some(cfg.clone()));
        let episode = |outcome, crash_cause: Option<&str>| EpisodeReport {
            env: 2,
            outcome,
            crash_cause: crash_cause.map(Into::into),
            episode_return: -12.5,
            length: 40,
            arrival_time: None,
            distance_travelled: 1.25,
        };
        dir.write_episodes(&[
            episode(EpisodeOutcome::Crashed, Some("contact")),
            episode(EpisodeOutcome::Timeout, None),
        ])
        .unwrap();
        let rows = crate::report::read_episodes(&dir.episodes()).unwrap();
        assert_eq!(
            rows.iter().map(|r| r.outcome.as_str()).collect::<Vec<_>>(),
            ["crashed", "timeout"]
        );
        dir.write_policy(b"blob").unwrap();
        let (blob, config) = policy_source(dir.path()).unwrap();
        assert_eq!((blob, config), (dir.policy(), Some(cfg)));
        assert_eq!(
            policy_source(&dir.policy()).unwrap(),
            (dir.policy(), None),
            "a blob file is its own source"
        );
        assert_eq!(
            RunDir::default_for(&TrainConfig::default()).path(),
            Path::new("runs/env1-fuzzy-seed1")
        );
    }

    #[test]
    fn a_damaged_config_is_an_error_naming_the_file_and_a_missing_one_is_none() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = RunDir::new(tmp.path());
        assert_eq!(dir.read_config().unwrap(), None);
        std::fs::write(dir.config(), "env = \"four\"\n").unwrap();
        let e = dir.read_config().unwrap_err().to_string();
        assert!(e.contains("config.toml"), "{e}");
        assert!(policy_source(tmp.path()).is_err());
        let e = dir.read_summary().unwrap_err().to_string();
        assert!(e.contains("summary.json"), "{e}");
    }
}
