//! A go-to-goal controller that plans a detour: it leaves the start on a circular arc that
//! passes the start–goal midpoint at a set clearance and follows it to the goal by pure
//! pursuit, falling back on the baseline controller where the arc's plan no longer holds.
//!
//! It plans with what SPEC §4 says of the layouts: the static obstacle stands at the
//! midpoint of start and goal, and Env 2–4's moving obstacles orbit it (or the goal) at
//! 0.5–1.0 m. The baseline heads straight for the goal, through the orbit round the
//! midpoint, where an obstacle as fast as the robot and seen 0.5 m away catches it
//! (docs/baseline.md); the arc passes the orbit outside, unseen. It reads exactly the
//! 11-value state the policy reads (SPEC §5), and no memory: the arc lives in the velocity
//! state. Pure pursuit steers the curvature κ = 2·sin θ / ΔE of the circle through the
//! robot and the goal tangent to its heading (θ the goal's bearing from the heading), and
//! that circle is the same at every point of its own path, so once the robot moves along
//! it, every step asks for the same circle again.
//!
//! Only the start is planned. A robot that stands (Vx under `start_speed`) sees ΔE = 2d,
//! d the distance to the midpoint: the circle through start and goal whose nearest point
//! to the midpoint is `clearance` away has its centre h = (d² − c²)/2c beyond the midpoint
//! on the other side, and leaves the start at θ = atan2(d, h) from the line to the goal
//! (90° when d = c: the circle round the midpoint). It turns on the spot until the goal
//! bears that way — to the side it already bears to — and sets off. On the arc, an inner
//! rear sector (the midpoint's side) under `flee_at` with the outer side clear is the
//! orbiting obstacle beside or behind: the robot runs from it at the cruise speed, faster
//! than the obstacle, turning outward if it shows in front as well. Elsewhere, wherever
//! anything is within `seen` (a wall the arc bulges into, an obstacle it meets) the
//! baseline's straight approach and boundary following take over, and in the band between
//! `seen` and `caution_distance` in front it turns away while creeping, as the baseline
//! does. Near the goal (within `direct_within`: the goal's own orbit in Env 3 and 4) the
//! baseline drives too, but backs off from what it sees ahead at `goal_danger_distance`
//! rather than at the baseline's 0.2 m, which lets the orbiting obstacle pass.
//!
//! The tuning was chosen on the tuning test episodes (seed 2 000 000, docs/baseline.md),
//! and running from the orbit checked on 5 000 layouts no setting was chosen on.

use serde::{Deserialize, Serialize};

use crate::baseline::{Baseline, BaselineConfig, Controller};
use crate::geometry::wrap_angle;
use crate::world::STATE_DIM;

/// Tuning of the detour controller (m, m/s, rad).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DetourConfig {
    /// Distance at which the planned arc passes the start–goal midpoint (m): outside the
    /// 1.0 m orbit, the obstacle's 0.2 m radius and the robot's 0.105 m.
    pub clearance: f32,
    /// Within this distance of the goal the baseline steers (m).
    pub direct_within: f32,
    /// A sector reading under this hands the step to the baseline (m).
    pub seen: f32,
    /// A front sector under this makes the robot turn away while creeping (m).
    pub caution_distance: f32,
    /// Within `direct_within` of the goal, a front sector under this makes the robot back
    /// off (m): the baseline's danger distance there. The obstacle that orbits the goal
    /// crosses the robot's path at up to 0.19 m/s; backing off from it at 0.45 m instead of
    /// the baseline's 0.2 lets it pass (0.4 until 2026-12-23).
    pub goal_danger_distance: f32,
    /// Below this forward speed the robot is standing and plans its arc (m/s).
    pub start_speed: f32,
    /// How far from the planned bearing a standing robot may set off (rad).
    pub start_tolerance: f32,
    /// On the arc, the inner rear sector (the midpoint's side) reading under this, with
    /// nothing within `seen` on the outer side, makes the robot run from it (m); 0 never
    /// does (the detour as it was until 2026-12-22).
    pub flee_at: f32,
    /// While it runs, how fast it turns outward when the inner front sector reads under
    /// `flee_at` too (rad/s).
    pub flee_turn: f32,
    /// The goal bears at least this far off the heading on the arc (rad): nearer the
    /// heading there is no inner side to run from.
    pub flee_min_bearing: f32,
    /// The baseline it falls back on, and whose speeds and limits it drives with.
    pub baseline: BaselineConfig,
}

impl Default for DetourConfig {
    fn default() -> Self {
        Self {
            clearance: 1.4,
            direct_within: 1.8,
            seen: 0.3,
            caution_distance: 0.4,
            goal_danger_distance: 0.45,
            start_speed: 0.05,
            start_tolerance: 0.15,
            flee_at: 0.3,
            flee_turn: 0.1,
            flee_min_bearing: 0.2,
            baseline: BaselineConfig::default(),
        }
    }
}

