//! The learner's one ingest path. Every rollout chunk — from gRPC, from shared memory or
//! from an actor thread in the learner's process — is admitted here: validated once, counted
//! once, and then queued for the trainer (or handed to it, in process). The transports'
//! adapters only convert (`grpc`, `shm`).
//!
//! Admission, in order ([`Hub::admit`]): the contract's structural checks
//! ([`RolloutChunk::validate`]: version, shapes, finite numbers, flags, episode reports that
//! match the steps that ended episodes); this run's dimensions; plausible values (every state
//! within [`sim_core::WorldConfig::state_bounds`], every reward within
//! [`sim_core::RewardModel::step_bound`]); a registered actor; a policy version not from the
//! future and not more than `max_policy_lag` behind. A chunk that waits for the update may
//! go stale on the way: the trainer asks again when it uses it ([`Hub::fresh_for_update`]).
//! Each refusal is a typed [`RejectReason`] whose label names it in acks, logs and the
//! rejects counter.
//!
//! The hub also registers actors (remote ones over gRPC, in-process ones directly), hands
//! out their ids, forgets those gone silent, and holds the newest policy for gRPC
//! subscribers.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use thiserror::Error;
use tokio::sync::{mpsc, watch};

use proto::metrics as names;
use proto::{ChunkError, FORMAT_VERSION, PolicyUpdate, RolloutChunk, pb};
use sim_core::{ACTION_DIM, ConfigError, RewardModel, STATE_DIM, SimConfig};

/// An actor not heard from (chunk or heartbeat) for this long counts as gone.
pub const ACTOR_SILENCE: Duration = Duration::from_secs(10);

/// Longest actor name (bytes): a fully qualified host name plus a process id fits.
pub const MAX_ACTOR_NAME: usize = 255;

/// Remote actors registered at once; more are refused until some fall silent.
pub const MAX_REMOTE_ACTORS: usize = 1024;

/// Registrations the hub takes per second, on average, and in a burst (a whole cluster
/// re-registering after a learner restart): a flood is refused, not stored.
pub const REGISTRATIONS_PER_SECOND: f64 = 20.0;
/// See [`REGISTRATIONS_PER_SECOND`].
pub const REGISTRATION_BURST: f64 = 128.0;

/// How a chunk reached the hub.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Via {
    /// A remote (or local) actor's gRPC stream.
    Grpc,
    /// iceoryx2 shared memory from an actor process on this host.
    Shm,
    /// An actor thread in the learner's process.
    InProcess,
}

impl Via {
    /// Every transport, in label order.
    pub const ALL: [Via; 3] = [Via::Grpc, Via::Shm, Via::InProcess];

    /// The transport's label in metrics and registrations.
    pub fn label(self) -> &'static str {
        match self {
            Via::Grpc => "grpc",
            Via::Shm => "shm",
            Via::InProcess => "inproc",
        }
    }
}

/// Why a chunk was refused or dropped.
#[derive(Clone, Copy, Debug, Error, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum RejectReason {
    /// Another format version of the contract.
    #[error("another format version")]
    Version,
    /// Bytes that do not decode into a chunk (a bad frame).
    #[error("not a decodable chunk")]
    Malformed,
    /// Lengths that disagree with the declared shape, or dimensions not this run's.
    #[error("lengths or dimensions wrong")]
    Shape,
    /// A NaN or infinity.
    #[error("a non-finite value")]
    NonFinite,
    /// A flag not 0 or 1, or truncation indices that disagree with the flags.
    #[error("bad flags")]
    Flag,
    /// Episode reports that disagree with the steps that ended episodes, or malformed.
    #[error("episode reports that do not match the chunk")]
    Episodes,
    /// A state or reward this run's world cannot produce.
    #[error("a value outside what the world can produce")]
    Implausible,
    /// From an actor that is not registered (or was forgotten).
    #[error("from an unregistered actor")]
    UnknownActor,
    /// A chunk this actor already sent (resent after a broken connection lost its ack).
    #[error("a chunk already taken")]
    Duplicate,
    /// Collected with a policy of another learner process (its `learner_session`): after a
    /// restart the same version names another policy.
    #[error("collected with another learner process's policy")]
    AnotherLearner,
    /// Collected with a policy version the learner has not published.
    #[error("from a policy version not yet published")]
    FutureVersion,
    /// Collected with a policy more than `max_policy_lag` versions old.
    #[error("collected with a policy too old")]
    Stale,
    /// The learner no longer takes chunks.
    #[error("the learner has stopped")]
    LearnerStopped,
}

impl RejectReason {
    /// Every reason, in label order of the rejects counter.
    pub const ALL: [RejectReason; 13] = [
        RejectReason::Version,
        RejectReason::Malformed,
        RejectReason::Shape,
        RejectReason::NonFinite,
        RejectReason::Flag,
        RejectReason::Episodes,
        RejectReason::Implausible,
        RejectReason::UnknownActor,
        RejectReason::Duplicate,
        RejectReason::AnotherLearner,
        RejectReason::FutureVersion,
        RejectReason::Stale,
        RejectReason::LearnerStopped,
    ];

