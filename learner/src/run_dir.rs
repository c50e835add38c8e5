//! A run directory: what `learner train` writes and `eval`, `report`, `render`, `serve`,
//! `sweep` and `summarize` read, in one place.
//!
//! | file | written | what |
//! | --- | --- | --- |
//! | `config.toml` | at the start | the resolved [`TrainConfig`] |
//! | `checkpoint/` | every `checkpoint_every` updates and at the end | [`crate::Checkpoint`] |
//! | `updates.jsonl` | after every update (appended across resumes) | one [`crate::Progress`] per line |
//! | `episodes.csv` | after every update (appended across resumes) | every training episode, in order |
//! | `policy.blob` | at the end | the run's policy: the last, or the best validated one when the run validates |
//! | `policy-final.blob` | at the end, in runs that validate | the last policy |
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

    /// `episodes.csv` opened for appending, holding exactly its first `keep` rows: rows
    /// beyond them (written after the checkpoint a run resumes from, before it was killed)
    /// and a torn last line are cut off; a missing file is created with its header. Fewer
    /// rows than `keep` (a file deleted by hand) are kept as they are, with a warning: the
    /// next rows still carry their true episode numbers.
    pub fn open_episode_log(&self, keep: u64) -> Result<EpisodeLog, RunDirError> {
        let path = self.episodes();
        let text = match std::fs::read(&path) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(source) => return Err(RunDirError::Io { path, source }),
        };
        // Byte length of the header and the first `keep` complete rows.
        let mut end = 0;
        let mut rows = 0u64;
        for (i, _) in text.iter().enumerate().filter(|&(_, &b)| b == b'\n') {
            if end > 0 {
                rows += 1;
            }
            end = i + 1;
            if rows == keep {
                break;
            }
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io(&path))?;
        file.set_len(end as u64).map_err(io(&path))?;
        if rows < keep {
            tracing::warn!(
                path = %path.display(),
                rows,
                keep,
                "episodes.csv holds fewer rows than the checkpoint's episodes; the missing rows are lost"
            );
        }
        let mut log = EpisodeLog {
            file: BufWriter::new(file),
            next: keep + 1,
            path,
        };
        if end == 0 {
            writeln!(log.file, "{EPISODES_HEADER}").map_err(io(&log.path))?;
        }
        Ok(log)
    }

    /// Writes `policy-final.blob`: the last policy of a run whose `policy.blob` is the
    /// one validation chose.
    pub fn write_final_policy(&self, blob: &[u8]) -> Result<(), RunDirError> {
        write(&self.path.join("policy-final.blob"), blob)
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

/// `episodes.csv` of a running trainer: one row per training episode, under
/// [`EPISODES_HEADER`] (read back by [`crate::report::read_episodes`]).
#[derive(Debug)]
pub struct EpisodeLog {
    file: BufWriter<File>,
    /// The number of the next row's episode (1-based).
    next: u64,
    path: PathBuf,
}

impl EpisodeLog {
    /// Appends `episodes` and flushes them to the file.
    pub fn append(&mut self, episodes: &[EpisodeReport]) -> Result<(), RunDirError> {
        let mut rows = || -> std::io::Result<()> {
            for e in episodes {
                let outcome = serde_json::to_value(e.outcome)?;
                writeln!(
                    self.file,
                    "{},{},{},{},{},{},{},{}",
                    self.next,
                    e.env,
                    outcome.as_str().unwrap_or(""),
                    e.crash_cause.as_deref().unwrap_or(""),
                    e.episode_return,
                    e.length,
                    e.arrival_time.map_or(String::new(), |t| t.to_string()),
                    e.distance_travelled
                )?;
                self.next += 1;
            }
            self.file.flush()
        };
        rows().map_err(io(&self.path))
    }

    /// Makes the rows written so far durable (before a checkpoint that counts them).
    pub fn sync(&mut self) -> Result<(), RunDirError> {
        self.file.flush().map_err(io(&self.path))?;
        self.file.get_ref().sync_data().map_err(io(&self.path))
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
        let mut log = dir.open_episode_log(0).unwrap();
        log.append(&[
            episode(EpisodeOutcome::Crashed, Some("contact")),
            episode(EpisodeOutcome::Timeout, None),
        ])
        .unwrap();
        let rows = crate::report::read_episodes(&dir.episodes()).unwrap();
        assert_eq!(
            rows.iter().map(|r| r.outcome.as_str()).collect::<Vec<_>>(),
            ["crashed", "timeout"]
        );
        // A resumed run whose checkpoint counts one episode: the second row (written after
        // that checkpoint) and a torn line go; the next row is episode 2 again.
        log.append(&[episode(EpisodeOutcome::Arrived, None)])
            .unwrap();
        drop(log);
        let mut torn = std::fs::OpenOptions::new()
            .append(true)
            .open(dir.episodes())
            .unwrap();
        torn.write_all(b"4,2,arr").unwrap();
        let mut log = dir.open_episode_log(1).unwrap();
        log.append(&[episode(EpisodeOutcome::Arrived, None)])
            .unwrap();
        log.sync().unwrap();
        let text = std::fs::read_to_string(dir.episodes()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3, "{text}");
        assert_eq!(lines[0], EPISODES_HEADER);
        assert!(lines[1].starts_with("1,2,crashed,contact,"), "{text}");
        assert!(lines[2].starts_with("2,2,arrived,,"), "{text}");
        // Rows missing from the file (deleted by hand) keep the next row's true number.
        std::fs::remove_file(dir.episodes()).unwrap();
        let mut log = dir.open_episode_log(5).unwrap();
        log.append(&[episode(EpisodeOutcome::Timeout, None)])
            .unwrap();
        let text = std::fs::read_to_string(dir.episodes()).unwrap();
        assert!(
            text.lines().nth(1).unwrap().starts_with("6,2,timeout"),
            "{text}"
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
