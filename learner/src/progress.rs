//! What a run reports as it goes and when it ends: one [`Progress`] record per update (the
//! run directory's `updates.jsonl`), and the [`RunSummary`] (`summary.json`).

use serde::{Deserialize, Serialize};
use sim_core::{Counts, Outcome, Table3};

use crate::ppo::UpdateStats;

/// Episodes in the rates of a [`Progress`] record (the paper's L100).
pub const WINDOW: usize = 100;

/// One update's record: counters, losses and the last-100 rates.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Policy version after the update.
    pub version: u64,
    /// Environment steps so far.
    pub env_steps: u64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// Arrivals among the last 100 episodes (fraction).
    pub arrival_rate: f64,
    /// Crashes among the last 100 episodes (fraction).
    pub crash_rate: f64,
    /// S = A − C over the last 100 episodes.
    pub score_last100: i64,
    /// Environment steps per second of the whole loop.
    pub steps_per_second: f64,
    /// Chunks dropped as stale so far (at arrival or when the update used them).
    pub stale_dropped: u64,
    /// Chunks refused so far for any other reason (the hub's counts by reason say which).
    pub rejected: u64,
    /// Explained variance of the critic on this batch.
    pub explained_variance: f64,
    /// The update's losses and diagnostics.
    pub update: UpdateStats,
    /// Seconds spent in the PPO update.
    pub update_seconds: f64,
    /// This update's validation, in runs that validate and when one was due.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation: Option<Validation>,
}

/// What one [`crate::Trainer::iterate`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Iteration {
    /// Losses and diagnostics of the update.
    pub stats: UpdateStats,
    /// Explained variance of the critic on the batch.
    pub explained_variance: f64,
    /// Seconds assembling the batch (normalising, critic values, GAE).
    pub assemble_seconds: f64,
    /// Seconds in the PPO epochs.
    pub update_seconds: f64,
}

/// What a finished run reports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// Table 3 over the run's episodes.
    pub table3: Table3,
    /// Final progress record.
    pub last: Progress,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// The policy validation chose, when the run validates (`validation_episodes` > 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selected: Option<Validation>,
}

/// One validation of a policy: its mean action on the run's validation episodes.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Validation {
    /// The policy's version.
    pub version: u64,
    /// Validation episodes driven.
    pub episodes: u32,
    /// Arrivals among them.
    pub arrived: u32,
    /// Crashes among them.
    pub crashed: u32,
}

impl Validation {
    /// S = A − C, what selection ranks by.
    pub fn score(&self) -> i64 {
        i64::from(self.arrived) - i64::from(self.crashed)
    }
}

/// Arrival rate, crash rate (fractions) and S = A − C over the last [`WINDOW`] of `outcomes`.
pub fn last_window(outcomes: &[Outcome]) -> (f64, f64, i64) {
    let last = &outcomes[outcomes.len().saturating_sub(WINDOW)..];
    let c = Counts::of(last);
    let n = last.len().max(1) as f64;
    (c.arrivals as f64 / n, c.crashes as f64 / n, c.score)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_cover_the_last_hundred_episodes_only() {
        assert_eq!(last_window(&[]), (0.0, 0.0, 0));
        let mut outcomes = vec![Outcome::Crashed; 50];
        outcomes.extend([Outcome::Arrived; 60]);
        outcomes.extend([Outcome::Timeout; 40]);
        // The last 100: 60 arrivals, 40 timeouts; the 50 crashes before them are out.
        assert_eq!(last_window(&outcomes), (0.6, 0.0, 60));
        assert_eq!(
            last_window(&[Outcome::Arrived, Outcome::Crashed, Outcome::Crashed]),
            (1.0 / 3.0, 2.0 / 3.0, -1)
        );
    }
}
