//! The gRPC `fuzzynav.v1.Learner` service: a thin adapter from the wire onto the learner's
//! ingest path, the [`Hub`].
//!
//! The hub registers remote actors, validates every chunk (shape, finite numbers, known
//! actor, policy lag) and answers each with an ack that names the reject reason, counts
//! rejects by reason, and queues accepted chunks for the trainer in a bounded queue: when it
//! is full, `ingest` waits, so a slow learner pushes back on the stream through HTTP/2 flow
//! control instead of growing memory. Policies are published into a watch slot that holds
//! only the newest, which every `SubscribePolicy` stream sends in pieces of
//! [`POLICY_PIECE_BYTES`] — a late joiner gets the newest policy first.
//!
//! With a token, every call must carry `authorization: Bearer <token>` or is refused with
//! `UNAUTHENTICATED` ([`token_interceptor`]).

use std::collections::BTreeMap;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use tokio::sync::{mpsc, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use actor::PolicyUpdate;
use proto::pb::learner_server::Learner;
use proto::{FORMAT_VERSION, RolloutChunk, pb};

/// Size of one `PolicyChunk` piece (bytes): well under gRPC's 4 MiB default message limit.
pub const POLICY_PIECE_BYTES: usize = 1 << 20;

/// Largest message the server decodes (bytes); bigger ones fail with `OUT_OF_RANGE`.
pub const MAX_MESSAGE_BYTES: usize = 16 << 20;

/// Every reason a chunk can be refused or dropped, as counted.
pub const REJECT_REASONS: [&str; 9] = [
    "version",
    "shape",
    "non_finite",
    "flag",
    "malformed",
    "unknown_actor",
    "future_version",
    "stale",
    "learner_stopped",
];

/// An actor not heard from (chunk or heartbeat) for this long counts as gone.
pub const ACTOR_SILENCE: std::time::Duration = std::time::Duration::from_secs(10);

/// What the hub knows about one remote actor.
#[derive(Clone, Debug)]
pub struct RemoteActor {
    /// Name it registered with.
    pub name: String,
    /// Its environment config.
    pub env: pb::EnvConfig,
    /// How its rollouts travel (`grpc` or `shm`).
    pub transport: String,
    /// When it was last heard from.
    pub last_seen: Instant,
    /// Policy version it last reported.
    pub policy_version: u64,
}

#[derive(Default)]
struct HubState {
    next_id: u32,
    actors: BTreeMap<u32, RemoteActor>,
    rejected: BTreeMap<&'static str, u64>,
    accepted: u64,
}

/// Shared ingest state between the transports and the trainer.
pub struct Hub {
    state: Mutex<HubState>,
    chunks: mpsc::Sender<RolloutChunk>,
    policy: watch::Sender<Option<PolicyUpdate>>,
    obs_dim: u32,
    action_dim: u32,
    max_policy_lag: u64,
    run_config_toml: String,
    shm_namespace: Mutex<String>,
    session: u64,
}

/// The accepted connections of `listener`, with `TCP_NODELAY`: without it, a response that
/// the server writes in several pieces (headers, data, trailers) waits for the client's
/// delayed ACK — a 40 ms stall per `ActBatch` answer on loopback, measured by
/// `learner bench-policy`.
pub fn incoming(listener: tokio::net::TcpListener) -> tonic::transport::server::TcpIncoming {
    tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true))
}

/// A random non-zero `u64` from the OS-seeded keys of std's hasher.
fn random_session() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    std::collections::hash_map::RandomState::new()
        .build_hasher()
        .finish()
        .max(1)
}

impl Hub {
    /// A hub whose remote actor ids start at `first_remote_id` (local actors use the ids
    /// below), queueing at most `queue` chunks; returns it and the trainer's end of the queue.
    pub fn new(
        queue: usize,
        first_remote_id: u32,
        dims: (u32, u32),
        max_policy_lag: u64,
        run_config_toml: String,
    ) -> (Arc<Self>, mpsc::Receiver<RolloutChunk>) {
        let (chunks, rx) = mpsc::channel(queue.max(1));
        let hub = Self {
            state: Mutex::new(HubState {
                next_id: first_remote_id,
                ..HubState::default()
            }),
            chunks,
            policy: watch::channel(None).0,
            obs_dim: dims.0,
            action_dim: dims.1,
            max_policy_lag,
            run_config_toml,
            shm_namespace: Mutex::default(),
            session: random_session(),
        };
        (Arc::new(hub), rx)
    }

