//! The actor's side of iceoryx2 shared memory on one host: the [`ShmTransport`]. The
//! services it opens, their limits and the frame layout are the contract's
//! ([`proto::shm`]), opened the same way by the learner.
//!
//! Registration and liveness stay on the learner's gRPC endpoint (loopback for local
//! actors): it hands out actor ids and the run's shared-memory namespace, and a failed
//! heartbeat tells the actor its learner is gone, after which the ports are reopened under
//! the namespace of the learner it registers with next.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::BackpressureAction;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use tracing::warn;

use proto::PolicyUpdate;
use proto::shm::{
    SEND_PATIENCE, Services, ShmError, ShmNames, Svc, decode_policy, node, publish_rollout,
    rollout_frame_len,
};

use crate::remote::{Registration, Remote, RemoteConfig};
use crate::{Transport, TransportError};

/// The actor's shared-memory ports of one learner session.
struct Ports {
    _node: Node<Svc>,
    rollouts: Publisher<Svc, [u8], ()>,
    rollouts_ready: Notifier<Svc>,
    policy: Subscriber<Svc, [u8], ()>,
    policy_ready: Listener<Svc>,
    session: u64,
}

impl Ports {
    fn open(reg: &Registration, first_chunk_bytes: usize) -> Result<Self, ShmError> {
        let node = node(
            &reg.shm_namespace,
            &format!("actor-{}-{}", reg.actor_id, std::process::id()),
        )?;
        let services = Services::open(&node, &ShmNames::new(&reg.shm_namespace))?;
        let rollouts = services
            .rollouts
            .publisher_builder()
            .initial_max_slice_len(first_chunk_bytes.max(4096))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(|info: &iceoryx2::port::BackpressureInfo| {
                if info.elapsed_time > SEND_PATIENCE {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    // The learner drains in microseconds when it is keeping up: yield first,
                    // sleep only once it is clearly behind.
                    if info.elapsed_time < Duration::from_millis(2) {
                        std::thread::yield_now();
                    } else {
                        std::thread::sleep(Duration::from_micros(100));
                    }
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| ShmError::from_debug("rollout publisher", e))?;
        let policy = services
            .policy
            .subscriber_builder()
            .buffer_size(1)
            .history_request(1)
            .create()
            .map_err(|e| ShmError::from_debug("policy subscriber", e))?;
        Ok(Self {
            rollouts,
            rollouts_ready: services
                .rollouts_ready
                .notifier_builder()
                .create()
                .map_err(|e| ShmError::from_debug("rollout notifier", e))?,
            policy,
            policy_ready: services
                .policy_ready
                .listener_builder()
                .create()
                .map_err(|e| ShmError::from_debug("policy listener", e))?,
            _node: node,
            session: reg.session,
        })
    }

    /// The newest policy waiting, if any (older ones are skipped).
    fn newest_policy(&self) -> Result<Option<PolicyUpdate>, ShmError> {
        let mut newest = None;
        while let Some(sample) = self
            .policy
            .receive()
            .map_err(|e| ShmError::from_debug("receive policy", e))?
        {
            match decode_policy(sample.payload()) {
                Ok((version, blob)) => {
                    newest = Some(PolicyUpdate {
                        version,
                        blob: Arc::new(blob),
                    })
                }
                Err(e) => warn!(error = %e, "ignoring a bad policy frame"),
            }
        }
        Ok(newest)
    }
}

/// The actor's side over shared memory: chunks and policies through iceoryx2, registration
/// and liveness through the learner's gRPC endpoint.
pub struct ShmTransport {
    remote: Remote,
    ports: Option<Ports>,
    stopped: Arc<AtomicBool>,
    seen: Option<(u64, u64)>,
    sent_session: u64,
}

impl ShmTransport {
    /// Starts the control session with the learner at `cfg.endpoint` (policies and rollouts
    /// go through shared memory, whatever `cfg.upload` / `cfg.subscribe` say).
    pub fn connect(mut cfg: RemoteConfig, stopped: Arc<AtomicBool>) -> std::io::Result<Self> {
        cfg.upload = false;
        cfg.subscribe = false;
        Ok(Self {
            remote: Remote::start(cfg, stopped.clone())?,
            ports: None,
            stopped,
            seen: None,
            sent_session: 0,
        })
    }

    /// The control session.
    pub fn remote(&self) -> &Remote {
        &self.remote
    }

    /// The ports of the live session, reopened after the learner changed.
    fn ports(&mut self, chunk_bytes: usize) -> Result<&Ports, TransportError> {
        let reg = self.open_ports(chunk_bytes)?;
        debug_assert_eq!(self.ports.as_ref().map(|p| p.session), Some(reg.session));
        Ok(self.ports.as_ref().expect("ports are open"))
    }

    /// Opens the ports of the live session unless they are open; returns its registration.
    fn open_ports(&mut self, chunk_bytes: usize) -> Result<Registration, TransportError> {
        loop {
            let reg = self.remote.registration()?;
            if reg.shm_namespace.is_empty() {
                warn!("the learner offers no shared memory; use --transport grpc");
                return Err(TransportError::Disconnected);
            }
            if self
                .ports
                .as_ref()
                .is_some_and(|p| p.session == reg.session)
            {
                return Ok(reg);
            }
            self.ports = None;
            match Ports::open(&reg, chunk_bytes) {
                Ok(p) => self.ports = Some(p),
                Err(e) => {
                    warn!(error = %e, "opening shared memory failed; retrying");
                    std::thread::sleep(Duration::from_millis(200));
                }
            }
        }
    }
}

impl Transport for ShmTransport {
    fn send(&mut self, chunk: proto::RolloutChunk) -> Result<(), TransportError> {
        let mut chunk = chunk;
        let mut failing_since: Option<Instant> = None;
        loop {
            let reg = self.open_ports(rollout_frame_len(&chunk))?;
            let ports = self.ports.as_ref().expect("ports are open");
            chunk.actor_id = reg.actor_id;
            let session = ports.session;
            let sent = publish_rollout(&ports.rollouts, &chunk).and_then(|_| {
                ports
                    .rollouts_ready
                    .notify()
                    .map_err(|e| ShmError::from_debug("notify", e))
            });
            let Err(e) = sent else {
                self.sent_session = session;
                return Ok(());
            };
            if self.stopped.load(Ordering::Relaxed) {
                return Err(TransportError::Disconnected);
            }
            // iceoryx2 may count no receiver for a moment while it updates a connection;
            // the chunk was not delivered, so send it again. Only a learner that stays away
            // costs the ports: drop them and let the control session say when it is back.
            let since = *failing_since.get_or_insert_with(Instant::now);
            if since.elapsed() < Duration::from_secs(1) {
                std::thread::sleep(Duration::from_micros(500));
                continue;
            }
            warn!(error = %e, "publishing a rollout keeps failing; reopening shared memory");
            self.ports = None;
            failing_since = None;
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn try_policy(&mut self) -> Option<PolicyUpdate> {
        let ports = self.ports(4096).ok()?;
        let session = ports.session;
        let update = ports.newest_policy().ok().flatten()?;
        if self.seen == Some((session, update.version)) {
            return None;
        }
        self.seen = Some((session, update.version));
        Some(update)
    }

    fn wait_policy(&mut self, version: Option<u64>) -> Result<PolicyUpdate, TransportError> {
        loop {
            let sent_session = self.sent_session;
            let ports = self.ports(4096)?;
            let session = ports.session;
            match ports.newest_policy() {
                Ok(Some(update))
                    if version.is_none_or(|v| update.version > v)
                        || (sent_session != 0 && session != sent_session) =>
                {
                    self.seen = Some((session, update.version));
                    return Ok(update);
                }
                Ok(_) => {}
                Err(e) => {
                    warn!(error = %e, "receiving a policy failed");
                    self.ports = None;
                    continue;
                }
            }
            let _ = ports
                .policy_ready
                .timed_wait(|_| {}, Duration::from_millis(100));
            if self.stopped.load(Ordering::Relaxed) {
                return Err(TransportError::Disconnected);
            }
        }
    }
}
