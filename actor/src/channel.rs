//! The in-process transport: a bounded queue of chunks to the learner and a "newest policy"
//! slot back. Used by single-process training and by tests; the actor loop cannot tell it
//! from the network transports.

use std::collections::BTreeMap;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use proto::PolicyUpdate;

use crate::{ActorResume, Transport, TransportError};

#[derive(Default)]
struct Slot {
    latest: Option<PolicyUpdate>,
    closed: bool,
}

type Shared = Arc<(Mutex<Slot>, Condvar)>;
type Resumes = Arc<Mutex<BTreeMap<u32, ActorResume>>>;

/// The actor's end.
pub struct InProcess {
    chunks: SyncSender<proto::RolloutChunk>,
    policy: Shared,
    resumes: Resumes,
    seen: Option<u64>,
}

/// The learner's end: receives chunks from any number of actors, publishes policies to all,
/// and keeps each actor's latest resume state.
pub struct LearnerEnd {
    chunks: Receiver<proto::RolloutChunk>,
    sender: SyncSender<proto::RolloutChunk>,
    policy: Shared,
    resumes: Resumes,
}

/// A learner end with a chunk queue of `capacity` (bounded: a full queue makes actors wait).
pub fn in_process(capacity: usize) -> LearnerEnd {
    let (sender, chunks) = sync_channel(capacity.max(1));
    LearnerEnd {
        chunks,
        sender,
        policy: Arc::new((Mutex::new(Slot::default()), Condvar::new())),
        resumes: Resumes::default(),
    }
}

impl LearnerEnd {
    /// A new actor end connected to this learner.
    pub fn connect(&self) -> InProcess {
        InProcess {
            chunks: self.sender.clone(),
            policy: self.policy.clone(),
            resumes: self.resumes.clone(),
            seen: None,
        }
    }

    /// Each actor's state as of the last chunk it sent, by actor id.
    pub fn resume_states(&self) -> BTreeMap<u32, ActorResume> {
        self.resumes.lock().expect("resume states").clone()
    }

    /// Publishes a policy to every actor (replacing any they have not picked up yet).
    pub fn publish(&self, update: PolicyUpdate) {
        let (lock, cvar) = &*self.policy;
        lock.lock().expect("policy slot").latest = Some(update);
        cvar.notify_all();
    }

    /// The next chunk, waiting up to `timeout`; None on timeout or when every actor is gone.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<proto::RolloutChunk> {
        self.chunks.recv_timeout(timeout).ok()
    }

    /// Tells every actor to stop: their next wait or send fails with `Disconnected`.
    pub fn close(&self) {
        let (lock, cvar) = &*self.policy;
        lock.lock().expect("policy slot").closed = true;
        cvar.notify_all();
        // Unblock actors waiting on a full queue.
        while self.chunks.try_recv().is_ok() {}
    }
}

impl Transport for InProcess {
    fn keeps_resume(&self) -> bool {
        true
    }

    fn save_resume(&mut self, state: ActorResume) {
        self.resumes
            .lock()
            .expect("resume states")
            .insert(state.actor_id, state);
    }

    fn send(&mut self, chunk: proto::RolloutChunk) -> Result<(), TransportError> {
        let mut chunk = chunk;
        loop {
            if self.policy.0.lock().expect("policy slot").closed {
                return Err(TransportError::Disconnected);
            }
            match self.chunks.try_send(chunk) {
                Ok(()) => return Ok(()),
                Err(TrySendError::Disconnected(_)) => return Err(TransportError::Disconnected),
                Err(TrySendError::Full(c)) => {
                    chunk = c;
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
        }
    }

    fn try_policy(&mut self) -> Option<PolicyUpdate> {
        let update = {
            let slot = self.policy.0.lock().expect("policy slot");
            slot.latest
                .clone()
                .filter(|p| self.seen.is_none_or(|s| p.version > s))?
        };
        self.seen = Some(update.version);
        Some(update)
    }

    fn wait_policy(&mut self, version: Option<u64>) -> Result<PolicyUpdate, TransportError> {
        let (lock, cvar) = &*self.policy;
        let mut slot = lock.lock().expect("policy slot");
        loop {
            if slot.closed {
                return Err(TransportError::Disconnected);
            }
            if let Some(p) = slot
                .latest
                .as_ref()
                .filter(|p| version.is_none_or(|v| p.version > v))
            {
                self.seen = Some(p.version);
                return Ok(p.clone());
            }
            slot = cvar
                .wait_timeout(slot, Duration::from_millis(50))
                .expect("policy slot")
                .0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    fn update(version: u64) -> PolicyUpdate {
        PolicyUpdate {
            version,
            blob: Arc::new(vec![version as u8]),
        }
    }

    #[test]
    fn actors_see_only_policies_newer_than_the_last_they_took() {
        let end = in_process(2);
        let mut actor = end.connect();
        assert_eq!(actor.try_policy(), None);
        end.publish(update(1));
        assert_eq!(actor.try_policy(), Some(update(1)));
        assert_eq!(actor.try_policy(), None, "already taken");
        end.publish(update(2));
        assert_eq!(actor.wait_policy(Some(1)).unwrap(), update(2));
    }

    #[test]
    fn a_closed_learner_disconnects_waiting_and_sending_actors() {
        let end = in_process(1);
        let mut actor = end.connect();
        let waiter = {
            let mut other = end.connect();
            std::thread::spawn(move || other.wait_policy(None))
        };
        end.close();
        assert_eq!(waiter.join().unwrap(), Err(TransportError::Disconnected));
        let chunk = proto::RolloutChunk {
            format_version: proto::FORMAT_VERSION,
            actor_id: 0,
            sequence: 0,
            policy_version: 0,
            learner_session: 0,
            num_envs: 0,
            horizon: 0,
            obs_dim: 0,
            action_dim: 0,
            observations: vec![],
            actions: vec![],
            log_probs: vec![],
            rewards: vec![],
            terminated: vec![],
            truncated: vec![],
            truncation_index: vec![],
            truncation_observations: vec![],
            last_observations: vec![],
            episodes: vec![],
        };
        assert_eq!(actor.send(chunk), Err(TransportError::Disconnected));
    }
}
