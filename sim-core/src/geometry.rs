//! Poses, frames and angle conventions.
//!
//! The world frame has its origin at the arena centre, x east, y north, z up; the body frame
//! has x forward and y to the robot's left. Distances are metres, angles radians.

pub use parry2d::math::Vec2;

use std::f32::consts::PI;

/// Wraps an angle (rad) into (−π, π], the convention of SPEC §0.
#[inline]
pub fn wrap_angle(angle: f32) -> f32 {
    let wrapped = angle - (2.0 * PI) * ((angle + PI) / (2.0 * PI)).floor();
    // `wrapped` is in [−π, π); the interval is half-open on the other side.
    if wrapped <= -PI {
        wrapped + 2.0 * PI
    } else {
        wrapped
    }
}

/// A planar pose in the world frame: position (m) and heading (rad, wrapped to (−π, π]).
#[derive(Clone, Copy, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Pose {
    /// World-frame x of the wheel-axle midpoint (m).
    pub x: f32,
    /// World-frame y of the wheel-axle midpoint (m).
    pub y: f32,
    /// Heading: angle of the body x axis from the world x axis (rad).
    pub heading: f32,
}

impl Pose {
    /// A pose at world position (`x`, `y`) m with `heading` rad (wrapped).
    pub fn new(x: f32, y: f32, heading: f32) -> Self {
        Self {
            x,
            y,
            heading: wrap_angle(heading),
        }
    }

    /// The position as a world-frame vector (m).
    #[inline]
    pub fn position(&self) -> Vec2 {
        Vec2::new(self.x, self.y)
    }

    /// Maps a body-frame point (m) to the world frame (m).
    #[inline]
    pub fn body_to_world(&self, body: Vec2) -> Vec2 {
        let (s, c) = self.heading.sin_cos();
        Vec2::new(
            self.x + c * body.x - s * body.y,
            self.y + s * body.x + c * body.y,
        )
    }

    /// Rotates a body-frame direction into the world frame.
    #[inline]
    pub fn rotate_to_world(&self, body_dir: Vec2, sin_cos: (f32, f32)) -> Vec2 {
        let (s, c) = sin_cos;
        Vec2::new(
            c * body_dir.x - s * body_dir.y,
            s * body_dir.x + c * body_dir.y,
        )
    }
}

/// Serde for [`Vec2`] as `[x, y]`, so state snapshots need no serde feature of the math crate.
pub mod vec2_serde {
    use super::Vec2;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// Writes `v` as `[x, y]`.
    pub fn serialize<S: Serializer>(v: &Vec2, s: S) -> Result<S::Ok, S::Error> {
        [v.x, v.y].serialize(s)
    }

    /// Reads `[x, y]`.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec2, D::Error> {
        let [x, y] = <[f32; 2]>::deserialize(d)?;
        Ok(Vec2::new(x, y))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_maps_into_half_open_interval() {
        assert_eq!(wrap_angle(PI), PI);
        assert_eq!(wrap_angle(-PI), PI);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-5);
        assert!((wrap_angle(0.5) - 0.5).abs() < 1e-7);
        assert!((wrap_angle(-0.5 - 2.0 * PI) + 0.5).abs() < 1e-5);
        for i in -1000..1000 {
            let a = wrap_angle(i as f32 * 0.0317);
            assert!(a > -PI && a <= PI, "{a}");
        }
    }

    #[test]
    fn body_to_world_rotates_then_translates() {
        let pose = Pose::new(1.0, 2.0, PI / 2.0);
        let p = pose.body_to_world(Vec2::new(-0.032, 0.0));
        assert!((p.x - 1.0).abs() < 1e-6 && (p.y - (2.0 - 0.032)).abs() < 1e-6);
    }
}
