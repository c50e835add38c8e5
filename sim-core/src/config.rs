//! Every number of SPEC.md §1–§8 as a config value with that default.
//!
//! Configs are TOML; every table rejects unknown keys so a typo is an error, not a silent
//! default. [`WorldConfig::validate`] checks the values that would make the world meaningless.

use serde::{Deserialize, Serialize};
use std::f32::consts::PI;

use crate::error::ConfigError;
use crate::reward::RewardConfig;
use crate::world::STATE_DIM;

/// A simulator config file: the world and the rewards (`configs/default.toml` spells out
/// every default).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// The world.
    pub world: WorldConfig,
    /// The rewards.
    pub reward: RewardConfig,
}

impl SimConfig {
    /// Parses and validates a TOML config; missing keys take the SPEC defaults.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let cfg: Self = toml::from_str(text).map_err(|e| ConfigError::Toml(e.to_string()))?;
        cfg.world.validate()?;
        Ok(cfg)
    }

    /// Reads, parses and validates a TOML config file.
    pub fn load(path: &std::path::Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Invalid {
            field: "config",
            reason: format!("cannot read `{}`: {e}", path.display()),
        })?;
        Self::from_toml(&text).map_err(|e| match e {
            ConfigError::Toml(m) => ConfigError::Toml(format!("{}: {m}", path.display())),
            other => other,
        })
    }
}

/// The whole world: arena, time, robot, LiDAR, obstacles, resets, termination, action scale.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldConfig {
    /// Half the side of the square arena centred at the origin (m). SPEC §1: 4.0 (8 × 8 m).
    pub arena_half_size: f32,
    /// Simulation time step (s). SPEC §1 / Table 1: 0.128.
    pub dt: f32,
    /// Episode limit T in steps; the T-th step is a truncation. SPEC §1: 512.
    pub max_steps: u32,
    /// Scale from the policy's [−1, 1]² action to (ΔVx m/s, ΔWz rad/s). SPEC §6: 0.05.
    pub action_scale: f32,
    /// The robot (SPEC §2).
    pub robot: RobotConfig,
    /// The LiDAR (SPEC §3).
    pub lidar: LidarConfig,
    /// Obstacles (SPEC §4).
    pub obstacles: ObstacleConfig,
    /// Episode resets (SPEC §1).
    pub reset: ResetConfig,
    /// Termination thresholds (SPEC §7).
    pub termination: TerminationConfig,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            arena_half_size: 4.0,
            dt: 0.128,
            max_steps: 512,
            action_scale: 0.05,
            robot: RobotConfig::default(),
            lidar: LidarConfig::default(),
            obstacles: ObstacleConfig::default(),
            reset: ResetConfig::default(),
            termination: TerminationConfig::default(),
        }
    }
}

/// TurtleBot3 Burger geometry and limits (SPEC §2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotConfig {
    /// Wheel diameter D (m): 0.066.
    pub wheel_diameter: f32,
    /// Wheel separation L (m): 0.160.
    pub wheel_separation: f32,
    /// Radius of the circular body centred on the pose (m): 0.105.
    pub body_radius: f32,
    /// LiDAR origin in the body frame, [x, y] (m): [−0.032, 0].
    pub lidar_offset: [f32; 2],
    /// Clamp on the commanded linear velocity Vx (m/s), Eq. 13: 0.2.
    pub max_linear_speed: f32,
    /// Clamp on the commanded angular velocity Wz (rad/s), Eq. 14: 0.2.
    pub max_angular_speed: f32,
    /// Motor limit on each wheel's angular speed (rad/s), Eq. 15: 6.67.
    pub max_wheel_speed: f32,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            wheel_diameter: 0.066,
            wheel_separation: 0.160,
            body_radius: 0.105,
            lidar_offset: [-0.032, 0.0],
            max_linear_speed: 0.2,
            max_angular_speed: 0.2,
            max_wheel_speed: 6.67,
        }
    }
}

/// LDS-01 as Webots models it, and the paper's reduction to four sectors (SPEC §3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LidarConfig {
    /// Number of beams, a multiple of 4 (one quarter per sector): 360.
    pub beams: usize,
    /// Readings of a nearer first hit are +∞ (m): 0.12.
    pub min_range: f32,
    /// Readings of a farther first hit are +∞ (m): 3.5.
    pub max_range: f32,
    /// Standard deviation of the additive Gaussian noise on hits (m): 0.015. 0 disables it.
    pub noise_std: f32,
    /// Each beam is saturated here before the sector minimum (m): 0.5.
    pub saturation: f32,
}

impl Default for LidarConfig {
    fn default() -> Self {
        Self {
            beams: 360,
            min_range: 0.12,
            max_range: 3.5,
            noise_std: 0.015,
            saturation: 0.5,
        }
    }
}

