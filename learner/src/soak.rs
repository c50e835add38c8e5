//! `learner soak`: a training cluster run for a set time with churning actors, sampled for
//! what grows when a service leaks — resident memory, open files, threads, metric series and
//! checkpoint size — so that a run of days can be judged from a run of minutes (or an hour).
//!
//! The learner is `learner train`'s own (a shared-memory local actor, gRPC on loopback,
//! Prometheus exporter, checkpoints, episode log); beside it `remote_actors` gRPC actor
//! processes, one of which is SIGKILLed and replaced every `churn` — the harshest way an
//! actor leaves. Every `sample` the process's own `/proc` entries, its `/metrics` and the
//! checkpoint directory are read; the samples go to `soak.jsonl`, the summary — figures at
//! the end of the warm-up (the first quarter) and at the end — to `soak.json`.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::cluster::ClusterOptions;
use crate::config::{LocalTransport, TrainConfig};
use crate::run_dir::RunDir;
use crate::train::Trainer;

/// What `learner soak` is asked to do.
#[derive(Clone, Debug, clap::Args)]
pub struct SoakArgs {
    /// How long the cluster runs (s).
    #[arg(long, default_value_t = 120, value_parser = clap::value_parser!(u64).range(10..=604_800))]
    pub seconds: u64,
    /// Remote gRPC actor processes beside the learner's local shared-memory actor.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(0..=64))]
    pub remote_actors: u32,
    /// Every this many seconds one remote actor is SIGKILLed and a new one started (s).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=86_400))]
    pub churn_seconds: u64,
    /// Seconds between two samples.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..=3_600))]
    pub sample_seconds: u64,
    /// Environment 1–4.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u8).range(1..=4))]
    pub env: u8,
    /// Network preset: `cpu`, `paper` or widths like `128,128`.
    #[arg(long, default_value = "cpu")]
    pub preset: String,
    /// Directory for the run (`run/`), the samples (`soak.jsonl`) and the summary
    /// (`soak.json`); must not hold a soak run already.
    #[arg(long, default_value = "runs/soak")]
    pub out: PathBuf,
}

/// One sample of the learner process and its run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// Seconds since the soak started.
    pub seconds: f64,
    /// Resident set size (KiB, `VmRSS`).
    pub rss_kib: u64,
    /// Open file descriptors.
    pub fds: u64,
    /// Threads of the process.
    pub threads: u64,
    /// Series on `/metrics` (lines that are not comments).
    pub series: u64,
    /// Bytes of the checkpoint directory.
    pub checkpoint_bytes: u64,
    /// Policy version.
    pub version: u64,
    /// Environment steps trained on.
    pub env_steps: u64,
    /// Training episodes finished.
    pub episodes: u64,
    /// Remote actors started so far (the first ones and every replacement).
    pub actors_started: u64,
}

/// What `soak.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SoakSummary {
    /// Seconds the cluster ran.
    pub seconds: f64,
    /// Samples taken.
    pub samples: usize,
    /// The first sample at or after a quarter of the run: the end of the warm-up.
    pub warm: Sample,
    /// The last sample.
    pub last: Sample,
    /// The largest RSS of any sample after the warm-up (KiB).
    pub rss_max_kib: u64,
    /// RSS growth from `warm` to `last` (%).
    pub rss_growth_percent: f64,
    /// Remote actors SIGKILLed.
    pub actors_killed: u64,
}

