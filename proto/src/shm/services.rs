//! The iceoryx2 services of a run, as both sides open them: the service flavour, the
//! limits both sides size their ports by, nodes under the run's namespace, the cleanup of
//! what crashed processes leave behind, and publishing a frame straight into a loaned
//! sample.
//!
//! Rollouts flow actor → learner on a publish-subscribe service whose subscriber holds at
//! most [`ROLLOUT_BUFFER`] chunks per actor: when the learner falls behind, an actor's
//! publish waits ([`SEND_PATIENCE`] at most), so memory stays bounded and the learner pushes
//! back. Policies flow learner → actors on a service with history 1, so an actor that joins
//! late gets the newest blob first. Each direction pairs the data with an event service so
//! the receiver sleeps until something arrives.

use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

use super::frame::{
    ShmNames, file_prefix, policy_frame_len, rollout_frame_len, write_policy, write_rollout,
};
use crate::RolloutChunk;

/// The iceoryx2 service flavour: its ports are `Send`, so they may live in the actor's thread
/// and in the learner's ingest thread.
pub type Svc = ipc_threadsafe::Service;

/// Most actors (publishers of rollouts, subscribers of policies) one run's services admit.
pub const MAX_ACTORS: usize = 64;

/// Rollout chunks buffered per actor on the learner's side.
pub const ROLLOUT_BUFFER: usize = 4;

/// How long an actor's publish waits for room in the learner's buffer before it gives up on
/// that chunk (the learner is gone or stuck).
pub const SEND_PATIENCE: Duration = Duration::from_secs(10);

/// Policy samples the learner preallocates: the worst case iceoryx2 would reserve is one per
/// subscriber buffer slot, which for the `paper` preset (≈ 100 MB a blob) and
/// [`MAX_ACTORS`] subscribers would be gigabytes of /dev/shm; subscribers drain at once, so
/// a few suffice.
pub const POLICY_SAMPLES: usize = 4;

/// Why shared memory could not be used.
#[derive(Debug, thiserror::Error)]
#[error("shared memory ({what}): {detail}")]
pub struct ShmError {
    what: &'static str,
    detail: String,
}

impl ShmError {
    /// An error of `what`, described by `detail`.
    pub fn new(what: &'static str, detail: impl Into<String>) -> Self {
        Self {
            what,
            detail: detail.into(),
        }
    }

    /// An error of `what`, described by iceoryx2's debug output of `e`.
    pub fn from_debug(what: &'static str, e: impl std::fmt::Debug) -> Self {
        Self {
            what,
            detail: format!("{e:?}"),
        }
    }
}

/// The iceoryx2 config of a run: every file it creates carries the run's prefix
/// ([`file_prefix`]).
pub fn config(namespace: &str) -> Result<Config, ShmError> {
    let mut config = Config::default();
    config.global.prefix = FileName::new(file_prefix(namespace).as_bytes())
        .map_err(|e| ShmError::from_debug("namespace", e))?;
    Ok(config)
}

/// A node of the run `namespace` (iceoryx2 leaves signals to us).
pub fn node(namespace: &str, name: &str) -> Result<Node<Svc>, ShmError> {
    let config = config(namespace)?;
    let name = NodeName::new(name).map_err(|e| ShmError::from_debug("node name", e))?;
    NodeBuilder::new()
        .config(&config)
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| ShmError::from_debug("node", e))
}

/// Removes what crashed processes of the run `namespace` left behind; returns how many dead
/// nodes were cleaned up.
pub fn cleanup_dead_nodes(namespace: &str) -> Result<usize, ShmError> {
    let config = config(namespace)?;
    let mut dead = Vec::new();
    Node::<Svc>::list(&config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ShmError::from_debug("listing nodes", e))?;
    let mut cleaned = 0;
    for view in dead {
        if view.try_remove_stale_resources().is_ok() {
            cleaned += 1;
        }
    }
    Ok(cleaned)
}

