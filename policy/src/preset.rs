//! Network sizes.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use crate::error::PolicyError;

/// The nonlinearity after every hidden layer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// max(0, x): the paper's units (SPEC §10). Blobs written before activations were
    /// named are `relu`.
    #[default]
    Relu,
    /// tanh(x): CleanRL's and stable-baselines3's choice for continuous control.
    Tanh,
}

impl Activation {
    /// Every activation, in the order the CLI lists them.
    pub const ALL: [Activation; 2] = [Activation::Relu, Activation::Tanh];

    /// The activation's name in configs and blob headers.
    pub fn name(self) -> &'static str {
        match self {
            Activation::Relu => "relu",
            Activation::Tanh => "tanh",
        }
    }
}

impl fmt::Display for Activation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Activation {
    type Err = PolicyError;

    fn from_str(s: &str) -> Result<Self, PolicyError> {
        Self::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| {
                PolicyError::Preset(format!("unknown activation `{s}` (known: `relu`, `tanh`)"))
            })
    }
}

/// The shape of the actor and of the critic (each has its own MLP of these widths).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Preset {
    /// Name: `paper`, `cpu` or `custom`.
    pub name: String,
    /// Hidden widths, input side first.
    pub hidden: Vec<usize>,
    /// The hidden layers' nonlinearity; a preset parsed from its name is `relu`.
    #[serde(default)]
    pub activation: Activation,
}

impl Preset {
    /// SPEC §10: 4 hidden layers × 2048 ReLU units, as in the paper.
    pub fn paper() -> Self {
        Self {
            name: "paper".into(),
            hidden: vec![2048; 4],
            activation: Activation::Relu,
        }
    }

    /// The CPU preset: 2 × 64 (CleanRL's size for continuous control). See docs/learner.md
    /// for the measurement behind the choice.
    pub fn cpu() -> Self {
        Self {
            name: "cpu".into(),
            hidden: vec![64, 64],
            activation: Activation::Relu,
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let widths: Vec<String> = self.hidden.iter().map(usize::to_string).collect();
        write!(
            f,
            "{} ({} {})",
            self.name,
            widths.join("×"),
            self.activation
        )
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
                    activation: Activation::Relu,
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

    #[test]
    fn activations_parse_by_name_and_an_unknown_one_is_named() {
        for a in Activation::ALL {
            assert_eq!(a.name().parse::<Activation>().unwrap(), a);
        }
        let e = "gelu".parse::<Activation>().unwrap_err().to_string();
        assert!(e.contains("gelu") && e.contains("tanh"), "{e}");
        assert_eq!(
            "cpu".parse::<Preset>().unwrap().activation,
            Activation::Relu
        );
    }
}