/// Runs the soak and writes `soak.jsonl` and `soak.json` into `args.out`.
pub fn run(args: SoakArgs) -> Result<SoakSummary> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let dir = RunDir::new(args.out.join("run"));
    anyhow::ensure!(
        !dir.holds_run(),
        "{} already holds a soak run; remove it or give another --out",
        args.out.display()
    );
    let cfg = TrainConfig {
        env: args.env,
        preset: args.preset.clone(),
        episodes: None,
        steps: Some(u64::MAX),
        transport: LocalTransport::Shm,
        checkpoint_every: 10,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(cfg.clone())?;
    dir.create(&cfg)?;
    trainer.checkpoint_to(dir.checkpoint());
    trainer.log_episodes_to(dir.open_episode_log(0)?)?;
    let metrics = free_loopback_port()?;
    crate::metrics::install(metrics, trainer.version()).context("serving the soak's metrics")?;

    let stop = Arc::new(AtomicBool::new(false));
    let (addr_tx, addr_rx) = mpsc::channel::<SocketAddr>();
    let addr_tx = Mutex::new(addr_tx);
    let exe = std::env::current_exe().context("locating the learner executable")?;
    let opts = ClusterOptions {
        grpc: SocketAddr::from(([127, 0, 0, 1], 0)),
        token: None,
        guard_policy: false,
        tls: None,
        actor_command: (exe.clone(), vec!["actor".into()]),
        on_listening: Some(Arc::new(move |a| {
            let _ = addr_tx.lock().map(|tx| tx.send(a));
        })),
    };
    let start = Instant::now();
    let version = Arc::new(AtomicU64::new(0));
    let env_steps = Arc::new(AtomicU64::new(0));
    let episodes = Arc::new(AtomicU64::new(0));
    let started = Arc::new(AtomicU64::new(0));

    let churn = {
        let (stop, started) = (stop.clone(), started.clone());
        let actor = RemoteActor {
            exe,
            env: args.env,
            envs: cfg.envs_per_actor,
            horizon: cfg.horizon,
        };
        let (n, every) = (args.remote_actors, Duration::from_secs(args.churn_seconds));
        std::thread::spawn(move || -> Result<u64> {
            let Ok(addr) = addr_rx.recv_timeout(Duration::from_secs(60)) else {
                anyhow::bail!("the learner did not listen within 60 s");
            };
            churn_actors(&actor, addr, n, every, &stop, &started)
        })
    };
    let sampler = {
        let (stop, version, env_steps, episodes, started) = (
            stop.clone(),
            version.clone(),
            env_steps.clone(),
            episodes.clone(),
            started.clone(),
        );
        let (checkpoint, jsonl) = (dir.checkpoint(), args.out.join("soak.jsonl"));
        let (total, every) = (
            Duration::from_secs(args.seconds),
            Duration::from_secs(args.sample_seconds),
        );
        std::thread::spawn(move || -> Result<Vec<Sample>> {
            let mut file = std::fs::File::create(&jsonl)
                .with_context(|| format!("creating {}", jsonl.display()))?;
            let mut samples = Vec::new();
            let mut next = start + every;
            // Until the time is up, or sooner when training ended (an error) and set `stop`.
            while next <= start + total && !stop.load(Ordering::Relaxed) {
                std::thread::sleep(next.saturating_duration_since(Instant::now()));
                next += every;
                let s = Sample {
                    seconds: start.elapsed().as_secs_f64(),
                    rss_kib: proc_status("VmRSS:")?,
                    fds: std::fs::read_dir("/proc/self/fd")?.count() as u64,
                    threads: proc_status("Threads:")?,
                    series: scrape_series(metrics).unwrap_or(0),
                    checkpoint_bytes: dir_bytes(&checkpoint),
                    version: version.load(Ordering::Relaxed),
                    env_steps: env_steps.load(Ordering::Relaxed),
                    episodes: episodes.load(Ordering::Relaxed),
                    actors_started: started.load(Ordering::Relaxed),
                };
                writeln!(file, "{}", serde_json::to_string(&s)?)?;
                samples.push(s);
            }
            stop.store(true, Ordering::Relaxed);
            Ok(samples)
        })
    };
    let trained = crate::cluster::run(&mut trainer, opts, stop.clone(), |p| {
        version.store(p.version, Ordering::Relaxed);
        env_steps.store(p.env_steps, Ordering::Relaxed);
        episodes.store(p.episodes, Ordering::Relaxed);
    });
    stop.store(true, Ordering::Relaxed);
    let samples = sampler
        .join()
        .map_err(|_| anyhow::anyhow!("the sampler panicked"))??;
    let killed = churn
        .join()
        .map_err(|_| anyhow::anyhow!("the actor churn panicked"))??;
    trained?;
    trainer.flush_episode_log()?;
    let summary = summarize(&samples, start.elapsed().as_secs_f64(), killed)?;
    let path = args.out.join("soak.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(summary)
}

/// The figures of `soak.json` from the samples.
fn summarize(samples: &[Sample], seconds: f64, actors_killed: u64) -> Result<SoakSummary> {
    let last = samples
        .last()
        .context("no sample was taken: the soak ended before its first sample")?;
    let warm = samples
        .iter()
        .find(|s| s.seconds >= seconds / 4.0)
        .unwrap_or(last);
    let rss_max_kib = samples
        .iter()
        .filter(|s| s.seconds >= warm.seconds)
        .map(|s| s.rss_kib)
        .max()
        .unwrap_or(last.rss_kib);
    Ok(SoakSummary {
        seconds,
        samples: samples.len(),
        warm: warm.clone(),
        last: last.clone(),
        rss_max_kib,
        rss_growth_percent: 100.0 * (last.rss_kib as f64 / warm.rss_kib.max(1) as f64 - 1.0),
        actors_killed,
    })
}

/// How to start one remote gRPC actor of the soak's run.
struct RemoteActor {
    exe: PathBuf,
    env: u8,
    envs: usize,
    horizon: usize,
}

impl RemoteActor {
    fn spawn(&self, addr: SocketAddr, k: u64) -> Result<Child> {
        Command::new(&self.exe)
            .arg("actor")
            .arg("--learner")
            .arg(format!("http://{addr}"))
            .args(["--env", &self.env.to_string()])
            .args(["--envs", &self.envs.to_string()])
            .args(["--horizon", &self.horizon.to_string()])
            .args(["--seed", &(1_000 + k).to_string()])
            .args(["--name", &format!("soak-{k}")])
            .env("RUST_LOG", "error")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .context("starting a remote actor")
    }
}

/// Keeps `n` remote actors running, SIGKILLing the oldest and starting a new one every
/// `every`, until `stop`; then kills them all. Returns how many were killed by the churn.
fn churn_actors(
    actor: &RemoteActor,
    addr: SocketAddr,
    n: u32,
    every: Duration,
    stop: &AtomicBool,
    started: &AtomicU64,
) -> Result<u64> {
    let mut children = std::collections::VecDeque::new();
    let spawn = |children: &mut std::collections::VecDeque<Child>| -> Result<()> {
        let k = started.fetch_add(1, Ordering::Relaxed);
        children.push_back(actor.spawn(addr, k)?);
        Ok(())
    };
    let mut result = (0..n).try_for_each(|_| spawn(&mut children));
    let mut killed = 0;
    let mut next = Instant::now() + every;
    while result.is_ok() && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(100));
        if n == 0 || Instant::now() < next {
            continue;
        }
        next += every;
        if let Some(mut oldest) = children.pop_front() {
            let _ = oldest.kill();
            let _ = oldest.wait();
            killed += 1;
        }
        result = spawn(&mut children);
    }
    for mut c in children {
        let _ = c.kill();
        let _ = c.wait();
    }
    result.map(|()| killed)
}

