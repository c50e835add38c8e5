//! Return-based reward scaling (SPEC §10), as gym's `NormalizeReward`: each stream keeps its
//! discounted return G ← γ·G + r; rewards are divided by the standard deviation of G over
//! all streams and clipped to ±clip. G restarts after an episode ends.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Running mean and variance of one scalar (Chan et al.), seeded like gym (count 1e-4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScalarStats {
    /// Effective count.
    pub count: f64,
    /// Mean.
    pub mean: f64,
    /// Variance.
    pub var: f64,
}

impl Default for ScalarStats {
    fn default() -> Self {
        Self {
            count: 1e-4,
            mean: 0.0,
            var: 1.0,
        }
    }
}

impl ScalarStats {
    /// Folds in one batch.
    pub fn update(&mut self, xs: &[f64]) {
        if xs.is_empty() {
            return;
        }
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        let total = self.count + n;
        let delta = mean - self.mean;
        self.var =
            (self.var * self.count + var * n + delta * delta * self.count * n / total) / total;
        self.mean += delta * n / total;
        self.count = total;
    }
}

/// The reward scaler, with one discounted return per (actor, environment) stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardScaler {
    /// Discount of the tracked return (the PPO γ).
    pub gamma: f64,
    /// Scaled rewards are clipped to ±clip: 10.
    pub clip: f32,
    /// Added to the variance: 1e-8.
    pub epsilon: f64,
    /// Statistics of G over every stream and step.
    pub stats: ScalarStats,
    /// G per actor, per environment.
    pub returns: BTreeMap<u32, Vec<f64>>,
}

impl RewardScaler {
    /// A scaler for discount `gamma`.
    pub fn new(gamma: f64, clip: f32) -> Self {
        Self {
            gamma,
            clip,
            epsilon: 1e-8,
            stats: ScalarStats::default(),
            returns: BTreeMap::new(),
        }
    }

    /// Scales one actor's time-major rewards [H, n] in place, updating the statistics step by
    /// step; `done[k]` ends stream k's return after step k.
    pub fn scale(&mut self, actor: u32, n: usize, rewards: &mut [f32], done: &[bool]) {
        let g = self.returns.entry(actor).or_insert_with(|| vec![0.0; n]);
        if g.len() != n {
            *g = vec![0.0; n];
        }
        for (row, done_row) in rewards.chunks_mut(n).zip(done.chunks(n)) {
            for (gi, r) in g.iter_mut().zip(row.iter()) {
                *gi = *gi * self.gamma + *r as f64;
            }
            self.stats.update(g);
            let scale = 1.0 / (self.stats.var + self.epsilon).sqrt();
            for ((r, gi), &d) in row.iter_mut().zip(g.iter_mut()).zip(done_row) {
                *r = ((*r as f64 * scale) as f32).clamp(-self.clip, self.clip);
                if d {
                    *gi = 0.0;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scales_by_the_std_of_the_discounted_return_and_clips() {
        let mut s = RewardScaler::new(0.5, 10.0);
        let mut r = vec![2.0f32, 2.0, 2.0];
        s.scale(0, 1, &mut r, &[false, false, true]);
        // Returns 2, 3, 3.5, folded in one at a time after the (0, 1, 1e-4) prior.
        let mut stats = ScalarStats::default();
        let mut want = Vec::new();
        for g in [2.0, 3.0, 3.5] {
            stats.update(&[g]);
            // The first step's variance is tiny (one sample after the prior): the clip binds.
            want.push((2.0 / (stats.var + 1e-8).sqrt()).min(10.0));
        }
        for (x, w) in r.iter().zip(&want) {
            assert!((*x as f64 - w).abs() < 1e-5, "{r:?} vs {want:?}");
        }
        assert_eq!(r[0], 10.0, "the clip binds on the first step");
        assert_eq!(
            s.returns[&0],
            vec![0.0],
            "the return restarts after the episode ends"
        );
    }

    #[test]
    fn streams_of_different_actors_are_separate() {
        let mut s = RewardScaler::new(0.99, 10.0);
        s.scale(1, 2, &mut [1.0, 0.0], &[false, false]);
        s.scale(2, 2, &mut [0.0, 3.0], &[false, false]);
        assert_eq!(s.returns[&1], vec![1.0, 0.0]);
        assert_eq!(s.returns[&2], vec![0.0, 3.0]);
    }
}
