//! The classic (Eq. 9) and fuzzy (Eq. 11–12) rewards, sharing the terminal values (SPEC §8).

use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::config::WorldConfig;
use crate::error::ConfigError;
use crate::fuzzy::{FuzzyError, FuzzySpec, MamdaniEngine};
use crate::world::Outcome;

/// The literal reading of the paper's fuzzy reward (`configs/fuzzy/paper.toml`).
pub const PAPER_FUZZY_TOML: &str = include_str!("../../configs/fuzzy/paper.toml");
/// The strict variant: no progress counts as Bad for de and dθ (`configs/fuzzy/strict.toml`).
pub const STRICT_FUZZY_TOML: &str = include_str!("../../configs/fuzzy/strict.toml");
/// The default: `strict` with a minimal change for de of 2.5 mm per step, so that creeping
/// is no progress either (`configs/fuzzy/progress.toml`).
pub const PROGRESS_FUZZY_TOML: &str = include_str!("../../configs/fuzzy/progress.toml");

/// Which reward the learner trains on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardKind {
    /// FuzzyLogic(de, dγ, dθ), Eq. 11–12.
    #[default]
    Fuzzy,
    /// −α1·ΔE − α2·γ − α3·|θ|, Eq. 9.
    Classic,
}

impl RewardKind {
    /// The name in configs and on the command line: `fuzzy` or `classic`.
    pub fn name(self) -> &'static str {
        match self {
            RewardKind::Fuzzy => "fuzzy",
            RewardKind::Classic => "classic",
        }
    }
}

/// Reward settings (SPEC §8).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// The reward used for training.
    pub kind: RewardKind,
    /// Terminal reward on arrival: +1500.
    pub arrival: f32,
    /// Terminal reward on a crash: −1000.
    pub crash: f32,
    /// Classic coefficients (α1 per m, α2, α3 per rad): (8, 20, 15).
    pub alpha: [f32; 3],
    /// Fuzzy spec: `progress` (the default), `paper` (the literal reading) or `strict`
    /// (embedded), or a path to a TOML file.
    pub fuzzy: String,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            kind: RewardKind::Fuzzy,
            arrival: 1500.0,
            crash: -1000.0,
            alpha: [8.0, 20.0, 15.0],
            fuzzy: "progress".into(),
        }
    }
}

/// How a change of exactly 0 is switched (SPEC §8).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ZeroPolicy {
    /// "Improved or unchanged": −magnitude (the paper's `otherwise`).
    #[default]
    Good,
    /// "No progress is bad": +magnitude.
    Bad,
}

/// Per-input zero policy.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZeroPolicies {
    /// For de (distance to goal).
    pub de: ZeroPolicy,
    /// For dγ (obstacle closeness).
    pub dgamma: ZeroPolicy,
    /// For dθ (heading error).
    pub dtheta: ZeroPolicy,
}

/// Per-input minimal change (SPEC §8): a change whose magnitude is below it counts as no
/// change and is switched by the input's [`ZeroPolicy`]. 0 (the default) keeps only an
/// exact zero as no change.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MinChanges {
    /// For de, in m per step.
    pub de: f64,
    /// For dγ, in γ's unit (dimensionless) per step.
    pub dgamma: f64,
    /// For dθ, in rad per step.
    pub dtheta: f64,
}

/// The switch in front of the Mamdani engine, the `[reward]` table of a fuzzy TOML.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SwitchSpec {
    /// switch(x) = ±magnitude: 99.
    pub magnitude: f64,
    /// Multiplies the crisp output: 1.
    pub scale: f64,
    /// Which side a change of exactly 0 falls on, per input.
    pub zero: ZeroPolicies,
    /// Changes smaller than these count as no change, per input: 0.
    pub min_change: MinChanges,
}

impl Default for SwitchSpec {
    fn default() -> Self {
        Self {
            magnitude: 99.0,
            scale: 1.0,
            zero: ZeroPolicies::default(),
            min_change: MinChanges::default(),
        }
    }
}

/// How one input is switched: its zero policy and its minimal change (as f32, the unit of
/// the changes).
#[derive(Clone, Copy, Debug)]
struct InputSwitch {
    zero: ZeroPolicy,
    min_change: f32,
}

