//! A training run: the learner loop over a [`Source`] of chunks — actor threads in this
//! process ([`Trainer::run`]) or actor processes over shared memory and gRPC
//! ([`crate::cluster`]).
//!
//! Each update: gather chunks until the batch holds `actors × envs_per_actor × horizon`
//! transitions, from whichever actors sent them (sorted by actor id and sequence, so a
//! seeded synchronous run over in-process actors is deterministic), drop chunks older than
//! `max_policy_lag` versions (counted), normalise observations with the very normaliser
//! snapshot the actor used, scale rewards, bootstrap values with the learner's critic
//! (V(final observation) on truncation, 0 on termination), GAE, PPO epochs, then publish the
//! next policy blob (weights + normaliser).

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use actor::{ActorConfig, ActorLoop, ActorResume, LearnerEnd, in_process};
use policy::{ActorCritic, Device, Encoding, ObsNormalizer, PolicyBlob, PolicyHeader, Preset};
use proto::{EpisodeOutcome, EpisodeReport, PolicyUpdate, RolloutChunk};
use sim_core::{ACTION_DIM, EnvKind, Outcome, RewardModel, STATE_DIM, SimConfig, Table3, table3};

use crate::checkpoint::{CHECKPOINT_VERSION, Checkpoint, LearnerState};
use crate::gae::{explained_variance, gae};
use crate::hub::{Hub, HubConfig, RejectReason, Via};
use crate::ppo::{self, Batch, PpoConfig, UpdateStats};
use crate::reward_scale::RewardScaler;

/// Everything a run needs; saved resolved in the run directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Environment 1–4.
    pub env: u8,
    /// Stop after this many finished episodes (the paper counts training in episodes);
    /// 0 or absent on the command line: no episode limit.
    pub episodes: Option<u64>,
    /// …or after this many environment steps, whichever comes first.
    pub steps: Option<u64>,
    /// Network preset: `paper`, `cpu` or comma-separated widths.
    pub preset: String,
    /// The network's input features, computed from the 11-value state: `egocentric` (the
    /// state plus the bearing error's sin and cos and the goal in the robot's frame) or
    /// `raw` (the state alone). Part of the policy: its blob names it. See docs/learner.md.
    pub encoding: Encoding,
    /// The actor's log-std at the start: −0.5 (σ ≈ 0.61 in action units; CleanRL starts at
    /// 0, σ = 1, which sends a third of the samples past the ±1 action clip).
    pub init_log_std: f32,
    /// Local actors (threads or processes, see `transport`); the batch is
    /// `max(actors, 1) × envs_per_actor × horizon` transitions from any actors. Default 1:
    /// on two cores more actors do not raise env-steps/s (docs/transports.md).
    pub actors: usize,
    /// How `learner train` runs its local actors: `shm` (processes over iceoryx2 shared
    /// memory), `grpc` (processes over loopback gRPC) or `inproc` (threads in the learner:
    /// deterministic and exactly resumable). [`Trainer::run`] always uses threads.
    pub transport: LocalTransport,
    /// Environments per actor (N).
    pub envs_per_actor: usize,
    /// Steps per environment per chunk (H); the batch is actors × N × H: 64, so 16 × 64 =
    /// 1 024 transitions per update (≈ 300–450 updates in 1 000 episodes).
    pub horizon: usize,
    /// Seed of everything.
    pub seed: u64,
    /// Chunks more than this many versions behind are dropped. 0 makes the run synchronous
    /// (actors wait for each new policy): on-policy, deterministic and exactly resumable.
    pub max_policy_lag: u64,
    /// Save a checkpoint every this many updates (0: only when the run ends).
    pub checkpoint_every: u64,
    /// PPO hyperparameters.
    pub ppo: PpoConfig,
    /// World and reward.
    pub sim: SimConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            env: 1,
            episodes: Some(1000),
            steps: None,
            preset: "cpu".into(),
            encoding: Encoding::Egocentric,
            init_log_std: -0.5,
            actors: 1,
            transport: LocalTransport::Shm,
            envs_per_actor: 16,
            horizon: 64,
            seed: 1,
            max_policy_lag: 0,
            checkpoint_every: 25,
            ppo: PpoConfig::default(),
            sim: SimConfig::default(),
        }
    }
}

