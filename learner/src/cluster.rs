//! A training run over actor processes: the learner's gRPC server and shared memory feeding
//! one [`Hub`], supervised local actors, and remote actors joining at any time.
//!
//! ```text
//!  local actors (processes) ──shm──► ShmHub ──┐
//!                                             ├─► Hub (admits, counts, bounded queue) ─► Trainer
//!  remote actors ────────────gRPC──► Learner ─┘                                          │
//!        ▲    ▲                                                                          │
//!        └────┴──────────── policy: shm publisher + SubscribePolicy ◄────────────────────┘
//! ```
//!
//! Every actor registers over gRPC (loopback for local ones), which hands out ids, the run
//! config and the shared-memory namespace. The same server answers policy queries
//! (`fuzzynav.v1.Policy`, always the newest policy), gRPC health (the trainer's and the
//! inference thread's and the shared-memory broadcast's, [`crate::health`]) and reflection; the token guards the `Learner`
//! service, and the `Policy` service too with `guard_policy`; health and reflection stay open
//! for probes. The server binds where `grpc` says — loopback unless told otherwise (the
//! command line refuses a routable address without a token unless `--insecure`).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::Context;
use tokio::sync::mpsc;
use tonic::service::interceptor::InterceptedService;
use tracing::{info, warn};

use proto::{PolicyUpdate, RolloutChunk};

use crate::config::LocalTransport;
use crate::grpc::{LearnerService, token_interceptor};
use crate::health::standard_services;
use crate::hub::{ACTOR_SILENCE, Hub, HubConfig};
use crate::policy_service::PolicyService;
use crate::progress::RunSummary;
use crate::shm::{ShmHub, fresh_namespace};
use crate::supervise::{LaunchSpec, Supervisor};
use crate::train::Source;
use crate::{Progress, Trainer};

/// How the learner serves its actors.
#[derive(Clone)]
pub struct ClusterOptions {
    /// Where the gRPC server listens (port 0: any free port).
    pub grpc: SocketAddr,
    /// Bearer token every Learner call must carry.
    pub token: Option<String>,
    /// Whether policy queries must carry the token too.
    pub guard_policy: bool,
    /// TLS on `grpc` (local actors then use a plaintext loopback listener).
    pub tls: Option<crate::grpc::ServerTls>,
    /// The program and leading arguments that start an actor process (`learner actor`).
    pub actor_command: (PathBuf, Vec<String>),
    /// Called with the bound gRPC address once actors can connect.
    pub on_listening: Option<Arc<dyn Fn(SocketAddr) + Send + Sync>>,
}

struct HubSource {
    hub: Arc<Hub>,
    policy: PolicyService,
    shm: Option<ShmHub>,
    chunks: mpsc::Receiver<RolloutChunk>,
    runtime: tokio::runtime::Handle,
}

impl Source for HubSource {
    fn publish(&mut self, update: PolicyUpdate) {
        // The hub learns the version first: a shared-memory actor can answer with a chunk of
        // the new version before this function returns, and the hub must not call it a
        // chunk from the future.
        let version = update.version;
        self.hub.publish(update.clone());
        self.policy.publish(update.clone());
        if let Some(shm) = &self.shm
            && let Err(e) = shm.publish(&update)
        {
            warn!(error = %e, version, "broadcasting over shared memory");
        }
    }

    fn hub(&self) -> &Hub {
        &self.hub
    }

    fn next(&mut self, timeout: Duration) -> anyhow::Result<Option<RolloutChunk>> {
        let chunks = &mut self.chunks;
        Ok(self
            .runtime
            .block_on(async { tokio::time::timeout(timeout, chunks.recv()).await })
            .ok()
            .flatten())
    }
}

/// The seed of local actor `slot`'s `start`-th process: the in-process seed at a fresh start,
/// a new stream for every restart and every resumed run.
pub fn actor_seed(run_seed: u64, slot: usize, start: u64, version: u64) -> u64 {
    let base = sim_core::derive_seed(run_seed, 1 + slot as u64);
    if start == 0 && version == 0 {
        base
    } else {
        sim_core::derive_seed(base, (version << 16) | start)
    }
}

