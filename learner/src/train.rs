//! The learner: the update loop over a [`Source`] of chunks — actor threads in this process
//! ([`Trainer::run`], in `inproc`) or actor processes over shared memory and gRPC
//! ([`crate::cluster`]) — with the PPO state, checkpoints and the run's counters. What a run
//! is asked to do is [`crate::config`]; what it reports, [`crate::progress`].
//!
//! Each update: gather chunks until the batch holds `actors × envs_per_actor × horizon`
//! transitions, from whichever actors sent them (sorted by actor id and sequence, so a
//! seeded synchronous run over in-process actors is deterministic), drop chunks older than
//! `max_policy_lag` versions (counted), normalise observations with the very normaliser
//! snapshot the actor used, scale rewards, bootstrap values with the learner's critic
//! (V(final observation) on truncation, 0 on termination), GAE, PPO epochs, then publish the
//! next policy blob (weights + normaliser).

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Tensor, TensorData};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use actor::ActorResume;
use policy::gaussian::log_prob_f32;
use policy::{
    ActorCritic, Device, LoadedPolicy, ObsNormalizer, PolicyBlob, PolicyHeader, Preset,
    flat_parameters,
};
use proto::{EpisodeOutcome, EpisodeReport, PolicyUpdate, RolloutChunk};
use sim_core::{
    ACTION_DIM, EnvKind, Outcome, RewardModel, RunningTable3, STATE_DIM, World, mirror_action,
    mirror_state,
};

use crate::checkpoint::{CHECKPOINT_VERSION, Checkpoint, LearnerState};
use crate::config::{LocalTransport, TrainConfig};
use crate::fused::FusedPpo;
use crate::gae::{boundaries, explained_variance, gae, next_values};
use crate::health::{Component, Heartbeat, TRAINER_STALL};
use crate::hub::{Hub, RejectReason};
use crate::ppo::{self, Batch, Engine, PpoConfig, UpdateStats};
use crate::progress::{Iteration, Progress, RunSummary, Validation, WINDOW, last_window};
use crate::reward_scale::RewardScaler;
use crate::run_dir::{EpisodeLog, RunDirError};

mod inproc;

/// Relative difference allowed between a log π(a | s) an actor reported and the learner's
/// recomputation: the same network in the same precision, batched differently.
const LOG_PROB_TOLERANCE: f32 = 1e-3;

/// Seed stream of the validation episodes, apart from the run's others (and from the test
/// seeds `learner eval` is given).
const VALIDATION_SEED: u64 = 0x7A11_DA7E;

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

/// The learner: model, optimiser, normaliser snapshots, reward scaler, counters.
pub struct Trainer {
    cfg: TrainConfig,
    preset: Preset,
    device: Device,
    model: Option<ActorCritic>,
    optim: Optimiser,
    normalizer: ObsNormalizer,
    snapshots: BTreeMap<u64, ObsNormalizer>,
    scaler: RewardScaler,
    rng: rand_pcg::Pcg64Mcg,
    version: u64,
    env_steps: u64,
    /// Table 3 over every finished episode.
    table3: RunningTable3,
    /// Table 3 as of the episode that reached the episode budget, once episodes past it
    /// have finished in the same update.
    table3_at_budget: Option<RunningTable3>,
    /// Episodes not yet in the episode log (all of them when there is none).
    episodes: Vec<EpisodeReport>,
    episode_log: Option<EpisodeLog>,
    stale_dropped: u64,
    rejected: u64,
    actor_states: BTreeMap<u32, ActorResume>,
    exact: bool,
    checkpoint_dir: Option<PathBuf>,
    heartbeat: Arc<Heartbeat>,
    /// The best validated policy so far and its validation (runs that validate).
    selected: Option<(Validation, Vec<u8>)>,
}

/// A chunk's mirror images: the batch rows, and the features the normaliser learns from.
struct MirrorImages {
    features: Vec<f32>,
    rows: Batch,
}

/// What runs the update and holds Adam's state (`ppo.engine` resolved).
enum Optimiser {
    /// burn's optimiser over the model's own parameters.
    Burn(ModuleOptimizer),
    /// The fused path: its working copy of the weights and its Adam state; the model gets
    /// the weights after every update.
    Fused(Box<FusedPpo>),
}

impl Optimiser {
    /// The optimiser for `cfg` over `model`, with the Adam state of `adam` (a checkpoint's
    /// `optimizer.bpk`) when given.
    fn new(
        cfg: &TrainConfig,
        model: &ActorCritic,
        preset: &Preset,
        adam: Option<Vec<u8>>,
    ) -> anyhow::Result<Self> {
        if cfg.ppo.engine.resolve() == Engine::Fused {
            let width = cfg.encoding.width(STATE_DIM);
            let mut fused =
                FusedPpo::from_model(model, preset, width, ACTION_DIM, adam.as_deref())?;
            fused.choose_threads(cfg.update_rows() / cfg.ppo.minibatches.max(1), &cfg.ppo);
            return Ok(Self::Fused(Box::new(fused)));
        }
        let optim = ppo::adam(&cfg.ppo);
        Ok(Self::Burn(match adam {
            Some(bytes) => optim.from_bytes(Bytes::from_bytes_vec(bytes))?,
            None => optim,
        }))
    }

