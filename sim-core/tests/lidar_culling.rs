//! The culled sector computation equals the full 360-beam scan, bit for bit, on random
//! layouts (SPEC §3: "an implementation may cull on that bound but must equal the full
//! 360-beam computation").

use proptest::prelude::*;
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use sim_core::lidar::{Circle, Lidar, NoiseKey, ScanInput};
use sim_core::{
    EnvKind, LidarConfig, RewardConfig, RewardModel, Vec2, World, WorldConfig, derive_seed,
};
use std::f32::consts::PI;
use std::sync::Arc;

#[derive(Debug, Clone)]
struct LayoutCase {
    origin: (f32, f32),
    heading: f32,
    circles: Vec<(f32, f32, f32)>,
    own_body: Option<usize>,
    noise_std: f32,
    seed: u64,
    step: u32,
}

/// Layouts biased towards the interesting cases: circles within a metre of the LiDAR
/// (many inside the cull radius), origins near walls and corners, overlapping shapes.
fn layout() -> impl Strategy<Value = LayoutCase> {
    let coord = prop_oneof![-3.99f32..3.99, 3.3f32..3.99, -3.99f32..-3.3];
    let circle = (
        -1.0f32..1.0,
        -1.0f32..1.0,
        prop_oneof![Just(0.2f32), Just(0.105f32), 0.02f32..0.5],
    );
    (
        (coord.clone(), coord),
        -PI..PI,
        prop::collection::vec(circle, 0..7),
        any::<bool>(),
        prop_oneof![Just(0.0f32), Just(0.015f32), 0.0f32..0.06],
        any::<u64>(),
        0u32..600,
    )
        .prop_map(|(origin, heading, rel, own, noise_std, seed, step)| {
            let circles: Vec<_> = rel
                .iter()
                .map(|&(dx, dy, r)| (origin.0 + dx, origin.1 + dy, r))
                .collect();
            let own_body = (own && !circles.is_empty()).then_some(0);
            LayoutCase {
                origin,
                heading,
                circles,
                own_body,
                noise_std,
                seed,
                step,
            }
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12_000, ..ProptestConfig::default() })]

    #[test]
    fn culled_sectors_equal_the_full_scan(case in layout()) {
        let mut lidar = Lidar::new(&LidarConfig { noise_std: case.noise_std, ..LidarConfig::default() });
        let circles: Vec<Circle> =
            case.circles.iter().map(|&(x, y, r)| Circle { centre: Vec2::new(x, y), radius: r }).collect();
        let input = ScanInput {
            origin: Vec2::new(case.origin.0, case.origin.1),
            heading: case.heading,
            heading_sin_cos: case.heading.sin_cos(),
            circles: &circles,
            own_body: case.own_body,
            arena_half_size: 4.0,
            noise: NoiseKey { seed: case.seed, step: case.step, robot: 0 },
        };
        let mut full = vec![0.0; lidar.beams()];
        lidar.scan(&input, &mut full);
        let expected = lidar.reduce(&full);
        let culled = lidar.sectors(&input);
        prop_assert_eq!(culled.map(f32::to_bits), expected.map(f32::to_bits), "culled {:?} full {:?}", culled, expected);
        // The scratch state is clean for the next scan: a second call gives the same answer.
        prop_assert_eq!(lidar.sectors(&input), culled);
    }
}

/// Along real episodes of every environment (a random walk that hits walls and obstacles),
/// the sectors the world computes equal the reduction of its full scan at every step.
#[test]
fn world_sectors_equal_the_full_scan_along_episodes() {
    let rewards = Arc::new(RewardModel::new(RewardConfig::default()).unwrap());
    let mut checked = 0;
    for env in EnvKind::ALL {
        for robots in [1, 2] {
            let mut world = World::new(
                Arc::new(WorldConfig::default()),
                rewards.clone(),
                env,
                robots,
            )
            .unwrap();
            let mut rng = Pcg64Mcg::seed_from_u64(derive_seed(env.number() as u64, robots as u64));
            let mut out = vec![sim_core::StepInfo::default(); robots];
            let mut scan = vec![0.0; 360];
            let lidar = Lidar::new(&world.config().lidar);
            for _ in 0..6 {
                world.reset(&mut rng).unwrap();
                while !world.is_done() {
                    let actions: Vec<[f32; 2]> = (0..robots)
                        .map(|_| {
                            [
                                rng.random::<f32>() * 2.0 - 0.8,
                                rng.random::<f32>() * 2.0 - 1.0,
                            ]
                        })
                        .collect();
                    world.step(&actions, &mut out);
                    for (i, info) in out.iter().enumerate().filter(|(_, o)| o.active) {
                        world.full_scan(i, &mut scan);
                        assert_eq!(
                            world.robots()[i].sectors,
                            lidar.reduce(&scan),
                            "{env:?} robot {i} k {}",
                            world.step_index()
                        );
                        assert_eq!(&info.state[7..], &world.robots()[i].sectors[..]);
                        checked += 1;
                    }
                }
            }
        }
    }
    assert!(checked > 5_000, "{checked}");
}
