//! The paper's world: Environments 1–4 and the multi-robot arena, resets, the step order,
//! the 11-value state, γ (Eq. 10), θ, termination and both rewards (SPEC §1–§8).

use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};
use std::f32::consts::PI;
use std::sync::Arc;

use crate::config::WorldConfig;
use crate::error::{ConfigError, LayoutError};
use crate::geometry::{Pose, Vec2, wrap_angle};
use crate::lidar::{Circle, Lidar, NoiseKey, SECTORS, ScanInput};
use crate::reward::{Progress, RewardKind, RewardModel};
use crate::robot::{Velocity, integrate_pose, step_velocity};

/// Length of the state vector S(k) (Eq. 3–8).
pub const STATE_DIM: usize = 11;
/// Length of the action vector A(k) = [ΔVx, ΔWz] (SPEC §6).
pub const ACTION_DIM: usize = 2;

/// The four environments of the paper (SPEC §4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "u8", into = "u8")]
pub enum EnvKind {
    /// Static obstacle only.
    Env1,
    /// + one dynamic obstacle circling the static obstacle.
    Env2,
    /// + one dynamic obstacle circling the goal.
    Env3,
    /// + both dynamic obstacles.
    Env4,
}

/// What a dynamic obstacle circles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DynamicCentre {
    /// The static obstacle at the start–goal midpoint.
    StaticObstacle,
    /// The goal.
    Goal,
}

impl EnvKind {
    /// All four, in order.
    pub const ALL: [EnvKind; 4] = [EnvKind::Env1, EnvKind::Env2, EnvKind::Env3, EnvKind::Env4];

    /// The environment numbered 1–4.
    pub fn from_number(n: u8) -> Result<Self, ConfigError> {
        match n {
            1 => Ok(EnvKind::Env1),
            2 => Ok(EnvKind::Env2),
            3 => Ok(EnvKind::Env3),
            4 => Ok(EnvKind::Env4),
            _ => Err(ConfigError::Invalid {
                field: "env",
                reason: format!("must be 1, 2, 3 or 4, got {n}"),
            }),
        }
    }

    /// Its number, 1–4.
    pub fn number(self) -> u8 {
        self as u8 + 1
    }

    /// Centres of its dynamic obstacles, in SPEC order (around the static obstacle first).
    pub fn dynamic_centres(self) -> &'static [DynamicCentre] {
        match self {
            EnvKind::Env1 => &[],
            EnvKind::Env2 => &[DynamicCentre::StaticObstacle],
            EnvKind::Env3 => &[DynamicCentre::Goal],
            EnvKind::Env4 => &[DynamicCentre::StaticObstacle, DynamicCentre::Goal],
        }
    }
}

impl TryFrom<u8> for EnvKind {
    type Error = ConfigError;
    fn try_from(n: u8) -> Result<Self, ConfigError> {
        EnvKind::from_number(n)
    }
}

impl From<EnvKind> for u8 {
    fn from(e: EnvKind) -> u8 {
        e.number()
    }
}

/// How a robot's episode stands after a step (SPEC §7).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    /// Not finished.
    Running,
    /// ΔE < arrival distance: terminal.
    Arrived,
    /// γ above threshold or body contact: terminal.
    Crashed,
    /// The episode limit: truncated, not terminal.
    Timeout,
}

impl Outcome {
    /// One letter: `A` arrived, `C` crashed, `T` timeout, `R` running.
    pub fn letter(self) -> char {
        match self {
            Outcome::Running => 'R',
            Outcome::Arrived => 'A',
            Outcome::Crashed => 'C',
            Outcome::Timeout => 'T',
        }
    }

    /// The finished outcome a letter of [`Outcome::letter`] names (`A`, `C`, `T`).
    pub fn from_letter(c: char) -> Option<Self> {
        match c {
            'A' => Some(Outcome::Arrived),
            'C' => Some(Outcome::Crashed),
            'T' => Some(Outcome::Timeout),
            _ => None,
        }
    }

    /// The lowercase name used in JSON and metrics.
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Running => "running",
            Outcome::Arrived => "arrived",
            Outcome::Crashed => "crashed",
            Outcome::Timeout => "timeout",
        }
    }

    /// Terminal (no bootstrap): arrived or crashed.
    pub fn is_terminal(self) -> bool {
        matches!(self, Outcome::Arrived | Outcome::Crashed)
    }
}

/// Why a crash was declared (SPEC §11, last row).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CrashCause {
    /// γ(k) above the threshold, no body contact.
    Gamma,
    /// Body overlap with an obstacle, a wall or a robot, γ under the threshold.
    Contact,
    /// Both at once.
    Both,
}

impl CrashCause {
    /// The lowercase name used in JSON and metrics.
    pub fn as_str(self) -> &'static str {
        match self {
            CrashCause::Gamma => "gamma",
            CrashCause::Contact => "contact",
            CrashCause::Both => "both",
        }
    }
}

/// Parameters of one dynamic obstacle's trajectory (Eq. 1–2).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynamicParams {
    /// Trajectory radius r1 (m).
    pub r1: f32,
    /// Direction s = ±1 (+1 counter-clockwise).
    pub s: f32,
}

/// One robot's part of a layout: start pose, goal (world frame, m) and its dynamic
/// obstacles' parameters in the environment's order.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotLayout {
    /// Start pose (world frame).
    pub start: Pose,
    /// Goal position (world frame, m).
    pub goal: Vec2,
    /// One entry per dynamic obstacle of the environment.
    pub dynamic: Vec<DynamicParams>,
}

