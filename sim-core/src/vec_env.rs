//! N independent single-robot worlds stepped together from one action batch, with
//! auto-reset and per-episode summaries — what an actor process runs.

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

use crate::config::WorldConfig;
use crate::error::ConfigError;
use crate::reward::{RewardKind, RewardModel};
use crate::world::{
    ACTION_DIM, CrashCause, EnvKind, Outcome, STATE_DIM, StepInfo, World, WorldState,
};

/// The summary of one finished episode (what Table 3 and Table 4 are computed from).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Index of the environment within its batch (of the episode, in an evaluation).
    pub env_index: u32,
    /// Robot index within its world (0 unless multi-robot).
    #[serde(default)]
    pub robot: u32,
    /// Which environment.
    pub env: EnvKind,
    /// Arrived, crashed or timeout.
    pub outcome: Outcome,
    /// Why, when crashed.
    pub crash_cause: Option<CrashCause>,
    /// Undiscounted sum of the training reward.
    pub episode_return: f32,
    /// Steps taken.
    pub length: u32,
    /// Time to arrival (s), when arrived: length × dt.
    pub arrival_time: Option<f32>,
    /// Path length (m).
    pub distance_travelled: f32,
}

/// One step of the whole batch. Vectors are env-major; observations are N × 11.
#[derive(Clone, Debug, Default)]
pub struct StepBatch {
    /// The next observation of each env (after an auto-reset, the new episode's first).
    pub observations: Vec<f32>,
    /// The training reward of each env's step.
    pub rewards: Vec<f32>,
    /// Arrived or crashed this step: no bootstrap.
    pub terminated: Vec<bool>,
    /// Hit the step limit this step: bootstrap from `final_observations`.
    pub truncated: Vec<bool>,
    /// For envs that ended this step, the last observation of the ended episode.
    pub final_observations: Vec<f32>,
    /// Episodes that ended this step.
    pub episodes: Vec<EpisodeSummary>,
}

/// Derives the seed of stream `index` of a run seeded with `seed`.
pub fn derive_seed(seed: u64, index: u64) -> u64 {
    crate::lidar::splitmix(seed ^ crate::lidar::splitmix(index))
}

/// Everything that changes while a [`VecEnv`] runs: each world's state, its RNG and the
/// return of its running episode. Restored with [`VecEnv::restore`], a run continues bit
/// for bit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VecEnvState {
    /// One per environment.
    pub worlds: Vec<WorldState>,
    /// The reset RNG of each environment.
    pub rngs: Vec<Pcg64Mcg>,
    /// Return so far of each running episode.
    pub returns: Vec<f32>,
}

/// N single-robot worlds, each with its own seeded RNG.
#[derive(Clone, Debug)]
pub struct VecEnv {
    worlds: Vec<World>,
    rngs: Vec<Pcg64Mcg>,
    returns: Vec<f32>,
    kind: RewardKind,
    scratch: [StepInfo; 1],
}

impl VecEnv {
    /// `n` worlds of `env`; world i is seeded from (`seed`, i) and reset at once.
    pub fn new(
        cfg: Arc<WorldConfig>,
        rewards: Arc<RewardModel>,
        env: EnvKind,
        n: usize,
        seed: u64,
    ) -> Result<Self, ConfigError> {
        if n == 0 {
            return Err(ConfigError::Invalid {
                field: "envs",
                reason: "must be at least 1".into(),
            });
        }
        let kind = rewards.config.kind;
        let template = World::new(cfg, rewards, env, 1)?;
        let mut worlds = vec![template; n];
        let mut rngs: Vec<Pcg64Mcg> = (0..n)
            .map(|i| Pcg64Mcg::seed_from_u64(derive_seed(seed, i as u64)))
            .collect();
        for (w, rng) in worlds.iter_mut().zip(&mut rngs) {
            w.reset(rng)?;
        }
        Ok(Self {
            worlds,
            rngs,
            returns: vec![0.0; n],
            kind,
            scratch: [StepInfo::default()],
        })
    }

    /// A snapshot for checkpoints.
    pub fn state(&self) -> VecEnvState {
        VecEnvState {
            worlds: self.worlds.iter().map(World::state).collect(),
            rngs: self.rngs.clone(),
            returns: self.returns.clone(),
        }
    }

