//! The learner's side of iceoryx2 shared memory: one thread that takes rollout frames from
//! every local actor into the [`Hub`], and the policy publisher.
//!
//! A frame that does not parse is counted (`malformed`, `version`) and dropped; a parsed
//! chunk goes to the hub, which admits it as it admits every chunk. While the hub's queue is full the
//! thread waits with the sample in hand, so actors' publishes wait in turn (backpressure).
//! On shutdown the ports close and the resources of actors that died are removed.
//!
//! A policy that cannot be broadcast — a full `/dev/shm` when the publisher must grow its
//! segment for the first blob, say — is counted (`fuzzynav_policy_broadcast_failures_total`),
//! turns the learner's health `NOT_SERVING` with the reason, and stays pending: the ingest
//! thread tries again every [`RETRY_EVERY`] until it goes out (or a newer policy replaces
//! it), so synchronous actors waiting for it resume once there is room.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::AllocationStrategy;
use tracing::{debug, info, warn};

use proto::PolicyUpdate;
use proto::shm::{
    POLICY_SAMPLES, Services, ShmError, ShmNames, Svc, cleanup_dead_nodes, decode_rollout, node,
    publish_policy,
};

use crate::health::{Component, Heartbeat, StopGuard};
use crate::hub::{Hub, RejectReason, Via};

/// How often a policy that could not be broadcast is tried again.
pub const RETRY_EVERY: Duration = Duration::from_millis(500);

struct PolicyPorts {
    publisher: Publisher<Svc, [u8], ()>,
    notifier: Notifier<Svc>,
    // Keeps the services' resources alive for as long as the ports are.
    _node: iceoryx2::node::Node<Svc>,
}

impl PolicyPorts {
    fn send(&self, update: &PolicyUpdate) -> Result<(), ShmError> {
        publish_policy(&self.publisher, update.version, &update.blob)?;
        self.notifier
            .notify()
            .map_err(|e| shm_error("policy notify", e))?;
        Ok(())
    }
}

/// The policy's way to the local actors: the ports, the newest policy while it has not gone
/// out, and the health that reports a failed broadcast.
struct Broadcast {
    ports: Mutex<Option<PolicyPorts>>,
    pending: Mutex<Option<PolicyUpdate>>,
    health: Arc<Heartbeat>,
}

impl Broadcast {
    /// Sends `update` — given none, the policy still pending from a failed try — to every
    /// shared-memory actor; on failure it stays pending.
    fn send(&self, update: Option<&PolicyUpdate>) -> Result<(), ShmError> {
        let mut pending = self.pending.lock().expect("pending policy");
        let retry = update.is_none();
        if let Some(u) = update {
            *pending = Some(u.clone());
        }
        let Some(next) = pending.as_ref() else {
            return Ok(());
        };
        let ports = self.ports.lock().expect("policy ports");
        let Some(ports) = ports.as_ref() else {
            return Ok(());
        };
        match ports.send(next) {
            Ok(()) => {
                if retry {
                    info!(
                        version = next.version,
                        "the shared-memory policy broadcast went out after failing"
                    );
                }
                *pending = None;
                self.health.recover();
                Ok(())
            }
            Err(e) => {
                if !retry {
                    metrics::counter!(proto::metrics::POLICY_BROADCAST_FAILURES, "transport" => "shm")
                        .increment(1);
                }
                self.health.fail(format!(
                    "policy version {} could not be broadcast: {e}; trying again every {} ms",
                    next.version,
                    RETRY_EVERY.as_millis()
                ));
                Err(e)
            }
        }
    }
}

/// Shared memory of one learner: the ingest thread and the policy publisher.
pub struct ShmHub {
    namespace: String,
    broadcast: Arc<Broadcast>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// A namespace no other learner on this host uses: the process id and the start time.
pub fn fresh_namespace() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    format!("{:x}{:08x}", std::process::id(), nanos)
}

/// Where iceoryx2 keeps a run's files: shared-memory segments and its node and service
/// records.
const SHM_DIRS: [&str; 4] = [
    "/dev/shm",
    "/tmp/iceoryx2",
    "/tmp/iceoryx2/nodes",
    "/tmp/iceoryx2/services",
];