    /// This learner's session (`RegisterResponse.learner_session`): random per hub, so a
    /// learner restarted on the same address never takes an old actor's heartbeat as live.
    pub fn session(&self) -> u64 {
        self.session
    }

    /// Announces the shared-memory namespace to actors that register from now on.
    pub fn offer_shm(&self, namespace: &str) {
        *self.shm_namespace.lock().expect("hub") = namespace.to_string();
    }

    /// Forgets actors not heard from for `silence` and updates the connected-actors gauge;
    /// returns the ids forgotten.
    pub fn expire(&self, silence: std::time::Duration) -> Vec<u32> {
        let mut s = self.state.lock().expect("hub");
        let gone: Vec<u32> = s
            .actors
            .iter()
            .filter(|(_, a)| a.last_seen.elapsed() > silence)
            .map(|(id, _)| *id)
            .collect();
        for id in &gone {
            s.actors.remove(id);
        }
        for transport in ["grpc", "shm"] {
            let n = s
                .actors
                .values()
                .filter(|a| a.transport == transport)
                .count();
            metrics::gauge!("fuzzynav_actors_connected", "transport" => transport).set(n as f64);
        }
        gone
    }

    /// Makes `update` the policy every subscriber gets next.
    pub fn publish(&self, update: PolicyUpdate) {
        self.policy.send_replace(Some(update));
    }

    /// The newest published policy version.
    pub fn policy_version(&self) -> u64 {
        self.policy.borrow().as_ref().map_or(0, |p| p.version)
    }

