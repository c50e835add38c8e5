//! The training-throughput benchmark: env-steps/s of the whole loop and where the time goes.
//!
//! Two measurements of the same config:
//! - a **breakdown**, one actor and the learner stepped in turn on one thread, timing
//!   simulation, inference (forward pass + sampling), batch assembly (normalising, critic
//!   values, GAE), the PPO update and the policy broadcast (encode + decode + load);
//! - the **loop** as `learner train` runs it ([`Trainer::run`], actor threads), for the
//!   env-steps/s a user sees.
//!
//! In a synchronous run (the default) actors wait for each policy, so the phases do not
//! overlap and the breakdown adds up to the loop's time.
//!
//! Beside them, a **bound**: forward and backward passes of the same two networks over one
//! large batch ([`BOUND_BATCH`] rows) on the same engine and backend (on the fused engine
//! the two networks side by side, as its steps run them), the arithmetic a PPO update
//! cannot avoid with none of its per-minibatch costs. Each epoch passes every env step
//! through both networks once, so the bound on env-steps/s is that rate over the epochs, and
//! the loop's share of it judges a change on one machine without trusting absolute figures.
//! The loop and the bounds are timed in turns, [`ROUNDS`] times, and the share is the
//! median of the rounds' shares: on a VM whose speed drifts, figures timed a minute apart
//! do not compare.
//! The same passes at the minibatch's rows give a second bound, the update's own shape: the
//! gap between the two is what small products (and, on two threads, the hand-offs) cost;
//! the gap between the second and the update is the update's other work.
//!
//! And the update's arithmetic rate: its FLOPs (≈ 6 per parameter per row per epoch: 2 in
//! the forward pass, 4 in the backward) over its seconds, beside a plain matrix product of
//! the widest layer's shape at the minibatch's rows on the same backend — how far the update
//! is from what the backend's matrix product can do (the wide `paper` preset is all matrix
//! products).

use serde::Serialize;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use actor::{ActorConfig, ActorLoop, in_process};
use policy::{ActorCritic, Device, flat_parameters};
use sim_core::{ACTION_DIM, EnvKind, RewardModel, STATE_DIM};

use crate::config::TrainConfig;
use crate::fused::FusedPpo;
use crate::ppo::Engine;
use crate::train::Trainer;

/// Seconds per phase, and each phase's share of their sum.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Breakdown {
    /// `VecEnv::step`.
    pub simulation: f64,
    /// Actor forward pass, sampling, log-probs.
    pub inference: f64,
    /// Learner batch assembly.
    pub assemble: f64,
    /// PPO epochs.
    pub update: f64,
    /// Encoding the new policy and loading it in the actor.
    pub broadcast: f64,
}

impl Breakdown {
    fn total(&self) -> f64 {
        self.simulation + self.inference + self.assemble + self.update + self.broadcast
    }

    fn scaled(&self, k: f64) -> Self {
        Self {
            simulation: self.simulation * k,
            inference: self.inference * k,
            assemble: self.assemble * k,
            update: self.update * k,
            broadcast: self.broadcast * k,
        }
    }
}

/// What the benchmark measured.
#[derive(Clone, Debug, Serialize)]
pub struct ThroughputReport {
    /// The device the learner's networks ran on (burn's name for it).
    pub device: String,
    /// The update's engine (`ppo.engine` resolved): `fused` or `burn`.
    pub engine: String,
    /// Network preset.
    pub preset: String,
    /// Parameters of actor and critic together.
    pub parameters: usize,
    /// Environment 1–4.
    pub env: u8,
    /// Environments per actor.
    pub envs: usize,
    /// Steps per environment per update.
    pub horizon: usize,
    /// PPO epochs × minibatches per update.
    pub epochs: usize,
    /// Minibatches per epoch.
    pub minibatches: usize,
    /// Updates timed.
    pub updates: usize,
    /// Environment steps per update.
    pub batch: usize,
    /// Env-steps/s of the breakdown run (phases in turn on one thread).
    pub breakdown_env_steps_per_second: f64,
    /// Seconds per phase over the breakdown run.
    pub seconds: Breakdown,
    /// Each phase's share of the breakdown run.
    pub share: Breakdown,
    /// Microseconds per environment step, per phase.
    pub micros_per_env_step: Breakdown,
    /// Env-steps/s of [`Trainer::run`] on the same config (actor threads), when measured:
    /// the median of the rounds.
    pub loop_env_steps_per_second: Option<f64>,
    /// Rows per second through forward and backward passes of both networks at
    /// [`BOUND_BATCH`] rows: the median of the rounds.
    pub network_rows_per_second: f64,
    /// The compute bound on env-steps/s: `network_rows_per_second / epochs` (over twice
    /// the epochs when each step is also trained on as its mirror image).
    pub bound_env_steps_per_second: f64,
    /// The loop's (else the breakdown run's) env-steps/s over the bound: the median over
    /// [`ROUNDS`] rounds, each timing the loop and then the bound.
    pub share_of_bound: f64,
    /// Each round's share of the bound.
    pub share_of_bound_by_round: Vec<f64>,
    /// Rows per minibatch.
    pub minibatch_rows: usize,
    /// The same forward and backward passes as [`Self::network_rows_per_second`], at the
    /// minibatch's rows: what the update's own shape allows, small products and thread
    /// hand-offs included, with none of its other work (losses, gradient norm, Adam,
    /// gathering the minibatch).
    pub minibatch_rows_per_second: f64,
    /// `minibatch_rows_per_second` over the epochs as for the bound, env-steps/s.
    pub minibatch_bound_env_steps_per_second: f64,
    /// The loop's (else the breakdown run's) env-steps/s over the minibatch bound, the
    /// median of the rounds' shares.
    pub share_of_minibatch_bound: f64,
    /// The update's arithmetic per env step: 6 FLOPs per parameter per row per epoch (two
    /// rows with its mirror image).
    pub update_flops_per_env_step: f64,
    /// The update's FLOPs over its seconds in the breakdown run, in GFLOP/s.
    pub update_gflops: f64,
    /// The widest hidden layer, w.
    pub matmul_width: usize,
    /// A plain matrix product `[minibatch_rows, w] × [w, w]` on the same backend, in GFLOP/s.
    pub matmul_gflops: f64,
    /// `update_gflops / matmul_gflops`.
    pub update_share_of_matmul: f64,
}

