//! Adam behind global-norm gradient clipping (optax's `clip_by_global_norm` then `adam`, as RL-X chains
//! them), one pass over a parameter's memory, in place.
//!
//! candle-nn's AdamW builds about a dozen temporary tensors per parameter and step, and its moments are
//! private (so a checkpoint could not hold them). Here the moments are plain vectors and each update is a
//! candle in-place op: no allocation per step.

use anyhow::{bail, Result};
use candle_core::{CpuStorage, InplaceOp2, Layout, Tensor, Var};
use std::cell::RefCell;

/// Adam (Kingma & Ba 2015) exactly as PyTorch's default `torch.optim.Adam` (no weight decay).
pub struct Adam {
    pub learning_rate: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// Steps taken, for the bias corrections.
    pub steps: u64,
    params: Vec<Var>,
    /// First and second moment estimates, one vector per parameter.
    pub first_moments: Vec<Vec<f32>>,
    pub second_moments: Vec<Vec<f32>>,
}

/// The update of one parameter, as an in-place op on it with its gradient as the operand.
struct AdamStep<'a> {
    first_moment: RefCell<&'a mut [f32]>,
    second_moment: RefCell<&'a mut [f32]>,
    beta1: f32,
    beta2: f32,
    eps: f32,
    /// lr / (1 - beta1^t)
    step_size: f32,
    /// sqrt(1 - beta2^t)
    bias_correction2_sqrt: f32,
    /// The clipping factor, min(1, max_norm / global norm), applied to every gradient entry.
    grad_scale: f32,
}

/// The contiguous `f32` data of an in-place op's operand, or an error naming the op.
fn contiguous<'s>(
    name: &str,
    storage: &'s CpuStorage,
    layout: &Layout,
) -> candle_core::Result<&'s [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&data[start..end]),
        _ => candle_core::bail!("{name}: needs contiguous f32 tensors"),
    }
}

fn contiguous_mut<'s>(
    name: &str,
    storage: &'s mut CpuStorage,
    layout: &Layout,
) -> candle_core::Result<&'s mut [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((start, end))) => Ok(&mut data[start..end]),
        _ => candle_core::bail!("{name}: needs contiguous f32 tensors"),
    }
}

impl InplaceOp2 for AdamStep<'_> {
    fn name(&self) -> &'static str {
        "adam-step"
    }

    fn cpu_fwd(
        &self,
        param: &mut CpuStorage,
        pl: &Layout,
        grad: &CpuStorage,
        gl: &Layout,
    ) -> candle_core::Result<()> {
        let param = contiguous_mut(self.name(), param, pl)?;
        let grad = contiguous(self.name(), grad, gl)?;
        let mut m = self.first_moment.borrow_mut();
        let mut v = self.second_moment.borrow_mut();
        adam_kernel(self, param, grad, &mut m, &mut v);
        Ok(())
    }
}

/// The Adam arithmetic over one parameter. Compiled a second time with AVX-512 enabled, picked at run
/// time: the baseline x86-64 build would do the square root and division one element at a time.
fn adam_kernel(s: &AdamStep, param: &mut [f32], grad: &[f32], m: &mut [f32], v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU supports AVX-512F, checked just above.
        return unsafe { adam_kernel_avx512(s, param, grad, m, v) };
    }
    adam_kernel_portable(s, param, grad, m, v)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn adam_kernel_avx512(
    s: &AdamStep,
    param: &mut [f32],
    grad: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) {
    adam_kernel_portable(s, param, grad, m, v)
}

#[inline(always)]
fn adam_kernel_portable(
    s: &AdamStep,
    param: &mut [f32],
    grad: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) {
    let n = param.len().min(grad.len()).min(m.len()).min(v.len());
    let (param, grad, m, v) = (&mut param[..n], &grad[..n], &mut m[..n], &mut v[..n]);
    for i in 0..n {
        let g = grad[i] * s.grad_scale;
        m[i] = s.beta1 * m[i] + (1.0 - s.beta1) * g;
        v[i] = s.beta2 * v[i] + (1.0 - s.beta2) * g * g;
        param[i] -= s.step_size * m[i] / (v[i].sqrt() / s.bias_correction2_sqrt + s.eps);
    }
}

/// Sum of squares of `values`, with sixteen partial sums so the reduction vectorises (a single running sum
/// cannot be reordered).
fn sum_of_squares(values: &[f32]) -> f64 {
    let mut partial = [0.0f32; 16];
    let chunks = values.chunks_exact(16);
    let rest: f32 = chunks.remainder().iter().map(|g| g * g).sum();
    for chunk in chunks {
        for (sum, g) in partial.iter_mut().zip(chunk) {
            *sum += g * g;
        }
    }
    f64::from(partial.iter().sum::<f32>() + rest)
}

