//! The actor's gRPC session with a learner: register, heartbeat, the policy subscription
//! and (for the gRPC transport) the rollout stream, kept alive across learner restarts.
//!
//! The session runs on its own tokio runtime so the actor loop stays synchronous. When any
//! call fails — the learner died, the network dropped — the session is torn down and
//! retried with exponential backoff and full jitter, re-registering under the previous
//! actor id (a restarted learner hands out a new one). Heartbeats carry the learner's
//! session from `Register`: the gRPC channel reconnects by itself, and without it a learner
//! restarted on the same address would answer an old actor's heartbeat as if it were live.
//! While it is down, sends wait: the actor stops stepping instead of simulating with a
//! policy nobody will train on.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use rand::{RngExt, SeedableRng};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataValue;
use tonic::transport::Endpoint;
use tracing::{debug, info, warn};

use proto::pb::learner_client::LearnerClient;
use proto::{FORMAT_VERSION, KEEPALIVE_INTERVAL, KEEPALIVE_TIMEOUT, pb};

use proto::PolicyUpdate;

use crate::TransportError;

/// Largest message the client encodes or decodes (bytes), as the learner's server.
pub const MAX_MESSAGE_BYTES: usize = 16 << 20;

/// Largest policy blob accepted from a learner (bytes).
pub const MAX_POLICY_BYTES: u64 = 1 << 30;

/// How often a connected actor says it is alive.
pub const HEARTBEAT_EVERY: Duration = Duration::from_secs(1);

/// How long `Register` may take before the session counts as failed and is retried: a
/// partition during it must not stall the actor.
pub const REGISTER_DEADLINE: Duration = Duration::from_secs(10);

/// Where and how to reach the learner.
#[derive(Clone, Debug)]
pub struct RemoteConfig {
    /// The learner's gRPC endpoint, `http://host:port`.
    pub endpoint: String,
    /// Bearer token, when the learner requires one.
    pub token: Option<String>,
    /// TLS (rustls) for an `https://` endpoint: the CA to trust, and a client certificate
    /// where the learner asks for mutual TLS.
    pub tls: Option<tonic::transport::ClientTlsConfig>,
    /// A name for the learner's logs (host, pod).
    pub name: String,
    /// What this actor simulates.
    pub env: pb::EnvConfig,
    /// Send rollouts over this session (the gRPC transport) rather than shared memory.
    pub upload: bool,
    /// Receive policies over this session rather than shared memory.
    pub subscribe: bool,
    /// First reconnect delay; doubled after each failure up to `max_backoff`.
    pub initial_backoff: Duration,
    /// Longest reconnect delay.
    pub max_backoff: Duration,
}

impl RemoteConfig {
    /// A config with the default backoff (0.2 s doubling to 5 s).
    pub fn new(endpoint: impl Into<String>, env: pb::EnvConfig) -> Self {
        Self {
            endpoint: endpoint.into(),
            token: None,
            tls: None,
            name: String::new(),
            env,
            upload: true,
            subscribe: true,
            initial_backoff: Duration::from_millis(200),
            max_backoff: Duration::from_secs(5),
        }
    }
}

/// What the learner said when this session registered.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Registration {
    /// Counts successful registrations: a new value means a new learner session.
    pub session: u64,
    /// This actor's id in that session.
    pub actor_id: u32,
    /// The learner process's random session id (`RegisterResponse.learner_session`).
    pub learner_session: u64,
    /// The learner's resolved run config (TOML).
    pub run_config_toml: String,
    /// The learner's `max_policy_lag`.
    pub max_policy_lag: u64,
    /// Its shared-memory namespace (empty: none).
    pub shm_namespace: String,
}

#[derive(Default)]
struct State {
    registration: Option<Registration>,
    sessions: u64,
    /// The newest policy, with the session it arrived in (see [`Remote::newest_policy`]).
    policy: Option<(PolicySource, PolicyUpdate)>,
    closed: bool,
    last_error: Option<String>,
    fatal: Option<String>,
}

type Shared = Arc<(Mutex<State>, Condvar)>;

/// Where a policy came from: the registration it arrived in and the learner process behind
/// it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PolicySource {
    /// [`Registration::session`].
    pub session: u64,
    /// [`Registration::learner_session`].
    pub learner_session: u64,
}

/// A chunk on its way to the rollout stream, with the learner process whose policy
/// collected it (none: not known).
type Queued = (Option<u64>, pb::RolloutChunk);

