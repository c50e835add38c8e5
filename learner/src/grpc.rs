//! The gRPC `fuzzynav.v1.Learner` service: a thin adapter from the wire onto the learner's
//! ingest path, the [`Hub`]. It converts — messages into chunks, the hub's verdicts into
//! acks that name the reject reason, its errors into status codes — and nothing else.
//!
//! While the hub's queue is full an upload waits, so a slow learner pushes back on the
//! stream through HTTP/2 flow control instead of growing memory. Every `SubscribePolicy`
//! stream sends the hub's newest policy in pieces of [`POLICY_PIECE_BYTES`], each made just
//! before it is sent — a late joiner gets the newest policy first, and a subscriber that
//! does not read holds one piece, not a copy of the blob.
//!
//! What one client can hold is bounded: at most [`MAX_UPLOAD_STREAMS`] upload and
//! [`MAX_SUBSCRIBE_STREAMS`] policy streams at once (beyond: `RESOURCE_EXHAUSTED`), each
//! upload stream speaks for one actor (a chunk for another ends it with
//! `PERMISSION_DENIED`), [`MAX_STREAMS_PER_CONNECTION`] streams per connection, and HTTP/2
//! keepalive pings ([`server`]) close a connection whose peer vanished (a partition, a
//! half-open socket) within [`proto::KEEPALIVE_INTERVAL`] + [`proto::KEEPALIVE_TIMEOUT`], which ends its
//! streams and frees what they held.
//!
//! Below the calls, [`incoming`] bounds the connections themselves
//! ([`crate::connections`]).
//!
//! With a token, every call must carry `authorization: Bearer <token>` or is refused with
//! `UNAUTHENTICATED` ([`token_interceptor`]).

use std::pin::Pin;
use std::sync::Arc;

use tokio::sync::{Semaphore, mpsc};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use proto::pb::learner_server::Learner;
use proto::{KEEPALIVE_INTERVAL, KEEPALIVE_TIMEOUT, PolicyUpdate, RolloutChunk, pb};

use crate::hub::{HeartbeatError, Hub, RegisterError, RejectReason, Via};

/// Size of one `PolicyChunk` piece (bytes): well under gRPC's 4 MiB default message limit.
pub const POLICY_PIECE_BYTES: usize = 1 << 20;

/// Largest message the server decodes (bytes), in runs whose chunks may have any size;
/// bigger ones fail with `OUT_OF_RANGE`. A synchronous run decodes less
/// ([`crate::hub::HubConfig::max_message_bytes`]).
pub const MAX_MESSAGE_BYTES: usize = 16 << 20;

/// Upload streams served at once; more are refused with `RESOURCE_EXHAUSTED`. Each holds at
/// most one decoded chunk while it waits for the trainer's queue.
pub const MAX_UPLOAD_STREAMS: usize = 256;

/// `SubscribePolicy` streams served at once; more are refused with `RESOURCE_EXHAUSTED`.
pub const MAX_SUBSCRIBE_STREAMS: usize = 512;

/// Concurrent HTTP/2 streams one connection may open (an actor uses three).
pub const MAX_STREAMS_PER_CONNECTION: u32 = 32;

/// Largest header block a client may send (bytes): a bearer token and tonic's own headers
/// fit in a fraction of it.
const MAX_HEADER_BYTES: u32 = 16 << 10;

/// The accepted connections of `listener`: at most [`crate::connections::MAX_CONNECTIONS`]
/// open, each closed unless its peer starts speaking within
/// [`crate::connections::GREETING_DEADLINE`], with `TCP_NODELAY` and TCP keepalive.
pub fn incoming(listener: tokio::net::TcpListener) -> crate::connections::Incoming {
    crate::connections::accept(listener, crate::connections::Limits::default())
}

/// The tonic server every fuzzynav endpoint runs on: HTTP/2 keepalive pings, a bound on
/// streams per connection and on header size.
pub fn server() -> tonic::transport::Server {
    tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
        .max_concurrent_streams(MAX_STREAMS_PER_CONNECTION)
        .http2_max_header_list_size(MAX_HEADER_BYTES)
}

/// TLS for a server (rustls through tonic): its certificate chain and key, and, for mutual
/// TLS, the CA whose certificates every client must present. PEM files.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServerTls {
    /// The server's certificate chain (PEM).
    pub cert: std::path::PathBuf,
    /// Its private key (PEM).
    pub key: std::path::PathBuf,
    /// With it, a client without a certificate this CA signed is refused in the handshake.
    pub client_ca: Option<std::path::PathBuf>,
}

impl ServerTls {
    /// Reads the files; an error names the file that cannot be read.
    pub fn load(&self) -> anyhow::Result<tonic::transport::ServerTlsConfig> {
        use anyhow::Context;
        use tonic::transport::{Certificate, Identity, ServerTlsConfig};
        let read = |p: &std::path::Path| {
            std::fs::read(p).with_context(|| format!("reading TLS file {}", p.display()))
        };
        let mut tls = ServerTlsConfig::new()
            .identity(Identity::from_pem(read(&self.cert)?, read(&self.key)?));
        if let Some(ca) = &self.client_ca {
            tls = tls.client_ca_root(Certificate::from_pem(read(ca)?));
        }
        Ok(tls)
    }
}

/// [`server`], speaking TLS when `tls` is given; a certificate or key that rustls cannot use
/// is an error here, not at the first handshake.
pub fn server_for(tls: Option<&ServerTls>) -> anyhow::Result<tonic::transport::Server> {
    use anyhow::Context;
    let Some(tls) = tls else {
        return Ok(server());
    };
    server()
        .tls_config(tls.load()?)
        .with_context(|| format!("TLS with {} and {}", tls.cert.display(), tls.key.display()))
}

