//! Running whole episodes of a controller in a world: traces for replay and rendering,
//! seeded test runs for Table 4.

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

use crate::error::ConfigError;
use crate::geometry::{Pose, Vec2};
use crate::vec_env::{EpisodeSummary, derive_seed};
use crate::world::{ACTION_DIM, Outcome, STATE_DIM, StepInfo, World};

/// One recorded step of one robot.
#[derive(Clone, Debug, PartialEq)]
pub struct TraceStep {
    /// The action taken (policy units, after clipping to [−1, 1]²).
    pub action: [f32; ACTION_DIM],
    /// What the step did.
    pub info: StepInfo,
    /// Pose after the step (world frame).
    pub pose: Pose,
    /// Dynamic obstacle centres after the step (world frame, m).
    pub dynamic: Vec<Vec2>,
}

/// A recorded single-robot episode: the layout and every step.
#[derive(Clone, Debug, PartialEq)]
pub struct Trace {
    /// Start pose.
    pub start: Pose,
    /// Goal (m).
    pub goal: Vec2,
    /// Static obstacle centres (m).
    pub statics: Vec<Vec2>,
    /// Dynamic obstacle centres at k = 0 (m).
    pub dynamic_start: Vec<Vec2>,
    /// State at k = 0.
    pub initial_state: [f32; STATE_DIM],
    /// Steps k = 1, 2, …
    pub steps: Vec<TraceStep>,
    /// Time step (s).
    pub dt: f32,
    /// Action scale (m/s or rad/s per action unit).
    pub action_scale: f32,
}

impl Trace {
    /// Runs robot 0 of `world` from its current state, asking `policy` for each action,
    /// until the episode ends or `policy` returns None.
    pub fn record(
        world: &mut World,
        mut policy: impl FnMut(&[f32; STATE_DIM]) -> Option<[f32; ACTION_DIM]>,
    ) -> Self {
        let r = &world.robots()[0];
        let mut trace = Trace {
            start: r.pose,
            goal: r.goal,
            statics: world.static_obstacles().collect(),
            dynamic_start: world.dynamic_obstacles().collect(),
            initial_state: world.observe(0),
            steps: Vec::new(),
            dt: world.config().dt,
            action_scale: world.config().action_scale,
        };
        let mut state = trace.initial_state;
        let mut out = [StepInfo::default()];
        while !world.is_done() {
            let Some(action) = policy(&state) else { break };
            let action = action.map(|a| a.clamp(-1.0, 1.0));
            world.step(&[action], &mut out);
            state = out[0].state;
            trace.steps.push(TraceStep {
                action,
                info: out[0],
                pose: world.robots()[0].pose,
                dynamic: world.dynamic_obstacles().collect(),
            });
        }
        trace
    }

    /// The last outcome (running when no step was taken or the actions ran out).
    pub fn outcome(&self) -> Outcome {
        self.steps
            .last()
            .map_or(Outcome::Running, |s| s.info.outcome)
    }
}

/// Runs `episodes` test episodes of `world` (one robot or several), episode i on a layout
/// drawn from (`seed`, i), with `policy` choosing every running robot's action from its
/// state. Returns one summary per robot per episode, episode-major; the return is of the
/// reward model's training kind.
pub fn evaluate(
    world: &mut World,
    episodes: usize,
    seed: u64,
    mut policy: impl FnMut(&[f32; STATE_DIM]) -> [f32; ACTION_DIM],
) -> Result<Vec<EpisodeSummary>, ConfigError> {
    let n = world.robots().len();
    let kind = world.rewards().config.kind;
    let dt = world.config().dt;
    let mut infos = vec![StepInfo::default(); n];
    let mut actions = vec![[0.0; ACTION_DIM]; n];
    let mut out = Vec::with_capacity(episodes * n);
    for episode in 0..episodes {
        let mut rng = Pcg64Mcg::seed_from_u64(derive_seed(seed, episode as u64));
        world.reset(&mut rng)?;
        let mut returns = vec![0.0f32; n];
        while !world.is_done() {
            for (r, a) in actions.iter_mut().enumerate() {
                *a = if world.robots()[r].outcome == Outcome::Running {
                    policy(&world.observe(r))
                } else {
                    [0.0; ACTION_DIM]
                };
            }
            world.step(&actions, &mut infos);
            for (ret, info) in returns.iter_mut().zip(&infos) {
                if info.active {
                    *ret += info.reward(kind);
                }
            }
        }
        for (r, robot) in world.robots().iter().enumerate() {
            out.push(EpisodeSummary {
                env_index: episode as u32,
                robot: r as u32,
                env: world.env(),
                outcome: robot.outcome,
                crash_cause: robot.crash_cause,
                episode_return: returns[r],
                length: robot.steps,
                arrival_time: (robot.outcome == Outcome::Arrived)
                    .then_some(robot.steps as f32 * dt),
                distance_travelled: robot.distance_travelled,
            });
        }
    }
    Ok(out)
}
