//! criterion benchmarks of the simulator's hot paths: a vectorised step of each environment,
//! the LiDAR (culled sectors and the full scan, free and crowded), and the fuzzy reward
//! (table lookup and the direct Mamdani computation).
//!
//! `cargo bench -p sim-core --bench sim`; throughput is reported in environment steps.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use sim_core::lidar::{Circle, Lidar, NoiseKey, ScanInput};
use sim_core::{
    EnvKind, FuzzyReward, LidarConfig, RewardConfig, RewardModel, StepBatch, Vec2, VecEnv,
    WorldConfig,
};
use std::hint::black_box;
use std::sync::Arc;

const ENVS: usize = 64;

fn env_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("env_step");
    group.throughput(Throughput::Elements(ENVS as u64));
    for env in EnvKind::ALL {
        let rewards = Arc::new(RewardModel::new(RewardConfig::default()).unwrap());
        let mut envs =
            VecEnv::new(Arc::new(WorldConfig::default()), rewards, env, ENVS, 1).unwrap();
        let mut rng = Pcg64Mcg::seed_from_u64(2);
        // A long stream of random actions, replayed cyclically, keeps the RNG out of the timing.
        let actions: Vec<[f32; 2]> = (0..ENVS * 4096)
            .map(|_| {
                [
                    rng.random::<f32>() * 2.0 - 1.0,
                    rng.random::<f32>() * 2.0 - 1.0,
                ]
            })
            .collect();
        let mut batch = StepBatch::default();
        let mut t = 0;
        group.bench_function(BenchmarkId::new("noise_on", env.number()), |b| {
            b.iter(|| {
                let a = &actions[t * ENVS..(t + 1) * ENVS];
                t = (t + 1) % 4096;
                envs.step(a, &mut batch).unwrap();
                black_box(&batch.rewards);
            })
        });
    }
    group.finish();
}

fn lidar(c: &mut Criterion) {
    let mut group = c.benchmark_group("lidar");
    let mut lidar = Lidar::new(&LidarConfig::default());
    let crowded = [
        Circle {
            centre: Vec2::new(3.4, 3.2),
            radius: 0.2,
        },
        Circle {
            centre: Vec2::new(3.1, 3.7),
            radius: 0.2,
        },
        Circle {
            centre: Vec2::new(3.5, 3.8),
            radius: 0.105,
        },
    ];
    let far = [
        Circle {
            centre: Vec2::new(0.0, 0.0),
            radius: 0.2,
        },
        Circle {
            centre: Vec2::new(1.0, 1.0),
            radius: 0.2,
        },
    ];
    for (name, origin, circles) in [
        ("free", Vec2::new(-1.5, -1.0), &far[..]),
        ("crowded", Vec2::new(3.55, 3.45), &crowded[..]),
    ] {
        let mut step = 0u32;
        let mut input = ScanInput {
            origin,
            heading: 0.7,
            heading_sin_cos: 0.7f32.sin_cos(),
            circles,
            own_body: None,
            arena_half_size: 4.0,
            noise: NoiseKey {
                seed: 9,
                step: 0,
                robot: 0,
            },
        };
        group.bench_function(BenchmarkId::new("sectors_culled", name), |b| {
            b.iter(|| {
                step = step.wrapping_add(1);
                input.noise.step = step;
                black_box(lidar.sectors(black_box(&input)))
            })
        });
        let mut scan = vec![0.0; 360];
        group.bench_function(BenchmarkId::new("full_scan_360", name), |b| {
            b.iter(|| {
                lidar.scan(black_box(&input), &mut scan);
                black_box(lidar.reduce(&scan))
            })
        });
    }
    group.finish();
}

fn fuzzy(c: &mut Criterion) {
    let mut group = c.benchmark_group("fuzzy_reward");
    let reward = FuzzyReward::paper();
    let changes = [
        [-0.01f32, 0.0, 0.02],
        [0.01, -0.2, -0.01],
        [0.0, 0.0, 0.0],
        [0.3, 0.1, 0.2],
    ];
    let mut i = 0;
    group.bench_function("table", |b| {
        b.iter(|| {
            i = (i + 1) & 3;
            black_box(reward.reward(black_box(changes[i])))
        })
    });
    group.bench_function("direct_mamdani", |b| {
        b.iter(|| black_box(reward.reward_direct(black_box(changes[1])).unwrap()))
    });
    group.finish();
}

criterion_group!(benches, env_step, lidar, fuzzy);
criterion_main!(benches);
