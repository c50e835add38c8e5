//! A classical reactive controller: go to the goal, slow down and steer away from what the
//! four sectors show, back off when something is close ahead. It reads exactly the state
//! the policy reads (SPEC §5), so it is a fair comparison row and drives the demos before a
//! policy is trained.
//!
//! The front sectors also cover the robot's sides (each spans 90°), so an obstacle beside
//! the robot looks like one ahead. The controller therefore keeps creeping forward while it
//! turns away in the caution band — it follows the obstacle's boundary until the goal side
//! clears, like a Bug algorithm — and only backs off inside the danger distance.

use serde::{Deserialize, Serialize};

use crate::geometry::wrap_angle;
use crate::world::STATE_DIM;

/// A controller that reads the 11-value state and acts in policy units ([−1, 1]²): the
/// baseline and the detour, as demos, comparison rows and priors under the network.
pub trait Controller {
    /// The action for state S(k).
    fn act(&self, s: &[f32; STATE_DIM]) -> [f32; 2];
}

impl Controller for Baseline {
    fn act(&self, s: &[f32; STATE_DIM]) -> [f32; 2] {
        Baseline::act(self, s)
    }
}

/// Tuning of the baseline (m, m/s, rad/s, 1/s).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BaselineConfig {
    /// Cruise speed (m/s).
    pub cruise_speed: f32,
    /// Heading gain: commanded Wz per rad of heading error (1/s).
    pub heading_gain: f32,
    /// Front sectors below this slow the robot and turn it away (m).
    pub caution_distance: f32,
    /// Front sectors below this make the robot back off (m).
    pub danger_distance: f32,
    /// Reverse speed when backing off (m/s, positive).
    pub reverse_speed: f32,
    /// Forward speed kept while turning away in the caution band (m/s).
    pub creep_speed: f32,
    /// Velocity-increment scale of the environment (m/s or rad/s per action unit).
    pub action_scale: f32,
    /// Velocity limits the controller plans with (m/s, rad/s).
    pub max_speed: [f32; 2],
}

impl Default for BaselineConfig {
    fn default() -> Self {
        Self {
            cruise_speed: 0.2,
            heading_gain: 1.0,
            caution_distance: 0.45,
            danger_distance: 0.2,
            reverse_speed: 0.2,
            creep_speed: 0.1,
            action_scale: 0.05,
            max_speed: [0.2, 0.2],
        }
    }
}

/// The baseline controller.
#[derive(Clone, Debug, Default)]
pub struct Baseline {
    cfg: BaselineConfig,
}

impl Baseline {
    /// A controller with `cfg`.
    pub fn new(cfg: BaselineConfig) -> Self {
        Self { cfg }
    }

    /// The target body velocity (Vx m/s, Wz rad/s) for state S(k).
    pub fn target_velocity(&self, s: &[f32; STATE_DIM]) -> (f32, f32) {
        let c = &self.cfg;
        let [vmax, wmax] = c.max_speed;
        let (theta1, heading) = (s[3], s[4]);
        let [rear_left, front_left, front_right, rear_right] = [s[7], s[8], s[9], s[10]];
        let error = wrap_angle(theta1 - heading);
        let front = front_left.min(front_right);
        let rear = rear_left.min(rear_right);
        if front < c.danger_distance && rear > c.danger_distance {
            return (-c.reverse_speed, self.away(front_left, front_right));
        }
        let align = error.cos().max(0.0);
        if front < c.caution_distance {
            return self.evade(front_left, front_right, c.caution_distance, align);
        }
        let steer = (c.heading_gain * error).clamp(-wmax, wmax);
        // Aligning in place is slow at 0.2 rad/s, so keep moving forward while turning.
        ((c.cruise_speed * align * align).min(vmax), steer)
    }

    /// Full turn away from the nearer front side (rad/s).
    fn away(&self, front_left: f32, front_right: f32) -> f32 {
        let wmax = self.cfg.max_speed[1];
        if front_left < front_right {
            -wmax
        } else {
            wmax
        }
    }

    /// The caution band below `caution` (m): turn away from the nearer front side while
    /// creeping forward, faster the farther the obstacle and the better `align`ed (0–1)
    /// with the way on.
    pub(crate) fn evade(
        &self,
        front_left: f32,
        front_right: f32,
        caution: f32,
        align: f32,
    ) -> (f32, f32) {
        let c = &self.cfg;
        let front = front_left.min(front_right);
        let closeness = ((caution - front) / (caution - c.danger_distance)).clamp(0.0, 1.0);
        let speed = c.creep_speed + (c.cruise_speed - c.creep_speed) * (1.0 - closeness) * align;
        (speed, self.away(front_left, front_right))
    }

    /// The action (policy units, [−1, 1]²) that moves the velocity towards the target.
    pub fn act(&self, s: &[f32; STATE_DIM]) -> [f32; 2] {
        self.action_towards(self.target_velocity(s), s)
    }

    /// The action (policy units, [−1, 1]²) that moves the velocity in `s` towards `(vx, wz)`.
    pub(crate) fn action_towards(&self, (vx, wz): (f32, f32), s: &[f32; STATE_DIM]) -> [f32; 2] {
        let k = self.cfg.action_scale;
        [
            ((vx - s[5]) / k).clamp(-1.0, 1.0),
            ((wz - s[6]) / k).clamp(-1.0, 1.0),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(theta1: f32, heading: f32, sectors: [f32; 4]) -> [f32; STATE_DIM] {
        let mut s = [0.0; STATE_DIM];
        s[3] = theta1;
        s[4] = heading;
        s[7..].copy_from_slice(&sectors);
        s
    }

    #[test]
    fn heads_for_the_goal_in_free_space() {
        let b = Baseline::default();
        let (v, w) = b.target_velocity(&state(0.3, 0.0, [0.5; 4]));
        assert!(v > 0.15 && w > 0.0);
        assert_eq!(b.act(&state(0.0, 0.0, [0.5; 4])), [1.0, 0.0]);
    }

    #[test]
    fn backs_off_and_turns_away_from_a_close_obstacle() {
        let b = Baseline::default();
        let (v, w) = b.target_velocity(&state(0.0, 0.0, [0.5, 0.15, 0.4, 0.5]));
        assert!(v < 0.0 && w < 0.0, "{v} {w}");
        // In the caution band it creeps forward while turning away from the nearer side.
        let (v, w) = b.target_velocity(&state(0.0, 0.0, [0.5, 0.5, 0.35, 0.5]));
        assert!((0.1..0.2).contains(&v) && w > 0.0, "{v} {w}");
    }
}