/// Everything random about an episode except the sensor noise.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// One entry per robot.
    pub robots: Vec<RobotLayout>,
}

/// One robot's dynamic state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    /// Pose (world frame).
    pub pose: Pose,
    /// Last reported velocity (after the wheel round trip).
    pub velocity: Velocity,
    /// Goal (world frame, m).
    #[serde(with = "crate::geometry::vec2_serde")]
    pub goal: Vec2,
    /// Its static obstacle, at the start–goal midpoint (world frame, m).
    #[serde(with = "crate::geometry::vec2_serde")]
    pub static_obstacle: Vec2,
    /// Where its episode stands.
    pub outcome: Outcome,
    /// Why it crashed, when it did.
    pub crash_cause: Option<CrashCause>,
    /// ΔE, γ, |θ| at its latest step (k − 1 for the next step's fuzzy reward).
    pub progress: Progress,
    /// Sensor1…Sensor4 at its latest step (m).
    pub sectors: [f32; SECTORS],
    /// Path length so far (m): Σ |Vx|·dt, the exact arc length.
    pub distance_travelled: f32,
    /// Steps taken while running.
    pub steps: u32,
}

/// One dynamic obstacle's trajectory: centre (world frame, m) and parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynamicState {
    /// Trajectory centre (world frame, m).
    #[serde(with = "crate::geometry::vec2_serde")]
    pub centre: Vec2,
    /// r1 and s.
    pub params: DynamicParams,
}

/// Everything that changes while a world runs, for checkpoints: restoring it into a world
/// of the same config, environment and robot count continues the episode bit for bit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorldState {
    /// The environment it was taken from.
    pub env: EnvKind,
    /// The robots.
    pub robots: Vec<RobotState>,
    /// R × (dynamic obstacles per robot), robot-major.
    pub dynamics: Vec<DynamicState>,
    /// Step index k.
    pub k: u32,
    /// The episode's LiDAR noise seed.
    pub noise_seed: u64,
}

/// What one step did to one robot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInfo {
    /// S(k), the 11 values of Eq. 3–8.
    pub state: [f32; STATE_DIM],
    /// γ(k) (Eq. 10).
    pub gamma: f32,
    /// θ(k) = wrap(Θ2 − Θ1) (rad).
    pub theta: f32,
    /// The fuzzy reward of this step.
    pub reward_fuzzy: f32,
    /// The classic reward of this step.
    pub reward_classic: f32,
    /// Outcome after this step.
    pub outcome: Outcome,
    /// Crash cause, when crashed.
    pub crash_cause: Option<CrashCause>,
    /// False when the robot was already done before this step (nothing happened to it).
    pub active: bool,
}

impl StepInfo {
    /// This step's reward of `kind`: the one the run trains on.
    pub fn reward(&self, kind: RewardKind) -> f32 {
        match kind {
            RewardKind::Fuzzy => self.reward_fuzzy,
            RewardKind::Classic => self.reward_classic,
        }
    }
}

impl Default for StepInfo {
    fn default() -> Self {
        Self {
            state: [0.0; STATE_DIM],
            gamma: 0.0,
            theta: 0.0,
            reward_fuzzy: 0.0,
            reward_classic: 0.0,
            outcome: Outcome::Running,
            crash_cause: None,
            active: false,
        }
    }
}

/// γ(k), Eq. 10: one minus the sector in the direction of motion.
#[inline]
pub fn gamma(velocity: Velocity, sectors: &[f32; SECTORS]) -> f32 {
    let sector = match (velocity.vx > 0.0, velocity.wz > 0.0) {
        (true, true) => sectors[1],
        (true, false) => sectors[2],
        (false, true) => sectors[3],
        (false, false) => sectors[0],
    };
    1.0 - sector
}

/// S(k) of Eq. 3–8: [ΔEx, ΔEy, ΔE, Θ1, Θ2, Vx, Wz, Sensor1…4], and θ(k) = wrap(Θ2 − Θ1).
#[inline]
pub fn state_vector(
    pose: Pose,
    goal: Vec2,
    v: Velocity,
    sectors: &[f32; SECTORS],
) -> ([f32; STATE_DIM], f32) {
    let dx = goal.x - pose.x;
    let dy = goal.y - pose.y;
    let distance = (dx * dx + dy * dy).sqrt();
    let theta1 = dy.atan2(dx);
    let state = [
        dx,
        dy,
        distance,
        theta1,
        pose.heading,
        v.vx,
        v.wz,
        sectors[0],
        sectors[1],
        sectors[2],
        sectors[3],
    ];
    (state, wrap_angle(pose.heading - theta1))
}

/// The world: R robots, their goals and obstacles, the LiDAR, the step counter.
#[derive(Clone, Debug)]
pub struct World {
    cfg: Arc<WorldConfig>,
    rewards: Arc<RewardModel>,
    env: EnvKind,
    robots: Vec<RobotState>,
    /// R × (dynamic obstacles per robot), robot-major.
    dynamics: Vec<(Vec2, DynamicParams)>,
    /// [static obstacles (R)] [dynamic obstacles] [robot bodies (R)].
    circles: Vec<Circle>,
    lidar: Lidar,
    /// (cos ωk, sin ωk) for k = 0…max_steps.
    trajectory: Arc<[(f32, f32)]>,
    k: u32,
    noise_seed: u64,
}

