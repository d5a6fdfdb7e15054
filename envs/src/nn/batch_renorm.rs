//! Batch Renormalization (Ioffe 2017, "Batch Renormalization: Towards Reducing Minibatch Dependence in
//! Batch-Normalized Models"), as CrossQ uses it (Bhatt et al. 2024) and RL-X implements it
//! (`rl_x/algorithms/crossq/flax/batch_renorm.py`, after the CrossQ authors' Flax code).
//!
//! In training mode a layer normalises with its batch's statistics; once its running statistics have seen
//! `warmup_steps` batches it corrects them towards the running ones by the factors
//! `r = clip(std_B / std_run, 1/r_max, r_max)` and `d = clip((mean_B - mean_run) / std_run, -d_max, d_max)`
//! (both outside the gradient), i.e. it normalises with variance `var_B / r^2` and mean
//! `mean_B - d sqrt(var_B) / r`, which equals the running statistics whenever the clips do not bind. In
//! evaluation mode it uses the running statistics. Either way the result is scaled and shifted by learned
//! `scale` and `bias`. The running statistics follow each training batch with `momentum`.
//!
//! Built from candle's ops (autograd differentiates through the batch mean and variance); the running
//! statistics are `Var`s so that checkpoints hold them, but no optimiser trains them.

use candle_core::{DType, Device, Tensor, Var};

/// RL-X's (Flax's) epsilon inside the square roots.
pub const EPSILON: f64 = 1e-3;
/// The largest correction factors (RL-X's `r_max`, `d_max`).
pub const R_MAX: f64 = 3.0;
pub const D_MAX: f64 = 5.0;

pub struct BatchRenorm {
    /// Learned, init 1 and 0 (trained by the network's optimiser).
    pub scale: Var,
    pub bias: Var,
    /// Running statistics, init 0 and 1, and the number of training batches they have seen.
    pub running_mean: Var,
    pub running_var: Var,
    pub steps: Var,
    pub momentum: f64,
    pub warmup_steps: u64,
}

impl BatchRenorm {
    pub fn new(features: usize, momentum: f64, warmup_steps: u64) -> candle_core::Result<Self> {
        let device = &Device::Cpu;
        Ok(BatchRenorm {
            scale: Var::ones(features, DType::F32, device)?,
            bias: Var::zeros(features, DType::F32, device)?,
            running_mean: Var::zeros(features, DType::F32, device)?,
            running_var: Var::ones(features, DType::F32, device)?,
            steps: Var::zeros(1, DType::F32, device)?,
            momentum,
            warmup_steps,
        })
    }

    /// The learned parameters (for the optimiser).
    pub fn params(&self) -> Vec<Var> {
        vec![self.scale.clone(), self.bias.clone()]
    }

    /// The running statistics and step count (for checkpoints only).
    pub fn state(&self) -> Vec<Var> {
        vec![self.running_mean.clone(), self.running_var.clone(), self.steps.clone()]
    }

    fn affine(&self, normalised: &Tensor) -> candle_core::Result<Tensor> {
        normalised.broadcast_mul(self.scale.as_tensor())?.broadcast_add(self.bias.as_tensor())
    }

    /// Evaluation mode, (batch, features): the running statistics, nothing updated.
    pub fn forward_eval(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let std = (self.running_var.as_tensor() + EPSILON)?.sqrt()?;
        self.affine(&x.broadcast_sub(self.running_mean.as_tensor())?.broadcast_div(&std)?)
    }

