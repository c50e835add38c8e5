//! Hyperparameter sweeps: many training runs from one TOML file, run as parallel processes,
//! tested with the paper's Table 4 and summarised over seeds.
//!
//! A sweep file has a base config (the keys of [`TrainConfig`], as `--config` takes them),
//! a grid of values to cross, optional random draws, optional named variants (sets of
//! overrides, for ablations and reward rows), and the seeds:
//!
//! ```toml
//! [sweep]
//! seeds = [1, 2, 3]
//! jobs = 2                 # trials at once; default: the machine's cores
//! test_episodes = 100      # Table 4 episodes per trained policy
//! test_seed = 1000000      # the same test episodes for every trial
//!
//! [base]
//! episodes = 1000
//!
//! [grid]                   # dotted keys; every combination
//! env = [1, 4]
//! "ppo.gamma" = [0.99, 0.995]
//!
//! [random]                 # `samples` draws, one value of each key per draw
//! samples = 4
//! seed = 7
//! "ppo.learning_rate" = [1e-4, 3e-4, 1e-3]
//!
//! [[variant]]              # each variant is crossed with the grid
//! name = "defaults"
//! [[variant]]
//! name = "egocentric encoding"
//! set = { encoding = "egocentric" }
//! ```
//!
//! Each trial — a setting (variant, grid values, random draw) and a seed — runs as
//! `learner train` then `learner eval` child processes in `trials/<id>/` of the output
//! directory, where `<id>` is a hash of the trial's settings: a restarted sweep skips the
//! trials whose `result.json` exists and resumes from its checkpoint every run that has not
//! spent its budget. Every trial's config is resolved and checked before the first one
//! starts. The results are `results.csv` and `results.json` (one row per trial),
//! `summary.md` (settings ranked by mean test score over seeds, with the SD and the worst
//! seed) and `curves.png` (each setting's arrival rate over training episodes, mean and
//! ±1 SD over seeds, one panel per environment).

use plotters::style::RGBColor;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::Instant;

use sim_core::{Table3, Table4};

use crate::config::TrainConfig;
use crate::progress::WINDOW;
use crate::report::{Curves, Series, read_episodes};
use crate::run_dir::{RunDir, RunDirError};

/// Why a sweep could not be planned, run or summarised.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    /// The sweep file is not valid TOML of the expected shape.
    #[error("sweep file {path}: {reason}")]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A trial's settings do not make a valid training config.
    #[error("trial `{trial}`: {reason}")]
    Trial {
        /// The trial's label.
        trial: String,
        /// What is wrong.
        reason: String,
    },
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A trial's `learner train` or `learner eval` failed.
    #[error("trial `{trial}`: `{step}` failed ({status}); see {log}")]
    Failed {
        /// The trial's label.
        trial: String,
        /// `train` or `eval`.
        step: &'static str,
        /// Its exit status.
        status: String,
        /// Its log file.
        log: PathBuf,
    },
    /// A trial's output is not what `learner train`/`eval` write.
    #[error("{path}: {reason}")]
    Output {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SweepError + '_ {
    move |source| SweepError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// `[sweep]`: seeds, parallelism and the test protocol.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Settings {
    /// Every setting is trained once per seed.
    pub seeds: Vec<u64>,
    /// Trials at once (default: the machine's cores).
    pub jobs: Option<usize>,
    /// Table 4 test episodes per trained policy: 100.
    #[serde(default = "default_test_episodes")]
    pub test_episodes: u64,
    /// Seed of the test episodes: 1 000 000 (the same for every trial).
    #[serde(default = "default_test_seed")]
    pub test_seed: u64,
}

fn default_test_episodes() -> u64 {
    100
}

fn default_test_seed() -> u64 {
    1_000_000
}

/// `[random]`: draws of one value per key.
#[derive(Clone, Debug, Deserialize)]
pub struct RandomSpec {
    /// Number of draws.
    pub samples: usize,
    /// Seed of the draws: 0.
    #[serde(default)]
    pub seed: u64,
    /// Dotted key → the values to draw from.
    #[serde(flatten)]
    pub choices: toml::Table,
}

/// `[[variant]]`: a named set of overrides.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variant {
    /// Its name in the tables.
    pub name: String,
    /// Dotted keys (or nested tables) → values.
    #[serde(default)]
    pub set: toml::Table,
}

/// A parsed sweep file.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    /// Seeds and protocol.
    pub sweep: Settings,
    /// The base training config.
    #[serde(default)]
    pub base: toml::Table,
    /// Dotted key → values; every combination is a setting.
    #[serde(default)]
    pub grid: toml::Table,
    /// Random draws crossed with the grid.
    pub random: Option<RandomSpec>,
    /// Named override sets crossed with the grid.
    #[serde(default, rename = "variant")]
    pub variants: Vec<Variant>,
}

/// One trial: a setting and a seed, with its resolved config.
#[derive(Clone, Debug, Serialize)]
pub struct Trial {
    /// Stable id (hash of the settings and seed): the trial's directory name.
    pub id: String,
    /// The setting without the seed, for humans: `variant · key=value, …`.
    pub setting: String,
    /// Its variant's name, when the file has variants.
    pub variant: Option<String>,
    /// The grid and random values of this trial, dotted key → value.
    pub values: BTreeMap<String, serde_json::Value>,
    /// The seed.
    pub seed: u64,
    /// The config `learner train` gets.
    pub config: TrainConfig,
}

