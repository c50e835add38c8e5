//! The actor loop: collect H steps of N environments with the current policy, send the
//! chunk, pick up newer policies between chunks.

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Instant;

use policy::{Device, LoadedPolicy, PolicyError};
use proto::{EpisodeOutcome, EpisodeReport, FORMAT_VERSION, PolicyUpdate, RolloutChunk};
use sim_core::{
    ACTION_DIM, ConfigError, EnvKind, Outcome, RewardModel, STATE_DIM, StepBatch, VecEnv,
    VecEnvState, WorldConfig,
};

use crate::{Transport, TransportError};

/// What an actor runs.
#[derive(Clone, Debug)]
pub struct ActorConfig {
    /// This actor's id (unique per learner).
    pub actor_id: u32,
    /// Environment 1–4.
    pub env: EnvKind,
    /// Environments stepped together (N).
    pub envs: usize,
    /// Steps per environment per chunk (H).
    pub horizon: usize,
    /// Seed of the environments and of action sampling.
    pub seed: u64,
    /// Wait for a newer policy after every chunk (on-policy and deterministic); otherwise
    /// keep collecting with the newest policy seen.
    pub synchronous: bool,
}

/// Loads a blob for fuzzynav's state and action.
fn load(blob: &[u8], device: &Device) -> Result<LoadedPolicy, PolicyError> {
    LoadedPolicy::from_blob(blob, STATE_DIM, ACTION_DIM, device)
}

/// What an actor needs to continue exactly where it was after its chunk `sequence − 1`:
/// its environments, its sampling RNG and its chunk counter. The policy comes from the
/// learner.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActorResume {
    /// The actor's id.
    pub actor_id: u32,
    /// Sequence number of the next chunk.
    pub sequence: u64,
    /// The environments.
    pub envs: VecEnvState,
    /// The action-sampling RNG.
    pub rng: Pcg64Mcg,
}

/// Where an actor's time went since it started (s): simulation versus inference (the
/// forward pass, sampling and log-probs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CollectTimings {
    /// Environment steps taken (N per step).
    pub env_steps: u64,
    /// Seconds in `VecEnv::step`.
    pub simulation: f64,
    /// Seconds in the forward pass and action sampling.
    pub inference: f64,
}

/// Where one [`ActorLoop::step`] spent its time (s).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ChunkTimings {
    /// Collecting the chunk (simulation and inference).
    pub collect: f64,
    /// Handing it to the transport (waits while the learner pushes back).
    pub send: f64,
    /// Picking up (or, when synchronous, waiting for) the next policy.
    pub policy: f64,
}

/// The running actor: its environments, its policy and its RNG.
pub struct ActorLoop {
    cfg: ActorConfig,
    envs: VecEnv,
    policy: LoadedPolicy,
    device: Device,
    rng: Pcg64Mcg,
    batch: StepBatch,
    obs: Vec<f32>,
    sequence: u64,
    timings: CollectTimings,
}

/// Why the actor loop stopped.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The transport failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// A policy blob could not be loaded.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// The world config was refused.
    #[error(transparent)]
    Config(#[from] ConfigError),
}

fn report(e: &sim_core::EpisodeSummary) -> EpisodeReport {
    EpisodeReport {
        env: e.env.number(),
        outcome: match e.outcome {
            Outcome::Arrived => EpisodeOutcome::Arrived,
            Outcome::Crashed => EpisodeOutcome::Crashed,
            Outcome::Timeout | Outcome::Running => EpisodeOutcome::Timeout,
        },
        crash_cause: e.crash_cause.map(|c| c.as_str().to_string()),
        episode_return: e.episode_return,
        length: e.length,
        arrival_time: e.arrival_time,
        distance_travelled: e.distance_travelled,
    }
}

impl ActorLoop {
    /// Builds the environments and loads the first policy (waiting for it).
    pub fn new(
        cfg: ActorConfig,
        world: Arc<WorldConfig>,
        rewards: Arc<RewardModel>,
        transport: &mut dyn Transport,
        device: Device,
    ) -> Result<Self, ActorError> {
        let envs = VecEnv::new(world, rewards, cfg.env, cfg.envs, cfg.seed)?;
        let rng = Pcg64Mcg::seed_from_u64(sim_core::derive_seed(cfg.seed, 0xAC7));
        Self::start(cfg, envs, rng, 0, transport, device)
    }

    /// Continues from a [`ActorResume`] (a checkpoint), loading the learner's policy.
    pub fn resume(
        cfg: ActorConfig,
        world: Arc<WorldConfig>,
        rewards: Arc<RewardModel>,
        state: ActorResume,
        transport: &mut dyn Transport,
        device: Device,
    ) -> Result<Self, ActorError> {
        if state.envs.worlds.len() != cfg.envs {
            return Err(ConfigError::Invalid {
                field: "actor resume",
                reason: format!(
                    "{} environments saved, {} configured",
                    state.envs.worlds.len(),
                    cfg.envs
                ),
            }
            .into());
        }
        let envs = VecEnv::restore(world, rewards, cfg.env, state.envs)?;
        Self::start(cfg, envs, state.rng, state.sequence, transport, device)
    }