    /// Training mode, (batch, features): the batch's statistics (renormalised once warmed up), in the
    /// graph; the running statistics take one step towards the batch's.
    pub fn forward_train(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mean = batch_mean(x)?;
        let var = batch_mean(&x.broadcast_sub(&mean)?.sqr()?)?;
        let steps = self.steps.as_tensor().to_vec1::<f32>()?[0] as u64;
        let (norm_mean, norm_var) = if steps >= self.warmup_steps {
            let running_std = (self.running_var.as_tensor() + EPSILON)?.sqrt()?;
            let batch_std = (var.detach() + EPSILON)?.sqrt()?;
            let r = batch_std.broadcast_div(&running_std)?.clamp(1.0 / R_MAX, R_MAX)?;
            let d = mean
                .detach()
                .broadcast_sub(self.running_mean.as_tensor())?
                .broadcast_div(&running_std)?
                .clamp(-D_MAX, D_MAX)?;
            let norm_var = (&var / r.sqr()?)?;
            let norm_mean = (&mean - (d * var.sqrt()?)?.div(&r)?)?;
            (norm_mean, norm_var)
        } else {
            (mean.clone(), var.clone())
        };
        let y = self
            .affine(&x.broadcast_sub(&norm_mean)?.broadcast_div(&(norm_var + EPSILON)?.sqrt()?)?)?;

        let m = self.momentum;
        let flat = |t: &Tensor| t.detach().squeeze(0);
        self.running_mean
            .set(&((self.running_mean.as_tensor() * m)? + (flat(&mean)? * (1.0 - m))?)?)?;
        self.running_var
            .set(&((self.running_var.as_tensor() * m)? + (flat(&var)? * (1.0 - m))?)?)?;
        self.steps.set(&(self.steps.as_tensor() + 1.0)?)?;
        Ok(y)
    }

    /// [`BatchRenorm::forward_train`] or [`BatchRenorm::forward_eval`].
    pub fn forward(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        match train {
            true => self.forward_train(x),
            false => self.forward_eval(x),
        }
    }
}