/// Chunks on the rollout stream whose acks have not come back, at most: each is kept until
/// its ack arrives and sent again over the next connection when this one breaks first (the
/// learner refuses, as `duplicate`, one that had arrived).
const MAX_UNACKED: usize = 8;

/// What the actor loop hands a session for its heartbeats.
#[derive(Debug, Default)]
pub struct RemoteCounters {
    /// Environment steps per second to report in heartbeats (f64 bits).
    pub steps_per_second_bits: AtomicU64,
}

/// A live (or reconnecting) session with a learner.
pub struct Remote {
    runtime: tokio::runtime::Runtime,
    shared: Shared,
    chunks: mpsc::Sender<Queued>,
    stop: watch::Sender<bool>,
    stopped: Arc<AtomicBool>,
    counters: Arc<RemoteCounters>,
}

impl Remote {
    /// Starts the session in the background; it connects (and reconnects) by itself.
    /// `stop` ends it from outside (Ctrl-C): every wait then fails with `Disconnected`.
    pub fn start(cfg: RemoteConfig, stopped: Arc<AtomicBool>) -> std::io::Result<Self> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("fuzzynav-remote")
            .enable_all()
            .build()?;
        let shared: Shared = Arc::default();
        // Two chunks in flight: enough to overlap sending with collecting, small enough that
        // an actor cut off from its learner stops within one chunk.
        let (chunks, chunk_rx) = mpsc::channel(2);
        let (stop, stop_rx) = watch::channel(false);
        let counters = Arc::new(RemoteCounters::default());
        runtime.spawn(session_loop(
            cfg,
            shared.clone(),
            chunk_rx,
            stop_rx,
            counters.clone(),
        ));
        Ok(Self {
            runtime,
            shared,
            chunks,
            stop,
            stopped,
            counters,
        })
    }

    fn is_stopped(&self) -> bool {
        self.stopped.load(Ordering::Relaxed) || self.shared.0.lock().expect("remote").closed
    }

    /// Waits until the session is registered; fails when stopped.
    pub fn registration(&self) -> Result<Registration, TransportError> {
        let (lock, cvar) = &*self.shared;
        let mut s = lock.lock().expect("remote");
        loop {
            if s.closed || self.stopped.load(Ordering::Relaxed) {
                return Err(TransportError::Disconnected);
            }
            if let Some(r) = &s.registration {
                return Ok(r.clone());
            }
            s = cvar
                .wait_timeout(s, Duration::from_millis(100))
                .expect("remote")
                .0;
        }
    }

    /// The registration of the live session, if there is one (never waits).
    pub fn current(&self) -> Option<Registration> {
        self.shared.0.lock().expect("remote").registration.clone()
    }

    /// The last connection error, for logs and error messages.
    pub fn last_error(&self) -> Option<String> {
        self.shared.0.lock().expect("remote").last_error.clone()
    }

    /// Why the learner refused this actor for good (a wrong token, another format version,
    /// a bad config): retrying cannot help, so the session has stopped.
    pub fn fatal(&self) -> Option<String> {
        self.shared.0.lock().expect("remote").fatal.clone()
    }

    /// Queues a chunk for the rollout stream (waits while two are in flight or the learner is
    /// away). The session writes its actor id into the chunk.
    ///
    /// `collected_for` names the learner process whose policy collected the chunk: a chunk
    /// still queued when the session re-registers with another learner process is dropped
    /// there, not delivered — its policy version would name another learner's policy.
    pub fn send(
        &self,
        chunk: pb::RolloutChunk,
        collected_for: Option<u64>,
    ) -> Result<(), TransportError> {
        let mut chunk = (collected_for, chunk);
        loop {
            if self.is_stopped() {
                return Err(TransportError::Disconnected);
            }
            match self.chunks.try_send(chunk) {
                Ok(()) => return Ok(()),
                Err(mpsc::error::TrySendError::Full(c)) => {
                    chunk = c;
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(mpsc::error::TrySendError::Closed(_)) => {
                    return Err(TransportError::Disconnected);
                }
            }
        }
    }

    /// The newest policy received over gRPC and the session it came in.
    pub fn newest_policy(&self) -> Option<(PolicySource, PolicyUpdate)> {
        self.shared.0.lock().expect("remote").policy.clone()
    }

    /// Waits until `accept(source, policy)` holds for the newest policy; fails when stopped.
    pub fn wait_policy(
        &self,
        mut accept: impl FnMut(&PolicySource, &PolicyUpdate) -> bool,
    ) -> Result<(PolicySource, PolicyUpdate), TransportError> {
        let (lock, cvar) = &*self.shared;
        let mut s = lock.lock().expect("remote");
        loop {
            if s.closed || self.stopped.load(Ordering::Relaxed) {
                return Err(TransportError::Disconnected);
            }
            if let Some((source, p)) = &s.policy
                && accept(source, p)
            {
                return Ok((*source, p.clone()));
            }
            s = cvar
                .wait_timeout(s, Duration::from_millis(100))
                .expect("remote")
                .0;
        }
    }

    /// Sets the rate the next heartbeats report.
    pub fn report_steps_per_second(&self, rate: f64) {
        self.counters
            .steps_per_second_bits
            .store(rate.to_bits(), Ordering::Relaxed);
    }
}