    /// Rejected chunks by reason so far.
    pub fn rejected(&self) -> BTreeMap<&'static str, u64> {
        self.state.lock().expect("hub").rejected.clone()
    }

    /// Accepted chunks so far.
    pub fn accepted(&self) -> u64 {
        self.state.lock().expect("hub").accepted
    }

    /// The registered remote actors.
    pub fn actors(&self) -> BTreeMap<u32, RemoteActor> {
        self.state.lock().expect("hub").actors.clone()
    }

    /// Registers an actor (or re-registers it under its previous id).
    pub fn register(&self, req: pb::RegisterRequest) -> Result<pb::RegisterResponse, Status> {
        if req.format_version != FORMAT_VERSION {
            return Err(Status::failed_precondition(format!(
                "actor speaks format version {}, this learner {FORMAT_VERSION}",
                req.format_version
            )));
        }
        let env = req
            .env
            .ok_or_else(|| Status::invalid_argument("register: `env` is required"))?;
        if !(1..=4).contains(&env.env) || env.num_envs == 0 || env.horizon == 0 {
            return Err(Status::invalid_argument(format!(
                "register: env must be 1–4 and num_envs, horizon positive (got env {}, {} envs, horizon {})",
                env.env, env.num_envs, env.horizon
            )));
        }
        let transport = match req.transport.as_str() {
            "" | "grpc" => "grpc",
            "shm" => "shm",
            other => {
                return Err(Status::invalid_argument(format!(
                    "register: transport must be grpc or shm, not {other:?}"
                )));
            }
        };
        let mut s = self.state.lock().expect("hub");
        // An actor gets its previous id back only if that id is still its own here: after
        // a learner restart the old ids mean nothing and may belong to other actors.
        let id = match req.previous_actor_id {
            Some(id) if s.actors.get(&id).is_some_and(|a| a.name == req.name) => id,
            _ => {
                let id = s.next_id;
                s.next_id += 1;
                id
            }
        };
        s.actors.insert(
            id,
            RemoteActor {
                name: req.name,
                transport: transport.into(),
                env,
                last_seen: Instant::now(),
                policy_version: 0,
            },
        );
        drop(s);
        self.expire(ACTOR_SILENCE);
        tracing::info!(actor_id = id, transport, "actor registered");
        Ok(pb::RegisterResponse {
            actor_id: id,
            policy_version: self.policy_version(),
            run_config_toml: self.run_config_toml.clone(),
            max_policy_lag: self.max_policy_lag,
            shm_namespace: if transport == "shm" {
                self.shm_namespace.lock().expect("hub").clone()
            } else {
                String::new()
            },
            learner_session: self.session,
        })
    }

    fn check(&self, chunk: RolloutChunk) -> Result<RolloutChunk, &'static str> {
        chunk.validate().map_err(|e| e.reason())?;
        if chunk.obs_dim != self.obs_dim || chunk.action_dim != self.action_dim {
            return Err("shape");
        }
        let known = {
            let mut s = self.state.lock().expect("hub");
            match s.actors.get_mut(&chunk.actor_id) {
                Some(a) => {
                    a.last_seen = Instant::now();
                    a.policy_version = chunk.policy_version;
                    metrics::gauge!(
                        "fuzzynav_actor_policy_version",
                        "actor_id" => chunk.actor_id.to_string(),
                        "transport" => a.transport.clone()
                    )
                    .set(chunk.policy_version as f64);
                    true
                }
                None => false,
            }
        };
        if !known {
            return Err("unknown_actor");
        }
        let version = self.policy_version();
        if chunk.policy_version > version {
            return Err("future_version");
        }
        let lag = version - chunk.policy_version;
        metrics::histogram!("fuzzynav_policy_lag").record(lag as f64);
        if lag > self.max_policy_lag {
            return Err("stale");
        }
        Ok(chunk)
    }

    /// Counts a verdict and turns it into an ack.
    fn verdict(
        &self,
        sequence: u64,
        transport: &'static str,
        verdict: Result<(), &'static str>,
    ) -> pb::ChunkAck {
        let mut s = self.state.lock().expect("hub");
        let reject_reason = match verdict {
            Ok(()) => {
                s.accepted += 1;
                metrics::counter!("fuzzynav_rollouts_received_total", "transport" => transport)
                    .increment(1);
                String::new()
            }
            Err(reason) => {
                *s.rejected.entry(reason).or_default() += 1;
                metrics::counter!("fuzzynav_rollouts_rejected_total", "reason" => reason)
                    .increment(1);
                reason.to_string()
            }
        };
        pb::ChunkAck {
            sequence,
            accepted: reject_reason.is_empty(),
            reject_reason,
            policy_version: self.policy_version(),
        }
    }

    /// Counts a chunk refused before it reached the hub's checks (a bad shared-memory frame).
    pub fn reject(&self, reason: &'static str) {
        self.verdict(0, "shm", Err(reason));
    }

    /// [`Hub::ingest`] for callers outside the async runtime (the shared-memory thread):
    /// blocks while the queue is full.
    pub fn ingest_blocking(&self, chunk: RolloutChunk, transport: &'static str) -> pb::ChunkAck {
        let sequence = chunk.sequence;
        let verdict = self.check(chunk).and_then(|chunk| {
            self.chunks
                .blocking_send(chunk)
                .map_err(|_| "learner_stopped")
        });
        self.verdict(sequence, transport, verdict)
    }

    /// Validates one chunk and queues it for the trainer (waiting while the queue is full);
    /// the ack says whether it was taken and, if not, why.
    pub async fn ingest(&self, wire: pb::RolloutChunk) -> pb::ChunkAck {
        let sequence = wire.sequence;
        let checked = RolloutChunk::try_from(wire)
            .map_err(|e| e.reason())
            .and_then(|c| self.check(c));
        let verdict = match checked {
            Ok(chunk) => self.chunks.send(chunk).await.map_err(|_| "learner_stopped"),
            Err(reason) => Err(reason),
        };
        self.verdict(sequence, "grpc", verdict)
    }
}

/// Splits a policy into `PolicyChunk` pieces of at most [`POLICY_PIECE_BYTES`].
pub fn policy_pieces(update: &PolicyUpdate) -> Vec<pb::PolicyChunk> {
    let blob = &update.blob;
    let count = blob.len().div_ceil(POLICY_PIECE_BYTES).max(1);
    (0..count)
        .map(|i| pb::PolicyChunk {
            version: update.version,
            index: i as u32,
            count: count as u32,
            total_bytes: blob.len() as u64,
            data: blob[i * POLICY_PIECE_BYTES..((i + 1) * POLICY_PIECE_BYTES).min(blob.len())]
                .to_vec(),
        })
        .collect()
}

/// The `Learner` service over a [`Hub`].
pub struct LearnerService {
    hub: Arc<Hub>,
}

impl LearnerService {
    /// The service, ready for `pb::learner_server::LearnerServer::new`.
    pub fn new(hub: Arc<Hub>) -> Self {
        Self { hub }
    }