/// Obstacles: radius and the dynamic trajectory of Eq. 1–2 (SPEC §4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObstacleConfig {
    /// Cylinder radius (m): 0.2.
    pub radius: f32,
    /// Lower bound of the trajectory radius r1 ~ U[min, max] (m): 0.5.
    pub dynamic_radius_min: f32,
    /// Upper bound of the trajectory radius r1 (m): 1.0.
    pub dynamic_radius_max: f32,
    /// Angle swept per step on the trajectory (rad/step): π/128.
    pub angular_step: f32,
}

impl Default for ObstacleConfig {
    fn default() -> Self {
        Self {
            radius: 0.2,
            dynamic_radius_min: 0.5,
            dynamic_radius_max: 1.0,
            angular_step: PI / 128.0,
        }
    }
}

/// Where episodes start (SPEC §1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ResetConfig {
    /// Robot and goal are drawn uniformly in [−h, h]² (m): 3.5.
    pub spawn_half_size: f32,
    /// Resample until the start–goal distance is at least this (m): 3.0.
    pub min_start_goal_distance: f32,
    /// Give up (an error) after this many rejected draws; guards impossible configs.
    pub max_attempts: u32,
}

impl Default for ResetConfig {
    fn default() -> Self {
        Self {
            spawn_half_size: 3.5,
            min_start_goal_distance: 3.0,
            max_attempts: 10_000,
        }
    }
}

/// Termination thresholds (SPEC §7).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TerminationConfig {
    /// Arrival when the distance to the goal ΔE is below this (m): 0.2.
    pub arrival_distance: f32,
    /// Crash when γ(k) exceeds this (Eq. 10, dimensionless): 0.85.
    pub gamma_crash: f32,
}

impl Default for TerminationConfig {
    fn default() -> Self {
        Self {
            arrival_distance: 0.2,
            gamma_crash: 0.85,
        }
    }
}

fn positive(field: &'static str, value: f32) -> Result<(), ConfigError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::Invalid {
            field,
            reason: format!("must be a positive finite number, got {value}"),
        })
    }
}

impl WorldConfig {
    /// The range [min, max] each value of S(k) (SPEC §5) can take in this world: ΔEx and ΔEy
    /// within the arena's width (m), ΔE within its diagonal (m), Θ1 and Θ2 within [−π, π]
    /// (rad), Vx and Wz within their clamps (m/s, rad/s), each sector within [min_range,
    /// saturation] (m), give or take f32 rounding (the wheel round trip can land a rounding
    /// error past a clamp). The learner refuses rollouts whose states leave it.
    pub fn state_bounds(&self) -> [[f32; 2]; STATE_DIM] {
        let width = 2.0 * self.arena_half_size;
        let (v, w) = (self.robot.max_linear_speed, self.robot.max_angular_speed);
        let sector = [
            self.lidar.min_range.min(self.lidar.saturation),
            self.lidar.saturation,
        ];
        [
            [-width, width],
            [-width, width],
            [0.0, width * std::f32::consts::SQRT_2],
            [-PI, PI],
            [-PI, PI],
            [-v, v],
            [-w, w],
            sector,
            sector,
            sector,
            sector,
        ]
    }

