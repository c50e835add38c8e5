//! The world's mirror symmetry, reflected in the world's x axis (y → −y).
//!
//! Every layout's mirror image is a layout of the same distribution — start and goal are
//! uniform over a square centred on the origin, the heading is uniform, and a moving
//! obstacle's direction s is ±1 with equal odds (SPEC §1, §4) — and the robot, its LiDAR (360
//! beams placed symmetrically about the body's x axis, the origin on that axis) and both
//! rewards are left–right symmetric. So the mirror image of an episode is an episode of the
//! same world: its states are [`mirror_state`] of the original's, its actions
//! [`mirror_action`] of the original's, its rewards and outcome the same. A learner can
//! train on each transition's mirror image as well as on the transition, twice the
//! experience from the same episodes (the test below steps a world and its mirror side by
//! side).
//!
//! The one asymmetry is Eq. 10's choice of sector when Wz is exactly 0 (the right-hand
//! sector both ways), which a policy's continuous actions almost never meet after the
//! first step.

use crate::geometry::{Pose, Vec2};
use crate::world::{ACTION_DIM, DynamicParams, Layout, RobotLayout, STATE_DIM};

/// S(k) of the mirror-image world: ΔEy, Θ1, Θ2 and Wz change sign, the left and right
/// sectors swap (Sensor1 ↔ Sensor4, Sensor2 ↔ Sensor3), the rest is unchanged.
pub fn mirror_state(s: &[f32; STATE_DIM]) -> [f32; STATE_DIM] {
    let [
        dx,
        dy,
        distance,
        theta1,
        heading,
        vx,
        wz,
        rear_left,
        front_left,
        front_right,
        rear_right,
    ] = *s;
    [
        dx,
        -dy,
        distance,
        mirror_angle(theta1),
        mirror_angle(heading),
        vx,
        -wz,
        rear_right,
        front_right,
        front_left,
        rear_left,
    ]
}

/// The action [ΔVx, ΔWz] (policy units) of the mirror-image world: ΔWz changes sign.
pub fn mirror_action(a: &[f32; ACTION_DIM]) -> [f32; ACTION_DIM] {
    [a[0], -a[1]]
}

/// The mirror image of `layout`: positions and headings reflected, every moving obstacle's
/// direction reversed (its radius kept).
pub fn mirror_layout(layout: &Layout) -> Layout {
    let point = |p: Vec2| Vec2::new(p.x, -p.y);
    Layout {
        robots: layout
            .robots
            .iter()
            .map(|r| RobotLayout {
                start: Pose::new(r.start.x, -r.start.y, mirror_angle(r.start.heading)),
                goal: point(r.goal),
                dynamic: r
                    .dynamic
                    .iter()
                    .map(|d| DynamicParams { r1: d.r1, s: -d.s })
                    .collect(),
            })
            .collect(),
    }
}

/// −a, kept in (−π, π]: π, its own mirror image, stays π.
fn mirror_angle(a: f32) -> f32 {
    if a == std::f32::consts::PI { a } else { -a }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{EnvKind, Outcome, StepInfo, World};
    use crate::{Baseline, RewardConfig, RewardModel, WorldConfig};
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;
    use std::sync::Arc;

    fn world(env: EnvKind) -> World {
        let mut cfg = WorldConfig::default();
        cfg.lidar.noise_std = 0.0;
        let rewards = RewardModel::new(RewardConfig::default()).unwrap();
        World::new(Arc::new(cfg), Arc::new(rewards), env, 1).unwrap()
    }

    fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
    }

    #[test]
    fn a_world_and_its_mirror_image_run_the_same_episode_mirrored() {
        let controller = Baseline::default();
        let mut rng = Pcg64Mcg::seed_from_u64(7);
        let mut compared = 0;
        for env in [EnvKind::Env1, EnvKind::Env2, EnvKind::Env3, EnvKind::Env4] {
            for episode in 0..6 {
                let (mut w, mut m) = (world(env), world(env));
                let layout = w.sample_layout(&mut rng).unwrap();
                w.reset_to(&layout, episode).unwrap();
                m.reset_to(&mirror_layout(&layout), episode).unwrap();
                let (mut s, mut sm) = (w.observe(0), m.observe(0));
                let (mut info, mut info_m) = ([StepInfo::default()], [StepInfo::default()]);
                for k in 0..512 {
                    assert!(
                        close(&mirror_state(&s), &sm, 1e-3),
                        "{env:?} episode {episode} step {k}: {s:?} mirrored is not {sm:?}"
                    );
                    let a = controller.act(&s);
                    w.step(&[a], &mut info);
                    m.step(&[mirror_action(&a)], &mut info_m);
                    let (o, om) = (&info[0], &info_m[0]);
                    if o.state[6] == 0.0 {
                        // Eq. 10 reads the right-hand sector both ways: the one asymmetry.
                        if o.outcome != om.outcome {
                            break;
                        }
                    } else {
                        assert_eq!(o.outcome, om.outcome, "{env:?} episode {episode} step {k}");
                        assert!(
                            (o.reward_fuzzy - om.reward_fuzzy).abs() <= 1e-3
                                && (o.reward_classic - om.reward_classic).abs() <= 1e-2,
                            "{env:?} episode {episode} step {k}: rewards {o:?} against {om:?}"
                        );
                    }
                    compared += 1;
                    if o.outcome != Outcome::Running {
                        break;
                    }
                    (s, sm) = (o.state, om.state);
                }
            }
        }
        assert!(compared > 2_000, "only {compared} steps compared");
    }

    #[test]
    fn mirroring_twice_is_the_identity() {
        let s = [1.0, -2.0, 2.2, -1.1, 3.0, 0.1, -0.2, 0.3, 0.4, 0.45, 0.5];
        assert_eq!(mirror_state(&mirror_state(&s)), s);
        assert_eq!(mirror_state(&s)[7..], [0.5, 0.45, 0.4, 0.3]);
        assert_eq!(mirror_action(&mirror_action(&[0.3, -0.7])), [0.3, -0.7]);
        assert_eq!(mirror_angle(std::f32::consts::PI), std::f32::consts::PI);
    }
}