    /// The tonic server of this service with fuzzynav's message limits.
    pub fn into_server(self) -> pb::learner_server::LearnerServer<Self> {
        pb::learner_server::LearnerServer::new(self)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterResponse>, Status> {
        self.hub.register(req.into_inner()).map(Response::new)
    }

    type UploadRolloutsStream = BoxStream<pb::ChunkAck>;

    async fn upload_rollouts(
        &self,
        req: Request<Streaming<pb::RolloutChunk>>,
    ) -> Result<Response<Self::UploadRolloutsStream>, Status> {
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel(16);
        let hub = self.hub.clone();
        tokio::spawn(async move {
            loop {
                let ack = match inbound.message().await {
                    Ok(Some(chunk)) => Ok(hub.ingest(chunk).await),
                    Ok(None) => return,
                    Err(status) => Err(status),
                };
                let failed = ack.is_err();
                if tx.send(ack).await.is_err() || failed {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type SubscribePolicyStream = BoxStream<pb::PolicyChunk>;

    async fn subscribe_policy(
        &self,
        req: Request<pb::SubscribePolicyRequest>,
    ) -> Result<Response<Self::SubscribePolicyStream>, Status> {
        // `have_version` 0 means "none" (the proto's contract): version 0 is sent too.
        let mut sent = Some(req.into_inner().have_version).filter(|v| *v > 0);
        let mut policy = self.hub.policy.subscribe();
        let (tx, rx) = mpsc::channel(8);
        tokio::spawn(async move {
            loop {
                let newest = policy
                    .borrow_and_update()
                    .clone()
                    .filter(|p| sent.is_none_or(|s| p.version > s));
                if let Some(update) = newest {
                    for piece in policy_pieces(&update) {
                        if tx.send(Ok(piece)).await.is_err() {
                            return;
                        }
                    }
                    sent = Some(update.version);
                }
                if policy.changed().await.is_err() {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn heartbeat(
        &self,
        req: Request<pb::HeartbeatRequest>,
    ) -> Result<Response<pb::HeartbeatResponse>, Status> {
        let req = req.into_inner();
        if req.learner_session != self.hub.session {
            return Err(Status::not_found(format!(
                "actor {} registered with another learner; register again",
                req.actor_id
            )));
        }
        let mut s = self.hub.state.lock().expect("hub");
        let actor = s.actors.get_mut(&req.actor_id).ok_or_else(|| {
            Status::not_found(format!("actor {} is not registered", req.actor_id))
        })?;
        actor.last_seen = Instant::now();
        actor.policy_version = req.policy_version;
        Ok(Response::new(pb::HeartbeatResponse {
            policy_version: self.hub.policy_version(),
        }))
    }
}

/// Compares in time independent of where the inputs first differ.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// An interceptor that refuses, with `UNAUTHENTICATED`, every call without
/// `authorization: Bearer <token>`; with no token it lets everything through.
pub fn token_interceptor(
    token: Option<String>,
) -> impl FnMut(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |req: Request<()>| {
        let Some(expected) = &token else {
            return Ok(req);
        };
        let given = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match given {
            Some(t) if constant_time_eq(t.as_bytes(), expected.as_bytes()) => Ok(req),
            Some(_) => Err(Status::unauthenticated("wrong token")),
            None => Err(Status::unauthenticated(
                "this learner requires `authorization: Bearer <token>`",
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn policies_are_split_into_pieces_under_the_limit() {
        let blob: Vec<u8> = (0..(2 * POLICY_PIECE_BYTES + 5)).map(|i| i as u8).collect();
        let update = PolicyUpdate {
            version: 3,
            blob: Arc::new(blob.clone()),
        };
        let pieces = policy_pieces(&update);
        assert_eq!(pieces.len(), 3);
        assert!(pieces.iter().all(|p| p.data.len() <= POLICY_PIECE_BYTES));
        assert!(pieces.iter().all(|p| p.count == 3 && p.version == 3));
        let joined: Vec<u8> = pieces.iter().flat_map(|p| p.data.clone()).collect();
        assert_eq!(joined, blob);
    }

    #[test]
    fn the_token_check_is_exact() {
        assert!(constant_time_eq(b"abc", b"abc"));
        assert!(!constant_time_eq(b"abc", b"abd"));
        assert!(!constant_time_eq(b"abc", b"abcd"));
    }
}
