//! What a training run is asked to do: [`TrainConfig`], saved resolved in the run
//! directory and in every checkpoint, with the checks a run makes before it starts.

use serde::{Deserialize, Serialize};

use policy::{Activation, Encoding, Preset, Prior};
use sim_core::{EnvKind, STATE_DIM, SimConfig};

use crate::ppo::PpoConfig;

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
    /// The network's input features, computed from the 11-value state: `raw` (the default:
    /// the state alone) or `egocentric` (the state plus the bearing error's sin and cos and
    /// the goal in the robot's frame). Part of the policy: its blob names it. See
    /// docs/learner.md.
    pub encoding: Encoding,
    /// The hidden layers' nonlinearity, `relu` (the paper's) or `tanh`. Part of the policy:
    /// its blob names it. See docs/learner.md.
    pub activation: Activation,
    /// A controller whose action the network's output is added to (residual policy
    /// learning): `detour` (the default: the controller of docs/baseline.md that plans an
    /// arc round the start–goal midpoint; the network learns its correction), `baseline`
    /// (the reactive controller) or `none` (the network's output is the action mean).
    /// Part of the policy: its blob names it. See docs/learner.md.
    pub prior: Prior,
    /// The share of the prior's action that is added, per component (ΔVx, ΔWz), each in
    /// [0, 1]: default [1, 1], the whole of the detour's action (half of it leaves the
    /// network to learn the rest and arrives 4–12 points less often; with the `baseline`
    /// prior half was the better share, docs/learner.md). Unused without a prior.
    pub prior_gain: [f32; 2],
    /// The revision of the prior's controller (`policy::prior::PRIOR_REVISION`, the newest,
    /// by default: the detour that turns back from a wall its arc would come near); an
    /// earlier one reproduces runs trained on it. Part of the policy: its blob names it.
    /// See docs/learner.md.
    pub prior_revision: u32,
    /// Train on every transition's mirror image too (the world reflected in its x axis,
    /// `sim_core::symmetry`): the same episodes give twice the rows per update, and a
    /// lesson learnt turning left is learnt turning right. Part of the learner, not of the
    /// policy. See docs/learner.md.
    pub mirror: bool,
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
    /// Policy selection: every `validate_every` updates, and at the end, the policy drives
    /// this many validation episodes with its mean action (layouts of their own, drawn from
    /// the run's seed, never the test episodes'), and the run's policy is the one with the
    /// best score A − C (the later on a tie), not simply the last. 0: off, the last policy
    /// is the run's. Validation steps train nothing and count in no budget. See
    /// docs/learner.md.
    pub validation_episodes: usize,
    /// Updates between two validations.
    pub validate_every: u64,
    /// Curriculum: the run's first `warmup_episodes` episodes are collected in Environment
    /// `warmup_env`, the rest in `env`; both count in the episode budget and in Table 3.
    /// 0: none. In-process actors only (`transport = "inproc"`; `Trainer::run` always
    /// is). See docs/learner.md.
    pub warmup_episodes: u64,
    /// The curriculum's first environment, 1–4.
    pub warmup_env: u8,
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
            encoding: Encoding::Raw,
            activation: Activation::Relu,
            prior: Prior::Detour,
            prior_gain: [1.0, 1.0],
            prior_revision: policy::prior::PRIOR_REVISION,
            mirror: false,
            init_log_std: -0.5,
            actors: 1,
            transport: LocalTransport::Shm,
            envs_per_actor: 16,
            horizon: 64,
            seed: 1,
            max_policy_lag: 0,
            checkpoint_every: 25,
            validation_episodes: 0,
            validate_every: 10,
            warmup_episodes: 0,
            warmup_env: 1,
            ppo: PpoConfig::default(),
            sim: SimConfig::default(),
        }
    }
}

impl TrainConfig {
    /// Transitions per update: `max(actors, 1) × envs_per_actor × horizon`.
    pub fn batch_transitions(&self) -> usize {
        self.actors.max(1) * self.envs_per_actor * self.horizon
    }

    /// Rows per update: the transitions, and their mirror images when [`Self::mirror`].
    pub fn update_rows(&self) -> usize {
        self.batch_transitions() * if self.mirror { 2 } else { 1 }
    }