impl TrainConfig {
    /// Whether a run with `episodes` finished episodes and `env_steps` environment steps has
    /// spent its budget (the episode or the step limit, whichever comes first). A run that
    /// stopped earlier, on a signal, has not, and resumes from its checkpoint.
    pub fn budget_reached(&self, episodes: u64, env_steps: u64) -> bool {
        self.episodes.is_some_and(|e| e > 0 && episodes >= e)
            || self.steps.is_some_and(|s| env_steps >= s)
    }
}

/// How local actors run and talk to the learner.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LocalTransport {
    /// Actor processes over iceoryx2 shared memory.
    #[default]
    Shm,
    /// Actor processes over gRPC on loopback.
    Grpc,
    /// Actor threads in the learner's process.
    Inproc,
}

/// Where an update's chunks come from and where its policies go.
pub trait Source {
    /// Makes `update` the policy every actor collects with next.
    fn publish(&mut self, update: PolicyUpdate);
    /// The next chunk the source's [`Hub`] admitted, waiting up to `timeout`; an error when
    /// no actor can send any more.
    fn next(&mut self, timeout: Duration) -> anyhow::Result<Option<RolloutChunk>>;
    /// The hub every chunk of this source passed through, which counts what it refused.
    fn hub(&self) -> &Hub;
    /// Each actor's state as of its last chunk, when the source keeps them (in-process).
    fn resume_states(&self) -> Option<BTreeMap<u32, ActorResume>> {
        None
    }
}

struct Threads<'a> {
    end: &'a LearnerEnd,
    hub: Arc<Hub>,
    handles: &'a [std::thread::JoinHandle<anyhow::Result<()>>],
}

impl Source for Threads<'_> {
    fn publish(&mut self, update: PolicyUpdate) {
        self.hub.publish(update.clone());
        self.end.publish(update);
    }

    fn next(&mut self, timeout: Duration) -> anyhow::Result<Option<RolloutChunk>> {
        match self.end.recv_timeout(timeout) {
            Some(c) => Ok(self.hub.admit(c, Via::InProcess).ok()),
            None if self.handles.iter().all(|h| h.is_finished()) => {
                anyhow::bail!("every actor has stopped")
            }
            None => Ok(None),
        }
    }

    fn hub(&self) -> &Hub {
        &self.hub
    }

    fn resume_states(&self) -> Option<BTreeMap<u32, ActorResume>> {
        Some(self.end.resume_states())
    }
}

/// One update's record: counters, losses and the last-100 rates.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Policy version after the update.
    pub version: u64,
    /// Environment steps so far.
    pub env_steps: u64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// Arrivals among the last 100 episodes (fraction).
    pub arrival_rate: f64,
    /// Crashes among the last 100 episodes (fraction).
    pub crash_rate: f64,
    /// S = A − C over the last 100 episodes.
    pub score_last100: i64,
    /// Environment steps per second of the whole loop.
    pub steps_per_second: f64,
    /// Chunks dropped as stale so far (at arrival or when the update used them).
    pub stale_dropped: u64,
    /// Chunks refused so far for any other reason (the hub's counts by reason say which).
    pub rejected: u64,
    /// Explained variance of the critic on this batch.
    pub explained_variance: f64,
    /// The update's losses and diagnostics.
    pub update: UpdateStats,
    /// Seconds spent in the PPO update.
    pub update_seconds: f64,
}

/// What one [`Trainer::iterate`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Iteration {
    /// Losses and diagnostics of the update.
    pub stats: UpdateStats,
    /// Explained variance of the critic on the batch.
    pub explained_variance: f64,
    /// Seconds assembling the batch (normalising, critic values, GAE).
    pub assemble_seconds: f64,
    /// Seconds in the PPO epochs.
    pub update_seconds: f64,
}

/// What a finished run reports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// Table 3 over the run's episodes.
    pub table3: Table3,
    /// Final progress record.
    pub last: Progress,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// The learner: model, optimiser, normaliser snapshots, reward scaler, counters.
pub struct Trainer {
    cfg: TrainConfig,
    preset: Preset,
    device: Device,
    model: Option<ActorCritic>,
    optim: burn::optim::ModuleOptimizer,
    normalizer: ObsNormalizer,
    snapshots: BTreeMap<u64, ObsNormalizer>,
    scaler: RewardScaler,
    rng: rand_pcg::Pcg64Mcg,
    version: u64,
    env_steps: u64,
    outcomes: Vec<Outcome>,
    episodes: Vec<EpisodeReport>,
    stale_dropped: u64,
    rejected: u64,
    actor_states: BTreeMap<u32, ActorResume>,
    exact: bool,
    checkpoint_dir: Option<PathBuf>,
}

