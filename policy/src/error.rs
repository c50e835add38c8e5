//! Typed errors at the crate boundary.

use thiserror::Error;

/// Why a policy, a preset or a blob could not be used.
#[derive(Debug, Error)]
pub enum PolicyError {
    /// A preset name that is not `paper`, `cpu` or a list of widths.
    #[error("preset: {0}")]
    Preset(String),
    /// A blob that is truncated, corrupt or of another format.
    #[error("policy blob: {0}")]
    Corrupt(String),
    /// A blob of another shape than the network it is loaded into.
    #[error("policy blob: shape mismatch: {0}")]
    Shape(String),
    /// Weights that burn could not (de)serialise.
    #[error("policy weights: {0}")]
    Record(String),
}