/// The detour controller.
#[derive(Clone, Debug)]
pub struct Detour {
    cfg: DetourConfig,
    baseline: Baseline,
    /// The baseline near the goal, backing off at `goal_danger_distance`.
    near_goal: Baseline,
}

impl Default for Detour {
    fn default() -> Self {
        Self::new(DetourConfig::default())
    }
}

impl Detour {
    /// A controller with `cfg`.
    pub fn new(cfg: DetourConfig) -> Self {
        let baseline = Baseline::new(cfg.baseline.clone());
        let near_goal = Baseline::new(BaselineConfig {
            danger_distance: cfg.goal_danger_distance,
            ..cfg.baseline.clone()
        });
        Self {
            cfg,
            baseline,
            near_goal,
        }
    }

    /// The bearing of the goal from the heading at which a robot standing `distance` (m)
    /// from it sets off (rad, ≥ 0): the tangent at the start of the arc that passes the
    /// midpoint at the clearance.
    pub fn start_bearing(&self, distance: f32) -> f32 {
        let c = self.cfg.clearance;
        let d = distance / 2.0;
        d.atan2((d * d - c * c) / (2.0 * c))
    }

    /// The target body velocity (Vx m/s, Wz rad/s) for state S(k).
    pub fn target_velocity(&self, s: &[f32; STATE_DIM]) -> (f32, f32) {
        let c = &self.cfg;
        let [vmax, wmax] = c.baseline.max_speed;
        let (distance, theta1, heading, vx) = (s[2], s[3], s[4], s[5]);
        let [rear_left, front_left, front_right, rear_right] = [s[7], s[8], s[9], s[10]];
        let nearest = front_left.min(front_right).min(rear_left).min(rear_right);
        if distance < c.direct_within {
            return self.near_goal.target_velocity(s);
        }
        let bearing = wrap_angle(theta1 - heading);
        if let Some(run) = self.flee(bearing, [rear_left, front_left, front_right, rear_right]) {
            return run;
        }
        if nearest < c.seen {
            return self.baseline.target_velocity(s);
        }
        if vx < c.start_speed {
            let side = if bearing >= 0.0 { 1.0 } else { -1.0 };
            let off = bearing - side * self.start_bearing(distance);
            if off.abs() > c.start_tolerance {
                let turn = 2.0 * c.baseline.heading_gain * off;
                return (0.0, turn.clamp(-wmax, wmax));
            }
        }
        if front_left.min(front_right) < c.caution_distance {
            return self
                .baseline
                .evade(front_left, front_right, c.caution_distance, 1.0);
        }
        // Pure pursuit, slowed where the circle is tighter than the turn rate allows.
        let curvature = 2.0 * bearing.sin() / distance;
        let mut speed = c.baseline.cruise_speed.min(vmax);
        if curvature.abs() * speed > wmax {
            speed = wmax / curvature.abs();
        }
        (speed, (speed * curvature).clamp(-wmax, wmax))
    }

    /// Running from what the arc's inner side shows behind (Vx m/s, Wz rad/s), or `None`.
    ///
    /// The goal bearing's side is the arc's inner side, where the midpoint and its orbit
    /// lie, so what an inner rear sector shows is most likely the orbiting obstacle beside
    /// or behind the robot. The baseline would creep and turn for the goal — into the orbit
    /// — while the robot at the cruise speed (0.2 m/s) outruns an obstacle of at most
    /// 0.19 m/s; turning outward when it shows in front as well widens the gap. With
    /// anything on the outer side too (a wall the arc bulges into) the baseline decides.
    fn flee(
        &self,
        bearing: f32,
        [rear_left, front_left, front_right, rear_right]: [f32; 4],
    ) -> Option<(f32, f32)> {
        let c = &self.cfg;
        if bearing.abs() <= c.flee_min_bearing {
            return None;
        }
        // The goal to the left: the arc turns left and its inner side is the left.
        let (inner_front, inner_rear, outer) = if bearing > 0.0 {
            (front_left, rear_left, front_right.min(rear_right))
        } else {
            (front_right, rear_right, front_left.min(rear_left))
        };
        if inner_rear >= c.flee_at || outer < c.seen {
            return None;
        }
        let [vmax, wmax] = c.baseline.max_speed;
        let outward = -bearing.signum() * c.flee_turn.min(wmax);
        let turn = if inner_front < c.flee_at {
            outward
        } else {
            0.0
        };
        Some((c.baseline.cruise_speed.min(vmax), turn))
    }