impl InputSwitch {
    /// True when `change` switches to +magnitude (Bad).
    #[inline]
    fn is_bad(self, change: f32) -> bool {
        if change == 0.0 || change.abs() < self.min_change {
            self.zero == ZeroPolicy::Bad
        } else {
            change > 0.0
        }
    }
}

/// The fuzzy reward: switch → Mamdani engine → scale, tabulated on its eight corners.
#[derive(Clone, Debug)]
pub struct FuzzyReward {
    engine: MamdaniEngine,
    switch: SwitchSpec,
    /// The switch of de, dγ, dθ.
    inputs: [InputSwitch; 3],
    /// Engine input index of de, dγ, dθ.
    order: [usize; 3],
    /// Crisp outputs × scale, indexed by (de bad) | (dγ bad) << 1 | (dθ bad) << 2.
    table: [f32; 8],
}

/// The three reward inputs, in the order the rest of fuzzynav uses.
pub const FUZZY_INPUTS: [&str; 3] = ["de", "dgamma", "dtheta"];

impl FuzzyReward {
    /// Parses a fuzzy reward TOML: a `[reward]` switch table plus a Mamdani system whose
    /// inputs are named `de`, `dgamma` and `dtheta`.
    pub fn from_toml(text: &str) -> Result<Self, FuzzyError> {
        let mut table: toml::Table =
            toml::from_str(text).map_err(|e| FuzzyError::Toml(e.to_string()))?;
        let switch: SwitchSpec = match table.remove("reward") {
            Some(v) => v
                .try_into()
                .map_err(|e: toml::de::Error| FuzzyError::Toml(format!("[reward]: {e}")))?,
            None => SwitchSpec::default(),
        };
        let spec: FuzzySpec = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| FuzzyError::Toml(e.to_string()))?;
        Self::new(MamdaniEngine::new(&spec)?, switch)
    }

    /// Builds the reward and tabulates its corners with the engine's direct computation.
    pub fn new(engine: MamdaniEngine, switch: SwitchSpec) -> Result<Self, FuzzyError> {
        if !(switch.magnitude.is_finite() && switch.magnitude > 0.0) {
            return Err(FuzzyError::Invalid(
                "[reward] magnitude must be a positive finite number".into(),
            ));
        }
        if !switch.scale.is_finite() {
            return Err(FuzzyError::Invalid("[reward] scale must be finite".into()));
        }
        let mc = &switch.min_change;
        for (name, v) in FUZZY_INPUTS.iter().zip([mc.de, mc.dgamma, mc.dtheta]) {
            if !(v.is_finite() && v >= 0.0) {
                return Err(FuzzyError::Invalid(format!(
                    "[reward] min_change.{name} must be a finite number ≥ 0, got {v}"
                )));
            }
        }
        let z = &switch.zero;
        let inputs = [(z.de, mc.de), (z.dgamma, mc.dgamma), (z.dtheta, mc.dtheta)].map(
            |(zero, min_change)| InputSwitch {
                zero,
                min_change: min_change as f32,
            },
        );
        let names: Vec<&str> = engine.input_names().collect();
        if names.len() != 3 {
            return Err(FuzzyError::Invalid(format!(
                "the fuzzy reward needs exactly the inputs {FUZZY_INPUTS:?}, got {names:?}"
            )));
        }
        let mut order = [0; 3];
        for (slot, want) in order.iter_mut().zip(FUZZY_INPUTS) {
            *slot = names.iter().position(|n| *n == want).ok_or_else(|| {
                FuzzyError::Invalid(format!(
                    "the fuzzy reward needs an input named `{want}`, got {names:?}"
                ))
            })?;
        }
        let mut reward = Self {
            engine,
            switch,
            inputs,
            order,
            table: [0.0; 8],
        };
        for idx in 0..8 {
            reward.table[idx] = reward.evaluate_corner(idx)? as f32;
        }
        Ok(reward)
    }

    /// The literal paper reward.
    pub fn paper() -> Self {
        Self::from_toml(PAPER_FUZZY_TOML).expect("embedded paper.toml is valid")
    }

    /// Loads `progress`, `paper`, `strict` or a TOML file.
    pub fn load(name_or_path: &str) -> Result<Self, ConfigError> {
        let text = match name_or_path {
            "progress" => PROGRESS_FUZZY_TOML.to_string(),
            "paper" => PAPER_FUZZY_TOML.to_string(),
            "strict" => STRICT_FUZZY_TOML.to_string(),
            path => std::fs::read_to_string(Path::new(path)).map_err(|e| ConfigError::Invalid {
                field: "reward.fuzzy",
                reason: format!("cannot read `{path}`: {e}"),
            })?,
        };
        Self::from_toml(&text).map_err(|e| ConfigError::Invalid {
            field: "reward.fuzzy",
            reason: format!("`{name_or_path}`: {e}"),
        })
    }

    /// The switch settings.
    pub fn switch_spec(&self) -> &SwitchSpec {
        &self.switch
    }

    /// The engine behind the table.
    pub fn engine(&self) -> &MamdaniEngine {
        &self.engine
    }

    fn corner_inputs(&self, idx: usize) -> Vec<f64> {
        let m = self.switch.magnitude;
        let mut x = vec![0.0; 3];
        for (bit, &slot) in self.order.iter().enumerate() {
            x[slot] = if idx >> bit & 1 == 1 { m } else { -m };
        }
        x
    }

    fn evaluate_corner(&self, idx: usize) -> Result<f64, FuzzyError> {
        Ok(self.engine.evaluate(&self.corner_inputs(idx))? * self.switch.scale)
    }

    /// switch() of Eq. 12 for each input: +magnitude for a worsening, −magnitude for an
    /// improvement, the input's zero policy for no change (a change below the input's
    /// `min_change`). Order: de, dγ, dθ.
    pub fn switched(&self, changes: [f32; 3]) -> [f64; 3] {
        let m = self.switch.magnitude;
        let mut out = [0.0; 3];
        for ((o, c), input) in out.iter_mut().zip(changes).zip(self.inputs) {
            *o = if input.is_bad(c) { m } else { -m };
        }
        out
    }

    /// The shaping reward for the changes (ΔE(k) − ΔE(k−1) m, γ(k) − γ(k−1),
    /// |θ(k)| − |θ(k−1)| rad), from the table.
    #[inline]
    pub fn reward(&self, changes: [f32; 3]) -> f32 {
        let [de, dgamma, dtheta] = self.inputs;
        let idx = de.is_bad(changes[0]) as usize
            | (dgamma.is_bad(changes[1]) as usize) << 1
            | (dtheta.is_bad(changes[2]) as usize) << 2;
        self.table[idx]
    }

    /// The same reward by running the engine on the switched inputs (for checks).
    pub fn reward_direct(&self, changes: [f32; 3]) -> Result<f64, FuzzyError> {
        let s = self.switched(changes);
        let mut x = vec![0.0; 3];
        for (bit, &slot) in self.order.iter().enumerate() {
            x[slot] = s[bit];
        }
        Ok(self.engine.evaluate(&x)? * self.switch.scale)
    }

    /// The eight corners: ([de, dγ, dθ] switched inputs, tabulated output).
    pub fn corners(&self) -> Vec<([f64; 3], f32)> {
        let m = self.switch.magnitude;
        (0..8)
            .map(|idx| {
                let x = [0, 1, 2].map(|b| if idx >> b & 1 == 1 { m } else { -m });
                (x, self.table[idx])
            })
            .collect()
    }
}

