//! PPO learns: on a short task the trained policy must beat a random one by a wide margin.
//! Seeded and small (about a minute of CI); it fails when PPO is broken (a wrong sign in the
//! surrogate, no bootstrap, a broken GAE or optimiser step all leave it near random).

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use learner::{PpoConfig, TrainConfig, Trainer};
use policy::{Device, LoadedPolicy};
use rand::{RngExt, SeedableRng};
use sim_core::{
    ACTION_DIM, EnvKind, Outcome, RewardKind, RewardModel, STATE_DIM, SimConfig, World,
    WorldConfig, evaluate,
};

fn short_task() -> SimConfig {
    let mut world = WorldConfig::default();
    // Start and goal in [−0.6, 0.6]², at least 0.3 m apart (≤ 1.7 m), a 5 cm obstacle
    // between them, 200 steps (25.6 s): a policy must turn to the goal and drive there, which
    // random velocity increments never do.
    world.reset.spawn_half_size = 0.6;
    world.reset.min_start_goal_distance = 0.3;
    world.obstacles.radius = 0.05;
    world.max_steps = 200;
    let mut sim = SimConfig {
        world,
        ..SimConfig::default()
    };
    sim.reward.kind = RewardKind::Classic;
    sim
}

/// The trainer's current policy, loaded as a robot would, and an Env-1 world of `sim` to
/// drive it in.
fn trained_policy_in_env1(trainer: &Trainer, sim: &SimConfig) -> (LoadedPolicy, World) {
    let policy = LoadedPolicy::from_blob(
        &trainer.policy_blob(),
        STATE_DIM,
        ACTION_DIM,
        &Device::default(),
    )
    .unwrap();
    let rewards = Arc::new(RewardModel::new(sim.reward.clone()).unwrap());
    let world = World::new(Arc::new(sim.world.clone()), rewards, EnvKind::Env1, 1).unwrap();
    (policy, world)
}

fn arrivals(
    world: &mut World,
    episodes: usize,
    mut policy: impl FnMut(&[f32; 11]) -> [f32; 2],
) -> usize {
    evaluate(world, episodes, 77_777, &mut policy)
        .unwrap()
        .iter()
        .filter(|e| e.outcome == Outcome::Arrived)
        .count()
}