/// The scan input of robot `i`: LiDAR origin from the pose and offset, every circle but its
/// own body, and the noise key of step k.
fn scan_input<'a>(
    cfg: &WorldConfig,
    robots: &[RobotState],
    circles: &'a [Circle],
    noise_seed: u64,
    k: u32,
    i: usize,
) -> ScanInput<'a> {
    let r = &robots[i];
    let [ox, oy] = cfg.robot.lidar_offset;
    let (sin, cos) = r.pose.heading.sin_cos();
    ScanInput {
        origin: r.pose.position() + Vec2::new(cos * ox - sin * oy, sin * ox + cos * oy),
        heading: r.pose.heading,
        heading_sin_cos: (sin, cos),
        circles,
        own_body: Some(circles.len() - robots.len() + i),
        arena_half_size: cfg.arena_half_size,
        noise: NoiseKey {
            seed: noise_seed,
            step: k,
            robot: i as u32,
        },
    }
}

fn uniform(rng: &mut impl Rng, lo: f32, hi: f32) -> f32 {
    lo + (hi - lo) * rng.random::<f32>()
}

impl World {
    /// A world of `env` with `robots` robots (1 for the paper's Environments 1–4); call
    /// [`World::reset`] or [`World::reset_to`] before stepping.
    pub fn new(
        cfg: Arc<WorldConfig>,
        rewards: Arc<RewardModel>,
        env: EnvKind,
        robots: usize,
    ) -> Result<Self, ConfigError> {
        cfg.validate()?;
        if robots == 0 {
            return Err(ConfigError::Invalid {
                field: "robots",
                reason: "must be at least 1".into(),
            });
        }
        let omega = cfg.obstacles.angular_step;
        let trajectory = (0..=cfg.max_steps)
            .map(|k| ((omega * k as f32).cos(), (omega * k as f32).sin()))
            .collect();
        let nd = env.dynamic_centres().len();
        let zero = RobotState {
            pose: Pose::default(),
            velocity: Velocity::default(),
            goal: Vec2::ZERO,
            static_obstacle: Vec2::ZERO,
            outcome: Outcome::Running,
            crash_cause: None,
            progress: Progress::default(),
            sectors: [cfg.lidar.saturation; SECTORS],
            distance_travelled: 0.0,
            steps: 0,
        };
        let circle = Circle {
            centre: Vec2::ZERO,
            radius: cfg.obstacles.radius,
        };
        let mut circles = vec![circle; robots * (1 + nd)];
        circles.extend(std::iter::repeat_n(
            Circle {
                centre: Vec2::ZERO,
                radius: cfg.robot.body_radius,
            },
            robots,
        ));
        Ok(Self {
            lidar: Lidar::new(&cfg.lidar),
            cfg,
            rewards,
            env,
            robots: vec![zero; robots],
            dynamics: vec![(Vec2::ZERO, DynamicParams { r1: 0.0, s: 1.0 }); robots * nd],
            circles,
            trajectory,
            k: 0,
            noise_seed: 0,
        })
    }

    /// The world config.
    pub fn config(&self) -> &WorldConfig {
        &self.cfg
    }

    /// The reward model.
    pub fn rewards(&self) -> &RewardModel {
        &self.rewards
    }

    /// The environment.
    pub fn env(&self) -> EnvKind {
        self.env
    }

    /// Step index k of the episode (0 right after a reset).
    pub fn step_index(&self) -> u32 {
        self.k
    }

    /// The robots.
    pub fn robots(&self) -> &[RobotState] {
        &self.robots
    }

    /// True when no robot is running.
    pub fn is_done(&self) -> bool {
        self.robots.iter().all(|r| r.outcome != Outcome::Running)
    }

