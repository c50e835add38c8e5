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
//! Which way round to go the state cannot say: it holds no absolute position, so the arc
//! takes the side the goal already bears to, and on a few layouts in a hundred that side's
//! bulge runs into a wall, where the baseline's straight approach leads through the orbit.
//! So early on the arc (the first 30 % of its turn), something ahead on the outer side
//! within `turn_back_at`, with nothing there behind, stops the robot if the arc would bring
//! it within `turn_back_within` (a wall at the angle the outer front and rear sectors give
//! it, which the circle turns parallel to), and a standing robot that sees something within
//! `turn_back_at`, with nothing in front within the baseline's danger distance, plans its
//! arc the other way round, bulging away from what it sees, at the wider
//! `turn_back_clearance`; turning on the spot for it, it leaves the step to the baseline
//! when the rear sector its turn sweeps reads under `seen`.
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
    /// Early on the arc, the outer front sector reading under this, with the outer rear
    /// sector reading at least this and the inner front at least `seen`, makes the robot
    /// stop and go round the other side (m) where its arc would bring it within
    /// `turn_back_within`: the wall its bulge is about to meet, ahead rather than alongside.
    /// 0 never does (the detour until 2026-12-24, the prior's third revision;
    /// docs/baseline.md, "Turning back from the wall").
    pub turn_back_at: f32,
    /// How early on the arc it turns back: while the goal bears more than this share of
    /// the start bearing of the circle the robot is on (0–1), that is, on the first
    /// 1 − `turn_back_before` of the circle's turn.
    pub turn_back_before: f32,
    /// The clearance of the arc a standing robot plans away from what it sees within
    /// `turn_back_at` (m): wider than `clearance`, because the start–goal midpoint is no
    /// longer the midpoint of robot and goal.
    pub turn_back_clearance: f32,
    /// It turns back only when the wall would come nearer than this on the arc (m): the
    /// nearest reading the circle would bring, estimated from the wall's angle to the
    /// heading (`wall_ahead_on_arc`). At `turn_back_at` or more every wall it stops
    /// for counts (the prior's fourth revision).
    pub turn_back_within: f32,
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
            turn_back_at: 0.45,
            turn_back_before: 0.7,
            turn_back_clearance: 1.9,
            turn_back_within: 0.3,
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
        start_bearing(distance, self.cfg.clearance)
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
        let sectors = [rear_left, front_left, front_right, rear_right];
        if let Some(run) = self.flee(bearing, sectors) {
            return run;
        }
        if vx >= c.start_speed && self.meets_wall_early(distance, bearing, sectors) {
            return (0.0, 0.0);
        }
        let standing = vx < c.start_speed;
        let front = front_left.min(front_right);
        let turning_back =
            standing && nearest < c.turn_back_at && front >= c.baseline.danger_distance;
        if nearest < c.seen && !turning_back {
            return self.baseline.target_velocity(s);
        }
        if standing {
            let (side, clearance) = if turning_back {
                (
                    away_side(bearing, sectors, c.turn_back_at),
                    c.turn_back_clearance,
                )
            } else if bearing >= 0.0 {
                (1.0, c.clearance)
            } else {
                (-1.0, c.clearance)
            };
            let off = bearing - side * start_bearing(distance, clearance);
            if off.abs() > c.start_tolerance {
                let turn = 2.0 * c.baseline.heading_gain * off;
                // Turning on the spot sweeps the rear sector on the far side of the turn
                // into the direction the crash rule reads (SPEC §7): with something there
                // the baseline decides.
                let swept = if turn > 0.0 { rear_right } else { rear_left };
                if turning_back && swept < c.seen {
                    return self.baseline.target_velocity(s);
                }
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
    fn flee(&self, bearing: f32, sectors: [f32; 4]) -> Option<(f32, f32)> {
        let c = &self.cfg;
        if bearing.abs() <= c.flee_min_bearing {
            return None;
        }
        let arc = ArcSides::of(bearing, sectors);
        if arc.inner_rear >= c.flee_at || arc.outer_front.min(arc.outer_rear) < c.seen {
            return None;
        }
        let [vmax, wmax] = c.baseline.max_speed;
        let outward = -bearing.signum() * c.flee_turn.min(wmax);
        let turn = if arc.inner_front < c.flee_at {
            outward
        } else {
            0.0
        };
        Some((c.baseline.cruise_speed.min(vmax), turn))
    }

    /// Whether the robot, `distance` (m) from the goal that bears `bearing` (rad) from its
    /// heading, is on the first part of its arc and sees something ahead on the arc's
    /// outer side and nothing behind there, which the circle would bring within
    /// `turn_back_within`: most likely the wall its bulge runs into.
    ///
    /// On a circle of radius R the goal bears θ with ΔE = 2R·sin θ, falling from the start
    /// bearing θ0 to 0, and the circle that passes the midpoint at the clearance c starts
    /// at cos θ0 = 1 − c/R; so θ/θ0 is the share of the circle's turn still ahead.
    fn meets_wall_early(&self, distance: f32, bearing: f32, sectors: [f32; 4]) -> bool {
        let c = &self.cfg;
        if c.turn_back_at <= 0.0 || bearing.abs() <= c.flee_min_bearing {
            return false;
        }
        let arc = ArcSides::of(bearing, sectors);
        if arc.outer_front >= c.turn_back_at
            || arc.outer_rear < c.turn_back_at
            || arc.inner_front < c.seen
        {
            return false;
        }
        let radius = distance / (2.0 * bearing.sin().abs());
        let start = (1.0 - c.clearance / radius).clamp(-1.0, 1.0).acos();
        bearing.abs() > c.turn_back_before * start
            && wall_ahead_on_arc(radius, arc.outer_front, arc.outer_rear) < c.turn_back_within
    }

    /// The action (policy units, [−1, 1]²) that moves the velocity towards the target.
    pub fn act(&self, s: &[f32; STATE_DIM]) -> [f32; 2] {
        self.baseline.action_towards(self.target_velocity(s), s)
    }
}

/// The sector readings (m) on the arc's two sides: the goal to the left (`bearing` > 0)
/// means the arc turns left, and its inner side — the midpoint's — is the left.
struct ArcSides {
    inner_front: f32,
    inner_rear: f32,
    outer_front: f32,
    outer_rear: f32,
}

impl ArcSides {
    fn of(bearing: f32, [rear_left, front_left, front_right, rear_right]: [f32; 4]) -> Self {
        if bearing > 0.0 {
            Self {
                inner_front: front_left,
                inner_rear: rear_left,
                outer_front: front_right,
                outer_rear: rear_right,
            }
        } else {
            Self {
                inner_front: front_right,
                inner_rear: rear_right,
                outer_front: front_left,
                outer_rear: rear_left,
            }
        }
    }
}

/// The bearing of the goal from the heading (rad, ≥ 0) at which a robot `distance` (m) from
/// it sets off on the circle through robot and goal whose nearest point to their midpoint
/// is `clearance` (m) away: the centre lies h = (d² − c²)/2c beyond the midpoint, d half
/// the distance.
fn start_bearing(distance: f32, clearance: f32) -> f32 {
    let d = distance / 2.0;
    d.atan2((d * d - clearance * clearance) / (2.0 * clearance))
}

/// The nearest the outer side's wall comes (m) while the robot follows a circle of `radius`
/// (m) turning away from it, read off its outer `front` and `rear` sectors (m).
///
/// A straight wall the heading converges on at an angle α is nearest, at p, in the front
/// sector, and crosses the rear sector's edge, the beam square to the heading, at
/// p / cos α; so cos α = front / rear (a rear reading saturated at 0.5 m underestimates α).
/// The circle turns the heading parallel to the wall after turning α, by then
/// R·(1 − cos α) nearer to it.
fn wall_ahead_on_arc(radius: f32, front: f32, rear: f32) -> f32 {
    let cos_angle = (front / rear).min(1.0);
    front - radius * (1.0 - cos_angle)
}

/// The side (+1 left, −1 right) the goal should bear to on an arc that bulges away from what
/// the sectors show within `within` (m), the goal bearing `bearing` (rad).
///
/// An arc on which the goal bears left bulges to the right of the line to the goal. What the
/// sectors show, weighted by how near it is, lies at some angle to that line, and that angle
/// stays the same while the robot turns on the spot, so the choice does not flip as it turns.
fn away_side(bearing: f32, sectors: [f32; 4], within: f32) -> f32 {
    use std::f32::consts::FRAC_PI_4;
    // Body-frame directions of the sectors' middles (SPEC §3): rear-left, front-left,
    // front-right, rear-right.
    let directions = [3.0 * FRAC_PI_4, FRAC_PI_4, -FRAC_PI_4, -3.0 * FRAC_PI_4];
    let (mut x, mut y) = (0.0f32, 0.0f32);
    for (reading, direction) in sectors.into_iter().zip(directions) {
        let weight = (within - reading).max(0.0);
        x += weight * direction.cos();
        y += weight * direction.sin();
    }
    if (y.atan2(x) - bearing).sin() > 0.0 {
        1.0
    } else {
        -1.0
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

    /// The detour that does not turn back (`turn_back_at` 0).
    fn on_regardless() -> Detour {
        Detour::new(DetourConfig {
            turn_back_at: 0.0,
            ..DetourConfig::default()
        })
    }

    #[test]
    fn early_on_its_arc_it_stops_for_what_its_outer_side_shows_ahead() {
        let d = Detour::default();
        for side in [1.0f32, -1.0] {
            // The goal 0.8 rad to the left (right) at 4 m: the first part of a circle whose
            // start bearing is ≈ 1.05 rad. The outer front sector is the right (left) one.
            let (outer_front, inner_front) = if side > 0.0 { (9, 8) } else { (8, 9) };
            let mut s = standing(4.0, 0.8 * side);
            s[5] = 0.2;
            s[outer_front] = 0.42;
            assert_eq!(d.target_velocity(&s), (0.0, 0.0), "{side}");
            // Later on the arc (0.3 rad of a ≈ 0.66 rad start bearing) it drives on.
            let mut late = s;
            late[3] = 0.3 * side;
            assert!(d.target_velocity(&late).0 > 0.0, "{side}");
            // Alongside as well, or with the inner side close too, it is not a wall ahead.
            let outer_rear = if side > 0.0 { 10 } else { 7 };
            let mut alongside = s;
            alongside[outer_rear] = 0.42;
            assert_ne!(d.target_velocity(&alongside), (0.0, 0.0), "{side}");
            // A wall ahead at a shallow angle (≈ 12°, the rear edge beam meeting it at
            // 0.45 m) that the circle turns parallel to 0.06 m nearer, well outside
            // `seen`: it drives on, where the fourth revision stopped.
            let mut shallow = s;
            shallow[outer_front] = 0.44;
            shallow[outer_rear] = 0.45;
            assert!(d.target_velocity(&shallow).0 > 0.0, "{side}");
            let fourth = Detour::new(DetourConfig {
                turn_back_within: DetourConfig::default().turn_back_at,
                ..DetourConfig::default()
            });
            assert_eq!(fourth.target_velocity(&shallow), (0.0, 0.0), "{side}");
            s[inner_front] = 0.25;
            assert_ne!(d.target_velocity(&s), (0.0, 0.0), "{side}");
        }
        // Without turning back (the tuning until 2026-12-24) it never stops for it.
        let mut s = standing(4.0, 0.8);
        s[5] = 0.2;
        s[9] = 0.42;
        assert!(on_regardless().target_velocity(&s).0 > 0.0);
    }

    #[test]
    fn the_wall_ahead_comes_as_near_as_the_circle_brings_it() {
        // The robot at the origin heading +x turns left on a circle of radius R; a straight
        // wall on its right, p away, converges on the heading at α. Walk the circle's first
        // quarter and take the nearest the wall comes.
        let p = 0.4f32;
        for radius in [2.0f32, 3.5, 6.0] {
            for angle in [0.05f32, 0.2, 0.4, 0.7] {
                let normal = (angle.sin(), -angle.cos());
                let nearest = (0..=1000)
                    .map(|i| {
                        let turned = i as f32 / 1000.0 * std::f32::consts::FRAC_PI_2;
                        let (x, y) = (radius * turned.sin(), radius * (1.0 - turned.cos()));
                        p - (normal.0 * x + normal.1 * y)
                    })
                    .fold(f32::INFINITY, f32::min);
                let estimate = wall_ahead_on_arc(radius, p, p / angle.cos());
                assert!(
                    (estimate - nearest).abs() < 1e-3,
                    "{radius} {angle}: {estimate} {nearest}"
                );
            }
        }
        // A wall alongside (the rear reading the front's) stays as near as it is.
        assert_eq!(wall_ahead_on_arc(3.0, 0.4, 0.4), 0.4);
    }

    #[test]
    fn a_standing_robot_that_sees_something_plans_its_arc_away_from_it() {
        let d = Detour::default();
        // The goal 0.3 rad to the left and something 0.4 m off on the front right: the plain
        // plan turns right to set off with the goal on the left, bulging right, into it; the
        // robot turns left instead, to bulge left.
        let mut s = standing(4.0, 0.3);
        assert!(d.target_velocity(&s).1 < 0.0);
        s[9] = 0.4;
        let (v, w) = d.target_velocity(&s);
        assert!(v == 0.0 && w > 0.0, "{v} {w}");
        // A radian later into the turn the same thing shows on the rear right, and the
        // robot keeps turning the same way.
        let mut turned = standing(4.0, 0.3 - 1.0);
        turned[10] = 0.4;
        let (v, w) = d.target_velocity(&turned);
        assert!(v == 0.0 && w > 0.0, "{v} {w}");
        // Something close behind on the side the turn sweeps, or ahead within the baseline's
        // danger distance: the baseline decides.
        let b = Baseline::default();
        let mut swept = s;
        swept[10] = 0.25;
        assert_eq!(d.target_velocity(&swept), b.target_velocity(&swept));
        let mut ahead = standing(4.0, 0.3);
        ahead[9] = 0.15;
        assert_eq!(d.target_velocity(&ahead), b.target_velocity(&ahead));
        // Without turning back it plans its arc as before, on the side the goal bears to.
        assert!(on_regardless().target_velocity(&s).1 < 0.0);
    }

    #[test]
    fn near_the_goal_or_an_obstacle_the_baseline_drives() {
        let d = Detour::default();
        let b = Baseline::default();
        let near = standing(1.0, 0.7);
        assert_eq!(d.target_velocity(&near), b.target_velocity(&near));
        // Driving, with something close ahead on the arc's inner side.
        let mut blocked = standing(4.0, 0.7);
        blocked[5] = 0.1;
        blocked[8] = 0.25;
        assert_eq!(d.target_velocity(&blocked), b.target_velocity(&blocked));
        // Near the goal it backs off from what it sees ahead at 0.45 m, not at the
        // baseline's 0.2 m.
        let mut ahead = standing(1.0, 0.0);
        ahead[9] = 0.42;
        let (v, _) = d.target_velocity(&ahead);
        assert!(v < 0.0 && b.target_velocity(&ahead).0 > 0.0, "{v}");
    }
}