    /// Parses a TOML world config; missing keys take SPEC defaults, unknown keys are errors.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let cfg: Self = toml::from_str(text).map_err(|e| ConfigError::Toml(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every value that would make the world meaningless, naming the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("arena_half_size", self.arena_half_size)?;
        positive("dt", self.dt)?;
        positive("action_scale", self.action_scale)?;
        if self.max_steps == 0 {
            return Err(ConfigError::Invalid {
                field: "max_steps",
                reason: "must be at least 1".into(),
            });
        }
        let r = &self.robot;
        positive("robot.wheel_diameter", r.wheel_diameter)?;
        positive("robot.wheel_separation", r.wheel_separation)?;
        positive("robot.body_radius", r.body_radius)?;
        positive("robot.max_linear_speed", r.max_linear_speed)?;
        positive("robot.max_angular_speed", r.max_angular_speed)?;
        positive("robot.max_wheel_speed", r.max_wheel_speed)?;
        if r.lidar_offset.iter().any(|v| !v.is_finite())
            || r.lidar_offset[0].hypot(r.lidar_offset[1]) >= r.body_radius
        {
            return Err(ConfigError::Invalid {
                field: "robot.lidar_offset",
                reason: "must be finite and inside the body".into(),
            });
        }
        let l = &self.lidar;
        if l.beams == 0 || !l.beams.is_multiple_of(4) {
            return Err(ConfigError::Invalid {
                field: "lidar.beams",
                reason: format!(
                    "must be a positive multiple of 4 (one quarter per sector), got {}",
                    l.beams
                ),
            });
        }
        positive("lidar.min_range", l.min_range)?;
        positive("lidar.saturation", l.saturation)?;
        if !(l.max_range.is_finite() && l.max_range > l.min_range) {
            return Err(ConfigError::Invalid {
                field: "lidar.max_range",
                reason: "must exceed lidar.min_range".into(),
            });
        }
        if !(l.noise_std.is_finite() && l.noise_std >= 0.0) {
            return Err(ConfigError::Invalid {
                field: "lidar.noise_std",
                reason: "must be finite and ≥ 0".into(),
            });
        }
        let o = &self.obstacles;
        positive("obstacles.radius", o.radius)?;
        if !(o.dynamic_radius_min.is_finite()
            && o.dynamic_radius_min >= 0.0
            && o.dynamic_radius_max >= o.dynamic_radius_min)
        {
            return Err(ConfigError::Invalid {
                field: "obstacles.dynamic_radius_max",
                reason: "need 0 ≤ dynamic_radius_min ≤ dynamic_radius_max".into(),
            });
        }
        if !o.angular_step.is_finite() {
            return Err(ConfigError::Invalid {
                field: "obstacles.angular_step",
                reason: "must be finite".into(),
            });
        }
        positive("reset.spawn_half_size", self.reset.spawn_half_size)?;
        if self.reset.spawn_half_size + r.body_radius >= self.arena_half_size {
            return Err(ConfigError::Invalid {
                field: "reset.spawn_half_size",
                reason: "robots would spawn touching a wall".into(),
            });
        }
        if !(self.reset.min_start_goal_distance.is_finite()
            && self.reset.min_start_goal_distance >= 0.0)
        {
            return Err(ConfigError::Invalid {
                field: "reset.min_start_goal_distance",
                reason: "must be finite and ≥ 0".into(),
            });
        }
        if self.reset.min_start_goal_distance > 2.0 * 2f32.sqrt() * self.reset.spawn_half_size {
            return Err(ConfigError::Invalid {
                field: "reset.min_start_goal_distance",
                reason: "is larger than the spawn square's diagonal".into(),
            });
        }
        positive(
            "termination.arrival_distance",
            self.termination.arrival_distance,
        )?;
        if !self.termination.gamma_crash.is_finite() {
            return Err(ConfigError::Invalid {
                field: "termination.gamma_crash",
                reason: "must be finite".into(),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_spec_numbers() {
        let c = WorldConfig::default();
        assert_eq!(
            (c.arena_half_size, c.dt, c.max_steps, c.action_scale),
            (4.0, 0.128, 512, 0.05)
        );
        assert_eq!(
            (
                c.robot.wheel_diameter,
                c.robot.wheel_separation,
                c.robot.body_radius
            ),
            (0.066, 0.160, 0.105)
        );
        assert_eq!(c.robot.lidar_offset, [-0.032, 0.0]);
        assert_eq!(
            (
                c.lidar.beams,
                c.lidar.min_range,
                c.lidar.max_range,
                c.lidar.noise_std
            ),
            (360, 0.12, 3.5, 0.015)
        );
        assert_eq!(
            (
                c.obstacles.radius,
                c.termination.arrival_distance,
                c.termination.gamma_crash
            ),
            (0.2, 0.2, 0.85)
        );
        assert_eq!(
            (c.reset.spawn_half_size, c.reset.min_start_goal_distance),
            (3.5, 3.0)
        );
        c.validate().unwrap();
    }

    #[test]
    fn empty_toml_is_the_default_and_partial_toml_overrides() {
        assert_eq!(WorldConfig::from_toml("").unwrap(), WorldConfig::default());
        let c = WorldConfig::from_toml("dt = 0.1\n[lidar]\nnoise_std = 0.0\n").unwrap();
        assert_eq!((c.dt, c.lidar.noise_std, c.lidar.beams), (0.1, 0.0, 360));
    }

    #[test]
    fn shipped_default_toml_is_the_default() {
        let shipped = SimConfig::from_toml(include_str!("../../configs/default.toml")).unwrap();
        assert_eq!(shipped, SimConfig::default());
    }

    #[test]
    fn bad_configs_name_the_field() {
        let e = WorldConfig::from_toml("[lidar]\nbeams = 362\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("lidar.beams"), "{e}");
        let e = WorldConfig::from_toml("dt = -1.0").unwrap_err().to_string();
        assert!(e.contains("dt"), "{e}");
        let e = WorldConfig::from_toml("[robot]\nwheel_diamter = 1.0")
            .unwrap_err()
            .to_string();
        assert!(e.contains("wheel_diamter"), "{e}");
        let e = WorldConfig::from_toml("[reset]\nmin_start_goal_distance = 50.0")
            .unwrap_err()
            .to_string();
        assert!(e.contains("min_start_goal_distance"), "{e}");
    }
}
