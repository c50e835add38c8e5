//! The `actor` process: `actor --learner ADDR --transport shm|grpc --envs N --env E --seed S
//! [--token T]`. The same code runs as `learner actor …` when `learner train` supervises its
//! local actors.
//!
//! It registers with the learner (which hands out the actor id and the run config — the
//! world and the reward every actor must simulate), then runs the actor loop until it is
//! told to stop (Ctrl-C, SIGTERM, or its supervising parent exiting). A learner that goes
//! away is waited for and found again; its restarts cost the actor nothing but the chunks
//! in flight.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use serde::Deserialize;
use tracing::{info, warn};

use policy::Device;
use proto::metrics as names;
use proto::pb;
use sim_core::{EnvKind, RewardModel, SimConfig};

use crate::remote::{Registration, Remote, RemoteConfig};
use crate::{ActorConfig, ActorLoop, GrpcTransport, ShmTransport, Transport};

/// How chunks and policies travel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TransportKind {
    /// iceoryx2 shared memory (the learner must be on this host).
    Shm,
    /// gRPC (any host).
    Grpc,
}

/// The actor's command line.
#[derive(Args, Clone, Debug)]
pub struct ActorArgs {
    /// The learner's gRPC address: `host:port` or `http://host:port`.
    #[arg(long, value_name = "ADDR")]
    pub learner: String,
    /// Transport for rollouts and policies (shm: registration still uses ADDR).
    #[arg(long, value_enum, default_value = "grpc")]
    pub transport: TransportKind,
    /// Environments stepped together (N).
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u32).range(1..=4096))]
    pub envs: u32,
    /// Environment 1–4.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=4))]
    pub env: u32,
    /// Base seed of the environments and of action sampling, mixed with the actor id the
    /// learner assigns: replicas started with the same command (`docker compose --scale`,
    /// a Kubernetes Deployment) still simulate different episodes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Steps per environment per chunk (H).
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub horizon: u32,
    /// Bearer token the learner requires (or set FUZZYNAV_TOKEN).
    #[arg(long, env = "FUZZYNAV_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Speak TLS to an `https://` learner, trusting this CA (PEM).
    #[arg(long, value_name = "PEM")]
    pub tls_ca: Option<PathBuf>,
    /// The name the learner's certificate must carry (default: the host of --learner).
    #[arg(long, value_name = "NAME", requires = "tls_ca")]
    pub tls_domain: Option<String>,
    /// For mutual TLS: this actor's certificate chain (PEM); needs --tls-key.
    #[arg(long, value_name = "PEM", requires_all = ["tls_ca", "tls_key"])]
    pub tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, value_name = "PEM", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// A name for the learner's logs (default: host name and process id).
    #[arg(long)]
    pub name: Option<String>,
    /// Serve this actor's Prometheus metrics at ADDR/metrics.
    #[arg(long, value_name = "ADDR")]
    pub metrics: Option<SocketAddr>,
    /// Exit when the process with this id is no longer the parent (set by a supervisor).
    #[arg(long, hide = true)]
    pub parent_pid: Option<u32>,
}

/// The run config as far as an actor needs it.
#[derive(Deserialize)]
struct RunConfig {
    #[serde(default)]
    sim: SimConfig,
}

fn endpoint(addr: &str, tls: bool) -> Result<String> {
    match (addr.split_once("://"), tls) {
        (Some(("https", _)), true) | (Some(("http", _)), false) => Ok(addr.to_string()),
        (None, true) => Ok(format!("https://{addr}")),
        (None, false) => Ok(format!("http://{addr}")),
        (Some(("https", _)), false) => anyhow::bail!(
            "--learner {addr}: TLS needs the CA that signed the learner's certificate \
             (--tls-ca PEM)"
        ),
        (Some(("http", _)), true) => {
            anyhow::bail!("--learner {addr}: with --tls-ca, dial https:// (or host:port)")
        }
        (Some((scheme, _)), _) => {
            anyhow::bail!("--learner {addr}: the scheme is http or https, not {scheme}")
        }
    }
}

/// Refuses `envs × horizon` whose chunks no learner takes (each transport's limit is
/// 16 MiB), before anything is simulated.
fn check_chunk_size(envs: u32, horizon: u32) -> Result<()> {
    use sim_core::{ACTION_DIM, STATE_DIM};
    let steps = envs as usize * horizon as usize;
    // Per step: state, action, log-prob and reward (f32), two flags (u8); per env: the last
    // state. Truncations and episode reports come on top.
    let bytes = steps * ((STATE_DIM + ACTION_DIM + 2) * 4 + 2) + envs as usize * STATE_DIM * 4;
    anyhow::ensure!(
        bytes <= proto::shm::MAX_ROLLOUT_FRAME_BYTES,
        "--envs {envs} × --horizon {horizon}: one chunk would be at least {:.1} MiB, and a \
         learner takes at most {} MiB; lower --envs or --horizon",
        bytes as f64 / (1 << 20) as f64,
        proto::shm::MAX_ROLLOUT_FRAME_BYTES >> 20
    );
    Ok(())
}