    fn start(
        cfg: ActorConfig,
        envs: VecEnv,
        rng: Pcg64Mcg,
        sequence: u64,
        transport: &mut dyn Transport,
        device: Device,
    ) -> Result<Self, ActorError> {
        let first = transport.wait_policy(None)?;
        let policy = load(&first.blob, &device)?;
        let mut obs = Vec::new();
        envs.observations(&mut obs);
        Ok(Self {
            cfg,
            envs,
            policy,
            device,
            rng,
            batch: StepBatch::default(),
            obs,
            sequence,
            timings: CollectTimings::default(),
        })
    }

    /// Time spent so far in simulation and in inference.
    pub fn timings(&self) -> CollectTimings {
        self.timings
    }

    /// The state to resume from after the last collected chunk.
    pub fn snapshot(&self) -> ActorResume {
        ActorResume {
            actor_id: self.cfg.actor_id,
            sequence: self.sequence,
            envs: self.envs.state(),
            rng: self.rng.clone(),
        }
    }

    /// The version of the policy in use.
    pub fn policy_version(&self) -> u64 {
        self.policy.version
    }

    /// Switches to `update` unless it is the policy in use.
    pub fn adopt(&mut self, update: PolicyUpdate) -> Result<(), ActorError> {
        if update.version != self.policy.version {
            self.policy = load(&update.blob, &self.device)?;
        }
        Ok(())
    }

    /// Collects one chunk of H steps with the current policy.
    pub fn collect(&mut self) -> Result<RolloutChunk, ActorError> {
        let (n, h) = (self.cfg.envs, self.cfg.horizon);
        let mut chunk = RolloutChunk {
            format_version: FORMAT_VERSION,
            actor_id: self.cfg.actor_id,
            sequence: self.sequence,
            policy_version: self.policy.version,
            learner_session: 0,
            num_envs: n as u32,
            horizon: h as u32,
            obs_dim: STATE_DIM as u32,
            action_dim: ACTION_DIM as u32,
            observations: Vec::with_capacity(n * h * STATE_DIM),
            actions: Vec::with_capacity(n * h * ACTION_DIM),
            log_probs: Vec::with_capacity(n * h),
            rewards: Vec::with_capacity(n * h),
            terminated: Vec::with_capacity(n * h),
            truncated: Vec::with_capacity(n * h),
            truncation_index: Vec::new(),
            truncation_observations: Vec::new(),
            last_observations: Vec::new(),
            episodes: Vec::new(),
        };
        let mut actions = vec![[0.0f32; ACTION_DIM]; n];
        for t in 0..h {
            let t0 = Instant::now();
            let means = self.policy.means(&self.obs, &self.device);
            for (a, m) in actions.iter_mut().zip(means.chunks_exact(ACTION_DIM)) {
                let log_prob = self.policy.sample(m, &mut self.rng, a);
                chunk.log_probs.push(log_prob);
                chunk.actions.extend_from_slice(a);
            }
            chunk.observations.extend_from_slice(&self.obs);
            let t1 = Instant::now();
            self.envs.step(&actions, &mut self.batch)?;
            let t2 = Instant::now();
            self.timings.inference += (t1 - t0).as_secs_f64();
            self.timings.simulation += (t2 - t1).as_secs_f64();
            self.timings.env_steps += n as u64;
            chunk.rewards.extend_from_slice(&self.batch.rewards);
            for i in 0..n {
                chunk.terminated.push(self.batch.terminated[i] as u8);
                chunk.truncated.push(self.batch.truncated[i] as u8);
                if self.batch.truncated[i] {
                    chunk.truncation_index.push((t * n + i) as u32);
                    chunk.truncation_observations.extend_from_slice(
                        &self.batch.final_observations[i * STATE_DIM..(i + 1) * STATE_DIM],
                    );
                }
            }
            chunk
                .episodes
                .extend(self.batch.episodes.iter().map(report));
            self.obs.copy_from_slice(&self.batch.observations);
        }
        chunk.last_observations = self.obs.clone();
        self.sequence += 1;
        Ok(chunk)
    }

    /// One round of the loop: collect a chunk, send it, pick up the next policy (waiting for
    /// it when synchronous). `None` when the transport has disconnected.
    pub fn step(
        &mut self,
        transport: &mut dyn Transport,
    ) -> Result<Option<ChunkTimings>, ActorError> {
        let t0 = Instant::now();
        let chunk = self.collect()?;
        if transport.keeps_resume() {
            transport.save_resume(self.snapshot());
        }
        let used = chunk.policy_version;
        let t1 = Instant::now();
        match transport.send(chunk) {
            Ok(()) => {}
            Err(TransportError::Disconnected) => return Ok(None),
        }
        let t2 = Instant::now();
        let next = if self.cfg.synchronous {
            Some(transport.wait_policy(Some(used)))
        } else {
            transport.try_policy().map(Ok)
        };
        match next {
            Some(Ok(update)) => self.adopt(update)?,
            Some(Err(TransportError::Disconnected)) => return Ok(None),
            None => {}
        }
        let t3 = Instant::now();
        Ok(Some(ChunkTimings {
            collect: (t1 - t0).as_secs_f64(),
            send: (t2 - t1).as_secs_f64(),
            policy: (t3 - t2).as_secs_f64(),
        }))
    }