/// Trains `trainer` with `cfg.actors` supervised actor processes plus any remote ones.
pub fn run(
    trainer: &mut Trainer,
    opts: ClusterOptions,
    stop: Arc<AtomicBool>,
    on_update: impl FnMut(&Progress),
) -> anyhow::Result<RunSummary> {
    let cfg = trainer.config().clone();
    anyhow::ensure!(
        cfg.transport != LocalTransport::Inproc,
        "in-process actors run with Trainer::run"
    );
    cfg.check_actor_processes()?;
    anyhow::ensure!(
        cfg.actors <= proto::shm::MAX_ACTORS,
        "--actors {}: one learner takes at most {} local actors (give each more --envs-per-actor)",
        cfg.actors,
        proto::shm::MAX_ACTORS
    );
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("fuzzynav-learner-io")
        .enable_all()
        .build()
        .context("starting the I/O runtime")?;
    let queue = (2 * cfg.actors).max(4);
    let (hub, chunks) = Hub::with_queue(HubConfig::for_run(&cfg, 0)?, queue);
    let stale = crate::shm::remove_dead_learners();
    if !stale.is_empty() {
        info!(namespaces = ?stale, "removed shared memory of learners that died");
    }
    let namespace = fresh_namespace();
    let shm = match ShmHub::start(&namespace, hub.clone()) {
        Ok(s) => Some(s),
        Err(e) if cfg.transport == LocalTransport::Grpc => {
            warn!(error = %e, "no shared memory; actors must use gRPC");
            None
        }
        Err(e) => return Err(e).context("starting shared memory (try --transport grpc)"),
    };
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind(opts.grpc))
        .with_context(|| format!("binding the gRPC server to {}", opts.grpc))?;
    let addr = listener.local_addr()?;
    let outer = crate::grpc::server_for(opts.tls.as_ref())?;
    let (shutdown, _) = tokio::sync::watch::channel(false);
    let policy = PolicyService::start(cfg.seed).context("starting the policy service")?;
    let mut components = vec![trainer.health(), policy.health()];
    components.extend(shm.as_ref().map(ShmHub::health));
    let (health, reflection) = runtime.block_on(standard_services(components))?;
    let learner_svc = InterceptedService::new(
        LearnerService::new(hub.clone()).into_server(),
        token_interceptor(opts.token.clone()),
    );
    let policy_svc = InterceptedService::new(
        policy.clone().into_server(),
        token_interceptor(opts.token.clone().filter(|_| opts.guard_policy)),
    );
    let serve = |mut builder: tonic::transport::Server, listener| {
        let mut stop = shutdown.subscribe();
        runtime.spawn(
            builder
                .add_service(learner_svc.clone())
                .add_service(policy_svc.clone())
                .add_service(health.clone())
                .add_service(reflection.clone())
                .serve_with_incoming_shutdown(crate::grpc::incoming(listener), async move {
                    let _ = stop.wait_for(|stopped| *stopped).await;
                }),
        )
    };
    let mut servers = vec![serve(outer, listener)];
    // Local actors are children on this host: with TLS outside they dial a second, plaintext
    // listener on loopback (same services, same token) and need no certificates.
    let local = if opts.tls.is_some() {
        let inner = runtime
            .block_on(tokio::net::TcpListener::bind((
                std::net::Ipv4Addr::LOCALHOST,
                0,
            )))
            .context("binding the loopback listener of local actors")?;
        let local = inner.local_addr()?;
        servers.push(serve(crate::grpc::server(), inner));
        local
    } else {
        loopback_for(addr)
    };
    {
        let hub = hub.clone();
        runtime.spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            loop {
                tick.tick().await;
                for id in hub.expire(ACTOR_SILENCE) {
                    info!(actor_id = id, "actor silent; forgotten");
                }
            }
        });
    }
    info!(%addr, namespace, "learner listening");
    if let Some(f) = &opts.on_listening {
        f(addr);
    }
    let endpoint = format!("http://{local}");
    let transport = match cfg.transport {
        LocalTransport::Grpc => "grpc",
        _ => "shm",
    };
    let (program, prefix) = opts.actor_command.clone();
    let version = trainer.version();
    let launch_cfg = cfg.clone();
    let token = opts.token.clone();
    let parent = std::process::id().to_string();
    let launch = move |slot: usize, start: u64| {
        let mut args = prefix.clone();
        let seed = actor_seed(launch_cfg.seed, slot, start, version);
        for (flag, value) in [
            ("--learner", endpoint.clone()),
            ("--transport", transport.to_string()),
            ("--envs", launch_cfg.envs_per_actor.to_string()),
            ("--env", launch_cfg.env.to_string()),
            ("--horizon", launch_cfg.horizon.to_string()),
            ("--seed", seed.to_string()),
            ("--name", format!("local-{slot}")),
            ("--parent-pid", parent.clone()),
        ] {
            args.push(flag.into());
            args.push(value);
        }
        LaunchSpec {
            program: program.clone(),
            args,
            env: token
                .iter()
                .map(|t| ("FUZZYNAV_TOKEN".to_string(), t.clone()))
                .collect(),
        }
    };
    let cleanup_ns = namespace.clone();
    let mut supervisor =
        Supervisor::start(cfg.actors, Box::new(launch), stop.clone(), move |_slot| {
            if let Err(e) = proto::shm::cleanup_dead_nodes(&cleanup_ns) {
                warn!(error = %e, "cleaning up after a dead actor");
            }
        })
        .context("starting local actors")?;
    let mut source = HubSource {
        hub,
        policy,
        shm,
        chunks,
        runtime: runtime.handle().clone(),
    };
    let result = trainer.run_on(&mut source, &stop, on_update);
    // Nobody takes chunks from here on: refuse them (`learner_stopped`) instead of leaving
    // the shared-memory thread — which shutdown joins — blocked on a full queue, and the
    // local actors blocked in their publishes while the supervisor asks them to stop.
    source.chunks.close();
    supervisor.stop();
    if let Some(mut shm) = source.shm.take() {
        shm.shutdown();
    }
    let _ = shutdown.send(true);
    for server in servers {
        let _ =
            runtime.block_on(async { tokio::time::timeout(Duration::from_secs(2), server).await });
    }
    runtime.shutdown_timeout(Duration::from_secs(1));
    result
}

/// The address local actors dial: the bound one, or loopback when bound to all interfaces.
fn loopback_for(addr: SocketAddr) -> SocketAddr {
    if addr.ip().is_unspecified() {
        let ip = if addr.is_ipv4() {
            std::net::Ipv4Addr::LOCALHOST.into()
        } else {
            std::net::Ipv6Addr::LOCALHOST.into()
        };
        SocketAddr::new(ip, addr.port())
    } else {
        addr
    }
}
