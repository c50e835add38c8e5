//! The connections a gRPC server accepts, bounded so that no client can exhaust it below the
//! level of calls: at most [`MAX_CONNECTIONS`] open at once (a connection beyond is closed as
//! soon as it is accepted), and a connection whose peer has not started speaking — the
//! HTTP/2 preface and a first frame header, or a TLS ClientHello — within
//! [`GREETING_DEADLINE`] of its accept is closed. Once a peer has spoken, HTTP/2 keepalive
//! pings ([`crate::grpc::server`]) close it when it vanishes. Accept errors (a full file
//! table, `EMFILE`) are waited out instead of ending the server.
//!
//! Every closed connection is counted in `fuzzynav_grpc_connections_closed_total{reason}`
//! (`over_limit`, `silent`); `fuzzynav_grpc_connections` is the number open.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll, ready};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::Sleep;
use tokio_stream::Stream;
use tonic::transport::server::{Connected, TcpConnectInfo};
use tracing::{debug, warn};

use proto::KEEPALIVE_INTERVAL;

/// Connections one server keeps open at once. An actor needs one, a policy client one; a
/// thousand idle HTTP/2 connections hold a few tens of MB.
pub const MAX_CONNECTIONS: usize = 1024;

/// Time a new connection has to send its first [`GREETING_BYTES`].
pub const GREETING_DEADLINE: Duration = Duration::from_secs(10);

/// The HTTP/2 client preface (24 bytes) and a frame header (9): what every well-behaved
/// client sends at once — tonic's channels do when they connect, before any call.
pub const GREETING_BYTES: usize = 33;

/// Wait after a failed accept (a full file table) before the next.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(50);

/// How many connections a server accepts at once and how long a new one may stay silent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Connections open at once.
    pub max_connections: usize,
    /// Time to the first [`GREETING_BYTES`] of a new connection.
    pub greeting_deadline: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_connections: MAX_CONNECTIONS,
            greeting_deadline: GREETING_DEADLINE,
        }
    }
}

/// The accepted connections of `listener` under `limits`, with `TCP_NODELAY` and TCP
/// keepalive set: what `serve_with_incoming` takes. It never yields an error.
pub fn accept(listener: TcpListener, limits: Limits) -> Incoming {
    Incoming {
        listener,
        permits: Arc::new(Semaphore::new(limits.max_connections)),
        deadline: limits.greeting_deadline,
        backoff: None,
    }
}

/// See [`accept`].
pub struct Incoming {
    listener: TcpListener,
    permits: Arc<Semaphore>,
    deadline: Duration,
    backoff: Option<Pin<Box<Sleep>>>,
}

impl Stream for Incoming {
    type Item = io::Result<Guarded>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        loop {
            if let Some(wait) = &mut self.backoff {
                ready!(wait.as_mut().poll(cx));
                self.backoff = None;
            }
            match ready!(self.listener.poll_accept(cx)) {
                Ok((tcp, peer)) => match self.permits.clone().try_acquire_owned() {
                    Ok(permit) => {
                        return Poll::Ready(Some(Ok(Guarded::new(tcp, permit, self.deadline))));
                    }
                    Err(_) => {
                        closed("over_limit");
                        debug!(%peer, "connection refused: the server holds its maximum");
                    }
                },
                Err(e) => {
                    warn!(error = %e, "accepting a connection; trying again shortly");
                    self.backoff = Some(Box::pin(tokio::time::sleep(ACCEPT_BACKOFF)));
                }
            }
        }
    }
}

fn closed(reason: &'static str) {
    metrics::counter!(proto::metrics::GRPC_CONNECTIONS_CLOSED, "reason" => reason).increment(1);
}

/// One accepted connection: its slot among the server's connections, and, until its peer
/// has spoken, the deadline by which it must.
pub struct Guarded {
    tcp: TcpStream,
    _slot: OwnedSemaphorePermit,
    greeting: Option<Pin<Box<Sleep>>>,
    heard: usize,
}

impl Guarded {
    fn new(tcp: TcpStream, slot: OwnedSemaphorePermit, deadline: Duration) -> Self {
        // Without TCP_NODELAY a response written in pieces (headers, data, trailers) waits
        // for the client's delayed ACK: 40 ms per `ActBatch` answer on loopback, measured by
        // `learner bench-policy`.
        if let Err(e) = tcp.set_nodelay(true) {
            debug!(error = %e, "setting TCP_NODELAY");
        }
        let keepalive = socket2::TcpKeepalive::new().with_time(KEEPALIVE_INTERVAL);
        if let Err(e) = socket2::SockRef::from(&tcp).set_tcp_keepalive(&keepalive) {
            debug!(error = %e, "setting TCP keepalive");
        }
        metrics::gauge!(proto::metrics::GRPC_CONNECTIONS).increment(1.0);
        Self {
            tcp,
            _slot: slot,
            greeting: Some(Box::pin(tokio::time::sleep(deadline))),
            heard: 0,
        }
    }
}

impl Drop for Guarded {
    fn drop(&mut self) {
        metrics::gauge!(proto::metrics::GRPC_CONNECTIONS).decrement(1.0);
    }
}

impl Connected for Guarded {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.tcp.connect_info()
    }
}

impl AsyncRead for Guarded {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        match Pin::new(&mut self.tcp).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if self.greeting.is_some() {
                    self.heard += buf.filled().len() - before;
                    if self.heard >= GREETING_BYTES {
                        self.greeting = None;
                    }
                }
                Poll::Ready(Ok(()))
            }
            Poll::Pending => {
                let late = self
                    .greeting
                    .as_mut()
                    .is_some_and(|deadline| deadline.as_mut().poll(cx).is_ready());
                if !late {
                    return Poll::Pending;
                }
                closed("silent");
                Poll::Ready(Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "the peer did not start speaking in time",
                )))
            }
            other => other,
        }
    }
}

impl AsyncWrite for Guarded {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.tcp).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.tcp).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.tcp.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.tcp).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.tcp).poll_shutdown(cx)
    }
}