fn outcome(o: EpisodeOutcome) -> Outcome {
    match o {
        EpisodeOutcome::Arrived => Outcome::Arrived,
        EpisodeOutcome::Crashed => Outcome::Crashed,
        EpisodeOutcome::Timeout => Outcome::Timeout,
    }
}

impl Trainer {
    /// A fresh learner for `cfg`.
    pub fn new(cfg: TrainConfig) -> anyhow::Result<Self> {
        let (preset, device) = Self::check(&cfg)?;
        let width = cfg.encoding.width(STATE_DIM);
        let mut model = ActorCritic::new(&preset, width, ACTION_DIM, cfg.seed, &device);
        model.actor = model.actor.with_log_std(cfg.init_log_std);
        let normalizer = ObsNormalizer::new(width);
        let mut snapshots = BTreeMap::new();
        snapshots.insert(0, normalizer.clone());
        Ok(Self {
            optim: ppo::adam(&cfg.ppo),
            scaler: RewardScaler::new(cfg.ppo.gamma as f64, cfg.ppo.reward_clip),
            rng: ppo::shuffle_rng(sim_core::derive_seed(cfg.seed, 0x5EED)),
            preset,
            device,
            model: Some(model),
            normalizer,
            snapshots,
            version: 0,
            env_steps: 0,
            outcomes: Vec::new(),
            episodes: Vec::new(),
            stale_dropped: 0,
            rejected: 0,
            actor_states: BTreeMap::new(),
            exact: true,
            checkpoint_dir: None,
            cfg,
        })
    }

