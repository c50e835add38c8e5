//! The `learner` command line — train a navigation policy with PPO, evaluate it, serve it,
//! sweep it — as a thin layer over the library: each command parses its flags and calls
//! library code. `learner/src/main.rs` is only `cli::main`, so the whole-system tests in
//! the workspace's `tests/` package link the very same command line into their own binary.
//! Errors are `anyhow`'s, as a binary's are.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::run_dir::RunDir;
use crate::{Checkpoint, TrainConfig, Trainer};
use policy::{Device, LoadedPolicy};
use sim_core::{
    ACTION_DIM, EnvKind, RewardKind, RewardModel, STATE_DIM, SimConfig, World, evaluate, table4,
};

/// fuzzynav's learner: PPO on the paper's navigation task.
#[derive(Parser)]
#[command(name = "learner", version, about)]
struct Cli {
    /// Where the networks run: `cpu` (burn's flex backend), `blas` (burn's ndarray backend
    /// with OpenBLAS's matrix products, for wide networks on a CPU; `--features blas`),
    /// `cuda` (an NVIDIA GPU; `--features cuda`) or `wgpu` (a GPU through Vulkan/Metal;
    /// `--features wgpu`).
    /// Actor processes the learner starts infer on the CPU.
    #[arg(long, global = true, value_enum, default_value_t = Backend::Cpu)]
    device: Backend,
    /// Threads the PPO update may use: with 2 or more the fused update runs the actor's
    /// and the critic's passes side by side, with 1 in turn; the same results either way.
    /// Default: the machine's cores. (`learner sweep` gives each trial its share.)
    #[arg(long, global = true, value_parser = clap::value_parser!(u16).range(1..))]
    threads: Option<u16>,
    #[command(subcommand)]
    command: Command,
}

/// A compute backend `--device` names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum Backend {
    Cpu,
    Blas,
    Cuda,
    Wgpu,
}

impl Backend {
    /// The `BURN_DEVICE` value that makes burn's `Device::default()` this backend.
    fn burn_device(self) -> Result<&'static str> {
        // (burn's name, this crate's feature, whether it is built)
        let (name, feature, built) = match self {
            Backend::Cpu => return Ok("flex"),
            Backend::Blas => ("ndarray", "blas", cfg!(feature = "blas")),
            Backend::Cuda => ("cuda", "cuda", cfg!(feature = "cuda")),
            Backend::Wgpu => ("wgpu", "wgpu", cfg!(feature = "wgpu")),
        };
        anyhow::ensure!(
            built,
            "--device {feature}: this learner was built without it; build it with \
             `cargo build --release -p learner --features {feature}`"
        );
        Ok(name)
    }
}

#[derive(Subcommand)]
enum Command {
    /// Train a policy (one command, local actors, no external services).
    Train(Box<TrainArgs>),
    /// Evaluate a trained policy with the paper's Table 4 (deterministic mean actions).
    Eval(EvalArgs),
    /// Plot a run's training curves like the paper's Figures 5–8 (PNG).
    Report(ReportArgs),
    /// Draw one episode of a trained policy like the paper's Figures 10–12 (PNG + SVG).
    Render(RenderArgs),
    /// Measure training throughput and where the time goes (simulation, inference, update).
    Bench(BenchArgs),
    /// Serve a trained policy over gRPC (`fuzzynav.v1.Policy`, health, reflection).
    Serve(ServeArgs),
    /// Run an actor process for a learner (what `learner train` starts; see also `actor`).
    #[command(hide = true)]
    Actor(actor::cli::ActorArgs),
    /// Measure the transports: rollout throughput over shm and gRPC, policy-broadcast
    /// latency, end-to-end env-steps/s with several actor processes.
    BenchTransport(BenchTransportArgs),
    /// Measure policy queries on loopback: `Act` latency p50/p99 and throughput from one
    /// client and from many at once, and `ActBatch` at several batch sizes.
    BenchPolicy(BenchPolicyArgs),
    /// Run a hyperparameter sweep: every trial of a sweep file (grid × random draws ×
    /// variants × seeds) trained and tested as parallel processes; finished trials are
    /// skipped when restarted. Writes results.csv/.json, summary.md and curves.png.
    Sweep(SweepArgs),
    /// Run a training cluster for a set time with remote actors SIGKILLed and replaced,
    /// sampling RSS, open files, threads, metric series and checkpoint size (soak.jsonl,
    /// soak.json).
    Soak(crate::soak::SoakArgs),
    /// Print a sweep's results beside the paper's Table 4 and the baseline, as Markdown.
    Summarize {
        /// The sweep's output directory (its results.json).
        dir: PathBuf,
        /// Where `baseline-env<E>.json` (from `navsim eval --json`) are (default: DIR).
        #[arg(long)]
        baselines: Option<PathBuf>,
        /// Also draw up to three of each setting's unsolved test layouts (no seed's policy
        /// and not the baseline arrives), driven by its first seed's policy and by the
        /// baseline, into this directory.
        #[arg(long, value_name = "DIR")]
        draw: Option<PathBuf>,
        /// Print Table 3 (the training runs' counts) beside the paper's instead of Table 4.
        #[arg(long, conflicts_with = "draw")]
        table3: bool,
    },
}

#[derive(Args)]
struct SweepArgs {
    /// The sweep file (TOML; see docs/learner.md).
    file: PathBuf,
    /// Output directory (default: runs/sweeps/<file stem>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Trials at once (default: the file's `jobs`, else the machine's cores).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=256))]
    jobs: Option<u64>,
    /// List the trials and check their configs; run nothing.
    #[arg(long)]
    plan: bool,
}