/// Removes the run's last file (iceoryx2's per-domain node counter, which outlives every
/// node) once no live node of `namespace` is left; returns the live nodes (0: all gone).
pub fn remove_namespace_if_unused(namespace: &str) -> Result<usize, ShmError> {
    cleanup_dead_nodes(namespace)?;
    let config = config(namespace)?;
    let mut alive = 0;
    Node::<Svc>::list(&config, |state| {
        if !matches!(state, NodeState::Dead(_)) {
            alive += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ShmError::from_debug("listing nodes", e))?;
    if alive > 0 {
        return Ok(alive);
    }
    // SAFETY: the namespace is this run's alone and no node of it is alive; an actor that
    // registers later is told a new namespace by its next learner.
    unsafe { iceoryx2::testing::remove_global_mgmt_segment::<Svc>(&config) }
        .map_err(|e| ShmError::from_debug("removing the node counter", e))?;
    Ok(0)
}

fn service_name(name: &str) -> Result<ServiceName, ShmError> {
    ServiceName::new(name).map_err(|e| ShmError::from_debug("service name", e))
}

/// `open_or_create` can fail for a moment while another process creates or cleans up the
/// same service: retry briefly.
fn retry<T, E: std::fmt::Debug>(
    what: &'static str,
    mut f: impl FnMut() -> Result<T, E>,
) -> Result<T, ShmError> {
    let deadline = Instant::now() + Duration::from_secs(2);
    loop {
        match f() {
            Ok(v) => return Ok(v),
            Err(e) if Instant::now() >= deadline => return Err(ShmError::from_debug(what, e)),
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    }
}

/// The four services of a run, opened (or created) with the settings both sides share.
pub struct Services {
    /// Rollouts, actor → learner.
    pub rollouts: publish_subscribe::PortFactory<Svc, [u8], ()>,
    /// "A rollout is waiting."
    pub rollouts_ready: event::PortFactory<Svc>,
    /// Policies, learner → actors.
    pub policy: publish_subscribe::PortFactory<Svc, [u8], ()>,
    /// "A policy is waiting."
    pub policy_ready: event::PortFactory<Svc>,
}

impl Services {
    /// Opens the services of `names` on `node`.
    pub fn open(node: &Node<Svc>, names: &ShmNames) -> Result<Self, ShmError> {
        let nodes = 2 * MAX_ACTORS + 4;
        let rollouts = retry("rollout service", || {
            node.service_builder(&service_name(&names.rollouts)?)
                .publish_subscribe::<[u8]>()
                .max_publishers(MAX_ACTORS)
                .max_subscribers(2)
                .max_nodes(nodes)
                .history_size(0)
                .subscriber_max_buffer_size(ROLLOUT_BUFFER)
                .enable_safe_overflow(false)
                .open_or_create()
                .map_err(|e| ShmError::from_debug("rollout service", e))
        })?;
        let policy = retry("policy service", || {
            node.service_builder(&service_name(&names.policy)?)
                .publish_subscribe::<[u8]>()
                .max_publishers(2)
                .max_subscribers(MAX_ACTORS)
                .max_nodes(nodes)
                .history_size(1)
                .subscriber_max_buffer_size(1)
                .enable_safe_overflow(true)
                .open_or_create()
                .map_err(|e| ShmError::from_debug("policy service", e))
        })?;
        let event = |name: &str, what: &'static str| {
            retry(what, || {
                node.service_builder(&service_name(name)?)
                    .event()
                    .max_notifiers(MAX_ACTORS + 2)
                    .max_listeners(MAX_ACTORS + 2)
                    .max_nodes(nodes)
                    .open_or_create()
                    .map_err(|e| ShmError::from_debug(what, e))
            })
        };
        Ok(Self {
            rollouts,
            rollouts_ready: event(&names.rollouts_ready, "rollout event")?,
            policy,
            policy_ready: event(&names.policy_ready, "policy event")?,
        })
    }
}

/// Loans a `len`-byte sample, lets `write` fill it and sends it; returns how many
/// subscribers received it.
fn publish_with(
    publisher: &Publisher<Svc, [u8], ()>,
    len: usize,
    write: impl FnOnce(&mut [u8]),
) -> Result<usize, ShmError> {
    let mut sample = publisher
        .loan_slice_uninit(len)
        .map_err(|e| ShmError::from_debug("loan", e))?;
    back_with_memory(sample.payload_mut())?;
    let mut sample = sample.write_from_fn(|_| 0u8);
    write(sample.payload_mut());
    sample.send().map_err(|e| ShmError::from_debug("send", e))
}

/// Has the kernel back every page of `sample` before it is first written. A segment grows
/// as a sparse file of /dev/shm; when the tmpfs is full, the first write to a page of it
/// raises SIGBUS and kills the process. Faulting the pages in with `MADV_POPULATE_WRITE`
/// (Linux 5.14) turns that into this error, and the caller tries again later.
#[cfg(target_os = "linux")]
fn back_with_memory(sample: &mut [std::mem::MaybeUninit<u8>]) -> Result<(), ShmError> {
    if sample.is_empty() {
        return Ok(());
    }
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(1) as usize;
    let start = sample.as_mut_ptr() as usize;
    let first_page = start - start % page;
    let len = start + sample.len() - first_page;
    // SAFETY: the range covers the pages of the loaned sample, which stay mapped (shared,
    // writable) while the sample lives; MADV_POPULATE_WRITE faults them in and writes
    // nothing, so a neighbouring sample that shares a page with this one is not changed.
    let rc = unsafe {
        libc::madvise(
            first_page as *mut libc::c_void,
            len,
            libc::MADV_POPULATE_WRITE,
        )
    };
    if rc == 0 {
        return Ok(());
    }
    let err = std::io::Error::last_os_error();
    if err.raw_os_error() == Some(libc::EINVAL) {
        // A kernel without MADV_POPULATE_WRITE: the write itself is the only check left.
        return Ok(());
    }
    // The pages populated before it ran out stay in the tmpfs, where every other process
    // (the actors first) needs them: give back those that only this sample uses.
    let inner = start.div_ceil(page) * page;
    let end = (start + sample.len()) / page * page;
    if end > inner {
        // SAFETY: whole pages inside the loaned sample, whose content is dropped unsent;
        // MADV_REMOVE frees their tmpfs backing and they read as zeros afterwards.
        unsafe { libc::madvise(inner as *mut libc::c_void, end - inner, libc::MADV_REMOVE) };
    }
    Err(ShmError::new(
        "loan",
        format!(
            "/dev/shm is full: no memory for a {}-byte sample ({err})",
            sample.len()
        ),
    ))
}

#[cfg(not(target_os = "linux"))]
fn back_with_memory(_sample: &mut [std::mem::MaybeUninit<u8>]) -> Result<(), ShmError> {
    Ok(())
}

/// Publishes a policy frame (version and blob), written straight into the loaned sample;
/// returns how many subscribers received it (0 is fine: history keeps it for late joiners).
pub fn publish_policy(
    publisher: &Publisher<Svc, [u8], ()>,
    version: u64,
    blob: &[u8],
) -> Result<usize, ShmError> {
    publish_with(publisher, policy_frame_len(blob.len()), |out| {
        write_policy(version, blob, out)
    })
}

/// Publishes `chunk` in the rollout layout of [`proto::shm`], written straight into the
/// loaned sample; an error when no learner received it.
pub fn publish_rollout(
    publisher: &Publisher<Svc, [u8], ()>,
    chunk: &RolloutChunk,
) -> Result<usize, ShmError> {
    let recipients = publish_with(publisher, rollout_frame_len(chunk), |out| {
        write_rollout(chunk, out)
    })?;
    if recipients == 0 {
        // Without a connected learner the sample is gone: say so, so the caller retries.
        return Err(ShmError::from_debug(
            "send",
            "no learner received the chunk",
        ));
    }
    Ok(recipients)
}