/// The TLS of the learner connection the flags ask for; an error names a file that cannot
/// be read.
fn client_tls(args: &ActorArgs) -> Result<Option<tonic::transport::ClientTlsConfig>> {
    use tonic::transport::{Certificate, ClientTlsConfig, Identity};
    let Some(ca) = &args.tls_ca else {
        return Ok(None);
    };
    let read =
        |p: &PathBuf| std::fs::read(p).with_context(|| format!("reading TLS file {}", p.display()));
    let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read(ca)?));
    if let (Some(cert), Some(key)) = (&args.tls_cert, &args.tls_key) {
        tls = tls.identity(Identity::from_pem(read(cert)?, read(key)?));
    }
    if let Some(domain) = &args.tls_domain {
        tls = tls.domain_name(domain.clone());
    }
    Ok(Some(tls))
}

/// Describes the actor's metrics (HELP text) and serves them when asked to.
fn install_metrics(addr: Option<SocketAddr>) -> Result<()> {
    let Some(addr) = addr else { return Ok(()) };
    metrics_exporter_prometheus::PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets(&[1e-4, 3e-4, 1e-3, 3e-3, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0])
        .context("histogram buckets")?
        .install()
        .with_context(|| format!("serving metrics on {addr}"))?;
    names::describe();
    Ok(())
}

/// Sets `stop` when the supervising parent is gone, and exits if the loop does not stop.
fn watch_parent(parent: u32, stop: Arc<AtomicBool>) {
    std::thread::spawn(move || {
        loop {
            std::thread::sleep(Duration::from_millis(250));
            if std::os::unix::process::parent_id() != parent {
                warn!("the supervising learner is gone; stopping");
                stop.store(true, Ordering::Relaxed);
                std::thread::sleep(Duration::from_secs(3));
                std::process::exit(0);
            }
        }
    });
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "actor".into())
}

/// Runs the actor until it is told to stop.
pub fn run(args: ActorArgs, stop: Arc<AtomicBool>) -> Result<()> {
    install_metrics(args.metrics)?;
    if let Some(parent) = args.parent_pid {
        watch_parent(parent, stop.clone());
    }
    let env = EnvKind::from_number(args.env as u8)?;
    check_chunk_size(args.envs, args.horizon)?;
    let tls = client_tls(&args)?;
    let mut cfg = RemoteConfig::new(
        endpoint(&args.learner, tls.is_some())?,
        pb::EnvConfig {
            env: args.env,
            num_envs: args.envs,
            horizon: args.horizon,
            seed: args.seed,
        },
    );
    cfg.token = args.token.clone();
    cfg.tls = tls;
    cfg.name = args
        .name
        .clone()
        .unwrap_or_else(|| format!("{}-{}", hostname(), std::process::id()));
    let mut transport: Box<dyn RemoteTransport> = match args.transport {
        TransportKind::Grpc => Box::new(GrpcTransport::connect(cfg, stop.clone())?),
        TransportKind::Shm => Box::new(ShmTransport::connect(cfg, stop.clone())?),
    };
    info!(learner = %args.learner, transport = ?args.transport, "connecting");
    let reg = first_registration(transport.remote(), &stop)?;
    let Some(reg) = reg else { return Ok(()) };
    let run: RunConfig = toml::from_str(&reg.run_config_toml)
        .context("the learner's run config (RegisterResponse.run_config_toml)")?;
    let world = Arc::new(run.sim.world);
    let rewards = Arc::new(RewardModel::new(run.sim.reward)?);
    let actor_cfg = ActorConfig {
        actor_id: reg.actor_id,
        env,
        envs: args.envs as usize,
        horizon: args.horizon as usize,
        seed: sim_core::derive_seed(args.seed, u64::from(reg.actor_id)),
        synchronous: reg.max_policy_lag == 0,
    };
    let mut actor = match ActorLoop::new(
        actor_cfg,
        world,
        rewards,
        transport.as_transport(),
        Device::default(),
    ) {
        Ok(a) => a,
        Err(crate::ActorError::Transport(_)) => return Ok(()),
        Err(e) => return Err(e.into()),
    };
    info!(
        actor_id = reg.actor_id,
        env = args.env,
        envs = args.envs,
        synchronous = reg.max_policy_lag == 0,
        "collecting"
    );
    let mut last = Instant::now();
    while let Some(t) = actor.step(transport.as_transport())? {
        let steps = u64::from(args.envs) * u64::from(args.horizon);
        let rate = steps as f64 / last.elapsed().as_secs_f64().max(1e-9);
        last = Instant::now();
        transport.remote().report_steps_per_second(rate);
        let timings = actor.timings();
        let per_step = |s: f64| s / timings.env_steps.max(1) as f64;
        metrics::counter!(names::ACTOR_ENV_STEPS).increment(steps);
        metrics::gauge!(names::ACTOR_ENV_STEPS_PER_SECOND).set(rate);
        metrics::gauge!(names::ACTOR_INFERENCE_PER_STEP).set(per_step(timings.inference));
        metrics::gauge!(names::ACTOR_SIMULATION_PER_STEP).set(per_step(timings.simulation));
        metrics::histogram!(names::ACTOR_SEND_SECONDS).record(t.send);
        metrics::histogram!(names::ACTOR_POLICY_WAIT_SECONDS).record(t.policy);
        metrics::gauge!(names::ACTOR_POLICY_VERSION).set(actor.policy_version() as f64);
    }
    if let Some(why) = transport.remote().fatal() {
        anyhow::bail!("{why}");
    }
    info!("stopped");
    Ok(())
}