#[derive(Args)]
struct BenchArgs {
    /// Network preset: `cpu`, `paper` or widths like `128,128`.
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Environment 1–4.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u8).range(1..=4))]
    env: u8,
    /// Environments per actor (default: the training default).
    #[arg(long)]
    envs_per_actor: Option<usize>,
    /// Steps per environment per update (default: the training default).
    #[arg(long)]
    horizon: Option<usize>,
    /// Minibatches per epoch (default: the training default).
    #[arg(long)]
    minibatches: Option<usize>,
    /// What runs the PPO update (default: the training default, `auto`).
    #[arg(long, value_enum)]
    engine: Option<crate::ppo::Engine>,
    /// Updates to time.
    #[arg(long, default_value_t = 10)]
    updates: usize,
    /// Skip the second measurement through the threaded training loop.
    #[arg(long)]
    no_loop: bool,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// TLS on the gRPC server (PEM files).
#[derive(Args)]
struct TlsArgs {
    /// Speak TLS with this certificate chain (PEM); needs --tls-key.
    #[arg(long, value_name = "PEM", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, value_name = "PEM", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Mutual TLS: refuse, in the handshake, every client without a certificate this CA
    /// signed (PEM). A routable --grpc then needs no token.
    #[arg(long, value_name = "PEM", requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
}

impl TlsArgs {
    fn server(&self) -> Option<crate::grpc::ServerTls> {
        Some(crate::grpc::ServerTls {
            cert: self.tls_cert.clone()?,
            key: self.tls_key.clone()?,
            client_ca: self.tls_client_ca.clone(),
        })
    }
}

/// Who may call a gRPC server: its token, TLS, and whether a routable address may go without.
#[derive(Args)]
struct AccessArgs {
    /// Refuse every guarded call (`train`: the actors' `Learner` calls, and policy queries
    /// with --guard-policy; `serve`: policy queries) without `authorization: Bearer TOKEN`
    /// (or set FUZZYNAV_TOKEN). Required when --grpc is not a loopback address, unless
    /// --tls-client-ca or --insecure.
    #[arg(long, env = "FUZZYNAV_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Serve a routable --grpc address without a token: anyone who reaches it can use it
    /// (join the run and feed it rollouts, for `train`).
    #[arg(long, conflicts_with = "token")]
    insecure: bool,
    #[command(flatten)]
    tls: TlsArgs,
}

impl AccessArgs {
    /// Refuses to serve `what` on a routable `addr` without a token or mutual TLS unless
    /// --insecure (then warns), and refuses a token that cannot be one or TLS files that
    /// cannot be read.
    fn check(&self, addr: &std::net::SocketAddr, what: &str) -> Result<()> {
        if let Some(tls) = self.tls.server() {
            tls.load()?;
        }
        if let Some(t) = &self.token {
            anyhow::ensure!(
                !t.is_empty() && t.bytes().all(|b| b.is_ascii_graphic()),
                "--token / FUZZYNAV_TOKEN: a token is one or more visible ASCII characters"
            );
            return Ok(());
        }
        if addr.ip().is_loopback() || self.tls.tls_client_ca.is_some() {
            return Ok(());
        }
        anyhow::ensure!(
            self.insecure,
            "--grpc {addr} is reachable from other hosts, and without a token anyone who \
             reaches it can use {what}: set --token (or FUZZYNAV_TOKEN), listen on loopback, \
             or pass --insecure to serve it open"
        );
        tracing::warn!(%addr, "serving {what} on a routable address without a token (--insecure)");
        Ok(())
    }
}