impl Drop for Remote {
    fn drop(&mut self) {
        let _ = self.stop.send(true);
        {
            let (lock, cvar) = &*self.shared;
            lock.lock().expect("remote").closed = true;
            cvar.notify_all();
        }
        // The runtime's drop would wait for the blocking DNS/connect tasks; don't.
        let rt = std::mem::replace(
            &mut self.runtime,
            tokio::runtime::Builder::new_current_thread()
                .build()
                .expect("an empty runtime"),
        );
        rt.shutdown_timeout(Duration::from_millis(500));
    }
}

#[derive(Debug, thiserror::Error)]
enum SessionError {
    #[error("{0}")]
    Connect(#[from] tonic::transport::Error),
    #[error("{}: {}", .0.code(), .0.message())]
    Status(#[from] tonic::Status),
    #[error("{0}")]
    Protocol(String),
    #[error("stopped")]
    Stopped,
}

fn notify(shared: &Shared, f: impl FnOnce(&mut State)) {
    let (lock, cvar) = &**shared;
    f(&mut lock.lock().expect("remote"));
    cvar.notify_all();
}

/// Full jitter: a uniform delay in [0, d] keeps reconnecting actors from arriving together.
fn jittered(d: Duration, rng: &mut rand_pcg::Pcg64Mcg) -> Duration {
    d.mul_f64(rng.random_range(0.0..=1.0))
}

async fn session_loop(
    cfg: RemoteConfig,
    shared: Shared,
    mut chunks: mpsc::Receiver<Queued>,
    mut stop: watch::Receiver<bool>,
    counters: Arc<RemoteCounters>,
) {
    let mut previous_id = None;
    let mut unacked = VecDeque::new();
    let mut backoff = cfg.initial_backoff;
    // Jitter exists to spread actors apart, so its seed differs per process and start.
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(nanos ^ u64::from(std::process::id()) << 32);
    loop {
        let result = tokio::select! {
            r = session(&cfg, &shared, &mut chunks, &mut unacked, &mut previous_id, &counters) => r,
            _ = stop.wait_for(|s| *s) => Err(SessionError::Stopped),
        };
        let registered = shared.0.lock().expect("remote").registration.is_some();
        notify(&shared, |s| s.registration = None);
        match result {
            Err(SessionError::Stopped) | Ok(()) => return,
            Err(SessionError::Status(status))
                if matches!(
                    status.code(),
                    tonic::Code::Unauthenticated
                        | tonic::Code::FailedPrecondition
                        | tonic::Code::InvalidArgument
                ) =>
            {
                let why = format!("the learner refused this actor: {}", status.message());
                tracing::error!("{why}");
                notify(&shared, |s| {
                    s.fatal = Some(why);
                    s.closed = true;
                });
                return;
            }
            Err(e) => {
                if registered {
                    metrics::counter!(proto::metrics::ACTOR_RECONNECTS).increment(1);
                    warn!(error = %e, "lost the learner; reconnecting");
                    backoff = cfg.initial_backoff;
                } else {
                    debug!(error = %e, "learner not reachable yet");
                }
                notify(&shared, |s| s.last_error = Some(e.to_string()));
            }
        }
        let delay = jittered(backoff, &mut rng);
        backoff = (backoff * 2).min(cfg.max_backoff);
        tokio::select! {
            _ = tokio::time::sleep(delay) => {}
            _ = stop.wait_for(|s| *s) => return,
        }
    }
}

async fn session(
    cfg: &RemoteConfig,
    shared: &Shared,
    chunks: &mut mpsc::Receiver<Queued>,
    unacked: &mut VecDeque<Queued>,
    previous_id: &mut Option<u32>,
    counters: &RemoteCounters,
) -> Result<(), SessionError> {
    // Keepalive pings find a learner that vanished behind a partition or a half-open
    // socket in seconds, not after the kernel's retransmission limit (≈ 15 min).
    let mut endpoint = Endpoint::from_shared(cfg.endpoint.clone())?;
    if let Some(tls) = &cfg.tls {
        endpoint = endpoint.tls_config(tls.clone())?;
    }
    let channel = endpoint
        .connect_timeout(Duration::from_secs(2))
        .tcp_nodelay(true)
        .tcp_keepalive(Some(KEEPALIVE_INTERVAL))
        .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
        .keep_alive_timeout(KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true)
        .connect()
        .await?;
    let bearer = match &cfg.token {
        Some(t) => Some(
            MetadataValue::try_from(format!("Bearer {t}"))
                .map_err(|_| SessionError::Protocol("the token is not valid ASCII".into()))?,
        ),
        None => None,
    };
    let mut client = LearnerClient::with_interceptor(channel, Bearer(bearer))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let register = client.register(pb::RegisterRequest {
        format_version: FORMAT_VERSION,
        name: cfg.name.clone(),
        env: Some(cfg.env),
        previous_actor_id: *previous_id,
        transport: if cfg.upload { "grpc" } else { "shm" }.into(),
    });
    let reg = tokio::time::timeout(REGISTER_DEADLINE, register)
        .await
        .map_err(|_| SessionError::Protocol("Register timed out".into()))??
        .into_inner();
    *previous_id = Some(reg.actor_id);
    let session = {
        let mut s = shared.0.lock().expect("remote");
        s.sessions += 1;
        s.sessions
    };
    info!(
        actor_id = reg.actor_id,
        policy_version = reg.policy_version,
        session,
        "registered with the learner"
    );
    notify(shared, |s| {
        s.last_error = None;
        s.registration = Some(Registration {
            session,
            actor_id: reg.actor_id,
            learner_session: reg.learner_session,
            run_config_toml: reg.run_config_toml,
            max_policy_lag: reg.max_policy_lag,
            shm_namespace: reg.shm_namespace,
        });
    });
    let actor_id = reg.actor_id;
    let learner_session = reg.learner_session;
    let policies = async {
        if !cfg.subscribe {
            return std::future::pending().await;
        }
        let source = PolicySource {
            session,
            learner_session,
        };
        subscribe(client.clone(), shared, source, actor_id).await
    };
    let uploads = async {
        if !cfg.upload {
            return std::future::pending().await;
        }
        upload(client.clone(), chunks, unacked, actor_id, learner_session).await
    };
    let heartbeats = async {
        let mut tick = tokio::time::interval(HEARTBEAT_EVERY);
        loop {
            tick.tick().await;
            let version = shared
                .0
                .lock()
                .expect("remote")
                .policy
                .as_ref()
                .map_or(0, |(_, p)| p.version);
            let rate = f64::from_bits(counters.steps_per_second_bits.load(Ordering::Relaxed));
            let mut beat = client.clone();
            let call = beat.heartbeat(pb::HeartbeatRequest {
                actor_id,
                policy_version: version,
                env_steps_per_second: rate,
                learner_session,
            });
            match tokio::time::timeout(2 * HEARTBEAT_EVERY, call).await {
                Ok(r) => {
                    r?;
                }
                Err(_) => return Err(SessionError::Protocol("heartbeat timed out".into())),
            }
        }
    };
    tokio::select! {
        r = policies => r,
        r = uploads => r,
        r = heartbeats => r,
    }
}

/// Adds `authorization: Bearer <token>` to every call when there is a token.
#[derive(Clone)]
struct Bearer(Option<MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(b) = &self.0 {
            req.metadata_mut().insert("authorization", b.clone());
        }
        Ok(req)
    }
}

type Client = LearnerClient<
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, Bearer>,
>;

/// Reassembles `PolicyChunk` pieces into blobs and publishes each complete one.
async fn subscribe(
    mut client: Client,
    shared: &Shared,
    source: PolicySource,
    actor_id: u32,
) -> Result<(), SessionError> {
    let mut stream = client
        .subscribe_policy(pb::SubscribePolicyRequest {
            actor_id,
            have_version: 0,
        })
        .await?
        .into_inner();
    let mut blob: Vec<u8> = Vec::new();
    let mut expect: Option<(u64, u32)> = None;
    while let Some(piece) = stream.message().await? {
        if piece.total_bytes > MAX_POLICY_BYTES || piece.count == 0 || piece.index >= piece.count {
            return Err(SessionError::Protocol(format!(
                "policy piece {}/{} of {} bytes is out of range",
                piece.index, piece.count, piece.total_bytes
            )));
        }
        if piece.index == 0 {
            // What is announced is only a claim: reserve what the first piece shows at most.
            blob =
                Vec::with_capacity((piece.total_bytes as usize).min(piece.data.len().max(1) * 4));
            expect = Some((piece.version, 0));
        }
        match expect {
            Some((v, i)) if v == piece.version && i == piece.index => {}
            // A newer version started mid-blob: the old one is abandoned; wait for index 0.
            _ => {
                expect = None;
                continue;
            }
        }
        if (blob.len() + piece.data.len()) as u64 > piece.total_bytes {
            return Err(SessionError::Protocol(format!(
                "policy v{} pieces exceed the {} bytes announced",
                piece.version, piece.total_bytes
            )));
        }
        blob.extend_from_slice(&piece.data);
        if piece.index + 1 < piece.count {
            expect = Some((piece.version, piece.index + 1));
            continue;
        }
        expect = None;
        if blob.len() as u64 != piece.total_bytes {
            return Err(SessionError::Protocol(format!(
                "policy v{} has {} bytes, announced {}",
                piece.version,
                blob.len(),
                piece.total_bytes
            )));
        }
        let update = PolicyUpdate {
            version: piece.version,
            blob: Arc::new(std::mem::take(&mut blob)),
        };
        debug!(version = update.version, "policy received");
        notify(shared, |s| s.policy = Some((source, update)));
    }
    Err(SessionError::Protocol("the policy stream ended".into()))
}

async fn upload(
    mut client: Client,
    chunks: &mut mpsc::Receiver<Queued>,
    unacked: &mut VecDeque<Queued>,
    actor_id: u32,
    learner_session: u64,
) -> Result<(), SessionError> {
    let (tx, rx) = mpsc::channel(2);
    let mut acks = client
        .upload_rollouts(ReceiverStream::new(rx))
        .await?
        .into_inner();
    // What the last connection sent without hearing back goes first, in order.
    let resend: Vec<Queued> = unacked.drain(..).collect();
    for queued in resend {
        if let Some(chunk) = stamp(queued, unacked, actor_id, learner_session) {
            metrics::counter!(proto::metrics::ACTOR_CHUNKS_RESENT).increment(1);
            if tx.send(chunk).await.is_err() {
                return Err(SessionError::Protocol("the rollout stream closed".into()));
            }
        }
    }
    loop {
        tokio::select! {
            queued = chunks.recv(), if unacked.len() < MAX_UNACKED => {
                let Some(queued) = queued else { return Ok(()) };
                if let Some(chunk) = stamp(queued, unacked, actor_id, learner_session)
                    && tx.send(chunk).await.is_err()
                {
                    return Err(SessionError::Protocol("the rollout stream closed".into()));
                }
            }
            ack = acks.message() => {
                let Some(ack) = ack? else {
                    return Err(SessionError::Protocol("the learner ended the rollout stream".into()));
                };
                // Acks come in the order the chunks went out.
                unacked.pop_front();
                if !ack.accepted {
                    metrics::counter!(proto::metrics::ACTOR_CHUNKS_REJECTED, "reason" => ack.reject_reason.clone()).increment(1);
                    debug!(sequence = ack.sequence, reason = %ack.reject_reason, "chunk refused");
                }
            }
        }
    }
}

/// The chunk to send for `queued` under this session — its actor id written in, a copy kept
/// in `unacked` until its ack — or none when it was collected with the policy of a learner
/// process that is gone: there its version would alias one of this learner's own policies.
fn stamp(
    (collected_for, mut chunk): Queued,
    unacked: &mut VecDeque<Queued>,
    actor_id: u32,
    learner_session: u64,
) -> Option<pb::RolloutChunk> {
    if collected_for.is_some_and(|l| l != learner_session) {
        metrics::counter!(proto::metrics::ACTOR_CHUNKS_REJECTED, "reason" => "another_learner")
            .increment(1);
        debug!(
            version = chunk.policy_version,
            "chunk of another learner's policy dropped"
        );
        return None;
    }
    chunk.actor_id = actor_id;
    unacked.push_back((collected_for, chunk.clone()));
    Some(chunk)
}