/// The quantities both rewards look at, for one robot at one step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Distance to the goal ΔE (m).
    pub distance: f32,
    /// γ of Eq. 10.
    pub gamma: f32,
    /// |θ|, the absolute heading error (rad).
    pub abs_theta: f32,
}

/// Both rewards with their shared terminal values.
#[derive(Clone, Debug)]
pub struct RewardModel {
    /// Settings (terminals, α, the fuzzy spec name).
    pub config: RewardConfig,
    /// The fuzzy reward.
    pub fuzzy: FuzzyReward,
}

impl RewardModel {
    /// Builds both rewards, loading the fuzzy spec named in `config`.
    pub fn new(config: RewardConfig) -> Result<Self, ConfigError> {
        for (field, v) in [
            ("reward.arrival", config.arrival),
            ("reward.crash", config.crash),
        ] {
            if !v.is_finite() {
                return Err(ConfigError::Invalid {
                    field,
                    reason: "must be finite".into(),
                });
            }
        }
        if config.alpha.iter().any(|a| !a.is_finite()) {
            return Err(ConfigError::Invalid {
                field: "reward.alpha",
                reason: "must be finite".into(),
            });
        }
        let fuzzy = FuzzyReward::load(&config.fuzzy)?;
        Ok(Self { config, fuzzy })
    }