#[test]
fn ppo_beats_random_on_a_short_task() {
    let sim = short_task();
    let cfg = TrainConfig {
        env: 1,
        episodes: None,
        steps: Some(120_000),
        preset: "64,64".into(),
        actors: 1,
        envs_per_actor: 16,
        horizon: 64,
        seed: 3,
        max_policy_lag: 0,
        // Its own settings, not the defaults: the bound below was measured with them (the
        // raw 11-value input; the defaults are checked on the real task below).
        encoding: policy::Encoding::Raw,
        prior: policy::Prior::None,
        init_log_std: 0.0,
        ppo: PpoConfig {
            learning_rate: 3e-4,
            anneal_lr: false,
            epochs: 4,
            minibatches: 4,
            clip_value_loss: true,
            critic_warmup_updates: 0,
            ..PpoConfig::default()
        },
        sim: sim.clone(),
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(cfg).unwrap();
    let summary = trainer.run(&AtomicBool::new(false), |_| {}).unwrap();
    assert!(summary.last.env_steps >= 120_000);

    let (policy, mut world) = trained_policy_in_env1(&trainer, &sim);
    let device = Device::default();
    let trained = arrivals(&mut world, 100, |s| {
        let m = policy.means(s, &device);
        [m[0], m[1]]
    });
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
    let random = arrivals(&mut world, 100, |_| {
        [
            rng.random::<f32>() * 2.0 - 1.0,
            rng.random::<f32>() * 2.0 - 1.0,
        ]
    });
    eprintln!(
        "arrivals out of 100: trained {trained}, random {random}; {:?}",
        summary.last
    );
    // Measured with the fused update (the CPU default): trained 38, random 0; with the
    // surrogate's sign flipped, 0. Before it, on burn's update: 35 (seeds 4 and 5 gave 17).
    assert!(
        trained >= random + 15,
        "trained {trained} vs random {random}"
    );
}

/// Trains Env 1 of the paper's world with its fuzzy reward, `cfg`'s settings and the
/// paper's 1 000 training episodes, then returns how many of 50 test episodes the
/// deterministic policy arrives in.
fn env1_test_arrivals(cfg: TrainConfig) -> usize {
    let sim = cfg.sim.clone();
    let mut trainer = Trainer::new(cfg).unwrap();
    let summary = trainer.run(&AtomicBool::new(false), |_| {}).unwrap();
    let (policy, mut world) = trained_policy_in_env1(&trainer, &sim);
    let device = Device::default();
    let episodes = evaluate(&mut world, 50, 1_000_000, |s| {
        let m = policy.means(s, &device);
        [m[0], m[1]]
    })
    .unwrap();
    let arrived = episodes
        .iter()
        .filter(|e| e.outcome == Outcome::Arrived)
        .count();
    eprintln!(
        "Env 1, 1 000 episodes: {arrived} of 50 test episodes arrived; training {:?}",
        summary.table3.all
    );
    arrived
}

fn real_task() -> TrainConfig {
    TrainConfig {
        env: 1,
        episodes: Some(1000),
        seed: 7,
        transport: learner::LocalTransport::Inproc,
        ..TrainConfig::default()
    }
}

/// The real task with every default (the whole detour controller under the network, in its
/// fifth revision, which turns back from walls its arc would come near; the network reads
/// the raw state; a learning rate of 3e-5, the critic's 60-update warm-up). About 15 s on
/// one core.
#[test]
fn the_defaults_learn_to_navigate_env1() {
    let arrived = env1_test_arrivals(real_task());
    // Measured: 50 of 50 (training: 896 arrivals, 66 crashes); with the surrogate's sign
    // flipped, 0 (519 crashes in training) — the controller alone does not carry a policy
    // that learns the wrong way, and neither does the warm-up. (Under the detour's fourth
    // revision: 50 and 0, training 931 / 28 and 403 crashes; under the third: 50 and 0,
    // training 933 / 41 and 409 crashes; with the egocentric encoding, the default until
    // 2026-12-23: 50 and 0, training 969 / 19 and 419 crashes.)
    assert!(arrived >= 42, "{arrived} of 50 arrived");
}

/// The real task with no prior: the network alone must learn to navigate (the controller's
/// share in the defaults could carry a policy that learned nothing). About 15 s on one core.
#[test]
fn the_network_alone_learns_to_navigate_env1() {
    let arrived = env1_test_arrivals(TrainConfig {
        prior: policy::Prior::None,
        // The network alone needs the goal in its own frame; the raw state, the default under
        // the detour, leaves it stalling in front of the obstacle (docs/learner.md).
        encoding: policy::Encoding::Egocentric,
        // The paper's rate and no critic's warm-up, which the bound was measured with: a slow
        // rate and a critic fit first suit a strong prior, not a network on its own (with the
        // default 60-update warm-up this seed gave 43 of 50, training 561 / 158).
        ppo: PpoConfig {
            learning_rate: 1e-4,
            critic_warmup_updates: 0,
            ..PpoConfig::default()
        },
        ..real_task()
    });
    // Measured with the fused update (the CPU default): 47 of 50 (training: 753 arrivals, 83
    // crashes); with the surrogate's sign flipped, 0 (845 crashes in training). On burn's
    // update the same seed gave 45 (628 / 162).
    assert!(arrived >= 35, "{arrived} of 50 arrived");
}

/// The first updates of the real task stay near the policy that collected them (the previous
/// defaults' settings, where a drift was once seen: `learner train` with the log-std built
/// by `Tensor::full` gave approx-KL 0.22, 0.28, 1.8 on these batches and never arrived).
#[test]
fn the_first_updates_stay_close_to_the_behaviour_policy() {
    let cfg = TrainConfig {
        env: 1,
        episodes: None,
        steps: Some(3 * 2048),
        encoding: policy::Encoding::Raw,
        prior: policy::Prior::None,
        init_log_std: 0.0,
        horizon: 128,
        seed: 1,
        transport: learner::LocalTransport::Inproc,
        ppo: PpoConfig {
            minibatches: 32,
            clip_value_loss: true,
            anneal_lr: false,
            learning_rate: 1e-4,
            // The actor learns from the first update, so that its drift can be seen.
            critic_warmup_updates: 0,
            ..PpoConfig::default()
        },
        ..TrainConfig::default()
    };
    let mut kls = Vec::new();
    Trainer::new(cfg)
        .unwrap()
        .run(&AtomicBool::new(false), |p| kls.push(p.update.approx_kl))
        .unwrap();
    // Measured: 0.0049, 0.0034, 0.0012.
    assert_eq!(kls.len(), 3);
    assert!(
        kls.iter().all(|&kl| kl < 0.02),
        "approx-KL per update: {kls:?}"
    );
}