/// Rows per pass of the bound: large enough that per-operation overhead is small.
pub const BOUND_BATCH: usize = 2048;

/// Rounds of the loop and the bounds, measured in turns.
pub const ROUNDS: usize = 3;

/// Seconds each bound is timed for in a round.
const BOUND_SECONDS: f64 = 1.0;

/// One round's figures: the loop's env-steps/s (when measured) and the two bounds' rows/s.
struct Round {
    loop_rate: Option<f64>,
    rows: f64,
    minibatch: f64,
}

/// Rows per second through a forward and a backward pass of `cfg`'s actor and critic
/// together, `batch` rows at a time, on the engine and backend that train, for at least
/// `seconds`.
pub fn network_throughput(cfg: &TrainConfig, batch: usize, seconds: f64) -> anyhow::Result<f64> {
    let preset = cfg.validate()?;
    let device = Device::default().autodiff();
    let width = cfg.encoding.width(STATE_DIM);
    let model = ActorCritic::new(&preset, width, ACTION_DIM, cfg.seed, &device);
    let mut rng = Pcg64Mcg::seed_from_u64(cfg.seed);
    let rows: Vec<f32> = (0..batch * width)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    if cfg.ppo.engine.resolve() == Engine::Fused {
        let mut fused = FusedPpo::from_model(&model, &preset, width, ACTION_DIM, None)?;
        // The passes as the machine runs them fastest at this shape, as a run would.
        fused.choose_threads(batch, &cfg.ppo);
        let pass = || {
            fused.forward_backward(&rows, batch);
            std::hint::black_box(&fused);
        };
        return Ok(batch as f64 * per_second(seconds, pass));
    }
    let obs = Tensor::<2>::from_data(TensorData::new(rows, [batch, width]), &device);
    let pass = || {
        let loss = model.actor.forward(obs.clone()).sum() + model.value(obs.clone()).sum();
        let grads = GradientsParams::from_grads(loss.clone().backward(), &model);
        // Reading the loss waits for the pass on a backend that queues work.
        std::hint::black_box((loss.into_scalar::<f32>(), grads.len()));
    };
    Ok(batch as f64 * per_second(seconds, pass))
}

/// Runs `once` a first time unmeasured (warm-up), then at least three times and for at
/// least `seconds`; returns the runs per second.
fn per_second(seconds: f64, mut once: impl FnMut()) -> f64 {
    once();
    let start = Instant::now();
    let mut runs = 0usize;
    while runs < 3 || start.elapsed().as_secs_f64() < seconds {
        once();
        runs += 1;
    }
    runs as f64 / start.elapsed().as_secs_f64()
}

/// GFLOP/s of a plain `[rows, width] × [width, width]` matrix product on the training
/// backend (no autodiff), for at least `seconds`.
pub fn matmul_gflops(rows: usize, width: usize, seconds: f64) -> f64 {
    let device = Device::default();
    let mut rng = Pcg64Mcg::seed_from_u64(rows as u64 ^ width as u64);
    let mut random = |r: usize, c: usize| {
        let values: Vec<f32> = (0..r * c).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::<2>::from_data(TensorData::new(values, [r, c]), &device)
    };
    let (a, b) = (random(rows, width), random(width, width));
    // Reading one element waits for the product on a backend that queues work.
    let product = || {
        std::hint::black_box::<f32>(
            a.clone()
                .matmul(b.clone())
                .slice([0..1, 0..1])
                .into_scalar::<f32>(),
        );
    };
    2.0 * (rows * width * width) as f64 * per_second(seconds, product) / 1e9
}

