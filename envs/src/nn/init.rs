//! Weight initialisers, drawn from the run's seeded generator so a seed fixes every initial weight.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// `n` values ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)): PyTorch's `nn.Linear` default for weights and biases.
pub fn pytorch_uniform(fan_in: usize, n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let bound = 1.0 / (fan_in as f32).sqrt();
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

/// `n` values ~ U(-limit, limit), limit = sqrt(3 scale / fan_in): the uniform variance scaling of Haiku
/// and Flax (variance scale / fan_in).
pub fn variance_scaling_uniform(
    fan_in: usize,
    n: usize,
    scale: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    let limit = (3.0 * scale / fan_in as f64).sqrt() as f32;
    (0..n).map(|_| rng.random_range(-limit..limit)).collect()
}

/// `n` values of Flax's `variance_scaling(scale, "fan_in", "truncated_normal")`: a standard normal
/// truncated to [-2, 2], times sqrt(scale / fan_in) / 0.8796 (the truncated normal's standard deviation),
/// so the values have variance scale / fan_in. Truncation by redrawing.
pub fn variance_scaling_truncated_normal(
    fan_in: usize,
    n: usize,
    scale: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    // The standard deviation of a standard normal truncated to [-2, 2].
    const TRUNCATED_STD: f64 = 0.879_625_661_034_239_8;
    let std = (scale / fan_in as f64).sqrt() / TRUNCATED_STD;
    (0..n)
        .map(|_| loop {
            let z: f64 = StandardNormal.sample(rng);
            if z.abs() <= 2.0 {
                break (z * std) as f32;
            }
        })
        .collect()
}

/// A (rows x cols) row-major matrix with orthonormal columns (rows >= cols) or rows (rows < cols), times
/// `gain`: the Q of a QR decomposition of a standard normal matrix, with R's diagonal made positive (the
/// distribution `torch.nn.init.orthogonal_` and `jax.nn.initializers.orthogonal` draw from). Computed by
/// modified Gram-Schmidt in f64, which yields that positive-diagonal Q directly.
pub fn orthogonal_matrix(rows: usize, cols: usize, gain: f64, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let (tall, short) = (rows.max(cols), rows.min(cols));
    // `columns[j]` is column j of a tall (tall x short) matrix.
    let mut columns: Vec<Vec<f64>> =
        (0..short).map(|_| (0..tall).map(|_| StandardNormal.sample(rng)).collect()).collect();
    for j in 0..short {
        for k in 0..j {
            let (done, rest) = columns.split_at_mut(j);
            let dot: f64 = done[k].iter().zip(&rest[0]).map(|(a, b)| a * b).sum();
            for (x, q) in rest[0].iter_mut().zip(&done[k]) {
                *x -= dot * q;
            }
        }
        let norm = columns[j].iter().map(|x| x * x).sum::<f64>().sqrt();
        columns[j].iter_mut().for_each(|x| *x /= norm);
    }
    let mut matrix = vec![0.0f32; rows * cols];
    for (j, column) in columns.iter().enumerate() {
        for (i, value) in column.iter().enumerate() {
            // rows >= cols: the tall matrix itself; otherwise its transpose.
            let (r, c) = if rows >= cols { (i, j) } else { (j, i) };
            matrix[r * cols + c] = (gain * value) as f32;
        }
    }
    matrix
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// W^T W = gain^2 I for a tall matrix, W W^T = gain^2 I for a wide one.
    #[test]
    fn orthogonal_matrices_are_orthogonal() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for (rows, cols) in [(7, 3), (3, 7), (5, 5)] {
            let gain = 2.0;
            let w = orthogonal_matrix(rows, cols, gain, &mut rng);
            let small = rows.min(cols);
            for a in 0..small {
                for b in 0..small {
                    let dot: f64 = if rows >= cols {
                        (0..rows)
                            .map(|i| f64::from(w[i * cols + a]) * f64::from(w[i * cols + b]))
                            .sum()
                    } else {
                        (0..cols)
                            .map(|j| f64::from(w[a * cols + j]) * f64::from(w[b * cols + j]))
                            .sum()
                    };
                    let expected = if a == b { gain * gain } else { 0.0 };
                    assert!((dot - expected).abs() < 1e-5, "{rows}x{cols} [{a},{b}] = {dot}");
                }
            }
        }
    }

    /// Variance scaling: within its limit, with the variance a uniform of that limit has (limit^2 / 3).
    #[test]
    fn variance_scaling_has_the_asked_variance() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (fan_in, scale) = (50, 2.0);
        let values = variance_scaling_uniform(fan_in, 20_000, scale, &mut rng);
        let limit = (3.0 * scale / fan_in as f64).sqrt();
        assert!(values.iter().all(|&v| f64::from(v).abs() <= limit));
        let variance =
            values.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>() / values.len() as f64;
        assert!((variance - scale / fan_in as f64).abs() < 0.002, "{variance}");
    }

    /// The truncated normal: within 2 standard deviations of the untruncated one, variance scale / fan_in.
    #[test]
    fn truncated_normal_variance_scaling_has_the_asked_variance() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (fan_in, scale) = (64, 1e-4);
        let values = variance_scaling_truncated_normal(fan_in, 50_000, scale, &mut rng);
        let bound = 2.0 * (scale / fan_in as f64).sqrt() / 0.879_625_661_034_239_8;
        assert!(values.iter().all(|&v| f64::from(v).abs() <= bound * (1.0 + 1e-6)));
        let variance =
            values.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>() / values.len() as f64;
        let expected = scale / fan_in as f64;
        assert!((variance / expected - 1.0).abs() < 0.03, "{variance} vs {expected}");
    }
}
