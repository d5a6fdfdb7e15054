//! Adam and Polyak averaging, each one pass over a parameter's memory, in place.
//!
//! candle-nn's AdamW builds about a dozen temporary tensors per parameter and step, and its moments are
//! private (so a checkpoint could not hold them). Here the moments are plain vectors and each update is a
//! candle in-place op: no allocation per step.

use anyhow::{bail, Result};
use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, InplaceOp2, Layout, Tensor, Var};
use std::cell::{Cell, RefCell};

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
    /// Sum of the squared gradient entries, accumulated for the logged gradient norm.
    squared_norm: Cell<f64>,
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
        let squared_norm = adam_kernel(self, param, grad, &mut m, &mut v);
        self.squared_norm.set(self.squared_norm.get() + f64::from(squared_norm));
        Ok(())
    }
}

/// The Adam arithmetic over one parameter; returns the sum of squared gradients. Compiled a second time
/// with AVX-512 enabled, picked at run time: the baseline x86-64 build would do the square root and
/// division one element at a time, which made this loop 15% of a whole SAC update.
fn adam_kernel(s: &AdamStep, param: &mut [f32], grad: &[f32], m: &mut [f32], v: &mut [f32]) -> f32 {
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
) -> f32 {
    adam_kernel_portable(s, param, grad, m, v)
}

#[inline(always)]
fn adam_kernel_portable(
    s: &AdamStep,
    param: &mut [f32],
    grad: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) -> f32 {
    let n = param.len().min(grad.len()).min(m.len()).min(v.len());
    let (param, grad, m, v) = (&mut param[..n], &grad[..n], &mut m[..n], &mut v[..n]);
    for i in 0..n {
        let g = grad[i];
        m[i] = s.beta1 * m[i] + (1.0 - s.beta1) * g;
        v[i] = s.beta2 * v[i] + (1.0 - s.beta2) * g * g;
        param[i] -= s.step_size * m[i] / (v[i].sqrt() / s.bias_correction2_sqrt + s.eps);
    }
    // Sixteen partial sums, so the reduction vectorises too (a single running sum cannot be reordered).
    let mut partial = [0.0f32; 16];
    let chunks = grad.chunks_exact(16);
    let rest: f32 = chunks.remainder().iter().map(|g| g * g).sum();
    for chunk in chunks {
        for (sum, g) in partial.iter_mut().zip(chunk) {
            *sum += g * g;
        }
    }
    partial.iter().sum::<f32>() + rest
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

    /// Backpropagates `loss` and takes one step; returns the gradient's global L2 norm (for logging).
    pub fn minimize(&mut self, loss: &Tensor) -> Result<f64> {
        let grads = loss.backward()?;
        self.step(&[grads])
    }

    /// One step on gradients spread over several stores (of losses that add up to the one minimised,
    /// computed apart, e.g. on two threads); each parameter's gradient is in one of them.
    pub fn step(&mut self, stores: &[GradStore]) -> Result<f64> {
        self.steps += 1;
        let t = self.steps as i32;
        let mut squared_norm = 0.0;
        for ((param, m), v) in
            self.params.iter().zip(&mut self.first_moments).zip(&mut self.second_moments)
        {
            let Some(grad) = stores.iter().find_map(|grads| grads.get(param)) else {
                bail!(
                    "no gradient for a parameter of shape {:?}: it does not affect the loss",
                    param.dims()
                );
            };
            let step = AdamStep {
                first_moment: RefCell::new(m),
                second_moment: RefCell::new(v),
                beta1: self.beta1 as f32,
                beta2: self.beta2 as f32,
                eps: self.eps as f32,
                step_size: (self.learning_rate / (1.0 - self.beta1.powi(t))) as f32,
                bias_correction2_sqrt: (1.0 - self.beta2.powi(t)).sqrt() as f32,
                squared_norm: Cell::new(0.0),
            };
            param.as_tensor().inplace_op2(&grad.contiguous()?, &step)?;
            squared_norm += step.squared_norm.get();
        }
        Ok(squared_norm.sqrt())
    }
}

/// target <- (1 - tau) target + tau source, in place on the target.
struct Polyak {
    tau: f32,
}

impl InplaceOp2 for Polyak {
    fn name(&self) -> &'static str {
        "polyak"
    }

    fn cpu_fwd(
        &self,
        target: &mut CpuStorage,
        tl: &Layout,
        source: &CpuStorage,
        sl: &Layout,
    ) -> candle_core::Result<()> {
        let target = contiguous_mut(self.name(), target, tl)?;
        let source = contiguous(self.name(), source, sl)?;
        for (t, &s) in target.iter_mut().zip(source) {
            *t = (1.0 - self.tau) * *t + self.tau * s;
        }
        Ok(())
    }
}

pub fn polyak_update(targets: &[Var], sources: &[Var], tau: f64) -> Result<()> {
    let op = Polyak { tau: tau as f32 };
    for (target, source) in targets.iter().zip(sources) {
        target.as_tensor().inplace_op2(source.as_tensor(), &op)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Adam on f(x) = sum((x - 3)^2) from x = 0: the first step moves each coordinate by exactly lr
    /// (Adam's first step is lr * sign(gradient)), and many steps reach the minimum.
    #[test]
    fn adam_first_step_is_lr_times_sign_and_it_converges() {
        let x = Var::from_tensor(&Tensor::zeros(4, candle_core::DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        let mut adam = Adam::new(vec![x.clone()], 0.1);
        let loss = |x: &Var| (x.as_tensor() - 3.0).unwrap().sqr().unwrap().sum_all().unwrap();
        adam.minimize(&loss(&x)).unwrap();
        let after_one: Vec<f32> = x.as_tensor().to_vec1().unwrap();
        assert!(after_one.iter().all(|v| (v - 0.1).abs() < 1e-6), "{after_one:?}");
        for _ in 0..500 {
            adam.minimize(&loss(&x)).unwrap();
        }
        let end: Vec<f32> = x.as_tensor().to_vec1().unwrap();
        assert!(end.iter().all(|v| (v - 3.0).abs() < 1e-2), "{end:?}");
    }

    #[test]
    fn polyak_moves_targets_by_tau() {
        let target =
            Var::from_tensor(&Tensor::new(&[0.0f32, 10.0], &Device::Cpu).unwrap()).unwrap();
        let source = Var::from_tensor(&Tensor::new(&[1.0f32, 0.0], &Device::Cpu).unwrap()).unwrap();
        polyak_update(std::slice::from_ref(&target), &[source], 0.25).unwrap();
        assert_eq!(target.as_tensor().to_vec1::<f32>().unwrap(), [0.25, 7.5]);
    }
}