    /// A learner continuing from `ckpt`, with its episode and step budgets replaced by
    /// `episodes` / `steps` when either is given.
    pub fn resume(
        ckpt: Checkpoint,
        episodes: Option<u64>,
        steps: Option<u64>,
    ) -> anyhow::Result<Self> {
        let mut s = ckpt.state;
        if episodes.is_some() || steps.is_some() {
            s.config.episodes = episodes;
            s.config.steps = steps;
        }
        // A checkpoint from before encodings existed names none in its config; its policy
        // blob says what the network reads.
        s.config.encoding = PolicyBlob::decode(&ckpt.policy)
            .map_err(|e| anyhow::anyhow!("checkpoint policy.blob: {e}"))?
            .header
            .encoding;
        let (preset, device) = Self::check(&s.config)?;
        let width = s.config.encoding.width(STATE_DIM);
        let fresh = ActorCritic::zeroed(&preset, width, ACTION_DIM, &device);
        let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(ckpt.model))
            .map_err(|e| anyhow::anyhow!("checkpoint model.bpk: {e}"))?;
        let model = fresh
            .try_load_record(record)
            .map_err(|e| anyhow::anyhow!("checkpoint model.bpk does not fit the preset: {e}"))?;
        let optim = ppo::adam(&s.config.ppo)
            .from_bytes(Bytes::from_bytes_vec(ckpt.optimizer))
            .map_err(|e| anyhow::anyhow!("checkpoint optimizer.bpk: {e}"))?;
        if let Some(a) = s.actors.iter().find(|a| {
            s.config.transport == LocalTransport::Inproc && a.actor_id as usize >= s.config.actors
        }) {
            anyhow::bail!(
                "checkpoint holds actor {} but the run has {} actors",
                a.actor_id,
                s.config.actors
            );
        }
        Ok(Self {
            optim,
            scaler: s.scaler,
            rng: s.rng,
            preset,
            device,
            model: Some(model),
            normalizer: s.normalizer,
            snapshots: s.snapshots,
            version: s.version,
            env_steps: s.env_steps,
            outcomes: s.episodes.iter().map(|e| outcome(e.outcome)).collect(),
            episodes: s.episodes,
            stale_dropped: s.stale_dropped,
            rejected: s.rejected,
            actor_states: s.actors.into_iter().map(|a| (a.actor_id, a)).collect(),
            exact: s.exact,
            checkpoint_dir: None,
            cfg: s.config,
        })
    }

    /// Saves checkpoints to `dir` (every `checkpoint_every` updates and when the run ends).
    pub fn checkpoint_to(&mut self, dir: impl Into<PathBuf>) {
        self.checkpoint_dir = Some(dir.into());
    }

    /// The resolved config.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The policy version (updates so far).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The state as of the last update, as a checkpoint.
    pub fn checkpoint(&self) -> anyhow::Result<Checkpoint> {
        let model = self.model.as_ref().expect("model").clone();
        let model = model
            .into_record()
            .into_bytes()
            .map_err(|e| anyhow::anyhow!("serialising the model: {e}"))?;
        let optimizer = self
            .optim
            .into_bytes()
            .map_err(|e| anyhow::anyhow!("serialising the optimiser: {e}"))?;
        Ok(Checkpoint {
            state: LearnerState {
                format_version: CHECKPOINT_VERSION,
                config: self.cfg.clone(),
                version: self.version,
                env_steps: self.env_steps,
                stale_dropped: self.stale_dropped,
                rejected: self.rejected,
                normalizer: self.normalizer.clone(),
                snapshots: self.snapshots.clone(),
                scaler: self.scaler.clone(),
                rng: self.rng.clone(),
                episodes: self.episodes.clone(),
                actors: self.actor_states.values().cloned().collect(),
                exact: self.exact,
            },
            model: model.to_vec(),
            optimizer: optimizer.to_vec(),
            policy: self.policy_blob(),
        })
    }

    fn save_checkpoint(&self) -> anyhow::Result<()> {
        if let Some(dir) = &self.checkpoint_dir {
            self.checkpoint()?.save(dir)?;
        }
        Ok(())
    }

    fn check(cfg: &TrainConfig) -> anyhow::Result<(Preset, Device)> {
        EnvKind::from_number(cfg.env)?;
        let preset: Preset = cfg.preset.parse()?;
        anyhow::ensure!(
            cfg.envs_per_actor >= 1 && cfg.horizon >= 1,
            "envs_per_actor and horizon must be at least 1"
        );
        anyhow::ensure!(
            cfg.actors >= 1 || cfg.transport != LocalTransport::Inproc,
            "in-process training needs at least one actor"
        );
        anyhow::ensure!(
            cfg.episodes.is_some_and(|e| e > 0) || cfg.steps.is_some(),
            "set an episode or a step budget"
        );
        anyhow::ensure!(
            cfg.ppo.epochs >= 1 && cfg.ppo.minibatches >= 1,
            "ppo.epochs and ppo.minibatches must be at least 1"
        );
        anyhow::ensure!(
            cfg.init_log_std.is_finite() && (-5.0..=2.0).contains(&cfg.init_log_std),
            "init_log_std must be in [-5, 2] (σ from 0.007 to 7.4 action units), not {}",
            cfg.init_log_std
        );
        cfg.encoding.check(STATE_DIM)?;
        cfg.sim.world.validate()?;
        Ok((preset, Device::default().autodiff()))
    }

    /// The current policy as an encoded blob.
    pub fn policy_blob(&self) -> Vec<u8> {
        let actor = self.model.as_ref().expect("model").actor.valid();
        let header = PolicyHeader {
            preset: self.preset.clone(),
            encoding: self.cfg.encoding,
            obs_dim: STATE_DIM,
            action_dim: ACTION_DIM,
            version: self.version,
            normalizer: self.normalizer.clone(),
        };
        PolicyBlob::new(&actor, header)
            .expect("a fresh record always serialises")
            .encode()
    }

    /// Episodes finished so far, in order.
    pub fn episodes(&self) -> &[EpisodeReport] {
        &self.episodes
    }

    /// How much of the budget is spent, in [0, 1]: the larger of the episode and step
    /// fractions.
    fn budget_spent(&self) -> f64 {
        let episodes = self
            .cfg
            .episodes
            .filter(|&e| e > 0)
            .map_or(0.0, |e| self.outcomes.len() as f64 / e as f64);
        let steps = self
            .cfg
            .steps
            .filter(|&s| s > 0)
            .map_or(0.0, |s| self.env_steps as f64 / s as f64);
        episodes.max(steps).clamp(0.0, 1.0)
    }

    /// The update's PPO settings: the configured ones, with the learning rate annealed
    /// when asked.
    fn ppo_now(&self) -> PpoConfig {
        let mut ppo = self.cfg.ppo.clone();
        if ppo.anneal_lr {
            // Never exactly 0: the last update of a run still moves.
            ppo.learning_rate *= (1.0 - self.budget_spent()).max(0.01);
        }
        ppo
    }

    fn done(&self) -> bool {
        self.cfg
            .budget_reached(self.outcomes.len() as u64, self.env_steps)
    }

    /// Takes the hub's refusals since `base` (the counts when the run started) into the
    /// run's totals.
    fn count_refusals(&mut self, hub: &Hub, base: (u64, u64)) {
        let by_reason = hub.rejected();
        let stale = by_reason.get(&RejectReason::Stale).copied().unwrap_or(0);
        self.stale_dropped = base.0 + stale;
        self.rejected = base.1 + by_reason.values().sum::<u64>() - stale;
    }

    /// Transitions per update.
    pub fn batch_transitions(&self) -> usize {
        self.cfg.actors.max(1) * self.cfg.envs_per_actor * self.cfg.horizon
    }

    /// Keeps each consumed chunk's actor state for checkpoints. In a synchronous run the
    /// actor saved it just before sending the chunk, so it is exactly the state after that
    /// chunk; otherwise the actor may have run ahead and the checkpoint is marked inexact.
    fn take_resume_states(&mut self, source: &dyn Source, chunks: &[RolloutChunk]) {
        let Some(mut states) = source.resume_states() else {
            // Actor processes keep their own state: a resumed run restarts them.
            self.actor_states.clear();
            self.exact = false;
            return;
        };
        let mut exact = self.cfg.max_policy_lag == 0;
        for c in chunks {
            match states.remove(&c.actor_id) {
                Some(s) => {
                    exact &= s.sequence == c.sequence + 1;
                    self.actor_states.insert(c.actor_id, s);
                }
                None => exact = false,
            }
        }
        self.exact = exact;
    }

    /// Turns accepted chunks into one PPO batch (see the module doc).
    fn assemble(&mut self, chunks: &mut [RolloutChunk]) -> (Batch, f64) {
        let critic = self.model.as_ref().expect("model").critic.valid();
        let inference = self.device.clone().inner();
        let encoding = self.cfg.encoding;
        let width = encoding.width(STATE_DIM);
        let mut batch = Batch {
            obs_dim: width,
            action_dim: ACTION_DIM,
            ..Batch::default()
        };
        let mut all_values = Vec::new();
        let mut all_returns = Vec::new();
        for chunk in chunks.iter_mut() {
            let n = chunk.num_envs as usize;
            let len = chunk.len();
            let norm = self
                .snapshots
                .get(&chunk.policy_version)
                .expect("accepted chunks have a snapshot")
                .clone();
            let mut states: Vec<f32> =
                Vec::with_capacity((len + n + chunk.truncation_index.len()) * STATE_DIM);
            states.extend_from_slice(&chunk.observations);
            states.extend_from_slice(&chunk.last_observations);
            states.extend_from_slice(&chunk.truncation_observations);
            let features = encoding.encode(&states, STATE_DIM);
            let mut normalized = vec![0.0; features.len()];
            norm.normalize(&features, &mut normalized);
            let rows = normalized.len() / width;
            let x = Tensor::<2>::from_data(
                TensorData::new(normalized.clone(), [rows, width]),
                &inference,
            );
            let v: Vec<f32> = critic
                .forward(x)
                .into_data()
                .try_to_vec()
                .expect("f32 values");
            let (values, rest) = v.split_at(len);
            let (last, trunc) = rest.split_at(n);
            let mut next = vec![0.0f32; len];
            for (k, slot) in next.iter_mut().enumerate() {
                *slot = if chunk.terminated[k] == 1 {
                    0.0
                } else if k + n < len {
                    values[k + n]
                } else {
                    last[k % n]
                };
            }
            for (j, &k) in chunk.truncation_index.iter().enumerate() {
                next[k as usize] = trunc[j];
            }
            let boundary: Vec<bool> = chunk
                .terminated
                .iter()
                .zip(&chunk.truncated)
                .map(|(a, b)| *a == 1 || *b == 1)
                .collect();
            let mut rewards = chunk.rewards.clone();
            self.scaler
                .scale(chunk.actor_id, n, &mut rewards, &boundary);
            let adv = gae(
                n,
                &rewards,
                values,
                &next,
                &boundary,
                self.cfg.ppo.gamma,
                self.cfg.ppo.gae_lambda,
            );
            let returns: Vec<f32> = adv.iter().zip(values).map(|(a, v)| a + v).collect();
            batch
                .observations
                .extend_from_slice(&normalized[..len * width]);
            batch.actions.extend_from_slice(&chunk.actions);
            batch.log_probs.extend_from_slice(&chunk.log_probs);
            batch.advantages.extend_from_slice(&adv);
            batch.returns.extend_from_slice(&returns);
            batch.values.extend_from_slice(values);
            all_values.extend_from_slice(values);
            all_returns.extend_from_slice(&returns);
            self.normalizer.stats.update(&features[..len * width]);
            self.env_steps += len as u64;
            for e in chunk.episodes.drain(..) {
                self.outcomes.push(outcome(e.outcome));
                self.episodes.push(e);
            }
        }
        (batch, explained_variance(&all_values, &all_returns))
    }

    fn progress(
        &self,
        start: Instant,
        ev: f64,
        update: UpdateStats,
        update_seconds: f64,
    ) -> Progress {
        let last = &self.outcomes[self.outcomes.len().saturating_sub(100)..];
        let c = sim_core::Counts::of(last);
        let n = last.len().max(1) as f64;
        Progress {
            version: self.version,
            env_steps: self.env_steps,
            episodes: self.outcomes.len() as u64,
            arrival_rate: c.arrivals as f64 / n,
            crash_rate: c.crashes as f64 / n,
            score_last100: c.score,
            steps_per_second: self.env_steps as f64 / start.elapsed().as_secs_f64().max(1e-9),
            stale_dropped: self.stale_dropped,
            rejected: self.rejected,
            explained_variance: ev,
            update,
            update_seconds,
        }
    }

    /// One PPO iteration on accepted chunks (sorted by actor id): assemble the batch, run the
    /// update, advance the version and keep the normaliser snapshot actors will use.
    pub fn iterate(&mut self, chunks: &mut [RolloutChunk]) -> Iteration {
        let t0 = Instant::now();
        let (batch, explained_variance) = self.assemble(chunks);
        let t1 = Instant::now();
        let model = self.model.take().expect("model");
        let ppo = self.ppo_now();
        let (model, stats) = ppo::update(
            model,
            &mut self.optim,
            &batch,
            &ppo,
            &mut self.rng,
            &self.device,
        );
        self.model = Some(model);
        let t2 = Instant::now();
        self.version += 1;
        self.snapshots.insert(self.version, self.normalizer.clone());
        let keep_from = self.version.saturating_sub(self.cfg.max_policy_lag);
        self.snapshots.retain(|v, _| *v >= keep_from);
        Iteration {
            stats,
            explained_variance,
            assemble_seconds: (t1 - t0).as_secs_f64(),
            update_seconds: (t2 - t1).as_secs_f64(),
        }
    }

    /// The current policy, ready to publish.
    pub fn policy_update(&self) -> PolicyUpdate {
        PolicyUpdate {
            version: self.version,
            blob: Arc::new(self.policy_blob()),
        }
    }

    /// Trains until the episode or step budget is spent or `stop` is set, calling
    /// `on_update` after every update. Actors run as threads over the in-process transport.
    pub fn run(
        &mut self,
        stop: &AtomicBool,
        on_update: impl FnMut(&Progress),
    ) -> anyhow::Result<RunSummary> {
        anyhow::ensure!(
            self.cfg.actors >= 1,
            "in-process training needs at least one actor"
        );
        if self.done() {
            // A resumed run that has spent its budget: nothing to collect, and actors
            // started only to be disconnected would fail.
            let start = Instant::now();
            let last = self.progress(start, 0.0, UpdateStats::default(), 0.0);
            return Ok(self.summary(start, last));
        }
        let world = Arc::new(self.cfg.sim.world.clone());
        let rewards = Arc::new(RewardModel::new(self.cfg.sim.reward.clone())?);
        let env = EnvKind::from_number(self.cfg.env)?;
        let end = in_process(self.cfg.actors * 2);
        let hub = Hub::new(HubConfig::for_run(&self.cfg, self.cfg.actors as u32)?);
        let mut handles = Vec::new();
        for id in 0..self.cfg.actors {
            let cfg = ActorConfig {
                actor_id: id as u32,
                env,
                envs: self.cfg.envs_per_actor,
                horizon: self.cfg.horizon,
                seed: sim_core::derive_seed(self.cfg.seed, 1 + id as u64),
                synchronous: self.cfg.max_policy_lag == 0,
            };
            let mut transport = end.connect();
            let (world, rewards) = (world.clone(), rewards.clone());
            let resume = self.actor_states.get(&(id as u32)).cloned();
            hub.register_in_process(id as u32);
            handles.push(std::thread::spawn(move || -> anyhow::Result<()> {
                let mut actor = match resume {
                    Some(state) => ActorLoop::resume(
                        cfg,
                        world,
                        rewards,
                        state,
                        &mut transport,
                        Device::default(),
                    )?,
                    None => ActorLoop::new(cfg, world, rewards, &mut transport, Device::default())?,
                };
                actor.run(&mut transport)?;
                Ok(())
            }));
        }
        let mut source = Threads {
            end: &end,
            hub,
            handles: &handles,
        };
        let result = self.run_on(&mut source, stop, on_update);
        end.close();
        for h in handles {
            match h.join() {
                Ok(r) => r?,
                Err(_) => anyhow::bail!("an actor thread panicked"),
            }
        }
        result
    }

    /// The training loop over any [`Source`]; checkpoints as configured and once more at the
    /// end. The source's policy is published before the first chunk is awaited.
    pub fn run_on(
        &mut self,
        source: &mut dyn Source,
        stop: &AtomicBool,
        mut on_update: impl FnMut(&Progress),
    ) -> anyhow::Result<RunSummary> {
        let start = Instant::now();
        let mut recorder = crate::metrics::Recorder::default();
        source.publish(self.policy_update());
        // The counters as they stand, so that a resumed run which has already spent its
        // budget reports them rather than zeros.
        let mut last = self.progress(start, 0.0, UpdateStats::default(), 0.0);
        let target = self.batch_transitions();
        let base = (self.stale_dropped, self.rejected);
        let result = (|| -> anyhow::Result<()> {
            while !self.done() && !stop.load(Ordering::Relaxed) {
                let mut chunks: Vec<RolloutChunk> = Vec::new();
                let mut transitions = 0;
                while transitions < target {
                    if stop.load(Ordering::Relaxed) {
                        return Ok(());
                    }
                    // A chunk fresh when it arrived can go stale while it waits for the update.
                    if let Some(chunk) = source.next(Duration::from_millis(200))?
                        && source.hub().fresh_for_update(&chunk, self.version)
                    {
                        transitions += chunk.len();
                        chunks.push(chunk);
                    }
                }
                chunks.sort_by_key(|c| (c.actor_id, c.sequence));
                self.take_resume_states(source, &chunks);
                let (episodes_before, steps_before) = (self.episodes.len(), self.env_steps);
                self.count_refusals(source.hub(), base);
                let it = self.iterate(&mut chunks);
                let every = self.cfg.checkpoint_every;
                if every > 0 && self.version.is_multiple_of(every) && !self.done() {
                    self.save_checkpoint()?;
                }
                source.publish(self.policy_update());
                last = self.progress(start, it.explained_variance, it.stats, it.update_seconds);
                recorder.record(
                    &last,
                    &self.episodes[episodes_before..],
                    self.env_steps - steps_before,
                );
                on_update(&last);
            }
            Ok(())
        })();
        if result.is_ok() {
            self.save_checkpoint()?;
        }
        result?;
        Ok(self.summary(start, last))
    }

    /// What the run reports: Table 3 over its budget's episodes, `last`, the time since
    /// `start`.
    fn summary(&self, start: Instant, last: Progress) -> RunSummary {
        let e = self
            .cfg
            .episodes
            .filter(|&e| e > 0)
            .map_or(self.outcomes.len(), |e| {
                (e as usize).min(self.outcomes.len())
            });
        RunSummary {
            table3: table3(&self.outcomes[..e], 100),
            last,
            seconds: start.elapsed().as_secs_f64(),
        }
    }

    /// The trained actor-critic (inference copy).
    pub fn model(&self) -> ActorCritic {
        self.model.as_ref().expect("model").valid()
    }
}