    /// The largest magnitude one step's reward can have in `world`, whichever reward
    /// trains: the terminals, the fuzzy reward's corners (its only values), and Eq. 9 at
    /// the arena's diagonal, γ = 1 and |θ| = π. The learner refuses rollouts beyond it.
    pub fn step_bound(&self, world: &WorldConfig) -> f32 {
        let [a1, a2, a3] = self.config.alpha.map(f32::abs);
        let diagonal = 2.0 * world.arena_half_size * std::f32::consts::SQRT_2;
        let classic = a1 * diagonal + a2 + a3 * std::f32::consts::PI;
        self.fuzzy
            .corners()
            .iter()
            .map(|(_, r)| r.abs())
            .chain([self.config.arrival.abs(), self.config.crash.abs(), classic])
            .fold(0.0, f32::max)
    }

    fn terminal(&self, outcome: Outcome) -> Option<f32> {
        match outcome {
            Outcome::Arrived => Some(self.config.arrival),
            Outcome::Crashed => Some(self.config.crash),
            Outcome::Running | Outcome::Timeout => None,
        }
    }

    /// Eq. 9: the terminal value, or −α1·ΔE − α2·γ − α3·|θ|.
    #[inline]
    pub fn classic(&self, now: &Progress, outcome: Outcome) -> f32 {
        self.terminal(outcome).unwrap_or_else(|| {
            let [a1, a2, a3] = self.config.alpha;
            -a1 * now.distance - a2 * now.gamma - a3 * now.abs_theta
        })
    }

    /// Eq. 11–12: the terminal value, or FuzzyLogic(switch(changes)) × scale.
    #[inline]
    pub fn fuzzy(&self, previous: &Progress, now: &Progress, outcome: Outcome) -> f32 {
        self.terminal(outcome).unwrap_or_else(|| {
            self.fuzzy.reward([
                now.distance - previous.distance,
                now.gamma - previous.gamma,
                now.abs_theta - previous.abs_theta,
            ])
        })
    }