/// What one finished trial measured (`result.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrialResult {
    /// The trial's id.
    pub id: String,
    /// Its setting (see [`Trial::setting`]).
    pub setting: String,
    /// Its variant.
    pub variant: Option<String>,
    /// Its grid and random values.
    pub values: BTreeMap<String, serde_json::Value>,
    /// Its seed.
    pub seed: u64,
    /// Environment 1–4.
    pub env: u8,
    /// Table 4 of the trained policy on the test episodes.
    pub test: Table4,
    /// The seed of the test episodes (absent in results written before it was recorded).
    #[serde(default)]
    pub test_seed: Option<u64>,
    /// Table 3 of the training run.
    pub table3: Table3,
    /// Environment steps trained.
    pub env_steps: u64,
    /// Wall-clock seconds of training (as the run reports it) and testing.
    pub seconds: f64,
}

impl SweepFile {
    /// Reads and parses a sweep file.
    pub fn load(path: &Path) -> Result<Self, SweepError> {
        let text = std::fs::read_to_string(path).map_err(io(path))?;
        let file: SweepFile = toml::from_str(&text).map_err(|e| SweepError::File {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        let bad = |reason: String| SweepError::File {
            path: path.to_path_buf(),
            reason,
        };
        if file.sweep.seeds.is_empty() {
            return Err(bad("[sweep] seeds is empty".into()));
        }
        if file.sweep.test_episodes == 0 {
            return Err(bad("[sweep] test_episodes must be at least 1".into()));
        }
        for (key, values) in &file.grid {
            match values.as_array() {
                Some(a) if !a.is_empty() => {}
                _ => return Err(bad(format!("[grid] `{key}` must be a non-empty array"))),
            }
        }
        if let Some(r) = &file.random {
            if r.samples == 0 {
                return Err(bad("[random] samples must be at least 1".into()));
            }
            for (key, values) in &r.choices {
                match values.as_array() {
                    Some(a) if !a.is_empty() => {}
                    _ => return Err(bad(format!("[random] `{key}` must be a non-empty array"))),
                }
            }
        }
        for key in file
            .grid
            .keys()
            .chain(file.random.iter().flat_map(|r| r.choices.keys()))
        {
            if key == "seed" {
                return Err(bad(
                    "seeds go in [sweep] seeds, not in [grid] or [random]".into()
                ));
            }
        }
        let mut names: Vec<&str> = file.variants.iter().map(|v| v.name.as_str()).collect();
        names.sort_unstable();
        if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
            return Err(bad(format!("two variants are named `{}`", w[0])));
        }
        Ok(file)
    }

    /// Every trial, in order: variants, then random draws, then grid combinations, then
    /// seeds (so a draw's grid points run together). Each config is resolved and checked here, before anything runs.
    pub fn trials(&self) -> Result<Vec<Trial>, SweepError> {
        let mut combos: Vec<Vec<(String, toml::Value)>> = vec![Vec::new()];
        for (key, values) in &self.grid {
            let values = values.as_array().expect("checked in load");
            combos = combos
                .into_iter()
                .flat_map(|c| {
                    values.iter().map(move |v| {
                        let mut c = c.clone();
                        c.push((key.clone(), v.clone()));
                        c
                    })
                })
                .collect();
        }
        let draws: Vec<Vec<(String, toml::Value)>> = match &self.random {
            None => vec![Vec::new()],
            Some(r) => {
                let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(r.seed);
                (0..r.samples)
                    .map(|_| {
                        r.choices
                            .iter()
                            .map(|(k, v)| {
                                let a = v.as_array().expect("checked in load");
                                (k.clone(), a[rng.random_range(0..a.len())].clone())
                            })
                            .collect()
                    })
                    .collect()
            }
        };
        let variants: Vec<Option<&Variant>> = if self.variants.is_empty() {
            vec![None]
        } else {
            self.variants.iter().map(Some).collect()
        };
        let mut trials = Vec::new();
        for variant in &variants {
            for draw in &draws {
                for combo in &combos {
                    let values: Vec<(String, toml::Value)> =
                        combo.iter().chain(draw).cloned().collect();
                    let setting = setting_label(variant.map(|v| v.name.as_str()), &values);
                    for &seed in &self.sweep.seeds {
                        trials.push(self.trial(*variant, &values, &setting, seed)?);
                    }
                }
            }
        }
        Ok(trials)
    }

    fn trial(
        &self,
        variant: Option<&Variant>,
        values: &[(String, toml::Value)],
        setting: &str,
        seed: u64,
    ) -> Result<Trial, SweepError> {
        let bad = |reason: String| SweepError::Trial {
            trial: format!("{setting}, seed {seed}"),
            reason,
        };
        let mut table = self.base.clone();
        if let Some(v) = variant {
            for (key, value) in &v.set {
                merge_dotted(&mut table, key, value.clone()).map_err(bad)?;
            }
        }
        for (key, value) in values {
            merge_dotted(&mut table, key, value.clone()).map_err(bad)?;
        }
        table.insert("seed".into(), toml::Value::Integer(seed as i64));
        let config: TrainConfig = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| bad(e.to_string()))?;
        let canonical = serde_json::to_string(&config).expect("configs serialise");
        let mut h = std::collections::hash_map::DefaultHasher::new();
        canonical.hash(&mut h);
        Ok(Trial {
            id: format!("{:016x}", h.finish()),
            setting: setting.to_string(),
            variant: variant.map(|v| v.name.clone()),
            values: values
                .iter()
                .map(|(k, v)| (k.clone(), serde_json::to_value(v).expect("TOML values")))
                .collect(),
            seed,
            config,
        })
    }
}