    /// Settings that are valid but that a run is unlikely to learn well with, as advice for
    /// the user (docs/learner.md); empty for the defaults.
    pub fn advice(&self) -> Vec<String> {
        let mut advice = Vec::new();
        if self.prior.is_none() && self.encoding == Encoding::Raw {
            advice.push(
                "the network alone on the raw state seldom learns to navigate within 1 000 \
                 episodes (it stalls before the static obstacle); give it the goal in its own \
                 frame with `encoding = \"egocentric\"` (--encoding egocentric), as the results' \
                 network-alone rows do (docs/learner.md)"
                    .into(),
            );
        }
        advice
    }

    /// Checks everything a run needs before it starts; returns the network preset.
    pub fn validate(&self) -> anyhow::Result<Preset> {
        EnvKind::from_number(self.env)?;
        let mut preset: Preset = self.preset.parse()?;
        preset.activation = self.activation;
        anyhow::ensure!(
            self.envs_per_actor >= 1 && self.horizon >= 1,
            "envs_per_actor and horizon must be at least 1"
        );
        anyhow::ensure!(
            self.actors >= 1 || self.transport != LocalTransport::Inproc,
            "in-process training needs at least one actor"
        );
        anyhow::ensure!(
            self.episodes.is_some_and(|e| e > 0) || self.steps.is_some(),
            "set an episode or a step budget"
        );
        self.ppo.validate().map_err(anyhow::Error::msg)?;
        anyhow::ensure!(
            self.init_log_std.is_finite() && (-5.0..=2.0).contains(&self.init_log_std),
            "init_log_std must be in [-5, 2] (σ from 0.007 to 7.4 action units), not {}",
            self.init_log_std
        );
        anyhow::ensure!(
            self.validation_episodes <= 10_000 && self.validate_every >= 1,
            "validation_episodes must be at most 10000 and validate_every at least 1"
        );
        if self.warmup_episodes > 0 {
            EnvKind::from_number(self.warmup_env)?;
            anyhow::ensure!(
                self.episodes.is_some_and(|e| e > self.warmup_episodes),
                "warmup_episodes ({}) must be fewer than the episode budget",
                self.warmup_episodes
            );
        }
        self.encoding.check(STATE_DIM)?;
        self.sim.world.validate()?;
        anyhow::ensure!(
            policy::prior::gain_in_range(self.prior_gain),
            "prior_gain {:?}: {}",
            self.prior_gain,
            policy::prior::GAIN_RANGE
        );
        policy::prior::check_revision(self.prior_revision)
            .map_err(|e| anyhow::anyhow!("prior_revision: {e}"))?;
        if !self.prior.is_none() {
            let w = &self.sim.world;
            let c = sim_core::BaselineConfig::default();
            anyhow::ensure!(
                w.action_scale == c.action_scale
                    && [w.robot.max_linear_speed, w.robot.max_angular_speed] == c.max_speed,
                "the `{}` prior plans with an action scale of {} and speed limits of {:?}; \
                 this world has {} and [{}, {}] (set `prior = \"none\"` to train without it)",
                self.prior,
                c.action_scale,
                c.max_speed,
                w.action_scale,
                w.robot.max_linear_speed,
                w.robot.max_angular_speed
            );
        }
        Ok(preset)
    }