    /// The label in acks (`reject_reason`), logs and the rejects counter.
    pub fn label(self) -> &'static str {
        match self {
            RejectReason::Version => "version",
            RejectReason::Malformed => "malformed",
            RejectReason::Shape => "shape",
            RejectReason::NonFinite => "non_finite",
            RejectReason::Flag => "flag",
            RejectReason::Episodes => "episodes",
            RejectReason::Implausible => "implausible",
            RejectReason::UnknownActor => "unknown_actor",
            RejectReason::Duplicate => "duplicate",
            RejectReason::AnotherLearner => "another_learner",
            RejectReason::FutureVersion => "future_version",
            RejectReason::Stale => "stale",
            RejectReason::LearnerStopped => "learner_stopped",
        }
    }
}

impl From<&ChunkError> for RejectReason {
    fn from(e: &ChunkError) -> Self {
        match e {
            ChunkError::Version(_) => RejectReason::Version,
            ChunkError::Shape(_) => RejectReason::Shape,
            ChunkError::NonFinite(_) => RejectReason::NonFinite,
            ChunkError::Flag(_) => RejectReason::Flag,
            ChunkError::Episodes(_) => RejectReason::Episodes,
        }
    }
}

impl From<&proto::shm::FrameError> for RejectReason {
    fn from(e: &proto::shm::FrameError) -> Self {
        match e {
            proto::shm::FrameError::Version(_) => RejectReason::Version,
            proto::shm::FrameError::Chunk(c) => c.into(),
            _ => RejectReason::Malformed,
        }
    }
}

/// The values a chunk of this run can hold.
#[derive(Clone, Debug, PartialEq)]
pub struct Limits {
    /// [min, max] of each state value.
    pub state: Vec<[f32; 2]>,
    /// The largest |reward| of one step.
    pub reward: f32,
}

impl Limits {
    /// The limits of the world and reward of `sim`.
    pub fn of(sim: &SimConfig) -> Result<Self, ConfigError> {
        let rewards = RewardModel::new(sim.reward.clone())?;
        Ok(Self {
            state: sim.world.state_bounds().to_vec(),
            reward: rewards.step_bound(&sim.world),
        })
    }

    fn states_fit(&self, states: &[f32]) -> bool {
        states
            .chunks_exact(self.state.len())
            .all(|s| s.iter().zip(&self.state).all(|(x, b)| within(*x, *b)))
    }

    fn check(&self, chunk: &RolloutChunk) -> Result<(), RejectReason> {
        let rewards_fit = chunk
            .rewards
            .iter()
            .all(|r| within(*r, [-self.reward, self.reward]));
        let states_fit = self.states_fit(&chunk.observations)
            && self.states_fit(&chunk.truncation_observations)
            && self.states_fit(&chunk.last_observations);
        if rewards_fit && states_fit {
            Ok(())
        } else {
            Err(RejectReason::Implausible)
        }
    }
}

/// `x` in [lo, hi], give or take f32 rounding (a thousandth of the range).
fn within(x: f32, [lo, hi]: [f32; 2]) -> bool {
    let slack = 1e-3 * (hi - lo).max(1.0);
    x >= lo - slack && x <= hi + slack
}

/// What a hub admits and tells registering actors.
#[derive(Clone, Debug)]
pub struct HubConfig {
    /// Ids handed to registering actors start here (in-process or local actors use those
    /// below).
    pub first_remote_id: u32,
    /// Chunks collected with a policy more than this many versions old are dropped.
    pub max_policy_lag: u64,
    /// The run's config, as registering actors get it.
    pub run_config_toml: String,
    /// The values a chunk may hold.
    pub limits: Limits,
    /// In a synchronous run (`max_policy_lag` 0), the transitions of every chunk
    /// (`envs_per_actor × horizon`): an actor collects one chunk per policy and waits, so a
    /// smaller chunk would leave the learner waiting for a batch that never fills.
    pub synchronous_chunk: Option<u64>,
}

/// An upper bound on one transition's share of an encoded chunk (bytes): its observation,
/// action, log-probability, reward and flags (62), a truncation's index and final
/// observation (48), the last observation of its environment (44) and an episode report
/// (≤ 80), with protobuf's tags — about 260, doubled.
pub const BYTES_PER_TRANSITION: usize = 512;