impl Adam {
    pub fn new(params: Vec<Var>, learning_rate: f64) -> Adam {
        let zeros = |p: &Var| vec![0.0; p.elem_count()];
        Adam {
            learning_rate,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            steps: 0,
            first_moments: params.iter().map(zeros).collect(),
            second_moments: params.iter().map(zeros).collect(),
            params,
        }
    }

    /// Backpropagates `loss`, clips the gradient to global norm `max_norm` and takes one step; returns the
    /// norm before clipping (for logging).
    pub fn minimize(&mut self, loss: &Tensor, max_norm: f64) -> Result<f64> {
        let grads = loss.backward()?;
        let mut gradients = Vec::with_capacity(self.params.len());
        for param in &self.params {
            let Some(grad) = grads.get(param) else {
                bail!(
                    "no gradient for a parameter of shape {:?}: it does not affect the loss",
                    param.dims()
                );
            };
            gradients.push(grad.contiguous()?);
        }
        let mut squared_norm = 0.0;
        for grad in &gradients {
            squared_norm += with_f32_data(grad, sum_of_squares)?;
        }
        let norm = squared_norm.sqrt();
        let grad_scale = if norm > max_norm { max_norm / norm } else { 1.0 };
        self.steps += 1;
        let t = self.steps as i32;
        for (((param, grad), m), v) in self
            .params
            .iter()
            .zip(&gradients)
            .zip(&mut self.first_moments)
            .zip(&mut self.second_moments)
        {
            let step = AdamStep {
                first_moment: RefCell::new(m),
                second_moment: RefCell::new(v),
                beta1: self.beta1 as f32,
                beta2: self.beta2 as f32,
                eps: self.eps as f32,
                step_size: (self.learning_rate / (1.0 - self.beta1.powi(t))) as f32,
                bias_correction2_sqrt: (1.0 - self.beta2.powi(t)).sqrt() as f32,
                grad_scale: grad_scale as f32,
            };
            param.as_tensor().inplace_op2(grad, &step)?;
        }
        Ok(norm)
    }
}

/// Runs `f` on a contiguous CPU f32 tensor's values.
fn with_f32_data<R>(tensor: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let (storage, layout) = tensor.storage_and_layout();
    match &*storage {
        candle_core::Storage::Cpu(cpu) => Ok(f(contiguous("gradient", cpu, layout)?)),
        _ => bail!("ppo's optimiser runs on the CPU only"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn quadratic(x: &Var) -> Tensor {
        (x.as_tensor() - 3.0).unwrap().sqr().unwrap().sum_all().unwrap()
    }

    /// Adam on f(x) = sum((x - 3)^2) from x = 0: the first step moves each coordinate by exactly lr
    /// (Adam's first step is lr * sign(gradient)), the returned norm is the unclipped one, and many steps
    /// reach the minimum.
    #[test]
    fn adam_first_step_is_lr_times_sign_and_it_converges() {
        let x = Var::from_tensor(&Tensor::zeros(4, candle_core::DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        let mut adam = Adam::new(vec![x.clone()], 0.1);
        // Gradient -6 per coordinate: norm 12.
        let norm = adam.minimize(&quadratic(&x), 0.5).unwrap();
        assert!((norm - 12.0).abs() < 1e-6, "{norm}");
        let after_one: Vec<f32> = x.as_tensor().to_vec1().unwrap();
        assert!(after_one.iter().all(|v| (v - 0.1).abs() < 1e-6), "{after_one:?}");
        for _ in 0..500 {
            adam.minimize(&quadratic(&x), 1e9).unwrap();
        }
        let end: Vec<f32> = x.as_tensor().to_vec1().unwrap();
        assert!(end.iter().all(|v| (v - 3.0).abs() < 1e-2), "{end:?}");
    }

    /// Clipping scales the gradient before the moments see it: with lr tiny and one step, the first moment
    /// is (1 - beta1) * the clipped gradient.
    #[test]
    fn the_gradient_is_clipped_to_the_global_norm() {
        let x = Var::from_tensor(&Tensor::zeros(4, candle_core::DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        let mut adam = Adam::new(vec![x.clone()], 1e-9);
        adam.minimize(&quadratic(&x), 0.5).unwrap();
        // Clipped gradient: -6 * 0.5 / 12 = -0.25 per coordinate.
        assert!(adam.first_moments[0].iter().all(|m| (m + 0.025).abs() < 1e-7));
        let mut unclipped = Adam::new(vec![x.clone()], 1e-9);
        unclipped.minimize(&quadratic(&x), 100.0).unwrap();
        assert!(unclipped.first_moments[0].iter().all(|m| (m + 0.6).abs() < 1e-6));
    }
}