#[derive(Args)]
struct ServeArgs {
    /// A policy blob, or a run directory holding `policy.blob`.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Where to listen (loopback unless told otherwise; port 0: any free port).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:50052")]
    grpc: std::net::SocketAddr,
    #[command(flatten)]
    access: AccessArgs,
    /// Serve Prometheus metrics at ADDR/metrics.
    #[arg(long, value_name = "ADDR")]
    metrics: Option<std::net::SocketAddr>,
    /// Seed of sampled actions (requests with `sample: true`).
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(Args)]
struct BenchTransportArgs {
    /// Chunks per throughput measurement.
    #[arg(long, default_value_t = 200)]
    chunks: usize,
    /// Environments per chunk.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Steps per chunk.
    #[arg(long, default_value_t = 128)]
    horizon: usize,
    /// Presets whose broadcast latency is measured (comma-separated).
    #[arg(long, default_value = "cpu,paper", value_delimiter = ',')]
    presets: Vec<String>,
    /// Broadcasts timed per preset and transport.
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Actor counts of the end-to-end runs (comma-separated; empty: skip).
    #[arg(long, default_value = "1,2,4", value_delimiter = ',')]
    actors: Vec<usize>,
    /// Env steps per end-to-end run.
    #[arg(long, default_value_t = 40_960)]
    steps: u64,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct BenchPolicyArgs {
    /// Network presets to serve (comma-separated: `cpu`, `paper` or widths like `128,128`).
    #[arg(long, default_value = "cpu,paper", value_delimiter = ',')]
    presets: Vec<String>,
    /// Calls timed per measurement.
    #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u64).range(10..))]
    requests: u64,
    /// Clients calling `Act` at once in the concurrent measurement.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u64).range(1..=1024))]
    clients: u64,
    /// States per `ActBatch` call (comma-separated; one measurement each).
    #[arg(long, default_value = "64,1024", value_delimiter = ',', value_parser = clap::value_parser!(u64).range(1..=4096))]
    batch_sizes: Vec<u64>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ReportArgs {
    /// A run directory (with `episodes.csv`).
    run_dir: PathBuf,
    /// Output directory (default: RUN_DIR/plots).
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Args)]
struct RenderArgs {
    /// A policy blob, or a run directory holding `policy.blob`.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Environment 1–4.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u8).range(1..=4))]
    env: u8,
    /// Seed of the test layouts, as for `learner eval`.
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    /// Which test episode to draw: episode I of `learner eval` with the same seed.
    #[arg(long, default_value_t = 0)]
    episode: u64,
    /// Drive the episode with the baseline controller instead of the policy (on the run's
    /// world), to compare the two on one layout.
    #[arg(long)]
    baseline: bool,
    /// Output path without extension (writes .png and .svg).
    #[arg(long, default_value = "episode")]
    out: PathBuf,
}

/// What shapes a run; fixed once it has started, so none of it may be given with `--resume`.
#[derive(Args)]
struct RunSettings {
    /// Run config (TOML: the keys of `TrainConfig`, with [ppo] and [sim.world]/[sim.reward]).
    #[arg(long, conflicts_with = "resume", value_name = "FILE")]
    config: Option<PathBuf>,
    /// Environment 1–4.
    #[arg(long, conflicts_with = "resume", value_parser = clap::value_parser!(u8).range(1..=4))]
    env: Option<u8>,
    /// Training reward.
    #[arg(long, conflicts_with = "resume", value_parser = ["fuzzy", "classic"])]
    reward: Option<String>,
    /// Classic reward coefficients α1,α2,α3.
    #[arg(long, conflicts_with = "resume", value_name = "A1,A2,A3")]
    alpha: Option<String>,
    /// Fuzzy spec: `progress`, `paper`, `strict` or a TOML file.
    #[arg(long, conflicts_with = "resume")]
    fuzzy: Option<String>,
    /// Network preset: `cpu`, `paper` or widths like `128,128`.
    #[arg(long, conflicts_with = "resume")]
    preset: Option<String>,
    /// The network's input features: `raw` (the default: the 11 values alone) or
    /// `egocentric` (the state plus the goal in the robot's frame).
    #[arg(long, conflicts_with = "resume")]
    encoding: Option<policy::Encoding>,
    /// The hidden layers' nonlinearity: `relu` (the paper's) or `tanh`.
    #[arg(long, conflicts_with = "resume")]
    activation: Option<policy::Activation>,
    /// A controller the network's output is added to: `detour` (the default: the controller
    /// that plans an arc round the start–goal midpoint; the network learns a correction of
    /// its action), `baseline` (the reactive controller) or `none`.
    #[arg(long, conflicts_with = "resume")]
    prior: Option<policy::Prior>,
    /// The share of the prior's action that is added, ΔVx and ΔWz, each in [0, 1]
    /// (default 1,1).
    #[arg(long, conflicts_with = "resume", value_name = "VX,WZ", value_parser = parse_gain)]
    prior_gain: Option<[f32; 2]>,
    /// The revision of the prior's controller (default: the newest this build knows); an
    /// earlier one reproduces runs trained on it (docs/learner.md).
    #[arg(long, conflicts_with = "resume", value_name = "N")]
    prior_revision: Option<u32>,
    /// Train on every transition's mirror image too (`true` or `false`): twice the rows per
    /// update from the same episodes.
    #[arg(long, conflicts_with = "resume", value_name = "BOOL")]
    mirror: Option<bool>,
    /// What runs the PPO update: `auto` (`fused` on the CPU backend, `burn` on the others),
    /// `fused` (forward, backward and Adam without a graph) or `burn` (its autodiff graph).
    #[arg(long, conflicts_with = "resume", value_enum)]
    engine: Option<crate::ppo::Engine>,
    /// Local actors (processes, or threads with --transport inproc).
    #[arg(long, conflicts_with = "resume")]
    actors: Option<usize>,
    /// How local actors talk to the learner: shm (processes, iceoryx2), grpc (processes,
    /// loopback gRPC) or inproc (threads: deterministic, exactly resumable).
    #[arg(long, conflicts_with = "resume", value_enum)]
    transport: Option<crate::LocalTransport>,
    /// Chunks more than this many policy versions old are dropped; 0: synchronous.
    #[arg(long, conflicts_with = "resume")]
    max_policy_lag: Option<u64>,
    /// Environments per actor.
    #[arg(long, conflicts_with = "resume")]
    envs_per_actor: Option<usize>,
    /// Steps per environment per update.
    #[arg(long, conflicts_with = "resume")]
    horizon: Option<usize>,
    /// Seed.
    #[arg(long, conflicts_with = "resume")]
    seed: Option<u64>,
}

#[derive(Args)]
struct TrainArgs {
    #[command(flatten)]
    settings: RunSettings,
    /// Stop after this many episodes.
    #[arg(long)]
    episodes: Option<u64>,
    /// Stop after this many environment steps.
    #[arg(long)]
    steps: Option<u64>,
    /// Where the gRPC server for actors listens. Loopback by default; give a routable
    /// address (e.g. 0.0.0.0:50051) to let actors on other hosts join.
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:0")]
    grpc: std::net::SocketAddr,
    #[command(flatten)]
    access: AccessArgs,
    /// Require the token for policy queries (`fuzzynav.v1.Policy`) too.
    #[arg(long, requires = "token")]
    guard_policy: bool,
    /// Serve Prometheus metrics at ADDR/metrics.
    #[arg(long, value_name = "ADDR")]
    metrics: Option<std::net::SocketAddr>,
    /// Run directory (default: runs/env<E>-<reward>-seed<S>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Continue the run in this directory from its checkpoint (only --episodes / --steps may
    /// change; the rest of the config is the checkpoint's).
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "run_dir")]
    resume: Option<PathBuf>,
    /// No progress bar (log lines instead).
    #[arg(long)]
    quiet: bool,
}