    /// Adam's state in burn's optimiser-record layout (`optimizer.bpk`).
    fn record(&self) -> anyhow::Result<Vec<u8>> {
        Ok(match self {
            Self::Burn(optim) => optim.into_bytes()?.to_vec(),
            Self::Fused(fused) => fused.adam_record()?,
        })
    }
}

/// The outcomes of a format-1 checkpoint's `outcomes` letters.
fn parse_outcomes(letters: &str) -> anyhow::Result<Vec<Outcome>> {
    letters
        .chars()
        .map(|c| {
            Outcome::from_letter(c).ok_or_else(|| {
                anyhow::anyhow!("checkpoint learner.json: `{c}` in outcomes is not A, C or T")
            })
        })
        .collect()
}

/// The checkpoint's Table 3 — format 2's, checked, or format 1's folded from its letters (or
/// its episodes) — and its state at the episode budget the checkpoint's run had.
fn table3_of(s: &mut LearnerState) -> anyhow::Result<(RunningTable3, Option<RunningTable3>)> {
    if let Some(t) = s.table3.take() {
        let at_budget = s.table3_at_budget.take();
        for t in std::iter::once(&t).chain(&at_budget) {
            t.check()
                .map_err(|why| anyhow::anyhow!("checkpoint learner.json: {why}"))?;
            anyhow::ensure!(
                t.window() == WINDOW,
                "checkpoint learner.json: Table 3 over windows of {}, not {WINDOW}",
                t.window()
            );
        }
        anyhow::ensure!(
            at_budget
                .as_ref()
                .is_none_or(|b| b.episodes() <= t.episodes()),
            "checkpoint learner.json: Table 3 at the budget is ahead of the run's"
        );
        return Ok((t, at_budget));
    }
    let outcomes = if s.outcomes.is_empty() {
        // Written before outcomes were kept apart: `episodes` holds every episode.
        s.episodes.iter().map(|e| outcome(e.outcome)).collect()
    } else {
        parse_outcomes(&std::mem::take(&mut s.outcomes))?
    };
    let budget = s.config.episodes.filter(|&b| b > 0).map(|b| b as usize);
    let (mut t, mut at_budget) = (RunningTable3::new(WINDOW), None);
    for o in outcomes {
        t.push(o);
        if Some(t.episodes()) == budget {
            at_budget = Some(t.clone());
        }
    }
    Ok((t, at_budget))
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
        let preset = cfg.validate()?;
        let device = Device::default().autodiff();
        let width = cfg.encoding.width(STATE_DIM);
        let mut model = ActorCritic::new(&preset, width, ACTION_DIM, cfg.seed, &device);
        model.actor = model.actor.with_log_std(cfg.init_log_std);
        let normalizer = ObsNormalizer::new(width);
        let mut snapshots = BTreeMap::new();
        snapshots.insert(0, normalizer.clone());
        Ok(Self {
            optim: Optimiser::new(&cfg, &model, &preset, None)?,
            scaler: RewardScaler::new(cfg.ppo.gamma as f64, cfg.ppo.reward_clip),
            rng: ppo::shuffle_rng(sim_core::derive_seed(cfg.seed, 0x5EED)),
            preset,
            device,
            model: Some(model),
            normalizer,
            snapshots,
            version: 0,
            env_steps: 0,
            table3: RunningTable3::new(WINDOW),
            table3_at_budget: None,
            episodes: Vec::new(),
            episode_log: None,
            stale_dropped: 0,
            rejected: 0,
            actor_states: BTreeMap::new(),
            exact: true,
            checkpoint_dir: None,
            heartbeat: Heartbeat::new(None),
            selected: None,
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
        let (table3, at_budget) = table3_of(&mut s)?;
        if episodes.is_some() || steps.is_some() {
            s.config.episodes = episodes;
            s.config.steps = steps;
        }
        // A checkpoint from before encodings or activations existed names none in its
        // config; its policy blob says what the network reads and how.
        let header = PolicyBlob::decode(&ckpt.policy)
            .map_err(|e| anyhow::anyhow!("checkpoint policy.blob: {e}"))?
            .header;
        s.config.encoding = header.encoding;
        s.config.activation = header.preset.activation;
        // Likewise the controller under the network: the one it was trained on, so that a
        // resumed run goes on as it would have without the stop.
        s.config.prior_revision = header.prior_revision;
        let preset = s.config.validate()?;
        // The blob's widths are checked against its weights; the config's are only text, and
        // the zeroed model below is allocated from them.
        anyhow::ensure!(
            preset.hidden == header.preset.hidden,
            "checkpoint: learner.json names the network {:?}, policy.blob holds {:?}",
            preset.hidden,
            header.preset.hidden
        );
        let done = table3.episodes() as u64;
        let table3_at_budget = match s.config.episodes.filter(|&b| b > 0) {
            Some(b) if b > done => None,
            Some(b) if b == done => Some(table3.clone()),
            Some(b) => {
                let kept = at_budget.filter(|t| t.episodes() as u64 == b);
                anyhow::ensure!(
                    kept.is_some(),
                    "the run has trained {done} episodes: a budget of {b} would end it in the \
                     past (give --episodes {done} or more)"
                );
                kept
            }
            None => None,
        };
        let selected = match (s.selected.clone(), ckpt.selected) {
            (Some(v), Some(blob)) => Some((v, blob)),
            (None, None) => None,
            _ => anyhow::bail!("checkpoint: selected.blob and its validation come together"),
        };
        anyhow::ensure!(
            table3.episodes() >= s.episodes.len(),
            "checkpoint learner.json: {} episodes in Table 3 but {} not yet logged",
            table3.episodes(),
            s.episodes.len()
        );
        let device = Device::default().autodiff();
        let width = s.config.encoding.width(STATE_DIM);
        let fresh = ActorCritic::zeroed(&preset, width, ACTION_DIM, &device);
        let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(ckpt.model))
            .map_err(|e| anyhow::anyhow!("checkpoint model.bpk: {e}"))?;
        let model = fresh
            .try_load_record(record)
            .map_err(|e| anyhow::anyhow!("checkpoint model.bpk does not fit the preset: {e}"))?;
        let optim = Optimiser::new(&s.config, &model, &preset, Some(ckpt.optimizer))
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
            table3,
            table3_at_budget,
            episodes: s.episodes,
            episode_log: None,
            stale_dropped: s.stale_dropped,
            rejected: s.rejected,
            actor_states: s.actors.into_iter().map(|a| (a.actor_id, a)).collect(),
            exact: s.exact,
            checkpoint_dir: None,
            heartbeat: Heartbeat::new(None),
            selected,
            cfg: s.config,
        })
    }

    /// What backs the health of `fuzzynav.v1.Learner`: this trainer's thread, which beats
    /// while it waits for chunks and at every PPO minibatch step.
    pub fn health(&self) -> Component {
        Component {
            service: "fuzzynav.v1.Learner",
            heartbeat: self.heartbeat.clone(),
            stall: TRAINER_STALL,
        }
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
            .record()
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
                table3: Some(self.table3.clone()),
                table3_at_budget: self.table3_at_budget.clone(),
                outcomes: String::new(),
                episodes: self.episodes.clone(),
                actors: self.actor_states.values().cloned().collect(),
                exact: self.exact,
                selected: self.selected.as_ref().map(|(v, _)| v.clone()),
            },
            model: model.to_vec(),
            optimizer,
            policy: self.policy_blob(),
            selected: self.selected.as_ref().map(|(_, b)| b.clone()),
        })
    }

    fn save_checkpoint(&mut self) -> anyhow::Result<()> {
        if let Some(dir) = &self.checkpoint_dir {
            // The rows the checkpoint counts as logged are on disk before it is.
            if let Some(log) = &mut self.episode_log {
                log.sync()?;
            }
            self.checkpoint()?.save(dir)?;
        }
        Ok(())
    }

    /// The current policy, ready to act as its actors act, from the trainer's own weights
    /// (no blob encoded and decoded).
    fn current_policy(&self) -> anyhow::Result<LoadedPolicy> {
        let actor = self.model.as_ref().expect("model").actor.valid();
        Ok(LoadedPolicy::from_parts(
            actor,
            self.cfg.encoding,
            self.normalizer.clone(),
            self.version,
            STATE_DIM,
            ACTION_DIM,
        )?
        .with_prior(self.cfg.prior, self.cfg.prior_gain, self.cfg.prior_revision))
    }

    /// The current policy as an encoded blob.
    pub fn policy_blob(&self) -> Vec<u8> {
        let actor = self.model.as_ref().expect("model").actor.valid();
        let header = PolicyHeader {
            preset: self.preset.clone(),
            encoding: self.cfg.encoding,
            prior: self.cfg.prior,
            prior_gain: self.cfg.prior_gain,
            prior_revision: self.cfg.prior_revision,
            obs_dim: STATE_DIM,
            action_dim: ACTION_DIM,
            version: self.version,
            normalizer: self.normalizer.clone(),
        };
        PolicyBlob::new(&actor, header)
            .expect("a fresh record always serialises")
            .encode()
    }

    /// The finished episodes not yet written to the episode log, in order: every episode
    /// of the run when there is no log ([`Trainer::log_episodes_to`]).
    pub fn episodes(&self) -> &[EpisodeReport] {
        &self.episodes
    }

    /// How many of the run's episodes the episode log should already hold: those before
    /// [`Trainer::episodes`].
    pub fn logged_episodes(&self) -> u64 {
        (self.table3.episodes() - self.episodes.len()) as u64
    }

    /// Writes every finished episode to `log` (opened holding
    /// [`Trainer::logged_episodes`] rows) after each update instead of keeping it: episode
    /// reports then no longer pile up in memory and in checkpoints (Table 3 keeps what it
    /// needs in bounded space). The episodes held so far go first.
    pub fn log_episodes_to(&mut self, log: EpisodeLog) -> Result<(), RunDirError> {
        self.episode_log = Some(log);
        self.flush_episode_log()
    }

    /// Appends the held episodes to the log, if there is one. On failure (a full disk) they
    /// stay held — in memory and in checkpoints — and the next update tries again.
    pub fn flush_episode_log(&mut self) -> Result<(), RunDirError> {
        let Some(log) = &mut self.episode_log else {
            return Ok(());
        };
        log.append(&self.episodes)?;
        self.episodes.clear();
        Ok(())
    }

    /// How much of the budget is spent, in [0, 1]: the larger of the episode and step
    /// fractions.
    fn budget_spent(&self) -> f64 {
        let episodes = self
            .cfg
            .episodes
            .filter(|&e| e > 0)
            .map_or(0.0, |e| self.episodes_done() as f64 / e as f64);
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

    /// Whether `chunk`'s actions and log-probabilities could come from the policy it
    /// names: for a chunk of `current` (this trainer's policy: every chunk of a synchronous
    /// run), each log π(a | s) recomputed from its state and action must match what the
    /// actor reported, to float rounding. A chunk of an older policy, whose weights are
    /// gone, passes: the update's ratio clip and its non-finite-step guard bound it.
    fn produced_by(&self, current: &LoadedPolicy, chunk: &RolloutChunk) -> bool {
        if chunk.policy_version != self.version {
            return true;
        }
        let means = current.means(&chunk.observations, &Device::default());
        let log_std = current.log_std();
        means
            .chunks_exact(ACTION_DIM)
            .zip(chunk.actions.chunks_exact(ACTION_DIM))
            .zip(&chunk.log_probs)
            .all(|((mean, action), &reported)| {
                let lp = policy::gaussian::log_prob_f32(mean, log_std, action);
                (lp - reported).abs() <= LOG_PROB_TOLERANCE * (1.0 + lp.abs())
            })
    }

    /// The environment the run collects in now: the curriculum's first until its warm-up
    /// episodes are done, then the run's.
    pub fn phase_env(&self) -> u8 {
        let c = &self.cfg;
        if c.warmup_episodes > 0 && self.episodes_done() < c.warmup_episodes {
            c.warmup_env
        } else {
            c.env
        }
    }

    /// Training episodes finished so far.
    fn episodes_done(&self) -> u64 {
        self.table3.episodes() as u64
    }

    /// Counts one finished episode, and keeps Table 3 as it stands when the episode budget
    /// is reached.
    fn record(&mut self, o: Outcome) {
        self.table3.push(o);
        if self.cfg.episodes.filter(|&b| b > 0) == Some(self.episodes_done()) {
            self.table3_at_budget = Some(self.table3.clone());
        }
    }

    fn done(&self) -> bool {
        self.cfg
            .budget_reached(self.episodes_done(), self.env_steps)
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
        self.cfg.batch_transitions()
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
        // burn's critic, off the autodiff graph, only where it computes the values.
        let critic = matches!(self.optim, Optimiser::Burn(_))
            .then(|| self.model.as_ref().expect("model").critic.valid());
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
            let v: Vec<f32> = match &mut self.optim {
                Optimiser::Fused(fused) => fused.values(&normalized, rows),
                Optimiser::Burn(_) => {
                    let x = Tensor::<2>::from_data(
                        TensorData::new(normalized.clone(), [rows, width]),
                        &inference,
                    );
                    critic
                        .as_ref()
                        .expect("burn's critic")
                        .forward(x)
                        .into_data()
                        .try_to_vec()
                        .expect("f32 values")
                }
            };
            let (values, rest) = v.split_at(len);
            let (last, trunc) = rest.split_at(n);
            let next = next_values(
                n,
                &chunk.terminated,
                &chunk.truncation_index,
                values,
                last,
                trunc,
            );
            let boundary = boundaries(&chunk.terminated, &chunk.truncated);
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
            // The network is trained on what it adds to the prior's action (policy::prior).
            let at = batch.actions.len();
            batch.actions.extend_from_slice(&chunk.actions);
            self.cfg.prior.add(
                self.cfg.prior_revision,
                self.cfg.prior_gain,
                &chunk.observations,
                STATE_DIM,
                &mut batch.actions[at..],
                -1.0,
            );
            batch.log_probs.extend_from_slice(&chunk.log_probs);
            batch.advantages.extend_from_slice(&adv);
            batch.returns.extend_from_slice(&returns);
            batch.values.extend_from_slice(values);
            all_values.extend_from_slice(values);
            all_returns.extend_from_slice(&returns);
            self.normalizer.stats.update(&features[..len * width]);
            if self.cfg.mirror {
                let mirrored = self.mirror_images(chunk, &norm, &adv, &returns);
                self.normalizer.stats.update(&mirrored.features);
                batch.append(mirrored.rows);
            }
            self.env_steps += len as u64;
            for e in chunk.episodes.drain(..) {
                self.record(outcome(e.outcome));
                self.episodes.push(e);
            }
        }
        (batch, explained_variance(&all_values, &all_returns))
    }

    /// The mirror images of `chunk`'s transitions (`sim_core::symmetry`), as rows of the
    /// update's batch: the mirrored state, normalised as the chunk's own were; the mirrored
    /// action less the prior's action in the mirrored state; its log-probability and value
    /// under the policy being updated (the one that collected the chunk, in a synchronous
    /// run; with `max_policy_lag` above 0 the current one stands in for an older one); and
    /// the original's advantage and return, which the mirror image earns alike (up to Eq.
    /// 10's one asymmetry at Wz = 0).
    fn mirror_images(
        &mut self,
        chunk: &RolloutChunk,
        norm: &ObsNormalizer,
        advantages: &[f32],
        returns: &[f32],
    ) -> MirrorImages {
        let len = chunk.len();
        let encoding = self.cfg.encoding;
        let width = encoding.width(STATE_DIM);
        let states: Vec<f32> = chunk.observations[..len * STATE_DIM]
            .chunks_exact(STATE_DIM)
            .flat_map(|s| mirror_state(s.try_into().expect("checked state width")))
            .collect();
        let features = encoding.encode(&states, STATE_DIM);
        let mut observations = vec![0.0; features.len()];
        norm.normalize(&features, &mut observations);
        let mut actions: Vec<f32> = chunk.actions[..len * ACTION_DIM]
            .chunks_exact(ACTION_DIM)
            .flat_map(|a| mirror_action(a.try_into().expect("checked action width")))
            .collect();
        self.cfg.prior.add(
            self.cfg.prior_revision,
            self.cfg.prior_gain,
            &states,
            STATE_DIM,
            &mut actions,
            -1.0,
        );
        let (means, log_std, values) = match &mut self.optim {
            Optimiser::Fused(fused) => (
                fused.means(&observations, len),
                fused.log_std().to_vec(),
                fused.values(&observations, len),
            ),
            Optimiser::Burn(_) => {
                let model = self.model.as_ref().expect("model");
                let (actor, critic) = (model.actor.valid(), model.critic.valid());
                let x = Tensor::<2>::from_data(
                    TensorData::new(observations.clone(), [len, width]),
                    &self.device.clone().inner(),
                );
                let floats = |t: TensorData| t.try_to_vec::<f32>().expect("f32 values");
                (
                    floats(actor.forward(x.clone()).into_data()),
                    floats(actor.log_std().into_data()),
                    floats(critic.forward(x).into_data()),
                )
            }
        };
        let log_probs = means
            .chunks_exact(ACTION_DIM)
            .zip(actions.chunks_exact(ACTION_DIM))
            .map(|(m, a)| log_prob_f32(m, &log_std, a))
            .collect();
        MirrorImages {
            features,
            rows: Batch {
                obs_dim: width,
                action_dim: ACTION_DIM,
                observations,
                actions,
                log_probs,
                advantages: advantages.to_vec(),
                returns: returns.to_vec(),
                values,
            },
        }
    }

    fn progress(
        &self,
        start: Instant,
        ev: f64,
        update: UpdateStats,
        update_seconds: f64,
    ) -> Progress {
        let (arrival_rate, crash_rate, score_last100) = last_window(&self.table3.recent());
        Progress {
            version: self.version,
            env_steps: self.env_steps,
            episodes: self.episodes_done(),
            arrival_rate,
            crash_rate,
            score_last100,
            steps_per_second: self.env_steps as f64 / start.elapsed().as_secs_f64().max(1e-9),
            stale_dropped: self.stale_dropped,
            rejected: self.rejected,
            explained_variance: ev,
            update,
            update_seconds,
            validation: None,
        }
    }

    /// One PPO iteration on accepted chunks (sorted by actor id): assemble the batch, run the
    /// update, advance the version and keep the normaliser snapshot actors will use.
    /// An error, and nothing published, when the update left non-finite weights.
    pub fn iterate(&mut self, chunks: &mut [RolloutChunk]) -> anyhow::Result<Iteration> {
        let t0 = Instant::now();
        let (batch, explained_variance) = self.assemble(chunks);
        let t1 = Instant::now();
        let model = self.model.take().expect("model");
        let ppo = self.ppo_now();
        let actor_learns = ppo.trains_actor(self.version);
        let heartbeat = self.heartbeat.clone();
        let (model, stats) = match &mut self.optim {
            Optimiser::Fused(fused) => {
                let stats = ppo::update_fused(
                    fused,
                    &batch,
                    &ppo,
                    actor_learns,
                    &mut self.rng,
                    &mut || heartbeat.beat(),
                );
                (fused.write_into(model), stats)
            }
            Optimiser::Burn(optim) => ppo::update(
                model,
                optim,
                &batch,
                &ppo,
                actor_learns,
                &mut self.rng,
                &self.device,
                &mut || heartbeat.beat(),
            ),
        };
        if !flat_parameters(&model).iter().all(|w| w.is_finite()) {
            let why = format!(
                "update {} left non-finite weights; nothing was published, and the last good \
                 checkpoint is the one to resume from",
                self.version + 1
            );
            self.heartbeat.fail(why.clone());
            anyhow::bail!(why);
        }
        if stats.steps == 0 && stats.skipped_steps > 0 {
            self.heartbeat.fail(format!(
                "update {} skipped every minibatch step: its losses or gradients were not finite",
                self.version + 1
            ));
        } else {
            self.heartbeat.recover();
        }
        if !actor_learns && ppo.trains_actor(self.version + 1) {
            tracing::info!(
                updates = ppo.critic_warmup_updates,
                "the critic's warm-up is over: the actor learns from the next update"
            );
        }
        if stats.skipped_steps > 0 {
            tracing::warn!(
                skipped = stats.skipped_steps,
                version = self.version + 1,
                "minibatch steps with a non-finite loss or gradient skipped"
            );
            metrics::counter!(proto::metrics::SKIPPED_STEPS).increment(stats.skipped_steps as u64);
        }
        self.model = Some(model);
        let t2 = Instant::now();
        self.version += 1;
        self.snapshots.insert(self.version, self.normalizer.clone());
        let keep_from = self.version.saturating_sub(self.cfg.max_policy_lag);
        self.snapshots.retain(|v, _| *v >= keep_from);
        Ok(Iteration {
            stats,
            explained_variance,
            assemble_seconds: (t1 - t0).as_secs_f64(),
            update_seconds: (t2 - t1).as_secs_f64(),
        })
    }

    /// The current policy, ready to publish.
    pub fn policy_update(&self) -> PolicyUpdate {
        PolicyUpdate {
            version: self.version,
            blob: Arc::new(self.policy_blob()),
        }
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
        let phase = self.phase_env();
        let result = (|| -> anyhow::Result<()> {
            while !self.done() && self.phase_env() == phase && !stop.load(Ordering::Relaxed) {
                let current = self.current_policy()?;
                let mut chunks: Vec<RolloutChunk> = Vec::new();
                let mut transitions = 0;
                while transitions < target {
                    if stop.load(Ordering::Relaxed) {
                        return Ok(());
                    }
                    self.heartbeat.beat();
                    // A chunk fresh when it arrived can go stale while it waits for the update.
                    if let Some(chunk) = source.next(Duration::from_millis(200))?
                        && source.hub().fresh_for_update(&chunk, self.version)
                        && (self.produced_by(&current, &chunk) || {
                            source.hub().refuse_for_update();
                            false
                        })
                    {
                        transitions += chunk.len();
                        chunks.push(chunk);
                    }
                }
                chunks.sort_by_key(|c| (c.actor_id, c.sequence));
                self.take_resume_states(source, &chunks);
                let (episodes_before, steps_before) = (self.episodes.len(), self.env_steps);
                self.count_refusals(source.hub(), base);
                // The running returns of actors the hub has forgotten (gone for good, or
                // back under another id) would otherwise stay in memory and in every
                // checkpoint for the rest of the run: one stream per actor ever seen.
                let known = source.hub().actors();
                self.scaler.returns.retain(|id, _| known.contains_key(id));
                let it = self.iterate(&mut chunks)?;
                let fresh = self.episodes[episodes_before..].to_vec();
                if let Err(e) = self.flush_episode_log() {
                    tracing::warn!(error = %e, "writing episodes.csv failed; the episodes stay held");
                }
                let validation = self.validate_if_due()?;
                let every = self.cfg.checkpoint_every;
                if every > 0
                    && self.version.is_multiple_of(every)
                    && !self.done()
                    && let Err(e) = self.save_checkpoint()
                {
                    // A full disk or a hiccup must not end a run of days: the last good
                    // checkpoint stays, and the next period tries again.
                    tracing::warn!(error = %e, version = self.version, "periodic checkpoint failed");
                    metrics::counter!(proto::metrics::CHECKPOINT_FAILURES).increment(1);
                }
                source.publish(self.policy_update());
                last = self.progress(start, it.explained_variance, it.stats, it.update_seconds);
                last.validation = validation;
                recorder.record(&last, &fresh, self.env_steps - steps_before);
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
        RunSummary {
            table3: self
                .table3_at_budget
                .as_ref()
                .unwrap_or(&self.table3)
                .table(),
            last,
            seconds: start.elapsed().as_secs_f64(),
            selected: self.selected.as_ref().map(|(v, _)| v.clone()),
        }
    }

    /// Validates the current policy when a validation is due (every `validate_every`
    /// updates and when the budget is spent) and keeps it when it scores at least as well
    /// as the best so far; returns the validation when there was one.
    fn validate_if_due(&mut self) -> anyhow::Result<Option<Validation>> {
        let episodes = self.cfg.validation_episodes;
        if episodes == 0 || !(self.version.is_multiple_of(self.cfg.validate_every) || self.done()) {
            return Ok(None);
        }
        let device = Device::default();
        let policy = self.current_policy()?;
        let mut world = World::new(
            Arc::new(self.cfg.sim.world.clone()),
            Arc::new(RewardModel::new(self.cfg.sim.reward.clone())?),
            EnvKind::from_number(self.cfg.env)?,
            1,
        )?;
        let seed = sim_core::derive_seed(self.cfg.seed, VALIDATION_SEED);
        let summaries = sim_core::evaluate(&mut world, episodes, seed, |s| {
            let m = policy.means(s, &device);
            [m[0], m[1]]
        })?;
        let count = |o: Outcome| summaries.iter().filter(|e| e.outcome == o).count() as u32;
        let v = Validation {
            version: self.version,
            episodes: episodes as u32,
            arrived: count(Outcome::Arrived),
            crashed: count(Outcome::Crashed),
        };
        tracing::info!(
            version = v.version,
            arrived = v.arrived,
            crashed = v.crashed,
            "validated"
        );
        if self
            .selected
            .as_ref()
            .is_none_or(|(best, _)| v.score() >= best.score())
        {
            self.selected = Some((v.clone(), self.policy_blob()));
        }
        Ok(Some(v))
    }

    /// The run's policy as an encoded blob: the best validated one in a run that
    /// validates, else the current one.
    pub fn selected_policy_blob(&self) -> Vec<u8> {
        match &self.selected {
            Some((_, blob)) => blob.clone(),
            None => self.policy_blob(),
        }
    }

    /// The trained actor-critic (inference copy).
    pub fn model(&self) -> ActorCritic {
        self.model.as_ref().expect("model").valid()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::Prior;
    use policy::prior::PRIOR_REVISION;
    use proto::FORMAT_VERSION;

    fn trainer(episodes: u64) -> Trainer {
        Trainer::new(TrainConfig {
            preset: "8".into(),
            episodes: Some(episodes),
            ppo: PpoConfig {
                epochs: 1,
                minibatches: 1,
                critic_warmup_updates: 0,
                ..PpoConfig::default()
            },
            ..TrainConfig::default()
        })
        .unwrap()
    }

    /// `t` with its update on `engine`: a fresh optimiser of that engine.
    fn on_engine(mut t: Trainer, engine: Engine) -> Trainer {
        t.cfg.ppo.engine = engine;
        t.optim = Optimiser::new(
            &t.cfg,
            t.model.as_ref().unwrap(),
            &t.cfg.validate().unwrap(),
            None,
        )
        .unwrap();
        t
    }

    /// Two environments × two steps of version 0; env 1 crashes at its second step.
    pub(super) fn chunk() -> RolloutChunk {
        let state = [1.0, -0.5, 1.118, -0.46, 0.3, 0.1, 0.05, 0.5, 0.5, 0.4, 0.5];
        RolloutChunk {
            format_version: FORMAT_VERSION,
            actor_id: 0,
            sequence: 0,
            policy_version: 0,
            learner_session: 0,
            num_envs: 2,
            horizon: 2,
            obs_dim: STATE_DIM as u32,
            action_dim: ACTION_DIM as u32,
            observations: state.repeat(4),
            actions: vec![0.1; 4 * ACTION_DIM],
            log_probs: vec![-1.0; 4],
            rewards: vec![0.5, 0.5, 0.5, -1000.0],
            terminated: vec![0, 0, 0, 1],
            truncated: vec![0; 4],
            truncation_index: vec![],
            truncation_observations: vec![],
            last_observations: state.repeat(2),
            episodes: vec![EpisodeReport {
                env: 1,
                outcome: EpisodeOutcome::Crashed,
                crash_cause: Some("contact".into()),
                episode_return: -999.5,
                length: 2,
                arrival_time: None,
                distance_travelled: 0.05,
            }],
        }
    }

    #[test]
    fn an_iteration_trains_on_the_chunk_and_counts_its_steps_and_episodes() {
        let mut t = trainer(10);
        let before = t.policy_blob();
        let it = t.iterate(&mut [chunk()]).unwrap();
        assert_eq!(t.version(), 1);
        assert_eq!(t.env_steps, 4);
        assert_eq!(
            t.table3.table().all,
            sim_core::table3(&[Outcome::Crashed], 100).all
        );
        assert_eq!(t.episodes().len(), 1);
        assert!(it.stats.policy_loss.is_finite() && it.stats.value_loss.is_finite());
        assert_ne!(t.policy_blob(), before, "the update changed the policy");
        // Actors of the new version normalise with the statistics as of this update.
        assert_eq!(t.snapshots.keys().copied().collect::<Vec<_>>(), [1]);
    }

    #[test]
    fn a_chunk_of_the_current_policy_must_hold_the_log_probs_that_policy_gives() {
        let t = trainer(10);
        let device = Device::default();
        let current = t.current_policy().unwrap();
        // The same policy as the one its actors load from the published blob.
        let loaded =
            LoadedPolicy::from_blob(&t.policy_blob(), STATE_DIM, ACTION_DIM, &device).unwrap();
        let probe = chunk().observations;
        assert_eq!(
            current.means(&probe, &device),
            loaded.means(&probe, &device)
        );
        let mut honest = chunk();
        let means = current.means(&honest.observations, &device);
        honest.log_probs = means
            .chunks_exact(ACTION_DIM)
            .zip(honest.actions.chunks_exact(ACTION_DIM))
            .map(|(m, a)| policy::gaussian::log_prob_f32(m, current.log_std(), a))
            .collect();
        assert!(t.produced_by(&current, &honest));
        // A log-probability of −10 000 makes the ratio e^10 000: refused.
        let mut forged = honest.clone();
        forged.log_probs[2] = -1e4;
        assert!(!t.produced_by(&current, &forged));
        // So is an action the policy would practically never sample beside its log-prob.
        let mut far = honest.clone();
        far.actions[0] = 1e3;
        assert!(!t.produced_by(&current, &far));
        // A chunk of an older policy cannot be recomputed and passes to the update's guards.
        forged.policy_version = 5;
        let mut t = t;
        t.version = 6;
        assert!(t.produced_by(&current, &forged));
    }

    #[test]
    fn a_chunks_mirror_images_are_assembled_as_the_mirrored_chunk_would_be() {
        for engine in [Engine::Fused, Engine::Burn] {
            let with_mirror = |mirror| {
                let mut t = trainer(10);
                t.cfg.mirror = mirror;
                on_engine(t, engine)
            };
            let device = Device::default();
            let mut original = chunk();
            // Distinct states and actions, so that a row taken from the wrong place shows.
            for (k, s) in original
                .observations
                .chunks_exact_mut(STATE_DIM)
                .enumerate()
            {
                s[1] -= 0.3 * k as f32;
                s[6] = -0.1 + 0.07 * k as f32;
                s[8] = 0.2 + 0.05 * k as f32;
            }
            for (k, a) in original.actions.iter_mut().enumerate() {
                *a = 0.9 - 0.25 * k as f32;
            }
            // The mirrored chunk as an actor of the current policy would have sent it.
            let current = with_mirror(false).current_policy().unwrap();
            let mut mirrored = original.clone();
            for s in mirrored.observations.chunks_exact_mut(STATE_DIM) {
                let m = mirror_state(s.as_ref().try_into().unwrap());
                s.copy_from_slice(&m);
            }
            for a in mirrored.actions.chunks_exact_mut(ACTION_DIM) {
                let m = mirror_action(a.as_ref().try_into().unwrap());
                a.copy_from_slice(&m);
            }
            let means = current.means(&mirrored.observations, &device);
            mirrored.log_probs = means
                .chunks_exact(ACTION_DIM)
                .zip(mirrored.actions.chunks_exact(ACTION_DIM))
                .map(|(m, a)| log_prob_f32(m, current.log_std(), a))
                .collect();
            let (plain, _) = with_mirror(false).assemble(&mut [original.clone()]);
            let (alone, _) = with_mirror(false).assemble(&mut [mirrored]);
            let (both, _) = with_mirror(true).assemble(&mut [original]);
            let n = plain.len();
            assert_eq!(both.len(), 2 * n, "{engine:?}");
            let w = plain.obs_dim;
            assert_eq!(
                both.observations[..n * w],
                plain.observations[..],
                "{engine:?}"
            );
            assert_eq!(
                both.observations[n * w..],
                alone.observations[..],
                "{engine:?}"
            );
            assert_eq!(
                both.actions[n * ACTION_DIM..],
                alone.actions[..],
                "{engine:?}"
            );
            for (got, want) in both.log_probs[n..].iter().zip(&alone.log_probs) {
                assert!(
                    (got - want).abs() < 1e-4,
                    "{engine:?}: {got} against {want}"
                );
            }
            // Each image earns its original's advantage and return.
            assert_eq!(both.advantages[n..], plain.advantages[..], "{engine:?}");
            assert_eq!(both.returns[n..], plain.returns[..], "{engine:?}");
        }
    }

    #[test]
    fn a_run_with_a_prior_publishes_it_and_trains_the_network_on_what_it_adds() {
        // A share of the controller below the whole, so the gain's place is tested too.
        let with_prior = |prior| {
            let mut t = trainer(10);
            t.cfg.prior = prior;
            t.cfg.prior_gain = [0.5, 0.5];
            t
        };
        let device = Device::default();
        let (mut plain, mut residual) = (with_prior(Prior::None), with_prior(Prior::Baseline));
        let gain = residual.cfg.prior_gain;
        let blob = PolicyBlob::decode(&residual.policy_blob()).unwrap();
        assert_eq!(
            (blob.header.prior, blob.header.prior_gain),
            (Prior::Baseline, gain)
        );
        // A fresh network adds almost nothing: the policy acts as its share of the
        // controller does.
        let loaded =
            LoadedPolicy::from_blob(&residual.policy_blob(), STATE_DIM, ACTION_DIM, &device)
                .unwrap();
        let s = chunk().observations;
        let want = sim_core::Baseline::default().act(s[..STATE_DIM].try_into().unwrap());
        let got = loaded.means(&s[..STATE_DIM], &device);
        assert!(want.iter().all(|w| w.abs() > 0.2), "{want:?}");
        for d in 0..2 {
            assert!(
                (got[d] - gain[d] * want[d]).abs() < 0.05,
                "{got:?} {want:?}"
            );
        }
        // The same chunk with the prior's action added to every action trains the
        // residual run's network as the plain run's (to the rounding of a + b − b).
        let mut shifted = chunk();
        Prior::Baseline.add(
            PRIOR_REVISION,
            gain,
            &shifted.observations,
            STATE_DIM,
            &mut shifted.actions,
            1.0,
        );
        plain.iterate(&mut [chunk()]).unwrap();
        residual.iterate(&mut [shifted]).unwrap();
        let (a, b) = (
            flat_parameters(&plain.model()),
            flat_parameters(&residual.model()),
        );
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(worst < 1e-5, "the weights differ by {worst}");
        assert_ne!(a, flat_parameters(&with_prior(Prior::None).model()));
    }

    #[test]
    fn the_critic_warms_up_alone_and_then_the_actor_learns() {
        for engine in [Engine::Fused, Engine::Burn] {
            let mut t = trainer(10);
            t.cfg.ppo.critic_warmup_updates = 2;
            let mut t = on_engine(t, engine);
            for update in 1..=3 {
                let (actor, critic) = (
                    flat_parameters(&t.model().actor),
                    flat_parameters(&t.model().critic),
                );
                let mut current = chunk();
                current.policy_version = t.version();
                t.iterate(&mut [current]).unwrap();
                let after = t.model();
                assert_ne!(
                    flat_parameters(&after.critic),
                    critic,
                    "{engine:?} {update}"
                );
                let actor_moved = flat_parameters(&after.actor) != actor;
                assert_eq!(actor_moved, update == 3, "{engine:?}: update {update}");
            }
        }
    }

    #[test]
    fn the_learning_rate_anneals_over_the_episode_budget() {
        let mut t = trainer(4);
        let lr = t.cfg.ppo.learning_rate;
        assert_eq!(t.ppo_now().learning_rate, lr);
        for _ in 0..2 {
            t.record(Outcome::Timeout);
        }
        assert!((t.ppo_now().learning_rate - lr / 2.0).abs() < 1e-12);
        for _ in 0..2 {
            t.record(Outcome::Timeout);
        }
        assert!((t.ppo_now().learning_rate - lr * 0.01).abs() < 1e-12);
        assert!(t.done());
        t.cfg.ppo.anneal_lr = false;
        assert_eq!(t.ppo_now().learning_rate, lr);
    }
}