    /// Runs until the transport disconnects: collect, send, pick up the next policy.
    pub fn run(&mut self, transport: &mut dyn Transport) -> Result<(), ActorError> {
        while self.step(transport)?.is_some() {}
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::in_process;
    use policy::{ActorCritic, Encoding, ObsNormalizer, PolicyBlob, PolicyHeader, Preset};
    use sim_core::RewardConfig;

    fn blob(version: u64, seed: u64) -> PolicyUpdate {
        let width = Encoding::Egocentric.width(STATE_DIM);
        let model = ActorCritic::new(&Preset::cpu(), width, ACTION_DIM, seed, &Device::default());
        let header = PolicyHeader {
            preset: Preset::cpu(),
            encoding: Encoding::Egocentric,
            prior: policy::Prior::None,
            prior_gain: policy::prior::FULL_GAIN,
            prior_revision: policy::prior::PRIOR_REVISION,
            obs_dim: STATE_DIM,
            action_dim: ACTION_DIM,
            version,
            normalizer: ObsNormalizer::new(width),
        };
        PolicyUpdate {
            version,
            blob: Arc::new(PolicyBlob::new(&model.actor, header).unwrap().encode()),
        }
    }

    fn config(seed: u64) -> ActorConfig {
        ActorConfig {
            actor_id: 3,
            env: EnvKind::Env4,
            envs: 4,
            horizon: 64,
            seed,
            synchronous: true,
        }
    }

    /// An actor of `config(seed)` with the version-0 policy published.
    fn actor(seed: u64, resume: Option<ActorResume>) -> ActorLoop {
        let end = in_process(4);
        end.publish(blob(0, 1));
        let (world, rewards) = (
            Arc::new(WorldConfig::default()),
            Arc::new(RewardModel::new(RewardConfig::default()).unwrap()),
        );
        let mut t = end.connect();
        match resume {
            Some(state) => ActorLoop::resume(
                config(seed),
                world,
                rewards,
                state,
                &mut t,
                Device::default(),
            ),
            None => ActorLoop::new(config(seed), world, rewards, &mut t, Device::default()),
        }
        .unwrap()
    }

    #[test]
    fn chunks_are_valid_plausible_and_report_every_ended_episode() {
        let mut a = actor(7, None);
        let bounds = WorldConfig::default().state_bounds();
        let mut episodes = 0;
        for sequence in 0..12 {
            let c = a.collect().unwrap();
            c.validate().unwrap();
            assert_eq!((c.sequence, c.actor_id, c.policy_version), (sequence, 3, 0));
            for state in c.observations.chunks_exact(STATE_DIM) {
                for (x, [lo, hi]) in state.iter().zip(bounds) {
                    assert!(
                        *x >= lo - 1e-4 && *x <= hi + 1e-4,
                        "{x} outside [{lo}, {hi}]"
                    );
                }
            }
            episodes += c.episodes.len();
        }
        // 12 × 64 steps of 4 environments under a random policy: some episodes end.
        assert!(episodes > 0);
        assert_eq!(a.timings().env_steps, 12 * 64 * 4);
    }

    #[test]
    fn the_same_seed_collects_the_same_chunks_and_another_seed_does_not() {
        let (mut a, mut b, mut c) = (actor(7, None), actor(7, None), actor(8, None));
        for _ in 0..3 {
            let (x, y, z) = (
                a.collect().unwrap(),
                b.collect().unwrap(),
                c.collect().unwrap(),
            );
            assert_eq!(x, y);
            assert_ne!(x.observations, z.observations);
        }
    }

    #[test]
    fn a_snapshot_resumes_the_very_same_stream() {
        let mut a = actor(7, None);
        a.collect().unwrap();
        let state = a.snapshot();
        let next = a.collect().unwrap();
        let mut resumed = actor(7, Some(state));
        assert_eq!(resumed.collect().unwrap(), next);
    }

    #[test]
    fn a_new_policy_is_adopted_and_the_same_version_is_kept() {
        let mut a = actor(7, None);
        let before = a.collect().unwrap();
        a.adopt(blob(5, 2)).unwrap();
        assert_eq!(a.policy_version(), 5);
        let after = a.collect().unwrap();
        assert_eq!(after.policy_version, 5);
        assert_ne!(before.actions, after.actions);
        // A broken blob is an error, and the actor keeps the policy it had.
        let broken = PolicyUpdate {
            version: 6,
            blob: Arc::new(vec![1, 2, 3]),
        };
        assert!(a.adopt(broken).is_err());
        assert_eq!(a.policy_version(), 5);
    }
}