/// Splits a policy into `PolicyChunk` pieces of at most [`POLICY_PIECE_BYTES`], each copied
/// out of the blob only when the iterator reaches it.
pub fn policy_pieces(update: &PolicyUpdate) -> impl Iterator<Item = pb::PolicyChunk> + '_ {
    let blob = &update.blob;
    let count = blob.len().div_ceil(POLICY_PIECE_BYTES).max(1);
    (0..count).map(move |i| pb::PolicyChunk {
        version: update.version,
        index: i as u32,
        count: count as u32,
        total_bytes: blob.len() as u64,
        data: blob[i * POLICY_PIECE_BYTES..((i + 1) * POLICY_PIECE_BYTES).min(blob.len())].to_vec(),
    })
}

/// The `Learner` service over a [`Hub`].
pub struct LearnerService {
    hub: Arc<Hub>,
    uploads: Arc<Semaphore>,
    subscribers: Arc<Semaphore>,
}

impl LearnerService {
    /// The service, ready for `pb::learner_server::LearnerServer::new`.
    pub fn new(hub: Arc<Hub>) -> Self {
        Self {
            hub,
            uploads: Arc::new(Semaphore::new(MAX_UPLOAD_STREAMS)),
            subscribers: Arc::new(Semaphore::new(MAX_SUBSCRIBE_STREAMS)),
        }
    }

    /// The tonic server of this service with fuzzynav's message limits: a message the
    /// server decodes is at most what the run's chunks need
    /// ([`crate::hub::HubConfig::max_message_bytes`]), so an upload stream stalled half-way
    /// through one holds no more.
    pub fn into_server(self) -> pb::learner_server::LearnerServer<Self> {
        let decode = self.hub.config().max_message_bytes();
        pb::learner_server::LearnerServer::new(self)
            .max_decoding_message_size(decode)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

/// A slot of `streams` (of `max` in all), or `RESOURCE_EXHAUSTED` when all are taken.
fn stream_slot(
    streams: &Arc<Semaphore>,
    max: usize,
    what: &str,
) -> Result<tokio::sync::OwnedSemaphorePermit, Status> {
    streams.clone().try_acquire_owned().map_err(|_| {
        Status::resource_exhausted(format!(
            "this learner serves {max} {what} streams at once; retry with backoff"
        ))
    })
}

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterResponse>, Status> {
        match self.hub.register(req.into_inner()) {
            Ok(r) => Ok(Response::new(r)),
            Err(e @ RegisterError::Version { .. }) => {
                Err(Status::failed_precondition(e.to_string()))
            }
            Err(e @ RegisterError::Invalid(_)) => Err(Status::invalid_argument(e.to_string())),
            Err(e @ RegisterError::Busy(_)) => Err(Status::resource_exhausted(e.to_string())),
        }
    }

    type UploadRolloutsStream = BoxStream<pb::ChunkAck>;

    async fn upload_rollouts(
        &self,
        req: Request<Streaming<pb::RolloutChunk>>,
    ) -> Result<Response<Self::UploadRolloutsStream>, Status> {
        let slot = stream_slot(&self.uploads, MAX_UPLOAD_STREAMS, "upload")?;
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel(16);
        let hub = self.hub.clone();
        tokio::spawn(async move {
            let _slot = slot;
            let mut speaks_for = None;
            loop {
                let ack = match inbound.message().await {
                    Ok(Some(chunk))
                        if *speaks_for.get_or_insert(chunk.actor_id) != chunk.actor_id =>
                    {
                        Err(Status::permission_denied(format!(
                            "this stream uploads for actor {}, not {}: open one stream per actor",
                            speaks_for.unwrap_or_default(),
                            chunk.actor_id
                        )))
                    }
                    Ok(Some(chunk)) => Ok(ingest(&hub, chunk).await),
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
        let slot = stream_slot(&self.subscribers, MAX_SUBSCRIBE_STREAMS, "policy")?;
        let mut policy = self.hub.subscribe_policy();
        // One piece in the channel and one in the making: a subscriber that stops reading
        // holds two pieces at most.
        let (tx, rx) = mpsc::channel(1);
        tokio::spawn(async move {
            let _slot = slot;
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
        match self
            .hub
            .heartbeat(req.actor_id, req.learner_session, req.policy_version)
        {
            Ok(policy_version) => Ok(Response::new(pb::HeartbeatResponse { policy_version })),
            Err(e @ (HeartbeatError::OtherLearner(_) | HeartbeatError::NotRegistered(_))) => {
                Err(Status::not_found(e.to_string()))
            }
        }
    }
}

/// Converts one uploaded chunk, hands it to the hub and turns the verdict into its ack.
async fn ingest(hub: &Hub, wire: pb::RolloutChunk) -> pb::ChunkAck {
    let sequence = wire.sequence;
    let verdict = match RolloutChunk::try_from(wire) {
        Ok(chunk) => hub.ingest(chunk, Via::Grpc).await,
        Err(e) => {
            let reason = RejectReason::from(&e);
            hub.refuse(Via::Grpc, reason);
            Err(reason)
        }
    };
    pb::ChunkAck {
        sequence,
        accepted: verdict.is_ok(),
        reject_reason: verdict
            .err()
            .map_or_else(String::new, |r| r.label().to_string()),
        policy_version: hub.policy_version(),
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
        let pieces: Vec<_> = policy_pieces(&update).collect();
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
