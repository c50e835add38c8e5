//! TurtleBot3 Burger kinematics: velocity integration (Eq. 13–14), the wheel round trip with
//! the motor limit (Eq. 15) and exact arc integration of the pose (SPEC §2).

use crate::config::RobotConfig;
use crate::geometry::{Pose, wrap_angle};

/// Body-frame velocities: linear Vx (m/s) along the body x axis, angular Wz (rad/s) about z.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Velocity {
    /// Linear velocity Vx (m/s).
    pub vx: f32,
    /// Angular velocity Wz (rad/s).
    pub wz: f32,
}

/// Wheel angular speeds (rad/s), left and right.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WheelSpeeds {
    /// Left wheel ωl (rad/s).
    pub left: f32,
    /// Right wheel ωr (rad/s).
    pub right: f32,
}

/// Eq. 13–14: adds the increments (ΔVx m/s, ΔWz rad/s) to the previous reported velocities
/// and clamps them to the configured limits.
#[inline]
pub fn command_velocity(
    previous: Velocity,
    delta_vx: f32,
    delta_wz: f32,
    cfg: &RobotConfig,
) -> Velocity {
    Velocity {
        vx: (previous.vx + delta_vx).clamp(-cfg.max_linear_speed, cfg.max_linear_speed),
        wz: (previous.wz + delta_wz).clamp(-cfg.max_angular_speed, cfg.max_angular_speed),
    }
}

/// Eq. 15, inverse kinematics: wheel speeds (rad/s) for a body velocity, clamped to the motor
/// limit.
#[inline]
pub fn wheel_speeds(v: Velocity, cfg: &RobotConfig) -> WheelSpeeds {
    let (d, l, limit) = (
        cfg.wheel_diameter,
        cfg.wheel_separation,
        cfg.max_wheel_speed,
    );
    WheelSpeeds {
        left: ((2.0 * v.vx - v.wz * l) / d).clamp(-limit, limit),
        right: ((2.0 * v.vx + v.wz * l) / d).clamp(-limit, limit),
    }
}

/// Eq. 15, forward kinematics: the body velocity the wheels produce.
#[inline]
pub fn body_velocity(w: WheelSpeeds, cfg: &RobotConfig) -> Velocity {
    let (d, l) = (cfg.wheel_diameter, cfg.wheel_separation);
    Velocity {
        vx: d * (w.left + w.right) / 4.0,
        wz: d * (w.right - w.left) / (2.0 * l),
    }
}

/// One control step of the velocity chain: command (Eq. 13–14) then the wheel round trip
/// (Eq. 15). The result is what the state reports and what moves the robot.
#[inline]
pub fn step_velocity(
    previous: Velocity,
    delta_vx: f32,
    delta_wz: f32,
    cfg: &RobotConfig,
) -> Velocity {
    body_velocity(
        wheel_speeds(command_velocity(previous, delta_vx, delta_wz, cfg), cfg),
        cfg,
    )
}

