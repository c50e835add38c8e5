//! gRPC health that tells the truth: each served name is backed by a [`Heartbeat`] of the
//! thread doing its work, and turns `NOT_SERVING` when that thread stalls, stops or reports
//! a fault — so an orchestrator's probe restarts a wedged trainer or a dead inference thread
//! instead of routing to it.
//!
//! | name | backed by | `NOT_SERVING` when |
//! |---|---|---|
//! | `fuzzynav.v1.Learner` | the trainer thread | no beat for [`TRAINER_STALL`] (it beats at every chunk wait and every PPO minibatch step), or its last update skipped every step |
//! | `fuzzynav.v1.Policy` | the inference thread | no beat for [`INFERENCE_STALL`] (it beats at least every 100 ms), no policy loaded, the thread stopped, or the policy produced a non-finite action |
//! | `fuzzynav.v1.Learner` | the shared-memory ingest thread (with local actors) | the thread stopped, or the newest policy could not be broadcast over shared memory (a full `/dev/shm`: retried until it goes out) |
//! | `""` (the server) | all of the above | any of them is not serving |
//!
//! A training run waiting for actors still beats: starved is not stalled.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tracing::{info, warn};

use proto::pb;

/// Silence after which the trainer counts as stalled. One minibatch step of the `paper`
/// preset takes ≈ 1 s on two cores and a checkpoint of it seconds, so a minute of silence is
/// a wedged thread, not a slow one.
pub const TRAINER_STALL: Duration = Duration::from_secs(60);

/// Silence after which the inference thread counts as stalled (it beats at least every
/// 100 ms while idle; one forward pass of the largest batch takes well under a second).
pub const INFERENCE_STALL: Duration = Duration::from_secs(10);

/// How often the served statuses are brought up to date.
const CHECK_EVERY: Duration = Duration::from_millis(500);

/// Liveness of one worker thread: when it last beat, and the fault it reported, if any.
#[derive(Debug)]
pub struct Heartbeat {
    origin: Instant,
    /// Milliseconds after `origin` of the last beat.
    last: AtomicU64,
    fault: Mutex<Option<String>>,
}

impl Heartbeat {
    /// A heartbeat that has just beaten, with `fault` already reported (e.g. "no policy
    /// loaded yet" for a thread that is not ready).
    pub fn new(fault: Option<&str>) -> Arc<Self> {
        Arc::new(Self {
            origin: Instant::now(),
            last: AtomicU64::new(0),
            fault: Mutex::new(fault.map(str::to_string)),
        })
    }

    /// The thread is alive and working.
    pub fn beat(&self) {
        let ms = self.origin.elapsed().as_millis() as u64;
        self.last.fetch_max(ms, Ordering::Relaxed);
    }

    /// The thread cannot do its job until [`Heartbeat::recover`]: `why` says what is wrong.
    pub fn fail(&self, why: impl Into<String>) {
        *self.fault.lock().unwrap_or_else(|e| e.into_inner()) = Some(why.into());
    }

    /// The fault reported last is over.
    pub fn recover(&self) {
        *self.fault.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }

    /// `Ok` while the thread beat within `stall` and reports no fault; otherwise why not.
    pub fn check(&self, stall: Duration) -> Result<(), String> {
        if let Some(why) = self.fault.lock().unwrap_or_else(|e| e.into_inner()).clone() {
            return Err(why);
        }
        let silent = self
            .origin
            .elapsed()
            .saturating_sub(Duration::from_millis(self.last.load(Ordering::Relaxed)));
        if silent > stall {
            return Err(format!("no sign of life for {} s", silent.as_secs()));
        }
        Ok(())
    }
}

/// Reports that the thread owning it has stopped when dropped — also when the thread
/// unwinds from a panic — so a dead worker shows at the next check, not after its stall
/// time.
pub struct StopGuard(pub Arc<Heartbeat>);

impl Drop for StopGuard {
    fn drop(&mut self) {
        self.0.fail("the thread stopped");
    }
}

/// One served name and what backs it.
#[derive(Clone)]
pub struct Component {
    /// The gRPC service name, as health clients ask for it.
    pub service: &'static str,
    /// Its worker's heartbeat.
    pub heartbeat: Arc<Heartbeat>,
    /// Silence after which it counts as stalled.
    pub stall: Duration,
}

/// The standard gRPC services beside fuzzynav's own: health for each of `components` and
/// for the server as a whole (`""`), kept up to date by a task on the current runtime, and
/// reflection over the `fuzzynav.v1` descriptor set, so grpcurl, grpc_health_probe and
/// clients in other languages need no code from this project.
pub async fn standard_services(
    components: Vec<Component>,
) -> anyhow::Result<(
    tonic_health::pb::health_server::HealthServer<impl tonic_health::pb::health_server::Health>,
    tonic_reflection::server::v1::ServerReflectionServer<
        impl tonic_reflection::server::v1::ServerReflection,
    >,
)> {
    let (reporter, health) = tonic_health::server::health_reporter();
    let mut shown = vec![None; served_names(&components).len() + 1];
    update(&reporter, &components, &mut shown).await;
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(CHECK_EVERY);
        loop {
            tick.tick().await;
            update(&reporter, &components, &mut shown).await;
        }
    });
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    Ok((health, reflection))
}

