//! Replay scenarios: a layout, a noise level and an action list, as JSON (the contract of
//! `navsim replay`).
//!
//! ```json
//! {"env": 4, "robot": [x, y, heading], "goal": [x, y], "dynamic": [[r1, s], [r1, s]],
//!  "noise": 0.0, "seed": 0, "actions": [[a0, a1], ...]}
//! ```
//! `dynamic` follows SPEC order (around the static obstacle first) and may be left out in
//! Env 1; `noise` is the LiDAR σ in m (default 0, exact); `seed` the episode noise seed
//! (default 0); actions are in the policy's [−1, 1]² units (clipped like any action).

use serde_json::Value;

use crate::error::LayoutError;
use crate::geometry::{Pose, Vec2};
use crate::world::{DynamicParams, EnvKind, Layout, RobotLayout};

/// A parsed, type-checked scenario.
#[derive(Clone, Debug, PartialEq)]
pub struct Scenario {
    /// Environment 1–4.
    pub env: EnvKind,
    /// Layout of the single robot.
    pub layout: Layout,
    /// LiDAR noise σ (m).
    pub noise: f32,
    /// Episode noise seed.
    pub seed: u64,
    /// Actions in policy units.
    pub actions: Vec<[f32; 2]>,
}

fn err(field: &str, reason: impl Into<String>) -> LayoutError {
    LayoutError {
        field: field.into(),
        reason: reason.into(),
    }
}

fn number(v: &Value, field: &str) -> Result<f32, LayoutError> {
    let x = v
        .as_f64()
        .ok_or_else(|| err(field, format!("must be a number, got {v}")))?;
    if !x.is_finite() || x.abs() > f32::MAX as f64 {
        return Err(err(field, "must be a finite number"));
    }
    Ok(x as f32)
}

fn numbers<const N: usize>(v: &Value, field: &str) -> Result<[f32; N], LayoutError> {
    let a = v
        .as_array()
        .ok_or_else(|| err(field, format!("must be an array of {N} numbers, got {v}")))?;
    if a.len() != N {
        return Err(err(
            field,
            format!("must have {N} numbers, got {}", a.len()),
        ));
    }
    let mut out = [0.0; N];
    for (i, (o, x)) in out.iter_mut().zip(a).enumerate() {
        *o = number(x, &format!("{field}[{i}]"))?;
    }
    Ok(out)
}

fn list<const N: usize>(v: Option<&Value>, field: &str) -> Result<Vec<[f32; N]>, LayoutError> {
    match v {
        None => Ok(Vec::new()),
        Some(v) => v
            .as_array()
            .ok_or_else(|| err(field, format!("must be an array, got {v}")))?
            .iter()
            .enumerate()
            .map(|(i, x)| numbers::<N>(x, &format!("{field}[{i}]")))
            .collect(),
    }
}

impl Scenario {
    /// Parses a scenario; every error names the offending field.
    pub fn from_json(text: &str) -> Result<Self, LayoutError> {
        let v: Value = serde_json::from_str(text)
            .map_err(|e| err("scenario", format!("is not valid JSON: {e}")))?;
        let obj = v
            .as_object()
            .ok_or_else(|| err("scenario", "must be a JSON object"))?;
        const KNOWN: [&str; 7] = [
            "env", "robot", "goal", "dynamic", "noise", "seed", "actions",
        ];
        if let Some(k) = obj.keys().find(|k| !KNOWN.contains(&k.as_str())) {
            return Err(err(
                k,
                format!("is not a scenario field (known: {})", KNOWN.join(", ")),
            ));
        }
        let required = |name: &str| obj.get(name).ok_or_else(|| err(name, "is missing"));
        let env_v = required("env")?;
        let env = env_v
            .as_u64()
            .filter(|n| (1..=4).contains(n))
            .ok_or_else(|| err("env", format!("must be 1, 2, 3 or 4, got {env_v}")))?;
        let env = EnvKind::from_number(env as u8).expect("checked range");
        let [x, y, heading] = numbers::<3>(required("robot")?, "robot")?;
        let [gx, gy] = numbers::<2>(required("goal")?, "goal")?;
        let dynamic = list::<2>(obj.get("dynamic"), "dynamic")?
            .into_iter()
            .map(|[r1, s]| DynamicParams { r1, s })
            .collect::<Vec<_>>();
        if dynamic.len() != env.dynamic_centres().len() {
            return Err(err(
                "dynamic",
                format!(
                    "Env {} has {} dynamic obstacle(s), got {}",
                    env.number(),
                    env.dynamic_centres().len(),
                    dynamic.len()
                ),
            ));
        }
        let noise = match obj.get("noise") {
            None => 0.0,
            Some(v) => number(v, "noise")?,
        };
        if noise < 0.0 {
            return Err(err("noise", "must be ≥ 0 (a standard deviation in m)"));
        }
        let seed = match obj.get("seed") {
            None => 0,
            Some(v) => v
                .as_u64()
                .ok_or_else(|| err("seed", format!("must be a non-negative integer, got {v}")))?,
        };
        let actions = list::<2>(Some(required("actions")?), "actions")?;
        let layout = Layout {
            robots: vec![RobotLayout {
                start: Pose::new(x, y, heading),
                goal: Vec2::new(gx, gy),
                dynamic,
            }],
        };
        Ok(Self {
            env,
            layout,
            noise,
            seed,
            actions,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"{"env": 2, "robot": [-2, 0, 0.5], "goal": [2, 0], "dynamic": [[0.7, -1]],
        "noise": 0.01, "seed": 4, "actions": [[1, 0], [0.5, -0.5]]}"#;

    #[test]
    fn parses_a_full_scenario() {
        let s = Scenario::from_json(GOOD).unwrap();
        assert_eq!(s.env, EnvKind::Env2);
        assert_eq!(
            s.layout.robots[0].dynamic,
            vec![DynamicParams { r1: 0.7, s: -1.0 }]
        );
        assert_eq!((s.noise, s.seed, s.actions.len()), (0.01, 4, 2));
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            (GOOD.replace("\"env\": 2", "\"env\": 5"), "env"),
            (GOOD.replace("\"env\": 2", "\"env\": \"two\""), "env"),
            (GOOD.replace("[-2, 0, 0.5]", "[-2, 0]"), "robot"),
            (GOOD.replace("[2, 0]", "[2, \"x\"]"), "goal[1]"),
            (GOOD.replace("[[0.7, -1]]", "[]"), "dynamic"),
            (
                GOOD.replace("[[1, 0], [0.5, -0.5]]", "[[1, 0], [0.5]]"),
                "actions[1]",
            ),
            (GOOD.replace("\"noise\": 0.01", "\"noise\": -1"), "noise"),
            (GOOD.replace("\"seed\": 4", "\"seed\": -4"), "seed"),
            (GOOD.replace("\"seed\"", "\"sed\""), "sed"),
            (
                GOOD.replace(", \"actions\": [[1, 0], [0.5, -0.5]]", ""),
                "actions",
            ),
            ("[1, 2]".to_string(), "scenario"),
            ("{\"env\": ".to_string(), "scenario"),
        ];
        for (text, field) in cases {
            let e = Scenario::from_json(&text).unwrap_err();
            assert_eq!(e.field, field, "{text} → {e}");
        }
    }
}