/// The learner process that made `namespace` ([`fresh_namespace`]: its pid in hex, then 8
/// hex digits of the start time), when it is one of ours.
fn namespace_pid(namespace: &str) -> Option<u32> {
    let digits = namespace.len().checked_sub(8).filter(|&n| n > 0)?;
    if !namespace.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    u32::from_str_radix(&namespace[..digits], 16).ok()
}

/// Removes what learners killed without a chance to clean up (SIGKILL, OOM) left in shared
/// memory: every namespace whose learner process is gone and none of whose nodes is alive.
/// A `paper`-preset run leaves ≈ 200 MB in /dev/shm that would otherwise stay until reboot.
/// Returns the namespaces removed.
pub fn remove_dead_learners() -> Vec<String> {
    let mut namespaces = std::collections::BTreeSet::new();
    for dir in SHM_DIRS {
        let Ok(entries) = std::fs::read_dir(dir) else {
            continue;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(ns) = name
                .strip_prefix("fuzzynav_")
                .and_then(|rest| rest.split('_').next())
                .filter(|ns| namespace_pid(ns).is_some())
            {
                namespaces.insert(ns.to_string());
            }
        }
    }
    let mut removed = Vec::new();
    for ns in namespaces {
        let pid = namespace_pid(&ns).expect("filtered above");
        if pid == std::process::id() || std::path::Path::new(&format!("/proc/{pid}")).exists() {
            continue;
        }
        match proto::shm::remove_namespace_if_unused(&ns) {
            Ok(0) => {
                // iceoryx2 removes what its records know of; a segment whose record went
                // first is removed by name.
                for dir in SHM_DIRS {
                    remove_files_with_prefix(dir, &proto::shm::file_prefix(&ns));
                }
                removed.push(ns);
            }
            Ok(alive) => debug!(namespace = %ns, alive, "a dead learner's actors still run"),
            Err(e) => warn!(namespace = %ns, error = %e, "cleaning up a dead learner"),
        }
    }
    removed
}

fn remove_files_with_prefix(dir: &str, prefix: &str) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        if e.file_name().to_string_lossy().starts_with(prefix) && e.path().is_file() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

impl ShmHub {
    /// Creates the run's services under `namespace` and starts taking rollouts into `hub`;
    /// actors that register from now on are told the namespace.
    pub fn start(namespace: &str, hub: Arc<Hub>) -> Result<Self, ShmError> {
        cleanup_dead_nodes(namespace)?;
        let names = ShmNames::new(namespace);
        let pub_node = node(namespace, "learner-policy")?;
        let services = Services::open(&pub_node, &names)?;
        let publisher = services
            .policy
            .publisher_builder()
            .initial_max_slice_len(1 << 16)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .override_sample_preallocation(|n| n.min(POLICY_SAMPLES))
            .create()
            .map_err(|e| shm_error("policy publisher", e))?;
        let notifier = services
            .policy_ready
            .notifier_builder()
            .create()
            .map_err(|e| shm_error("policy notifier", e))?;
        let stop = Arc::new(AtomicBool::new(false));
        let ports = Mutex::new(Some(PolicyPorts {
            publisher,
            notifier,
            _node: pub_node,
        }));
        let broadcast = Arc::new(Broadcast {
            ports,
            pending: Mutex::new(None),
            health: Heartbeat::new(None),
        });
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread = {
            let (namespace, names, stop) = (namespace.to_string(), names.clone(), stop.clone());
            let broadcast = broadcast.clone();
            std::thread::Builder::new()
                .name("fuzzynav-shm-ingest".into())
                .spawn(move || {
                    let _stopped = StopGuard(broadcast.health.clone());
                    let r = ingest_loop(&namespace, &names, &hub, &broadcast, &stop, &ready_tx);
                    if let Err(e) = r {
                        let _ = ready_tx.send(Err(e));
                    }
                })
                .map_err(|e| shm_error("ingest thread", e))?
        };
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(e),
            Err(_) => return Err(shm_error("ingest thread", "exited at start")),
        }
        Ok(Self {
            namespace: namespace.to_string(),
            broadcast,
            stop,
            thread: Some(thread),
        })
    }

    /// The run's namespace.
    pub fn namespace(&self) -> &str {
        &self.namespace
    }

    /// Publishes a policy to every shared-memory actor (late joiners get the newest). On
    /// failure the policy stays pending and the ingest thread tries again.
    pub fn publish(&self, update: &PolicyUpdate) -> Result<(), ShmError> {
        self.broadcast.send(Some(update))
    }

    /// The learner's health as the broadcast sees it: `NOT_SERVING` while a policy could not
    /// go out, or once the ingest thread has stopped.
    pub fn health(&self) -> Component {
        Component {
            service: "fuzzynav.v1.Learner",
            heartbeat: self.broadcast.health.clone(),
            // Only faults count: the thread waits with a chunk in hand for as long as an
            // update takes.
            stall: Duration::MAX,
        }
    }

    /// Stops the ingest thread, closes the ports and removes what dead actors left.
    pub fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.broadcast.ports.lock().expect("policy ports").take();
        match cleanup_dead_nodes(&self.namespace) {
            Ok(0) => {}
            Ok(n) => debug!(nodes = n, "removed resources of dead actors"),
            Err(e) => warn!(error = %e, "cleaning up shared memory"),
        }
        match proto::shm::remove_namespace_if_unused(&self.namespace) {
            Ok(0) => {}
            Ok(n) => debug!(
                nodes = n,
                "actors still use shared memory; leaving the node counter"
            ),
            Err(e) => warn!(error = %e, "cleaning up shared memory"),
        }
    }
}