/// A free TCP port on loopback.
fn free_loopback_port() -> Result<SocketAddr> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(l.local_addr()?)
}

/// The number after `key` in /proc/self/status (kB for memory lines).
fn proc_status(key: &str) -> Result<u64> {
    let text = std::fs::read_to_string("/proc/self/status").context("reading /proc/self/status")?;
    text.lines()
        .find_map(|l| l.strip_prefix(key)?.split_whitespace().next()?.parse().ok())
        .with_context(|| format!("no {key} in /proc/self/status"))
}

/// Non-comment lines of the exporter's `/metrics` page.
fn scrape_series(addr: SocketAddr) -> std::io::Result<u64> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(2))?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    s.write_all(b"GET /metrics HTTP/1.0\r\nHost: localhost\r\n\r\n")?;
    let mut text = String::new();
    s.read_to_string(&mut text)?;
    let body = text.split_once("\r\n\r\n").map_or("", |(_, b)| b);
    Ok(body
        .lines()
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .count() as u64)
}

/// Total size of the files directly in `dir` (0 when it is missing, e.g. mid-swap).
fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir).map_or(0, |entries| {
        entries
            .filter_map(|e| e.ok()?.metadata().ok())
            .map(|m| m.len())
            .sum()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_summary_compares_the_end_of_the_warm_up_with_the_end() {
        let at = |seconds: f64, rss_kib: u64| Sample {
            seconds,
            rss_kib,
            ..Sample::default()
        };
        let samples = [
            at(5.0, 50_000),
            at(25.0, 100_000),
            at(60.0, 120_000),
            at(100.0, 105_000),
        ];
        let s = summarize(&samples, 100.0, 3).unwrap();
        assert_eq!(s.warm.seconds, 25.0);
        assert_eq!(s.rss_max_kib, 120_000);
        assert!((s.rss_growth_percent - 5.0).abs() < 1e-9);
        assert_eq!(s.actors_killed, 3);
        assert!(summarize(&[], 10.0, 0).is_err());
    }

    #[test]
    fn the_process_reads_its_own_memory_and_threads() {
        assert!(proc_status("VmRSS:").unwrap() > 0);
        assert!(proc_status("Threads:").unwrap() >= 1);
        assert!(proc_status("Nonsense:").is_err());
    }
}