fn setting_label(variant: Option<&str>, values: &[(String, toml::Value)]) -> String {
    let kv: Vec<String> = values.iter().map(|(k, v)| format!("{k}={v}")).collect();
    match (variant, kv.is_empty()) {
        (Some(v), true) => v.to_string(),
        (Some(v), false) => format!("{v} · {}", kv.join(", ")),
        (None, true) => "base".to_string(),
        (None, false) => kv.join(", "),
    }
}

/// Sets `key` (dotted: `ppo.gamma`) in `table`, merging nested tables instead of replacing
/// them.
fn merge_dotted(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<(), String> {
    let mut parts = key.split('.').peekable();
    let mut here = table;
    while let Some(part) = parts.next() {
        if part.is_empty() {
            return Err(format!("`{key}` is not a dotted key"));
        }
        if parts.peek().is_none() {
            match (here.get_mut(part), value) {
                (Some(toml::Value::Table(old)), toml::Value::Table(new)) => {
                    for (k, v) in new {
                        merge_dotted(old, &k, v)?;
                    }
                }
                (_, value) => {
                    here.insert(part.to_string(), value);
                }
            }
            return Ok(());
        }
        let next = here
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        here = next
            .as_table_mut()
            .ok_or_else(|| format!("`{key}`: `{part}` is not a table"))?;
    }
    Ok(())
}

/// How to run a sweep.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Where the trials and results go.
    pub out: PathBuf,
    /// Trials at once (overrides the file's `jobs`).
    pub jobs: Option<usize>,
    /// The `learner` executable the trials run.
    pub learner: PathBuf,
}

