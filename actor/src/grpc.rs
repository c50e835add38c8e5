//! The actor's side over gRPC: chunks on the `UploadRollouts` stream, policies from
//! `SubscribePolicy`, both carried by a [`Remote`] session that reconnects by itself.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use proto::pb;

use crate::remote::{PolicySource, Remote, RemoteConfig};
use proto::PolicyUpdate;

use crate::{Transport, TransportError};

/// The gRPC transport.
pub struct GrpcTransport {
    remote: Remote,
    /// The policy handed to the actor loop last: where it came from and its version.
    seen: Option<(PolicySource, u64)>,
    sent_session: u64,
    /// The learner process whose policy collected the last chunk sent.
    sent_for: Option<u64>,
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
            sent_for: None,
        })
    }

    /// The session.
    pub fn remote(&self) -> &Remote {
        &self.remote
    }
}

impl Transport for GrpcTransport {
    fn send(&mut self, mut chunk: proto::RolloutChunk) -> Result<(), TransportError> {
        let reg = self.remote.registration()?;
        self.sent_session = reg.session;
        // The chunk was collected with the policy handed out last.
        let collected_for = self.seen.map(|(source, _)| source.learner_session);
        self.sent_for = collected_for;
        chunk.learner_session = collected_for.unwrap_or(0);
        self.remote
            .send(pb::RolloutChunk::from(chunk), collected_for)
    }

    fn try_policy(&mut self) -> Option<PolicyUpdate> {
        let (source, update) = self.remote.newest_policy()?;
        if self.seen == Some((source, update.version)) {
            return None;
        }
        self.seen = Some((source, update.version));
        Some(update)
    }

    fn wait_policy(&mut self, version: Option<u64>) -> Result<PolicyUpdate, TransportError> {
        let (sent, sent_for) = (self.sent_session, self.sent_for);
        // A policy of another session, or of another learner process than the one whose
        // policy collected the last chunk, counts as new whatever its version: a restarted
        // learner may count from 0 again, and that chunk never reached it.
        let (source, update) = self.remote.wait_policy(|source, p| {
            version.is_none_or(|v| p.version > v)
                || (sent != 0 && source.session != sent)
                || sent_for.is_some_and(|l| l != source.learner_session)
        })?;
        self.seen = Some((source, update.version));
        Ok(update)
    }
}