/// Sets each served name's status — serving while every component behind it is — and the
/// server's; logs and exports every change.
async fn update(
    reporter: &tonic_health::server::HealthReporter,
    components: &[Component],
    shown: &mut [Option<bool>],
) {
    let mut all = true;
    for (i, service) in served_names(components).into_iter().enumerate() {
        let state = components
            .iter()
            .filter(|c| c.service == service)
            .map(|c| c.heartbeat.check(c.stall))
            .find(Result::is_err)
            .unwrap_or(Ok(()));
        all &= state.is_ok();
        set(reporter, service, state, &mut shown[i]).await;
    }
    let server = if all {
        Ok(())
    } else {
        Err("a service is not serving".to_string())
    };
    let last = shown.len() - 1;
    set(reporter, "", server, &mut shown[last]).await;
}

/// The served names of `components`, each once, in the order they first appear.
fn served_names(components: &[Component]) -> Vec<&'static str> {
    let mut names: Vec<&'static str> = Vec::new();
    for c in components {
        if !names.contains(&c.service) {
            names.push(c.service);
        }
    }
    names
}

async fn set(
    reporter: &tonic_health::server::HealthReporter,
    service: &'static str,
    state: Result<(), String>,
    shown: &mut Option<bool>,
) {
    let serving = state.is_ok();
    if *shown == Some(serving) {
        return;
    }
    let name = if service.is_empty() {
        "server"
    } else {
        service
    };
    match (&state, shown.is_none()) {
        (Ok(()), _) => info!(service = name, "SERVING"),
        // A service starts NOT_SERVING until its thread is ready: not worth a warning.
        (Err(why), true) => info!(service = name, why, "NOT_SERVING"),
        (Err(why), false) => warn!(service = name, why, "NOT_SERVING"),
    }
    metrics::gauge!(proto::metrics::HEALTH_SERVING, "service" => name).set(if serving {
        1.0
    } else {
        0.0
    });
    let status = if serving {
        tonic_health::ServingStatus::Serving
    } else {
        tonic_health::ServingStatus::NotServing
    };
    reporter.set_service_status(service, status).await;
    *shown = Some(serving);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_heartbeat_is_healthy_until_it_falls_silent_or_reports_a_fault() {
        let h = Heartbeat::new(None);
        assert_eq!(h.check(Duration::from_millis(50)), Ok(()));
        std::thread::sleep(Duration::from_millis(80));
        let silent = h.check(Duration::from_millis(50)).unwrap_err();
        assert!(silent.contains("no sign of life"), "{silent}");
        h.beat();
        assert_eq!(h.check(Duration::from_millis(50)), Ok(()));
        h.fail("weights are NaN");
        assert_eq!(
            h.check(Duration::from_secs(60)),
            Err("weights are NaN".into())
        );
        h.recover();
        assert_eq!(h.check(Duration::from_secs(60)), Ok(()));
    }

    #[test]
    fn a_thread_that_panics_reports_that_it_stopped() {
        let h = Heartbeat::new(None);
        let guard = StopGuard(h.clone());
        let _ = std::thread::spawn(move || {
            let _guard = guard;
            panic!("the inference thread dies");
        })
        .join();
        assert_eq!(
            h.check(Duration::from_secs(60)),
            Err("the thread stopped".into())
        );
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_served_status_follows_the_heartbeats() {
        use tonic_health::pb::HealthCheckRequest;
        use tonic_health::pb::health_check_response::ServingStatus;
        use tonic_health::pb::health_client::HealthClient;
        let trainer = Heartbeat::new(None);
        let policy = Heartbeat::new(Some("no policy loaded yet"));
        let broadcast = Heartbeat::new(None);
        let (health, _) = standard_services(vec![
            Component {
                service: "fuzzynav.v1.Learner",
                heartbeat: trainer.clone(),
                stall: Duration::from_secs(60),
            },
            Component {
                service: "fuzzynav.v1.Learner",
                heartbeat: broadcast.clone(),
                stall: Duration::from_secs(60),
            },
            Component {
                service: "fuzzynav.v1.Policy",
                heartbeat: policy.clone(),
                stall: Duration::from_secs(60),
            },
        ])
        .await
        .unwrap();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(
            crate::grpc::server()
                .add_service(health)
                .serve_with_incoming(crate::grpc::incoming(listener)),
        );
        let channel = tonic::transport::Channel::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let client = HealthClient::new(channel);
        let status = |name: &'static str| {
            let mut client = client.clone();
            async move {
                client
                    .check(HealthCheckRequest {
                        service: name.into(),
                    })
                    .await
                    .unwrap()
                    .into_inner()
                    .status
            }
        };
        assert_eq!(
            status("fuzzynav.v1.Learner").await,
            ServingStatus::Serving as i32
        );
        assert_eq!(
            status("fuzzynav.v1.Policy").await,
            ServingStatus::NotServing as i32
        );
        assert_eq!(status("").await, ServingStatus::NotServing as i32);
        policy.recover();
        tokio::time::sleep(3 * CHECK_EVERY).await;
        assert_eq!(
            status("fuzzynav.v1.Policy").await,
            ServingStatus::Serving as i32
        );
        assert_eq!(status("").await, ServingStatus::Serving as i32);
        // Two components behind one name: it serves only while both do.
        broadcast.fail("the shared-memory broadcast failed");
        tokio::time::sleep(3 * CHECK_EVERY).await;
        assert_eq!(
            status("fuzzynav.v1.Learner").await,
            ServingStatus::NotServing as i32
        );
        broadcast.recover();
        tokio::time::sleep(3 * CHECK_EVERY).await;
        assert_eq!(
            status("fuzzynav.v1.Learner").await,
            ServingStatus::Serving as i32
        );
        trainer.fail("update 7 skipped every minibatch step");
        tokio::time::sleep(3 * CHECK_EVERY).await;
        assert_eq!(
            status("fuzzynav.v1.Learner").await,
            ServingStatus::NotServing as i32
        );
        assert_eq!(status("").await, ServingStatus::NotServing as i32);
    }
}