/// Measures `updates` updates of `cfg` (one actor), then, when `whole_loop`, the same number
/// through [`Trainer::run`].
pub fn throughput(
    cfg: &TrainConfig,
    updates: usize,
    whole_loop: bool,
) -> anyhow::Result<ThroughputReport> {
    anyhow::ensure!(updates >= 1, "at least one update");
    let mut cfg = TrainConfig {
        actors: 1,
        max_policy_lag: 0,
        ..cfg.clone()
    };
    // Every update as a run makes it after the critic's warm-up, with both networks' Adam
    // steps: a bench of a few updates would otherwise time the critic's alone.
    cfg.ppo.critic_warmup_updates = 0;
    let mut trainer = Trainer::new(cfg.clone())?;
    let end = in_process(2);
    end.publish(trainer.policy_update());
    let mut transport = end.connect();
    let actor_cfg = ActorConfig {
        actor_id: 0,
        env: EnvKind::from_number(cfg.env)?,
        envs: cfg.envs_per_actor,
        horizon: cfg.horizon,
        seed: sim_core::derive_seed(cfg.seed, 1),
        synchronous: true,
    };
    let mut actor = ActorLoop::new(
        actor_cfg,
        Arc::new(cfg.sim.world.clone()),
        Arc::new(RewardModel::new(cfg.sim.reward.clone())?),
        &mut transport,
        Device::default(),
    )?;
    let mut seconds = Breakdown::default();
    let start = Instant::now();
    for _ in 0..updates {
        let mut chunk = actor.collect()?;
        let it = trainer.iterate(std::slice::from_mut(&mut chunk))?;
        seconds.assemble += it.assemble_seconds;
        seconds.update += it.update_seconds;
        let t = Instant::now();
        actor.adopt(trainer.policy_update())?;
        seconds.broadcast += t.elapsed().as_secs_f64();
    }
    let wall = start.elapsed().as_secs_f64();
    let timings = actor.timings();
    seconds.simulation = timings.simulation;
    seconds.inference = timings.inference;
    let steps = timings.env_steps as f64;
    let total = seconds.total();
    // Rows each env step puts through the networks per epoch: 2 with its mirror image.
    let batch = cfg.envs_per_actor * cfg.horizon;
    let passes = (cfg.update_rows() / batch * cfg.ppo.epochs.max(1)) as f64;
    let minibatch_rows = (cfg.update_rows() / cfg.ppo.minibatches.max(1)).max(1);
    let breakdown_rate = steps / wall;
    // The loop and the bounds in turns: a VM whose speed drifts over seconds moves the
    // figures of one round alike, so the median of the rounds' shares is what a change of
    // the code moves rather than what the machine did meanwhile.
    let mut rounds = Vec::with_capacity(ROUNDS);
    for _ in 0..ROUNDS {
        let loop_rate = if whole_loop {
            let mut t = Trainer::new(TrainConfig {
                episodes: None,
                steps: Some((batch * updates) as u64),
                checkpoint_every: 0,
                ..cfg.clone()
            })?;
            let summary = t.run(&AtomicBool::new(false), |_| {})?;
            Some(summary.last.env_steps as f64 / summary.seconds)
        } else {
            None
        };
        let rows = network_throughput(&cfg, BOUND_BATCH, BOUND_SECONDS)?;
        let minibatch = network_throughput(&cfg, minibatch_rows, BOUND_SECONDS)?;
        rounds.push(Round {
            loop_rate,
            rows,
            minibatch,
        });
    }
    let achieved = |r: &Round| r.loop_rate.unwrap_or(breakdown_rate);
    let each = |f: &dyn Fn(&Round) -> f64| rounds.iter().map(f).collect::<Vec<f64>>();
    let share_by_round = each(&|r| achieved(r) * passes / r.rows);
    let loop_rate = whole_loop.then(|| median(each(&|r| r.loop_rate.unwrap_or(0.0))));
    let network_rows_per_second = median(each(&|r| r.rows));
    let bound = network_rows_per_second / passes;
    let share_of_bound = median(share_by_round.clone());
    let minibatch_rows_per_second = median(each(&|r| r.minibatch));
    let minibatch_bound = minibatch_rows_per_second / passes;
    let share_of_minibatch_bound = median(each(&|r| achieved(r) * passes / r.minibatch));
    let parameters = flat_parameters(&trainer.model()).len();
    let update_flops_per_env_step = 6.0 * parameters as f64 * passes;
    let update_gflops = update_flops_per_env_step * steps / seconds.update / 1e9;
    let width = cfg.validate()?.hidden.into_iter().max().unwrap_or(1);
    let matmul_gflops = matmul_gflops(minibatch_rows, width, 2.0);
    Ok(ThroughputReport {
        device: format!("{:?}", Device::default()),
        engine: format!("{:?}", cfg.ppo.engine.resolve()).to_lowercase(),
        preset: cfg.preset.clone(),
        parameters,
        env: cfg.env,
        envs: cfg.envs_per_actor,
        horizon: cfg.horizon,
        epochs: cfg.ppo.epochs,
        minibatches: cfg.ppo.minibatches,
        updates,
        batch,
        breakdown_env_steps_per_second: breakdown_rate,
        share: seconds.scaled(1.0 / total),
        micros_per_env_step: seconds.scaled(1e6 / steps),
        seconds,
        loop_env_steps_per_second: loop_rate,
        network_rows_per_second,
        bound_env_steps_per_second: bound,
        share_of_bound,
        share_of_bound_by_round: share_by_round,
        minibatch_rows,
        minibatch_rows_per_second,
        minibatch_bound_env_steps_per_second: minibatch_bound,
        share_of_minibatch_bound,
        update_flops_per_env_step,
        update_gflops,
        matmul_width: width,
        matmul_gflops,
        update_share_of_matmul: update_gflops / matmul_gflops,
    })
}

