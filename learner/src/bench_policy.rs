//! Policy-query benchmark: `fuzzynav.v1.Policy` latency and throughput on loopback — one
//! client calling `Act` in turn, many clients at once (where the inference thread's batching
//! shows), and `ActBatch` with several batch sizes.
//!
//! Each measurement runs the real stack: the tonic server with [`PolicyService`] in this
//! process, tonic clients on the same runtime over a real loopback socket, and a freshly
//! initialised network of the preset (a forward pass costs the same whatever the weights).

use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;

use proto::pb;
use proto::pb::policy_client::PolicyClient;
use sim_core::STATE_DIM;

use crate::bench::quantile;
use crate::config::TrainConfig;
use crate::policy_service::PolicyService;
use crate::train::Trainer;

/// What to measure.
#[derive(Clone, Debug)]
pub struct PolicyBenchConfig {
    /// Network presets to serve (`cpu`, `paper`, or widths).
    pub presets: Vec<String>,
    /// Calls timed per measurement (after a warm-up of a tenth as many).
    pub requests: usize,
    /// Concurrent clients of the concurrent measurement.
    pub clients: usize,
    /// States per `ActBatch` call, one measurement each.
    pub batch_sizes: Vec<usize>,
}

/// One measurement.
#[derive(Clone, Debug, Serialize)]
pub struct QueryLatency {
    /// Network preset served.
    pub preset: String,
    /// `act` (one client), `act_concurrent` or `act_batch`.
    pub mode: String,
    /// Clients calling at once.
    pub clients: usize,
    /// States per call.
    pub states_per_call: usize,
    /// Calls timed.
    pub calls: usize,
    /// Median seconds from sending a call to holding its answer.
    pub latency_seconds_p50: f64,
    /// 99th percentile of those.
    pub latency_seconds_p99: f64,
    /// Calls answered per second, all clients together.
    pub calls_per_second: f64,
    /// States answered per second.
    pub states_per_second: f64,
    /// Mean states per forward pass of the inference thread during the measurement.
    pub mean_batch_rows: f64,
}

/// Everything `learner bench-policy` reports.
#[derive(Clone, Debug, Serialize)]
pub struct PolicyBenchReport {
    /// Worker threads of the server's runtime (clients share it).
    pub runtime_threads: usize,
    /// The measurements.
    pub results: Vec<QueryLatency>,
}

/// A state S(k) within the simulator's ranges (four sector distances, pose and goal terms).
fn state(i: usize) -> Vec<f32> {
    (0..STATE_DIM)
        .map(|j| 0.5 + 0.4 * (((i * STATE_DIM + j) as f32) * 0.37).sin())
        .collect()
}