#[derive(Args)]
struct EvalArgs {
    /// A policy blob, or a run directory holding `policy.blob`.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Environment 1–4.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u8).range(1..=4))]
    env: u8,
    /// Test episodes.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Robots per world (multi-robot test when > 1).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=16))]
    robots: u64,
    /// Seed of the test layouts (distinct from training seeds).
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `--prior-gain VX,WZ`: two numbers, each checked by the config's validation.
fn parse_gain(s: &str) -> std::result::Result<[f32; 2], String> {
    let parts: Vec<&str> = s.split(',').collect();
    let [vx, wz] = parts[..] else {
        return Err(format!("`{s}`: expected two numbers, VX,WZ (e.g. 0.5,0.5)"));
    };
    let number = |p: &str| {
        p.trim()
            .parse::<f32>()
            .map_err(|e| format!("`{p}` in `{s}`: {e}"))
    };
    Ok([number(vx)?, number(wz)?])
}

fn resolve(args: &RunSettings, episodes: Option<u64>, steps: Option<u64>) -> Result<TrainConfig> {
    let mut cfg = match &args.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("config {}", p.display()))?
        }
        None => TrainConfig::default(),
    };
    if let Some(e) = args.env {
        cfg.env = e;
    }
    if let Some(r) = &args.reward {
        cfg.sim.reward.kind = if r == "classic" {
            RewardKind::Classic
        } else {
            RewardKind::Fuzzy
        };
    }
    if let Some(a) = &args.alpha {
        let v: Vec<f32> = a
            .split(',')
            .map(|x| x.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .context("--alpha: three numbers a1,a2,a3")?;
        let [a1, a2, a3] = v[..] else {
            bail!("--alpha: expected three numbers, got {}", v.len())
        };
        cfg.sim.reward.alpha = [a1, a2, a3];
    }
    if let Some(f) = &args.fuzzy {
        cfg.sim.reward.fuzzy = f.clone();
    }
    if let Some(e) = args.engine {
        cfg.ppo.engine = e;
    }
    if episodes.is_some() || steps.is_some() {
        cfg.episodes = episodes;
        cfg.steps = steps;
    }
    macro_rules! set {
        ($($f:ident),*) => { $(if let Some(v) = &args.$f { cfg.$f = v.clone(); })* };
    }
    set!(
        preset,
        encoding,
        activation,
        prior,
        prior_gain,
        prior_revision,
        mirror,
        actors,
        envs_per_actor,
        horizon,
        seed,
        transport,
        max_policy_lag
    );
    Ok(cfg)
}

/// The trainer of a fresh run, or of the resumed one, and its run directory.
fn start(args: &TrainArgs) -> Result<(Trainer, RunDir)> {
    if let Some(path) = &args.resume {
        let dir = RunDir::new(path);
        let ckpt = Checkpoint::load(&dir.checkpoint())?;
        let trainer = Trainer::resume(ckpt, args.episodes, args.steps)?;
        tracing::info!(
            run = %dir.path().display(),
            policy_version = trainer.version(),
            "resuming the run from its checkpoint"
        );
        return Ok((trainer, dir));
    }
    let cfg = resolve(&args.settings, args.episodes, args.steps)?;
    for advice in cfg.advice() {
        tracing::warn!("{advice}");
    }
    let dir = args
        .run_dir
        .clone()
        .map_or_else(|| RunDir::default_for(&cfg), RunDir::new);
    if dir.holds_run() {
        bail!(
            "{} already holds a run; continue it with --resume {0} or choose another --run-dir",
            dir.path().display()
        );
    }
    Ok((Trainer::new(cfg)?, dir))
}