/// The mean over the batch (rows) of (batch, features), (1, features), as a matmul with a row of 1/batch:
/// it runs on gemm's kernels, where candle reduces a leading dimension on its generic strided path.
fn batch_mean(x: &Tensor) -> candle_core::Result<Tensor> {
    let rows = x.dim(0)?;
    let weights = Tensor::full(1.0 / rows as f32, (1, rows), x.device())?;
    weights.matmul(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn column(values: &[f32]) -> Tensor {
        Tensor::from_slice(values, (values.len(), 1), &Device::Cpu).unwrap()
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    fn scalar(v: &Var) -> f32 {
        values(v.as_tensor())[0]
    }

    /// Before the warm-up ends it is batch normalisation: x = [1, 2, 3, 6], mean 3, biased variance
    /// (4 + 1 + 0 + 9) / 4 = 3.5, y = (x - 3) / sqrt(3.5 + 0.001); the running statistics move by 1 - 0.99.
    #[test]
    fn during_the_warmup_it_normalises_with_the_batch_statistics() {
        let layer = BatchRenorm::new(1, 0.99, 10).unwrap();
        let y = values(&layer.forward_train(&column(&[1.0, 2.0, 3.0, 6.0])).unwrap());
        let std = (3.5f32 + 0.001).sqrt();
        for (got, x) in y.iter().zip([1.0f32, 2.0, 3.0, 6.0]) {
            assert!((got - (x - 3.0) / std).abs() < 1e-6, "{y:?}");
        }
        assert!((scalar(&layer.running_mean) - 0.01 * 3.0).abs() < 1e-7);
        assert!((scalar(&layer.running_var) - (0.99 + 0.01 * 3.5)).abs() < 1e-6);
        assert_eq!(scalar(&layer.steps), 1.0);
    }

    /// After the warm-up, with running mean 2 and variance 2.999 (std 1.732 with epsilon): for the batch
    /// above, r = sqrt(3.501) / sqrt(3) = 1.08028, d = (3 - 2) / 1.73205 = 0.57735, the variance used is
    /// 3.5 / r^2 = 2.99914 and the mean 3 - d sqrt(3.5) / r = 2.0 (the running statistics, as no clip binds).
    #[test]
    fn after_the_warmup_it_renormalises_towards_the_running_statistics() {
        let layer = BatchRenorm::new(1, 0.99, 0).unwrap();
        layer.running_mean.set(&Tensor::new(&[2.0f32], &Device::Cpu).unwrap()).unwrap();
        layer.running_var.set(&Tensor::new(&[2.999f32], &Device::Cpu).unwrap()).unwrap();
        let y = values(&layer.forward_train(&column(&[1.0, 2.0, 3.0, 6.0])).unwrap());
        let r = (3.501f64).sqrt() / 3f64.sqrt();
        let d = 1.0 / 3f64.sqrt();
        let (var, mean) = (3.5 / (r * r), 3.0 - d * 3.5f64.sqrt() / r);
        assert!((mean - 2.0).abs() < 2e-3 && (var - 2.999).abs() < 2e-3, "{mean} {var}");
        for (got, x) in y.iter().zip([1.0f64, 2.0, 3.0, 6.0]) {
            let expected = (x - mean) / (var + 0.001).sqrt();
            assert!((f64::from(*got) - expected).abs() < 1e-5, "{y:?}");
        }
    }

    /// Clips bind: running std 1 and a batch of std ~10 and mean 100 give r = 3 and d = 5.
    #[test]
    fn the_corrections_are_clipped() {
        let layer = BatchRenorm::new(1, 0.99, 0).unwrap();
        layer.running_var.set(&Tensor::new(&[0.999f32], &Device::Cpu).unwrap()).unwrap();
        let x = [90.0f32, 110.0, 90.0, 110.0];
        let y = values(&layer.forward_train(&column(&x)).unwrap());
        // batch mean 100, variance 100: r = clip(10.00005, ., 3) = 3, d = clip(100, -5, 5) = 5.
        let (var, mean) = (100.0 / 9.0, 100.0 - 5.0 * 10.0 / 3.0);
        for (got, x) in y.iter().zip(x) {
            let expected = (f64::from(x) - mean) / (var + 0.001f64).sqrt();
            assert!((f64::from(*got) - expected).abs() < 1e-4, "{y:?}");
        }
    }

    /// Evaluation uses the running statistics and the learned scale and shift, and changes nothing.
    #[test]
    fn evaluation_uses_the_running_statistics() {
        let layer = BatchRenorm::new(2, 0.99, 0).unwrap();
        layer.running_mean.set(&Tensor::new(&[1.0f32, -1.0], &Device::Cpu).unwrap()).unwrap();
        layer.running_var.set(&Tensor::new(&[3.999f32, 0.249], &Device::Cpu).unwrap()).unwrap();
        layer.scale.set(&Tensor::new(&[2.0f32, 1.0], &Device::Cpu).unwrap()).unwrap();
        layer.bias.set(&Tensor::new(&[0.5f32, 0.0], &Device::Cpu).unwrap()).unwrap();
        let x = Tensor::new(&[[3.0f32, 0.0]], &Device::Cpu).unwrap();
        let y = values(&layer.forward_eval(&x).unwrap());
        // (3 - 1) / 2 * 2 + 0.5 = 2.5; (0 + 1) / 0.5 = 2
        assert!((y[0] - 2.5).abs() < 1e-5 && (y[1] - 2.0).abs() < 1e-5, "{y:?}");
        assert_eq!(scalar(&layer.steps), 0.0);
    }

    /// The gradient flows through the batch statistics: normalised outputs sum to zero over the batch
    /// whatever x is, so a loss of sum(y) has zero gradient on x (but not on the bias).
    #[test]
    fn gradients_flow_through_the_batch_statistics() {
        let layer = BatchRenorm::new(1, 0.99, 10).unwrap();
        let x = Var::from_tensor(&column(&[1.0, 2.0, 3.0, 6.0])).unwrap();
        let y = layer.forward_train(x.as_tensor()).unwrap();
        let grads = y.sum_all().unwrap().backward().unwrap();
        assert!(values(grads.get(x.as_tensor()).unwrap()).iter().all(|g| g.abs() < 1e-5));
        assert_eq!(values(grads.get(layer.bias.as_tensor()).unwrap()), [4.0]);
    }
}
