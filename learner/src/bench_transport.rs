//! Transport benchmarks: rollout throughput over shared memory and over gRPC on loopback,
//! policy-broadcast latency, and end-to-end env-steps/s with several actor processes.
//!
//! Each measurement runs the real stack: the learner's gRPC server and [`ShmHub`] in this
//! process, the actor's [`ShmTransport`] / [`GrpcTransport`] on another thread (real
//! iceoryx2 shared memory, a real loopback socket), and the hub's checks on every chunk.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;
use tokio::sync::mpsc;
use tonic::service::interceptor::InterceptedService;

use actor::{GrpcTransport, RemoteConfig, ShmTransport, Transport};
use proto::{FORMAT_VERSION, PolicyUpdate, RolloutChunk, pb};
use sim_core::{ACTION_DIM, STATE_DIM};

use crate::cluster::{self, ClusterOptions};
use crate::config::{LocalTransport, TrainConfig};
use crate::grpc::{LearnerService, token_interceptor};
use crate::hub::{Hub, HubConfig};
use crate::shm::{ShmHub, fresh_namespace};
use crate::train::Trainer;

/// Rollout throughput over one transport.
#[derive(Clone, Debug, Serialize)]
pub struct RolloutThroughput {
    /// `shm` or `grpc`.
    pub transport: String,
    /// Chunks sent (after a warm-up of 5).
    pub chunks: usize,
    /// Bytes of one chunk's protobuf encoding.
    pub chunk_bytes: usize,
    /// Chunks per second from the first send to the last chunk in the learner's queue.
    pub chunks_per_second: f64,
    /// Payload megabytes (10^6 bytes) per second.
    pub mb_per_second: f64,
}

/// Policy-broadcast latency over one transport for one preset.
#[derive(Clone, Debug, Serialize)]
pub struct BroadcastLatency {
    /// `shm` or `grpc`.
    pub transport: String,
    /// Network preset.
    pub preset: String,
    /// Encoded blob size (bytes).
    pub blob_bytes: usize,
    /// Broadcasts timed.
    pub repeats: usize,
    /// Median seconds from the learner's publish to the blob in the actor's hands.
    pub delivery_seconds_p50: f64,
    /// Worst of those.
    pub delivery_seconds_max: f64,
    /// Median seconds to decode and load the blob into the actor's network.
    pub load_seconds_p50: f64,
}

/// End-to-end training throughput with `actors` local actor processes.
#[derive(Clone, Debug, Serialize)]
pub struct EndToEnd {
    /// `shm` or `grpc`.
    pub transport: String,
    /// Local actor processes.
    pub actors: usize,
    /// Environments per actor (16 in all).
    pub envs_per_actor: usize,
    /// Environment steps trained on.
    pub env_steps: u64,
    /// Updates.
    pub updates: u64,
    /// Env-steps per second over the run (start of the learner to the last update).
    pub env_steps_per_second: f64,
}

/// Everything `learner bench-transport` measured.
#[derive(Clone, Debug, Serialize)]
pub struct TransportReport {
    /// Environments per chunk (N).
    pub envs: usize,
    /// Steps per chunk (H).
    pub horizon: usize,
    /// Rollout throughput, shm then gRPC.
    pub rollouts: Vec<RolloutThroughput>,
    /// shm throughput over gRPC throughput (chunks/s).
    pub shm_speedup: f64,
    /// Broadcast latency per transport and preset.
    pub broadcast: Vec<BroadcastLatency>,
    /// End-to-end runs.
    pub end_to_end: Vec<EndToEnd>,
}

/// ΔEx, ΔEy, ΔE (m), Θ1, Θ2 (rad), Vx (m/s), Wz (rad/s), the four sectors (m).
const PLAUSIBLE_STATE: [f32; STATE_DIM] =
    [1.0, -0.5, 1.118, -0.46, 0.3, 0.1, 0.05, 0.5, 0.5, 0.4, 0.5];

/// A valid chunk of N × H transitions, plausible in the default world.
pub fn synthetic_chunk(n: usize, h: usize) -> RolloutChunk {
    let len = n * h;
    RolloutChunk {
        format_version: FORMAT_VERSION,
        actor_id: 0,
        sequence: 0,
        policy_version: 0,
        learner_session: 0,
        num_envs: n as u32,
        horizon: h as u32,
        obs_dim: STATE_DIM as u32,
        action_dim: ACTION_DIM as u32,
        // A state the default world can produce, varied a little per transition.
        observations: (0..len)
            .flat_map(|i| PLAUSIBLE_STATE.map(|x| x * (1.0 - (i % 7) as f32 * 0.01)))
            .collect(),
        actions: (0..len * ACTION_DIM)
            .map(|i| (i % 13) as f32 * 0.1 - 0.6)
            .collect(),
        log_probs: vec![-1.2; len],
        rewards: (0..len).map(|i| (i % 7) as f32 * 0.1 - 0.3).collect(),
        terminated: vec![0; len],
        truncated: vec![0; len],
        truncation_index: vec![],
        truncation_observations: vec![],
        last_observations: PLAUSIBLE_STATE.repeat(n),
        episodes: vec![],
    }
}