/// Runs every unfinished trial of `file` (parallel, bounded by `jobs`), then writes the
/// results. Returns every trial's result, in trial order.
pub fn run(
    file: &SweepFile,
    opts: &RunOptions,
    mut on_done: impl FnMut(&TrialResult, usize, usize) + Send,
) -> Result<Vec<TrialResult>, SweepError> {
    let trials = file.trials()?;
    let dir = opts.out.join("trials");
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let jobs = opts
        .jobs
        .or(file.sweep.jobs)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    // Each trial's share of the cores, so that `jobs` trials do not oversubscribe them.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = (cores / jobs).max(1);
    let queue: Mutex<VecDeque<&Trial>> = Mutex::new(
        trials
            .iter()
            .filter(|t| !dir.join(&t.id).join("result.json").exists())
            .collect(),
    );
    let total = trials.len();
    let finished = Mutex::new((total - queue.lock().expect("queue").len(), &mut on_done));
    let first_error: Mutex<Option<SweepError>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| {
                loop {
                    if first_error.lock().expect("error slot").is_some() {
                        return;
                    }
                    let Some(trial) = queue.lock().expect("queue").pop_front() else {
                        return;
                    };
                    match run_trial(
                        trial,
                        &dir.join(&trial.id),
                        &file.sweep,
                        &opts.learner,
                        threads,
                    ) {
                        Ok(r) => {
                            let mut f = finished.lock().expect("progress");
                            f.0 += 1;
                            let n = f.0;
                            (f.1)(&r, n, total);
                        }
                        Err(e) => {
                            first_error.lock().expect("error slot").get_or_insert(e);
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().expect("error slot") {
        return Err(e);
    }
    // A finished trial's measurement belongs to its config (the id); its labels come from
    // this file, so a renamed variant, or a trial directory shared with another sweep of
    // the same config, reads as this sweep names it.
    let results = trials
        .iter()
        .map(|t| {
            let mut r: TrialResult = read_json(&dir.join(&t.id).join("result.json"))?;
            r.setting.clone_from(&t.setting);
            r.variant.clone_from(&t.variant);
            r.values.clone_from(&t.values);
            Ok(r)
        })
        .collect::<Result<Vec<TrialResult>, SweepError>>()?;
    write_results(&opts.out, &results)?;
    Ok(results)
}

/// A finished sweep's `results.json` in `out`.
pub fn load_results(out: &Path) -> Result<Vec<TrialResult>, SweepError> {
    read_json(&out.join("results.json"))
}

/// The resolved config of trial `id` of the sweep in `out` (its `trial.json`).
pub fn trial_config(out: &Path, id: &str) -> Result<TrainConfig, SweepError> {
    #[derive(Deserialize)]
    struct Written {
        config: TrainConfig,
    }
    let written: Written = read_json(&out.join("trials").join(id).join("trial.json"))?;
    Ok(written.config)
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, SweepError> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    serde_json::from_str(&text).map_err(|e| SweepError::Output {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SweepError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

fn run_step(
    trial: &Trial,
    step: &'static str,
    cmd: &mut Command,
    log: &Path,
    stdout: Stdio,
) -> Result<(), SweepError> {
    let err = std::fs::File::create(log).map_err(io(log))?;
    let status = cmd
        .stdout(stdout)
        .stderr(err)
        .stdin(Stdio::null())
        .status()
        .map_err(io(log))?;
    if !status.success() {
        return Err(SweepError::Failed {
            trial: format!("{}, seed {}", trial.setting, trial.seed),
            step,
            status: status.to_string(),
            log: log.to_path_buf(),
        });
    }
    Ok(())
}

/// Trains and tests one trial in `dir` on `threads` threads, resuming a run that has a
/// checkpoint.
fn run_trial(
    trial: &Trial,
    dir: &Path,
    s: &Settings,
    learner: &Path,
    threads: usize,
) -> Result<TrialResult, SweepError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let trial_json = serde_json::to_vec_pretty(trial).expect("trials serialise");
    write_atomic(&dir.join("trial.json"), &trial_json)?;
    let run = RunDir::new(dir.join("run"));
    if !finished(&run, &trial.config)? {
        let mut cmd = Command::new(learner);
        cmd.arg("--threads").arg(threads.to_string());
        if run.holds_run() {
            cmd.arg("train").arg("--resume").arg(run.path());
        } else {
            let config = dir.join("config.toml");
            let text = toml::to_string(&trial.config).map_err(|e| SweepError::Trial {
                trial: trial.setting.clone(),
                reason: e.to_string(),
            })?;
            write_atomic(&config, text.as_bytes())?;
            let _ = std::fs::remove_dir_all(run.path());
            cmd.arg("train")
                .arg("--config")
                .arg(&config)
                .arg("--run-dir")
                .arg(run.path());
        }
        cmd.arg("--quiet");
        run_step(
            trial,
            "train",
            &mut cmd,
            &dir.join("train.log"),
            Stdio::null(),
        )?;
        // A run stopped by a signal exits cleanly; testing it would report a policy trained
        // on part of the budget as the trial's.
        if !finished(&run, &trial.config)? {
            return Err(SweepError::Trial {
                trial: format!("{}, seed {}", trial.setting, trial.seed),
                reason: format!(
                    "training stopped before its budget (log: {}); the next sweep resumes it",
                    dir.join("train.log").display()
                ),
            });
        }
    }
    let tested = Instant::now();
    let eval_path = dir.join("eval.json");
    let out = std::fs::File::create(&eval_path).map_err(io(&eval_path))?;
    let mut cmd = Command::new(learner);
    cmd.arg("eval")
        .arg("--checkpoint")
        .arg(run.path())
        .arg("--env")
        .arg(trial.config.env.to_string())
        .arg("--episodes")
        .arg(s.test_episodes.to_string())
        .arg("--seed")
        .arg(s.test_seed.to_string())
        .arg("--json");
    run_step(trial, "eval", &mut cmd, &dir.join("eval.log"), out.into())?;
    #[derive(Deserialize)]
    struct Eval {
        table4: Table4,
    }
    let eval: Eval = read_json(&eval_path)?;
    let summary = run.read_summary().map_err(output(&run))?;
    let result = TrialResult {
        id: trial.id.clone(),
        setting: trial.setting.clone(),
        variant: trial.variant.clone(),
        values: trial.values.clone(),
        seed: trial.seed,
        env: trial.config.env,
        test: eval.table4,
        test_seed: Some(s.test_seed),
        table3: summary.table3,
        env_steps: summary.last.env_steps,
        seconds: summary.seconds + tested.elapsed().as_secs_f64(),
    };
    let bytes = serde_json::to_vec_pretty(&result).expect("results serialise");
    write_atomic(&dir.join("result.json"), &bytes)?;
    Ok(result)
}

/// Whether the run in `run` has spent the budget of `config`. A run stopped by a signal
/// also writes its `summary.json` (and a checkpoint to resume from), so the summary alone
/// does not say it finished.
fn finished(run: &RunDir, config: &TrainConfig) -> Result<bool, SweepError> {
    if !run.summary().exists() {
        return Ok(false);
    }
    let s = run.read_summary().map_err(output(run))?;
    Ok(config.budget_reached(s.table3.episodes as u64, s.last.env_steps))
}

/// A run directory's error as the sweep reports it: the file and what is wrong.
fn output(run: &RunDir) -> impl FnOnce(RunDirError) -> SweepError + '_ {
    move |e| SweepError::Output {
        path: run.summary(),
        reason: e.to_string(),
    }
}

/// Mean and sample SD (0 for one value).
pub fn mean_sd(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let sd = if xs.len() > 1 {
        (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    (mean, sd)
}

/// One setting over its seeds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SettingSummary {
    /// The setting.
    pub setting: String,
    /// Environment.
    pub env: u8,
    /// Seeds finished.
    pub seeds: usize,
    /// Test arrivals, % (mean, SD).
    pub arrived: (f64, f64),
    /// Test crashes, % (mean, SD).
    pub crashed: (f64, f64),
    /// Test timeouts, % (mean).
    pub timeouts: f64,
    /// Test score A − C, % (mean, SD).
    pub score: (f64, f64),
    /// The seed with the fewest test arrivals, and its arrivals and crashes (%).
    pub worst: (u64, f64, f64),
    /// Mean over seeds of the median arrival time (s) and distance (m).
    pub median_time: Option<f64>,
    /// See `median_time`.
    pub median_distance: Option<f64>,
    /// Table 3: arrivals over all training episodes (mean).
    pub train_arrivals: f64,
    /// Table 3: crashes over all training episodes (mean).
    pub train_crashes: f64,
    /// Table 3: S of the best 100-episode window (mean).
    pub best_score: f64,
    /// Mean wall-clock seconds per trial.
    pub seconds: f64,
}

impl SettingSummary {
    /// The Markdown cells `setting | seeds | arrived | crashed | timeout | worst seed |
    /// median time / distance` (%, s, m).
    pub fn test_cells(&self) -> String {
        let median = match (self.median_time, self.median_distance) {
            (Some(t), Some(d)) => format!("{t:.1} / {d:.2}"),
            _ => "—".into(),
        };
        format!(
            "{} | {} | {:.1} ± {:.1} | {:.1} ± {:.1} | {:.1} | s{}: {:.0}/{:.0} | {median}",
            self.setting,
            self.seeds,
            self.arrived.0,
            self.arrived.1,
            self.crashed.0,
            self.crashed.1,
            self.timeouts,
            self.worst.0,
            self.worst.1,
            self.worst.2
        )
    }
}

/// Groups results by setting and environment (in first-seen order).
pub fn summarize(results: &[TrialResult]) -> Vec<SettingSummary> {
    let mut groups: Vec<((String, u8), Vec<&TrialResult>)> = Vec::new();
    for r in results {
        let key = (r.setting.clone(), r.env);
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => v.push(r),
            None => groups.push((key, vec![r])),
        }
    }
    groups
        .into_iter()
        .map(|((setting, env), rs)| {
            let pct = |f: &dyn Fn(&TrialResult) -> f64| -> Vec<f64> {
                rs.iter()
                    .map(|r| 100.0 * f(r) / r.test.episodes.max(1) as f64)
                    .collect()
            };
            let arrived = pct(&|r| r.test.arrived as f64);
            let crashed = pct(&|r| r.test.crashed as f64);
            let timeouts = pct(&|r| r.test.timeouts as f64);
            let score = pct(&|r| r.test.score as f64);
            let worst = rs
                .iter()
                .zip(&arrived)
                .zip(&crashed)
                .min_by(|((_, a), _), ((_, b), _)| a.total_cmp(b))
                .map(|((r, a), c)| (r.seed, *a, *c))
                .expect("a group has a trial");
            let medians = |f: &dyn Fn(&TrialResult) -> Option<f64>| {
                let v: Vec<f64> = rs.iter().filter_map(|r| f(r)).collect();
                (!v.is_empty()).then(|| mean_sd(&v).0)
            };
            let mean = |f: &dyn Fn(&TrialResult) -> f64| {
                mean_sd(&rs.iter().map(|r| f(r)).collect::<Vec<_>>()).0
            };
            SettingSummary {
                setting,
                env,
                seeds: rs.len(),
                arrived: mean_sd(&arrived),
                crashed: mean_sd(&crashed),
                timeouts: mean_sd(&timeouts).0,
                score: mean_sd(&score),
                worst,
                median_time: medians(&|r| r.test.arrival_time.map(|m| m.median)),
                median_distance: medians(&|r| r.test.distance.map(|m| m.median)),
                train_arrivals: mean(&|r| r.table3.all.arrivals as f64),
                train_crashes: mean(&|r| r.table3.all.crashes as f64),
                best_score: mean(&|r| r.table3.best.score as f64),
                seconds: mean(&|r| r.seconds),
            }
        })
        .collect()
}

/// The ranked Markdown table: per environment, settings by mean test score.
pub fn markdown(summaries: &[SettingSummary]) -> String {
    let mut envs: Vec<u8> = summaries.iter().map(|s| s.env).collect();
    envs.sort_unstable();
    envs.dedup();
    let mut out = String::new();
    for env in envs {
        let mut rows: Vec<&SettingSummary> = summaries.iter().filter(|s| s.env == env).collect();
        rows.sort_by(|a, b| b.score.0.total_cmp(&a.score.0));
        out.push_str(&format!(
            "\n### Env {env}\n\n| rank | setting | seeds | arrived % | crashed % | timeout % | worst seed (A/C) | median time s / distance m | train A / C (of all) | S_Best | min/trial |\n|---|---|---|---|---|---|---|---|---|---|---|\n"
        ));
        for (i, s) in rows.iter().enumerate() {
            out.push_str(&format!(
                "| {} | {} | {:.0} / {:.0} | {:.0} | {:.1} |\n",
                i + 1,
                s.test_cells(),
                s.train_arrivals,
                s.train_crashes,
                s.best_score,
                s.seconds / 60.0
            ));
        }
    }
    out
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// `results.csv`: one row per trial.
pub fn csv(results: &[TrialResult]) -> String {
    let mut out = String::from(
        "id,setting,variant,values,seed,env,test_episodes,test_arrived,test_crashed,test_timeouts,test_score,median_arrival_time_s,median_distance_m,train_episodes,train_arrivals,train_crashes,train_score,last100_arrivals,last100_crashes,best100_score,env_steps,seconds\n",
    );
    for r in results {
        let values = serde_json::to_string(&r.values).expect("values serialise");
        let opt =
            |m: Option<sim_core::MinMaxMedian>| m.map_or(String::new(), |m| m.median.to_string());
        out.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:.1}\n",
            r.id,
            csv_field(&r.setting),
            csv_field(r.variant.as_deref().unwrap_or("")),
            csv_field(&values),
            r.seed,
            r.env,
            r.test.episodes,
            r.test.arrived,
            r.test.crashed,
            r.test.timeouts,
            r.test.score,
            opt(r.test.arrival_time),
            opt(r.test.distance),
            r.table3.episodes,
            r.table3.all.arrivals,
            r.table3.all.crashes,
            r.table3.all.score,
            r.table3.last.arrivals,
            r.table3.last.crashes,
            r.table3.best.score,
            r.env_steps,
            r.seconds
        ));
    }
    out
}

/// Writes `results.csv`, `results.json`, `summary.md` and `curves.png` into `out`.
pub fn write_results(out: &Path, results: &[TrialResult]) -> Result<(), SweepError> {
    write_atomic(&out.join("results.csv"), csv(results).as_bytes())?;
    let json = serde_json::to_vec_pretty(results).expect("results serialise");
    write_atomic(&out.join("results.json"), &json)?;
    let summaries = summarize(results);
    let md = format!(
        "# Sweep results\n\nTest: Table 4 with the mean action; mean ± SD over seeds, and the seed with the fewest arrivals.{}{}",
        shared_sample_note(results),
        markdown(&summaries)
    );
    write_atomic(&out.join("summary.md"), md.as_bytes())?;
    plot_curves(out, results)
}

/// When every trial is tested on the same layouts, what the SD over seeds leaves out: the
/// binomial error of that one sample, which no number of seeds averages away.
fn shared_sample_note(results: &[TrialResult]) -> String {
    let Some(first) = results.first() else {
        return String::new();
    };
    let (episodes, seed) = (first.test.episodes, first.test_seed);
    let shared = results
        .iter()
        .all(|r| r.test.episodes == episodes && r.test_seed == seed);
    let Some(seed) = seed.filter(|_| shared && episodes > 0) else {
        return String::new();
    };
    let error = |p: f64| 100.0 * (p * (1.0 - p) / episodes as f64).sqrt();
    format!(
        " Every trial is tested on the same {episodes} layouts (test seed {seed}), so the SD \
         over seeds leaves out that sample's own binomial error, √(p(1 − p)/n): ±{:.1} points \
         at 98 % arrived, ±{:.1} at 90 %.",
        error(0.98),
        error(0.9)
    )
}

/// Ten colours, so that the study's nine settings each get their own.
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
];

/// A curve's mean over runs with its ±1 SD edges, one value per episode.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Band {
    /// Mean over runs.
    pub mean: Vec<f64>,
    /// Mean − SD, no lower than 0 %.
    pub lo: Vec<f64>,
    /// Mean + SD, no higher than 100 %.
    pub hi: Vec<f64>,
}

/// Mean and ±1 SD over runs of each episode's arrival rate (last 100 episodes, %), up to
/// the shortest run. The edges stay within 0–100 %: early in a run, when every seed has
/// arrived in its first episode or none has, the SD would otherwise draw rates that cannot be.
pub fn arrival_band(curves: &[Vec<f64>]) -> Band {
    let n = curves.iter().map(Vec::len).min().unwrap_or(0);
    let mut mean = Vec::with_capacity(n);
    let (mut lo, mut hi) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 0..n {
        let (m, sd) = mean_sd(&curves.iter().map(|c| c[i]).collect::<Vec<_>>());
        mean.push(m);
        lo.push((m - sd).max(0.0));
        hi.push((m + sd).min(100.0));
    }
    Band { mean, lo, hi }
}

/// One panel per environment, each setting's arrival-rate band in it: a study of several
/// settings in four environments stays readable.
fn plot_curves(out: &Path, results: &[TrialResult]) -> Result<(), SweepError> {
    let mut groups: Vec<(u8, String, Vec<Vec<f64>>)> = Vec::new();
    for r in results {
        let path = RunDir::new(out.join("trials").join(&r.id).join("run")).episodes();
        let rows = read_episodes(&path).map_err(|e| SweepError::Output {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        let curve = Curves::of(&rows, WINDOW).arrival_rate;
        let name = without_env(&r.setting, r.env);
        match groups
            .iter_mut()
            .find(|(env, k, _)| *env == r.env && *k == name)
        {
            Some((_, _, v)) => v.push(curve),
            None => groups.push((r.env, name, vec![curve])),
        }
    }
    let bands: Vec<(u8, String, Band)> = groups
        .into_iter()
        .map(|(env, name, curves)| {
            let label = format!("{name} ({} seeds)", curves.len());
            (env, label, arrival_band(&curves))
        })
        .collect();
    let mut envs: Vec<u8> = bands.iter().map(|b| b.0).collect();
    envs.sort_unstable();
    envs.dedup();
    let captions: Vec<String> = envs.iter().map(|e| format!("Env {e}")).collect();
    let panels: Vec<(&str, Vec<Series>)> = envs
        .iter()
        .zip(&captions)
        .map(|(&env, caption)| {
            let mut series = Vec::new();
            for (i, (_, name, band)) in bands.iter().filter(|b| b.0 == env).enumerate() {
                let color = PALETTE[i % PALETTE.len()];
                series.push((name.as_str(), band.mean.as_slice(), color, 3));
                series.push(("", band.lo.as_slice(), color, 1));
                series.push(("", band.hi.as_slice(), color, 1));
            }
            (caption.as_str(), series)
        })
        .collect();
    let path = out.join("curves.png");
    let size = if panels.len() > 1 {
        (1600, 500 * panels.len().div_ceil(2) as u32 + 60)
    } else {
        (1200, 700)
    };
    sim_core::render::register_font();
    crate::report::line_panels(
        &path,
        "Arrival rate over training (last 100 episodes; mean, ±1 SD over seeds)",
        "arrival rate (%)",
        &panels,
        size,
    )
    .map_err(|e| SweepError::Output {
        path,
        reason: e.to_string(),
    })
}

/// `setting` without its `env=N` part, which the panel's caption says.
fn without_env(setting: &str, env: u8) -> String {
    let tag = format!("env={env}");
    let cut = setting
        .replace(&format!(" · {tag}, "), " · ")
        .replace(&format!(" · {tag}"), "")
        .replace(&format!(", {tag}"), "");
    match cut.strip_prefix(&format!("{tag}, ")) {
        Some(rest) => rest.to_string(),
        None => cut,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(text: &str) -> Result<SweepFile, SweepError> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.toml");
        std::fs::write(&p, text).unwrap();
        SweepFile::load(&p)
    }

    #[test]
    fn grid_variants_and_seeds_cross() {
        let f = file(
            r#"
[sweep]
seeds = [1, 2]
[base]
episodes = 50
[grid]
env = [1, 4]
"ppo.gamma" = [0.99, 0.995]
[[variant]]
name = "defaults"
[[variant]]
name = "egocentric"
set = { encoding = "egocentric", ppo = { learning_rate = 3e-4 } }
"#,
        )
        .unwrap();
        let t = f.trials().unwrap();
        assert_eq!(t.len(), 2 * 2 * 2 * 2);
        let ego: Vec<&Trial> = t
            .iter()
            .filter(|t| t.variant.as_deref() == Some("egocentric"))
            .collect();
        assert!(
            ego.iter()
                .all(|t| t.config.encoding == policy::Encoding::Egocentric)
        );
        // A nested override merges into [ppo]: the grid's γ survives beside it.
        assert!(ego.iter().all(|t| t.config.ppo.learning_rate == 3e-4));
        assert!(ego.iter().any(|t| t.config.ppo.gamma == 0.995));
        assert!(t.iter().all(|t| t.config.episodes == Some(50)));
        let mut ids: Vec<&str> = t.iter().map(|t| t.id.as_str()).collect();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), t.len(), "every trial has its own id");
        assert_eq!(t[0].setting, "defaults · env=1, ppo.gamma=0.99");
        // Ids are stable: the same file plans the same trials.
        assert_eq!(f.trials().unwrap()[3].id, t[3].id);
    }

    /// A finished trial of setting `s` in Env 1 with `test` on the layouts of `test_seed`.
    fn trial(seed: u64, test: Table4, test_seed: Option<u64>) -> TrialResult {
        TrialResult {
            id: format!("{seed}"),
            setting: "s".into(),
            variant: None,
            values: BTreeMap::new(),
            seed,
            env: 1,
            test,
            test_seed,
            table3: sim_core::table3(&[], 100),
            env_steps: 0,
            seconds: 60.0,
        }
    }

    /// Table 4 of `episodes` test episodes with those arrivals and crashes.
    fn test_of(episodes: usize, arrived: u32, crashed: u32) -> Table4 {
        let timeouts = episodes as u32 - arrived - crashed;
        Table4 {
            episodes,
            crashed,
            arrived,
            timeouts,
            score: i64::from(arrived) - i64::from(crashed),
            arrival_time: None,
            distance: None,
            outcomes: String::new(),
        }
    }

    #[test]
    fn the_summary_says_what_a_shared_test_sample_leaves_out_of_the_sd() {
        let result = |seed, episodes, test_seed| trial(seed, test_of(episodes, 0, 0), test_seed);
        let shared = [
            result(1, 100, Some(1_000_000)),
            result(2, 100, Some(1_000_000)),
        ];
        let note = shared_sample_note(&shared);
        assert!(
            note.contains("same 100 layouts (test seed 1000000)") && note.contains("±1.4 points"),
            "{note}"
        );
        let thousand = [result(1, 1000, Some(3_000_000))];
        assert!(shared_sample_note(&thousand).contains("±0.4 points"));
        // Different samples, or one whose seed was not recorded, say nothing.
        let mixed = [result(1, 100, Some(1)), result(2, 100, Some(2))];
        assert_eq!(shared_sample_note(&mixed), "");
        assert_eq!(shared_sample_note(&[result(1, 100, None)]), "");
        assert_eq!(shared_sample_note(&[]), "");
    }

    #[test]
    fn a_panels_labels_leave_out_the_environment_its_caption_names() {
        assert_eq!(without_env("defaults · env=1", 1), "defaults");
        assert_eq!(
            without_env("defaults · env=1, ppo.gamma=0.99", 1),
            "defaults · ppo.gamma=0.99"
        );
        assert_eq!(
            without_env("raw · ppo.gamma=0.99, env=4", 4),
            "raw · ppo.gamma=0.99"
        );
        assert_eq!(without_env("env=2, ppo.gamma=0.99", 2), "ppo.gamma=0.99");
        assert_eq!(without_env("env=2", 2), "env=2");
        assert_eq!(without_env("Env 3 · defaults", 3), "Env 3 · defaults");
    }

    #[test]
    fn a_run_that_stops_before_its_budget_is_not_tested() {
        let f = file("[sweep]\nseeds = [1]\n[base]\nepisodes = 50\n").unwrap();
        let trial = &f.trials().unwrap()[0];
        let dir = tempfile::tempdir().unwrap();
        // `true` exits cleanly and trains nothing, as a run stopped by a signal at once.
        let err = run_trial(trial, dir.path(), &f.sweep, Path::new("true"), 1)
            .unwrap_err()
            .to_string();
        assert!(err.contains("training stopped before its budget"), "{err}");
        assert!(!dir.path().join("eval.json").exists(), "no test was run");
    }

    #[test]
    fn random_draws_are_seeded() {
        let text = r#"
[sweep]
seeds = [1]
[random]
samples = 5
seed = 3
"ppo.learning_rate" = [1e-4, 3e-4, 1e-3]
init_log_std = [0.0, -0.5, -1.0]
"#;
        let a = file(text).unwrap().trials().unwrap();
        let b = file(text).unwrap().trials().unwrap();
        assert_eq!(a.len(), 5);
        let lr = |t: &[Trial]| {
            t.iter()
                .map(|t| t.config.ppo.learning_rate)
                .collect::<Vec<_>>()
        };
        assert_eq!(lr(&a), lr(&b));
        assert!(
            a.iter()
                .all(|t| [1e-4, 3e-4, 1e-3].contains(&t.config.ppo.learning_rate))
        );
    }

    #[test]
    fn bad_files_name_the_problem() {
        let err = |text: &str| match file(text) {
            Ok(f) => f.trials().unwrap_err().to_string(),
            Err(e) => e.to_string(),
        };
        assert!(err("[sweep]\nseeds = []").contains("seeds is empty"));
        assert!(
            err("[sweep]\nseeds = [1]\n[grid]\nenv = 1")
                .contains("`env` must be a non-empty array")
        );
        assert!(err("[sweep]\nseeds = [1]\n[grid]\nseed = [1, 2]").contains("[sweep] seeds"));
        let typo = err("[sweep]\nseeds = [1]\n[grid]\n\"ppo.gama\" = [0.9]");
        assert!(
            typo.contains("ppo.gama=0.9") && typo.contains("gama"),
            "{typo}"
        );
        assert!(err("[sweep]\nseeds = [1]\n[grid]\nencoding = [\"polar\"]").contains("polar"));
        assert!(err("[sweep]\nseeds = [1]\njobz = 2").contains("jobz"));
        let twice = "[sweep]\nseeds = [1]\n[[variant]]\nname = \"a\"\n[[variant]]\nname = \"a\"";
        assert!(err(twice).contains("two variants"));
    }

    #[test]
    fn summaries_give_mean_sd_and_the_worst_seed() {
        let result = |seed, arrived, crashed| trial(seed, test_of(100, arrived, crashed), None);
        let s = summarize(&[result(1, 90, 5), result(2, 100, 0), result(3, 95, 2)]);
        assert_eq!(s.len(), 1);
        assert!((s[0].arrived.0 - 95.0).abs() < 1e-9 && (s[0].arrived.1 - 5.0).abs() < 1e-9);
        assert_eq!(s[0].worst, (1, 90.0, 5.0));
        let md = markdown(&s);
        assert!(md.contains("| 1 | s | 3 | 95.0 ± 5.0 |"), "{md}");
        let rows = csv(&[result(1, 90, 5)]);
        assert_eq!(rows.lines().count(), 2);
        let band = arrival_band(&[vec![10.0, 20.0], vec![30.0, 40.0, 50.0]]);
        assert_eq!(band.mean, vec![20.0, 30.0]);
        assert!(band.lo[0] < 20.0 && band.hi[0] > 20.0);
        let edge = arrival_band(&[vec![100.0, 0.0], vec![50.0, 10.0]]);
        assert_eq!((edge.hi[0], edge.lo[1]), (100.0, 0.0));
    }
}
