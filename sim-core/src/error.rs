//! Typed errors at the crate boundary.

use thiserror::Error;

/// A world or reward config that cannot be used.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The TOML did not parse or has an unknown or mistyped key.
    #[error("config: {0}")]
    Toml(String),
    /// A value is out of its meaningful range.
    #[error("config: `{field}` {reason}")]
    Invalid {
        /// Dotted path of the offending key.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// Resets kept failing to find a valid layout.
    #[error(
        "reset: no valid layout after {attempts} draws; the reset and obstacle settings leave no room"
    )]
    NoValidLayout {
        /// Draws tried.
        attempts: u32,
    },
}

/// A layout (start, goal, dynamic obstacle parameters) that does not fit the world.
#[derive(Debug, Error, PartialEq)]
#[error("layout: `{field}` {reason}")]
pub struct LayoutError {
    /// Name of the offending field (scenario JSON names).
    pub field: String,
    /// What is wrong with it.
    pub reason: String,
}