impl HubConfig {
    /// The largest rollout message this run needs (bytes), which is what an upload stream
    /// stalled half-way through a message can hold: in a synchronous run, whose chunks all
    /// hold `synchronous_chunk` transitions, [`BYTES_PER_TRANSITION`] each (at least 1 MiB);
    /// otherwise, where actors may send chunks of any size, [`crate::grpc::MAX_MESSAGE_BYTES`].
    pub fn max_message_bytes(&self) -> usize {
        let max = crate::grpc::MAX_MESSAGE_BYTES;
        self.synchronous_chunk.map_or(max, |t| {
            (t as usize)
                .saturating_mul(BYTES_PER_TRANSITION)
                .clamp(1 << 20, max)
        })
    }

    /// The hub of a training run of `cfg`.
    pub fn for_run(cfg: &crate::TrainConfig, first_remote_id: u32) -> anyhow::Result<Self> {
        Ok(Self {
            first_remote_id,
            max_policy_lag: cfg.max_policy_lag,
            run_config_toml: toml::to_string(cfg)?,
            limits: Limits::of(&cfg.sim)?,
            synchronous_chunk: (cfg.max_policy_lag == 0)
                .then(|| (cfg.envs_per_actor * cfg.horizon) as u64),
        })
    }
}

/// What the hub knows about one actor.
#[derive(Clone, Debug)]
pub struct ActorEntry {
    /// Name it registered with.
    pub name: String,
    /// Its environment config (none for in-process actors, which run the learner's).
    pub env: Option<pb::EnvConfig>,
    /// How its rollouts travel.
    pub via: Via,
    /// When it was last heard from.
    pub last_seen: Instant,
    /// Policy version it last reported.
    pub policy_version: u64,
    /// Sequence number of the last chunk taken from it: an actor resends the chunks whose
    /// acks a broken connection lost, and one that did arrive must not be trained on twice.
    pub last_sequence: Option<u64>,
}

/// Why an actor could not register.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum RegisterError {
    /// It speaks another format version.
    #[error("actor speaks format version {actor}, this learner {FORMAT_VERSION}")]
    Version {
        /// The actor's version.
        actor: u32,
    },
    /// Its request is not valid.
    #[error("register: {0}")]
    Invalid(String),
    /// The hub takes no more actors or registrations now; retry with backoff.
    #[error("register: {0}; retry with backoff")]
    Busy(String),
}

/// Why a heartbeat was refused: the actor must register again.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum HeartbeatError {
    /// It registered with another learner (one before a restart).
    #[error("actor {0} registered with another learner; register again")]
    OtherLearner(u32),
    /// It is not registered (or was forgotten).
    #[error("actor {0} is not registered")]
    NotRegistered(u32),
}

struct HubState {
    /// The id the next new actor gets (u64: past `u32::MAX` ids have run out).
    next_id: u64,
    actors: BTreeMap<u32, ActorEntry>,
    rejected: BTreeMap<RejectReason, u64>,
    accepted: u64,
    registrations: TokenBucket,
}

/// A token bucket: `rate` tokens a second, at most `burst` saved.
struct TokenBucket {
    tokens: f64,
    at: Instant,
}

impl TokenBucket {
    fn full() -> Self {
        Self {
            tokens: REGISTRATION_BURST,
            at: Instant::now(),
        }
    }