fn train(args: TrainArgs) -> Result<()> {
    let level = if args.quiet { "info" } else { "warn" };
    if std::env::var_os("RUST_LOG").is_none() {
        // The local actor processes inherit the level: at their own default (info) their
        // lines would cut through the progress bar.
        // SAFETY: no other thread runs yet (`main` calls this first).
        unsafe { std::env::set_var("RUST_LOG", level) };
    }
    init_logging(level);
    let (mut trainer, dir) = start(&args)?;
    // Served once the trainer stands, so that a resumed run reads as its own version from
    // the first scrape, not as 0 while its checkpoint loads.
    if let Some(addr) = args.metrics {
        crate::metrics::install(addr, trainer.version())
            .with_context(|| format!("serving metrics on {addr}"))?;
    }
    let cfg = trainer.config().clone();
    if cfg.transport != crate::LocalTransport::Inproc {
        args.access.check(&args.grpc, "the run")?;
        cfg.check_actor_processes()?;
    }
    dir.create(&cfg)?;
    trainer.checkpoint_to(dir.checkpoint());
    trainer.log_episodes_to(dir.open_episode_log(trainer.logged_episodes())?)?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    let target = cfg.episodes.unwrap_or(0);
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(target)
    };
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} episodes  {msg}")?
            .progress_chars("=> "),
    );
    let mut updates = dir.append_updates()?;
    let mut updates_failing = false;
    let quiet = args.quiet;
    let on_update = |p: &crate::Progress| {
        let msg = format!(
            "{:.0} steps/s  arrive {:.0}%  crash {:.0}%  S_L100 {}  v{}",
            p.steps_per_second,
            100.0 * p.arrival_rate,
            100.0 * p.crash_rate,
            p.score_last100,
            p.version
        );
        bar.set_position(p.episodes.min(target.max(p.episodes)));
        bar.set_message(msg.clone());
        if quiet && p.version.is_multiple_of(10) {
            eprintln!("episodes {}  {msg}", p.episodes);
        }
        // The log is for plots: a full disk must not end a run, but it must be said.
        let mut line = serde_json::to_vec(p).expect("progress serialises");
        line.push(b'\n');
        match updates.write_all(&line) {
            Err(e) if !updates_failing => {
                tracing::warn!(error = %e, "cannot append to updates.jsonl; training goes on");
                updates_failing = true;
            }
            Ok(()) if updates_failing => {
                tracing::info!("updates.jsonl is written again");
                updates_failing = false;
            }
            _ => {}
        }
    };
    let summary = if cfg.transport == crate::LocalTransport::Inproc {
        trainer.run(&stop, on_update)?
    } else {
        let listening = {
            let (bar, addr_file) = (bar.clone(), dir.learner_addr());
            move |addr: std::net::SocketAddr| {
                bar.println(format!("learner listening on {addr} (gRPC)"));
                let _ = std::fs::write(&addr_file, addr.to_string());
            }
        };
        let opts = crate::cluster::ClusterOptions {
            grpc: args.grpc,
            token: args.access.token.clone(),
            guard_policy: args.guard_policy,
            tls: args.access.tls.server(),
            actor_command: (
                std::env::current_exe().context("locating the learner executable")?,
                vec!["actor".into()],
            ),
            on_listening: Some(Arc::new(listening)),
        };
        crate::cluster::run(&mut trainer, opts, stop.clone(), on_update)?
    };
    bar.finish();
    updates.flush()?;
    // Episodes an update could not write (a full disk) are tried once more; a failure now
    // is an error, and the checkpoint still holds them.
    trainer.flush_episode_log()?;
    dir.write_policy(&trainer.selected_policy_blob())?;
    if let Some(v) = &summary.selected {
        dir.write_final_policy(&trainer.policy_blob())?;
        println!(
            "policy: v{} chosen by validation (arrived {} crashed {} of {}); the last policy is in policy-final.blob",
            v.version, v.arrived, v.crashed, v.episodes
        );
    }
    dir.write_summary(&summary)?;
    let t = &summary.table3;
    println!(
        "run {} — Env {}, {} reward, {} episodes, {} env steps in {:.0} s",
        dir.path().display(),
        cfg.env,
        cfg.sim.reward.kind.name(),
        t.episodes,
        summary.last.env_steps,
        summary.seconds
    );
    println!("Table 3     C     A     S");
    for (name, c) in [("ALL", t.all), ("L100", t.last), ("Best", t.best)] {
        println!(
            "  {name:<6} {:>5} {:>5} {:>5}",
            c.crashes, c.arrivals, c.score
        );
    }
    if t.windows > 0 {
        println!(
            "  windows of 100 after the first ({}): C {:.1} ± {:.1}, A {:.1} ± {:.1}, S {:.1} ± {:.1}",
            t.windows,
            t.window_crashes.mean,
            t.window_crashes.sd,
            t.window_arrivals.mean,
            t.window_arrivals.sd,
            t.window_score.mean,
            t.window_score.sd
        );
    }
    println!("policy: {}", dir.policy().display());
    println!(
        "checkpoint: {} (continue with --resume {})",
        dir.checkpoint().display(),
        dir.path().display()
    );
    Ok(())
}

fn load_policy(path: &Path) -> Result<(LoadedPolicy, Option<TrainConfig>)> {
    let (blob, cfg) = crate::run_dir::policy_source(path)?;
    let bytes = std::fs::read(&blob).with_context(|| format!("reading {}", blob.display()))?;
    Ok((
        LoadedPolicy::from_blob(&bytes, STATE_DIM, ACTION_DIM, &Device::default())
            .with_context(|| format!("loading {}", blob.display()))?,
        cfg,
    ))
}

/// A trained policy and a world of `env` with `robots` robots under the run's config.
fn policy_world(
    checkpoint: &Path,
    env: u8,
    robots: usize,
) -> Result<(LoadedPolicy, SimConfig, World)> {
    let (policy, cfg) = load_policy(checkpoint)?;
    let sim: SimConfig = cfg.map(|c| c.sim).unwrap_or_default();
    let world = World::new(
        Arc::new(sim.world.clone()),
        Arc::new(RewardModel::new(sim.reward.clone())?),
        EnvKind::from_number(env)?,
        robots,
    )?;
    Ok((policy, sim, world))
}

fn eval(args: EvalArgs) -> Result<()> {
    let (policy, _, mut world) = policy_world(&args.checkpoint, args.env, args.robots as usize)?;
    let device = Device::default();
    let episodes = evaluate(&mut world, args.episodes, args.seed, |s| {
        let m = policy.means(s, &device);
        [m[0], m[1]]
    })?;
    let t = table4(&episodes);
    if args.json {
        println!(
            "{}",
            serde_json::json!({"env": args.env, "robots": args.robots, "episodes": args.episodes, "policy_version": policy.version, "table4": t})
        );
    } else {
        println!(
            "Table 4 — policy v{}, Env {}, {} episode(s) × {} robot(s)",
            policy.version, args.env, args.episodes, args.robots
        );
        print!("{t}");
    }
    Ok(())
}