    /// The action (policy units, [−1, 1]²) that moves the velocity towards the target.
    pub fn act(&self, s: &[f32; STATE_DIM]) -> [f32; 2] {
        self.baseline.action_towards(self.target_velocity(s), s)
    }
}

impl Controller for Detour {
    fn act(&self, s: &[f32; STATE_DIM]) -> [f32; 2] {
        Detour::act(self, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A standing robot `distance` from the goal, which bears `bearing` from its heading.
    fn standing(distance: f32, bearing: f32) -> [f32; STATE_DIM] {
        let mut s = [0.0; STATE_DIM];
        s[2] = distance;
        s[3] = bearing;
        s[7..].copy_from_slice(&[0.5; 4]);
        s
    }

    #[test]
    fn the_start_bearing_is_the_circle_round_the_midpoint_at_the_clearance() {
        let d = Detour::default();
        let c = d.cfg.clearance;
        assert!((d.start_bearing(2.0 * c) - std::f32::consts::FRAC_PI_2).abs() < 1e-6);
        // Farther away the arc is flatter: its centre h beyond the midpoint, radius √(d²+h²),
        // and its nearest point to the midpoint R − h is the clearance.
        for distance in [3.0f32, 5.0, 9.0] {
            let theta = d.start_bearing(distance);
            let half = distance / 2.0;
            let radius = half / theta.sin();
            let h = radius * theta.cos();
            assert!(theta < std::f32::consts::FRAC_PI_2);
            assert!((radius - h - c).abs() < 1e-4, "{distance}: {}", radius - h);
        }
    }

    #[test]
    fn a_standing_robot_turns_to_the_arc_on_the_side_the_goal_bears_to() {
        let d = Detour::default();
        // The goal dead ahead, slightly left: turn right until it bears the start bearing left.
        let (v, w) = d.target_velocity(&standing(4.0, 0.05));
        assert_eq!(v, 0.0);
        assert!(w < 0.0, "{w}");
        let (v, w) = d.target_velocity(&standing(4.0, -0.05));
        assert_eq!(v, 0.0);
        assert!(w > 0.0, "{w}");
        // At the start bearing it sets off along the circle: forward, turning towards the goal.
        let (v, w) = d.target_velocity(&standing(4.0, d.start_bearing(4.0)));
        assert!(v > 0.0 && w > 0.0, "{v} {w}");
    }

    #[test]
    fn on_its_arc_it_keeps_the_circles_curvature() {
        let d = Detour::default();
        let mut s = standing(4.0, 0.6);
        s[5] = 0.2;
        let (v, w) = d.target_velocity(&s);
        assert!((w / v - 2.0 * 0.6f32.sin() / 4.0).abs() < 1e-6, "{v} {w}");
    }

    #[test]
    fn on_its_arc_it_runs_from_what_its_inner_side_shows_behind() {
        let d = Detour::default();
        let b = Baseline::default();
        for side in [1.0f32, -1.0] {
            // The goal bears left (right): the inner sectors are the left (right) ones.
            let mut s = standing(4.0, 0.6 * side);
            s[5] = 0.1;
            let (inner_rear, inner_front, outer_front) =
                if side > 0.0 { (7, 8, 9) } else { (10, 9, 8) };
            s[inner_rear] = 0.25;
            assert_eq!(d.target_velocity(&s), (0.2, 0.0), "{side}");
            s[inner_front] = 0.25;
            let (v, w) = d.target_velocity(&s);
            assert!(v == 0.2 && w * side < 0.0, "{side}: {v} {w}");
            // Hemmed in on the outer side too, the baseline decides.
            s[outer_front] = 0.25;
            assert_eq!(d.target_velocity(&s), b.target_velocity(&s), "{side}");
        }
        // Heading straight for the goal there is no inner side.
        let mut s = standing(4.0, 0.1);
        s[5] = 0.1;
        s[7] = 0.25;
        assert_eq!(d.target_velocity(&s), b.target_velocity(&s));
    }

    #[test]
    fn near_the_goal_or_an_obstacle_the_baseline_drives() {
        let d = Detour::default();
        let b = Baseline::default();
        let near = standing(1.0, 0.7);
        assert_eq!(d.target_velocity(&near), b.target_velocity(&near));
        let mut blocked = standing(4.0, 0.7);
        blocked[9] = 0.25;
        assert_eq!(d.target_velocity(&blocked), b.target_velocity(&blocked));
        // Near the goal it backs off from what it sees ahead at 0.45 m, not at the
        // baseline's 0.2 m.
        let mut ahead = standing(1.0, 0.0);
        ahead[9] = 0.42;
        let (v, _) = d.target_velocity(&ahead);
        assert!(v < 0.0 && b.target_velocity(&ahead).0 > 0.0, "{v}");
    }
}