    /// The reward of `kind`.
    #[inline]
    pub fn of_kind(
        &self,
        kind: RewardKind,
        previous: &Progress,
        now: &Progress,
        outcome: Outcome,
    ) -> f32 {
        match kind {
            RewardKind::Fuzzy => self.fuzzy(previous, now, outcome),
            RewardKind::Classic => self.classic(now, outcome),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERFECT: f32 = 2.5 / 3.0;

    #[test]
    fn the_eight_corners_are_the_four_centroids() {
        let f = FuzzyReward::paper();
        let expect = |de: bool, dg: bool, dt: bool| match de as u8 + dg as u8 + dt as u8 {
            0 => PERFECT,
            1 => 0.5,
            2 => -0.5,
            _ => -PERFECT,
        };
        for (x, y) in f.corners() {
            let want = expect(x[0] > 0.0, x[1] > 0.0, x[2] > 0.0);
            assert!((y - want).abs() < 1e-6, "{x:?}: {y} vs {want}");
        }
    }

    #[test]
    fn the_table_equals_the_direct_computation() {
        for f in [
            FuzzyReward::paper(),
            FuzzyReward::from_toml(STRICT_FUZZY_TOML).unwrap(),
        ] {
            for de in [-0.1f32, 0.0, 0.1] {
                for dg in [-0.1f32, 0.0, 0.1] {
                    for dt in [-0.1f32, 0.0, 0.1] {
                        let c = [de, dg, dt];
                        assert_eq!(f.reward(c), f.reward_direct(c).unwrap() as f32, "{c:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn zero_change_follows_the_zero_policy() {
        let paper = FuzzyReward::paper();
        let strict = FuzzyReward::from_toml(STRICT_FUZZY_TOML).unwrap();
        // Standing still in free space: no change anywhere.
        assert!((paper.reward([0.0; 3]) - PERFECT).abs() < 1e-6);
        // Strict: de and dθ Bad, dγ Good → BGB → Bad.
        assert!((strict.reward([0.0; 3]) + 0.5).abs() < 1e-6);
        assert_eq!(paper.switched([0.0, 0.3, -0.2]), [-99.0, 99.0, -99.0]);
        assert_eq!(strict.switched([0.0, 0.0, 0.0]), [99.0, -99.0, 99.0]);
    }

    #[test]
    fn a_change_below_min_change_is_no_change() {
        let spec = STRICT_FUZZY_TOML.replace(
            "zero = {",
            "min_change = { de = 0.005, dtheta = 0.01 }\nzero = {",
        );
        let f = FuzzyReward::from_toml(&spec).unwrap();
        // Creeping 1 mm closer with the heading 5 mrad better: both below their minimum,
        // so both count as no change, which `strict` switches to Bad.
        assert_eq!(f.switched([-0.001, 0.0, -0.005]), [99.0, -99.0, 99.0]);
        // Above the minimum the sign decides, as without it.
        assert_eq!(f.switched([-0.02, 0.0, -0.02]), [-99.0, -99.0, -99.0]);
        assert_eq!(f.switched([0.02, 0.1, 0.02]), [99.0, 99.0, 99.0]);
        // dγ has no minimum: any closing is Bad.
        assert_eq!(f.switched([-0.02, 1e-6, -0.02]), [-99.0, 99.0, -99.0]);
        for c in [
            [-0.001, 0.0, -0.005],
            [-0.02, 1e-6, -0.02],
            [0.004, -0.2, 0.009],
        ] {
            assert_eq!(f.reward(c), f.reward_direct(c).unwrap() as f32, "{c:?}");
        }
        // Under the literal zero policy a creep below the minimum stays Good.
        let paper = FuzzyReward::from_toml(
            &PAPER_FUZZY_TOML.replace("zero = {", "min_change = { de = 0.005 }\nzero = {"),
        )
        .unwrap();
        assert_eq!(paper.switched([0.001, 0.0, 0.0]), [-99.0, -99.0, -99.0]);
        for bad in ["-0.001", "nan", "inf"] {
            let e = FuzzyReward::from_toml(&STRICT_FUZZY_TOML.replace(
                "zero = {",
                &format!("min_change = {{ de = {bad} }}\nzero = {{"),
            ))
            .unwrap_err()
            .to_string();
            assert!(e.contains("min_change.de"), "{bad}: {e}");
        }
    }

    #[test]
    fn classic_reward_is_eq_9() {
        let m = RewardModel::new(RewardConfig::default()).unwrap();
        let p = Progress {
            distance: 2.0,
            gamma: 0.3,
            abs_theta: 0.5,
        };
        assert!((m.classic(&p, Outcome::Running) - (-16.0 - 6.0 - 7.5)).abs() < 1e-5);
        assert!((m.classic(&p, Outcome::Timeout) + 29.5).abs() < 1e-5);
        assert_eq!(m.classic(&p, Outcome::Arrived), 1500.0);
        assert_eq!(m.classic(&p, Outcome::Crashed), -1000.0);
        assert_eq!(m.fuzzy(&p, &p, Outcome::Crashed), -1000.0);
    }

    #[test]
    fn scale_and_bad_specs() {
        let scaled = PAPER_FUZZY_TOML.replace("scale = 1.0", "scale = 10.0");
        let f = FuzzyReward::from_toml(&scaled).unwrap();
        assert!((f.reward([-1.0; 3]) - 10.0 * PERFECT).abs() < 1e-5);
        let renamed = PAPER_FUZZY_TOML
            .replace("name = \"dtheta\"", "name = \"dphi\"")
            .replace("dtheta = ", "dphi = ");
        let e = FuzzyReward::from_toml(&renamed).unwrap_err().to_string();
        assert!(e.contains("`dtheta`"), "{e}");
        let e = FuzzyReward::from_toml(
            &PAPER_FUZZY_TOML.replace("magnitude = 99.0", "magnitude = -1.0"),
        )
        .unwrap_err();
        assert!(e.to_string().contains("magnitude"));
        let e =
            FuzzyReward::from_toml(&PAPER_FUZZY_TOML.replace("zero = {", "zeros = {")).unwrap_err();
        assert!(e.to_string().contains("zeros"), "{e}");
        let e = FuzzyReward::load("/nonexistent/spec.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("reward.fuzzy") && e.contains("/nonexistent/spec.toml"),
            "{e}"
        );
    }
}
