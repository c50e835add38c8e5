//! The actor's side over gRPC: chunks on the `UploadRollouts` stream, policies from
//! `SubscribePolicy`, both carried by a [`Remote`] session that reconnects by itself.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use proto::pb;

use crate::remote::{Remote, RemoteConfig};
use proto::PolicyUpdate;

use crate::{Transport, TransportError};

/// The gRPC transport.
pub struct GrpcTransport {
    remote: Remote,
    seen: Option<(u64, u64)>,
    sent_session: u64,
}

impl GrpcTransport {
    /// Starts the session with the learner at `cfg.endpoint`.
    pub fn connect(mut cfg: RemoteConfig, stopped: Arc<AtomicBool>) -> std::io::Result<Self> {
        cfg.upload = true;
        cfg.subscribe = true;
        Ok(Self {
            remote: Remote::start(cfg, stopped)?,
            seen: None,
            sent_session: 0,
        })
    }

    /// The session.
    pub fn remote(&self) -> &Remote {
        &self.remote
    }
}

impl Transport for GrpcTransport {
    fn send(&mut self, chunk: proto::RolloutChunk) -> Result<(), TransportError> {
        let reg = self.remote.registration()?;
        self.sent_session = reg.session;
        self.remote.send(pb::RolloutChunk::from(chunk))
    }

    fn try_policy(&mut self) -> Option<PolicyUpdate> {
        let (session, update) = self.remote.newest_policy()?;
        if self.seen == Some((session, update.version)) {
            return None;
        }
        self.seen = Some((session, update.version));
        Some(update)
    }

    fn wait_policy(&mut self, version: Option<u64>) -> Result<PolicyUpdate, TransportError> {
        let sent = self.sent_session;
        // A policy of another learner session counts as new whatever its version: a
        // restarted learner may count from 0 again.
        let (session, update) = self.remote.wait_policy(|session, p| {
            version.is_none_or(|v| p.version > v) || (sent != 0 && session != sent)
        })?;
        self.seen = Some((session, update.version));
        Ok(update)
    }
}