/// Waits for the first registration, saying every few seconds why it has not happened yet.
fn first_registration(remote: &Remote, stop: &AtomicBool) -> Result<Option<Registration>> {
    let mut told = Instant::now();
    loop {
        if let Some(why) = remote.fatal() {
            anyhow::bail!("{why}");
        }
        if stop.load(Ordering::Relaxed) {
            return Ok(None);
        }
        if let Some(r) = remote.current() {
            return Ok(Some(r));
        }
        if told.elapsed() > Duration::from_secs(5) {
            told = Instant::now();
            warn!(
                error = remote.last_error().as_deref().unwrap_or("no answer yet"),
                "waiting for the learner"
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A transport with a control session (both network transports).
trait RemoteTransport: Transport {
    fn remote(&self) -> &Remote;
    fn as_transport(&mut self) -> &mut dyn Transport;
}

impl RemoteTransport for GrpcTransport {
    fn remote(&self) -> &Remote {
        GrpcTransport::remote(self)
    }
    fn as_transport(&mut self) -> &mut dyn Transport {
        self
    }
}

impl RemoteTransport for ShmTransport {
    fn remote(&self) -> &Remote {
        ShmTransport::remote(self)
    }
    fn as_transport(&mut self) -> &mut dyn Transport {
        self
    }
}

/// fuzzynav's actor: simulators and batched inference feeding a learner.
#[derive(clap::Parser)]
#[command(name = "actor", version, about)]
struct Cli {
    #[command(flatten)]
    args: ActorArgs,
}

/// The `actor` binary: parses its command line, logs to stderr and runs until Ctrl-C or
/// SIGTERM.
pub fn main() -> Result<()> {
    let cli = <Cli as clap::Parser>::parse();
    init_logging();
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    run(cli.args, stop)
}

/// Logs to stderr, filtered by `RUST_LOG` (default `info`).
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour codes only for a terminal: not in `docker logs`, journald or a file.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

#[cfg(test)]
mod tests {
    use super::endpoint;

    #[test]
    fn chunks_larger_than_a_learner_takes_are_refused_at_start() {
        assert!(super::check_chunk_size(16, 64).is_ok());
        assert!(super::check_chunk_size(64, 2048).is_ok());
        let err = super::check_chunk_size(4096, 100_000)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("--envs 4096") && err.contains("16 MiB"),
            "{err}"
        );
    }

    #[test]
    fn the_learner_address_and_tls_must_agree() {
        assert_eq!(endpoint("h:1", false).unwrap(), "http://h:1");
        assert_eq!(endpoint("h:1", true).unwrap(), "https://h:1");
        assert_eq!(endpoint("http://h:1", false).unwrap(), "http://h:1");
        assert_eq!(endpoint("https://h:1", true).unwrap(), "https://h:1");
        let no_ca = endpoint("https://h:1", false).unwrap_err().to_string();
        assert!(no_ca.contains("--tls-ca"), "{no_ca}");
        assert!(endpoint("http://h:1", true).is_err());
        assert!(endpoint("ftp://h:1", false).is_err());
    }
}