fn bench(args: BenchArgs) -> Result<()> {
    // The shapes default to training's, so the bench measures the update a run performs.
    let defaults = TrainConfig::default();
    let mut cfg = TrainConfig {
        env: args.env,
        preset: args.preset,
        envs_per_actor: args.envs_per_actor.unwrap_or(defaults.envs_per_actor),
        horizon: args.horizon.unwrap_or(defaults.horizon),
        ..defaults
    };
    if let Some(m) = args.minibatches {
        cfg.ppo.minibatches = m;
    }
    if let Some(e) = args.engine {
        cfg.ppo.engine = e;
    }
    let r = crate::bench::throughput(&cfg, args.updates, !args.no_loop)?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!(
        "preset {} ({} parameters) on {}, {} engine, Env {}, {} envs × {} steps, {} updates",
        r.preset, r.parameters, r.device, r.engine, r.env, r.envs, r.horizon, r.updates
    );
    println!(
        "  breakdown run: {:.0} env-steps/s",
        r.breakdown_env_steps_per_second
    );
    let (s, u, sh) = (&r.seconds, &r.micros_per_env_step, &r.share);
    for (name, sec, us, share) in [
        ("simulation", s.simulation, u.simulation, sh.simulation),
        ("inference", s.inference, u.inference, sh.inference),
        ("assemble", s.assemble, u.assemble, sh.assemble),
        ("update", s.update, u.update, sh.update),
        ("broadcast", s.broadcast, u.broadcast, sh.broadcast),
    ] {
        println!(
            "  {name:<10} {sec:>9.3} s {us:>10.2} µs/step {:>5.1} %",
            100.0 * share
        );
    }
    if let Some(v) = r.loop_env_steps_per_second {
        println!("  training loop: {v:.0} env-steps/s");
    }
    println!(
        "  bound: {:.0} rows/s forward+backward of both networks at {} rows = {:.0} \
         env-steps/s; {} at {:.1} % of it (median of {} rounds: {})",
        r.network_rows_per_second,
        crate::bench::BOUND_BATCH,
        r.bound_env_steps_per_second,
        if r.loop_env_steps_per_second.is_some() {
            "the loop"
        } else {
            "the breakdown run"
        },
        100.0 * r.share_of_bound,
        r.share_of_bound_by_round.len(),
        r.share_of_bound_by_round
            .iter()
            .map(|x| format!("{:.1} %", 100.0 * x))
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!(
        "  the same passes at the minibatch's {} rows: {:.0} rows/s = {:.0} env-steps/s; \
         {:.1} % of it",
        r.minibatch_rows,
        r.minibatch_rows_per_second,
        r.minibatch_bound_env_steps_per_second,
        100.0 * r.share_of_minibatch_bound
    );
    println!(
        "  update: {:.1} GFLOP/s (6 FLOPs per parameter per row per epoch); a plain \
         [{} × {w}] × [{w} × {w}] matrix product on the same backend: {:.1} GFLOP/s ({:.0} %)",
        r.update_gflops,
        r.minibatch_rows,
        r.matmul_gflops,
        100.0 * r.update_share_of_matmul,
        w = r.matmul_width
    );
    Ok(())
}

fn serve(args: ServeArgs) -> Result<()> {
    use crate::health::standard_services;
    use crate::policy_service::PolicyService;
    init_logging("info");
    args.access.check(&args.grpc, "the policy")?;
    if let Some(addr) = args.metrics {
        crate::metrics::install(addr, 0).with_context(|| format!("serving metrics on {addr}"))?;
    }
    let (blob, _) = crate::run_dir::policy_source(&args.checkpoint)?;
    let bytes = std::fs::read(&blob).with_context(|| format!("reading {}", blob.display()))?;
    let version = LoadedPolicy::from_blob(&bytes, STATE_DIM, ACTION_DIM, &Device::default())
        .with_context(|| format!("loading {}", blob.display()))?
        .version;
    let svc = PolicyService::start(args.seed).context("starting the inference thread")?;
    svc.publish(proto::PolicyUpdate {
        version,
        blob: Arc::new(bytes),
    });
    // Listen only once queries can be answered: health says SERVING from the first probe.
    svc.ready(std::time::Duration::from_secs(30))
        .map_err(|why| anyhow::anyhow!("the inference thread is not ready: {why}"))?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let mut server = crate::grpc::server_for(args.access.tls.server().as_ref())?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(args.grpc)
            .await
            .with_context(|| format!("binding {}", args.grpc))?;
        let addr = listener.local_addr()?;
        let (health, reflection) = standard_services(vec![svc.health()]).await?;
        println!(
            "serving policy v{version} from {} on {addr}",
            blob.display()
        );
        std::io::stdout().flush()?;
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        server
            .add_service(health)
            .add_service(reflection)
            .add_service(tonic::service::interceptor::InterceptedService::new(
                svc.into_server(),
                crate::grpc::token_interceptor(args.access.token.clone()),
            ))
            .serve_with_incoming_shutdown(crate::grpc::incoming(listener), async move {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            })
            .await?;
        Ok(())
    })
}

fn bench_policy(args: BenchPolicyArgs) -> Result<()> {
    init_logging("warn");
    let r = crate::bench_policy::run(&crate::bench_policy::PolicyBenchConfig {
        presets: args.presets,
        requests: args.requests as usize,
        clients: args.clients as usize,
        batch_sizes: args.batch_sizes.iter().map(|&b| b as usize).collect(),
    })?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!(
        "policy queries on loopback ({} runtime threads):",
        r.runtime_threads
    );
    for q in &r.results {
        println!(
            "  {:<5} {:<14} {:>3} client(s) × {:>4} state(s): p50 {:>8.1} µs  p99 {:>8.1} µs  {:>8.0} calls/s  {:>9.0} states/s  {:.1} rows/pass",
            q.preset,
            q.mode,
            q.clients,
            q.states_per_call,
            q.latency_seconds_p50 * 1e6,
            q.latency_seconds_p99 * 1e6,
            q.calls_per_second,
            q.states_per_second,
            q.mean_batch_rows
        );
    }
    Ok(())
}

