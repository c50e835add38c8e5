//! Running observation normalisation (SPEC §10): Chan et al.'s parallel mean/variance
//! update over batches, then (x − μ)/√(σ² + ε) clipped to ±clip. Its statistics belong to the
//! policy: blobs and checkpoints carry them.

use serde::{Deserialize, Serialize};

/// Running mean and variance per dimension (f64), seeded like gym's `RunningMeanStd`
/// (mean 0, variance 1, count 1e-4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    /// Effective sample count.
    pub count: f64,
    /// Per-dimension mean.
    pub mean: Vec<f64>,
    /// Per-dimension (population) variance.
    pub var: Vec<f64>,
}

impl RunningMeanStd {
    /// Fresh statistics for `dim` dimensions.
    pub fn new(dim: usize) -> Self {
        Self {
            count: 1e-4,
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
        }
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Folds in a batch of rows (`rows.len()` a multiple of the dimension).
    pub fn update(&mut self, rows: &[f32]) {
        let d = self.dim();
        let n = rows.len() / d;
        if n == 0 {
            return;
        }
        for j in 0..d {
            let col = rows.iter().skip(j).step_by(d).map(|&x| x as f64);
            let batch_mean = col.clone().sum::<f64>() / n as f64;
            let batch_var = col.map(|x| (x - batch_mean).powi(2)).sum::<f64>() / n as f64;
            let total = self.count + n as f64;
            let delta = batch_mean - self.mean[j];
            let m2 = self.var[j] * self.count
                + batch_var * n as f64
                + delta * delta * self.count * n as f64 / total;
            self.mean[j] += delta * n as f64 / total;
            self.var[j] = m2 / total;
        }
        self.count += n as f64;
    }
}

/// Observation normaliser: running statistics plus the clip.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObsNormalizer {
    /// Running statistics.
    pub stats: RunningMeanStd,
    /// Normalised values are clipped to ±clip: 10 (SPEC §10).
    pub clip: f32,
    /// Added to the variance: 1e-8.
    pub epsilon: f64,
}

impl ObsNormalizer {
    /// A normaliser for `dim` dimensions with SPEC defaults.
    pub fn new(dim: usize) -> Self {
        Self {
            stats: RunningMeanStd::new(dim),
            clip: 10.0,
            epsilon: 1e-8,
        }
    }

    /// Normalises rows of observations into `out` (same length).
    pub fn normalize(&self, rows: &[f32], out: &mut [f32]) {
        let d = self.stats.dim();
        assert_eq!(rows.len(), out.len(), "normalize: buffer length");
        let scale: Vec<f64> = self
            .stats
            .var
            .iter()
            .map(|v| 1.0 / (v + self.epsilon).sqrt())
            .collect();
        for (i, (x, o)) in rows.iter().zip(out.iter_mut()).enumerate() {
            let j = i % d;
            *o = (((*x as f64) - self.stats.mean[j]) * scale[j])
                .clamp(-self.clip as f64, self.clip as f64) as f32;
        }
    }

    /// True when every statistic is finite and every variance ≥ 0.
    pub fn is_valid(&self) -> bool {
        self.stats.count.is_finite()
            && self.stats.count > 0.0
            && self.stats.mean.iter().all(|m| m.is_finite())
            && self.stats.var.iter().all(|v| v.is_finite() && *v >= 0.0)
            && self.clip.is_finite()
            && self.clip > 0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batched_updates_equal_the_two_pass_statistics() {
        let xs: Vec<f32> = (0..300)
            .map(|i| ((i * 37) % 101) as f32 * 0.1 - 3.0)
            .collect();
        let mut rms = RunningMeanStd::new(3);
        for chunk in xs.chunks(3 * 17) {
            rms.update(chunk);
        }
        for j in 0..3 {
            let col: Vec<f64> = xs.iter().skip(j).step_by(3).map(|&x| x as f64).collect();
            let n = col.len() as f64;
            // The 1e-4 prior sample at (0, 1) is negligible at this count.
            let mean = col.iter().sum::<f64>() / n;
            let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
            assert!(
                (rms.mean[j] - mean).abs() < 1e-5,
                "{} {}",
                rms.mean[j],
                mean
            );
            assert!((rms.var[j] - var).abs() < 1e-4, "{} {}", rms.var[j], var);
        }
    }

    #[test]
    fn normalize_centres_scales_and_clips() {
        let mut n = ObsNormalizer::new(2);
        n.stats = RunningMeanStd {
            count: 10.0,
            mean: vec![1.0, -2.0],
            var: vec![4.0, 0.01],
        };
        let mut out = [0.0; 4];
        n.normalize(&[3.0, -2.0, 1.0, 5.0], &mut out);
        assert!((out[0] - 1.0).abs() < 1e-6 && out[1].abs() < 1e-6 && out[2].abs() < 1e-6);
        assert_eq!(out[3], 10.0);
        assert!(n.is_valid());
        n.stats.var[0] = f64::NAN;
        assert!(!n.is_valid());
    }
}