/// A learner end for benchmarks: hub, shared memory and a loopback gRPC server.
struct Bench {
    runtime: tokio::runtime::Runtime,
    hub: Arc<Hub>,
    shm: ShmHub,
    chunks: mpsc::Receiver<RolloutChunk>,
    endpoint: String,
    stop: Arc<AtomicBool>,
}

impl Bench {
    fn start(queue: usize) -> anyhow::Result<Self> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()?;
        let cfg = TrainConfig {
            max_policy_lag: u64::MAX,
            ..TrainConfig::default()
        };
        let (hub, chunks) = Hub::with_queue(HubConfig::for_run(&cfg, 0)?, queue);
        let shm = ShmHub::start(&fresh_namespace(), hub.clone())?;
        let listener = runtime.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
        let addr: SocketAddr = listener.local_addr()?;
        let svc = InterceptedService::new(
            LearnerService::new(hub.clone()).into_server(),
            token_interceptor(None),
        );
        runtime.spawn(
            crate::grpc::server()
                .add_service(svc)
                .serve_with_incoming(crate::grpc::incoming(listener)),
        );
        Ok(Self {
            runtime,
            hub,
            shm,
            chunks,
            endpoint: format!("http://{addr}"),
            stop: Arc::new(AtomicBool::new(false)),
        })
    }

    fn publish(&self, update: PolicyUpdate) -> anyhow::Result<()> {
        self.hub.publish(update.clone());
        self.shm.publish(&update)?;
        Ok(())
    }

    fn transport(
        &self,
        kind: &str,
        envs: usize,
        horizon: usize,
    ) -> anyhow::Result<Box<dyn Transport>> {
        let cfg = RemoteConfig::new(
            self.endpoint.clone(),
            pb::EnvConfig {
                env: 1,
                num_envs: envs as u32,
                horizon: horizon as u32,
                seed: 1,
            },
        );
        Ok(match kind {
            "shm" => Box::new(ShmTransport::connect(cfg, self.stop.clone())?),
            _ => Box::new(GrpcTransport::connect(cfg, self.stop.clone())?),
        })
    }

    fn recv(&mut self, timeout: Duration) -> Option<RolloutChunk> {
        let chunks = &mut self.chunks;
        self.runtime
            .block_on(async { tokio::time::timeout(timeout, chunks.recv()).await })
            .ok()
            .flatten()
    }
}

fn median(xs: &mut [f64]) -> f64 {
    xs.sort_by(f64::total_cmp);
    crate::bench::quantile(xs, 0.5)
}

/// Sends `chunks` chunks of N × H through `kind` and times their arrival in the queue.
fn rollouts(kind: &str, chunks: usize, n: usize, h: usize) -> anyhow::Result<RolloutThroughput> {
    let mut bench = Bench::start(64)?;
    bench.publish(PolicyUpdate {
        version: 0,
        blob: Arc::new(vec![0; 16]),
    })?;
    let mut transport = bench.transport(kind, n, h)?;
    let template = synthetic_chunk(n, h);
    let chunk_bytes = prost::Message::encoded_len(&pb::RolloutChunk::from(template.clone()));
    const WARM_UP: usize = 5;
    let sender = std::thread::spawn(move || -> anyhow::Result<()> {
        for i in 0..chunks + WARM_UP {
            let mut c = template.clone();
            c.sequence = i as u64;
            transport
                .send(c)
                .map_err(|e| anyhow::anyhow!("send: {e}"))?;
        }
        // Keep the transport (and its session) alive until the receiver has everything.
        std::thread::sleep(Duration::from_secs(2));
        Ok(())
    });
    for _ in 0..WARM_UP {
        bench
            .recv(Duration::from_secs(30))
            .context("warm-up chunk did not arrive")?;
    }
    let start = Instant::now();
    for i in 0..chunks {
        bench.recv(Duration::from_secs(30)).with_context(|| {
            format!(
                "chunk {i} of {chunks} did not arrive over {kind} (refused by reason: {:?})",
                bench.hub.rejected()
            )
        })?;
    }
    let seconds = start.elapsed().as_secs_f64();
    sender
        .join()
        .map_err(|_| anyhow::anyhow!("sender panicked"))??;
    Ok(RolloutThroughput {
        transport: kind.into(),
        chunks,
        chunk_bytes,
        chunks_per_second: chunks as f64 / seconds,
        mb_per_second: (chunks * chunk_bytes) as f64 / seconds / 1e6,
    })
}