fn bench_transport(args: BenchTransportArgs) -> Result<()> {
    init_logging("warn");
    let cfg = crate::bench_transport::TransportBenchConfig {
        chunks: args.chunks,
        envs: args.envs,
        horizon: args.horizon,
        presets: args.presets,
        repeats: args.repeats.max(1),
        actors: args.actors,
        steps: args.steps,
        actor_command: (
            std::env::current_exe().context("locating the learner executable")?,
            vec!["actor".into()],
        ),
    };
    let r = crate::bench_transport::run(&cfg)?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!(
        "rollouts ({} envs × {} steps per chunk):",
        r.envs, r.horizon
    );
    for t in &r.rollouts {
        println!(
            "  {:<4} {:>8.0} chunks/s {:>8.1} MB/s ({} B per chunk)",
            t.transport, t.chunks_per_second, t.mb_per_second, t.chunk_bytes
        );
    }
    println!("  shm / gRPC: {:.1}×", r.shm_speedup);
    println!("policy broadcast:");
    for b in &r.broadcast {
        println!(
            "  {:<5} {:<4} {:>11} B  delivery p50 {:.4} s (max {:.4})  load p50 {:.4} s",
            b.preset,
            b.transport,
            b.blob_bytes,
            b.delivery_seconds_p50,
            b.delivery_seconds_max,
            b.load_seconds_p50
        );
    }
    for e in &r.end_to_end {
        println!(
            "end to end, {} actor(s) over {}: {:.0} env-steps/s ({} steps, {} updates)",
            e.actors, e.transport, e.env_steps_per_second, e.env_steps, e.updates
        );
    }
    Ok(())
}

fn report(args: ReportArgs) -> Result<()> {
    let dir = RunDir::new(&args.run_dir);
    let rows = crate::report::read_episodes(&dir.episodes())?;
    if rows.is_empty() {
        bail!("{}: no episodes yet", args.run_dir.display());
    }
    let label = dir.read_config()?.map_or_else(
        || args.run_dir.display().to_string(),
        |c| {
            format!(
                "Env {}, {} reward, seed {}",
                c.env,
                c.sim.reward.kind.name(),
                c.seed
            )
        },
    );
    let curves = crate::report::Curves::of(&rows, crate::progress::WINDOW);
    let out = args.out.unwrap_or_else(|| args.run_dir.join("plots"));
    for p in crate::report::plot(&curves, &out, &label)? {
        println!("{}", p.display());
    }
    Ok(())
}

fn render(args: RenderArgs) -> Result<()> {
    let (png, svg) = draw_test_episode(
        &args.checkpoint,
        args.env,
        args.seed,
        args.episode,
        args.baseline,
        &args.out,
    )?;
    println!("{}\n{}", png.display(), svg.display());
    Ok(())
}

/// Draws test episode `episode` of `learner eval --seed seed` in `env`, driven by the
/// policy of `checkpoint` or by the baseline controller on that run's world.
fn draw_test_episode(
    checkpoint: &Path,
    env: u8,
    seed: u64,
    episode: u64,
    baseline: bool,
    out: &Path,
) -> Result<(PathBuf, PathBuf)> {
    use rand::SeedableRng;
    use sim_core::render::{FigureGeometry, render_episode};
    let (policy, sim, mut world) = policy_world(checkpoint, env, 1)?;
    let device = Device::default();
    world.reset(&mut rand_pcg::Pcg64Mcg::seed_from_u64(
        sim_core::derive_seed(seed, episode),
    ))?;
    let controller = sim_core::Baseline::default();
    let trace = sim_core::Trace::record(&mut world, |s| {
        if baseline {
            return Some(controller.act(s));
        }
        let m = policy.means(s, &device);
        Some([m[0], m[1]])
    });
    let geometry = FigureGeometry::of(&sim.world);
    let driver = if baseline {
        "baseline controller".to_string()
    } else {
        format!("policy v{}", policy.version)
    };
    // The training reward's return says what the run paid for the drawn behaviour (a
    // stall in front of an obstacle, say) against what an arrival pays.
    let kind = sim.reward.kind;
    let paid: f32 = trace.steps.iter().map(|s| s.info.reward(kind)).sum();
    let title = format!(
        "Env {env} — {driver}, test episode {episode} (seed {seed}): {} after {} steps, {} return {paid:+.0}",
        trace.outcome().as_str(),
        trace.steps.len(),
        kind.name()
    );
    Ok(render_episode(&trace, &geometry, &title, out)?)
}

/// Draws up to three unsolved layouts of each setting and environment into `dir`, each by
/// the setting's first-seed policy and by the baseline; returns the Markdown lines.
fn draw_unsolved(sweep: &Path, unsolved: &[crate::report::Unsolved], dir: &Path) -> Result<String> {
    let mut out = String::new();
    for u in unsolved {
        let Some(seed) = u.test_seed else { continue };
        // "literal paper reward · env=4" → "literal-paper-reward-env-4".
        let slug = u
            .setting
            .split(|c: char| !c.is_ascii_alphanumeric())
            .filter(|w| !w.is_empty())
            .collect::<Vec<_>>()
            .join("-");
        let run = sweep.join("trials").join(&u.trial).join("run");
        for &episode in u.episodes.iter().take(3) {
            for (baseline, who) in [(false, "policy"), (true, "baseline")] {
                let stem = dir.join(format!("env{}-{slug}-test{episode}-{who}", u.env));
                let (png, _) =
                    draw_test_episode(&run, u.env, seed, episode as u64, baseline, &stem)?;
                out.push_str(&format!("- {}\n", png.display()));
            }
        }
    }
    Ok(out)
}