async fn timed_calls(
    mut client: PolicyClient<tonic::transport::Channel>,
    calls: usize,
    states_per_call: usize,
) -> anyhow::Result<Vec<f64>> {
    let mut latencies = Vec::with_capacity(calls);
    for i in 0..calls {
        // The request is built before the clock starts: only the call is timed.
        if states_per_call == 1 {
            let req = pb::ActRequest {
                state: state(i),
                robot_id: Some(i as u32),
                sample: false,
            };
            let t = Instant::now();
            client.act(req).await?;
            latencies.push(t.elapsed().as_secs_f64());
        } else {
            let req = pb::ActBatchRequest {
                states: (0..states_per_call).flat_map(|k| state(i + k)).collect(),
                count: states_per_call as u32,
                sample: false,
            };
            let t = Instant::now();
            client.act_batch(req).await?;
            latencies.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(latencies)
}

/// Times `calls` calls of `states_per_call` states from each of `clients` clients.
async fn measure(
    service: &PolicyService,
    endpoint: &str,
    clients: usize,
    calls: usize,
    states_per_call: usize,
) -> anyhow::Result<(Vec<f64>, f64, f64)> {
    let mut conns = Vec::with_capacity(clients);
    for _ in 0..clients {
        conns.push(PolicyClient::connect(endpoint.to_string()).await?);
    }
    // Warm-up: connections, the network's first forward passes, allocator.
    for c in &conns {
        timed_calls(c.clone(), (calls / 10).max(1), states_per_call).await?;
    }
    let stats = service.stats();
    let (rows0, batches0) = (
        stats.rows.load(std::sync::atomic::Ordering::Relaxed),
        stats.batches.load(std::sync::atomic::Ordering::Relaxed),
    );
    let start = Instant::now();
    let tasks: Vec<_> = conns
        .into_iter()
        .map(|c| tokio::spawn(timed_calls(c, calls, states_per_call)))
        .collect();
    let mut latencies = Vec::with_capacity(clients * calls);
    for t in tasks {
        latencies.extend(t.await??);
    }
    let wall = start.elapsed().as_secs_f64();
    let rows = stats.rows.load(std::sync::atomic::Ordering::Relaxed) - rows0;
    let batches = stats.batches.load(std::sync::atomic::Ordering::Relaxed) - batches0;
    latencies.sort_by(f64::total_cmp);
    Ok((latencies, wall, rows as f64 / batches.max(1) as f64))
}

/// Runs every measurement of `cfg`.
pub fn run(cfg: &PolicyBenchConfig) -> anyhow::Result<PolicyBenchReport> {
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads)
        .enable_all()
        .build()
        .context("starting the runtime")?;
    let mut results = Vec::new();
    for preset in &cfg.presets {
        let trainer = Trainer::new(TrainConfig {
            preset: preset.clone(),
            ..TrainConfig::default()
        })
        .with_context(|| format!("building a `{preset}` network"))?;
        let service = PolicyService::start(1).context("starting the policy service")?;
        service.publish(trainer.policy_update());
        let listener = runtime.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
        let endpoint = format!("http://{}", listener.local_addr()?);
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = runtime.spawn(
            crate::grpc::server()
                .add_service(service.clone().into_server())
                .serve_with_incoming_shutdown(crate::grpc::incoming(listener), async {
                    let _ = stopped.await;
                }),
        );
        let mut modes = vec![
            ("act", 1usize, 1usize, cfg.requests),
            (
                "act_concurrent",
                cfg.clients,
                1,
                cfg.requests / cfg.clients.max(1),
            ),
        ];
        for &b in &cfg.batch_sizes {
            modes.push((
                "act_batch",
                1,
                b,
                (cfg.requests / b.max(1)).clamp(20, cfg.requests),
            ));
        }
        for (mode, clients, states_per_call, calls) in modes {
            let calls = calls.max(10);
            let (latencies, wall, mean_batch_rows) = runtime.block_on(measure(
                &service,
                &endpoint,
                clients,
                calls,
                states_per_call,
            ))?;
            let n = latencies.len();
            results.push(QueryLatency {
                preset: preset.clone(),
                mode: mode.into(),
                clients,
                states_per_call,
                calls: n,
                latency_seconds_p50: quantile(&latencies, 0.5),
                latency_seconds_p99: quantile(&latencies, 0.99),
                calls_per_second: n as f64 / wall,
                states_per_second: (n * states_per_call) as f64 / wall,
                mean_batch_rows,
            });
        }
        let _ = stop.send(());
        runtime
            .block_on(async { tokio::time::timeout(Duration::from_secs(5), server).await })
            .ok();
    }
    Ok(PolicyBenchReport {
        runtime_threads: threads,
        results,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_nearest_rank() {
        let xs: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&xs, 0.5), 50.0);
        assert_eq!(quantile(&xs, 0.99), 99.0);
        assert_eq!(quantile(&xs, 1.0), 100.0);
        assert_eq!(quantile(&[3.0], 0.99), 3.0);
        assert_eq!(quantile(&[], 0.5), 0.0);
    }

    #[test]
    fn a_small_run_measures_every_mode() {
        let r = run(&PolicyBenchConfig {
            presets: vec!["cpu".into()],
            requests: 40,
            clients: 4,
            batch_sizes: vec![8],
        })
        .unwrap();
        let modes: Vec<_> = r.results.iter().map(|q| q.mode.as_str()).collect();
        assert_eq!(modes, ["act", "act_concurrent", "act_batch"]);
        for q in &r.results {
            assert!(q.calls >= 10, "{q:?}");
            assert!(q.latency_seconds_p50 > 0.0, "{q:?}");
            assert!(q.latency_seconds_p50 <= q.latency_seconds_p99, "{q:?}");
            assert!(q.mean_batch_rows >= 1.0, "{q:?}");
        }
        assert_eq!(r.results[2].states_per_call, 8);
        assert!(r.results[2].mean_batch_rows >= 8.0, "{:?}", r.results[2]);
    }
}
