//! How the network sees the state: the input encoding, part of the policy (SPEC §10).
//!
//! The state S(k) stays the paper's 11 values (SPEC §5); an encoding computes the network's
//! input features from them, before the observation normaliser. It is named in the policy
//! blob's header, so every side that loads a policy — actors, `learner eval`, `learner
//! serve` and its clients — feeds the network the same features from the same 11 values.
//!
//! [`Encoding::Egocentric`] exists because the state gives the goal in the world frame (ΔEx,
//! ΔEy, Θ1) and the heading Θ2 separately: a small network would have to learn the angle
//! difference, its wrap at ±π and the rotation into the robot's frame by itself.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use crate::error::PolicyError;

/// Index of ΔE (m) in S(k) (SPEC §5).
const DE: usize = 2;
/// Index of Θ1, the goal's bearing in the world frame (rad).
const THETA1: usize = 3;
/// Index of Θ2, the robot's heading (rad).
const THETA2: usize = 4;
/// The state length an [`Encoding::Egocentric`] policy reads.
const PAPER_STATE: usize = 11;

/// The network's input features, computed from the state.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// The state's values as they are. Blobs written before encodings existed are `raw`.
    #[default]
    Raw,
    /// The 11 values followed by four computed from them: sin and cos of the bearing error
    /// φ = Θ1 − Θ2, and the goal in the robot's frame, ΔE·cos φ and ΔE·sin φ (m).
    Egocentric,
}

impl Encoding {
    /// Every encoding, in the order the CLI lists them.
    pub const ALL: [Encoding; 2] = [Encoding::Raw, Encoding::Egocentric];

    /// The encoding's name in configs and blob headers.
    pub fn name(self) -> &'static str {
        match self {
            Encoding::Raw => "raw",
            Encoding::Egocentric => "egocentric",
        }
    }

    /// Input features per state of `state_dim` values.
    pub fn width(self, state_dim: usize) -> usize {
        match self {
            Encoding::Raw => state_dim,
            Encoding::Egocentric => state_dim + 4,
        }
    }

    /// Whether the encoding can read states of `state_dim` values.
    pub fn check(self, state_dim: usize) -> Result<(), PolicyError> {
        match self {
            Encoding::Raw if state_dim > 0 => Ok(()),
            Encoding::Egocentric if state_dim == PAPER_STATE => Ok(()),
            _ => Err(PolicyError::Shape(format!(
                "the `{self}` encoding does not read states of {state_dim} values"
            ))),
        }
    }

    /// Encodes rows of `state_dim` values (`states.len()` a multiple of it) into rows of
    /// [`Encoding::width`] features.
    pub fn encode(self, states: &[f32], state_dim: usize) -> Vec<f32> {
        match self {
            Encoding::Raw => states.to_vec(),
            Encoding::Egocentric => {
                let mut out = Vec::with_capacity(states.len() / state_dim * (state_dim + 4));
                for s in states.chunks_exact(state_dim) {
                    let (sin, cos) = (s[THETA1] - s[THETA2]).sin_cos();
                    out.extend_from_slice(s);
                    out.extend_from_slice(&[sin, cos, s[DE] * cos, s[DE] * sin]);
                }
                out
            }
        }
    }
}

impl fmt::Display for Encoding {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Encoding {
    type Err = PolicyError;

    fn from_str(s: &str) -> Result<Self, PolicyError> {
        Self::ALL
            .into_iter()
            .find(|e| e.name() == s)
            .ok_or_else(|| {
                PolicyError::Shape(format!(
                    "unknown encoding `{s}` (known: `raw`, `egocentric`)"
                ))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::{FRAC_PI_2, PI};

    fn state(de: f32, theta1: f32, theta2: f32) -> [f32; 11] {
        let mut s = [0.5; 11];
        s[DE] = de;
        s[THETA1] = theta1;
        s[THETA2] = theta2;
        s
    }

    #[test]
    fn egocentric_puts_the_goal_in_the_robot_frame() {
        // Goal 2 m away to the world's north, robot facing north: dead ahead.
        let ahead = Encoding::Egocentric.encode(&state(2.0, FRAC_PI_2, FRAC_PI_2), 11);
        assert_eq!(ahead.len(), 15);
        let f = &ahead[11..];
        assert!(f[0].abs() < 1e-6 && (f[1] - 1.0).abs() < 1e-6);
        assert!((f[2] - 2.0).abs() < 1e-6 && f[3].abs() < 1e-6);
        // Robot facing east: the goal is on its left (+y in the body frame).
        let left = Encoding::Egocentric.encode(&state(2.0, FRAC_PI_2, 0.0), 11);
        assert!(left[13].abs() < 1e-6 && (left[14] - 2.0).abs() < 1e-6);
    }

    #[test]
    fn egocentric_features_are_continuous_across_the_wrap() {
        // Θ1 just below +π and just above −π are the same bearing.
        let a = Encoding::Egocentric.encode(&state(1.0, PI - 1e-4, 0.3), 11);
        let b = Encoding::Egocentric.encode(&state(1.0, -PI + 1e-4, 0.3), 11);
        for j in 11..15 {
            assert!(
                (a[j] - b[j]).abs() < 1e-3,
                "feature {j}: {} vs {}",
                a[j],
                b[j]
            );
        }
    }

    #[test]
    fn encodes_many_rows_and_keeps_the_state() {
        let rows: Vec<f32> = [state(1.0, 0.2, -0.4), state(3.0, -2.0, 2.5)].concat();
        let enc = Encoding::Egocentric.encode(&rows, 11);
        assert_eq!(enc.len(), 2 * Encoding::Egocentric.width(11));
        assert_eq!(&enc[..11], &rows[..11]);
        assert_eq!(&enc[15..26], &rows[11..]);
        assert_eq!(Encoding::Raw.encode(&rows, 11), rows);
    }

    #[test]
    fn names_round_trip_and_bad_shapes_are_refused() {
        for e in Encoding::ALL {
            assert_eq!(e.name().parse::<Encoding>().unwrap(), e);
        }
        assert!("polar".parse::<Encoding>().is_err());
        assert!(Encoding::Egocentric.check(11).is_ok());
        assert!(Encoding::Egocentric.check(3).is_err());
        assert!(Encoding::Raw.check(3).is_ok());
    }
}
