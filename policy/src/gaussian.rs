//! The diagonal Gaussian policy: log-densities and entropy, as tensors (for the loss) and as
//! plain floats (for sampling in actors without a graph).

use burn::tensor::Tensor;

/// ½·ln(2π).
pub const HALF_LN_2PI: f32 = 0.918_938_5;

/// log π(a | s) summed over action dimensions: [N] from means [N, A], log-std [A] and
/// actions [N, A].
pub fn log_prob(mean: Tensor<2>, log_std: Tensor<1>, actions: Tensor<2>) -> Tensor<1> {
    let log_std: Tensor<2> = log_std.unsqueeze();
    let z = (actions - mean) / log_std.clone().exp();
    let per_dim = z.powf_scalar(2.0).mul_scalar(-0.5) - log_std - HALF_LN_2PI;
    per_dim.sum_dim(1).flatten(0, 1)
}

/// Entropy of the Gaussian (the same for every state): Σ (½ + ½ln(2π) + log σ), shape [1].
pub fn entropy(log_std: Tensor<1>) -> Tensor<1> {
    log_std.add_scalar(0.5 + HALF_LN_2PI).sum()
}

/// log π(a | s) for one state, in plain floats.
pub fn log_prob_f32(mean: &[f32], log_std: &[f32], action: &[f32]) -> f32 {
    mean.iter()
        .zip(log_std)
        .zip(action)
        .map(|((m, ls), a)| {
            let z = (a - m) / ls.exp();
            -0.5 * z * z - ls - HALF_LN_2PI
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    fn dev() -> crate::Device {
        crate::Device::default()
    }

    #[test]
    fn log_prob_matches_the_closed_form() {
        // N(0, 1) at 0: −½ln(2π); N(1, e^0.5) at 2: −½(1/e)² … per dimension.
        let mean = Tensor::<2>::from_data(
            TensorData::new(vec![0.0f32, 1.0, 0.5, -0.5], [2, 2]),
            &dev(),
        );
        let log_std = Tensor::<1>::from_data(TensorData::new(vec![0.0f32, 0.5], [2]), &dev());
        let act = Tensor::<2>::from_data(
            TensorData::new(vec![0.0f32, 2.0, -1.0, 0.0], [2, 2]),
            &dev(),
        );
        let got: Vec<f32> = log_prob(mean, log_std, act)
            .into_data()
            .try_to_vec()
            .unwrap();
        let d = |m: f32, ls: f32, a: f32| -0.5 * ((a - m) / ls.exp()).powi(2) - ls - HALF_LN_2PI;
        let want = [
            d(0.0, 0.0, 0.0) + d(1.0, 0.5, 2.0),
            d(0.5, 0.0, -1.0) + d(-0.5, 0.5, 0.0),
        ];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{g} vs {w}");
        }
        assert!((log_prob_f32(&[0.0, 1.0], &[0.0, 0.5], &[0.0, 2.0]) - want[0]).abs() < 1e-6);
        assert!((HALF_LN_2PI - 0.5 * (2.0 * std::f32::consts::PI).ln()).abs() < 1e-7);
    }

    #[test]
    fn entropy_matches_the_closed_form() {
        let log_std = Tensor::<1>::from_data(TensorData::new(vec![0.0f32, -1.0], [2]), &dev());
        let h: Vec<f32> = entropy(log_std).into_data().try_to_vec().unwrap();
        assert!((h[0] - (2.0 * (0.5 + HALF_LN_2PI) - 1.0)).abs() < 1e-6);
    }
}