    /// Environments of `env` continuing from `state` (taken with [`VecEnv::state`] under the
    /// same config).
    pub fn restore(
        cfg: Arc<WorldConfig>,
        rewards: Arc<RewardModel>,
        env: EnvKind,
        state: VecEnvState,
    ) -> Result<Self, ConfigError> {
        let n = state.worlds.len();
        if n == 0 || state.rngs.len() != n || state.returns.len() != n {
            return Err(ConfigError::Invalid {
                field: "vec env state",
                reason: format!(
                    "{} worlds, {} RNGs and {} returns; expected the same non-zero count",
                    n,
                    state.rngs.len(),
                    state.returns.len()
                ),
            });
        }
        let kind = rewards.config.kind;
        let template = World::new(cfg, rewards, env, 1)?;
        let mut worlds = Vec::with_capacity(n);
        for w in state.worlds {
            let mut world = template.clone();
            world.set_state(w)?;
            worlds.push(world);
        }
        Ok(Self {
            worlds,
            rngs: state.rngs,
            returns: state.returns,
            kind,
            scratch: [StepInfo::default()],
        })
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.worlds.len()
    }

    /// Always false: a batch has at least one environment.
    pub fn is_empty(&self) -> bool {
        self.worlds.is_empty()
    }

    /// The worlds.
    pub fn worlds(&self) -> &[World] {
        &self.worlds
    }

    /// Current observations, N × 11, into `out`.
    pub fn observations(&self, out: &mut Vec<f32>) {
        out.clear();
        for w in &self.worlds {
            out.extend_from_slice(&w.observe(0));
        }
    }