/// Exact unicycle integration over `dt` seconds at constant (Vx, Wz): the robot follows a
/// circular arc (a segment when Wz = 0). The chord form stays accurate as Wz → 0.
#[inline]
pub fn integrate_pose(pose: Pose, v: Velocity, dt: f32) -> Pose {
    let dtheta = v.wz * dt;
    let chord = if dtheta.abs() < 1e-4 {
        // sin(x/2)·2/x = 1 − x²/24 + O(x⁴); the series keeps full f32 precision here.
        v.vx * dt * (1.0 - dtheta * dtheta / 24.0)
    } else {
        2.0 * v.vx / v.wz * (0.5 * dtheta).sin()
    };
    let (s, c) = (pose.heading + 0.5 * dtheta).sin_cos();
    Pose {
        x: pose.x + chord * c,
        y: pose.y + chord * s,
        heading: wrap_angle(pose.heading + dtheta),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::PI;

    fn cfg() -> RobotConfig {
        RobotConfig::default()
    }

    #[test]
    fn straight_motion_is_velocity_times_time() {
        let p = integrate_pose(
            Pose::new(0.5, -1.0, PI / 3.0),
            Velocity { vx: 0.2, wz: 0.0 },
            0.128,
        );
        assert!((p.x - (0.5 + 0.2 * 0.128 * 0.5)).abs() < 1e-6);
        assert!((p.y - (-1.0 + 0.2 * 0.128 * (PI / 3.0).sin())).abs() < 1e-6);
        assert!((p.heading - PI / 3.0).abs() < 1e-6);
    }

    #[test]
    fn arc_motion_stays_on_the_turning_circle() {
        // Radius R = Vx / Wz = 1 m about the centre to the left of the robot, (0, 1).
        let v = Velocity { vx: 0.2, wz: 0.2 };
        let mut p = Pose::new(0.0, 0.0, 0.0);
        for k in 1..=100 {
            p = integrate_pose(p, v, 0.128);
            let t = k as f32 * 0.128;
            let phi = 0.2 * t;
            assert!((p.x - phi.sin()).abs() < 2e-5, "k={k}");
            assert!((p.y - (1.0 - phi.cos())).abs() < 2e-5, "k={k}");
            assert!((p.heading - wrap_angle(phi)).abs() < 2e-5);
        }
        // A full circle (2π / (0.2 · 0.128) ≈ 245.4 steps) returns close to the start.
        let mut q = Pose::new(0.0, 0.0, 0.0);
        let n = (2.0 * PI / (0.2 * 0.128)).round() as usize;
        for _ in 0..n {
            q = integrate_pose(q, v, 0.128);
        }
        assert!(q.x.hypot(q.y) < 0.02, "{q:?}");
    }

    #[test]
    fn tiny_turn_rate_matches_the_straight_limit() {
        let a = integrate_pose(
            Pose::new(0.0, 0.0, 0.3),
            Velocity { vx: 0.2, wz: 1e-6 },
            0.128,
        );
        let b = integrate_pose(
            Pose::new(0.0, 0.0, 0.3),
            Velocity { vx: 0.2, wz: 0.0 },
            0.128,
        );
        assert!((a.x - b.x).abs() < 1e-7 && (a.y - b.y).abs() < 1e-7);
    }

    #[test]
    fn velocity_clamps_at_the_limits() {
        let c = cfg();
        let mut v = Velocity::default();
        for _ in 0..10 {
            v = step_velocity(v, 0.05, -0.05, &c);
        }
        assert!(
            (v.vx - 0.2).abs() < 1e-6 && (v.wz + 0.2).abs() < 1e-6,
            "{v:?}"
        );
        let v = step_velocity(Velocity { vx: 0.19, wz: 0.0 }, 0.05, 0.0, &c);
        assert!((v.vx - 0.2).abs() < 1e-6);
        let v = step_velocity(Velocity { vx: -0.2, wz: 0.2 }, -0.05, 0.05, &c);
        assert!((v.vx + 0.2).abs() < 1e-6 && (v.wz - 0.2).abs() < 1e-6);
    }

    #[test]
    fn wheel_round_trip_is_identity_below_the_motor_limit() {
        let c = cfg();
        // At the default limits the largest wheel speed is (0.4 + 0.032) / 0.066 = 6.545 rad/s.
        let w = wheel_speeds(Velocity { vx: 0.2, wz: 0.2 }, &c);
        assert!((w.right - 6.545_454).abs() < 1e-4 && w.right < c.max_wheel_speed);
        let v = body_velocity(w, &c);
        assert!((v.vx - 0.2).abs() < 1e-6 && (v.wz - 0.2).abs() < 1e-6);
    }

    #[test]
    fn motor_limit_binds_when_the_velocity_limits_are_raised() {
        let c = RobotConfig {
            max_linear_speed: 1.0,
            max_angular_speed: 2.0,
            ..cfg()
        };
        // 1 m/s straight needs 2/0.066 = 30.3 rad/s per wheel: both clamp to 6.67.
        let v = step_velocity(Velocity::default(), 1.0, 0.0, &c);
        assert!((v.vx - 0.066 * 6.67 / 2.0).abs() < 1e-6 && v.wz.abs() < 1e-6);
        // Pure rotation at 2 rad/s: wheels ±2·0.16/0.066 = ±4.85 rad/s, under the limit.
        let v = step_velocity(Velocity::default(), 0.0, 2.0, &c);
        assert!((v.wz - 2.0).abs() < 1e-5 && v.vx.abs() < 1e-6);
        // Combined: right wheel saturates, so both Vx and Wz shrink.
        let v = step_velocity(Velocity::default(), 0.2, 2.0, &c);
        let wr = 6.67_f32;
        let wl = (2.0 * 0.2 - 2.0 * 0.16) / 0.066;
        assert!((v.vx - 0.066 * (wl + wr) / 4.0).abs() < 1e-5);
        assert!((v.wz - 0.066 * (wr - wl) / 0.32).abs() < 1e-5);
    }
}