    /// What a run over actor processes (shared memory, gRPC) cannot do.
    pub fn check_actor_processes(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.warmup_episodes == 0,
            "a curriculum (warmup_episodes > 0) runs with transport = \"inproc\": actor processes keep one environment"
        );
        Ok(())
    }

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_validate_and_name_the_cpu_preset() {
        let preset = TrainConfig::default().validate().unwrap();
        assert_eq!(preset, Preset::cpu());
        let tanh = TrainConfig {
            activation: Activation::Tanh,
            ..TrainConfig::default()
        };
        assert_eq!(tanh.validate().unwrap().activation, Activation::Tanh);
    }

    #[test]
    fn a_controller_prior_is_refused_in_a_world_it_does_not_plan_for() {
        let mut cfg = TrainConfig::default();
        assert_eq!(cfg.prior, Prior::Detour);
        assert!(cfg.validate().is_ok());
        cfg.sim.world.action_scale = 0.1;
        let e = cfg.validate().unwrap_err().to_string();
        assert!(
            e.contains("`detour` prior") && e.contains("0.1") && e.contains("prior = \"none\""),
            "{e}"
        );
        cfg.prior = Prior::Baseline;
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("`baseline` prior"), "{e}");
        cfg.sim.world.action_scale = 0.05;
        cfg.sim.world.robot.max_angular_speed = 0.5;
        assert!(cfg.validate().is_err());
        cfg.prior = Prior::None;
        assert!(cfg.validate().is_ok());
    }

    #[test]
    fn the_network_alone_on_the_raw_state_gets_advice_and_the_defaults_none() {
        assert!(TrainConfig::default().advice().is_empty());
        let alone = TrainConfig {
            prior: Prior::None,
            ..TrainConfig::default()
        };
        let advice = alone.advice();
        assert!(
            advice.len() == 1 && advice[0].contains("egocentric"),
            "{advice:?}"
        );
        let egocentric = TrainConfig {
            encoding: Encoding::Egocentric,
            ..alone
        };
        assert!(egocentric.advice().is_empty());
    }

    #[test]
    fn a_prior_revision_this_build_does_not_know_is_refused() {
        for revision in [0, policy::prior::PRIOR_REVISION + 1] {
            let cfg = TrainConfig {
                prior_revision: revision,
                ..TrainConfig::default()
            };
            let e = cfg.validate().unwrap_err().to_string();
            assert!(
                e.contains("prior_revision") && e.contains(&format!("prior revision {revision}")),
                "{e}"
            );
        }
        for revision in 1..=policy::prior::PRIOR_REVISION {
            let known = TrainConfig {
                prior_revision: revision,
                ..TrainConfig::default()
            };
            assert!(known.validate().is_ok(), "{revision}");
        }
    }

    #[test]
    fn a_prior_gain_outside_zero_to_one_is_refused() {
        let cfg = TrainConfig {
            prior_gain: [0.5, 1.5],
            ..TrainConfig::default()
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(
            e.contains("prior_gain [0.5, 1.5]") && e.contains("[0, 1]"),
            "{e}"
        );
    }

    #[test]
    fn each_bad_setting_is_refused_with_its_name() {
        type Spoil = fn(&mut TrainConfig);
        let bad: [(&str, Spoil); 15] = [
            ("env", |c| c.env = 5),
            ("ppo.learning_rate", |c| c.ppo.learning_rate = f64::NAN),
            ("ppo.learning_rate", |c| c.ppo.learning_rate = 0.0),
            ("ppo.gamma", |c| c.ppo.gamma = 1.5),
            ("ppo.gae_lambda", |c| c.ppo.gae_lambda = -0.1),
            ("ppo.ent_coef", |c| c.ppo.ent_coef = f32::INFINITY),
            ("ppo.target_kl", |c| c.ppo.target_kl = Some(f64::NAN)),
            ("horizon", |c| c.horizon = 0),
            ("budget", |c| {
                c.episodes = None;
                c.steps = None;
            }),
            ("ppo.epochs", |c| c.ppo.epochs = 0),
            ("init_log_std", |c| c.init_log_std = f32::NAN),
            ("in-process", |c| {
                c.actors = 0;
                c.transport = LocalTransport::Inproc;
            }),
            ("`wide`", |c| c.preset = "wide".into()),
            ("warmup_episodes", |c| c.warmup_episodes = 1000),
            ("env", |c| {
                c.warmup_episodes = 10;
                c.warmup_env = 0;
            }),
        ];
        for (name, spoil) in bad {
            let mut cfg = TrainConfig::default();
            spoil(&mut cfg);
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains(name), "{name}: {e}");
        }
    }

    #[test]
    fn the_budget_is_whichever_limit_comes_first() {
        let cfg = TrainConfig {
            episodes: Some(10),
            steps: Some(1_000),
            ..TrainConfig::default()
        };
        assert!(!cfg.budget_reached(9, 999));
        assert!(cfg.budget_reached(10, 0));
        assert!(cfg.budget_reached(0, 1_000));
        let steps_only = TrainConfig {
            episodes: Some(0),
            steps: Some(5),
            ..TrainConfig::default()
        };
        assert!(!steps_only.budget_reached(1_000, 4));
    }

    #[test]
    fn a_config_round_trips_through_toml_and_unknown_keys_are_refused() {
        let cfg = TrainConfig {
            env: 3,
            seed: 9,
            ..TrainConfig::default()
        };
        let text = toml::to_string(&cfg).unwrap();
        assert_eq!(toml::from_str::<TrainConfig>(&text).unwrap(), cfg);
        let e = toml::from_str::<TrainConfig>("envs = 3\n").unwrap_err();
        assert!(e.to_string().contains("envs"), "{e}");
    }
}