    /// Steps every world with its action (policy units), resetting those that end.
    pub fn step(
        &mut self,
        actions: &[[f32; ACTION_DIM]],
        out: &mut StepBatch,
    ) -> Result<(), ConfigError> {
        assert_eq!(
            actions.len(),
            self.worlds.len(),
            "one action per environment"
        );
        let n = self.worlds.len();
        out.observations.resize(n * STATE_DIM, 0.0);
        out.final_observations.resize(n * STATE_DIM, 0.0);
        out.rewards.resize(n, 0.0);
        out.terminated.resize(n, false);
        out.truncated.resize(n, false);
        out.episodes.clear();
        for (i, (world, action)) in self.worlds.iter_mut().zip(actions).enumerate() {
            world.step(std::slice::from_ref(action), &mut self.scratch);
            let info = &self.scratch[0];
            let reward = info.reward(self.kind);
            self.returns[i] += reward;
            out.rewards[i] = reward;
            out.terminated[i] = info.outcome.is_terminal();
            out.truncated[i] = info.outcome == Outcome::Timeout;
            let obs = &mut out.observations[i * STATE_DIM..(i + 1) * STATE_DIM];
            if info.outcome == Outcome::Running {
                obs.copy_from_slice(&info.state);
                continue;
            }
            out.final_observations[i * STATE_DIM..(i + 1) * STATE_DIM].copy_from_slice(&info.state);
            let r = &world.robots()[0];
            out.episodes.push(EpisodeSummary {
                env_index: i as u32,
                robot: 0,
                env: world.env(),
                outcome: info.outcome,
                crash_cause: info.crash_cause,
                episode_return: self.returns[i],
                length: r.steps,
                arrival_time: (info.outcome == Outcome::Arrived)
                    .then(|| r.steps as f32 * world.config().dt),
                distance_travelled: r.distance_travelled,
            });
            self.returns[i] = 0.0;
            world.reset(&mut self.rngs[i])?;
            obs.copy_from_slice(&world.observe(0));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reward::RewardConfig;
    use rand::RngExt;

    fn venv(seed: u64, n: usize) -> VecEnv {
        let cfg = Arc::new(WorldConfig::default());
        let rewards = Arc::new(RewardModel::new(RewardConfig::default()).unwrap());
        VecEnv::new(cfg, rewards, EnvKind::Env4, n, seed).unwrap()
    }

    fn run(seed: u64) -> (Vec<f32>, Vec<EpisodeSummary>) {
        let mut v = venv(seed, 8);
        let mut out = StepBatch::default();
        let mut all = Vec::new();
        let mut trace = Vec::new();
        for k in 0..1500 {
            let actions: Vec<[f32; 2]> = (0..8)
                .map(|i| {
                    [
                        ((k * 7 + i) % 5) as f32 / 2.0 - 1.0,
                        ((k + 3 * i) % 3) as f32 - 1.0,
                    ]
                })
                .collect();
            v.step(&actions, &mut out).unwrap();
            trace.extend_from_slice(&out.observations);
            all.extend(out.episodes.iter().cloned());
        }
        (trace, all)
    }

    #[test]
    fn states_and_rewards_stay_within_the_bounds_the_learner_checks() {
        let world = WorldConfig::default();
        let bounds = world.state_bounds();
        for kind in [RewardKind::Fuzzy, RewardKind::Classic] {
            let rewards = RewardModel::new(RewardConfig {
                kind,
                ..RewardConfig::default()
            })
            .unwrap();
            let bound = rewards.step_bound(&world);
            let mut v = VecEnv::new(
                Arc::new(world.clone()),
                Arc::new(rewards),
                EnvKind::Env4,
                8,
                5,
            )
            .unwrap();
            let mut out = StepBatch::default();
            let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(9);
            let (mut terminals, mut largest) = (0, 0.0f32);
            for _ in 0..3000 {
                let actions: Vec<[f32; 2]> = (0..8)
                    .map(|_| [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)])
                    .collect();
                v.step(&actions, &mut out).unwrap();
                // A final observation is written only where the episode ended.
                let ended = out
                    .final_observations
                    .chunks_exact(STATE_DIM)
                    .enumerate()
                    .filter(|(i, _)| out.terminated[*i] || out.truncated[*i])
                    .map(|(_, s)| s);
                for state in out.observations.chunks_exact(STATE_DIM).chain(ended) {
                    for (x, [lo, hi]) in state.iter().zip(bounds) {
                        // The wheel round trip may land a rounding error past a clamp.
                        let slack = 1e-4 * (hi - lo);
                        assert!(
                            (lo - slack..=hi + slack).contains(x),
                            "{x} outside [{lo}, {hi}] in {state:?}"
                        );
                    }
                }
                terminals += out.terminated.iter().filter(|t| **t).count();
                largest = out.rewards.iter().fold(largest, |m, r| m.max(r.abs()));
            }
            assert!(terminals > 10, "{terminals} terminal steps");
            assert!(largest <= bound, "{largest} > {bound}");
        }
        assert_eq!(
            RewardModel::new(RewardConfig::default())
                .unwrap()
                .step_bound(&world),
            1500.0
        );
    }

    #[test]
    fn same_seed_same_run_other_seed_other_run() {
        let (a, ea) = run(11);
        let (b, eb) = run(11);
        assert_eq!(a, b);
        assert_eq!(ea, eb);
        assert!(!ea.is_empty());
        let (c, _) = run(12);
        assert_ne!(a, c);
    }

    #[test]
    fn a_restored_snapshot_continues_bit_for_bit() {
        let mut a = venv(21, 4);
        let mut out = StepBatch::default();
        let act = |k: usize| -> Vec<[f32; 2]> {
            (0..4)
                .map(|i| [((k + i) % 3) as f32 - 1.0, ((2 * k + i) % 3) as f32 - 1.0])
                .collect()
        };
        for k in 0..700 {
            a.step(&act(k), &mut out).unwrap();
        }
        let json = serde_json::to_string(&a.state()).unwrap();
        let state: VecEnvState = serde_json::from_str(&json).unwrap();
        let cfg = Arc::new(WorldConfig::default());
        let rewards = Arc::new(RewardModel::new(RewardConfig::default()).unwrap());
        let mut b = VecEnv::restore(cfg, rewards, EnvKind::Env4, state).unwrap();
        let mut out_b = StepBatch::default();
        let mut episodes = 0;
        for k in 700..1800 {
            a.step(&act(k), &mut out).unwrap();
            b.step(&act(k), &mut out_b).unwrap();
            assert_eq!(out.observations, out_b.observations, "step {k}");
            assert_eq!(out.rewards, out_b.rewards, "step {k}");
            assert_eq!(out.episodes, out_b.episodes, "step {k}");
            episodes += out.episodes.len();
        }
        assert!(episodes > 0, "the comparison must cross resets");
    }

    #[test]
    fn a_snapshot_of_another_environment_is_refused() {
        let state = venv(1, 2).state();
        let cfg = Arc::new(WorldConfig::default());
        let rewards = Arc::new(RewardModel::new(RewardConfig::default()).unwrap());
        let err = VecEnv::restore(cfg, rewards, EnvKind::Env1, state).unwrap_err();
        assert!(err.to_string().contains("Environment 4"), "{err}");
    }

    #[test]
    fn ended_episodes_reset_and_report_their_summary() {
        let (_, episodes) = run(5);
        for e in &episodes {
            assert!(e.length >= 1 && e.length <= 512);
            assert_eq!(e.outcome == Outcome::Timeout, e.length == 512);
            assert_eq!(e.arrival_time.is_some(), e.outcome == Outcome::Arrived);
            assert_eq!(e.crash_cause.is_some(), e.outcome == Outcome::Crashed);
            assert!(e.distance_travelled <= 0.2 * 0.128 * e.length as f32 + 1e-3);
        }
    }
}