    /// Takes a token if there is one.
    fn take(&mut self) -> bool {
        let now = Instant::now();
        let refill = (now - self.at).as_secs_f64() * REGISTRATIONS_PER_SECOND;
        self.tokens = (self.tokens + refill).min(REGISTRATION_BURST);
        self.at = now;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// The ingest hub: registrations, admission, counts, the queue to the trainer and the
/// newest policy.
pub struct Hub {
    cfg: HubConfig,
    state: Mutex<HubState>,
    chunks: Option<mpsc::Sender<RolloutChunk>>,
    policy: watch::Sender<Option<PolicyUpdate>>,
    shm_namespace: Mutex<String>,
    session: u64,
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
    /// A hub without a queue: its caller takes admitted chunks itself (in-process actors).
    pub fn new(cfg: HubConfig) -> Arc<Self> {
        Arc::new(Self::build(cfg, None))
    }

    /// A hub that queues at most `queue` admitted chunks for the trainer; returns it and the
    /// trainer's end of the queue.
    pub fn with_queue(cfg: HubConfig, queue: usize) -> (Arc<Self>, mpsc::Receiver<RolloutChunk>) {
        let (tx, rx) = mpsc::channel(queue.max(1));
        (Arc::new(Self::build(cfg, Some(tx))), rx)
    }

    fn build(cfg: HubConfig, chunks: Option<mpsc::Sender<RolloutChunk>>) -> Self {
        Self {
            state: Mutex::new(HubState {
                next_id: cfg.first_remote_id.into(),
                actors: BTreeMap::new(),
                rejected: BTreeMap::new(),
                accepted: 0,
                registrations: TokenBucket::full(),
            }),
            cfg,
            chunks,
            policy: watch::channel(None).0,
            shm_namespace: Mutex::default(),
            session: random_session(),
        }
    }

    /// The run's limits and settings.
    pub fn config(&self) -> &HubConfig {
        &self.cfg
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

    /// Forgets actors (but not in-process ones) not heard from for `silence` and updates
    /// the gauges of connected actors and of the furthest behind; returns the ids forgotten.
    pub fn expire(&self, silence: Duration) -> Vec<u32> {
        let mut s = self.state.lock().expect("hub");
        let gone: Vec<u32> = s
            .actors
            .iter()
            .filter(|(_, a)| a.via != Via::InProcess && a.last_seen.elapsed() > silence)
            .map(|(id, _)| *id)
            .collect();
        for id in &gone {
            s.actors.remove(id);
        }
        let newest = self.policy_version();
        for via in Via::ALL {
            let actors = s.actors.values().filter(|a| a.via == via);
            let n = actors.clone().count();
            let lag = actors
                .map(|a| newest.saturating_sub(a.policy_version))
                .max()
                .unwrap_or(0);
            metrics::gauge!(names::ACTORS_CONNECTED, "transport" => via.label()).set(n as f64);
            metrics::gauge!(names::ACTORS_LAG_MAX, "transport" => via.label()).set(lag as f64);
        }
        gone
    }

    /// Makes `update` the policy every subscriber gets next, and the newest version chunks
    /// are checked against.
    pub fn publish(&self, update: PolicyUpdate) {
        self.policy.send_replace(Some(update));
    }

    /// The newest published policy version.
    pub fn policy_version(&self) -> u64 {
        self.policy.borrow().as_ref().map_or(0, |p| p.version)
    }

    /// A receiver of every newly published policy (gRPC's `SubscribePolicy`).
    pub fn subscribe_policy(&self) -> watch::Receiver<Option<PolicyUpdate>> {
        self.policy.subscribe()
    }

    /// Refused or dropped chunks by reason so far.
    pub fn rejected(&self) -> BTreeMap<RejectReason, u64> {
        self.state.lock().expect("hub").rejected.clone()
    }

    /// Admitted chunks so far.
    pub fn accepted(&self) -> u64 {
        self.state.lock().expect("hub").accepted
    }

    /// The registered actors.
    pub fn actors(&self) -> BTreeMap<u32, ActorEntry> {
        self.state.lock().expect("hub").actors.clone()
    }

    /// Registers an actor thread of this process under `id`.
    pub fn register_in_process(&self, id: u32) {
        self.state.lock().expect("hub").actors.insert(
            id,
            ActorEntry {
                name: format!("inproc-{id}"),
                env: None,
                via: Via::InProcess,
                last_seen: Instant::now(),
                policy_version: 0,
                last_sequence: None,
            },
        );
    }

    /// Registers an actor (or re-registers it under its previous id).
    pub fn register(
        &self,
        req: pb::RegisterRequest,
    ) -> Result<pb::RegisterResponse, RegisterError> {
        if req.format_version != FORMAT_VERSION {
            return Err(RegisterError::Version {
                actor: req.format_version,
            });
        }
        if req.name.len() > MAX_ACTOR_NAME || req.name.chars().any(char::is_control) {
            return Err(RegisterError::Invalid(format!(
                "the name must be at most {MAX_ACTOR_NAME} bytes without control characters \
                 (got {} bytes)",
                req.name.len()
            )));
        }
        let env = req
            .env
            .ok_or_else(|| RegisterError::Invalid("`env` is required".into()))?;
        if !(1..=4).contains(&env.env) || env.num_envs == 0 || env.horizon == 0 {
            return Err(RegisterError::Invalid(format!(
                "env must be 1–4 and num_envs, horizon positive (got env {}, {} envs, horizon {})",
                env.env, env.num_envs, env.horizon
            )));
        }
        if let Some(chunk) = self.cfg.synchronous_chunk
            && u64::from(env.num_envs) * u64::from(env.horizon) != chunk
        {
            return Err(RegisterError::Invalid(format!(
                "this run is synchronous (max_policy_lag 0) and trains on chunks of {chunk} \
                 transitions (envs_per_actor × horizon), one per actor and policy; this actor's \
                 are {} × {}: start it with --envs and --horizon of the run",
                env.num_envs, env.horizon
            )));
        }
        let via = match req.transport.as_str() {
            "" | "grpc" => Via::Grpc,
            "shm" => Via::Shm,
            other => {
                return Err(RegisterError::Invalid(format!(
                    "transport must be grpc or shm, not {other:?}"
                )));
            }
        };
        let mut s = self.state.lock().expect("hub");
        if !s.registrations.take() {
            return Err(RegisterError::Busy(format!(
                "more than {REGISTRATIONS_PER_SECOND} registrations a second"
            )));
        }
        // An actor gets its previous id back only if that id is still its own here: after
        // a learner restart the old ids mean nothing and may belong to other actors.
        let id = match req.previous_actor_id {
            Some(id) if s.actors.get(&id).is_some_and(|a| a.name == req.name) => id,
            _ => {
                let remote = s
                    .actors
                    .values()
                    .filter(|a| a.via != Via::InProcess)
                    .count();
                if remote >= MAX_REMOTE_ACTORS {
                    return Err(RegisterError::Busy(format!(
                        "{MAX_REMOTE_ACTORS} actors are registered"
                    )));
                }
                let id = u32::try_from(s.next_id).map_err(|_| {
                    RegisterError::Busy("every actor id has been handed out".into())
                })?;
                s.next_id += 1;
                id
            }
        };
        // The same actor again (a reconnect): the chunks it resends are known by sequence.
        let last_sequence = s.actors.get(&id).and_then(|a| a.last_sequence);
        s.actors.insert(
            id,
            ActorEntry {
                name: req.name,
                env: Some(env),
                via,
                last_seen: Instant::now(),
                policy_version: 0,
                last_sequence,
            },
        );
        drop(s);
        self.expire(ACTOR_SILENCE);
        tracing::info!(actor_id = id, transport = via.label(), "actor registered");
        Ok(pb::RegisterResponse {
            actor_id: id,
            policy_version: self.policy_version(),
            run_config_toml: self.cfg.run_config_toml.clone(),
            max_policy_lag: self.cfg.max_policy_lag,
            shm_namespace: if via == Via::Shm {
                self.shm_namespace.lock().expect("hub").clone()
            } else {
                String::new()
            },
            learner_session: self.session,
        })
    }

    /// Notes that an actor of this learner's `session` is alive with `policy_version`;
    /// returns the newest policy version.
    pub fn heartbeat(
        &self,
        actor_id: u32,
        session: u64,
        policy_version: u64,
    ) -> Result<u64, HeartbeatError> {
        if session != self.session {
            return Err(HeartbeatError::OtherLearner(actor_id));
        }
        let mut s = self.state.lock().expect("hub");
        let actor = s
            .actors
            .get_mut(&actor_id)
            .ok_or(HeartbeatError::NotRegistered(actor_id))?;
        actor.last_seen = Instant::now();
        actor.policy_version = policy_version;
        drop(s);
        Ok(self.policy_version())
    }

    /// Admits `chunk` or says why not; counts the verdict either way.
    pub fn admit(&self, chunk: RolloutChunk, via: Via) -> Result<RolloutChunk, RejectReason> {
        let verdict = self.check(&chunk);
        self.count(via, verdict.map(|_| ()));
        verdict.map(|()| chunk)
    }

    /// Counts a chunk refused before it could be admitted (it did not decode).
    pub fn refuse(&self, via: Via, reason: RejectReason) {
        self.count(via, Err(reason));
    }

    /// True when `chunk`, admitted earlier, is still within the lag bound of `version`, the
    /// policy about to be updated; otherwise counts it as stale.
    pub fn fresh_for_update(&self, chunk: &RolloutChunk, version: u64) -> bool {
        let fresh = version.saturating_sub(chunk.policy_version) <= self.cfg.max_policy_lag;
        if !fresh {
            self.count_reject(RejectReason::Stale);
        }
        fresh
    }

    /// Counts a chunk admitted earlier that the trainer found implausible: actions and
    /// log-probabilities that the policy it names did not produce
    /// ([`crate::Trainer`] checks chunks of its current policy).
    pub fn refuse_for_update(&self) {
        self.count_reject(RejectReason::Implausible);
    }

    /// Admits `chunk` and queues it for the trainer, waiting while the queue is full (the
    /// backpressure that reaches the actor); for callers outside the async runtime.
    pub fn ingest_blocking(&self, chunk: RolloutChunk, via: Via) -> Result<(), RejectReason> {
        let verdict = self.check(&chunk).and_then(|()| match &self.chunks {
            Some(q) => q
                .blocking_send(chunk)
                .map_err(|_| RejectReason::LearnerStopped),
            None => Err(RejectReason::LearnerStopped),
        });
        self.count(via, verdict);
        verdict
    }

    /// [`Hub::ingest_blocking`] inside the async runtime.
    pub async fn ingest(&self, chunk: RolloutChunk, via: Via) -> Result<(), RejectReason> {
        let verdict = match (self.check(&chunk), &self.chunks) {
            (Ok(()), Some(q)) => q
                .send(chunk)
                .await
                .map_err(|_| RejectReason::LearnerStopped),
            (Ok(()), None) => Err(RejectReason::LearnerStopped),
            (Err(reason), _) => Err(reason),
        };
        self.count(via, verdict);
        verdict
    }

    fn check(&self, chunk: &RolloutChunk) -> Result<(), RejectReason> {
        chunk.validate().map_err(|e| RejectReason::from(&e))?;
        if chunk.obs_dim as usize != STATE_DIM
            || chunk.action_dim as usize != ACTION_DIM
            || self.cfg.limits.state.len() != STATE_DIM
        {
            return Err(RejectReason::Shape);
        }
        self.cfg.limits.check(chunk)?;
        if chunk.learner_session != self.session {
            return Err(RejectReason::AnotherLearner);
        }
        {
            let mut s = self.state.lock().expect("hub");
            let actor = s
                .actors
                .get_mut(&chunk.actor_id)
                .ok_or(RejectReason::UnknownActor)?;
            actor.last_seen = Instant::now();
            actor.policy_version = chunk.policy_version;
            if actor
                .last_sequence
                .is_some_and(|last| chunk.sequence <= last)
            {
                return Err(RejectReason::Duplicate);
            }
            actor.last_sequence = Some(chunk.sequence);
        }
        let version = self.policy_version();
        if chunk.policy_version > version {
            return Err(RejectReason::FutureVersion);
        }
        let lag = version - chunk.policy_version;
        metrics::histogram!(names::POLICY_LAG).record(lag as f64);
        if lag > self.cfg.max_policy_lag {
            return Err(RejectReason::Stale);
        }
        Ok(())
    }

    fn count(&self, via: Via, verdict: Result<(), RejectReason>) {
        match verdict {
            Ok(()) => {
                self.state.lock().expect("hub").accepted += 1;
                metrics::counter!(names::ROLLOUTS_RECEIVED, "transport" => via.label())
                    .increment(1);
            }
            Err(reason) => self.count_reject(reason),
        }
    }

    fn count_reject(&self, reason: RejectReason) {
        *self
            .state
            .lock()
            .expect("hub")
            .rejected
            .entry(reason)
            .or_default() += 1;
        metrics::counter!(names::ROLLOUTS_REJECTED, "reason" => reason.label()).increment(1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::{EpisodeOutcome, EpisodeReport};

    fn hub(max_policy_lag: u64) -> Arc<Hub> {
        let cfg = crate::TrainConfig {
            max_policy_lag,
            ..crate::TrainConfig::default()
        };
        let hub = Hub::new(HubConfig::for_run(&cfg, 4).unwrap());
        hub.register_in_process(1);
        hub.publish(PolicyUpdate {
            version: 5,
            blob: Arc::new(vec![]),
        });
        hub
    }

    /// Two environments, two steps, a timeout in the second step of env 0, collected with
    /// `hub`'s policy `policy_version`; each one the next of its actor's sequence.
    fn chunk(hub: &Hub, policy_version: u64) -> RolloutChunk {
        static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let state = [1.0, -0.5, 1.118, -0.46, 0.3, 0.1, 0.05, 0.5, 0.5, 0.4, 0.5];
        let (n, h) = (2usize, 2usize);
        let mut truncated = vec![0; n * h];
        truncated[2] = 1;
        RolloutChunk {
            format_version: FORMAT_VERSION,
            actor_id: 1,
            sequence: NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            policy_version,
            learner_session: hub.session(),
            num_envs: n as u32,
            horizon: h as u32,
            obs_dim: STATE_DIM as u32,
            action_dim: ACTION_DIM as u32,
            observations: state.repeat(n * h),
            actions: vec![0.1; n * h * ACTION_DIM],
            log_probs: vec![-1.0; n * h],
            rewards: vec![0.5, -0.5, 0.8, -0.8],
            terminated: vec![0; n * h],
            truncated,
            truncation_index: vec![2],
            truncation_observations: state.to_vec(),
            last_observations: state.repeat(n),
            episodes: vec![EpisodeReport {
                env: 1,
                outcome: EpisodeOutcome::Timeout,
                crash_cause: None,
                episode_return: 40.0,
                length: 512,
                arrival_time: None,
                distance_travelled: 3.0,
            }],
        }
    }

    #[test]
    fn a_good_chunk_is_admitted_and_counted_once() {
        let hub = hub(0);
        let c = chunk(&hub, 5);
        hub.admit(c.clone(), Via::InProcess).unwrap();
        assert_eq!((hub.accepted(), hub.rejected().len()), (1, 0));
        // Sent again (its ack lost to a broken connection): not taken twice.
        assert_eq!(
            hub.admit(c, Via::Grpc).unwrap_err(),
            RejectReason::Duplicate
        );
        assert_eq!(hub.accepted(), 1);
    }

    #[test]
    fn every_kind_of_bad_chunk_is_refused_with_its_reason_and_counted() {
        let hub = hub(1);
        let with = |f: &dyn Fn(&mut RolloutChunk)| {
            let mut c = chunk(&hub, 5);
            f(&mut c);
            hub.admit(c, Via::Grpc).unwrap_err()
        };
        type Spoil<'a> = &'a dyn Fn(&mut RolloutChunk);
        let cases: [(RejectReason, Spoil); 11] = [
            (RejectReason::Version, &|c| c.format_version += 1),
            (RejectReason::Shape, &|c| {
                c.rewards.pop();
            }),
            (RejectReason::NonFinite, &|c| c.log_probs[0] = f32::NAN),
            (RejectReason::Flag, &|c| c.terminated[0] = 3),
            (RejectReason::Episodes, &|c| c.episodes.clear()),
            // Vx far past its 0.2 m/s clamp; a reward past every terminal.
            (RejectReason::Implausible, &|c| c.observations[5] = 3.0),
            (RejectReason::Implausible, &|c| c.rewards[1] = 1e6),
            (RejectReason::UnknownActor, &|c| c.actor_id = 9),
            (RejectReason::AnotherLearner, &|c| c.learner_session ^= 1),
            (RejectReason::FutureVersion, &|c| c.policy_version = 6),
            (RejectReason::Stale, &|c| c.policy_version = 3),
        ];
        for (want, f) in cases {
            assert_eq!(with(f), want);
        }
        // Dimensions not this run's, though self-consistent.
        let mut c = chunk(&hub, 5);
        c.obs_dim = 12;
        c.observations = vec![0.0; 4 * 12];
        c.truncation_observations = vec![0.0; 12];
        c.last_observations = vec![0.0; 2 * 12];
        assert_eq!(hub.admit(c, Via::Shm).unwrap_err(), RejectReason::Shape);
        let rejected = hub.rejected();
        assert_eq!(rejected.values().sum::<u64>(), 12);
        assert_eq!(rejected[&RejectReason::Implausible], 2);
        assert_eq!(rejected[&RejectReason::Shape], 2);
        assert_eq!(hub.accepted(), 0);
    }

    #[test]
    fn a_chunk_can_go_stale_while_it_waits_for_the_update() {
        let hub = hub(1);
        let c = hub.admit(chunk(&hub, 4), Via::Grpc).unwrap();
        assert!(hub.fresh_for_update(&c, 5));
        assert!(!hub.fresh_for_update(&c, 6));
        assert_eq!(hub.rejected()[&RejectReason::Stale], 1);
    }

    #[tokio::test]
    async fn queued_chunks_reach_the_trainer_and_a_closed_queue_refuses_them() {
        let cfg = crate::TrainConfig::default();
        let (hub, mut rx) = Hub::with_queue(HubConfig::for_run(&cfg, 0).unwrap(), 2);
        hub.register_in_process(1);
        hub.publish(PolicyUpdate {
            version: 5,
            blob: Arc::new(vec![]),
        });
        hub.ingest(chunk(&hub, 5), Via::Grpc).await.unwrap();
        assert_eq!(rx.recv().await.unwrap().policy_version, 5);
        rx.close();
        assert_eq!(
            hub.ingest(chunk(&hub, 5), Via::Grpc).await.unwrap_err(),
            RejectReason::LearnerStopped
        );
        assert_eq!(hub.accepted(), 1);
        assert_eq!(hub.rejected()[&RejectReason::LearnerStopped], 1);
    }

    #[test]
    fn in_process_actors_are_never_forgotten_and_remote_ones_are() {
        let hub = hub(1);
        let reg = hub
            .register(pb::RegisterRequest {
                format_version: FORMAT_VERSION,
                name: "far".into(),
                env: Some(pb::EnvConfig {
                    env: 2,
                    num_envs: 4,
                    horizon: 8,
                    seed: 1,
                }),
                previous_actor_id: None,
                transport: "grpc".into(),
            })
            .unwrap();
        assert_eq!(reg.actor_id, 4);
        assert_eq!(hub.expire(Duration::ZERO), vec![4]);
        assert_eq!(hub.actors().keys().copied().collect::<Vec<_>>(), [1]);
        assert_eq!(
            hub.heartbeat(4, hub.session(), 5),
            Err(HeartbeatError::NotRegistered(4))
        );
        assert_eq!(
            hub.heartbeat(1, hub.session() ^ 1, 5),
            Err(HeartbeatError::OtherLearner(1))
        );
    }

    #[test]
    fn registration_refuses_another_version_and_a_bad_request() {
        let hub = hub(0);
        let req = |format_version, env, transport: &str| pb::RegisterRequest {
            format_version,
            name: "a".into(),
            env,
            previous_actor_id: None,
            transport: transport.into(),
        };
        let env = pb::EnvConfig {
            env: 1,
            num_envs: 1,
            horizon: 1,
            seed: 0,
        };
        assert_eq!(
            hub.register(req(FORMAT_VERSION + 1, Some(env), "grpc")),
            Err(RegisterError::Version {
                actor: FORMAT_VERSION + 1
            })
        );
        for bad in [
            req(FORMAT_VERSION, None, "grpc"),
            req(
                FORMAT_VERSION,
                Some(pb::EnvConfig { env: 5, ..env }),
                "grpc",
            ),
            req(FORMAT_VERSION, Some(env), "carrier-pigeon"),
            pb::RegisterRequest {
                name: "x".repeat(MAX_ACTOR_NAME + 1),
                ..req(FORMAT_VERSION, Some(env), "grpc")
            },
            pb::RegisterRequest {
                name: "a\nb".into(),
                ..req(FORMAT_VERSION, Some(env), "grpc")
            },
        ] {
            assert!(matches!(hub.register(bad), Err(RegisterError::Invalid(_))));
        }
        assert_eq!(hub.actors().len(), 1, "nothing refused is stored");
    }

    /// A valid registration of an Env-1 gRPC actor named `name`.
    fn register_request(name: &str) -> pb::RegisterRequest {
        pb::RegisterRequest {
            format_version: FORMAT_VERSION,
            name: name.into(),
            env: Some(pb::EnvConfig {
                env: 1,
                num_envs: 1,
                horizon: 1,
                seed: 0,
            }),
            previous_actor_id: None,
            transport: "grpc".into(),
        }
    }

    #[test]
    fn a_registration_flood_is_refused_after_the_burst_and_only_what_was_taken_is_stored() {
        let hub = hub(1);
        let req = register_request("flood");
        let verdicts: Vec<_> = (0..1000).map(|_| hub.register(req.clone())).collect();
        let taken = verdicts.iter().filter(|v| v.is_ok()).count();
        // The burst, and what refilled while the loop ran (well under a second).
        assert!(
            (REGISTRATION_BURST as usize..REGISTRATION_BURST as usize + 20).contains(&taken),
            "{taken} taken"
        );
        assert!(matches!(verdicts[999], Err(RegisterError::Busy(_))));
        assert_eq!(hub.actors().len(), 1 + taken);
    }

    #[test]
    fn a_synchronous_run_refuses_actors_whose_chunks_are_not_its_own() {
        let (synchronous, asynchronous) = (hub(0), hub(1));
        let err = synchronous.register(register_request("small")).unwrap_err();
        assert!(
            matches!(&err, RegisterError::Invalid(m) if m.contains("synchronous")),
            "{err}"
        );
        let mut fits = register_request("fits");
        let env = fits.env.as_mut().unwrap();
        (env.num_envs, env.horizon) = (16, 64);
        assert!(synchronous.register(fits).is_ok());
        assert!(asynchronous.register(register_request("small")).is_ok());
    }

    #[test]
    fn the_last_actor_id_is_handed_out_once() {
        let cfg = crate::TrainConfig {
            max_policy_lag: 1,
            ..crate::TrainConfig::default()
        };
        let hub = Hub::new(HubConfig::for_run(&cfg, u32::MAX).unwrap());
        let req = register_request("last");
        assert_eq!(hub.register(req.clone()).unwrap().actor_id, u32::MAX);
        assert!(matches!(hub.register(req), Err(RegisterError::Busy(_))));
    }

    #[test]
    fn a_synchronous_run_decodes_what_its_largest_chunk_needs_and_no_more() {
        use prost::Message;
        let sync = |envs: usize, horizon: usize| {
            let cfg = crate::TrainConfig {
                envs_per_actor: envs,
                horizon,
                ..crate::TrainConfig::default()
            };
            HubConfig::for_run(&cfg, 1).unwrap().max_message_bytes()
        };
        assert_eq!(sync(16, 64), 1 << 20);
        assert_eq!(sync(64, 512), crate::grpc::MAX_MESSAGE_BYTES);
        let lagging = crate::TrainConfig {
            max_policy_lag: 2,
            ..crate::TrainConfig::default()
        };
        let cfg = HubConfig::for_run(&lagging, 1).unwrap();
        assert_eq!(cfg.max_message_bytes(), crate::grpc::MAX_MESSAGE_BYTES);
        // The bound holds for the worst chunk: every step a timeout with its report and a
        // crash cause of the longest kind, all values at full width.
        let (n, h) = (16, 64);
        let mut c = crate::bench_transport::synthetic_chunk(n, h);
        c.truncated = vec![1; n * h];
        c.truncation_index = (0..(n * h) as u32).collect();
        c.truncation_observations = c.observations.clone();
        c.episodes = (0..n * h)
            .map(|_| EpisodeReport {
                env: 4,
                outcome: EpisodeOutcome::Crashed,
                crash_cause: Some("x".repeat(proto::MAX_CRASH_CAUSE)),
                episode_return: -1234.567,
                length: 512,
                arrival_time: Some(65.536),
                distance_travelled: 12.345,
            })
            .collect();
        c.sequence = u64::MAX;
        c.policy_version = u64::MAX;
        c.learner_session = u64::MAX;
        c.actor_id = u32::MAX;
        let bytes = pb::RolloutChunk::from(c).encoded_len();
        assert!(bytes <= n * h * BYTES_PER_TRANSITION, "{bytes} bytes");
    }
}