/// Times `repeats` broadcasts of a `preset` policy through `kind`.
fn broadcast(kind: &str, preset: &str, repeats: usize) -> anyhow::Result<BroadcastLatency> {
    let trainer = Trainer::new(TrainConfig {
        preset: preset.into(),
        ..TrainConfig::default()
    })?;
    let blob = Arc::new(trainer.policy_blob());
    let bench = Bench::start(4)?;
    bench.publish(PolicyUpdate {
        version: 0,
        blob: blob.clone(),
    })?;
    let mut transport = bench.transport(kind, 1, 1)?;
    transport
        .wait_policy(None)
        .map_err(|e| anyhow::anyhow!("first policy: {e}"))?;
    let device = policy::Device::default();
    let (mut delivery, mut load) = (Vec::new(), Vec::new());
    for v in 1..=repeats as u64 {
        let t0 = Instant::now();
        bench.publish(PolicyUpdate {
            version: v,
            blob: blob.clone(),
        })?;
        let got = transport
            .wait_policy(Some(v - 1))
            .map_err(|e| anyhow::anyhow!("policy v{v}: {e}"))?;
        delivery.push(t0.elapsed().as_secs_f64());
        let t1 = Instant::now();
        policy::LoadedPolicy::from_blob(&got.blob, STATE_DIM, ACTION_DIM, &device)?;
        load.push(t1.elapsed().as_secs_f64());
    }
    let max = delivery.iter().copied().fold(0.0, f64::max);
    Ok(BroadcastLatency {
        transport: kind.into(),
        preset: preset.into(),
        blob_bytes: blob.len(),
        repeats,
        delivery_seconds_p50: median(&mut delivery),
        delivery_seconds_max: max,
        load_seconds_p50: median(&mut load),
    })
}

/// A short training run with `actors` actor processes started from `actor_command`.
fn end_to_end(
    transport: LocalTransport,
    actors: usize,
    steps: u64,
    actor_command: (std::path::PathBuf, Vec<String>),
) -> anyhow::Result<EndToEnd> {
    // The same 16 environments and batch whatever the actor count: only parallelism changes.
    let mut trainer = Trainer::new(TrainConfig {
        env: 4,
        actors,
        envs_per_actor: (16 / actors).max(1),
        transport,
        episodes: None,
        steps: Some(steps),
        checkpoint_every: 0,
        ..TrainConfig::default()
    })?;
    let opts = ClusterOptions {
        grpc: "127.0.0.1:0".parse()?,
        token: None,
        guard_policy: false,
        tls: None,
        actor_command,
        on_listening: None,
    };
    let summary = cluster::run(&mut trainer, opts, Arc::new(AtomicBool::new(false)), |_| {})?;
    Ok(EndToEnd {
        transport: match transport {
            LocalTransport::Grpc => "grpc",
            _ => "shm",
        }
        .into(),
        actors,
        envs_per_actor: trainer.config().envs_per_actor,
        env_steps: summary.last.env_steps,
        updates: summary.last.version,
        env_steps_per_second: summary.last.steps_per_second,
    })
}

/// What to measure.
#[derive(Clone, Debug)]
pub struct TransportBenchConfig {
    /// Chunks per throughput measurement.
    pub chunks: usize,
    /// Environments per chunk.
    pub envs: usize,
    /// Steps per chunk.
    pub horizon: usize,
    /// Presets whose broadcast is timed.
    pub presets: Vec<String>,
    /// Broadcasts per preset and transport.
    pub repeats: usize,
    /// Actor counts of the end-to-end runs (empty: none).
    pub actors: Vec<usize>,
    /// Env steps per end-to-end run.
    pub steps: u64,
    /// How to start an actor process (`learner actor`).
    pub actor_command: (std::path::PathBuf, Vec<String>),
}

/// Runs every measurement of `cfg`.
pub fn run(cfg: &TransportBenchConfig) -> anyhow::Result<TransportReport> {
    let rollouts = vec![
        rollouts("shm", cfg.chunks, cfg.envs, cfg.horizon)?,
        rollouts("grpc", cfg.chunks, cfg.envs, cfg.horizon)?,
    ];
    let shm_speedup = rollouts[0].chunks_per_second / rollouts[1].chunks_per_second;
    let mut latencies = Vec::new();
    for preset in &cfg.presets {
        for kind in ["shm", "grpc"] {
            latencies.push(broadcast(kind, preset, cfg.repeats)?);
        }
    }
    let mut e2e = Vec::new();
    for &k in &cfg.actors {
        e2e.push(end_to_end(
            LocalTransport::Shm,
            k,
            cfg.steps,
            cfg.actor_command.clone(),
        )?);
    }
    Ok(TransportReport {
        envs: cfg.envs,
        horizon: cfg.horizon,
        rollouts,
        shm_speedup,
        broadcast: latencies,
        end_to_end: e2e,
    })
}