    /// Static obstacle centres (world frame, m), one per robot.
    pub fn static_obstacles(&self) -> impl Iterator<Item = Vec2> + '_ {
        self.robots.iter().map(|r| r.static_obstacle)
    }

    /// Dynamic obstacle centres now (world frame, m), robot-major in SPEC order.
    pub fn dynamic_obstacles(&self) -> impl Iterator<Item = Vec2> + '_ {
        let n = self.robots.len();
        self.circles[n..n + self.dynamics.len()]
            .iter()
            .map(|c| c.centre)
    }

    /// The trajectory centre and parameters of each dynamic obstacle.
    pub fn dynamic_params(&self) -> &[(Vec2, DynamicParams)] {
        &self.dynamics
    }

    /// A snapshot of everything that changes while the world runs.
    pub fn state(&self) -> WorldState {
        WorldState {
            env: self.env,
            robots: self.robots.clone(),
            dynamics: self
                .dynamics
                .iter()
                .map(|&(centre, params)| DynamicState { centre, params })
                .collect(),
            k: self.k,
            noise_seed: self.noise_seed,
        }
    }

    /// Restores a snapshot taken with [`World::state`] from a world of the same environment
    /// and robot count; the obstacle and body circles follow from it.
    pub fn set_state(&mut self, state: WorldState) -> Result<(), ConfigError> {
        let invalid = |reason: String| ConfigError::Invalid {
            field: "world state",
            reason,
        };
        if state.env != self.env {
            return Err(invalid(format!(
                "taken in Environment {}, this is Environment {}",
                state.env.number(),
                self.env.number()
            )));
        }
        if state.robots.len() != self.robots.len() {
            return Err(invalid(format!(
                "{} robots, this world has {}",
                state.robots.len(),
                self.robots.len()
            )));
        }
        if state.dynamics.len() != self.dynamics.len() {
            return Err(invalid(format!(
                "{} dynamic obstacles, Environment {} has {}",
                state.dynamics.len(),
                self.env.number(),
                self.dynamics.len()
            )));
        }
        if state.k > self.cfg.max_steps {
            return Err(invalid(format!(
                "step {} is past max_steps {}",
                state.k, self.cfg.max_steps
            )));
        }
        self.robots = state.robots;
        self.dynamics = state
            .dynamics
            .iter()
            .map(|d| (d.centre, d.params))
            .collect();
        self.k = state.k;
        self.noise_seed = state.noise_seed;
        for (i, r) in self.robots.iter().enumerate() {
            self.circles[i].centre = r.static_obstacle;
        }
        self.place_dynamics();
        self.place_bodies();
        Ok(())
    }

    /// Draws a fresh layout (SPEC §1, §4) and resets to it.
    pub fn reset(&mut self, rng: &mut impl Rng) -> Result<(), ConfigError> {
        let layout = self.sample_layout(rng)?;
        let noise_seed = rng.next_u64();
        self.reset_to(&layout, noise_seed)
            .map_err(|e| ConfigError::Invalid {
                field: "reset",
                reason: e.to_string(),
            })
    }

    /// Draws a layout: start uniform in the spawn square with a uniform heading, goal
    /// uniform, resampled until far enough apart; r1 ~ U[min, max], s = sign(r2 − 0.5).
    /// With several robots each start must also keep clear of the other robots' starts and
    /// of every obstacle at k = 0 (a choice of fuzzynav's, see docs/paper-to-code.md).
    pub fn sample_layout(&self, rng: &mut impl Rng) -> Result<Layout, ConfigError> {
        let (h, min_d) = (
            self.cfg.reset.spawn_half_size,
            self.cfg.reset.min_start_goal_distance,
        );
        let o = &self.cfg.obstacles;
        let body = self.cfg.robot.body_radius;
        let mut robots: Vec<RobotLayout> = Vec::with_capacity(self.robots.len());
        let mut attempts = 0;
        while robots.len() < self.robots.len() {
            attempts += 1;
            if attempts > self.cfg.reset.max_attempts {
                return Err(ConfigError::NoValidLayout {
                    attempts: attempts - 1,
                });
            }
            let start = Vec2::new(uniform(rng, -h, h), uniform(rng, -h, h));
            let heading = PI - 2.0 * PI * rng.random::<f32>();
            let goal = Vec2::new(uniform(rng, -h, h), uniform(rng, -h, h));
            if start.distance(goal) < min_d {
                continue;
            }
            let dynamic: Vec<DynamicParams> = self
                .env
                .dynamic_centres()
                .iter()
                .map(|_| {
                    let r1 = uniform(rng, o.dynamic_radius_min, o.dynamic_radius_max);
                    let s = if rng.random::<f32>() >= 0.5 {
                        1.0
                    } else {
                        -1.0
                    };
                    DynamicParams { r1, s }
                })
                .collect();
            let candidate = RobotLayout {
                start: Pose::new(start.x, start.y, heading),
                goal,
                dynamic,
            };
            if self.robots.len() > 1 && !self.clear_of_others(&candidate, &robots, body) {
                continue;
            }
            robots.push(candidate);
        }
        Ok(Layout { robots })
    }

    fn obstacles_at_reset(&self, r: &RobotLayout) -> Vec<Vec2> {
        let midpoint = (r.start.position() + r.goal) * 0.5;
        let mut out = vec![midpoint];
        for (centre, p) in self.env.dynamic_centres().iter().zip(&r.dynamic) {
            let c = match centre {
                DynamicCentre::StaticObstacle => midpoint,
                DynamicCentre::Goal => r.goal,
            };
            out.push(c + Vec2::new(p.r1, 0.0));
        }
        out
    }

    fn clear_of_others(&self, candidate: &RobotLayout, placed: &[RobotLayout], body: f32) -> bool {
        let clearance = body + self.cfg.obstacles.radius + self.cfg.lidar.saturation;
        let own = self.obstacles_at_reset(candidate);
        placed.iter().all(|other| {
            let robot_gap = candidate.start.position().distance(other.start.position());
            robot_gap >= 2.0 * body + self.cfg.lidar.saturation
                && self
                    .obstacles_at_reset(other)
                    .iter()
                    .all(|o| o.distance(candidate.start.position()) >= clearance)
                && own
                    .iter()
                    .all(|o| o.distance(other.start.position()) >= clearance)
        })
    }

    /// Resets to a given layout and episode noise seed (scenarios, tests, evaluation).
    pub fn reset_to(&mut self, layout: &Layout, noise_seed: u64) -> Result<(), LayoutError> {
        let err = |field: &str, reason: String| LayoutError {
            field: field.into(),
            reason,
        };
        if layout.robots.len() != self.robots.len() {
            return Err(err(
                "robots",
                format!(
                    "expected {} robots, got {}",
                    self.robots.len(),
                    layout.robots.len()
                ),
            ));
        }
        let nd = self.env.dynamic_centres().len();
        for r in &layout.robots {
            let finite = [r.start.x, r.start.y, r.start.heading, r.goal.x, r.goal.y];
            if finite.iter().any(|v| !v.is_finite()) {
                return Err(err("robot", "start and goal must be finite numbers".into()));
            }
            let half = self.cfg.arena_half_size;
            if r.start.x.abs() >= half || r.start.y.abs() >= half {
                return Err(err(
                    "robot",
                    format!(
                        "start ({}, {}) is outside the arena (|x|, |y| < {half})",
                        r.start.x, r.start.y
                    ),
                ));
            }
            if r.goal.x.abs() >= half || r.goal.y.abs() >= half {
                return Err(err(
                    "goal",
                    format!(
                        "({}, {}) is outside the arena (|x|, |y| < {half})",
                        r.goal.x, r.goal.y
                    ),
                ));
            }
            if r.dynamic.len() != nd {
                return Err(err(
                    "dynamic",
                    format!(
                        "Env {} has {nd} dynamic obstacle(s), got {} entries",
                        self.env.number(),
                        r.dynamic.len()
                    ),
                ));
            }
            for d in &r.dynamic {
                if !(d.r1.is_finite() && d.r1 >= 0.0) {
                    return Err(err(
                        "dynamic",
                        format!("r1 must be a finite radius ≥ 0 m, got {}", d.r1),
                    ));
                }
                if d.s != 1.0 && d.s != -1.0 {
                    return Err(err("dynamic", format!("s must be 1 or -1, got {}", d.s)));
                }
            }
        }
        let n = self.robots.len();
        self.k = 0;
        self.noise_seed = noise_seed;
        for (i, r) in layout.robots.iter().enumerate() {
            let midpoint = (r.start.position() + r.goal) * 0.5;
            let robot = &mut self.robots[i];
            robot.pose = Pose::new(r.start.x, r.start.y, r.start.heading);
            robot.velocity = Velocity::default();
            robot.goal = r.goal;
            robot.static_obstacle = midpoint;
            robot.outcome = Outcome::Running;
            robot.crash_cause = None;
            robot.distance_travelled = 0.0;
            robot.steps = 0;
            self.circles[i].centre = midpoint;
            for (j, (centre, p)) in self
                .env
                .dynamic_centres()
                .iter()
                .zip(&r.dynamic)
                .enumerate()
            {
                let c = match centre {
                    DynamicCentre::StaticObstacle => midpoint,
                    DynamicCentre::Goal => r.goal,
                };
                self.dynamics[i * nd + j] = (c, *p);
            }
        }
        self.place_dynamics();
        self.place_bodies();
        for i in 0..n {
            let sectors = self.scan_sectors(i);
            let robot = &mut self.robots[i];
            robot.sectors = sectors;
            let (state, theta) = state_vector(robot.pose, robot.goal, robot.velocity, &sectors);
            robot.progress = Progress {
                distance: state[2],
                gamma: gamma(robot.velocity, &sectors),
                abs_theta: theta.abs(),
            };
        }
        Ok(())
    }

    /// Eq. 1–2 at the current k.
    fn place_dynamics(&mut self) {
        let (c, s) = self.trajectory[self.k as usize];
        let n = self.robots.len();
        for (slot, (centre, p)) in self.circles[n..n + self.dynamics.len()]
            .iter_mut()
            .zip(&self.dynamics)
        {
            slot.centre = *centre + Vec2::new(p.r1 * c, p.s * p.r1 * s);
        }
    }

    fn place_bodies(&mut self) {
        let first = self.circles.len() - self.robots.len();
        for (slot, r) in self.circles[first..].iter_mut().zip(&self.robots) {
            slot.centre = r.pose.position();
        }
    }

    fn scan_input(&self, i: usize) -> ScanInput<'_> {
        scan_input(
            &self.cfg,
            &self.robots,
            &self.circles,
            self.noise_seed,
            self.k,
            i,
        )
    }

    fn scan_sectors(&mut self, i: usize) -> [f32; SECTORS] {
        // Disjoint field borrows: the LiDAR's scratch mutably, the geometry shared.
        let input = scan_input(
            &self.cfg,
            &self.robots,
            &self.circles,
            self.noise_seed,
            self.k,
            i,
        );
        self.lidar.sectors(&input)
    }

    /// Robot `i`'s full 360-beam scan now (m or +∞, Webots order) into `out`.
    pub fn full_scan(&self, i: usize, out: &mut [f32]) {
        self.lidar.scan(&self.scan_input(i), out);
    }

    /// Robot `i`'s state S(k) now.
    pub fn observe(&self, i: usize) -> [f32; STATE_DIM] {
        let r = &self.robots[i];
        state_vector(r.pose, r.goal, r.velocity, &r.sectors).0
    }

    /// True when robot `i`'s body overlaps a wall, an obstacle or another robot.
    fn in_contact(&self, i: usize) -> bool {
        let body = self.cfg.robot.body_radius;
        let p = self.robots[i].pose.position();
        let limit = self.cfg.arena_half_size - body;
        if p.x.abs() > limit || p.y.abs() > limit {
            return true;
        }
        let own = self.circles.len() - self.robots.len() + i;
        self.circles.iter().enumerate().any(|(j, c)| {
            let reach = body + c.radius;
            j != own && p.distance_squared(c.centre) < reach * reach
        })
    }

    /// One step (SPEC §7): actions (policy units, clipped to [−1, 1]², one per robot; ignored
    /// for robots already done) → velocities → motion of robots and dynamic obstacles to
    /// k + 1 → contact → LiDAR → state → γ, θ → termination → rewards. Writes one
    /// [`StepInfo`] per robot into `out`.
    pub fn step(&mut self, actions: &[[f32; ACTION_DIM]], out: &mut [StepInfo]) {
        let n = self.robots.len();
        assert!(
            actions.len() == n && out.len() == n,
            "one action and one output slot per robot"
        );
        assert!(
            self.k < self.cfg.max_steps && !self.is_done(),
            "step after the episode ended; reset first"
        );
        let scale = self.cfg.action_scale;
        let dt = self.cfg.dt;
        for (r, a) in self.robots.iter_mut().zip(actions) {
            if r.outcome != Outcome::Running {
                continue;
            }
            let (dv, dw) = (a[0].clamp(-1.0, 1.0) * scale, a[1].clamp(-1.0, 1.0) * scale);
            r.velocity = step_velocity(r.velocity, dv, dw, &self.cfg.robot);
            r.pose = integrate_pose(r.pose, r.velocity, dt);
            r.distance_travelled += r.velocity.vx.abs() * dt;
            r.steps += 1;
        }
        self.k += 1;
        self.place_dynamics();
        self.place_bodies();

        let term = self.cfg.termination.clone();
        for (i, slot) in out.iter_mut().enumerate() {
            if self.robots[i].outcome != Outcome::Running {
                *slot = StepInfo {
                    state: self.observe(i),
                    outcome: self.robots[i].outcome,
                    active: false,
                    ..StepInfo::default()
                };
                continue;
            }
            // Positions are final for this step, so contact can be judged robot by robot.
            let contact = self.in_contact(i);
            let sectors = self.scan_sectors(i);
            let r = &mut self.robots[i];
            r.sectors = sectors;
            let (state, theta) = state_vector(r.pose, r.goal, r.velocity, &sectors);
            let g = gamma(r.velocity, &sectors);
            let now = Progress {
                distance: state[2],
                gamma: g,
                abs_theta: theta.abs(),
            };
            let gamma_crash = g > term.gamma_crash;
            let (outcome, cause) = if now.distance < term.arrival_distance {
                (Outcome::Arrived, None)
            } else if gamma_crash || contact {
                let cause = match (gamma_crash, contact) {
                    (true, true) => CrashCause::Both,
                    (true, false) => CrashCause::Gamma,
                    _ => CrashCause::Contact,
                };
                (Outcome::Crashed, Some(cause))
            } else if self.k >= self.cfg.max_steps {
                (Outcome::Timeout, None)
            } else {
                (Outcome::Running, None)
            };
            let reward_fuzzy = self.rewards.fuzzy(&r.progress, &now, outcome);
            let reward_classic = self.rewards.classic(&now, outcome);
            r.progress = now;
            r.outcome = outcome;
            r.crash_cause = cause;
            *slot = StepInfo {
                state,
                gamma: g,
                theta,
                reward_fuzzy,
                reward_classic,
                outcome,
                crash_cause: cause,
                active: true,
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reward::RewardConfig;

    fn world(env: EnvKind, noise: f32) -> World {
        let mut cfg = WorldConfig::default();
        cfg.lidar.noise_std = noise;
        World::new(
            Arc::new(cfg),
            Arc::new(RewardModel::new(RewardConfig::default()).unwrap()),
            env,
            1,
        )
        .unwrap()
    }

    fn layout(start: Pose, goal: Vec2, dynamic: Vec<DynamicParams>) -> Layout {
        Layout {
            robots: vec![RobotLayout {
                start,
                goal,
                dynamic,
            }],
        }
    }

    #[test]
    fn gamma_picks_the_sector_of_motion() {
        let s = [0.1, 0.2, 0.3, 0.4];
        let g = |vx, wz| gamma(Velocity { vx, wz }, &s);
        assert!((g(0.1, 0.1) - 0.8).abs() < 1e-6); // forward-left → Sensor2
        assert!((g(0.1, 0.0) - 0.7).abs() < 1e-6); // forward, Wz ≤ 0 → Sensor3
        assert!((g(0.1, -0.1) - 0.7).abs() < 1e-6);
        assert!((g(0.0, 0.1) - 0.6).abs() < 1e-6); // Vx ≤ 0, Wz > 0 → Sensor4
        assert!((g(-0.1, 0.1) - 0.6).abs() < 1e-6);
        assert!((g(0.0, 0.0) - 0.9).abs() < 1e-6); // Vx ≤ 0, Wz ≤ 0 → Sensor1
        assert!((g(-0.1, -0.1) - 0.9).abs() < 1e-6);
    }

    #[test]
    fn state_vector_is_eq_3_to_8() {
        let (s, theta) = state_vector(
            Pose::new(1.0, 1.0, 0.5),
            Vec2::new(-2.0, 5.0),
            Velocity { vx: 0.1, wz: -0.1 },
            &[0.5; 4],
        );
        assert_eq!(&s[..2], &[-3.0, 4.0]);
        assert!((s[2] - 5.0).abs() < 1e-6);
        assert!((s[3] - 4f32.atan2(-3.0)).abs() < 1e-6);
        assert_eq!((s[4], s[5], s[6]), (0.5, 0.1, -0.1));
        assert!((theta - wrap_angle(0.5 - 4f32.atan2(-3.0))).abs() < 1e-6);
    }

    #[test]
    fn arrival_beats_crash_and_crash_beats_timeout() {
        // Goal 0.25 m ahead and an obstacle 0.1 m past it: one step reaches both.
        let mut w = world(EnvKind::Env1, 0.0);
        let mut out = [StepInfo::default()];
        w.reset_to(
            &layout(Pose::new(0.0, 0.0, 0.0), Vec2::new(0.21, 0.0), vec![]),
            0,
        )
        .unwrap();
        // The static obstacle sits at the midpoint (0.105, 0): the robot is already in contact.
        w.step(&[[1.0, 0.0]], &mut out);
        // ΔE = 0.21 − 0.05·0.128 ≈ 0.2036 ≥ 0.2 → not arrived; in contact → crashed.
        assert_eq!(out[0].outcome, Outcome::Crashed);
        assert_eq!(out[0].reward_fuzzy, -1000.0);
        w.reset_to(
            &layout(
                Pose::new(0.0, 0.0, 0.0),
                Vec2::new(0.2 + 0.05 * 0.128 * 0.5, 0.0),
                vec![],
            ),
            0,
        )
        .unwrap();
        w.step(&[[1.0, 0.0]], &mut out);
        assert_eq!(out[0].outcome, Outcome::Arrived, "{:?}", out[0]);
        assert_eq!(
            (out[0].reward_fuzzy, out[0].reward_classic),
            (1500.0, 1500.0)
        );
    }

    #[test]
    fn timeout_on_the_last_step_is_a_truncation() {
        let cfg = WorldConfig {
            max_steps: 5,
            ..WorldConfig::default()
        };
        let literal = RewardConfig {
            fuzzy: "paper".into(),
            ..RewardConfig::default()
        };
        let rewards = Arc::new(RewardModel::new(literal).unwrap());
        let mut w = World::new(Arc::new(cfg), rewards, EnvKind::Env1, 1).unwrap();
        w.reset_to(
            &layout(Pose::new(-3.0, 0.0, PI / 2.0), Vec2::new(3.0, 0.0), vec![]),
            0,
        )
        .unwrap();
        let mut out = [StepInfo::default()];
        for k in 1..=5 {
            w.step(&[[0.0, 0.0]], &mut out);
            let want = if k == 5 {
                Outcome::Timeout
            } else {
                Outcome::Running
            };
            assert_eq!(out[0].outcome, want, "k = {k}");
        }
        assert!(!out[0].outcome.is_terminal());
        // Standing still: every change is zero → Perfect under the literal reading.
        assert!((out[0].reward_fuzzy - 2.5 / 3.0).abs() < 1e-6);
        assert!((out[0].reward_classic - (-8.0 * 6.0 - 20.0 * 0.5 - 15.0 * PI / 2.0)).abs() < 1e-3);
    }

    #[test]
    fn gamma_crash_without_contact_and_contact_causes() {
        // Drive straight at an obstacle: γ looks at Sensor3 (front-right) with Wz = 0; the
        // beam through the obstacle centre is beam 179/180, both in the front sectors.
        let mut w = world(EnvKind::Env1, 0.0);
        w.reset_to(
            &layout(Pose::new(-2.0, 0.0, 0.0), Vec2::new(2.0, 0.0), vec![]),
            0,
        )
        .unwrap();
        let mut out = [StepInfo::default()];
        let mut last = out[0];
        // One increment to Vx = 0.05 m/s, then hold: 6.4 mm per step, finer than the 1.3 cm
        // between γ firing and contact.
        let mut action = [1.0, 0.0];
        while w.step_index() < 512 {
            w.step(&[action], &mut out);
            action = [0.0, 0.0];
            last = out[0];
            if last.outcome != Outcome::Running {
                break;
            }
        }
        assert_eq!(last.outcome, Outcome::Crashed);
        let x = w.robots()[0].pose.x;
        // γ > 0.85 ⇔ Sensor3 < 0.15 m: the LiDAR (0.032 m behind the pose) sees the obstacle
        // surface (x = −0.2) 0.15 m ahead at pose x = −0.318, before body contact at −0.305.
        assert_eq!(last.crash_cause, Some(CrashCause::Gamma), "x = {x}");
        assert!(x > -0.3185 && x < -0.305, "{x}");
    }

    #[test]
    fn sectors_measure_from_the_lidar_origin_behind_the_pose() {
        // Heading +y; static obstacle straight ahead at the start–goal midpoint (0, 1.5):
        // its surface is 1.3 m from the pose — too far — so put the goal close instead and
        // check each sector with the obstacle at 0.4 m from the *LiDAR* (0.032 m behind).
        let mut w = world(EnvKind::Env1, 0.0);
        let heading = PI / 2.0;
        for (sector, body_angle) in [
            (0usize, 0.75 * PI),
            (1, 0.25 * PI),
            (2, -0.25 * PI),
            (3, -0.75 * PI),
        ] {
            // Place the obstacle centre 0.6 m from the LiDAR origin in the sector's middle
            // direction; the start–goal midpoint must land there, so goal = 2·centre − start.
            let lidar = Vec2::new(0.0, -0.032);
            let dir = Vec2::new((heading + body_angle).cos(), (heading + body_angle).sin());
            let centre = lidar + dir * 0.6;
            let goal = centre * 2.0;
            w.reset_to(&layout(Pose::new(0.0, 0.0, heading), goal, vec![]), 0)
                .unwrap();
            let s = w.robots()[0].sectors;
            for (i, v) in s.iter().enumerate() {
                if i == sector {
                    assert!((v - 0.4).abs() < 2e-4, "sector {i}: {v}");
                } else {
                    assert_eq!(*v, 0.5, "sector {i} while testing {sector}");
                }
            }
        }
    }

    #[test]
    fn walls_show_in_every_sector() {
        // The LiDAR 0.4 m from the wall x = 4, turned so the wall's normal points at each
        // sector's middle in turn (body angles 135°, 45°, −45°, −135°). Within saturation the
        // wall spans ±acos(0.4/0.5) = ±36.9° around the normal: one sector only. The nearest
        // beam is 0.5° off the normal, so the sector reads 0.4 / cos(0.5°).
        let mut w = world(EnvKind::Env1, 0.0);
        for (sector, middle) in [
            (0usize, 0.75 * PI),
            (1, 0.25 * PI),
            (2, -0.25 * PI),
            (3, -0.75 * PI),
        ] {
            let heading = wrap_angle(-middle);
            let start = Pose::new(3.6 + 0.032 * heading.cos(), 0.032 * heading.sin(), heading);
            w.reset_to(&layout(start, Vec2::new(-3.0, 0.0), vec![]), 0)
                .unwrap();
            let s = w.robots()[0].sectors;
            let want = 0.4 / (PI / 360.0).cos();
            for (i, v) in s.iter().enumerate() {
                if i == sector {
                    assert!((v - want).abs() < 1e-4, "sector {i}: {v} vs {want}");
                } else {
                    assert_eq!(*v, 0.5, "sector {i} while testing {sector}: {s:?}");
                }
            }
        }
    }

    #[test]
    fn a_crash_on_the_last_step_is_a_crash_not_a_timeout() {
        let cfg = WorldConfig {
            max_steps: 3,
            ..WorldConfig::default()
        };
        let rewards = Arc::new(RewardModel::new(RewardConfig::default()).unwrap());
        let mut w = World::new(Arc::new(cfg), rewards, EnvKind::Env1, 1).unwrap();
        // Centre distance 0.3075 m to the static obstacle (contact below 0.305): standing
        // still is safe; the first move on the last step touches it.
        w.reset_to(
            &layout(Pose::new(-0.3075, 0.0, 0.0), Vec2::new(0.3075, 0.0), vec![]),
            0,
        )
        .unwrap();
        let mut out = [StepInfo::default()];
        w.step(&[[0.0, 0.0]], &mut out);
        w.step(&[[0.0, 0.0]], &mut out);
        assert_eq!(out[0].outcome, Outcome::Running);
        w.step(&[[1.0, 0.0]], &mut out);
        assert_eq!(out[0].outcome, Outcome::Crashed, "{:?}", out[0]);
    }

    #[test]
    fn dynamic_obstacles_follow_eq_1_2() {
        let mut w = world(EnvKind::Env4, 0.0);
        let dynamic = vec![
            DynamicParams { r1: 0.7, s: 1.0 },
            DynamicParams { r1: 0.5, s: -1.0 },
        ];
        w.reset_to(
            &layout(Pose::new(-3.0, -3.0, 0.0), Vec2::new(3.0, 3.0), dynamic),
            0,
        )
        .unwrap();
        let mut out = [StepInfo::default()];
        for k in 1..=64u32 {
            w.step(&[[0.0, 0.0]], &mut out);
            let a = PI * k as f32 / 128.0;
            let d: Vec<Vec2> = w.dynamic_obstacles().collect();
            assert!((d[0] - Vec2::new(0.7 * a.cos(), 0.7 * a.sin())).length() < 1e-5);
            assert!((d[1] - Vec2::new(3.0 + 0.5 * a.cos(), 3.0 - 0.5 * a.sin())).length() < 1e-5);
        }
    }

    #[test]
    fn resets_respect_the_spec_distributions() {
        use rand::SeedableRng;
        let w = world(EnvKind::Env4, 0.015);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        for _ in 0..2000 {
            let l = w.sample_layout(&mut rng).unwrap();
            let r = &l.robots[0];
            assert!(
                r.start.x.abs() <= 3.5
                    && r.start.y.abs() <= 3.5
                    && r.goal.x.abs() <= 3.5
                    && r.goal.y.abs() <= 3.5
            );
            assert!(r.start.position().distance(r.goal) >= 3.0);
            assert!(r.start.heading > -PI && r.start.heading <= PI);
            for d in &r.dynamic {
                assert!((0.5..=1.0).contains(&d.r1) && (d.s == 1.0 || d.s == -1.0));
            }
        }
    }

    #[test]
    fn bad_layouts_are_refused() {
        let mut w = world(EnvKind::Env2, 0.0);
        let e = w
            .reset_to(
                &layout(Pose::new(0.0, 0.0, 0.0), Vec2::new(2.0, 0.0), vec![]),
                0,
            )
            .unwrap_err();
        assert_eq!(e.field, "dynamic");
        let e = w
            .reset_to(
                &layout(
                    Pose::new(4.5, 0.0, 0.0),
                    Vec2::new(2.0, 0.0),
                    vec![DynamicParams { r1: 0.5, s: 1.0 }],
                ),
                0,
            )
            .unwrap_err();
        assert_eq!(e.field, "robot");
        let e = w
            .reset_to(
                &layout(
                    Pose::new(0.0, 0.0, 0.0),
                    Vec2::new(2.0, 0.0),
                    vec![DynamicParams { r1: 0.5, s: 0.5 }],
                ),
                0,
            )
            .unwrap_err();
        assert!(e.reason.contains("s must be"));
    }

    #[test]
    fn multi_robot_contact_crashes_both_and_done_robots_stay() {
        let cfg = Arc::new(WorldConfig::default());
        let rewards = Arc::new(RewardModel::new(RewardConfig::default()).unwrap());
        let mut w = World::new(cfg, rewards, EnvKind::Env1, 2).unwrap();
        // Two robots facing each other 0.3 m apart; their goals and obstacles are far away.
        let l = Layout {
            robots: vec![
                RobotLayout {
                    start: Pose::new(-0.15, -2.0, 0.0),
                    goal: Vec2::new(-0.15, 2.0),
                    dynamic: vec![],
                },
                RobotLayout {
                    start: Pose::new(0.15, -2.0, PI),
                    goal: Vec2::new(0.15, 2.0),
                    dynamic: vec![],
                },
            ],
        };
        w.reset_to(&l, 0).unwrap();
        let mut out = [StepInfo::default(); 2];
        while !w.is_done() {
            w.step(&[[1.0, 0.0], [1.0, 0.0]], &mut out);
        }
        assert_eq!(w.robots()[0].outcome, Outcome::Crashed);
        assert_eq!(w.robots()[1].outcome, Outcome::Crashed);
        // A robot that crashed stays where it is.
        let before = w.robots()[0].pose;
        assert!(w.is_done());
        assert_eq!(w.robots()[0].pose, before);
    }
}