/// Logs to stderr, filtered by `RUST_LOG` (default `default`).
fn init_logging(default: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour codes only for a terminal: not in `docker logs`, journald or a file.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

fn actor(args: actor::cli::ActorArgs) -> Result<()> {
    actor::cli::init_logging();
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    actor::cli::run(args, stop)
}

fn sweep(args: SweepArgs) -> Result<()> {
    use crate::sweep::{self, RunOptions, SweepFile};
    let file = SweepFile::load(&args.file)?;
    let trials = file.trials()?;
    if args.plan {
        for t in &trials {
            println!("{}  {}, seed {}", t.id, t.setting, t.seed);
        }
        println!("{} trials", trials.len());
        return Ok(());
    }
    let out = args.out.unwrap_or_else(|| {
        let stem = args
            .file
            .file_stem()
            .map_or("sweep".into(), |s| s.to_string_lossy());
        PathBuf::from("runs/sweeps").join(stem.as_ref())
    });
    let opts = RunOptions {
        out: out.clone(),
        jobs: args.jobs.map(|j| j as usize),
        learner: std::env::current_exe().context("locating the learner executable")?,
    };
    eprintln!(
        "sweep {}: {} trials into {}",
        args.file.display(),
        trials.len(),
        out.display()
    );
    let results = sweep::run(&file, &opts, |r, done, total| {
        eprintln!(
            "[{done}/{total}] Env {} · {}, seed {}: arrived {} crashed {} of {} ({:.0} s)",
            r.env, r.setting, r.seed, r.test.arrived, r.test.crashed, r.test.episodes, r.seconds
        );
    })?;
    print!("{}", sweep::markdown(&sweep::summarize(&results)));
    println!(
        "\n{} trials: {}",
        results.len(),
        ["results.csv", "results.json", "summary.md", "curves.png"]
            .map(|f| out.join(f).display().to_string())
            .join(", ")
    );
    Ok(())
}

impl Command {
    /// Whether the command's product is what it writes (tables, plans, benchmarks, figures),
    /// rather than a run, a sweep's trials, a server or an actor that must outlive its
    /// terminal.
    fn only_reports(&self) -> bool {
        match self {
            Command::Sweep(a) => a.plan,
            Command::Summarize { .. }
            | Command::Eval(_)
            | Command::Bench(_)
            | Command::Report(_)
            | Command::Render(_) => true,
            Command::Train(_)
            | Command::Serve(_)
            | Command::Actor(_)
            | Command::Soak(_)
            | Command::BenchTransport(_)
            | Command::BenchPolicy(_) => false,
        }
    }
}

/// A command that only reports ends quietly when its reader goes away (`learner sweep FILE
/// --plan | head`), as Unix tools end: Rust ignores SIGPIPE, and the next `println!` into
/// the closed pipe would panic. The others keep ignoring it: a training run, a sweep's
/// trials, a server or an actor must not die at once because a terminal or a socket's peer
/// went away, and they see a closed peer as an error to handle instead.
fn end_quietly_when_the_reader_goes() {
    #[cfg(unix)]
    // SAFETY: called before any thread starts; restoring a signal's default disposition
    // touches nothing else of the process.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// Parses the command line and runs the command.
pub fn main() -> Result<()> {
    let cli = Cli::parse();
    let device = cli.device.burn_device()?;
    // SAFETY: nothing else runs yet (no thread is started before this), and every device
    // in this process comes from `Device::default()`, which reads BURN_DEVICE.
    unsafe { std::env::set_var("BURN_DEVICE", device) };
    if let Some(threads) = cli.threads {
        crate::fused::set_threads(usize::from(threads));
    }
    if cli.command.only_reports() {
        end_quietly_when_the_reader_goes();
    }
    match cli.command {
        Command::Sweep(a) => sweep(a),
        Command::Soak(a) => {
            init_logging("warn");
            let out = a.out.clone();
            let s = crate::soak::run(a)?;
            println!("{}", serde_json::to_string_pretty(&s)?);
            println!("samples: {}", out.join("soak.jsonl").display());
            Ok(())
        }
        Command::Actor(a) => actor(a),
        Command::Serve(a) => serve(a),
        Command::Train(a) => train(*a),
        Command::Report(a) => report(a),
        Command::Render(a) => render(a),
        Command::Bench(a) => bench(a),
        Command::BenchTransport(a) => bench_transport(a),
        Command::BenchPolicy(a) => bench_policy(a),
        Command::Summarize {
            dir,
            baselines,
            draw,
            table3,
        } => {
            let results = crate::sweep::load_results(&dir)?;
            if table3 {
                let mut configs = std::collections::BTreeMap::new();
                for r in &results {
                    configs.insert(r.id.clone(), crate::sweep::trial_config(&dir, &r.id)?);
                }
                let reward_of = |r: &crate::sweep::TrialResult| {
                    configs.get(&r.id).map(|c| c.sim.reward.clone())
                };
                print!("{}", crate::report::table3_markdown(&results, reward_of));
                return Ok(());
            }
            let summaries = crate::sweep::summarize(&results);
            let baselines = baselines.unwrap_or_else(|| dir.clone());
            print!("{}", crate::report::study_table(&summaries, &baselines)?);
            let unsolved = crate::report::unsolved(&results, &baselines)?;
            if !unsolved.is_empty() {
                println!("\nTest layouts that no seed's policy and not the baseline arrive in:\n");
                print!("{}", crate::report::unsolved_markdown(&unsolved));
            }
            if let Some(draw) = draw {
                print!("{}", draw_unsolved(&dir, &unsolved, &draw)?);
            }
            Ok(())
        }
        Command::Eval(a) => eval(a),
    }
}

#[cfg(test)]
mod tests {
    use super::parse_gain;

    #[test]
    fn a_prior_gain_is_two_numbers() {
        assert_eq!(parse_gain("0.5,0.25"), Ok([0.5, 0.25]));
        assert_eq!(parse_gain("0, 1"), Ok([0.0, 1.0]));
        for bad in ["0.5", "0.5,0.5,0.5", "half,0.5", ""] {
            let e = parse_gain(bad).unwrap_err();
            assert!(e.contains(&format!("`{bad}`")) || e.contains("in `"), "{e}");
        }
    }
}