/// The middle value of `xs` (the upper one of an even count); `xs` is not empty.
fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// The `q` quantile (0–1) of sorted `xs`, by nearest rank; 0 for none.
pub fn quantile(xs: &[f64], q: f64) -> f64 {
    if xs.is_empty() {
        return 0.0;
    }
    let i = ((xs.len() as f64 * q).ceil() as usize).clamp(1, xs.len()) - 1;
    xs[i]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_breakdown_accounts_for_every_phase() {
        let cfg = TrainConfig {
            preset: "8".into(),
            envs_per_actor: 2,
            horizon: 8,
            ppo: crate::PpoConfig {
                epochs: 1,
                minibatches: 2,
                ..Default::default()
            },
            ..TrainConfig::default()
        };
        let r = throughput(&cfg, 2, true).unwrap();
        assert_eq!(r.batch, 16);
        // Both networks read the encoded state: 15 features by default.
        let inputs = cfg.encoding.width(11);
        assert_eq!(
            r.parameters,
            (inputs * 8 + 8) + (8 * 2 + 2) + 2 + (inputs * 8 + 8) + (8 + 1)
        );
        let s = &r.share;
        let sum = s.simulation + s.inference + s.assemble + s.update + s.broadcast;
        assert!((sum - 1.0).abs() < 1e-9, "{sum}");
        assert!(r.seconds.simulation > 0.0 && r.seconds.update > 0.0);
        assert!(r.loop_env_steps_per_second.is_some_and(|v| v > 0.0));
        assert!(r.network_rows_per_second > 0.0);
        assert_eq!(r.bound_env_steps_per_second, r.network_rows_per_second);
        // The share is the median round's: each round its own loop over its own bound.
        let mut by_round = r.share_of_bound_by_round.clone();
        assert_eq!(by_round.len(), ROUNDS);
        assert!(by_round.iter().all(|x| x.is_finite() && *x > 0.0));
        by_round.sort_by(f64::total_cmp);
        assert_eq!(r.share_of_bound, by_round[ROUNDS / 2]);
        assert_eq!((r.minibatch_rows, r.matmul_width), (8, 8));
        assert!(r.minibatch_rows_per_second > 0.0);
        assert_eq!(
            r.minibatch_bound_env_steps_per_second,
            r.minibatch_rows_per_second
        );
        assert!(r.share_of_minibatch_bound.is_finite() && r.share_of_minibatch_bound > 0.0);
        // One epoch: 6 FLOPs per parameter per row.
        assert_eq!(r.update_flops_per_env_step, 6.0 * r.parameters as f64);
        assert!(r.update_gflops > 0.0 && r.matmul_gflops > 0.0);
        assert!((r.update_share_of_matmul - r.update_gflops / r.matmul_gflops).abs() < 1e-12);
        // Each step's mirror image doubles the rows per epoch, the minibatch and the FLOPs.
        let mirrored = throughput(
            &TrainConfig {
                mirror: true,
                ..cfg
            },
            1,
            false,
        )
        .unwrap();
        assert_eq!(mirrored.batch, 16);
        assert_eq!(mirrored.minibatch_rows, 16);
        assert_eq!(
            mirrored.bound_env_steps_per_second,
            mirrored.network_rows_per_second / 2.0
        );
        assert_eq!(
            mirrored.update_flops_per_env_step,
            12.0 * mirrored.parameters as f64
        );
    }
}
