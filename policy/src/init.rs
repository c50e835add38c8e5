//! Orthogonal initialisation (Saxe et al. 2014), as CleanRL's `layer_init`: weights are a
//! (semi-)orthogonal matrix times a gain, biases zero.

use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;

/// A `rows × cols` matrix with orthonormal rows (rows ≤ cols) or columns (rows > cols), times
/// `gain`, row-major. The sign fix on R's diagonal makes the distribution uniform (Haar).
pub fn orthogonal(rows: usize, cols: usize, gain: f32, seed: u64) -> Vec<f32> {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let (r, c) = if rows < cols {
        (cols, rows)
    } else {
        (rows, cols)
    };
    let a = DMatrix::<f64>::from_fn(r, c, |_, _| StandardNormal.sample(&mut rng));
    let qr = a.qr();
    let (mut q, rr) = (qr.q(), qr.r());
    for j in 0..c {
        if rr[(j, j)] < 0.0 {
            q.column_mut(j).neg_mut();
        }
    }
    let q = if rows < cols { q.transpose() } else { q };
    let mut out = Vec::with_capacity(rows * cols);
    for i in 0..rows {
        for j in 0..cols {
            out.push(gain * q[(i, j)] as f32);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gram(m: &[f32], rows: usize, cols: usize, by_rows: bool) -> Vec<f64> {
        let n = if by_rows { rows } else { cols };
        let mut g = vec![0.0; n * n];
        for a in 0..n {
            for b in 0..n {
                g[a * n + b] = if by_rows {
                    (0..cols)
                        .map(|k| m[a * cols + k] as f64 * m[b * cols + k] as f64)
                        .sum()
                } else {
                    (0..rows)
                        .map(|k| m[k * cols + a] as f64 * m[k * cols + b] as f64)
                        .sum()
                };
            }
        }
        g
    }

    #[test]
    fn rows_or_columns_are_orthonormal_times_the_gain() {
        for (rows, cols, by_rows) in [(8, 8, true), (4, 11, true), (64, 11, false)] {
            let gain = 2f32.sqrt();
            let m = orthogonal(rows, cols, gain, 5);
            let g = gram(&m, rows, cols, by_rows);
            let n = if by_rows { rows } else { cols };
            for a in 0..n {
                for b in 0..n {
                    let want = if a == b { 2.0 } else { 0.0 };
                    assert!(
                        (g[a * n + b] - want).abs() < 1e-4,
                        "{rows}×{cols} [{a},{b}] = {}",
                        g[a * n + b]
                    );
                }
            }
        }
        assert_eq!(orthogonal(3, 5, 1.0, 9), orthogonal(3, 5, 1.0, 9));
        assert_ne!(orthogonal(3, 5, 1.0, 9), orthogonal(3, 5, 1.0, 10));
    }
}
