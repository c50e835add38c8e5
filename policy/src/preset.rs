//! Network sizes.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use crate::error::PolicyError;

/// Hidden-layer widths of the actor and of the critic (each has its own MLP of these widths).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Preset {
    /// Name: `paper`, `cpu` or `custom`.
    pub name: String,
    /// Hidden widths, input side first.
    pub hidden: Vec<usize>,
}

impl Preset {
    /// SPEC §10: 4 hidden layers × 2048 ReLU units, as in the paper.
    pub fn paper() -> Self {
        Self {
            name: "paper".into(),
            hidden: vec![2048; 4],
        }
    }

    /// The CPU preset: 2 × 64 (CleanRL's size for continuous control). See docs/learner.md
    /// for the measurement behind the choice.
    pub fn cpu() -> Self {
        Self {
            name: "cpu".into(),
            hidden: vec![64, 64],
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let widths: Vec<String> = self.hidden.iter().map(usize::to_string).collect();
        write!(f, "{} ({})", self.name, widths.join("×"))
    }
}

impl FromStr for Preset {
    type Err = PolicyError;

    /// `paper`, `cpu`, or comma-separated widths such as `256,256`.
    fn from_str(s: &str) -> Result<Self, PolicyError> {
        match s {
            "paper" => Ok(Self::paper()),
            "cpu" => Ok(Self::cpu()),
            other => {
                let hidden = other
                    .split(',')
                    .map(|w| w.trim().parse::<usize>().ok().filter(|&w| (1..=65_536).contains(&w)))
                    .collect::<Option<Vec<_>>>()
                    .filter(|h| !h.is_empty() && h.len() <= 16)
                    .ok_or_else(|| {
                        PolicyError::Preset(format!(
                            "`{other}` is not `paper`, `cpu` or 1–16 comma-separated widths in 1…65536"
                        ))
                    })?;
                Ok(Self {
                    name: "custom".into(),
                    hidden,
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_names_and_widths() {
        assert_eq!("paper".parse::<Preset>().unwrap().hidden, vec![2048; 4]);
        assert_eq!("cpu".parse::<Preset>().unwrap().hidden, vec![64, 64]);
        assert_eq!("128, 32".parse::<Preset>().unwrap().hidden, vec![128, 32]);
        for bad in ["", "big", "0", "64,,64", "-3"] {
            assert!(bad.parse::<Preset>().is_err(), "{bad}");
        }
    }
}