impl Drop for ShmHub {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn shm_error(what: &'static str, e: impl std::fmt::Debug) -> ShmError {
    ShmError::from_debug(what, e)
}

fn ingest_loop(
    namespace: &str,
    names: &ShmNames,
    hub: &Hub,
    broadcast: &Broadcast,
    stop: &AtomicBool,
    ready: &std::sync::mpsc::Sender<Result<(), ShmError>>,
) -> Result<(), ShmError> {
    let node = node(namespace, "learner-ingest")?;
    let services = Services::open(&node, names)?;
    let subscriber = services
        .rollouts
        .subscriber_builder()
        .create()
        .map_err(|e| shm_error("rollout subscriber", e))?;
    let listener = services
        .rollouts_ready
        .listener_builder()
        .create()
        .map_err(|e| shm_error("rollout listener", e))?;
    hub.offer_shm(namespace);
    let _ = ready.send(Ok(()));
    let mut last_try = std::time::Instant::now();
    while !stop.load(Ordering::Relaxed) {
        // Events only wake the thread; the samples themselves are drained below, so a
        // missed or merged event costs at most one timeout.
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(20));
        // A publisher hands its history (the newest policy) to subscribers that joined since
        // it last sent only when it updates its connections: do that for late joiners.
        if let Some(p) = broadcast.ports.lock().expect("policy ports").as_ref()
            && let Err(e) = p.publisher.update_connections()
        {
            debug!(error = ?e, "updating policy connections");
        }
        if last_try.elapsed() >= RETRY_EVERY {
            last_try = std::time::Instant::now();
            if let Err(e) = broadcast.send(None) {
                debug!(error = %e, "the policy broadcast failed again");
            }
        }
        loop {
            let sample = match subscriber.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    warn!(error = ?e, "receiving a rollout");
                    break;
                }
            };
            match decode_rollout(sample.payload()) {
                Ok(mut chunk) => {
                    // The namespace is this learner process's own: so is the policy.
                    chunk.learner_session = hub.session();
                    if let Err(reason) = hub.ingest_blocking(chunk, Via::Shm) {
                        debug!(reason = reason.label(), "shared-memory chunk refused");
                    }
                }
                Err(e) => {
                    warn!(error = %e, "bad rollout frame");
                    hub.refuse(Via::Shm, RejectReason::from(&e));
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_namespace_names_the_learner_process_that_made_it() {
        assert_eq!(namespace_pid(&fresh_namespace()), Some(std::process::id()));
        assert_eq!(namespace_pid("1f3b9aca00"), Some(0x1f));
        for other in ["3b9aca00", "", "xyz3b9aca00", "1f3b9aca0g"] {
            assert_eq!(namespace_pid(other), None, "{other:?}");
        }
    }
}
